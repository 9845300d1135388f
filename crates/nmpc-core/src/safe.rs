//! The plant's safe state: what it applies after `safe_after_ticks` consecutive ticks without
//! a valid command, and how it leaves it (on the first valid command).
//!
//! Before the safe state, a tick without a valid command holds the last valid torque (the
//! [`CommandGate`](crate::gate::CommandGate)); from the `safe_after_ticks`-th such tick on,
//! the plant applies its [`SafeMode`]:
//! - `hold`: the last valid torque, still;
//! - `gravity-damping`: `G0(q) - K_d q'` from the nominal model (the arm carries its own
//!   weight and comes to rest), clipped to the torque limit;
//! - `zero-torque`: nothing.
//!
//! A skipped tick (the plant woke a period or more late and awaited no command) is not the
//! controller's silence: the plant holds over skipped ticks, and enters its safe state only
//! after `safe_after_skipped_ticks` of them in a row (or when the ticks that did await a
//! command reach `safe_after_ticks`).
//!
//! The plant never holds a torque beyond its hold limit (`safety.hold_limit_n_m`): when the
//! last valid torque is bigger on any joint (the start-up transient's torques are about
//! 1e7 N m, and held for a few ticks they would throw the arm off), a tick without a valid
//! command enters the safe state at once. With `hold` as the safe mode, the held torque is
//! clipped to the hold limit.
//!
//! The eta^ passed on with a safe torque is the last valid command's: the disturbance
//! estimate is still the best the loop has, so the observer (which models `u + eta^`) and a
//! restarted controller (which resumes its estimator from it) keep it.

use crate::gate::Applied;
use crate::model::ArmModel;
use crate::safety::SafeMode;
use crate::{Vector, JOINTS};

/// What the safe state asks of the nominal model: G0(q) (`gravity-damping`) and
/// G0(q) + C0(q, q') q' - D0(q) q' / tau_b (`brake`).
pub trait SafeDynamics<const N: usize> {
    /// G0(q).
    fn gravity(&mut self, q: &Vector<N>) -> Vector<N>;
    /// G0(q) + C0(q, q') q' - D0(q) q' / tau_s.
    fn brake(&mut self, q: &Vector<N>, dq: &Vector<N>, tau_s: f64) -> Vector<N>;
}

impl<const N: usize, M: ArmModel<N>> SafeDynamics<N> for M {
    #[inline]
    fn gravity(&mut self, q: &Vector<N>) -> Vector<N> {
        self.dynamics(q, &Vector::zeros()).g
    }

    #[inline]
    fn brake(&mut self, q: &Vector<N>, dq: &Vector<N>, tau_s: f64) -> Vector<N> {
        let dy = self.dynamics(q, dq);
        dy.g + dy.c * dq - dy.d * dq / tau_s
    }
}

/// The plant's state as to its commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlantMode {
    /// Command `k` applied.
    Normal,
    /// No valid command for fewer than `safe_after_ticks` ticks: the last valid torque held.
    Holding,
    /// The safe state.
    Safe,
}

/// What the plant applies for one tick after the safety check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeOutput<const N: usize> {
    /// The torque to integrate, N m.
    pub u: Vector<N>,
    /// The eta^ passed on with it, N m.
    pub eta: Vector<N>,
    /// The mode of this tick.
    pub mode: PlantMode,
    /// Consecutive ticks without a valid command, this one included (0 when applied).
    pub streak: u32,
}

/// Counts ticks without a valid command and switches to the safe state.
#[derive(Debug, Clone)]
pub struct SafeSupervisor<const N: usize> {
    after: u32,
    mode: SafeMode,
    damping: Vector<N>,
    torque_limit: Option<Vector<N>>,
    hold_limit: Vector<N>,
    /// tau_b of `brake`, s.
    brake_time_constant_s: f64,
    /// The largest torque applied on any joint, N m (the gate's divergence limit).
    applied_limit: f64,
    streak: u32,
    /// In the safe state now (entered after `after` ticks, or at once for an unholdable torque).
    safe: bool,
    /// Skipped ticks in a row after which the safe state is entered (the plant's own stall).
    after_skipped: u32,
    /// Ticks without a valid command in the current streak that awaited one (not skipped).
    awaited: u32,
    /// Skipped ticks in a row in the current streak.
    skipped: u32,
    /// Ticks spent in the safe state.
    pub safe_ticks: u64,
    /// Times the safe state was entered.
    pub entries: u64,
}

impl SafeSupervisor<JOINTS> {
    /// The supervisor of a scenario's `[safety]` (and torque limit).
    pub fn for_scenario(s: &crate::Scenario) -> Self {
        Self::of_safety(
            s,
            s.safety.damping,
            s.safety.hold_limit,
            s.controller.torque_limit,
        )
    }
}

impl<const N: usize> SafeSupervisor<N> {
    /// The supervisor of a scenario's `[safety]` (its ticks, mode, brake and divergence
    /// limit) with the arm's `damping`, hold limit and torque limit per joint.
    pub fn of_safety(
        s: &crate::Scenario,
        damping: Vector<N>,
        hold_limit: Vector<N>,
        torque_limit: Option<Vector<N>>,
    ) -> Self {
        let sf = &s.safety;
        Self::new(sf.safe_after_ticks, sf.safe_mode, damping, torque_limit)
            .with_hold_limit(hold_limit)
            .with_skipped_limit(sf.safe_after_skipped_ticks)
            .with_brake_time_constant(sf.brake_time_constant_s)
            .with_applied_limit(s.bounds.divergence_limit)
    }

    /// A supervisor entering `mode` after `after` ticks (>= 1) without a valid command.
    pub fn new(
        after: u32,
        mode: SafeMode,
        damping: Vector<N>,
        torque_limit: Option<Vector<N>>,
    ) -> Self {
        Self {
            after: after.max(1),
            mode,
            damping,
            torque_limit,
            hold_limit: Vector::repeat(f64::INFINITY),
            brake_time_constant_s: 2e-4,
            applied_limit: f64::INFINITY,
            streak: 0,
            safe: false,
            after_skipped: after.max(1),
            awaited: 0,
            skipped: 0,
            safe_ticks: 0,
            entries: 0,
        }
    }

    /// The same supervisor entering its safe state only after `after` skipped ticks in a row
    /// (>= 1; by default as many as for missed commands): a skipped tick awaited no command,
    /// so it is not the controller's silence but the plant's own stall.
    pub fn with_skipped_limit(mut self, after: u32) -> Self {
        self.after_skipped = after.max(1);
        self
    }

    /// The same supervisor with a hold limit (per joint, N m; none by default): a held torque
    /// beyond it enters the safe state at once.
    pub fn with_hold_limit(mut self, hold_limit: Vector<N>) -> Self {
        self.hold_limit = hold_limit;
        self
    }

    /// The same supervisor with `brake`'s time constant tau_b (s; 2e-4 by default).
    pub fn with_brake_time_constant(mut self, tau_s: f64) -> Self {
        self.brake_time_constant_s = tau_s;
        self
    }

    /// True when `u` may be held: within the hold limit on every joint.
    fn holdable(&self, u: &Vector<N>) -> bool {
        u.iter()
            .zip(self.hold_limit.iter())
            .all(|(x, l)| x.abs() <= *l)
    }

    /// `u` clipped to the torque limit, if any.
    fn clip(&self, mut u: Vector<N>) -> Vector<N> {
        if let Some(lim) = &self.torque_limit {
            for (x, l) in u.iter_mut().zip(lim.iter()) {
                *x = x.clamp(-l, *l);
            }
        }
        // No torque the plant applies goes beyond what its gate would let through (the
        // divergence limit; the brake of a far-gone arm asks for more), and none is NaN.
        for x in u.iter_mut() {
            *x = if x.is_nan() {
                0.0
            } else {
                x.clamp(-self.applied_limit, self.applied_limit)
            };
        }
        u
    }

    /// The same supervisor never applying more than `limit` N m on any joint (the gate's
    /// divergence limit; none by default).
    pub fn with_applied_limit(mut self, limit: f64) -> Self {
        self.applied_limit = limit.abs();
        self
    }

    /// The torque of this tick from the gate's verdict and the arm's state `(q, q')`.
    #[inline]
    pub fn step<M: SafeDynamics<N>>(
        &mut self,
        model: &mut M,
        gate: &Applied<N>,
        q: &Vector<N>,
        dq: &Vector<N>,
    ) -> SafeOutput<N> {
        if gate.held.is_none() {
            self.streak = 0;
            self.awaited = 0;
            self.skipped = 0;
            self.safe = false;
            return SafeOutput {
                u: gate.u,
                eta: gate.eta,
                mode: PlantMode::Normal,
                streak: 0,
            };
        }
        let was_safe = self.safe;
        self.streak = self.streak.saturating_add(1);
        if gate.held == Some(crate::gate::Reject::Skipped) {
            self.skipped = self.skipped.saturating_add(1);
        } else {
            self.awaited = self.awaited.saturating_add(1);
        }
        let due = self.awaited >= self.after || self.skipped >= self.after_skipped;
        if !due && !was_safe && self.holdable(&gate.u) {
            return SafeOutput {
                u: gate.u,
                eta: gate.eta,
                mode: PlantMode::Holding,
                streak: self.streak,
            };
        }
        if !was_safe {
            self.entries += 1;
            self.safe = true;
        }
        self.safe_ticks += 1;
        let u = match self.mode {
            SafeMode::Hold => gate.u.zip_map(&self.hold_limit, |x, l| x.clamp(-l, l)),
            SafeMode::ZeroTorque => Vector::zeros(),
            SafeMode::GravityDamping => {
                let g = model.gravity(q);
                self.clip(g - self.damping.component_mul(dq))
            }
            SafeMode::Brake => {
                let brake = model.brake(q, dq, self.brake_time_constant_s);
                self.clip(brake)
            }
        };
        SafeOutput {
            u,
            eta: gate.eta,
            mode: PlantMode::Safe,
            streak: self.streak,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gate::Reject;
    use crate::model::TwoLinkArm;

    fn held(u: Vector<2>) -> Applied<2> {
        Applied {
            u,
            eta: Vector::<2>::new(1.0, 2.0),
            held: Some(Reject::Missing),
        }
    }

    #[test]
    fn enters_after_the_configured_ticks_and_leaves_on_a_valid_command() {
        let mut arm = TwoLinkArm::paper_nominal();
        let damping = Vector::<2>::new(5.0, 3.0);
        let mut s = SafeSupervisor::new(3, SafeMode::GravityDamping, damping, None);
        let q = Vector::<2>::new(0.3, -0.2);
        let dq = Vector::<2>::new(1.0, -2.0);
        let last = Vector::<2>::new(7.0, 8.0);
        let a = s.step(&mut arm, &held(last), &q, &dq);
        assert_eq!((a.mode, a.streak, a.u), (PlantMode::Holding, 1, last));
        let a = s.step(&mut arm, &held(last), &q, &dq);
        assert_eq!((a.mode, a.streak), (PlantMode::Holding, 2));
        let a = s.step(&mut arm, &held(last), &q, &dq);
        assert_eq!((a.mode, a.streak), (PlantMode::Safe, 3));
        let g = arm.dynamics(&q, &Vector::zeros()).g;
        assert_eq!(a.u, g - Vector::<2>::new(5.0, -6.0));
        // The disturbance estimate is passed on unchanged.
        assert_eq!(a.eta, Vector::<2>::new(1.0, 2.0));
        assert_eq!(s.step(&mut arm, &held(last), &q, &dq).mode, PlantMode::Safe);
        assert_eq!((s.entries, s.safe_ticks), (1, 2));
        let ok = Applied {
            u: Vector::<2>::new(-1.0, 1.0),
            eta: Vector::zeros(),
            held: None,
        };
        let a = s.step(&mut arm, &ok, &q, &dq);
        assert_eq!((a.mode, a.streak, a.u), (PlantMode::Normal, 0, ok.u));
        // One missing command after leaving is a hold again, not the safe state.
        assert_eq!(
            s.step(&mut arm, &held(ok.u), &q, &dq).mode,
            PlantMode::Holding
        );
    }

    #[test]
    fn skipped_ticks_hold_until_their_own_limit() {
        let mut arm = TwoLinkArm::paper_nominal();
        let (q, dq) = (Vector::<2>::new(0.1, 0.0), Vector::<2>::new(1.0, 0.0));
        let mut s = SafeSupervisor::new(3, SafeMode::GravityDamping, Vector::repeat(5.0), None)
            .with_skipped_limit(5);
        let last = Vector::<2>::new(120.0, 20.0);
        let skipped = Applied {
            u: last,
            eta: Vector::zeros(),
            held: Some(Reject::Skipped),
        };
        for n in 1..5 {
            let a = s.step(&mut arm, &skipped, &q, &dq);
            assert_eq!((a.mode, a.streak, a.u), (PlantMode::Holding, n, last));
        }
        assert_eq!(s.step(&mut arm, &skipped, &q, &dq).mode, PlantMode::Safe);
        // Awaited commands missing count on their own: 3 of them (skipped ones in between
        // not counting) enter the safe state.
        let mut s = SafeSupervisor::new(3, SafeMode::GravityDamping, Vector::repeat(5.0), None)
            .with_skipped_limit(100);
        let steps = [held(last), skipped, held(last), skipped];
        for h in &steps {
            assert_eq!(s.step(&mut arm, h, &q, &dq).mode, PlantMode::Holding);
        }
        assert_eq!(s.step(&mut arm, &held(last), &q, &dq).mode, PlantMode::Safe);
    }

    #[test]
    fn a_torque_beyond_the_hold_limit_is_never_held() {
        let mut arm = TwoLinkArm::paper_nominal();
        let (q, dq) = (Vector::<2>::new(0.1, 0.0), Vector::<2>::new(2.0, 0.0));
        let damping = Vector::<2>::new(5.0, 5.0);
        let limit = Vector::<2>::new(1000.0, 1000.0);
        let mut s =
            SafeSupervisor::new(10, SafeMode::GravityDamping, damping, None).with_hold_limit(limit);
        // The start-up transient's torque: the first tick without a command is safe already.
        let big = Vector::<2>::new(2.7e7, 100.0);
        let a = s.step(&mut arm, &held(big), &q, &dq);
        let g = arm.dynamics(&q, &Vector::zeros()).g;
        assert_eq!((a.mode, a.streak), (PlantMode::Safe, 1));
        assert_eq!(a.u, g - damping.component_mul(&dq));
        assert_eq!((s.entries, s.safe_ticks), (1, 1));
        // It stays safe (one entry) until a valid command, then a holdable torque is held.
        assert_eq!(s.step(&mut arm, &held(big), &q, &dq).mode, PlantMode::Safe);
        assert_eq!(s.entries, 1);
        let ok = Applied {
            u: Vector::<2>::new(120.0, -1000.0),
            eta: Vector::zeros(),
            held: None,
        };
        assert_eq!(s.step(&mut arm, &ok, &q, &dq).mode, PlantMode::Normal);
        let a = s.step(&mut arm, &held(ok.u), &q, &dq);
        assert_eq!((a.mode, a.u), (PlantMode::Holding, ok.u));
        // safe_mode = hold clips the held torque to the hold limit.
        let mut h = SafeSupervisor::new(3, SafeMode::Hold, damping, None).with_hold_limit(limit);
        let a = h.step(&mut arm, &held(Vector::<2>::new(-5e6, 7.0)), &q, &dq);
        assert_eq!(
            (a.mode, a.u),
            (PlantMode::Safe, Vector::<2>::new(-1000.0, 7.0))
        );
    }

    #[test]
    fn the_brake_is_the_nominal_inverse_dynamics_of_a_velocity_decay() {
        let mut arm = TwoLinkArm::paper_nominal();
        let (q, dq) = (Vector::<2>::new(0.4, -0.3), Vector::<2>::new(100.0, -80.0));
        let tau = 5e-4;
        let mut s = SafeSupervisor::new(1, SafeMode::Brake, Vector::repeat(5.0), None)
            .with_brake_time_constant(tau);
        let a = s.step(&mut arm, &held(Vector::<2>::new(7.0, 8.0)), &q, &dq);
        let dy = arm.dynamics(&q, &dq);
        assert_eq!(a.mode, PlantMode::Safe);
        assert_eq!(a.u, dy.g + dy.c * dq - dy.d * dq / tau);
        // q'' = D0^-1 (u - C0 q' - G0) = -q' / tau on the nominal arm.
        let acc = arm.acceleration(&q, &dq, &a.u).unwrap();
        assert!((acc + dq / tau).abs().max() < 1e-6 * (dq / tau).abs().max());
        // At rest it is gravity compensation alone.
        let a = s.step(&mut arm, &held(Vector::zeros()), &q, &Vector::zeros());
        assert_eq!(a.u, arm.dynamics(&q, &Vector::zeros()).g);
        // Clipped to the torque limit like the other modes.
        let lim = Vector::<2>::new(50.0, 50.0);
        let mut c = SafeSupervisor::new(1, SafeMode::Brake, Vector::repeat(5.0), Some(lim));
        let a = c.step(&mut arm, &held(Vector::zeros()), &q, &dq);
        // D0 q' / tau is (1.2e7, 5.4e5) N m here: both joints at the limit, braking.
        assert_eq!(a.u, Vector::<2>::new(-50.0, -50.0));
        // Without a torque limit, never beyond the applied (divergence) limit.
        let mut d = SafeSupervisor::new(1, SafeMode::Brake, Vector::repeat(5.0), None)
            .with_brake_time_constant(tau)
            .with_applied_limit(1e6);
        let a = d.step(&mut arm, &held(Vector::zeros()), &q, &dq);
        assert_eq!(a.u[0], -1e6);
    }

    /// The brake stops a joint the law set turning at 100 rad/s within a few time constants,
    /// on the true (mismatched, rubbing) arm with the torque held over each 0.1 ms period as
    /// the plant holds it, and the arm travels about q' tau_b meanwhile; the old
    /// gravity-damping lets it run on for radians.
    #[test]
    fn the_brake_stops_a_fast_joint_within_a_few_time_constants() {
        use crate::model::Friction;
        use crate::plant::ArmPlant;
        let nominal = TwoLinkArm::paper_nominal();
        let (h, tau) = (1e-4, 2e-4);
        let run = |mode: SafeMode, ticks: u32| {
            let mut arm = ArmPlant {
                model: TwoLinkArm::paper_mismatched(),
                friction: Friction {
                    coulomb: Vector::repeat(5.0),
                    viscous: Vector::repeat(5.0),
                },
                q: Vector::<2>::new(0.2, 0.1),
                dq: Vector::<2>::new(100.0, -100.0),
            };
            let q0 = arm.q;
            let mut s = SafeSupervisor::new(1, mode, Vector::repeat(5.0), None)
                .with_brake_time_constant(tau);
            for _ in 0..ticks {
                let u = s
                    .step(&mut { nominal }, &held(Vector::zeros()), &arm.q, &arm.dq)
                    .u;
                // 10 N m of unknown disturbance on top.
                arm.advance(&(u + Vector::repeat(10.0)), h, 10);
            }
            (arm.dq.abs().max(), (arm.q - q0).abs().max())
        };
        // 20 time constants: 4 ms.
        let (speed, travel) = run(SafeMode::Brake, 40);
        assert!(speed < 1e-2, "{speed} rad/s left");
        assert!(travel < 1.5 * 100.0 * tau, "travelled {travel} rad");
        let (speed, travel) = run(SafeMode::GravityDamping, 40);
        assert!(speed > 50.0 && travel > 0.2, "{speed} rad/s, {travel} rad");
    }

    #[test]
    fn hold_and_zero_modes_and_the_limit() {
        let mut arm = TwoLinkArm::paper_nominal();
        let (q, dq) = (Vector::<2>::new(0.5, 0.5), Vector::<2>::new(0.0, 0.0));
        let last = Vector::<2>::new(7.0, 8.0);
        let mut hold = SafeSupervisor::new(1, SafeMode::Hold, Vector::<2>::zeros(), None);
        let a = hold.step(&mut arm, &held(last), &q, &dq);
        assert_eq!((a.mode, a.u), (PlantMode::Safe, last));
        let mut zero = SafeSupervisor::new(1, SafeMode::ZeroTorque, Vector::<2>::zeros(), None);
        assert_eq!(
            zero.step(&mut arm, &held(last), &q, &dq).u,
            Vector::<2>::zeros()
        );
        let lim = Vector::<2>::new(0.5, 0.5);
        let mut g =
            SafeSupervisor::new(1, SafeMode::GravityDamping, Vector::<2>::zeros(), Some(lim));
        let a = g.step(&mut arm, &held(last), &q, &dq);
        assert!(a.u.iter().all(|x| x.abs() <= 0.5), "{:?}", a.u);
    }
}
