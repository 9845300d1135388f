//! The exit codes of every binary of the project, in one place (the README's "Exit codes"
//! table is this list). Every process and every `launch` command ends with one of them.

/// The run (or command) did what it was asked and its verdicts passed.
pub const EXIT_OK: u8 = 0;
/// A verdict failed: bounds violated, diverged, a fault that did not recover, an aborted run,
/// a follower whose plant vanished without a stop, `launch clean` that could not remove a
/// dead run's files.
pub const EXIT_FAILED: u8 = 1;
/// Bad arguments, a bad scenario or fault plan, an input that is no regular file, an output
/// directory or iceoryx2 directory that is not safe to use or is held by another run: a run
/// refused before it started (clap uses 2 too).
pub const EXIT_USAGE: u8 = 2;
/// An I/O or infrastructure failure: an output that could not be written (a full disk),
/// stdout that failed, a process or shared memory that could not be set up.
pub const EXIT_IO: u8 = 3;
/// A run that was not (completely) checked: status `unchecked` (no tick in the bounds window)
/// or `incomplete` (ticks without a row), which every run stopped by SIGINT/SIGTERM is unless
/// a part that ran failed.
pub const EXIT_UNCHECKED: u8 = 4;
