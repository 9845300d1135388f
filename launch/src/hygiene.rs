//! `report.json`'s `rt_hygiene` (issue 25): each loop process counts its own allocations,
//! page faults and system calls after its warm-up and writes them at its end to the file the
//! launcher names (`--hygiene-out DIR/hygiene-<process>.json`, one
//! `nmpc_core::report::LoopHygiene`); after the run the launcher puts the three into the
//! report the monitor wrote. A respawned process writes the same file as the one it
//! replaces (the figures are then the respawn's).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nmpc_core::report::{LoopHygiene, RtHygiene};

/// The loop processes that write their figures, as `rt_hygiene` names them.
pub const LOOP_PROCESSES: [&str; 3] = ["plant", "observer", "controller"];

/// The file `process` writes its figures to.
pub fn file_of(dir: &Path, process: &str) -> PathBuf {
    dir.join(format!("hygiene-{process}.json"))
}

/// The arguments that make `process` write its figures into `dir`.
pub fn out_args(dir: &Path, process: &str) -> [String; 2] {
    [
        "--hygiene-out".into(),
        file_of(dir, process).display().to_string(),
    ]
}

/// Removes a previous run's files from `dir` (a reused `--out`), so that a process that
/// writes none this time reads as `null`, not as the last run's figures.
pub fn remove_stale(dir: &Path) {
    for p in LOOP_PROCESSES {
        let _ = std::fs::remove_file(file_of(dir, p));
    }
}

/// The three processes' figures from `dir` (`None` for a process that wrote none).
pub fn read(dir: &Path) -> Result<RtHygiene> {
    let one = |p: &str| -> Result<Option<LoopHygiene>> {
        let path = file_of(dir, p);
        match std::fs::read_to_string(&path) {
            Ok(t) => serde_json::from_str(&t)
                .map(Some)
                .with_context(|| format!("parsing {}", path.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
        }
    };
    Ok(RtHygiene {
        plant: one("plant")?,
        observer: one("observer")?,
        controller: one("controller")?,
    })
}

/// Puts the figures of `dir` into `dir/report.json` as `rt_hygiene` and removes their
/// files (without a report, which the monitor did not write, only removes them).
pub fn add_to_report(dir: &Path) -> Result<()> {
    let Some(report) = crate::report_file::read(dir)? else {
        remove_stale(dir);
        return Ok(());
    };
    let hygiene = read(dir)?;
    crate::report_file::insert(dir, report, "rt_hygiene", serde_json::to_value(&hygiene)?)?;
    remove_stale(dir);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figures(ticks: u64) -> LoopHygiene {
        LoopHygiene {
            ticks,
            allocations: 0,
            allocations_inside_iceoryx2: 0,
            minor_faults: 0,
            major_faults: 0,
            syscalls_per_tick: Some(1.0),
            syscalls_per_tick_by_kind: [("clock_nanosleep".to_string(), 1.0)].into(),
            syscalls_outside_design: Some(0),
            syscalls_unavailable: None,
        }
    }

    #[test]
    fn the_files_go_into_the_report_and_a_missing_one_is_null() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("report.json"), "{\"status\": \"pass\"}\n").unwrap();
        for (p, ticks) in [("plant", 10), ("controller", 9)] {
            std::fs::write(
                file_of(d, p),
                serde_json::to_string(&figures(ticks)).unwrap(),
            )
            .unwrap();
        }
        add_to_report(d).unwrap();
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("report.json")).unwrap()).unwrap();
        assert_eq!(r["status"], "pass");
        assert_eq!(r["rt_hygiene"]["plant"]["ticks"], 10);
        assert_eq!(r["rt_hygiene"]["controller"]["syscalls_per_tick"], 1.0);
        assert!(r["rt_hygiene"]["observer"].is_null());
        assert!(!file_of(d, "plant").exists(), "the files are removed");
    }

    #[test]
    fn a_bad_file_is_an_error_naming_it_and_no_report_is_nothing_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        add_to_report(d).unwrap();
        std::fs::write(d.join("report.json"), "{}").unwrap();
        std::fs::write(file_of(d, "observer"), "{\"ticks\": -1}").unwrap();
        let e = format!("{:#}", add_to_report(d).unwrap_err());
        assert!(e.contains("hygiene-observer.json"), "{e}");
    }
}
