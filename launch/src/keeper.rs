//! The launcher holds the run's data segments open, so that the pages of a dead process's
//! segment are freed here, on the launcher's CPU, not by the loop process that unmaps it last.
//!
//! A shared-memory file's pages are freed when its last reference goes: once a dead
//! publisher's node is cleaned (its files unlinked), that is the last subscriber to unmap it.
//! At a controller's restart that was the plant, in its loop, at its priority: 2 ms and more
//! of `munmap` -> `shmem_evict_inode` -> `shmem_undo_range` for a segment of 7.4 MB
//! (`perf record -a -C 1 -g` beside `launch run --faults controller-kill`, docs/stalls.md).
//! With the launcher holding the file, the plant's unmapping only drops its page-table
//! entries; the launcher closes the file once no loop process maps it any more.
//!
//! Only files of this user, regular, with the run's prefix and ending `.data` are held
//! (`/dev/shm` is writable by anybody; another user's file is no segment of the run).

use std::collections::BTreeMap;
use std::fs::File;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use nmpc_msgs::RunId;
use tracing::debug;

/// How often the directory is looked at for new segments, ns.
const SCAN_EVERY_NS: u64 = 100_000_000;

/// A segment held open.
struct Held {
    file: File,
    /// Its path: the name a process's maps show it by.
    path: PathBuf,
}

/// The run's data segments, held open (see the module's comment).
pub struct SegmentKeeper {
    dir: PathBuf,
    prefix: String,
    /// By inode: a name can be reused by a new segment after the old one was unlinked.
    held: BTreeMap<u64, Held>,
    next_scan_ns: u64,
    /// Segments closed once no loop process mapped them.
    pub released: u64,
}

impl SegmentKeeper {
    /// For `run`'s segments in `/dev/shm`.
    pub fn new(run: &RunId) -> Self {
        Self::in_dir(Path::new(nmpc_msgs::admin::SHM_DIR), run.prefix())
    }

    /// For the segments named `prefix*.data` in `dir`.
    pub fn in_dir(dir: &Path, prefix: String) -> Self {
        Self {
            dir: dir.to_path_buf(),
            prefix,
            held: BTreeMap::new(),
            next_scan_ns: 0,
            released: 0,
        }
    }

    /// The segments held now.
    pub fn held(&self) -> usize {
        self.held.len()
    }

    /// Once in [`SCAN_EVERY_NS`]: holds the segments made since the last look, and closes
    /// those unlinked that none of `loop_pids` maps any more.
    pub fn poll(&mut self, now_ns: u64, loop_pids: &[u32]) {
        if now_ns < self.next_scan_ns {
            return;
        }
        self.next_scan_ns = now_ns.saturating_add(SCAN_EVERY_NS);
        self.hold_new();
        self.release_unmapped(loop_pids);
    }

    /// Opens every segment of the run not held yet.
    pub fn hold_new(&mut self) {
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        // SAFETY: geteuid has no failure mode.
        let me = unsafe { libc::geteuid() };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            if !name.starts_with(&self.prefix) || !name.ends_with(".data") {
                continue;
            }
            let path = entry.path();
            let opened = std::fs::OpenOptions::new()
                .read(true)
                .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
                .open(&path);
            let Ok(file) = opened else { continue };
            let Ok(meta) = file.metadata() else { continue };
            if !meta.file_type().is_file() || meta.uid() != me {
                continue;
            }
            self.held.entry(meta.ino()).or_insert(Held { file, path });
        }
    }

    /// Closes the held segments that were unlinked and that no process of `loop_pids` maps.
    pub fn release_unmapped(&mut self, loop_pids: &[u32]) {
        let unlinked: Vec<u64> = self
            .held
            .iter()
            .filter(|(_, h)| h.file.metadata().is_ok_and(|m| m.nlink() == 0))
            .map(|(&ino, _)| ino)
            .collect();
        if unlinked.is_empty() {
            return;
        }
        let maps: Vec<String> = loop_pids
            .iter()
            .filter_map(|pid| std::fs::read_to_string(format!("/proc/{pid}/maps")).ok())
            .collect();
        for ino in unlinked {
            let mapped = maps.iter().any(|m| maps_inode(m, ino));
            if !mapped {
                if let Some(h) = self.held.remove(&ino) {
                    debug!(path = %h.path.display(), "segment released: no loop process maps it");
                    drop(h.file);
                    self.released += 1;
                }
            }
        }
    }
}

/// Whether a `/proc/PID/maps` text maps the file of inode `ino`.
fn maps_inode(maps: &str, ino: u64) -> bool {
    maps.lines().any(|l| {
        l.split_ascii_whitespace()
            .nth(4)
            .and_then(|i| i.parse::<u64>().ok())
            .is_some_and(|i| i == ino)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_maps_line_names_its_inode() {
        let maps = "7fee0f558000-7fee0fcc1000 r--s 00000000 00:18 2071 /dev/shm/a.data (deleted)\n\
                    55d0c0000000-55d0c0100000 r-xp 00000000 fd:00 131 /usr/bin/plant-proc\n";
        assert!(maps_inode(maps, 2071));
        assert!(maps_inode(maps, 131));
        assert!(!maps_inode(maps, 207));
        assert!(!maps_inode("", 2071));
    }

    /// A segment of the run is held, another name is not; unlinked, it is released once no
    /// process of the list maps it, and not while one does.
    #[test]
    fn an_unlinked_segment_is_released_once_nobody_maps_it() {
        let dir = tempfile::tempdir().unwrap();
        let ours = dir.path().join("nmpc_r1.abc_1.data");
        std::fs::write(&ours, vec![1u8; 8192]).unwrap();
        std::fs::write(dir.path().join("nmpc_r1.abc_1.dynamic"), b"x").unwrap();
        std::fs::write(dir.path().join("nmpc_r2.abc_1.data"), b"x").unwrap();
        let mut k = SegmentKeeper::in_dir(dir.path(), "nmpc_r1.".into());
        k.hold_new();
        k.hold_new();
        assert_eq!(k.held(), 1);
        // This process maps it, as a loop process would.
        let file = File::open(&ours).unwrap();
        // SAFETY: a read-only shared mapping of the 8192-byte file, unmapped below.
        let p = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                8192,
                libc::PROT_READ,
                libc::MAP_SHARED,
                std::os::fd::AsRawFd::as_raw_fd(&file),
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        drop(file);
        let me = [std::process::id()];
        k.release_unmapped(&me);
        assert_eq!(k.held(), 1, "not unlinked yet");
        std::fs::remove_file(&ours).unwrap();
        k.release_unmapped(&me);
        assert_eq!((k.held(), k.released), (1, 0), "still mapped here");
        // SAFETY: the mapping made above.
        unsafe { libc::munmap(p, 8192) };
        k.release_unmapped(&me);
        assert_eq!((k.held(), k.released), (0, 1));
    }
}
