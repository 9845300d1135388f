//! `launch inject [RUN] kill|stop|delay|drop|corrupt TARGET [options]`: a fault ordered by
//! hand into a live run, through the same paths as a planned one.
//!
//! The client ([`request`], also for `launch top`'s keys) checks the fault's shape with the
//! plan's own validation ([`FaultPlan::validate_fault`]), then asks the run's launcher over
//! the request-response service `<run>/inject` ([`nmpc_msgs::InjectClient`]). The launcher is
//! the only one that acts (`supervise.rs`, `Supervisor::order`): it validates the fault against
//! the run (inside it, no overlap, the target running), appends it to its plan with a start
//! [`LEAD_S`] in the future, publishes it on the `faults` topic (every process has it before
//! it starts), schedules a kill or a stop like a planned one, logs it (`Ordered`, by hand) and
//! answers with its index and start tick.

use std::os::unix::fs::MetadataExt;
use std::process::ExitCode;
use std::time::Duration;

use nmpc_core::faults::{
    CorruptValue, DelayMode, FaultConfig, FaultKind, FaultPlan, RestartConfig, RestartPolicyKind,
};
use nmpc_core::Role;
use nmpc_core::ScenarioError;
use nmpc_msgs::faultorder::{kind_code, kind_of};
use nmpc_msgs::{InjectClient, InjectRequest, InjectStatus, RunId};
use serde::Serialize;

use crate::runs::Found;

/// How far in the future a hand fault starts: 50 ms, so that every process has its order
/// (they look every 100 ticks, 10 ms) before its first tick.
pub const LEAD_S: f64 = 0.05;

/// [`LEAD_S`] in ticks of a period of `period_ns`.
pub fn lead_ticks(period_ns: u64) -> u64 {
    ((LEAD_S * 1e9) as u64).div_ceil(period_ns.max(1))
}

/// How long the client waits for the launcher's answer.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(3);

/// The restart policy a hand kill gives a process whose plan has none (`never`, the
/// default): respawned after the default backoff (10 ms, doubled for each further respawn),
/// at most 3 times, so that a kill by hand shows a recovery. The plant is never restarted.
pub fn hand_kill_restart() -> RestartConfig {
    RestartConfig {
        policy: RestartPolicyKind::OnCrash,
        ..RestartConfig::default()
    }
}

/// A fault to order: a plan's `[[fault]]` without its start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InjectSpec {
    /// What.
    pub kind: FaultKind,
    /// To whom.
    pub target: Role,
    /// Delay, drop, corrupt: ticks.
    pub ticks: Option<u64>,
    /// Stop: s.
    pub duration_s: Option<f64>,
    /// Delay: us per tick.
    pub extra_us: Option<f64>,
    /// Delay: sleep or spin.
    pub mode: Option<DelayMode>,
    /// Corrupt: the value.
    pub value: Option<CorruptValue>,
}

impl InjectSpec {
    /// A fault of `kind` to `target` with no option.
    pub fn new(kind: FaultKind, target: Role) -> Self {
        Self {
            kind,
            target,
            ticks: None,
            duration_s: None,
            extra_us: None,
            mode: None,
            value: None,
        }
    }

    /// The plan entry, starting at `start_s`.
    pub fn config(&self, start_s: f64) -> FaultConfig {
        FaultConfig {
            kind: self.kind,
            target: self.target,
            start_s,
            duration_s: self.duration_s,
            ticks: self.ticks,
            extra_us: self.extra_us,
            mode: self.mode,
            value: self.value,
        }
    }

    /// The fault of a plan's entry, without its start.
    pub fn of_config(f: &FaultConfig) -> Self {
        Self {
            kind: f.kind,
            target: f.target,
            ticks: f.ticks,
            duration_s: f.duration_s,
            extra_us: f.extra_us,
            mode: f.mode,
            value: f.value,
        }
    }

    /// The request message.
    pub fn request(&self) -> InjectRequest {
        InjectRequest {
            abi_version: nmpc_msgs::ABI_VERSION,
            kind: kind_code(self.kind),
            target: self.target.index() as u32,
            has_ticks: self.ticks.is_some().into(),
            ticks: self.ticks.unwrap_or(0),
            has_duration: self.duration_s.is_some().into(),
            duration_s: self.duration_s.unwrap_or(0.0),
            has_extra: self.extra_us.is_some().into(),
            extra_us: self.extra_us.unwrap_or(0.0),
            has_mode: self.mode.is_some().into(),
            mode: match self.mode {
                Some(DelayMode::Spin) => 1,
                _ => 0,
            },
            has_value: self.value.is_some().into(),
            value: match self.value {
                Some(CorruptValue::Inf) => 1,
                Some(CorruptValue::OutOfRange) => 2,
                _ => 0,
            },
        }
    }

    /// Checks the fault's shape (which options apply, their ranges) with the plan's own
    /// validation, before any run is asked; the error names the option and the value.
    pub fn validate(&self) -> Result<(), InjectError> {
        FaultPlan::validate_fault(&self.config(0.0), "fault", "launch inject", 1e-4, f64::MAX)
            .map(|_| ())
            .map_err(InjectError::from_plan)
    }
}

/// The spec a request carries (the launcher's side); codes out of range are refused.
pub fn spec_of_request(r: &InjectRequest) -> Result<InjectSpec, InjectError> {
    let bad = |option: &'static str, value: u32| InjectError::Invalid {
        option: option.into(),
        value: value.to_string(),
        reason: "not a valid code in the request".into(),
    };
    if r.abi_version != nmpc_msgs::ABI_VERSION {
        return Err(InjectError::Invalid {
            option: "abi_version".into(),
            value: r.abi_version.to_string(),
            reason: format!("this launcher speaks ABI v{}", nmpc_msgs::ABI_VERSION),
        });
    }
    let kind = kind_of(r.kind).ok_or(bad("KIND", r.kind))?;
    let target = *Role::PROCESSES
        .get(r.target as usize)
        .ok_or(bad("TARGET", r.target))?;
    Ok(InjectSpec {
        kind,
        target,
        ticks: (r.has_ticks != 0).then_some(r.ticks),
        duration_s: (r.has_duration != 0).then_some(r.duration_s),
        extra_us: (r.has_extra != 0).then_some(r.extra_us),
        mode: match (r.has_mode, r.mode) {
            (0, _) => None,
            (_, 0) => Some(DelayMode::Sleep),
            (_, 1) => Some(DelayMode::Spin),
            (_, m) => return Err(bad("--mode", m)),
        },
        value: match (r.has_value, r.value) {
            (0, _) => None,
            (_, 0) => Some(CorruptValue::Nan),
            (_, 1) => Some(CorruptValue::Inf),
            (_, 2) => Some(CorruptValue::OutOfRange),
            (_, v) => return Err(bad("--value", v)),
        },
    })
}

/// The command-line option of a plan key.
fn option_of(key: &str) -> &'static str {
    match key.rsplit('.').next().unwrap_or(key) {
        "ticks" => "--ticks",
        "duration_s" => "--duration-ms",
        "extra_us" => "--delay-us",
        "mode" => "--mode",
        "value" => "--value",
        "target" => "TARGET",
        "kind" => "KIND",
        _ => "the fault",
    }
}

/// The launcher's acknowledgement of a hand fault.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Ack {
    /// The run.
    pub run_id: String,
    /// The fault's index in the run's plan (the report's `faults[].index`).
    pub index: u32,
    /// kill, stop, delay, drop, corrupt.
    pub kind: &'static str,
    /// The target.
    pub target: &'static str,
    /// Its first tick.
    pub start_tick: u64,
    /// The same, s of sample time.
    pub start_s: f64,
    /// The tick due when the launcher took it.
    pub now_tick: u64,
    /// The launcher's words.
    pub message: String,
}

/// Why a hand fault was not ordered.
#[derive(Debug, thiserror::Error)]
pub enum InjectError {
    /// Bad input (the client's check or the launcher's): names the option and the value.
    #[error("{option} = {value}: {reason}")]
    Invalid {
        /// The option (or `KIND`, `TARGET`).
        option: String,
        /// Its value.
        value: String,
        /// Why.
        reason: String,
    },
    /// The launcher refused it (the run has not started, is lockstep, the target is not
    /// running, an overlap, too many hand faults).
    #[error("the run's launcher refused it: {0}")]
    Refused(String),
    /// The run is not found or not live on this machine.
    #[error("{0}")]
    NotLive(String),
    /// The run is another user's: its files are private to that user, this one cannot open
    /// them (permission).
    #[error("{0}")]
    NotPermitted(String),
    /// The request could not be made (shared memory, the service).
    #[error("asking the run's launcher: {0}")]
    Ipc(#[from] nmpc_msgs::IpcError),
    /// The launcher did not answer in time.
    #[error("the run's launcher did not answer within {} s (is it alive?)", ANSWER_TIMEOUT.as_secs())]
    NoAnswer,
}

impl InjectError {
    fn from_plan(e: ScenarioError) -> Self {
        match e {
            ScenarioError::Invalid {
                key, value, reason, ..
            } => {
                let option = option_of(&key);
                let value = match (option, value.parse::<f64>()) {
                    ("--duration-ms", Ok(s)) => format!("{}", s * 1e3),
                    _ => value,
                };
                // The plan's words name its keys; say the options instead.
                let reason = reason
                    .replace("kind = ", "KIND ")
                    .replace("duration_s", "--duration-ms")
                    .replace("extra_us", "--delay-us")
                    .replace("in (0, 3600)", "in (0, 3600000) ms")
                    .replace("a number of seconds", "a duration");
                InjectError::Invalid {
                    option: option.into(),
                    value,
                    reason,
                }
            }
            other => InjectError::Invalid {
                option: "the fault".into(),
                value: String::new(),
                reason: other.to_string(),
            },
        }
    }

    /// The exit code (`nmpc_core::exit`): 2 bad input, a refusal or no live run; 3 the
    /// request itself failed.
    pub fn exit_code(&self) -> u8 {
        match self {
            InjectError::Invalid { .. }
            | InjectError::Refused(_)
            | InjectError::NotLive(_)
            | InjectError::NotPermitted(_) => nmpc_node::EXIT_USAGE,
            InjectError::Ipc(_) | InjectError::NoAnswer => nmpc_node::EXIT_IO,
        }
    }
}

/// Orders `spec` into the run `found` (a live run of this machine): checks it, asks the
/// launcher, returns its acknowledgement. Blocks at most [`ANSWER_TIMEOUT`].
pub fn request(found: &Found, spec: &InjectSpec) -> Result<Ack, InjectError> {
    spec.validate()?;
    let run = &found.run;
    if let Some(e) = another_users(run) {
        return Err(e);
    }
    if found.card.is_none() || nmpc_msgs::launcher_lock_held(run)? != Some(true) {
        return Err(InjectError::NotLive(format!(
            "run {run} is not live on this machine (no launcher holds its lock)"
        )));
    }
    let node = nmpc_msgs::create_node(run, "inject")?;
    let client = InjectClient::create(&node, run)?;
    // A launcher that just started makes its server right after its processes.
    let end = std::time::Instant::now() + ANSWER_TIMEOUT;
    while client.server_count() == 0 && std::time::Instant::now() < end {
        std::thread::sleep(Duration::from_millis(10));
    }
    if client.server_count() == 0 {
        return Err(InjectError::NotLive(format!(
            "run {run}'s launcher serves no hand faults (an older launch, or it could not set up its service)"
        )));
    }
    let answer = client
        .request(&spec.request(), ANSWER_TIMEOUT)?
        .ok_or(InjectError::NoAnswer)?;
    let message = answer.text();
    match answer.status() {
        Some(InjectStatus::Accepted) => Ok(Ack {
            run_id: run.as_str().into(),
            index: answer.index,
            kind: spec.kind.name(),
            target: spec.target.name(),
            start_tick: answer.start_tick,
            start_s: answer.start_s,
            now_tick: answer.now_tick,
            message,
        }),
        Some(InjectStatus::Invalid) => Err(InjectError::Invalid {
            option: "the fault".into(),
            value: format!("{} {}", spec.kind.name(), spec.target.name()),
            reason: message,
        }),
        _ => Err(InjectError::Refused(message)),
    }
}

/// When `run`'s launcher lock or card is another user's: the error that says this user
/// cannot open the run (its files are 0600, its owner's), rather than that it is not live
/// (this user cannot tell: the lock cannot be opened to see whether it is held).
fn another_users(run: &RunId) -> Option<InjectError> {
    let me = nmpc_fs::euid();
    [
        nmpc_msgs::trust::launcher_lock_path(run),
        crate::runs::card_path(run),
    ]
    .into_iter()
    .find_map(|path| {
        let uid = std::fs::symlink_metadata(&path).ok()?.uid();
        (uid != me).then(|| {
            InjectError::NotPermitted(format!(
                "run {run} belongs to {}: this user cannot open it (permission denied on {}; a run's files are private to the user who started it: inject as that user)",
                nmpc_fs::describe_uid(uid),
                path.display()
            ))
        })
    })
}

/// `launch inject`'s arguments.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Examples:
  launch inject kill controller                      # the one live run
  launch inject inj01 stop observer --duration-ms 50 # run inj01
  launch inject runs/x delay controller --ticks 200 --delay-us 150 --mode spin
  launch inject corrupt plant --ticks 5 --value inf

The fault starts 50 ms after the launcher takes it (so that every process has it), goes
through the same paths as a planned one and appears in the report's `faults` with
\"source\": \"hand\". A hand kill of a process with no restart policy respawns it
(on-crash, 10 ms backoff, 3 restarts).

Exit codes: 0 ordered; 2 bad input (also a run directory whose config/iceoryx2.toml is no
run's), no such live run, a run of another user (its files cannot be opened), or refused by
the launcher (not started, lockstep, target not running, overlaps another fault, 1024 hand
faults already);
3 the launcher could not be asked or did not answer.")]
pub struct InjectArgs {
    /// `[RUN] KIND TARGET`: RUN a run id or output directory (optional when one run is
    /// live), KIND kill|stop|delay|drop|corrupt, TARGET plant|observer|controller|monitor.
    #[arg(num_args = 2..=3, required = true, value_name = "[RUN] KIND TARGET")]
    pub words: Vec<String>,
    /// delay, drop, corrupt: for how many ticks.
    #[arg(long)]
    pub ticks: Option<u64>,
    /// stop: how long the target stays stopped, ms.
    #[arg(long, value_name = "MS")]
    pub duration_ms: Option<f64>,
    /// delay: the extra time per tick, us.
    #[arg(long, value_name = "US")]
    pub delay_us: Option<f64>,
    /// delay: sleep (default) or spin.
    #[arg(long, value_name = "sleep|spin")]
    pub mode: Option<String>,
    /// corrupt: nan (default), inf or out-of-range.
    #[arg(long, value_name = "nan|inf|out-of-range")]
    pub value: Option<String>,
    /// Print the acknowledgement as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Parses `launch inject`'s arguments into the run's name and the spec.
pub fn parse(args: &InjectArgs) -> Result<(Option<String>, InjectSpec), InjectError> {
    let (run, kind, target) = match args.words.as_slice() {
        [k, t] => (None, k, t),
        [r, k, t] => (Some(r.clone()), k, t),
        _ => {
            return Err(InjectError::Invalid {
                option: "[RUN] KIND TARGET".into(),
                value: args.words.join(" "),
                reason: "give a kind and a target, and a run first when several are live".into(),
            })
        }
    };
    let invalid = |option: &str, value: &str, reason: &str| InjectError::Invalid {
        option: option.into(),
        value: value.into(),
        reason: reason.into(),
    };
    let kind = match kind.as_str() {
        "kill" => FaultKind::Kill,
        "stop" => FaultKind::Stop,
        "delay" => FaultKind::Delay,
        "drop" => FaultKind::Drop,
        "corrupt" => FaultKind::Corrupt,
        k => {
            return Err(invalid(
                "KIND",
                k,
                "must be kill, stop, delay, drop or corrupt",
            ))
        }
    };
    let target = Role::from_name(target)
        .filter(|r| r.is_process())
        .ok_or_else(|| {
            invalid(
                "TARGET",
                target,
                "must be plant, observer, controller or monitor",
            )
        })?;
    let mut spec = InjectSpec::new(kind, target);
    spec.ticks = args.ticks;
    spec.duration_s = args.duration_ms.map(|ms| ms * 1e-3);
    spec.extra_us = args.delay_us;
    spec.mode = match args.mode.as_deref() {
        None => None,
        Some("sleep") => Some(DelayMode::Sleep),
        Some("spin") => Some(DelayMode::Spin),
        Some(m) => return Err(invalid("--mode", m, "must be sleep or spin")),
    };
    spec.value = match args.value.as_deref() {
        None => None,
        Some("nan") => Some(CorruptValue::Nan),
        Some("inf") => Some(CorruptValue::Inf),
        Some("out-of-range") => Some(CorruptValue::OutOfRange),
        Some(v) => return Err(invalid("--value", v, "must be nan, inf or out-of-range")),
    };
    spec.validate()?;
    Ok((run, spec))
}

/// `launch inject`.
pub fn run(args: &InjectArgs) -> ExitCode {
    let fail = |e: InjectError| {
        eprintln!("error: launch inject: {e}");
        ExitCode::from(e.exit_code())
    };
    let (run, spec) = match parse(args) {
        Ok(x) => x,
        Err(e) => return fail(e),
    };
    let found = match crate::runs::resolve(run.as_deref()) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: launch inject: {e}");
            return ExitCode::from(e.exit_code());
        }
    };
    match request(&found, &spec) {
        Ok(ack) => {
            if args.json {
                nmpc_node::outln!("{}", serde_json::to_string(&ack).unwrap_or_default());
            } else {
                nmpc_node::outln!("run {}: {}", ack.run_id, ack.message);
            }
            ExitCode::SUCCESS
        }
        Err(e) => fail(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(words: &[&str]) -> InjectArgs {
        InjectArgs {
            words: words.iter().map(|s| s.to_string()).collect(),
            ticks: None,
            duration_ms: None,
            delay_us: None,
            mode: None,
            value: None,
            json: false,
        }
    }

    fn invalid(e: InjectError) -> (String, String, String) {
        match e {
            InjectError::Invalid {
                option,
                value,
                reason,
            } => (option, value, reason),
            e => panic!("not Invalid: {e}"),
        }
    }

    #[test]
    fn the_words_give_the_run_kind_and_target() {
        let (run, spec) = parse(&args(&["kill", "controller"])).unwrap();
        assert_eq!(run, None);
        assert_eq!(spec, InjectSpec::new(FaultKind::Kill, Role::Controller));
        let mut a = args(&["inj07", "delay", "observer"]);
        a.ticks = Some(20);
        a.delay_us = Some(150.0);
        a.mode = Some("spin".into());
        let (run, spec) = parse(&a).unwrap();
        assert_eq!(run.as_deref(), Some("inj07"));
        assert_eq!(spec.extra_us, Some(150.0));
        assert_eq!(spec.mode, Some(DelayMode::Spin));
        let mut a = args(&["stop", "plant"]);
        a.duration_ms = Some(50.0);
        assert_eq!(parse(&a).unwrap().1.duration_s, Some(0.05));
    }

    #[test]
    fn bad_input_names_the_option_and_the_value() {
        let (o, v, _) = invalid(parse(&args(&["explode", "plant"])).unwrap_err());
        assert_eq!((o.as_str(), v.as_str()), ("KIND", "explode"));
        let (o, v, _) = invalid(parse(&args(&["kill", "arm"])).unwrap_err());
        assert_eq!((o.as_str(), v.as_str()), ("TARGET", "arm"));
        // The launcher is a role of the run but no target of a fault.
        let (o, v, _) = invalid(parse(&args(&["kill", "launcher"])).unwrap_err());
        assert_eq!((o.as_str(), v.as_str()), ("TARGET", "launcher"));
        // The plan's own validation, in the options' words.
        let (o, v, r) = invalid(parse(&args(&["delay", "controller"])).unwrap_err());
        assert_eq!(o, "--delay-us", "{r}");
        assert_eq!(v, "(missing)");
        let mut a = args(&["delay", "controller"]);
        a.delay_us = Some(100.0);
        let (o, _, r) = invalid(parse(&a).unwrap_err());
        assert_eq!(o, "--ticks", "{r}");
        a.ticks = Some(0);
        let (o, v, _) = invalid(parse(&a).unwrap_err());
        assert_eq!((o.as_str(), v.as_str()), ("--ticks", "0"));
        let mut a = args(&["stop", "observer"]);
        a.duration_ms = Some(-5.0);
        let (o, v, r) = invalid(parse(&a).unwrap_err());
        assert_eq!((o.as_str(), v.as_str()), ("--duration-ms", "-5"), "{r}");
        assert!(r.contains("ms"), "{r}");
        let mut a = args(&["kill", "controller"]);
        a.ticks = Some(5);
        let (o, _, r) = invalid(parse(&a).unwrap_err());
        assert_eq!(o, "--ticks");
        assert!(r.contains("applies only to"), "{r}");
        let (o, _, r) = invalid(parse(&args(&["drop", "monitor"])).unwrap_err());
        assert_eq!(o, "TARGET", "{r}");
        let mut a = args(&["corrupt", "plant"]);
        a.ticks = Some(5);
        a.value = Some("zero".into());
        let (o, v, _) = invalid(parse(&a).unwrap_err());
        assert_eq!((o.as_str(), v.as_str()), ("--value", "zero"));
        assert_eq!(
            InjectError::Invalid {
                option: String::new(),
                value: String::new(),
                reason: String::new()
            }
            .exit_code(),
            2
        );
        assert_eq!(InjectError::NoAnswer.exit_code(), 3);
    }

    #[test]
    fn a_request_round_trips_to_the_same_spec() {
        let mut spec = InjectSpec::new(FaultKind::Corrupt, Role::Plant);
        spec.ticks = Some(5);
        spec.value = Some(CorruptValue::OutOfRange);
        assert_eq!(spec_of_request(&spec.request()).unwrap(), spec);
        let mut spec = InjectSpec::new(FaultKind::Delay, Role::Observer);
        spec.ticks = Some(9);
        spec.extra_us = Some(12.5);
        spec.mode = Some(DelayMode::Spin);
        assert_eq!(spec_of_request(&spec.request()).unwrap(), spec);
        let mut bad = spec.request();
        bad.target = 7;
        assert!(spec_of_request(&bad).is_err());
    }

    #[test]
    fn the_lead_is_50_ms_of_ticks() {
        assert_eq!(lead_ticks(100_000), 500);
        assert_eq!(lead_ticks(1_000_000), 50);
    }
}
