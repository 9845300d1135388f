//! The live status watched from another "host": two network namespaces joined by a veth pair,
//! each with its own `/dev/shm` and `/tmp` (`tools/netns.sh`), iceoryx2's link tunnel on each
//! (`nmpc-link-udp`: iceoryx2-link-tunnel 0.10 over a UDP carrier; the zenoh carrier's build
//! is too long for CI, `tools/remote-top.sh` runs it by hand). Host A runs the loop, host B
//! only `launch top`. Needs root (namespaces), as `.ci/run` has; realtime group (the names of
//! the namespaces are fixed, and the loop runs).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use serde_json::Value;
use system_tests::{bin, require_loop_binaries, run_id};

fn netns() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/netns.sh")
}

/// The two hosts, taken down again on drop (whatever the test's end).
struct Hosts;

impl Hosts {
    fn up() -> Self {
        // SAFETY: geteuid has no preconditions.
        assert_eq!(
            unsafe { libc::geteuid() },
            0,
            "the two-host test needs root (network and mount namespaces), as .ci/run has"
        );
        for tool in ["ip", "nsenter", "unshare", "setsid", "findmnt"] {
            let found = Command::new("sh")
                .args(["-c", &format!("command -v {tool}")])
                .output()
                .is_ok_and(|o| o.status.success());
            assert!(
                found,
                "{tool} is missing (iproute2 / util-linux): .ci/run installs them"
            );
        }
        // Namespaces a killed earlier test left.
        let _ = Command::new(netns()).arg("down").output();
        let out = Command::new(netns()).arg("up").output().unwrap();
        assert!(
            out.status.success(),
            "tools/netns.sh up: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        Self
    }

    fn command(&self, host: &str, exe: &Path) -> Command {
        let mut c = Command::new(netns());
        c.args(["run", host]).arg(exe);
        // No saved placement of the machine, and no calibration of one (as launch_command).
        c.env("NMPC_STATE_DIR", "/nonexistent-nmpc-state")
            .env("NMPC_NO_CALIBRATION", "1");
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        let _ = Command::new(netns()).arg("down").output();
    }
}

fn tunnel(hosts: &Hosts, host: &str, id: &str, bind: &str, peer: &str) -> Child {
    hosts
        .command(host, &bin("nmpc-link-udp"))
        .args(["--run", id, "--bind", bind, "--peer", peer])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting nmpc-link-udp")
}

fn stop(c: Child) -> String {
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    let out = c.wait_with_output().unwrap();
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn launch_top_on_another_host_shows_the_run_through_the_tunnel() {
    require_loop_binaries();
    let hosts = Hosts::up();
    let id = run_id("remote");
    // Out of /tmp: each host has a /tmp of its own.
    let out_dir = tempfile::tempdir_in("/var/tmp").unwrap();
    let dir = out_dir.path().join("out");
    let run = hosts
        .command("hA", &bin("launch"))
        .args([
            "run",
            "--duration",
            "10",
            "--no-plots",
            "--no-record",
            "--run-id",
            &id,
        ])
        .arg("--out")
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting launch run on host A");
    let a = tunnel(&hosts, "hA", &id, "10.77.0.1:7447", "10.77.0.2:7447");
    let b = tunnel(&hosts, "hB", &id, "10.77.0.2:7447", "10.77.0.1:7447");
    let top = |args: &[&str]| {
        hosts
            .command("hB", &bin("launch"))
            .args(["top", &id])
            .args(args)
            .output()
            .unwrap()
    };
    // Every status for 3 s on host B, once the first came (it waits up to 8 s for it).
    let probe = top(&["--probe-s", "3", "--wait-ms", "8000"]);
    let once = top(&["--once", "--json", "--wait-ms", "3000"]);
    let run = run.wait_with_output().unwrap();
    let (ta, tb) = (stop(a), stop(b));
    let logs = || {
        format!(
            "probe: {}{}\nonce: {}\nrun: {}\ntunnel A: {ta}\ntunnel B: {tb}",
            String::from_utf8_lossy(&probe.stdout),
            String::from_utf8_lossy(&probe.stderr),
            String::from_utf8_lossy(&once.stderr),
            String::from_utf8_lossy(&run.stderr)
                .lines()
                .rev()
                .take(15)
                .collect::<Vec<_>>()
                .join("\n"),
        )
    };
    assert!(probe.status.success(), "{}", logs());
    let p: Value = serde_json::from_slice(&probe.stdout).expect("the probe's JSON");
    let received = p["received"].as_u64().unwrap();
    // The monitor publishes about ten a second (fewer on a loaded host: its poll comes
    // late); what crosses is checked by seq: at least 90 % of what was published in those
    // 3 s arrived (UDP may lose one), and a stream of them, not one.
    assert!(received >= 5, "{p}\n{}", logs());
    assert!(
        p["fraction_arrived"].as_f64().unwrap() >= 0.9,
        "{p}\n{}",
        logs()
    );
    let latency = p["latency_ms"]["p50"].as_f64().unwrap();
    assert!(latency < 1000.0, "{p}");
    eprintln!(
        "remote status: {received} in 3 s, p50 {latency:.1} ms, p99 {:.1} ms",
        p["latency_ms"]["p99"].as_f64().unwrap()
    );
    // The view on host B is of the run on host A.
    assert!(once.status.success(), "{}", logs());
    let s: Value = serde_json::from_slice(&once.stdout).expect("top --once --json");
    assert!(s["ticks_done"].as_u64().unwrap_or(0) > 0, "{s}");
    // The loop's host ran unchanged: every tick, its report written.
    let report = system_tests::report(&dir);
    assert_eq!(report["run"]["n_ticks_completed"], 100_000, "{}", logs());
}
