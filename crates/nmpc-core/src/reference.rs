//! Reference trajectories qr(t), with qr' and qr'' evaluated analytically.

use crate::Vector;

/// A reference trajectory and its first two derivatives at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefPoint<const N: usize> {
    /// qr(t), rad.
    pub q: Vector<N>,
    /// qr'(t), rad/s.
    pub dq: Vector<N>,
    /// qr''(t), rad/s^2.
    pub ddq: Vector<N>,
}

/// The reference trajectories of docs/design.md section 5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference<const N: usize> {
    /// qr_i(t) = a_i sin(w t).
    Sine {
        /// Amplitudes a_i, rad.
        amplitude: Vector<N>,
        /// Angular frequency w, rad/s.
        omega: f64,
    },
    /// qr_i = a_i p(t / rise) with p(x) = 10x^3 - 15x^4 + 6x^5 on [0, 1], held after.
    Step {
        /// Final angles a_i, rad.
        amplitude: Vector<N>,
        /// Time to reach the final angle, s.
        rise_time: f64,
    },
}

impl<const N: usize> Reference<N> {
    /// qr, qr', qr'' at time `t` (s).
    #[inline]
    pub fn at(&self, t: f64) -> RefPoint<N> {
        match *self {
            Reference::Sine { amplitude, omega } => {
                let (s, c) = (omega * t).sin_cos();
                RefPoint {
                    q: amplitude * s,
                    dq: amplitude * (omega * c),
                    ddq: amplitude * (-omega * omega * s),
                }
            }
            Reference::Step {
                amplitude,
                rise_time,
            } => {
                let x = (t / rise_time).clamp(0.0, 1.0);
                let (p, dp, ddp) = if t <= 0.0 || t >= rise_time {
                    (if t <= 0.0 { 0.0 } else { 1.0 }, 0.0, 0.0)
                } else {
                    let x2 = x * x;
                    let x3 = x2 * x;
                    (
                        10.0 * x3 - 15.0 * x3 * x + 6.0 * x3 * x2,
                        (30.0 * x2 - 60.0 * x3 + 30.0 * x3 * x) / rise_time,
                        (60.0 * x - 180.0 * x2 + 120.0 * x3) / (rise_time * rise_time),
                    )
                };
                RefPoint {
                    q: amplitude * p,
                    dq: amplitude * dp,
                    ddq: amplitude * ddp,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_derivatives(r: &Reference<2>, t: f64) {
        let dt = 1e-6;
        let (a, b, c) = (r.at(t - dt), r.at(t), r.at(t + dt));
        let dq = (c.q - a.q) / (2.0 * dt);
        let ddq = (c.dq - a.dq) / (2.0 * dt);
        assert!(
            (dq - b.dq).abs().max() < 1e-6,
            "qr' at {t}: {dq} vs {}",
            b.dq
        );
        assert!(
            (ddq - b.ddq).abs().max() < 1e-5,
            "qr'' at {t}: {ddq} vs {}",
            b.ddq
        );
    }

    #[test]
    fn sine_derivatives_are_consistent() {
        let r = Reference::Sine {
            amplitude: Vector::<2>::new(1.0, 0.8),
            omega: 1.0,
        };
        for t in [0.0, 0.3, 1.7, 4.2] {
            check_derivatives(&r, t);
        }
        assert_eq!(r.at(0.0).q, Vector::<2>::zeros());
    }

    #[test]
    fn step_is_smooth_and_holds() {
        let r = Reference::Step {
            amplitude: Vector::<2>::new(1.0, 0.8),
            rise_time: 1.0,
        };
        for t in [0.1, 0.5, 0.9] {
            check_derivatives(&r, t);
        }
        assert_eq!(r.at(0.0).q, Vector::<2>::zeros());
        let end = r.at(1.0);
        assert_eq!(end.q, Vector::<2>::new(1.0, 0.8));
        assert_eq!(end.dq, Vector::<2>::zeros());
        assert_eq!(r.at(3.0), end);
        // p(1/2) = 1/2 by symmetry.
        assert!((r.at(0.5).q[0] - 0.5).abs() < 1e-15);
    }
}
