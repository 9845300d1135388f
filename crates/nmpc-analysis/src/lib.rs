//! A run's analysis from its messages, without IPC, shared by the monitor (live) and
//! `launch simulate --faults` (in process):
//!
//! * [`assemble`]: the row of tick k from truth k and estimate k, in tick order.
//! * [`fault_report`]: the analysis of each fault over its window (recovery, detection, lost
//!   samples, bounds), pure, from the per-tick records.
//! * [`faults`]: fault injection's analysis: per-tick records, the `faults` section, the fault
//!   table, `faults.png`, a soak's log of its hand faults.
//! * [`hist`]: the loop's histograms and the tap their values go through.

#![warn(missing_docs)]

pub mod assemble;
pub mod fault_report;
pub mod faults;
pub mod hist;
