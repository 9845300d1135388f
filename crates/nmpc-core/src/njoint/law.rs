//! The NMPC law (34), the high-gain observer (29)-(31) and the estimators (35)/(36) for n
//! joints, gains per joint (docs/design.md sections 2-5 with n for 2).

use nalgebra::DMatrix;

use crate::controller::NmpcGains;
use crate::estimator::EstimatorLaw as FixedEstimatorLaw;
use crate::{Matrix, Vector};

use super::{Arm, JointMatrix, JointVector, MAX_JOINTS};

/// A vector of `N` joints in a vector of the capacity (the rest 0).
pub fn pad<const N: usize>(v: &Vector<N>) -> JointVector {
    let mut out = JointVector::zeros();
    out.fixed_rows_mut::<N>(0).copy_from(v);
    out
}

/// An `N x N` matrix in the top left of a matrix of the capacity (the rest 0).
pub fn pad_matrix<const N: usize>(m: &Matrix<N>) -> JointMatrix {
    let mut out = JointMatrix::zeros();
    out.fixed_view_mut::<N, N>(0, 0).copy_from(m);
    out
}

/// `m x` over the first `n` rows and columns, summed as nalgebra's `gemv` sums a static
/// product (column by column: `x0 m_i0`, then `s + x_j m_ij`), so that n = 2 gives the
/// const-generic code's bits. Entries past `n` are 0.
fn mat_vec(n: usize, m: &JointMatrix, x: &JointVector) -> JointVector {
    let mut y = JointVector::zeros();
    if n == 0 {
        return y;
    }
    for i in 0..n {
        let mut s = x[0] * m[(i, 0)];
        for j in 1..n {
            s += x[j] * m[(i, j)];
        }
        y[i] = s;
    }
    y
}

/// The first `n` entries NaN (what a singular model gives), the rest 0.
fn nan(n: usize) -> JointVector {
    JointVector::from_fn(|i, _| if i < n { f64::NAN } else { 0.0 })
}

/// The NMPC gains per joint: joint i's horizon T_i gives k1_i = 10 / (3 T_i^2) and
/// k2_i = 5 / (2 T_i) (10). Entries past n are 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    /// k1 per joint, 1/s^2.
    pub k1: JointVector,
    /// k2 per joint, 1/s.
    pub k2: JointVector,
}

impl Gains {
    /// The gains of one horizon per joint (10); at most [`MAX_JOINTS`] of them.
    pub fn from_horizons(horizons_s: &[f64]) -> Self {
        assert!(
            horizons_s.len() <= MAX_JOINTS,
            "more than {MAX_JOINTS} joints"
        );
        let mut g = Self {
            k1: JointVector::zeros(),
            k2: JointVector::zeros(),
        };
        for (i, &t) in horizons_s.iter().enumerate() {
            let gi = NmpcGains::from_horizon(t);
            g.k1[i] = gi.k1;
            g.k2[i] = gi.k2;
        }
        g
    }

    /// The same gains on each of `n` joints.
    pub fn uniform(n: usize, g: NmpcGains) -> Self {
        Self {
            k1: JointVector::from_fn(|i, _| if i < n { g.k1 } else { 0.0 }),
            k2: JointVector::from_fn(|i, _| if i < n { g.k2 } else { 0.0 }),
        }
    }

    /// The tracking-error matrix A1 = [0 I; -K1 -K2] of (17) for `n` joints, K1 and K2
    /// diagonal: the A of the Lyapunov equation (18) whose P (2n x 2n) the estimator (35)
    /// uses ([`crate::lyapunov::solve_lyapunov`]). At start-up only (it allocates).
    pub fn a1(&self, n: usize) -> DMatrix<f64> {
        let mut a = DMatrix::zeros(2 * n, 2 * n);
        for i in 0..n {
            a[(i, n + i)] = 1.0;
            a[(n + i, i)] = -self.k1[i];
            a[(n + i, n + i)] = -self.k2[i];
        }
        a
    }
}

/// The reference qr, qr', qr'' at one time (entries past n 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefPoint {
    /// qr, rad (m for a prismatic joint).
    pub q: JointVector,
    /// qr'.
    pub dq: JointVector,
    /// qr''.
    pub ddq: JointVector,
}

impl<const N: usize> From<&crate::reference::RefPoint<N>> for RefPoint {
    fn from(r: &crate::reference::RefPoint<N>) -> Self {
        Self {
            q: pad(&r.q),
            dq: pad(&r.dq),
            ddq: pad(&r.ddq),
        }
    }
}

/// The observer state x^ = (q^, v^) (entries past n 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// q^.
    pub q: JointVector,
    /// v^, the observer's velocity state.
    pub v: JointVector,
}

/// A torque command and which joints the limit clipped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Torque {
    /// The torque to apply (already clipped), N m (N for a prismatic joint).
    pub u: JointVector,
    /// Per joint: the unclipped torque was beyond the limit.
    pub clipped: [bool; MAX_JOINTS],
}

/// Clips the first `n` entries of `u` to `[-limit_i, limit_i]`.
pub fn clip(n: usize, mut u: JointVector, limit: Option<&JointVector>) -> Torque {
    let mut clipped = [false; MAX_JOINTS];
    if let Some(lim) = limit {
        for i in 0..n {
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

/// The analytic NMPC law for n joints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nmpc {
    /// Its gains, per joint.
    pub gains: Gains,
    /// An optional symmetric torque limit per joint.
    pub torque_limit: Option<JointVector>,
}

impl Nmpc {
    /// The law (34) on the estimates (q^, v^) with the arm's nominal model:
    ///
    /// u = D0(q^) (qr'' - K1 (q^ - qr) - K2 (v^ - qr')) + C0(q^, v^) v^ + G0(q^) - eta^,
    ///
    /// K1, K2 diagonal (per joint), clipped per joint when a limit is set.
    #[inline]
    pub fn torque<A: Arm>(
        &self,
        arm: &mut A,
        qhat: &JointVector,
        vhat: &JointVector,
        r: &RefPoint,
        eta: &JointVector,
    ) -> Torque {
        let e_q = qhat - r.q;
        let e_v = vhat - r.dq;
        let acc = r.ddq - e_q.component_mul(&self.gains.k1) - e_v.component_mul(&self.gains.k2);
        let mut id = JointVector::zeros();
        arm.inverse_dynamics(qhat, vhat, &acc, &mut id);
        clip(arm.nv(), id - eta, self.torque_limit.as_ref())
    }
}

/// The high-gain observer's gains per joint, K_i = [ka_i; kb_i] (ka = 1/eps, kb = 1/eps^2
/// in the paper, eps = 1e-4). Entries past n are 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observer {
    /// ka per joint, 1/s.
    pub ka: JointVector,
    /// kb per joint, 1/s^2.
    pub kb: JointVector,
}

impl Observer {
    /// The same gains on each of `n` joints.
    pub fn uniform(n: usize, ka: f64, kb: f64) -> Self {
        Self {
            ka: JointVector::from_fn(|i, _| if i < n { ka } else { 0.0 }),
            kb: JointVector::from_fn(|i, _| if i < n { kb } else { 0.0 }),
        }
    }

    /// The observer's vector field (31) at x^ with measured position `y` and held
    /// `u_eta = u + eta^`, per joint i:
    ///
    /// q^_i' = v^_i + ka_i (y_i - q^_i),
    /// v^' = D0(q^)^-1 (u + eta^ - C0(q^, v^) v^ - G0(q^)) + Kb (y - q^).
    #[inline(always)]
    pub fn derivative<A: Arm>(
        &self,
        arm: &mut A,
        x: &State,
        y: &JointVector,
        u_eta: &JointVector,
    ) -> State {
        let innov = y - x.q;
        let mut acc = JointVector::zeros();
        if !arm.forward_dynamics(&x.q, &x.v, u_eta, &mut acc) {
            acc = nan(arm.nv());
        }
        State {
            q: x.v + innov.component_mul(&self.ka),
            v: acc + innov.component_mul(&self.kb),
        }
    }

    /// One classical RK4 step of size `h` from t_{k-1} to t_k with `u_eta` held and y
    /// linearly interpolated from `y_prev` to `y_now` (the stages see y at fractions
    /// 0, 1/2, 1/2, 1): docs/design.md section 5 step 2.
    #[inline]
    pub fn step<A: Arm>(
        &self,
        arm: &mut A,
        x: &State,
        y_prev: &JointVector,
        y_now: &JointVector,
        u_eta: &JointVector,
        h: f64,
    ) -> State {
        let y_mid = (y_prev + y_now) * 0.5;
        let at = |x: &State, s: f64, d: &State| State {
            q: x.q + d.q * s,
            v: x.v + d.v * s,
        };
        let k1 = self.derivative(arm, x, y_prev, u_eta);
        let k2 = self.derivative(arm, &at(x, 0.5 * h, &k1), &y_mid, u_eta);
        let k3 = self.derivative(arm, &at(x, 0.5 * h, &k2), &y_mid, u_eta);
        let k4 = self.derivative(arm, &at(x, h, &k3), y_now, u_eta);
        State {
            q: x.q + (k1.q + (k2.q + k3.q) * 2.0 + k4.q) * (h / 6.0),
            v: x.v + (k1.v + (k2.v + k3.v) * 2.0 + k4.v) * (h / 6.0),
        }
    }
}

/// The law an estimator follows, with its gains (matrices n x n in the top left).
// The Lyapunov law's three matrices of the capacity (3.5 KB) are stack arrays on purpose:
// boxed, the law would allocate and not be `Copy`.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EstimatorLaw {
    /// eta^ = 0.
    None,
    /// (35): eta^' = Gamma^-1 D0(q^)^-T B^T P e^, B^T P e^ = P21 e_q + P22 e_v.
    Lyapunov {
        /// The lower-left block P21 of the 2n x 2n P.
        p21: JointMatrix,
        /// The lower-right block P22.
        p22: JointMatrix,
        /// Gamma^-1.
        gamma_inv: JointMatrix,
    },
    /// (36): eta^ = L (e_v + K2 e_q + K1 z), z = integral of e_q dt, L diagonal.
    Integral {
        /// L's diagonal, per joint, N m s/rad.
        l: JointVector,
        /// The NMPC gains K1, K2 the law is built from.
        gains: Gains,
    },
}

/// A `rows x cols` block of `m` from (r0, c0) into the top left of a matrix of the capacity.
fn block(m: &DMatrix<f64>, r0: usize, c0: usize, n: usize) -> JointMatrix {
    JointMatrix::from_fn(|i, j| {
        if i < n && j < n {
            m[(r0 + i, c0 + j)]
        } else {
            0.0
        }
    })
}

impl EstimatorLaw {
    /// The Lyapunov law (35) for `n` joints from a 2n x 2n P (given, or solved from Q by
    /// (18) with [`Gains::a1`]) and an n x n Gamma^-1: B = [0; I] keeps P's lower block row.
    pub fn lyapunov(n: usize, p: &DMatrix<f64>, gamma_inv: &DMatrix<f64>) -> Self {
        assert!(n <= MAX_JOINTS && p.shape() == (2 * n, 2 * n));
        assert_eq!(gamma_inv.shape(), (n, n));
        Self::Lyapunov {
            p21: block(p, n, 0, n),
            p22: block(p, n, n, n),
            gamma_inv: block(gamma_inv, 0, 0, n),
        }
    }

    /// The law of the const-generic code for its `N` joints. `None` for an integral law
    /// whose L is not diagonal (docs/design.md's L = l I is; per joint it is diag(l_i)).
    pub fn from_fixed<const N: usize>(law: &FixedEstimatorLaw<N>) -> Option<Self> {
        Some(match *law {
            FixedEstimatorLaw::None => Self::None,
            FixedEstimatorLaw::Lyapunov {
                p21,
                p22,
                gamma_inv,
            } => Self::Lyapunov {
                p21: pad_matrix(&p21),
                p22: pad_matrix(&p22),
                gamma_inv: pad_matrix(&gamma_inv),
            },
            FixedEstimatorLaw::Integral { l, gains } => {
                let off_diagonal = (0..N).any(|i| (0..N).any(|j| i != j && l[(i, j)] != 0.0));
                if off_diagonal {
                    return None;
                }
                Self::Integral {
                    l: pad(&l.diagonal()),
                    gains: Gains::uniform(N, gains),
                }
            }
        })
    }
}

/// The running state of an estimator for n joints: eta^_k and, for the integral law, z_k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimator {
    /// The number of joints.
    pub n: usize,
    /// The law and its gains.
    pub law: EstimatorLaw,
    /// eta^ of the last update.
    pub eta: JointVector,
    /// z = integral of e_q dt (integral law only).
    pub z: JointVector,
}

impl Estimator {
    /// A fresh estimator of `n` joints: eta^ = 0, z = 0.
    pub fn new(n: usize, law: EstimatorLaw) -> Self {
        assert!(n <= MAX_JOINTS, "more than {MAX_JOINTS} joints");
        Self {
            n,
            law,
            eta: JointVector::zeros(),
            z: JointVector::zeros(),
        }
    }

    /// Whether this is the integral law (36).
    pub fn is_integral(&self) -> bool {
        matches!(self.law, EstimatorLaw::Integral { .. })
    }

    /// The update of tick `k` from (q^_k, v^_k) and the reference at t_k (docs/design.md section
    /// 5 step 4). `frozen[i]` stops joint i's integration this tick (conditional
    /// integration while joint i's actuator saturated, or every joint after a command the
    /// plant did not apply): the integral law (36) holds z_i. The Lyapunov law (35) couples
    /// the joints through D0^-1 and integrates unless every joint is frozen, the
    /// const-generic code's rule (a torque-limited two-link scenario keeps its bits).
    #[inline]
    pub fn update<A: Arm>(
        &mut self,
        arm: &mut A,
        k: u64,
        h: f64,
        x: &State,
        r: &RefPoint,
        frozen: &[bool; MAX_JOINTS],
    ) -> JointVector {
        let n = self.n;
        let e_q = x.q - r.q;
        let e_v = x.v - r.dq;
        match self.law {
            EstimatorLaw::None => {}
            EstimatorLaw::Lyapunov {
                p21,
                p22,
                gamma_inv,
            } => {
                if k >= 1 && !frozen[..n].iter().all(|&f| f) {
                    let b = mat_vec(n, &p21, &e_q) + mat_vec(n, &p22, &e_v);
                    let mut s = JointVector::zeros();
                    if !arm.solve_inertia(&x.q, &b, &mut s) {
                        s = nan(n);
                    }
                    self.eta += mat_vec(n, &gamma_inv, &s) * h;
                }
            }
            EstimatorLaw::Integral { l, gains } => {
                if k >= 1 {
                    for i in 0..n {
                        if !frozen[i] {
                            self.z[i] += h * e_q[i];
                        }
                    }
                }
                let w = e_v + e_q.component_mul(&gains.k2) + self.z.component_mul(&gains.k1);
                self.eta = w.component_mul(&l);
            }
        }
        self.eta
    }

    /// Resumes after a restart from the eta^ the plant last applied: z is set so that (36)
    /// gives back `eta` at this error (when every l_i is non-zero).
    pub fn resume_from(&mut self, eta: &JointVector, e_q: &JointVector, e_v: &JointVector) {
        self.eta = *eta;
        if let EstimatorLaw::Integral { l, gains } = self.law {
            if l.rows(0, self.n).iter().all(|&li| li != 0.0) {
                for i in 0..self.n {
                    self.z[i] =
                        ((1.0 / l[i]) * eta[i] - e_v[i] - e_q[i] * gains.k2[i]) / gains.k1[i];
                }
            }
        }
    }
}
