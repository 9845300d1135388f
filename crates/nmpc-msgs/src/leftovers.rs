//! What dead runs left behind in `/dev/shm` and under iceoryx2's root directory: finding it
//! ([`leftover_runs`]) and removing it ([`remove_dead_runs`]), for the launcher's start and
//! `launch clean` (never from a real-time loop: listing a run's nodes costs milliseconds).
//!
//! A run is recognised by its prefix (`nmpc_<id>.`, see [`RunId`]). Its files are removed
//! only when everything that could still use them is gone: no launcher holds its
//! [`RunLock`](crate::RunLock), none of its iceoryx2 nodes is alive (a probe or an `iox2`
//! subscriber attached to it counts), and, for a run without a lock file (older code, or
//! processes started without the launcher), the pid its id names (`<tag>p<pid>t<ns>c<n>`) is
//! not running and its newest file is more than [`STARTING_GRACE`] old.
//!
//! Only this user's files are the run's. `/dev/shm` is writable by everybody, so another user
//! can make a file with any run's prefix: such a file is listed apart
//! ([`RunOnDisk::foreign`]), never removed, and has no say in the verdict (issue 29, case 7:
//! one `touch /dev/shm/nmpc_<id>.x` by another user used to keep a dead run's files for
//! good). A launcher lock of another user is no lock of the run either.

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use crate::admin::{list_nodes, remove_run_resources, NodeLiveness, RemovalReport, SHM_DIR};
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
    /// Nothing of it is this user's (every file with its prefix is another user's, the first
    /// one named): left alone.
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
    /// Its files and directories: those this user owns (sorted).
    pub files: Vec<PathBuf>,
    /// Entries with its prefix that another user owns (path, owner; sorted): not the run's,
    /// never removed, no part of the verdict.
    pub foreign: Vec<(PathBuf, u32)>,
    /// Whether its files may go.
    pub verdict: Verdict,
}

/// Every entry named `nmpc_<id>.*` under `dir`, grouped by id, with its owner (judged without
/// following links).
fn collect_runs(
    dir: &Path,
    recurse: bool,
    out: &mut BTreeMap<String, Vec<(PathBuf, u32)>>,
) -> Result<(), IpcError> {
    let found =
        crate::sweep::find_prefixed(dir, RUN_PREFIX, recurse).map_err(|source| IpcError::Io {
            op: "list",
            path: dir.to_path_buf(),
            source,
        })?;
    for f in found {
        let name = f
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let id = name
            .strip_prefix(RUN_PREFIX)
            .and_then(|rest| rest.split_once('.'))
            .map(|(id, _)| id);
        if let Some(id) = id {
            out.entry(id.to_owned()).or_default().push((f.path, f.uid));
        }
    }
    Ok(())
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

/// Whether the run whose files (this user's) are `files` may go; `foreign` are the entries of
/// other users with its prefix, which only matter to say that nothing is ours.
fn verdict(run: &RunId, files: &[PathBuf], foreign: &[(PathBuf, u32)]) -> Verdict {
    if files.is_empty() {
        if let Some((path, uid)) = foreign.first() {
            return Verdict::NotOurs {
                uid: *uid,
                path: path.clone(),
            };
        }
    }
    let now = SystemTime::now();
    let newest = files
        .iter()
        .filter_map(|f| std::fs::symlink_metadata(f).ok())
        .map(|m| age(&m, now))
        .min()
        .unwrap_or(Duration::MAX);
    let lock_path = launcher_lock_path(run);
    // Another user's file in the lock's place is no lock of ours (whoever holds it).
    let lock = if foreign.iter().any(|(p, _)| *p == lock_path) {
        Ok(None)
    } else {
        launcher_lock_held(run)
    };
    let lock = match lock {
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
    collect_runs(Path::new(SHM_DIR), false, &mut by_id)?;
    collect_runs(&root, true, &mut by_id)?;
    let me = crate::sweep::euid();
    let mut out = Vec::new();
    for (id, entries) in by_id {
        // Names this code never makes (a `.` or another character in the id) are not a run.
        let Ok(run) = RunId::new(&id) else { continue };
        let (mine, others): (Vec<_>, Vec<_>) = entries.into_iter().partition(|(_, u)| *u == me);
        let mut files: Vec<PathBuf> = mine.into_iter().map(|(p, _)| p).collect();
        files.sort();
        let mut foreign = others;
        foreign.sort();
        let verdict = verdict(&run, &files, &foreign);
        out.push(RunOnDisk {
            run,
            files,
            foreign,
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
/// `dry_run` nothing is removed. Other users' files with a run's prefix stay
/// ([`RunOnDisk::foreign`], [`RemovalReport::skipped`]).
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

/// For a process that joined a run without owning it (a tunnel, a viewer) and is leaving:
/// removes the run's files (this user's, [`remove_run_resources`]) when nothing uses the run
/// any more; `None` when something does (a launcher holds its lock, or took it less than
/// [`LOCK_GRACE`] ago, or a node of it is alive): then they are that run's to remove.
///
/// Call it after this process's own node is gone.
pub fn remove_if_unused(run: &RunId) -> Result<Option<RemovalReport>, IpcError> {
    match launcher_lock_held(run)? {
        Some(true) => return Ok(None),
        Some(false) => {
            let young = std::fs::symlink_metadata(launcher_lock_path(run))
                .is_ok_and(|m| age(&m, SystemTime::now()) < LOCK_GRACE);
            if young {
                return Ok(None);
            }
        }
        None => {}
    }
    match remove_run_resources(run) {
        Ok(r) => Ok(Some(r)),
        Err(IpcError::RunStillAlive { .. }) => Ok(None),
        Err(e) => Err(e),
    }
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
