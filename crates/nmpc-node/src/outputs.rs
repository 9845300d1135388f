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

use nmpc_core::report::RunReport;
use nmpc_core::{CsvWriter, Row};
pub use nmpc_fs::OutDir;

/// A run's output file that could not be written: what was being done, to which file, and
/// the system's reason (its source).
#[derive(Debug, thiserror::Error)]
#[error("{op} {}", path.display())]
pub struct OutputError {
    /// `creating`, `writing`, or `renaming <partial> to`.
    pub op: String,
    /// The file.
    pub path: PathBuf,
    /// Why.
    #[source]
    pub source: std::io::Error,
}

impl OutputError {
    fn new(op: impl Into<String>, path: &Path, source: std::io::Error) -> Self {
        Self {
            op: op.into(),
            path: path.to_path_buf(),
            source,
        }
    }
}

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

/// Creates the output directory (0700, or 02750 shared with a group) and checks it
/// ([`nmpc_fs::OutDir`]: this user's, writable by nobody else, reached through nothing another
/// user controls) and that a file can be written in it (a read-only mount fails here, before
/// the run). Every error is the caller's input (exit 2) but for the machine's own
/// ([`nmpc_fs::DirError::is_infrastructure`]).
pub fn create_writable_dir(dir: &Path, share: nmpc_fs::Share) -> Result<OutDir, nmpc_fs::DirError> {
    let out = OutDir::create(dir, share)?;
    check_writable(&out)?;
    Ok(out)
}

/// Opens the existing output directory a launcher made, with the same checks (a child
/// process's start).
pub fn open_writable_dir(dir: &Path) -> Result<OutDir, nmpc_fs::DirError> {
    let out = OutDir::open(dir)?;
    check_writable(&out)?;
    Ok(out)
}

fn check_writable(out: &OutDir) -> Result<(), nmpc_fs::DirError> {
    const PROBE: &str = ".nmpc-write-probe";
    let r = out
        .create_file(PROBE)
        .and_then(|mut f| f.write_all(b"probe\n"))
        .and_then(|()| out.remove(PROBE).map(drop));
    r.map_err(|source| nmpc_fs::DirError::Io {
        path: out.path().to_path_buf(),
        op: "writing a file in",
        source,
    })
}

/// Removes an earlier run's outputs from `dir` ([`PREVIOUS_OUTPUTS`], `*.hgrm`), so that
/// nothing of it can be read as this run's. Missing files are fine; a file that cannot be
/// removed is an error, with its path. A `.partial` file left by an aborted run is not an
/// output (no reader takes it for one); it is replaced when its file is next written.
pub fn clear_previous(dir: &OutDir) -> Result<(), (PathBuf, std::io::Error)> {
    let remove = |name: &str| dir.remove(name).map(drop).map_err(|e| (dir.join(name), e));
    for name in PREVIOUS_OUTPUTS {
        remove(name)?;
    }
    for name in dir.names().map_err(|e| (dir.path().to_path_buf(), e))? {
        if name.ends_with(".hgrm") {
            remove(&name)?;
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
) -> Result<(), OutputError> {
    let partial = partial_of(path);
    let f =
        nmpc_fs::create_file(&partial).map_err(|e| OutputError::new("creating", &partial, e))?;
    let mut w = BufWriter::new(f);
    write(&mut w)
        .and_then(|()| w.flush())
        .map_err(|e| OutputError::new("writing", path, e))?;
    drop(w);
    std::fs::rename(&partial, path)
        .map_err(|e| OutputError::new(format!("renaming {} to", partial.display()), path, e))
}

/// `trajectory.csv` being written: rows go to `trajectory.csv.partial`, which
/// [`Trajectory::finish`] renames into place.
pub struct Trajectory {
    path: PathBuf,
    partial: PathBuf,
    csv: CsvWriter<BufWriter<File>>,
}

impl Trajectory {
    /// Opens `trajectory.csv.partial` in `dir` for rows of `n` joints, header written (a 1 MiB buffer:
    /// one write system call per about 3,000 rows).
    pub fn create(dir: &Path, n: usize) -> Result<Self, OutputError> {
        let path = dir.join(TRAJECTORY);
        let partial = partial_of(&path);
        let file = nmpc_fs::create_file(&partial)
            .map_err(|e| OutputError::new("creating", &partial, e))?;
        let csv = CsvWriter::new(BufWriter::with_capacity(1 << 20, file), n)
            .map_err(|e| OutputError::new("writing", &partial, e))?;
        Ok(Self { path, partial, csv })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one row.
    #[inline]
    pub fn write_row<const N: usize>(&mut self, row: &Row<N>) -> std::io::Result<()> {
        self.csv.write_row(row)
    }

    /// Flushes and renames the file into place.
    pub fn finish(self) -> Result<PathBuf, OutputError> {
        self.csv
            .finish()
            .map_err(|e| OutputError::new("writing", &self.partial, e))?;
        std::fs::rename(&self.partial, &self.path).map_err(|e| {
            OutputError::new(
                format!("renaming {} to", self.partial.display()),
                &self.path,
                e,
            )
        })?;
        Ok(self.path)
    }
}

/// Writes `report.json` into `dir` (through `report.json.partial` and a rename).
pub fn write_report(dir: &Path, report: &RunReport) -> Result<PathBuf, OutputError> {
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

/// Counts a stdout that was closed when the process started (`launch faults >&-`) as a
/// failed write to stdout: Rust's runtime opens /dev/null on a closed descriptor before
/// `main`, and its `stdout` ignores EBADF, so nothing else would notice. The binary checks
/// descriptor 1 before the runtime does ([`stdout_closed_now`], from an `.init_array`
/// constructor) and reports it here.
pub fn note_stdout_closed_at_start() {
    STDOUT_FAILED.store(true, Ordering::Relaxed);
}

/// True when descriptor 1 is not open (for a binary's `.init_array` constructor, which runs
/// before Rust's runtime replaces a closed descriptor with /dev/null).
pub fn stdout_closed_now() -> bool {
    // SAFETY: F_GETFD on a descriptor number only queries it.
    unsafe { libc::fcntl(1, libc::F_GETFD) == -1 }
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

    fn row(t: f64) -> Row<{ nmpc_core::JOINTS }> {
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
        clear_previous(&OutDir::open(d).unwrap()).unwrap();
        for name in [REPORT, TRAJECTORY, "angles.png", "loop_latency.hgrm"] {
            assert!(!d.join(name).exists(), "{name}");
        }
        assert!(d.join("keep.txt").exists());

        let mut t = Trajectory::create(d, 2).unwrap();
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
        // A real small filesystem (a 64 KiB tmpfs; mounting needs root, as the tests have):
        // the rows fill it and a write fails with ENOSPC.
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
            .arg(d)
            .status()
            .expect("mount (the tests need root)");
        assert!(mounted.success(), "mounting a tmpfs needs root");
        let r = (|| -> Result<PathBuf, Box<dyn std::error::Error>> {
            let mut t = Trajectory::create(d, 2)?;
            for k in 0..10_000 {
                t.write_row(&row(k as f64))?;
            }
            Ok(t.finish()?)
        })();
        let e = crate::chain_text(r.unwrap_err().as_ref());
        assert!(
            e.contains("trajectory.csv") && e.contains("No space left"),
            "{e}"
        );
        let gone = !d.join(TRAJECTORY).exists();
        let _ = std::process::Command::new("umount").arg(d).status();
        assert!(gone);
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
        let e = create_writable_dir(&file, nmpc_fs::Share::Private).unwrap_err();
        assert!(e.to_string().ends_with("/f: not a directory"), "{e}");
        let e = create_writable_dir(Path::new("/proc/nmpc-out"), nmpc_fs::Share::Private);
        assert!(e.is_err());
        create_writable_dir(&dir.path().join("a/b"), nmpc_fs::Share::Private).unwrap();
    }
}
