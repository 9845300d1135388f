//! Why a tick was missed: a stall report.
//!
//! The launcher records the kernel's own trace events on the loop's CPUs (`sched_switch`,
//! `sched_wakeup`, `irq_handler_entry/exit`, `softirq_entry/exit`, `local_timer_entry/exit`)
//! in a tracefs instance with the `mono` clock, the clock of the messages' time stamps. This
//! crate is what it does with them, with no tracefs and no clock of its own:
//!
//! - [`trace`]: the events, parsed from tracefs' text `trace` file line by line;
//! - [`analyse`]: each CPU's trace as a timeline of who held the CPU (a task, an interrupt, a
//!   softirq, or nobody of this machine: a stretch with no event at all, the vCPU away), and
//!   the run's missed ticks cut into bursts, each with what held the loop's CPUs during it
//!   (its culprits) and a sentence naming the largest one (its cause). A burst nothing in
//!   the trace explains is reported as such and counted, never dropped;
//! - [`work`]: the loop's own fixed work as its tasks timed it (the record's compute and
//!   integration times), the evidence that a burst the loop seemed to cause itself was a
//!   vCPU that ran slowly or was away under that work.

pub mod analyse;
pub mod trace;
pub mod work;

pub use analyse::{
    analyse, Burst, Category, CauseShare, Config, Culprit, CulpritKind, FaultSpan, MissedTick,
    Origin, Roles, StallReport, Summary,
};
pub use trace::{CpuTrace, Event, Kind, NameId, Names, ParseError, Task, Trace};
pub use work::{Work, WorkKind, Works};
