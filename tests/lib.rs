//! Helpers for the system tests: find the built binaries, run `launch`, read its outputs.
//!
//! The binaries are the workspace's own, built beside the test executable
//! (`cargo build --release --workspace --bins` first; the README's test command does).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

#[path = "support/started.rs"]
mod started;
#[path = "support/user.rs"]
mod user;

pub use started::{fault_scenario, listing, pid_alive, wait_until_dead, Started};
pub use user::User;

/// The directory holding the workspace's binaries for this test build's profile.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    // target/<profile>/deps/<test> -> target/<profile>
    exe.parent()
        .and_then(Path::parent)
        .expect("target directory")
        .to_path_buf()
}

/// The path of a workspace binary, checked to exist.
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.exists(),
        "{} is missing: run `cargo build --release --workspace --bins` before the tests",
        p.display()
    );
    p
}

/// Checks that the four process binaries `launch run` starts are built.
pub fn require_loop_binaries() {
    for name in ["plant-proc", "observer-proc", "controller-proc", "monitor"] {
        bin(name);
    }
}

/// Runs `launch` with `args`, returning its output.
pub fn launch(args: &[&str]) -> Output {
    launch_command(args).output().expect("running launch")
}

/// The `launch` command with `args`, not started: run on the built-in placement, whatever
/// `launch bench` saved for this host, and no calibration of one (the tests check the design
/// the project ships).
pub fn launch_command(args: &[&str]) -> Command {
    let mut c = Command::new(bin("launch"));
    c.args(args)
        .env("NMPC_STATE_DIR", no_saved_placement())
        .env("NMPC_NO_CALIBRATION", "1")
        // No cyclictest after each realtime run: the test of the targets asks for one.
        .env("NMPC_FLOOR_S", "0");
    c
}

/// Runs `launch args` and returns its exit code and peak RSS in bytes (`wait4`'s rusage).
/// The child is reaped by `wait4`, not by `Child::wait`.
#[allow(clippy::zombie_processes)]
pub fn launch_with_max_rss(args: &[&str]) -> (i32, u64) {
    let child = launch_command(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut status = 0;
    // SAFETY: plain wait4 on our own child, with out-parameters we own.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut ru) };
    assert_eq!(pid, child.id() as i32);
    assert!(libc::WIFEXITED(status), "status {status}");
    (libc::WEXITSTATUS(status), ru.ru_maxrss as u64 * 1024)
}

/// A directory without a saved placement (see [`launch`]).
fn no_saved_placement() -> std::path::PathBuf {
    std::env::temp_dir().join(format!("nmpc-no-placement-{}", std::process::id()))
}

/// A unique run id for this test process.
pub fn run_id(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{tag}{}n{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Reads `report.json` from an output directory.
pub fn report(dir: &Path) -> serde_json::Value {
    let path = dir.join("report.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `launch replay DIR --json`: the recorded run re-executed through the loop's tasks; the
/// replay's JSON and its exit code.
pub fn replay(dir: &Path) -> (serde_json::Value, Option<i32>) {
    let out = launch(&["replay", dir.to_str().expect("utf-8 path"), "--json"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let v = serde_json::from_str(text.trim()).unwrap_or_else(|e| {
        panic!(
            "launch replay {}: not JSON ({e}): {text}
{}",
            dir.display(),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (v, out.status.code())
}

/// Asserts that the run in `dir` replays identical, bit for bit, tick by tick (`launch
/// replay`), over every tick the run completed; returns the replay's JSON.
pub fn assert_replays_identical(dir: &Path) -> serde_json::Value {
    let (v, code) = replay(dir);
    assert_eq!(
        (v["identical"].as_bool(), code),
        (Some(true), Some(0)),
        "launch replay {}: not identical: {v:#}",
        dir.display()
    );
    let completed = report(dir)["run"]["n_ticks_completed"].as_u64();
    assert_eq!(
        v["ticks"].as_u64(),
        completed,
        "the replay covered {} of the run's {completed:?} ticks: {v:#}",
        v["ticks"]
    );
    v
}

/// The files of a run left in shared memory (`/dev/shm`, `/tmp/iceoryx2`).
pub fn leftovers(run: &str) -> Vec<PathBuf> {
    let id = nmpc_msgs::RunId::new(run).expect("run id");
    nmpc_msgs::run_files(&id).expect("listing run files")
}

/// Panics with the process output when `out` did not exit with `code`.
pub fn assert_exit(out: &Output, code: i32, what: &str) {
    assert_eq!(
        out.status.code(),
        Some(code),
        "{what}: exit {:?}\n--- stdout\n{}\n--- stderr\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `trajectory.csv` of a directory.
pub fn trajectory(dir: &Path) -> String {
    let path = dir.join("trajectory.csv");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The first line where two CSV texts differ, for a readable failure.
pub fn first_difference(a: &str, b: &str) -> Option<(usize, String, String)> {
    let (mut la, mut lb) = (a.lines(), b.lines());
    let mut i = 0;
    loop {
        match (la.next(), lb.next()) {
            (None, None) => return None,
            (x, y) if x == y => i += 1,
            (x, y) => return Some((i, x.unwrap_or("<end>").into(), y.unwrap_or("<end>").into())),
        }
    }
}

/// A tmpfs of a given size mounted on a fresh private directory (0700, the caller's, as a
/// run's `--out` must be), unmounted when dropped. Needs root, as `.ci/run` has.
pub struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    /// Mounts a tmpfs of `bytes` (rounded up to pages by the kernel).
    pub fn mount(bytes: u64) -> Tmpfs {
        let dir = tempfile::tempdir().expect("temporary directory");
        let status = Command::new("mount")
            .args(["-t", "tmpfs", "-o"])
            .arg(format!("size={bytes},mode=0700"))
            .arg("tmpfs")
            .arg(dir.path())
            .status()
            .expect("running mount (the test needs root, as .ci/run has)");
        assert!(status.success(), "mounting a tmpfs needs root");
        Tmpfs { dir }
    }

    /// The mount point.
    pub fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

/// The bytes of the regular files directly in `dir`.
pub fn bytes_in(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok()?.metadata().ok())
        .filter(|m| m.is_file())
        .map(|m| m.len())
        .sum()
}
