//! Issue 10, items 1 and 2, with the real processes: another local user (made by the test)
//! can neither open nor break any file of a run, a node id source written over is found and
//! replaced before a respawn, and what a SIGKILLed launcher or an attached probe leaves is
//! removed by `launch clean` or the next run, so that `/dev/shm` and `/tmp/iceoryx2` are as
//! they were before.
//!
//! The second user needs root (`useradd`), as `.ci/run` has: without it these tests fail and
//! say so, they do not skip. They start the real-time loop (nextest group `realtime`).

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::PathBuf;
use std::time::Duration;

use nmpc_msgs::{node_id_source_path, run_files, RunId};
use system_tests::{
    assert_exit, fault_scenario, launch, listing, require_loop_binaries, run_id, wait_until_dead,
    Started, User,
};

#[test]
fn another_user_can_open_no_file_of_a_run_and_the_respawn_after_its_attempt_works() {
    let user = User::create("a");
    let scenario = fault_scenario();
    let run = Started::new(
        "trust",
        &[
            "--faults",
            "controller-kill",
            "--scenario",
            &scenario,
            "--duration",
            "3",
        ],
    );
    run.wait_for_the_loop();
    let id = run.run();
    let source = node_id_source_path(&id).unwrap();
    let meta = std::fs::metadata(&source).expect("the run's node id source");
    assert_eq!(
        (meta.uid(), meta.mode() & 0o777),
        (0, 0o600),
        "{}",
        source.display()
    );
    let mut files = run_files(&id).unwrap();
    files.push(source.clone());
    assert!(files.len() > 10, "{files:?}");
    // Before the kill at 1.5 s: try what broke the respawns (8 bytes of 0xff) on every file
    // of the run, then to remove, rename or replace the node id source.
    let out = user.sh(
        r#"id -u
for f in "$@"; do
  if printf '\377\377\377\377\377\377\377\377' 2>/dev/null 1<>"$f"; then echo "WROTE $f"; fi
  if cat "$f" >/dev/null 2>&1; then echo "READ $f"; fi
done
f="$1"
rm -f "$f" 2>/dev/null; [ -e "$f" ] || echo "REMOVED $f"
mv "$f" "$f.x" 2>/dev/null && echo "RENAMED $f"
echo x > /tmp/iceoryx2/services/nmpc_probe.x 2>/dev/null && echo "WROTE /tmp/iceoryx2/services"
echo x > /tmp/iceoryx2/nodes/nmpc_probe.x 2>/dev/null && echo "WROTE /tmp/iceoryx2/nodes"
echo done"#,
        &std::iter::once(source.clone())
            .chain(files)
            .collect::<Vec<_>>(),
    );
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(
        lines.first().copied(),
        Some(user.uid.to_string().as_str()),
        "{out}"
    );
    assert_eq!(lines.last().copied(), Some("done"), "{out}");
    assert_eq!(
        lines.len(),
        2,
        "the second user got at the run's files:\n{out}"
    );

    let (status, stderr, report, run) = run.wait();
    assert_eq!(status.code(), Some(0), "{stderr}");
    let f = &report["faults"];
    assert_eq!(f["all_recovered"], true, "{f}\n{stderr}");
    assert_eq!(f["faults"][0]["restarts"], 1, "{f}");
    assert!(!stderr.contains("UnableToGenerateUniqueNodeId"), "{stderr}");
    assert_eq!(run_files(&run.run()).unwrap(), Vec::<PathBuf>::new());
}

#[test]
fn a_node_id_source_another_user_wrote_over_is_replaced_before_the_respawn() {
    let user = User::create("b");
    let scenario = fault_scenario();
    let run = Started::new(
        "tamper",
        &[
            "--faults",
            "controller-kill",
            "--scenario",
            &scenario,
            "--duration",
            "3",
        ],
    );
    run.wait_for_the_loop();
    // Every node's creation ends by making the source private (renaming a 0600 copy over
    // it): tamper only after the last one, or the tampered file is replaced before the test
    // writes to it. The plant has seen every peer's ports (made after their nodes), and the
    // launcher says when its node exists.
    run.wait_for_stderr("plant: every peer connected");
    run.wait_for_stderr("launcher: watching the run's control topic");
    let source = node_id_source_path(&run.run()).unwrap();
    // As iceoryx2 leaves it (0666), the attack of issue 10 works: it is what is detected.
    std::fs::set_permissions(&source, std::fs::Permissions::from_mode(0o666)).unwrap();
    let out = user.sh(
        r#"printf '\377\377\377\377\377\377\377\377' 1<>"$1" && echo WROTE"#,
        std::slice::from_ref(&source),
    );
    assert_eq!(
        out.trim(),
        "WROTE",
        "the second user could not write a 0666 file"
    );
    assert_eq!(&std::fs::read(&source).unwrap()[..8], &[0xff; 8]);

    let (status, stderr, report, run) = run.wait();
    assert!(
        stderr.contains("node id source")
            && stderr.contains("corrupt")
            && stderr.contains("tampered"),
        "no word of the tampering:\n{stderr}"
    );
    assert_eq!(status.code(), Some(0), "{stderr}");
    let f = &report["faults"];
    assert_eq!(f["all_recovered"], true, "{f}\n{stderr}");
    assert_eq!(f["faults"][0]["restarts"], 1, "{f}");
    assert_eq!(run_files(&run.run()).unwrap(), Vec::<PathBuf>::new());
}

/// Starts a realtime run, SIGKILLs its launcher once the loop is up, waits for the children
/// to end, and checks that they left files (issue 10's symptom). Returns the run.
fn sigkill_a_launcher(id: &RunId) -> Started {
    let mut run = Started::with_id(id.to_string(), &["--duration", "20"]);
    let pids = run.wait_for_the_loop();
    std::thread::sleep(Duration::from_millis(300));
    run.child.kill().unwrap();
    run.child.wait().unwrap();
    wait_until_dead(&pids);
    let left = run_files(&run.run()).unwrap();
    assert!(!left.is_empty(), "a SIGKILLed launcher left nothing?");
    for f in &left {
        let m = std::fs::symlink_metadata(f).unwrap();
        assert_eq!(m.mode() & 0o077, 0, "{} is open to others", f.display());
    }
    run
}

#[test]
fn launch_clean_leaves_dev_shm_and_tmp_iceoryx2_as_before_a_sigkilled_launcher() {
    // Only other runs' files are left out of the listings: the killed run's are in.
    let killed = RunId::new(&run_id("sigkill")).unwrap();
    let before = listing(&killed);
    let _run = sigkill_a_launcher(&killed);
    std::thread::sleep(nmpc_msgs::leftovers::LOCK_GRACE);

    let dry = launch(&["clean", "--dry-run"]);
    assert_exit(&dry, 0, "launch clean --dry-run");
    let text = String::from_utf8_lossy(&dry.stdout);
    assert!(text.contains(&format!("would remove  {killed}:")), "{text}");
    assert!(
        text.lines().any(|l| l.starts_with("clean: would remove ")),
        "{text}"
    );
    assert!(
        !run_files(&killed).unwrap().is_empty(),
        "a dry run removed files"
    );

    let clean = launch(&["clean"]);
    assert_exit(&clean, 0, "launch clean");
    let text = String::from_utf8_lossy(&clean.stdout);
    assert!(text.contains(&format!("removed       {killed}:")), "{text}");
    assert!(
        text.lines().any(|l| l.starts_with("clean: removed ")),
        "{text}"
    );
    assert_eq!(run_files(&killed).unwrap(), Vec::<PathBuf>::new());
    // Other runs' files are left out of both listings (they come and go meanwhile).
    let after = listing(&killed);
    let diff: Vec<_> = before.symmetric_difference(&after).collect();
    assert!(diff.is_empty(), "not as before: {diff:?}");
}

#[test]
fn the_next_run_removes_what_a_sigkilled_launcher_left() {
    let killed = RunId::new(&run_id("sigkillnext")).unwrap();
    let before = listing(&killed);
    let _run = sigkill_a_launcher(&killed);
    std::thread::sleep(nmpc_msgs::leftovers::LOCK_GRACE);
    let next = run_id("next");
    let tmp = tempfile::tempdir().unwrap();
    let out = launch(&[
        "run",
        "--mode",
        "lockstep",
        "--duration",
        "0.6",
        "--no-plots",
        "--run-id",
        &next,
        "--out",
        tmp.path().to_str().unwrap(),
    ]);
    assert_exit(&out, 0, "the next run");
    assert_eq!(run_files(&killed).unwrap(), Vec::<PathBuf>::new());
    let after = listing(&killed);
    let diff: Vec<_> = before.symmetric_difference(&after).collect();
    assert!(diff.is_empty(), "not as before: {diff:?}");
}

#[test]
fn a_run_ended_with_a_probe_attached_keeps_its_files_until_the_probe_ends() {
    require_loop_binaries();
    let id = run_id("probe");
    let run = RunId::new(&id).unwrap();
    let node = nmpc_msgs::create_node(&run, "probe").unwrap();
    // On truth, which has spare subscriber slots (control has none: the probe would take the
    // observer's, see docs/security.md, "Trust model").
    let sub = nmpc_msgs::Subscriber::<nmpc_msgs::Truth>::create(
        &node,
        &run.topics(),
        nmpc_msgs::SubscriberOptions::for_loop(),
    )
    .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = launch(&[
        "run",
        "--mode",
        "lockstep",
        "--duration",
        "0.6",
        "--no-plots",
        "--run-id",
        &id,
        "--out",
        tmp.path().to_str().unwrap(),
    ]);
    assert_exit(&out, 0, "the run with a probe attached");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("still attached") && stderr.contains("probe"),
        "{stderr}"
    );
    let left = run_files(&run).unwrap();
    assert!(!left.is_empty());
    for f in &left {
        let m = std::fs::symlink_metadata(f).unwrap();
        assert_eq!(m.mode() & 0o077, 0, "{} is open to others", f.display());
    }
    std::thread::sleep(nmpc_msgs::leftovers::LOCK_GRACE);
    let kept = launch(&["clean"]);
    assert_exit(&kept, 0, "launch clean with the probe alive");
    let text = String::from_utf8_lossy(&kept.stdout);
    assert!(
        text.contains(&format!("kept          {id}:")) && text.contains("\"probe\""),
        "{text}"
    );
    assert!(
        !run_files(&run).unwrap().is_empty(),
        "a live run's files went"
    );

    drop(sub);
    drop(node);
    let gone = launch(&["clean"]);
    assert_exit(&gone, 0, "launch clean after the probe ended");
    assert_eq!(
        run_files(&run).unwrap(),
        Vec::<PathBuf>::new(),
        "{}",
        String::from_utf8_lossy(&gone.stdout)
    );
}
