//! The analytic NMPC law (9)-(10), its robust form (15) and its state-estimate form (34).

use crate::model::ArmModel;
use crate::reference::RefPoint;
use crate::Vector;

/// The gains of the analytic NMPC law for a prediction horizon T = T2 - T1 (10):
/// k1 = 10 / (3 T^2), k2 = 5 / (2 T).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NmpcGains {
    /// k1, 1/s^2.
    pub k1: f64,
    /// k2, 1/s.
    pub k2: f64,
}

impl NmpcGains {
    /// Gains from the horizon T in seconds (10). The paper's T = 1e-3 s gives
    /// k1 = 3.333e6 and k2 = 2500.
    pub fn from_horizon(horizon_s: f64) -> Self {
        Self {
            k1: 10.0 / (3.0 * horizon_s * horizon_s),
            k2: 5.0 / (2.0 * horizon_s),
        }
    }

    /// The tracking-error state matrix A1 = [0 I; -K1 -K2] of (17) for `n` joints.
    pub fn a1(&self, n: usize) -> nalgebra::DMatrix<f64> {
        let mut a = nalgebra::DMatrix::zeros(2 * n, 2 * n);
        for i in 0..n {
            a[(i, n + i)] = 1.0;
            a[(n + i, i)] = -self.k1;
            a[(n + i, n + i)] = -self.k2;
        }
        a
    }
}

/// A torque command and whether each joint was clipped by the torque limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Torque<const N: usize> {
    /// The torque to apply, N m (already clipped).
    pub u: Vector<N>,
    /// Per joint: the unclipped torque exceeded the limit.
    pub clipped: [bool; N],
}

/// The analytic NMPC controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nmpc<const N: usize> {
    /// The law's gains.
    pub gains: NmpcGains,
    /// Optional per-joint symmetric torque limit, N m.
    pub torque_limit: Option<Vector<N>>,
}

impl<const N: usize> Nmpc<N> {
    /// The control law (34) on estimates (q^, v^) with the nominal model `model`:
    ///
    /// u = D0(q^) (qr'' - k1 (q^ - qr) - k2 (v^ - qr')) + C0(q^, v^) v^ + G0(q^) - eta^,
    ///
    /// clipped per joint when a limit is set.
    #[inline]
    pub fn torque<M: ArmModel<N>>(
        &self,
        model: &M,
        qhat: &Vector<N>,
        vhat: &Vector<N>,
        r: &RefPoint<N>,
        eta: &Vector<N>,
    ) -> Torque<N> {
        let dy = model.dynamics(qhat, vhat);
        let e_q = qhat - r.q;
        let e_v = vhat - r.dq;
        let acc = r.ddq - e_q * self.gains.k1 - e_v * self.gains.k2;
        let u = dy.d * acc + dy.c * vhat + dy.g - eta;
        clip(u, self.torque_limit.as_ref())
    }
}

/// Clips `u` per joint to `[-limit, limit]`.
#[inline]
pub fn clip<const N: usize>(mut u: Vector<N>, limit: Option<&Vector<N>>) -> Torque<N> {
    let mut clipped = [false; N];
    if let Some(lim) = limit {
        for i in 0..N {
            if u[i] > lim[i] {
                u[i] = lim[i];
                clipped[i] = true;
            } else if u[i] < -lim[i] {
                u[i] = -lim[i];
                clipped[i] = true;
            }
        }
    }
    Torque { u, clipped }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TwoLinkArm;

    #[test]
    fn paper_gains() {
        let g = NmpcGains::from_horizon(1e-3);
        assert!((g.k1 - 3.333_333e6).abs() < 1.0);
        assert!((g.k2 - 2500.0).abs() < 1e-9);
    }

    #[test]
    fn law_cancels_the_model_on_the_reference() {
        // With q^ = qr and v^ = qr', u = D0 qr'' + C0 v^ + G0 - eta: the inverse dynamics.
        let model = TwoLinkArm::paper_nominal();
        let c = Nmpc::<2> {
            gains: NmpcGains::from_horizon(1e-3),
            torque_limit: None,
        };
        let r = RefPoint {
            q: Vector::<2>::new(0.3, -0.2),
            dq: Vector::<2>::new(0.5, 1.0),
            ddq: Vector::<2>::new(-1.0, 2.0),
        };
        let eta = Vector::<2>::new(1.0, -2.0);
        let t = c.torque(&model, &r.q, &r.dq, &r, &eta);
        let dy = model.dynamics(&r.q, &r.dq);
        let expect = dy.d * r.ddq + dy.c * r.dq + dy.g - eta;
        assert!((t.u - expect).abs().max() < 1e-9);
        assert_eq!(t.clipped, [false, false]);
    }

    #[test]
    fn first_torque_is_k1_times_the_observer_error() {
        // u_0 = D0(q^) (-k1 0.1 + k2 qr') + G0(q^): about -6.3e6 N m on joint 1 and -1.9e6 on
        // joint 2 (docs/design.md's "first torque about 2.7e7 N m" is u_1, the peak, after the
        // observer's first step; tests/paper.rs checks both on the simulation).
        let model = TwoLinkArm::paper_nominal();
        let c = Nmpc::<2> {
            gains: NmpcGains::from_horizon(1e-3),
            torque_limit: None,
        };
        let r = RefPoint {
            q: Vector::<2>::zeros(),
            dq: Vector::<2>::new(1.0, 0.8),
            ddq: Vector::<2>::zeros(),
        };
        let t = c.torque(
            &model,
            &Vector::<2>::new(0.1, 0.1),
            &Vector::<2>::zeros(),
            &r,
            &Vector::zeros(),
        );
        let q = Vector::<2>::new(0.1, 0.1);
        let dy = model.dynamics(&q, &Vector::zeros());
        let expect = dy.d * (Vector::<2>::repeat(-c.gains.k1 * 0.1) + r.dq * c.gains.k2) + dy.g;
        assert!(
            (t.u - expect).abs().max() < 1e-6,
            "u0 = {} vs {}",
            t.u,
            expect
        );
        assert!((t.u[0] + 6.33e6).abs() < 0.01e6, "u0 = {}", t.u);
        assert!((t.u[1] + 1.93e6).abs() < 0.01e6, "u0 = {}", t.u);
    }

    #[test]
    fn clipping_is_per_joint() {
        let lim = Vector::<2>::new(100.0, 50.0);
        let t = clip(Vector::<2>::new(150.0, -20.0), Some(&lim));
        assert_eq!(t.u, Vector::<2>::new(100.0, -20.0));
        assert_eq!(t.clipped, [true, false]);
        let t = clip(Vector::<2>::new(-150.0, -60.0), Some(&lim));
        assert_eq!(t.u, Vector::<2>::new(-100.0, -50.0));
        assert_eq!(t.clipped, [true, true]);
    }
}
