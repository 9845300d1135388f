//! The crate only carries the benchmarks (`benches/core.rs`).
