//! The n-link rigid arm, (1) and (11)-(14), and the two-link arm of the paper's appendix.

use serde::{Deserialize, Serialize};

use crate::{Matrix, Vector};

/// Standard gravity used by the paper's model, m/s^2.
pub const GRAVITY_M_S2: f64 = 9.81;

/// The terms of `D(q) q'' + C(q, q') q' + G(q) = tau` evaluated at one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics<const N: usize> {
    /// Inertia matrix D(q), kg m^2.
    pub d: Matrix<N>,
    /// Coriolis and centripetal matrix C(q, q'), kg m^2 / s.
    pub c: Matrix<N>,
    /// Gravity torques G(q), N m.
    pub g: Vector<N>,
}

/// A rigid n-link arm in Euler-Lagrange form (1): `D(q) q'' + C(q, q') q' + G(q) = tau`.
pub trait ArmModel<const N: usize> {
    /// D(q), C(q, q') and G(q) at one state, computed together (they share trigonometry).
    fn dynamics(&self, q: &Vector<N>, dq: &Vector<N>) -> Dynamics<N>;

    /// The inertia matrix D(q) alone.
    fn inertia(&self, q: &Vector<N>) -> Matrix<N> {
        self.dynamics(q, &Vector::zeros()).d
    }

    /// Potential energy of gravity, J, with G = dV/dq.
    fn potential_energy(&self, q: &Vector<N>) -> f64;

    /// Kinetic energy 1/2 q'^T D(q) q', J.
    fn kinetic_energy(&self, q: &Vector<N>, dq: &Vector<N>) -> f64 {
        0.5 * dq.dot(&(self.inertia(q) * dq))
    }

    /// Forward dynamics: q'' = D(q)^-1 (tau - C(q, q') q' - G(q)).
    ///
    /// Returns `None` where D(q) is singular, which a physical arm never is.
    fn acceleration(&self, q: &Vector<N>, dq: &Vector<N>, tau: &Vector<N>) -> Option<Vector<N>> {
        let dy = self.dynamics(q, dq);
        solve(&dy.d, &(tau - dy.c * dq - dy.g))
    }
}

/// Solves `a x = b` for a symmetric positive definite `a` (Cholesky), `None` if it is not.
#[inline]
pub fn solve<const N: usize>(a: &Matrix<N>, b: &Vector<N>) -> Option<Vector<N>> {
    if N == 2 {
        // Closed form for the common case: several times faster than a factorisation.
        let det = a[(0, 0)] * a[(1, 1)] - a[(0, 1)] * a[(1, 0)];
        if !(det.is_finite() && det != 0.0) {
            return None;
        }
        let mut x = Vector::<N>::zeros();
        x[0] = (a[(1, 1)] * b[0] - a[(0, 1)] * b[1]) / det;
        x[1] = (a[(0, 0)] * b[1] - a[(1, 0)] * b[0]) / det;
        return Some(x);
    }
    a.cholesky().map(|ch| ch.solve(b))
}

/// Mass and geometry of one link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Link {
    /// Mass m_i, kg.
    pub mass_kg: f64,
    /// Length l_i, m.
    pub length_m: f64,
    /// Distance from the joint to the link's centre of mass l_ci, m.
    pub com_m: f64,
    /// Moment of inertia about the centre of mass I_i, kg m^2.
    pub inertia_kg_m2: f64,
}

/// The two-link planar arm of the paper's appendix (angles from the horizontal).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoLinkArm {
    /// Link 1 (shoulder to elbow).
    pub link1: Link,
    /// Link 2 (elbow to tip).
    pub link2: Link,
    /// Gravity, m/s^2.
    #[serde(default = "default_gravity")]
    pub gravity_m_s2: f64,
}

fn default_gravity() -> f64 {
    GRAVITY_M_S2
}

impl TwoLinkArm {
    /// The paper's nominal parameters: m1 = 10 kg, l1 = 1 m, lc1 = 0.5 m, I1 = 10/12 kg m^2;
    /// m2 = 5 kg, l2 = 1 m, lc2 = 0.5 m, I2 = 5/12 kg m^2.
    pub fn paper_nominal() -> Self {
        Self {
            link1: Link {
                mass_kg: 10.0,
                length_m: 1.0,
                com_m: 0.5,
                inertia_kg_m2: 10.0 / 12.0,
            },
            link2: Link {
                mass_kg: 5.0,
                length_m: 1.0,
                com_m: 0.5,
                inertia_kg_m2: 5.0 / 12.0,
            },
            gravity_m_s2: GRAVITY_M_S2,
        }
    }

    /// The paper's mismatched plant: an unknown load on link 2, m2 + 1.5 kg, lc2 + 0.125 m,
    /// I2 + 1/12 kg m^2 (section 6).
    pub fn paper_mismatched() -> Self {
        Self::paper_nominal().with_payload(&Payload::paper())
    }

    /// This arm with a payload added to link 2.
    pub fn with_payload(mut self, p: &Payload) -> Self {
        self.link2.mass_kg += p.delta_mass_kg;
        self.link2.com_m += p.delta_com_m;
        self.link2.inertia_kg_m2 += p.delta_inertia_kg_m2;
        self
    }
}

/// A change of link 2's parameters: the model mismatch of the paper's section 6.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Payload {
    /// Added mass, kg.
    pub delta_mass_kg: f64,
    /// Added distance to the centre of mass, m.
    pub delta_com_m: f64,
    /// Added moment of inertia, kg m^2.
    pub delta_inertia_kg_m2: f64,
}

impl Payload {
    /// The paper's mismatch: +1.5 kg, +0.125 m, +1/12 kg m^2.
    pub fn paper() -> Self {
        Self {
            delta_mass_kg: 1.5,
            delta_com_m: 0.125,
            delta_inertia_kg_m2: 1.0 / 12.0,
        }
    }
}

impl ArmModel<2> for TwoLinkArm {
    /// The appendix's D, C, G with beta = m2 l1 lc2.
    #[inline]
    fn dynamics(&self, q: &Vector<2>, dq: &Vector<2>) -> Dynamics<2> {
        let (l1, l2) = (&self.link1, &self.link2);
        let (s1, c1) = q[0].sin_cos();
        let (s2, c2) = q[1].sin_cos();
        let c12 = c1 * c2 - s1 * s2; // cos(q1 + q2)
        let beta = l2.mass_kg * l1.length_m * l2.com_m;
        let m2lc2sq = l2.mass_kg * l2.com_m * l2.com_m;
        let d11 = l1.mass_kg * l1.com_m * l1.com_m
            + l2.mass_kg * (l1.length_m * l1.length_m + l2.com_m * l2.com_m)
            + 2.0 * beta * c2
            + l1.inertia_kg_m2
            + l2.inertia_kg_m2;
        let d12 = m2lc2sq + beta * c2 + l2.inertia_kg_m2;
        let d22 = m2lc2sq + l2.inertia_kg_m2;
        let h = beta * s2;
        let g = self.gravity_m_s2;
        let g2 = l2.mass_kg * l2.com_m * g * c12;
        let g1 = (l1.mass_kg * l1.com_m + l2.mass_kg * l1.length_m) * g * c1 + g2;
        Dynamics {
            d: Matrix::<2>::new(d11, d12, d12, d22),
            c: Matrix::<2>::new(-h * dq[1], -h * (dq[0] + dq[1]), h * dq[0], 0.0),
            g: Vector::<2>::new(g1, g2),
        }
    }

    /// V = (m1 lc1 + m2 l1) g sin q1 + m2 lc2 g sin(q1 + q2), so that G = dV/dq.
    fn potential_energy(&self, q: &Vector<2>) -> f64 {
        let (l1, l2) = (&self.link1, &self.link2);
        let g = self.gravity_m_s2;
        (l1.mass_kg * l1.com_m + l2.mass_kg * l1.length_m) * g * q[0].sin()
            + l2.mass_kg * l2.com_m * g * (q[0] + q[1]).sin()
    }
}

/// Joint friction Fr(q') = Fc sign(q') + Fv q' (section 6), with sign(0) = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Friction<const N: usize> {
    /// Coulomb friction Fc (diagonal), N m.
    pub coulomb: Vector<N>,
    /// Viscous friction Fv (diagonal), N m s / rad.
    pub viscous: Vector<N>,
}

impl<const N: usize> Friction<N> {
    /// No friction.
    pub fn none() -> Self {
        Self {
            coulomb: Vector::zeros(),
            viscous: Vector::zeros(),
        }
    }

    /// The friction torque at joint velocity `dq`.
    #[inline]
    pub fn torque(&self, dq: &Vector<N>) -> Vector<N> {
        Vector::from_fn(|i, _| {
            let v = dq[i];
            let sign = if v > 0.0 {
                1.0
            } else if v < 0.0 {
                -1.0
            } else {
                0.0
            };
            self.coulomb[i] * sign + self.viscous[i] * v
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const EPS: f64 = 1e-12;

    fn arm() -> TwoLinkArm {
        TwoLinkArm::paper_nominal()
    }

    #[test]
    fn d_c_g_match_hand_computed_values() {
        // At q = (0, pi/2), q' = (1, 2): cos q2 = 0, sin q2 = 1, beta = 5 * 1 * 0.5 = 2.5.
        // D11 = 10*0.25 + 5*(1 + 0.25) + 0 + 10/12 + 5/12 = 2.5 + 6.25 + 1.25 = 10.0
        // D12 = 5*0.25 + 0 + 5/12 = 1.25 + 0.41667 = 1.66667; D22 = 1.66667
        // C11 = -2.5*2 = -5, C12 = -2.5*3 = -7.5, C21 = 2.5*1 = 2.5, C22 = 0
        // G1 = (5 + 5) 9.81 cos 0 + 5*0.5*9.81*cos(pi/2) = 98.1, G2 = 0
        let q = Vector::<2>::new(0.0, std::f64::consts::FRAC_PI_2);
        let dq = Vector::<2>::new(1.0, 2.0);
        let dy = arm().dynamics(&q, &dq);
        let d12 = 1.25 + 5.0 / 12.0;
        let expect_d = Matrix::<2>::new(10.0, d12, d12, d12);
        let expect_c = Matrix::<2>::new(-5.0, -7.5, 2.5, 0.0);
        assert!((dy.d - expect_d).abs().max() < EPS, "D = {}", dy.d);
        assert!((dy.c - expect_c).abs().max() < EPS, "C = {}", dy.c);
        assert!(
            (dy.g[0] - 98.1).abs() < EPS && dy.g[1].abs() < EPS,
            "G = {}",
            dy.g
        );

        // At q = (pi/3, 0): cos q2 = 1; D11 = 2.5 + 5*1.25 + 2*2.5 + 1.25 = 15.0,
        // D12 = 1.25 + 2.5 + 5/12, G1 = 10*9.81*0.5 + 2.5*9.81*cos(pi/3) = 49.05 + 12.2625.
        let q = Vector::<2>::new(std::f64::consts::FRAC_PI_3, 0.0);
        let dy = arm().dynamics(&q, &Vector::zeros());
        assert!((dy.d[(0, 0)] - 15.0).abs() < EPS);
        assert!((dy.d[(0, 1)] - (3.75 + 5.0 / 12.0)).abs() < EPS);
        assert!((dy.g[0] - (49.05 + 12.2625)).abs() < 1e-11);
        assert!((dy.g[1] - 12.2625).abs() < 1e-11);
        assert_eq!(dy.c, Matrix::<2>::zeros(), "C vanishes at rest");
    }

    #[test]
    fn mismatch_changes_only_link_two() {
        let m = TwoLinkArm::paper_mismatched();
        assert_eq!(m.link1, arm().link1);
        assert!((m.link2.mass_kg - 6.5).abs() < EPS);
        assert!((m.link2.com_m - 0.625).abs() < EPS);
        assert!((m.link2.inertia_kg_m2 - 0.5).abs() < EPS);
    }

    #[test]
    fn d_is_symmetric_positive_definite_over_a_grid() {
        for model in [arm(), TwoLinkArm::paper_mismatched()] {
            for i in 0..=36 {
                for j in 0..=36 {
                    let q = Vector::<2>::new(
                        -std::f64::consts::PI + i as f64 * std::f64::consts::TAU / 36.0,
                        -std::f64::consts::PI + j as f64 * std::f64::consts::TAU / 36.0,
                    );
                    let d = model.inertia(&q);
                    assert_eq!(d, d.transpose(), "D symmetric at {q}");
                    let eig = d.symmetric_eigenvalues();
                    assert!(eig.min() > 0.1, "D positive definite at {q}: {eig}");
                }
            }
        }
    }

    proptest! {
        /// d/dt D(q(t)) - 2 C(q, q') is skew-symmetric (the passivity property), with D'
        /// taken by central differences along q'.
        #[test]
        fn d_dot_minus_two_c_is_skew_symmetric(
            q1 in -4.0f64..4.0, q2 in -4.0f64..4.0, v1 in -5.0f64..5.0, v2 in -5.0f64..5.0
        ) {
            let model = TwoLinkArm::paper_mismatched();
            let q = Vector::<2>::new(q1, q2);
            let dq = Vector::<2>::new(v1, v2);
            let dt = 1e-6;
            let d_dot = (model.inertia(&(q + dq * dt)) - model.inertia(&(q - dq * dt))) / (2.0 * dt);
            let n = d_dot - 2.0 * model.dynamics(&q, &dq).c;
            let s = n + n.transpose();
            prop_assert!(s.abs().max() < 1e-6, "N + N^T = {}", s);
        }

        /// G is the gradient of the potential energy.
        #[test]
        fn gravity_is_the_gradient_of_the_potential(q1 in -4.0f64..4.0, q2 in -4.0f64..4.0) {
            let model = arm();
            let q = Vector::<2>::new(q1, q2);
            let g = model.dynamics(&q, &Vector::zeros()).g;
            for i in 0..2 {
                let mut dqv = Vector::<2>::zeros();
                dqv[i] = 1e-6;
                let grad = (model.potential_energy(&(q + dqv)) - model.potential_energy(&(q - dqv))) / 2e-6;
                prop_assert!((grad - g[i]).abs() < 1e-6, "dV/dq{} = {} vs G = {}", i + 1, grad, g[i]);
            }
        }

        /// The closed-form 2x2 solve agrees with Cholesky.
        #[test]
        fn two_by_two_solve_matches_cholesky(q2 in -4.0f64..4.0, b1 in -100.0f64..100.0, b2 in -100.0f64..100.0) {
            let d = arm().inertia(&Vector::<2>::new(0.3, q2));
            let b = Vector::<2>::new(b1, b2);
            let x = solve(&d, &b).unwrap();
            let y = d.cholesky().unwrap().solve(&b);
            prop_assert!((x - y).abs().max() < 1e-9);
        }
    }

    #[test]
    fn friction_uses_sign_zero_at_rest() {
        let f = Friction::<2> {
            coulomb: Vector::<2>::new(5.0, 5.0),
            viscous: Vector::<2>::new(5.0, 5.0),
        };
        assert_eq!(f.torque(&Vector::<2>::zeros()), Vector::<2>::zeros());
        let t = f.torque(&Vector::<2>::new(0.5, -2.0));
        assert_eq!(t, Vector::<2>::new(5.0 + 2.5, -5.0 - 10.0));
    }
}
