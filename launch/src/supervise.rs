//! Supervision of a run's four processes: polling them, injecting the plan's signal faults on
//! time, respawning the ones that crash, and the end of the run. Every event goes to the
//! supervision log ([`SupervisorWriter`]) and to the console.
//!
//! The launcher is not real-time: it sleeps (`clock_nanosleep` to an absolute time) until the
//! next due action or 2 ms while anything is pending, 10 ms otherwise; nothing here blocks
//! for long, and every wait is bounded.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nmpc_core::faults::{
    FaultAction, FaultConfig, FaultPlan, FaultSource, SupervisorEvent, SupervisorEventKind,
};
use nmpc_core::Role;
use nmpc_msgs::iceoryx2::prelude::Node;
use nmpc_msgs::{
    Control, ControlCommand, FaultOrder, InjectRequest, InjectResponse, InjectServer, InjectStatus,
    Publisher, RunId, Subscriber, Svc, TimingMode,
};
use tracing::{debug, error, info, warn};

use crate::faults::{decide, status_text, wake_at, Agenda, Decision, Due, Start, SupervisorWriter};

/// Where the process binaries are: beside this one.
pub fn binary(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the launch binary")?;
    let dir = exe.parent().context("the launch binary has no directory")?;
    let path = dir.join(name);
    if !path.exists() {
        anyhow::bail!(
            "{} not found beside {}: build every binary first (cargo build --release --workspace --bins)",
            path.display(),
            exe.display()
        );
    }
    Ok(path)
}

fn spawn_child(bin: &str, argv: &[String], quiet: bool) -> Result<Child> {
    let mut cmd = Command::new(binary(bin)?);
    cmd.args(argv).stdin(Stdio::null());
    if quiet {
        cmd.stdout(Stdio::null());
    }
    let launcher = std::process::id() as libc::pid_t;
    // - A launcher that dies (even by SIGKILL) ends its run: each child gets SIGTERM, the
    //   plant stops after its tick, and the monitor, whose parent is gone, keeps its record
    //   but writes no report (nobody knows how the run ended). A launcher that died before
    //   the prctl took effect is seen by the parent's pid having changed.
    // - The child is in a process group of its own: a Ctrl-C in the terminal reaches the
    //   launcher alone, which ends the run in order (the plant first) and names the signal.
    // - SIGINT, SIGTERM and SIGHUP are blocked until the child has installed its handler
    //   (`nmpc_msgs::capture_termination_signals`, first thing in its `main`): one sent
    //   while it starts waits for the handler instead of killing it.
    // SAFETY: prctl, getppid, setpgid and sigprocmask are async-signal-safe and touch only
    // the child being exec'd.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != launcher {
                return Err(std::io::Error::other("the launcher is gone"));
            }
            if libc::setpgid(0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
                libc::sigaddset(&mut set, sig);
            }
            if libc::sigprocmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().with_context(|| format!("starting {bin}"))
}

/// One process of the run (the current one of its role, after any respawn).
pub struct Proc {
    /// Its role.
    pub role: Role,
    bin: &'static str,
    /// Its arguments as first started (a respawn adds `--restarted`).
    argv: Vec<String>,
    /// Its stdout goes nowhere (a calibration's runs: their figures are read from the files).
    quiet: bool,
    child: Child,
    status: Option<ExitStatus>,
    /// Respawns so far.
    restarts: u32,
    /// Respawns in a row, each dying before it ran its policy's `backoff_reset_s` (the
    /// backoff doubles with these).
    streak: u32,
    /// When it was last started, ns (CLOCK_MONOTONIC).
    started_ns: u64,
    /// The stop fault that SIGSTOPped it and has not yet SIGCONTed it.
    stopped_by: Option<usize>,
    /// Its exit is in the log.
    exit_logged: bool,
    /// The launcher ended it (SIGTERM or SIGKILL at the end of the run).
    ended_by_launcher: bool,
    /// A kill fault was sent and its death not yet seen.
    killed: bool,
}

impl Proc {
    /// Starts `bin` with `argv` (its stdout to nowhere when `quiet`; its log still goes to
    /// stderr).
    pub fn start(role: Role, bin: &'static str, argv: Vec<String>, quiet: bool) -> Result<Self> {
        let child = spawn_child(bin, &argv, quiet)?;
        Ok(Self {
            role,
            bin,
            argv,
            quiet,
            child,
            status: None,
            restarts: 0,
            streak: 0,
            started_ns: nmpc_rt::now_ns(),
            stopped_by: None,
            exit_logged: false,
            ended_by_launcher: false,
            killed: false,
        })
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Its exit status once it has exited (reaps it; never blocks; a stopped process has not
    /// exited).
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.status = Some(s);
            }
        }
        self.status
    }

    /// Sends `sig` if it still runs; true when sent.
    fn signal(&mut self, sig: libc::c_int) -> bool {
        if self.poll().is_some() {
            return false;
        }
        // SAFETY: kill(2) on our own child's pid, not yet reaped (so not reused).
        let rc = unsafe { libc::kill(self.child.id() as libc::pid_t, sig) };
        if rc != 0 {
            warn!(
                process = self.role.name(),
                "kill({}, {}): {}",
                self.child.id(),
                crate::faults::signal_name(sig),
                std::io::Error::last_os_error()
            );
        }
        rc == 0
    }

    fn wait_for(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Some(s) = self.poll() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        self.poll()
    }

    /// SIGTERM, `grace` to exit, then SIGKILL and 5 s more (a process in an uninterruptible
    /// sleep may take that long; after that it is left to the kernel, with a warning).
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        if let Some(s) = self.poll() {
            return Some(s);
        }
        self.ended_by_launcher = true;
        self.signal(libc::SIGCONT);
        self.signal(libc::SIGTERM);
        if let Some(s) = self.wait_for(grace) {
            return Some(s);
        }
        warn!(
            process = self.role.name(),
            "did not stop within {} ms of SIGTERM; killing it",
            grace.as_millis()
        );
        self.signal(libc::SIGKILL);
        let s = self.wait_for(Duration::from_secs(5));
        if s.is_none() {
            error!(
                process = self.role.name(),
                pid = self.pid(),
                "still there 5 s after SIGKILL; leaving it"
            );
        }
        s
    }
}

/// The launcher's own subscription to the run's `Control` topic: how it learns t0 and the
/// period (from the plant's `Start`, kept in the topic's history) and the end of the run (the
/// plant's `Stop` or `Abort`). Dropped before the run's shared memory is removed.
pub struct ControlWatch {
    // Declared before the node: dropped first.
    sub: Subscriber<Control>,
    /// The `faults` topic: every fault ordered by hand, to every process (its history to a
    /// respawned one).
    orders: Option<Publisher<FaultOrder>>,
    /// `<run>/inject`: the hand faults' requests (`launch inject`).
    server: Option<InjectServer>,
    _node: Node<Svc>,
}

/// Creates the launcher's node, its `Control` subscriber and its `faults` publisher, before
/// the children are spawned: the plant publishes on `control` only at the start and at the
/// end, so a subscriber that came after the `Start` would get it (the topic's history) only
/// when the plant next publishes, at the stop, and every planned kill or stop would then be
/// injected at the run's end.
pub fn open_control(run: &RunId) -> Result<ControlWatch, nmpc_msgs::IpcError> {
    let node = nmpc_msgs::create_launcher_node(run, "launcher")?;
    let sub = Subscriber::<Control>::create_for(&node, &run.topics(), Role::Launcher)?;
    // Without these the run goes on; only `launch inject` is refused.
    let orders = Publisher::<FaultOrder>::create(&node, &run.topics())
        .map_err(|e| {
            warn!("cannot publish the run's faults topic ({e}): `launch inject` is refused")
        })
        .ok();
    let server = orders.as_ref().and_then(|_| {
        InjectServer::create(&node, run)
            .map_err(|e| warn!("cannot serve `launch inject` ({e})"))
            .ok()
    });
    Ok(ControlWatch {
        sub,
        orders,
        server,
        _node: node,
    })
}

/// A started process, as the supervision hook sees it.
#[derive(Debug, Clone, Copy)]
pub struct ChildInfo {
    /// Role: plant, observer, controller or monitor.
    pub name: &'static str,
    /// OS process id.
    pub pid: u32,
    /// Still running (not yet reaped).
    pub running: bool,
}

/// What the supervision does for one run.
pub struct Supervisor<'a> {
    /// Indexed by [`Role::index`].
    procs: Vec<Proc>,
    /// The run's plan, and the faults ordered by hand appended to it.
    plan: FaultPlan,
    /// Orders published on `faults` so far.
    orders_sent: u64,
    /// Subscribers of `faults` last seen (a new one is connected, and gets the history).
    order_subscribers: usize,
    /// Ticks of the run (the plant's `Start`).
    n_ticks: u64,
    dir: &'a Path,
    run: &'a RunId,
    log: SupervisorWriter,
    schedule: Agenda,
    start: Option<Start>,
    control: Option<ControlWatch>,
    control_failed: bool,
    /// The plant ended the run (published `Stop`/`Abort`, or exited).
    run_ended: bool,
    /// SIGINT/SIGTERM reached the launcher.
    stop_requested: bool,
    /// Why the run failed whatever the monitor says.
    failure: Option<String>,
    /// Faults to order as hand faults at their start ([`Supervisor::order_later`]), the next
    /// first; and who orders them.
    later: std::collections::VecDeque<FaultConfig>,
    later_by: &'static str,
}

/// Takes a process the launcher is about to kill out of `SCHED_FIFO` and onto the
/// launcher's own CPUs (off the loop's during a realtime run): its exit unmaps and unlocks
/// its memory in the dying thread, at its priority, on its CPU, and on this machine kind that
/// held the plant off for 3 to 6 ms ([`nmpc_rt::leave`]). The kill stands for a crash the
/// process sees coming (a panic leaves the loop's CPU the same way, `nmpc_node::leave_loop_cpu`);
/// a SIGKILL from elsewhere (the OOM killer, `kill -9`) still costs the loop that teardown.
fn leave_loop_cpu_before_kill(p: &mut Proc) {
    if p.poll().is_some() {
        return;
    }
    let moved =
        nmpc_rt::allowed_cpus().and_then(|mine| nmpc_rt::leave_cpus_of(p.pid() as i32, &mine));
    if let Err(e) = moved {
        warn!(
            process = p.role.name(),
            "could not take it off the loop's CPU before the kill: {e}"
        );
    }
}

impl<'a> Supervisor<'a> {
    /// Supervises `procs` (one per role, any order).
    pub fn new(
        mut procs: Vec<Proc>,
        plan: &'a FaultPlan,
        dir: &'a Path,
        run: &'a RunId,
        log: SupervisorWriter,
    ) -> Self {
        procs.sort_by_key(|p| p.role.index());
        debug_assert!(procs.iter().map(|p| p.role).eq(Role::PROCESSES));
        Self {
            procs,
            plan: plan.clone(),
            orders_sent: 0,
            order_subscribers: 0,
            n_ticks: 0,
            dir,
            run,
            log,
            schedule: Agenda::default(),
            start: None,
            control: None,
            control_failed: false,
            run_ended: false,
            stop_requested: false,
            failure: None,
            later: Default::default(),
            later_by: "",
        }
    }

    /// Orders `faults` (in start order) as hand faults, each a little before its start
    /// (hand faults start [`crate::inject::LEAD_S`] after their order at the earliest), on
    /// behalf of `by`. A fault refused then (its target dead or stopped, the run ending) is
    /// logged and dropped: the soak's report lists it as not injected.
    pub fn order_later(&mut self, faults: &[FaultConfig], by: &'static str) {
        self.later = faults.iter().cloned().collect();
        self.later_by = by;
    }

    /// Orders the next of [`Supervisor::order_later`]'s faults once its start is near.
    fn order_due(&mut self) {
        let (Some(next), Some(start)) = (self.later.front(), self.start) else {
            return;
        };
        let h = start.period_ns as f64 * 1e-9;
        let due_tick = (next.start_s / h).round() as u64;
        let now_tick = start.tick_at(nmpc_rt::now_ns()).unwrap_or(0);
        // 20 ms of margin: the supervisor wakes every 10 ms at the latest.
        let margin =
            crate::inject::lead_ticks(start.period_ns) + 20_000_000 / start.period_ns.max(1);
        if now_tick + margin < due_tick {
            return;
        }
        let Some(f) = self.later.pop_front() else {
            return;
        };
        let spec = crate::inject::InjectSpec::of_config(&f);
        let w = self.control.take();
        let r = self.order_spec(
            &spec,
            Some(due_tick),
            self.later_by,
            w.as_ref().and_then(|w| w.orders.as_ref()),
        );
        self.control = w;
        if r.status() != Some(InjectStatus::Accepted) {
            warn!(
                "{}: {} the {} at {:.4} s not injected: {}",
                self.later_by,
                f.kind.name(),
                f.target.name(),
                f.start_s,
                r.text()
            );
        }
    }

    fn proc(&mut self, p: Role) -> &mut Proc {
        &mut self.procs[p.index()]
    }

    /// Why the run failed whatever the monitor says, if it did.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// The processes, for the caller's hook.
    pub fn infos(&mut self) -> Vec<ChildInfo> {
        self.procs
            .iter_mut()
            .map(|p| ChildInfo {
                name: p.role.name(),
                pid: p.pid(),
                running: p.poll().is_none(),
            })
            .collect()
    }

    /// Takes the launcher's `Control` subscriber ([`open_control`]), or notes why there is
    /// none. Without it the launcher cannot time signal faults: a plan with some fails the
    /// run.
    pub fn watch_control(&mut self, made: Result<ControlWatch, nmpc_msgs::IpcError>) {
        match made {
            Ok(w) => {
                info!("launcher: watching the run's control topic");
                self.control = Some(w);
            }
            Err(e) => {
                self.control_failed = true;
                if self.plan.signal_faults().next().is_some() {
                    let why = format!(
                        "cannot subscribe to the run's control topic ({e}): without the plant's t0 the launcher cannot time the plan's kill and stop faults"
                    );
                    error!("{why}; the run goes on without them and fails");
                    self.failure = Some(why);
                } else {
                    warn!("cannot subscribe to the run's control topic ({e}): supervision events will have no tick");
                }
            }
        }
    }

    /// Takes every control message that arrived (never blocks).
    fn poll_control(&mut self) {
        let Some(w) = &self.control else { return };
        let mut msgs = Vec::new();
        if let Err(e) = w.sub.drain(|m| msgs.push(*m)) {
            if !self.control_failed {
                warn!("reading the run's control topic: {e}");
                self.control_failed = true;
            }
        }
        for m in msgs {
            match m.command() {
                Ok(ControlCommand::Start) if self.start.is_none() => {
                    if m.period_ns == 0 {
                        warn!("the plant's Start has period 0: ignored");
                        continue;
                    }
                    let start = Start {
                        t0_ns: m.t0_ns,
                        period_ns: m.period_ns,
                        realtime: m.mode() == Ok(TimingMode::Realtime),
                    };
                    debug!(t0_ns = m.t0_ns, period_ns = m.period_ns, "the run started");
                    self.start = Some(start);
                    self.n_ticks = m.n_ticks;
                    if !self.stop_requested && !self.run_ended {
                        self.schedule.push_injections(&self.plan, &start);
                    }
                }
                Ok(ControlCommand::Stop | ControlCommand::Abort) => {
                    if !self.run_ended {
                        debug!(ticks = m.n_ticks, command = ?m.command(), "the plant ended the run");
                    }
                    self.run_ended = true;
                }
                _ => {}
            }
        }
    }

    fn record(&mut self, process: Role, event: SupervisorEventKind) {
        self.record_at(nmpc_rt::now_ns(), process, event);
    }

    fn record_at(&mut self, t_ns: u64, process: Role, event: SupervisorEventKind) {
        let tick = self.start.and_then(|s| s.tick_at(t_ns));
        self.log.record(&SupervisorEvent {
            t_ns,
            tick,
            process,
            event,
        });
    }

    fn tick_now(&self) -> Option<u64> {
        self.start.and_then(|s| s.tick_at(nmpc_rt::now_ns()))
    }

    /// Supervises until the plant exits; returns its status. `stop_requested` says which
    /// signal (SIGINT, SIGTERM, SIGHUP) reached the launcher, if one did: the stop is logged
    /// (the monitor's report names it), pending faults and respawns are dropped, and the
    /// plant is told to end the run after the current tick.
    pub fn until_plant_ends(
        &mut self,
        stop_requested: &dyn Fn() -> Option<i32>,
        hook: &mut dyn FnMut(&[ChildInfo]),
    ) -> ExitStatus {
        loop {
            self.poll_control();
            self.serve_inject();
            self.order_due();
            if let (Some(sig), false) = (stop_requested(), self.stop_requested) {
                let signal = crate::faults::signal_name(sig).to_string();
                info!("{signal}: ending the run after the current tick");
                self.stop_requested = true;
                self.record(Role::Plant, SupervisorEventKind::StopRequested { signal });
                self.drop_pending("a stop was requested");
                self.continue_all();
                self.proc(Role::Plant).signal(libc::SIGTERM);
                if self.start.is_none() {
                    // No tick ran: a monitor still waiting for the start would wait for its
                    // timeout (the plant's stop may come before the monitor subscribes).
                    self.proc(Role::Monitor).signal(libc::SIGTERM);
                }
            }
            let now = nmpc_rt::now_ns();
            while let Some((at, due)) = self.schedule.pop_due(now) {
                self.execute(at, due);
            }
            if self.proc(Role::Plant).poll().is_some() {
                self.run_ended = true;
            }
            for p in Role::PROCESSES {
                let proc = self.proc(p);
                if proc.poll().is_some() && !proc.exit_logged {
                    self.on_exit(p);
                }
            }
            if let Some(s) = self.proc(Role::Plant).status {
                return s;
            }
            let infos = self.infos();
            hook(&infos);
            // Something is or may become due: wake every 2 ms at least (a killed process's
            // death is to be seen within 2 ms, not 10).
            let busy = !self.schedule.is_empty()
                || self.procs.iter().any(|p| p.killed)
                || (self.start.is_none()
                    && self.control.is_some()
                    && self.plan.signal_faults().next().is_some());
            nmpc_rt::sleep_until_ns(wake_at(nmpc_rt::now_ns(), self.schedule.next_due(), busy));
        }
    }

    /// Answers the pending `launch inject` requests (never blocks), and connects a new
    /// subscriber of `faults` (a respawned process) so that it gets the orders' history.
    fn serve_inject(&mut self) {
        let Some(w) = self.control.take() else { return };
        if let Some(orders) = &w.orders {
            let n = orders.subscriber_count();
            if n != self.order_subscribers {
                self.order_subscribers = n;
                if let Err(e) = orders.connect() {
                    warn!("connecting the faults topic's subscribers: {e}");
                }
            }
        }
        if let Some(server) = &w.server {
            if let Err(e) = server.serve(&mut |req| self.order(req, w.orders.as_ref())) {
                warn!("serving `launch inject`: {e}");
            }
        }
        self.control = Some(w);
    }

    /// One hand fault: validated like a plan's, appended to the plan, published to every
    /// process, scheduled (kill, stop), logged; the answer says its index and start tick or
    /// why not.
    fn order(
        &mut self,
        req: &InjectRequest,
        orders: Option<&Publisher<FaultOrder>>,
    ) -> InjectResponse {
        match crate::inject::spec_of_request(req) {
            Ok(spec) => self.order_spec(&spec, None, "launch inject", orders),
            Err(e) => InjectResponse::new(InjectStatus::Invalid, &e.to_string()),
        }
    }

    /// [`Supervisor::order`] of a fault's `spec`, on behalf of `by`: from tick `at` (when it
    /// is [`crate::inject::LEAD_S`] away or more), else as soon as every process can have its
    /// order.
    fn order_spec(
        &mut self,
        spec: &crate::inject::InjectSpec,
        at: Option<u64>,
        by: &str,
        orders: Option<&Publisher<FaultOrder>>,
    ) -> InjectResponse {
        let now_ns = nmpc_rt::now_ns();
        let refused = |why: String| {
            info!("inject: refused: {why}");
            InjectResponse::new(InjectStatus::Refused, &why)
        };
        let Some(orders) = orders else {
            return refused(
                "the launcher has no faults topic: hand faults cannot reach the processes".into(),
            );
        };
        let Some(start) = self.start else {
            return refused(
                "the run has not started yet (no Start from the plant): try again in a moment"
                    .into(),
            );
        };
        if !start.realtime {
            return refused("hand faults need a realtime run: a lockstep run's ticks do not follow the clock, so no start tick a little in the future can be given".into());
        }
        if self.run_ended || self.stop_requested {
            return refused("the run is ending".into());
        }
        let target = spec.target;
        let p = &mut self.procs[target.index()];
        if p.poll().is_some() || p.killed {
            return refused(format!(
                "the {} is not running (it died; a respawn may be pending: see supervisor.jsonl)",
                target.name()
            ));
        }
        if p.stopped_by.is_some() {
            return refused(format!("the {} is stopped by a stop fault", target.name()));
        }
        let h = start.period_ns as f64 * 1e-9;
        let now_tick = start.tick_at(now_ns).unwrap_or(0);
        let start_tick =
            (now_tick + crate::inject::lead_ticks(start.period_ns)).max(at.unwrap_or(0));
        let config = spec.config(start_tick as f64 * h);
        let duration_s = self.n_ticks as f64 * h;
        let fault = match self.plan.add_hand(&config, by, h, duration_s) {
            Ok(f) => f,
            Err(nmpc_core::faults::HandFaultError::Invalid(e)) => {
                let why = e.to_string();
                info!("inject: invalid: {why}");
                return InjectResponse::new(InjectStatus::Invalid, &why);
            }
            Err(e) => return refused(e.to_string()),
        };
        debug_assert_eq!(fault.source, FaultSource::Hand);
        let i = fault.index;
        if fault.kind == nmpc_core::faults::FaultKind::Kill && target != Role::Plant {
            let r = self.plan.restart.of(target);
            if r.policy == nmpc_core::faults::RestartPolicyKind::Never {
                let default = crate::inject::hand_kill_restart();
                if let Some(slot) = self.plan.restart.of_mut(target) {
                    *slot = default;
                }
                info!(
                    "inject: the {} has no restart policy: a hand kill respawns it (on-crash, backoff {} ms, at most {} restarts)",
                    target.name(),
                    default.backoff_ms,
                    default.max_restarts
                );
            }
        }
        let seq = self.orders_sent;
        if let Err(e) = orders.publish(&FaultOrder::of(&fault, seq, h)) {
            // Kill and stop still go (the launcher does them); an in-process fault would
            // not reach its target: it stays in the plan, and the report shows it injected
            // on no tick.
            error!("inject: publishing fault {i}'s order failed: {e}");
        }
        self.orders_sent += 1;
        if !fault.in_process() {
            self.schedule
                .push(start.due_ns(start_tick), Due::Inject { fault: i });
        }
        self.record_at(
            now_ns,
            target,
            SupervisorEventKind::Ordered {
                fault: i,
                by: FaultSource::Hand.name().into(),
                start_tick,
                config: fault.config(h),
            },
        );
        let text = format!(
            "fault {i}: {} the {} at tick {start_tick} ({:.4} s; now tick {now_tick})",
            fault.kind.name(),
            target.name(),
            start_tick as f64 * h
        );
        info!("inject: {text}");
        let mut r = InjectResponse::new(InjectStatus::Accepted, &text);
        r.index = i as u32;
        r.start_tick = start_tick;
        r.now_tick = now_tick;
        r.start_s = start_tick as f64 * h;
        r
    }

    fn execute(&mut self, at_ns: u64, due: Due) {
        match due {
            Due::Inject { fault } => self.inject(at_ns, fault),
            Due::Continue { fault } => {
                let target = self.plan.faults[fault].target;
                let p = self.proc(target);
                if p.stopped_by == Some(fault) {
                    p.stopped_by = None;
                    let at_signal = nmpc_rt::now_ns();
                    if p.signal(libc::SIGCONT) {
                        self.record_at(at_signal, target, SupervisorEventKind::Continued { fault });
                    }
                }
            }
            Due::Restart { process, attempt } => self.respawn(process, attempt),
        }
    }

    fn inject(&mut self, at_ns: u64, fault: usize) {
        let f = self.plan.faults[fault];
        let (sig, name) = match f.action {
            FaultAction::Kill => (libc::SIGKILL, "SIGKILL"),
            FaultAction::Stop { .. } => (libc::SIGSTOP, "SIGSTOP"),
            _ => return,
        };
        let p = self.proc(f.target);
        if sig == libc::SIGKILL {
            leave_loop_cpu_before_kill(p);
        }
        // The moment of the injection: taken right before the signal (after it, a launcher
        // preempted by the loop's FIFO processes would record it late), after the victim
        // left the loop's CPU (until the signal it still runs its ticks).
        let at_signal = nmpc_rt::now_ns();
        if p.poll().is_some() || !p.signal(sig) {
            warn!(
                "fault[{fault}] ({} the {} at {} s) not injected: the {} is not running",
                f.kind.name(),
                f.target.name(),
                f.start_s,
                f.target.name()
            );
            return;
        }
        let sent = nmpc_rt::now_ns();
        debug!(
            fault,
            late_us = sent.saturating_sub(at_ns) / 1_000,
            "signal fault sent"
        );
        p.killed = f.action == FaultAction::Kill;
        if let FaultAction::Stop { duration_ns } = f.action {
            p.stopped_by = Some(fault);
            self.schedule
                .push(sent.saturating_add(duration_ns), Due::Continue { fault });
        }
        self.record_at(
            at_signal,
            f.target,
            SupervisorEventKind::Injected {
                fault,
                signal: name.into(),
            },
        );
    }

    /// A process exited: log it, then end the run (the plant) or decide on a respawn.
    fn on_exit(&mut self, p: Role) {
        // A Stop the plant published just before this exit decides whether it was expected.
        self.poll_control();
        let ended = self.run_ended || self.stop_requested;
        let proc = self.proc(p);
        proc.exit_logged = true;
        proc.killed = false;
        let Some(status) = proc.status else { return };
        let by_launcher = proc.ended_by_launcher;
        let restarts = proc.restarts;
        let reset_ns = self
            .plan
            .restart
            .of(p)
            .backoff_reset_s
            .map(|s| (s * 1e9) as u64);
        let proc = self.proc(p);
        if reset_ns.is_some_and(|r| nmpc_rt::now_ns().saturating_sub(proc.started_ns) >= r) {
            proc.streak = 0;
        }
        let streak = proc.streak;
        if let Some(fault) = proc.stopped_by.take() {
            self.schedule.remove(|d| *d == Due::Continue { fault });
        }
        let expected = by_launcher || (ends_normally(p, status) && (ended || p == Role::Plant));
        self.record(
            p,
            SupervisorEventKind::Exited {
                status: status_text(status),
                expected,
            },
        );
        if p == Role::Plant {
            if !status.success() {
                let at = self.tick_now().map_or_else(
                    || "before the start".to_string(),
                    |k| format!("at tick {k}"),
                );
                error!(
                    "the plant died ({}) {at}: the run ended",
                    status_text(status)
                );
                if let Decision::NotRestarted(reason) =
                    decide(p, self.plan.restart.of(p), restarts, streak, ended, false)
                {
                    self.record(p, SupervisorEventKind::NotRestarted { reason });
                }
                // So that the others' listeners hear that its publishers are gone.
                self.clean(p);
            }
            return;
        }
        if expected {
            return;
        }
        match decide(
            p,
            self.plan.restart.of(p),
            restarts,
            streak,
            ended,
            status.success(),
        ) {
            Decision::Restart { attempt, delay_ns } => {
                let died = nmpc_rt::now_ns();
                // First, so that the new process's publishers are not refused (each service
                // allows one) by the ports of the dead one.
                self.clean(p);
                info!(
                    "supervisor: {}: restart {attempt} due {:.1} ms after its death",
                    p.name(),
                    delay_ns as f64 * 1e-6
                );
                self.schedule.push(
                    died.saturating_add(delay_ns),
                    Due::Restart {
                        process: p,
                        attempt,
                    },
                );
            }
            Decision::NotRestarted(reason) => {
                self.record(p, SupervisorEventKind::NotRestarted { reason });
            }
        }
    }

    /// Removes the stale resources of the run's dead nodes.
    fn clean(&mut self, p: Role) {
        let t = nmpc_rt::now_ns();
        match nmpc_msgs::cleanup_dead_nodes(self.run) {
            Ok(r) => {
                for (node, why) in &r.failed {
                    warn!(
                        "cannot clean dead node {} ({}): {why}",
                        node.id,
                        node.name.as_deref().unwrap_or("?")
                    );
                }
                let took_ns = nmpc_rt::now_ns().saturating_sub(t);
                self.record(
                    p,
                    SupervisorEventKind::Cleaned {
                        dead_nodes: r.cleaned.len(),
                        took_ns,
                    },
                );
            }
            Err(e) => warn!(
                "cleaning the run's dead nodes: {e} (a restarted process cleans them when it creates its node)"
            ),
        }
    }

    fn respawn(&mut self, p: Role, attempt: u32) {
        if self.run_ended || self.stop_requested {
            self.record(
                p,
                SupervisorEventKind::NotRestarted {
                    reason: "the run ended before its restart was due".into(),
                },
            );
            return;
        }
        // iceoryx2's directories again: one replaced since the start (a link of another
        // user's) would have the new process create its node and service files there.
        if let Err(e) = nmpc_msgs::check_root_dir() {
            error!("not respawning the {}: {e}", p.name());
            self.record(
                p,
                SupervisorEventKind::NotRestarted {
                    reason: format!("not respawned: {e}"),
                },
            );
            return;
        }
        if p == Role::Monitor {
            keep_trajectory(self.dir, attempt);
        }
        self.check_node_id_source(p);
        let proc = self.proc(p);
        let mut argv = proc.argv.clone();
        argv.push("--restarted".into());
        match spawn_child(proc.bin, &argv, proc.quiet) {
            Ok(child) => {
                let pid = child.id();
                proc.child = child;
                proc.status = None;
                proc.exit_logged = false;
                proc.ended_by_launcher = false;
                proc.killed = false;
                proc.restarts = attempt;
                proc.streak += 1;
                proc.started_ns = nmpc_rt::now_ns();
                self.record(p, SupervisorEventKind::Restarted { attempt, pid });
            }
            Err(e) => {
                error!("respawning the {}: {e:#}", p.name());
                self.record(
                    p,
                    SupervisorEventKind::NotRestarted {
                        reason: format!("respawning failed: {e:#}"),
                    },
                );
            }
        }
    }

    /// Before a respawn: the new process needs a node id from the run's node id source; one
    /// that was written over, opened to others or replaced by another user's is replaced
    /// with a fresh private one (and said loudly: nothing of this run does that).
    fn check_node_id_source(&mut self, p: Role) {
        let problem = match nmpc_msgs::inspect_node_id_source(self.run) {
            Ok(nmpc_msgs::NodeIdSourceState::Problem(problem)) => problem,
            Ok(_) => return,
            Err(e) => {
                warn!("checking the run's node id source: {e}");
                return;
            }
        };
        let path = nmpc_msgs::node_id_source_path(self.run)
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        error!(
            "supervisor: the run's node id source {path} is {problem}: tampered with; replacing it with a fresh private one before the {} restarts",
            p.name()
        );
        if let Err(e) = nmpc_msgs::replace_node_id_source(self.run) {
            error!(
                "supervisor: replacing the run's node id source failed: {e}; the {} may not start",
                p.name()
            );
        }
    }

    /// Drops every pending injection and restart (`why` says why); pending SIGCONTs are left
    /// to [`Supervisor::continue_all`].
    fn drop_pending(&mut self, why: &str) {
        for (_, due) in self.schedule.take_all() {
            match due {
                Due::Inject { fault } => {
                    let f = self.plan.faults[fault];
                    warn!(
                        "fault[{fault}] ({} the {} at {} s) not injected: {why} first",
                        f.kind.name(),
                        f.target.name(),
                        f.start_s
                    );
                }
                Due::Restart { process, .. } => self.record(
                    process,
                    SupervisorEventKind::NotRestarted {
                        reason: format!("{why} before its restart was due"),
                    },
                ),
                Due::Continue { .. } => {}
            }
        }
    }

    /// SIGCONTs every process a stop fault stopped and nothing has continued yet (a stopped
    /// process would not act on SIGTERM).
    fn continue_all(&mut self) {
        self.schedule.remove(|d| matches!(d, Due::Continue { .. }));
        for p in Role::PROCESSES {
            let proc = self.proc(p);
            if let Some(fault) = proc.stopped_by.take() {
                if proc.signal(libc::SIGCONT) {
                    self.record(p, SupervisorEventKind::Continued { fault });
                }
            }
        }
    }

    /// Logs the exits of the end of the run.
    fn poll_end(&mut self) {
        for p in Role::PROCESSES {
            let proc = self.proc(p);
            if proc.poll().is_some() && !proc.exit_logged {
                self.on_exit(p);
            }
        }
    }

    /// The end of the run, after the plant exited with `plant`: pending faults and restarts
    /// are dropped, stopped processes continued, the monitor gets time to finish (120 s after
    /// a clean plant, 2 s after a dead one, then SIGTERM), observer and controller are
    /// stopped. Returns the monitor's status (None: it could not be reaped).
    pub fn finish(&mut self, plant: ExitStatus) -> Option<ExitStatus> {
        self.run_ended = true;
        self.poll_control();
        self.drop_pending("the run ended");
        self.continue_all();
        let grace = Duration::from_secs(if plant.success() { 120 } else { 2 });
        let until = Instant::now() + grace;
        loop {
            self.poll_end();
            if self.proc(Role::Monitor).status.is_some() || Instant::now() >= until {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if self.proc(Role::Monitor).status.is_none() {
            if plant.success() {
                warn!(
                    "the monitor has not finished {} s after the plant: telling it to (SIGTERM)",
                    grace.as_secs()
                );
            } else {
                info!(
                    "the plant sent no stop: telling the monitor to finish (SIGTERM, after {} s)",
                    grace.as_secs()
                );
            }
            self.proc(Role::Monitor).stop(Duration::from_secs(60));
        }
        for p in [Role::Controller, Role::Observer] {
            self.proc(p).stop(Duration::from_secs(2));
        }
        self.poll_end();
        self.proc(Role::Monitor).status
    }

    /// Releases the launcher's iceoryx2 node (before the run's shared memory is removed).
    pub fn release_ipc(&mut self) {
        self.control = None;
    }
}

/// True when `status` is a normal end of `p`'s run: exit status 0, or for the monitor 0, 1
/// or 4 (its verdict: bounds held, not held, not completely checked). Before the run ends,
/// a normal end is still unexpected.
pub fn ends_normally(p: Role, status: ExitStatus) -> bool {
    matches!(
        (p, status.code()),
        (Role::Monitor, Some(0 | 1 | 4)) | (_, Some(0))
    )
}

/// The monitor's trajectory file (`nmpc_node::outputs::Trajectory`).
const TRAJECTORY: &str = "trajectory.csv";

/// Before a restarted monitor writes its `trajectory.csv`, the dead one's (still under its
/// temporary name, `trajectory.csv.partial`: it never finished) is kept as
/// `trajectory.before-restart-<attempt>.csv`.
fn keep_trajectory(dir: &Path, attempt: u32) {
    let partial = nmpc_node::outputs::partial_of(&dir.join(TRAJECTORY));
    let from = if partial.exists() {
        partial
    } else {
        dir.join(TRAJECTORY)
    };
    let to = dir.join(restart_trajectory_name(attempt));
    match std::fs::rename(&from, &to) {
        Ok(()) => info!("kept {} as {}", from.display(), to.display()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => warn!(
            "cannot rename {} to {}: {e}; the restarted monitor overwrites it",
            from.display(),
            to.display()
        ),
    }
}

/// `trajectory.before-restart-<attempt>.csv`.
pub fn restart_trajectory_name(attempt: u32) -> String {
    format!("trajectory.before-restart-{attempt}.csv")
}

/// Removes the `trajectory.before-restart-*.csv` an earlier run left in `dir` (so that they
/// are not taken for this run's).
pub fn remove_stale_restart_files(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with("trajectory.before-restart-") && name.ends_with(".csv") {
            if let Err(err) = std::fs::remove_file(e.path()) {
                warn!("cannot remove {}: {err}", e.path().display());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::process::ExitStatusExt;

    #[test]
    fn a_monitor_verdict_is_a_normal_end_a_signal_never() {
        let code = |c: i32| ExitStatus::from_raw(c << 8);
        let sig = ExitStatus::from_raw;
        assert!(ends_normally(Role::Monitor, code(1)));
        assert!(ends_normally(Role::Monitor, code(0)));
        assert!(ends_normally(Role::Monitor, code(4)));
        assert!(!ends_normally(Role::Monitor, code(3)));
        assert!(!ends_normally(Role::Monitor, code(2)));
        assert!(!ends_normally(Role::Controller, code(1)));
        assert!(ends_normally(Role::Observer, code(0)));
        assert!(!ends_normally(Role::Plant, sig(libc::SIGKILL)));
        assert!(!ends_normally(Role::Monitor, sig(libc::SIGTERM)));
    }

    #[test]
    fn stale_restart_trajectories_are_removed_and_nothing_else() {
        let dir = std::env::temp_dir().join(format!("launch-stale-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for name in [
            "trajectory.csv",
            "trajectory.before-restart-1.csv",
            "trajectory.before-restart-2.csv",
            "report.json",
        ] {
            std::fs::write(dir.join(name), "x").unwrap();
        }
        remove_stale_restart_files(&dir);
        let mut left: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, ["report.json", "trajectory.csv"]);
        keep_trajectory(&dir, 1);
        assert!(dir.join(restart_trajectory_name(1)).exists());
        assert!(!dir.join("trajectory.csv").exists());
        // Nothing to keep: nothing happens.
        keep_trajectory(&dir, 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
