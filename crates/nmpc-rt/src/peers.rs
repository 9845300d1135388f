//! Peers' shared memory: resident, but not locked by this process, and a peer's segment mapped
//! later locked page by page as it is read.
//!
//! A loop process locks all its memory (`mlockall(MCL_CURRENT | MCL_FUTURE)`), and with it the
//! read-only mappings of its peers' data segments: a publisher's segment holds its deepest
//! subscriber's buffer for every subscriber, several MB. When a peer restarts, the process
//! unmaps the dead peer's segment and maps the new one's in its loop, at its priority, on the
//! loop's CPU; both walk every page because of the lock (`munlock_folio` on the way out,
//! `__mm_populate` on the way in: 1.3 and 1.5 ms measured with `perf` on the plant at a
//! controller restart, docs/stalls.md). A peer's segment needs no lock of ours: its owner
//! keeps its pages locked, and they stay mapped here.
//!
//! So once the connections of the first start are made, [`relax_peer_locks`] unlocks the
//! peers' segments (their pages stay mapped: no fault follows) and makes future mappings lock
//! on fault (`MCL_FUTURE | MCL_ONFAULT`): a restarted peer's segment costs its mapping and one
//! minor fault per page the loop reads, not a walk of its megabytes.

use crate::setup::RtError;

/// What [`relax_peer_locks`] unlocked.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PeerUnlock {
    /// Read-only shared mappings unlocked.
    pub mappings: usize,
    /// Their bytes.
    pub bytes: u64,
}

/// One read-only shared mapping of a file, from a line of `/proc/self/maps`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PeerMapping {
    /// First byte.
    pub start: usize,
    /// One past the last byte.
    pub end: usize,
}

/// The mapping of a `/proc/PID/maps` line when it is shared, readable, not writable and backed
/// by a file (a peer's data segment as a subscriber maps it); `None` for any other line.
pub fn peer_mapping(line: &str) -> Option<PeerMapping> {
    let mut fields = line.split_ascii_whitespace();
    let range = fields.next()?;
    let perms = fields.next()?.as_bytes();
    // offset, device, inode, then the path.
    let path = fields.nth(3)?;
    if perms.len() != 4 || perms[0] != b'r' || perms[1] != b'-' || perms[3] != b's' {
        return None;
    }
    if !path.starts_with('/') {
        return None;
    }
    let (a, b) = range.split_once('-')?;
    let start = usize::from_str_radix(a, 16).ok()?;
    let end = usize::from_str_radix(b, 16).ok()?;
    (start < end).then_some(PeerMapping { start, end })
}

/// Unlocks every read-only shared file mapping of this process (its peers' data segments) and
/// makes the mappings to come lock on fault. Call it once, after the first connections and
/// before the loop's warm-up ends. A process with nothing locked (`VmLck` 0: no `mlockall`)
/// is left as it is, so that its future mappings are not locked either.
///
/// Allocates (it reads `/proc/self/maps`) and makes a system call per mapping.
pub fn relax_peer_locks() -> Result<PeerUnlock, RtError> {
    if locked_bytes() == Some(0) {
        return Ok(PeerUnlock::default());
    }
    let maps = std::fs::read_to_string("/proc/self/maps").map_err(|source| RtError::Os {
        op: "read /proc/self/maps".into(),
        source,
    })?;
    let mut done = PeerUnlock::default();
    for m in maps.lines().filter_map(peer_mapping) {
        let len = m.end - m.start;
        // SAFETY: munlock of a range this process has mapped changes no memory contents.
        if unsafe { libc::munlock(m.start as *const libc::c_void, len) } != 0 {
            return Err(RtError::os(format!("munlock({:#x}, {len})", m.start)));
        }
        done.mappings += 1;
        done.bytes += len as u64;
    }
    // Without MCL_CURRENT only the future default changes: what is locked stays so.
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_FUTURE | libc::MCL_ONFAULT) } != 0 {
        return Err(RtError::os("mlockall(MCL_FUTURE | MCL_ONFAULT)"));
    }
    Ok(done)
}

/// The bytes of this process locked in RAM now (`VmLck` of `/proc/self/status`), `None` when
/// it cannot be read.
pub fn locked_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmLck:"))?;
    let kib: u64 = line.split_ascii_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_read_only_shared_file_mappings_are_a_peers() {
        let peer = "7fee0f558000-7fee0fcc1000 r--s 00000000 00:18 2071 \
                    /dev/shm/nmpc_x.0354_2376.data";
        assert_eq!(
            peer_mapping(peer),
            Some(PeerMapping {
                start: 0x7fee0f558000,
                end: 0x7fee0fcc1000
            })
        );
        for other in [
            // its own segment, written
            "7fee0fd64000-7fee107d6000 rw-s 00000000 00:18 2080 /dev/shm/nmpc_x.0354_5545.data",
            // private code and data
            "55d0c0000000-55d0c0100000 r-xp 00000000 fd:00 131 /usr/bin/plant-proc",
            "55d0c0100000-55d0c0200000 r--p 00100000 fd:00 131 /usr/bin/plant-proc",
            // anonymous
            "7fee00000000-7fee00021000 rw-p 00000000 00:00 0",
            "7ffd1e5f0000-7ffd1e611000 rw-p 00000000 00:00 0 [stack]",
            "ffffffffff600000-ffffffffff601000 --xp 00000000 00:00 0 [vsyscall]",
            // a shared anonymous mapping, read-only
            "7fee00000000-7fee00021000 r--s 00000000 00:01 9 [anon_shmem]",
            "garbage",
            "",
        ] {
            assert_eq!(peer_mapping(other), None, "{other}");
        }
    }

    #[test]
    fn a_path_with_spaces_still_counts_and_a_bad_range_does_not() {
        let spaced = "1000-3000 r--s 00000000 00:18 7 /dev/shm/a b.data";
        assert_eq!(
            peer_mapping(spaced),
            Some(PeerMapping {
                start: 0x1000,
                end: 0x3000
            })
        );
        assert_eq!(peer_mapping("3000-1000 r--s 0 00:18 7 /x"), None);
        assert_eq!(peer_mapping("zz-1000 r--s 0 00:18 7 /x"), None);
    }

    /// A real read-only shared file mapping, locked, is unlocked by [`relax_peer_locks`] and
    /// stays readable. (Each test is a process of its own under nextest: the future
    /// mappings of this one lock on fault afterwards, which no other test sees.)
    #[test]
    fn a_read_only_shared_mapping_is_unlocked_and_stays_mapped() {
        use std::os::fd::AsRawFd;
        let path = std::env::temp_dir().join(format!("nmpc-peers-{}", std::process::id()));
        let len = 64 * 4096;
        std::fs::write(&path, vec![7u8; len]).unwrap();
        let file = std::fs::File::open(&path).unwrap();
        // SAFETY: a fresh read-only shared mapping of a file of `len` bytes, unmapped below.
        let p = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED);
        // SAFETY: the range just mapped.
        let rc = unsafe { libc::mlock(p, len) };
        assert_eq!(rc, 0, "mlock: {}", std::io::Error::last_os_error());
        let before = locked_bytes().unwrap();
        let done = relax_peer_locks().unwrap();
        let after = locked_bytes().unwrap();
        assert!(done.mappings >= 1 && done.bytes >= len as u64, "{done:?}");
        assert!(before >= after + len as u64, "VmLck {before} -> {after}");
        // SAFETY: in the mapping; still readable.
        assert_eq!(
            unsafe { core::ptr::read_volatile(p.cast::<u8>().add(4096)) },
            7
        );
        // SAFETY: unmapping what was mapped above.
        unsafe { libc::munmap(p, len) };
        std::fs::remove_file(&path).unwrap();
    }
}
