//! [`SyscallCounts`]: the system calls this thread has entered, counted by the kernel's own
//! tracepoints (`raw_syscalls:sys_enter` for all of them, `syscalls:sys_enter_<name>` for each
//! of [`DESIGN_SYSCALLS`]) through one `perf_event_open` counter group, so that a loop can
//! say how many it made per tick and that it made none beyond those its design names.
//!
//! The group is opened on the first [`SyscallCounts::now`] (a loop's warm-up snapshot) for
//! the calling thread, the loop's; a snapshot is one `read` of the group. It needs the
//! tracepoints (tracefs at `/sys/kernel/tracing`, which the launcher mounts) and the right to
//! count them (root, or `kernel.perf_event_paranoid` at -1): without them every snapshot says
//! `available: false`, and [`SyscallCounts::open_error`] says why.

use std::sync::OnceLock;

/// The system calls the loop's design calls for (see docs/hygiene.md), in the order of
/// [`SyscallCounts::by_kind`]:
/// - `clock_nanosleep`: a realtime stage's sleep until its tick (the plant) or its release
///   (the observer and the controller);
/// - `sched_yield`: a look of a lockstep stage's spin (it yields between two looks);
/// - `epoll_wait`, `timerfd_settime`: a wait on an input's event with its deadline, when the
///   input was not there by the end of the spin;
/// - `recvfrom`: the drain of the event's listener after such a wait;
/// - `sendto`: a notification whose listener had drained the previous one (someone waits);
/// - `sched_setparam`: a hand-off design's plant, which drops below the stages while it waits
///   for the command and takes its priority back after (two a tick);
/// - `read`: the timerfd's expiry, read when a wait reached its deadline (a late input).
pub const DESIGN_SYSCALLS: [&str; 8] = [
    "clock_nanosleep",
    "sched_yield",
    "epoll_wait",
    "timerfd_settime",
    "recvfrom",
    "sendto",
    "sched_setparam",
    "read",
];

/// The index of `read` in [`DESIGN_SYSCALLS`]: a snapshot's own `read` of the counters is one.
const READ_KIND: usize = 7;

/// The system calls a snapshot of [`crate::Hygiene::now`] makes itself (`getrusage`, and the
/// counter group's `read`): counted between two snapshots, taken off by
/// [`SyscallCounts::since`].
pub const SNAPSHOT_SYSCALLS: u64 = 2;

/// Where tracefs is.
/// Where tracefs is mounted (and where [`mount_tracefs`] mounts it).
pub const TRACEFS: &str = "/sys/kernel/tracing";

/// Mounts tracefs at [`TRACEFS`] unless it is there (it gives the tracepoints' ids); true
/// when this call mounted it. Needs root (CAP_SYS_ADMIN).
pub fn mount_tracefs() -> std::io::Result<bool> {
    if std::path::Path::new(TRACEFS).join("instances").is_dir() {
        return Ok(false);
    }
    let target = std::ffi::CString::new(TRACEFS).expect("no NUL");
    let kind = std::ffi::CString::new("tracefs").expect("no NUL");
    let src = std::ffi::CString::new("nodev").expect("no NUL");
    // SAFETY: three valid NUL-terminated strings and no data.
    let rc = unsafe {
        libc::mount(
            src.as_ptr(),
            target.as_ptr(),
            kind.as_ptr(),
            0,
            std::ptr::null(),
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(true)
}

/// The system calls of this thread so far, or between two snapshots.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SyscallCounts {
    /// False when the counters could not be opened (then every count is 0).
    pub available: bool,
    /// Every system call entered.
    pub total: u64,
    /// Of `total`, each of [`DESIGN_SYSCALLS`].
    pub by_kind: [u64; DESIGN_SYSCALLS.len()],
}

/// The counter group: its leader's descriptor, or why it could not be opened.
static GROUP: OnceLock<Result<i32, String>> = OnceLock::new();

/// `perf_event_attr` (128 bytes, `PERF_ATTR_SIZE_VER7`) for tracepoint `id`, read as a group.
fn attr(id: u64) -> [u64; 16] {
    const PERF_TYPE_TRACEPOINT: u64 = 2;
    const PERF_FORMAT_GROUP: u64 = 1 << 3;
    let mut a = [0u64; 16];
    a[0] = PERF_TYPE_TRACEPOINT | (128 << 32); // type, size
    a[1] = id; // config
    a[4] = PERF_FORMAT_GROUP; // read_format (flags: all 0, i.e. enabled, kernel counted)
    a
}

fn tracepoint_id(path: &str) -> Result<u64, String> {
    let full = format!("{TRACEFS}/events/{path}/id");
    let text = std::fs::read_to_string(&full).map_err(|e| format!("{full}: {e}"))?;
    text.trim()
        .parse()
        .map_err(|_| format!("{full}: not a number: {text:?}"))
}

fn perf_event_open(id: u64, group: i32) -> Result<i32, String> {
    /// `PERF_FLAG_FD_CLOEXEC` (linux/perf_event.h).
    const PERF_FLAG_FD_CLOEXEC: libc::c_ulong = 1 << 3;
    let a = attr(id);
    // SAFETY: a valid perf_event_attr of the size it says; this thread (pid 0), any CPU.
    let fd = unsafe {
        libc::syscall(
            libc::SYS_perf_event_open,
            a.as_ptr(),
            0,
            -1,
            group,
            PERF_FLAG_FD_CLOEXEC,
        )
    };
    if fd < 0 {
        return Err(format!(
            "perf_event_open: {}",
            std::io::Error::last_os_error()
        ));
    }
    i32::try_from(fd).map_err(|_| "perf_event_open: descriptor out of range".into())
}

fn open_group() -> Result<i32, String> {
    // A machine just booted has no tracefs mounted: without it there are no ids.
    mount_tracefs().map_err(|e| format!("mounting tracefs at {TRACEFS}: {e}"))?;
    let leader = perf_event_open(tracepoint_id("raw_syscalls/sys_enter")?, -1)?;
    for name in DESIGN_SYSCALLS {
        let opened = tracepoint_id(&format!("syscalls/sys_enter_{name}"))
            .and_then(|id| perf_event_open(id, leader));
        if let Err(e) = opened {
            // SAFETY: our own descriptor; the members opened so far close with it.
            unsafe { libc::close(leader) };
            return Err(format!("sys_enter_{name}: {e}"));
        }
    }
    Ok(leader)
}

impl SyscallCounts {
    /// Opens the counters for the calling thread unless they are open (or failed to open).
    pub fn open() {
        GROUP.get_or_init(open_group);
    }

    /// This thread's counts now (the first call opens the counters, for this thread).
    pub fn now() -> Self {
        let Ok(fd) = GROUP.get_or_init(open_group) else {
            return Self::default();
        };
        // The group's read: its number of counters, then each count, the leader's first.
        let mut buf = [0u64; 2 + DESIGN_SYSCALLS.len()];
        // SAFETY: reads at most the buffer's size into it.
        let n = unsafe { libc::read(*fd, buf.as_mut_ptr().cast(), core::mem::size_of_val(&buf)) };
        if usize::try_from(n).ok() != Some(core::mem::size_of_val(&buf))
            || buf[0] != DESIGN_SYSCALLS.len() as u64 + 1
        {
            return Self::default();
        }
        let mut by_kind = [0; DESIGN_SYSCALLS.len()];
        by_kind.copy_from_slice(&buf[2..]);
        Self {
            available: true,
            total: buf[1],
            by_kind,
        }
    }

    /// Why the counters could not be opened (none when they were, or before the first
    /// [`SyscallCounts::now`]).
    pub fn open_error() -> Option<String> {
        GROUP.get().and_then(|g| g.as_ref().err().cloned())
    }

    /// The calls between `before` and `self` (a later snapshot of the same thread), less the
    /// later snapshot's own ([`SNAPSHOT_SYSCALLS`]). Unavailable when either was.
    pub fn since(&self, before: &SyscallCounts) -> Self {
        if !(self.available && before.available) {
            return Self::default();
        }
        let mut by_kind = [0; DESIGN_SYSCALLS.len()];
        for (d, (a, b)) in by_kind
            .iter_mut()
            .zip(self.by_kind.iter().zip(&before.by_kind))
        {
            *d = a.saturating_sub(*b);
        }
        // The later snapshot's `read` of the counters.
        by_kind[READ_KIND] = by_kind[READ_KIND].saturating_sub(1);
        Self {
            available: true,
            total: self
                .total
                .saturating_sub(before.total)
                .saturating_sub(SNAPSHOT_SYSCALLS),
            by_kind,
        }
    }

    /// The calls that are none of [`DESIGN_SYSCALLS`].
    pub fn outside_design(&self) -> u64 {
        self.total.saturating_sub(self.by_kind.iter().sum())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn since_takes_off_the_snapshot_and_keeps_the_kinds() {
        let a = SyscallCounts {
            available: true,
            total: 10,
            by_kind: [1, 0, 0, 0, 0, 0, 0, 5],
        };
        let b = SyscallCounts {
            available: true,
            total: 10 + 7 + SNAPSHOT_SYSCALLS,
            by_kind: [4, 1, 0, 0, 0, 0, 0, 6],
        };
        let d = b.since(&a);
        assert_eq!((d.total, d.by_kind[0], d.by_kind[1]), (7, 3, 1));
        assert_eq!(d.by_kind[READ_KIND], 0, "the snapshot's own read");
        assert_eq!(DESIGN_SYSCALLS[READ_KIND], "read");
        assert_eq!(d.outside_design(), 3);
        assert!(!b.since(&SyscallCounts::default()).available);
    }

    #[test]
    fn the_attribute_is_a_group_read_tracepoint() {
        let a = attr(42);
        assert_eq!(a[0] & 0xffff_ffff, 2);
        assert_eq!(a[0] >> 32, 128);
        assert_eq!((a[1], a[4]), (42, 8));
        assert_eq!(core::mem::size_of_val(&a), 128);
    }
}
