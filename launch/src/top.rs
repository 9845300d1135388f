//! `launch top [RUN]`: a live view of a running run, from its monitor's status service
//! (`<run>/status`, [`nmpc_msgs::status`]).
//!
//! It attaches as a viewer: a node of its own in the run's prefix that cleans nothing (no
//! dead-node cleanup at its creation: the launcher's job), one subscriber, nothing else; the
//! loop's processes do not know it is there, and `q` leaves the run running. `--once`
//! prints one status as text (or `--json`) for scripts. Memory is fixed: the per-second
//! history is a ring of [`HISTORY`] seconds, whatever the run's length.

use std::collections::VecDeque;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nmpc_core::Role;
use nmpc_msgs::iceoryx2::prelude::*;
use nmpc_msgs::status::{
    EventKind, Percentiles, ProcState, RunPhase, Status, StatusSubscriber, NONE,
};
use nmpc_msgs::{RunId, Svc};
use nmpc_node::{EXIT_FAILED, EXIT_OK};
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Gauge, Paragraph, Row, Sparkline, Table};
use ratatui::Frame;
use serde_json::json;

use crate::inject::InjectSpec;
use crate::runs::{Found, RunCard};
use nmpc_core::faults::{CorruptValue, FaultKind};

/// Seconds of per-second history kept for the sparklines.
pub const HISTORY: usize = 600;

/// `launch top` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct TopArgs {
    /// The run: its id, or its output directory; default: the one live run of this machine
    /// (the others are listed). A run of another host (through a tunnel): its id.
    pub run: Option<String>,
    /// Print the newest status once (text) and exit, instead of the live view.
    #[arg(long)]
    pub once: bool,
    /// With --once: the status as one JSON object.
    #[arg(long, requires = "once")]
    pub json: bool,
    /// How long to wait for the first status, ms (the monitor publishes ten a second).
    #[arg(long, default_value_t = 5000)]
    pub wait_ms: u64,
    /// List the live runs of this machine and exit.
    #[arg(long)]
    pub list: bool,
    /// Measure the status service instead of showing it: take every status for S seconds
    /// (polling each millisecond) and print, as JSON, how many arrived, how many the seq
    /// numbers say were lost, and their latency (receive time minus the monitor's publish
    /// time; CLOCK_MONOTONIC, so both ends must share a clock: one machine, or namespaces).
    #[arg(long, value_name = "S")]
    pub probe_s: Option<f64>,
    /// Ctrl-C in the view sends SIGINT to this pid (the launcher of `launch run --tui`)
    /// instead of leaving the view.
    #[arg(long, value_name = "PID", hide = true)]
    pub ctrl_c_stops: Option<i32>,
}

/// Runs the command: 0 done (or `q`), 1 the run ended before a status came, 2 bad
/// arguments (no such run, several and none named), 3 an iceoryx2 or terminal failure.
pub fn run(args: &TopArgs) -> ExitCode {
    if args.list {
        return match crate::runs::live() {
            Ok(cards) => {
                for c in &cards {
                    nmpc_node::outln!("{}", card_line(c));
                }
                if cards.is_empty() {
                    eprintln!("no run is live on this machine");
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(nmpc_node::EXIT_IO)
            }
        };
    }
    let found = match crate::runs::resolve(args.run.as_deref()) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    match view(args, &found) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            // Another user's run is no run this user can watch (bad input), not a failure.
            let theirs = matches!(
                e.downcast_ref::<nmpc_msgs::IpcError>(),
                Some(nmpc_msgs::IpcError::NotPermitted { .. })
            );
            ExitCode::from(if theirs {
                nmpc_node::EXIT_USAGE
            } else {
                nmpc_node::EXIT_IO
            })
        }
    }
}

/// One line per live run: id, kind, scenario, mode, output directory.
pub fn card_line(c: &RunCard) -> String {
    format!(
        "{}  {} {} {}  {}",
        c.run_id,
        c.kind,
        c.scenario,
        c.mode,
        c.out_dir.display()
    )
}

/// A viewer's attachment to a run.
pub struct Viewer {
    sub: StatusSubscriber,
    _node: Node<Svc>,
}

impl Viewer {
    /// Attaches to `run`'s status service with a node that cleans nothing.
    pub fn attach(run: &RunId) -> Result<Self> {
        let node =
            nmpc_msgs::create_watcher_node(run, "viewer").context("creating the viewer's node")?;
        let sub = StatusSubscriber::create(&node, run).context("subscribing to the status")?;
        Ok(Self { sub, _node: node })
    }

    /// The newest status since the last call.
    pub fn newest(&self) -> Result<Option<Status>> {
        Ok(self.sub.newest()?)
    }

    /// True while the monitor publishes.
    pub fn connected(&self) -> bool {
        self.sub.publisher_count() > 0
    }
}

fn view(args: &TopArgs, found: &Found) -> Result<u8> {
    let viewer = Viewer::attach(&found.run)?;
    if let Some(secs) = args.probe_s {
        let p = probe(&viewer, Duration::from_secs_f64(secs.max(0.0)))?;
        nmpc_node::outln!("{}", p);
        return Ok(if p["received"].as_u64() > Some(0) {
            EXIT_OK
        } else {
            EXIT_FAILED
        });
    }
    let deadline = Instant::now() + Duration::from_millis(args.wait_ms);
    let first = loop {
        if let Some(s) = viewer.newest()? {
            break Some(s);
        }
        if Instant::now() >= deadline {
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let Some(first) = first else {
        eprintln!(
            "error: no status from run {} within {} ms (is its monitor running? a run of another host needs the tunnel)",
            found.run, args.wait_ms
        );
        return Ok(EXIT_FAILED);
    };
    if args.once {
        let text = if args.json {
            status_json(&first, found).to_string()
        } else {
            status_text(&first, found)
        };
        nmpc_node::outln!("{text}");
        return Ok(EXIT_OK);
    }
    interactive(&viewer, found, first, args.ctrl_c_stops)
}

/// Every status of `span`: received, lost (by seq), latency.
fn probe(viewer: &Viewer, span: Duration) -> Result<serde_json::Value> {
    let start = Instant::now();
    let mut lat = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000_000, 3)?;
    let (mut received, mut first, mut last) = (0u64, None::<u64>, 0u64);
    while start.elapsed() < span {
        while let Some(s) = viewer.sub.next()? {
            let now = nmpc_rt::now_ns();
            received += 1;
            first.get_or_insert(s.header.seq);
            last = last.max(s.header.seq);
            lat.saturating_record(now.saturating_sub(s.header.publish_time_ns).max(1));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let expected = first.map_or(0, |f| last - f + 1);
    let ms = |q: f64| lat.value_at_quantile(q) as f64 / 1e6;
    Ok(json!({
        "seconds": span.as_secs_f64(),
        "received": received,
        "expected_by_seq": expected,
        "lost": expected.saturating_sub(received),
        "fraction_arrived": if expected > 0 { received as f64 / expected as f64 } else { 0.0 },
        "latency_ms": {"p50": ms(0.5), "p99": ms(0.99), "max": lat.max() as f64 / 1e6},
    }))
}

/// The per-second history of the sparklines.
#[derive(Debug, Default)]
pub struct History {
    /// Loop latency p99 of the last second, us.
    pub loop_p99_us: VecDeque<u64>,
    /// Misses in the last second.
    pub misses: VecDeque<u64>,
    last_second: Option<u64>,
}

impl History {
    /// Takes a status; one entry per second of its sample time.
    pub fn push(&mut self, s: &Status) {
        let second = s.header.sample_time_ns / 1_000_000_000;
        if s.ticks_done == 0 || self.last_second == Some(second) {
            return;
        }
        self.last_second = Some(second);
        for (q, v) in [
            (&mut self.loop_p99_us, s.loop_last.p99_ns / 1000),
            (&mut self.misses, s.misses_last),
        ] {
            if q.len() == HISTORY {
                q.pop_front();
            }
            q.push_back(v);
        }
    }
}

fn interactive(
    viewer: &Viewer,
    found: &Found,
    first: Status,
    ctrl_c_stops: Option<i32>,
) -> Result<u8> {
    let mut terminal = ratatui::try_init().context("starting the terminal view")?;
    let mut status = first;
    let mut history = History::default();
    history.push(&status);
    let mut gone_since: Option<Instant> = None;
    let mut updated = Instant::now();
    let mut keys = Keys::default();
    let mut said = String::new();
    let result = (|| -> Result<u8> {
        loop {
            while let Some(s) = viewer.newest()? {
                status = s;
                updated = Instant::now();
                history.push(&status);
            }
            // Gone: no publisher (here), or (through a tunnel, whose relay outlives the
            // monitor) an ending run that has said nothing for two seconds.
            let gone = !viewer.connected()
                || (RunPhase::from_u32(status.phase) == RunPhase::Ending
                    && updated.elapsed() > Duration::from_secs(2));
            if gone {
                gone_since.get_or_insert_with(Instant::now);
            } else {
                gone_since = None;
            }
            let help = if said.is_empty() {
                keys.help()
            } else {
                format!("{said} | {}", keys.help())
            };
            terminal.draw(|f| draw(f, &status, &history, found, gone, &help))?;
            // The run ended: its monitor is gone for a second.
            if gone_since.is_some_and(|t| t.elapsed() > Duration::from_secs(1)) {
                return Ok(EXIT_OK);
            }
            if event::poll(Duration::from_millis(100))? {
                if let Event::Key(k) = event::read()? {
                    if k.kind != KeyEventKind::Press {
                        continue;
                    }
                    let ctrl_c =
                        k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL);
                    if let Some(line) = keys.on_key(k.code, found) {
                        said = line;
                    }
                    match (ctrl_c, ctrl_c_stops) {
                        (true, Some(pid)) => {
                            // SAFETY: a signal to the launcher that started this view.
                            unsafe { libc::kill(pid, libc::SIGINT) };
                        }
                        (true, None) => return Ok(EXIT_OK),
                        _ => {}
                    }
                    if matches!(k.code, KeyCode::Char('q') | KeyCode::Esc) {
                        return Ok(EXIT_OK);
                    }
                }
            }
        }
    })();
    ratatui::restore();
    let code = result?;
    nmpc_node::outln!("{}", status_text(&status, found));
    Ok(code)
}

fn us(ns: u64) -> String {
    let v = ns as f64 / 1000.0;
    if v >= 10_000.0 {
        format!("{:.0}", v)
    } else {
        format!("{:.1}", v)
    }
}

fn per_million(misses: u64, ticks: u64) -> f64 {
    if ticks == 0 {
        0.0
    } else {
        misses as f64 * 1e6 / ticks as f64
    }
}

/// The view's fault keys: `1`-`3` choose the target (plant, observer, controller), then `k`
/// kill, `s` stop (200 ms), `d` delay (200 us a tick for 2000 ticks), `x` drop (100 ticks),
/// `n` corrupt (NaN for 10 ticks): each ordered through `launch inject`'s path
/// ([`crate::inject::request`]), the launcher's answer shown on the last line.
#[derive(Debug, Clone, Copy)]
pub struct Keys {
    target: Role,
}

impl Default for Keys {
    fn default() -> Self {
        Self {
            target: Role::Controller,
        }
    }
}

impl Keys {
    /// The fault a key orders for the chosen target.
    pub fn spec(&self, c: char) -> Option<InjectSpec> {
        let kind = match c {
            'k' => FaultKind::Kill,
            's' => FaultKind::Stop,
            'd' => FaultKind::Delay,
            'x' => FaultKind::Drop,
            'n' => FaultKind::Corrupt,
            _ => return None,
        };
        let mut spec = InjectSpec::new(kind, self.target);
        match kind {
            FaultKind::Stop => spec.duration_s = Some(0.2),
            FaultKind::Delay => {
                spec.ticks = Some(2000);
                spec.extra_us = Some(200.0);
            }
            FaultKind::Drop => spec.ticks = Some(100),
            FaultKind::Corrupt => {
                spec.ticks = Some(10);
                spec.value = Some(CorruptValue::Nan);
            }
            FaultKind::Kill => {}
        }
        Some(spec)
    }

    /// Handles a key; what to show when it ordered (or chose) something.
    fn on_key(&mut self, code: KeyCode, found: &Found) -> Option<String> {
        let KeyCode::Char(c) = code else { return None };
        if let Some(i) = c.to_digit(10).filter(|i| (1..=3).contains(i)) {
            self.target = Role::PROCESSES[(i - 1) as usize];
            return Some(format!("target: {}", self.target.name()));
        }
        let spec = self.spec(c)?;
        Some(match crate::inject::request(found, &spec) {
            Ok(ack) => format!(
                "fault[{}] {} the {} at tick {}",
                ack.index, ack.kind, ack.target, ack.start_tick
            ),
            Err(e) => format!("not injected: {e}"),
        })
    }

    /// The keys line.
    pub fn help(&self) -> String {
        format!(
            "q quit (the run goes on) | target (1 plant, 2 observer, 3 controller): {} | k kill, s stop, d delay, x drop, n corrupt",
            self.target.name()
        )
    }
}

/// Remaining time of the run, s (realtime: the ticks left times the period).
pub fn eta_s(s: &Status) -> f64 {
    s.ticks_planned.saturating_sub(s.ticks_done) as f64 * s.period_ns as f64 / 1e9
}

/// The colour of an error as a fraction of its bound.
pub fn fraction_color(f: f64) -> Color {
    if !f.is_finite() || f >= 1.0 {
        Color::Red
    } else if f >= 0.5 {
        Color::Yellow
    } else {
        Color::Green
    }
}

const ERROR_NAMES: [&str; 3] = ["tracking", "observer angle", "observer velocity"];
const LATENCY_NAMES: [&str; 5] = [
    "loop",
    "meas -> observer",
    "est -> controller",
    "cmd -> plant",
    "wake lateness",
];

fn latency_rows(s: &Status) -> [(&'static str, Percentiles, Percentiles); 5] {
    [
        (LATENCY_NAMES[0], s.loop_run, s.loop_last),
        (LATENCY_NAMES[1], s.hops_run[0], s.hops_last[0]),
        (LATENCY_NAMES[2], s.hops_run[1], s.hops_last[1]),
        (LATENCY_NAMES[3], s.hops_run[2], s.hops_last[2]),
        (LATENCY_NAMES[4], s.wake_run, s.wake_last),
    ]
}

fn event_text(s: &Status, e: &nmpc_msgs::status::EventRow) -> String {
    let who = Role::PROCESSES
        .get(e.process as usize)
        .map_or("?", |p| p.name());
    let when = if e.tick == NONE {
        "before the start".to_string()
    } else {
        format!(
            "tick {} ({:.3} s)",
            e.tick,
            e.tick as f64 * s.period_ns as f64 / 1e9
        )
    };
    let fault = if e.fault == NONE {
        String::new()
    } else {
        format!(" fault[{}]", e.fault)
    };
    format!(
        "{when}: {who} {}{fault}",
        EventKind::from_u32(e.kind).name()
    )
}

fn draw(f: &mut Frame, s: &Status, h: &History, found: &Found, gone: bool, keys: &str) {
    let [head, gauge, body, bottom, help] = Layout::vertical([
        Constraint::Length(2),
        Constraint::Length(1),
        Constraint::Min(9),
        Constraint::Length(10),
        Constraint::Length(1),
    ])
    .areas(f.area());
    draw_head(f, head, s, found, gone);
    draw_gauge(f, gauge, s);
    let [left, right] =
        Layout::horizontal([Constraint::Percentage(60), Constraint::Percentage(40)]).areas(body);
    draw_latency(f, left, s);
    draw_errors(f, right, s, h);
    let [procs, events] =
        Layout::horizontal([Constraint::Percentage(50), Constraint::Percentage(50)]).areas(bottom);
    draw_processes(f, procs, s);
    draw_events(f, events, s);
    f.render_widget(Paragraph::new(keys.to_string()), help);
}

/// The run's name, phase, where it writes, its counts and the plant's state.
fn draw_head(f: &mut Frame, head: Rect, s: &Status, found: &Found, gone: bool) {
    let phase = if gone {
        "ended (monitor gone)".to_string()
    } else {
        RunPhase::from_u32(s.phase).name().to_string()
    };
    let where_ = found.card.as_ref().map_or_else(String::new, |c| {
        format!(" {} {}  {}", c.kind, c.scenario, c.out_dir.display())
    });
    f.render_widget(
        Paragraph::new(vec![
            Line::from(vec![
                Span::styled(
                    format!("run {}", found.run),
                    Style::default().add_modifier(Modifier::BOLD),
                ),
                Span::raw(format!("  {phase}{where_}")),
            ]),
            Line::from(format!(
                "{}, plant {}",
                counts_text(s),
                format!("{:?}", nmpc_msgs::PlantState::from_u32(s.plant_state)).to_lowercase()
            )),
        ]),
        head,
    );
}

/// The run's progress.
fn draw_gauge(f: &mut Frame, gauge: Rect, s: &Status) {
    let ratio = if s.ticks_planned > 0 {
        (s.ticks_done as f64 / s.ticks_planned as f64).clamp(0.0, 1.0)
    } else {
        0.0
    };
    f.render_widget(
        Gauge::default()
            .gauge_style(Style::default().fg(Color::Cyan))
            .ratio(ratio)
            .label(format!(
                "{} of {} ticks  {:.1} %  ETA {:.0} s",
                s.ticks_done,
                s.ticks_planned,
                ratio * 100.0,
                eta_s(s)
            )),
        gauge,
    );
}

/// The latency table, over the run and the last second.
fn draw_latency(f: &mut Frame, left: Rect, s: &Status) {
    let lat_rows = latency_rows(s).map(|(name, run, last)| {
        Row::new(vec![
            Cell::from(name),
            Cell::from(us(run.p50_ns)),
            Cell::from(us(run.p99_ns)),
            Cell::from(us(run.p99_9_ns)),
            Cell::from(us(run.max_ns)),
            Cell::from(us(last.p50_ns)),
            Cell::from(us(last.p99_ns)),
            Cell::from(us(last.max_ns)),
        ])
    });
    f.render_widget(
        table(
            lat_rows,
            &[18, 8, 8, 8, 8, 8, 8, 8],
            &[
                "us", "p50", "p99", "p99.9", "max", "1s p50", "1s p99", "1s max",
            ],
            "latency (run | last second)",
        ),
        left,
    );
}

/// The errors against their bounds and the per-second sparklines.
fn draw_errors(f: &mut Frame, right: Rect, s: &Status, h: &History) {
    let err_lines: Vec<Line> = (0..3)
        .map(|i| {
            let run = s.errors_run[i] / s.bounds[i];
            let last = s.errors_last[i] / s.bounds[i];
            Line::from(vec![
                Span::raw(format!("{:<18}", ERROR_NAMES[i])),
                Span::styled(
                    format!("run {:>7.2}", run),
                    Style::default().fg(fraction_color(run)),
                ),
                Span::styled(
                    format!("  1s {:>7.2}", last),
                    Style::default().fg(fraction_color(last)),
                ),
            ])
        })
        .chain(std::iter::once(Line::from(if s.bounds_ok == 1 {
            Span::styled("within the bounds", Style::default().fg(Color::Green))
        } else {
            Span::styled("bounds broken", Style::default().fg(Color::Red))
        })))
        .collect();
    let [errs, spark1, spark2] = Layout::vertical([
        Constraint::Length(6),
        Constraint::Min(3),
        Constraint::Min(3),
    ])
    .areas(right);
    f.render_widget(
        Paragraph::new(err_lines).block(
            Block::default()
                .borders(Borders::ALL)
                .title("errors / bound"),
        ),
        errs,
    );
    spark(f, spark1, "loop p99 per second, us", &h.loop_p99_us);
    spark(f, spark2, "misses per second", &h.misses);
}

/// The processes' table.
fn draw_processes(f: &mut Frame, procs: Rect, s: &Status) {
    let proc_rows = Role::PROCESSES.map(|p| {
        let r = s.processes[p.index()];
        let state = ProcState::from_u32(r.state);
        let color = match state {
            ProcState::Running => Color::Green,
            ProcState::Stopped => Color::Yellow,
            ProcState::Gone => Color::Red,
            ProcState::Unknown => Color::Gray,
        };
        Row::new(vec![
            Cell::from(p.name()),
            Cell::from(r.pid.to_string()),
            Cell::from(state.name()).style(Style::default().fg(color)),
            Cell::from(format!("{:.1}", r.cpu_permille as f64 / 10.0)),
            Cell::from(format!("{:.1}", r.rss_bytes as f64 / (1u64 << 20) as f64)),
            Cell::from(r.restarts.to_string()),
        ])
    });
    f.render_widget(
        table(
            proc_rows,
            &[11, 8, 8, 6, 8, 8],
            &["process", "pid", "state", "CPU%", "RSS MiB", "restarts"],
            "processes",
        ),
        procs,
    );
}

/// The newest supervision events and faults.
fn draw_events(f: &mut Frame, events: Rect, s: &Status) {
    let ev: Vec<Line> = s
        .events()
        .iter()
        .rev()
        .take(8)
        .map(|e| Line::from(event_text(s, e)))
        .collect();
    f.render_widget(
        Paragraph::new(ev).block(Block::default().borders(Borders::ALL).title(format!(
            "faults and supervision ({} events, {} planned faults)",
            s.events_total, s.faults_planned
        ))),
        events,
    );
}

/// A bordered table with a bold header and fixed column widths.
fn table<'a>(
    rows: impl IntoIterator<Item = Row<'a>>,
    widths: &[u16],
    header: &[&'a str],
    title: &'a str,
) -> Table<'a> {
    Table::new(rows, widths.iter().map(|w| Constraint::Length(*w)))
        .header(Row::new(header.to_vec()).style(Style::default().add_modifier(Modifier::BOLD)))
        .block(Block::default().borders(Borders::ALL).title(title))
}

fn spark(f: &mut Frame, area: Rect, title: &str, data: &VecDeque<u64>) {
    let width = area.width.saturating_sub(2) as usize;
    let tail: Vec<u64> = data
        .iter()
        .skip(data.len().saturating_sub(width))
        .copied()
        .collect();
    let last = tail.last().copied().unwrap_or(0);
    f.render_widget(
        Sparkline::default()
            .block(
                Block::default()
                    .borders(Borders::ALL)
                    .title(format!("{title} (now {last})")),
            )
            .data(&tail)
            .style(Style::default().fg(Color::Cyan)),
        area,
    );
}

/// Misses, holds, skipped, safe-state ticks and lost samples, one line (the view's and the
/// text's).
fn counts_text(s: &Status) -> String {
    format!(
        "misses {} = {:.0} per million (last second {}), holds {}, skipped {}, safe-state ticks {}, lost samples {}",
        s.misses,
        per_million(s.misses, s.ticks_done),
        s.misses_last,
        s.holds,
        s.skipped,
        s.safe_ticks,
        s.lost
    )
}

/// The status as text (`--once`, and the line `launch top` leaves behind).
pub fn status_text(s: &Status, found: &Found) -> String {
    let mut out = String::new();
    let phase = RunPhase::from_u32(s.phase).name();
    out.push_str(&format!(
        "run {} ({phase}): {} of {} ticks, ETA {:.0} s\n",
        found.run,
        s.ticks_done,
        s.ticks_planned,
        eta_s(s)
    ));
    out.push_str(&counts_text(s));
    out.push('\n');
    for (name, run, last) in latency_rows(s) {
        out.push_str(&format!(
            "{name:<18} p50 {} p99 {} p99.9 {} max {} us | last second p50 {} p99 {} max {} us\n",
            us(run.p50_ns),
            us(run.p99_ns),
            us(run.p99_9_ns),
            us(run.max_ns),
            us(last.p50_ns),
            us(last.p99_ns),
            us(last.max_ns)
        ));
    }
    for (i, name) in ERROR_NAMES.iter().enumerate() {
        out.push_str(&format!(
            "{:<18} {:.3e} = {:.2} of its bound (last second {:.2})\n",
            name,
            s.errors_run[i],
            s.errors_run[i] / s.bounds[i],
            s.errors_last[i] / s.bounds[i]
        ));
    }
    for p in Role::PROCESSES {
        let r = s.processes[p.index()];
        out.push_str(&format!(
            "{:<11} pid {:<7} {:<8} CPU {:.1} % RSS {:.1} MiB restarts {}\n",
            p.name(),
            r.pid,
            ProcState::from_u32(r.state).name(),
            r.cpu_permille as f64 / 10.0,
            r.rss_bytes as f64 / (1u64 << 20) as f64,
            r.restarts
        ));
    }
    for e in s.events() {
        out.push_str(&format!("event: {}\n", event_text(s, e)));
    }
    out.pop();
    out
}

fn pct_json(p: &Percentiles) -> serde_json::Value {
    json!({"count": p.count, "p50_us": p.p50_ns as f64 / 1e3, "p99_us": p.p99_ns as f64 / 1e3,
        "p99_9_us": p.p99_9_ns as f64 / 1e3, "max_us": p.max_ns as f64 / 1e3})
}

/// The status as JSON (`--once --json`).
pub fn status_json(s: &Status, found: &Found) -> serde_json::Value {
    let lat: serde_json::Map<String, serde_json::Value> = latency_rows(s)
        .iter()
        .map(|(n, run, last)| {
            (
                n.replace(" -> ", "_").replace(' ', "_"),
                json!({"run": pct_json(run), "last_second": pct_json(last)}),
            )
        })
        .collect();
    json!({
        "run": found.run.as_str(),
        "seq": s.header.seq,
        "phase": RunPhase::from_u32(s.phase).name(),
        "ticks_done": s.ticks_done,
        "ticks_planned": s.ticks_planned,
        "eta_s": eta_s(s),
        "misses": s.misses,
        "misses_per_million": per_million(s.misses, s.ticks_done),
        "misses_last_second": s.misses_last,
        "holds": s.holds,
        "skipped": s.skipped,
        "safe_ticks": s.safe_ticks,
        "lost": s.lost,
        "latency": lat,
        "errors": ERROR_NAMES.iter().enumerate().map(|(i, n)| json!({
            "name": n, "run": s.errors_run[i], "last_second": s.errors_last[i], "bound": s.bounds[i]
        })).collect::<Vec<_>>(),
        "bounds_ok": s.bounds_ok == 1,
        "processes": Role::PROCESSES.iter().map(|p| {
            let r = s.processes[p.index()];
            json!({"name": p.name(), "pid": r.pid, "state": ProcState::from_u32(r.state).name(),
                "cpu_percent": r.cpu_permille as f64 / 10.0, "rss_bytes": r.rss_bytes, "restarts": r.restarts})
        }).collect::<Vec<_>>(),
        "events": s.events().iter().map(|e| json!({
            "tick": (e.tick != NONE).then_some(e.tick),
            "process": Role::PROCESSES.get(e.process as usize).map(|p| p.name()),
            "kind": EventKind::from_u32(e.kind).name(),
            "fault": (e.fault != NONE).then_some(e.fault),
        })).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;

    fn status() -> Status {
        let mut s = Status {
            phase: RunPhase::Running as u32,
            period_ns: 100_000,
            ticks_planned: 60_000,
            ticks_done: 30_000,
            misses: 30,
            bounds: [1e-3, 1e-3, 1e-2],
            errors_run: [4e-4, 8e-4, 2e-2],
            bounds_ok: 0,
            ..Status::default()
        };
        s.loop_run.p50_ns = 21_300;
        s.header.sample_time_ns = 3_000_000_000;
        s.processes[Role::Controller.index()].restarts = 1;
        s.processes[Role::Controller.index()].state = ProcState::Running as u32;
        s.push_event(nmpc_msgs::status::EventRow {
            tick: 15_000,
            fault: 0,
            kind: EventKind::Injected as u32,
            process: Role::Controller.index() as u32,
        });
        s
    }

    fn found() -> Found {
        Found {
            run: RunId::new("r1").unwrap(),
            card: None,
        }
    }

    #[test]
    fn the_view_shows_the_numbers() {
        let mut t = Terminal::new(TestBackend::new(140, 30)).unwrap();
        let mut h = History::default();
        h.push(&status());
        t.draw(|f| draw(f, &status(), &h, &found(), false, &Keys::default().help()))
            .unwrap();
        let text: String = t
            .backend()
            .buffer()
            .content()
            .iter()
            .map(|c| c.symbol())
            .collect();
        for want in [
            "run r1",
            "30000 of 60000 ticks",
            "50.0 %",
            "ETA 3 s",
            "21.3",
            "1000 per million",
            "tick 15000 (1.500 s): controller injected fault[0]",
            "bounds broken",
        ] {
            assert!(text.contains(want), "{want:?} not in the view");
        }
    }

    #[test]
    fn every_fault_key_orders_a_valid_fault() {
        let mut keys = Keys::default();
        for target in ['1', '2', '3'] {
            keys.on_key(KeyCode::Char(target), &found());
            for c in ['k', 's', 'd', 'x', 'n'] {
                let spec = keys.spec(c).unwrap();
                spec.validate().unwrap_or_else(|e| panic!("{c}: {e}"));
            }
        }
        assert!(keys.spec('q').is_none());
        assert_eq!(keys.target, Role::Controller);
    }

    #[test]
    fn errors_are_coloured_by_their_fraction_of_the_bound() {
        assert_eq!(fraction_color(0.1), Color::Green);
        assert_eq!(fraction_color(0.7), Color::Yellow);
        assert_eq!(fraction_color(1.0), Color::Red);
        assert_eq!(fraction_color(f64::NAN), Color::Red);
    }

    #[test]
    fn the_history_is_one_entry_a_second_and_bounded() {
        let mut h = History::default();
        let mut s = status();
        let n = 2 * (HISTORY as u64 + 50);
        for i in 0..n {
            s.header.sample_time_ns = i * 500_000_000;
            s.misses_last = i;
            h.push(&s);
        }
        assert_eq!(h.misses.len(), HISTORY);
        // Two statuses a second: the first of each second is kept.
        assert_eq!(*h.misses.back().unwrap(), n - 2);
    }

    #[test]
    fn the_text_and_json_carry_the_same_figures() {
        let s = status();
        let t = status_text(&s, &found());
        assert!(t.contains("30000 of 60000 ticks"), "{t}");
        assert!(
            t.contains("controller  pid 0       running  CPU 0.0 % RSS 0.0 MiB restarts 1"),
            "{t}"
        );
        let j = status_json(&s, &found());
        assert_eq!(j["ticks_done"], 30_000);
        assert_eq!(j["misses_per_million"], 1000.0);
        assert_eq!(j["latency"]["loop"]["run"]["p50_us"], 21.3);
        assert_eq!(j["events"][0]["kind"], "injected");
        assert_eq!(j["bounds_ok"], false);
    }
}
