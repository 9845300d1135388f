//! Loading the scenario a command names, and claiming its output directory.
//!
//! An output directory is checked ([`nmpc_fs::OutDir`]: this user's, writable by nobody else,
//! reached through nothing another user controls), locked for the run's life (a second run
//! into it is refused naming the first), and cleared of an earlier run's outputs. The default
//! is unique per run, `runs/<scenario>/<mode>/<run id>/`, with `runs/<scenario>/<mode>/latest`
//! pointing at the newest.

use std::path::{Path, PathBuf};

use nmpc_core::Scenario;
use nmpc_fs::{DirLock, OutDir, Share};
use tracing::warn;

use crate::args::ScenarioArgs;

/// Loads and validates the scenario (with any `--duration` override), warning about what
/// the run will do other than asked ([`Scenario::notes`]: a duration rounded to whole
/// periods, a disturbance or a bounds window past the run's end).
pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario, nmpc_urdf::loop_scenario::LoadError> {
    let s = nmpc_urdf::loop_scenario::load(&args.scenario, args.urdf.as_deref())?;
    let s = match args.duration {
        Some(d) => s.with_duration(d)?,
        None => s,
    };
    for n in &s.notes {
        warn!("{}: {n}", s.source);
    }
    Ok(s)
}

/// Why an output directory could not be claimed.
#[derive(Debug, thiserror::Error)]
pub enum OutDirError {
    /// The directory is unsafe, not a directory, not writable, or could not be created.
    #[error("output directory: {0}")]
    Dir(#[from] nmpc_fs::DirError),
    /// Another run holds it, or its lock is not this user's.
    #[error("output directory: {0}")]
    Lock(#[from] nmpc_fs::LockError),
    /// `--share-with` names no group, or one this user is not in.
    #[error("--share-with {0:?}: {1}")]
    Share(String, &'static str),
    /// An earlier run's output could not be removed.
    #[error("output directory: removing an earlier run's {path}: {source}")]
    Clear {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl OutDirError {
    /// 3 when the machine failed (out of descriptors, of disk), else 2: the caller's input.
    pub fn exit_code(&self) -> u8 {
        let infra = match self {
            Self::Dir(e) => e.is_infrastructure(),
            Self::Lock(nmpc_fs::LockError::Io { source, .. }) => nmpc_fs::is_infrastructure(source),
            Self::Clear { source, .. } => nmpc_fs::is_infrastructure(source),
            Self::Lock(_) | Self::Share(..) => false,
        };
        if infra {
            nmpc_node::EXIT_IO
        } else {
            nmpc_node::EXIT_USAGE
        }
    }
}

/// An output directory claimed for one run: checked, locked until this is dropped.
#[derive(Debug)]
pub struct RunDir {
    out: OutDir,
    _lock: DirLock,
}

impl RunDir {
    /// Creates (0700, or 02750 shared with a group) and checks `path`, takes its lock for
    /// `holder` (what a second run is told), and removes an earlier run's outputs.
    pub fn claim(path: &Path, share: Share, holder: &str) -> Result<Self, OutDirError> {
        let out = nmpc_node::outputs::create_writable_dir(path, share)?;
        let lock = out.lock(holder)?;
        nmpc_node::outputs::clear_previous(&out)
            .map_err(|(path, source)| OutDirError::Clear { path, source })?;
        Ok(Self { out, _lock: lock })
    }

    /// The directory's path.
    pub fn path(&self) -> &Path {
        self.out.path()
    }
}

/// The group of `--share-with`, checked: it exists and this user may give files to it.
pub fn share_of(group: Option<&str>) -> Result<Share, OutDirError> {
    let Some(name) = group else {
        return Ok(Share::Private);
    };
    let gid = nmpc_fs::group_id(name)
        .ok_or_else(|| OutDirError::Share(name.to_string(), "no such group"))?;
    if !nmpc_fs::may_use_group(gid) {
        return Err(OutDirError::Share(
            name.to_string(),
            "this user is not a member of that group",
        ));
    }
    Ok(Share::Group(gid))
}

/// What a second run into a claimed directory is told:
/// `launch run (pid 123, run r1, since 2026-12-24T14:58:27Z)`.
pub fn holder(command: &str, run: &str) -> String {
    format!(
        "launch {command} (pid {}, run {run}, since {})",
        std::process::id(),
        crate::runs::utc(crate::runs::unix_ms())
    )
}

/// Claims the output directory of a command: `--out`, or `base/<id>/` with `base/latest`
/// pointing at it.
pub fn claim_out(
    out: Option<&Path>,
    base: &Path,
    id: &str,
    share: Share,
    holder: &str,
) -> Result<RunDir, OutDirError> {
    match out {
        Some(dir) => RunDir::claim(dir, share, holder),
        None => {
            let dir = RunDir::claim(&base.join(id), share, holder)?;
            let parent = OutDir::open(base)?;
            if let Err(e) = parent.link("latest", id) {
                warn!(
                    "cannot point {} at {id}: {e}",
                    base.join("latest").display()
                );
            }
            Ok(dir)
        }
    }
}

/// Claims the output directory of a scenario's run: `--out`, or
/// `runs/<scenario>/<mode>/<id>/` (and its `latest`).
pub fn out_dir(
    args: &ScenarioArgs,
    scenario: &Scenario,
    mode: &str,
    id: &str,
) -> Result<RunDir, OutDirError> {
    let share = share_of(args.share_with.as_deref())?;
    let base = Path::new("runs").join(&scenario.file.name).join(mode);
    let command = if mode == "simulate" {
        "simulate"
    } else {
        "run"
    };
    claim_out(args.out.as_deref(), &base, id, share, &holder(command, id))
}

/// Refuses a run whose trajectory would not fit on the output filesystem.
pub fn check_disk(scenario: &Scenario, dir: &Path) -> Result<(), nmpc_node::limits::LimitError> {
    nmpc_node::limits::trajectory_disk(
        scenario.ticks,
        scenario.h,
        dir,
        nmpc_node::limits::free_bytes(dir),
    )
}
