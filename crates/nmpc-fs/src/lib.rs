//! Files a run can trust (never called from a real-time loop).
//!
//! The trust model: a run trusts its own effective user and root, nobody else. So
//! - an output directory is opened only by a path that nobody else can redirect, and must be
//!   this user's and writable by nobody else ([`OutDir`], [`walk`]); directories a run
//!   creates are 0700 (02750 to share with a group);
//! - every output is created without following a link and without reusing a file
//!   (`O_CREAT | O_EXCL | O_NOFOLLOW`, under the checked directory's handle), 0600 (0640 in a
//!   shared directory), written under a temporary name and renamed into place;
//! - one run at a time writes into an output directory ([`DirLock`]);
//! - an input (a scenario, a fault plan, a record, a placement) must be a regular file, which
//!   is checked on the open file before a byte is read ([`read_regular`]): a FIFO would block
//!   the reader for ever, a device has no end.

mod ids;
mod input;
mod lock;
mod outdir;
pub mod walk;

use std::path::{Path, PathBuf};

use thiserror::Error;

pub use ids::{describe_uid, euid, group_id, home_of, may_use_group, user_name};
pub use input::{open_regular, read_regular, InputError};
pub use lock::{DirLock, LockError};
pub use outdir::{append_file, create_file, ensure_dir, write_file, OutDir, Share};
pub use walk::{open_trusted_dir, Missing, Owner};

/// Why a directory could not be used.
#[derive(Debug, Error)]
pub enum DirError {
    /// Someone other than this user (or root) could change what the path leads to, or the
    /// directory is another user's: refused (bad input).
    #[error("{path}: {why}: refused")]
    Unsafe {
        /// The component at fault.
        path: PathBuf,
        /// Who could change it, or what is wrong with it.
        why: String,
    },
    /// A component of the path is not a directory.
    #[error("{path}: not a directory")]
    NotADirectory {
        /// The component at fault.
        path: PathBuf,
    },
    /// A system call failed.
    #[error("{op} {path}: {source}")]
    Io {
        /// The component at fault.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

impl DirError {
    pub(crate) fn io(path: &Path, op: &'static str, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            op,
            source,
        }
    }

    pub(crate) fn unsafe_path(path: &Path, why: String) -> Self {
        Self::Unsafe {
            path: path.to_path_buf(),
            why,
        }
    }

    /// True when the failure is the machine's, not the caller's input: out of file
    /// descriptors, of memory or of disk space, or an I/O error (exit 3, not 2).
    pub fn is_infrastructure(&self) -> bool {
        match self {
            Self::Io { source, .. } => is_infrastructure(source),
            _ => false,
        }
    }
}

/// True for the OS errors that are the machine's, not the input's: out of descriptors
/// (`EMFILE`, `ENFILE`), of memory, of disk space or quota, or an I/O error.
pub fn is_infrastructure(e: &std::io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::EMFILE | libc::ENFILE | libc::ENOMEM | libc::ENOSPC | libc::EDQUOT | libc::EIO)
    )
}
