//! Individual real-time setup steps. Each returns `Result<_, RtError>`; none panics on refusal.

use std::fs::File;
use std::io::{Read, Write};

/// Path of the PM-QoS CPU DMA latency request file.
pub const DMA_LATENCY_PATH: &str = "/dev/cpu_dma_latency";

/// Safety margin that [`prefault_stack`] leaves untouched below the prefaulted region.
const STACK_MARGIN_BYTES: usize = 64 * 1024;

/// Why a real-time setup step was refused.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The operating system refused the call; `source` holds errno (e.g. `EPERM` without
    /// `CAP_SYS_NICE`, `ENOMEM` when `RLIMIT_MEMLOCK` is too small).
    #[error("{op} failed: {source}")]
    Os {
        /// The call that failed, e.g. `"sched_setscheduler(SCHED_FIFO, 80)"`.
        op: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The requested `SCHED_FIFO` priority is outside the range the kernel accepts.
    #[error("SCHED_FIFO priority {priority} outside {min}..={max}")]
    InvalidPriority {
        /// Requested priority.
        priority: i32,
        /// Lowest FIFO priority (1 on Linux).
        min: i32,
        /// Highest FIFO priority (99 on Linux).
        max: i32,
    },
    /// The requested core is not in this process's allowed CPU set.
    #[error("core {core} is not available (allowed cores: {available:?})")]
    NoSuchCore {
        /// Requested core.
        core: usize,
        /// Cores in the current affinity mask.
        available: Vec<usize>,
    },
    /// The requested nice value is outside `-20..=19`.
    #[error("nice {nice} outside -20..=19")]
    InvalidNice {
        /// Requested nice value.
        nice: i32,
    },
    /// [`prefault_stack`] was asked for more stack than the thread has left.
    #[error("cannot prefault {requested} bytes of stack: only about {available} bytes remain")]
    StackTooSmall {
        /// Requested bytes.
        requested: usize,
        /// Bytes left between the current stack pointer and the stack's end, minus a margin.
        available: usize,
    },
}

impl RtError {
    pub(crate) fn os(op: impl Into<String>) -> Self {
        RtError::Os {
            op: op.into(),
            source: std::io::Error::last_os_error(),
        }
    }

    /// The raw OS errno, if this is an OS refusal.
    pub fn raw_os_error(&self) -> Option<i32> {
        match self {
            RtError::Os { source, .. } => source.raw_os_error(),
            _ => None,
        }
    }
}

/// Scheduling policy of a thread as reported by [`current_scheduler`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SchedPolicy {
    /// `SCHED_OTHER` (CFS/EEVDF).
    Other,
    /// `SCHED_FIFO` with its static priority.
    Fifo(i32),
    /// `SCHED_RR` with its static priority.
    RoundRobin(i32),
    /// Any other policy number (BATCH, IDLE, DEADLINE).
    Unknown(i32),
}

/// Switches the calling thread to `SCHED_FIFO` at `priority` (1..=99) with
/// `sched_setscheduler(0, ...)`. Threads it spawns afterwards inherit the policy.
///
/// Needs `CAP_SYS_NICE` (or an `RLIMIT_RTPRIO`); refused with `EPERM` otherwise.
/// A FIFO thread must block between ticks: one that is busy for more than
/// `/proc/sys/kernel/sched_rt_runtime_us` per second gets throttled (50 ms on this machine).
pub fn set_fifo(priority: i32) -> Result<(), RtError> {
    // SAFETY: plain syscalls without pointers.
    let (min, max) = unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    };
    if priority < min || priority > max {
        return Err(RtError::InvalidPriority { priority, min, max });
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(RtError::os(format!(
            "sched_setscheduler(SCHED_FIFO, {priority})"
        )));
    }
    Ok(())
}

/// Changes the static priority of the calling thread, already under `SCHED_FIFO`, to
/// `priority` with one `sched_setparam(0, ...)` (no range check: the caller checked it once):
/// cheap enough to call twice a tick. Lowering it below a runnable thread of the CPU hands the
/// CPU to that thread at once (`sched(7)`: a thread whose priority is lowered goes to the front
/// of its new priority's list, behind every higher one).
#[inline]
pub fn set_fifo_priority(priority: i32) -> Result<(), RtError> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setparam(0, &param) } != 0 {
        return Err(RtError::os(format!("sched_setparam({priority})")));
    }
    Ok(())
}

/// Returns the calling thread to `SCHED_OTHER` (priority 0).
pub fn set_normal() -> Result<(), RtError> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
        return Err(RtError::os("sched_setscheduler(SCHED_OTHER, 0)"));
    }
    Ok(())
}

/// The strongest nice value the kernel accepts (`-20`).
pub const NICE_MIN: i32 = -20;

/// Sets the calling thread's nice value (`-20..=19`) with `setpriority(PRIO_PROCESS, 0, ..)`,
/// which on Linux names the calling thread. Processes and threads it creates afterwards
/// inherit it. A negative value needs `CAP_SYS_NICE` (refused with `EACCES` otherwise).
///
/// Nice weighs a `SCHED_OTHER` thread against the other `SCHED_OTHER` threads of its CPU
/// (at -20 it gets about 98 % of a CPU shared with two busy nice-0 threads); `SCHED_FIFO`
/// threads ignore it and run first. Unlike a FIFO priority it can never be throttled.
pub fn set_nice(nice: i32) -> Result<(), RtError> {
    if !(NICE_MIN..=19).contains(&nice) {
        return Err(RtError::InvalidNice { nice });
    }
    // SAFETY: plain syscall without pointers; who 0 is the calling thread.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
        return Err(RtError::os(format!("setpriority(PRIO_PROCESS, 0, {nice})")));
    }
    Ok(())
}

/// The calling thread's nice value.
pub fn current_nice() -> Result<i32, RtError> {
    // getpriority returns -1 for nice -1 as well as for an error: tell them apart by errno.
    // SAFETY: errno is thread-local; the syscall takes no pointers.
    unsafe { *libc::__errno_location() = 0 };
    let nice = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
    if nice == -1 && std::io::Error::last_os_error().raw_os_error() != Some(0) {
        return Err(RtError::os("getpriority(PRIO_PROCESS, 0)"));
    }
    Ok(nice)
}

/// The calling thread's scheduling policy and priority.
pub fn current_scheduler() -> Result<SchedPolicy, RtError> {
    // SAFETY: pid 0 is the calling thread.
    let policy = unsafe { libc::sched_getscheduler(0) };
    if policy < 0 {
        return Err(RtError::os("sched_getscheduler"));
    }
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is writable.
    if unsafe { libc::sched_getparam(0, &mut param) } != 0 {
        return Err(RtError::os("sched_getparam"));
    }
    Ok(match policy {
        libc::SCHED_OTHER => SchedPolicy::Other,
        libc::SCHED_FIFO => SchedPolicy::Fifo(param.sched_priority),
        libc::SCHED_RR => SchedPolicy::RoundRobin(param.sched_priority),
        other => SchedPolicy::Unknown(other),
    })
}

/// Pins the calling thread to `core` with `sched_setaffinity`.
///
/// Any online CPU may be named, whatever the thread's present mask: a process started by a
/// launcher that keeps itself off the loop's CPUs (and so is allowed only the others, a mask
/// its children inherit) must still reach the CPU its design gives it. Refused with
/// [`RtError::NoSuchCore`] when the core is not online (checked first, so the error names
/// the online cores), and with the system's error when a cpuset forbids it.
pub fn pin_to_core(core: usize) -> Result<(), RtError> {
    let available = online_cpus();
    if !available.contains(&core) {
        return Err(RtError::NoSuchCore { core, available });
    }
    // SAFETY: a zeroed cpu_set_t is the empty set; `core` is below CPU_SETSIZE (online).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(core, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(RtError::os(format!("sched_setaffinity(core {core})")));
        }
    }
    Ok(())
}

/// The online CPUs (`/sys/devices/system/cpu/online`, e.g. `0-1`), else 0 to
/// `_SC_NPROCESSORS_ONLN - 1`.
pub fn online_cpus() -> Vec<usize> {
    if let Ok(text) = std::fs::read_to_string("/sys/devices/system/cpu/online") {
        if let Some(cpus) = parse_cpu_list(text.trim()) {
            return cpus;
        }
    }
    // SAFETY: plain sysconf.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.max(1) as usize;
    (0..n).collect()
}

/// A kernel CPU list (`0-3,5,7-8`); `None` when it does not parse or names a CPU at or above
/// CPU_SETSIZE.
fn parse_cpu_list(text: &str) -> Option<Vec<usize>> {
    let mut out = Vec::new();
    for part in text.split(',').filter(|p| !p.is_empty()) {
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => (a.parse::<usize>().ok()?, b.parse::<usize>().ok()?),
            None => {
                let a = part.parse::<usize>().ok()?;
                (a, a)
            }
        };
        if a > b || b >= libc::CPU_SETSIZE as usize {
            return None;
        }
        out.extend(a..=b);
    }
    (!out.is_empty()).then_some(out)
}

/// Locks all current and future pages of the process in RAM: `mlockall(MCL_CURRENT | MCL_FUTURE)`.
///
/// Call it before creating the iceoryx2 node so that the shared-memory segments mapped later
/// are locked too (`MCL_FUTURE`). Refused with `ENOMEM`/`EPERM` when `RLIMIT_MEMLOCK` is too
/// small for an unprivileged process.
pub fn lock_memory() -> Result<(), RtError> {
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(RtError::os("mlockall(MCL_CURRENT | MCL_FUTURE)"));
    }
    Ok(())
}

/// Bytes of stack left below the current stack pointer of the calling thread (approximate).
fn stack_bytes_remaining() -> Option<usize> {
    // SAFETY: pthread_getattr_np fills `attr` for the calling thread; we destroy it afterwards.
    unsafe {
        let mut attr: libc::pthread_attr_t = core::mem::zeroed();
        if libc::pthread_getattr_np(libc::pthread_self(), &mut attr) != 0 {
            return None;
        }
        let mut addr: *mut libc::c_void = core::ptr::null_mut();
        let mut size: libc::size_t = 0;
        let rc = libc::pthread_attr_getstack(&attr, &mut addr, &mut size);
        libc::pthread_attr_destroy(&mut attr);
        if rc != 0 {
            return None;
        }
        let marker = 0u8;
        let sp = core::ptr::addr_of!(marker) as usize;
        sp.checked_sub(addr as usize)
    }
}

#[inline(never)]
fn touch_stack(remaining: usize) {
    const CHUNK: usize = 16 * 1024;
    let mut buf = [0u8; CHUNK];
    let mut i = 0;
    while i < CHUNK {
        // SAFETY: in-bounds volatile write so the page is really faulted in.
        unsafe { core::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
        i += 4096;
    }
    if remaining > CHUNK {
        touch_stack(remaining - CHUNK);
    }
    // Used after the recursive call: keeps the frame alive (no tail call, no elision).
    std::hint::black_box(&buf);
}

/// Touches `bytes` of the calling thread's stack below the current frame so that those pages
/// are faulted in now (and, after [`lock_memory`], stay resident) instead of page-faulting in
/// the real-time loop.
///
/// Refused with [`RtError::StackTooSmall`] when the thread does not have `bytes` (plus a 64 KiB
/// margin) of stack left; the main thread's stack is `RLIMIT_STACK` (8 MiB by default), a
/// spawned thread's is 2 MiB unless set with `std::thread::Builder::stack_size`.
pub fn prefault_stack(bytes: usize) -> Result<(), RtError> {
    if bytes == 0 {
        return Ok(());
    }
    let available = stack_bytes_remaining()
        .map(|r| r.saturating_sub(STACK_MARGIN_BYTES))
        .unwrap_or(0);
    if bytes > available {
        return Err(RtError::StackTooSmall {
            requested: bytes,
            available,
        });
    }
    touch_stack(bytes);
    Ok(())
}

/// Sets the calling thread's timer slack with `prctl(PR_SET_TIMERSLACK, ns)`.
///
/// `SCHED_OTHER` threads default to 50 us of slack: every timed sleep or `epoll_wait` timeout
/// may fire up to that late. 1 ns is the smallest value (0 means "reset to the default").
/// `SCHED_FIFO` threads ignore slack.
pub fn set_timer_slack_ns(ns: u64) -> Result<(), RtError> {
    // SAFETY: prctl with integer arguments.
    if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) } != 0 {
        return Err(RtError::os(format!("prctl(PR_SET_TIMERSLACK, {ns})")));
    }
    Ok(())
}

/// Holds a PM-QoS request on `/dev/cpu_dma_latency` for as long as it lives.
///
/// With 0 written, idle CPUs stay out of deep C-states, which cuts the wake-up latency of a
/// cross-core notification (measured on this machine: ~27 us per hop without, ~8-10 us with).
/// The request is withdrawn when the guard is dropped (the file is closed).
#[derive(Debug)]
pub struct DmaLatencyGuard {
    file: File,
    latency_us: i32,
}

impl DmaLatencyGuard {
    /// Opens `/dev/cpu_dma_latency` and writes `max_latency_us` (as a binary `i32`).
    pub fn new(max_latency_us: i32) -> Result<Self, RtError> {
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(DMA_LATENCY_PATH)
            .map_err(|source| RtError::Os {
                op: format!("open({DMA_LATENCY_PATH})"),
                source,
            })?;
        file.write_all(&max_latency_us.to_ne_bytes())
            .map_err(|source| RtError::Os {
                op: format!("write({DMA_LATENCY_PATH}, {max_latency_us})"),
                source,
            })?;
        Ok(Self {
            file,
            latency_us: max_latency_us,
        })
    }

    /// Requests zero exit latency (the usual real-time setting).
    pub fn zero() -> Result<Self, RtError> {
        Self::new(0)
    }

    /// The latency this guard requested, in us.
    pub fn requested_us(&self) -> i32 {
        self.latency_us
    }

    /// The file held open (kept only for its lifetime).
    pub fn file(&self) -> &File {
        &self.file
    }
}

/// Reads the currently effective system-wide CPU DMA latency target (us) from
/// `/dev/cpu_dma_latency` (the minimum over all open requests; 2000000000 when none).
pub fn read_dma_latency_us() -> Result<i32, RtError> {
    let mut f = File::open(DMA_LATENCY_PATH).map_err(|source| RtError::Os {
        op: format!("open({DMA_LATENCY_PATH})"),
        source,
    })?;
    let mut buf = [0u8; 4];
    f.read_exact(&mut buf).map_err(|source| RtError::Os {
        op: format!("read({DMA_LATENCY_PATH})"),
        source,
    })?;
    Ok(i32::from_ne_bytes(buf))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_priority_is_rejected_without_syscall() {
        assert!(matches!(
            set_fifo(0),
            Err(RtError::InvalidPriority { priority: 0, .. })
        ));
        assert!(matches!(
            set_fifo(1000),
            Err(RtError::InvalidPriority { .. })
        ));
    }

    /// Needs the permission to use SCHED_FIFO (root or CAP_SYS_NICE), as the real-time loop
    /// does: without it this test fails and says so.
    #[test]
    fn fifo_is_set_and_left() {
        // Run in a scratch thread so the test harness thread keeps its policy.
        std::thread::spawn(|| {
            set_fifo(1).unwrap_or_else(|e| {
                panic!("this test needs SCHED_FIFO (root or CAP_SYS_NICE): {e}")
            });
            assert_eq!(current_scheduler().unwrap(), SchedPolicy::Fifo(1));
            // The per-tick priority change keeps the policy and changes the priority only.
            set_fifo_priority(3).unwrap();
            assert_eq!(current_scheduler().unwrap(), SchedPolicy::Fifo(3));
            set_fifo_priority(1).unwrap();
            assert_eq!(current_scheduler().unwrap(), SchedPolicy::Fifo(1));
            assert!(set_fifo_priority(100).is_err());
            set_normal().unwrap();
            assert_eq!(current_scheduler().unwrap(), SchedPolicy::Other);
        })
        .join()
        .unwrap();
    }

    /// Needs CAP_SYS_NICE for the negative value (root, as the loop): without it this test
    /// fails and says so.
    #[test]
    fn nice_is_set_per_thread_and_inherited() {
        assert!(matches!(
            set_nice(-21),
            Err(RtError::InvalidNice { nice: -21 })
        ));
        assert!(matches!(
            set_nice(20),
            Err(RtError::InvalidNice { nice: 20 })
        ));
        std::thread::spawn(|| {
            set_nice(-5).unwrap_or_else(|e| {
                panic!("this test needs CAP_SYS_NICE (root) for a negative nice: {e}")
            });
            assert_eq!(current_nice().unwrap(), -5);
            // A thread spawned now inherits it.
            let child = std::thread::spawn(|| current_nice().unwrap())
                .join()
                .unwrap();
            assert_eq!(child, -5);
            set_nice(3).unwrap();
            assert_eq!(current_nice().unwrap(), 3);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn cpu_lists_parse_as_the_kernel_writes_them() {
        assert_eq!(parse_cpu_list("0-1"), Some(vec![0, 1]));
        assert_eq!(parse_cpu_list("0,2-4,7"), Some(vec![0, 2, 3, 4, 7]));
        assert_eq!(parse_cpu_list("3"), Some(vec![3]));
        for bad in ["", "a", "2-1", "0-", "99999"] {
            assert_eq!(parse_cpu_list(bad), None, "{bad:?}");
        }
    }

    /// A thread allowed only the first CPU (as a child of a launcher off the loop's CPUs
    /// is) still pins itself to the last online one.
    #[test]
    fn pin_reaches_a_core_outside_the_present_mask() {
        let last = *online_cpus().last().unwrap();
        std::thread::spawn(move || {
            // SAFETY: the mask of this thread set to CPU 0 alone.
            unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(0, &mut set);
                assert_eq!(
                    libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set),
                    0
                );
            }
            pin_to_core(last).unwrap();
            // SAFETY: sched_getcpu.
            assert_eq!(unsafe { libc::sched_getcpu() }, last as i32);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn pin_to_missing_core_is_refused() {
        let err = pin_to_core(100_000).unwrap_err();
        assert!(
            matches!(err, RtError::NoSuchCore { core: 100_000, .. }),
            "{err}"
        );
    }

    #[test]
    fn pin_to_an_allowed_core_works() {
        std::thread::spawn(|| {
            let cores = core_affinity::get_core_ids().unwrap();
            let last = cores.last().unwrap().id;
            pin_to_core(last).unwrap();
            let now: Vec<usize> = core_affinity::get_core_ids()
                .unwrap()
                .into_iter()
                .map(|c| c.id)
                .collect();
            assert_eq!(now, vec![last]);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn prefault_stack_within_and_beyond_the_stack() {
        std::thread::Builder::new()
            .stack_size(1024 * 1024)
            .spawn(|| {
                prefault_stack(0).unwrap();
                prefault_stack(256 * 1024).unwrap();
                let err = prefault_stack(64 * 1024 * 1024).unwrap_err();
                assert!(matches!(err, RtError::StackTooSmall { .. }), "{err}");
            })
            .unwrap()
            .join()
            .unwrap();
    }

    #[test]
    fn timer_slack_can_be_set() {
        std::thread::spawn(|| {
            set_timer_slack_ns(1).unwrap();
            // SAFETY: prctl query.
            let slack = unsafe { libc::prctl(libc::PR_GET_TIMERSLACK, 0, 0, 0, 0) };
            assert_eq!(slack, 1);
        })
        .join()
        .unwrap();
    }

    /// Needs write access to /dev/cpu_dma_latency (root), as the launcher has: without it
    /// this test fails and says so.
    #[test]
    fn dma_latency_guard_holds_and_releases() {
        let guard = DmaLatencyGuard::zero().unwrap_or_else(|e| {
            panic!("this test needs write access to {DMA_LATENCY_PATH} (root): {e}")
        });
        assert_eq!(guard.requested_us(), 0);
        assert_eq!(read_dma_latency_us().unwrap(), 0);
        drop(guard);
        // Another process may hold its own request; only check that it reads.
        let after = read_dma_latency_us().unwrap();
        assert!(after >= 0);
    }
}
