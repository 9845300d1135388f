//! The true arm (12) and its integrator (docs/design.md section 5 step 6).

use crate::model::{solve, ArmModel, Friction};
use crate::Vector;

/// The simulated true arm: a model, its friction and its state.
#[derive(Debug, Clone)]
pub struct ArmPlant<const N: usize, M> {
    /// The true (possibly mismatched) model.
    pub model: M,
    /// The true friction.
    pub friction: Friction<N>,
    /// Joint angles q, rad.
    pub q: Vector<N>,
    /// Joint velocities q', rad/s.
    pub dq: Vector<N>,
}

impl<const N: usize, M: ArmModel<N>> ArmPlant<N, M> {
    /// q'' = D(q)^-1 (tau - C(q, q') q' - G(q) - Fr(q')) with tau = u + b.
    #[inline(always)]
    pub fn acceleration(&self, q: &Vector<N>, dq: &Vector<N>, tau: &Vector<N>) -> Vector<N> {
        let dy = self.model.dynamics(q, dq);
        solve(&dy.d, &(tau - dy.c * dq - dy.g - self.friction.torque(dq)))
            .unwrap_or_else(|| Vector::repeat(f64::NAN))
    }

    /// Integrates over one period `h` with `tau` held (zero-order hold), with `substeps`
    /// classical RK4 steps of h / substeps; friction is evaluated at every stage.
    #[inline]
    pub fn advance(&mut self, tau: &Vector<N>, h: f64, substeps: u32) {
        let dt = h / substeps as f64;
        let (mut q, mut v) = (self.q, self.dq);
        for _ in 0..substeps {
            let a1 = self.acceleration(&q, &v, tau);
            let (q2, v2) = (q + v * (0.5 * dt), v + a1 * (0.5 * dt));
            let a2 = self.acceleration(&q2, &v2, tau);
            let (q3, v3) = (q + v2 * (0.5 * dt), v + a2 * (0.5 * dt));
            let a3 = self.acceleration(&q3, &v3, tau);
            let (q4, v4) = (q + v3 * dt, v + a3 * dt);
            let a4 = self.acceleration(&q4, &v4, tau);
            q += (v + (v2 + v3) * 2.0 + v4) * (dt / 6.0);
            v += (a1 + (a2 + a3) * 2.0 + a4) * (dt / 6.0);
        }
        self.q = q;
        self.dq = v;
    }

    /// Total energy (kinetic plus potential), J.
    pub fn energy(&self) -> f64 {
        self.model.kinetic_energy(&self.q, &self.dq) + self.model.potential_energy(&self.q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TwoLinkArm;

    #[test]
    fn energy_is_conserved_without_torque_or_friction() {
        for model in [TwoLinkArm::paper_nominal(), TwoLinkArm::paper_mismatched()] {
            let mut p = ArmPlant {
                model,
                friction: Friction::none(),
                q: Vector::<2>::new(0.3, 1.0),
                dq: Vector::<2>::new(0.5, -1.0),
            };
            let e0 = p.energy();
            let mut worst: f64 = 0.0;
            // 5 s of a swinging double pendulum at the plant's rate.
            for _ in 0..50_000 {
                p.advance(&Vector::zeros(), 1e-4, 10);
                worst = worst.max((p.energy() - e0).abs());
            }
            assert!(
                worst < 1e-9 * e0.abs().max(1.0),
                "energy drift {worst} J of {e0} J"
            );
            assert!(p.dq.abs().max() > 0.1, "it did move");
        }
    }

    #[test]
    fn friction_dissipates_energy() {
        let mut p = ArmPlant {
            model: TwoLinkArm::paper_nominal(),
            friction: Friction {
                coulomb: Vector::<2>::new(5.0, 5.0),
                viscous: Vector::<2>::new(5.0, 5.0),
            },
            q: Vector::<2>::new(0.3, 1.0),
            dq: Vector::<2>::new(0.5, -1.0),
        };
        let mut last = p.energy();
        for _ in 0..200 {
            p.advance(&Vector::zeros(), 1e-4, 10);
            let e = p.energy();
            assert!(e <= last + 1e-12, "energy rose from {last} to {e}");
            last = e;
        }
    }

    #[test]
    fn gravity_compensation_holds_the_arm() {
        let model = TwoLinkArm::paper_mismatched();
        let q = Vector::<2>::new(0.7, -0.4);
        let g = model.dynamics(&q, &Vector::zeros()).g;
        let mut p = ArmPlant {
            model,
            friction: Friction::none(),
            q,
            dq: Vector::zeros(),
        };
        for _ in 0..1000 {
            p.advance(&g, 1e-4, 10);
        }
        assert!((p.q - q).abs().max() < 1e-12);
    }
}
