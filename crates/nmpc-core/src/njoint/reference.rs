//! References qr(t) for n joints: the paper's (a sine or a smoothed step about 0, as the
//! const-generic code has them) and two an arm needs that start at its pose at rest.

use crate::reference::Reference;

use super::{JointVector, RefPoint, MAX_JOINTS};

/// The quintic time scaling s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1], and its
/// first and second derivatives: zero speed and acceleration at both ends.
fn quintic(tau: f64) -> (f64, f64, f64) {
    if tau <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    if tau >= 1.0 {
        return (1.0, 0.0, 0.0);
    }
    let (t2, t3) = (tau * tau, tau * tau * tau);
    (
        t3 * (10.0 - 15.0 * tau + 6.0 * t2),
        30.0 * t2 * (1.0 - 2.0 * tau + t2),
        60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2),
    )
}

/// A reference for n joints (entries past n 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trajectory {
    /// One of the paper's references (a sine, a smoothed step), bit for bit as the
    /// const-generic code evaluates it.
    Paper(Reference<MAX_JOINTS>),
    /// Per joint qr_i = c_i + a_i (1 - cos(w_i t)): from the pose c at rest (speed 0 at
    /// t = 0, so that an arm at rest starts on it), swinging between c and c + 2a.
    Swing {
        /// The start pose c.
        center: JointVector,
        /// a per joint.
        amplitude: JointVector,
        /// w per joint, rad/s.
        omega: JointVector,
    },
    /// A point-to-point move from `from` to `to` on the quintic scaling over
    /// [start, start + duration): at rest before and after.
    Quintic {
        /// The pose before the move.
        from: JointVector,
        /// The pose after it.
        to: JointVector,
        /// When the move starts, s.
        start: f64,
        /// How long it takes, s (> 0).
        duration: f64,
    },
}

impl Trajectory {
    /// qr, qr', qr'' at time `t`.
    #[inline]
    pub fn at(&self, t: f64) -> RefPoint {
        match self {
            Self::Paper(r) => RefPoint::from(&r.at(t)),
            Self::Swing {
                center,
                amplitude,
                omega,
            } => {
                let wt = omega * t;
                let (c, s) = (wt.map(f64::cos), wt.map(f64::sin));
                RefPoint {
                    q: center + amplitude.component_mul(&(JointVector::repeat(1.0) - c)),
                    dq: amplitude.component_mul(omega).component_mul(&s),
                    ddq: amplitude
                        .component_mul(omega)
                        .component_mul(omega)
                        .component_mul(&c),
                }
            }
            Self::Quintic {
                from,
                to,
                start,
                duration,
            } => {
                let (s, ds, dds) = quintic((t - start) / duration);
                let d = to - from;
                RefPoint {
                    q: from + d * s,
                    dq: d * (ds / duration),
                    ddq: d * (dds / (duration * duration)),
                }
            }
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

    /// Central differences of q and q' give q' and q''.
    fn derivatives_agree(r: &Trajectory, t: f64) {
        let d = 1e-6;
        let (a, b, c) = (r.at(t - d), r.at(t), r.at(t + d));
        let dq = (c.q - a.q) / (2.0 * d);
        let ddq = (c.dq - a.dq) / (2.0 * d);
        assert!((dq - b.dq).amax() < 1e-6, "q' at {t}");
        assert!((ddq - b.ddq).amax() < 1e-5, "q'' at {t}");
    }

    #[test]
    fn a_swing_starts_at_rest_at_its_center() {
        let r = Trajectory::Swing {
            center: v(&[0.1, -0.7]),
            amplitude: v(&[0.3, 0.2]),
            omega: v(&[1.0, 2.0]),
        };
        let p = r.at(0.0);
        assert_eq!((p.q, p.dq), (v(&[0.1, -0.7]), JointVector::zeros()));
        for t in [0.3, 1.0, 2.5] {
            derivatives_agree(&r, t);
        }
        assert!((r.at(std::f64::consts::PI).q[0] - 0.7).abs() < 1e-12);
    }

    #[test]
    fn a_quintic_move_rests_at_both_ends() {
        let r = Trajectory::Quintic {
            from: v(&[0.0, 1.0]),
            to: v(&[1.0, -1.0]),
            start: 0.5,
            duration: 2.0,
        };
        assert_eq!(r.at(0.0).q, v(&[0.0, 1.0]));
        assert_eq!(r.at(0.5).dq, JointVector::zeros());
        let end = r.at(2.5);
        assert_eq!(
            (end.q, end.dq, end.ddq),
            (v(&[1.0, -1.0]), JointVector::zeros(), JointVector::zeros())
        );
        assert!((r.at(1.5).q - v(&[0.5, 0.0])).amax() < 1e-15);
        for t in [0.7, 1.5, 2.3] {
            derivatives_agree(&r, t);
        }
    }
}
