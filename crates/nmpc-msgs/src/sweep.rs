//! Finding and removing a run's files under a directory handle, never by a path that a link
//! could redirect: every directory is opened with `O_NOFOLLOW` relative to its parent's
//! handle, every entry is judged by `fstatat(AT_SYMLINK_NOFOLLOW)` (the entry itself, not
//! what a link names) and removed with `unlinkat` on the handle it was judged under.
//!
//! Why: `/dev/shm` is writable by every user, so anybody can make a file that carries a run's
//! prefix (issue 29, case 7). Such a file is not the run's: a sweep that removed every
//! prefixed name deleted other users' files as root, and failed on them as anybody else. Here
//! an entry is the run's only when its name has the run's prefix **and** its owner is this
//! process's effective user; any other prefixed entry is reported and left alone.

use std::ffi::{CStr, CString, OsStr, OsString};
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::ffi::{OsStrExt, OsStringExt};
use std::path::{Path, PathBuf};

/// How deep a sweep descends below its starting directory (iceoryx2's tree is two levels
/// deep, `nodes/<node id>/`): a bound, so that no tree made to be deep costs anything.
const MAX_DEPTH: usize = 4;

/// This process's effective uid: whose files a sweep may remove.
pub(crate) use nmpc_fs::euid;

fn cstring(name: &OsStr) -> io::Result<CString> {
    CString::new(name.as_bytes()).map_err(|_| io::Error::from(io::ErrorKind::InvalidInput))
}

/// An open directory (`O_DIRECTORY | O_NOFOLLOW`), with the path it was opened as (for
/// messages only: nothing is opened by that path again).
pub(crate) struct Dir {
    fd: OwnedFd,
    path: PathBuf,
}

/// One entry of a directory, as `fstatat` without following links saw it.
#[derive(Debug, Clone)]
pub(crate) struct DirEntry {
    pub name: OsString,
    pub uid: u32,
    pub is_dir: bool,
}

impl Dir {
    const FLAGS: libc::c_int =
        libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW | libc::O_CLOEXEC;

    /// Opens `path` (its last component must not be a link).
    pub fn open(path: &Path) -> io::Result<Self> {
        let c = cstring(path.as_os_str())?;
        // SAFETY: a NUL-terminated path; the returned descriptor is owned below.
        let fd = unsafe { libc::open(c.as_ptr(), Self::FLAGS) };
        Self::from_fd(fd, path.to_path_buf())
    }

    /// Opens the subdirectory `name` under this handle (not a link).
    pub fn open_at(&self, name: &OsStr) -> io::Result<Self> {
        let c = cstring(name)?;
        // SAFETY: a directory descriptor we own and a NUL-terminated name.
        let fd = unsafe { libc::openat(self.fd.as_raw_fd(), c.as_ptr(), Self::FLAGS) };
        Self::from_fd(fd, self.path.join(name))
    }

    fn from_fd(fd: libc::c_int, path: PathBuf) -> io::Result<Self> {
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `fd` was just returned by open/openat and is owned by nobody else.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        Ok(Self { fd, path })
    }

    /// The path this handle was opened as.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The entries' names (without `.` and `..`).
    pub fn names(&self) -> io::Result<Vec<OsString>> {
        // fdopendir takes the descriptor it is given: give it a duplicate.
        // SAFETY: dup of a descriptor we own.
        let dup = unsafe { libc::fcntl(self.fd.as_raw_fd(), libc::F_DUPFD_CLOEXEC, 0) };
        if dup < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `dup` is ours; on success the stream owns it, on failure we close it.
        let stream = unsafe { libc::fdopendir(dup) };
        if stream.is_null() {
            let e = io::Error::last_os_error();
            // SAFETY: fdopendir failed, so `dup` is still ours to close.
            unsafe { libc::close(dup) };
            return Err(e);
        }
        // The duplicate shares the file offset with every earlier one: start at the top.
        // SAFETY: a valid stream.
        unsafe { libc::rewinddir(stream) };
        let mut out = Vec::new();
        loop {
            // SAFETY: a valid stream; the entry is read before the next readdir call.
            let ent = unsafe { libc::readdir(stream) };
            if ent.is_null() {
                break;
            }
            // SAFETY: d_name is NUL-terminated within the entry readdir returned.
            let name = unsafe { CStr::from_ptr((*ent).d_name.as_ptr()) }.to_bytes();
            if name != b"." && name != b".." {
                out.push(OsString::from_vec(name.to_vec()));
            }
        }
        // SAFETY: the stream (and its descriptor) is closed once.
        unsafe { libc::closedir(stream) };
        Ok(out)
    }

    /// The entry `name` itself (a link is not followed).
    pub fn stat_at(&self, name: &OsStr) -> io::Result<DirEntry> {
        let c = cstring(name)?;
        // SAFETY: zeroed plain-old-data, filled by fstatat.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        // SAFETY: a directory descriptor we own, a NUL-terminated name, a stat buffer.
        let r = unsafe {
            libc::fstatat(
                self.fd.as_raw_fd(),
                c.as_ptr(),
                &mut st,
                libc::AT_SYMLINK_NOFOLLOW,
            )
        };
        if r != 0 {
            return Err(io::Error::last_os_error());
        }
        Ok(DirEntry {
            name: name.to_owned(),
            uid: st.st_uid,
            is_dir: st.st_mode & libc::S_IFMT == libc::S_IFDIR,
        })
    }

    /// Every entry, with its owner and kind (entries gone meanwhile are left out).
    pub fn entries(&self) -> io::Result<Vec<DirEntry>> {
        let mut out = Vec::new();
        for name in self.names()? {
            match self.stat_at(&name) {
                Ok(e) => out.push(e),
                Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
        Ok(out)
    }

    /// Removes the entry `name` (an empty directory with `dir`).
    pub fn unlink_at(&self, name: &OsStr, dir: bool) -> io::Result<()> {
        let c = cstring(name)?;
        let flags = if dir { libc::AT_REMOVEDIR } else { 0 };
        // SAFETY: a directory descriptor we own and a NUL-terminated name.
        if unsafe { libc::unlinkat(self.fd.as_raw_fd(), c.as_ptr(), flags) } == 0 {
            Ok(())
        } else {
            Err(io::Error::last_os_error())
        }
    }
}

/// A prefixed entry, and whether it is ours.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Found {
    pub path: PathBuf,
    pub uid: u32,
    pub is_dir: bool,
}

/// Every entry under `root` (and, with `recurse`, under its subdirectories, to
/// [`MAX_DEPTH`]) whose name starts with `prefix`, ours or not. A missing `root` has none;
/// a subdirectory that cannot be opened (another user's) is passed over.
pub(crate) fn find_prefixed(root: &Path, prefix: &str, recurse: bool) -> io::Result<Vec<Found>> {
    let dir = match Dir::open(root) {
        Ok(d) => d,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    let mut out = Vec::new();
    find_in(&dir, prefix, if recurse { MAX_DEPTH } else { 0 }, &mut out)?;
    Ok(out)
}

fn find_in(dir: &Dir, prefix: &str, depth: usize, out: &mut Vec<Found>) -> io::Result<()> {
    for e in dir.entries()? {
        if e.name.as_bytes().starts_with(prefix.as_bytes()) {
            out.push(Found {
                path: dir.path().join(&e.name),
                uid: e.uid,
                is_dir: e.is_dir,
            });
        } else if e.is_dir && depth > 0 {
            if let Ok(sub) = dir.open_at(&e.name) {
                find_in(&sub, prefix, depth - 1, out)?;
            }
        }
    }
    Ok(())
}

/// What [`sweep`] did.
#[derive(Debug, Default)]
pub(crate) struct Swept {
    /// Our prefixed entries removed.
    pub removed: Vec<PathBuf>,
    /// Directories below `empty_parent` that the sweep emptied and removed.
    pub removed_dirs: Vec<PathBuf>,
    /// Prefixed entries of other users, left alone: path and owner.
    pub skipped: Vec<(PathBuf, u32)>,
}

/// Removes every entry under `root` (recursing with `recurse`) whose name starts with
/// `prefix` and whose owner is `me`; reports the prefixed entries of other owners and leaves
/// them. A subdirectory of `empty_parent` (iceoryx2's node directory: `nodes/<node id>/`)
/// that is `me`'s and that this sweep emptied is removed too (`unlinkat(AT_REMOVEDIR)` only
/// removes an empty one, so nothing of anyone else goes with it).
pub(crate) fn sweep(
    root: &Path,
    prefix: &str,
    recurse: bool,
    me: u32,
    empty_parent: Option<&Path>,
) -> Result<Swept, (PathBuf, io::Error)> {
    let dir = match Dir::open(root) {
        Ok(d) => d,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Swept::default()),
        Err(e) => return Err((root.to_path_buf(), e)),
    };
    let mut s = Sweeper {
        prefix,
        me,
        empty_parent,
        out: Swept::default(),
    };
    s.sweep_in(&dir, if recurse { MAX_DEPTH } else { 0 })?;
    Ok(s.out)
}

struct Sweeper<'a> {
    prefix: &'a str,
    me: u32,
    empty_parent: Option<&'a Path>,
    out: Swept,
}

impl Sweeper<'_> {
    fn sweep_in(&mut self, dir: &Dir, depth: usize) -> Result<(), (PathBuf, io::Error)> {
        let fail = |e| (dir.path().to_path_buf(), e);
        for e in dir.entries().map_err(fail)? {
            let path = dir.path().join(&e.name);
            if e.name.as_bytes().starts_with(self.prefix.as_bytes()) {
                if e.uid != self.me {
                    self.out.skipped.push((path, e.uid));
                    continue;
                }
                if e.is_dir {
                    let sub = dir.open_at(&e.name).map_err(|x| (path.clone(), x))?;
                    self.remove_contents(&sub)?;
                }
                match dir.unlink_at(&e.name, e.is_dir) {
                    Ok(()) => self.out.removed.push(path),
                    Err(x) if x.kind() == io::ErrorKind::NotFound => {}
                    // A prefixed directory still holding another user's entry stays.
                    Err(x) if e.is_dir && x.raw_os_error() == Some(libc::ENOTEMPTY) => {}
                    Err(x) => return Err((path, x)),
                }
            } else if e.is_dir && depth > 0 {
                // Not ours to list (another user's directory): nothing of ours is in it.
                let Ok(sub) = dir.open_at(&e.name) else {
                    continue;
                };
                let before = self.out.removed.len();
                self.sweep_in(&sub, depth - 1)?;
                let emptied = self.out.removed.len() > before;
                if emptied
                    && e.uid == self.me
                    && self.empty_parent == Some(dir.path())
                    && dir.unlink_at(&e.name, true).is_ok()
                {
                    self.out.removed_dirs.push(path);
                }
            }
        }
        Ok(())
    }

    /// Everything of ours inside a prefixed directory of ours (others' entries are reported).
    fn remove_contents(&mut self, dir: &Dir) -> Result<(), (PathBuf, io::Error)> {
        let fail = |e| (dir.path().to_path_buf(), e);
        for e in dir.entries().map_err(fail)? {
            let path = dir.path().join(&e.name);
            if e.uid != self.me {
                self.out.skipped.push((path, e.uid));
                continue;
            }
            if e.is_dir {
                let sub = dir.open_at(&e.name).map_err(|x| (path.clone(), x))?;
                self.remove_contents(&sub)?;
            }
            match dir.unlink_at(&e.name, e.is_dir) {
                Ok(()) => {}
                Err(x) if x.kind() == io::ErrorKind::NotFound => {}
                Err(x) if e.is_dir && x.raw_os_error() == Some(libc::ENOTEMPTY) => {}
                Err(x) => return Err((path, x)),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_link_with_the_prefix_is_removed_itself_and_what_it_names_stays() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("root");
        std::fs::create_dir(&root).unwrap();
        let elsewhere = tmp.path().join("victim");
        std::fs::write(&elsewhere, "keep").unwrap();
        let victim_dir = tmp.path().join("victim-dir");
        std::fs::create_dir(&victim_dir).unwrap();
        std::fs::write(victim_dir.join("nmpc_r.inside"), "keep").unwrap();
        std::os::unix::fs::symlink(&elsewhere, root.join("nmpc_r.link")).unwrap();
        // A link to a directory, unprefixed: a sweep that followed it would find the
        // prefixed file in there.
        std::os::unix::fs::symlink(&victim_dir, root.join("nodes")).unwrap();
        std::fs::write(root.join("nmpc_r.file"), "x").unwrap();
        std::fs::write(root.join("nmpc_other.file"), "x").unwrap();

        let found = find_prefixed(&root, "nmpc_r.", true).unwrap();
        let mut paths: Vec<_> = found.iter().map(|f| f.path.clone()).collect();
        paths.sort();
        assert_eq!(paths, [root.join("nmpc_r.file"), root.join("nmpc_r.link")]);

        let s = sweep(&root, "nmpc_r.", true, euid(), None).unwrap();
        assert_eq!(s.removed.len(), 2, "{s:?}");
        assert!(s.skipped.is_empty(), "{s:?}");
        assert_eq!(std::fs::read_to_string(&elsewhere).unwrap(), "keep");
        assert!(victim_dir.join("nmpc_r.inside").exists());
        assert!(root.join("nmpc_other.file").exists());
        assert!(std::fs::symlink_metadata(root.join("nmpc_r.link")).is_err());
    }

    #[test]
    fn a_file_of_another_owner_is_reported_and_left() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path();
        std::fs::write(root.join("nmpc_r.mine"), "x").unwrap();
        // Another owner without a second user: this process's files, judged for someone else.
        let s = sweep(root, "nmpc_r.", false, euid().wrapping_add(1), None).unwrap();
        assert!(s.removed.is_empty(), "{s:?}");
        assert_eq!(s.skipped, [(root.join("nmpc_r.mine"), euid())]);
        assert!(root.join("nmpc_r.mine").exists());
    }

    #[test]
    fn a_node_directory_the_sweep_emptied_goes_and_one_with_other_files_stays() {
        let tmp = tempfile::tempdir().unwrap();
        let nodes = tmp.path().join("nodes");
        for (id, other) in [("1", false), ("2", true)] {
            let d = nodes.join(id);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("nmpc_r.node.details"), "x").unwrap();
            if other {
                std::fs::write(d.join("nmpc_s.node.details"), "x").unwrap();
            }
        }
        let s = sweep(tmp.path(), "nmpc_r.", true, euid(), Some(&nodes)).unwrap();
        assert_eq!(s.removed.len(), 2, "{s:?}");
        assert_eq!(s.removed_dirs, [nodes.join("1")]);
        assert!(nodes.join("2").join("nmpc_s.node.details").exists());
    }
}
