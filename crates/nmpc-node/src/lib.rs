//! What every process of the loop shares: the command line the launcher passes, loading the
//! scenario, logging and the real-time setup (kept out of the loops themselves), and
//! [`wire`], the pure per-tick adapters between the stages' values and the messages, and
//! [`follower`], the loop of the observer and the controller.

pub mod follower;
pub mod latency;
pub mod limits;
pub mod orders;
pub mod outputs;
pub mod pacing;
pub mod replay;
pub mod runner;
pub mod tasks;
pub mod test_leak;
pub mod wire;

use std::time::Duration;

use clap::Args;
use nmpc_core::faults::{DelayMode, FaultPlan, TickFaults};
use nmpc_core::Role;
use nmpc_core::Scenario;
use nmpc_msgs::{RunId, TimingMode};
use nmpc_rt::{RtConfig, RtReport};

/// The project's exit codes (their one home is [`nmpc_core::exit`]).
pub use nmpc_core::exit::{EXIT_FAILED, EXIT_IO, EXIT_OK, EXIT_UNCHECKED, EXIT_USAGE};

/// The exit code of an error that ended a process's run: 3 when the machine failed it (its
/// shared memory or ports could not be set up or used: an IPC error, a failed system call,
/// e.g. out of file descriptors), else 1 (the run failed: a start timeout, a silent peer).
pub fn run_failure_code(e: &(dyn std::error::Error + 'static)) -> u8 {
    let infrastructure =
        sources(e).any(|c| c.is::<nmpc_msgs::IpcError>() || c.is::<std::io::Error>());
    if infrastructure {
        EXIT_IO
    } else {
        EXIT_FAILED
    }
}

/// An error, then its source, its source's source, ...
fn sources<'e>(
    e: &'e (dyn std::error::Error + 'static),
) -> impl Iterator<Item = &'e (dyn std::error::Error + 'static)> {
    std::iter::successors(Some(e), |c| c.source())
}

/// An error and its sources, `: `-joined (what anyhow's `{:#}` prints).
pub fn chain_text(e: &(dyn std::error::Error + 'static)) -> String {
    sources(e)
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(": ")
}

/// `--flight-recorder-s` (the monitor's, `launch soak`'s): 0 (off) or a finite number of
/// seconds up to an hour.
pub fn parse_flight_recorder_s(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=3600.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?}: give seconds from 0 (off) to 3600")),
    }
}

/// `--mode realtime|lockstep` for clap: parses a [`TimingMode`] by its name (and lists both in
/// `--help`).
#[derive(Debug, Clone, Copy, Default)]
pub struct ModeParser;

impl clap::builder::TypedValueParser for ModeParser {
    type Value = TimingMode;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<TimingMode, clap::Error> {
        let text = value.to_string_lossy();
        TimingMode::from_name(&text).ok_or_else(|| {
            let mut e = clap::Error::new(clap::error::ErrorKind::InvalidValue).with_cmd(cmd);
            if let Some(arg) = arg {
                e.insert(
                    clap::error::ContextKind::InvalidArg,
                    clap::error::ContextValue::String(arg.to_string()),
                );
            }
            e.insert(
                clap::error::ContextKind::InvalidValue,
                clap::error::ContextValue::String(text.into_owned()),
            );
            e.insert(
                clap::error::ContextKind::ValidValue,
                clap::error::ContextValue::Strings(
                    TimingMode::ALL
                        .iter()
                        .map(|m| m.name().to_owned())
                        .collect(),
                ),
            );
            e
        })
    }

    fn possible_values(
        &self,
    ) -> Option<Box<dyn Iterator<Item = clap::builder::PossibleValue> + '_>> {
        Some(Box::new(
            TimingMode::ALL
                .into_iter()
                .map(|m| clap::builder::PossibleValue::new(m.name())),
        ))
    }
}

/// The arguments every process takes (the launcher passes them).
#[derive(Args, Debug, Clone)]
pub struct NodeArgs {
    /// The run's id: it names the iceoryx2 prefix `nmpc_<run>.` that isolates this run.
    #[arg(long)]
    pub run: String,
    /// A built-in scenario name or a scenario TOML file.
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    pub scenario: String,
    /// The arm's URDF, instead of the one the arm scenario file names.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<std::path::PathBuf>,
    /// Override the scenario's duration, s.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Timing mode.
    #[arg(long, value_parser = ModeParser, default_value = "realtime")]
    pub mode: TimingMode,
    /// SCHED_FIFO priority (1-99) for the loop thread; none keeps normal scheduling.
    #[arg(long)]
    pub priority: Option<i32>,
    /// Pin the loop thread to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE) and prefault the stack.
    #[arg(long)]
    pub mlock: bool,
    /// Timer slack of the loop thread, ns (normal scheduling only; 1 is the minimum).
    #[arg(long)]
    pub timer_slack_ns: Option<u64>,
    /// A fault plan file (TOML); it replaces the scenario's own `[[fault]]` plan. Each
    /// process injects its own delay, drop and corrupt faults by tick; the launcher injects
    /// kill and stop.
    #[arg(long)]
    pub faults: Option<std::path::PathBuf>,
    /// This process replaces one that died (the launcher's respawn): the observer starts
    /// from the current measurements, the controller resumes its estimator from what the
    /// plant says it applied, the monitor reports the ticks it missed.
    #[arg(long)]
    pub restarted: bool,
    /// Write the loop's allocations, page faults and system calls after its warm-up to this
    /// file (JSON, `nmpc_core::report::LoopHygiene`) at its end: what the launcher puts into
    /// `report.json`'s `rt_hygiene`.
    #[arg(long)]
    pub hygiene_out: Option<std::path::PathBuf>,
    /// How the stage waits for its input (see `nmpc_node::pacing`).
    #[command(flatten)]
    pub wake: pacing::WakeArgs,
}

/// `--run` that is no run id.
#[derive(Debug, thiserror::Error)]
#[error("--run {run:?}")]
pub struct BadRunId {
    /// What was given.
    pub run: String,
    /// Why it is none.
    #[source]
    pub source: nmpc_msgs::IpcError,
}

impl NodeArgs {
    /// The run id.
    pub fn run_id(&self) -> Result<RunId, BadRunId> {
        RunId::new(&self.run).map_err(|source| BadRunId {
            run: self.run.clone(),
            source,
        })
    }

    /// The validated scenario (with `--duration` applied).
    pub fn scenario(&self) -> Result<Scenario, nmpc_urdf::loop_scenario::LoadError> {
        let s = nmpc_urdf::loop_scenario::load(&self.scenario, self.urdf.as_deref())?;
        match self.duration {
            Some(d) => Ok(s.with_duration(d)?),
            None => Ok(s),
        }
    }

    /// The run's fault plan: `--faults FILE` if given, else the scenario's own.
    pub fn fault_plan(&self, s: &Scenario) -> Result<FaultPlan, nmpc_core::ScenarioError> {
        s.fault_plan(self.faults.as_deref())
    }

    /// The real-time setup these arguments ask for.
    pub fn rt_config(&self) -> RtConfig {
        RtConfig {
            priority: self.priority,
            core: self.cpu,
            mlock: self.mlock,
            dma_latency: false,
            prefault_stack_bytes: if self.mlock { 512 * 1024 } else { 0 },
            timer_slack_ns: self.timer_slack_ns,
        }
    }

    /// Applies the real-time setup, logging what the system refused (the run goes on).
    /// Call before creating the iceoryx2 node so that mlockall covers its shared memory.
    /// Keep the report alive for the whole run.
    pub fn apply_rt(&self, who: &str) -> RtReport {
        let report = nmpc_rt::apply(&self.rt_config());
        report.log(who);
        nmpc_msgs::set_spin_yields(self.wake.spin_yields);
        report
    }
}

/// Starts logging to stderr. `RUST_LOG` filters as a list of targets and levels (`debug`,
/// `monitor=debug,info`; see [`tracing_subscriber::filter::Targets`]); unset, `info`. A
/// `RUST_LOG` that does not parse is said once and `info` is used.
pub fn init_logging() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let (targets, bad) = log_targets(std::env::var("RUST_LOG").ok().as_deref());
    let _ = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::TRACE)
        .with_writer(std::io::stderr)
        .finish()
        .with(targets)
        .try_init();
    if let Some(e) = bad {
        tracing::warn!("RUST_LOG: {e}; logging at info");
    }
}

/// Takes the calling loop process out of `SCHED_FIFO` and off its CPU ([`nmpc_rt::leave`]):
/// what it does once out of its loop, and in a panic, so that its teardown and its exit's
/// unmapping of its locked memory do not hold the stages off on a kernel without preemption.
/// A process not under `SCHED_FIFO` (lockstep, or a refused set-up) stays as it is.
pub fn leave_loop_cpu(who: &str) {
    if !matches!(
        nmpc_rt::current_scheduler(),
        Ok(nmpc_rt::SchedPolicy::Fifo(_))
    ) {
        return;
    }
    if let Err(e) = nmpc_rt::leave_own_cpus() {
        tracing::warn!("{who}: could not leave the loop's CPU before its exit: {e}");
    }
}

/// A panic leaves the loop's CPU ([`leave_loop_cpu`]) before the default hook reports it.
pub fn leave_loop_cpu_on_panic(who: &'static str) {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        leave_loop_cpu(who);
        default(info);
    }));
}

/// The filter of [`init_logging`] for a `RUST_LOG` value, and why it was refused if it was.
pub fn log_targets(value: Option<&str>) -> (tracing_subscriber::filter::Targets, Option<String>) {
    use tracing_subscriber::filter::{LevelFilter, Targets};
    let info = || Targets::new().with_default(LevelFilter::INFO);
    match value.map(str::trim) {
        None | Some("") => (info(), None),
        Some(v) => match v.parse::<Targets>() {
            Ok(t) => (t, None),
            Err(e) => (
                info(),
                Some(format!("{v:?} is not a list of target=level ({e})")),
            ),
        },
    }
}

/// Loads the scenario or exits with [`EXIT_USAGE`] and a message naming what was wrong (the
/// scenario, or a wake-up argument out of its bounds).
pub fn scenario_or_exit(args: &NodeArgs, who: &str) -> Scenario {
    if let Err(e) = args.wake.check() {
        eprintln!("{who}: error: {e}");
        std::process::exit(i32::from(EXIT_USAGE));
    }
    match args.scenario() {
        Ok(s) => {
            // The launcher warns about the notes; a process started alone logs them.
            for n in &s.notes {
                tracing::debug!("{who}: {n}");
            }
            s
        }
        Err(e) => {
            eprintln!("{who}: error: {e}");
            std::process::exit(i32::from(EXIT_USAGE));
        }
    }
}

/// The in-process faults of `who` (its delay, drop and corrupt entries) or exits with
/// [`EXIT_USAGE`] and a message naming the file, key and value.
pub fn tick_faults_or_exit(args: &NodeArgs, s: &Scenario, who: Role) -> TickFaults {
    match args.fault_plan(s) {
        Ok(plan) => plan.tick_faults(who),
        Err(e) => {
            eprintln!("{}: error: {e}", who.name());
            std::process::exit(i32::from(EXIT_USAGE));
        }
    }
}

/// What [`inject`] decided about the output of a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Injected {
    /// Publish it (delayed or corrupted, or untouched).
    Publish,
    /// A drop fault: publish nothing.
    Withhold,
}

/// Counts of the faults a process injected into its own outputs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InjectedCounts {
    /// Ticks delayed.
    pub delayed: u64,
    /// Ticks dropped (nothing published).
    pub dropped: u64,
    /// Ticks corrupted.
    pub corrupted: u64,
}

impl std::fmt::Display for InjectedCounts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "delayed {} dropped {} corrupted {}",
            self.delayed, self.dropped, self.corrupted
        )
    }
}

/// Applies tick `k`'s in-process fault (if any) to an output about to be published: a delay
/// burns its extra time now, a corrupt fault hands its value to `corrupt` (which writes it
/// into the output), a drop says [`Injected::Withhold`].
#[inline]
pub fn inject(
    faults: &TickFaults,
    k: u64,
    counts: &mut InjectedCounts,
    corrupt: impl FnOnce(f64),
    clock: &mut impl tasks::Clock,
) -> Injected {
    use nmpc_core::faults::TickAction;
    match faults.at(k).map(|(a, _)| a) {
        Some(TickAction::Drop) => {
            counts.dropped += 1;
            return Injected::Withhold;
        }
        Some(TickAction::Delay { extra_ns, mode }) => {
            counts.delayed += 1;
            clock.burn(extra_ns, mode);
        }
        Some(TickAction::Corrupt(v)) => {
            counts.corrupted += 1;
            corrupt(v);
        }
        None => {}
    }
    Injected::Publish
}

/// Burns a delay fault's extra time: sleeps (`clock_nanosleep` to an absolute deadline) or
/// spins. Bounded by the plan's `extra_us` (at most 1 s).
#[inline]
pub fn burn(extra_ns: u64, mode: DelayMode) {
    let until = nmpc_rt::now_ns().saturating_add(extra_ns);
    match mode {
        DelayMode::Sleep => nmpc_rt::sleep_until_ns(until),
        DelayMode::Spin => {
            while nmpc_rt::now_ns() < until {
                std::hint::spin_loop();
            }
        }
    }
}

/// Nanoseconds of a `Duration`, saturating.
pub fn ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// The words a loop process's summary line ends with: its allocations and page faults after
/// the warm-up, and how many of the allocations were made inside iceoryx2's calls (the
/// [`nmpc_rt::foreign`] calls of `nmpc_msgs`: a send or a receive that connects to a new peer
/// allocates the connection; the loaned samples' shared state comes from a pool,
/// `nmpc_msgs::service`, so a publish after the warm-up allocates nothing):
/// `after the warm-up: allocations 2 (2 inside iceoryx2), minor faults 0, major faults 0`.
/// Or that the loop ended before its warm-up did. One phrase for the three processes, so that
/// a system test (tests/hygiene.rs) reads them all alike.
pub fn hygiene_words(after_warmup: Option<&nmpc_rt::Hygiene>) -> String {
    match after_warmup {
        Some(h) => format!(
            "{HYGIENE_PREFIX}allocations {} ({} inside iceoryx2), minor faults {}, major faults {}, {}",
            h.allocations,
            h.foreign_allocations,
            h.minor_faults,
            h.major_faults,
            syscall_words(&h.syscalls)
        ),
        None => format!("{HYGIENE_PREFIX}none (the loop ended in its warm-up)"),
    }
}

/// `system calls 30012 (0 outside the design)`, or why they were not counted.
fn syscall_words(s: &nmpc_rt::SyscallCounts) -> String {
    if s.available {
        format!(
            "system calls {} ({} outside the design)",
            s.total,
            s.outside_design()
        )
    } else {
        format!(
            "system calls not counted ({})",
            nmpc_rt::SyscallCounts::open_error().unwrap_or_else(|| "no counters".into())
        )
    }
}

/// The figures a loop process writes for the launcher's `report.json` (`rt_hygiene`):
/// `after_warmup` over `ticks` handled after the warm-up.
pub fn loop_hygiene(after_warmup: &nmpc_rt::Hygiene, ticks: u64) -> nmpc_core::report::LoopHygiene {
    let s = &after_warmup.syscalls;
    let per_tick = |n: u64| {
        // Two decimals: what a design figure needs, and the same text in every report.
        let v = if ticks == 0 {
            0.0
        } else {
            n as f64 / ticks as f64
        };
        (v * 100.0).round() / 100.0
    };
    nmpc_core::report::LoopHygiene {
        ticks,
        allocations: after_warmup.allocations,
        allocations_inside_iceoryx2: after_warmup.foreign_allocations,
        minor_faults: after_warmup.minor_faults,
        major_faults: after_warmup.major_faults,
        syscalls_per_tick: s.available.then(|| per_tick(s.total)),
        syscalls_per_tick_by_kind: if s.available {
            nmpc_rt::DESIGN_SYSCALLS
                .iter()
                .zip(s.by_kind)
                .map(|(name, n)| (name.to_string(), per_tick(n)))
                .collect()
        } else {
            Default::default()
        },
        syscalls_outside_design: s.available.then(|| s.outside_design()),
        syscalls_unavailable: (!s.available)
            .then(|| nmpc_rt::SyscallCounts::open_error().unwrap_or_else(|| "no counters".into())),
    }
}

/// Writes `who`'s [`loop_hygiene`] to `path` (the launcher's `--hygiene-out`), when there is
/// a path and the loop got past its warm-up; a failure is logged (the run's verdict does not
/// hang on it: the report then says `null`).
pub fn write_loop_hygiene(
    who: &str,
    path: Option<&std::path::Path>,
    after_warmup: Option<&nmpc_rt::Hygiene>,
    ticks: u64,
) {
    let (Some(path), Some(h)) = (path, after_warmup) else {
        return;
    };
    let figures = loop_hygiene(h, ticks);
    let written = outputs::write_atomically(path, |w| {
        serde_json::to_writer(&mut *w, &figures).map_err(std::io::Error::other)
    });
    if let Err(e) = written {
        tracing::error!("{who}: writing the hygiene figures: {}", chain_text(&e));
    }
}

/// Logs the backtrace of the first allocation after the warm-up (outside iceoryx2's calls
/// with `NMPC_ALLOC_TRAP=1`, any with `NMPC_ALLOC_TRAP=all`), when the trap was armed and an
/// allocation sprang it ([`nmpc_rt::Hygiene::at_warm_up`]).
pub fn log_trapped_allocation(who: &str) {
    if let Some(trace) = nmpc_rt::trapped() {
        tracing::warn!("{who}: the first allocation after the warm-up (NMPC_ALLOC_TRAP):\n{trace}");
    }
}

/// What [`hygiene_words`] starts with.
pub const HYGIENE_PREFIX: &str = "after the warm-up: ";

#[cfg(test)]
mod hygiene_tests {
    use super::*;

    #[test]
    fn the_summary_words_name_each_count_or_say_there_were_none() {
        let h = nmpc_rt::Hygiene {
            allocations: 3,
            foreign_allocations: 1,
            minor_faults: 2,
            major_faults: 0,
            syscalls: nmpc_rt::SyscallCounts {
                available: true,
                total: 25,
                by_kind: [10, 0, 5, 5, 5, 0, 0, 0],
            },
        };
        assert_eq!(
            hygiene_words(Some(&h)),
            "after the warm-up: allocations 3 (1 inside iceoryx2), minor faults 2, major faults 0, system calls 25 (0 outside the design)"
        );
        let l = loop_hygiene(&h, 3);
        assert_eq!(l.syscalls_per_tick, Some(8.33));
        assert_eq!(l.syscalls_per_tick_by_kind["clock_nanosleep"], 3.33);
        assert_eq!(l.syscalls_outside_design, Some(0));
        assert!(hygiene_words(None).starts_with(HYGIENE_PREFIX));
    }
}

#[cfg(test)]
mod log_tests {
    use super::log_targets;
    use tracing::Level;

    #[test]
    fn rust_log_is_read_as_targets_and_a_bad_one_falls_back_to_info() {
        let (t, bad) = log_targets(None);
        assert!(bad.is_none());
        assert!(t.would_enable("monitor", &Level::INFO));
        assert!(!t.would_enable("monitor", &Level::DEBUG));

        let (t, bad) = log_targets(Some("warn,monitor=debug"));
        assert!(bad.is_none());
        assert!(t.would_enable("monitor::faults", &Level::DEBUG));
        assert!(!t.would_enable("launch", &Level::INFO));
        assert!(t.would_enable("launch", &Level::WARN));

        let (t, bad) = log_targets(Some("monitor=loud"));
        assert!(bad.unwrap().contains("\"monitor=loud\""));
        assert!(t.would_enable("launch", &Level::INFO));
        assert!(!t.would_enable("launch", &Level::DEBUG));
    }
}
