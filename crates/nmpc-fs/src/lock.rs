//! One run at a time in an output directory.

use std::ffi::OsStr;
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::walk::{fstat, openat};

/// The lock file's name in an output directory.
pub const LOCK_FILE: &str = ".nmpc.lock";

/// Why an output directory's lock could not be taken.
#[derive(Debug, Error)]
pub enum LockError {
    /// Another run holds it (bad input: choose another `--out`).
    #[error("{dir} is in use by another run ({holder}): choose another output directory, or wait for it to end")]
    Held {
        /// The directory.
        dir: PathBuf,
        /// What the holder wrote into the lock.
        holder: String,
    },
    /// The lock file is not this user's regular file.
    #[error("{path}: not this user's lock file (owned by {owner}): refused")]
    Foreign {
        /// The lock file.
        path: PathBuf,
        /// Its owner.
        owner: String,
    },
    /// A system call failed.
    #[error("{op} {path}: {source}")]
    Io {
        /// The lock file.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

/// An exclusive `flock` on `DIR/.nmpc.lock`, held for a run's life. It is not inherited by
/// the run's children (close-on-exec) and ends with the process, even on SIGKILL, so a
/// lock nobody holds is free however its holder ended; the file itself stays.
#[derive(Debug)]
pub struct DirLock {
    _file: File,
    path: PathBuf,
}

impl DirLock {
    pub(crate) fn acquire(dir: &OwnedFd, dir_path: &Path, holder: &str) -> Result<Self, LockError> {
        let path = dir_path.join(LOCK_FILE);
        let io = |op, source| LockError::Io {
            path: path.clone(),
            op,
            source,
        };
        let fd = openat(
            dir.as_raw_fd(),
            OsStr::new(LOCK_FILE),
            libc::O_RDWR | libc::O_CREAT | libc::O_NOFOLLOW | libc::O_NONBLOCK,
            0o600,
        )
        .map_err(|e| io("opening", e))?;
        let st = fstat(fd.as_raw_fd()).map_err(|e| io("checking", e))?;
        if st.st_uid != crate::euid() || st.st_mode & libc::S_IFMT != libc::S_IFREG {
            return Err(LockError::Foreign {
                path,
                owner: crate::describe_uid(st.st_uid),
            });
        }
        let mut file = File::from(fd);
        // SAFETY: flock on a descriptor we hold.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(io("locking", e));
            }
            let mut text = String::new();
            let _ = (&file).take(4096).read_to_string(&mut text);
            let holder = match text.trim() {
                "" => "a process that has not said who it is yet".to_string(),
                t => t.to_string(),
            };
            return Err(LockError::Held {
                dir: dir_path.to_path_buf(),
                holder,
            });
        }
        file.set_len(0).map_err(|e| io("writing", e))?;
        file.rewind().map_err(|e| io("writing", e))?;
        writeln!(file, "{holder}").map_err(|e| io("writing", e))?;
        Ok(Self { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use crate::{LockError, OutDir, Share};

    #[test]
    fn a_second_holder_is_refused_naming_the_first_until_it_lets_go() {
        let t = tempfile::tempdir().unwrap();
        let out = OutDir::create(t.path(), Share::Private).unwrap();
        let first = out.lock("launch run (pid 1, run r1)").unwrap();
        let again = OutDir::open(t.path()).unwrap();
        match again.lock("launch simulate (pid 2)") {
            Err(LockError::Held { holder, .. }) => assert_eq!(holder, "launch run (pid 1, run r1)"),
            other => panic!("{other:?}"),
        }
        drop(first);
        let second = again.lock("launch simulate (pid 2)").unwrap();
        let text = std::fs::read_to_string(second.path()).unwrap();
        assert_eq!(text, "launch simulate (pid 2)\n");
    }
}
