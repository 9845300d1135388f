//! `report.json`: the summary of a run that every mode writes.

use std::collections::BTreeMap;
use std::io::Write;

use serde::{Deserialize, Serialize};

use crate::assess::{Assessment, Status, SteadyFigures, Violation, ViolationCounts};
use crate::njoint::Actuator;
use crate::scenario::{Bounds, Scenario};

/// What one loop process did after its warm-up that a real-time loop must not (issue 25):
/// its allocations, page faults and system calls, as it counted them itself
/// (`nmpc_rt::Hygiene`) and wrote them at its end. The one home of `report.json`'s
/// `rt_hygiene` entries and of the file each loop process writes for the launcher.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopHygiene {
    /// Ticks the process handled after its warm-up.
    pub ticks: u64,
    /// Allocations after the warm-up (every one, iceoryx2's included).
    pub allocations: u64,
    /// Of `allocations`, those made inside iceoryx2's calls.
    pub allocations_inside_iceoryx2: u64,
    /// Page faults served without I/O.
    pub minor_faults: u64,
    /// Page faults that needed I/O.
    pub major_faults: u64,
    /// System calls of the loop's thread per tick; `null` when they could not be counted.
    pub syscalls_per_tick: Option<f64>,
    /// Of them, those the design names (docs/hygiene.md), per tick, by name.
    pub syscalls_per_tick_by_kind: BTreeMap<String, f64>,
    /// System calls after the warm-up that the design does not name (0 is the target);
    /// `null` when they could not be counted.
    pub syscalls_outside_design: Option<u64>,
    /// Why the system calls could not be counted, when they could not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub syscalls_unavailable: Option<String>,
}

/// `report.json`'s `rt_hygiene`: each loop process's [`LoopHygiene`], `null` for one that
/// wrote none (it ended in its warm-up, or was killed).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtHygiene {
    /// The plant's.
    pub plant: Option<LoopHygiene>,
    /// The observer's.
    pub observer: Option<LoopHygiene>,
    /// The controller's.
    pub controller: Option<LoopHygiene>,
}

/// The actuators of a run beside the torque they gave (issue 24 item 6): per joint the torque
/// and torque-rate limits (`null` where there is none) and the largest torque rate applied.
/// The one home of these keys of `report.json`, for `launch simulate`'s arm report and every
/// two-link report (whose actuators are the paper's: unlimited).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActuatorFigures {
    /// `unlimited` (no joint has a limit: the paper's arm) or `limited`.
    pub actuators: &'static str,
    /// |u_i| <= limit per joint, N m; `null`: none.
    pub torque_limit_n_m: Vec<Option<f64>>,
    /// |u_i(t_k) - u_i(t_{k-1})| <= limit h per joint, N m/s; `null`: none.
    pub torque_rate_limit_n_m_s: Vec<Option<f64>>,
    /// Max |u_i(t_k) - u_i(t_{k-1})| / h per joint over the run, N m/s
    /// ([`Assessment::torque_step_max_n_m`] over h).
    pub max_torque_rate_n_m_s: Vec<f64>,
    /// The share of ticks each joint's actuator saturated on (at its torque or its rate
    /// limit), when it has limits.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub saturated_share: Vec<f64>,
}

impl ActuatorFigures {
    /// The figures of `actuator`'s joints in a run assessed as `a`, period `h` s.
    pub fn new(actuator: &Actuator, a: &Assessment, h: f64) -> Self {
        let n = actuator.n;
        let limit = |x: &[f64]| -> Vec<Option<f64>> {
            x[..n].iter().map(|&v| v.is_finite().then_some(v)).collect()
        };
        let torque_limit_n_m = limit(actuator.torque_limit.as_slice());
        let torque_rate_limit_n_m_s = limit(actuator.rate_limit.as_slice());
        let none = |l: &[Option<f64>]| l.iter().all(Option::is_none);
        Self {
            actuators: if none(&torque_limit_n_m) && none(&torque_rate_limit_n_m_s) {
                "unlimited"
            } else {
                "limited"
            },
            torque_limit_n_m,
            torque_rate_limit_n_m_s,
            max_torque_rate_n_m_s: a.torque_step_max_n_m.iter().map(|s| s / h).collect(),
            saturated_share: a
                .saturated_ticks
                .iter()
                .map(|&s| s as f64 / a.ticks.max(1) as f64)
                .collect(),
        }
    }

    /// True when every torque was within its limit and every step within rate x h (to the
    /// rounding of `u_{k-1} + rate h`).
    pub fn held(&self, a: &Assessment) -> bool {
        let within = |x: f64, l: Option<f64>, slack: f64| l.is_none_or(|l| x <= l * slack);
        self.torque_limit_n_m
            .iter()
            .zip(&a.torque_max_n_m)
            .all(|(&l, &x)| within(x, l, 1.0))
            && self
                .torque_rate_limit_n_m_s
                .iter()
                .zip(&self.max_torque_rate_n_m_s)
                .all(|(&l, &x)| within(x, l, 1.0 + 1e-9))
    }
}

/// Tracking error figures over the bounds window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackingError {
    /// RMS of q - qr per joint, rad.
    pub rms_rad: Vec<f64>,
    /// Max |q - qr| per joint, rad.
    pub max_rad: Vec<f64>,
    /// Max |q - qr| per joint over the whole run (start-up transient included), rad.
    pub max_whole_run_rad: Vec<f64>,
}

/// Observer error figures over the bounds window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObserverError {
    /// Max |q - q^| per joint, rad.
    pub max_angle_rad: Vec<f64>,
    /// Max |q' - v^| per joint, rad/s.
    pub max_velocity_rad_s: Vec<f64>,
}

/// How a report's run ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunMode {
    /// In one process, no IPC (`launch simulate`).
    Simulate,
    /// The processes, the plant waiting for each command (`--mode lockstep`).
    Lockstep,
    /// The processes on the clock (`--mode realtime`).
    Realtime,
    /// A recorded run re-executed with changed settings (`launch replay --what-if`).
    ReplayWhatIf,
}

impl RunMode {
    /// Its name in reports, figures and logs.
    pub const fn name(self) -> &'static str {
        match self {
            RunMode::Simulate => "simulate",
            RunMode::Lockstep => "lockstep",
            RunMode::Realtime => "realtime",
            RunMode::ReplayWhatIf => "replay-what-if",
        }
    }
}

impl core::fmt::Display for RunMode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// The report of one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    /// Scenario name.
    pub scenario: String,
    /// Where the scenario came from (`builtin:NAME` or a path).
    pub scenario_source: String,
    /// How it ran.
    pub mode: RunMode,
    /// Ticks the run was to have (N = round(duration / h)).
    pub ticks: u64,
    /// Rows recorded and assessed.
    pub ticks_recorded: u64,
    /// Period h, us.
    pub period_us: f64,
    /// The verdict.
    pub status: Status,
    /// Time of the first diverged row, s.
    pub diverged_at_s: Option<f64>,
    /// The first bound violation.
    pub first_violation: Option<Violation>,
    /// Rows of the window over each bound.
    pub violation_ticks: ViolationCounts,
    /// Rows in the bounds window.
    pub window_ticks: u64,
    /// Tracking error.
    pub tracking_error: TrackingError,
    /// Observer error.
    pub observer_error: ObserverError,
    /// Max |u| per joint over the whole run, N m (the start-up peak: with 0.1 rad of
    /// observer error at t = 0, u_0 is about -6.3e6 N m on joint 1, and u_1, after the
    /// observer's first step has swung v^ to about -570 rad/s, about 2.7e7 N m).
    pub max_torque_n_m: Vec<f64>,
    /// Max |u| per joint over the bounds window, N m.
    pub max_torque_window_n_m: Vec<f64>,
    /// The actuators' limits and the largest torque rate (the paper's arm: unlimited).
    #[serde(flatten)]
    pub actuators: ActuatorFigures,
    /// The bounds checked.
    pub bounds: Bounds,
    /// Wall-clock time of the run, s.
    pub wall_time_s: f64,
    /// The steady-state figures, when the scenario has a `[steady]` table and the mode
    /// measures them (`simulate` does).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steady: Option<SteadyFigures>,
    /// Mode-specific sections (`timing`, `samples`, ...).
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl RunReport {
    /// A report of `assessment` for a run of `scenario` in `mode`.
    pub fn new(scenario: &Scenario, mode: RunMode, a: &Assessment, wall_time_s: f64) -> Self {
        let mut r = Self {
            scenario: scenario.file.name.clone(),
            scenario_source: scenario.source.clone(),
            mode,
            ticks: scenario.ticks,
            ticks_recorded: a.ticks,
            period_us: scenario.file.period_us,
            status: a.status,
            diverged_at_s: a.diverged_at_s,
            first_violation: a.first_violation.clone(),
            violation_ticks: a.violation_ticks,
            window_ticks: a.window_ticks,
            tracking_error: TrackingError {
                rms_rad: a.tracking_rms_rad.clone(),
                max_rad: a.tracking_max_rad.clone(),
                max_whole_run_rad: a.tracking_max_all_rad.clone(),
            },
            observer_error: ObserverError {
                max_angle_rad: a.observer_angle_max_rad.clone(),
                max_velocity_rad_s: a.observer_velocity_max_rad_s.clone(),
            },
            max_torque_n_m: a.torque_max_n_m.clone(),
            max_torque_window_n_m: a.torque_max_window_n_m.clone(),
            actuators: ActuatorFigures::new(&scenario.actuator(), a, scenario.h),
            bounds: a.bounds,
            wall_time_s,
            steady: None,
            extra: BTreeMap::new(),
        };
        if let Some(tree) = &scenario.tree {
            // An actuator beyond its limits fails the run as a bound does.
            if r.status == Status::Ok && !r.actuators.held(a) {
                r.status = Status::BoundsViolated;
            }
            r.extra
                .insert("joints".into(), serde_json::json!(tree.joints));
            r.extra
                .insert("model".into(), serde_json::json!(tree.model_file));
        }
        r
    }

    /// Records that `n` ticks of the run had no row (lost, or missed by a restarted
    /// monitor): `ticks_unchecked` in the report, and an ok status becomes
    /// [`Status::Incomplete`].
    pub fn mark_unchecked_ticks(&mut self, n: u64) {
        self.status = self.status.with_unchecked_ticks(n);
        self.extra
            .insert("ticks_unchecked".into(), serde_json::json!(n));
    }

    /// Writes the report as pretty JSON. Non-finite numbers are written as `null`
    /// (JSON has no NaN).
    pub fn write_json(&self, out: impl Write) -> serde_json::Result<()> {
        serde_json::to_writer_pretty(out, self)
    }

    /// A short human-readable summary table.
    pub fn summary(&self) -> String {
        let v = |xs: &[f64]| {
            xs.iter()
                .map(|x| format!("{x:>11.3e}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let mut s = String::new();
        let status = match self.status {
            Status::Ok => "ok".to_string(),
            Status::BoundsViolated => {
                let f = self.first_violation.as_ref();
                format!(
                    "BOUNDS VIOLATED{}",
                    f.map(|f| format!(
                        " (first at t = {:.4} s: {} joint {} = {:.3e} > {:.3e})",
                        f.t_s, f.bound, f.joint, f.value, f.limit
                    ))
                    .unwrap_or_default()
                )
            }
            Status::Diverged => format!(
                "DIVERGED at t = {:.4} s",
                self.diverged_at_s.unwrap_or(f64::NAN)
            ),
            Status::Unchecked => format!(
                "UNCHECKED: no tick in the bounds window [{}, {}] s, nothing was checked",
                self.bounds.window_start_s, self.bounds.window_end_s
            ),
            Status::Incomplete => format!(
                "INCOMPLETE: the bounds held on the {} rows checked, but {} ticks had no row and were not checked",
                self.ticks_recorded,
                self.extra
                    .get("ticks_unchecked")
                    .and_then(serde_json::Value::as_u64)
                    .unwrap_or(0)
            ),
        };
        s.push_str(&format!(
            "scenario {} ({}), {} ticks of {} us, recorded {}\n",
            self.scenario, self.mode, self.ticks, self.period_us, self.ticks_recorded
        ));
        s.push_str(&format!("status   {status}\n"));
        s.push_str(&format!(
            "window   [{}, {}] s, {} ticks\n",
            self.bounds.window_start_s, self.bounds.window_end_s, self.window_ticks
        ));
        s.push_str("                                 per joint       bound\n");
        s.push_str(&format!(
            "tracking rms        rad    {}\n",
            v(&self.tracking_error.rms_rad)
        ));
        s.push_str(&format!(
            "tracking max        rad    {}  {:>10.1e}\n",
            v(&self.tracking_error.max_rad),
            self.bounds.tracking_error_rad
        ));
        s.push_str(&format!(
            "observer angle max  rad    {}  {:>10.1e}\n",
            v(&self.observer_error.max_angle_rad),
            self.bounds.observer_angle_error_rad
        ));
        s.push_str(&format!(
            "observer vel max    rad/s  {}  {:>10.1e}\n",
            v(&self.observer_error.max_velocity_rad_s),
            self.bounds.observer_velocity_error_rad_s
        ));
        s.push_str(&format!(
            "torque max (run)    N m    {}\n",
            v(&self.max_torque_n_m)
        ));
        s.push_str(&format!(
            "torque max (window) N m    {}\n",
            v(&self.max_torque_window_n_m)
        ));
        if let Some(st) = &self.steady {
            let or_none = |xs: &Option<Vec<f64>>| xs.as_deref().map_or("(no rows)".to_string(), v);
            let mean = format!(
                "mean |e| [{}, {}] s",
                st.mean_error_from_s, st.mean_error_to_s
            );
            let eta = format!("eta^ at {} s", st.eta_at_s);
            s.push_str(&format!(
                "{mean:<20}{:<7}{}\n",
                "rad",
                or_none(&st.mean_abs_error_rad)
            ));
            s.push_str(&format!("{eta:<20}{:<7}{}\n", "N m", or_none(&st.eta_n_m)));
        }
        s.push_str(&format!("wall time {:.3} s\n", self.wall_time_s));
        s
    }
}
