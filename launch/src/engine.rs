//! The launch engine: starts the four processes of a run, supervises them until the plant
//! ends it, stops the rest and removes what the run left; and the launcher's stop signals.
//! `launch run`, `bench`, `soak` and the calibration are commands over it.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicI32, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nmpc_core::faults::FaultPlan;
use nmpc_core::Role;
use nmpc_msgs::{RunId, TimingMode};
use tracing::{error, info, warn};

use crate::faults::SupervisorWriter;
use crate::placement::{available_cpus, ProcessRt, RtPlan};
use crate::supervise::{remove_stale_restart_files, ChildInfo, Proc, Supervisor};
use nmpc_node::EXIT_USAGE;

/// The first signal that asked the launcher to stop (0: none yet).
static STOP_SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    let _ = STOP_SIGNAL.compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst);
}

/// Installs the launcher's handler of SIGINT, SIGTERM and SIGHUP: the run is ended after the
/// current tick and its report says which signal stopped it. Every command that runs the
/// loop installs it first, so that no signal finds the default action (the launcher's death,
/// which leaves the run to its children's parent-death signal and reports nothing).
/// iceoryx2's own handling is off in the launcher's nodes, so this one stays installed.
pub fn install_signal_handlers() {
    // iceoryx2 installs its own capture of these signals at its first use (creating shared
    // memory, a node's wait), which would replace this one: make that happen now, before.
    nmpc_msgs::capture_termination_signals();
    // SAFETY: the handler only does an atomic compare-exchange, which is async-signal-safe.
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = on_signal as *const () as usize;
        libc::sigemptyset(&mut sa.sa_mask);
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaction(sig, &sa, std::ptr::null_mut());
        }
    }
}

/// The signal that asked the launcher to stop, if one did.
pub fn stop_signal() -> Option<i32> {
    match STOP_SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// What a command stopped by a signal before its run started says, and its code: nothing
/// ran, so nothing was checked (4).
pub fn stopped_before_start(signal: i32) -> ExitCode {
    eprintln!(
        "stopped by {} before the run started: nothing ran, nothing was checked",
        crate::faults::signal_name(signal)
    );
    ExitCode::from(nmpc_node::EXIT_UNCHECKED)
}

/// Everything one start of the four processes needs.
#[derive(Debug, Clone)]
pub struct LaunchSpec {
    /// The scenario name or file, as the children are to load it.
    pub scenario: String,
    /// `--urdf` for an arm scenario, passed on as given.
    pub urdf: Option<PathBuf>,
    /// `--duration` override, s.
    pub duration: Option<f64>,
    /// Timing mode.
    pub mode: TimingMode,
    /// Placement and scheduling.
    pub plan: RtPlan,
    /// Output directory (exists).
    pub dir: PathBuf,
    /// The run's id.
    pub run: RunId,
    /// Skip the run figures.
    pub no_plots: bool,
    /// Extra monitor arguments.
    pub monitor_extra: Vec<String>,
    /// Extra plant arguments.
    pub plant_extra: Vec<String>,
    /// The run's fault plan (validated against the scenario): the launcher injects its kill
    /// and stop faults and applies its restart policies.
    pub faults: FaultPlan,
    /// Passed to every child as `--faults FILE` (none: the scenario's own plan applies and
    /// each child reads it from the scenario).
    pub faults_file: Option<PathBuf>,
    /// What starts it, for the run's card (`run`, `soak`, `bench`; [`crate::runs`]).
    pub kind: &'static str,
    /// The children's stdout goes nowhere (a calibration's runs: their figures are read from
    /// the files).
    pub quiet_stdout: bool,
    /// Faults the launcher orders itself, one by one at their start, as hand faults (the
    /// path of `launch inject`): `launch soak --chaos`'s schedule ([`crate::chaos`]).
    pub chaos: Vec<nmpc_core::faults::FaultConfig>,
}

/// How a start of the loop ended.
#[derive(Debug, Clone, Copy)]
pub struct LaunchOutcome {
    /// 0 bounds held, 1 violated, diverged or failed, 3 the monitor's outputs could not be
    /// written, 4 not completely checked.
    pub code: u8,
    /// Wall time from start to cleanup.
    pub wall: Duration,
}

/// Starts the four processes, supervises them until the plant ends the run (calling `hook`
/// every 2 to 10 ms with the processes), stops the rest, and removes the run's shared memory.
///
/// Supervision ([`Supervisor`]): the plan's kill and stop faults are sent on time, crashed
/// processes are respawned as the plan's restart policies say, and every event goes to
/// `<dir>/supervisor.jsonl`. The code is the monitor's (0 bounds held, 1 not), or 1 when the
/// plant died or the run failed otherwise.
pub fn launch_loop(spec: &LaunchSpec, hook: &mut dyn FnMut(&[ChildInfo])) -> Result<LaunchOutcome> {
    let lockstep_plan;
    let plan = if spec.mode == TimingMode::Lockstep {
        lockstep_plan = spec.plan.for_lockstep(available_cpus());
        &lockstep_plan
    } else {
        &spec.plan
    };
    let (run, dir, mode) = (&spec.run, &spec.dir, spec.mode.name());
    // What dead runs left goes first (also a dead run of this id), then this run is marked
    // live for every other launcher's clean until this function returns.
    crate::clean::at_start();
    nmpc_msgs::check_root_dir()
        .map_err(refused_unless_io)
        .context("checking iceoryx2's directory")?;
    let _lock = nmpc_msgs::RunLock::acquire(run)
        .map_err(refused_unless_io)
        .context("taking the run's launcher lock")?;
    let _card = crate::runs::CardGuard::write(&crate::runs::RunCard {
        version: crate::runs::CARD_VERSION,
        run_id: run.as_str().to_string(),
        kind: spec.kind.to_string(),
        out_dir: std::path::absolute(dir).unwrap_or_else(|_| dir.clone()),
        launcher_pid: std::process::id(),
        scenario: spec.scenario.clone(),
        mode: mode.to_string(),
        started_unix_ms: crate::runs::unix_ms(),
    });
    write_iox2_config(dir, run)?;
    let log = SupervisorWriter::create(dir).with_context(|| {
        format!(
            "creating {}",
            dir.join(nmpc_core::faults::SUPERVISOR_LOG).display()
        )
    })?;
    remove_stale_restart_files(dir);
    if available_cpus() < 2 {
        warn!("one CPU only: every process shares it; expect deadline misses");
    }
    let _dma = if plan.dma_latency {
        match nmpc_rt::DmaLatencyGuard::zero() {
            Ok(g) => Some(g),
            Err(e) => {
                warn!("cannot hold /dev/cpu_dma_latency at 0 ({e}); the run goes on without it");
                None
            }
        }
    } else {
        None
    };
    // The run's processes inherit the launcher's nice value (respawns too); the launcher's
    // own is put back when the run ends (a bench's next round, a soak's stress keep theirs).
    let _nice = plan.nice.and_then(NiceGuard::set);

    crate::hygiene::remove_stale(dir);
    // The loops count their system calls on the kernel's tracepoints, whose ids tracefs
    // gives: mounted here when it is not (without it the counts are null).
    if let Err(e) = crate::stalls::mount_tracefs() {
        tracing::warn!("{e:#}: no system-call counts in rt_hygiene");
    }
    let args = ChildArgs::of(spec, plan);

    if let Some(sig) = stop_signal() {
        info!(
            "{} before the processes started: not starting them",
            crate::faults::signal_name(sig)
        );
        cleanup(run);
        return Ok(LaunchOutcome {
            code: nmpc_node::EXIT_UNCHECKED,
            wall: Duration::ZERO,
        });
    }
    let control = crate::supervise::open_control(run);
    info!(run = run.as_str(), mode, out = %dir.display(), "starting plant, observer, controller and monitor");
    let started = Instant::now();
    let procs = match spawn_all(args, spec.quiet_stdout) {
        Ok(p) => p,
        Err(e) => {
            // The cleanup needs file descriptors of its own: a spawn that failed for want of
            // them (RLIMIT_NOFILE) must give back the control port's node first, or the
            // run's shared memory stays behind.
            drop(control);
            cleanup(run);
            return Err(e);
        }
    };
    // The launcher's supervision, and the respawns it starts (until they pin themselves),
    // off the loop's CPUs: on a kernel without preemption its system calls there would hold
    // the FIFO stages off.
    let _off = (spec.mode == TimingMode::Realtime)
        .then(|| OffLoopCpus::set(&plan.loop_cpus()))
        .flatten();
    let mut sup = Supervisor::new(procs, &spec.faults, dir, run, log);
    sup.watch_control(control);
    sup.order_later(&spec.chaos, "launch soak --chaos");
    let plant_status = sup.until_plant_ends(&stop_signal, hook);
    let infos = sup.infos();
    hook(&infos);
    let monitor_status = sup.finish(plant_status);
    let failure = sup.failure().map(str::to_string);
    sup.release_ipc();
    let wall = started.elapsed();
    cleanup(run);
    if let Err(e) = crate::hygiene::add_to_report(dir) {
        warn!("report.json's rt_hygiene: {e:#}");
    }
    info!(wall_s = wall.as_secs_f64(), out = %dir.display(), "run finished");
    let code = exit_code(failure, plant_status, monitor_status);
    Ok(LaunchOutcome { code, wall })
}

/// The command lines of the four processes.
struct ChildArgs {
    monitor: Vec<String>,
    plant: Vec<String>,
    observer: Vec<String>,
    controller: Vec<String>,
}

impl ChildArgs {
    /// Each process's arguments for `spec` under `plan`: the run, scenario and mode, its
    /// placement, the fault plan file, and its own.
    fn of(spec: &LaunchSpec, plan: &RtPlan) -> Self {
        let (run, dir, mode) = (&spec.run, &spec.dir, spec.mode.name());
        let common = |rt: &ProcessRt| -> Vec<String> {
            let mut a = vec![
                "--run".into(),
                run.as_str().to_string(),
                "--scenario".into(),
                spec.scenario.clone(),
                "--mode".into(),
                mode.into(),
            ];
            if let Some(u) = &spec.urdf {
                a.extend(["--urdf".into(), u.display().to_string()]);
            }
            if let Some(d) = spec.duration {
                a.extend(["--duration".into(), d.to_string()]);
            }
            if let Some(p) = rt.priority {
                a.extend(["--priority".into(), p.to_string()]);
            }
            if let Some(c) = rt.cpu {
                a.extend(["--cpu".into(), c.to_string()]);
            }
            if plan.mlock {
                a.push("--mlock".into());
            }
            if let (Some(ns), None) = (plan.timer_slack_ns, rt.priority) {
                a.extend(["--timer-slack-ns".into(), ns.to_string()]);
            }
            if let Some(f) = &spec.faults_file {
                a.extend(["--faults".into(), f.display().to_string()]);
            }
            a
        };
        let loop_args = |rt: &ProcessRt, who: &str| -> Vec<String> {
            let mut a = common(rt);
            a.extend(rt.wake_args());
            a.extend(crate::hygiene::out_args(dir, who));
            a
        };
        let mut monitor_args = common(&plan.monitor);
        monitor_args.extend([
            "--out".into(),
            dir.display().to_string(),
            "--budget-us".into(),
            plan.budget_us.to_string(),
        ]);
        if spec.no_plots {
            monitor_args.push("--no-plots".into());
        }
        monitor_args.extend(spec.monitor_extra.iter().cloned());
        let mut plant_args = loop_args(&plan.plant, "plant");
        plant_args.extend(["--budget-us".into(), plan.budget_us.to_string()]);
        if plan.plant.command_release_us > 0 {
            plant_args.extend([
                "--command-release-us".into(),
                plan.plant.command_release_us.to_string(),
            ]);
        }
        if let Some(w) = plan.plant.wait_priority {
            plant_args.extend(["--wait-priority".into(), w.to_string()]);
        }
        plant_args.extend(spec.plant_extra.iter().cloned());
        Self {
            monitor: monitor_args,
            plant: plant_args,
            observer: loop_args(&plan.observer, "observer"),
            controller: loop_args(&plan.controller, "controller"),
        }
    }
}

/// Starts the monitor, the controller, the observer and the plant, in that order (the
/// plant last: its start check waits for the others' ports). On a failure the ones started
/// are stopped.
fn spawn_all(args: ChildArgs, quiet: bool) -> Result<Vec<Proc>> {
    let mut procs = Vec::new();
    let spawned = (|| -> Result<()> {
        procs.push(Proc::start(Role::Monitor, "monitor", args.monitor, quiet)?);
        procs.push(Proc::start(
            Role::Controller,
            "controller-proc",
            args.controller,
            quiet,
        )?);
        procs.push(Proc::start(
            Role::Observer,
            "observer-proc",
            args.observer,
            quiet,
        )?);
        procs.push(Proc::start(Role::Plant, "plant-proc", args.plant, quiet)?);
        Ok(())
    })();
    if let Err(e) = spawned {
        for p in &mut procs {
            p.stop(Duration::from_secs(2));
        }
        return Err(e);
    }
    Ok(procs)
}

/// The run's code from how it ended: the monitor's verdict when the plant ended well, 3 for
/// a failure of the machine's (supervision not set up, shared memory), else 1.
fn exit_code(
    failure: Option<String>,
    plant_status: std::process::ExitStatus,
    monitor_status: Option<std::process::ExitStatus>,
) -> u8 {
    if let Some(why) = failure {
        // Supervision itself could not be set up: infrastructure, not a verdict.
        error!("the run failed: {why}");
        nmpc_node::EXIT_IO
    } else if !plant_status.success() {
        // A plant (or monitor) that could not set up its shared memory failed the machine's
        // way (3), not the run's.
        let io = Some(i32::from(nmpc_node::EXIT_IO));
        if plant_status.code() == io || monitor_status.and_then(|s| s.code()) == io {
            nmpc_node::EXIT_IO
        } else {
            nmpc_node::EXIT_FAILED
        }
    } else {
        match monitor_status.and_then(|s| s.code()) {
            // 0 ok, 1 failed, 4 not completely checked: the monitor's verdict; 3: the
            // monitor could not write its outputs (an I/O failure, not a verdict).
            Some(c @ (0 | 1 | 3 | 4)) => c as u8,
            _ => {
                warn!(
                    "the monitor failed ({})",
                    monitor_status
                        .map_or_else(|| "not reaped".to_string(), crate::faults::status_text)
                );
                nmpc_node::EXIT_FAILED
            }
        }
    }
}

/// A run refused before it started, for the caller's input or the machine's state (an
/// iceoryx2 directory another user controls, a run id whose lock another launcher holds or
/// another user made): exit 2, not an I/O failure.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub nmpc_msgs::IpcError);

/// [`Refused`] unless the error is a failed system call (then an I/O failure, exit 3).
fn refused_unless_io(e: nmpc_msgs::IpcError) -> anyhow::Error {
    match e {
        nmpc_msgs::IpcError::Io { .. } => anyhow::Error::from(e),
        e => anyhow::Error::from(Refused(e)),
    }
}

/// The exit code of an error that ended a command: 2 when it refused the run before it
/// started ([`Refused`], an output directory refused), else 3 (an I/O or infrastructure
/// failure).
pub fn code_of(e: &anyhow::Error) -> u8 {
    let refused = e.chain().any(|c| {
        c.is::<Refused>()
            || c.downcast_ref::<crate::output::OutDirError>()
                .is_some_and(|o| o.exit_code() == EXIT_USAGE)
    });
    if refused {
        EXIT_USAGE
    } else {
        nmpc_node::EXIT_IO
    }
}

/// The launcher's thread on the CPUs that are not the loop's for the length of a run, then
/// the CPUs it had.
struct OffLoopCpus {
    before: libc::cpu_set_t,
}

impl OffLoopCpus {
    /// `None` (nothing changed) when every CPU is the loop's or the system refuses.
    fn set(loop_cpus: &[u32]) -> Option<Self> {
        // SAFETY: sched_getaffinity/setaffinity of this thread into and from valid sets.
        unsafe {
            let size = std::mem::size_of::<libc::cpu_set_t>();
            let mut before: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, size, &mut before) != 0 {
                return None;
            }
            let mut off = before;
            for &c in loop_cpus {
                libc::CPU_CLR(c as usize, &mut off);
            }
            if libc::CPU_COUNT(&off) == 0 || libc::sched_setaffinity(0, size, &off) != 0 {
                return None;
            }
            Some(Self { before })
        }
    }
}

impl Drop for OffLoopCpus {
    fn drop(&mut self) {
        // SAFETY: the set this thread had.
        unsafe {
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &self.before);
        }
    }
}

/// The launcher's nice value for the length of a run, then the one it had.
struct NiceGuard {
    before: i32,
}

impl NiceGuard {
    /// Sets `nice`; a refusal (no CAP_SYS_NICE) is a warning: the run goes on at the nice
    /// value it has.
    fn set(nice: i32) -> Option<Self> {
        let before = nmpc_rt::current_nice().ok()?;
        match nmpc_rt::set_nice(nice) {
            Ok(()) => Some(Self { before }),
            Err(e) => {
                warn!("cannot run the processes at nice {nice} ({e}); an ordinary load of the machine can starve the monitor and slow a respawn");
                None
            }
        }
    }
}

impl Drop for NiceGuard {
    fn drop(&mut self) {
        let _ = nmpc_rt::set_nice(self.before);
    }
}

/// Writes `DIR/config/iceoryx2.toml` with the run's iceoryx2 config (its prefix), so that
/// `cd DIR && iox2 service list` (iceoryx2-cli) shows this run's services while it runs.
fn write_iox2_config(dir: &Path, run: &RunId) -> Result<()> {
    let config = nmpc_msgs::run_config(run).context("building the run's iceoryx2 config")?;
    let text = toml::to_string(&config).context("writing the run's iceoryx2 config")?;
    let cdir = dir.join("config");
    nmpc_fs::ensure_dir(&cdir).with_context(|| format!("creating {}", cdir.display()))?;
    let path = cdir.join("iceoryx2.toml");
    nmpc_fs::write_file(&path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Cleans the dead nodes of the run and removes every shared-memory file it left. When some
/// other node is still attached (a probe, an `iox2` subscriber), its files stay, private to
/// this user, until `launch clean` or the next launch finds that node gone.
fn cleanup(run: &RunId) {
    match nmpc_msgs::remove_run_resources(run) {
        Ok(r) => {
            if !r.removed.is_empty() {
                info!(
                    files = r.removed.len(),
                    "removed leftover shared memory of the run"
                );
            }
        }
        Err(nmpc_msgs::IpcError::RunStillAlive { alive, .. }) => {
            let who: Vec<String> = nmpc_msgs::list_nodes(run)
                .unwrap_or_default()
                .into_iter()
                .filter(|n| n.liveness == nmpc_msgs::NodeLiveness::Alive)
                .map(|n| {
                    format!(
                        "{} (pid {}, {})",
                        n.name.as_deref().unwrap_or("?"),
                        n.pid.map_or_else(|| "?".into(), |p| p.to_string()),
                        n.executable.as_deref().unwrap_or("?")
                    )
                })
                .collect();
            warn!(
                "{alive} node(s) of another process are still attached to the run ({}): its shared memory stays until they end; `launch clean` or the next launch removes it then",
                who.join(", ")
            );
            return;
        }
        Err(e) => warn!("cleaning the run's shared memory: {e}"),
    }
    match nmpc_msgs::run_files(run) {
        Ok(left) if left.is_empty() => {}
        Ok(left) => warn!(files = ?left, "shared memory of the run is left behind"),
        Err(e) => warn!("listing the run's shared memory: {e}"),
    }
}
