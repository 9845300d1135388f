//! `nmpc-link-udp` on one host (issue 29, cases 8 and 9): its memory stays bounded whatever
//! service hashes the peer's datagrams name, it ends with exit 0 on SIGINT and SIGTERM and
//! leaves no file of the run behind, and a `--run` that is not a run id is bad input (exit 2).
//! No namespaces, no loop: the peer is a socket of the test (`tests/remote.rs` runs two
//! tunnels across two network namespaces).

use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use nmpc_msgs::{run_files, RunId};
use system_tests::{bin, run_id};

/// A UDP port free a moment ago on 127.0.0.1.
fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A tunnel of run `id` bound to `port`, talking to `peer`; its stderr into a file.
struct Tunnel {
    child: Child,
    stderr: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Tunnel {
    fn start(id: &str, port: u16, peer: std::net::SocketAddr) -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let stderr = tmp.path().join("stderr.txt");
        let child = Command::new(bin("nmpc-link-udp"))
            .args(["--run", id, "--bind", &format!("127.0.0.1:{port}")])
            .args(["--peer", &peer.to_string()])
            .current_dir(tmp.path())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .expect("starting nmpc-link-udp");
        let t = Self {
            child,
            stderr,
            _tmp: tmp,
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        while !t.log().contains("nmpc-link-udp: run") {
            assert!(
                Instant::now() < deadline,
                "the tunnel did not start:\n{}",
                t.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        t
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// VmRSS, kB.
    fn rss_kb(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .expect("VmRSS")
    }

    /// Sends `signal` and waits for the exit; the exit code (None: killed by a signal).
    fn stop(mut self, signal: i32) -> (Option<i32>, String) {
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(self.child.id() as i32, signal) };
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return (status.code(), self.log());
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("the tunnel did not end on signal {signal}:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// The number in `... dropped N frame(s) of services not bridged` of the tunnel's last log.
fn dropped_unknown(log: &str) -> Option<u64> {
    let at = log.rfind(" frame(s) of services not bridged")?;
    log[..at].rsplit(' ').next()?.parse().ok()
}

#[test]
fn datagrams_naming_thousands_of_services_leave_the_tunnels_memory_as_it_was() {
    let id = run_id("linkmem");
    let run = RunId::new(&id).unwrap();
    // A local status service for the tunnel to bridge: its channel is read every poll, so the
    // socket is drained every 10 ms (not only at each discovery) and no datagram is lost to
    // a full socket buffer before the tunnel sees it.
    let node = nmpc_msgs::create_node(&run, "statusprobe").unwrap();
    let _status = nmpc_msgs::status::StatusPublisher::create(&node, &run).unwrap();
    let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = free_port();
    let tunnel = Tunnel::start(&id, port, peer.local_addr().unwrap());
    // Two discoveries: the status service is found and its channel open.
    std::thread::sleep(Duration::from_millis(1200));
    let before = tunnel.rss_kb();
    // 3,000 frames of 8 KiB, each of another service hash (the case: 7 -> 67 MB).
    let n = 3000;
    let payload = vec![0x5au8; 8192];
    for i in 0..n {
        let hash = format!("{i:040x}");
        let mut d = vec![b'F', hash.len() as u8];
        d.extend_from_slice(hash.as_bytes());
        d.extend_from_slice(&payload);
        peer.send_to(&d, ("127.0.0.1", port)).unwrap();
        // 80 KiB at a time, well under a socket's receive buffer, drained every poll.
        if i % 10 == 9 {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    std::thread::sleep(Duration::from_millis(1000));
    let after = tunnel.rss_kb();
    let (code, log) = tunnel.stop(libc::SIGTERM);
    assert!(
        after <= before + 4096,
        "the tunnel's RSS grew from {before} kB to {after} kB on {n} frames of unknown services:\n{log}"
    );
    assert_eq!(code, Some(0), "{log}");
    let dropped = dropped_unknown(&log).unwrap_or(0);
    // Most datagrams reached the tunnel (loopback, paced; a busy machine may lose some to a
    // full socket buffer), and every one was dropped.
    assert!(
        dropped >= n * 2 / 3,
        "the tunnel counted {dropped} frames of {n} dropped:\n{log}"
    );
}

#[test]
fn sigint_and_sigterm_end_the_tunnel_with_exit_0_and_its_files_removed() {
    for (signal, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM")] {
        let id = run_id("linksig");
        let run = RunId::new(&id).unwrap();
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let tunnel = Tunnel::start(&id, free_port(), peer.local_addr().unwrap());
        let deadline = Instant::now() + Duration::from_secs(10);
        while run_files(&run).unwrap().is_empty() {
            assert!(Instant::now() < deadline, "no file of the tunnel's node");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(200));
        let (code, log) = tunnel.stop(signal);
        assert_eq!(code, Some(0), "{name}: exit {code:?}\n{log}");
        assert_eq!(
            run_files(&run).unwrap(),
            Vec::<PathBuf>::new(),
            "{name}: the tunnel left files\n{log}"
        );
    }
}

#[test]
fn a_run_that_is_no_run_id_is_bad_input_exit_2_naming_it() {
    let out = Command::new(bin("nmpc-link-udp"))
        .args([
            "--run",
            "../x",
            "--bind",
            "127.0.0.1:0",
            "--peer",
            "127.0.0.1:9",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--run") && stderr.contains("../x"),
        "{stderr}"
    );
}
