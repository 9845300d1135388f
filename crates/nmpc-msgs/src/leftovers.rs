//! What dead runs left behind in `/dev/shm` and under iceoryx2's root directory: finding it
//! ([`leftover_runs`]) and removing it ([`remove_dead_runs`]), for the launcher's start and
//! `launch clean` (never from a real-time loop: listing a run's nodes costs milliseconds).
//!
//! A run is recognised by its prefix (`nmpc_<id>.`, see [`RunId`]). Its files are removed
//! only when everything that could still use them is gone: no launcher holds its
//! [`RunLock`](crate::RunLock), none of its iceoryx2 nodes is alive (a probe or an `iox2`
//! subscriber attached to it counts), and, for a run without a lock file (older code, or
//! processes started without the launcher), the pid its id names (`<tag>p<pid>t<ns>c<n>`) is
//! not running and its newest file is more than [`STARTING_GRACE`] old. Files of another user
//! are never touched.

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use crate::admin::{
    list_nodes, remove_run_resources, walk_claiming, NodeLiveness, RemovalReport, SHM_DIR,
};
use crate::error::IpcError;
use crate::topics::run_config;
use crate::topics::RunId;
use crate::trust::{launcher_lock_held, launcher_lock_path};

/// What every run's files start with.
pub const RUN_PREFIX: &str = "nmpc_";

/// How old the newest file of a run without a launcher lock must be before the run may be
/// called dead: its processes may be creating their first nodes.
pub const STARTING_GRACE: Duration = Duration::from_secs(3);

/// How old a free launcher lock must be before its run may be called dead (a launcher takes
/// the lock a moment after it created the file).
pub const LOCK_GRACE: Duration = Duration::from_secs(1);

/// Whether a run's files may go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// Everything of the run is gone: its files may be removed.
    Dead,
    /// Something of the run is alive (the reason says what): kept.
    Live(String),
    /// Too young to tell (the reason says why): kept; a later clean decides.
    Starting(String),
    /// A file of another user: kept.
    NotOurs {
        /// Its owner.
        uid: u32,
        /// The file.
        path: PathBuf,
    },
    /// Its state could not be read (the reason says why): kept.
    Unknown(String),
}

impl Verdict {
    /// True for [`Verdict::Dead`].
    pub fn is_dead(&self) -> bool {
        matches!(self, Verdict::Dead)
    }
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Verdict::Dead => f.write_str("dead"),
            Verdict::Live(why) => write!(f, "live: {why}"),
            Verdict::Starting(why) => write!(f, "starting: {why}"),
            Verdict::NotOurs { uid, path } => {
                write!(f, "not ours: {} is owned by uid {uid}", path.display())
            }
            Verdict::Unknown(why) => write!(f, "unknown: {why}"),
        }
    }
}

/// A run that has files in `/dev/shm` or under iceoryx2's root directory.
#[derive(Debug, Clone)]
pub struct RunOnDisk {
    /// The run.
    pub run: RunId,
    /// Its files and directories (sorted).
    pub files: Vec<PathBuf>,
    /// Whether they may go.
    pub verdict: Verdict,
}

fn collect_runs(dir: &Path, recurse: bool, out: &mut BTreeMap<String, Vec<PathBuf>>) {
    walk_claiming(dir, recurse, &mut |name, path| {
        let id = name
            .strip_prefix(RUN_PREFIX)
            .and_then(|rest| rest.split_once('.'))
            .map(|(id, _)| id);
        if let Some(id) = id {
            out.entry(id.to_owned()).or_default().push(path);
        }
        id.is_some()
    });
}

fn pid_alive(pid: i32) -> bool {
    if pid <= 0 {
        return false;
    }
    // SAFETY: signal 0 only checks that the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// The pid a default run id names (`<tag>p<pid>t<digits>c<digits>`, [`RunId::unique`]).
fn pid_of_default_id(id: &str) -> Option<i32> {
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    let (rest, c) = id.rsplit_once('c')?;
    let (rest, t) = rest.rsplit_once('t')?;
    let (_tag, pid) = rest.rsplit_once('p')?;
    if digits(pid) && digits(t) && digits(c) {
        pid.parse().ok()
    } else {
        None
    }
}

fn age(meta: &std::fs::Metadata, now: SystemTime) -> Duration {
    let ctime = SystemTime::UNIX_EPOCH + Duration::new(meta.ctime().max(0) as u64, 0);
    now.duration_since(ctime).unwrap_or(Duration::ZERO)
}

fn verdict(run: &RunId, files: &[PathBuf]) -> Verdict {
    // SAFETY: geteuid has no failure mode.
    let me = unsafe { libc::geteuid() };
    let now = SystemTime::now();
    let mut newest = Duration::MAX;
    for f in files {
        let Ok(meta) = std::fs::symlink_metadata(f) else {
            continue;
        };
        if meta.uid() != me {
            return Verdict::NotOurs {
                uid: meta.uid(),
                path: f.clone(),
            };
        }
        newest = newest.min(age(&meta, now));
    }
    let lock = match launcher_lock_held(run) {
        Ok(l) => l,
        Err(e) => return Verdict::Unknown(format!("its launcher lock: {e}")),
    };
    if lock == Some(true) {
        return Verdict::Live(format!(
            "its launcher holds {}",
            launcher_lock_path(run).display()
        ));
    }
    let nodes = match list_nodes(run) {
        Ok(n) => n,
        Err(e) => return Verdict::Unknown(format!("listing its nodes: {e}")),
    };
    for n in &nodes {
        let who = format!(
            "node {} {:?} (pid {}, {})",
            n.id,
            n.name.as_deref().unwrap_or("?"),
            n.pid.map_or_else(|| "?".into(), |p| p.to_string()),
            n.executable.as_deref().unwrap_or("?")
        );
        match n.liveness {
            NodeLiveness::Alive => return Verdict::Live(format!("{who} is alive")),
            NodeLiveness::Inaccessible => {
                return Verdict::Unknown(format!("{who} cannot be inspected"))
            }
            NodeLiveness::Undefined if n.pid.is_some_and(pid_alive) => {
                return Verdict::Unknown(format!("{who} is undefined and its pid is running"))
            }
            NodeLiveness::Undefined | NodeLiveness::Dead => {}
        }
    }
    match lock {
        Some(_) => {
            let lock_age = std::fs::symlink_metadata(launcher_lock_path(run))
                .map(|m| age(&m, now))
                .unwrap_or(Duration::MAX);
            if lock_age < LOCK_GRACE {
                return Verdict::Starting(format!(
                    "its launcher lock is {:.1} s old and not yet taken",
                    lock_age.as_secs_f64()
                ));
            }
        }
        None => {
            if let Some(pid) = pid_of_default_id(run.as_str()).filter(|p| pid_alive(*p)) {
                return Verdict::Live(format!(
                    "it has no launcher lock and pid {pid}, named by its id, is running"
                ));
            }
            if newest < STARTING_GRACE {
                return Verdict::Starting(format!(
                    "it has no launcher lock and its newest file is {:.1} s old",
                    newest.as_secs_f64()
                ));
            }
        }
    }
    Verdict::Dead
}

/// Every run with files in `/dev/shm` or under iceoryx2's root directory, with its verdict.
/// Sorted by run id.
pub fn leftover_runs() -> Result<Vec<RunOnDisk>, IpcError> {
    let config = run_config(&RunId::new("scan")?)?;
    let root = PathBuf::from(config.global.root_path().to_string());
    let mut by_id = BTreeMap::new();
    collect_runs(Path::new(SHM_DIR), false, &mut by_id);
    collect_runs(&root, true, &mut by_id);
    let mut out = Vec::new();
    for (id, mut files) in by_id {
        // Names this code never makes (a `.` or another character in the id) are not a run.
        let Ok(run) = RunId::new(&id) else { continue };
        files.sort();
        let verdict = verdict(&run, &files);
        out.push(RunOnDisk {
            run,
            files,
            verdict,
        });
    }
    Ok(out)
}

/// One run as [`remove_dead_runs`] found and treated it.
#[derive(Debug)]
pub struct Cleaned {
    /// The run, its files and verdict (before any removal).
    pub found: RunOnDisk,
    /// What the removal did: None when the run was kept (or on a dry run).
    pub removal: Option<Result<RemovalReport, IpcError>>,
}

/// Removes the files of every dead run of this user ([`leftover_runs`], [`Verdict::Dead`];
/// `skip` is left alone whatever its state, e.g. the run the caller is about to start). With
/// `dry_run` nothing is removed.
pub fn remove_dead_runs(dry_run: bool, skip: Option<&RunId>) -> Result<Vec<Cleaned>, IpcError> {
    let mut out = Vec::new();
    for found in leftover_runs()? {
        if Some(&found.run) == skip {
            continue;
        }
        // The launcher lock goes with the run's files (it has the prefix).
        let removal =
            (found.verdict.is_dead() && !dry_run).then(|| remove_run_resources(&found.run));
        out.push(Cleaned { found, removal });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_ids_name_their_pid_and_others_do_not() {
        assert_eq!(pid_of_default_id("rp1234t99c0"), Some(1234));
        assert_eq!(pid_of_default_id("benchp77t1c12"), Some(77));
        assert_eq!(pid_of_default_id("lockstepp5t1c2"), Some(5));
        assert_eq!(pid_of_default_id("h10b3"), None);
        assert_eq!(pid_of_default_id("rp12t3"), None);
        assert_eq!(pid_of_default_id("rpxt1c1"), None);
    }
}
