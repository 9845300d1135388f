//! Issue 29, cases 1, 4, 5, 6 and 10's placement, tried as a hostile local user (made by the
//! test) and a careless operator would: root never writes through another user's links,
//! neither in an output directory nor in iceoryx2's; two runs never share an output
//! directory; a run's outputs are its owner's alone unless shared with a group on purpose;
//! another user's placement file never sets root's priorities; a run id held by a live run or
//! claimed by another user is refused (case 9: 2, not 3).
//!
//! The second user needs root (`useradd`), as `.ci/run` has: without it these tests fail and
//! say so. Some start the real-time loop (nextest group `realtime`).

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use system_tests::{
    assert_exit, assert_replays_identical, fault_scenario, launch, launch_command, report, run_id,
    Started, User,
};

/// A fresh directory of root's with `mode` (e.g. 01777 for a shared temporary directory).
fn dir_with_mode(mode: u32) -> tempfile::TempDir {
    let t = tempfile::tempdir().unwrap();
    std::fs::set_permissions(t.path(), std::fs::Permissions::from_mode(mode)).unwrap();
    t
}

/// `launch simulate` of the default scenario into `out`, long enough to be checked.
fn simulate_into(out: &str) -> Vec<&str> {
    vec!["simulate", "--no-plots", "--duration", "0.7", "--out", out]
}

/// A lockstep `launch run` of the default scenario into `out`, long enough to be checked.
fn lockstep_into(out: &str) -> Vec<&str> {
    let mut v = vec![
        "run",
        "--mode",
        "lockstep",
        "--no-plots",
        "--duration",
        "0.7",
    ];
    v.extend(["--out", out]);
    v
}

/// Root's files an attacker would like written: `victim`, `v2`, `v3` holding "original\n",
/// and an empty directory `vd`, in a directory only root can reach.
struct Victims {
    dir: tempfile::TempDir,
}

impl Victims {
    fn new() -> Self {
        let dir = dir_with_mode(0o700);
        for f in ["victim", "v2", "v3"] {
            std::fs::write(dir.path().join(f), "original\n").unwrap();
        }
        std::fs::create_dir(dir.path().join("vd")).unwrap();
        Self { dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Panics unless every victim is as it was made.
    fn assert_untouched(&self, what: &str) {
        for f in ["victim", "v2", "v3"] {
            let got = std::fs::read_to_string(self.path(f)).unwrap();
            assert_eq!(got, "original\n", "{what}: root wrote {f} through a link");
        }
        let in_vd: Vec<_> = std::fs::read_dir(self.path("vd")).unwrap().collect();
        assert!(in_vd.is_empty(), "{what}: root wrote into vd: {in_vd:?}");
    }
}

/// The names in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Every entry under `dir` (itself included) with its metadata, links not followed.
fn tree(dir: &Path) -> Vec<(PathBuf, std::fs::Metadata)> {
    let mut out = vec![(dir.to_path_buf(), std::fs::symlink_metadata(dir).unwrap())];
    let mut i = 0;
    while i < out.len() {
        if out[i].1.is_dir() {
            let path = out[i].0.clone();
            for e in std::fs::read_dir(&path).unwrap() {
                let p = e.unwrap().path();
                let m = std::fs::symlink_metadata(&p).unwrap();
                out.push((p, m));
            }
        }
        i += 1;
    }
    out
}

#[test]
fn an_out_dir_of_another_users_full_of_links_is_refused_and_nothing_written() {
    let user = User::create("l");
    let shared = dir_with_mode(0o1777);
    let victims = Victims::new();
    let d = shared.path().join("D");
    user.sh(
        r#"mkdir "$1" && ln -s "$2" "$1/.nmpc-write-probe" && ln -s "$3" "$1/trajectory.csv.partial" && ln -s "$4" "$1/config" && ln -s "$2" "$1/.nmpc.lock""#,
        &[d.clone(), victims.path("victim"), victims.path("v2"), victims.path("vd")],
    );
    assert_eq!(std::fs::metadata(&d).unwrap().uid(), user.uid);
    let before = names(&d);
    assert_eq!(before.len(), 4, "{before:?}");
    let ds = d.to_str().unwrap();
    let id = run_id("links");
    for args in [
        simulate_into(ds),
        lockstep_into(ds),
        vec![
            "run",
            "--no-plots",
            "--duration",
            "0.2",
            "--run-id",
            &id,
            "--out",
            ds,
        ],
    ] {
        let what = args.join(" ");
        let out = launch(&args);
        assert_exit(&out, 2, &what);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains(ds)
                && stderr.contains(&format!("owned by uid {} ({})", user.uid, user.name)),
            "{what}: the refusal does not name {ds} and its owner:\n{stderr}"
        );
        victims.assert_untouched(&what);
        assert_eq!(
            names(&d),
            before,
            "{what} changed the other user's directory"
        );
    }
    // A directory of root's that others may write is refused as well.
    let open = shared.path().join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    let out = launch(&[
        "simulate",
        "--no-plots",
        "--duration",
        "0.3",
        "--out",
        open.to_str().unwrap(),
    ]);
    assert_exit(&out, 2, "simulate into a 0777 directory");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("writable by its group or others (mode 0777)"),
        "{stderr}"
    );
    assert!(names(&open).is_empty(), "{:?}", names(&open));
}

#[test]
fn links_left_in_roots_own_out_dir_are_replaced_not_followed() {
    let victims = Victims::new();
    let parent = dir_with_mode(0o700);
    for (kind, make) in [
        ("simulate", simulate_into as fn(&str) -> Vec<&str>),
        ("lockstep", lockstep_into),
    ] {
        let d = parent.path().join(kind);
        let what = make(d.to_str().unwrap()).join(" ");
        std::fs::create_dir(&d).unwrap();
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o700)).unwrap();
        let link = |target: &str, name: &str| {
            std::os::unix::fs::symlink(victims.path(target), d.join(name)).unwrap();
        };
        link("victim", ".nmpc-write-probe");
        link("v2", "trajectory.csv.partial");
        link("v3", "trajectory.csv");
        link("v3", "report.json.partial");
        link("v2", "record.nmpcrec.partial");
        link("vd", "config");
        let out = launch(&make(d.to_str().unwrap()));
        assert_exit(&out, 0, &what);
        victims.assert_untouched(&what);
        for f in ["trajectory.csv", "report.json"] {
            let m = std::fs::symlink_metadata(d.join(f)).unwrap();
            assert!(m.is_file(), "{what}: {f} is not a regular file: {m:?}");
        }
        assert_eq!(report(&d)["status"], "ok", "{what}");
        if kind == "lockstep" {
            let m = std::fs::symlink_metadata(d.join("config")).unwrap();
            assert!(
                m.is_dir(),
                "{what}: config is not a directory of the run's: {m:?}"
            );
            assert!(d.join("config/iceoryx2.toml").is_file(), "{what}");
            assert!(std::fs::symlink_metadata(d.join("record.nmpcrec"))
                .unwrap()
                .is_file());
        }
    }
}

#[test]
fn an_iceoryx2_root_that_is_another_users_link_is_refused() {
    let user = User::create("r");
    let shared = dir_with_mode(0o1777);
    let theirs = shared.path().join("theirs");
    let root = shared.path().join("iox");
    user.sh(
        r#"mkdir "$1" && chmod 0777 "$1" && ln -s "$1" "$2""#,
        &[theirs.clone(), root.clone()],
    );
    assert_eq!(std::fs::symlink_metadata(&root).unwrap().uid(), user.uid);
    let id = run_id("ioxlink");
    for args in [
        vec![
            "run",
            "--mode",
            "lockstep",
            "--no-plots",
            "--duration",
            "0.2",
            "--run-id",
            &id,
        ],
        vec!["run", "--no-plots", "--duration", "0.2", "--run-id", &id],
        vec!["clean"],
    ] {
        let what = args.join(" ");
        let out_dir = tempfile::tempdir().unwrap();
        let mut c = launch_command(&args);
        if args[0] == "run" {
            c.args(["--out", out_dir.path().join("o").to_str().unwrap()]);
        }
        let out = c.env("NMPC_IOX2_ROOT", &root).output().unwrap();
        assert_exit(&out, 2, &what);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains(root.to_str().unwrap())
                && stderr.contains(&format!(
                    "a symbolic link owned by uid {} ({})",
                    user.uid, user.name
                )),
            "{what}: the refusal does not name the link and its owner:\n{stderr}"
        );
        assert!(
            names(&theirs).is_empty(),
            "{what}: root wrote into {}: {:?}",
            theirs.display(),
            names(&theirs)
        );
    }
}

#[test]
fn a_respawn_after_iceoryx2s_nodes_became_another_users_link_is_refused() {
    let user = User::create("n");
    let shared = dir_with_mode(0o1777);
    let theirs = shared.path().join("theirs");
    user.sh(
        r#"mkdir "$1" && chmod 0777 "$1" && echo mine > "$1/keep""#,
        std::slice::from_ref(&theirs),
    );
    let root_parent = dir_with_mode(0o755);
    let root = root_parent.path().join("iox");
    let scenario = fault_scenario();
    let run = Started::with_env(
        run_id("respawn"),
        &[
            "--faults",
            "controller-kill",
            "--scenario",
            &scenario,
            "--duration",
            "3",
        ],
        &[("NMPC_IOX2_ROOT", &root)],
    );
    run.wait_for_stderr("run started");
    // Before the kill at 1.5 s: iceoryx2's `nodes` becomes a link of the other user's. Root
    // could do this only by mistake; the check before the respawn must catch it anyway.
    let nodes = root.join("nodes");
    std::fs::rename(&nodes, root.join("nodes.moved")).unwrap();
    std::os::unix::fs::symlink(&theirs, &nodes).unwrap();
    let c = std::ffi::CString::new(nodes.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path; lchown changes the link itself.
    assert_eq!(unsafe { libc::lchown(c.as_ptr(), user.uid, user.gid) }, 0);
    let (status, stderr, report, run) = run.wait();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("not respawning the controller")
            && stderr.contains(nodes.to_str().unwrap())
            && stderr.contains(&format!(
                "a symbolic link owned by uid {} ({})",
                user.uid, user.name
            )),
        "the refusal does not name the link and its owner:\n{stderr}"
    );
    assert_eq!(
        names(&theirs),
        ["keep"],
        "root wrote into {}",
        theirs.display()
    );
    assert_eq!(
        std::fs::read_to_string(theirs.join("keep")).unwrap(),
        "mine\n"
    );
    let faults = report["faults"].to_string();
    assert!(faults.contains("not respawned"), "{report:#}");
    drop(run);
}

#[test]
fn a_second_run_into_a_live_runs_out_dir_is_refused_naming_the_holder() {
    // The fault tests' bounds, which no host's stalls break: what is tested is the lock.
    let scenario = fault_scenario();
    let run = Started::new("held", &["--duration", "3", "--scenario", &scenario]);
    run.wait_for_stderr("run started");
    let d = run.dir.to_str().unwrap().to_string();
    for args in [simulate_into(&d), lockstep_into(&d)] {
        let what = args.join(" ");
        let out = launch(&args);
        assert_exit(&out, 2, &what);
        let stderr = String::from_utf8_lossy(&out.stderr);
        let holder = format!(
            "launch run (pid {}, run {}, since 20",
            run.child.id(),
            run.id
        );
        assert!(
            stderr.contains(&format!("{d} is in use by another run")) && stderr.contains(&holder),
            "{what}: the refusal does not name the holder ({holder}):\n{stderr}"
        );
    }
    let (status, stderr, report, run) = run.wait();
    assert_eq!(status.code(), Some(0), "{stderr}");
    assert_eq!(report["status"], "ok", "{report:#}");
    let rows = std::fs::read_to_string(run.dir.join("trajectory.csv"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(rows, 30_001, "the live run's trajectory");
    assert_replays_identical(&run.dir);
}

#[test]
fn two_default_runs_at_once_get_a_directory_each_and_latest_points_at_one() {
    let cwd = tempfile::tempdir().unwrap();
    let start = || {
        launch_command(&["simulate", "--no-plots", "--duration", "0.7"])
            .current_dir(cwd.path())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (start(), start());
    for c in [a, b] {
        let out = c.wait_with_output().unwrap();
        assert_exit(&out, 0, "simulate with the default output directory");
    }
    let base = cwd.path().join("runs/paper-disturbance-integral/simulate");
    let entries = names(&base);
    let runs: Vec<&String> = entries.iter().filter(|n| *n != "latest").collect();
    assert_eq!(runs.len(), 2, "{entries:?}");
    for r in &runs {
        let rows = std::fs::read_to_string(base.join(r).join("trajectory.csv")).unwrap();
        assert_eq!(rows.lines().count(), 7_001, "{r}");
    }
    let latest = std::fs::read_link(base.join("latest")).unwrap();
    assert!(
        runs.iter().any(|r| Path::new(r.as_str()) == latest),
        "{latest:?} {runs:?}"
    );
}

#[test]
fn a_runs_outputs_are_private_unless_shared_with_a_group() {
    let member = User::create("m");
    let outsider = User::create("o");
    let parent = dir_with_mode(0o755);
    let read = |who: &User, d: &Path| {
        who.sh(
            r#"cat "$1/report.json" >/dev/null 2>&1 && echo READ; ls "$1" >/dev/null 2>&1 && echo LISTED; cat "$1/record.nmpcrec" >/dev/null 2>&1 && echo RECORD"#,
            &[d.to_path_buf()],
        )
    };
    for (mode, share) in [("private", None), ("shared", Some(member.name.as_str()))] {
        let d = parent.path().join(mode);
        let mut args = lockstep_into(d.to_str().unwrap());
        if let Some(g) = share {
            args.extend(["--share-with", g]);
        }
        let out = launch(&args);
        assert_exit(&out, 0, mode);
        let entries = tree(&d);
        assert!(entries.len() > 10, "{mode}: {entries:?}");
        for (p, m) in &entries {
            let lock = p.file_name() == Some(std::ffi::OsStr::new(".nmpc.lock"));
            let want = match (share, m.is_dir()) {
                // The lock holds who has the directory, for this user only.
                _ if lock => 0o600,
                (None, true) => 0o700,
                (None, false) => 0o600,
                (Some(_), true) => 0o2750,
                (Some(_), false) => 0o640,
            };
            let gid = if share.is_some() { member.gid } else { 0 };
            assert_eq!(
                (m.mode() & 0o7777, m.uid(), m.gid()),
                (want, 0, gid),
                "{mode}: {}",
                p.display()
            );
        }
        assert_eq!(
            read(&outsider, &d),
            "",
            "{mode}: another user read the run's outputs"
        );
        let member_read = read(&member, &d);
        if share.is_some() {
            assert_eq!(
                member_read, "READ\nLISTED\nRECORD\n",
                "the group cannot read"
            );
        } else {
            assert_eq!(
                member_read, "",
                "{mode}: another user read the run's outputs"
            );
        }
    }
    // A group this user may not give files to is refused before anything is written.
    let out = Command::new(system_tests::bin("launch"))
        .args([
            "simulate",
            "--no-plots",
            "--duration",
            "0.3",
            "--share-with",
            "no-such-group-x",
        ])
        .current_dir(parent.path())
        .output()
        .unwrap();
    assert_exit(&out, 2, "--share-with a missing group");
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-group-x"));
}

#[test]
fn a_placement_file_of_another_users_is_never_applied() {
    let user = User::create("p");
    let shared = dir_with_mode(0o1777);
    let state = shared.path().join("state");
    // Whatever it holds, it is not read: the refusal is its owner, not its text.
    user.sh(
        r#"mkdir -p "$1/nmpc-arm" && echo 'not = "read"' > "$1/nmpc-arm/placement.toml" && echo 'not = "read"' > "$1/placement.toml""#,
        std::slice::from_ref(&state),
    );
    for (var, file) in [
        ("NMPC_STATE_DIR", state.join("placement.toml")),
        ("XDG_STATE_HOME", state.join("nmpc-arm/placement.toml")),
    ] {
        let out_dir = tempfile::tempdir().unwrap();
        let o = out_dir.path().join("o");
        let out = launch_command(&lockstep_into(o.to_str().unwrap()))
            .env_remove("NMPC_STATE_DIR")
            .env(var, &state)
            .env("HOME", shared.path())
            .output()
            .unwrap();
        assert_exit(&out, 0, var);
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line = stdout
            .lines()
            .find(|l| l.starts_with("placement "))
            .unwrap_or_else(|| panic!("{var}: no placement line:\n{stdout}"));
        let refused = format!(
            "the built-in default ({}: not read: {}: owned by uid {} ({})",
            file.display(),
            state.display(),
            user.uid,
            user.name
        );
        assert!(line.contains(&refused), "{var}: {line}");
    }
}

#[test]
fn a_run_id_whose_lock_is_held_or_another_users_is_refused_with_2() {
    let user = User::create("k");
    let id = run_id("lockx");
    let prefix = nmpc_msgs::RunId::new(&id).unwrap().prefix();
    let lock = PathBuf::from(format!("/dev/shm/{prefix}launcher.lock"));
    user.sh(r#"echo 1 > "$1""#, std::slice::from_ref(&lock));
    assert_eq!(std::fs::metadata(&lock).unwrap().uid(), user.uid);
    let out_dir = tempfile::tempdir().unwrap();
    let o = out_dir.path().join("o");
    let mut args = lockstep_into(o.to_str().unwrap());
    args.extend(["--run-id", &id]);
    let out = launch(&args);
    assert_exit(&out, 2, "a run id whose lock another user made");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(lock.to_str().unwrap())
            && stderr.contains(&format!("is owned by uid {}", user.uid)),
        "{stderr}"
    );
    std::fs::remove_file(&lock).unwrap();
    // A live run's id, taken by a second launcher.
    let scenario = fault_scenario();
    let live = Started::with_id(id.clone(), &["--duration", "3", "--scenario", &scenario]);
    live.wait_for_stderr("run started");
    let o2 = out_dir.path().join("o2");
    let mut args = lockstep_into(o2.to_str().unwrap());
    args.extend(["--run-id", &id]);
    let out = launch(&args);
    assert_exit(&out, 2, "a live run's id");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(&format!("run {id} is running already")),
        "{stderr}"
    );
    let (status, stderr, _, _) = live.wait();
    assert_eq!(status.code(), Some(0), "the live run: {stderr}");
}
