//! Fault plans and the loop's safety settings, as typed TOML (`deny_unknown_fields`, units in
//! the key names), validated once at load.
//!
//! A fault plan is a list of `[[fault]]` entries (a start time, a target process and what to
//! do to it) and a `[restart]` table (what the launcher does when a process dies). It comes
//! from a file (`launch run --faults FILE`) or from the scenario's own `[[fault]]` and
//! `[restart]` tables; a file replaces the scenario's plan as a whole.
//!
//! Who injects what:
//! - `kill` (SIGKILL) and `stop` (SIGSTOP, then SIGCONT after `duration_s`): the launcher, at
//!   `t0 + start_s` on CLOCK_MONOTONIC (t0 from the plant's `Control::start`).
//! - `delay`, `drop`, `corrupt`: the target process itself, from tick `round(start_s / h)` for
//!   `ticks` ticks ([`TickFaults`], looked up by tick in the loop without allocating), so the
//!   injection is exact in ticks and the same in realtime and lockstep runs.
//!
//! Also here: the launcher's supervision log ([`SupervisorEvent`], one JSON object per line)
//! and the report's per-fault entry ([`FaultOutcome`]). The loop's safety settings (the
//! scenario's `[safety]` table) are in [`crate::safety`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::input::{read_input_file, ScenarioError};
use crate::role::Role;

/// A soak's hand fault is analysed over its own window: from this long before its start ...
pub const SOAK_PRE_S: f64 = 0.5;
/// ... to this long after its end (a restart and the confirmation of the recovery fit).
pub const SOAK_POST_S: f64 = 5.0;

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultKind {
    /// SIGKILL at `start_s`.
    Kill,
    /// SIGSTOP at `start_s`, SIGCONT `duration_s` later.
    Stop,
    /// The target's stage takes `extra_us` longer (sleep or spin) for `ticks` ticks.
    Delay,
    /// The target publishes nothing for `ticks` ticks.
    Drop,
    /// The target publishes a NaN, an infinity or an out-of-range value for `ticks` ticks.
    Corrupt,
}

impl FaultKind {
    /// The name used in files and reports.
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::Kill => "kill",
            FaultKind::Stop => "stop",
            FaultKind::Delay => "delay",
            FaultKind::Drop => "drop",
            FaultKind::Corrupt => "corrupt",
        }
    }
}

impl core::fmt::Display for FaultKind {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a delay burns its extra time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DelayMode {
    /// `clock_nanosleep` (the CPU is free for others meanwhile).
    #[default]
    Sleep,
    /// Busy-wait (the CPU is taken: what a slow computation does).
    Spin,
}

/// What a corrupt fault writes into the target's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CorruptValue {
    /// `NaN` in joint 0.
    #[default]
    Nan,
    /// `+inf` in joint 0.
    Inf,
    /// `1e12` in joint 0: finite, far beyond any limit.
    OutOfRange,
}

impl CorruptValue {
    /// The value written.
    pub fn value(self) -> f64 {
        match self {
            CorruptValue::Nan => f64::NAN,
            CorruptValue::Inf => f64::INFINITY,
            CorruptValue::OutOfRange => 1e12,
        }
    }
}

/// One `[[fault]]` entry as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultConfig {
    /// What to do.
    pub kind: FaultKind,
    /// To whom.
    pub target: Role,
    /// When, s of sample time (t_k = k h).
    pub start_s: f64,
    /// `stop`: how long the target stays stopped, s.
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// `delay`, `drop`, `corrupt`: for how many ticks.
    #[serde(default)]
    pub ticks: Option<u64>,
    /// `delay`: the extra time per tick, us.
    #[serde(default)]
    pub extra_us: Option<f64>,
    /// `delay`: sleep (default) or spin.
    #[serde(default)]
    pub mode: Option<DelayMode>,
    /// `corrupt`: nan (default), inf or out-of-range.
    #[serde(default)]
    pub value: Option<CorruptValue>,
}

/// Whether the launcher respawns a process that died.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicyKind {
    /// A dead process stays dead (the run goes on without it, or ends if it was the plant).
    #[default]
    Never,
    /// Respawn it after `backoff_ms`, at most `max_restarts` times.
    OnCrash,
}

/// One process's restart policy as written (`[restart.controller]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestartConfig {
    /// never (default) or on-crash.
    #[serde(default)]
    pub policy: RestartPolicyKind,
    /// Wait before the first respawn, ms; doubled for each further one.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Respawns allowed over the run.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// A process that ran this long since its last respawn starts its backoff over at
    /// `backoff_ms` when it dies again (the doubling is for a process that keeps dying at
    /// once, not for one killed now and then over hours). Unset: the doubling counts every
    /// respawn of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backoff_reset_s: Option<f64>,
}

const fn default_backoff_ms() -> u64 {
    10
}

const fn default_max_restarts() -> u32 {
    3
}

impl RestartConfig {
    /// Never restarted (the default policy; the launcher's own, which nobody restarts).
    pub const NEVER: RestartConfig = RestartConfig {
        policy: RestartPolicyKind::Never,
        backoff_ms: default_backoff_ms(),
        max_restarts: default_max_restarts(),
        backoff_reset_s: None,
    };
}

impl Default for RestartConfig {
    fn default() -> Self {
        Self::NEVER
    }
}

/// The `[restart]` table as written.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestartTable {
    /// The plant: only `never` (a killed plant takes the true arm's state with it).
    #[serde(default)]
    pub plant: RestartConfig,
    /// The observer.
    #[serde(default)]
    pub observer: RestartConfig,
    /// The controller.
    #[serde(default)]
    pub controller: RestartConfig,
    /// The monitor.
    #[serde(default)]
    pub monitor: RestartConfig,
}

impl RestartTable {
    /// The policy of `p`.
    pub fn of(&self, p: Role) -> &RestartConfig {
        match p {
            Role::Plant => &self.plant,
            Role::Observer => &self.observer,
            Role::Controller => &self.controller,
            Role::Monitor => &self.monitor,
            Role::Launcher => &RestartConfig::NEVER,
        }
    }

    /// The policy of `p` to change (`None` for the launcher, which nobody restarts).
    pub fn of_mut(&mut self, p: Role) -> Option<&mut RestartConfig> {
        match p {
            Role::Plant => Some(&mut self.plant),
            Role::Observer => Some(&mut self.observer),
            Role::Controller => Some(&mut self.controller),
            Role::Monitor => Some(&mut self.monitor),
            Role::Launcher => None,
        }
    }
}

/// A fault plan file as written.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultPlanFile {
    /// Name used in reports (default: the file's stem).
    #[serde(default)]
    pub name: Option<String>,
    /// One line on what the plan shows.
    #[serde(default)]
    pub description: String,
    /// The faults, in any order.
    #[serde(default)]
    pub fault: Vec<FaultConfig>,
    /// Restart policies.
    #[serde(default)]
    pub restart: RestartTable,
}

/// What a validated fault does, with its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultAction {
    /// SIGKILL.
    Kill,
    /// SIGSTOP for this long, ns, then SIGCONT.
    Stop {
        /// How long, ns.
        duration_ns: u64,
    },
    /// Extra time per tick.
    Delay {
        /// Extra ns per tick.
        extra_ns: u64,
        /// Sleep or spin.
        mode: DelayMode,
        /// Ticks.
        ticks: u64,
    },
    /// No output.
    Drop {
        /// Ticks.
        ticks: u64,
    },
    /// A bad value in the output.
    Corrupt {
        /// Which.
        value: CorruptValue,
        /// Ticks.
        ticks: u64,
    },
}

/// One validated fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// Position in the plan (sorted by start).
    pub index: usize,
    /// The kind.
    pub kind: FaultKind,
    /// The target.
    pub target: Role,
    /// Planned start, s.
    pub start_s: f64,
    /// Planned first tick: `round(start_s / h)`.
    pub start_tick: u64,
    /// What it does.
    pub action: FaultAction,
    /// Planned (the plan file or the scenario) or ordered by hand while the run was live
    /// (`launch inject`).
    pub source: FaultSource,
}

/// Where a fault came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultSource {
    /// The run's fault plan.
    #[default]
    Plan,
    /// `launch inject` (or `launch top`'s keys) while the run was live.
    Hand,
}

impl FaultSource {
    /// `plan` or `hand`.
    pub fn name(self) -> &'static str {
        match self {
            FaultSource::Plan => "plan",
            FaultSource::Hand => "hand",
        }
    }
}

/// Hand faults a run takes at most (`launch inject`, and a chaos soak's schedule, one every
/// 6 to 9 s: an hour and a half of them): the capacity that every process reserves for
/// them before its loop (so that merging one never allocates), and the history of the
/// `faults` topic (so that a respawned process gets every order it missed).
pub const MAX_HAND_FAULTS: usize = 1024;

/// Why a hand fault was refused.
#[derive(Debug, thiserror::Error)]
pub enum HandFaultError {
    /// The fault itself is invalid (names the key and the value).
    #[error("{0}")]
    Invalid(ScenarioError),
    /// It overlaps another fault.
    #[error("the fault (ticks {start}..{end}) overlaps fault {other} ({kind} the {target}, ticks {other_start}..{other_end}): faults must not overlap, so that each one's effects can be told apart; try again after it")]
    Overlaps {
        /// The new fault's first tick.
        start: u64,
        /// Its end tick.
        end: u64,
        /// The other fault's index.
        other: usize,
        /// Its kind.
        kind: &'static str,
        /// Its target.
        target: &'static str,
        /// Its first tick.
        other_start: u64,
        /// Its end tick.
        other_end: u64,
    },
    /// [`MAX_HAND_FAULTS`] already ordered.
    #[error("the run already has {MAX_HAND_FAULTS} hand faults, the most it takes")]
    Full,
}

impl Fault {
    /// Its ticks `[from, to)`, what the target does in them and its index, for an in-process
    /// fault (none for a kill or a stop: the launcher's).
    pub fn tick_range(&self) -> Option<(u64, u64, TickAction, usize)> {
        let (action, ticks) = match self.action {
            FaultAction::Delay {
                extra_ns,
                mode,
                ticks,
            } => (TickAction::Delay { extra_ns, mode }, ticks),
            FaultAction::Drop { ticks } => (TickAction::Drop, ticks),
            FaultAction::Corrupt { value, ticks } => (TickAction::Corrupt(value.value()), ticks),
            FaultAction::Kill | FaultAction::Stop { .. } => return None,
        };
        Some((
            self.start_tick,
            self.start_tick.saturating_add(ticks),
            action,
            self.index,
        ))
    }

    /// Planned ticks during which the fault acts: `[start_tick, start_tick + active_ticks)`
    /// (a kill acts for one tick; what follows it is the process being dead, not the fault).
    pub fn active_ticks(&self, h: f64) -> u64 {
        match self.action {
            FaultAction::Kill => 1,
            FaultAction::Stop { duration_ns } => {
                ((duration_ns as f64 * 1e-9 / h).round() as u64).max(1)
            }
            FaultAction::Delay { ticks, .. }
            | FaultAction::Drop { ticks }
            | FaultAction::Corrupt { ticks, .. } => ticks,
        }
    }

    /// The fault as a plan file writes it (`start_s = start_tick * h`).
    pub fn config(&self, h: f64) -> FaultConfig {
        let mut c = FaultConfig {
            kind: self.kind,
            target: self.target,
            start_s: self.start_tick as f64 * h,
            duration_s: None,
            ticks: None,
            extra_us: None,
            mode: None,
            value: None,
        };
        match self.action {
            FaultAction::Kill => {}
            FaultAction::Stop { duration_ns } => c.duration_s = Some(duration_ns as f64 * 1e-9),
            FaultAction::Delay {
                extra_ns,
                mode,
                ticks,
            } => {
                c.extra_us = Some(extra_ns as f64 * 1e-3);
                c.mode = Some(mode);
                c.ticks = Some(ticks);
            }
            FaultAction::Drop { ticks } => c.ticks = Some(ticks),
            FaultAction::Corrupt { value, ticks } => {
                c.value = Some(value);
                c.ticks = Some(ticks);
            }
        }
        c
    }

    /// True when the target process injects it (by tick); false when the launcher does (by
    /// signal).
    pub fn in_process(&self) -> bool {
        matches!(
            self.action,
            FaultAction::Delay { .. } | FaultAction::Drop { .. } | FaultAction::Corrupt { .. }
        )
    }
}

/// A validated fault plan.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultPlan {
    /// Name used in reports.
    pub name: String,
    /// One line on what it shows.
    pub description: String,
    /// Where it came from: a path or `scenario:NAME`.
    pub source: String,
    /// The faults, sorted by start, never overlapping.
    pub faults: Vec<Fault>,
    /// Restart policies.
    pub restart: RestartTable,
}

/// What one tick of a process does differently ([`TickFaults::at`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TickAction {
    /// Spend this many extra ns in the stage (sleep or spin).
    Delay {
        /// Extra ns.
        extra_ns: u64,
        /// Sleep or spin.
        mode: DelayMode,
    },
    /// Publish nothing.
    Drop,
    /// Publish this value in joint 0 of the output.
    Corrupt(f64),
}

/// The in-process faults of one process, as tick ranges (built before the loop; the lookup
/// does not allocate).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TickFaults {
    /// `(first tick, end tick (exclusive), action, fault index)`, not overlapping, sorted by
    /// first tick (a hand fault is inserted in its place), so that a tick's lookup is a
    /// binary search whatever the number of faults.
    ranges: Vec<(u64, u64, TickAction, usize)>,
}

impl TickFaults {
    /// None at all.
    pub fn none() -> Self {
        Self::default()
    }

    /// True when there is nothing to inject.
    pub fn is_empty(&self) -> bool {
        self.ranges.is_empty()
    }

    /// Merges fault `f` (ordered by hand while the loop runs) when it is an in-process one:
    /// `Ok(true)` added, `Ok(false)` nothing to add (a kill or a stop, or a fault already
    /// known by its index); never allocates: [`TickFaultsFull`] when the reserved room
    /// ([`MAX_HAND_FAULTS`] beyond the plan's) is taken. The caller checks the target.
    pub fn add(&mut self, f: &Fault) -> Result<bool, TickFaultsFull> {
        let Some(range) = f.tick_range() else {
            return Ok(false);
        };
        if self.ranges.iter().any(|r| r.3 == f.index) {
            return Ok(false);
        }
        if self.ranges.len() == self.ranges.capacity() {
            return Err(TickFaultsFull);
        }
        // Within the capacity: the insert shifts, it does not allocate.
        let at = self.ranges.partition_point(|r| r.0 <= range.0);
        self.ranges.insert(at, range);
        Ok(true)
    }

    /// The action for tick `k` (and the index of its fault), if any: the last range starting
    /// at or before `k`, when it holds `k` (the ranges do not overlap).
    #[inline]
    pub fn at(&self, k: u64) -> Option<(TickAction, usize)> {
        let i = self.ranges.partition_point(|r| r.0 <= k).checked_sub(1)?;
        let (from, to, a, index) = self.ranges[i];
        (from..to).contains(&k).then_some((a, index))
    }
}

/// [`TickFaults::add`]: no room left for another fault (it would allocate).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("no room for another in-process fault (at most {MAX_HAND_FAULTS} by hand)")]
pub struct TickFaultsFull;

/// An error in a fault plan: names the file, the key and the value.
fn plan_error(
    source: &str,
    key: String,
    value: impl std::fmt::Display,
    reason: &str,
) -> ScenarioError {
    ScenarioError::Invalid {
        source_name: source.to_string(),
        key,
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

impl FaultPlan {
    /// No faults, no restarts.
    pub fn empty() -> Self {
        Self {
            name: "none".into(),
            description: String::new(),
            source: "none".into(),
            faults: Vec::new(),
            restart: RestartTable::default(),
        }
    }

    /// A plan file. `h` and `duration_s` are the run's (a fault must start inside the run).
    pub fn from_file(path: &Path, h: f64, duration_s: f64) -> Result<Self, ScenarioError> {
        let (text, source, stem) = Self::read_file(path)?;
        Self::from_toml(&text, &source, &stem, h, duration_s)
    }

    /// A plan file's text, its source name (the path) and its default name (the file stem).
    pub fn read_file(path: &Path) -> Result<(String, String, String), ScenarioError> {
        let source = path.display().to_string();
        let text = read_input_file(path)?;
        let stem = path.file_stem().map_or_else(
            || "faults".to_string(),
            |s| s.to_string_lossy().into_owned(),
        );
        Ok((text, source, stem))
    }

    /// A plan from TOML text; `source` names it in errors, `default_name` is its name when
    /// the text gives none.
    pub fn from_toml(
        text: &str,
        source: &str,
        default_name: &str,
        h: f64,
        duration_s: f64,
    ) -> Result<Self, ScenarioError> {
        let file: FaultPlanFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            source_name: source.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        Self::validate(&file, source, default_name, h, duration_s)
    }

    /// Validates a plan as written.
    pub fn validate(
        file: &FaultPlanFile,
        source: &str,
        default_name: &str,
        h: f64,
        duration_s: f64,
    ) -> Result<Self, ScenarioError> {
        let mut faults = Vec::with_capacity(file.fault.len());
        for (i, f) in file.fault.iter().enumerate() {
            let mut fault = Self::validate_fault(f, &format!("fault[{i}]"), source, h, duration_s)?;
            fault.index = i;
            faults.push(fault);
        }
        faults.sort_by_key(|f| f.start_tick);
        for w in faults.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            if b.start_tick < a.start_tick + a.active_ticks(h) {
                return Err(plan_error(
                    source,
                    format!("fault[{}].start_s", b.index),
                    b.start_s,
                    &format!(
                        "overlaps fault[{}] ({} {} from {} s): faults must not overlap, so that each one's effects can be told apart",
                        a.index,
                        a.kind.name(),
                        a.target.name(),
                        a.start_s
                    ),
                ));
            }
        }
        for (i, f) in faults.iter_mut().enumerate() {
            f.index = i;
        }
        for p in Role::PROCESSES {
            let r = file.restart.of(p);
            let key = |k: &str| format!("restart.{}.{k}", p.name());
            if p == Role::Plant && r.policy != RestartPolicyKind::Never {
                return Err(plan_error(
                    source,
                    key("policy"),
                    "\"on-crash\"",
                    "the plant holds the true arm's state: a killed plant ends the run, it cannot be restarted",
                ));
            }
            if r.backoff_ms > 60_000 {
                return Err(plan_error(
                    source,
                    key("backoff_ms"),
                    r.backoff_ms,
                    "must be at most 60000 ms",
                ));
            }
            if let Some(v) = r.backoff_reset_s {
                if !(v.is_finite() && v > 0.0 && v <= 3600.0) {
                    return Err(plan_error(
                        source,
                        key("backoff_reset_s"),
                        v,
                        "must be in (0, 3600] s",
                    ));
                }
            }
            if r.policy == RestartPolicyKind::OnCrash && r.max_restarts == 0 {
                return Err(plan_error(
                    source,
                    key("max_restarts"),
                    0,
                    "must be 1 or more with policy = \"on-crash\"",
                ));
            }
        }
        Ok(Self {
            name: file
                .name
                .clone()
                .unwrap_or_else(|| default_name.to_string()),
            description: file.description.clone(),
            source: source.to_string(),
            faults,
            restart: file.restart,
        })
    }

    /// Each optional key of a `[[fault]]` is given only with the kinds it applies to.
    fn fault_keys(
        f: &FaultConfig,
        err: &dyn Fn(&str, &dyn std::fmt::Display, &str) -> ScenarioError,
    ) -> Result<(), ScenarioError> {
        let kind = f.kind.name();
        let only = |k: &str, present: bool, kinds: &str| -> Result<(), ScenarioError> {
            if present {
                Err(err(
                    k,
                    &"(set)",
                    &format!("applies only to kind = {kinds}, not {kind:?}"),
                ))
            } else {
                Ok(())
            }
        };
        only(
            "duration_s",
            f.duration_s.is_some() && f.kind != FaultKind::Stop,
            "\"stop\"",
        )?;
        only(
            "ticks",
            f.ticks.is_some() && matches!(f.kind, FaultKind::Kill | FaultKind::Stop),
            "\"delay\", \"drop\" or \"corrupt\"",
        )?;
        only(
            "extra_us",
            f.extra_us.is_some() && f.kind != FaultKind::Delay,
            "\"delay\"",
        )?;
        only(
            "mode",
            f.mode.is_some() && f.kind != FaultKind::Delay,
            "\"delay\"",
        )?;
        only(
            "value",
            f.value.is_some() && f.kind != FaultKind::Corrupt,
            "\"corrupt\"",
        )?;
        Ok(())
    }

    /// Validates one `[[fault]]` entry (`label` names it in errors, e.g. `fault[2]`) against
    /// the run's `h` and duration: the checks of a plan's every fault, also those of a fault
    /// ordered by hand. Its `index` is left 0.
    pub fn validate_fault(
        f: &FaultConfig,
        label: &str,
        source: &str,
        h: f64,
        duration_s: f64,
    ) -> Result<Fault, ScenarioError> {
        let key = |k: &str| format!("{label}.{k}");
        let err =
            |k: &str, v: &dyn std::fmt::Display, why: &str| plan_error(source, key(k), v, why);
        if !f.start_s.is_finite() || f.start_s < 0.0 || f.start_s >= duration_s {
            return Err(err(
                "start_s",
                &f.start_s,
                &format!("must be in [0, {duration_s}) s, inside the run"),
            ));
        }
        if !f.target.is_process() {
            return Err(err(
                "target",
                &format!("{:?}", f.target.name()),
                "the launcher orders the faults and is no target of one: plant, observer, \
                 controller or monitor",
            ));
        }
        Self::fault_keys(f, &err)?;
        let kind = f.kind.name();
        let ticks = || -> Result<u64, ScenarioError> {
            match f.ticks {
                Some(0) => Err(err("ticks", &0, "must be 1 or more")),
                Some(n) => Ok(n),
                None => Err(err(
                    "ticks",
                    &"(missing)",
                    &format!("required for kind = {kind:?}"),
                )),
            }
        };
        if !f.target.in_loop() && !matches!(f.kind, FaultKind::Kill | FaultKind::Stop) {
            return Err(err(
                "target",
                &"\"monitor\"",
                &format!(
                    "the monitor is not in the loop: only kill and stop apply to it, not {kind:?}"
                ),
            ));
        }
        let action = match f.kind {
            FaultKind::Kill => FaultAction::Kill,
            FaultKind::Stop => {
                let d = f.duration_s.ok_or_else(|| {
                    err("duration_s", &"(missing)", "required for kind = \"stop\"")
                })?;
                if !(d.is_finite() && d > 0.0 && d < 3600.0) {
                    return Err(err(
                        "duration_s",
                        &d,
                        "must be a number of seconds in (0, 3600)",
                    ));
                }
                FaultAction::Stop {
                    duration_ns: (d * 1e9).round() as u64,
                }
            }
            FaultKind::Delay => {
                let us = f.extra_us.ok_or_else(|| {
                    err("extra_us", &"(missing)", "required for kind = \"delay\"")
                })?;
                if !(us.is_finite() && us > 0.0 && us <= 1e6) {
                    return Err(err("extra_us", &us, "must be in (0, 1e6] us"));
                }
                FaultAction::Delay {
                    extra_ns: (us * 1e3).round() as u64,
                    mode: f.mode.unwrap_or_default(),
                    ticks: ticks()?,
                }
            }
            FaultKind::Drop => FaultAction::Drop { ticks: ticks()? },
            FaultKind::Corrupt => FaultAction::Corrupt {
                value: f.value.unwrap_or_default(),
                ticks: ticks()?,
            },
        };
        let fault = Fault {
            index: 0,
            kind: f.kind,
            target: f.target,
            start_s: f.start_s,
            start_tick: (f.start_s / h).round() as u64,
            action,
            source: FaultSource::Plan,
        };
        // A fault must end inside the run too: its ticks past the end would never be
        // injected, and its recovery never seen.
        let run_ticks = (duration_s / h).round() as u64;
        let end_tick = fault.start_tick.saturating_add(fault.active_ticks(h));
        if end_tick > run_ticks {
            let (k, v): (&str, String) = match f.kind {
                FaultKind::Stop => ("duration_s", format!("{}", f.duration_s.unwrap_or(0.0))),
                FaultKind::Kill => ("start_s", format!("{}", f.start_s)),
                _ => ("ticks", format!("{}", f.ticks.unwrap_or(0))),
            };
            return Err(err(
                k,
                &v,
                &format!(
                    "the fault runs from tick {} to tick {end_tick} ({} s), past the run's end (tick {run_ticks}, {duration_s} s): it must end inside the run",
                    fault.start_tick,
                    end_tick as f64 * h
                ),
            ));
        }
        Ok(fault)
    }

    /// Appends a fault ordered by hand (`launch inject`) to the plan: validated like a plan's
    /// ([`FaultPlan::validate_fault`]), not overlapping any other fault, at most
    /// [`MAX_HAND_FAULTS`]. Its index is the plan's length (the planned faults keep theirs);
    /// the plan is no longer sorted by start after it.
    pub fn add_hand(
        &mut self,
        f: &FaultConfig,
        source: &str,
        h: f64,
        duration_s: f64,
    ) -> Result<Fault, HandFaultError> {
        if self.hand_faults() >= MAX_HAND_FAULTS {
            return Err(HandFaultError::Full);
        }
        let label = format!("fault[{}]", self.faults.len());
        let mut fault = Self::validate_fault(f, &label, source, h, duration_s)
            .map_err(HandFaultError::Invalid)?;
        fault.index = self.faults.len();
        fault.source = FaultSource::Hand;
        self.push_hand(fault, h)
    }

    /// Appends `fault`, ordered by hand and validated by the launcher, with its index and
    /// start as the launcher gave them (the monitor's and the replay's copy of the plan).
    pub fn push_hand(&mut self, fault: Fault, h: f64) -> Result<Fault, HandFaultError> {
        let (start, end) = (fault.start_tick, fault.start_tick + fault.active_ticks(h));
        if let Some(o) = self.faults.iter().find(|o| {
            o.index != fault.index && o.start_tick < end && start < o.start_tick + o.active_ticks(h)
        }) {
            return Err(HandFaultError::Overlaps {
                start,
                end,
                other: o.index,
                kind: o.kind.name(),
                target: o.target.name(),
                other_start: o.start_tick,
                other_end: o.start_tick + o.active_ticks(h),
            });
        }
        if let Some(known) = self.faults.iter().find(|o| o.index == fault.index) {
            // Already there (a history's order seen again): the same fault, nothing to add.
            return Ok(*known);
        }
        self.faults.push(fault);
        Ok(fault)
    }

    /// The faults ordered by hand.
    pub fn hand_faults(&self) -> usize {
        self.faults
            .iter()
            .filter(|f| f.source == FaultSource::Hand)
            .count()
    }

    /// The plan sorted by start (the analysis's order; a hand fault appended to a plan may
    /// start before a planned one). Indices are kept.
    pub fn sorted(&self) -> Self {
        let mut p = self.clone();
        p.faults.sort_by_key(|f| f.start_tick);
        p
    }

    /// The in-process faults that `p` injects itself.
    pub fn tick_faults(&self, p: Role) -> TickFaults {
        // Room for the hand faults a run may be ordered: merging one never allocates.
        let mut ranges = Vec::with_capacity(self.faults.len() + MAX_HAND_FAULTS);
        ranges.extend(
            self.faults
                .iter()
                .filter(|f| f.target == p)
                .filter_map(Fault::tick_range),
        );
        ranges.sort_unstable_by_key(|r| r.0);
        TickFaults { ranges }
    }

    /// The faults the launcher injects by signal (kill, stop), in start order.
    pub fn signal_faults(&self) -> impl Iterator<Item = &Fault> {
        self.faults.iter().filter(|f| !f.in_process())
    }
}

/// What the launcher saw or did, one line of `supervisor.jsonl` in the run's directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SupervisorEvent {
    /// CLOCK_MONOTONIC ns.
    pub t_ns: u64,
    /// The tick due at `t_ns`: `(t_ns - t0) / h` (none before the start is known).
    pub tick: Option<u64>,
    /// The process concerned.
    pub process: Role,
    /// What happened.
    pub event: SupervisorEventKind,
}

/// The kinds of [`SupervisorEvent`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum SupervisorEventKind {
    /// A fault was ordered by hand (`launch inject`) and appended to the plan: every process
    /// has it before `start_tick`. A kill or a stop is then `Injected` like a planned one.
    Ordered {
        /// Its index in the plan.
        fault: usize,
        /// Who ordered it: `hand`.
        by: String,
        /// Its first tick.
        start_tick: u64,
        /// The fault as a plan would write it.
        config: FaultConfig,
    },
    /// A signal fault was injected (SIGKILL, SIGSTOP).
    Injected {
        /// Index of the fault in the plan.
        fault: usize,
        /// The signal's name.
        signal: String,
    },
    /// A stopped process was continued (SIGCONT).
    Continued {
        /// Index of the fault in the plan.
        fault: usize,
    },
    /// The process exited or was killed; `status` as the OS gave it.
    Exited {
        /// e.g. "signal 9 (SIGKILL)" or "exit status 1".
        status: String,
        /// True when the launcher expected it (the end of the run).
        expected: bool,
    },
    /// The launcher cleaned the dead nodes of the run.
    Cleaned {
        /// Dead nodes removed.
        dead_nodes: usize,
        /// How long it took, ns.
        took_ns: u64,
    },
    /// The process was respawned.
    Restarted {
        /// Respawn count of this process so far (1 = the first).
        attempt: u32,
        /// The new pid.
        pid: u32,
    },
    /// The process is not respawned (policy never, or no restarts left).
    NotRestarted {
        /// Why.
        reason: String,
    },
    /// A signal (SIGINT, SIGTERM, SIGHUP) reached the launcher: it asked the plant (the
    /// event's process) to end the run after the current tick.
    StopRequested {
        /// The signal's name.
        signal: String,
    },
}

/// The supervision log's file name in a run's directory.
pub const SUPERVISOR_LOG: &str = "supervisor.jsonl";

/// Reads a supervision log; malformed lines are skipped and counted (a killed launcher may
/// leave a torn last line).
pub fn read_supervisor_log(text: &str) -> (Vec<SupervisorEvent>, usize) {
    let mut events = Vec::new();
    let mut bad = 0;
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match serde_json::from_str(line) {
            Ok(e) => events.push(e),
            Err(_) => bad += 1,
        }
    }
    (events, bad)
}

/// One entry of the report's `faults` array: what one fault did to the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FaultOutcome {
    /// Index in the plan.
    pub index: usize,
    /// `plan` or `hand` (ordered by `launch inject` while the run was live).
    #[serde(default)]
    pub source: FaultSource,
    /// kill, stop, delay, drop, corrupt.
    pub kind: FaultKind,
    /// The target process.
    pub target: Role,
    /// Planned start, s.
    pub start_s: f64,
    /// Tick at which it was injected (the launcher's record for signals, the plan's for
    /// in-process faults).
    pub injected_tick: u64,
    /// Last tick (exclusive) of the fault's own action: SIGCONT's tick, `start + ticks`, or
    /// the restarted process's first output for a kill (`None`: never came back).
    pub ended_tick: Option<u64>,
    /// First tick at or after the injection where a process reported something wrong.
    pub detected_tick: Option<u64>,
    /// Who: `plant` (missing or invalid command), `observer` (invalid or missing
    /// measurement), `controller` (stale or invalid estimate), `launcher` (a process died),
    /// `monitor`.
    pub detected_by: Option<Role>,
    /// `detected_tick - injected_tick`.
    pub detection_latency_ticks: Option<u64>,
    /// First tick from which, to the end of the fault's window, the plant was out of its
    /// safe state and the errors were within the scenario's bounds.
    pub recovered_tick: Option<u64>,
    /// `recovered_tick - injected_tick`.
    pub recovery_ticks: Option<u64>,
    /// The same in s.
    pub recovery_s: Option<f64>,
    /// True when the loop recovered before the window ended.
    pub recovered: bool,
    /// Largest tracking error |q - qr| over the window, rad.
    pub max_tracking_error_rad: f64,
    /// Largest observer angle error |q^ - q| over the window, rad.
    pub max_observer_angle_error_rad: f64,
    /// Largest observer velocity error |v^ - q'| over the window, rad/s.
    pub max_observer_velocity_error_rad_s: f64,
    /// Deadline misses (command `k` absent at the plant) over the window.
    pub deadline_misses: u64,
    /// The plant's largest wake lateness over the window, us (`None` when no truth of the
    /// window carried one: lockstep, or none arrived). A respawn that holds the loop's CPU
    /// shows here as the plant waking late.
    #[serde(default)]
    pub max_plant_lateness_us: Option<f64>,
    /// Holds of a present but invalid command over the window.
    pub invalid_commands: u64,
    /// Ticks the plant spent in its safe state over the window.
    pub safe_state_ticks: u64,
    /// Ticks whose measurement the observer rejected or never got (it predicted).
    pub observer_predicted_ticks: u64,
    /// Ticks whose estimate the controller rejected.
    pub controller_rejected_ticks: u64,
    /// Samples that never arrived at the monitor over the window, per topic.
    pub samples_lost: SamplesLost,
    /// Respawns of the target during the window.
    pub restarts: u32,
    /// The window analysed: `[injected_tick, window_end_tick)` (to the next fault or the end).
    pub window_end_tick: u64,
    /// Anything else worth saying (e.g. "the plant died: the run ended").
    pub note: String,
}

/// Per-topic counts of samples that never arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SamplesLost {
    /// Measurements.
    pub measurement: u64,
    /// Estimates.
    pub estimate: u64,
    /// Commands.
    pub command: u64,
    /// Truths.
    pub truth: u64,
}

impl SamplesLost {
    /// The sum.
    pub fn total(&self) -> u64 {
        self.measurement + self.estimate + self.command + self.truth
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = 1e-4;

    fn plan(text: &str) -> Result<FaultPlan, ScenarioError> {
        FaultPlan::from_toml(text, "plan.toml", "plan", H, 6.0)
    }

    fn err(text: &str) -> String {
        plan(text).unwrap_err().to_string()
    }

    #[test]
    fn the_launcher_is_no_fault_target() {
        let e =
            err("name = \"x\"\n[[fault]]\nkind = \"kill\"\ntarget = \"launcher\"\nstart_s = 1.0\n");
        assert!(e.contains("plan.toml"), "{e}");
        assert!(e.contains("target") && e.contains("\"launcher\""), "{e}");
        assert!(e.contains("plant, observer, controller or monitor"), "{e}");
        let e = err("name = \"x\"\n[restart.launcher]\npolicy = \"on-crash\"\n");
        assert!(e.contains("launcher"), "{e}");
    }

    #[test]
    fn every_kind_parses_and_sorts() {
        let p = plan(
            r#"
name = "all"
[[fault]]
kind = "corrupt"
target = "controller"
start_s = 3.0
ticks = 5
value = "inf"
[[fault]]
kind = "kill"
target = "controller"
start_s = 1.0
[[fault]]
kind = "stop"
target = "observer"
start_s = 2.0
duration_s = 0.05
[[fault]]
kind = "delay"
target = "observer"
start_s = 2.5
ticks = 100
extra_us = 150
mode = "spin"
[[fault]]
kind = "drop"
target = "plant"
start_s = 4.0
ticks = 20
[restart.controller]
policy = "on-crash"
backoff_ms = 5
"#,
        )
        .unwrap();
        assert_eq!(p.name, "all");
        let kinds: Vec<_> = p.faults.iter().map(|f| f.kind.name()).collect();
        assert_eq!(kinds, ["kill", "stop", "delay", "corrupt", "drop"]);
        assert_eq!(
            p.faults.iter().map(|f| f.index).collect::<Vec<_>>(),
            [0, 1, 2, 3, 4]
        );
        assert_eq!(p.faults[0].start_tick, 10_000);
        assert_eq!(
            p.faults[1].action,
            FaultAction::Stop {
                duration_ns: 50_000_000
            }
        );
        assert_eq!(p.faults[1].active_ticks(H), 500);
        assert_eq!(p.restart.controller.policy, RestartPolicyKind::OnCrash);
        assert_eq!(p.restart.controller.backoff_ms, 5);
        assert_eq!(p.restart.observer.policy, RestartPolicyKind::Never);
        assert_eq!(p.signal_faults().count(), 2);

        let obs = p.tick_faults(Role::Observer);
        assert_eq!(obs.at(24_999), None);
        assert_eq!(
            obs.at(25_000),
            Some((
                TickAction::Delay {
                    extra_ns: 150_000,
                    mode: DelayMode::Spin
                },
                2
            ))
        );
        assert_eq!(obs.at(25_099).map(|a| a.1), Some(2));
        assert_eq!(obs.at(25_100), None);
        let ctl = p.tick_faults(Role::Controller);
        match ctl.at(30_004) {
            Some((TickAction::Corrupt(v), 3)) => assert_eq!(v, f64::INFINITY),
            other => panic!("{other:?}"),
        }
        assert_eq!(ctl.at(30_005), None);
        assert_eq!(
            p.tick_faults(Role::Plant).at(40_000),
            Some((TickAction::Drop, 4))
        );
        assert!(p.tick_faults(Role::Monitor).is_empty());
    }

    #[test]
    fn hand_faults_merged_out_of_order_are_found_by_tick_and_never_allocate() {
        let drop_at = |index: usize, start_tick: u64| Fault {
            index,
            kind: FaultKind::Drop,
            target: Role::Observer,
            start_s: start_tick as f64 * H,
            start_tick,
            action: FaultAction::Drop { ticks: 10 },
            source: FaultSource::Hand,
        };
        let mut t = FaultPlan::empty().tick_faults(Role::Observer);
        let room = t.ranges.capacity();
        assert!(room >= MAX_HAND_FAULTS);
        // A chaos hour's worth and more, in a shuffled order.
        let starts: Vec<u64> = (0..MAX_HAND_FAULTS as u64)
            .map(|i| (i * 7919) % 1024)
            .collect();
        for (i, &s) in starts.iter().enumerate() {
            assert_eq!(t.add(&drop_at(i, 1_000 + s * 100)), Ok(true));
        }
        assert_eq!(t.ranges.capacity(), room, "merging allocated");
        assert_eq!(t.add(&drop_at(0, 5)), Ok(false), "known by its index");
        assert_eq!(t.add(&drop_at(MAX_HAND_FAULTS, 1)), Err(TickFaultsFull));
        for (i, &s) in starts.iter().enumerate() {
            let first = 1_000 + s * 100;
            assert_eq!(t.at(first).map(|a| a.1), Some(i));
            assert_eq!(t.at(first + 9).map(|a| a.1), Some(i));
            assert_eq!(t.at(first + 10), None);
        }
        assert_eq!(t.at(999), None);
    }

    #[test]
    fn bad_plans_name_the_key_and_value() {
        let cases = [
            ("[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nstart_s = 9.0\n", "fault[0].start_s"),
            ("[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 1.0\n", "fault[0].duration_s"),
            ("[[fault]]\nkind = \"kill\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 3\n", "fault[0].ticks"),
            ("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 1.0\n", "fault[0].ticks"),
            ("[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 0\n", "fault[0].ticks"),
            ("[[fault]]\nkind = \"delay\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 3\n", "fault[0].extra_us"),
            ("[[fault]]\nkind = \"delay\"\ntarget = \"observer\"\nstart_s = 1.0\nticks = 3\nextra_us = -1\n", "fault[0].extra_us"),
            ("[[fault]]\nkind = \"drop\"\ntarget = \"monitor\"\nstart_s = 1.0\nticks = 3\n", "fault[0].target"),
            ("[[fault]]\nkind = \"corrupt\"\ntarget = \"plant\"\nstart_s = 1.0\nticks = 3\nmode = \"spin\"\n", "fault[0].mode"),
            ("[[fault]]\nkind = \"explode\"\ntarget = \"plant\"\nstart_s = 1.0\n", "explode"),
            ("[[fault]]\nkind = \"kill\"\ntarget = \"robot\"\nstart_s = 1.0\n", "robot"),
            ("[[fault]]\nkind = \"kill\"\ntarget = \"plant\"\nstart_s = 1.0\nwhen = 2\n", "when"),
            ("[restart.plant]\npolicy = \"on-crash\"\n", "restart.plant.policy"),
            ("[restart.observer]\npolicy = \"on-crash\"\nmax_restarts = 0\n", "restart.observer.max_restarts"),
            ("[restart.observer]\npolicy = \"on-crash\"\nbackoff_reset_s = 0\n", "restart.observer.backoff_reset_s"),
            ("[restart.monitor]\nbackoff_reset_s = nan\n", "restart.monitor.backoff_reset_s"),
            (
                "[[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 1.0\nduration_s = 0.1\n[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 1.05\n",
                "fault[1].start_s",
            ),
        ];
        for (text, key) in cases {
            let e = err(text);
            assert!(e.contains("plan.toml") && e.contains(key), "{text}\n-> {e}");
        }
    }

    #[test]
    fn the_supervisor_log_round_trips_and_skips_a_torn_line() {
        let events = [
            SupervisorEvent {
                t_ns: 5,
                tick: Some(1),
                process: Role::Controller,
                event: SupervisorEventKind::Injected {
                    fault: 0,
                    signal: "SIGKILL".into(),
                },
            },
            SupervisorEvent {
                t_ns: 9,
                tick: None,
                process: Role::Controller,
                event: SupervisorEventKind::Restarted {
                    attempt: 1,
                    pid: 42,
                },
            },
        ];
        let mut text: String = events
            .iter()
            .map(|e| serde_json::to_string(e).unwrap() + "\n")
            .collect();
        text.push_str("{\"t_ns\": 3, \"tick\"");
        let (back, bad) = read_supervisor_log(&text);
        assert_eq!(back, events);
        assert_eq!(bad, 1);
    }

    #[test]
    fn corrupt_values() {
        assert!(CorruptValue::Nan.value().is_nan());
        assert_eq!(CorruptValue::Inf.value(), f64::INFINITY);
        assert!(CorruptValue::OutOfRange.value().is_finite());
    }
}
