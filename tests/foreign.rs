//! Issue 29, case 7: another user's file that carries a run's prefix is not the run's. It
//! does not pin a dead run's leftovers (`launch clean` removes them), and no cleanup of ours
//! deletes it (neither `launch clean` nor the end-of-run cleanup), even as root.
//!
//! The other user is `probeuser`, made by the test with `useradd` when it is missing (root
//! needed, as `.ci/run` has: without it the tests fail and say so). Its files are made with
//! `runuser -u probeuser --` in `/dev/shm` (writable by all), and by root then given to it in
//! iceoryx2's `services/` directory (nobody else can write there: a file of another user
//! with the prefix can still be there, say one left by an older tool run as that user).
//! They start the real-time loop (nextest group `realtime`).

use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use nmpc_msgs::{list_nodes, NodeLiveness, RunId};
use system_tests::{assert_exit, launch, launch_command, require_loop_binaries, run_id};

const OTHER: &str = "probeuser";

/// The other user's uid; it is made (`useradd`) when missing and left for the next test.
fn other_user() -> u32 {
    // SAFETY: geteuid has no failure mode.
    let euid = unsafe { libc::geteuid() };
    assert_eq!(
        euid, 0,
        "this test needs root to make a second user ({OTHER}) and run as it; it runs as uid {euid}"
    );
    let uid = || -> Option<u32> {
        let o = Command::new("id").args(["-u", OTHER]).output().ok()?;
        String::from_utf8_lossy(&o.stdout).trim().parse().ok()
    };
    if let Some(u) = uid() {
        return u;
    }
    let out = Command::new("useradd")
        .args(["--no-create-home", "--user-group"])
        .args(["--shell", "/usr/sbin/nologin", OTHER])
        .output()
        .unwrap_or_else(|e| panic!("cannot run useradd ({e}): the test needs a second user"));
    // Exit 9: made meanwhile by another test process.
    assert!(
        out.status.success() || out.status.code() == Some(9),
        "useradd {OTHER}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let u = uid().expect("the user just made");
    assert_ne!(u, 0);
    u
}

/// Runs `argv` as the other user (`runuser -u probeuser -- ...`), asserting it succeeded.
fn as_other(argv: &[&str]) {
    let out = Command::new("runuser")
        .args(["-u", OTHER, "--"])
        .args(argv)
        .output()
        .expect("runuser");
    assert!(
        out.status.success(),
        "runuser -u {OTHER} -- {argv:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Runs `argv` as the other user with `env` set; its output.
fn output_as_other(argv: &[&str], env: &[(&str, &str)]) -> std::process::Output {
    let mut c = Command::new("runuser");
    c.args(["-u", OTHER, "--", "env"]);
    for (k, v) in env {
        c.arg(format!("{k}={v}"));
    }
    c.args(argv).current_dir("/").output().expect("runuser")
}

/// iceoryx2's root for the runs of this test (the one the launcher uses).
fn iox2_root() -> PathBuf {
    let config = nmpc_msgs::run_config(&RunId::new("foreign").unwrap()).unwrap();
    PathBuf::from(config.global.root_path().to_string())
}

/// Every entry named with `run`'s prefix in `/dev/shm` and under iceoryx2's root, with its
/// owner, whoever owns it (listed here, not by the library under test).
fn prefixed(run: &RunId) -> Vec<(PathBuf, u32)> {
    fn walk(dir: &Path, prefix: &str, depth: usize, out: &mut Vec<(PathBuf, u32)>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let Ok(m) = std::fs::symlink_metadata(e.path()) else {
                continue;
            };
            if e.file_name().to_string_lossy().starts_with(prefix) {
                out.push((e.path(), m.uid()));
            } else if m.is_dir() && depth > 0 {
                walk(&e.path(), prefix, depth - 1, out);
            }
        }
    }
    let mut out = Vec::new();
    walk(Path::new("/dev/shm"), &run.prefix(), 0, &mut out);
    walk(&iox2_root(), &run.prefix(), 3, &mut out);
    out.sort();
    out
}

/// Plants the other user's files with `run`'s prefix: one in `/dev/shm` (its own `touch`),
/// one in iceoryx2's `services/` (root's, given to it). Returns them.
fn plant(run: &RunId, uid: u32) -> Vec<PathBuf> {
    let shm = PathBuf::from(format!("/dev/shm/{}x", run.prefix()));
    as_other(&["touch", shm.to_str().unwrap()]);
    let services = iox2_root().join("services");
    std::fs::create_dir_all(&services).unwrap();
    let svc = services.join(format!("{}planted", run.prefix()));
    std::fs::write(&svc, "not the run's").unwrap();
    std::os::unix::fs::chown(&svc, Some(uid), Some(uid)).unwrap();
    vec![shm, svc]
}

/// Removes what [`plant`] made (the test's own tidying, after its checks).
fn unplant(files: &[PathBuf]) {
    for f in files {
        let _ = std::fs::remove_file(f);
    }
}

/// A realtime run of `id` started in the background.
fn start(id: &RunId, dir: &Path, extra: &[&str]) -> Child {
    require_loop_binaries();
    let mut args = vec!["run", "--no-plots", "--run-id", id.as_str()];
    args.extend_from_slice(&["--out", dir.to_str().unwrap()]);
    args.extend_from_slice(extra);
    launch_command(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starting launch")
}

/// Waits until the four processes of `id` have live nodes; their pids.
fn wait_for_the_loop(id: &RunId) -> Vec<i32> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let alive: Vec<_> = list_nodes(id)
            .unwrap()
            .into_iter()
            .filter(|n| n.liveness == NodeLiveness::Alive)
            .collect();
        if alive.len() >= 4 {
            return alive.iter().filter_map(|n| n.pid).collect();
        }
        assert!(
            Instant::now() < deadline,
            "the loop of {id} did not come up"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn wait_until_dead(pids: &[i32]) {
    let deadline = Instant::now() + Duration::from_secs(30);
    // SAFETY: signal 0 only checks that the process exists.
    while pids.iter().any(|p| unsafe { libc::kill(*p, 0) } == 0) {
        assert!(Instant::now() < deadline, "processes {pids:?} did not end");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn launch_clean_removes_a_dead_runs_files_whatever_another_user_planted_and_keeps_those() {
    let uid = other_user();
    let id = RunId::new(&run_id("pinned")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let mut launcher = start(&id, &tmp.path().join("out"), &["--duration", "20"]);
    let pids = wait_for_the_loop(&id);
    std::thread::sleep(Duration::from_millis(300));
    launcher.kill().unwrap();
    launcher.wait().unwrap();
    wait_until_dead(&pids);
    let ours: Vec<_> = prefixed(&id).into_iter().filter(|(_, u)| *u == 0).collect();
    assert!(!ours.is_empty(), "a SIGKILLed launcher left nothing?");
    let planted = plant(&id, uid);
    // Past the grace a run's newest file is given before it counts as dead.
    std::thread::sleep(nmpc_msgs::leftovers::STARTING_GRACE + Duration::from_millis(500));

    let clean = launch(&["clean"]);
    let left = prefixed(&id);
    unplant(&planted);
    assert_exit(&clean, 0, "launch clean");
    let text = String::from_utf8_lossy(&clean.stdout);
    let expect: Vec<_> = planted.iter().map(|p| (p.clone(), uid)).collect();
    assert_eq!(
        left, expect,
        "after launch clean, only the other user's files were to be left:\n{text}"
    );
    assert!(text.contains(&format!("removed       {id}:")), "{text}");
    for p in &planted {
        assert!(
            text.lines()
                .any(|l| l.starts_with("skipped") && l.contains(&p.display().to_string())),
            "{} not reported as skipped:\n{text}",
            p.display()
        );
    }
}

#[test]
fn the_end_of_run_cleanup_removes_the_runs_files_and_not_another_users() {
    let uid = other_user();
    let id = RunId::new(&run_id("endclean")).unwrap();
    let planted = plant(&id, uid);
    let tmp = tempfile::tempdir().unwrap();
    let out = launch(&[
        "run",
        "--mode",
        "lockstep",
        "--duration",
        "0.6",
        "--no-plots",
        "--run-id",
        id.as_str(),
        "--out",
        tmp.path().join("out").to_str().unwrap(),
    ]);
    let left = prefixed(&id);
    unplant(&planted);
    assert_exit(&out, 0, "the run");
    let expect: Vec<_> = planted.iter().map(|p| (p.clone(), uid)).collect();
    assert_eq!(
        left, expect,
        "after the run, only the other user's files were to be left"
    );
}

/// What the other user tries: a name, the command, its environment.
type Try<'a> = (&'a str, Vec<&'a str>, Vec<(&'a str, &'a str)>);

#[test]
fn another_user_is_told_it_cannot_open_a_live_run_not_that_it_is_not_live() {
    other_user();
    let id = RunId::new(&run_id("theirs")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let mut launcher = start(&id, &tmp.path().join("out"), &["--duration", "20"]);
    wait_for_the_loop(&id);
    let launch_bin = system_tests::bin("launch");
    let launch_bin = launch_bin.to_str().unwrap();
    // A root of iceoryx2's the other user owns: iceoryx2's directory is no obstacle, the
    // run's own node id source (root's, 0600) is.
    let own_root = tmp.path().join("theirs-iox2");
    std::fs::create_dir(&own_root).unwrap();
    let uid = other_user();
    std::os::unix::fs::chown(&own_root, Some(uid), Some(uid)).unwrap();
    let own_root = own_root.to_str().unwrap();
    let tries: [Try; 3] = [
        (
            "inject",
            vec![launch_bin, "inject", id.as_str(), "kill", "controller"],
            vec![],
        ),
        (
            "top",
            vec![launch_bin, "top", id.as_str(), "--probe-s", "0.3"],
            vec![],
        ),
        (
            "top, own iceoryx2 root",
            vec![launch_bin, "top", id.as_str(), "--probe-s", "0.3"],
            vec![("NMPC_IOX2_ROOT", own_root)],
        ),
    ];
    let outs: Vec<_> = tries
        .iter()
        .map(|(what, argv, env)| (*what, output_as_other(argv, env)))
        .collect();
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(launcher.id() as i32, libc::SIGTERM) };
    launcher.wait().unwrap();
    for (what, out) in outs {
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{what}: {stderr}");
        assert!(
            stderr.contains("cannot open") && stderr.contains("permission denied"),
            "{what}: {stderr}"
        );
        for misleading in ["not live", "UnableToGenerateUniqueNodeId", "InternalError"] {
            assert!(!stderr.contains(misleading), "{what}: {stderr}");
        }
    }
}
