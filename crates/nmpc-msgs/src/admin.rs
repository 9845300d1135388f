//! Housekeeping for the launcher and the monitor (never call these from a real-time loop):
//! list a run's nodes, clean up after killed processes, and remove everything a run left in
//! shared memory and on disk.

use std::path::{Path, PathBuf};

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;

use crate::error::IpcError;
use crate::topics::RunId;
use crate::topics::{run_config, Svc};

/// Where POSIX shared memory objects live on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// Liveness of a node as iceoryx2 sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeLiveness {
    /// Its process is running.
    Alive,
    /// Its process died without cleaning up; its resources are stale.
    Dead,
    /// No permission to tell.
    Inaccessible,
    /// Inconsistent node files.
    Undefined,
}

/// One node of a run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// iceoryx2's unique node id (hex).
    pub id: String,
    /// Liveness.
    pub liveness: NodeLiveness,
    /// Node name, when readable.
    pub name: Option<String>,
    /// Process id, when readable.
    pub pid: Option<i32>,
    /// Executable name, when readable.
    pub executable: Option<String>,
}

fn info_of(view: &impl NodeView, liveness: NodeLiveness) -> NodeInfo {
    let details = view.details().as_ref();
    NodeInfo {
        id: view.id().to_string(),
        liveness,
        name: details.map(|d| d.name().as_str().to_owned()),
        pid: details.map(|d| d.process_id().value()),
        executable: details.map(|d| d.executable().to_string()),
    }
}

/// Lists the nodes of `run` (all processes that created a node with its prefix and have not
/// been cleaned up).
pub fn list_nodes(run: &RunId) -> Result<Vec<NodeInfo>, IpcError> {
    let config = run_config(run)?;
    let mut out = Vec::new();
    Node::<Svc>::list(&config, |state| {
        out.push(match &state {
            NodeState::Alive(v) => info_of(v, NodeLiveness::Alive),
            NodeState::Dead(v) => info_of(v, NodeLiveness::Dead),
            NodeState::Inaccessible(id) => NodeInfo {
                id: id.to_string(),
                liveness: NodeLiveness::Inaccessible,
                name: None,
                pid: id.pid::<Svc>().ok().map(|p| p.value()),
                executable: None,
            },
            NodeState::Undefined(id) => NodeInfo {
                id: id.to_string(),
                liveness: NodeLiveness::Undefined,
                name: None,
                pid: id.pid::<Svc>().ok().map(|p| p.value()),
                executable: None,
            },
        });
        CallbackProgression::Continue
    })
    .map_err(IpcError::NodeList)?;
    Ok(out)
}

/// Result of [`cleanup_dead_nodes`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes whose stale resources were removed.
    pub cleaned: Vec<NodeInfo>,
    /// Dead nodes that could not be cleaned, with the reason.
    pub failed: Vec<(NodeInfo, String)>,
    /// Nodes still alive (untouched).
    pub alive: usize,
}

/// Removes the stale resources of every dead node of `run` (processes that were killed):
/// their ports are removed from the services, and services nobody uses any more are deleted.
/// Listeners of a dead publisher's event service receive
/// [`EVENT_PUBLISHER_DEAD`](crate::EVENT_PUBLISHER_DEAD).
///
/// Takes 0.4-34 ms per dead node on this machine: launcher/monitor only.
pub fn cleanup_dead_nodes(run: &RunId) -> Result<CleanupReport, IpcError> {
    let config = run_config(run)?;
    let mut dead = Vec::new();
    let mut report = CleanupReport::default();
    Node::<Svc>::list(&config, |state| {
        match state {
            NodeState::Dead(v) => dead.push(v),
            NodeState::Alive(_) => report.alive += 1,
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(IpcError::NodeList)?;
    for view in dead {
        let info = info_of(&view, NodeLiveness::Dead);
        match view.blocking_remove_stale_resources(core::time::Duration::from_secs(1)) {
            Ok(()) => report.cleaned.push(info),
            Err(e) => report.failed.push((info, format!("{e:?}"))),
        }
    }
    Ok(report)
}

/// Walks `dir` (and, with `recurse`, its subdirectories), offering every entry's name and
/// path to `claim`; an entry that `claim` does not take (returns false) and is a directory is
/// walked in turn when `recurse` is set. The one directory walk of the run files' finders.
pub(crate) fn walk_claiming(
    dir: &Path,
    recurse: bool,
    claim: &mut impl FnMut(&str, PathBuf) -> bool,
) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if !claim(&entry.file_name().to_string_lossy(), path.clone()) && recurse && is_dir {
            walk_claiming(&path, true, claim);
        }
    }
}

fn collect_prefixed(dir: &Path, prefix: &str, recurse: bool, out: &mut Vec<PathBuf>) {
    walk_claiming(dir, recurse, &mut |name, path| {
        let ours = name.starts_with(prefix);
        if ours {
            out.push(path);
        }
        ours
    });
}

/// Every file of `run` in `/dev/shm` and under iceoryx2's root directory (`/tmp/iceoryx2/`):
/// shared memory segments, event sockets, static service files and node files, i.e. every
/// entry whose name starts with the run's prefix. Sorted.
pub fn run_files(run: &RunId) -> Result<Vec<PathBuf>, IpcError> {
    let config = run_config(run)?;
    let prefix = run.prefix();
    let mut out = Vec::new();
    collect_prefixed(Path::new(SHM_DIR), &prefix, false, &mut out);
    let root = PathBuf::from(config.global.root_path().to_string());
    collect_prefixed(&root, &prefix, true, &mut out);
    out.sort();
    Ok(out)
}

/// Result of [`remove_run_resources`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RemovalReport {
    /// Dead nodes cleaned through iceoryx2 first.
    pub dead_nodes_cleaned: usize,
    /// Files removed by the final sweep (left over after iceoryx2's own cleanup).
    pub removed: Vec<PathBuf>,
    /// Empty node directories removed by the sweep.
    pub removed_dirs: Vec<PathBuf>,
}

/// Removes everything `run` left behind, for the launcher at the very end of a run.
///
/// Refuses with [`IpcError::RunStillAlive`] while any node of the run is alive. Otherwise it
/// first lets iceoryx2 clean up the dead nodes ([`cleanup_dead_nodes`]), then deletes every
/// remaining file of [`run_files`] and the node directories that became empty. Only the run's
/// own prefix is touched (see [`RunId`] for why prefixes cannot overlap).
pub fn remove_run_resources(run: &RunId) -> Result<RemovalReport, IpcError> {
    let nodes = list_nodes(run)?;
    let alive = nodes
        .iter()
        .filter(|n| n.liveness == NodeLiveness::Alive)
        .count();
    if alive > 0 {
        return Err(IpcError::RunStillAlive {
            run: run.to_string(),
            alive,
        });
    }
    let cleanup = cleanup_dead_nodes(run)?;
    let mut report = RemovalReport {
        dead_nodes_cleaned: cleanup.cleaned.len(),
        ..RemovalReport::default()
    };
    let mut parents = Vec::new();
    for path in run_files(run)? {
        let is_dir = std::fs::symlink_metadata(&path)
            .map(|m| m.is_dir())
            .unwrap_or(false);
        let res = if is_dir {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match res {
            Ok(()) => {
                if let Some(p) = path.parent() {
                    parents.push(p.to_path_buf());
                }
                report.removed.push(path);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => {
                return Err(IpcError::Io {
                    op: "remove",
                    path,
                    source,
                })
            }
        }
    }
    // Node directories (`<root>/nodes/<node id>/`) are not prefixed themselves; remove the ones
    // our sweep emptied. `remove_dir` only succeeds on empty directories, so nothing of another
    // run can go.
    let config = run_config(run)?;
    let node_dir = PathBuf::from(config.global.node_dir().to_string());
    parents.sort();
    parents.dedup();
    for dir in parents {
        if dir.starts_with(&node_dir) && dir != node_dir && std::fs::remove_dir(&dir).is_ok() {
            report.removed_dirs.push(dir);
        }
    }
    Ok(report)
}

/// Calls [`remove_run_resources`] when dropped (errors are logged with `tracing`, not raised).
///
/// Declare it **before** the run's nodes so that it is dropped after them:
/// ```no_run
/// # fn main() -> Result<(), nmpc_msgs::IpcError> {
/// let run = nmpc_msgs::RunId::new("demo")?;
/// let _cleanup = nmpc_msgs::RemoveOnDrop::new(run.clone());
/// let node = nmpc_msgs::create_node(&run, "launcher")?;
/// // ... run ...
/// # Ok(()) }
/// ```
#[derive(Debug)]
pub struct RemoveOnDrop {
    run: RunId,
}

impl RemoveOnDrop {
    /// Guards `run`.
    pub fn new(run: RunId) -> Self {
        Self { run }
    }

    /// The guarded run.
    pub fn run(&self) -> &RunId {
        &self.run
    }
}

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        if let Err(e) = remove_run_resources(&self.run) {
            tracing::warn!("removing resources of run {} failed: {e}", self.run);
        }
    }
}
