//! The monitor of a run (docs/processes.md): it listens to every topic and never takes part
//! in the loop.
//!
//! * per-topic sequence accounting: `nmpc_core::seqs` (one tracker for the followers and the monitor).
//! * [`assemble`]: the row of tick k from truth k and estimate k, in tick order (pure).
//! * [`timing`]: the HdrHistograms of the loop's latencies, with coordinated omission
//!   handled (a deadline miss is recorded, not dropped).
//! * [`hgrm`]: HdrHistogram's percentile-distribution text format (`.hgrm`).
//! * [`report`]: the `timing`, `samples` and `run` sections of `report.json`, and the
//!   printed timing table.
//! * [`faults`]: fault injection's side of the monitor: per-tick records, the `faults`
//!   section, the fault table, `faults.png`.
//! * [`soak`]: soak mode (`--soak-interval-s`): per-interval HdrHistogram log and JSON lines,
//!   in bounded memory.
//! * [`record`]: the run record (`record.nmpcrec`), every message received, for `launch replay`.
//! * [`monitor`]: the process itself: the polling loop over iceoryx2 and the outputs.

#![warn(missing_docs)]

pub mod assemble;
pub mod faults;
pub mod hgrm;
pub mod live;
pub mod monitor;
pub mod record;
pub mod report;
pub mod soak;
pub mod timing;
