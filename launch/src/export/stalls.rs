//! The stall report (`stalls.json` in a run's folder), as far as the trace needs it: each
//! stall's ticks, CPU, cause and culprits, which the trace draws as spans. The file is
//! another tool's: its absence is no error (no spans), unknown fields are ignored, and a
//! file that is not a stall report is bad input naming the file.
//!
//! Accepted shapes: a JSON array of stalls, or an object whose `stalls` is one. A stall is
//! `{first_tick, last_tick, cpu, cause, culprits: [{name, time_ns?}]}`.

use std::path::Path;

use serde::Deserialize;

use super::ExportError;

/// The stall report's file name in a run's folder.
pub const STALLS_FILE: &str = "stalls.json";

/// One stall.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Stall {
    /// First tick of the stall.
    pub first_tick: u64,
    /// Last tick of the stall (inclusive).
    pub last_tick: u64,
    /// The CPU it was seen on (`None`: not known).
    #[serde(default)]
    pub cpu: Option<u32>,
    /// What caused it.
    pub cause: String,
    /// What ran instead, with how long where known.
    #[serde(default)]
    pub culprits: Vec<Culprit>,
}

/// A stall's culprit.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Culprit {
    /// A process, thread, IRQ, ...
    pub name: String,
    /// How long it ran during the stall, ns.
    #[serde(default)]
    pub time_ns: Option<u64>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum File {
    List(Vec<Stall>),
    Report { stalls: Vec<Stall> },
}

/// The stalls of `dir/stalls.json`; none when there is no such file.
pub fn read(dir: &Path) -> Result<Vec<Stall>, ExportError> {
    let path = dir.join(STALLS_FILE);
    let Some(bytes) = super::read_optional(&path, 64 << 20)? else {
        return Ok(Vec::new());
    };
    let stalls = match serde_json::from_slice::<File>(&bytes) {
        Ok(File::List(s) | File::Report { stalls: s }) => s,
        Err(e) => {
            return Err(ExportError::Input {
                path,
                what: format!("not a stall report (an array of {{first_tick, last_tick, cpu, cause, culprits}}, or an object with one as `stalls`): {e}"),
            })
        }
    };
    if let Some(s) = stalls.iter().find(|s| s.last_tick < s.first_tick) {
        return Err(ExportError::Input {
            path,
            what: format!(
                "a stall's last_tick {} is before its first_tick {}",
                s.last_tick, s.first_tick
            ),
        });
    }
    Ok(stalls)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_file_is_no_stall_and_both_shapes_read() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(read(dir.path()).unwrap(), vec![]);
        let one = r#"{"first_tick": 5, "last_tick": 9, "cpu": 1, "cause": "irq",
                      "culprits": [{"name": "eth0", "time_ns": 300000}, {"name": "kworker"}],
                      "extra": true}"#;
        std::fs::write(dir.path().join(STALLS_FILE), format!("[{one}]")).unwrap();
        let s = read(dir.path()).unwrap();
        assert_eq!(s.len(), 1);
        assert_eq!((s[0].first_tick, s[0].last_tick, s[0].cpu), (5, 9, Some(1)));
        assert_eq!(s[0].culprits[0].time_ns, Some(300_000));
        assert_eq!(s[0].culprits[1].time_ns, None);
        std::fs::write(
            dir.path().join(STALLS_FILE),
            format!("{{\"stalls\": [{one}], \"host\": \"x\"}}"),
        )
        .unwrap();
        assert_eq!(read(dir.path()).unwrap(), s);
    }

    #[test]
    fn a_file_that_is_not_a_stall_report_is_bad_input_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(STALLS_FILE), "{\"stalls\": 3}").unwrap();
        let e = read(dir.path()).unwrap_err();
        assert_eq!(e.exit_code(), nmpc_node::EXIT_USAGE);
        assert!(e.to_string().contains("stalls.json"), "{e}");
        std::fs::write(
            dir.path().join(STALLS_FILE),
            r#"[{"first_tick": 9, "last_tick": 5, "cause": "x"}]"#,
        )
        .unwrap();
        let e = read(dir.path()).unwrap_err();
        assert!(e.to_string().contains("before its first_tick"), "{e}");
    }
}
