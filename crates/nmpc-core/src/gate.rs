//! The plant's command gate: what a plant integrates when a command arrives late, invalid
//! or not at all. The plant never integrates a torque that is not finite or beyond its
//! limits; it holds the last applied torque instead (docs/design.md section 6, realtime mode).

use crate::Vector;

/// Why a command was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reject {
    /// No command for this tick arrived within the budget.
    Missing,
    /// A torque or eta^ entry is NaN or infinite.
    NotFinite,
    /// A torque entry exceeds the divergence limit or the scenario's torque limit.
    OutOfRange,
    /// The command does not answer this tick (wrong sample time, or published before the
    /// measurement it would answer).
    Stale,
    /// The controller itself marked the command as not to be applied (its estimate was stale
    /// or invalid).
    Rejected,
    /// The tick was skipped: the plant woke a whole period or more late and ran it without
    /// asking the controller (no command was awaited).
    Skipped,
}

/// The torque a plant applies over one period, and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Applied<const N: usize> {
    /// The torque integrated, N m.
    pub u: Vector<N>,
    /// The eta^ that came with it, N m (passed on to the observer with u).
    pub eta: Vector<N>,
    /// `None` when the command of this tick was applied, else why it was held.
    pub held: Option<Reject>,
}

/// Validates commands and holds the last good torque.
#[derive(Debug, Clone)]
pub struct CommandGate<const N: usize> {
    /// Magnitude beyond which a command is a divergence (default 1e8).
    pub divergence_limit: f64,
    /// The scenario's per-joint torque limit, if any.
    pub torque_limit: Option<Vector<N>>,
    last: Applied<N>,
}

impl<const N: usize> CommandGate<N> {
    /// A gate that holds zero torque until the first good command.
    pub fn new(divergence_limit: f64, torque_limit: Option<Vector<N>>) -> Self {
        Self {
            divergence_limit,
            torque_limit,
            last: Applied {
                u: Vector::zeros(),
                eta: Vector::zeros(),
                held: None,
            },
        }
    }

    /// Checks one command's values.
    pub fn check(&self, u: &Vector<N>, eta: &Vector<N>) -> Result<(), Reject> {
        if !(u.iter().all(|x| x.is_finite()) && eta.iter().all(|x| x.is_finite())) {
            return Err(Reject::NotFinite);
        }
        if u.iter().any(|x| x.abs() > self.divergence_limit) {
            return Err(Reject::OutOfRange);
        }
        if let Some(lim) = &self.torque_limit {
            if u.iter().zip(lim.iter()).any(|(x, l)| x.abs() > *l) {
                return Err(Reject::OutOfRange);
            }
        }
        Ok(())
    }

    /// The torque for this tick: the command when it is present and valid, else the last
    /// applied torque, held.
    pub fn apply(&mut self, cmd: Option<(&Vector<N>, &Vector<N>)>) -> Applied<N> {
        self.apply_checked(cmd.ok_or(Reject::Missing).map(|(u, eta)| (*u, *eta)))
    }

    /// Like [`CommandGate::apply`], for a command that the caller has already judged on what
    /// the gate cannot see (presence, seq, sample time, the controller's status): `Err` holds
    /// with that reason, `Ok` is then checked for finiteness and range.
    pub fn apply_checked(&mut self, cmd: Result<(Vector<N>, Vector<N>), Reject>) -> Applied<N> {
        let verdict = cmd.and_then(|(u, eta)| self.check(&u, &eta).map(|()| (u, eta)));
        self.last = match verdict {
            Ok((u, eta)) => Applied { u, eta, held: None },
            Err(why) => Applied {
                held: Some(why),
                ..self.last
            },
        };
        self.last
    }

    /// The last applied torque.
    pub fn last(&self) -> &Applied<N> {
        &self.last
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_the_last_good_torque_on_anything_bad() {
        let mut g = CommandGate::<2>::new(1e8, Some(Vector::<2>::new(500.0, 500.0)));
        let ok = Vector::<2>::new(10.0, -5.0);
        let eta = Vector::<2>::new(1.0, 2.0);
        assert_eq!(g.apply(Some((&ok, &eta))).held, None);
        for (bad, why) in [
            (Vector::<2>::new(f64::NAN, 0.0), Reject::NotFinite),
            (Vector::<2>::new(0.0, f64::INFINITY), Reject::NotFinite),
            (Vector::<2>::new(600.0, 0.0), Reject::OutOfRange),
        ] {
            let a = g.apply(Some((&bad, &eta)));
            assert_eq!((a.u, a.eta, a.held), (ok, eta, Some(why)));
        }
        let a = g.apply(None);
        assert_eq!((a.u, a.held), (ok, Some(Reject::Missing)));
        let nan_eta = Vector::<2>::new(f64::NAN, 0.0);
        assert_eq!(g.apply(Some((&ok, &nan_eta))).held, Some(Reject::NotFinite));
    }

    #[test]
    fn divergence_limit_applies_without_a_torque_limit() {
        let mut g = CommandGate::<2>::new(1e8, None);
        let big = Vector::<2>::new(2.7e7, 0.0);
        assert_eq!(g.apply(Some((&big, &Vector::zeros()))).held, None);
        let huge = Vector::<2>::new(1.5e8, 0.0);
        let a = g.apply(Some((&huge, &Vector::zeros())));
        assert_eq!((a.u, a.held), (big, Some(Reject::OutOfRange)));
    }

    #[test]
    fn starts_from_zero_torque() {
        let mut g = CommandGate::<2>::new(1e8, None);
        assert_eq!(g.apply(None).u, Vector::<2>::zeros());
    }
}
