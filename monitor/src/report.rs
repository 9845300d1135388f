//! The monitor's sections of `report.json` (`samples`, `run`; `timing` comes from
//! [`Timing::section`]), the printed timing table, and the exit code.

use serde::Serialize;
use serde_json::{json, Value};

use crate::timing::Timing;
use nmpc_analysis::assemble::AssemblyStats;
use nmpc_analysis::hist::Hist;
use nmpc_core::seqs::TopicStats;

/// How the run ended, as the monitor saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    /// The plant's `Control::stop`: a clean end (possibly before the planned ticks).
    Stop,
    /// The plant's `Control::abort` (dead peer, start timeout, ...).
    Abort,
    /// SIGINT/SIGTERM reached the monitor and no stop followed within the drain time.
    Terminated,
    /// No sample arrived for the stall timeout (a peer died without a word).
    Stalled,
    /// The run never started (no `Control::start`).
    NoStart,
    /// The plant vanished without a stop (its truth publisher is gone, or the launcher
    /// logged its death, and nothing arrived any more).
    PlantGone,
}

impl RunEnd {
    /// Its name in the report (`stop`, `abort`, `terminated`, `stalled`, `no_start`,
    /// `plant_gone`).
    pub fn name(self) -> &'static str {
        match self {
            RunEnd::Stop => "stop",
            RunEnd::Abort => "abort",
            RunEnd::Terminated => "terminated",
            RunEnd::Stalled => "stalled",
            RunEnd::NoStart => "no_start",
            RunEnd::PlantGone => "plant_gone",
        }
    }

    /// True for every end but the plant's stop.
    pub fn is_abort(self) -> bool {
        self != RunEnd::Stop
    }
}

/// The `run` section of `report.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RunInfo {
    /// The run id.
    pub id: String,
    /// `CLOCK_MONOTONIC` ns at which tick 0 was due (from the start; `null` without one).
    pub t0_ns: Option<u64>,
    /// The period the plant announced, ns.
    pub period_ns: Option<u64>,
    /// Ticks the plant announced at the start.
    pub n_ticks_planned: Option<u64>,
    /// Ticks the plant completed (its stop's count, or the last truth seen).
    pub n_ticks_completed: u64,
    /// How the run ended.
    pub end: RunEnd,
    /// True unless the run ended with the plant's stop.
    pub aborted: bool,
    /// True when the monitor itself got SIGINT/SIGTERM.
    pub termination_requested: bool,
    /// The monitor's poll interval, us.
    pub poll_us: u64,
    /// True for a restarted monitor (`--restarted`).
    pub monitor_restarted: bool,
    /// The ticks a restarted monitor missed before it started, as `[from, to)` ranges
    /// (neither received nor lost); empty otherwise.
    pub missed_ticks: Vec<[u64; 2]>,
    /// True when a restarted monitor derived the start from a truth (the control history
    /// had not come) instead of receiving it.
    pub start_derived: bool,
    /// Ticks of the plan that never ran (the run was stopped, aborted or never started):
    /// each counts as unchecked.
    pub ticks_never_run: u64,
    /// How a run that ended before its planned ticks was stopped: `stopped at tick N by
    /// SIGTERM (to the launcher)`; none for a run that ran every tick.
    pub stopped: Option<String>,
    /// True when someone asked for the stop (a signal to the launcher, a termination
    /// request to the plant), as opposed to an abort (a process gone, no start).
    #[serde(skip)]
    pub stop_requested: bool,
}

impl RunInfo {
    /// [`RunInfo::stop_requested`] for a run that ended `end`, with the signal the launcher
    /// logged (`signal`): a stop somebody asked for, not an abort.
    pub fn stop_was_requested(end: RunEnd, signal: Option<&str>) -> bool {
        signal.is_some() || end == RunEnd::Stop
    }

    /// [`RunInfo::stopped`] for a run that completed `completed` of `planned` ticks and
    /// ended `end`, by the signal the launcher logged (`signal`) or a termination request
    /// the plant got itself.
    pub fn stopped_text(
        completed: u64,
        planned: u64,
        end: RunEnd,
        signal: Option<&str>,
    ) -> Option<String> {
        if completed >= planned {
            return None;
        }
        let at = if completed == 0 {
            "before tick 0".to_string()
        } else {
            format!("at tick {completed}")
        };
        Some(match (end, signal) {
            (_, Some(sig)) => format!("stopped {at} by {sig} (to the launcher)"),
            (RunEnd::Stop, None) => format!("stopped {at} by a termination request to the plant"),
            (e, None) => format!("ended {at} ({})", e.name()),
        })
    }
}

/// The `samples` section: per loop topic its account, `control`'s count, and the totals.
pub fn samples_section(
    topics: &[(&str, TopicStats)],
    control_received: u64,
    assembly: &AssemblyStats,
) -> Value {
    let mut m = serde_json::Map::new();
    let (mut published, mut received, mut lost) = (0u64, 0u64, 0u64);
    for (name, s) in topics {
        published += s.published;
        received += s.received;
        lost += s.lost;
        m.insert(
            (*name).into(),
            serde_json::to_value(s).expect("topic stats serialize"),
        );
    }
    m.insert("control".into(), json!({ "received": control_received }));
    m.insert("published".into(), json!(published));
    m.insert("received".into(), json!(received));
    m.insert("lost".into(), json!(lost));
    m.insert("lost_ticks".into(), json!(assembly.lost_ticks));
    m.insert(
        "lost_tick_list".into(),
        json!(assembly.lost_tick_list.as_slice()),
    );
    m.insert("late".into(), json!(assembly.late));
    m.insert("malformed".into(), json!(assembly.malformed));
    Value::Object(m)
}

/// The exit code: 0 when the bounds held and the run is complete; 1 when they did not, or
/// the run was aborted; 4 when the bounds held where checked but ticks were not checked
/// (`status` [`Unchecked`](nmpc_core::Status::Unchecked) or
/// [`Incomplete`](nmpc_core::Status::Incomplete), e.g. a tick without a row).
pub fn exit_code(status: nmpc_core::Status, end: RunEnd) -> u8 {
    if end.is_abort() {
        nmpc_core::assess::EXIT_FAILED
    } else {
        status.exit_code()
    }
}

/// The exit code of a run with a fault plan: 0 when the faults passed (every fault
/// recovered, the bounds held outside them, no unexplained gap, no non-finite torque
/// applied: [`nmpc_analysis::fault_report::FaultAnalysis::passed`]) and the run ended with the
/// plant's stop; else 1. The bounds and the lost ticks inside the faults are expected: the
/// plain [`exit_code`] does not apply.
pub fn fault_exit_code(passed: bool, end: RunEnd) -> u8 {
    if passed && !end.is_abort() {
        nmpc_core::exit::EXIT_OK
    } else {
        nmpc_core::exit::EXIT_FAILED
    }
}

fn fmt_us(v: &Value) -> String {
    v.as_f64()
        .map_or_else(|| format!("{:>10}", "-"), |x| format!("{x:>10.2}"))
}

/// The printed timing table: p50/p99/p99.9/p99.99/max per histogram, the misses and the
/// samples lost.
pub fn timing_table(timing: &Timing, samples: &Value, ticks: u64) -> String {
    let t = timing.section();
    let mut s = String::new();
    s.push_str(&format!(
        "{:<26}{:>10} {:>10} {:>10} {:>10} {:>10} {:>9}\n",
        "timing (us)", "p50", "p99", "p99.9", "p99.99", "max", "count"
    ));
    for h in Hist::ALL {
        let v = &t[h.key()];
        s.push_str(&format!(
            "{:<26}{} {} {} {} {} {:>9}\n",
            h.label(),
            fmt_us(&v["p50"]),
            fmt_us(&v["p99"]),
            fmt_us(&v["p99_9"]),
            fmt_us(&v["p99_99"]),
            fmt_us(&v["max"]),
            v["count"].as_u64().unwrap_or(0)
        ));
    }
    let holds = &t["hold_reasons"];
    s.push_str(&format!(
        "deadline misses {} of {ticks} ticks (budget {} us), overruns {}, holds: missing {}, not finite {}, out of range {}, stale {}, rejected {}\n",
        t["deadline_misses"], t["budget_us"], t["overruns"], holds["missing"], holds["not_finite"], holds["out_of_range"], holds["stale"], holds["rejected"]
    ));
    let lost_of = |topic: &str| samples[topic]["lost"].as_u64().unwrap_or(0);
    s.push_str(&format!(
        "samples lost {} of {} (measurement {}, estimate {}, command {}, truth {}), ticks without a row {}\n",
        samples["lost"],
        samples["published"],
        lost_of("measurement"),
        lost_of("estimate"),
        lost_of("command"),
        lost_of("truth"),
        samples["lost_ticks"]
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::seqs::SeqTracker;
    use nmpc_msgs::{Header, Truth};

    fn topic(expected: u64, seqs: &[u64]) -> TopicStats {
        let mut t = SeqTracker::new(expected);
        for &s in seqs {
            t.accept(s);
        }
        t.finish(expected);
        t.stats()
    }

    #[test]
    fn the_samples_section_has_every_topic_and_the_totals() {
        let mut asm = AssemblyStats {
            lost_ticks: 1,
            ..AssemblyStats::default()
        };
        asm.lost_tick_list.push(2);
        let topics = [
            ("measurement", topic(4, &[0, 1, 2, 3])),
            ("estimate", topic(4, &[0, 1, 3])),
            ("command", topic(4, &[0, 1, 2, 3])),
            ("truth", topic(4, &[0, 1, 2, 3])),
        ];
        let s = samples_section(&topics, 2, &asm);
        for name in ["measurement", "estimate", "command", "truth"] {
            let t = &s[name];
            for key in ["published", "received", "lost", "gaps", "missing_seqs"] {
                assert!(!t[key].is_null(), "{name}.{key} in {s}");
            }
            assert_eq!(t["published"], 4);
        }
        assert_eq!(s["estimate"]["lost"], 1);
        assert_eq!(s["estimate"]["gaps"], 1);
        assert_eq!(s["estimate"]["missing_seqs"], json!([2]));
        assert_eq!(s["published"], 16);
        assert_eq!(s["received"], 15);
        assert_eq!(s["lost"], 1);
        assert_eq!(s["lost_ticks"], 1);
        assert_eq!(s["lost_tick_list"], json!([2]));
        assert_eq!(s["control"]["received"], 2);
    }

    #[test]
    fn the_timing_section_has_every_histogram_and_the_miss_accounting() {
        let mut t = Timing::new(80_000, 100_000);
        let tr = Truth {
            header: Header::new(0, 0),
            measurement_published_ns: 1_000,
            command_received_ns: 21_000,
            ..Truth::default()
        };
        t.on_truth(&tr);
        let s = t.section();
        for key in [
            "deadline_misses",
            "deadline_miss_ticks",
            "overruns",
            "hold_reasons",
            "budget_us",
        ] {
            assert!(!s[key].is_null(), "{key} in {s}");
        }
        assert_eq!(s["hold_reasons"]["applied"], 1);
        for h in Hist::ALL {
            let v = &s[h.key()];
            for key in [
                "p50", "p90", "p99", "p99_9", "p99_99", "max", "count", "mean",
            ] {
                assert!(v.get(key).is_some(), "{}.{key} in {v}", h.key());
            }
        }
        assert_eq!(s["loop_latency_us"]["count"], 1);
        assert!((s["loop_latency_us"]["p50"].as_f64().unwrap() - 20.0).abs() < 0.05);
        assert!(s["observer_compute_us"]["p50"].is_null());
        // The keys the system tests read.
        for key in [
            "loop_latency_us",
            "wake_lateness_us",
            "observer_compute_us",
            "controller_compute_us",
            "plant_integration_us",
        ] {
            assert!(s.get(key).is_some(), "{key}");
        }
        let samples = samples_section(&[("truth", topic(1, &[0]))], 0, &AssemblyStats::default());
        let table = timing_table(&t, &samples, 1);
        assert!(table.contains("loop"), "{table}");
        assert!(table.contains("deadline misses 0 of 1 ticks"), "{table}");
        assert!(table.contains("samples lost 0 of 1"), "{table}");
    }

    #[test]
    fn the_run_section_and_the_exit_code() {
        let r = RunInfo {
            id: "x".into(),
            t0_ns: Some(5),
            period_ns: Some(100_000),
            n_ticks_planned: Some(10),
            n_ticks_completed: 10,
            end: RunEnd::Stop,
            aborted: false,
            termination_requested: false,
            poll_us: 1000,
            monitor_restarted: true,
            missed_ticks: vec![[0, 4]],
            start_derived: false,
            ticks_never_run: 0,
            stopped: None,
            stop_requested: false,
        };
        let v = serde_json::to_value(&r).unwrap();
        assert!(
            v.get("stop_requested").is_none(),
            "not a key of report.json: {v}"
        );
        assert_eq!(v["end"], "stop");
        for key in ["t0_ns", "n_ticks_planned", "n_ticks_completed", "aborted"] {
            assert!(!v[key].is_null(), "{key}");
        }
        assert_eq!(v["monitor_restarted"], true);
        assert_eq!(v["missed_ticks"], json!([[0, 4]]));
        assert_eq!(fault_exit_code(true, RunEnd::Stop), 0);
        assert_eq!(fault_exit_code(false, RunEnd::Stop), 1);
        assert_eq!(fault_exit_code(true, RunEnd::PlantGone), 1);
        assert_eq!(fault_exit_code(true, RunEnd::Terminated), 1);
        use nmpc_core::Status;
        assert_eq!(exit_code(Status::Ok, RunEnd::Stop), 0);
        assert_eq!(exit_code(Status::BoundsViolated, RunEnd::Stop), 1);
        assert_eq!(exit_code(Status::Diverged, RunEnd::Stop), 1);
        assert_eq!(exit_code(Status::Ok, RunEnd::Terminated), 1);
        assert_eq!(exit_code(Status::Incomplete, RunEnd::Stop), 4);
        assert_eq!(exit_code(Status::Unchecked, RunEnd::Stop), 4);
        assert_eq!(exit_code(Status::Incomplete, RunEnd::Abort), 1);
        for e in [
            RunEnd::Stop,
            RunEnd::Abort,
            RunEnd::Terminated,
            RunEnd::Stalled,
            RunEnd::NoStart,
            RunEnd::PlantGone,
        ] {
            assert_eq!(serde_json::to_value(e).unwrap(), json!(e.name()));
        }
    }
}
