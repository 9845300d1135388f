//! Keeping a run's files to its own user (never call these from a real-time loop).
//!
//! The trust model: a run trusts the processes of its own effective user, and nobody else.
//! iceoryx2 0.10 keeps every file of a run private to its creator (0600 files, 0750
//! directories), except one: the *node id source*, the global management segment
//! `/dev/shm/<prefix><hash>_node.<version>.global_mgmt` that holds the counter every node id
//! is made from. iceoryx2 creates it world-writable (0666) on purpose, and POSIX shared memory
//! ignores `global.root-path`, so no config key can move it into a private directory. Anyone
//! who writes into it (8 bytes of 0xff are enough) makes every later node creation of the run
//! fail with `NodeCreationFailure::UnableToGenerateUniqueNodeId`, i.e. every respawn.
//!
//! So [`create_node`](crate::create_node) makes it private right after a node was created
//! ([`secure_node_id_source`]): it writes a 0600 copy beside it and renames the copy over it,
//! so a process that opened the world-writable file in the moment between iceoryx2's creation
//! and the rename holds an unlinked inode nobody uses any more. When a node creation fails on
//! the node id source, [`create_node`](crate::create_node) says why
//! ([`inspect_node_id_source`]), replaces it with a fresh private one
//! ([`replace_node_id_source`]) and tries once more; the launcher checks it before every
//! respawn. [`RunLock`] marks a run whose launcher is alive, and [`check_root_dir`] refuses an
//! iceoryx2 root directory another user could write.

use std::fmt;
use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use iceoryx2_bb_elementary::package_version::PackageVersion;

use crate::admin::SHM_DIR;
use crate::error::IpcError;
use crate::topics::run_config;
use crate::topics::RunId;

/// Length of iceoryx2 0.10's node id source: its version word (u64) and the node counter
/// (u32), padded to 16 bytes.
pub const NODE_ID_SOURCE_LEN: usize = 16;

/// The part of the node id source's file name between the run's prefix and `_node`: the
/// base64url SHA-1 of the segment's Rust type name in iceoryx2 0.10.0 (test
/// `node_id_source_is_found_and_private` checks it against a file iceoryx2 made).
const NODE_ID_SOURCE_TYPE_HASH: &str = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";

/// Suffix of the launcher's lock file (`/dev/shm/<prefix>launcher.lock`).
pub const LAUNCHER_LOCK_SUFFIX: &str = "launcher.lock";

fn euid() -> u32 {
    // SAFETY: geteuid has no failure mode and no preconditions.
    unsafe { libc::geteuid() }
}

fn io_err(op: &'static str, path: &Path, source: std::io::Error) -> IpcError {
    IpcError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// The path of the run's node id source (it may not exist yet).
pub fn node_id_source_path(run: &RunId) -> Result<PathBuf, IpcError> {
    let config = run_config(run)?;
    let v = PackageVersion::get();
    let suffix = config.global.node.global_mgmt_suffix.to_string();
    Ok(Path::new(SHM_DIR).join(format!(
        "{}{NODE_ID_SOURCE_TYPE_HASH}_node.{}_{}_{}{suffix}",
        run.prefix(),
        v.major(),
        v.minor(),
        v.patch()
    )))
}

/// What is wrong with a node id source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NodeIdSourceProblem {
    /// Not a regular file (a directory, a FIFO, a symbolic link...).
    NotAFile,
    /// Owned by another user: someone else created it (the run id was known in advance).
    ForeignOwner {
        /// Its owner.
        uid: u32,
    },
    /// Its mode lets the group or others in (iceoryx2's own 0666, not made private yet).
    OpenToOthers {
        /// Its permission bits.
        mode: u32,
    },
    /// Its content is not what iceoryx2 writes: written over.
    Corrupt {
        /// Its length.
        len: u64,
        /// The version word found (None when the file is too short to hold one).
        version: Option<u64>,
    },
}

impl fmt::Display for NodeIdSourceProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotAFile => f.write_str("not a regular file"),
            Self::ForeignOwner { uid } => write!(
                f,
                "owned by uid {uid}, not by this user ({}): another user created it",
                euid()
            ),
            Self::OpenToOthers { mode } => {
                write!(f, "open to other users (mode {mode:04o})")
            }
            Self::Corrupt { len, version } => {
                let found = version.map_or_else(|| "none".to_string(), |v| format!("{v:#018x}"));
                write!(
                    f,
                    "corrupt ({len} bytes, version word {found}, iceoryx2 writes {:#018x}): written over",
                    PackageVersion::get().to_u64()
                )
            }
        }
    }
}

/// The state of a run's node id source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NodeIdSourceState {
    /// Not there (no node of the run was created yet, or it was removed).
    Missing,
    /// Ours, 0600 or narrower, with iceoryx2's version word.
    Private,
    /// Something is wrong with it.
    Problem(NodeIdSourceProblem),
}

fn read_head(path: &Path) -> std::io::Result<Vec<u8>> {
    // O_NONBLOCK: a FIFO put in its place must not hang us (the type was checked, but it can
    // change between the check and the open).
    let mut f = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(path)?;
    let mut buf = Vec::with_capacity(NODE_ID_SOURCE_LEN);
    Read::take(&mut f, 4096).read_to_end(&mut buf)?;
    Ok(buf)
}

fn version_of(bytes: &[u8]) -> Option<u64> {
    bytes
        .get(..8)
        .map(|b| u64::from_ne_bytes(b.try_into().unwrap_or([0; 8])))
}

/// Looks at the run's node id source: owner, mode, type and version word.
pub fn inspect_node_id_source(run: &RunId) -> Result<NodeIdSourceState, IpcError> {
    let path = node_id_source_path(run)?;
    let meta = match std::fs::symlink_metadata(&path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(NodeIdSourceState::Missing)
        }
        Err(e) => return Err(io_err("stat", &path, e)),
    };
    if !meta.file_type().is_file() {
        return Ok(NodeIdSourceState::Problem(NodeIdSourceProblem::NotAFile));
    }
    if meta.uid() != euid() {
        return Ok(NodeIdSourceState::Problem(
            NodeIdSourceProblem::ForeignOwner { uid: meta.uid() },
        ));
    }
    let bytes = match read_head(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(NodeIdSourceState::Missing)
        }
        Err(e) => return Err(io_err("read", &path, e)),
    };
    let version = version_of(&bytes);
    if bytes.len() != NODE_ID_SOURCE_LEN || version != Some(PackageVersion::get().to_u64()) {
        return Ok(NodeIdSourceState::Problem(NodeIdSourceProblem::Corrupt {
            len: bytes.len() as u64,
            version,
        }));
    }
    let mode = meta.mode() & 0o7777;
    if mode & 0o077 != 0 {
        return Ok(NodeIdSourceState::Problem(
            NodeIdSourceProblem::OpenToOthers { mode },
        ));
    }
    Ok(NodeIdSourceState::Private)
}

/// Writes a fresh private (0600) node id source for `run` and renames it over the current
/// one: iceoryx2's version word and the current node counter when it can be read (0
/// otherwise; node ids also hold the pid and the time, so a counter that starts over does not
/// repeat an id). A process holding the old file open keeps an unlinked inode.
pub fn replace_node_id_source(run: &RunId) -> Result<PathBuf, IpcError> {
    let path = node_id_source_path(run)?;
    let mut content = PackageVersion::get().to_u64().to_ne_bytes().to_vec();
    content.resize(NODE_ID_SOURCE_LEN, 0);
    if let Ok(old) = read_head(&path) {
        if old.len() == NODE_ID_SOURCE_LEN {
            content[8..].copy_from_slice(&old[8..]);
        }
    }
    let tmp = Path::new(SHM_DIR).join(format!(
        "{}node_id_source.{}.tmp",
        run.prefix(),
        std::process::id()
    ));
    let open = || {
        OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&tmp)
    };
    let mut f = match open() {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            // Ours from an attempt that died half way (the name holds our pid).
            std::fs::remove_file(&tmp).map_err(|e| io_err("remove", &tmp, e))?;
            open().map_err(|e| io_err("create", &tmp, e))?
        }
        Err(e) => return Err(io_err("create", &tmp, e)),
    };
    let written = f
        .write_all(&content)
        .and_then(|()| f.set_permissions(std::fs::Permissions::from_mode(0o600)));
    drop(f);
    if let Err(e) = written.and_then(|()| std::fs::rename(&tmp, &path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_err("replace", &path, e));
    }
    Ok(path)
}

/// What [`secure_node_id_source`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Secured {
    /// It was private already.
    AlreadyPrivate,
    /// There was none.
    Missing,
    /// It had a problem and was replaced by a fresh private one.
    Replaced(NodeIdSourceProblem),
}

/// Makes the run's node id source private to this user (see the module documentation):
/// iceoryx2's world-writable file, a corrupt one or one of another user is replaced by a
/// fresh 0600 one. Fails with [`IpcError::NodeIdSource`] when it cannot be (a file another
/// user owns, and this user may not rename over it).
pub fn secure_node_id_source(run: &RunId) -> Result<Secured, IpcError> {
    match inspect_node_id_source(run)? {
        NodeIdSourceState::Private => Ok(Secured::AlreadyPrivate),
        NodeIdSourceState::Missing => Ok(Secured::Missing),
        NodeIdSourceState::Problem(problem) => match replace_node_id_source(run) {
            Ok(_) => Ok(Secured::Replaced(problem)),
            Err(e) => Err(IpcError::NodeIdSource {
                path: node_id_source_path(run)?,
                problem: problem.to_string(),
                repair: e.to_string(),
            }),
        },
    }
}

/// Refuses an iceoryx2 root directory (`/tmp/iceoryx2` and its `nodes`, `services`) that
/// another user owns, that the group or others may write, or that is reached through a link
/// or a directory another user controls (`nmpc_fs::walk`, every component checked without
/// following links it cannot trust): whoever can change it can delete or replace the run's
/// node and service files, or have this user create them where that user chooses.
/// Directories that do not exist yet are fine (iceoryx2 creates them 0750). The launcher
/// checks it at the start and again before every respawn.
pub fn check_root_dir() -> Result<(), IpcError> {
    let config = crate::topics::run_config(&RunId::new("check")?)?;
    let root = PathBuf::from(config.global.root_path().to_string());
    for dir in [root.clone(), root.join("nodes"), root.join("services")] {
        match nmpc_fs::open_trusted_dir(&dir, nmpc_fs::Owner::MeOrRoot, nmpc_fs::Missing::Fail) {
            Ok(_) => {}
            Err(nmpc_fs::DirError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound => {}
            Err(nmpc_fs::DirError::Unsafe { path, why }) => {
                return Err(IpcError::UnsafeRootDir { path, why })
            }
            Err(nmpc_fs::DirError::NotADirectory { path }) => {
                return Err(IpcError::UnsafeRootDir {
                    path,
                    why: "not a directory".into(),
                })
            }
            Err(nmpc_fs::DirError::Io { path, op, source }) => {
                return Err(IpcError::Io { op, path, source })
            }
        }
    }
    Ok(())
}

/// The path of the run's launcher lock.
pub fn launcher_lock_path(run: &RunId) -> PathBuf {
    Path::new(SHM_DIR).join(format!("{}{LAUNCHER_LOCK_SUFFIX}", run.prefix()))
}

/// Held by a run's launcher for the whole run: an exclusive `flock` on
/// `/dev/shm/<prefix>launcher.lock` (0600, holding the launcher's pid). A lock that nobody
/// holds is the mark of a dead launcher; a second launcher of the same run id is refused.
/// The lock is not inherited by the children (close-on-exec) and ends with the process, even
/// on SIGKILL.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    path: PathBuf,
}

impl RunLock {
    /// Takes the run's lock: [`IpcError::RunLocked`] when another process holds it,
    /// [`IpcError::ForeignFile`] when another user created the lock file.
    pub fn acquire(run: &RunId) -> Result<Self, IpcError> {
        let path = launcher_lock_path(run);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
            .open(&path)
            .map_err(|e| io_err("open", &path, e))?;
        let meta = file.metadata().map_err(|e| io_err("stat", &path, e))?;
        if meta.uid() != euid() || !meta.file_type().is_file() {
            return Err(IpcError::ForeignFile {
                path,
                uid: meta.uid(),
            });
        }
        // SAFETY: flock on a file descriptor we own.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                return Err(IpcError::RunLocked {
                    run: run.to_string(),
                    path,
                });
            }
            return Err(io_err("flock", &path, e));
        }
        let _ = file.set_len(0);
        let _ = writeln!(file, "{}", std::process::id());
        Ok(Self { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Whether the run's launcher lock is held: `Some(true)` held (its launcher is alive),
/// `Some(false)` there but free (its launcher died), `None` no lock file (a run of code that
/// takes none, or of a process that is not a launcher).
pub fn launcher_lock_held(run: &RunId) -> Result<Option<bool>, IpcError> {
    let path = launcher_lock_path(run);
    let file = match OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(&path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io_err("open", &path, e)),
    };
    // SAFETY: flock on a file descriptor we own; it is released when `file` closes.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        return Ok(Some(false));
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(Some(true))
    } else {
        Err(io_err("flock", &path, e))
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::MetadataExt;

    use super::*;
    use crate::{run_config, Svc};

    // A unit test, not in tests/msgs: plain `NodeBuilder::create` in a test crate would have it
    // compile iceoryx2's node creation and dead-node cleanup anew (half a minute of the build).
    #[test]
    fn a_written_over_node_id_source_is_named_and_replaced_and_the_next_node_is_created() {
        let run = RunId::unique("idbad").unwrap();
        let _cleanup = crate::RemoveOnDrop::new(run.clone());
        let first = crate::create_node(&run, "t").unwrap();
        let path = node_id_source_path(&run).unwrap();
        // The attack of issue 10: 8 bytes of 0xff over the version word.
        std::fs::write(&path, [0xffu8; 16]).unwrap();
        match inspect_node_id_source(&run).unwrap() {
            NodeIdSourceState::Problem(NodeIdSourceProblem::Corrupt { len: 16, version }) => {
                assert_eq!(version, Some(u64::MAX))
            }
            other => panic!("not seen as corrupt: {other:?}"),
        }
        // Plain iceoryx2 fails on it: this is what broke every respawn.
        let config = run_config(&run).unwrap();
        let plain = iceoryx2::prelude::NodeBuilder::new()
            .config(&config)
            .create::<Svc>();
        assert!(
            matches!(
                plain,
                Err(iceoryx2::node::NodeCreationFailure::UnableToGenerateUniqueNodeId)
            ),
            "{:?}",
            plain.err()
        );
        // create_node sees why, replaces it and succeeds.
        let second =
            crate::create_node(&run, "u").expect("a node after the node id source was replaced");
        assert_ne!(first.id(), second.id());
        assert_eq!(
            inspect_node_id_source(&run).unwrap(),
            NodeIdSourceState::Private
        );
        assert_eq!(std::fs::metadata(&path).unwrap().mode() & 0o7777, 0o600);
    }
}
