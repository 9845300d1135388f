//! `launch export RUN --trace`: a Chrome trace-event JSON file (the "JSON object format":
//! Perfetto's UI and chrome://tracing open it) of each tick's stages in a window of the run.
//!
//! Tracks (a trace "process" each, named): **plant** (`tick` [woke, truth published] holding
//! `publish measurement` [woke, measurement published], `await command` [measurement
//! published, integration began] with `command back` [command published, received] inside,
//! and `integrate` [truth published - integration time, truth published]; the wake-up's
//! lateness [deadline, woke] on a thread of its own, since a late wake can overlap the tick
//! before), **observer** (`observe` [measurement received, estimate published] holding
//! `observer compute`), **controller** (`control` [estimate received, command published]
//! holding `controller compute`), **monitor** (how long each topic's message took to reach
//! it, as counters), **faults** (the report's faults as instants and, where both ends are in
//! the window, spans; the launcher's events as instants) and **stalls** (`stalls.json`'s
//! stalls as spans, one thread per CPU, their culprits' times inside). Missed and skipped
//! ticks are instants on the plant's tick thread. The clock readings are the messages'
//! own (CLOCK_MONOTONIC), shown in us from the run's `t0`.
//!
//! The window is of ticks, by sample time (`--window A..B` s; default: 2 s centred on the
//! worst burst of misses, found by a first pass over the truths). Streaming: events are
//! written as the record is read; only small rings and the few ticks that stalls and faults
//! need are kept.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::Path;

use nmpc_core::faults::SUPERVISOR_LOG;
use nmpc_msgs::record::Entry;
use nmpc_msgs::{ControlCommand, Truth, NO_SEQ};
use serde_json::{json, Value};

use super::stalls::{self, Stall};
use super::{ExportError, Input, Output, PassStats, Progress};

/// A window of run time, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    /// From, s (inclusive).
    pub from_s: f64,
    /// To, s (exclusive).
    pub to_s: f64,
}

/// `--window A..B`.
pub fn parse_window(s: &str) -> Result<Window, String> {
    let bad = || format!("{s:?}: a window is FROM..TO in s of run time, e.g. 1.5..3.5");
    let (a, b) = s.split_once("..").ok_or_else(bad)?;
    let from_s: f64 = a.trim().parse().map_err(|_| bad())?;
    let to_s: f64 = b.trim().parse().map_err(|_| bad())?;
    if !(from_s.is_finite() && to_s.is_finite() && from_s >= 0.0 && to_s > from_s) {
        return Err(format!("{s:?}: FROM must be >= 0 and TO > FROM"));
    }
    Ok(Window { from_s, to_s })
}

/// The default window's width, s.
pub const DEFAULT_WINDOW_S: f64 = 2.0;

/// Misses at most this far apart (s) are one burst.
pub const BURST_GAP_S: f64 = 0.01;

/// What the trace holds.
#[derive(Debug, Clone, Default)]
pub struct TraceSummary {
    /// The window, s.
    pub window: Option<Window>,
    /// Why this window.
    pub reason: String,
    /// Ticks in the window.
    pub ticks: (u64, u64),
    /// Events written.
    pub events: u64,
    /// Spans (`X` events) per name.
    pub spans: BTreeMap<String, u64>,
    /// Instants per name.
    pub instants: BTreeMap<String, u64>,
}

impl TraceSummary {
    /// As JSON (the command's summary).
    pub fn to_json(&self) -> Value {
        let w = self.window.unwrap_or(Window {
            from_s: 0.0,
            to_s: 0.0,
        });
        json!({
            "window_s": [w.from_s, w.to_s],
            "window_reason": self.reason,
            "window_ticks": [self.ticks.0, self.ticks.1],
            "events": self.events,
            "spans": self.spans,
            "instants": self.instants,
        })
    }
}

/// A miss: a tick whose command missed its deadline, or one the plant skipped.
fn is_miss(t: &Truth) -> bool {
    t.header.is_run_tick() && (t.is_miss() || t.header.is_skipped())
}

/// The first pass: the worst burst of misses (most misses, no two more than
/// [`BURST_GAP_S`] apart; the first of equals), else the slowest loop latency.
fn choose_window(input: &Input, progress: &mut Progress) -> Result<(Window, String), ExportError> {
    let h = input.rec.scenario.h;
    let gap = ((BURST_GAP_S / h).round() as u64).max(1);
    let mut best: Option<(u64, u64, u64)> = None;
    let mut cur: Option<(u64, u64, u64)> = None;
    let mut slowest: Option<(u64, u64)> = None;
    input.pass(progress, |e| {
        let Entry::Truth(t, _) = e else { return Ok(()) };
        if !t.header.is_run_tick() {
            return Ok(());
        }
        let k = t.header.seq;
        if is_miss(t) {
            cur = match cur {
                Some((a, b, n)) if k >= b && k - b <= gap => Some((a, k, n + 1)),
                _ => Some((k, k, 1)),
            };
            let c = cur.expect("set above");
            if best.is_none_or(|b| c.2 > b.2) {
                best = Some(c);
            }
        } else if t.command_received_ns != 0 {
            let lat = t
                .command_received_ns
                .saturating_sub(t.measurement_published_ns);
            if slowest.is_none_or(|(_, l)| lat > l) {
                slowest = Some((k, lat));
            }
        }
        Ok(())
    })?;
    let duration = input.rec.scenario.duration_s();
    let (centre, reason) = match (best, slowest) {
        (Some((a, b, n)), _) => (
            (a + b) as f64 * h / 2.0,
            format!("the worst burst of misses: {n} miss(es), ticks {a}..={b}"),
        ),
        (None, Some((k, lat))) => (
            k as f64 * h,
            format!(
                "no misses; the slowest loop latency, {:.1} us at tick {k}",
                lat as f64 / 1e3
            ),
        ),
        (None, None) => (0.0, "no misses and no loop latency in the record".into()),
    };
    let to = (centre + DEFAULT_WINDOW_S / 2.0)
        .max(DEFAULT_WINDOW_S)
        .min(duration);
    let from = (to - DEFAULT_WINDOW_S).max(0.0);
    Ok((
        Window {
            from_s: from,
            to_s: to,
        },
        reason,
    ))
}

/// Writes `input`'s trace to `path`.
pub fn export(
    input: &Input,
    path: &Path,
    window: Option<Window>,
    progress: &mut Progress,
) -> Result<(TraceSummary, PassStats), ExportError> {
    let duration = input.rec.scenario.duration_s();
    let (window, reason) = match window {
        Some(w) if w.from_s >= duration => {
            return Err(ExportError::Input {
                path: input.rec.path.clone(),
                what: format!(
                    "--window {}..{}: the run lasts {duration} s",
                    w.from_s, w.to_s
                ),
            })
        }
        Some(w) => (w, "asked (--window)".to_string()),
        None => {
            let mut first = Progress::new("trace window", input.rec.scenario.ticks, progress.json);
            choose_window(input, &mut first)?
        }
    };
    let h = input.rec.scenario.h;
    let ticks = (
        (window.from_s / h - 1e-6).ceil().max(0.0) as u64,
        ((window.to_s.min(duration)) / h - 1e-6).ceil() as u64,
    );
    let stalls = stalls::read(&input.dir)?;
    let faults = input.fault_outcomes()?;
    let output = Output::create(path)?;
    let file = output.file()?;
    let mut w = Events::new(BufWriter::with_capacity(1 << 20, file), path);
    w.begin(input)?;
    let mut pass = TicksPass::new(ticks, &stalls, &faults);
    let stats = input.pass(progress, |e| pass.entry(e, &mut w))?;
    pass.finish(&mut w, input, &stalls, &faults)?;
    let summary = w.end(window, reason, ticks)?;
    output.commit()?;
    Ok((summary, stats))
}

/// The trace's processes (tracks).
#[derive(Debug, Clone, Copy)]
enum Track {
    Plant = 1,
    Observer = 2,
    Controller = 3,
    Monitor = 4,
    Faults = 5,
    Stalls = 6,
}

const TRACKS: [(Track, &str); 6] = [
    (Track::Plant, "plant"),
    (Track::Observer, "observer"),
    (Track::Controller, "controller"),
    (Track::Monitor, "monitor"),
    (Track::Faults, "faults and supervision"),
    (Track::Stalls, "stalls"),
];

/// The plant's threads.
const TICK_TID: u32 = 1;
const WAKE_TID: u32 = 2;
/// The supervisor's events' thread on the faults track.
const SUPERVISOR_TID: u32 = 1000;

/// The event writer: one JSON object per line in `traceEvents`.
struct Events<'p, W: Write> {
    out: W,
    path: &'p Path,
    line: String,
    origin: Option<u64>,
    summary: TraceSummary,
}

impl<'p, W: Write> Events<'p, W> {
    fn new(out: W, path: &'p Path) -> Self {
        Self {
            out,
            path,
            line: String::with_capacity(256),
            origin: None,
            summary: TraceSummary::default(),
        }
    }

    fn io(&self, e: std::io::Error) -> ExportError {
        ExportError::write(self.path, e)
    }

    fn begin(&mut self, input: &Input) -> Result<(), ExportError> {
        let head = format!(
            "{{\"displayTimeUnit\":\"ns\",\"otherData\":{},\"traceEvents\":[\n",
            json!({"run_id": input.rec.header.run_id, "scenario": input.rec.header.scenario_source,
                   "clock": "CLOCK_MONOTONIC, us from the run's t0"})
        );
        self.out
            .write_all(head.as_bytes())
            .map_err(|e| self.io(e))?;
        for (i, (t, name)) in TRACKS.iter().enumerate() {
            let sep = if i == 0 { "" } else { ",\n" };
            let m = json!({"ph": "M", "pid": *t as u32, "name": "process_name", "args": {"name": name}});
            let o = json!({"ph": "M", "pid": *t as u32, "name": "process_sort_index", "args": {"sort_index": *t as u32}});
            write!(self.out, "{sep}{m},\n{o}").map_err(|e| self.io(e))?;
        }
        for (tid, name) in [(TICK_TID, "ticks"), (WAKE_TID, "wake lateness")] {
            let m = json!({"ph": "M", "pid": Track::Plant as u32, "tid": tid, "name": "thread_name", "args": {"name": name}});
            write!(self.out, ",\n{m}").map_err(|e| self.io(e))?;
        }
        Ok(())
    }

    /// The time origin: the run's t0 (from its Start), else the first clock reading.
    fn ts(&mut self, ns: u64) -> f64 {
        let o = *self.origin.get_or_insert(ns);
        (ns as f64 - o as f64) / 1e3
    }

    fn emit(&mut self) -> Result<(), ExportError> {
        self.out.write_all(b",\n").map_err(|e| self.io(e))?;
        self.out
            .write_all(self.line.as_bytes())
            .map_err(|e| self.io(e))?;
        self.summary.events += 1;
        Ok(())
    }

    /// A span [from, to] (clamped to at least 0 long) with `args` (a JSON object's body).
    fn span(
        &mut self,
        track: Track,
        tid: u32,
        name: &str,
        from: u64,
        to: u64,
        args: fmt::Arguments<'_>,
    ) -> Result<(), ExportError> {
        let ts = self.ts(from);
        let dur = to.saturating_sub(from) as f64 / 1e3;
        self.line.clear();
        let _ = write!(
            self.line,
            "{{\"ph\":\"X\",\"pid\":{},\"tid\":{tid},\"name\":{},\"ts\":{ts:.3},\"dur\":{dur:.3},\"args\":{{{args}}}}}",
            track as u32,
            json!(name)
        );
        *self.summary.spans.entry(name.to_string()).or_default() += 1;
        self.emit()
    }

    fn instant(
        &mut self,
        track: Track,
        tid: u32,
        scope: char,
        name: &str,
        at: u64,
        args: fmt::Arguments<'_>,
    ) -> Result<(), ExportError> {
        let ts = self.ts(at);
        self.line.clear();
        let _ = write!(
            self.line,
            "{{\"ph\":\"i\",\"s\":\"{scope}\",\"pid\":{},\"tid\":{tid},\"name\":{},\"ts\":{ts:.3},\"args\":{{{args}}}}}",
            track as u32,
            json!(name)
        );
        *self.summary.instants.entry(name.to_string()).or_default() += 1;
        self.emit()
    }

    fn counter(
        &mut self,
        track: Track,
        name: &str,
        at: u64,
        series: &str,
        v: f64,
    ) -> Result<(), ExportError> {
        let ts = self.ts(at);
        self.line.clear();
        let _ = write!(
            self.line,
            "{{\"ph\":\"C\",\"pid\":{},\"name\":\"{name}\",\"ts\":{ts:.3},\"args\":{{\"{series}\":{v:.3}}}}}",
            track as u32
        );
        self.emit()
    }

    fn end(
        mut self,
        window: Window,
        reason: String,
        ticks: (u64, u64),
    ) -> Result<TraceSummary, ExportError> {
        self.out.write_all(b"\n]}\n").map_err(|e| self.io(e))?;
        self.out.flush().map_err(|e| self.io(e))?;
        self.summary.window = Some(window);
        self.summary.reason = reason;
        self.summary.ticks = ticks;
        Ok(self.summary)
    }
}

use std::fmt;

/// Ring of command publications by tick (truth `k` follows command `k` closely).
const RING: usize = 256;

/// The second pass: the window's ticks as events.
struct TicksPass {
    ticks: (u64, u64),
    commands: Vec<(u64, u64)>,
    /// Ticks whose times the stalls and the faults need: tick -> (woke, deadline, truth
    /// published).
    wanted: HashMap<u64, Option<(u64, u64, u64)>>,
    /// The window's first and last clock readings (for the supervisor's events).
    span_ns: Option<(u64, u64)>,
    /// When the last wake span ended (the next begins no earlier: spans of one thread nest).
    wake_end: u64,
}

impl TicksPass {
    fn new(ticks: (u64, u64), stalls: &[Stall], faults: &[Value]) -> Self {
        let clamp = |k: u64| k.clamp(ticks.0, ticks.1.saturating_sub(1));
        let mut wanted = HashMap::new();
        for s in stalls {
            if s.last_tick >= ticks.0 && s.first_tick < ticks.1 {
                wanted.insert(clamp(s.first_tick), None);
                wanted.insert(clamp(s.last_tick), None);
            }
        }
        for f in faults {
            for key in ["injected_tick", "ended_tick"] {
                if let Some(k) = f[key].as_u64().filter(|k| (ticks.0..ticks.1).contains(k)) {
                    wanted.insert(k, None);
                }
            }
        }
        Self {
            ticks,
            commands: vec![(NO_SEQ, 0); RING],
            wanted,
            span_ns: None,
            wake_end: 0,
        }
    }

    fn in_window(&self, k: u64) -> bool {
        (self.ticks.0..self.ticks.1).contains(&k)
    }

    fn entry<W: Write>(&mut self, e: &Entry, w: &mut Events<'_, W>) -> Result<(), ExportError> {
        match e {
            Entry::Control(c, _)
                if c.command() == Ok(ControlCommand::Start) && w.origin.is_none() =>
            {
                w.origin = Some(c.t0_ns);
            }
            Entry::Estimate(est, _)
                if est.header.is_run_tick() && self.in_window(est.header.seq) =>
            {
                let (from, to) = (
                    est.measurement_received_ns,
                    est.header.publish_time_ns.max(est.measurement_received_ns),
                );
                let k = est.header.seq;
                w.span(
                    Track::Observer,
                    1,
                    "observe",
                    from,
                    to,
                    format_args!("\"tick\":{k},\"missed\":{}", est.missed),
                )?;
                let c = (from + est.compute_ns).min(to);
                w.span(
                    Track::Observer,
                    1,
                    "observer compute",
                    from,
                    c,
                    format_args!("\"tick\":{k}"),
                )?;
            }
            Entry::Command(c, _) if c.header.is_run_tick() => {
                let k = c.header.seq;
                self.commands[(k % RING as u64) as usize] = (k, c.header.publish_time_ns);
                if self.in_window(k) {
                    let (from, to) = (
                        c.estimate_received_ns,
                        c.header.publish_time_ns.max(c.estimate_received_ns),
                    );
                    w.span(
                        Track::Controller,
                        1,
                        "control",
                        from,
                        to,
                        format_args!("\"tick\":{k}"),
                    )?;
                    let e = (from + c.compute_ns).min(to);
                    w.span(
                        Track::Controller,
                        1,
                        "controller compute",
                        from,
                        e,
                        format_args!("\"tick\":{k}"),
                    )?;
                }
            }
            Entry::Truth(t, at) if t.header.is_run_tick() => {
                let k = t.header.seq;
                if let Some(slot) = self.wanted.get_mut(&k) {
                    let deadline = t.wake_ns.saturating_sub(t.wake_lateness_ns);
                    *slot = Some((t.wake_ns, deadline, t.header.publish_time_ns));
                }
                if self.in_window(k) {
                    self.truth(t, w)?;
                    w.counter(
                        Track::Monitor,
                        "monitor lag us",
                        *at,
                        "truth",
                        lag_us(t.header.publish_time_ns, *at),
                    )?;
                }
            }
            Entry::Measurement(m, at) if m.header.is_run_tick() && self.in_window(m.header.seq) => {
                w.counter(
                    Track::Monitor,
                    "monitor lag us",
                    *at,
                    "measurement",
                    lag_us(m.header.publish_time_ns, *at),
                )?;
            }
            _ => {}
        }
        Ok(())
    }

    /// The plant's spans of tick `k`, nested: tick > publish measurement, await command (>
    /// command back), integrate; the miss instant; the lateness on its own thread.
    fn truth<W: Write>(&mut self, t: &Truth, w: &mut Events<'_, W>) -> Result<(), ExportError> {
        let k = t.header.seq;
        let woke = t.wake_ns;
        let published = t.measurement_published_ns.max(woke);
        let end = t.header.publish_time_ns.max(published);
        let integrating = end.saturating_sub(t.integration_ns).max(published);
        let deadline = woke.saturating_sub(t.wake_lateness_ns);
        let (first, last) = self.span_ns.unwrap_or((woke, end));
        self.span_ns = Some((first.min(woke), last.max(end)));
        let kind = if t.header.is_skipped() {
            "skipped"
        } else {
            "tick"
        };
        w.span(
            Track::Plant,
            TICK_TID,
            "tick",
            woke,
            end,
            format_args!(
                "\"tick\":{k},\"kind\":\"{kind}\",\"hold_reason\":{}",
                t.hold_reason
            ),
        )?;
        w.span(
            Track::Plant,
            TICK_TID,
            "publish measurement",
            woke,
            published,
            format_args!("\"tick\":{k}"),
        )?;
        if !t.header.is_skipped() {
            // A skipped tick awaits no command (the plant runs it without the controller).
            w.span(
                Track::Plant,
                TICK_TID,
                "await command",
                published,
                integrating,
                format_args!("\"tick\":{k}"),
            )?;
        }
        let (ck, cpub) = self.commands[(k % RING as u64) as usize];
        if ck == k && t.command_received_ns != 0 {
            let from = cpub.clamp(published, integrating);
            let to = t.command_received_ns.clamp(from, integrating);
            w.span(
                Track::Plant,
                TICK_TID,
                "command back",
                from,
                to,
                format_args!("\"tick\":{k}"),
            )?;
        }
        w.span(
            Track::Plant,
            TICK_TID,
            "integrate",
            integrating,
            end,
            format_args!("\"tick\":{k}"),
        )?;
        // From the deadline, or from the last wake-up when the plant woke more than a
        // period late (its deadline was before that one): spans of a thread must nest. The
        // lateness itself is in args and on the counter.
        let from = deadline.max(self.wake_end).min(woke);
        self.wake_end = woke;
        let late_us = t.wake_lateness_ns as f64 / 1e3;
        w.span(
            Track::Plant,
            WAKE_TID,
            "wake lateness",
            from,
            woke,
            format_args!("\"tick\":{k},\"lateness_us\":{late_us:.3}"),
        )?;
        w.counter(Track::Plant, "wake lateness us", woke, "wake", late_us)?;
        if is_miss(t) {
            let name = if t.header.is_skipped() {
                "skipped tick"
            } else {
                "deadline miss"
            };
            w.instant(
                Track::Plant,
                TICK_TID,
                't',
                name,
                integrating,
                format_args!("\"tick\":{k},\"hold_reason\":{}", t.hold_reason),
            )?;
        }
        if t.command_received_ns != 0 {
            let lat = t
                .command_received_ns
                .saturating_sub(t.measurement_published_ns);
            w.counter(
                Track::Plant,
                "loop latency us",
                woke,
                "loop",
                lat as f64 / 1e3,
            )?;
        }
        Ok(())
    }

    /// After the pass: the stalls, the faults and the supervisor's events of the window.
    fn finish<W: Write>(
        &self,
        w: &mut Events<'_, W>,
        input: &Input,
        stalls: &[Stall],
        faults: &[Value],
    ) -> Result<(), ExportError> {
        let clamp = |k: u64| k.clamp(self.ticks.0, self.ticks.1.saturating_sub(1));
        let time = |k: u64| self.wanted.get(&k).copied().flatten();
        for s in stalls
            .iter()
            .filter(|s| s.last_tick >= self.ticks.0 && s.first_tick < self.ticks.1)
        {
            let (Some((_, from, _)), Some((_, _, to))) =
                (time(clamp(s.first_tick)), time(clamp(s.last_tick)))
            else {
                continue;
            };
            stall(w, s, from, to)?;
        }
        for f in faults {
            fault(w, f, &time)?;
        }
        let Some((first, last)) = self.span_ns else {
            return Ok(());
        };
        let path = input.dir.join(SUPERVISOR_LOG);
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        for v in text
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        {
            let Some(t) = v["t_ns"].as_u64().filter(|t| (first..=last).contains(t)) else {
                continue;
            };
            let name = format!(
                "{} {}",
                v["process"].as_str().unwrap_or("?"),
                v["kind"].as_str().unwrap_or("?")
            );
            w.instant(
                Track::Faults,
                SUPERVISOR_TID,
                'p',
                &name,
                t,
                format_args!("\"event\":{v}"),
            )?;
        }
        Ok(())
    }
}

fn lag_us(published: u64, received: u64) -> f64 {
    (received as f64 - published as f64) / 1e3
}

/// A stall's span [deadline of its first tick, truth of its last], on its CPU's thread, with
/// its culprits' times one after another inside (those without a time are in its args).
fn stall<W: Write>(
    w: &mut Events<'_, W>,
    s: &Stall,
    from: u64,
    to: u64,
) -> Result<(), ExportError> {
    let tid = s.cpu.map_or(0, |c| c + 1);
    let names: Vec<&str> = s.culprits.iter().map(|c| c.name.as_str()).collect();
    w.span(
        Track::Stalls,
        tid,
        &format!("stall: {}", s.cause),
        from,
        to.max(from),
        format_args!(
            "\"first_tick\":{},\"last_tick\":{},\"cpu\":{},\"culprits\":{}",
            s.first_tick,
            s.last_tick,
            json!(s.cpu),
            json!(names)
        ),
    )?;
    let mut at = from;
    for c in &s.culprits {
        let Some(ns) = c.time_ns else { continue };
        let end = (at + ns).min(to.max(from));
        w.span(
            Track::Stalls,
            tid,
            &c.name,
            at,
            end,
            format_args!("\"time_ns\":{ns}"),
        )?;
        at = end;
    }
    Ok(())
}

/// A fault: an instant at its injected tick's wake-up and, when its end is in the window
/// too, a span to it.
fn fault<W: Write>(
    w: &mut Events<'_, W>,
    f: &Value,
    time: &impl Fn(u64) -> Option<(u64, u64, u64)>,
) -> Result<(), ExportError> {
    let index = f["index"].as_u64().unwrap_or(0);
    let name = format!(
        "fault {index}: {} {}",
        f["kind"].as_str().unwrap_or("?"),
        f["target"].as_str().unwrap_or("?")
    );
    let Some((from, _, _)) = f["injected_tick"].as_u64().and_then(time) else {
        return Ok(());
    };
    let tid = index as u32 + 1;
    w.instant(
        Track::Faults,
        tid,
        'g',
        &name,
        from,
        format_args!("\"fault\":{f}"),
    )?;
    if let Some((to, _, _)) = f["ended_tick"].as_u64().and_then(time) {
        w.span(
            Track::Faults,
            tid,
            &name,
            from,
            to.max(from),
            format_args!("\"index\":{index}"),
        )?;
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nmpc_core::Scenario;
    use nmpc_msgs::record::{RecordWriter, SegmentHeader, RECORD_FILE};
    use nmpc_msgs::{
        Command, Control, Estimate, Header, JointVec, Measurement, TickKind, TimingMode,
    };

    /// Clock readings of the hand-made record: tick k's plant wakes at `T0 + k h`.
    const T0: u64 = 1_000_000_000;
    const H: u64 = 100_000;

    /// A hand-made record of `ticks` ticks of the default scenario in `dir` (`run` a
    /// record's run id): every message of every tick, with fixed stage times; the ticks in
    /// `misses` missed their deadline (their command published after their truth); the ticks
    /// in `skipped` were skipped, the plant waking 250 us (2.5 periods) late.
    pub(crate) fn write_record(dir: &Path, ticks: u64, misses: &[u64], skipped: &[u64]) {
        let scenario = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
            .unwrap()
            .with_duration(ticks as f64 * H as f64 / 1e9)
            .unwrap();
        assert_eq!(scenario.ticks, ticks);
        let header = SegmentHeader {
            abi_version: nmpc_msgs::ABI_VERSION,
            flags: 0,
            created_ns: 1,
            duration_s: scenario.duration_s(),
            run_id: "handmade".into(),
            scenario_source: scenario.source.clone(),
            scenario_toml: scenario.to_toml().unwrap(),
            faults_toml: String::new(),
        };
        let f = std::fs::File::create(dir.join(RECORD_FILE)).unwrap();
        let mut w = RecordWriter::begin(std::io::BufWriter::new(f), &header).unwrap();
        w.control(&Control::start(0, TimingMode::Realtime, T0, H, ticks), 5)
            .unwrap();
        let q = JointVec::from([0.1, 0.2]);
        for k in 0..ticks {
            let base = T0 + k * H;
            let skip = skipped.contains(&k);
            let kind = if skip {
                TickKind::Skipped
            } else {
                TickKind::Tick
            };
            let hd = |at: u64| Header {
                publish_time_ns: at,
                ..Header::of_kind(k, k * H, kind)
            };
            let miss = misses.contains(&k);
            let m = Measurement {
                header: hd(base + 2_000),
                y: q,
                ..Default::default()
            };
            w.measurement(&m, base + 2_500).unwrap();
            let e = Estimate {
                header: hd(base + 8_000),
                qhat: q,
                measurement_received_ns: base + 3_000,
                measurement_published_ns: base + 2_000,
                compute_ns: 4_000,
                ..Default::default()
            };
            w.estimate(&e, base + 8_500).unwrap();
            let c = Command {
                header: hd(base + if miss { 60_000 } else { 20_000 }),
                u: q,
                estimate_received_ns: base + 9_000,
                compute_ns: 10_000,
                ..Default::default()
            };
            if !miss && !skip {
                w.command(&c, base + 20_500).unwrap();
            }
            let t = Truth {
                header: hd(base + 55_000),
                q,
                wake_ns: base + 500,
                wake_lateness_ns: if skip { 250_000 } else { 500 },
                measurement_published_ns: base + 2_000,
                command_received_ns: if miss || skip { 0 } else { base + 21_000 },
                integration_ns: 3_000,
                deadline_miss: u32::from(miss),
                hold_reason: if skip { 6 } else { u32::from(miss) },
                ..Default::default()
            };
            w.truth(&t, base + 55_500).unwrap();
            if miss {
                w.command(&c, base + 60_500).unwrap();
            }
        }
        w.end(T0 + ticks * H).unwrap();
    }

    fn trace_of(dir: &Path, window: Option<Window>) -> (Value, TraceSummary) {
        let input = Input::open(dir).unwrap();
        let out = dir.join("trace.json");
        let mut p = Progress::new("test", input.rec.scenario.ticks, false);
        let (s, _) = export(&input, &out, window, &mut p).unwrap();
        let v: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
        (v, s)
    }

    fn events<'a>(v: &'a Value, ph: &str, name: &str) -> Vec<&'a Value> {
        v["traceEvents"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["ph"] == ph && e["name"] == name)
            .collect()
    }

    #[test]
    fn the_default_window_is_centred_on_the_worst_burst_and_holds_its_misses() {
        let dir = tempfile::tempdir().unwrap();
        // A burst of 11 misses at 3.0 s, a lone miss at 0.5 s: 5 s of ticks.
        let burst: Vec<u64> = (30_000..30_011).chain([5_000]).collect();
        write_record(dir.path(), 50_000, &burst, &[]);
        let (v, s) = trace_of(dir.path(), None);
        let w = s.window.unwrap();
        assert!(
            (w.from_s - 2.0005).abs() < 1e-9 && (w.to_s - 4.0005).abs() < 1e-9,
            "{w:?}"
        );
        assert!(
            s.reason.contains("11 miss(es), ticks 30000..=30010"),
            "{}",
            s.reason
        );
        let misses = events(&v, "i", "deadline miss");
        let mut ticks: Vec<u64> = misses
            .iter()
            .map(|e| e["args"]["tick"].as_u64().unwrap())
            .collect();
        ticks.sort();
        assert_eq!(ticks, (30_000..30_011).collect::<Vec<_>>());
        // Every tick of the window has its stages, nested in its tick span.
        let n = s.ticks.1 - s.ticks.0;
        assert_eq!(n, 20_000);
        for name in [
            "tick",
            "publish measurement",
            "await command",
            "integrate",
            "wake lateness",
            "observe",
            "observer compute",
            "control",
            "controller compute",
        ] {
            assert_eq!(s.spans[name], n, "{name}");
            assert_eq!(events(&v, "X", name).len() as u64, n, "{name}");
        }
        // A missed tick has no command back.
        assert_eq!(s.spans["command back"], n - 11);
        let tick = events(&v, "X", "tick")
            .into_iter()
            .find(|e| e["args"]["tick"] == 30_000)
            .unwrap();
        let (a, b) = (
            tick["ts"].as_f64().unwrap(),
            tick["ts"].as_f64().unwrap() + tick["dur"].as_f64().unwrap(),
        );
        for name in ["publish measurement", "await command", "integrate"] {
            let e = events(&v, "X", name)
                .into_iter()
                .find(|e| e["args"]["tick"] == 30_000)
                .unwrap();
            let (c, d) = (
                e["ts"].as_f64().unwrap(),
                e["ts"].as_f64().unwrap() + e["dur"].as_f64().unwrap(),
            );
            assert!(
                a - 1e-3 <= c && d <= b + 1e-3,
                "{name} [{c}, {d}] outside the tick [{a}, {b}]"
            );
        }
        // Microseconds from t0: tick 30000 woke 500 ns after its due time.
        assert!((a - (30_000.0 * 100.0 + 0.5)).abs() < 1e-6, "{a}");
    }

    #[test]
    fn stalls_become_spans_with_their_culprits_inside_and_their_absence_is_none() {
        let dir = tempfile::tempdir().unwrap();
        write_record(dir.path(), 5_000, &[100], &[]);
        let (v, s) = trace_of(dir.path(), None);
        assert!(
            !s.spans.keys().any(|k| k.starts_with("stall")),
            "{:?}",
            s.spans
        );
        std::fs::write(
            dir.path().join(stalls::STALLS_FILE),
            r#"[{"first_tick": 100, "last_tick": 102, "cpu": 1, "cause": "irq storm",
                 "culprits": [{"name": "irq/42-eth0", "time_ns": 150000}, {"name": "kworker/1:2"}]},
                {"first_tick": 90000, "last_tick": 90001, "cpu": 0, "cause": "outside"}]"#,
        )
        .unwrap();
        let (v2, s2) = trace_of(
            dir.path(),
            Some(Window {
                from_s: 0.0,
                to_s: 0.5,
            }),
        );
        assert_eq!(s2.spans["stall: irq storm"], 1);
        assert!(!s2.spans.contains_key("stall: outside"));
        let stall = &events(&v2, "X", "stall: irq storm")[0];
        // From tick 100's due time to tick 102's truth.
        assert!(
            (stall["ts"].as_f64().unwrap() - 10_000.0).abs() < 1e-6,
            "{stall}"
        );
        assert!(
            (stall["dur"].as_f64().unwrap() - (200.0 + 55.0)).abs() < 1e-6,
            "{stall}"
        );
        assert_eq!(stall["tid"], 2);
        assert_eq!(
            stall["args"]["culprits"],
            json!(["irq/42-eth0", "kworker/1:2"])
        );
        let c = &events(&v2, "X", "irq/42-eth0")[0];
        assert_eq!(
            (c["ts"].as_f64(), c["dur"].as_f64()),
            (stall["ts"].as_f64(), Some(150.0))
        );
        assert_eq!(c["tid"], stall["tid"]);
        // The window is the run's 0.5 s, whose one miss is an instant.
        assert_eq!(events(&v, "i", "deadline miss").len(), 1);
    }

    #[test]
    fn a_window_past_the_run_is_bad_input() {
        let dir = tempfile::tempdir().unwrap();
        write_record(dir.path(), 100, &[], &[]);
        let input = Input::open(dir.path()).unwrap();
        let mut p = Progress::new("test", 100, false);
        let w = Window {
            from_s: 5.0,
            to_s: 6.0,
        };
        let e = export(&input, &dir.path().join("t.json"), Some(w), &mut p).unwrap_err();
        assert_eq!(e.exit_code(), nmpc_node::EXIT_USAGE);
        assert!(e.to_string().contains("--window 5..6"), "{e}");
        assert!(!dir.path().join("t.json").exists() && !dir.path().join("t.json.part").exists());
        assert_eq!(
            parse_window("1.5..3.5"),
            Ok(Window {
                from_s: 1.5,
                to_s: 3.5
            })
        );
        for bad in ["3..1", "x..2", "1.5", "-1..2", "1..inf"] {
            assert!(parse_window(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_skipped_tick_is_an_instant_awaits_nothing_and_its_late_wake_still_nests() {
        let dir = tempfile::tempdir().unwrap();
        write_record(dir.path(), 1_000, &[], &[500, 501]);
        let (v, s) = trace_of(dir.path(), None);
        assert!(
            s.reason.contains("2 miss(es), ticks 500..=501"),
            "{}",
            s.reason
        );
        let skipped: Vec<u64> = events(&v, "i", "skipped tick")
            .iter()
            .map(|e| e["args"]["tick"].as_u64().unwrap())
            .collect();
        assert_eq!(skipped, [500, 501]);
        assert_eq!(s.spans["await command"], 998);
        assert_eq!(s.spans["tick"], 1_000);
        // Woken 250 us late, two periods after an earlier tick's wake-up: each wake span
        // begins where the one before ended, its lateness in args.
        let mut wakes: Vec<(f64, f64, f64)> = events(&v, "X", "wake lateness")
            .iter()
            .map(|e| {
                let ts = e["ts"].as_f64().unwrap();
                (
                    ts,
                    ts + e["dur"].as_f64().unwrap(),
                    e["args"]["lateness_us"].as_f64().unwrap(),
                )
            })
            .collect();
        wakes.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert!(
            wakes.windows(2).all(|w| w[0].1 <= w[1].0 + 1e-6),
            "overlapping wake spans"
        );
        assert_eq!(wakes[500].2, 250.0);
        assert!(
            (wakes[500].1 - wakes[500].0 - 100.0).abs() < 1e-6,
            "{:?}",
            wakes[500]
        );
    }
}
