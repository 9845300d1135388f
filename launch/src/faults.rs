//! The launcher's side of fault injection (the plan format and its validation are
//! `nmpc_core::faults`'):
//!
//! - the shipped plans (`launch/faults/*.toml`, embedded) and `--faults NAME|FILE`;
//! - the schedule of what the launcher does at a time: signal faults (SIGKILL, SIGSTOP and the
//!   SIGCONT that ends a stop) at `t0 + start_tick * period`, and respawns after a backoff;
//! - restart decisions, exit-status wording, and the supervision log (`supervisor.jsonl`).
//!
//! Everything here but [`SupervisorWriter`] is pure, so that it can be tested without processes.

use nmpc_msgs::TimingMode;
use std::fmt;
use std::fs::File;
use std::io::Write;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::ExitStatus;

use nmpc_core::faults::{
    FaultKind, FaultPlan, FaultPlanFile, RestartConfig, RestartPolicyKind, SupervisorEvent,
    SupervisorEventKind, SUPERVISOR_LOG,
};
use nmpc_core::Role;
use nmpc_core::{Scenario, ScenarioError};
use tracing::{info, warn};

/// The shipped fault plans: `(name, TOML text)`, written for the default scenario
/// (`paper-disturbance-integral`: 6 s, bounds from 0.5 s). Every fault starts at 1.5 s, so a
/// run with `--duration 3` still has 1.5 s to recover.
pub const SHIPPED: &[(&str, &str)] = &[
    (
        "controller-kill",
        include_str!("../faults/controller-kill.toml"),
    ),
    (
        "observer-kill",
        include_str!("../faults/observer-kill.toml"),
    ),
    (
        "observer-stop",
        include_str!("../faults/observer-stop.toml"),
    ),
    ("monitor-kill", include_str!("../faults/monitor-kill.toml")),
    ("plant-stop", include_str!("../faults/plant-stop.toml")),
    (
        "controller-delay",
        include_str!("../faults/controller-delay.toml"),
    ),
    (
        "observer-drop",
        include_str!("../faults/observer-drop.toml"),
    ),
    (
        "controller-corrupt",
        include_str!("../faults/controller-corrupt.toml"),
    ),
    (
        "plant-corrupt",
        include_str!("../faults/plant-corrupt.toml"),
    ),
    ("plant-kill", include_str!("../faults/plant-kill.toml")),
];

/// The text of a shipped plan.
pub fn shipped(name: &str) -> Option<&'static str> {
    SHIPPED.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

/// Names of the shipped plans.
pub fn shipped_names() -> Vec<&'static str> {
    SHIPPED.iter().map(|(n, _)| *n).collect()
}

/// The plan file every child of a run reads (`<out>/faults.toml`).
pub const PLAN_FILE: &str = "faults.toml";

/// The fault plan of a run, and how its children get it.
#[derive(Debug, Clone)]
pub struct RunFaults {
    /// The validated plan.
    pub plan: FaultPlan,
    /// The plan's text, to be written to `<out>/faults.toml` and passed to every child with
    /// `--faults` (it always has a top-level `name`, so the children name the plan as the
    /// launcher does). None: the scenario's own plan applies, which each child reads from the
    /// scenario itself.
    pub text: Option<String>,
}

/// Why `--faults` (or the scenario's own plan) cannot be used.
#[derive(Debug)]
pub enum FaultsError {
    /// Neither a shipped plan nor an existing file.
    Unknown {
        /// The argument as given.
        arg: String,
    },
    /// The plan does not parse or validate (names the file, the key and the value).
    Plan(ScenarioError),
    /// A kill, stop or drop fault in a lockstep run.
    Lockstep {
        /// Where the plan came from.
        source: String,
        /// Position of the fault in the plan (sorted by start).
        index: usize,
        /// Its kind.
        kind: FaultKind,
        /// Its target.
        target: Role,
        /// Its start, s.
        start_s: f64,
    },
}

impl fmt::Display for FaultsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FaultsError::Unknown { arg } => write!(
                f,
                "--faults {arg:?}: no shipped fault plan of that name and no such file (shipped: {}; `launch faults` describes them)",
                shipped_names().join(", ")
            ),
            FaultsError::Plan(e) => write!(f, "{e}"),
            FaultsError::Lockstep {
                source,
                index,
                kind,
                target,
                start_s,
            } => write!(
                f,
                "{source}: `fault[{index}].kind` = {:?} ({} the {} at {start_s} s): not possible with --mode lockstep: the lockstep plant fails the run on its watchdog when a command never comes; use --mode realtime, or only delay and corrupt faults in lockstep",
                kind.name(),
                kind.name(),
                target.name()
            ),
        }
    }
}

impl std::error::Error for FaultsError {}

impl From<ScenarioError> for FaultsError {
    fn from(e: ScenarioError) -> Self {
        FaultsError::Plan(e)
    }
}

/// Resolves a run's fault plan against its scenario (its `h` and duration, `--duration`
/// applied), before anything is started.
///
/// `arg` is `--faults`: a shipped plan's name (names win over files, as for scenarios) or a
/// TOML file; it replaces the scenario's own plan. Without it the scenario's own `[[fault]]`
/// plan applies. In lockstep, kill, stop and drop faults are refused.
pub fn resolve(
    arg: Option<&str>,
    scenario: &Scenario,
    mode: TimingMode,
) -> Result<RunFaults, FaultsError> {
    let duration_s = scenario.ticks as f64 * scenario.h;
    let faults = match arg {
        None => RunFaults {
            plan: scenario.own_fault_plan()?,
            text: None,
        },
        Some(arg) => {
            let (text, source, stem) = if let Some(text) = shipped(arg) {
                (text.to_string(), format!("faults:{arg}"), arg.to_string())
            } else {
                let path = Path::new(arg);
                if !path.exists() {
                    return Err(FaultsError::Unknown {
                        arg: arg.to_string(),
                    });
                }
                FaultPlan::read_file(path)?
            };
            let plan = FaultPlan::from_toml(&text, &source, &stem, scenario.h, duration_s)?;
            RunFaults {
                text: Some(named_text(&text, &plan.name)),
                plan,
            }
        }
    };
    if mode == TimingMode::Lockstep {
        check_lockstep(&faults.plan)?;
    }
    Ok(faults)
}

/// The plan text with a top-level `name` (prepended when the text has none), so that a child
/// reading it from `<out>/faults.toml` does not name it after that file. `text` is valid.
fn named_text(text: &str, name: &str) -> String {
    match toml::from_str::<FaultPlanFile>(text) {
        Ok(FaultPlanFile { name: None, .. }) => {
            format!("name = {}\n{text}", toml::Value::String(name.to_string()))
        }
        _ => text.to_string(),
    }
}

/// Refuses the faults a lockstep run cannot survive: kill, stop (the plant's watchdog fails the
/// run when a command never comes) and drop (a dropped output is a command that never comes).
pub fn check_lockstep(plan: &FaultPlan) -> Result<(), FaultsError> {
    match plan
        .faults
        .iter()
        .find(|f| matches!(f.kind, FaultKind::Kill | FaultKind::Stop | FaultKind::Drop))
    {
        Some(f) => Err(FaultsError::Lockstep {
            source: plan.source.clone(),
            index: f.index,
            kind: f.kind,
            target: f.target,
            start_s: f.start_s,
        }),
        None => Ok(()),
    }
}

/// Writes the plan text to `<dir>/faults.toml` (or, without one, removes a stale file of an
/// earlier run there); returns the path to pass with `--faults`.
pub fn write_plan(dir: &Path, text: Option<&str>) -> std::io::Result<Option<PathBuf>> {
    let path = dir.join(PLAN_FILE);
    match text {
        Some(t) => {
            nmpc_fs::write_file(&path, t.as_bytes())?;
            Ok(Some(path))
        }
        None => match std::fs::remove_file(&path) {
            Ok(()) => Ok(None),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        },
    }
}

/// The start of a run as the plant's `Control::start` gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Start {
    /// CLOCK_MONOTONIC ns at which tick 0 is due.
    pub t0_ns: u64,
    /// The period, ns (never 0).
    pub period_ns: u64,
    /// A realtime run (ticks follow the clock); in lockstep they do not.
    pub realtime: bool,
}

impl Start {
    /// CLOCK_MONOTONIC ns at which tick `k` is due.
    pub fn due_ns(&self, k: u64) -> u64 {
        self.t0_ns.saturating_add(k.saturating_mul(self.period_ns))
    }

    /// The tick due at `t_ns`: `(t_ns - t0) / period` (0 before t0). None in lockstep, where
    /// ticks do not follow the clock.
    pub fn tick_at(&self, t_ns: u64) -> Option<u64> {
        self.realtime
            .then(|| t_ns.saturating_sub(self.t0_ns) / self.period_ns.max(1))
    }
}

/// Something the launcher does at a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Due {
    /// Inject signal fault `fault` (SIGKILL or SIGSTOP).
    Inject {
        /// Index in the plan.
        fault: usize,
    },
    /// SIGCONT the target of stop fault `fault`.
    Continue {
        /// Index in the plan.
        fault: usize,
    },
    /// Respawn `process` (its `attempt`-th restart).
    Restart {
        /// Whom.
        process: Role,
        /// 1 for the first restart.
        attempt: u32,
    },
}

/// The launcher's pending actions, by due time (CLOCK_MONOTONIC ns).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Agenda {
    /// Sorted by due time; equal times keep their insertion order.
    items: Vec<(u64, Due)>,
}

impl Agenda {
    /// Adds `due` at `at_ns`.
    pub fn push(&mut self, at_ns: u64, due: Due) {
        let i = self.items.partition_point(|(t, _)| *t <= at_ns);
        self.items.insert(i, (at_ns, due));
    }

    /// The signal faults of `plan`, due at `t0 + start_tick * period`.
    pub fn push_injections(&mut self, plan: &FaultPlan, start: &Start) {
        for f in plan.signal_faults() {
            self.push(start.due_ns(f.start_tick), Due::Inject { fault: f.index });
        }
    }

    /// When the earliest pending action is due.
    pub fn next_due(&self) -> Option<u64> {
        self.items.first().map(|(t, _)| *t)
    }

    /// Takes the earliest action due at or before `now_ns`.
    pub fn pop_due(&mut self, now_ns: u64) -> Option<(u64, Due)> {
        match self.items.first() {
            Some((t, _)) if *t <= now_ns => Some(self.items.remove(0)),
            _ => None,
        }
    }

    /// Removes the actions `f` selects.
    pub fn remove(&mut self, mut f: impl FnMut(&Due) -> bool) {
        self.items.retain(|(_, d)| !f(d));
    }

    /// Takes every pending action.
    pub fn take_all(&mut self) -> Vec<(u64, Due)> {
        std::mem::take(&mut self.items)
    }

    /// True when nothing is pending.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// Loop wake-up step while something is (or may become) due.
pub const BUSY_STEP_NS: u64 = 2_000_000;
/// Loop wake-up step otherwise.
pub const IDLE_STEP_NS: u64 = 10_000_000;

/// When the supervision loop wakes next: the earlier of the next due action and `now + 2 ms`
/// while something is pending (`busy`), else `now + 10 ms`.
pub fn wake_at(now_ns: u64, next_due: Option<u64>, busy: bool) -> u64 {
    let step = now_ns.saturating_add(if busy { BUSY_STEP_NS } else { IDLE_STEP_NS });
    next_due.map_or(step, |d| d.min(step))
}

/// The wait before restart `attempt` (1 = the first): `backoff_ms * 2^(attempt - 1)`, ns.
pub fn backoff_ns(cfg: &RestartConfig, attempt: u32) -> u64 {
    let factor = 1u64
        .checked_shl(attempt.saturating_sub(1))
        .unwrap_or(u64::MAX);
    cfg.backoff_ms
        .saturating_mul(factor)
        .saturating_mul(1_000_000)
}

/// What to do about a process that died.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    /// Clean the dead nodes now, respawn `delay_ns` later.
    Restart {
        /// 1 for the first restart.
        attempt: u32,
        /// The backoff, ns.
        delay_ns: u64,
    },
    /// Leave it dead, for this reason.
    NotRestarted(String),
}

/// The restart decision for `process`, which exited (`clean`: with status 0) after
/// `restarts_done` restarts over the run, `streak` of them in a row without running
/// `backoff_reset_s` in between (the backoff's doubling counts these), while the run was
/// still going (`run_ended` false) or not.
pub fn decide(
    process: Role,
    cfg: &RestartConfig,
    restarts_done: u32,
    streak: u32,
    run_ended: bool,
    clean: bool,
) -> Decision {
    let not = |why: String| Decision::NotRestarted(why);
    if process == Role::Plant {
        return not(
            "the plant holds the true arm's state: it is never restarted, and the run ends".into(),
        );
    }
    if run_ended {
        return not("the run has ended".into());
    }
    if cfg.policy == RestartPolicyKind::Never {
        return not(format!(
            "its restart policy is \"never\" (set [restart.{}] policy = \"on-crash\" to respawn it)",
            process.name()
        ));
    }
    if clean {
        return not("it exited with status 0: policy \"on-crash\" respawns crashes only".into());
    }
    if restarts_done >= cfg.max_restarts {
        return not(format!(
            "no restarts left ({restarts_done} of max_restarts = {} used)",
            cfg.max_restarts
        ));
    }
    Decision::Restart {
        attempt: restarts_done + 1,
        delay_ns: backoff_ns(cfg, streak.min(restarts_done) + 1),
    }
}

/// The name of a signal number (the common ones; `SIG?` otherwise).
pub fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGHUP => "SIGHUP",
        libc::SIGINT => "SIGINT",
        libc::SIGQUIT => "SIGQUIT",
        libc::SIGILL => "SIGILL",
        libc::SIGTRAP => "SIGTRAP",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        libc::SIGKILL => "SIGKILL",
        libc::SIGUSR1 => "SIGUSR1",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGUSR2 => "SIGUSR2",
        libc::SIGPIPE => "SIGPIPE",
        libc::SIGALRM => "SIGALRM",
        libc::SIGTERM => "SIGTERM",
        libc::SIGCHLD => "SIGCHLD",
        libc::SIGCONT => "SIGCONT",
        libc::SIGSTOP => "SIGSTOP",
        libc::SIGXCPU => "SIGXCPU",
        libc::SIGSYS => "SIGSYS",
        _ => "SIG?",
    }
}

/// `"exit status 1"`, `"signal 9 (SIGKILL)"`, `"signal 11 (SIGSEGV), core dumped"`.
pub fn describe_status(code: Option<i32>, signal: Option<i32>, core_dumped: bool) -> String {
    match (code, signal) {
        (Some(c), _) => format!("exit status {c}"),
        (None, Some(s)) => {
            let core = if core_dumped { ", core dumped" } else { "" };
            format!("signal {s} ({}){core}", signal_name(s))
        }
        (None, None) => "an unknown status".into(),
    }
}

/// [`describe_status`] of an exit status.
pub fn status_text(s: ExitStatus) -> String {
    describe_status(s.code(), s.signal(), s.core_dumped())
}

/// One short line for an event, as the launcher prints it.
pub fn describe(e: &SupervisorEvent) -> String {
    let at = e.tick.map_or_else(String::new, |k| format!("tick {k}: "));
    let p = e.process.name();
    let what = match &e.event {
        SupervisorEventKind::Ordered {
            fault,
            by,
            start_tick,
            config,
        } => format!(
            "{p}: fault[{fault}] ordered by {by}: {} at tick {start_tick}",
            config.kind.name()
        ),
        SupervisorEventKind::Injected { fault, signal } => {
            format!("{p}: {signal} sent (fault[{fault}])")
        }
        SupervisorEventKind::Continued { fault } => {
            format!("{p}: SIGCONT sent (end of fault[{fault}])")
        }
        SupervisorEventKind::Exited { status, expected } => format!(
            "{p}: exited, {status}{}",
            if *expected { "" } else { " (unexpected)" }
        ),
        SupervisorEventKind::Cleaned {
            dead_nodes,
            took_ns,
        } => format!(
            "{p}: cleaned {dead_nodes} dead node(s) of the run in {:.1} ms",
            *took_ns as f64 * 1e-6
        ),
        SupervisorEventKind::Restarted { attempt, pid } => {
            format!("{p}: restarted (attempt {attempt}), pid {pid}")
        }
        SupervisorEventKind::StopRequested { signal } => {
            format!("{signal} to the launcher: the {p} is told to end the run after this tick")
        }
        SupervisorEventKind::NotRestarted { reason } => format!("{p}: not restarted: {reason}"),
    };
    format!("supervisor: {at}{what}")
}

/// The writer of the supervision log, `<out>/supervisor.jsonl` (read back as
/// `nmpc_analysis::faults::SupervisorLog`): one JSON object per line, each written and
/// flushed as it happens (the monitor reads the file at its end). A write error is reported
/// once and the run goes on.
#[derive(Debug)]
pub struct SupervisorWriter {
    path: PathBuf,
    file: Option<File>,
}

impl SupervisorWriter {
    /// Creates (truncates) the log in `dir`.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        let path = dir.join(SUPERVISOR_LOG);
        let file = nmpc_fs::create_file(&path)?;
        Ok(Self {
            path,
            file: Some(file),
        })
    }

    /// Prints the event (info) and appends it to the file.
    pub fn record(&mut self, e: &SupervisorEvent) {
        info!("{}", describe(e));
        if let Some(file) = &mut self.file {
            let written = serde_json::to_string(e)
                .map_err(std::io::Error::other)
                .and_then(|line| {
                    file.write_all(format!("{line}\n").as_bytes())?;
                    file.flush()
                });
            if let Err(err) = written {
                warn!(
                    "{}: cannot write the supervision log ({err}); the events that follow are printed only",
                    self.path.display()
                );
                self.file = None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        Scenario::load(nmpc_core::DEFAULT_SCENARIO).unwrap()
    }

    #[test]
    fn every_shipped_plan_validates_against_the_default_scenario() {
        let s = scenario();
        let short = s.clone().with_duration(3.0).unwrap();
        for (name, text) in SHIPPED {
            for sc in [&s, &short] {
                let f = resolve(Some(name), sc, TimingMode::Realtime)
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
                assert_eq!(f.plan.name, *name, "the plan's own name");
                assert!(!f.plan.description.is_empty(), "{name} has a description");
                assert!(!f.plan.faults.is_empty(), "{name} has a fault");
                assert_eq!(f.text.as_deref(), Some(*text));
                for fault in &f.plan.faults {
                    // 1.5 s to recover in a 3 s run; after the bounds window opens.
                    assert!(fault.start_s <= 1.5 && fault.start_s >= 0.5, "{name}");
                }
            }
        }
        let mut names = shipped_names();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), SHIPPED.len(), "names are unique");
    }

    #[test]
    fn every_shipped_file_is_embedded() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("faults");
        let mut files: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| {
                let p = e.unwrap().path();
                (p.extension()? == "toml").then(|| p.file_stem().unwrap().to_string_lossy().into())
            })
            .collect();
        files.sort();
        let mut names: Vec<String> = shipped_names().iter().map(|s| s.to_string()).collect();
        names.sort();
        assert_eq!(files, names);
    }

    #[test]
    fn without_faults_the_scenario_plan_applies_and_nothing_is_passed() {
        let f = resolve(None, &scenario(), TimingMode::Realtime).unwrap();
        assert!(f.plan.faults.is_empty());
        assert!(f.text.is_none());
    }

    #[test]
    fn an_unknown_plan_lists_the_shipped_ones() {
        let e = resolve(Some("no-such-plan"), &scenario(), TimingMode::Realtime)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"no-such-plan\"") && e.contains("controller-kill"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_file_names_the_file_key_and_value() {
        let dir = std::env::temp_dir().join(format!("launch-faults-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("late.toml");
        std::fs::write(
            &path,
            "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 4.0\n",
        )
        .unwrap();
        let s = scenario().with_duration(3.0).unwrap();
        let e = resolve(path.to_str(), &s, TimingMode::Realtime)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("late.toml") && e.contains("fault[0].start_s") && e.contains('4'),
            "{e}"
        );
        // The same file is fine in the full 6 s run, and gets its name from the file.
        let f = resolve(path.to_str(), &scenario(), TimingMode::Realtime).unwrap();
        assert_eq!(f.plan.name, "late");
        let text = f.text.unwrap();
        assert!(text.starts_with("name = \"late\"\n"), "{text}");
        // What the children read from <out>/faults.toml is the same plan.
        let back = FaultPlan::from_toml(&text, "faults.toml", "faults", 1e-4, 6.0).unwrap();
        assert_eq!(back.name, f.plan.name);
        assert_eq!(back.faults, f.plan.faults);
        let bad = dir.join("bad.toml");
        std::fs::write(&bad, "[[fault]]\nkind = \"explode\"\n").unwrap();
        let e = resolve(bad.to_str(), &scenario(), TimingMode::Realtime)
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml") && e.contains("explode"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn lockstep_refuses_kill_stop_and_drop_and_allows_delay_and_corrupt() {
        let s = scenario();
        for name in [
            "controller-kill",
            "observer-stop",
            "observer-drop",
            "plant-kill",
        ] {
            let e = resolve(Some(name), &s, TimingMode::Lockstep)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(&format!("faults:{name}"))
                    && e.contains("fault[0].kind")
                    && e.contains("lockstep")
                    && e.contains("watchdog"),
                "{e}"
            );
        }
        for name in ["controller-delay", "controller-corrupt", "plant-corrupt"] {
            resolve(Some(name), &s, TimingMode::Lockstep).unwrap();
        }
    }

    #[test]
    fn signal_faults_are_scheduled_at_t0_plus_start_tick_periods() {
        let s = scenario();
        let plan = resolve(Some("observer-stop"), &s, TimingMode::Realtime)
            .unwrap()
            .plan;
        let start = Start {
            t0_ns: 1_000_000_000,
            period_ns: 100_000,
            realtime: true,
        };
        let mut sch = Agenda::default();
        sch.push_injections(&plan, &start);
        assert_eq!(sch.next_due(), Some(1_000_000_000 + 15_000 * 100_000));
        assert_eq!(start.tick_at(sch.next_due().unwrap()), Some(15_000));
        assert_eq!(start.tick_at(0), Some(0));
        // In-process faults are the processes' own.
        let mut none = Agenda::default();
        let delay = resolve(Some("controller-delay"), &s, TimingMode::Realtime)
            .unwrap()
            .plan;
        none.push_injections(&delay, &start);
        assert!(none.is_empty());
        let lockstep = Start {
            realtime: false,
            ..start
        };
        assert_eq!(lockstep.tick_at(2_000_000_000), None);
    }

    #[test]
    fn the_schedule_pops_in_due_order() {
        let mut s = Agenda::default();
        s.push(30, Due::Continue { fault: 0 });
        s.push(10, Due::Inject { fault: 0 });
        s.push(
            20,
            Due::Restart {
                process: Role::Controller,
                attempt: 1,
            },
        );
        s.push(10, Due::Inject { fault: 1 });
        assert_eq!(s.next_due(), Some(10));
        assert_eq!(s.pop_due(9), None);
        assert_eq!(s.pop_due(10), Some((10, Due::Inject { fault: 0 })));
        assert_eq!(s.pop_due(10), Some((10, Due::Inject { fault: 1 })));
        assert_eq!(s.pop_due(15), None);
        s.remove(|d| matches!(d, Due::Continue { .. }));
        assert_eq!(
            s.pop_due(100),
            Some((
                20,
                Due::Restart {
                    process: Role::Controller,
                    attempt: 1
                }
            ))
        );
        assert!(s.is_empty());
        assert_eq!(s.pop_due(u64::MAX), None);
    }

    #[test]
    fn the_loop_wakes_for_the_next_due_event_or_within_2_ms() {
        let ms = 1_000_000;
        assert_eq!(wake_at(100 * ms, None, false), 110 * ms);
        assert_eq!(wake_at(100 * ms, None, true), 102 * ms);
        assert_eq!(wake_at(100 * ms, Some(101 * ms), true), 101 * ms);
        assert_eq!(wake_at(100 * ms, Some(150 * ms), true), 102 * ms);
        // Overdue: at once.
        assert_eq!(wake_at(100 * ms, Some(99 * ms), true), 99 * ms);
        assert_eq!(wake_at(u64::MAX - 1, None, true), u64::MAX);
    }

    #[test]
    fn backoff_doubles_per_attempt_and_saturates() {
        let cfg = RestartConfig {
            policy: RestartPolicyKind::OnCrash,
            backoff_ms: 10,
            max_restarts: 3,
            backoff_reset_s: None,
        };
        assert_eq!(backoff_ns(&cfg, 1), 10_000_000);
        assert_eq!(backoff_ns(&cfg, 2), 20_000_000);
        assert_eq!(backoff_ns(&cfg, 3), 40_000_000);
        assert_eq!(backoff_ns(&cfg, 0), 10_000_000);
        assert_eq!(backoff_ns(&cfg, 200), u64::MAX);
        let zero = RestartConfig {
            backoff_ms: 0,
            ..cfg
        };
        assert_eq!(backoff_ns(&zero, 5), 0);
    }

    #[test]
    fn restart_decisions() {
        let on = RestartConfig {
            policy: RestartPolicyKind::OnCrash,
            backoff_ms: 10,
            max_restarts: 2,
            backoff_reset_s: None,
        };
        let never = RestartConfig::default();
        let c = Role::Controller;
        assert_eq!(
            decide(c, &on, 0, 0, false, false),
            Decision::Restart {
                attempt: 1,
                delay_ns: 10_000_000
            }
        );
        assert_eq!(
            decide(c, &on, 1, 1, false, false),
            Decision::Restart {
                attempt: 2,
                delay_ns: 20_000_000
            }
        );
        let reason = |d: Decision| match d {
            Decision::NotRestarted(r) => r,
            other => panic!("{other:?}"),
        };
        assert!(reason(decide(c, &on, 2, 2, false, false)).contains("no restarts left"));
        assert!(reason(decide(c, &never, 0, 0, false, false)).contains("\"never\""));
        assert!(reason(decide(c, &on, 0, 0, true, false)).contains("run has ended"));
        assert!(reason(decide(c, &on, 0, 0, false, true)).contains("status 0"));
        assert!(reason(decide(Role::Plant, &on, 0, 0, false, false)).contains("never restarted"));
        // A process that ran long enough since its last respawn starts its backoff over.
        assert_eq!(
            decide(c, &on, 1, 0, false, false),
            Decision::Restart {
                attempt: 2,
                delay_ns: 10_000_000
            }
        );
    }

    #[test]
    fn statuses_read_as_the_os_gave_them() {
        assert_eq!(describe_status(Some(1), None, false), "exit status 1");
        assert_eq!(describe_status(Some(0), None, false), "exit status 0");
        assert_eq!(describe_status(None, Some(9), false), "signal 9 (SIGKILL)");
        assert_eq!(
            describe_status(None, Some(11), true),
            "signal 11 (SIGSEGV), core dumped"
        );
        assert_eq!(describe_status(None, Some(64), false), "signal 64 (SIG?)");
        assert_eq!(
            status_text(ExitStatus::from_raw(libc::SIGKILL)),
            "signal 9 (SIGKILL)"
        );
        assert_eq!(status_text(ExitStatus::from_raw(1 << 8)), "exit status 1");
    }

    #[test]
    fn event_lines_are_short_and_name_the_process() {
        let e = SupervisorEvent {
            t_ns: 1,
            tick: Some(15_000),
            process: Role::Controller,
            event: SupervisorEventKind::Injected {
                fault: 0,
                signal: "SIGKILL".into(),
            },
        };
        assert_eq!(
            describe(&e),
            "supervisor: tick 15000: controller: SIGKILL sent (fault[0])"
        );
        let e = SupervisorEvent {
            t_ns: 1,
            tick: None,
            process: Role::Monitor,
            event: SupervisorEventKind::Exited {
                status: "signal 9 (SIGKILL)".into(),
                expected: false,
            },
        };
        assert_eq!(
            describe(&e),
            "supervisor: monitor: exited, signal 9 (SIGKILL) (unexpected)"
        );
    }

    #[test]
    fn the_log_is_one_json_object_per_line() {
        let dir = std::env::temp_dir().join(format!("launch-suplog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut log = SupervisorWriter::create(&dir).unwrap();
        let e = SupervisorEvent {
            t_ns: 7,
            tick: Some(3),
            process: Role::Observer,
            event: SupervisorEventKind::Cleaned {
                dead_nodes: 1,
                took_ns: 400_000,
            },
        };
        log.record(&e);
        log.record(&e);
        let text = std::fs::read_to_string(dir.join(SUPERVISOR_LOG)).unwrap();
        assert_eq!(text.lines().count(), 2);
        let (back, bad) = nmpc_core::faults::read_supervisor_log(&text);
        assert_eq!((back, bad), (vec![e.clone(), e], 0));
        // A new run truncates it.
        drop(log);
        SupervisorWriter::create(&dir).unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.join(SUPERVISOR_LOG)).unwrap(),
            ""
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_plan_file_is_written_or_a_stale_one_removed() {
        let dir = std::env::temp_dir().join(format!("launch-planfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = write_plan(&dir, Some("name = \"x\"\n")).unwrap().unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "name = \"x\"\n");
        assert_eq!(write_plan(&dir, None).unwrap(), None);
        assert!(!p.exists());
        assert_eq!(write_plan(&dir, None).unwrap(), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
