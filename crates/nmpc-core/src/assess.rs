//! The monitor's assessment of a run: tracking and observer errors against the scenario's
//! bounds, divergence, and the figures a report gives. Fed one row at a time, so the
//! monitor process and the simulation share it.

use serde::Serialize;

use crate::row::Row;
use crate::scenario::{Bounds, Steady};

/// The verdict of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Every bound held and nothing diverged.
    Ok,
    /// A tracking or observer error left its bound in the window.
    BoundsViolated,
    /// A value became non-finite or exceeded the divergence limit.
    Diverged,
    /// No tick fell in the bounds window (a run shorter than the window's start, a
    /// one-tick run): nothing was checked, so nothing can be called ok.
    Unchecked,
    /// The bounds held on every row checked, but ticks had no row (lost, or missed by a
    /// restarted monitor): they were not checked.
    Incomplete,
}

pub use crate::exit::{EXIT_FAILED, EXIT_UNCHECKED};

impl Status {
    /// The process exit code for this status: 0 for ok, 1 ([`EXIT_FAILED`]) for bounds
    /// violated or diverged, 4 ([`EXIT_UNCHECKED`]) for unchecked or incomplete.
    pub fn exit_code(self) -> u8 {
        match self {
            Status::Ok => crate::exit::EXIT_OK,
            Status::BoundsViolated | Status::Diverged => EXIT_FAILED,
            Status::Unchecked | Status::Incomplete => EXIT_UNCHECKED,
        }
    }

    /// The status of a run in which `unchecked_ticks` ticks had no row: an ok run becomes
    /// [`Status::Incomplete`]; a failure stays one.
    pub fn with_unchecked_ticks(self, unchecked_ticks: u64) -> Self {
        match self {
            Status::Ok if unchecked_ticks > 0 => Status::Incomplete,
            s => s,
        }
    }

    /// The name in `report.json`.
    pub fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::BoundsViolated => "bounds_violated",
            Status::Diverged => "diverged",
            Status::Unchecked => "unchecked",
            Status::Incomplete => "incomplete",
        }
    }
}

/// The first time a bound was exceeded.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Violation {
    /// Time of the tick, s.
    pub t_s: f64,
    /// Which bound: `tracking_error_rad`, `observer_angle_error_rad` or
    /// `observer_velocity_error_rad_s`.
    pub bound: &'static str,
    /// Joint, 1-based.
    pub joint: usize,
    /// The error's magnitude.
    pub value: f64,
    /// The bound it exceeded.
    pub limit: f64,
}

/// The assessment of a run so far.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Assessment {
    /// The verdict.
    pub status: Status,
    /// Rows assessed.
    pub ticks: u64,
    /// Rows inside the bounds window.
    pub window_ticks: u64,
    /// Time of the first diverged row, s.
    pub diverged_at_s: Option<f64>,
    /// The first bound violation in the window.
    pub first_violation: Option<Violation>,
    /// Violating rows per bound (tracking, observer angle, observer velocity).
    pub violation_ticks: ViolationCounts,
    /// RMS of q - qr per joint over the window, rad.
    pub tracking_rms_rad: Vec<f64>,
    /// Max |q - qr| per joint over the window, rad.
    pub tracking_max_rad: Vec<f64>,
    /// Max |q - q^| per joint over the window, rad.
    pub observer_angle_max_rad: Vec<f64>,
    /// Max |q' - v^| per joint over the window, rad/s.
    pub observer_velocity_max_rad_s: Vec<f64>,
    /// Max |q - qr| per joint over the whole run, rad.
    pub tracking_max_all_rad: Vec<f64>,
    /// Max |u| per joint over the whole run, N m.
    pub torque_max_n_m: Vec<f64>,
    /// Max |u| per joint over the window, N m.
    pub torque_max_window_n_m: Vec<f64>,
    /// Max |u_k - u_{k-1}| per joint over consecutive rows, N m: the largest torque step
    /// the actuators took (divided by h, the torque rate a report gives beside its limit).
    /// The first row's step is from the torque the actuators held before it
    /// ([`Assessor::with_initial_torque`]) when known, else the first row only seeds it.
    pub torque_step_max_n_m: Vec<f64>,
    /// Rows per joint whose torque was at its actuator's torque limit or whose step was at
    /// its rate limit (empty unless [`Assessor::with_actuator_limits`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub saturated_ticks: Vec<u64>,
    /// The bounds checked.
    pub bounds: Bounds,
}

/// Rows in the window that exceeded each bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct ViolationCounts {
    /// |q - qr| over its bound.
    pub tracking: u64,
    /// |q - q^| over its bound.
    pub observer_angle: u64,
    /// |q' - v^| over its bound.
    pub observer_velocity: u64,
}

/// Accumulates rows into an [`Assessment`].
#[derive(Debug, Clone)]
pub struct Assessor<const N: usize> {
    bounds: Bounds,
    /// The arm's joints n <= N: the figures of the first n are reported.
    joints: usize,
    ticks: u64,
    window_ticks: u64,
    sum_sq: [f64; N],
    track_max: [f64; N],
    track_max_all: [f64; N],
    obs_q_max: [f64; N],
    obs_v_max: [f64; N],
    u_max: [f64; N],
    u_max_window: [f64; N],
    u_prev: Option<[f64; N]>,
    step_max: [f64; N],
    /// The actuators' torque limit and largest step (rate limit x h) per joint.
    limits: Option<([f64; N], [f64; N])>,
    saturated: [u64; N],
    diverged_at: Option<f64>,
    first_violation: Option<Violation>,
    counts: ViolationCounts,
}

impl<const N: usize> Assessor<N> {
    /// An empty assessment against `bounds`.
    pub fn new(bounds: Bounds) -> Self {
        Self {
            bounds,
            joints: N,
            ticks: 0,
            window_ticks: 0,
            sum_sq: [0.0; N],
            track_max: [0.0; N],
            track_max_all: [0.0; N],
            obs_q_max: [0.0; N],
            obs_v_max: [0.0; N],
            u_max: [0.0; N],
            u_max_window: [0.0; N],
            u_prev: None,
            step_max: [0.0; N],
            limits: None,
            saturated: [0; N],
            diverged_at: None,
            first_violation: None,
            counts: ViolationCounts::default(),
        }
    }

    /// The same assessor counting the rows each joint's actuator saturated on: its torque at
    /// `torque_limit`, or its step at `max_step` (the rate limit x h, to the rounding of
    /// `u_{k-1} + rate h`).
    pub fn with_actuator_limits(mut self, torque_limit: [f64; N], max_step: [f64; N]) -> Self {
        self.limits = Some((torque_limit, max_step));
        self
    }

    /// The same assessor of an arm of `n` joints, its rows of the capacity N (entries past n
    /// zero): its figures are of the first n.
    pub fn with_joints(mut self, n: usize) -> Self {
        self.joints = n.min(N);
        self
    }

    /// The same assessor, told the torque the actuators held before the first row (an arm
    /// held at rest by its gravity torque): the first row's torque step counts from it.
    pub fn with_initial_torque(mut self, u0: [f64; N]) -> Self {
        self.u_prev = Some(u0);
        self
    }

    /// True when `t` lies in the bounds window.
    #[inline]
    pub fn in_window(&self, t: f64) -> bool {
        t >= self.bounds.window_start_s && t <= self.bounds.window_end_s
    }

    /// Adds one row.
    pub fn push(&mut self, row: &Row<N>) {
        self.ticks += 1;
        if self.diverged_at.is_none() && row.diverged(self.bounds.divergence_limit) {
            self.diverged_at = Some(row.t);
        }
        let e = row.tracking_error();
        let eq = row.observer_angle_error();
        let ev = row.observer_velocity_error();
        let in_window = self.in_window(row.t);
        if in_window {
            self.window_ticks += 1;
        }
        let mut over = [false; 3];
        for i in 0..N {
            let (ae, aq, av, au) = (e[i].abs(), eq[i].abs(), ev[i].abs(), row.u[i].abs());
            self.track_max_all[i] = nan_max(self.track_max_all[i], ae);
            self.u_max[i] = nan_max(self.u_max[i], au);
            let step = self.u_prev.map(|prev| (row.u[i] - prev[i]).abs());
            if let Some(step) = step {
                self.step_max[i] = nan_max(self.step_max[i], step);
            }
            if let Some((lim, max_step)) = &self.limits {
                let at_rate = step.is_some_and(|s| s >= max_step[i] * (1.0 - 1e-9));
                self.saturated[i] += u64::from(au >= lim[i] || at_rate);
            }
            if !in_window {
                continue;
            }
            self.sum_sq[i] += e[i] * e[i];
            self.track_max[i] = nan_max(self.track_max[i], ae);
            self.obs_q_max[i] = nan_max(self.obs_q_max[i], aq);
            self.obs_v_max[i] = nan_max(self.obs_v_max[i], av);
            self.u_max_window[i] = nan_max(self.u_max_window[i], au);
            let checks = [
                ("tracking_error_rad", ae, self.bounds.tracking_error_rad),
                (
                    "observer_angle_error_rad",
                    aq,
                    self.bounds.observer_angle_error_rad,
                ),
                (
                    "observer_velocity_error_rad_s",
                    av,
                    self.bounds.observer_velocity_error_rad_s,
                ),
            ];
            for (j, (bound, value, limit)) in checks.into_iter().enumerate() {
                // A NaN error is a violation too (it also counts as a divergence).
                if value.is_nan() || value > limit {
                    over[j] = true;
                    if self.first_violation.is_none() {
                        self.first_violation = Some(Violation {
                            t_s: row.t,
                            bound,
                            joint: i + 1,
                            value,
                            limit,
                        });
                    }
                }
            }
        }
        self.counts.tracking += over[0] as u64;
        self.counts.observer_angle += over[1] as u64;
        self.counts.observer_velocity += over[2] as u64;
        self.u_prev = Some(row.u.into());
    }

    /// The assessment of the rows so far.
    pub fn finish(&self) -> Assessment {
        let status = if self.diverged_at.is_some() {
            Status::Diverged
        } else if self.first_violation.is_some() {
            Status::BoundsViolated
        } else if self.window_ticks == 0 {
            Status::Unchecked
        } else {
            Status::Ok
        };
        let n = self.window_ticks.max(1) as f64;
        let j = self.joints;
        Assessment {
            status,
            ticks: self.ticks,
            window_ticks: self.window_ticks,
            diverged_at_s: self.diverged_at,
            first_violation: self.first_violation.clone(),
            violation_ticks: self.counts,
            tracking_rms_rad: self.sum_sq[..j].iter().map(|s| (s / n).sqrt()).collect(),
            tracking_max_rad: self.track_max[..j].to_vec(),
            observer_angle_max_rad: self.obs_q_max[..j].to_vec(),
            observer_velocity_max_rad_s: self.obs_v_max[..j].to_vec(),
            tracking_max_all_rad: self.track_max_all[..j].to_vec(),
            torque_max_n_m: self.u_max[..j].to_vec(),
            torque_max_window_n_m: self.u_max_window[..j].to_vec(),
            torque_step_max_n_m: self.step_max[..j].to_vec(),
            saturated_ticks: if self.limits.is_some() {
                self.saturated[..j].to_vec()
            } else {
                Vec::new()
            },
            bounds: self.bounds,
        }
    }
}

/// The steady-state figures of a run (a scenario's `[steady]` table).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SteadyFigures {
    /// Start of the window of the mean, s.
    pub mean_error_from_s: f64,
    /// End of the window of the mean, s.
    pub mean_error_to_s: f64,
    /// Rows recorded in that window.
    pub mean_error_rows: u64,
    /// Mean |q - qr| per joint over the window, rad (`null` when no row fell in it, e.g. a
    /// run that diverged before).
    pub mean_abs_error_rad: Option<Vec<f64>>,
    /// When eta^ was taken, s.
    pub eta_at_s: f64,
    /// eta^ per joint at that tick, N m (`null` when the run ended before it).
    pub eta_n_m: Option<Vec<f64>>,
}

/// Accumulates [`SteadyFigures`] from the rows of a run, fed in tick order from tick 0.
#[derive(Debug, Clone)]
pub struct SteadyMeter<const N: usize> {
    steady: Steady,
    /// The arm's joints n <= N (see [`Assessor::with_joints`]).
    joints: usize,
    tick: u64,
    rows: u64,
    sum_abs: [f64; N],
    eta: Option<[f64; N]>,
}

impl<const N: usize> SteadyMeter<N> {
    /// An empty meter for the window and time of `steady`.
    pub fn new(steady: Steady) -> Self {
        Self {
            steady,
            joints: N,
            tick: 0,
            rows: 0,
            sum_abs: [0.0; N],
            eta: None,
        }
    }

    /// The same meter of an arm of `n` joints (see [`Assessor::with_joints`]).
    pub fn with_joints(mut self, n: usize) -> Self {
        self.joints = n.min(N);
        self
    }

    /// Adds the row of the next tick.
    pub fn push(&mut self, row: &Row<N>) {
        let s = &self.steady;
        if row.t >= s.mean_error_from_s && row.t <= s.mean_error_to_s {
            self.rows += 1;
            let e = row.tracking_error();
            for i in 0..N {
                self.sum_abs[i] += e[i].abs();
            }
        }
        if self.tick == s.eta_tick {
            self.eta = Some(std::array::from_fn(|i| row.eta[i]));
        }
        self.tick += 1;
    }

    /// The figures of the rows so far.
    pub fn finish(&self) -> SteadyFigures {
        let n = self.rows as f64;
        SteadyFigures {
            mean_error_from_s: self.steady.mean_error_from_s,
            mean_error_to_s: self.steady.mean_error_to_s,
            mean_error_rows: self.rows,
            mean_abs_error_rad: (self.rows > 0)
                .then(|| self.sum_abs[..self.joints].iter().map(|x| x / n).collect()),
            eta_at_s: self.steady.eta_at_s,
            eta_n_m: self.eta.map(|e| e[..self.joints].to_vec()),
        }
    }
}

/// max that lets a NaN through (so a NaN error is never hidden by a smaller finite one).
#[inline]
fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Vector;

    fn bounds() -> Bounds {
        Bounds {
            window_start_s: 1.0,
            window_end_s: 2.0,
            tracking_error_rad: 1e-3,
            observer_angle_error_rad: 1e-3,
            observer_velocity_error_rad_s: 1e-2,
            divergence_limit: 1e8,
        }
    }

    fn row(t: f64, e: f64) -> Row<2> {
        Row {
            t,
            q: Vector::<2>::new(e, 0.0),
            dq: Vector::<2>::zeros(),
            qhat: Vector::<2>::new(e, 0.0),
            dqhat: Vector::<2>::zeros(),
            qr: Vector::<2>::zeros(),
            dqr: Vector::<2>::zeros(),
            u: Vector::<2>::new(1.0, -2.0),
            eta: Vector::<2>::zeros(),
        }
    }

    #[test]
    fn errors_outside_the_window_do_not_violate() {
        let mut a = Assessor::<2>::new(bounds());
        a.push(&row(0.5, 0.5));
        a.push(&row(1.5, 1e-4));
        let r = a.finish();
        assert_eq!(r.status, Status::Ok);
        assert_eq!(r.window_ticks, 1);
        assert_eq!(r.tracking_max_rad[0], 1e-4);
        assert_eq!(r.tracking_max_all_rad[0], 0.5);
        assert_eq!(r.torque_max_n_m, vec![1.0, 2.0]);
    }

    #[test]
    fn the_largest_torque_step_counts_from_the_held_torque_when_known() {
        let with_u = |t: f64, u: [f64; 2]| Row {
            u: Vector::<2>::from(u),
            ..row(t, 0.0)
        };
        let rows = [
            with_u(0.0, [1.0, -2.0]),
            with_u(0.1, [1.5, -2.25]),
            with_u(0.2, [1.25, 1.0]),
        ];
        let mut a = Assessor::<2>::new(bounds());
        rows.iter().for_each(|r| a.push(r));
        // Unknown before the first row: it only seeds the step.
        assert_eq!(a.finish().torque_step_max_n_m, vec![0.5, 3.25]);
        let mut a = Assessor::<2>::new(bounds()).with_initial_torque([-1.0, -2.0]);
        rows.iter().for_each(|r| a.push(r));
        assert_eq!(a.finish().torque_step_max_n_m, vec![2.0, 3.25]);
    }

    #[test]
    fn the_first_violation_is_reported_with_its_time() {
        let mut a = Assessor::<2>::new(bounds());
        a.push(&row(1.2, 2e-3));
        a.push(&row(1.3, 3e-3));
        let r = a.finish();
        assert_eq!(r.status, Status::BoundsViolated);
        let v = r.first_violation.unwrap();
        assert_eq!(
            (v.t_s, v.bound, v.joint, v.value),
            (1.2, "tracking_error_rad", 1, 2e-3)
        );
        assert_eq!(r.violation_ticks.tracking, 2);
        assert_eq!(r.status.exit_code(), 1);
    }

    #[test]
    fn steady_figures_average_the_window_and_take_eta_at_its_tick() {
        let steady = Steady {
            mean_error_from_s: 1.0,
            mean_error_to_s: 1.2,
            eta_at_s: 0.2,
            eta_tick: 2,
        };
        let mut m = SteadyMeter::<2>::new(steady);
        assert_eq!(m.finish().mean_abs_error_rad, None);
        assert_eq!(m.finish().eta_n_m, None);
        for (k, (t, e)) in [
            (0.0, 9.0),
            (0.1, 9.0),
            (0.2, 9.0),
            (1.0, -1e-6),
            (1.2, 3e-6),
            (1.3, 9.0),
        ]
        .into_iter()
        .enumerate()
        {
            let mut r = row(t, e);
            r.eta = Vector::<2>::new(k as f64, -(k as f64));
            m.push(&r);
        }
        let f = m.finish();
        assert_eq!(f.mean_error_rows, 2);
        let mean = f.mean_abs_error_rad.unwrap();
        assert!((mean[0] - 2e-6).abs() < 1e-18 && mean[1] == 0.0, "{mean:?}");
        assert_eq!(f.eta_n_m, Some(vec![2.0, -2.0]));
    }

    #[test]
    fn divergence_wins_and_rms_is_over_the_window() {
        let mut a = Assessor::<2>::new(bounds());
        a.push(&row(1.0, 3e-4));
        a.push(&row(1.1, 4e-4));
        let r = a.finish();
        assert!((r.tracking_rms_rad[0] - (12.5e-8f64).sqrt()).abs() < 1e-15);
        a.push(&row(1.2, f64::NAN));
        let r = a.finish();
        assert_eq!(r.status, Status::Diverged);
        assert_eq!(r.diverged_at_s, Some(1.2));
        assert!(r.tracking_max_rad[0].is_nan());
    }
}
