//! A `launch run` in the background and what a test checks of it: its loop coming up, its
//! stderr, its processes' end, the files it leaves.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use nmpc_msgs::{list_nodes, NodeLiveness, RunId};

use crate::{launch_command, report, require_loop_binaries, run_id};

/// The test's fault scenario (see `faults.rs`).
pub fn fault_scenario() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios/fault-tests.toml")
        .display()
        .to_string()
}

/// A `launch run` started in the background, its stderr to a file.
pub struct Started {
    /// The launcher.
    pub child: Child,
    /// The run id.
    pub id: String,
    /// Its `--out`.
    pub dir: PathBuf,
    /// The file holding the launcher's stderr.
    pub stderr: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Started {
    /// `launch run --no-plots` of a fresh run id tagged `tag`, with `extra` arguments.
    pub fn new(tag: &str, extra: &[&str]) -> Self {
        Self::with_id(run_id(tag), extra)
    }

    /// The same with a given run id.
    pub fn with_id(id: String, extra: &[&str]) -> Self {
        Self::with_env(id, extra, &[])
    }

    /// The same with environment variables set for the launcher (and so for its processes).
    pub fn with_env(id: String, extra: &[&str], env: &[(&str, &Path)]) -> Self {
        require_loop_binaries();
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let stderr = tmp.path().join("stderr.txt");
        let mut args = vec![
            "run",
            "--no-plots",
            "--run-id",
            &id,
            "--out",
            dir.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let mut command = launch_command(&args);
        for (k, v) in env {
            command.env(k, v);
        }
        let child = command
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .expect("starting launch");
        Self {
            child,
            id,
            dir,
            stderr,
            _tmp: tmp,
        }
    }

    /// The run id.
    pub fn run(&self) -> RunId {
        RunId::new(&self.id).unwrap()
    }

    /// The launcher's stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// Waits until the four processes have their nodes; returns their pids.
    pub fn wait_for_the_loop(&self) -> Vec<i32> {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let alive: Vec<_> = list_nodes(&self.run())
                .unwrap()
                .into_iter()
                .filter(|n| n.liveness == NodeLiveness::Alive)
                .collect();
            let names: BTreeSet<_> = alive.iter().filter_map(|n| n.name.clone()).collect();
            if ["plant", "observer", "controller", "monitor"]
                .iter()
                .all(|n| names.contains(*n))
            {
                return alive.iter().filter_map(|n| n.pid).collect();
            }
            assert!(
                Instant::now() < deadline,
                "the loop of run {} did not come up; nodes {alive:?}\n{}",
                self.id,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits until the launcher's stderr has `line`.
    pub fn wait_for_stderr(&self, line: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while !self.stderr().contains(line) {
            assert!(
                Instant::now() < deadline,
                "run {} never said {line:?}:\n{}",
                self.id,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits for the launcher; its status, stderr and report.
    pub fn wait(mut self) -> (std::process::ExitStatus, String, serde_json::Value, Self) {
        let status = self.child.wait().unwrap();
        let report = report(&self.dir);
        (status, self.stderr(), report, self)
    }
}

/// Whether process `pid` exists.
pub fn pid_alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    unsafe { libc::kill(pid, 0) == 0 }
}

/// Waits (up to 30 s) until none of `pids` exists.
pub fn wait_until_dead(pids: &[i32]) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while pids.iter().any(|p| pid_alive(*p)) {
        assert!(Instant::now() < deadline, "processes {pids:?} did not end");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Every entry of `/dev/shm` and under `/tmp/iceoryx2`, less those of other runs (names
/// `nmpc_<other>.`, and node directories holding them): other engineers' and other tests'
/// runs come and go meanwhile.
pub fn listing(ours: &RunId) -> BTreeSet<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            out.push(e.path());
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                walk(&e.path(), out);
            }
        }
    }
    let mut all = Vec::new();
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        all.push(e.path());
    }
    walk(Path::new("/tmp/iceoryx2"), &mut all);
    let prefix = ours.prefix();
    let other = |p: &Path| {
        let n = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        n.starts_with("nmpc_") && !n.starts_with(&prefix)
    };
    let others: BTreeSet<PathBuf> = all
        .iter()
        .filter(|p| other(p))
        .flat_map(|p| {
            // A node directory counts as the run of the files in it.
            let mut v = vec![p.clone()];
            if let Some(parent) = p.parent() {
                if parent.parent() == Some(Path::new("/tmp/iceoryx2/nodes")) {
                    v.push(parent.to_path_buf());
                }
            }
            v
        })
        .collect();
    all.into_iter().filter(|p| !others.contains(p)).collect()
}
