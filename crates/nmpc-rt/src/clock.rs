//! `CLOCK_MONOTONIC` time, absolute sleeps and the [`Pacer`].

use crate::NS_PER_SEC;

/// Current `CLOCK_MONOTONIC` time in nanoseconds (vDSO, no system call).
///
/// This is the time base of every timestamp exchanged between the processes (`publish_time_ns`,
/// wake times, `t0` of a run): `CLOCK_MONOTONIC` is shared by all processes of one boot.
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) failed");
    ts.tv_sec as u64 * NS_PER_SEC + ts.tv_nsec as u64
}

/// Converts nanoseconds to a `timespec`.
#[inline]
pub(crate) fn timespec_from_ns(ns: u64) -> libc::timespec {
    libc::timespec {
        tv_sec: (ns / NS_PER_SEC) as libc::time_t,
        tv_nsec: (ns % NS_PER_SEC) as libc::c_long,
    }
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns`, with
/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`.
///
/// Never returns early: an `EINTR` (a signal arrived) simply sleeps again towards the same
/// absolute deadline, so interruptions do not accumulate drift. A deadline in the past returns
/// at once. How late it returns depends on the scheduler: under `SCHED_FIFO` a few microseconds;
/// under `SCHED_OTHER` up to the thread's timer slack (50 us by default, see
/// [`set_timer_slack_ns`](crate::set_timer_slack_ns)).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = timespec_from_ns(deadline_ns);
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        match rc {
            0 => return,
            libc::EINTR => continue,
            // EINVAL cannot happen for tv_nsec < 1e9 and a valid clock; do not spin on it.
            other => {
                debug_assert!(false, "clock_nanosleep returned {other}");
                return;
            }
        }
    }
}

/// A signal interrupted [`sleep_until_ns_interruptible`] before its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interrupted;

/// Like [`sleep_until_ns`], but a signal (EINTR) ends the sleep early with [`Interrupted`], so
/// that the caller can look at why (a termination request) and sleep on otherwise.
pub fn sleep_until_ns_interruptible(deadline_ns: u64) -> Result<(), Interrupted> {
    let ts = timespec_from_ns(deadline_ns);
    // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
    let rc = unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            core::ptr::null_mut(),
        )
    };
    match rc {
        libc::EINTR => Err(Interrupted),
        _ => Ok(()),
    }
}

/// One wake-up of a [`Pacer`]: which tick, when it was due and when the thread actually ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// Tick index `k`.
    pub k: u64,
    /// The absolute deadline `t0 + k*h` (CLOCK_MONOTONIC ns).
    pub deadline_ns: u64,
    /// `CLOCK_MONOTONIC` time read right after the sleep returned.
    pub woke_ns: u64,
    /// `woke_ns - deadline_ns` (never negative: the sleep never returns early; if the deadline
    /// had already passed when the wait was called, this is how far behind the loop is).
    pub lateness_ns: u64,
}

impl Wake {
    /// How many whole periods the wake-up is behind schedule (0 when on time).
    pub fn periods_behind(&self, period_ns: u64) -> u64 {
        self.lateness_ns / period_ns.max(1)
    }
}

/// Absolute-deadline pacing: tick `k` is due at `t0_ns + k * period_ns`.
///
/// Deadlines are computed from `k` (never by adding the period to the previous wake time), so a
/// late wake-up does not shift the schedule. The pacer never skips ticks by itself: when the
/// loop falls behind, [`Wake::lateness_ns`] says by how much and the caller decides (the plant
/// records it as a miss rather than dropping it, to avoid coordinated omission).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pacer {
    t0_ns: u64,
    period_ns: u64,
    next_k: u64,
}

impl Pacer {
    /// A pacer whose tick 0 is due at `t0_ns` (CLOCK_MONOTONIC ns), with period `period_ns`.
    ///
    /// # Panics
    /// If `period_ns` is 0.
    pub fn new(t0_ns: u64, period_ns: u64) -> Self {
        assert!(period_ns > 0, "Pacer period must be positive");
        Self {
            t0_ns,
            period_ns,
            next_k: 0,
        }
    }

    /// A pacer whose tick 0 is `lead_ns` from now.
    pub fn starting_in(lead_ns: u64, period_ns: u64) -> Self {
        Self::new(now_ns().saturating_add(lead_ns), period_ns)
    }

    /// Time of tick 0 (CLOCK_MONOTONIC ns).
    pub fn t0_ns(&self) -> u64 {
        self.t0_ns
    }

    /// The period in ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The tick that [`Pacer::wait_next`] will wait for.
    pub fn next_tick(&self) -> u64 {
        self.next_k
    }

    /// Absolute deadline of tick `k`: `t0 + k * period` (saturating at `u64::MAX`).
    pub fn deadline_ns(&self, k: u64) -> u64 {
        k.checked_mul(self.period_ns)
            .and_then(|offset| offset.checked_add(self.t0_ns))
            .unwrap_or(u64::MAX)
    }

    /// Sample time of tick `k` relative to `t0` (`k * period`, the `t_k` of the algorithm).
    pub fn sample_time_ns(&self, k: u64) -> u64 {
        k.saturating_mul(self.period_ns)
    }

    /// The latest tick whose deadline is `<= t_ns`, or `None` before tick 0.
    pub fn tick_at(&self, t_ns: u64) -> Option<u64> {
        t_ns.checked_sub(self.t0_ns).map(|d| d / self.period_ns)
    }

    /// Sleeps until tick `k` is due and reports the wake-up; the next [`Pacer::wait_next`]
    /// waits for `k + 1`. Returns at once (with the lateness) if the deadline has passed.
    pub fn wait_tick(&mut self, k: u64) -> Wake {
        let deadline_ns = self.deadline_ns(k);
        sleep_until_ns(deadline_ns);
        let woke_ns = now_ns();
        self.next_k = k.saturating_add(1);
        Wake {
            k,
            deadline_ns,
            woke_ns,
            lateness_ns: woke_ns.saturating_sub(deadline_ns),
        }
    }

    /// Sleeps until the next tick is due (`0, 1, 2, ...` on successive calls).
    pub fn wait_next(&mut self) -> Wake {
        self.wait_tick(self.next_k)
    }

    /// Sets the tick that [`Pacer::wait_next`] waits for next.
    pub fn set_next_tick(&mut self, k: u64) {
        self.next_k = k;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn now_is_monotonic_and_plausible() {
        let a = now_ns();
        let b = now_ns();
        assert!(b >= a);
        assert!(a > 0);
    }

    #[test]
    fn timespec_conversion() {
        let ts = timespec_from_ns(3 * NS_PER_SEC + 17);
        assert_eq!(ts.tv_sec, 3);
        assert_eq!(ts.tv_nsec, 17);
        let ts = timespec_from_ns(999_999_999);
        assert_eq!(ts.tv_sec, 0);
        assert_eq!(ts.tv_nsec, 999_999_999);
    }

    #[test]
    fn pacer_arithmetic() {
        let p = Pacer::new(1_000, 100_000);
        assert_eq!(p.deadline_ns(0), 1_000);
        assert_eq!(p.deadline_ns(1), 101_000);
        assert_eq!(p.deadline_ns(10_000), 1_000 + 1_000_000_000);
        assert_eq!(p.sample_time_ns(3), 300_000);
        assert_eq!(p.tick_at(999), None);
        assert_eq!(p.tick_at(1_000), Some(0));
        assert_eq!(p.tick_at(100_999), Some(0));
        assert_eq!(p.tick_at(101_000), Some(1));
        // Saturates instead of wrapping.
        assert_eq!(p.deadline_ns(u64::MAX), u64::MAX);
        assert_eq!(Pacer::new(u64::MAX - 5, 10).deadline_ns(1), u64::MAX);
    }

    #[test]
    fn pacer_deadlines_do_not_drift_with_late_wakes() {
        // Tick 0 lies in the past: the wake is late, but tick 1's deadline is still t0 + h.
        let t0 = now_ns().saturating_sub(5_000_000);
        let mut p = Pacer::new(t0, 10_000_000);
        let w0 = p.wait_next();
        assert_eq!(w0.k, 0);
        assert_eq!(w0.deadline_ns, t0);
        assert!(w0.lateness_ns >= 5_000_000);
        assert_eq!(p.next_tick(), 1);
        assert_eq!(p.deadline_ns(1), t0 + 10_000_000);
        let w1 = p.wait_next();
        assert_eq!(w1.k, 1);
        assert!(w1.woke_ns >= t0 + 10_000_000);
        assert_eq!(w1.lateness_ns, w1.woke_ns - w1.deadline_ns);
    }

    #[test]
    fn wake_periods_behind() {
        let w = Wake {
            k: 3,
            deadline_ns: 0,
            woke_ns: 250,
            lateness_ns: 250,
        };
        assert_eq!(w.periods_behind(100), 2);
        assert_eq!(w.periods_behind(0), 250);
    }

    #[test]
    fn sleep_until_never_returns_early() {
        for i in 0..200u64 {
            // Mix of sub-period, odd and zero offsets.
            let offset = (i * 7_919) % 150_000;
            let deadline = now_ns() + offset;
            sleep_until_ns(deadline);
            let woke = now_ns();
            assert!(woke >= deadline, "woke {woke} before deadline {deadline}");
        }
    }

    #[test]
    fn sleep_until_past_deadline_returns_at_once() {
        let start = now_ns();
        sleep_until_ns(start.saturating_sub(1_000_000_000));
        sleep_until_ns(0);
        assert!(now_ns() - start < 50_000_000);
    }

    #[test]
    fn sleep_until_survives_signals() {
        // Interrupt the sleeping thread with a signal that has a no-op handler: the sleep must
        // still not return before the deadline (EINTR is retried).
        extern "C" fn noop(_: libc::c_int) {}
        // SAFETY: installing a no-op handler for SIGUSR2 without SA_RESTART so that
        // clock_nanosleep really sees EINTR.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = noop as *const () as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = 0;
            assert_eq!(
                libc::sigaction(libc::SIGUSR2, &sa, core::ptr::null_mut()),
                0
            );
        }
        let (tx, rx) = std::sync::mpsc::channel();
        let sleeper = std::thread::spawn(move || {
            // SAFETY: pthread_self is always valid.
            tx.send(unsafe { libc::pthread_self() }).unwrap();
            let deadline = now_ns() + 60_000_000;
            sleep_until_ns(deadline);
            now_ns() >= deadline
        });
        let tid = rx.recv().unwrap();
        for _ in 0..5 {
            std::thread::sleep(std::time::Duration::from_millis(5));
            // SAFETY: the thread is alive until it has slept 60 ms; we signal it within ~25 ms.
            unsafe { libc::pthread_kill(tid, libc::SIGUSR2) };
        }
        assert!(sleeper.join().unwrap());
    }
}
