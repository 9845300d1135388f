//! Opening a directory by a path that nobody but us (and root) can redirect.
//!
//! The path is walked one component at a time from `/` with directory handles
//! (`openat(O_NOFOLLOW)`, `fstatat(AT_SYMLINK_NOFOLLOW)`), so what is checked is what is
//! opened. A component is trusted when whoever could change it is trusted:
//! - every directory on the way is owned by root or this user, and writable by nobody else
//!   unless it is sticky (`/tmp`: others may add entries but not rename or remove ours);
//! - a symbolic link on the way is followed only when root or this user owns it (on a machine
//!   with `fs.protected_symlinks=0` the kernel would follow another user's link in `/tmp`);
//! - the directory at the end is this user's (or, for [`Owner::MeOrRoot`], root's) and
//!   writable by nobody else, sticky or not.

use std::ffi::{CString, OsStr, OsString};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::ffi::OsStrExt;
use std::path::{Component, Path, PathBuf};

use crate::ids::{describe_uid, euid};
use crate::DirError;

/// Whose directory the one at the end of the path must be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Owner {
    /// This process's effective user's (an output directory).
    Me,
    /// This user's or root's (a shared directory such as iceoryx2's root).
    MeOrRoot,
}

/// What to do with directories that do not exist.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Missing {
    /// Fail with `NotFound`.
    Fail,
    /// Create them with this mode (and group, if any) as they are reached.
    Create {
        /// Permission bits of a directory created (0700, or 02750 to share with a group).
        mode: u32,
        /// The group to give a directory created.
        gid: Option<u32>,
    },
}

/// The most symbolic links followed in one walk (the kernel's own limit).
const MAX_LINKS: usize = 40;

pub(crate) fn cstr(name: &OsStr) -> CString {
    // A path component from `Path::components` or a file name never holds a NUL (the OS
    // could not have given us one); an embedded NUL maps to an invalid name that fails.
    CString::new(name.as_bytes()).unwrap_or_else(|_| CString::from(c"\u{1}invalid"))
}

pub(crate) fn last_err() -> std::io::Error {
    std::io::Error::last_os_error()
}

pub(crate) fn fstatat(dir: RawFd, name: &OsStr) -> std::io::Result<libc::stat> {
    let c = cstr(name);
    // SAFETY: a zeroed stat is a valid out-parameter; `c` is a NUL-terminated string.
    unsafe {
        let mut st: libc::stat = std::mem::zeroed();
        if libc::fstatat(dir, c.as_ptr(), &mut st, libc::AT_SYMLINK_NOFOLLOW) != 0 {
            return Err(last_err());
        }
        Ok(st)
    }
}

pub(crate) fn fstat(fd: RawFd) -> std::io::Result<libc::stat> {
    // SAFETY: a zeroed stat is a valid out-parameter of fstat on a descriptor we hold.
    unsafe {
        let mut st: libc::stat = std::mem::zeroed();
        if libc::fstat(fd, &mut st) != 0 {
            return Err(last_err());
        }
        Ok(st)
    }
}

pub(crate) fn openat(dir: RawFd, name: &OsStr, flags: i32, mode: u32) -> std::io::Result<OwnedFd> {
    let c = cstr(name);
    // SAFETY: `c` is NUL-terminated; a descriptor openat returns is ours to own.
    unsafe {
        let fd = libc::openat(dir, c.as_ptr(), flags | libc::O_CLOEXEC, mode);
        if fd < 0 {
            return Err(last_err());
        }
        Ok(OwnedFd::from_raw_fd(fd))
    }
}

fn readlinkat(dir: RawFd, name: &OsStr) -> std::io::Result<OsString> {
    let c = cstr(name);
    let mut buf = vec![0u8; libc::PATH_MAX as usize];
    // SAFETY: `buf` has the length passed; readlinkat writes at most that many bytes.
    let n = unsafe { libc::readlinkat(dir, c.as_ptr(), buf.as_mut_ptr().cast(), buf.len()) };
    if n < 0 {
        return Err(last_err());
    }
    buf.truncate(n as usize);
    Ok(std::ffi::OsStr::from_bytes(&buf).to_owned())
}

pub(crate) fn is_dir(st: &libc::stat) -> bool {
    st.st_mode & libc::S_IFMT == libc::S_IFDIR
}

fn is_link(st: &libc::stat) -> bool {
    st.st_mode & libc::S_IFMT == libc::S_IFLNK
}

/// Opens the directory `path` after checking every component as the module says, creating
/// missing directories as `missing` says. Returns the handle and the path as given, made
/// absolute (for messages).
pub fn open_trusted_dir(
    path: &Path,
    owner: Owner,
    missing: Missing,
) -> Result<(OwnedFd, PathBuf), DirError> {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .map_err(|e| DirError::io(path, "finding the current directory", e))?
            .join(path)
    };
    let me = euid();
    let mut todo: Vec<OsString> = Vec::new();
    push_front(&mut todo, &abs);
    let root = OsStr::new("/");
    let mut cur = openat(libc::AT_FDCWD, root, libc::O_RDONLY | libc::O_DIRECTORY, 0)
        .map_err(|e| DirError::io(Path::new("/"), "opening", e))?;
    let mut shown = PathBuf::from("/");
    let mut links = 0;
    // `todo` holds the components still to walk, the next one last.
    while let Some(comp) = todo.pop() {
        if comp == "/" {
            cur = openat(libc::AT_FDCWD, root, libc::O_RDONLY | libc::O_DIRECTORY, 0)
                .map_err(|e| DirError::io(Path::new("/"), "opening", e))?;
            shown = PathBuf::from("/");
            continue;
        }
        if comp == ".." {
            cur = openat(
                cur.as_raw_fd(),
                &comp,
                libc::O_RDONLY | libc::O_DIRECTORY,
                0,
            )
            .map_err(|e| DirError::io(&shown, "opening ..", e))?;
            shown.pop();
            continue;
        }
        let here = shown.join(&comp);
        let st = match fstatat(cur.as_raw_fd(), &comp) {
            Ok(st) => st,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => match missing {
                Missing::Fail => return Err(DirError::io(&here, "opening", e)),
                Missing::Create { mode, gid } => create_dir_at(&cur, &comp, &here, mode, gid)?,
            },
            Err(e) => return Err(DirError::io(&here, "checking", e)),
        };
        let last = todo.is_empty();
        if is_link(&st) {
            if st.st_uid != me && st.st_uid != 0 {
                return Err(DirError::unsafe_path(
                    &here,
                    format!(
                        "a symbolic link owned by {}: another user chooses where it leads",
                        describe_uid(st.st_uid)
                    ),
                ));
            }
            links += 1;
            if links > MAX_LINKS {
                return Err(DirError::unsafe_path(
                    &here,
                    "too many symbolic links".into(),
                ));
            }
            let target = readlinkat(cur.as_raw_fd(), &comp)
                .map_err(|e| DirError::io(&here, "reading the link", e))?;
            push_front(&mut todo, Path::new(&target));
            continue;
        }
        if !is_dir(&st) {
            return Err(DirError::NotADirectory { path: here });
        }
        check_dir(&st, &here, me, if last { Some(owner) } else { None })?;
        let next = openat(
            cur.as_raw_fd(),
            &comp,
            libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW,
            0,
        )
        .map_err(|e| DirError::io(&here, "opening", e))?;
        let opened = fstat(next.as_raw_fd()).map_err(|e| DirError::io(&here, "checking", e))?;
        if opened.st_dev != st.st_dev || opened.st_ino != st.st_ino {
            return Err(DirError::unsafe_path(
                &here,
                "replaced while it was being checked".into(),
            ));
        }
        cur = next;
        shown = here;
    }
    let st = fstat(cur.as_raw_fd()).map_err(|e| DirError::io(&abs, "checking", e))?;
    if shown == Path::new("/") {
        // The path was `/` itself (or led there): held to the final directory's rule.
        check_dir(&st, &shown, me, Some(owner))?;
    }
    Ok((cur, abs))
}

/// Pushes the components of `p` so that its first is popped next.
fn push_front(todo: &mut Vec<OsString>, p: &Path) {
    let comps: Vec<OsString> = p
        .components()
        .filter_map(|c| match c {
            Component::RootDir => Some(OsString::from("/")),
            Component::Prefix(_) | Component::CurDir => None,
            Component::ParentDir => Some(OsString::from("..")),
            Component::Normal(n) => Some(n.to_owned()),
        })
        .collect();
    todo.extend(comps.into_iter().rev());
}

/// Creates directory `name` in `dir` with `mode` (exactly: the umask is undone with fchmod)
/// and `gid`; one that appeared meanwhile is taken as it is (and checked like any other).
fn create_dir_at(
    dir: &OwnedFd,
    name: &OsStr,
    shown: &Path,
    mode: u32,
    gid: Option<u32>,
) -> Result<libc::stat, DirError> {
    let c = cstr(name);
    // SAFETY: `c` is NUL-terminated; mkdirat has no other preconditions.
    let rc = unsafe { libc::mkdirat(dir.as_raw_fd(), c.as_ptr(), 0o700) };
    if rc != 0 {
        let e = last_err();
        if e.kind() != std::io::ErrorKind::AlreadyExists {
            return Err(DirError::io(shown, "creating", e));
        }
    } else {
        let made = openat(
            dir.as_raw_fd(),
            name,
            libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW,
            0,
        )
        .map_err(|e| DirError::io(shown, "opening", e))?;
        set_mode(&made, mode, gid).map_err(|e| DirError::io(shown, "setting the mode of", e))?;
    }
    fstatat(dir.as_raw_fd(), name).map_err(|e| DirError::io(shown, "checking", e))
}

/// Gives `fd` group `gid` (if any), then permission bits `mode`.
pub(crate) fn set_mode(fd: &OwnedFd, mode: u32, gid: Option<u32>) -> std::io::Result<()> {
    // SAFETY: fchown/fchmod on a descriptor we hold; -1 (as uid_t) leaves the owner as is.
    unsafe {
        if let Some(g) = gid {
            if libc::fchown(fd.as_raw_fd(), u32::MAX, g) != 0 {
                return Err(last_err());
            }
        }
        if libc::fchmod(fd.as_raw_fd(), mode as libc::mode_t) != 0 {
            return Err(last_err());
        }
    }
    Ok(())
}

/// The rule for one directory: `last` is `Some(owner)` for the one at the end of the path.
fn check_dir(st: &libc::stat, path: &Path, me: u32, last: Option<Owner>) -> Result<(), DirError> {
    let mode = st.st_mode & 0o7777;
    let owner_ok = match last {
        Some(Owner::Me) => st.st_uid == me,
        Some(Owner::MeOrRoot) | None => st.st_uid == me || st.st_uid == 0,
    };
    if !owner_ok {
        let who = describe_uid(st.st_uid);
        let why = match last {
            Some(_) => format!("owned by {who}, not by this user ({})", describe_uid(me)),
            None => format!("owned by {who}: that user can replace what is in it"),
        };
        return Err(DirError::unsafe_path(path, why));
    }
    let others_write = mode & 0o022 != 0;
    let sticky = mode & libc::S_ISVTX != 0;
    if others_write && (last.is_some() || !sticky) {
        return Err(DirError::unsafe_path(
            path,
            format!("writable by its group or others (mode {mode:04o})"),
        ));
    }
    Ok(())
}
