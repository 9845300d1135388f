//! The external disturbance b(t) of (12).

use crate::Vector;

/// A constant torque applied on `[start, end)`, the paper's b = 10 N m on [0.5 s, 4 s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pulse<const N: usize> {
    /// Torque per joint, N m.
    pub torque: Vector<N>,
    /// Start time (inclusive), s.
    pub start: f64,
    /// End time (exclusive), s.
    pub end: f64,
}

/// A disturbance schedule: the sum of the pulses active at t.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Disturbance<const N: usize> {
    /// The pulses, in any order.
    pub pulses: Vec<Pulse<N>>,
}

impl<const N: usize> Disturbance<N> {
    /// b(t), N m.
    #[inline]
    pub fn at(&self, t: f64) -> Vector<N> {
        self.pulses
            .iter()
            .filter(|p| t >= p.start && t < p.end)
            .fold(Vector::zeros(), |acc, p| acc + p.torque)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_pulse_is_half_open() {
        let b = Disturbance {
            pulses: vec![Pulse {
                torque: Vector::<2>::new(10.0, 10.0),
                start: 0.5,
                end: 4.0,
            }],
        };
        assert_eq!(b.at(0.4999), Vector::<2>::zeros());
        assert_eq!(b.at(0.5), Vector::<2>::new(10.0, 10.0));
        assert_eq!(b.at(3.9999), Vector::<2>::new(10.0, 10.0));
        assert_eq!(b.at(4.0), Vector::<2>::zeros());
        assert_eq!(Disturbance::<2>::default().at(1.0), Vector::<2>::zeros());
    }
}
