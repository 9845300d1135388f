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

/// Every entry of `run`'s prefix in `/dev/shm` and under iceoryx2's root, whoever owns it.
fn prefixed(run: &RunId) -> Result<Vec<crate::sweep::Found>, IpcError> {
    let config = run_config(run)?;
    let prefix = run.prefix();
    let root = PathBuf::from(config.global.root_path().to_string());
    let mut out = Vec::new();
    for (dir, recurse) in [(Path::new(SHM_DIR), false), (root.as_path(), true)] {
        let found =
            crate::sweep::find_prefixed(dir, &prefix, recurse).map_err(|source| IpcError::Io {
                op: "list",
                path: dir.to_path_buf(),
                source,
            })?;
        out.extend(found);
    }
    out.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(out)
}

/// Every file of `run` in `/dev/shm` and under iceoryx2's root directory (`/tmp/iceoryx2/`):
/// shared memory segments, event sockets, static service files and node files, i.e. every
/// entry whose name starts with the run's prefix **and that this (effective) user owns**.
/// Sorted. An entry of another user with the prefix is not the run's (anybody can make one in
/// `/dev/shm`): [`foreign_run_files`] lists those.
pub fn run_files(run: &RunId) -> Result<Vec<PathBuf>, IpcError> {
    let me = crate::sweep::euid();
    Ok(prefixed(run)?
        .into_iter()
        .filter(|f| f.uid == me)
        .map(|f| f.path)
        .collect())
}

/// The entries with `run`'s prefix that another user owns (path, owner): not the run's, never
/// removed by a cleanup of it. Sorted.
pub fn foreign_run_files(run: &RunId) -> Result<Vec<(PathBuf, u32)>, IpcError> {
    let me = crate::sweep::euid();
    Ok(prefixed(run)?
        .into_iter()
        .filter(|f| f.uid != me)
        .map(|f| (f.path, f.uid))
        .collect())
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
    /// Entries with the run's prefix that another user owns, left alone: path and owner.
    pub skipped: Vec<(PathBuf, u32)>,
}

/// Removes everything `run` left behind, for the launcher at the very end of a run.
///
/// Refuses with [`IpcError::RunStillAlive`] while any node of the run is alive. Otherwise it
/// first lets iceoryx2 clean up the dead nodes ([`cleanup_dead_nodes`]), then deletes every
/// remaining file of [`run_files`] and the node directories that became empty. Only the run's
/// own prefix is touched (see [`RunId`] for why prefixes cannot overlap), and of it only what
/// this user owns, judged and removed under directory handles without following links
/// (`fstatat(AT_SYMLINK_NOFOLLOW)`, `unlinkat`): another user's file with the prefix is
/// listed in [`RemovalReport::skipped`] and left, even when this process is root.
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
    let config = run_config(run)?;
    let root = PathBuf::from(config.global.root_path().to_string());
    // Node directories (`<root>/nodes/<node id>/`) are not prefixed themselves: the ones the
    // sweep emptied go too.
    let node_dir = PathBuf::from(config.global.node_dir().to_string());
    let prefix = run.prefix();
    let me = crate::sweep::euid();
    for (dir, recurse) in [(Path::new(SHM_DIR), false), (root.as_path(), true)] {
        let swept = crate::sweep::sweep(dir, &prefix, recurse, me, Some(&node_dir)).map_err(
            |(path, source)| IpcError::Io {
                op: "remove",
                path,
                source,
            },
        )?;
        report.removed.extend(swept.removed);
        report.removed_dirs.extend(swept.removed_dirs);
        report.skipped.extend(swept.skipped);
    }
    report.removed.sort();
    report.skipped.sort();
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
        match remove_run_resources(&self.run) {
            Ok(r) => {
                for (path, uid) in &r.skipped {
                    tracing::warn!(
                        "run {}: skipped {}: not ours (uid {uid}), left alone",
                        self.run,
                        path.display()
                    );
                }
            }
            Err(e) => tracing::warn!("removing resources of run {} failed: {e}", self.run),
        }
    }
}
