//! Samples of a process from `/proc`: resident memory, open file descriptors, CPU time,
//! context switches and page faults, for tracking the loop processes over a soak.
//!
//! | field | source |
//! |---|---|
//! | `rss_bytes` | `/proc/PID/status` `VmRSS` (kB), else `/proc/PID/statm` resident pages |
//! | `open_fds` | the entries of `/proc/PID/fd`, but those on a flight dump being written |
//! | `flight_dump_fds` | the entries of `/proc/PID/fd` on a `flight-NN-*.nmpcrec` (open only while the monitor writes one out: not a leak) |
//! | `cpu_user_s`, `cpu_system_s` | `/proc/PID/stat` fields 14 and 15 (`utime`, `stime`, all threads), divided by `sysconf(_SC_CLK_TCK)` |
//! | `minor_faults`, `major_faults` | `/proc/PID/stat` fields 10 and 12 |
//! | `threads` | `/proc/PID/stat` field 20 |
//! | `voluntary_ctxt_switches`, `involuntary_ctxt_switches` | summed over `/proc/PID/task/*/status` (the process's `status` only counts its main thread) |
//!
//! A process that is gone (or whose `/proc` entry vanishes while it is read) gives
//! [`ProcError::Gone`] naming the pid and the file.

use std::path::{Path, PathBuf};

/// Why a process could not be sampled; every variant names the pid and the file.
#[derive(Debug, thiserror::Error)]
pub enum ProcError {
    /// The process does not exist (any more).
    #[error("process {pid} is gone ({} not found)", path.display())]
    Gone {
        /// The pid.
        pid: u32,
        /// The file that was not found.
        path: PathBuf,
    },
    /// A file could not be read (e.g. permission denied on another user's `fd`).
    #[error("process {pid}: cannot read {}: {source}", path.display())]
    Io {
        /// The pid.
        pid: u32,
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A file did not have the expected content.
    #[error("process {pid}: cannot parse {}: {what}", path.display())]
    Parse {
        /// The pid.
        pid: u32,
        /// The file.
        path: PathBuf,
        /// What was missing or malformed.
        what: String,
    },
}

impl ProcError {
    /// The pid the error is about.
    pub fn pid(&self) -> u32 {
        match self {
            Self::Gone { pid, .. } | Self::Io { pid, .. } | Self::Parse { pid, .. } => *pid,
        }
    }

    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            Self::Gone { path, .. } | Self::Io { path, .. } | Self::Parse { path, .. } => path,
        }
    }

    /// Whether the process is gone.
    pub fn is_gone(&self) -> bool {
        matches!(self, Self::Gone { .. })
    }
}

/// One sample of a process.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ProcSample {
    /// The pid.
    pub pid: u32,
    /// The state letter of `/proc/PID/stat` (`R`, `S`, `D`, `Z`, ...).
    pub state: char,
    /// Resident set size, bytes.
    pub rss_bytes: u64,
    /// Open file descriptors, but [`ProcSample::flight_dump_fds`].
    pub open_fds: u64,
    /// Open file descriptors on a flight recorder's dump (`flight-NN-REASON.nmpcrec`): the
    /// monitor holds one only while it writes the dump out, and a sample that falls then
    /// would read as one more fd at that interval.
    pub flight_dump_fds: u64,
    /// CPU time in user mode, s (all threads, live and exited).
    pub cpu_user_s: f64,
    /// CPU time in kernel mode, s (all threads, live and exited).
    pub cpu_system_s: f64,
    /// Threads.
    pub threads: u64,
    /// Voluntary context switches, summed over the live threads.
    pub voluntary_ctxt_switches: u64,
    /// Involuntary context switches, summed over the live threads.
    pub involuntary_ctxt_switches: u64,
    /// Minor page faults (all threads).
    pub minor_faults: u64,
    /// Major page faults (all threads).
    pub major_faults: u64,
}

/// Whether `target` (an fd's link) names a flight recorder's dump, `flight-NN-REASON.nmpcrec`.
fn is_flight_dump(target: &Path) -> bool {
    target
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with("flight-") && n.ends_with(".nmpcrec"))
}

impl ProcSample {
    /// User + system CPU time, s.
    pub fn cpu_total_s(&self) -> f64 {
        self.cpu_user_s + self.cpu_system_s
    }

    /// Whether the process is a zombie (exited, not yet reaped).
    pub fn is_zombie(&self) -> bool {
        self.state == 'Z'
    }
}

/// `sysconf(_SC_CLK_TCK)`: the unit of the CPU times of `/proc/PID/stat`, per second
/// (100 when sysconf fails).
pub fn clock_ticks_per_second() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as u64
    } else {
        100
    }
}

/// The time the hypervisor took from this machine's CPUs ("steal": a virtual CPU that was
/// ready to run but not running), summed over every CPU, s, from the `cpu` line of
/// `/proc/stat` (its eighth value, in `sysconf(_SC_CLK_TCK)` units). A host that throttles
/// its guest (a CPU quota of the VM) shows here; a bare-metal machine reads 0.
pub fn steal_s() -> Result<f64, std::io::Error> {
    let text = std::fs::read_to_string("/proc/stat")?;
    parse_steal(&text)
        .map(|t| t as f64 / clock_ticks_per_second() as f64)
        .ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "/proc/stat: no `cpu` line with a steal value",
            )
        })
}

/// The steal value (clock ticks) of the `cpu` line of a `/proc/stat` text.
fn parse_steal(text: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with("cpu "))?;
    line.split_whitespace().nth(8)?.parse().ok()
}

fn page_size() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let p = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    if p > 0 {
        p as u64
    } else {
        4096
    }
}

/// Samples the calling process.
pub fn sample_self() -> Result<ProcSample, ProcError> {
    sample(std::process::id())
}

/// Samples process `pid`.
pub fn sample(pid: u32) -> Result<ProcSample, ProcError> {
    let dir = PathBuf::from(format!("/proc/{pid}"));
    let stat_path = dir.join("stat");
    let stat = read(pid, &stat_path)?;
    let st = parse_stat(&stat).map_err(|what| ProcError::Parse {
        pid,
        path: stat_path.clone(),
        what,
    })?;
    let tck = clock_ticks_per_second() as f64;

    let status_path = dir.join("status");
    let status = read(pid, &status_path)?;
    let rss_bytes = match status_kb(&status, "VmRSS:") {
        Some(kb) => kb * 1024,
        None => {
            // Kernel threads and zombies have no VmRSS line; statm still answers.
            let statm_path = dir.join("statm");
            let statm = read(pid, &statm_path)?;
            let pages = statm
                .split_whitespace()
                .nth(1)
                .and_then(|v| v.parse::<u64>().ok())
                .ok_or_else(|| ProcError::Parse {
                    pid,
                    path: statm_path.clone(),
                    what: "no resident page count".into(),
                })?;
            pages * page_size()
        }
    };
    let (voluntary, involuntary) = ctxt_switches(pid, &dir, &status, &status_path)?;

    let fd_dir = dir.join("fd");
    let (mut open_fds, mut flight_dump_fds) = (0, 0);
    match std::fs::read_dir(&fd_dir) {
        Ok(entries) => {
            for e in entries.flatten() {
                // An fd closed between the listing and the link reads as a plain one.
                let dump = std::fs::read_link(e.path()).is_ok_and(|t| is_flight_dump(&t));
                flight_dump_fds += u64::from(dump);
                open_fds += u64::from(!dump);
            }
        }
        Err(e) => return Err(io_error(pid, &fd_dir, e)),
    }

    Ok(ProcSample {
        pid,
        state: st.state,
        rss_bytes,
        open_fds,
        flight_dump_fds,
        cpu_user_s: st.utime as f64 / tck,
        cpu_system_s: st.stime as f64 / tck,
        threads: st.threads,
        voluntary_ctxt_switches: voluntary,
        involuntary_ctxt_switches: involuntary,
        minor_faults: st.minflt,
        major_faults: st.majflt,
    })
}

fn io_error(pid: u32, path: &Path, e: std::io::Error) -> ProcError {
    // ESRCH: the process died between open and read.
    if e.kind() == std::io::ErrorKind::NotFound || e.raw_os_error() == Some(libc::ESRCH) {
        ProcError::Gone {
            pid,
            path: path.to_path_buf(),
        }
    } else {
        ProcError::Io {
            pid,
            path: path.to_path_buf(),
            source: e,
        }
    }
}

fn read(pid: u32, path: &Path) -> Result<String, ProcError> {
    std::fs::read_to_string(path).map_err(|e| io_error(pid, path, e))
}

/// Sum of the threads' counters, or the main thread's when the task list is unreadable.
fn ctxt_switches(
    pid: u32,
    dir: &Path,
    status: &str,
    status_path: &Path,
) -> Result<(u64, u64), ProcError> {
    let from = |text: &str, path: &Path| -> Result<(u64, u64), ProcError> {
        let get = |key: &str| {
            status_value(text, key).ok_or_else(|| ProcError::Parse {
                pid,
                path: path.to_path_buf(),
                what: format!("no {key} line"),
            })
        };
        Ok((
            get("voluntary_ctxt_switches:")?,
            get("nonvoluntary_ctxt_switches:")?,
        ))
    };
    let main = from(status, status_path)?;
    let Ok(tasks) = std::fs::read_dir(dir.join("task")) else {
        return Ok(main);
    };
    let (mut v, mut i, mut any) = (0u64, 0u64, false);
    for task in tasks.flatten() {
        let path = task.path().join("status");
        // A thread may exit while we list: skip it.
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let (tv, ti) = from(&text, &path)?;
        v += tv;
        i += ti;
        any = true;
    }
    Ok(if any { (v, i) } else { main })
}

struct Stat {
    state: char,
    minflt: u64,
    majflt: u64,
    utime: u64,
    stime: u64,
    threads: u64,
}

/// Parses `/proc/PID/stat`; the command name (field 2) may hold spaces and parentheses, so
/// the fields are counted from its last `)`.
fn parse_stat(text: &str) -> Result<Stat, String> {
    let close = text
        .rfind(')')
        .ok_or_else(|| "no ')' after the command name".to_owned())?;
    // Fields from 3 (state) on.
    let rest: Vec<&str> = text[close + 1..].split_whitespace().collect();
    let field = |n: usize| -> Result<&str, String> {
        rest.get(n - 3)
            .copied()
            .ok_or_else(|| format!("only {} fields", rest.len() + 2))
    };
    let num = |n: usize| -> Result<u64, String> {
        field(n)?
            .parse::<u64>()
            .map_err(|e| format!("field {n}: {e}"))
    };
    let state = field(3)?
        .chars()
        .next()
        .ok_or_else(|| "empty state".to_owned())?;
    Ok(Stat {
        state,
        minflt: num(10)?,
        majflt: num(12)?,
        utime: num(14)?,
        stime: num(15)?,
        threads: num(20)?,
    })
}

fn status_value(text: &str, key: &str) -> Option<u64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

fn status_kb(text: &str, key: &str) -> Option<u64> {
    status_value(text, key)
}

#[cfg(test)]
mod tests {
    #[test]
    fn steal_is_the_eighth_value_of_the_cpu_line() {
        let text = "cpu  41158 0 4617 44952 288 0 44 2028 0 0\ncpu0 20422 0 2056 22993 104 0 19 1028 0 0\n";
        assert_eq!(parse_steal(text), Some(2028));
        assert_eq!(parse_steal("cpu0 1 2 3 4 5 6 7 8\n"), None);
        assert_eq!(parse_steal("cpu  1 2 3\n"), None);
        assert!(steal_s().is_ok_and(|s| s >= 0.0));
    }

    use super::*;
    use std::process::{Command, Stdio};
    use std::time::{Duration, Instant};

    #[test]
    fn parses_stat_with_a_nasty_command_name() {
        let text = "1234 (a) b (c)) S 1 1234 1234 0 -1 4194304 99 0 7 0 250 30 0 0 20 0 3 0 \
                    289401 3133440 414 18446744073709551615 0 0 0 0 0 0 0 0 0 0 0 0 17 1 0 0\n";
        let s = parse_stat(text).unwrap();
        assert_eq!(s.state, 'S');
        assert_eq!((s.minflt, s.majflt), (99, 7));
        assert_eq!((s.utime, s.stime), (250, 30));
        assert_eq!(s.threads, 3);
        assert!(parse_stat("1234 (x").is_err());
        assert!(parse_stat("1234 (x) S 1 2").is_err());
    }

    #[test]
    fn samples_self() {
        let tck = clock_ticks_per_second();
        assert!(tck >= 100, "{tck}");
        let a = sample_self().unwrap();
        assert_eq!(a.pid, std::process::id());
        assert!(a.rss_bytes > 1 << 20, "{a:?}");
        assert!(a.open_fds >= 3, "{a:?}");
        assert!(a.threads >= 1);
        assert!(a.voluntary_ctxt_switches + a.involuntary_ctxt_switches > 0);
        assert!(a.minor_faults > 0);
        // Burn CPU until the (tick-granular) CPU time moves.
        let t0 = Instant::now();
        let mut x = 0u64;
        let b = loop {
            for i in 0..1_000_000u64 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(i));
            }
            let b = sample_self().unwrap();
            if b.cpu_total_s() >= a.cpu_total_s() + 0.05 || t0.elapsed() > Duration::from_secs(10) {
                break b;
            }
        };
        assert!(b.cpu_total_s() >= a.cpu_total_s() + 0.05, "{a:?} {b:?}");
        assert!(b.cpu_user_s >= a.cpu_user_s);
    }

    /// Spawns `sh -c script` and waits until it has exec'd `sleep`.
    fn spawn_sleeper(script: &str) -> std::process::Child {
        let child = Command::new("sh")
            .args(["-c", script])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let pid = child.id();
        let t0 = Instant::now();
        while std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default() != "sleep\n"
            && t0.elapsed() < Duration::from_secs(5)
        {
            std::thread::sleep(Duration::from_millis(5));
        }
        child
    }

    #[test]
    fn a_flight_dump_being_written_is_counted_apart_from_the_open_fds() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().display();
        let plain = spawn_sleeper("exec sleep 30");
        let script =
            format!("exec sleep 30 7>{d}/flight-03-bounds.nmpcrec 8>{d}/flight-notes.txt 9<{d}");
        let mut writing = spawn_sleeper(&script);
        let (p, w) = (sample(plain.id()).unwrap(), sample(writing.id()).unwrap());
        writing.kill().unwrap();
        writing.wait().unwrap();
        let mut plain = plain;
        plain.kill().unwrap();
        plain.wait().unwrap();
        assert_eq!(w.flight_dump_fds, 1, "{w:?}");
        assert_eq!(p.flight_dump_fds, 0, "{p:?}");
        // The other file and the directory are fds like any other.
        assert_eq!(w.open_fds, p.open_fds + 2, "{p:?} {w:?}");
        assert!(is_flight_dump(Path::new("/run/x/flight-12-stop.nmpcrec")));
        assert!(!is_flight_dump(Path::new("/run/x/record.nmpcrec")));
        assert!(!is_flight_dump(Path::new(
            "/run/x/flight-01-bounds.nmpcrec (deleted)"
        )));
    }

    #[test]
    fn samples_a_child_then_reports_it_gone() {
        // Both children inherit whatever non-close-on-exec fds the test runner was given;
        // the second one opens exactly 3 more.
        let mut child = spawn_sleeper("exec sleep 30");
        let mut more = spawn_sleeper("exec sleep 30 7</dev/null 8</dev/null 9</dev/null");
        let pid = child.id();
        let s = sample(pid).unwrap();
        let m = sample(more.id()).unwrap();
        more.kill().unwrap();
        more.wait().unwrap();
        assert_eq!(s.pid, pid);
        assert!(s.open_fds >= 3, "{s:?}"); // stdin, stdout, stderr at least
        assert_eq!(m.open_fds, s.open_fds + 3, "{s:?} {m:?}");
        assert_eq!(s.threads, 1);
        assert!(s.rss_bytes > 0 && s.rss_bytes < 64 << 20, "{s:?}");
        assert!(s.cpu_total_s() < 1.0);
        assert!(!s.is_zombie());

        child.kill().unwrap();
        // Killed but not reaped: a zombie still answers, with no memory and no fds.
        let t0 = Instant::now();
        let z = loop {
            let z = sample(pid).unwrap();
            if z.is_zombie() || t0.elapsed() > Duration::from_secs(5) {
                break z;
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        assert!(z.is_zombie(), "{z:?}");
        assert_eq!(z.rss_bytes, 0);
        assert_eq!(z.open_fds, 0);

        child.wait().unwrap();
        let e = sample(pid).unwrap_err();
        assert!(e.is_gone(), "{e}");
        assert_eq!(e.pid(), pid);
        assert_eq!(e.path(), Path::new(&format!("/proc/{pid}/stat")));
        let msg = e.to_string();
        assert!(
            msg.contains(&pid.to_string()) && msg.contains("/stat"),
            "{msg}"
        );
    }
}
