//! A run's output directory and the files created in it.

use std::ffi::OsStr;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};

use crate::walk::{self, cstr, fstat, last_err, openat, set_mode, Missing, Owner};
use crate::{DirError, DirLock, LockError};

/// Who besides this user may read a run's outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Share {
    /// Nobody: directories 0700, files 0600.
    #[default]
    Private,
    /// The members of this group may read (not write): directories 02750 (new files take
    /// the directory's group), files 0640.
    Group(u32),
}

impl Share {
    fn dir_mode(self) -> u32 {
        match self {
            Share::Private => 0o700,
            Share::Group(_) => 0o2750,
        }
    }

    fn file_mode(self) -> u32 {
        match self {
            Share::Private => 0o600,
            Share::Group(_) => 0o640,
        }
    }

    fn gid(self) -> Option<u32> {
        match self {
            Share::Private => None,
            Share::Group(g) => Some(g),
        }
    }

    /// The share a directory's mode says: setgid and group-readable is shared with its group.
    fn of(st: &libc::stat) -> Self {
        let mode = st.st_mode & 0o7777;
        if mode & libc::S_ISGID != 0 && mode & 0o040 != 0 {
            Share::Group(st.st_gid)
        } else {
            Share::Private
        }
    }
}

/// An output directory, checked ([`walk`]) and held open: every file is created under this
/// handle, so what was checked is where the files go.
#[derive(Debug)]
pub struct OutDir {
    fd: OwnedFd,
    path: PathBuf,
    share: Share,
}

impl OutDir {
    /// Creates the directory (and missing parents, 0700 or 02750 with the group) unless it
    /// exists, and opens it once the whole path is checked: this user's, writable by nobody
    /// else, reached through nothing another user controls. An existing directory asked to
    /// be shared is given the group and made 02750.
    pub fn create(path: &Path, share: Share) -> Result<Self, DirError> {
        let missing = Missing::Create {
            mode: share.dir_mode(),
            gid: share.gid(),
        };
        let (fd, _) = walk::open_trusted_dir(path, Owner::Me, missing)?;
        let st = fstat(fd.as_raw_fd()).map_err(|e| DirError::io(path, "checking", e))?;
        if share != Share::Private && Share::of(&st) != share {
            set_mode(&fd, share.dir_mode(), share.gid())
                .map_err(|e| DirError::io(path, "sharing", e))?;
        }
        Self::held(fd, path)
    }

    /// Opens an existing output directory after the same checks as [`OutDir::create`]; its
    /// share is what its mode says.
    pub fn open(path: &Path) -> Result<Self, DirError> {
        let (fd, _) = walk::open_trusted_dir(path, Owner::Me, Missing::Fail)?;
        Self::held(fd, path)
    }

    /// Opens `path` as a directory without the walk's checks: for library code that writes
    /// into a directory its process has checked with [`OutDir::open`] or [`OutDir::create`].
    fn unchecked(path: &Path) -> Result<Self, DirError> {
        let fd = openat(
            libc::AT_FDCWD,
            path.as_os_str(),
            libc::O_RDONLY | libc::O_DIRECTORY,
            0,
        )
        .map_err(|e| DirError::io(path, "opening", e))?;
        Self::held(fd, path)
    }

    fn held(fd: OwnedFd, path: &Path) -> Result<Self, DirError> {
        let st = fstat(fd.as_raw_fd()).map_err(|e| DirError::io(path, "checking", e))?;
        Ok(Self {
            fd,
            path: path.to_path_buf(),
            share: Share::of(&st),
        })
    }

    /// The path the directory was opened by.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The path of `name` in it (for messages and for readers).
    pub fn join(&self, name: impl AsRef<Path>) -> PathBuf {
        self.path.join(name)
    }

    /// Who may read its files.
    pub fn share(&self) -> Share {
        self.share
    }

    /// Creates file `name` for writing: a new file (`O_EXCL`) that is not a link
    /// (`O_NOFOLLOW`), mode 0600 (0640 when shared) whatever the umask. An entry of that name
    /// left by an earlier run (a `.partial`, or a link) is removed first: the directory is
    /// this user's, so only this user can have made it.
    pub fn create_file(&self, name: &str) -> std::io::Result<File> {
        let flags = libc::O_WRONLY | libc::O_CREAT | libc::O_EXCL | libc::O_NOFOLLOW;
        let mode = self.share.file_mode();
        let fd = match openat(self.fd.as_raw_fd(), OsStr::new(name), flags, mode) {
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                self.remove(name)?;
                openat(self.fd.as_raw_fd(), OsStr::new(name), flags, mode)?
            }
            r => r?,
        };
        set_mode(&fd, mode, None)?;
        Ok(File::from(fd))
    }

    /// Opens file `name` for appending (created as [`OutDir::create_file`] does when
    /// missing); an existing entry must be this user's regular file, not a link.
    pub fn append_file(&self, name: &str) -> std::io::Result<File> {
        let flags = libc::O_WRONLY | libc::O_APPEND | libc::O_CREAT | libc::O_NOFOLLOW;
        let fd = openat(
            self.fd.as_raw_fd(),
            OsStr::new(name),
            flags,
            self.share.file_mode(),
        )?;
        let st = fstat(fd.as_raw_fd())?;
        if st.st_uid != crate::euid() || st.st_mode & libc::S_IFMT != libc::S_IFREG {
            return Err(std::io::Error::new(
                std::io::ErrorKind::PermissionDenied,
                format!(
                    "{}: not a regular file of this user (owned by {})",
                    self.join(name).display(),
                    crate::describe_uid(st.st_uid)
                ),
            ));
        }
        Ok(File::from(fd))
    }

    /// Reads file `name`, at most `limit` bytes, when it is this user's regular file that
    /// nobody else may write (a state file such as a saved placement): what another user
    /// could have written is not read.
    pub fn read_own_file(&self, name: &str, limit: u64) -> std::io::Result<Vec<u8>> {
        use std::io::Read;
        let flags = libc::O_RDONLY | libc::O_NOFOLLOW | libc::O_NONBLOCK;
        let fd = openat(self.fd.as_raw_fd(), OsStr::new(name), flags, 0)?;
        let st = fstat(fd.as_raw_fd())?;
        let why = if st.st_mode & libc::S_IFMT != libc::S_IFREG {
            Some("not a regular file".to_string())
        } else if st.st_uid != crate::euid() {
            Some(format!("owned by {}", crate::describe_uid(st.st_uid)))
        } else if st.st_mode & 0o022 != 0 {
            Some(format!(
                "writable by its group or others (mode {:04o})",
                st.st_mode & 0o7777
            ))
        } else {
            None
        };
        if let Some(why) = why {
            return Err(std::io::Error::new(
                std::io::ErrorKind::PermissionDenied,
                format!("{}: {why}: not read", self.join(name).display()),
            ));
        }
        let mut bytes = Vec::new();
        File::from(fd).take(limit + 1).read_to_end(&mut bytes)?;
        if bytes.len() as u64 > limit {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("{}: larger than {limit} bytes", self.join(name).display()),
            ));
        }
        Ok(bytes)
    }

    /// Writes `name` through `write` into `name.partial`, flushes it and renames it into
    /// place, so that a reader never sees it half-written.
    pub fn write_atomically(
        &self,
        name: &str,
        write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
    ) -> std::io::Result<()> {
        let partial = format!("{name}.partial");
        let mut w = BufWriter::new(self.create_file(&partial)?);
        write(&mut w)?;
        w.flush()?;
        w.into_inner().map_err(|e| e.into_error())?.sync_data().ok();
        self.rename(&partial, name)
    }

    /// Renames `from` to `to` within the directory (a link at `to` is replaced, not followed).
    pub fn rename(&self, from: &str, to: &str) -> std::io::Result<()> {
        let (f, t) = (cstr(OsStr::new(from)), cstr(OsStr::new(to)));
        let d = self.fd.as_raw_fd();
        // SAFETY: NUL-terminated names relative to a directory descriptor we hold.
        if unsafe { libc::renameat(d, f.as_ptr(), d, t.as_ptr()) } != 0 {
            return Err(last_err());
        }
        Ok(())
    }

    /// Removes entry `name` (a file or a link; a link's target is untouched); `false` when
    /// there was none.
    pub fn remove(&self, name: &str) -> std::io::Result<bool> {
        let c = cstr(OsStr::new(name));
        // SAFETY: a NUL-terminated name relative to a directory descriptor we hold.
        if unsafe { libc::unlinkat(self.fd.as_raw_fd(), c.as_ptr(), 0) } != 0 {
            let e = last_err();
            if e.kind() == std::io::ErrorKind::NotFound {
                return Ok(false);
            }
            return Err(e);
        }
        Ok(true)
    }

    /// The names of its entries.
    pub fn names(&self) -> std::io::Result<Vec<String>> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(format!("/proc/self/fd/{}", self.fd.as_raw_fd()))? {
            out.push(e?.file_name().to_string_lossy().into_owned());
        }
        Ok(out)
    }

    /// The subdirectory `name`, created (with this directory's share) when missing, and
    /// checked like this one.
    pub fn subdir(&self, name: &str) -> Result<OutDir, DirError> {
        let path = self.path.join(name);
        let c = cstr(OsStr::new(name));
        // SAFETY: a NUL-terminated name relative to a directory descriptor we hold.
        if unsafe { libc::mkdirat(self.fd.as_raw_fd(), c.as_ptr(), 0o700) } == 0 {
            let made = openat(
                self.fd.as_raw_fd(),
                OsStr::new(name),
                libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW,
                0,
            )
            .map_err(|e| DirError::io(&path, "opening", e))?;
            set_mode(&made, self.share.dir_mode(), self.share.gid())
                .map_err(|e| DirError::io(&path, "setting the mode of", e))?;
        } else {
            let e = last_err();
            if e.kind() != std::io::ErrorKind::AlreadyExists {
                return Err(DirError::io(&path, "creating", e));
            }
        }
        let fd = openat(
            self.fd.as_raw_fd(),
            OsStr::new(name),
            libc::O_RDONLY | libc::O_DIRECTORY | libc::O_NOFOLLOW,
            0,
        )
        .map_err(|e| match e.raw_os_error() {
            Some(libc::ELOOP) | Some(libc::ENOTDIR) => {
                DirError::NotADirectory { path: path.clone() }
            }
            _ => DirError::io(&path, "opening", e),
        })?;
        let st = fstat(fd.as_raw_fd()).map_err(|e| DirError::io(&path, "checking", e))?;
        if st.st_uid != crate::euid() || st.st_mode & 0o022 != 0 {
            return Err(DirError::Unsafe {
                path,
                why: format!(
                    "owned by {} with mode {:04o}: not this user's alone",
                    crate::describe_uid(st.st_uid),
                    st.st_mode & 0o7777
                ),
            });
        }
        Ok(OutDir {
            fd,
            path,
            share: self.share,
        })
    }

    /// Points link `name` at `target` (replacing an earlier link of that name atomically).
    pub fn link(&self, name: &str, target: &str) -> std::io::Result<()> {
        let tmp = format!(".{name}.{}.tmp", std::process::id());
        let (t, n) = (cstr(OsStr::new(target)), cstr(OsStr::new(&tmp)));
        let _ = self.remove(&tmp);
        // SAFETY: NUL-terminated strings; the link is made relative to a descriptor we hold.
        if unsafe { libc::symlinkat(t.as_ptr(), self.fd.as_raw_fd(), n.as_ptr()) } != 0 {
            return Err(last_err());
        }
        self.rename(&tmp, name)
    }

    /// Takes the directory's lock for one run's life: the holder's description is written
    /// into it, and a second run is refused with the first one's ([`DirLock`]).
    pub fn lock(&self, holder: &str) -> Result<DirLock, LockError> {
        DirLock::acquire(&self.fd, &self.path, holder)
    }
}

/// Creates the file at `path` as [`OutDir::create_file`] does, in its parent directory,
/// which the calling process has checked ([`OutDir::open`] or [`OutDir::create`]).
pub fn create_file(path: &Path) -> std::io::Result<File> {
    let (dir, name) = split(path)?;
    let dir = OutDir::unchecked(dir).map_err(|e| std::io::Error::other(e.to_string()))?;
    dir.create_file(name)
}

/// Opens the file at `path` for appending as [`OutDir::append_file`] does, in its parent
/// directory, which the calling process has checked.
pub fn append_file(path: &Path) -> std::io::Result<File> {
    let (dir, name) = split(path)?;
    let dir = OutDir::unchecked(dir).map_err(|e| std::io::Error::other(e.to_string()))?;
    dir.append_file(name)
}

/// Writes `bytes` to `path` through a temporary file beside it (created as
/// [`create_file`] does) renamed into place, so that a reader never sees it half-written.
pub fn write_file(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let (dir, name) = split(path)?;
    let dir = OutDir::unchecked(dir).map_err(|e| std::io::Error::other(e.to_string()))?;
    let tmp = format!(".{name}.{}.tmp", std::process::id());
    let written = dir.create_file(&tmp).and_then(|mut f| f.write_all(bytes));
    if let Err(e) = written.and_then(|()| dir.rename(&tmp, name)) {
        let _ = dir.remove(&tmp);
        return Err(e);
    }
    Ok(())
}

/// Creates the directory `path` when it is missing, with its parent's share (for library
/// code writing into a subdirectory of a checked output directory). A symbolic link in its
/// place is removed, not followed: whoever left it chose where it leads, and the run's
/// files go into a directory of the run's own.
pub fn ensure_dir(path: &Path) -> std::io::Result<()> {
    if path.as_os_str().is_empty() {
        return Ok(());
    }
    let (parent, name) = split(path)?;
    let to_io = |e: DirError| std::io::Error::other(e.to_string());
    let parent = OutDir::unchecked(parent).map_err(to_io)?;
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => return Ok(()),
        Ok(m) if m.file_type().is_symlink() => {
            parent.remove(name)?;
        }
        _ => {}
    }
    parent.subdir(name).map(drop).map_err(to_io)
}

fn split(path: &Path) -> std::io::Result<(&Path, &str)> {
    let name = path.file_name().and_then(|n| n.to_str()).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{}: not a file name", path.display()),
        )
    })?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    Ok((dir, name))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::{MetadataExt, PermissionsExt};

    fn mode(p: &Path) -> u32 {
        std::fs::symlink_metadata(p).unwrap().mode() & 0o7777
    }

    #[test]
    fn created_directories_and_files_are_private_whatever_the_umask() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path().join("a/b/c");
        // SAFETY: umask has no failure mode; the test restores it.
        let old = unsafe { libc::umask(0) };
        let out = OutDir::create(&d, Share::Private).unwrap();
        let mut f = out.create_file("x").unwrap();
        f.write_all(b"1").unwrap();
        // SAFETY: as above.
        unsafe { libc::umask(old) };
        for p in [t.path().join("a"), t.path().join("a/b"), d.clone()] {
            assert_eq!(mode(&p), 0o700, "{}", p.display());
        }
        assert_eq!(mode(&d.join("x")), 0o600);
    }

    #[test]
    fn a_planted_link_is_replaced_not_followed() {
        let t = tempfile::tempdir().unwrap();
        let victim = t.path().join("victim");
        std::fs::write(&victim, "mine").unwrap();
        let d = t.path().join("out");
        std::fs::create_dir(&d).unwrap();
        std::os::unix::fs::symlink(&victim, d.join("report.json.partial")).unwrap();
        let out = OutDir::open(&d).unwrap();
        out.write_atomically("report.json", |w| w.write_all(b"{}"))
            .unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "mine");
        assert_eq!(
            std::fs::read_to_string(d.join("report.json")).unwrap(),
            "{}"
        );
        assert!(!d.join("report.json.partial").exists());
        // The free function takes the same care.
        std::os::unix::fs::symlink(&victim, d.join("t.csv")).unwrap();
        create_file(&d.join("t.csv"))
            .unwrap()
            .write_all(b"rows")
            .unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "mine");
    }

    #[test]
    fn a_link_where_a_subdirectory_goes_is_replaced_by_a_directory() {
        let t = tempfile::tempdir().unwrap();
        let elsewhere = t.path().join("elsewhere");
        std::fs::create_dir(&elsewhere).unwrap();
        let out = OutDir::create(&t.path().join("out"), Share::Private).unwrap();
        std::os::unix::fs::symlink(&elsewhere, out.join("config")).unwrap();
        ensure_dir(&out.join("config")).unwrap();
        write_file(&out.join("config").join("f"), b"x").unwrap();
        let m = std::fs::symlink_metadata(out.join("config")).unwrap();
        assert!(m.is_dir(), "{m:?}");
        assert_eq!(m.mode() & 0o7777, 0o700);
        assert_eq!(std::fs::read_dir(&elsewhere).unwrap().count(), 0);
        // An existing directory is kept with what it holds.
        ensure_dir(&out.join("config")).unwrap();
        assert_eq!(std::fs::read(out.join("config/f")).unwrap(), b"x");
    }

    #[test]
    fn a_directory_others_may_write_is_refused_and_a_sticky_parent_is_not() {
        let t = tempfile::tempdir().unwrap();
        let open = t.path().join("open");
        std::fs::create_dir(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = OutDir::create(&open, Share::Private).unwrap_err();
        assert!(
            e.to_string()
                .contains("writable by its group or others (mode 0777)"),
            "{e}"
        );
        // Below it: the parent lets others replace it.
        let e = OutDir::create(&open.join("x"), Share::Private).unwrap_err();
        assert!(e.to_string().contains("open: writable by"), "{e}");
        // Sticky (like /tmp): others may add entries but not take ours.
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o1777)).unwrap();
        OutDir::create(&open.join("x"), Share::Private).unwrap();
    }

    #[test]
    fn our_own_links_on_the_way_are_followed() {
        let t = tempfile::tempdir().unwrap();
        std::fs::create_dir(t.path().join("real")).unwrap();
        std::os::unix::fs::symlink("real", t.path().join("via")).unwrap();
        let out = OutDir::create(&t.path().join("via/out"), Share::Private).unwrap();
        out.create_file("f").unwrap();
        assert!(t.path().join("real/out/f").exists());
        // A file where a directory is expected.
        std::fs::write(t.path().join("file"), "").unwrap();
        let e = OutDir::create(&t.path().join("file/out"), Share::Private).unwrap_err();
        assert!(matches!(e, DirError::NotADirectory { .. }), "{e}");
    }

    #[test]
    fn a_shared_directory_gives_its_group_read_access() {
        let t = tempfile::tempdir().unwrap();
        // SAFETY: getegid has no failure mode.
        let gid = unsafe { libc::getegid() };
        let d = t.path().join("shared");
        let out = OutDir::create(&d, Share::Group(gid)).unwrap();
        assert_eq!(mode(&d), 0o2750);
        out.create_file("f").unwrap();
        assert_eq!(mode(&d.join("f")), 0o640);
        let again = OutDir::open(&d).unwrap();
        assert_eq!(again.share(), Share::Group(gid));
        let sub = again.subdir("config").unwrap();
        assert_eq!(mode(&d.join("config")), 0o2750);
        sub.create_file("c").unwrap();
        assert_eq!(mode(&d.join("config/c")), 0o640);
    }

    #[test]
    fn the_latest_link_is_replaced_atomically() {
        let t = tempfile::tempdir().unwrap();
        let out = OutDir::create(t.path(), Share::Private).unwrap();
        out.link("latest", "r1").unwrap();
        out.link("latest", "r2").unwrap();
        assert_eq!(
            std::fs::read_link(t.path().join("latest")).unwrap(),
            Path::new("r2")
        );
        assert_eq!(out.names().unwrap(), vec!["latest".to_string()]);
    }
}
