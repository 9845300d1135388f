//! What a run may take of the machine, checked before it starts (exit 2 with the figure it
//! would need), so that a long run is refused instead of aborting mid-way.
//!
//! Memory does not grow with the duration (the trajectory is streamed, the figures keep at
//! most the values of `nmpc_plot::PLOT_ROWS_MAX` rows of the paper's arm whatever the joint
//! count, the monitor's per-tick state is in rings of fixed size), except for two things
//! that are checked here:
//!
//! - a run with a fault plan: the monitor keeps one fault record per tick for the analysis
//!   ([`fault_records`]);
//! - the trajectory on disk: about [`TRAJECTORY_ROW_BYTES`] per tick, which must fit in the
//!   free space of the output directory's filesystem ([`trajectory_disk`]).

use std::path::Path;

use thiserror::Error;

/// The largest memory the per-tick fault records may take, bytes (1 GiB; less when the
/// machine has less than twice that available: half of `MemAvailable`).
pub const FAULT_RECORDS_MAX_BYTES: u64 = 1 << 30;

/// Bytes of `trajectory.csv` per tick, as an estimate for the free-space check: 17 values
/// printed bit-exact, about 20 characters each (the default scenario's rows average 330
/// bytes; this is the upper end seen).
pub const TRAJECTORY_ROW_BYTES: u64 = 360;

/// A run refused before it starts.
#[derive(Debug, Error)]
pub enum LimitError {
    /// The fault records would not fit.
    #[error("a fault plan keeps one {record_bytes}-byte record per tick: {ticks} ticks need {} MB, more than the limit of {} MB (min(1 GiB, half of MemAvailable)); shorten the run to at most {max_s:.0} s", mb(*need), mb(*limit))]
    FaultRecords {
        /// Ticks of the run.
        ticks: u64,
        /// Size of one record.
        record_bytes: u64,
        /// Bytes needed.
        need: u64,
        /// The limit.
        limit: u64,
        /// The longest run that fits, s.
        max_s: f64,
    },
    /// The trajectory would not fit on the output filesystem.
    #[error("trajectory.csv of {ticks} ticks needs about {} MB (at {TRAJECTORY_ROW_BYTES} bytes per tick), more than the {} MB free under {dir}; shorten the run to at most {max_s:.0} s or choose another --out", mb(*need), mb(*free))]
    Disk {
        /// Ticks of the run.
        ticks: u64,
        /// Bytes needed.
        need: u64,
        /// Bytes free.
        free: u64,
        /// The output directory.
        dir: String,
        /// The longest run that fits, s.
        max_s: f64,
    },
}

fn mb(b: u64) -> String {
    format!("{:.1}", b as f64 / 1e6)
}

/// `MemAvailable` of `/proc/meminfo`, bytes (`None` if unreadable).
pub fn mem_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The limit of the fault records: [`FAULT_RECORDS_MAX_BYTES`], or half of `MemAvailable`
/// when that is less.
pub fn fault_records_limit() -> u64 {
    mem_available().map_or(FAULT_RECORDS_MAX_BYTES, |m| {
        FAULT_RECORDS_MAX_BYTES.min(m / 2)
    })
}

/// Checks that `ticks` fault records of `record_bytes` each fit in `limit` bytes.
pub fn fault_records(ticks: u64, record_bytes: u64, h: f64, limit: u64) -> Result<(), LimitError> {
    let need = ticks.saturating_mul(record_bytes);
    if need <= limit {
        return Ok(());
    }
    Err(LimitError::FaultRecords {
        ticks,
        record_bytes,
        need,
        limit,
        max_s: (limit / record_bytes.max(1)) as f64 * h,
    })
}

/// Checks that a fault run of `ticks` ticks of `h` s keeps its per-tick fault records of
/// `record_bytes` each (`nmpc_analysis::fault_report::TickRecord`) within
/// [`fault_records_limit`] on this machine.
pub fn fault_run_records(ticks: u64, h: f64, record_bytes: u64) -> Result<(), LimitError> {
    fault_records(ticks, record_bytes, h, fault_records_limit())
}

/// Free bytes for an unprivileged writer on the filesystem of `dir` (`None` if unknown).
pub fn free_bytes(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: `c` is a valid NUL-terminated path; `st` is plain data written by statvfs.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| (st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

/// Checks that a trajectory of `ticks` rows fits in `free` bytes (the free space under
/// `dir`; unknown: not checked).
pub fn trajectory_disk(
    ticks: u64,
    h: f64,
    dir: &Path,
    free: Option<u64>,
) -> Result<(), LimitError> {
    let Some(free) = free else {
        return Ok(());
    };
    let need = ticks.saturating_mul(TRAJECTORY_ROW_BYTES);
    if need <= free {
        return Ok(());
    }
    Err(LimitError::Disk {
        ticks,
        need,
        free,
        dir: dir.display().to_string(),
        max_s: (free / TRAJECTORY_ROW_BYTES) as f64 * h,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fault_records_are_refused_beyond_the_limit_with_the_figures() {
        assert!(fault_records(1000, 40, 1e-4, 40_000).is_ok());
        let e = fault_records(10_000_000, 40, 1e-4, 100_000_000)
            .unwrap_err()
            .to_string();
        assert!(e.contains("10000000 ticks need 400.0 MB"), "{e}");
        assert!(e.contains("more than the limit of 100.0 MB"), "{e}");
        let e = fault_records(1_000_000_000, 40, 1e-4, 1 << 30)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at most 2684 s"), "{e}");
    }

    #[test]
    fn the_trajectory_must_fit_on_disk() {
        let d = Path::new("/x");
        assert!(trajectory_disk(1_000_000_000, 1e-4, d, None).is_ok());
        assert!(trajectory_disk(1000, 1e-4, d, Some(360_000)).is_ok());
        let e = trajectory_disk(1_000_000_000, 1e-4, d, Some(1_000_000_000))
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs about 360000.0 MB"), "{e}");
        assert!(e.contains("1000.0 MB free under /x"), "{e}");
        assert!(free_bytes(Path::new("/")).is_some());
        assert!(mem_available().is_some_and(|m| m > 0));
    }
}
