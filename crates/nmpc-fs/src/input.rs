//! Reading an input file that must be a regular file.

use std::fs::File;
use std::io::Read;
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::walk::fstat;

/// Why an input file could not be read.
#[derive(Debug, Error)]
pub enum InputError {
    /// It could not be opened or read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// It is a FIFO, a device, a socket or a directory: refused before reading (a FIFO
    /// would block for ever, a device need not end).
    #[error("{path}: not a regular file (a {kind}): refused")]
    NotRegular {
        /// The file.
        path: PathBuf,
        /// What it is.
        kind: &'static str,
    },
    /// It is larger than the cap: refused after reading that much.
    #[error("{path}: larger than {limit} bytes, the limit for this file: refused")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// The cap, bytes.
        limit: u64,
    },
}

fn kind(mode: u32) -> &'static str {
    match mode & libc::S_IFMT {
        libc::S_IFIFO => "FIFO",
        libc::S_IFCHR => "character device",
        libc::S_IFBLK => "block device",
        libc::S_IFSOCK => "socket",
        libc::S_IFDIR => "directory",
        libc::S_IFLNK => "link",
        _ => "special file",
    }
}

/// Opens `path` for reading once it is known to be a regular file: opened without blocking
/// (a FIFO with no writer would hold `open` for ever), then checked on the open descriptor,
/// so that what was checked is what is read.
pub fn open_regular(path: &Path) -> Result<File, InputError> {
    let io = |source| InputError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io)?;
    let st = fstat(file.as_raw_fd()).map_err(io)?;
    if st.st_mode & libc::S_IFMT != libc::S_IFREG {
        return Err(InputError::NotRegular {
            path: path.to_path_buf(),
            kind: kind(st.st_mode),
        });
    }
    Ok(file)
}

/// Reads the regular file `path` whole, at most `limit` bytes ([`InputError::TooLarge`]
/// beyond).
pub fn read_regular(path: &Path, limit: u64) -> Result<Vec<u8>, InputError> {
    let file = open_regular(path)?;
    let mut bytes = Vec::new();
    file.take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|source| InputError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    if bytes.len() as u64 > limit {
        return Err(InputError::TooLarge {
            path: path.to_path_buf(),
            limit,
        });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fifo_a_device_and_a_directory_are_refused_without_blocking() {
        let t = tempfile::tempdir().unwrap();
        let fifo = t.path().join("fifo");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        for (p, k) in [
            (fifo.as_path(), "FIFO"),
            (Path::new("/dev/zero"), "character device"),
            (t.path(), "directory"),
        ] {
            match read_regular(p, 10) {
                Err(InputError::NotRegular { kind, .. }) => assert_eq!(kind, k),
                other => panic!("{}: {other:?}", p.display()),
            }
        }
        let f = t.path().join("f");
        std::fs::write(&f, "12345").unwrap();
        assert_eq!(read_regular(&f, 5).unwrap(), b"12345");
        assert!(matches!(
            read_regular(&f, 4),
            Err(InputError::TooLarge { limit: 4, .. })
        ));
    }
}
