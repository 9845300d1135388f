//! A run's analysis from its messages, without IPC, shared by the monitor (live) and
//! `launch simulate --faults` (in process):
//!
//! * [`assemble`]: the row of tick k from truth k and estimate k, in tick order.
//! * [`faults`]: fault injection's analysis: per-tick records, the `faults` section, the fault
//!   table, `faults.png`, a soak's log of its hand faults.
//! * [`hist`]: the loop's histograms and the tap their values go through.

#![warn(missing_docs)]

pub mod assemble;
pub mod faults;
pub mod hist;
