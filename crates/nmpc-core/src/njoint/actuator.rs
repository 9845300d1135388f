//! Actuators as real as an arm's (issue 24 item 6): per joint a torque limit and a
//! torque-rate limit, the physical set the observer's estimates are saturated to, and the
//! count of ticks each actuator saturated.
//!
//! The paper's law (34) assumes any torque is available at once; its high-gain observer
//! (31) peaks at start-up (q^ and v^ of order e0 / eps for a start error e0), and (34)
//! passes the peak to the torque through K1, K2 and D0: the paper's default run asks for
//! 2.7e7 N m. A real actuator gives at most its effort limit, and changes its torque at
//! most at its rate. The plant applies [`Actuator::apply`] as the physical actuator; the
//! controller knows the same limits, so it commands what the actuator can do, saturates
//! the estimates the law uses to the physical set ([`StateBounds::saturate`], the
//! standard remedy for a high-gain observer's peaking: Esfandiari and Khalil 1992) and
//! stops the disturbance estimator's integration on a joint while its actuator saturates
//! (conditional integration: no wind-up).
//!
//! An absent limit is infinite, and an infinite limit changes nothing, bit for bit: the
//! paper's scenarios keep the paper's unlimited actuators.

use crate::rbd::Model;

use super::{JointVector, State, Torque, MAX_JOINTS};

/// `x` bounded to `[lo, hi]`; NaN stays NaN (a diverged value is not hidden).
#[inline(always)]
fn bound(x: f64, lo: f64, hi: f64) -> f64 {
    if x > hi {
        hi
    } else if x < lo {
        lo
    } else {
        x
    }
}

/// A vector whose first `n` entries are `x` and the rest 0.
fn first(n: usize, x: f64) -> JointVector {
    JointVector::from_fn(|i, _| if i < n { x } else { 0.0 })
}

/// The actuators of `n` joints: per joint a symmetric torque limit |u_i| <= limit_i and a
/// rate limit |u_i(t_k) - u_i(t_{k-1})| <= rate_i h. Infinite where an arm has none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuator {
    /// The number of joints.
    pub n: usize,
    /// Torque limit per joint, N m (N for a prismatic joint); infinite for none.
    pub torque_limit: JointVector,
    /// Torque-rate limit per joint, N m/s; infinite for none.
    pub rate_limit: JointVector,
}

impl Actuator {
    /// Actuators without limits (the paper's).
    pub fn unlimited(n: usize) -> Self {
        Self::new(n, &[], &[])
    }

    /// Actuators of `n` joints with the limits given (a missing entry is no limit).
    pub fn new(n: usize, torque_limit: &[f64], rate_limit: &[f64]) -> Self {
        assert!(n <= MAX_JOINTS, "more than {MAX_JOINTS} joints");
        let take = |l: &[f64], i: usize| {
            if i < n {
                l.get(i).copied().unwrap_or(f64::INFINITY)
            } else {
                0.0
            }
        };
        Self {
            n,
            torque_limit: JointVector::from_fn(|i, _| take(torque_limit, i)),
            rate_limit: JointVector::from_fn(|i, _| take(rate_limit, i)),
        }
    }

    /// The actuators a tree's URDF describes: each joint's effort as its torque limit
    /// (infinite where the file gives none), and `rate_limit` per joint (a scenario's key:
    /// a URDF has no torque rate).
    pub fn from_model(model: &Model, rate_limit: &[f64]) -> Self {
        let effort: Vec<f64> = model
            .joints()
            .iter()
            .map(|j| j.limits.effort.unwrap_or(f64::INFINITY))
            .collect();
        Self::new(model.nv(), &effort, rate_limit)
    }

    /// Whether any joint has a finite limit.
    pub fn is_limited(&self) -> bool {
        (0..self.n).any(|i| self.torque_limit[i].is_finite() || self.rate_limit[i].is_finite())
    }

    /// `x` within the torque limits, joint by joint (NaN stays NaN; identity when
    /// unlimited).
    #[inline]
    pub fn bound_torque(&self, x: &JointVector) -> JointVector {
        let mut out = *x;
        for i in 0..self.n {
            out[i] = bound(x[i], -self.torque_limit[i], self.torque_limit[i]);
        }
        out
    }

    /// The torque an actuator that held `prev` over the last period gives for the command
    /// `cmd` over the next one (period `h`): `cmd` bounded per joint to
    /// `[max(-limit, prev - rate h), min(limit, prev + rate h)]`, and which joints the
    /// bound changed (saturated). With no limits it is `cmd`, bit for bit. A NaN `prev`
    /// (a diverged command before) bounds nothing by rate; a NaN `cmd` stays NaN (the
    /// plant's command gate refuses it before an actuator sees it).
    #[inline]
    pub fn apply(&self, prev: &JointVector, cmd: &JointVector, h: f64) -> Torque {
        let mut u = *cmd;
        let mut clipped = [false; MAX_JOINTS];
        for i in 0..self.n {
            let step = self.rate_limit[i] * h;
            let lo = (-self.torque_limit[i]).max(prev[i] - step);
            let hi = self.torque_limit[i].min(prev[i] + step);
            u[i] = bound(cmd[i], lo, hi);
            clipped[i] = u[i] != cmd[i] && !cmd[i].is_nan();
        }
        Torque { u, clipped }
    }
}

/// The physical set of an arm's states: per joint a position range and a speed limit,
/// infinite where an arm has none (a continuous joint's position).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateBounds {
    /// The number of joints.
    pub n: usize,
    /// The lowest position per joint, rad (m for a prismatic joint).
    pub q_lo: JointVector,
    /// The highest position per joint.
    pub q_hi: JointVector,
    /// The speed limit per joint, rad/s (m/s).
    pub v_max: JointVector,
}

impl StateBounds {
    /// No bounds.
    pub fn unbounded(n: usize) -> Self {
        assert!(n <= MAX_JOINTS, "more than {MAX_JOINTS} joints");
        Self {
            n,
            q_lo: first(n, f64::NEG_INFINITY),
            q_hi: first(n, f64::INFINITY),
            v_max: first(n, f64::INFINITY),
        }
    }

    /// The position and velocity limits of a tree's URDF (none: unbounded), each widened
    /// by `margin` (a fraction of the range; 0 for the limits as written): the estimates
    /// of an arm that is at its limit must not be cut below its state.
    pub fn from_model(model: &Model, margin: f64) -> Self {
        let mut b = Self::unbounded(model.nv());
        for (i, j) in model.joints().iter().enumerate() {
            if let Some([lo, hi]) = j.limits.position {
                let w = (hi - lo) * margin;
                b.q_lo[i] = lo - w;
                b.q_hi[i] = hi + w;
            }
            if let Some(v) = j.limits.velocity {
                b.v_max[i] = v * (1.0 + margin);
            }
        }
        b
    }

    /// `x` saturated to the set, joint by joint: what the law (34) and the estimators
    /// (35)/(36) use instead of the observer's raw estimate, so that the observer's
    /// peaking reaches neither the torque nor eta^. The observer keeps its own state
    /// (saturating that would change its error dynamics, (32)). Identity when unbounded.
    #[inline]
    pub fn saturate(&self, x: &State) -> State {
        let mut s = *x;
        for i in 0..self.n {
            s.q[i] = bound(x.q[i], self.q_lo[i], self.q_hi[i]);
            s.v[i] = bound(x.v[i], -self.v_max[i], self.v_max[i]);
        }
        s
    }
}

/// How many ticks each joint's actuator saturated, of how many.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SaturationCount {
    /// Ticks counted.
    pub ticks: u64,
    /// Per joint, ticks on which its actuator saturated.
    pub saturated: [u64; MAX_JOINTS],
}

impl SaturationCount {
    /// Counts one tick with the joints `clipped` saturated.
    #[inline]
    pub fn record(&mut self, clipped: &[bool; MAX_JOINTS]) {
        self.ticks += 1;
        for (n, &c) in self.saturated.iter_mut().zip(clipped) {
            *n += u64::from(c);
        }
    }

    /// The share of ticks on which joint `i` saturated (0 before any tick).
    pub fn share(&self, i: usize) -> f64 {
        if self.ticks == 0 {
            0.0
        } else {
            self.saturated[i] as f64 / self.ticks as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(x: &[f64]) -> JointVector {
        let mut out = JointVector::zeros();
        out.as_mut_slice()[..x.len()].copy_from_slice(x);
        out
    }

    #[test]
    fn the_actuator_bounds_the_torque_and_its_rate() {
        let a = Actuator::new(3, &[87.0, 12.0, 12.0], &[1000.0, 1000.0, 1000.0]);
        let prev = v(&[86.95, 0.0, -5.0]);
        let t = a.apply(&prev, &v(&[200.0, 0.05, -5.3]), 1e-4);
        // Joint 0 at its torque limit, joint 1 within one step, joint 2 one step of 0.1.
        assert_eq!(t.u, v(&[87.0, 0.05, -5.1]));
        assert_eq!(t.clipped[..3], [true, false, true]);
        let t = a.apply(&prev, &v(&[-1e9, f64::NAN, -5.0]), 1e-4);
        assert_eq!(t.u[0], 86.95 - 0.1);
        assert!(
            t.u[1].is_nan() && !t.clipped[1],
            "NaN passes, for the gate to refuse"
        );
        let eta = a.bound_torque(&v(&[-100.0, 5.0, f64::NAN]));
        assert_eq!(eta.as_slice()[..2], [-87.0, 5.0]);
        assert!(eta[2].is_nan());
        // A NaN before bounds nothing by rate.
        let t = a.apply(&v(&[f64::NAN, 0.0, 0.0]), &v(&[-50.0, 0.0, 0.0]), 1e-4);
        assert_eq!((t.u[0], t.clipped[0]), (-50.0, false));
    }

    #[test]
    fn no_limits_change_nothing_bit_for_bit() {
        let a = Actuator::unlimited(2);
        assert!(!a.is_limited());
        for cmd in [v(&[2.7e7, -1e-300]), v(&[-0.0, f64::INFINITY])] {
            let t = a.apply(&v(&[1.0, -3.0]), &cmd, 1e-4);
            assert_eq!(t.u.map(f64::to_bits), cmd.map(f64::to_bits));
            assert_eq!(t.clipped, [false; MAX_JOINTS]);
        }
        let b = StateBounds::unbounded(2);
        let x = State {
            q: v(&[1e9, -0.0]),
            v: v(&[f64::NAN, -1e9]),
        };
        let s = b.saturate(&x);
        assert_eq!(s.q.map(f64::to_bits), x.q.map(f64::to_bits));
        assert_eq!(s.v.map(f64::to_bits), x.v.map(f64::to_bits));
    }

    #[test]
    fn estimates_are_saturated_to_the_physical_set() {
        let b = StateBounds {
            n: 2,
            q_lo: v(&[-1.0, f64::NEG_INFINITY]),
            q_hi: v(&[1.0, f64::INFINITY]),
            v_max: v(&[2.0, 3.0]),
        };
        let s = b.saturate(&State {
            q: v(&[1.5, -40.0]),
            v: v(&[-100.0, 2.5]),
        });
        assert_eq!((s.q, s.v), (v(&[1.0, -40.0]), v(&[-2.0, 2.5])));
    }

    #[test]
    fn the_share_of_saturated_ticks_is_per_joint() {
        let mut c = SaturationCount::default();
        assert_eq!(c.share(0), 0.0);
        let mut f = [false; MAX_JOINTS];
        c.record(&f);
        f[1] = true;
        c.record(&f);
        c.record(&f);
        f[0] = true;
        c.record(&f);
        assert_eq!(
            (c.ticks, c.share(0), c.share(1), c.share(2)),
            (4, 0.25, 0.75, 0.0)
        );
    }
}
