//! `launch run --trace-stalls`: the kernel's trace events of the loop's CPUs during the run,
//! and `stalls.json`, what held the loop's CPUs in each burst of missed ticks
//! (`nmpc_stalls` does the analysis; this is the tracefs adapter).
//!
//! A tracefs instance of the run's own (`/sys/kernel/tracing/instances/nmpc-<pid>-<run>`,
//! tracefs mounted there first when it is not) records `sched_switch`, `sched_wakeup`,
//! `irq_handler_entry/exit`, `softirq_entry/exit` and the x86 vectors' entries and exits
//! (`local_timer`, ...) of the loop's CPUs only (`tracing_cpumask`), with the `mono` clock
//! (CLOCK_MONOTONIC, the clock of the messages' stamps), into a per-CPU ring sized for the
//! run; a perf `cpu-clock` event interrupts each of those CPUs every [`HEARTBEAT_NS`], so
//! that a CPU that is there is never long without an event. After the run the text `trace` is read, the missed ticks come from the run's record
//! (every truth: the ticks `report.json`'s `deadline_misses` counts), and the instance is
//! removed, also when the run failed or was stopped (the guard's drop); an instance a dead
//! launcher left is removed by the next traced run.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use nmpc_msgs::record::{Entry, RecordReader, RECORD_FILE};
use nmpc_msgs::{HoldReason, RunId};
use nmpc_stalls::trace::parse_line;
use nmpc_stalls::{FaultSpan, MissedTick, Roles, StallReport, Trace, Work, Works};
use serde_json::json;
use tracing::{info, warn};

// Where tracefs is (mounted there by the launcher when it is not).
pub use nmpc_rt::TRACEFS;

/// The file a traced run writes into its directory.
pub const STALLS_FILE: &str = "stalls.json";

/// The events recorded (`events/<system>/<event>`); the vectors' whole system.
const EVENTS: [&str; 7] = [
    "sched/sched_switch",
    "sched/sched_wakeup",
    "irq/irq_handler_entry",
    "irq/irq_handler_exit",
    "irq/softirq_entry",
    "irq/softirq_exit",
    "irq_vectors",
];

/// Ring bytes per CPU per second of run: a loop CPU at 10 kHz records about 115,000
/// events a second (20 s runs on the AMD EPYC host, heartbeat included), some 40 bytes
/// each, so 10 MB/s is roomy; the ring's overwrites are reported if it is not.
const RING_KB_PER_S: f64 = 10_000.0;

/// Before and after the loop's ticks: the processes' start and end.
const RING_EXTRA_S: f64 = 15.0;

/// Largest ring per CPU, KB.
const RING_MAX_KB: u64 = 2 << 20;

/// The heartbeat's period on each traced CPU, ns: a perf `cpu-clock` event whose hrtimer
/// interrupts the CPU this often whatever runs there, so that a CPU that is there records a
/// `local_timer` event at least this often (a task spinning in user space at SCHED_FIFO
/// takes no other interrupt), and a stretch without any is the vCPU away.
pub const HEARTBEAT_NS: u64 = 100_000;

/// The loop's processes, by `comm`.
pub const LOOP_TASKS: [&str; 3] = ["plant-proc", "observer-proc", "controller-proc"];

/// The run's other processes, by `comm`.
pub const RUN_TASKS: [&str; 2] = ["monitor", "launch"];

/// A running tracefs instance; dropping it turns tracing off and removes it.
pub struct TraceSession {
    dir: PathBuf,
    cpus: Vec<u32>,
    from_ns: u64,
    to_ns: Option<u64>,
    heartbeat: Heartbeat,
}

/// `struct perf_event_attr` as of its first version (`PERF_ATTR_SIZE_VER0`, 64 bytes),
/// which every kernel since takes.
#[repr(C)]
#[derive(Default)]
struct PerfEventAttr {
    kind: u32,
    size: u32,
    config: u64,
    sample_period: u64,
    sample_type: u64,
    read_format: u64,
    flags: u64,
    wakeup_events: u32,
    bp_type: u32,
    config1: u64,
}

/// A perf `cpu-clock` event per traced CPU, sampling every [`HEARTBEAT_NS`] into no buffer:
/// only its hrtimer interrupts are wanted (each shows in the trace as `local_timer`).
/// Closed on drop.
struct Heartbeat {
    fds: Vec<libc::c_int>,
}

impl Heartbeat {
    fn start(cpus: &[u32]) -> Result<Self> {
        let mut hb = Self { fds: Vec::new() };
        for &cpu in cpus {
            let attr = PerfEventAttr {
                kind: 1,   // PERF_TYPE_SOFTWARE
                config: 0, // PERF_COUNT_SW_CPU_CLOCK
                size: std::mem::size_of::<PerfEventAttr>() as u32,
                sample_period: HEARTBEAT_NS,
                ..PerfEventAttr::default()
            };
            // SAFETY: a valid attr of the size it says; pid -1 with a CPU: every task there.
            let fd = unsafe {
                libc::syscall(
                    libc::SYS_perf_event_open,
                    &attr as *const PerfEventAttr,
                    -1 as libc::pid_t,
                    cpu as libc::c_int,
                    -1 as libc::c_int,
                    0 as libc::c_ulong,
                )
            };
            if fd < 0 {
                let e = std::io::Error::last_os_error();
                bail!("perf_event_open(cpu-clock, CPU {cpu}) for the trace's heartbeat: {e}");
            }
            hb.fds.push(fd as libc::c_int);
        }
        Ok(hb)
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        for &fd in &self.fds {
            // SAFETY: a descriptor this struct opened and owns.
            unsafe { libc::close(fd) };
        }
    }
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {text:?} to {}", path.display()))
}

/// Mounts tracefs at [`TRACEFS`] unless it is there.
pub fn mount_tracefs() -> Result<()> {
    match nmpc_rt::mount_tracefs() {
        Ok(true) => info!("mounted tracefs at {TRACEFS}"),
        Ok(false) => {}
        Err(e) => {
            bail!("mounting tracefs at {TRACEFS} ({e}): tracing needs root (or a mounted tracefs)")
        }
    }
    Ok(())
}

/// Turns an instance off and removes it.
fn remove_instance(dir: &Path) {
    let _ = std::fs::write(dir.join("tracing_on"), "0");
    let _ = std::fs::write(dir.join("events/enable"), "0");
    if let Err(e) = std::fs::remove_dir(dir) {
        warn!("removing the trace instance {}: {e}", dir.display());
    }
}

/// Removes the instances of launchers that are gone (`nmpc-<pid>-...` of a dead pid).
fn remove_dead_instances(root: &Path) {
    let Ok(entries) = std::fs::read_dir(root) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix("nmpc-")
            .and_then(|r| r.split('-').next())
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            info!("removing the trace instance {name} of a launcher that is gone");
            remove_instance(&e.path());
        }
    }
}

/// The hexadecimal `tracing_cpumask` of `cpus`.
fn cpumask(cpus: &[u32]) -> String {
    let words = cpus.iter().map(|&c| c / 32).max().unwrap_or(0) as usize + 1;
    let mut w = vec![0u32; words];
    for &c in cpus {
        w[(c / 32) as usize] |= 1 << (c % 32);
    }
    w.iter()
        .rev()
        .map(|x| format!("{x:08x}"))
        .collect::<Vec<_>>()
        .join(",")
}

impl TraceSession {
    /// Starts tracing `cpus` for a run of about `duration_s`.
    pub fn start(run: &RunId, cpus: &[u32], duration_s: f64) -> Result<Self> {
        mount_tracefs()?;
        let root = Path::new(TRACEFS).join("instances");
        remove_dead_instances(&root);
        let dir = root.join(format!("nmpc-{}-{}", std::process::id(), run.as_str()));
        if dir.exists() {
            remove_instance(&dir);
        }
        std::fs::create_dir(&dir)
            .with_context(|| format!("creating the trace instance {}", dir.display()))?;
        let mut s = Self {
            dir,
            cpus: cpus.to_vec(),
            from_ns: 0,
            to_ns: None,
            heartbeat: Heartbeat { fds: Vec::new() },
        };
        s.set_up(duration_s)?;
        s.heartbeat = Heartbeat::start(cpus)?;
        Ok(s)
    }

    fn set_up(&mut self, duration_s: f64) -> Result<()> {
        let d = &self.dir;
        write(&d.join("tracing_on"), "0")?;
        write(&d.join("trace_clock"), "mono")?;
        let kb = ((duration_s.max(0.0) + RING_EXTRA_S) * RING_KB_PER_S) as u64;
        let kb = kb.min(RING_MAX_KB);
        for c in &self.cpus {
            write(
                &d.join(format!("per_cpu/cpu{c}/buffer_size_kb")),
                &kb.to_string(),
            )?;
        }
        write(&d.join("tracing_cpumask"), &cpumask(&self.cpus))?;
        for e in EVENTS {
            write(&d.join("events").join(e).join("enable"), "1")?;
        }
        self.from_ns = nmpc_rt::now_ns();
        write(&d.join("tracing_on"), "1")?;
        info!(instance = %d.display(), cpus = ?self.cpus, ring_kb_per_cpu = kb, "tracing the loop's CPUs");
        Ok(())
    }

    /// Ends the recording (the instance stays until the drop, for [`TraceSession::read`]).
    pub fn stop(&mut self) {
        if self.to_ns.is_none() {
            let _ = std::fs::write(self.dir.join("tracing_on"), "0");
            self.to_ns = Some(nmpc_rt::now_ns());
            self.heartbeat = Heartbeat { fds: Vec::new() };
        }
    }

    /// The CPUs whose ring overwrote events, and every CPU's lost events (overrun and
    /// dropped).
    fn losses(&self) -> (Vec<u32>, u64) {
        let mut over = Vec::new();
        let mut lost = 0;
        for &c in &self.cpus {
            let text = std::fs::read_to_string(self.dir.join(format!("per_cpu/cpu{c}/stats")))
                .unwrap_or_default();
            let value = |key: &str| -> u64 {
                text.lines()
                    .find_map(|l| l.strip_prefix(key))
                    .and_then(|v| v.trim().parse().ok())
                    .unwrap_or(0)
            };
            let (o, dropped) = (value("overrun:"), value("dropped events:"));
            if o > 0 {
                over.push(c);
            }
            lost += o + dropped;
        }
        (over, lost)
    }

    /// Stops the recording and reads it.
    pub fn read(&mut self) -> Result<TraceRead> {
        self.stop();
        let to = self.to_ns.unwrap_or_else(nmpc_rt::now_ns);
        let (overwritten, lost) = self.losses();
        let path = self.dir.join("trace");
        let f =
            std::fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
        let mut trace = Trace::new(&self.cpus, self.from_ns, to);
        let mut names = std::mem::take(&mut trace.names);
        let (mut bad, mut first_bad) = (0u64, None);
        for line in BufReader::with_capacity(1 << 20, f).lines() {
            let line = line.with_context(|| format!("reading {}", path.display()))?;
            match parse_line(&line, &mut names) {
                Ok(l) => {
                    trace.push(l);
                }
                Err(e) => {
                    bad += 1;
                    first_bad.get_or_insert(e.to_string());
                }
            }
        }
        trace.names = names;
        trace.finish(&overwritten);
        if let Some(e) = &first_bad {
            warn!("{bad} line(s) of the trace were not events; the first: {e}");
        }
        Ok(TraceRead {
            trace,
            overwritten,
            lost,
            bad_lines: bad,
        })
    }
}

impl Drop for TraceSession {
    fn drop(&mut self) {
        remove_instance(&self.dir);
    }
}

/// A trace as read, with what it lost.
pub struct TraceRead {
    /// The events.
    pub trace: Trace,
    /// CPUs whose ring overwrote its oldest events.
    pub overwritten: Vec<u32>,
    /// Events lost (overwritten or dropped).
    pub lost: u64,
    /// Lines that were not events.
    pub bad_lines: u64,
}

/// What the stall analysis takes from the run's record.
pub struct RecordFacts {
    /// The missed ticks.
    pub misses: Vec<MissedTick>,
    /// The loop's fixed work of every run tick, as its tasks timed it: the observer's and the
    /// controller's compute, the plant's integration (the evidence of a vCPU slow under it).
    pub works: Works,
}

/// The loop's fixed work of the record, once per stage and tick.
struct WorkSink {
    works: Works,
    kinds: [usize; 3],
    seen: [std::collections::HashSet<u64>; 3],
}

impl WorkSink {
    fn new() -> Self {
        let mut works = Works::default();
        let kinds = [
            works.kind(LOOP_TASKS[0], "integration"),
            works.kind(LOOP_TASKS[1], "compute"),
            works.kind(LOOP_TASKS[2], "compute"),
        ];
        Self {
            works,
            kinds,
            seen: Default::default(),
        }
    }

    /// Stage `i`'s work of the tick of `header`, ended right before its output's publication.
    fn push(&mut self, i: usize, header: &nmpc_msgs::Header, took_ns: u64) {
        // A skipped tick's command is computed by nobody (0).
        if !header.is_run_tick() || took_ns == 0 || !self.seen[i].insert(header.seq) {
            return;
        }
        self.works.works.push(Work {
            kind: self.kinds[i],
            tick: header.seq,
            end_ns: header.publish_time_ns,
            took_ns,
        });
    }
}

/// The run's missed ticks from its record: every run tick's truth (once per tick), a miss
/// as the monitor counts one (a skipped tick or a command that missed the budget); and the
/// loop's fixed work of every run tick.
pub fn record_facts(dir: &Path, budget_ns: u64) -> Result<RecordFacts> {
    let path = dir.join(RECORD_FILE);
    let f = std::fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
    let mut seen = std::collections::HashSet::new();
    let mut out = Vec::new();
    let mut sink = WorkSink::new();
    for e in RecordReader::new(BufReader::with_capacity(1 << 20, f)) {
        let e = e.with_context(|| format!("reading {}", path.display()))?;
        let t = match e {
            Entry::Truth(t, _) => t,
            Entry::Estimate(m, _) => {
                sink.push(1, &m.header, m.compute_ns);
                continue;
            }
            Entry::Command(c, _) => {
                sink.push(2, &c.header, c.compute_ns);
                continue;
            }
            _ => continue,
        };
        sink.push(0, &t.header, t.integration_ns);
        if !t.header.is_run_tick() || !seen.insert(t.header.seq) {
            continue;
        }
        let skipped = t.hold_reason == HoldReason::Skipped as u32;
        if !(skipped || t.is_miss()) {
            continue;
        }
        let deadline = t.wake_ns.saturating_sub(t.wake_lateness_ns);
        let wait_from = if skipped {
            t.wake_ns
        } else {
            t.measurement_published_ns.max(t.wake_ns)
        };
        out.push(MissedTick {
            k: t.header.seq,
            from_ns: deadline,
            to_ns: wait_from.saturating_add(budget_ns),
        });
    }
    Ok(RecordFacts {
        misses: out,
        works: sink.works,
    })
}

/// The spans the run's own faults disturbed, from `DIR/report.json`'s fault entries: from
/// the injection to the recovery (to the window's end when it did not recover). None when
/// the run had no fault plan.
pub fn fault_spans(dir: &Path) -> Result<Vec<FaultSpan>> {
    let Some(r) = crate::report_file::read(dir)? else {
        return Ok(Vec::new());
    };
    let entries = r["faults"]["faults"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    Ok(entries
        .iter()
        .filter_map(|f| {
            let from = f["injected_tick"].as_u64()?;
            let to = f["recovered_tick"]
                .as_u64()
                .or_else(|| f["window_end_tick"].as_u64())?;
            Some(FaultSpan {
                from_tick: from,
                to_tick: to,
                what: format!(
                    "fault {}: {} {}",
                    f["index"].as_u64().unwrap_or(0),
                    f["kind"].as_str().unwrap_or("?"),
                    f["target"].as_str().unwrap_or("?")
                ),
            })
        })
        .collect())
}

/// Analyses a read trace against the run's missed ticks and writes `DIR/stalls.json`;
/// returns the report.
pub fn write_report(
    dir: &Path,
    run: &RunId,
    read: &TraceRead,
    budget_ns: u64,
) -> Result<StallReport> {
    let facts = record_facts(dir, budget_ns)?;
    let roles = Roles {
        loop_tasks: LOOP_TASKS.iter().map(|s| s.to_string()).collect(),
        run_tasks: RUN_TASKS.iter().map(|s| s.to_string()).collect(),
    };
    let cfg = nmpc_stalls::Config::for_loop(HEARTBEAT_NS, budget_ns);
    let faults = fault_spans(dir)?;
    let report = nmpc_stalls::analyse(
        &read.trace,
        &facts.misses,
        &faults,
        &roles,
        &cfg,
        &facts.works,
    );
    let cpus: Vec<u32> = read.trace.cpus.iter().map(|c| c.cpu).collect();
    let coverage: Vec<_> = read
        .trace
        .cpus
        .iter()
        .map(|c| json!({"cpu": c.cpu, "from_ns": c.from_ns, "to_ns": c.to_ns, "events": c.events.len()}))
        .collect();
    let doc = json!({
        "run_id": run.as_str(),
        "cpus": cpus,
        "events": read.trace.events(),
        "lost_events": read.lost,
        "overwritten_cpus": read.overwritten,
        "bad_lines": read.bad_lines,
        "coverage": coverage,
        "heartbeat_us": HEARTBEAT_NS as f64 / 1e3,
        "gap_us": cfg.gap_ns as f64 / 1e3,
        "min_cause_us": cfg.min_cause_ns as f64 / 1e3,
        "min_cause_share": cfg.min_cause_share,
        "loop_slice_us": cfg.loop_slice_ns as f64 / 1e3,
        "join_ticks": cfg.join_ticks,
        "slow_work_factor": cfg.slow_work_factor,
        "fault_spans": faults
            .iter()
            .map(|f| json!({"from_tick": f.from_tick, "to_tick": f.to_tick, "what": f.what}))
            .collect::<Vec<_>>(),
        "summary": report.summary,
        "bursts": report.bursts,
    });
    let path = dir.join(STALLS_FILE);
    let text = serde_json::to_string_pretty(&doc).context("encoding stalls.json")?;
    nmpc_fs::write_file(&path, format!("{text}\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}

/// The summary's line: the share with a named cause and the top causes.
pub fn summary_line(r: &StallReport) -> String {
    let s = &r.summary;
    let top: Vec<String> = s
        .causes
        .iter()
        .take(4)
        .map(|c| format!("{} {:.0} %", c.name, c.share * 100.0))
        .collect();
    format!(
        "stalls   {} missed tick(s) in {} burst(s), cause named for {:.1} %{}{}",
        s.missed_ticks,
        s.bursts,
        s.explained_share * 100.0,
        if top.is_empty() { "" } else { ": " },
        top.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpumask_is_hex_words() {
        assert_eq!(cpumask(&[1]), "00000002");
        assert_eq!(cpumask(&[0, 1]), "00000003");
        assert_eq!(cpumask(&[33]), "00000002,00000000");
    }
}
