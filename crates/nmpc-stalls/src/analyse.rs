//! The run's missed ticks, cut into bursts, each with what held the loop's CPUs meanwhile.
//!
//! Each traced CPU becomes a timeline of who held it, from one event to the next:
//!
//! - inside `irq_handler_entry`..`exit` or an x86 vector's `_entry`..`_exit`: that interrupt;
//! - else inside `softirq_entry`..`exit`: that softirq;
//! - else the task `sched_switch` last switched to;
//! - a stretch with no event at all longer than [`Config::gap_ns`]: nobody of this machine
//!   (the vCPU was away, preempted by the hypervisor). The tracer interrupts each traced CPU
//!   with a heartbeat timer (`local_timer`) whatever runs there, so a CPU that is there
//!   records an event at least every heartbeat; a stretch of several heartbeats without one
//!   is a CPU that was not (or had its interrupts off that long).
//! - a stretch across a `[LOST n EVENTS]` mark: not known.
//!
//! A burst is a run of missed ticks, each within [`Config::join_ticks`] of the one before;
//! its window runs from the first tick's deadline to the end of the last one's wait. Its
//! culprits are everything that held a traced CPU inside the window, with its time there.
//! Its cause is the largest culprit that is not the loop's own nor idle, when it held the
//! CPUs at least [`Config::min_cause_ns`]; else the loop's own task with the longest slice,
//! when that slice reached [`Config::loop_slice_ns`] (the loop held itself up: a page fault,
//! its own system call); else the burst is `unexplained` (or `not_traced`, when the trace
//! does not cover it), counted in the summary like any other.
//!
//! A burst that would be the loop's own or unexplained is the vCPU's (`vcpu_slow`) when there
//! is evidence of it in its window: a stretch of the loop's fixed work (a stage's compute, the
//! plant's integration: [`crate::work`]) that took [`Config::slow_work_factor`] times its
//! run's median and [`Config::min_cause_ns`] more, while its task held the CPU through it
//! (no switch away, interrupts under half of it). The same arithmetic that takes 1.5 us on
//! most ticks takes 78 us on such a tick only when the CPU ran slowly or was away under it;
//! the loop's slice is long because the vCPU was, not because of the loop's code.

use std::collections::HashMap;

use serde::Serialize;

use crate::trace::{CpuTrace, Kind, NameId, Task, Trace};
use crate::work::{slow_works, SlowWork, Works};

/// The analysis' thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    /// A stretch with no event longer than this is the vCPU away, ns.
    pub gap_ns: u64,
    /// A culprit that held the CPUs at least this long in a burst can be its cause, ns.
    pub min_cause_ns: u64,
    /// ... and at least this share of the burst's window (a long burst is not put down to
    /// what a quiet CPU does every tick: its timer interrupts).
    pub min_cause_share: f64,
    /// A slice of one of the loop's own tasks at least this long can be a burst's cause when
    /// nothing else held the CPUs `min_cause_ns`, ns.
    pub loop_slice_ns: u64,
    /// Missed ticks at most this many ticks apart are one burst.
    pub join_ticks: u64,
    /// A stretch of the loop's fixed work that took this many times its run's median (and
    /// `min_cause_ns` more), its task holding the CPU, is the vCPU slow or away under it.
    pub slow_work_factor: f64,
}

impl Config {
    /// The thresholds for a trace with a heartbeat interrupt every `heartbeat_ns` and a plant
    /// that waits `budget_ns` for a command:
    /// - no event for 2.5 heartbeats is the vCPU away (a CPU that is there takes one every
    ///   heartbeat; the half is the timer's slack and the text trace's 1 us stamps);
    /// - a fifth of the budget held from the loop can be a cause: a tick's chain uses a good
    ///   part of the budget itself (on a kernel without preemption, a task in a system call
    ///   holds the FIFO stages off until it yields), so losing a fifth of it breaks it;
    /// - ... and a tenth of the burst's window;
    /// - a slice of half the budget of one of the loop's own tasks is the loop holding itself
    ///   up (a stage's work is a fraction of that);
    /// - ticks up to 2 apart are one burst (a stall can let a tick through between two it
    ///   breaks);
    /// - fixed work at 10 times its median is the CPU's, not the work's: the stages' compute
    ///   and the plant's integration stay within 2-3 times it at the p99 on a quiet CPU, and
    ///   a fifth of the budget more (the rule above) is what breaks a tick.
    pub fn for_loop(heartbeat_ns: u64, budget_ns: u64) -> Self {
        Self {
            gap_ns: heartbeat_ns * 5 / 2,
            min_cause_ns: (budget_ns / 5).max(1),
            min_cause_share: 0.1,
            loop_slice_ns: (budget_ns / 2).max(1),
            join_ticks: 2,
            slow_work_factor: 10.0,
        }
    }
}

/// A missed tick of the run, as the monitor counts them (`report.json`'s
/// `deadline_misses`: a command that missed the plant's budget, or a skipped tick).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MissedTick {
    /// The tick.
    pub k: u64,
    /// Its deadline `t0 + k h`, CLOCK_MONOTONIC ns.
    pub from_ns: u64,
    /// The end of the plant's wait for its command (its measurement's publication plus the
    /// budget), CLOCK_MONOTONIC ns.
    pub to_ns: u64,
}

/// Ticks the run's own fault plan disturbed (`report.json`'s fault entries: from the
/// injection to the recovery): their misses are the fault's, not a stall.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FaultSpan {
    /// The first tick.
    pub from_tick: u64,
    /// The tick after the last.
    pub to_tick: u64,
    /// What it was (`fault 0: kill controller`).
    pub what: String,
}

/// Which tasks are whose.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Roles {
    /// The loop's own tasks (`plant-proc`, ...), by `comm`.
    pub loop_tasks: Vec<String>,
    /// The run's other processes (the monitor, the launcher), by `comm`.
    pub run_tasks: Vec<String>,
}

impl Roles {
    fn origin(&self, comm: &str) -> Origin {
        if self.loop_tasks.iter().any(|t| t == comm) {
            Origin::Loop
        } else if self.run_tasks.iter().any(|t| t == comm) {
            Origin::Run
        } else if comm == "swapper" || comm.starts_with("swapper/") {
            Origin::Idle
        } else {
            Origin::Host
        }
    }
}

/// Whose a culprit is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// The loop's own processes.
    Loop,
    /// The run's other processes (the monitor, the launcher).
    Run,
    /// Another task of this machine (kernel threads, other users' work).
    Host,
    /// An interrupt or a softirq.
    Kernel,
    /// The idle task: nothing wanted the CPU.
    Idle,
    /// Nobody of this machine: the vCPU was away.
    Hypervisor,
    /// Events were lost there.
    Unknown,
}

/// What a culprit is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CulpritKind {
    /// A task.
    Task,
    /// A device interrupt's handler.
    Irq,
    /// A softirq.
    Softirq,
    /// An x86 vector (`local_timer`, `reschedule`, ...).
    Vector,
    /// No event at all: the vCPU away.
    Away,
    /// Events lost.
    Lost,
}

/// What a burst is put down to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Category {
    /// Another task of this machine held the CPU.
    Host,
    /// The run's own monitor or launcher held it.
    Run,
    /// An interrupt or a softirq.
    Kernel,
    /// No task of this machine ran: the vCPU was away.
    VcpuAway,
    /// The loop's fixed work ran many times its median with its task on the CPU: the vCPU
    /// ran slowly or was away under it (the hypervisor), though the guest saw no gap.
    VcpuSlow,
    /// Only the loop's own tasks ran, one in a long slice.
    Loop,
    /// The run's own fault plan (a killed or stopped stage, a delay): not a stall.
    Fault,
    /// The trace does not cover it (or lost its events).
    NotTraced,
    /// Nothing in the trace explains it.
    Unexplained,
}

impl Category {
    /// Whether the burst's cause is named (not `unexplained`, not `not_traced`).
    pub fn explained(self) -> bool {
        !matches!(self, Category::NotTraced | Category::Unexplained)
    }
}

/// What held a CPU in a burst's window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Culprit {
    /// The task's `comm`, the interrupt's or softirq's name, `vCPU away`, `events lost`.
    pub name: String,
    /// What it is.
    pub kind: CulpritKind,
    /// Whose it is.
    pub origin: Origin,
    /// The CPU.
    pub cpu: u32,
    /// Its time on the CPU inside the window, us.
    pub time_us: f64,
    /// Its longest stretch inside the window, us (a task's: from its switch-in to its
    /// switch-out, interrupts inside included).
    pub longest_us: f64,
}

/// A burst of missed ticks and what held the loop's CPUs meanwhile.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Burst {
    /// Its first missed tick.
    pub first_tick: u64,
    /// Its last missed tick.
    pub last_tick: u64,
    /// Its missed ticks.
    pub missed_ticks: u64,
    /// Its window: the first tick's deadline, CLOCK_MONOTONIC ns.
    pub from_ns: u64,
    /// The end of the last tick's wait, CLOCK_MONOTONIC ns.
    pub to_ns: u64,
    /// The CPU of its cause (the first traced CPU when none).
    pub cpu: u32,
    /// What it is put down to.
    pub category: Category,
    /// A sentence naming it.
    pub cause: String,
    /// What held the CPUs, largest first (idle included).
    pub culprits: Vec<Culprit>,
}

/// The share of missed ticks of one cause.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CauseShare {
    /// Its category.
    pub category: Category,
    /// The culprit named (`unexplained`, `not traced` for those).
    pub name: String,
    /// Bursts put down to it.
    pub bursts: u64,
    /// Their missed ticks.
    pub missed_ticks: u64,
    /// Their share of every missed tick.
    pub share: f64,
}

/// The whole run's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Missed ticks of the run.
    pub missed_ticks: u64,
    /// Bursts.
    pub bursts: u64,
    /// Missed ticks of bursts with a named cause.
    pub explained_ticks: u64,
    /// Their share (1 when nothing was missed).
    pub explained_share: f64,
    /// Missed ticks of bursts nothing in the trace explains.
    pub unexplained_ticks: u64,
    /// Missed ticks the trace does not cover.
    pub not_traced_ticks: u64,
    /// Causes, most missed ticks first.
    pub causes: Vec<CauseShare>,
}

/// The stall report of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StallReport {
    /// The run's figures.
    pub summary: Summary,
    /// One per burst, in time order.
    pub bursts: Vec<Burst>,
}

/// Who held a CPU over a stretch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Holder {
    Task(NameId),
    Irq(NameId),
    Softirq(NameId),
    Vector(NameId),
    Away,
    Lost,
}

/// A stretch of one CPU's timeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Segment {
    from: u64,
    to: u64,
    holder: Holder,
    /// The task in whose context it ran (`None`: not known yet).
    task: Option<Task>,
}

/// The state of a CPU after an event.
#[derive(Debug, Default)]
struct CpuState {
    task: Option<Task>,
    hard: Vec<Holder>,
    soft: Option<NameId>,
}

impl CpuState {
    fn apply(&mut self, kind: Kind, line_task: Option<Task>) {
        if self.task.is_none() {
            self.task = line_task;
        }
        match kind {
            Kind::Switch { next } => self.task = Some(next),
            Kind::IrqEntry { name } => self.hard.push(Holder::Irq(name)),
            Kind::VectorEntry { name } => self.hard.push(Holder::Vector(name)),
            Kind::IrqExit | Kind::VectorExit => {
                self.hard.pop();
            }
            Kind::SoftirqEntry { name } => self.soft = Some(name),
            Kind::SoftirqExit => self.soft = None,
            Kind::Wakeup | Kind::Other => {}
        }
    }

    fn holder(&self) -> Option<Holder> {
        if let Some(&h) = self.hard.last() {
            return Some(h);
        }
        if let Some(s) = self.soft {
            return Some(Holder::Softirq(s));
        }
        self.task.map(|t| Holder::Task(t.name))
    }
}

/// One CPU's trace as who held it when, adjacent stretches of one holder in one task's
/// context merged.
fn timeline(cpu: &CpuTrace, gap_ns: u64) -> Vec<Segment> {
    let mut out: Vec<Segment> = Vec::with_capacity(cpu.events.len() / 2 + 2);
    let mut push = |from: u64, to: u64, holder: Option<Holder>, task: Option<Task>| {
        if to <= from {
            return;
        }
        let holder = match holder {
            Some(h) => h,
            None if to - from > gap_ns => Holder::Away,
            None => Holder::Lost,
        };
        if let Some(last) = out.last_mut() {
            if last.holder == holder && last.task == task && last.to == from {
                last.to = to;
                return;
            }
        }
        out.push(Segment {
            from,
            to,
            holder,
            task,
        });
    };
    let mut state = CpuState::default();
    let mut lost = cpu.lost_after_ns.iter().copied().peekable();
    let mut at = cpu.from_ns;
    let mut lost_now = false;
    for e in cpu.events.iter().filter(|e| e.ts_ns >= cpu.from_ns) {
        let t = e.ts_ns.min(cpu.to_ns);
        let holder = if lost_now {
            Some(Holder::Lost)
        } else if t - at > gap_ns {
            Some(Holder::Away)
        } else {
            state.holder()
        };
        push(at, t, holder, state.task);
        state.apply(e.kind, e.task);
        at = t;
        lost_now = false;
        while lost.peek().is_some_and(|&l| l <= t) {
            lost.next();
            lost_now = true;
        }
    }
    let holder = if lost_now {
        Some(Holder::Lost)
    } else if cpu.to_ns.saturating_sub(at) > gap_ns {
        Some(Holder::Away)
    } else {
        state.holder()
    };
    push(at, cpu.to_ns, holder, state.task);
    out
}

/// The run's misses in bursts, each with the fault span it lies in (a burst does not
/// cross a span's edge).
fn bursts_of(
    misses: &[MissedTick],
    join_ticks: u64,
    faults: &[FaultSpan],
) -> Vec<(Vec<MissedTick>, Option<usize>)> {
    let mut sorted = misses.to_vec();
    sorted.sort_by_key(|m| m.k);
    sorted.dedup_by_key(|m| m.k);
    let span_of = |k: u64| {
        faults
            .iter()
            .position(|f| f.from_tick <= k && k < f.to_tick)
    };
    let mut out: Vec<(Vec<MissedTick>, Option<usize>)> = Vec::new();
    for m in sorted {
        let span = span_of(m.k);
        match out.last_mut() {
            Some((b, s))
                if *s == span
                    && m.k <= b.last().expect("a burst has a tick").k + join_ticks.max(1) =>
            {
                b.push(m)
            }
            _ => out.push((vec![m], span)),
        }
    }
    out
}

/// Culprit figures being summed: (time, longest) ns.
#[derive(Debug, Default, Clone, Copy)]
struct Sum {
    time: u64,
    longest: u64,
}

/// What held `cpu` inside `[a, b]`: by holder, its time and longest stretch; and the time
/// the trace covers there.
fn held(segs: &[Segment], a: u64, b: u64) -> (HashMap<Holder, Sum>, u64) {
    let mut sums: HashMap<Holder, Sum> = HashMap::new();
    let mut covered = 0;
    let start = segs.partition_point(|s| s.to <= a);
    // The running stretch of a task's context: (task, from, to).
    let mut run: Option<(Task, u64, u64)> = None;
    let close = |run: &mut Option<(Task, u64, u64)>, sums: &mut HashMap<Holder, Sum>| {
        if let Some((t, f, to)) = run.take() {
            let s = sums.entry(Holder::Task(t.name)).or_default();
            s.longest = s.longest.max(to - f);
        }
    };
    for s in segs[start..].iter().take_while(|s| s.from < b) {
        let (f, t) = (s.from.max(a), s.to.min(b));
        if t <= f {
            continue;
        }
        covered += t - f;
        let e = sums.entry(s.holder).or_default();
        e.time += t - f;
        if !matches!(s.holder, Holder::Task(_)) {
            e.longest = e.longest.max(t - f);
        }
        match (s.task, s.holder, &mut run) {
            (_, Holder::Away | Holder::Lost, _) | (None, _, _) => close(&mut run, &mut sums),
            (Some(task), _, Some((rt, _, to))) if *rt == task && *to == f => *to = t,
            (Some(task), _, _) => {
                close(&mut run, &mut sums);
                run = Some((task, f, t));
            }
        }
    }
    close(&mut run, &mut sums);
    // A task whose context ran only under interrupts has a stretch but no own time.
    sums.retain(|_, s| s.time > 0);
    (sums, covered)
}

fn fmt_ns(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.2} ms", ns as f64 / 1e6)
    } else {
        format!("{} us", (ns + 500) / 1000)
    }
}

/// Cuts the run's missed ticks into bursts and names what held the loop's CPUs in each; the
/// misses inside a span of the run's own faults are put down to the fault. `works` is the
/// loop's fixed work as its tasks timed it (empty: no such evidence).
pub fn analyse(
    trace: &Trace,
    misses: &[MissedTick],
    faults: &[FaultSpan],
    roles: &Roles,
    cfg: &Config,
    works: &Works,
) -> StallReport {
    let timelines: Vec<(u32, Vec<Segment>)> = trace
        .cpus
        .iter()
        .map(|c| (c.cpu, timeline(c, cfg.gap_ns)))
        .collect();
    let slow = SlowEvidence::new(trace, works, cfg);
    let bursts: Vec<Burst> = bursts_of(misses, cfg.join_ticks, faults)
        .iter()
        .map(|(b, span)| {
            let mut burst = burst(trace, &timelines, b, roles, cfg);
            if matches!(burst.category, Category::Loop | Category::Unexplained) {
                if let Some(s) = slow.find(&timelines, burst.from_ns, burst.to_ns) {
                    burst.category = Category::VcpuSlow;
                    burst.cpu = s.cpu;
                    burst.cause = s.sentence;
                }
            }
            if let Some(f) = span.map(|i| &faults[i]) {
                burst.category = Category::Fault;
                burst.cause = format!("{}: the run's own fault, not a stall", f.what);
            }
            burst
        })
        .collect();
    StallReport {
        summary: summarise(&bursts),
        bursts,
    }
}

fn culprit(trace: &Trace, roles: &Roles, cpu: u32, h: Holder, s: Sum) -> Culprit {
    let name = |id: NameId| trace.names.name(id).to_string();
    let (name, kind, origin) = match h {
        Holder::Task(n) => {
            let o = roles.origin(trace.names.name(n));
            (name(n), CulpritKind::Task, o)
        }
        Holder::Irq(n) => (name(n), CulpritKind::Irq, Origin::Kernel),
        Holder::Softirq(n) => (name(n), CulpritKind::Softirq, Origin::Kernel),
        Holder::Vector(n) => (name(n), CulpritKind::Vector, Origin::Kernel),
        Holder::Away => ("vCPU away".into(), CulpritKind::Away, Origin::Hypervisor),
        Holder::Lost => ("events lost".into(), CulpritKind::Lost, Origin::Unknown),
    };
    Culprit {
        name,
        kind,
        origin,
        cpu,
        time_us: s.time as f64 / 1e3,
        longest_us: s.longest as f64 / 1e3,
    }
}

fn burst(
    trace: &Trace,
    timelines: &[(u32, Vec<Segment>)],
    ticks: &[MissedTick],
    roles: &Roles,
    cfg: &Config,
) -> Burst {
    let from = ticks.iter().map(|m| m.from_ns).min().unwrap_or(0);
    let to = ticks.iter().map(|m| m.to_ns).max().unwrap_or(from);
    let mut culprits = Vec::new();
    let mut covered = 0;
    for (cpu, segs) in timelines {
        let (sums, c) = held(segs, from, to);
        covered += c;
        culprits.extend(
            sums.into_iter()
                .map(|(h, s)| culprit(trace, roles, *cpu, h, s)),
        );
    }
    culprits.sort_by(|a, b| {
        b.time_us
            .total_cmp(&a.time_us)
            .then_with(|| a.name.cmp(&b.name))
            .then(a.cpu.cmp(&b.cpu))
    });
    let first_cpu = timelines.first().map_or(0, |(c, _)| *c);
    let (category, cpu, cause) = cause_of(&culprits, covered, to - from, first_cpu, cfg);
    Burst {
        first_tick: ticks.first().map_or(0, |m| m.k),
        last_tick: ticks.last().map_or(0, |m| m.k),
        missed_ticks: ticks.len() as u64,
        from_ns: from,
        to_ns: to,
        cpu,
        category,
        cause,
        culprits,
    }
}

/// The sentence of a culprit that is a cause.
fn sentence(c: &Culprit) -> String {
    let t = fmt_ns((c.time_us * 1e3).round() as u64);
    match c.kind {
        CulpritKind::Task => format!("{} ran {t} on CPU {}", c.name, c.cpu),
        CulpritKind::Irq => format!("interrupt {} ran {t} on CPU {}", c.name, c.cpu),
        CulpritKind::Softirq => format!("softirq {} ran {t} on CPU {}", c.name, c.cpu),
        CulpritKind::Vector => format!("the {} interrupt ran {t} on CPU {}", c.name, c.cpu),
        CulpritKind::Away => format!(
            "no task of this machine ran for {t} on CPU {} (no event at all): the vCPU was away",
            c.cpu
        ),
        CulpritKind::Lost => format!("{t} of CPU {}'s events were lost", c.cpu),
    }
}

fn cause_of(
    culprits: &[Culprit],
    covered_ns: u64,
    window_ns: u64,
    first_cpu: u32,
    cfg: &Config,
) -> (Category, u32, String) {
    let min_us = (cfg.min_cause_ns as f64).max(window_ns as f64 * cfg.min_cause_share) / 1e3;
    if covered_ns == 0 {
        return (
            Category::NotTraced,
            first_cpu,
            "not traced: the trace does not cover these ticks (tracing began later, or its ring overwrote them)".into(),
        );
    }
    let candidates: Vec<&Culprit> = culprits
        .iter()
        .filter(|c| {
            matches!(
                c.origin,
                Origin::Host | Origin::Run | Origin::Kernel | Origin::Hypervisor
            ) && c.time_us >= min_us
        })
        .collect();
    if let Some(top) = candidates.first() {
        let category = match top.origin {
            Origin::Host => Category::Host,
            Origin::Run => Category::Run,
            Origin::Kernel => Category::Kernel,
            _ => Category::VcpuAway,
        };
        let mut s = sentence(top);
        if let Some(next) = candidates.get(1) {
            s.push_str(&format!("; then {}", sentence(next)));
        }
        return (category, top.cpu, s);
    }
    let own = culprits
        .iter()
        .filter(|c| c.origin == Origin::Loop)
        .max_by(|a, b| a.longest_us.total_cmp(&b.longest_us));
    if let Some(o) = own.filter(|o| o.longest_us * 1e3 >= cfg.loop_slice_ns as f64) {
        let own_us: f64 = culprits
            .iter()
            .filter(|c| c.origin == Origin::Loop)
            .map(|c| c.time_us)
            .sum();
        let s = format!(
            "the loop held itself up: its own tasks ran {} of the {} window, {} {} in one slice on CPU {} (nothing else held the CPUs {})",
            fmt_ns((own_us * 1e3).round() as u64),
            fmt_ns(window_ns),
            o.name,
            fmt_ns((o.longest_us * 1e3).round() as u64),
            o.cpu,
            fmt_ns(cfg.min_cause_ns)
        );
        return (Category::Loop, o.cpu, s);
    }
    if let Some(l) = culprits
        .iter()
        .find(|c| c.kind == CulpritKind::Lost && c.time_us >= min_us)
    {
        return (Category::NotTraced, l.cpu, sentence(l));
    }
    let total = |o: Origin| -> f64 {
        culprits
            .iter()
            .filter(|c| c.origin == o)
            .map(|c| c.time_us)
            .sum()
    };
    let us = |v: f64| fmt_ns((v * 1e3).round() as u64);
    (
        Category::Unexplained,
        first_cpu,
        format!(
            "unexplained: nothing in the trace held the loop's CPUs {} (the loop's own tasks ran {}, in slices of at most {}; idle {}; other holders {})",
            fmt_ns(cfg.min_cause_ns),
            us(total(Origin::Loop)),
            us(own.map_or(0.0, |o| o.longest_us)),
            us(total(Origin::Idle)),
            us(culprits
                .iter()
                .filter(|c| !matches!(c.origin, Origin::Loop | Origin::Idle))
                .map(|c| c.time_us)
                .sum())
        ),
    )
}

/// The resolution of the trace's stamps (tracefs' text: 1 us), trimmed off each end of a
/// stretch of work before the trace is asked who held the CPU over it.
const STAMP_NS: u64 = 1_000;

/// The run's slow fixed work, for the bursts to look up.
struct SlowEvidence<'a> {
    works: &'a Works,
    slow: Vec<SlowWork>,
    /// Each kind's task in the trace (`None`: it never ran there).
    task_ids: Vec<Option<NameId>>,
    /// The longest slow stretch, ns: how far before a window one can start.
    longest_ns: u64,
}

/// A slow stretch of fixed work that its task held the CPU through.
struct SlowFound {
    cpu: u32,
    sentence: String,
}

impl<'a> SlowEvidence<'a> {
    fn new(trace: &Trace, works: &'a Works, cfg: &Config) -> Self {
        let slow = slow_works(works, cfg.slow_work_factor, cfg.min_cause_ns);
        Self {
            works,
            longest_ns: slow.iter().map(|s| s.work.took_ns).max().unwrap_or(0),
            slow,
            task_ids: works
                .kinds
                .iter()
                .map(|k| trace.names.lookup(&k.task))
                .collect(),
        }
    }

    /// The slowest stretch overlapping `[a, b]` whose task held its CPU through it, as the
    /// burst's cause.
    fn find(&self, timelines: &[(u32, Vec<Segment>)], a: u64, b: u64) -> Option<SlowFound> {
        let start = self
            .slow
            .partition_point(|s| s.work.from_ns().saturating_add(self.longest_ns) <= a);
        let (s, cpu, others) = self.slow[start..]
            .iter()
            .take_while(|s| s.work.from_ns() < b)
            .filter(|s| s.work.end_ns > a)
            .filter_map(|s| {
                let task = (*self.task_ids.get(s.work.kind)?)?;
                let (cpu, others) = held_through(timelines, task, s.work.from_ns(), s.work.end_ns)?;
                Some((s, cpu, others))
            })
            .max_by_key(|(s, _, _)| s.work.took_ns)?;
        let kind = &self.works.kinds[s.work.kind];
        let us1 = |ns: u64| format!("{:.1} us", ns as f64 / 1e3);
        Some(SlowFound {
            cpu,
            sentence: format!(
                "the vCPU ran slowly or was away under the loop's own fixed work: {}'s {} of tick {} took {}, {:.0} times its run's median of {}, while {} held CPU {cpu} throughout (interrupts {} of it): the same arithmetic with the CPU to itself is that slow only when the hypervisor slows or takes the vCPU",
                kind.task,
                kind.what,
                s.work.tick,
                us1(s.work.took_ns),
                s.work.took_ns as f64 / s.median_ns.max(1) as f64,
                us1(s.median_ns),
                kind.task,
                fmt_ns(others),
            ),
        })
    }
}

/// Whether `task` held a CPU through `[from, to]` (less the stamps' resolution at each end):
/// every stretch there in its context, none with the vCPU away or events lost, the trace
/// covering nine tenths of it, and its own time (interrupts excluded) at least half of it.
/// The CPU, and the time interrupts held it there.
fn held_through(
    timelines: &[(u32, Vec<Segment>)],
    task: NameId,
    from: u64,
    to: u64,
) -> Option<(u32, u64)> {
    let (f, t) = if to.saturating_sub(from) > 4 * STAMP_NS {
        (from + STAMP_NS, to - STAMP_NS)
    } else {
        (from, to)
    };
    'cpus: for (cpu, segs) in timelines {
        let (mut covered, mut own) = (0, 0);
        let start = segs.partition_point(|s| s.to <= f);
        for s in segs[start..].iter().take_while(|s| s.from < t) {
            let (x, y) = (s.from.max(f), s.to.min(t));
            if y <= x {
                continue;
            }
            let its = s.task.map(|k| k.name) == Some(task);
            if !its || matches!(s.holder, Holder::Away | Holder::Lost) {
                continue 'cpus;
            }
            covered += y - x;
            if s.holder == Holder::Task(task) {
                own += y - x;
            }
        }
        let span = t - f;
        if covered > 0 && covered * 10 >= span * 9 && own * 2 >= span {
            return Some((*cpu, covered - own));
        }
    }
    None
}

fn summarise(bursts: &[Burst]) -> Summary {
    let missed: u64 = bursts.iter().map(|b| b.missed_ticks).sum();
    let of = |f: &dyn Fn(&Burst) -> bool| -> u64 {
        bursts.iter().filter(|b| f(b)).map(|b| b.missed_ticks).sum()
    };
    let explained = of(&|b| b.category.explained());
    let mut causes: Vec<CauseShare> = Vec::new();
    for b in bursts {
        let name = match b.category {
            Category::Unexplained => "unexplained".to_string(),
            Category::NotTraced => "not traced".to_string(),
            Category::VcpuAway => "vCPU away".to_string(),
            Category::VcpuSlow => "vCPU slow or away".to_string(),
            Category::Fault => "the run's faults".to_string(),
            _ => cause_name(b),
        };
        match causes
            .iter_mut()
            .find(|c| c.category == b.category && c.name == name)
        {
            Some(c) => {
                c.bursts += 1;
                c.missed_ticks += b.missed_ticks;
            }
            None => causes.push(CauseShare {
                category: b.category,
                name,
                bursts: 1,
                missed_ticks: b.missed_ticks,
                share: 0.0,
            }),
        }
    }
    let share = |n: u64| {
        if missed == 0 {
            0.0
        } else {
            n as f64 / missed as f64
        }
    };
    for c in &mut causes {
        c.share = share(c.missed_ticks);
    }
    causes.sort_by(|a, b| {
        b.missed_ticks
            .cmp(&a.missed_ticks)
            .then(a.name.cmp(&b.name))
    });
    Summary {
        missed_ticks: missed,
        bursts: bursts.len() as u64,
        explained_ticks: explained,
        explained_share: if missed == 0 { 1.0 } else { share(explained) },
        unexplained_ticks: of(&|b| b.category == Category::Unexplained),
        not_traced_ticks: of(&|b| b.category == Category::NotTraced),
        causes,
    }
}

/// The name of a burst's cause: its top culprit's name, the same for every burst of one
/// holder (so the summary can add them up).
fn cause_name(b: &Burst) -> String {
    let want = |c: &&Culprit| match b.category {
        Category::Loop => c.origin == Origin::Loop,
        Category::Host => c.origin == Origin::Host,
        Category::Run => c.origin == Origin::Run,
        Category::Kernel => c.origin == Origin::Kernel,
        _ => false,
    };
    let pick = if b.category == Category::Loop {
        b.culprits
            .iter()
            .filter(want)
            .max_by(|x, y| x.longest_us.total_cmp(&y.longest_us))
    } else {
        b.culprits.iter().find(want)
    };
    pick.map_or_else(|| "?".into(), |c| c.name.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trace::{Event, Names};
    use crate::work::Work;

    const T0: u64 = 1_000_000_000;
    const US: u64 = 1_000;
    const H: u64 = 100 * US;
    const BUDGET: u64 = 100 * US;

    /// A synthetic trace of CPU 1 from `T0` to `T0 + end_us`.
    struct B {
        names: Names,
        events: Vec<Event>,
        end_us: u64,
    }

    impl B {
        fn new(end_us: u64) -> Self {
            Self {
                names: Names::default(),
                events: Vec::new(),
                end_us,
            }
        }

        fn task(&mut self, name: &str) -> Task {
            let pid = match name {
                "swapper/1" => 0,
                n => 100 + n.len() as u32,
            };
            Task {
                name: self.names.id(name),
                pid,
            }
        }

        fn ev(&mut self, t_us: u64, on: &str, kind: Kind) {
            let task = Some(self.task(on));
            self.events.push(Event {
                ts_ns: T0 + t_us * US,
                cpu: 1,
                task,
                kind,
            });
        }

        fn switch(&mut self, t_us: u64, from: &str, to: &str) {
            let next = self.task(to);
            self.ev(t_us, from, Kind::Switch { next });
        }

        fn timer(&mut self, t_us: u64, on: &str) {
            let name = self.names.id("local_timer");
            self.ev(t_us, on, Kind::VectorEntry { name });
            self.ev(t_us + 2, on, Kind::VectorExit);
        }

        /// Normal ticks: the timer at the deadline, then the plant for 20 us.
        fn ticks(&mut self, ks: std::ops::Range<u64>) {
            for k in ks {
                let t = k * 100;
                self.timer(t, "swapper/1");
                self.switch(t + 3, "swapper/1", "plant-proc");
                self.switch(t + 23, "plant-proc", "swapper/1");
            }
        }

        /// `who` holds the CPU over ticks `ks` (the timer still comes every tick).
        fn hog(&mut self, ks: std::ops::Range<u64>, who: &str) {
            let (first, last) = (ks.start, ks.end - 1);
            self.timer(first * 100, "swapper/1");
            self.switch(first * 100 + 3, "swapper/1", who);
            for k in first + 1..=last {
                self.timer(k * 100, who);
            }
            self.switch(last * 100 + 99, who, "swapper/1");
        }

        fn trace(self) -> Trace {
            let mut t = Trace::new(&[1], T0, T0 + self.end_us * US);
            t.names = self.names;
            t.cpus[0].events = self.events;
            t.finish(&[]);
            t
        }
    }

    fn misses(ks: impl IntoIterator<Item = u64>) -> Vec<MissedTick> {
        ks.into_iter()
            .map(|k| MissedTick {
                k,
                from_ns: T0 + k * H,
                to_ns: T0 + k * H + US + BUDGET,
            })
            .collect()
    }

    fn roles() -> Roles {
        Roles {
            loop_tasks: vec!["plant-proc".into()],
            run_tasks: vec!["monitor".into()],
        }
    }

    fn run(b: B, missed: &[MissedTick]) -> StallReport {
        analyse(
            &b.trace(),
            missed,
            &[],
            &roles(),
            &Config::for_loop(H, BUDGET),
            &Works::default(),
        )
    }

    #[test]
    fn a_kworker_holding_the_cpu_is_the_cause() {
        let mut b = B::new(10_000);
        b.ticks(0..50);
        b.hog(50..76, "kworker/1:1H");
        b.ticks(76..100);
        let r = run(b, &misses(50..76));
        assert_eq!(r.bursts.len(), 1);
        let burst = &r.bursts[0];
        assert_eq!(
            (burst.first_tick, burst.last_tick, burst.missed_ticks),
            (50, 75, 26)
        );
        assert_eq!(burst.category, Category::Host);
        assert_eq!(burst.cpu, 1);
        assert!(
            burst.cause.starts_with("kworker/1:1H ran 2.55 ms on CPU 1"),
            "{}",
            burst.cause
        );
        let top = &burst.culprits[0];
        assert_eq!(
            (top.name.as_str(), top.kind, top.origin),
            ("kworker/1:1H", CulpritKind::Task, Origin::Host)
        );
        // Its slice: from its switch-in (5003 us) to its switch-out (7599 us), the timer
        // interrupts inside it included; its own time is without them (25 of 2 us).
        assert_eq!((top.longest_us, top.time_us), (2596.0, 2546.0), "{top:?}");
        let timer = burst
            .culprits
            .iter()
            .find(|c| c.name == "local_timer")
            .unwrap();
        assert_eq!(
            (timer.kind, timer.origin),
            (CulpritKind::Vector, Origin::Kernel)
        );
        // 26 ticks of 2 us, and the first us of tick 76's at the window's end.
        assert_eq!(timer.time_us, 53.0, "{timer:?}");
        assert_eq!(r.summary.explained_share, 1.0);
        assert_eq!(r.summary.causes[0].name, "kworker/1:1H");
    }

    #[test]
    fn an_interrupt_storm_is_named() {
        let mut b = B::new(10_000);
        b.ticks(0..30);
        let irq = b.names.id("virtio1-req.0");
        // 20 handlers of 20 us back to back from 3000 us, over the plant's ticks.
        for i in 0..20 {
            let t = 3000 + i * 21;
            b.ev(t, "swapper/1", Kind::IrqEntry { name: irq });
            b.ev(t + 20, "swapper/1", Kind::IrqExit);
        }
        b.ticks(35..100);
        let r = run(b, &misses(30..33));
        let burst = &r.bursts[0];
        assert_eq!(burst.category, Category::Kernel, "{burst:?}");
        assert!(
            burst
                .cause
                .starts_with("interrupt virtio1-req.0 ran 287 us"),
            "{}",
            burst.cause
        );
        assert_eq!(burst.culprits[0].longest_us, 20.0);
    }

    #[test]
    fn a_stretch_with_no_event_is_the_vcpu_away() {
        let mut b = B::new(10_000);
        b.ticks(0..30);
        // The plant is switched in at 3003 us, then nothing until 5700 us.
        b.timer(3000, "swapper/1");
        b.switch(3003, "swapper/1", "plant-proc");
        b.switch(5700, "plant-proc", "swapper/1");
        b.ticks(58..100);
        let r = run(b, &misses(30..57));
        let burst = &r.bursts[0];
        assert_eq!(burst.category, Category::VcpuAway, "{burst:?}");
        assert_eq!(
            burst.cause,
            "no task of this machine ran for 2.70 ms on CPU 1 (no event at all): the vCPU was away"
        );
        // The plant was switched in, but the stretch is not put down to it.
        assert!(
            !burst.culprits.iter().any(|c| c.name == "plant-proc"),
            "{burst:?}"
        );
        assert_eq!(r.summary.causes[0].name, "vCPU away");
    }

    #[test]
    fn a_burst_nothing_explains_is_reported_and_counted() {
        let mut b = B::new(10_000);
        b.ticks(0..20);
        b.hog(20..30, "kdamond.0");
        b.ticks(30..100);
        let r = run(b, &misses([25, 80]));
        assert_eq!(r.bursts.len(), 2);
        assert_eq!(r.bursts[0].category, Category::Host);
        let lone = &r.bursts[1];
        assert_eq!(lone.category, Category::Unexplained);
        assert!(
            lone.cause
                .starts_with("unexplained: nothing in the trace held"),
            "{}",
            lone.cause
        );
        assert_eq!(r.summary.missed_ticks, 2);
        assert_eq!(r.summary.unexplained_ticks, 1);
        assert_eq!(r.summary.explained_share, 0.5);
        let names: Vec<&str> = r.summary.causes.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["kdamond.0", "unexplained"]);
    }

    #[test]
    fn ticks_outside_the_trace_are_not_traced() {
        let mut b = B::new(5_000);
        b.ticks(0..50);
        let r = run(b, &misses([70]));
        assert_eq!(r.bursts[0].category, Category::NotTraced);
        assert_eq!(r.summary.not_traced_ticks, 1);
        assert_eq!(r.summary.explained_share, 0.0);
    }

    #[test]
    fn the_loop_holding_itself_up_is_named_as_its_own() {
        let mut b = B::new(10_000);
        b.ticks(0..40);
        b.hog(40..46, "plant-proc");
        b.ticks(46..100);
        let r = run(b, &misses(40..46));
        let burst = &r.bursts[0];
        assert_eq!(burst.category, Category::Loop, "{burst:?}");
        // Its own time is the slice less the timer's 5 interrupts of 2 us inside it.
        assert_eq!(
            burst.cause,
            "the loop held itself up: its own tasks ran 586 us of the 601 us window, plant-proc 596 us in one slice on CPU 1 (nothing else held the CPUs 20 us)"
        );
    }

    #[test]
    fn lost_events_are_not_a_cause_but_not_traced() {
        let mut b = B::new(10_000);
        b.ticks(0..30);
        b.ticks(31..100);
        let mut t = b.trace();
        t.cpus[0].lost_after_ns.push(T0 + 2923 * US);
        let r = analyse(
            &t,
            &misses([29]),
            &[],
            &roles(),
            &Config::for_loop(H, BUDGET),
            &Works::default(),
        );
        assert_eq!(
            r.bursts[0].category,
            Category::NotTraced,
            "{:?}",
            r.bursts[0]
        );
        assert!(r.bursts[0].cause.contains("lost"), "{}", r.bursts[0].cause);
    }

    #[test]
    fn ticks_close_together_make_one_burst() {
        let got: Vec<Vec<u64>> = bursts_of(&misses([14, 10, 12, 10, 20, 21]), 2, &[])
            .into_iter()
            .map(|(b, _)| b.into_iter().map(|m| m.k).collect())
            .collect();
        assert_eq!(got, vec![vec![10, 12, 14], vec![20, 21]]);
    }

    #[test]
    fn misses_of_the_run_s_own_fault_are_the_fault_s() {
        let mut b = B::new(10_000);
        b.ticks(0..100);
        let fault = FaultSpan {
            from_tick: 30,
            to_tick: 70,
            what: "fault 0: kill controller".into(),
        };
        // 30..70 missed while the controller was down (the CPU idle but for its timer), and
        // 70, 71 right after: those are not the fault's.
        let r = analyse(
            &b.trace(),
            &misses(30..72),
            std::slice::from_ref(&fault),
            &roles(),
            &Config::for_loop(H, BUDGET),
            &Works::default(),
        );
        assert_eq!(r.bursts.len(), 2);
        assert_eq!((r.bursts[0].first_tick, r.bursts[0].last_tick), (30, 69));
        assert_eq!(r.bursts[0].category, Category::Fault);
        assert_eq!(
            r.bursts[0].cause,
            "fault 0: kill controller: the run's own fault, not a stall"
        );
        assert_eq!(r.bursts[1].category, Category::Unexplained);
        assert_eq!(r.summary.causes[0].name, "the run's faults");
        assert_eq!(r.summary.explained_ticks, 40);
    }

    #[test]
    fn a_long_burst_is_not_put_down_to_the_timer_interrupt() {
        let mut b = B::new(10_000);
        b.ticks(0..100);
        // 40 ticks with the CPU idle but for the plant's 20 us and the 2 us timer a tick:
        // the timer's 80 us are over 20 us but not a tenth of the window.
        let r = run(b, &misses(30..70));
        assert_eq!(
            r.bursts[0].category,
            Category::Unexplained,
            "{:?}",
            r.bursts[0]
        );
    }

    /// The plant's integration of every tick of 0..100 (1.5 us, done 21 us into the tick),
    /// but tick 40's, which took `slow_ns` and ended 83 us into it.
    fn integrations(slow_ns: u64) -> Works {
        let mut w = Works::default();
        let kind = w.kind("plant-proc", "integration");
        w.works = (0..100)
            .map(|k| Work {
                kind,
                tick: k,
                end_ns: T0 + (k * 100 + if k == 40 { 83 } else { 21 }) * US,
                took_ns: if k == 40 { slow_ns } else { 1_500 },
            })
            .collect();
        w
    }

    fn run_with(b: B, missed: &[MissedTick], works: &Works) -> StallReport {
        analyse(
            &b.trace(),
            missed,
            &[],
            &roles(),
            &Config::for_loop(H, BUDGET),
            works,
        )
    }

    #[test]
    fn fixed_work_run_slow_with_its_task_on_the_cpu_is_the_vcpu_s() {
        let build = || {
            let mut b = B::new(10_000);
            b.ticks(0..40);
            // Tick 40: the plant holds CPU 1 for 82 us, a timer interrupt inside.
            b.timer(4000, "swapper/1");
            b.switch(4003, "swapper/1", "plant-proc");
            b.timer(4050, "plant-proc");
            b.switch(4085, "plant-proc", "swapper/1");
            b.ticks(41..100);
            b
        };
        // Without the record's times, the loop's own long slice is all there is to go by.
        let r = run_with(build(), &misses([40]), &Works::default());
        assert_eq!(r.bursts[0].category, Category::Loop, "{:?}", r.bursts[0]);
        // With them: its integration took 52 times its median inside that slice.
        let r = run_with(build(), &misses([40]), &integrations(78_000));
        let burst = &r.bursts[0];
        assert_eq!(burst.category, Category::VcpuSlow, "{burst:?}");
        assert_eq!(burst.cpu, 1);
        assert_eq!(
            burst.cause,
            "the vCPU ran slowly or was away under the loop's own fixed work: plant-proc's integration of tick 40 took 78.0 us, 52 times its run's median of 1.5 us, while plant-proc held CPU 1 throughout (interrupts 2 us of it): the same arithmetic with the CPU to itself is that slow only when the hypervisor slows or takes the vCPU"
        );
        assert_eq!(r.summary.causes[0].name, "vCPU slow or away");
        assert!(r.summary.causes[0].category.explained());
        // An integration only 8 times its median is not evidence.
        let r = run_with(build(), &misses([40]), &integrations(12_000));
        assert_eq!(r.bursts[0].category, Category::Loop, "{:?}", r.bursts[0]);
    }

    #[test]
    fn slow_work_is_no_evidence_when_its_task_lost_the_cpu_meanwhile() {
        let mut b = B::new(10_000);
        b.ticks(0..40);
        // Tick 40: a kworker takes the CPU for 10 us in the middle of the plant's work.
        b.timer(4000, "swapper/1");
        b.switch(4003, "swapper/1", "plant-proc");
        b.switch(4030, "plant-proc", "kworker/1:1");
        b.switch(4040, "kworker/1:1", "plant-proc");
        b.switch(4100, "plant-proc", "swapper/1");
        b.ticks(41..100);
        let r = run_with(b, &misses([40]), &integrations(78_000));
        let burst = &r.bursts[0];
        assert_eq!(burst.category, Category::Loop, "{burst:?}");
        assert!(
            burst.cause.starts_with("the loop held itself up:"),
            "{}",
            burst.cause
        );
    }

    #[test]
    fn an_unexplained_burst_with_slow_work_in_it_is_the_vcpu_s() {
        let mut b = B::new(10_000);
        b.ticks(0..40);
        // Tick 40: the plant's slice is 45 us (under the loop's half budget), its work slow.
        b.timer(4000, "swapper/1");
        b.switch(4003, "swapper/1", "plant-proc");
        b.switch(4048, "plant-proc", "swapper/1");
        b.ticks(41..100);
        let mut w = integrations(40_000);
        w.works[40].end_ns = T0 + 4046 * US;
        let r = run_with(b, &misses([40]), &w);
        assert_eq!(
            r.bursts[0].category,
            Category::VcpuSlow,
            "{:?}",
            r.bursts[0]
        );
        assert!(
            r.bursts[0]
                .cause
                .contains("integration of tick 40 took 40.0 us, 27 times"),
            "{}",
            r.bursts[0].cause
        );
    }

    #[test]
    fn the_run_s_own_processes_are_told_from_the_host() {
        let mut b = B::new(10_000);
        b.ticks(0..10);
        b.hog(10..14, "monitor");
        b.ticks(14..100);
        let r = run(b, &misses(10..14));
        assert_eq!(r.bursts[0].category, Category::Run);
        assert_eq!(r.summary.causes[0].category, Category::Run);
    }
}
