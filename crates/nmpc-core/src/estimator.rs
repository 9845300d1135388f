//! The disturbance estimators eta^: none, the Lyapunov estimator (22)/(35) and the integral
//! estimator (28)/(36), in the discrete form of docs/design.md section 5 step 4.

use nalgebra::DMatrix;

use crate::controller::NmpcGains;
use crate::model::{solve, ArmModel};
use crate::observer::ObserverState;
use crate::reference::RefPoint;
use crate::{Matrix, Vector};

/// The law an estimator follows, with its gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EstimatorLaw<const N: usize> {
    /// eta^ = 0.
    None,
    /// (35): eta^' = Gamma^-1 D0(q^)^-T B^T P e^ with B^T P e^ = P21 e_q + P22 e_v.
    Lyapunov {
        /// Lower-left block P21 of P.
        p21: Matrix<N>,
        /// Lower-right block P22 of P.
        p22: Matrix<N>,
        /// Gamma^-1.
        gamma_inv: Matrix<N>,
    },
    /// (36): eta^ = L (e_v + k2 e_q + k1 z), z = integral of e_q dt.
    Integral {
        /// The diagonal gain L = l I.
        l: Matrix<N>,
        /// The NMPC gains k1, k2 the law is built from.
        gains: NmpcGains,
    },
}

impl<const N: usize> EstimatorLaw<N> {
    /// The Lyapunov law (35) from a full 2n x 2n P (given literally or solved from Q by
    /// (18)): B = [0; I] keeps P's lower block row, B^T P e^ = P21 e_q + P22 e_v.
    pub fn lyapunov(p: &DMatrix<f64>, gamma_inv: Matrix<N>) -> Self {
        let blk = |r0: usize, c0: usize| Matrix::<N>::from_fn(|i, j| p[(r0 + i, c0 + j)]);
        Self::Lyapunov {
            p21: blk(N, 0),
            p22: blk(N, N),
            gamma_inv,
        }
    }

    /// The Lyapunov law (35) with the paper's printed n x n P read as acting on the position
    /// error alone: B^T P e^ = P e_q (P21 = P, P22 = 0). Not a P of (18): the 2n x 2n matrix
    /// it stands for has a zero velocity block, so it is not positive definite.
    pub fn lyapunov_on_position(p: Matrix<N>, gamma_inv: Matrix<N>) -> Self {
        Self::Lyapunov {
            p21: p,
            p22: Matrix::zeros(),
            gamma_inv,
        }
    }
}

/// The running state of an estimator: eta^_k and, for the integral law, z_k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimator<const N: usize> {
    /// The law and its gains.
    pub law: EstimatorLaw<N>,
    /// eta^ of the last update, N m.
    pub eta: Vector<N>,
    /// z = integral of e_q dt, rad s (integral law only).
    pub z: Vector<N>,
}

impl<const N: usize> Estimator<N> {
    /// A fresh estimator: eta^ = 0, z = 0.
    pub fn new(law: EstimatorLaw<N>) -> Self {
        Self {
            law,
            eta: Vector::zeros(),
            z: Vector::zeros(),
        }
    }

    /// The update of tick `k` from the estimate (q^_k, v^_k) and the reference at t_k.
    ///
    /// `frozen[i]` stops joint i's integrator for this tick: the conditional integration
    /// (anti-windup) of the integral law while the previous torque was clipped, and of both
    /// laws (every joint frozen) when the plant did not apply the previous command (a miss:
    /// the error that follows is not the law's doing, and integrating it winds up).
    #[inline]
    pub fn update<M: ArmModel<N>>(
        &mut self,
        model: &M,
        k: u64,
        h: f64,
        x: &ObserverState<N>,
        r: &RefPoint<N>,
        frozen: &[bool; N],
    ) -> Vector<N> {
        let qhat = &x.q;
        let e_q = x.q - r.q;
        let e_v = x.v - r.dq;
        match self.law {
            EstimatorLaw::None => {}
            EstimatorLaw::Lyapunov {
                p21,
                p22,
                gamma_inv,
            } => {
                if k >= 1 && !frozen.iter().all(|&f| f) {
                    let d0 = model.inertia(qhat);
                    let x = solve(&d0, &(p21 * e_q + p22 * e_v))
                        .unwrap_or_else(|| Vector::repeat(f64::NAN));
                    self.eta += gamma_inv * x * h;
                }
            }
            EstimatorLaw::Integral { l, gains } => {
                if k >= 1 {
                    for i in 0..N {
                        if !frozen[i] {
                            self.z[i] += h * e_q[i];
                        }
                    }
                }
                self.eta = l * (e_v + e_q * gains.k2 + self.z * gains.k1);
            }
        }
        self.eta
    }

    /// Resumes after a restart from the eta^ the plant says it last applied, so that the
    /// integral state is not lost: z is set so that (36) gives back `eta` at this error.
    pub fn resume_from(&mut self, eta: &Vector<N>, e_q: &Vector<N>, e_v: &Vector<N>) {
        self.eta = *eta;
        if let EstimatorLaw::Integral { l, gains } = self.law {
            if let Some(l_inv) = l.try_inverse() {
                self.z = (l_inv * eta - e_v - e_q * gains.k2) / gains.k1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TwoLinkArm;

    fn r0() -> RefPoint<2> {
        RefPoint {
            q: Vector::<2>::zeros(),
            dq: Vector::<2>::zeros(),
            ddq: Vector::<2>::zeros(),
        }
    }

    fn st(q: Vector<2>, v: Vector<2>) -> ObserverState<2> {
        ObserverState { q, v }
    }

    fn integral() -> Estimator<2> {
        Estimator::new(EstimatorLaw::Integral {
            l: Matrix::<2>::identity() * 100.0,
            gains: NmpcGains::from_horizon(1e-3),
        })
    }

    #[test]
    fn integral_law_at_tick_zero_is_not_zero() {
        let m = TwoLinkArm::paper_nominal();
        let mut e = integral();
        let q = Vector::<2>::new(0.1, 0.1);
        let eta = e.update(
            &m,
            0,
            1e-4,
            &st(q, Vector::<2>::zeros()),
            &r0(),
            &[false; 2],
        );
        // eta_0 = L k2 e_q = 100 * 2500 * 0.1.
        assert!(
            (eta - Vector::<2>::repeat(25_000.0)).abs().max() < 1e-9,
            "{eta}"
        );
        assert_eq!(e.z, Vector::<2>::zeros());
        let eta = e.update(
            &m,
            1,
            1e-4,
            &st(q, Vector::<2>::zeros()),
            &r0(),
            &[false; 2],
        );
        let k1 = NmpcGains::from_horizon(1e-3).k1;
        assert!((e.z - Vector::<2>::repeat(1e-5)).abs().max() < 1e-18);
        assert!((eta[0] - 100.0 * (250.0 + k1 * 1e-5)).abs() < 1e-6);
    }

    #[test]
    fn integral_freezes_clipped_joints() {
        let m = TwoLinkArm::paper_nominal();
        let mut e = integral();
        let q = Vector::<2>::new(0.1, 0.1);
        e.update(
            &m,
            1,
            1e-4,
            &st(q, Vector::<2>::zeros()),
            &r0(),
            &[true, false],
        );
        assert_eq!(e.z[0], 0.0);
        assert!(e.z[1] > 0.0);
    }

    #[test]
    fn lyapunov_accumulates_from_zero() {
        let m = TwoLinkArm::paper_nominal();
        let p = DMatrix::<f64>::identity(4, 4) * 1e6;
        let mut e = Estimator::new(EstimatorLaw::lyapunov(&p, Matrix::<2>::identity()));
        let v = Vector::<2>::new(0.01, 0.0);
        let eta0 = e.update(
            &m,
            0,
            1e-4,
            &st(Vector::<2>::zeros(), v),
            &r0(),
            &[false; 2],
        );
        assert_eq!(eta0, Vector::<2>::zeros());
        let eta1 = e.update(
            &m,
            1,
            1e-4,
            &st(Vector::<2>::zeros(), v),
            &r0(),
            &[false; 2],
        );
        let d0 = m.inertia(&Vector::zeros());
        let expect = d0.try_inverse().unwrap() * v * (1e6 * 1e-4);
        assert!((eta1 - expect).abs().max() < 1e-12, "{eta1} vs {expect}");
    }

    #[test]
    fn resume_restores_the_integral_state() {
        let m = TwoLinkArm::paper_nominal();
        let mut a = integral();
        let q = Vector::<2>::new(0.01, -0.02);
        let v = Vector::<2>::new(0.3, 0.1);
        for k in 0..50 {
            a.update(&m, k, 1e-4, &st(q, v), &r0(), &[false; 2]);
        }
        let mut b = integral();
        b.resume_from(&a.eta, &q, &v);
        assert!((b.z - a.z).abs().max() < 1e-15, "{} vs {}", b.z, a.z);
        let ea = a.update(&m, 50, 1e-4, &st(q, v), &r0(), &[false; 2]);
        let eb = b.update(&m, 50, 1e-4, &st(q, v), &r0(), &[false; 2]);
        assert!((ea - eb).abs().max() < 1e-6 * ea.abs().max());
    }
}
