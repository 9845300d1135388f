//! `launch export` on a real lockstep run (any host gives the same counts): the MCAP read
//! back with the official reader (`mcap` on PyPI, in the venv `.ci/run` makes;
//! `tools/mcap_read.py`) and checked channel by channel against the record, the trace's
//! spans counted and their nesting checked, a record cut short exported and named so, bad
//! input refused with exit 2.
//!
//! Without the venv or its `mcap` the test fails, naming what is missing and the command
//! that installs it: it never skips.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use nmpc_msgs::record::{Entry, RecordReader, RECORD_FILE};
use serde_json::Value;
use system_tests::{
    assert_exit, launch, launch_with_max_rss, leftovers, require_loop_binaries, run_id,
};

/// A 2 s lockstep run of the default scenario into `dir`.
fn lockstep_run(dir: &Path) {
    require_loop_binaries();
    let id = run_id("exp");
    let out = launch(&[
        "run",
        "--mode",
        "lockstep",
        "--duration",
        "2",
        "--no-plots",
        "--run-id",
        &id,
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_exit(&out, 0, "lockstep run");
    assert!(leftovers(&id).is_empty(), "run {id} left shared memory");
}

fn python() -> PathBuf {
    let py = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/oracle-venv/bin/python");
    assert!(
        py.exists(),
        "the oracle venv is missing: no {} (made by `.ci/run`; alone: `.ci/oracle-venv`)",
        py.display()
    );
    let out = Command::new(&py)
        .args(["-c", "import mcap.reader, zstandard"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "the oracle venv has no `mcap` reader: {} (install with `.ci/oracle-venv`, which `.ci/run` runs)",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    py
}

/// `launch export ARGS --json`: its summary.
fn export(args: &[&str]) -> Value {
    let mut all = vec!["export"];
    all.extend_from_slice(args);
    all.push("--json");
    let out = launch(&all);
    assert_exit(&out, 0, "launch export");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "launch export: not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// What the record holds, per MCAP channel: its count and its last entry.
#[derive(Default)]
struct Expected {
    count: HashMap<&'static str, u64>,
    last: HashMap<&'static str, (Entry, u64)>,
}

fn expected(record: &Path) -> Expected {
    let f = std::fs::File::open(record).unwrap();
    let mut x = Expected::default();
    for e in RecordReader::new(std::io::BufReader::new(f)) {
        let e = e.unwrap();
        let (topic, warm, at) = match &e {
            Entry::Measurement(m, at) => ("measurement", m.header.is_warm_up(), *at),
            Entry::Estimate(m, at) => ("estimate", m.header.is_warm_up(), *at),
            Entry::Command(m, at) => ("command", m.header.is_warm_up(), *at),
            Entry::Truth(m, at) => ("truth", m.header.is_warm_up(), *at),
            Entry::Control(_, at) => ("control", false, *at),
            _ => continue,
        };
        let channel: &'static str = match (topic, warm) {
            ("measurement", false) => "/measurement",
            ("estimate", false) => "/estimate",
            ("command", false) => "/command",
            ("truth", false) => "/truth",
            ("control", _) => "/control",
            ("measurement", true) => "/warm_up/measurement",
            ("estimate", true) => "/warm_up/estimate",
            ("command", true) => "/warm_up/command",
            _ => "/warm_up/truth",
        };
        *x.count.entry(channel).or_default() += 1;
        x.last.insert(channel, (e, at));
    }
    x
}

fn read_mcap(py: &Path, file: &Path) -> Value {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tools/mcap_read.py");
    let out = Command::new(py).arg(script).arg(file).output().unwrap();
    assert!(
        out.status.success(),
        "tools/mcap_read.py {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn close(a: &Value, b: f64, what: &str) {
    let a = a
        .as_f64()
        .unwrap_or_else(|| panic!("{what}: not a number: {a}"));
    // Python's repr of the value read back by serde_json: exact, or the last bit.
    assert!(
        (a - b).abs() <= b.abs() * 1e-15,
        "{what}: MCAP {a}, record {b}"
    );
}

/// The last message of each channel against the record's last entry of its topic.
fn check_values(channels: &Value, x: &Expected) {
    let last = |c: &str| &channels[c]["last"];
    for (c, (e, at)) in &x.last {
        assert_eq!(last(c)["log_time"].as_u64(), Some(*at), "{c}: log time");
        let m = &last(c)["message"];
        match e {
            Entry::Measurement(v, _) => {
                assert_eq!(m["seq"].as_u64(), Some(v.header.seq), "{c}");
                close(&m["y1_rad"], v.y.as_slice()[1], c);
            }
            Entry::Estimate(v, _) => close(&m["qhat0_rad"], v.qhat.as_slice()[0], c),
            Entry::Command(v, _) => close(&m["u1_nm"], v.u.as_slice()[1], c),
            Entry::Truth(v, _) => {
                close(&m["q0_rad"], v.q.as_slice()[0], c);
                assert_eq!(m["wake_ns"].as_u64(), Some(v.wake_ns), "{c}");
            }
            Entry::Control(v, _) => {
                assert_eq!(m["command"], format!("{:?}", v.command().unwrap()), "{c}")
            }
            _ => unreachable!(),
        }
    }
}

#[test]
fn the_mcap_reads_back_with_the_official_reader_channel_by_channel() {
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    lockstep_run(dir.path());
    let s = export(&[dir.path().to_str().unwrap(), "--mcap"]);
    assert_eq!(s["cut_short"], false, "{s}");
    let file = dir.path().join("record.mcap");
    let v = read_mcap(&py, &file);
    let x = expected(&dir.path().join(RECORD_FILE));
    let channels = v["channels"].as_object().unwrap();
    for c in ["/measurement", "/estimate", "/command", "/truth"] {
        assert_eq!(channels[c]["count"], 20_000, "{c}: a 2 s run's ticks");
    }
    for (c, n) in &x.count {
        assert_eq!(channels[*c]["count"].as_u64(), Some(*n), "{c}");
        assert_eq!(
            s["mcap"]["messages"][*c].as_u64(),
            Some(*n),
            "{c} in the summary"
        );
    }
    let lines = std::fs::read_to_string(dir.path().join("supervisor.jsonl")).unwrap();
    let events: Vec<Value> = lines
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!events.is_empty());
    assert_eq!(
        channels["/supervisor"]["count"].as_u64(),
        Some(events.len() as u64)
    );
    assert_eq!(
        channels["/supervisor"]["last"]["message"],
        *events.last().unwrap()
    );
    assert_eq!(channels.len(), x.count.len() + 1, "{:?}", channels.keys());
    for (c, ch) in channels {
        assert_eq!(
            ch["undeclared"],
            serde_json::json!([]),
            "{c}: keys its schema lacks"
        );
        assert_eq!(
            (
                ch["schema_encoding"].as_str(),
                ch["message_encoding"].as_str()
            ),
            (Some("jsonschema"), Some("json")),
            "{c}"
        );
    }
    let total: u64 = channels
        .values()
        .map(|c| c["count"].as_u64().unwrap())
        .sum();
    assert_eq!(v["statistics_messages"].as_u64(), Some(total));
    assert_eq!(v["compression"], serde_json::json!(["zstd"]));
    check_values(&Value::Object(channels.clone()), &x);
    // Units in the schema: every joint of the truth, by its index.
    let props = channels["/truth"]["properties"].as_array().unwrap();
    for k in [
        "q0_rad",
        "q1_rad",
        "e1_rad",
        "applied_u0_nm",
        "loop_latency_us",
    ] {
        assert!(props.iter().any(|p| p == k), "/truth lacks {k}: {props:?}");
    }

    // Cut short: the first 60% of the record (a killed monitor's) exports what it holds.
    let cut = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(dir.path().join(RECORD_FILE)).unwrap();
    std::fs::write(cut.path().join(RECORD_FILE), &bytes[..bytes.len() * 6 / 10]).unwrap();
    let s = export(&[cut.path().to_str().unwrap(), "--mcap", "--trace"]);
    assert_eq!(s["cut_short"], true, "{s}");
    assert!(s["note"].as_str().unwrap().contains("cut short"), "{s}");
    let x = expected(&cut.path().join(RECORD_FILE));
    let v = read_mcap(&py, &cut.path().join("record.mcap"));
    let n = x.count["/truth"];
    assert!(n > 10_000 && n < 13_000, "{n}");
    assert_eq!(v["channels"]["/truth"]["count"].as_u64(), Some(n));
    check_values(&v["channels"], &x);
}

/// Memory does not follow the record's length: a record ten times as long (the run's record
/// ten times over: ten segments, as a monitor respawned nine times writes) exports to ten
/// times the MCAP with about the peak RSS of the one (in-flight chunks and buffers; the
/// summary's chunk indexes grow by about 110 bytes a chunk, 47 KB here).
#[test]
fn a_ten_times_longer_record_exports_in_about_the_same_memory() {
    let one = tempfile::tempdir().unwrap();
    lockstep_run(one.path());
    let ten = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(one.path().join(RECORD_FILE)).unwrap();
    let mut f = std::fs::File::create(ten.path().join(RECORD_FILE)).unwrap();
    for _ in 0..10 {
        std::io::Write::write_all(&mut f, &bytes).unwrap();
    }
    drop(f);
    let export = |dir: &Path| {
        let (code, rss) = launch_with_max_rss(&["export", dir.to_str().unwrap(), "--mcap"]);
        assert_eq!(code, 0, "launch export {}", dir.display());
        let size = std::fs::metadata(dir.join("record.mcap")).unwrap().len();
        (rss, size)
    };
    let ((rss1, size1), (rss10, size10)) = (export(one.path()), export(ten.path()));
    assert!(
        size10 > 9 * size1,
        "the MCAP of ten times the record: {size10} B, of the record {size1} B"
    );
    assert!(
        rss10 < rss1 + rss1 / 2,
        "peak RSS {rss10} B exporting ten times the record, {rss1} B exporting it"
    );
}

fn spans<'a>(v: &'a Value, name: &str) -> Vec<&'a Value> {
    v["traceEvents"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["ph"] == "X" && e["name"] == name)
        .collect()
}

fn interval(e: &Value) -> (f64, f64) {
    let ts = e["ts"].as_f64().unwrap();
    (ts, ts + e["dur"].as_f64().unwrap())
}

#[test]
fn the_trace_has_every_ticks_stages_nested_on_their_processes_tracks() {
    let dir = tempfile::tempdir().unwrap();
    lockstep_run(dir.path());
    let out = dir.path().join("t.json");
    let s = export(&[
        dir.path().to_str().unwrap(),
        "--trace",
        out.to_str().unwrap(),
    ]);
    let v: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(s["trace"]["window_s"], serde_json::json!([0.0, 2.0]), "{s}");
    let per_tick = [
        ("tick", 1),
        ("publish measurement", 1),
        ("await command", 1),
        ("integrate", 1),
        ("wake lateness", 1),
        ("observe", 2),
        ("observer compute", 2),
        ("control", 3),
        ("controller compute", 3),
    ];
    for (name, pid) in per_tick {
        let e = spans(&v, name);
        assert_eq!(e.len(), 20_000, "{name}");
        assert!(e.iter().all(|e| e["pid"] == pid), "{name} off its track");
    }
    // A command back for each tick whose command the record holds before its truth.
    let back = spans(&v, "command back").len();
    assert!((19_900..=20_000).contains(&back), "{back}");
    // Nesting: each tick's stages inside its tick, one after another; compute inside its
    // step.
    let by_tick = |name: &str| -> HashMap<u64, (f64, f64)> {
        spans(&v, name)
            .into_iter()
            .map(|e| (e["args"]["tick"].as_u64().unwrap(), interval(e)))
            .collect()
    };
    let eps = 1.5e-3;
    let inside = |(a, b): (f64, f64), (c, d): (f64, f64)| c >= a - eps && d <= b + eps;
    let ticks = by_tick("tick");
    let (publish, wait, integrate, cmd) = (
        by_tick("publish measurement"),
        by_tick("await command"),
        by_tick("integrate"),
        by_tick("command back"),
    );
    for (k, t) in &ticks {
        let (p, w, i) = (publish[k], wait[k], integrate[k]);
        assert!(
            inside(*t, p) && inside(*t, w) && inside(*t, i),
            "tick {k}: {t:?} {p:?} {w:?} {i:?}"
        );
        assert!(
            p.1 <= w.0 + eps && w.1 <= i.0 + eps,
            "tick {k}: stages out of order"
        );
        if let Some(c) = cmd.get(k) {
            assert!(
                inside(w, *c),
                "tick {k}: command back {c:?} outside await {w:?}"
            );
        }
    }
    for (step, compute) in [
        ("observe", "observer compute"),
        ("control", "controller compute"),
    ] {
        let (s, c) = (by_tick(step), by_tick(compute));
        assert!(
            s.iter().all(|(k, s)| inside(*s, c[k])),
            "{compute} outside {step}"
        );
    }
    // Every missed tick of the window is an instant (a lockstep run has none: the unit
    // tests of the exporter hand it a record with misses).
    let record = expected_misses(&dir.path().join(RECORD_FILE));
    let instants: Vec<u64> = v["traceEvents"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["ph"] == "i" && (e["name"] == "deadline miss" || e["name"] == "skipped tick"))
        .map(|e| e["args"]["tick"].as_u64().unwrap())
        .collect();
    assert_eq!(instants, record);
    // The processes are named tracks.
    let names: Vec<&str> = v["traceEvents"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["ph"] == "M" && e["name"] == "process_name")
        .map(|e| e["args"]["name"].as_str().unwrap())
        .collect();
    assert_eq!(&names[..4], ["plant", "observer", "controller", "monitor"]);
}

fn expected_misses(record: &Path) -> Vec<u64> {
    let f = std::fs::File::open(record).unwrap();
    RecordReader::new(std::io::BufReader::new(f))
        .filter_map(|e| match e.unwrap() {
            Entry::Truth(t, _)
                if t.header.is_run_tick() && (t.is_miss() || t.header.is_skipped()) =>
            {
                Some(t.header.seq)
            }
            _ => None,
        })
        .collect()
}

#[test]
fn bad_input_exits_2_naming_it_and_leaves_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nothing-here");
    let garbage = dir.path().join("garbage");
    std::fs::create_dir(&garbage).unwrap();
    std::fs::write(garbage.join(RECORD_FILE), b"t,q1,q2\n0,0,0\n").unwrap();
    for (run, what) in [(&missing, "nothing-here"), (&garbage, "not a run record")] {
        let out = launch(&["export", run.to_str().unwrap(), "--mcap", "--trace"]);
        assert_exit(&out, 2, "export of bad input");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(what), "{err}");
    }
    assert!(
        std::fs::read_dir(&garbage).unwrap().count() == 1,
        "an output was left behind"
    );
    let out = launch(&["export", garbage.to_str().unwrap()]);
    assert_exit(&out, 2, "export without --mcap or --trace");
    assert!(String::from_utf8_lossy(&out.stderr).contains("--mcap"));
    let out = launch(&[
        "export",
        garbage.to_str().unwrap(),
        "--trace",
        "--window",
        "3..1",
    ]);
    assert_exit(&out, 2, "a reversed window");
    assert!(String::from_utf8_lossy(&out.stderr).contains("--window"));
}
