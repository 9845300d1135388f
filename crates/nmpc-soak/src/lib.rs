//! The pure, tested building blocks of soak runs and latency characterization of the
//! four-process NMPC loop:
//!
//! - [`hlog`]: HdrHistogram interval logs (the standard text format HdrHistogram's
//!   `HistogramLogProcessor` reads) for several named histograms, flushed line by line, and a
//!   reader that tolerates a truncated last line;
//! - [`procstat`]: RSS, open file descriptors, CPU time and context switches of a process
//!   from `/proc`;
//! - [`verdict`]: RSS slope, fd growth, p99 drift and miss-rate verdicts over a soak's
//!   per-interval series;
//! - [`report`]: the soak report as JSON and Markdown, and its figures;
//! - [`stress`]: a built-in niced background load, and `stress-ng`'s command line;
//! - [`cyclictest`]: `cyclictest`'s command line and a parser of its histogram output.
//!
//! Nothing here starts the loop processes; the soak driver composes these pieces.

#![warn(missing_docs)]

pub mod chaos;
pub mod cyclictest;
pub mod hlog;
pub mod procstat;
pub mod report;
pub mod stress;
pub mod verdict;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

/// The first executable file named `program` in the directories of `$PATH`, like `which`.
///
/// A `program` containing a `/` is checked as a path instead of searched.
pub fn find_on_path(program: &str) -> Option<PathBuf> {
    if program.contains('/') {
        let p = Path::new(program);
        return is_executable(p).then(|| p.to_path_buf());
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .filter(|dir| !dir.as_os_str().is_empty())
        .map(|dir| dir.join(program))
        .find(|candidate| is_executable(candidate))
}

fn is_executable(path: &Path) -> bool {
    std::fs::metadata(path)
        .map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        .unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_sh_and_not_a_made_up_name() {
        let sh = find_on_path("sh").expect("sh is on PATH");
        assert!(sh.is_absolute() || sh.components().count() > 1);
        assert!(find_on_path("definitely-not-a-program-nmpc-soak").is_none());
        assert_eq!(
            find_on_path("/bin/sh").as_deref(),
            Some(Path::new("/bin/sh"))
        );
        assert!(find_on_path("/nonexistent/sh").is_none());
    }
}
