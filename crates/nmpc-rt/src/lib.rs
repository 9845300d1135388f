//! Real-time foundation for the NMPC processes (no IPC in here).
//!
//! * [`clock`]: `CLOCK_MONOTONIC` time ([`now_ns`]), absolute sleeps ([`sleep_until_ns`],
//!   `clock_nanosleep(TIMER_ABSTIME)` with `EINTR` retry) and the [`Pacer`] that wakes a loop at
//!   `t0 + k*h` and reports how late it woke.
//! * [`setup`]: the individual real-time steps ([`set_fifo`], [`pin_to_core`], [`lock_memory`],
//!   [`prefault_stack`], [`set_timer_slack_ns`], [`DmaLatencyGuard`]). Each returns a typed
//!   [`RtError`] carrying the OS error, so a caller can warn and go on.
//! * [`config`]: a serde [`RtConfig`] and [`apply`], which runs the configured steps in a sensible
//!   order and returns an [`RtReport`] of what succeeded and what the OS refused.
//! * [`alloc`]: [`CountingAlloc`], a counting global allocator, so that a loop can show that it
//!   makes no allocation.
//! * [`hygiene`]: [`Hygiene`], a loop's allocations and page faults between two snapshots.
//!
//! Machine notes that shaped this crate: a `SCHED_FIFO` thread that is busy for more than
//! `sched_rt_runtime_us` (0.95 s of every second by default) is throttled for the rest of the
//! period, so a FIFO loop must block (sleep or wait on a file descriptor), never busy-poll.
//! `SCHED_OTHER` threads have a default timer slack of 50 us which delays every
//! `clock_nanosleep`/`epoll_wait` wake-up by up to that much; [`set_timer_slack_ns`] lowers it
//! (FIFO threads have no slack).

#![warn(missing_docs)]

pub mod alloc;
pub mod clock;
pub mod config;
pub mod hygiene;
pub mod leave;
pub mod noise;
pub mod setup;
pub mod syscalls;

pub use alloc::{
    allocations, arm_trap, arm_trap_all, disarm_trap, foreign, foreign_allocations, trap_requested,
    trapped, CountingAlloc, TrapRequest,
};
pub use clock::{now_ns, sleep_until_ns, sleep_until_ns_interruptible, Interrupted, Pacer, Wake};
pub use config::{apply, RtConfig, RtReport, RtStep, RtStepKind};
pub use hygiene::Hygiene;
pub use leave::{allowed_cpus, leave_cpus_of, leave_own_cpus};
pub use noise::{spin_loss, SpinLoss};
pub use setup::{
    current_nice, current_scheduler, lock_memory, pin_to_core, prefault_stack, read_dma_latency_us,
    set_fifo, set_fifo_priority, set_nice, set_normal, set_timer_slack_ns, DmaLatencyGuard,
    RtError, SchedPolicy, DMA_LATENCY_PATH, NICE_MIN,
};
pub use syscalls::{mount_tracefs, SyscallCounts, DESIGN_SYSCALLS, TRACEFS};

/// Nanoseconds per second.
pub const NS_PER_SEC: u64 = 1_000_000_000;
