//! The high-gain nonlinear state observer (29)-(31) and its RK4 integration
//! (docs/design.md section 4 and section 5 step 2).

use crate::model::{solve, ArmModel};
use crate::Vector;

/// The observer's gains: per joint K = [ka; kb], ka = 1/eps, kb = 1/eps^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HighGainObserver {
    /// ka, 1/s (paper: 1e4).
    pub ka: f64,
    /// kb, 1/s^2 (paper: 1e8).
    pub kb: f64,
}

/// The observer state x^ = (q^, v^).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserverState<const N: usize> {
    /// q^, rad.
    pub q: Vector<N>,
    /// v^, rad/s (the observer's velocity state).
    pub v: Vector<N>,
}

impl HighGainObserver {
    /// The observer's vector field (31) at x^ with measured angle `y` and held torque
    /// `u_eta = u + eta^`:
    ///
    /// q^' = v^ + ka (y - q^),   v^' = D0(q^)^-1 (u + eta^ - C0(q^, v^) v^ - G0(q^)) + kb (y - q^).
    #[inline(always)]
    pub fn derivative<const N: usize, M: ArmModel<N>>(
        &self,
        model: &M,
        x: &ObserverState<N>,
        y: &Vector<N>,
        u_eta: &Vector<N>,
    ) -> ObserverState<N> {
        let innov = y - x.q;
        let dy = model.dynamics(&x.q, &x.v);
        let acc =
            solve(&dy.d, &(u_eta - dy.c * x.v - dy.g)).unwrap_or_else(|| Vector::repeat(f64::NAN));
        ObserverState {
            q: x.v + innov * self.ka,
            v: acc + innov * self.kb,
        }
    }

    /// One classical RK4 step of size `h` from t_{k-1} to t_k with `u_eta` held and y
    /// linearly interpolated from `y_prev` to `y_now` (the stages see y at fractions
    /// 0, 1/2, 1/2, 1).
    #[inline]
    pub fn step<const N: usize, M: ArmModel<N>>(
        &self,
        model: &M,
        x: &ObserverState<N>,
        y_prev: &Vector<N>,
        y_now: &Vector<N>,
        u_eta: &Vector<N>,
        h: f64,
    ) -> ObserverState<N> {
        let y_mid = (y_prev + y_now) * 0.5;
        let at = |x: &ObserverState<N>, s: f64, d: &ObserverState<N>| ObserverState {
            q: x.q + d.q * s,
            v: x.v + d.v * s,
        };
        let k1 = self.derivative(model, x, y_prev, u_eta);
        let k2 = self.derivative(model, &at(x, 0.5 * h, &k1), &y_mid, u_eta);
        let k3 = self.derivative(model, &at(x, 0.5 * h, &k2), &y_mid, u_eta);
        let k4 = self.derivative(model, &at(x, h, &k3), y_now, u_eta);
        ObserverState {
            q: x.q + (k1.q + (k2.q + k3.q) * 2.0 + k4.q) * (h / 6.0),
            v: x.v + (k1.v + (k2.v + k3.v) * 2.0 + k4.v) * (h / 6.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TwoLinkArm;

    #[test]
    fn a_static_arm_is_found_from_a_wrong_start() {
        // The arm held still at q = (0.3, -0.2) by u = G(q): the observer started at
        // (0.4, -0.1) with the paper's gains converges within a few ms.
        let m = TwoLinkArm::paper_nominal();
        let obs = HighGainObserver { ka: 1e4, kb: 1e8 };
        let y = Vector::<2>::new(0.3, -0.2);
        let u = m.dynamics(&y, &Vector::zeros()).g;
        let mut x = ObserverState {
            q: Vector::<2>::new(0.4, -0.1),
            v: Vector::<2>::zeros(),
        };
        for _ in 0..100 {
            x = obs.step(&m, &x, &y, &y, &u, 1e-4);
        }
        assert!((x.q - y).abs().max() < 1e-9, "q^ = {}", x.q);
        assert!(x.v.abs().max() < 1e-5, "v^ = {}", x.v);
    }

    #[test]
    fn a_ramp_is_tracked_with_its_velocity() {
        // A measured ramp y = w t (free of gravity: g = 0, so the model predicts no
        // acceleration at zero torque and constant velocity): v^ converges to w.
        let mut m = TwoLinkArm::paper_nominal();
        m.gravity_m_s2 = 0.0;
        let obs = HighGainObserver { ka: 1e4, kb: 1e8 };
        let w = Vector::<2>::new(0.5, -0.25);
        let h = 1e-4;
        let mut x = ObserverState {
            q: Vector::<2>::zeros(),
            v: Vector::<2>::zeros(),
        };
        // The arm's inertia couples C v with v: hold torque that cancels C at the true
        // velocity, C(q, w) w, which is zero for q2 = 0 only at w = 0; so instead compare
        // to the model-consistent acceleration, using a small-velocity ramp.
        for k in 1..=200u32 {
            let y0 = w * ((k - 1) as f64 * h);
            let y1 = w * (k as f64 * h);
            let q_mid = (y0 + y1) * 0.5;
            let dy = m.dynamics(&q_mid, &w);
            let u = dy.c * w; // the torque that keeps this ramp unaccelerated
            x = obs.step(&m, &x, &y0, &y1, &u, h);
        }
        assert!((x.v - w).abs().max() < 1e-3, "v^ = {}", x.v);
    }
}
