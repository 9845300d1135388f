//! Bounded waiting: an iceoryx2 `WaitSet` with the subscribers' event `Listener`s and a Linux
//! `timerfd` attached, so a wait ends at the first notification or at an absolute
//! `CLOCK_MONOTONIC` deadline with microsecond precision.
//!
//! Why a timerfd: iceoryx2's own timeouts go through `epoll_wait`'s millisecond timeout
//! (WaitSet ~1 ms granularity; `Listener::timed_wait` was measured at ~8 ms). The timerfd is
//! armed with `TFD_TIMER_ABSTIME` and attached to the WaitSet like any file descriptor
//! (`WaitSet::attach_notification` accepts anything implementing
//! `SynchronousMultiplexing`), and the WaitSet itself then waits without a timeout.
//!
//! [`WaitPlan`] and [`Waiter::recv_planned`] put a clock release and a bounded spin in front
//! of that wait: sleep (`clock_nanosleep`, absolute) until the input is due, read shared memory,
//! poll it for a bounded time, and only then block on the event.

use core::cell::Cell;
use core::fmt;
use core::sync::atomic::{AtomicBool, Ordering};

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

use crate::error::IpcError;
use crate::ipc::{Subscriber, EVENT_PUBLISHER_DEAD, EVENT_PUBLISHER_DROPPED};
use crate::topics::Svc;
use crate::Message;

/// A non-blocking `CLOCK_MONOTONIC` timerfd armed with absolute deadlines.
pub struct TimerFd {
    fd: FileDescriptor,
}

impl fmt::Debug for TimerFd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // SAFETY: only printing the number.
        write!(f, "TimerFd({})", unsafe { self.fd.native_handle() })
    }
}

impl FileDescriptorBased for TimerFd {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for TimerFd {}

impl TimerFd {
    /// `timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)`.
    pub fn new() -> Result<Self, IpcError> {
        // SAFETY: plain syscall.
        let raw = unsafe {
            libc::timerfd_create(
                libc::CLOCK_MONOTONIC,
                libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(IpcError::Timer {
                op: "timerfd_create",
                source: std::io::Error::last_os_error(),
            });
        }
        // Takes ownership: closed on drop.
        let fd = FileDescriptor::new(raw).ok_or_else(|| IpcError::Timer {
            op: "FileDescriptor::new",
            source: std::io::Error::from_raw_os_error(libc::EBADF),
        })?;
        Ok(Self { fd })
    }

    fn raw(&self) -> i32 {
        // SAFETY: used only for syscalls on our own, still-open descriptor.
        unsafe { self.fd.native_handle() }
    }

    fn settime(&self, value_ns: u64) -> Result<(), IpcError> {
        let spec = libc::itimerspec {
            it_interval: libc::timespec {
                tv_sec: 0,
                tv_nsec: 0,
            },
            it_value: libc::timespec {
                tv_sec: (value_ns / 1_000_000_000) as libc::time_t,
                tv_nsec: (value_ns % 1_000_000_000) as libc::c_long,
            },
        };
        // SAFETY: valid itimerspec; old value not requested.
        let rc = unsafe {
            libc::timerfd_settime(
                self.raw(),
                libc::TFD_TIMER_ABSTIME,
                &spec,
                core::ptr::null_mut(),
            )
        };
        if rc != 0 {
            return Err(IpcError::Timer {
                op: "timerfd_settime",
                source: std::io::Error::last_os_error(),
            });
        }
        Ok(())
    }

    /// Arms the timer to expire at `deadline_ns` (CLOCK_MONOTONIC). A deadline in the past
    /// expires at once. Re-arming discards an expiry that was not read yet.
    pub fn arm_at(&self, deadline_ns: u64) -> Result<(), IpcError> {
        // An it_value of 0 would disarm; 1 ns is in the past anyway.
        self.settime(deadline_ns.max(1))
    }

    /// Disarms the timer.
    pub fn disarm(&self) -> Result<(), IpcError> {
        self.settime(0)
    }

    /// Reads (and so clears) the expiry count; 0 when it has not expired.
    pub fn consume(&self) -> u64 {
        let mut count = 0u64;
        loop {
            // SAFETY: reading 8 bytes into a u64.
            let n = unsafe {
                libc::read(
                    self.raw(),
                    (&mut count as *mut u64).cast::<libc::c_void>(),
                    core::mem::size_of::<u64>(),
                )
            };
            if n == 8 {
                return count;
            }
            if n < 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) {
                continue;
            }
            return 0; // EAGAIN: not expired.
        }
    }
}

/// Why [`Waiter::wait_until`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitEvent {
    /// At least one attached listener was notified (its notifications are drained).
    Notified,
    /// The deadline passed without a notification.
    DeadlineReached,
    /// SIGINT or SIGTERM was received: shut down.
    TerminationRequested,
}

/// Outcome of [`Waiter::recv_until`] / [`Waiter::recv_seq_until`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Recv<M> {
    /// A sample arrived in time.
    Sample(M),
    /// The deadline passed first.
    DeadlineReached,
    /// The publisher's notifier was dropped or found dead, and no sample is buffered.
    PublisherGone,
    /// SIGINT or SIGTERM was received: shut down.
    TerminationRequested,
}

impl<M> Recv<M> {
    /// The sample, if one arrived.
    pub fn sample(self) -> Option<M> {
        match self {
            Recv::Sample(m) => Some(m),
            _ => None,
        }
    }
}

/// Result of [`Waiter::recv_seq_until`]: the outcome plus how many stale samples (older
/// sequence numbers) were discarded on the way.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeqRecv<M> {
    /// The outcome.
    pub outcome: Recv<M>,
    /// Samples with `seq < wanted` that were dropped.
    pub discarded: u32,
}

/// How a loop stage waits for one input: released by the clock, then a bounded spin on the
/// subscriber, then the event (the WaitSet) until a deadline. Every field is an absolute
/// `CLOCK_MONOTONIC` time in ns; 0 (or a time already past) skips that step.
///
/// The release and the spin read shared memory only, so a stage whose input is there by the
/// end of its spin never drains its listener, and the publisher's notifications cost it no
/// system call (see the crate's wake-up design). The spin is bounded by `spin_until_ns` (a
/// few tens of microseconds in a period of 100): a `SCHED_FIFO` stage never keeps its CPU
/// busy long enough for RT throttling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WaitPlan {
    /// Sleep until this time before looking for the input.
    pub release_ns: u64,
    /// Poll the subscriber until this time (capped at `deadline_ns`) before blocking.
    pub spin_until_ns: u64,
    /// Block on the event until this time at most.
    pub deadline_ns: u64,
}

impl WaitPlan {
    /// No release, no spin: block on the event until `deadline_ns` (today's event chain).
    pub const fn event(deadline_ns: u64) -> Self {
        Self {
            release_ns: 0,
            spin_until_ns: 0,
            deadline_ns,
        }
    }
}

/// True once SIGINT or SIGTERM was received (iceoryx2's handler, installed with the WaitSet's
/// `HandleTerminationRequests`). Consumes the signal: call it only where a termination is then
/// acted on.
pub fn termination_requested() -> bool {
    iceoryx2_bb_posix::signal::SignalHandler::termination_requested()
}

/// Sleeps until `deadline_ns` (`clock_nanosleep`, absolute); a signal ends the sleep early only
/// when it is a termination request, which returns `true`. Other signals (EINTR) sleep on.
pub fn sleep_until_or_terminated(deadline_ns: u64) -> bool {
    while nmpc_rt::sleep_until_ns_interruptible(deadline_ns).is_err() {
        if termination_requested() {
            return true;
        }
    }
    false
}

static SPIN_YIELDS: AtomicBool = AtomicBool::new(false);

/// Whether this process's spins yield the CPU between two looks (`sched_yield`). Set it for a
/// normally scheduled process, whose spin would otherwise hold off the other processes of its
/// CPU for a whole time slice; leave it off under `SCHED_FIFO`, where a yield only reaches
/// processes of the same priority and the spin is bounded anyway.
pub fn set_spin_yields(yields: bool) {
    SPIN_YIELDS.store(yields, Ordering::Relaxed);
}

#[inline]
fn spin_pause() {
    if SPIN_YIELDS.load(Ordering::Relaxed) {
        // SAFETY: plain system call without arguments.
        unsafe { libc::sched_yield() };
    } else {
        core::hint::spin_loop();
    }
}

/// Polls `sub` until a sample arrives or `CLOCK_MONOTONIC` reaches `until_ns`; the sample, or
/// `None`. Shared memory only, no system call (the clock is read through the vDSO), unless
/// the spins yield ([`set_spin_yields`]).
#[inline]
pub fn spin_recv<M: Message>(sub: &Subscriber<M>, until_ns: u64) -> Result<Option<M>, IpcError> {
    loop {
        if let Some(m) = sub.try_recv()? {
            return Ok(Some(m));
        }
        if nmpc_rt::now_ns() >= until_ns {
            return Ok(None);
        }
        spin_pause();
    }
}

/// Polls `sub` until it holds a sample (`true`, the sample left in place) or `CLOCK_MONOTONIC`
/// reaches `until_ns` (`false`); looks at least once. Shared memory only.
#[inline]
pub fn spin_until_available<M: Message>(
    sub: &Subscriber<M>,
    until_ns: u64,
) -> Result<bool, IpcError> {
    loop {
        if sub.has_samples()? {
            return Ok(true);
        }
        if nmpc_rt::now_ns() >= until_ns {
            return Ok(false);
        }
        spin_pause();
    }
}

/// Owns the WaitSet and the timerfd. Create once per process (outside the loop), then
/// [`WaitCtx::waiter`] attaches the listeners.
pub struct WaitCtx {
    waitset: WaitSet<Svc>,
    timer: TimerFd,
}

impl fmt::Debug for WaitCtx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("WaitCtx")
            .field("timer", &self.timer)
            .field("attachments", &self.waitset.len())
            .finish()
    }
}

impl WaitCtx {
    /// A WaitSet that reports SIGINT/SIGTERM as [`WaitEvent::TerminationRequested`]
    /// (iceoryx2 installs its signal handlers for that).
    pub fn new() -> Result<Self, IpcError> {
        Self::with_signal_handling(SignalHandlingMode::HandleTerminationRequests)
    }

    /// A WaitSet with an explicit signal handling mode.
    pub fn with_signal_handling(mode: SignalHandlingMode) -> Result<Self, IpcError> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(mode)
            .create::<Svc>()
            .map_err(IpcError::WaitSetCreate)?;
        Ok(Self {
            waitset,
            timer: TimerFd::new()?,
        })
    }

    /// Attaches the timerfd and `listeners` (e.g. `[sub.listener()]`); the attachments last as
    /// long as the returned [`Waiter`]. Attaching costs `epoll_ctl` calls: do it once, before
    /// the loop.
    pub fn waiter<'a>(&'a self, listeners: &[&'a Listener<Svc>]) -> Result<Waiter<'a>, IpcError> {
        let timer_guard = self
            .waitset
            .attach_notification(&self.timer)
            .map_err(IpcError::WaitSetAttach)?;
        let mut attached = Vec::with_capacity(listeners.len());
        for &l in listeners {
            let guard = self
                .waitset
                .attach_notification(l)
                .map_err(IpcError::WaitSetAttach)?;
            attached.push((l, guard));
        }
        Ok(Waiter {
            ctx: self,
            timer_guard,
            listeners: attached,
        })
    }
}

/// Waits on the attached listeners, bounded by an absolute deadline.
pub struct Waiter<'a> {
    ctx: &'a WaitCtx,
    timer_guard: WaitSetGuard<'a, 'a, Svc>,
    listeners: Vec<(&'a Listener<Svc>, WaitSetGuard<'a, 'a, Svc>)>,
}

impl fmt::Debug for Waiter<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Waiter")
            .field("ctx", &self.ctx)
            .field("listeners", &self.listeners.len())
            .finish()
    }
}

/// Internal result of one wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct WaitResult {
    event: WaitEvent,
    publisher_gone: bool,
}

impl Waiter<'_> {
    /// Blocks until an attached listener is notified or `CLOCK_MONOTONIC` reaches
    /// `deadline_ns`, whichever is first. Notifications of the triggered listeners are drained
    /// (so the next wait blocks again); the samples themselves stay in the subscribers.
    ///
    /// `EINTR` (`WaitSetRunResult::Interrupt`) is retried towards the same deadline; a
    /// SIGINT/SIGTERM then surfaces as [`WaitEvent::TerminationRequested`].
    pub fn wait_until(&self, deadline_ns: u64) -> Result<WaitEvent, IpcError> {
        Ok(self.wait_inner(deadline_ns)?.event)
    }

    fn wait_inner(&self, deadline_ns: u64) -> Result<WaitResult, IpcError> {
        let timer = &self.ctx.timer;
        timer.arm_at(deadline_ns)?;
        let notified = Cell::new(false);
        let expired = Cell::new(false);
        let gone = Cell::new(false);
        let drain_error = Cell::new(None);
        loop {
            let result = self
                .ctx
                .waitset
                .wait_and_process_once(|id: WaitSetAttachmentId<Svc>| {
                    if id.has_event_from(&self.timer_guard) {
                        if timer.consume() > 0 {
                            expired.set(true);
                        }
                        return CallbackProgression::Continue;
                    }
                    for (listener, guard) in &self.listeners {
                        if id.has_event_from(guard) {
                            let r = listener.try_wait(|ev| {
                                if ev.id == EVENT_PUBLISHER_DROPPED || ev.id == EVENT_PUBLISHER_DEAD
                                {
                                    gone.set(true);
                                }
                            });
                            if let Err(e) = r {
                                if e != iceoryx2::port::listener::ListenerWaitError::InterruptSignal
                                {
                                    drain_error.set(Some(e));
                                }
                            }
                            notified.set(true);
                        }
                    }
                    CallbackProgression::Continue
                })
                .map_err(IpcError::WaitSetRun)?;
            if let Some(e) = drain_error.take() {
                return Err(IpcError::ListenerWait(e));
            }
            match result {
                WaitSetRunResult::TerminationRequest => {
                    return Ok(WaitResult {
                        event: WaitEvent::TerminationRequested,
                        publisher_gone: gone.get(),
                    })
                }
                // EINTR: retry towards the same (still armed) deadline.
                WaitSetRunResult::Interrupt => continue,
                WaitSetRunResult::AllEventsHandled | WaitSetRunResult::StopRequest => {}
            }
            if notified.get() {
                return Ok(WaitResult {
                    event: WaitEvent::Notified,
                    publisher_gone: gone.get(),
                });
            }
            if expired.get() {
                return Ok(WaitResult {
                    event: WaitEvent::DeadlineReached,
                    publisher_gone: gone.get(),
                });
            }
            // Spurious wake-up (e.g. a timer expiry that was re-armed): wait again.
        }
    }

    /// Returns the next sample of `sub`, waiting until `deadline_ns` at most.
    ///
    /// Checks the subscriber first (no system call if a sample is already there), then waits;
    /// after the deadline it checks once more, so a sample that raced the timer is not lost.
    /// `sub`'s listener must be attached to this waiter.
    pub fn recv_until<M: Message>(
        &self,
        sub: &Subscriber<M>,
        deadline_ns: u64,
    ) -> Result<Recv<M>, IpcError> {
        loop {
            if let Some(m) = sub.try_recv()? {
                return Ok(Recv::Sample(m));
            }
            let r = self.wait_inner(deadline_ns)?;
            match r.event {
                WaitEvent::Notified if !r.publisher_gone => continue,
                WaitEvent::Notified => {
                    return Ok(sub.try_recv()?.map_or(Recv::PublisherGone, Recv::Sample))
                }
                WaitEvent::DeadlineReached => {
                    return Ok(sub.try_recv()?.map_or(Recv::DeadlineReached, Recv::Sample))
                }
                WaitEvent::TerminationRequested => return Ok(Recv::TerminationRequested),
            }
        }
    }

    /// Returns the next sample of `sub` as `plan` says: sleep until its release, look, spin
    /// until its spin time, then wait on the event until its deadline.
    pub fn recv_planned<M: Message>(
        &self,
        sub: &Subscriber<M>,
        plan: &WaitPlan,
    ) -> Result<Recv<M>, IpcError> {
        if plan.release_ns > nmpc_rt::now_ns() && sleep_until_or_terminated(plan.release_ns) {
            return Ok(Recv::TerminationRequested);
        }
        if let Some(m) = spin_recv(sub, plan.spin_until_ns.min(plan.deadline_ns))? {
            return Ok(Recv::Sample(m));
        }
        self.recv_until(sub, plan.deadline_ns)
    }

    /// Like [`Waiter::recv_seq_until`] with a [`WaitPlan`]: the sample of `sub` with
    /// `header.seq == seq` (older ones discarded and counted, a newer one returned as is).
    pub fn recv_seq_planned<M: Message>(
        &self,
        sub: &Subscriber<M>,
        seq: u64,
        plan: &WaitPlan,
    ) -> Result<SeqRecv<M>, IpcError> {
        let mut discarded = 0u32;
        loop {
            match self.recv_planned(sub, plan)? {
                Recv::Sample(m) if m.header().seq < seq => {
                    discarded = discarded.saturating_add(1);
                }
                outcome => return Ok(SeqRecv { outcome, discarded }),
            }
        }
    }

    /// Returns the sample of `sub` with `header.seq == seq`, waiting until `deadline_ns` at
    /// most. Samples with an older `seq` (late answers to earlier ticks) are discarded and
    /// counted; a sample with a newer `seq` is returned as is (the caller fell behind).
    pub fn recv_seq_until<M: Message>(
        &self,
        sub: &Subscriber<M>,
        seq: u64,
        deadline_ns: u64,
    ) -> Result<SeqRecv<M>, IpcError> {
        let mut discarded = 0u32;
        loop {
            match self.recv_until(sub, deadline_ns)? {
                Recv::Sample(m) if m.header().seq < seq => {
                    discarded = discarded.saturating_add(1);
                }
                outcome => return Ok(SeqRecv { outcome, discarded }),
            }
        }
    }
}
