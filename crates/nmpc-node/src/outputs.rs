//! Writing a run's outputs (the same files whichever mode produced them).
//!
//! Every file is written under a temporary name (`NAME.partial`) and renamed into place once
//! complete, so a reader never sees a half-written `trajectory.csv` or `report.json`; the
//! report is written last, and [`clear_previous`] removes an earlier run's outputs before a
//! run starts, so an old `report.json` never stands beside a new trajectory.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use nmpc_core::report::RunReport;
use nmpc_core::{CsvWriter, Row, JOINTS};

/// The trajectory's file name.
pub const TRAJECTORY: &str = "trajectory.csv";
/// The report's file name.
pub const REPORT: &str = "report.json";
/// The suffix of a file being written (renamed away when complete).
pub const PARTIAL: &str = ".partial";

/// The outputs of an earlier run that [`clear_previous`] removes (with their `.partial`
/// forms and every `*.hgrm`).
pub const PREVIOUS_OUTPUTS: &[&str] = &[
    REPORT,
    TRAJECTORY,
    "angles.png",
    "torques.png",
    "observer_errors.png",
    "eta.png",
    "latency.png",
    "faults.png",
    nmpc_msgs::record::RECORD_FILE,
];

/// Creates the output directory.
pub fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("creating output directory {}", dir.display()))
}

/// Creates the output directory and checks that a file can be written in it (a path that is
/// a file, a read-only mount, a directory of another user fail here, before the run).
pub fn create_writable_dir(dir: &Path) -> Result<()> {
    create_dir(dir)?;
    let probe = dir.join(".nmpc-write-probe");
    File::create(&probe)
        .and_then(|mut f| f.write_all(b"probe\n"))
        .with_context(|| format!("output directory {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Removes an earlier run's outputs from `dir` ([`PREVIOUS_OUTPUTS`], `*.hgrm`), so that
/// nothing of it can be read as this run's. Missing files are fine; a file that cannot be
/// removed is an error. A `.partial` file left by an aborted run is not an output (no
/// reader takes it for one); it is overwritten when its file is next written.
pub fn clear_previous(dir: &Path) -> Result<()> {
    let remove = |p: PathBuf| -> Result<()> {
        match std::fs::remove_file(&p) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e).with_context(|| format!("removing {} of an earlier run", p.display())),
        }
    };
    for name in PREVIOUS_OUTPUTS {
        remove(dir.join(name))?;
    }
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().ends_with(".hgrm") {
                remove(e.path())?;
            }
        }
    }
    Ok(())
}

/// `path` with [`PARTIAL`] appended.
pub fn partial_of(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(PARTIAL);
    PathBuf::from(s)
}

/// Writes `path` through `write` into `path.partial`, flushes it and renames it into place.
pub fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
) -> Result<()> {
    let partial = partial_of(path);
    let f = File::create(&partial).with_context(|| format!("creating {}", partial.display()))?;
    let mut w = BufWriter::new(f);
    write(&mut w)
        .and_then(|()| w.flush())
        .with_context(|| format!("writing {}", path.display()))?;
    drop(w);
    std::fs::rename(&partial, path)
        .with_context(|| format!("renaming {} to {}", partial.display(), path.display()))
}

/// `trajectory.csv` being written: rows go to `trajectory.csv.partial`, which
/// [`Trajectory::finish`] renames into place.
pub struct Trajectory {
    path: PathBuf,
    partial: PathBuf,
    csv: CsvWriter<BufWriter<File>>,
}

impl Trajectory {
    /// Opens `trajectory.csv.partial` in `dir` for writing, header written (a 1 MiB buffer:
    /// one write system call per about 3,000 rows).
    pub fn create(dir: &Path) -> Result<Self> {
        let path = dir.join(TRAJECTORY);
        let partial = partial_of(&path);
        let file =
            File::create(&partial).with_context(|| format!("creating {}", partial.display()))?;
        let csv = CsvWriter::new(BufWriter::with_capacity(1 << 20, file), JOINTS)
            .with_context(|| format!("writing {}", partial.display()))?;
        Ok(Self { path, partial, csv })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one row.
    #[inline]
    pub fn write_row(&mut self, row: &Row<JOINTS>) -> std::io::Result<()> {
        self.csv.write_row(row)
    }

    /// Flushes and renames the file into place.
    pub fn finish(self) -> Result<PathBuf> {
        self.csv
            .finish()
            .with_context(|| format!("writing {}", self.partial.display()))?;
        std::fs::rename(&self.partial, &self.path).with_context(|| {
            format!(
                "renaming {} to {}",
                self.partial.display(),
                self.path.display()
            )
        })?;
        Ok(self.path)
    }
}

/// Writes `report.json` into `dir` (through `report.json.partial` and a rename).
pub fn write_report(dir: &Path, report: &RunReport) -> Result<PathBuf> {
    let path = dir.join(REPORT);
    write_atomically(&path, |w| {
        report.write_json(&mut *w).map_err(std::io::Error::from)
    })?;
    Ok(path)
}

static STDOUT_FAILED: AtomicBool = AtomicBool::new(false);

/// Called by [`out!`](crate::out) and [`outln!`](crate::outln) with the result of a write to
/// stdout: a closed pipe is ignored (a command piped into `head` ends quietly); any other
/// failure (a full disk, `>/dev/full`) is remembered for [`stdout_failed`].
#[doc(hidden)]
pub fn note_stdout(r: std::io::Result<()>) {
    if let Err(e) = r {
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            STDOUT_FAILED.store(true, Ordering::Relaxed);
        }
    }
}

/// True when a write to stdout failed other than on a closed pipe (the binaries then say so
/// and exit with the I/O code).
pub fn stdout_failed() -> bool {
    STDOUT_FAILED.load(Ordering::Relaxed)
}

/// `print!` to stdout that ignores a closed pipe: a command piped into `head` ends quietly,
/// after finishing its work and cleaning up, instead of panicking in `print!`. Any other
/// failure is remembered ([`stdout_failed`]).
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let mut o = std::io::stdout().lock();
        $crate::outputs::note_stdout(write!(o, $($arg)*).and_then(|()| o.flush()));
    }};
}

/// `println!` to stdout that ignores a closed pipe (see [`out!`](crate::out)).
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let mut o = std::io::stdout().lock();
        $crate::outputs::note_stdout(writeln!(o, $($arg)*).and_then(|()| o.flush()));
    }};
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t: f64) -> Row<JOINTS> {
        Row::zeros(t)
    }

    #[test]
    fn outputs_appear_only_complete_and_an_earlier_runs_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for name in [REPORT, TRAJECTORY, "angles.png", "loop_latency.hgrm"] {
            std::fs::write(d.join(name), "old").unwrap();
        }
        std::fs::write(d.join("keep.txt"), "mine").unwrap();
        clear_previous(d).unwrap();
        for name in [REPORT, TRAJECTORY, "angles.png", "loop_latency.hgrm"] {
            assert!(!d.join(name).exists(), "{name}");
        }
        assert!(d.join("keep.txt").exists());

        let mut t = Trajectory::create(d).unwrap();
        t.write_row(&row(0.0)).unwrap();
        assert!(
            !d.join(TRAJECTORY).exists(),
            "visible before it is complete"
        );
        assert!(d.join("trajectory.csv.partial").exists());
        t.finish().unwrap();
        assert!(!d.join("trajectory.csv.partial").exists());
        assert_eq!(
            std::fs::read_to_string(d.join(TRAJECTORY))
                .unwrap()
                .lines()
                .count(),
            2
        );

        let p = d.join("x.json");
        let e = write_atomically(&p, |_| Err(std::io::Error::other("disk full")));
        assert!(e.is_err());
        assert!(
            !p.exists(),
            "a failed write leaves no file under the final name"
        );
    }

    #[test]
    fn a_full_device_fails_the_write_under_its_temporary_name() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        // /dev/full in place of the temporary file: every write fails with ENOSPC.
        std::os::unix::fs::symlink("/dev/full", d.join("trajectory.csv.partial")).unwrap();
        let r = Trajectory::create(d).and_then(|mut t| {
            for k in 0..10_000 {
                t.write_row(&row(k as f64))?;
            }
            t.finish()
        });
        let e = format!("{:#}", r.unwrap_err());
        assert!(
            e.contains("trajectory.csv") && e.contains("No space left"),
            "{e}"
        );
        assert!(!d.join(TRAJECTORY).exists());
    }

    #[test]
    fn a_closed_pipe_is_not_a_stdout_failure_but_a_full_disk_is() {
        note_stdout(Err(std::io::Error::from(std::io::ErrorKind::BrokenPipe)));
        assert!(!stdout_failed());
        note_stdout(Ok(()));
        assert!(!stdout_failed());
        note_stdout(Err(std::io::Error::from_raw_os_error(libc::ENOSPC)));
        assert!(stdout_failed());
    }

    #[test]
    fn an_output_directory_that_is_a_file_or_not_writable_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f");
        std::fs::write(&file, "").unwrap();
        let e = format!("{:#}", create_writable_dir(&file).unwrap_err());
        assert!(e.contains("creating output directory"), "{e}");
        assert!(create_writable_dir(Path::new("/proc/nmpc-out")).is_err());
        create_writable_dir(&dir.path().join("a/b")).unwrap();
    }
}
