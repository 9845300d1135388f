//! Which runs are live on this machine, and where their outputs go: the run's card
//! (`/dev/shm/<prefix>launcher.run.toml`, [`RunCard`]), written by the launcher beside its
//! lock when a run starts and removed with the run's other files when it ends.
//!
//! `launch top` and `launch inject` find a run from any directory through it
//! ([`resolve`]): by its id, by its output directory (whose `config/iceoryx2.toml` names the
//! prefix), or, with no argument, the one live run. A run is live while its launcher holds
//! the run's lock ([`nmpc_msgs::launcher_lock_held`]): a card whose launcher died is not
//! listed, and the next launch's clean removes it with the dead run's other files.

use std::fs::OpenOptions;
use std::io::Write;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use nmpc_msgs::{RunId, RUN_PREFIX, SHM_DIR};
use serde::{Deserialize, Serialize};

/// The card's file name after the run's prefix.
pub const CARD_SUFFIX: &str = "launcher.run.toml";

/// Version of the card's format.
pub const CARD_VERSION: u32 = 1;

/// What a live run's launcher says of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunCard {
    /// [`CARD_VERSION`].
    pub version: u32,
    /// The run's id (its iceoryx2 prefix is `nmpc_<id>.`).
    pub run_id: String,
    /// `run`, `soak` or `bench`.
    pub kind: String,
    /// The run's output directory, absolute.
    pub out_dir: PathBuf,
    /// The launcher's pid.
    pub launcher_pid: u32,
    /// The scenario's name.
    pub scenario: String,
    /// `realtime` or `lockstep`.
    pub mode: String,
    /// Wall-clock start, ms since the Unix epoch.
    pub started_unix_ms: u64,
}

/// The card's path for `run`.
pub fn card_path(run: &RunId) -> PathBuf {
    Path::new(SHM_DIR).join(format!("{}{CARD_SUFFIX}", run.prefix()))
}

/// Writes the card (0600, atomically: a reader never sees half of it).
pub fn write_card(card: &RunCard) -> std::io::Result<PathBuf> {
    let run = RunId::new(&card.run_id).map_err(std::io::Error::other)?;
    let path = card_path(&run);
    let tmp = path.with_extension("toml.tmp");
    let text = toml::to_string(card).map_err(std::io::Error::other)?;
    let _ = std::fs::remove_file(&tmp);
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW)
        .open(&tmp)?;
    f.write_all(text.as_bytes())?;
    drop(f);
    std::fs::rename(&tmp, &path)?;
    Ok(path)
}

/// Why a run could not be found.
#[derive(Debug, thiserror::Error)]
pub enum LookupError {
    /// No live run on this machine.
    #[error("no run is live on this machine (start one with `launch run` or `launch soak`; a run on another host: give its id, `--run ID`)")]
    NoneLive,
    /// Several live runs and no choice.
    #[error("{} runs are live: name one ({})", .0.len(), .0.iter().map(|c| format!("{} in {}", c.run_id, c.out_dir.display())).collect::<Vec<_>>().join(", "))]
    Several(Vec<RunCard>),
    /// The argument is neither a run id nor a run's output directory.
    #[error(
        "{0:?} is neither a run id nor a run's output directory (one with config/iceoryx2.toml)"
    )]
    NotARun(String),
    /// A run's output directory whose iceoryx2 config could not be read: bad input (exit
    /// 2) unless the machine failed (`infrastructure`: out of descriptors, an I/O error).
    #[error("reading {path}: {why}")]
    BadConfig {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        why: String,
        /// The machine's failure, not the file's (exit 3).
        infrastructure: bool,
    },
    /// Listing the machine's runs failed.
    #[error("listing the runs of this machine: {0}")]
    List(#[from] nmpc_msgs::IpcError),
}

impl LookupError {
    /// The exit code (`nmpc_core::exit`): 3 when the machine failed (listing the runs, or
    /// reading a config for a reason of the machine's), else 2: the argument names no run
    /// that can be used (not a run, a config that is not a run's, no live run).
    pub fn exit_code(&self) -> u8 {
        match self {
            LookupError::List(_)
            | LookupError::BadConfig {
                infrastructure: true,
                ..
            } => nmpc_node::EXIT_IO,
            _ => nmpc_node::EXIT_USAGE,
        }
    }
}

/// A run found: its id, and its card when it is live on this machine.
#[derive(Debug, Clone)]
pub struct Found {
    /// The run.
    pub run: RunId,
    /// Its card (none: not live here, e.g. a run of another host seen through a tunnel).
    pub card: Option<RunCard>,
}

/// Reads a run's card: `None` when there is none or it is not this user's.
pub fn read_card(run: &RunId) -> Option<RunCard> {
    let path = card_path(run);
    let meta = std::fs::symlink_metadata(&path).ok()?;
    // SAFETY: geteuid has no failure mode.
    if !meta.file_type().is_file() || meta.uid() != unsafe { libc::geteuid() } {
        return None;
    }
    let text = std::fs::read_to_string(&path).ok()?;
    toml::from_str(&text).ok()
}

/// Every run of this machine whose launcher is alive, with its card, oldest first.
pub fn live() -> Result<Vec<RunCard>, nmpc_msgs::IpcError> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Ok(out);
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(id) = name
            .to_str()
            .and_then(|n| n.strip_prefix(RUN_PREFIX))
            .and_then(|n| n.strip_suffix(&format!(".{CARD_SUFFIX}")))
        else {
            continue;
        };
        let Ok(run) = RunId::new(id) else { continue };
        if nmpc_msgs::launcher_lock_held(&run)? != Some(true) {
            continue;
        }
        if let Some(card) = read_card(&run) {
            out.push(card);
        }
    }
    out.sort_by_key(|c| (c.started_unix_ms, c.run_id.clone()));
    Ok(out)
}

/// The run a command names: `arg` a run id, or a run's output directory; none: the one
/// live run.
pub fn resolve(arg: Option<&str>) -> Result<Found, LookupError> {
    let Some(arg) = arg else {
        let mut live = live()?;
        return match live.len() {
            0 => Err(LookupError::NoneLive),
            1 => {
                let card = live.pop().expect("one");
                let run = RunId::new(&card.run_id).map_err(LookupError::List)?;
                Ok(Found {
                    run,
                    card: Some(card),
                })
            }
            _ => Err(LookupError::Several(live)),
        };
    };
    let dir = Path::new(arg);
    if dir.is_dir() {
        let run = run_of_dir(dir)?;
        let card = read_card(&run);
        return Ok(Found { run, card });
    }
    match RunId::new(arg) {
        Ok(run) => {
            let card = read_card(&run);
            Ok(Found { run, card })
        }
        Err(_) => Err(LookupError::NotARun(arg.to_string())),
    }
}

/// The run whose output directory `dir` is: its `config/iceoryx2.toml` names the prefix.
pub fn run_of_dir(dir: &Path) -> Result<RunId, LookupError> {
    let path = dir.join("config").join("iceoryx2.toml");
    let bad = |why: String, infrastructure| LookupError::BadConfig {
        path: path.clone(),
        why,
        infrastructure,
    };
    // A FIFO or a device in the config's place is refused, not read (it could block for ever).
    let bytes = nmpc_fs::read_regular(&path, CONFIG_LIMIT).map_err(|e| match &e {
        nmpc_fs::InputError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            LookupError::NotARun(dir.display().to_string())
        }
        nmpc_fs::InputError::Io { source, .. } => {
            bad(source.to_string(), nmpc_fs::is_infrastructure(source))
        }
        other => bad(other.to_string(), false),
    })?;
    let Ok(text) = std::str::from_utf8(&bytes) else {
        return Err(bad("not UTF-8 text".into(), false));
    };
    prefix_of_config(text)
        .and_then(|p| RunId::new(p).ok())
        .ok_or_else(|| {
            bad(
                "no `prefix = \"nmpc_<id>.\"` in its [global] table".into(),
                false,
            )
        })
}

/// The most a run's iceoryx2 config may hold (the launcher writes about 3 KB).
const CONFIG_LIMIT: u64 = 1 << 20;

/// The run id in an iceoryx2 config's `prefix = "nmpc_<id>."`.
fn prefix_of_config(text: &str) -> Option<&str> {
    text.lines().find_map(|l| {
        let v = l
            .trim()
            .strip_prefix("prefix")?
            .trim_start()
            .strip_prefix('=')?;
        v.trim()
            .trim_matches('"')
            .strip_prefix(RUN_PREFIX)?
            .strip_suffix('.')
    })
}

/// Removes the card when the run ends (also on an error path).
pub struct CardGuard(PathBuf);

impl CardGuard {
    /// Writes `card`; a failure is a warning (the run goes on, `launch top` needs its id).
    pub fn write(card: &RunCard) -> Option<Self> {
        match write_card(card) {
            Ok(p) => Some(Self(p)),
            Err(e) => {
                tracing::warn!(
                    "cannot write the run's card ({e}): `launch top` and `launch inject` find this run only by its id, {}",
                    card.run_id
                );
                None
            }
        }
    }
}

impl Drop for CardGuard {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Wall clock, ms since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// `ms` after the Unix epoch as UTC, `2026-12-24T14:58:27Z`: what a person reads in a
/// message (Howard Hinnant's days-to-civil algorithm, proleptic Gregorian).
pub fn utc(ms: u64) -> String {
    let secs = ms / 1000;
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_is_the_calendar_date_and_time() {
        assert_eq!(utc(0), "1970-01-01T00:00:00Z");
        // `date -u -d @1798124307` and `@951782400` (a leap day).
        assert_eq!(utc(1_798_124_307_999), "2026-12-24T14:58:27Z");
        assert_eq!(utc(951_782_400_000), "2000-02-29T00:00:00Z");
        assert_eq!(utc(4_107_542_399_000), "2100-02-28T23:59:59Z");
    }

    #[test]
    fn the_prefix_of_a_written_config_is_read_back() {
        let run = RunId::new("abc123").unwrap();
        let config = nmpc_msgs::run_config(&run).unwrap();
        let text = toml::to_string(&config).unwrap();
        assert_eq!(prefix_of_config(&text), Some("abc123"));
        assert_eq!(prefix_of_config("[global]\nprefix = \"iox2_\"\n"), None);
    }

    #[test]
    fn a_card_round_trips_and_a_dead_launchers_card_is_not_live() {
        let run = RunId::unique("cardtest").unwrap();
        let card = RunCard {
            version: CARD_VERSION,
            run_id: run.as_str().into(),
            kind: "run".into(),
            out_dir: "/tmp/x".into(),
            launcher_pid: std::process::id(),
            scenario: "s".into(),
            mode: "realtime".into(),
            started_unix_ms: unix_ms(),
        };
        let guard = CardGuard::write(&card).expect("written");
        assert_eq!(read_card(&run), Some(card.clone()));
        // No lock held: not live.
        assert!(live().unwrap().iter().all(|c| c.run_id != card.run_id));
        let lock = nmpc_msgs::RunLock::acquire(&run).unwrap();
        assert!(live().unwrap().iter().any(|c| c.run_id == card.run_id));
        let found = resolve(Some(run.as_str())).unwrap();
        assert_eq!(found.card, Some(card));
        drop(lock);
        drop(guard);
        assert_eq!(read_card(&run), None);
        let _ = std::fs::remove_file(nmpc_msgs::trust::launcher_lock_path(&run));
    }

    #[test]
    fn a_directory_without_a_run_config_is_named() {
        let d = tempfile::tempdir().unwrap();
        let e = resolve(Some(d.path().to_str().unwrap())).unwrap_err();
        assert!(e.to_string().contains("neither a run id"), "{e}");
        std::fs::create_dir_all(d.path().join("config")).unwrap();
        std::fs::write(d.path().join("config/iceoryx2.toml"), "[global]\n").unwrap();
        let e = resolve(Some(d.path().to_str().unwrap())).unwrap_err();
        assert!(e.to_string().contains("iceoryx2.toml"), "{e}");
    }
}
