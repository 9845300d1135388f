//! The integration tests of the ABI and the iceoryx2 helpers, one test binary: each file would
//! be a binary of its own otherwise, and each compiles iceoryx2's generic ports anew (half a
//! minute of CI apiece). nextest runs every test in a process of its own, which `signals`
//! needs (iceoryx2's termination flag is process-global); under `cargo test` run it alone
//! (`cargo test -p nmpc-msgs --test msgs signals::`).

mod ipc;
mod signals;
mod trust;
