//! The monitor of a run (docs/processes.md): it listens to every topic and never takes part
//! in the loop.
//!
//! * per-topic sequence accounting: `nmpc_core::seqs` (one tracker for the followers and the monitor).
//! * row assembly and the fault analysis: `nmpc_analysis` (shared with `launch simulate`).
//! * [`timing`]: the HdrHistograms of the loop's latencies, with coordinated omission
//!   handled (a deadline miss is recorded, not dropped).
//! * [`hgrm`]: HdrHistogram's percentile-distribution text format (`.hgrm`).
//! * [`report`]: the `timing`, `samples` and `run` sections of `report.json`, and the
//!   printed timing table.
//! * [`soak`]: soak mode (`--soak-interval-s`): per-interval HdrHistogram log and JSON lines,
//!   in bounded memory.
//! * [`record`]: the run record (`record.nmpcrec`), every message received, for `launch replay`.
//! * `session`: what the monitor keeps while the run goes, one handler for the loop topics.
//! * `outputs`: the run's outputs at its end, the summary and the exit code.
//! * [`monitor`]: the process itself: the polling loop over iceoryx2 and the outputs.

#![warn(missing_docs)]

pub mod hgrm;
pub mod live;
pub mod monitor;
mod outputs;
pub mod record;
pub mod report;
mod session;
pub mod soak;
pub mod timing;
