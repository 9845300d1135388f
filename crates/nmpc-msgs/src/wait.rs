//! Bounded waiting: an epoll instance with the subscribers' event `Listener`s and a Linux
//! `timerfd` attached, so a wait ends at the first notification or at an absolute
//! `CLOCK_MONOTONIC` deadline with microsecond precision, and allocates nothing.
//!
//! Why a timerfd: iceoryx2's own timeouts go through `epoll_wait`'s millisecond timeout
//! (WaitSet ~1 ms granularity; `Listener::timed_wait` was measured at ~8 ms). The timerfd is
//! armed with `TFD_TIMER_ABSTIME` and attached like the listeners' descriptors, and the wait
//! itself has no timeout. Why not iceoryx2's `WaitSet`, which this replaces: it allocates on
//! every wake-up (see [`WaitCtx`]).
//!
//! [`WaitPlan`] and [`Waiter::recv_planned`] put a clock release and a bounded spin in front
//! of that wait: sleep (`clock_nanosleep`, absolute) until the input is due, read shared memory,
//! poll it for a bounded time, and only then block on the event.

use core::fmt;
use core::sync::atomic::{AtomicBool, Ordering};

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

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

/// Installs iceoryx2's capture of SIGINT and SIGTERM now (it is otherwise installed at its
/// first use), then unblocks them: a process of the run calls it first thing in `main`. The
/// launcher starts its children with both blocked, so a signal sent while a child starts
/// waits for this handler instead of killing the child by the default action.
pub fn capture_termination_signals() {
    // The first use of iceoryx2's handler installs it; nothing was captured before (both
    // signals are blocked), so nothing is consumed.
    let _ = iceoryx2_bb_posix::signal::SignalHandler::last_signal();
    let set = termination_set();
    // SAFETY: pthread_sigmask on the calling thread, which every thread started later
    // inherits.
    unsafe {
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
    }
}

/// The signals a termination request comes as: SIGINT and SIGTERM.
fn termination_set() -> libc::sigset_t {
    // SAFETY: a zeroed sigset_t, then filled by sigemptyset/sigaddset.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        set
    }
}

/// SIGINT and SIGTERM held back while a process sets up its node and ports, released (and
/// then captured as a termination request) when dropped. iceoryx2 gives up creating a
/// service when a termination request comes in the middle (`Interrupt`), which would end a
/// process stopped during its start-up with a set-up failure instead of the stop that was
/// asked for; held back, the request is seen by the first wait after the set-up.
#[must_use = "the signals are held back only while the guard lives"]
pub struct DeferTermination {
    previous: libc::sigset_t,
}

impl DeferTermination {
    /// Blocks SIGINT and SIGTERM in the calling thread until the guard is dropped.
    pub fn now() -> Self {
        let set = termination_set();
        // SAFETY: a zeroed sigset_t for the previous mask, which pthread_sigmask fills; on
        // the calling thread, whose previous mask is kept to restore.
        unsafe {
            let mut previous: libc::sigset_t = std::mem::zeroed();
            libc::pthread_sigmask(libc::SIG_BLOCK, &set, &mut previous);
            Self { previous }
        }
    }
}

impl Drop for DeferTermination {
    fn drop(&mut self) {
        // SAFETY: restores the mask saved by `now` on the same thread; a signal pending
        // meanwhile is delivered now, to iceoryx2's handler.
        unsafe {
            libc::pthread_sigmask(libc::SIG_SETMASK, &self.previous, std::ptr::null_mut());
        }
    }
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

/// Owns the epoll instance and the timerfd. Create once per process (outside the loop), then
/// [`WaitCtx::waiter`] attaches the listeners.
///
/// Not iceoryx2's `WaitSet`: its `wait_and_process_once` collects the triggered descriptors
/// into two fresh `Vec`s on every wait, two allocations per wake-up of a loop that blocks
/// (every tick in lockstep). This is the same wait on the same descriptors (the listeners are
/// `FileDescriptorBased`) with the events in an array on the stack: no allocation, and the
/// same system calls (one `epoll_wait`, then each triggered listener drained).
pub struct WaitCtx {
    epoll: std::os::fd::OwnedFd,
    timer: TimerFd,
    signals: SignalHandlingMode,
}

impl fmt::Debug for WaitCtx {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use std::os::fd::AsRawFd;
        f.debug_struct("WaitCtx")
            .field("epoll", &self.epoll.as_raw_fd())
            .field("timer", &self.timer)
            .field("signals", &self.signals)
            .finish()
    }
}

/// Events taken by one `epoll_wait` (a waiter has the timer and a few listeners; more ready
/// ones are taken by the next wait, level-triggered).
const MAX_EVENTS: usize = 8;

fn epoll_error(op: &'static str) -> IpcError {
    IpcError::Epoll {
        op,
        source: std::io::Error::last_os_error(),
    }
}

impl WaitCtx {
    /// A wait that reports SIGINT/SIGTERM as [`WaitEvent::TerminationRequested`] (through
    /// iceoryx2's signal handler, as its WaitSet would).
    pub fn new() -> Result<Self, IpcError> {
        Self::with_signal_handling(SignalHandlingMode::HandleTerminationRequests)
    }

    /// A wait with an explicit signal handling mode (`Disabled`: a termination request does not
    /// end it).
    pub fn with_signal_handling(mode: SignalHandlingMode) -> Result<Self, IpcError> {
        use std::os::fd::FromRawFd;
        // SAFETY: plain syscall.
        let raw = unsafe { libc::epoll_create1(libc::EPOLL_CLOEXEC) };
        if raw < 0 {
            return Err(epoll_error("epoll_create1"));
        }
        // SAFETY: a descriptor just created and owned by nobody else: closed on drop.
        let epoll = unsafe { std::os::fd::OwnedFd::from_raw_fd(raw) };
        Ok(Self {
            epoll,
            timer: TimerFd::new()?,
            signals: mode,
        })
    }

    fn ctl(&self, op: i32, fd: i32) -> Result<(), IpcError> {
        use std::os::fd::AsRawFd;
        let mut ev = libc::epoll_event {
            events: libc::EPOLLIN as u32,
            u64: fd as u64,
        };
        // SAFETY: our epoll descriptor, a live descriptor of the caller's, a valid event.
        if unsafe { libc::epoll_ctl(self.epoll.as_raw_fd(), op, fd, &mut ev) } != 0 {
            return Err(epoll_error(if op == libc::EPOLL_CTL_ADD {
                "epoll_ctl(ADD)"
            } else {
                "epoll_ctl(DEL)"
            }));
        }
        Ok(())
    }

    /// Attaches the timerfd and `listeners` (e.g. `[sub.listener()]`); the attachments last as
    /// long as the returned [`Waiter`]. Attaching costs `epoll_ctl` calls: do it once, before
    /// the loop. One waiter per context at a time (a second one's timer is refused).
    pub fn waiter<'a>(&'a self, listeners: &[&'a Listener<Svc>]) -> Result<Waiter<'a>, IpcError> {
        self.ctl(libc::EPOLL_CTL_ADD, self.timer.raw())?;
        // From here on the waiter's drop detaches what was attached, a failure half-way too.
        let mut waiter = Waiter {
            ctx: self,
            listeners: Vec::with_capacity(listeners.len()),
        };
        for &l in listeners {
            let fd = raw_fd(l);
            self.ctl(libc::EPOLL_CTL_ADD, fd)?;
            waiter.listeners.push((l, fd));
        }
        Ok(waiter)
    }
}

fn raw_fd(l: &Listener<Svc>) -> i32 {
    // SAFETY: the number only, for epoll; the listener outlives its attachment.
    unsafe { l.file_descriptor().native_handle() }
}

/// Waits on the attached listeners, bounded by an absolute deadline.
pub struct Waiter<'a> {
    ctx: &'a WaitCtx,
    listeners: Vec<(&'a Listener<Svc>, i32)>,
}

impl Drop for Waiter<'_> {
    fn drop(&mut self) {
        // Errors cannot be acted on here (the descriptors are the caller's and still open).
        for &(_, fd) in &self.listeners {
            let _ = self.ctx.ctl(libc::EPOLL_CTL_DEL, fd);
        }
        let _ = self.ctx.ctl(libc::EPOLL_CTL_DEL, self.ctx.timer.raw());
    }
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

/// What one `epoll_wait` saw.
#[derive(Debug, Clone, Copy, Default)]
struct Seen {
    notified: bool,
    expired: bool,
    gone: bool,
}

impl Waiter<'_> {
    /// Blocks until an attached listener is notified or `CLOCK_MONOTONIC` reaches
    /// `deadline_ns`, whichever is first. Notifications of the triggered listeners are drained
    /// (so the next wait blocks again); the samples themselves stay in the subscribers.
    ///
    /// `EINTR` is retried towards the same deadline; with `HandleTerminationRequests` a
    /// SIGINT/SIGTERM then surfaces as [`WaitEvent::TerminationRequested`] (looked at before
    /// every wait, as iceoryx2's WaitSet does).
    pub fn wait_until(&self, deadline_ns: u64) -> Result<WaitEvent, IpcError> {
        Ok(self.wait_inner(deadline_ns)?.event)
    }

    fn wait_inner(&self, deadline_ns: u64) -> Result<WaitResult, IpcError> {
        self.ctx.timer.arm_at(deadline_ns)?;
        let mut gone = false;
        loop {
            if self.ctx.signals == SignalHandlingMode::HandleTerminationRequests
                && termination_requested()
            {
                return Ok(WaitResult {
                    event: WaitEvent::TerminationRequested,
                    publisher_gone: gone,
                });
            }
            let Some(seen) = self.wait_once()? else {
                continue; // EINTR: retry towards the same (still armed) deadline.
            };
            gone |= seen.gone;
            if seen.notified {
                return Ok(WaitResult {
                    event: WaitEvent::Notified,
                    publisher_gone: gone,
                });
            }
            if seen.expired {
                return Ok(WaitResult {
                    event: WaitEvent::DeadlineReached,
                    publisher_gone: gone,
                });
            }
            // Spurious wake-up (e.g. a timer expiry that was re-armed): wait again.
        }
    }

    /// One `epoll_wait` without a timeout (the timerfd is the deadline), then the triggered
    /// descriptors handled: the timer's expiry read, each listener drained. `None` on EINTR.
    fn wait_once(&self) -> Result<Option<Seen>, IpcError> {
        use std::os::fd::AsRawFd;
        let mut events = [libc::epoll_event { events: 0, u64: 0 }; MAX_EVENTS];
        // SAFETY: our epoll descriptor and an array of MAX_EVENTS events on the stack.
        let n = unsafe {
            libc::epoll_wait(
                self.ctx.epoll.as_raw_fd(),
                events.as_mut_ptr(),
                MAX_EVENTS as i32,
                -1,
            )
        };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EINTR) {
                return Ok(None);
            }
            return Err(IpcError::Epoll {
                op: "epoll_wait",
                source: e,
            });
        }
        let mut seen = Seen::default();
        let timer = self.ctx.timer.raw();
        for ev in &events[..n as usize] {
            let fd = ev.u64 as i32;
            if fd == timer {
                seen.expired |= self.ctx.timer.consume() > 0;
                continue;
            }
            for (listener, _) in self.listeners.iter().filter(|(_, l)| *l == fd) {
                // iceoryx2's, like every other call into it: what it allocates is its own.
                let r = nmpc_rt::foreign(|| {
                    listener.try_wait(|ev| {
                        if ev.id == EVENT_PUBLISHER_DROPPED || ev.id == EVENT_PUBLISHER_DEAD {
                            seen.gone = true;
                        }
                    })
                });
                match r {
                    Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => {}
                    Err(e) => return Err(IpcError::ListenerWait(e)),
                }
                seen.notified = true;
            }
        }
        Ok(Some(seen))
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

#[cfg(test)]
mod defer_tests {
    use super::*;

    #[test]
    fn a_termination_request_during_the_set_up_is_seen_after_it() {
        capture_termination_signals();
        let guard = DeferTermination::now();
        // SAFETY: a signal to this thread; iceoryx2's handler is installed above.
        unsafe { libc::pthread_kill(libc::pthread_self(), libc::SIGTERM) };
        assert!(!termination_requested(), "delivered while held back");
        drop(guard);
        assert!(termination_requested(), "lost when released");
    }
}
