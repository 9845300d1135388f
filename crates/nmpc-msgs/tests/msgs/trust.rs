//! The run's files private to its user, and what dead runs left (without the real
//! processes: nodes made in this test process). The second-user and SIGKILL tests with the
//! real processes are in the system tests (`tests/trust.rs`).

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use nmpc_msgs::*;

fn run(tag: &str) -> (RunId, RemoveOnDrop) {
    let run = RunId::unique(tag).unwrap();
    (run.clone(), RemoveOnDrop::new(run))
}

fn mode_of(path: &std::path::Path) -> u32 {
    std::fs::metadata(path).unwrap().mode() & 0o7777
}

#[test]
fn node_id_source_is_found_and_private() {
    let (run, _cleanup) = run("idsrc");
    assert_eq!(
        inspect_node_id_source(&run).unwrap(),
        NodeIdSourceState::Missing
    );
    let _node = create_node(&run, "t").unwrap();
    let path = node_id_source_path(&run).unwrap();
    // The name this crate computes is the one iceoryx2 made (the only global_mgmt of the run).
    let made: Vec<_> = run_files(&run)
        .unwrap()
        .into_iter()
        .filter(|p| p.to_string_lossy().ends_with(".global_mgmt"))
        .collect();
    assert_eq!(made, vec![path.clone()]);
    assert_eq!(
        mode_of(&path),
        0o600,
        "iceoryx2 makes it 0666; create_node makes it private"
    );
    assert_eq!(std::fs::metadata(&path).unwrap().len(), 16);
    assert_eq!(
        inspect_node_id_source(&run).unwrap(),
        NodeIdSourceState::Private
    );
    // A second node of the run reads it (a counter that works).
    let _second = create_node(&run, "u").unwrap();
    assert_eq!(
        inspect_node_id_source(&run).unwrap(),
        NodeIdSourceState::Private
    );
}

#[test]
fn a_world_writable_node_id_source_is_made_private_by_the_next_node() {
    let (run, _cleanup) = run("idwide");
    let _first = create_node(&run, "t").unwrap();
    let path = node_id_source_path(&run).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o666)).unwrap();
    assert_eq!(
        inspect_node_id_source(&run).unwrap(),
        NodeIdSourceState::Problem(NodeIdSourceProblem::OpenToOthers { mode: 0o666 })
    );
    let before = std::fs::metadata(&path).unwrap().ino();
    let _second = create_node(&run, "u").unwrap();
    assert_eq!(mode_of(&path), 0o600);
    // Replaced, not chmod-ed: whoever opened the 0666 file holds an inode nobody uses.
    assert_ne!(std::fs::metadata(&path).unwrap().ino(), before);
}

#[test]
fn a_run_lock_is_exclusive_and_ends_with_its_holder() {
    let (run, _cleanup) = run("lock");
    assert_eq!(launcher_lock_held(&run).unwrap(), None);
    let lock = RunLock::acquire(&run).unwrap();
    assert_eq!(mode_of(lock.path()), 0o600);
    assert_eq!(launcher_lock_held(&run).unwrap(), Some(true));
    assert!(matches!(
        RunLock::acquire(&run),
        Err(IpcError::RunLocked { .. })
    ));
    drop(lock);
    assert_eq!(launcher_lock_held(&run).unwrap(), Some(false));
}

/// A child process that creates a node of `run` and waits for a line on stdin (or dies).
fn node_in_a_child(run: &RunId) -> std::process::Child {
    let exe = std::env::current_exe().unwrap();
    let child = Command::new(exe)
        .args([
            "--exact",
            "trust::helper_hold_a_node",
            "--nocapture",
            "--include-ignored",
        ])
        .env("NMPC_TRUST_HELPER_RUN", run.as_str())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while list_nodes(run)
        .unwrap()
        .iter()
        .all(|n| n.liveness != NodeLiveness::Alive)
    {
        assert!(Instant::now() < deadline, "the helper made no node");
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

/// Not a test on its own: the child of [`node_in_a_child`].
#[test]
#[ignore = "helper process of the leftover tests"]
fn helper_hold_a_node() {
    let Ok(id) = std::env::var("NMPC_TRUST_HELPER_RUN") else {
        return;
    };
    let run = RunId::new(&id).unwrap();
    let node = create_node(&run, "helper").unwrap();
    let _sub =
        Subscriber::<Control>::create(&node, &run.topics(), SubscriberOptions::for_control())
            .unwrap();
    let mut line = String::new();
    let _ = std::io::stdin().read_line(&mut line);
    std::process::exit(0);
}

fn found(run: &RunId) -> Option<RunOnDisk> {
    leftover_runs().unwrap().into_iter().find(|r| &r.run == run)
}

#[test]
fn a_killed_runs_files_are_found_dead_and_removed_and_a_live_run_is_kept() {
    let dead = RunId::unique("lodead").unwrap();
    let live = RunId::unique("lolive").unwrap();
    let _cleanup = (
        RemoveOnDrop::new(dead.clone()),
        RemoveOnDrop::new(live.clone()),
    );
    let mut killed = node_in_a_child(&dead);
    let mut alive = node_in_a_child(&live);
    // Both had a launcher, whose lock is free once it is gone (without one, the pid in the
    // id, this test's, would keep them: see `leftovers`).
    drop(RunLock::acquire(&dead).unwrap());
    drop(RunLock::acquire(&live).unwrap());
    killed.kill().unwrap();
    killed.wait().unwrap();
    // The free lock file needs LOCK_GRACE before it counts.
    std::thread::sleep(Duration::from_millis(1200));
    let d = found(&dead).expect("the killed run's files");
    assert_eq!(d.verdict, Verdict::Dead, "{:?}", d.files);
    let l = found(&live).expect("the live run's files");
    assert!(matches!(l.verdict, Verdict::Live(_)), "{:?}", l.verdict);

    let dry = remove_dead_runs(true, None).unwrap();
    assert!(dry.iter().all(|c| c.removal.is_none()));
    assert!(
        !run_files(&dead).unwrap().is_empty(),
        "a dry run removed files"
    );

    let done = remove_dead_runs(false, None).unwrap();
    let mine = done.iter().find(|c| c.found.run == dead).unwrap();
    assert!(matches!(mine.removal, Some(Ok(_))), "{:?}", mine.removal);
    assert_eq!(run_files(&dead).unwrap(), Vec::<std::path::PathBuf>::new());
    let other = done.iter().find(|c| c.found.run == live).unwrap();
    assert!(other.removal.is_none());
    assert!(
        !run_files(&live).unwrap().is_empty(),
        "a live run's files went"
    );

    // Once its last node ends, the live run is dead too.
    drop(alive.stdin.take());
    alive.wait().unwrap();
    let after = found(&live).expect("the lock file and the node id source stay");
    assert_eq!(after.verdict, Verdict::Dead, "{:?}", after.files);
}
