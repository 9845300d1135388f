//! A loop process's side of the faults ordered by hand (`launch inject`): the orders the
//! launcher publishes on `faults`, looked at once every [`POLL_EVERY`] ticks outside the
//! tick's critical path, and merged into the process's [`TickFaults`] without allocating (the
//! room is reserved before the loop). Kill and stop orders are the launcher's to carry out,
//! and other processes' orders are not this one's: both are skipped.

use nmpc_core::faults::TickFaults;
use nmpc_core::Role;
use nmpc_msgs::FaultOrder;

/// Ticks between two looks at the `faults` topic: 10 ms at 10 kHz, a fifth of the 50 ms by
/// which a hand fault starts after its order.
pub const POLL_EVERY: u64 = 100;

/// What became of one order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Merged {
    /// Added to the process's faults.
    Added,
    /// Not this process's to inject (another target, a kill, a stop, already known).
    Skipped,
    /// It does not decode, or there was no room left: not injected.
    Refused,
}

/// The orders a process has seen.
#[derive(Debug, Clone, Copy)]
pub struct Orders {
    process: Role,
    h: f64,
    /// The next tick at which to look.
    next: u64,
    /// Orders added, skipped, refused.
    pub added: u32,
    /// Orders for others (or kill and stop).
    pub skipped: u32,
    /// Orders that could not be merged.
    pub refused: u32,
    /// The latest added order's first tick was already past when it was merged.
    pub late: u32,
}

impl Orders {
    /// The orders of `process`, a run of period `h` s.
    pub fn new(process: Role, h: f64) -> Self {
        Self {
            process,
            h,
            next: 0,
            added: 0,
            skipped: 0,
            refused: 0,
            late: 0,
        }
    }

    /// True once every [`POLL_EVERY`] ticks of `seq` (the last tick handled), and before
    /// the first tick (`None`).
    #[inline]
    pub fn due(&mut self, seq: Option<u64>) -> bool {
        let k = seq.unwrap_or(0);
        if k >= self.next {
            self.next = (k / POLL_EVERY + 1) * POLL_EVERY;
            true
        } else {
            false
        }
    }

    /// Merges `order` into `faults` (at tick `now`, the last handled). Never allocates.
    pub fn merge(&mut self, order: &FaultOrder, faults: &mut TickFaults, now: u64) -> Merged {
        let Ok(f) = order.fault(self.h) else {
            self.refused += 1;
            return Merged::Refused;
        };
        if f.target != self.process || !f.in_process() {
            self.skipped += 1;
            return Merged::Skipped;
        }
        match faults.add(&f) {
            Ok(true) => {
                self.added += 1;
                if f.start_tick <= now {
                    self.late += 1;
                }
                Merged::Added
            }
            Ok(false) => {
                self.skipped += 1;
                Merged::Skipped
            }
            Err(_) => {
                self.refused += 1;
                Merged::Refused
            }
        }
    }

    /// For the summary line.
    pub fn summary(&self) -> String {
        format!(
            "hand fault orders: {} merged ({} after their start), {} not this process's, {} refused",
            self.added, self.late, self.skipped, self.refused
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::faults::{FaultPlan, TickAction, MAX_HAND_FAULTS};

    const H: f64 = 1e-4;

    fn order(text: &str, index: usize, seq: u64) -> FaultOrder {
        let plan = FaultPlan::from_toml(text, "t", "t", H, 6.0).unwrap();
        let mut f = plan.faults[0];
        f.index = index;
        FaultOrder::of(&f, seq, H)
    }

    #[test]
    fn polls_once_every_100_ticks() {
        let mut o = Orders::new(Role::Controller, H);
        assert!(o.due(None));
        assert!(!o.due(Some(0)));
        assert!(!o.due(Some(99)));
        assert!(o.due(Some(100)));
        assert!(!o.due(Some(150)));
        assert!(o.due(Some(1234)));
        assert!(!o.due(Some(1299)));
    }

    #[test]
    fn merges_its_own_in_process_orders_once_and_skips_the_rest() {
        let plan = FaultPlan::from_toml(
            "[[fault]]\nkind = \"corrupt\"\ntarget = \"controller\"\nstart_s = 0.1\nticks = 3\n",
            "t",
            "t",
            H,
            6.0,
        )
        .unwrap();
        let mut faults = plan.tick_faults(Role::Controller);
        let mut o = Orders::new(Role::Controller, H);
        let delay = order(
            "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.2\nticks = 10\nextra_us = 50\n",
            1,
            0,
        );
        assert_eq!(o.merge(&delay, &mut faults, 1500), Merged::Added);
        assert_eq!(
            faults.at(2005),
            Some((
                TickAction::Delay {
                    extra_ns: 50_000,
                    mode: nmpc_core::faults::DelayMode::Sleep
                },
                1
            ))
        );
        assert_eq!(faults.at(2010), None);
        // The plan's fault is still there.
        assert!(matches!(faults.at(1001), Some((TickAction::Corrupt(_), 0))));
        // History brings it again: known.
        assert_eq!(o.merge(&delay, &mut faults, 1600), Merged::Skipped);
        let kill = order(
            "[[fault]]\nkind = \"kill\"\ntarget = \"controller\"\nstart_s = 0.3\n",
            2,
            1,
        );
        assert_eq!(o.merge(&kill, &mut faults, 1600), Merged::Skipped);
        let other = order(
            "[[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 0.3\nticks = 4\n",
            3,
            2,
        );
        assert_eq!(o.merge(&other, &mut faults, 1600), Merged::Skipped);
        assert_eq!(faults.at(3001), None);
        let bad = FaultOrder { kind: 99, ..delay };
        assert_eq!(o.merge(&bad, &mut faults, 1600), Merged::Refused);
        assert_eq!((o.added, o.skipped, o.refused, o.late), (1, 3, 1, 0));
    }

    #[test]
    fn merging_stops_at_the_reserved_room_instead_of_growing() {
        let mut faults = FaultPlan::empty().tick_faults(Role::Plant);
        let mut o = Orders::new(Role::Plant, H);
        let orders: Vec<FaultOrder> = (0..MAX_HAND_FAULTS + 1)
            .map(|i| {
                order(
                    &format!(
                        "[[fault]]\nkind = \"drop\"\ntarget = \"plant\"\nstart_s = {}\nticks = 2\n",
                        0.001 * (i + 1) as f64
                    ),
                    i,
                    i as u64,
                )
            })
            .collect();
        let mut added = 0;
        for ord in &orders[..MAX_HAND_FAULTS] {
            if o.merge(ord, &mut faults, 0) == Merged::Added {
                added += 1;
            }
        }
        assert_eq!(added, MAX_HAND_FAULTS);
        assert_eq!(
            o.merge(&orders[MAX_HAND_FAULTS], &mut faults, 0),
            Merged::Refused
        );
    }
}
