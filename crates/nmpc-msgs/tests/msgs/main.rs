//! The integration tests of the ABI and the iceoryx2 helpers, one test binary: each file would
//! be a binary of its own otherwise, and each compiles iceoryx2's generic ports anew (half a
//! minute of CI apiece). nextest runs every test in a process of its own, which `signals`
//! needs (iceoryx2's termination flag is process-global); under `cargo test` run it alone
//! (`cargo test -p nmpc-msgs --test msgs signals::`).

/// Counts the allocations (`hygiene`): each test runs in a process of its own under nextest.
#[global_allocator]
static ALLOC: nmpc_rt::CountingAlloc = nmpc_rt::CountingAlloc;

mod hygiene;
mod ipc;
mod signals;
mod trust;
