//! Background load for soaks: a built-in CPU and memory burner, and `stress-ng`'s command
//! line when it is installed.
//!
//! The built-in load runs `threads` threads (default: one per CPU), each writing its own
//! buffer (default 64 MiB) over and over with a stride (default 64 bytes, one cache line, so
//! it pollutes the caches and loads the memory bus), until stopped. Each thread puts itself
//! under normal scheduling (`SCHED_OTHER`, even when spawned from a SCHED_FIFO thread) at
//! nice 10: it competes with normal-priority processes such as the monitor, while the
//! SCHED_FIFO loop processes preempt it. The threads inherit the caller's CPU affinity.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Bytes written between two looks at the stop flag.
const CHUNK: usize = 1 << 20;

/// Why the built-in stress could not start.
#[derive(Debug, thiserror::Error)]
pub enum StressError {
    /// The configuration is unusable.
    #[error("invalid stress configuration: {0}")]
    Config(String),
    /// A thread could not be spawned.
    #[error("cannot spawn stress thread {thread}: {source}")]
    Spawn {
        /// The thread's number.
        thread: usize,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A thread could not set its scheduling (policy or nice value).
    #[error("stress thread {thread}: {what}: {source}")]
    Setup {
        /// The thread's number.
        thread: usize,
        /// The call that failed.
        what: &'static str,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}

/// The built-in stress's configuration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StressConfig {
    /// Threads (default: `std::thread::available_parallelism`).
    pub threads: usize,
    /// Buffer per thread, bytes (default 64 MiB).
    pub buffer_bytes: usize,
    /// Distance between two written bytes (default 64).
    pub stride: usize,
    /// Nice value of the threads (default 10).
    pub nice: i32,
}

impl Default for StressConfig {
    fn default() -> Self {
        Self {
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            buffer_bytes: 64 << 20,
            stride: 64,
            nice: 10,
        }
    }
}

/// What the threads did, returned by [`StressHandle::stop`].
#[derive(Debug, Clone, PartialEq)]
pub struct StressSummary {
    /// Threads that ran.
    pub threads: usize,
    /// Complete passes over the buffers, all threads.
    pub passes: u64,
    /// Bytes written (one per stride step), all threads.
    pub writes: u64,
    /// From start to stop request.
    pub ran_for: Duration,
    /// From stop request until every thread had exited.
    pub stop_latency: Duration,
    /// The nice value each thread read back after setting it.
    pub nice: Vec<i32>,
}

/// Running built-in stress; stopping (or dropping) it stops and joins the threads.
#[derive(Debug)]
pub struct StressHandle {
    stop: Arc<AtomicBool>,
    writes: Arc<AtomicU64>,
    threads: Vec<JoinHandle<u64>>,
    nice: Vec<i32>,
    tids: Vec<i32>,
    started: Instant,
}

/// `gettid(2)`.
fn gettid() -> libc::pid_t {
    // SAFETY: gettid has no preconditions.
    unsafe { libc::syscall(libc::SYS_gettid) as libc::pid_t }
}

type Setup = Result<(i32, i32), (&'static str, std::io::Error)>;

/// Puts the calling thread under SCHED_OTHER at `nice`; returns its tid and the nice value
/// read back.
fn set_normal_scheduling(nice: i32) -> Setup {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; param is a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
        return Err((
            "sched_setscheduler(SCHED_OTHER)",
            std::io::Error::last_os_error(),
        ));
    }
    let tid = gettid() as libc::id_t;
    // On Linux the nice value is per thread: PRIO_PROCESS with a tid sets only that thread.
    // SAFETY: plain syscall on our own thread.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) } != 0 {
        return Err(("setpriority", std::io::Error::last_os_error()));
    }
    // getpriority may legitimately return -1: clear errno first.
    // SAFETY: errno location is thread-local and valid.
    unsafe { *libc::__errno_location() = 0 };
    // SAFETY: plain syscall on our own thread.
    let got = unsafe { libc::getpriority(libc::PRIO_PROCESS, tid) };
    let err = std::io::Error::last_os_error();
    if got == -1 && err.raw_os_error().unwrap_or(0) != 0 {
        return Err(("getpriority", err));
    }
    Ok((tid as i32, got))
}

/// Writes `buf` with `stride` until `stop`; returns the complete passes.
fn burn(buf: &mut [u8], stride: usize, stop: &AtomicBool, writes: &AtomicU64) -> u64 {
    let mut passes = 0u64;
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    'outer: loop {
        for chunk in buf.chunks_mut(CHUNK) {
            if stop.load(Ordering::Relaxed) {
                break 'outer;
            }
            let mut n = 0u64;
            for b in chunk.iter_mut().step_by(stride) {
                x = x
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                *b = (x >> 56) as u8;
                n += 1;
            }
            std::hint::black_box(&mut *chunk);
            writes.fetch_add(n, Ordering::Relaxed);
        }
        passes += 1;
    }
    passes
}

/// Starts the built-in stress; returns once every thread has set its scheduling (an error if
/// one could not, after stopping the others).
pub fn start(config: &StressConfig) -> Result<StressHandle, StressError> {
    if config.threads == 0 {
        return Err(StressError::Config("threads must be at least 1".into()));
    }
    if config.stride == 0 || config.buffer_bytes == 0 {
        return Err(StressError::Config(
            "buffer_bytes and stride must be at least 1".into(),
        ));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let writes = Arc::new(AtomicU64::new(0));
    let (ready_tx, ready_rx) = mpsc::channel::<(usize, Setup)>();
    let mut handle = StressHandle {
        stop: stop.clone(),
        writes: writes.clone(),
        threads: Vec::with_capacity(config.threads),
        nice: vec![0; config.threads],
        tids: vec![0; config.threads],
        started: Instant::now(),
    };
    for i in 0..config.threads {
        let stop = stop.clone();
        let writes = writes.clone();
        let tx = ready_tx.clone();
        let (bytes, stride, nice) = (config.buffer_bytes, config.stride, config.nice);
        let spawned = std::thread::Builder::new()
            .name(format!("soak-stress-{i}"))
            .spawn(move || {
                let setup = set_normal_scheduling(nice);
                let ok = setup.is_ok();
                let _ = tx.send((i, setup));
                drop(tx);
                if !ok {
                    return 0;
                }
                let mut buf = vec![0u8; bytes];
                burn(&mut buf, stride, &stop, &writes)
            });
        match spawned {
            Ok(t) => handle.threads.push(t),
            Err(source) => {
                handle.shutdown();
                return Err(StressError::Spawn { thread: i, source });
            }
        }
    }
    drop(ready_tx);
    for _ in 0..config.threads {
        match ready_rx.recv() {
            Ok((i, Ok((tid, nice)))) => {
                handle.tids[i] = tid;
                handle.nice[i] = nice;
            }
            Ok((i, Err((what, source)))) => {
                handle.shutdown();
                return Err(StressError::Setup {
                    thread: i,
                    what,
                    source,
                });
            }
            Err(_) => break,
        }
    }
    handle.started = Instant::now();
    Ok(handle)
}

impl StressHandle {
    /// The flag the threads watch; setting it stops them (without joining).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Bytes written so far, all threads.
    pub fn writes(&self) -> u64 {
        self.writes.load(Ordering::Relaxed)
    }

    /// Threads running.
    pub fn threads(&self) -> usize {
        self.threads.len()
    }

    /// The threads' kernel thread ids (`/proc/self/task/TID`).
    pub fn tids(&self) -> &[i32] {
        &self.tids
    }

    /// Sets the stop flag and joins the threads; returns the passes done.
    fn shutdown(&mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.threads.drain(..).map(|t| t.join().unwrap_or(0)).sum()
    }

    /// Stops and joins the threads.
    pub fn stop(mut self) -> StressSummary {
        let ran_for = self.started.elapsed();
        let t0 = Instant::now();
        let threads = self.threads.len();
        let passes = self.shutdown();
        StressSummary {
            threads,
            passes,
            writes: self.writes(),
            ran_for,
            stop_latency: t0.elapsed(),
            nice: std::mem::take(&mut self.nice),
        }
    }
}

impl Drop for StressHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// `stress-ng` on `$PATH`, if installed.
pub fn find_stress_ng() -> Option<PathBuf> {
    crate::find_on_path("stress-ng")
}

/// `stress-ng`'s arguments: `--cpu N --vm 1 --vm-bytes 256M --timeout Ts` (T rounded up to
/// whole seconds, at least 1).
pub fn stress_ng_args(cpus: usize, timeout: Duration) -> Vec<String> {
    let secs = timeout.as_secs() + u64::from(timeout.subsec_nanos() > 0);
    vec![
        "--cpu".into(),
        cpus.to_string(),
        "--vm".into(),
        "1".into(),
        "--vm-bytes".into(),
        "256M".into(),
        "--timeout".into(),
        format!("{}s", secs.max(1)),
    ]
}

/// The command that runs `program` (`stress-ng`) with [`stress_ng_args`] under `nice -n
/// nice` (for the same placement as the built-in stress), stdin closed.
pub fn stress_ng_command(program: &Path, cpus: usize, timeout: Duration, nice: i32) -> Command {
    let mut c = Command::new("nice");
    c.arg("-n")
        .arg(nice.to_string())
        .arg(program)
        .args(stress_ng_args(cpus, timeout))
        .stdin(std::process::Stdio::null());
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procstat::sample_self;

    #[test]
    fn builtin_stress_burns_cpu_and_stops_promptly() {
        let config = StressConfig {
            threads: 2,
            buffer_bytes: 16 << 20,
            ..StressConfig::default()
        };
        let before = sample_self().unwrap();
        let h = start(&config).unwrap();
        assert_eq!(h.threads(), 2);
        let tids = h.tids().to_vec();
        for tid in &tids {
            assert!(Path::new(&format!("/proc/self/task/{tid}")).exists());
        }
        // The process's CPU time rises (at nice 10 this can take longer on a loaded
        // machine: wait up to 10 s for 0.3 s of CPU).
        let t0 = Instant::now();
        let used = loop {
            std::thread::sleep(Duration::from_millis(100));
            let used = sample_self().unwrap().cpu_total_s() - before.cpu_total_s();
            if used > 0.3 || t0.elapsed() > Duration::from_secs(10) {
                break used;
            }
        };
        assert!(used > 0.3, "CPU used {used} s");
        assert!(h.writes() > 0);
        let s = h.stop();
        assert!(s.stop_latency < Duration::from_millis(500), "{s:?}");
        assert_eq!(s.nice, vec![10, 10]);
        assert_eq!(s.threads, 2);
        assert!(s.writes >= s.passes * (16 << 20) / 64);
        assert!(s.ran_for >= Duration::from_millis(100));
        // Stopped: the threads are gone. A joined thread's task entry can outlive the join
        // for a moment (the join returns when the kernel clears the thread id, before the
        // task is reaped; seen once in a fresh-clone CI run): give it up to a second.
        let t0 = Instant::now();
        let alive = |tids: &[i32]| {
            tids.iter()
                .filter(|tid| Path::new(&format!("/proc/self/task/{tid}")).exists())
                .count()
        };
        while alive(&tids) > 0 && t0.elapsed() < Duration::from_secs(1) {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(
            alive(&tids),
            0,
            "threads {tids:?} still in /proc/self/task 1 s after the join"
        );
    }

    #[test]
    fn threads_leave_sched_fifo_of_their_spawner() {
        // From a SCHED_FIFO thread, the stress threads still run SCHED_OTHER. Needs the
        // permission to use SCHED_FIFO (root or CAP_SYS_NICE, as the real-time loop does):
        // without it this test fails and says so.
        let r = std::thread::spawn(|| {
            let param = libc::sched_param { sched_priority: 1 };
            // SAFETY: the calling thread, a valid param.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
                return None;
            }
            let h = start(&StressConfig {
                threads: 1,
                buffer_bytes: 1 << 20,
                ..StressConfig::default()
            })
            .unwrap();
            // SAFETY: plain query of a live thread of ours.
            let policy = unsafe { libc::sched_getscheduler(h.tids()[0]) };
            let mine = unsafe { libc::sched_getscheduler(0) };
            drop(h);
            Some((policy, mine))
        })
        .join()
        .unwrap();
        let (policy, mine) = r.expect(
            "this test needs SCHED_FIFO (root or CAP_SYS_NICE): sched_setscheduler was refused",
        );
        assert_eq!(mine, libc::SCHED_FIFO);
        assert_eq!(policy, libc::SCHED_OTHER);
    }

    #[test]
    fn default_config_and_errors() {
        let c = StressConfig::default();
        assert!(c.threads >= 1);
        assert_eq!((c.buffer_bytes, c.stride, c.nice), (64 << 20, 64, 10));
        assert!(matches!(
            start(&StressConfig {
                threads: 0,
                ..c.clone()
            }),
            Err(StressError::Config(_))
        ));
        assert!(matches!(
            start(&StressConfig { stride: 0, ..c }),
            Err(StressError::Config(_))
        ));
    }

    #[test]
    fn drop_stops_the_threads() {
        let h = start(&StressConfig {
            threads: 1,
            buffer_bytes: 1 << 20,
            ..StressConfig::default()
        })
        .unwrap();
        let flag = h.stop_flag();
        let t0 = Instant::now();
        drop(h);
        assert!(flag.load(Ordering::Relaxed));
        assert!(t0.elapsed() < Duration::from_millis(500));
    }

    #[test]
    fn stress_ng_command_line() {
        assert_eq!(
            stress_ng_args(4, Duration::from_secs(60)).join(" "),
            "--cpu 4 --vm 1 --vm-bytes 256M --timeout 60s"
        );
        assert_eq!(stress_ng_args(1, Duration::from_millis(1500))[7], "2s");
        assert_eq!(stress_ng_args(1, Duration::ZERO)[7], "1s");
        let c = stress_ng_command(
            Path::new("/usr/bin/stress-ng"),
            2,
            Duration::from_secs(5),
            10,
        );
        assert_eq!(c.get_program(), "nice");
        let args: Vec<_> = c
            .get_args()
            .map(|a| a.to_str().unwrap().to_owned())
            .collect();
        assert_eq!(
            args.join(" "),
            "-n 10 /usr/bin/stress-ng --cpu 2 --vm 1 --vm-bytes 256M --timeout 5s"
        );
        // Detection agrees with PATH.
        assert_eq!(find_stress_ng(), crate::find_on_path("stress-ng"));
    }
}
