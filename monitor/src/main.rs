//! `monitor`: the run's listener (docs/processes.md). See the library's [`monitor::monitor`]
//! module for what it does and `monitor --help` for its command line.

fn main() {
    std::process::exit(i32::from(monitor::monitor::main_with_args()));
}
