//! How a loop stage is woken for its input (docs/design.md section 6 leaves it to the
//! implementation, measured on the host at hand), and the run's schedule it is woken by.
//!
//! - [`Wake::Event`]: block on the input's event until it is notified (a system call and a
//!   context switch per hop on the publisher's and the waiter's side).
//! - [`Wake::Clock`]: sleep (`clock_nanosleep`, absolute) until the input is due, minus a lead,
//!   then read shared memory; poll it for up to `spin` (bounded), and only then block on the
//!   event as a fallback. The stage never drains its listener on the normal path, so the
//!   publisher's notifications cost no system call either.
//!
//! Every stage may also spin: poll its input for a bounded time before it blocks
//! ([`StageWake::spin_ns`], at most [`MAX_SPIN_US`]), so a `SCHED_FIFO` stage keeps its CPU
//! busy for a fraction of each period only, far from the 95 % at which RT throttling cuts in.

use clap::{Args, ValueEnum};
use nmpc_msgs::{Control, Header, TickKind, TimingMode};
use serde::{Deserialize, Serialize};

/// The longest spin a stage may ask for, us: half a period of the 10 kHz loop.
pub const MAX_SPIN_US: u64 = 50;

/// The longest spin of a stage whose spin yields the CPU between two looks (a normally
/// scheduled lockstep stage): 1 ms, then the event.
pub const MAX_YIELDING_SPIN_US: u64 = 1_000;

/// How a stage waits for its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wake {
    /// Block on the input's event.
    #[default]
    Event,
    /// Sleep until the input is due (realtime), read it, then spin, then the event.
    Clock,
}

impl Wake {
    /// The name in placement files and reports.
    pub fn name(self) -> &'static str {
        match self {
            Wake::Event => "event",
            Wake::Clock => "clock",
        }
    }
}

/// The wake-up arguments every loop process takes (`launch` passes them from the placement).
#[derive(Args, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WakeArgs {
    /// How the stage waits for its input: `event` (block on its notification) or `clock`
    /// (realtime: sleep until it is due, read shared memory, then `--spin-us`, then the
    /// event as a fallback; lockstep has no clock and uses the event).
    #[arg(long, value_enum, default_value_t = Wake::Event)]
    pub wake: Wake,
    /// `clock`: wake this long before the input is due, us (the observer and the controller:
    /// before the tick's deadline t0 + k h; the plant: ignored).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=50))]
    pub release_lead_us: u64,
    /// Poll for the input this long before blocking on its event, us (0: no spin): after the
    /// release with `clock`, from the start of the wait with `event`. At most 50 us, or
    /// 1000 us with `--spin-yields`.
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=MAX_YIELDING_SPIN_US))]
    pub spin_us: u64,
    /// Yield the CPU (`sched_yield`) between two looks of a spin: for a normally scheduled
    /// stage that shares its CPU with another stage of the loop.
    #[arg(long)]
    pub spin_yields: bool,
}

impl WakeArgs {
    /// Checks the spin against its bound: at most [`MAX_SPIN_US`], or
    /// [`MAX_YIELDING_SPIN_US`] for a yielding spin.
    pub fn check(&self) -> Result<(), String> {
        let max = if self.spin_yields {
            MAX_YIELDING_SPIN_US
        } else {
            MAX_SPIN_US
        };
        if self.spin_us > max {
            return Err(format!(
                "--spin-us {}: at most {max} (a spin that does not yield holds its CPU; longer than half a period it keeps a FIFO CPU busy towards RT throttling)",
                self.spin_us
            ));
        }
        Ok(())
    }

    /// The stage's wake-up in ns.
    pub fn stage(&self) -> StageWake {
        StageWake {
            wake: self.wake,
            lead_ns: self.release_lead_us * 1_000,
            spin_ns: self.spin_us * 1_000,
        }
    }
}

/// A stage's wake-up, in ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StageWake {
    /// Event or clock.
    pub wake: Wake,
    /// Clock: how long before the input is due the stage wakes.
    pub lead_ns: u64,
    /// How long the stage polls before it blocks.
    pub spin_ns: u64,
}

impl StageWake {
    /// Today's event chain: no clock, no spin.
    pub const EVENT: Self = Self {
        wake: Wake::Event,
        lead_ns: 0,
        spin_ns: 0,
    };
}

impl core::fmt::Display for StageWake {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.wake {
            Wake::Event => write!(f, "event")?,
            Wake::Clock => write!(f, "clock (lead {} us)", self.lead_ns / 1_000)?,
        }
        if self.spin_ns > 0 {
            write!(f, ", spin {} us", self.spin_ns / 1_000)?;
        }
        Ok(())
    }
}

/// The run's schedule as the plant's `Control::start` gives it: when tick 0 is due, the
/// period, how many warm-up rounds come first, and whether there is a clock at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// `CLOCK_MONOTONIC` ns at which tick 0 is due.
    pub t0_ns: u64,
    /// The period, ns.
    pub period_ns: u64,
    /// Warm-up rounds before tick 0: round `w` is due at `t0 - (warmup - w) h`.
    pub warmup: u64,
    /// Realtime (a clock) or lockstep (none).
    pub realtime: bool,
}

impl Schedule {
    /// The schedule of a `Start`.
    pub fn of_start(c: &Control) -> Self {
        Self {
            t0_ns: c.t0_ns,
            period_ns: c.period_ns,
            warmup: c.warmup_ticks,
            realtime: c.mode() == Ok(TimingMode::Realtime),
        }
    }

    /// When tick `k` is due.
    pub fn tick_due_ns(&self, k: u64) -> u64 {
        k.saturating_mul(self.period_ns).saturating_add(self.t0_ns)
    }

    /// When warm-up round `w` is due (`t0` for `w >= warmup`).
    pub fn warmup_due_ns(&self, w: u64) -> u64 {
        let before = self.warmup.saturating_sub(w).saturating_mul(self.period_ns);
        self.t0_ns.saturating_sub(before)
    }

    /// When the input after `last` is due: the next warm-up round or tick (the first warm-up
    /// round, or tick 0, when nothing came yet). A message of an unknown kind says nothing.
    pub fn next_due_ns(&self, last: Option<&Header>) -> u64 {
        match last.map(|h| (h.tick_kind(), h.seq)) {
            None | Some((None, _)) => self.warmup_due_ns(0),
            Some((Some(TickKind::WarmUp), w)) => self.warmup_due_ns(w.saturating_add(1)),
            Some((Some(TickKind::Tick | TickKind::Skipped), k)) => {
                self.tick_due_ns(k.saturating_add(1))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(warmup: u64) -> Schedule {
        let mut c = Control::start(0, TimingMode::Realtime, 10_000_000, 100_000, 50);
        c.warmup_ticks = warmup;
        Schedule::of_start(&c)
    }

    #[test]
    fn warm_up_rounds_come_before_tick_zero_then_the_ticks() {
        let s = schedule(3);
        assert!(s.realtime);
        assert_eq!(s.next_due_ns(None), 10_000_000 - 300_000);
        let w = |seq| Header::of_kind(seq, 0, TickKind::WarmUp);
        assert_eq!(s.next_due_ns(Some(&w(0))), 10_000_000 - 200_000);
        assert_eq!(s.next_due_ns(Some(&w(2))), 10_000_000);
        let t = |seq, kind| Header::of_kind(seq, 0, kind);
        assert_eq!(s.next_due_ns(Some(&t(0, TickKind::Tick))), 10_100_000);
        assert_eq!(s.next_due_ns(Some(&t(9, TickKind::Skipped))), 11_000_000);
        // No warm-up: tick 0 first.
        assert_eq!(schedule(0).next_due_ns(None), 10_000_000);
        // An unknown kind says nothing about what comes next.
        let mut odd = t(4, TickKind::Tick);
        odd.kind = 99;
        assert_eq!(s.next_due_ns(Some(&odd)), s.warmup_due_ns(0));
        // Saturates instead of wrapping.
        assert_eq!(s.tick_due_ns(u64::MAX), u64::MAX);
        let mut early = schedule(1_000_000);
        early.t0_ns = 5;
        assert_eq!(early.warmup_due_ns(0), 0);
    }

    #[test]
    fn lockstep_has_no_clock_and_wake_args_convert() {
        let c = Control::start(0, TimingMode::Lockstep, 0, 100_000, 5);
        assert!(!Schedule::of_start(&c).realtime);
        let a = WakeArgs {
            wake: Wake::Clock,
            release_lead_us: 10,
            spin_us: 30,
            spin_yields: false,
        };
        assert_eq!(
            a.stage(),
            StageWake {
                wake: Wake::Clock,
                lead_ns: 10_000,
                spin_ns: 30_000
            }
        );
        assert_eq!(WakeArgs::default().stage(), StageWake::EVENT);
        assert_eq!(a.stage().to_string(), "clock (lead 10 us), spin 30 us");
        assert_eq!(StageWake::EVENT.to_string(), "event");
        assert_eq!((Wake::Event.name(), Wake::Clock.name()), ("event", "clock"));
    }
}
