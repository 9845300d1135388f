//! A chaos soak's faults (`launch soak --chaos SEED`): what the schedule asked for, what the
//! soak's monitor found of each (its hand-fault entries in `report.json`), per kind, and the
//! verdict `chaos_recovery`: every scheduled fault injected and recovered.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::verdict::{verdict, Comparison, Outcome, Verdict};

/// A scheduled fault: when, what, to whom.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scheduled {
    /// Start, s of sample time.
    pub start_s: f64,
    /// `kill`, `stop`, `delay`, `drop` or `corrupt`.
    pub kind: String,
    /// `plant`, `observer`, `controller` or `monitor`.
    pub target: String,
}

/// One scheduled fault and its outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChaosFault {
    /// Its start tick (of the analysis when injected, else of the schedule).
    pub tick: u64,
    /// The fault's kind.
    pub kind: String,
    /// Its target.
    pub target: String,
    /// Whether the soak's monitor analysed it (it was injected and its window judged).
    pub analysed: bool,
    /// Whether the loop recovered within its window.
    pub recovered: bool,
    /// Who saw it first (`plant`, `observer`, `launcher`...).
    pub detected_by: Option<String>,
    /// From its end to the recovery, s.
    pub recovery_s: Option<f64>,
    /// Samples lost in its window (every topic).
    pub lost: u64,
    /// Why it was not analysed, or the analysis's note.
    pub note: String,
}

/// The faults of one kind.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct KindSummary {
    /// Scheduled.
    pub count: usize,
    /// Analysed and recovered.
    pub recovered: usize,
    /// Median recovery, s (over the recovered ones).
    pub recovery_p50_s: Option<f64>,
    /// Largest recovery, s.
    pub recovery_max_s: Option<f64>,
    /// Samples lost, summed.
    pub lost: u64,
}

/// The chaos section of the soak report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChaosReport {
    /// The schedule's seed.
    pub seed: u64,
    /// The faults in schedule order.
    pub faults: Vec<ChaosFault>,
    /// Per kind.
    pub by_kind: BTreeMap<String, KindSummary>,
}

fn lost_of(e: &Value) -> u64 {
    e["samples_lost"]
        .as_object()
        .map_or(0, |m| m.values().filter_map(Value::as_u64).sum())
}

/// The median of `v` (sorted here).
fn median(v: &mut [f64]) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

impl ChaosReport {
    /// Joins the `scheduled` faults (period `h`, s) with `faults`, the `faults` section of
    /// the soak's `report.json` (its `faults` entries and `not_analyzed` list; `None`: the
    /// monitor wrote none). A scheduled fault is the entry of its kind and target that
    /// starts nearest to it, within 1 s (an order that came late starts late); one with no
    /// entry was not injected or not analysed, and says why when the report does.
    pub fn build(seed: u64, scheduled: &[Scheduled], faults: Option<&Value>, h: f64) -> Self {
        let entries: Vec<&Value> = faults
            .and_then(|f| f["faults"].as_array())
            .map_or_else(Vec::new, |a| a.iter().collect());
        let not_analysed: Vec<(u64, String)> = faults
            .and_then(|f| f["not_analyzed"].as_array())
            .map_or_else(Vec::new, |a| {
                a.iter()
                    .filter_map(|n| Some((n["index"].as_u64()?, n["reason"].as_str()?.to_string())))
                    .collect()
            });
        let mut used = vec![false; entries.len()];
        let mut out = Vec::with_capacity(scheduled.len());
        for s in scheduled {
            let near = entries
                .iter()
                .enumerate()
                .filter(|(i, e)| {
                    !used[*i]
                        && e["kind"] == s.kind.as_str()
                        && e["target"] == s.target.as_str()
                        && e["start_s"]
                            .as_f64()
                            .is_some_and(|t| (t - s.start_s).abs() <= 1.0)
                })
                .min_by(|(_, a), (_, b)| {
                    let d =
                        |e: &Value| (e["start_s"].as_f64().unwrap_or(f64::MAX) - s.start_s).abs();
                    d(a).total_cmp(&d(b))
                })
                .map(|(i, _)| i);
            let fault = match near {
                Some(i) => {
                    used[i] = true;
                    let e = entries[i];
                    ChaosFault {
                        tick: e["injected_tick"].as_u64().unwrap_or(0),
                        kind: s.kind.clone(),
                        target: s.target.clone(),
                        analysed: true,
                        recovered: e["recovered"].as_bool().unwrap_or(false),
                        detected_by: e["detected_by"].as_str().map(str::to_string),
                        recovery_s: e["recovery_s"].as_f64(),
                        lost: lost_of(e),
                        note: e["note"].as_str().unwrap_or("").to_string(),
                    }
                }
                None => ChaosFault {
                    tick: (s.start_s / h).round() as u64,
                    kind: s.kind.clone(),
                    target: s.target.clone(),
                    analysed: false,
                    recovered: false,
                    detected_by: None,
                    recovery_s: None,
                    lost: 0,
                    note: if not_analysed.is_empty() {
                        "not injected, or not analysed: no entry in report.json (the launcher's log says why an order was refused)".into()
                    } else {
                        format!(
                            "no entry in report.json; the monitor did not analyse: {}",
                            not_analysed
                                .iter()
                                .map(|(i, w)| format!("fault {i}: {w}"))
                                .collect::<Vec<_>>()
                                .join("; ")
                        )
                    },
                },
            };
            out.push(fault);
        }
        let mut by_kind: BTreeMap<String, KindSummary> = BTreeMap::new();
        let mut recoveries: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for f in &out {
            let k = by_kind.entry(f.kind.clone()).or_default();
            k.count += 1;
            k.lost += f.lost;
            if f.recovered {
                k.recovered += 1;
                if let Some(r) = f.recovery_s {
                    recoveries.entry(f.kind.clone()).or_default().push(r);
                }
            }
        }
        for (kind, mut r) in recoveries {
            let k = by_kind.entry(kind).or_default();
            k.recovery_max_s = r.iter().copied().reduce(f64::max);
            k.recovery_p50_s = median(&mut r);
        }
        Self {
            seed,
            faults: out,
            by_kind,
        }
    }

    /// `chaos_recovery`: the scheduled faults not recovered (not injected, not analysed or
    /// not back within their window), target 0; inconclusive with none scheduled.
    pub fn verdict(&self) -> Verdict {
        let n = self.faults.len();
        let bad: Vec<&ChaosFault> = self.faults.iter().filter(|f| !f.recovered).collect();
        let (outcome, explanation) = if n == 0 {
            (
                Outcome::Inconclusive,
                "the soak was too short for a single chaos fault with its window (inconclusive: nothing was checked)".to_string(),
            )
        } else if bad.is_empty() {
            (
                Outcome::Pass,
                format!(
                    "all {n} chaos faults of {} kinds were injected and recovered within their windows (pass; target: 0 not recovered)",
                    self.by_kind.len()
                ),
            )
        } else {
            let first: Vec<String> = bad
                .iter()
                .take(5)
                .map(|f| {
                    format!(
                        "{} {} at tick {}: {}",
                        f.kind,
                        f.target,
                        f.tick,
                        if f.note.is_empty() {
                            "not recovered"
                        } else {
                            &f.note
                        }
                    )
                })
                .collect();
            (
                Outcome::Fail,
                format!(
                    "{} of {n} chaos faults did not recover (FAIL; target: 0): {}",
                    bad.len(),
                    first.join("; ")
                ),
            )
        };
        verdict(
            "chaos_recovery".into(),
            (n > 0).then_some(bad.len() as f64),
            "faults",
            Some(0.0),
            Comparison::AtMost,
            outcome,
            explanation,
        )
    }

    /// The report's Markdown section: a table per kind, then the faults that did not
    /// recover.
    pub fn to_markdown(&self) -> String {
        let mut md = String::new();
        let _ = writeln!(
            md,
            "## Chaos (seed {}): {} faults\n\nEach fault is judged over its own window (0.5 s before its start to 5 s after its end); the intervals' misses and bounds leave those windows out.\n",
            self.seed,
            self.faults.len()
        );
        md.push_str("| kind | faults | recovered | recovery p50 | recovery max | samples lost |\n|---|---|---|---|---|---|\n");
        let ms = |v: Option<f64>| v.map_or("n/a".to_string(), |s| format!("{:.1} ms", s * 1e3));
        for (kind, k) in &self.by_kind {
            let _ = writeln!(
                md,
                "| {kind} | {} | {} | {} | {} | {} |",
                k.count,
                k.recovered,
                ms(k.recovery_p50_s),
                ms(k.recovery_max_s),
                k.lost
            );
        }
        let bad: Vec<&ChaosFault> = self.faults.iter().filter(|f| !f.recovered).collect();
        if !bad.is_empty() {
            md.push_str("\nNot recovered:\n\n");
            for f in bad {
                let _ = writeln!(
                    md,
                    "- {} {} at tick {}: {}",
                    f.kind, f.target, f.tick, f.note
                );
            }
        }
        md.push('\n');
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn sched(start_s: f64, kind: &str, target: &str) -> Scheduled {
        Scheduled {
            start_s,
            kind: kind.into(),
            target: target.into(),
        }
    }

    #[test]
    fn each_scheduled_fault_finds_its_entry_and_the_kinds_are_summed() {
        let scheduled = [
            sched(2.5, "kill", "observer"),
            sched(9.0, "drop", "plant"),
            sched(16.0, "kill", "observer"),
            sched(23.0, "stop", "monitor"),
        ];
        let faults = json!({
            "faults": [
                {"kind": "kill", "target": "observer", "start_s": 2.5, "injected_tick": 25000, "recovered": true, "recovery_s": 0.3, "detected_by": "launcher", "samples_lost": {"estimate": 3, "command": 2}, "note": ""},
                {"kind": "drop", "target": "plant", "start_s": 9.0, "injected_tick": 90000, "recovered": true, "recovery_s": 0.001, "detected_by": "plant", "samples_lost": {}, "note": ""},
                {"kind": "kill", "target": "observer", "start_s": 16.02, "injected_tick": 160200, "recovered": false, "recovery_s": null, "detected_by": "launcher", "samples_lost": {"estimate": 10}, "note": "the observer never came back"}
            ],
            "not_analyzed": []
        });
        let r = ChaosReport::build(42, &scheduled, Some(&faults), 1e-4);
        assert_eq!(r.faults.len(), 4);
        assert!(r.faults[0].recovered && r.faults[0].lost == 5);
        assert_eq!(r.faults[2].tick, 160200);
        assert!(!r.faults[2].recovered);
        assert!(!r.faults[3].analysed && r.faults[3].note.contains("not injected"));
        let kill = &r.by_kind["kill"];
        assert_eq!((kill.count, kill.recovered, kill.lost), (2, 1, 15));
        assert_eq!(kill.recovery_p50_s, Some(0.3));
        let v = r.verdict();
        assert_eq!(v.outcome, Outcome::Fail);
        assert_eq!(v.value, Some(2.0));
        assert!(
            v.explanation.contains("never came back"),
            "{}",
            v.explanation
        );
        let md = r.to_markdown();
        assert!(
            md.contains("| kill | 2 | 1 | 300.0 ms | 300.0 ms | 15 |"),
            "{md}"
        );
        assert!(md.contains("Not recovered"));
    }

    #[test]
    fn all_recovered_passes_and_none_scheduled_is_inconclusive() {
        let scheduled = [sched(2.5, "corrupt", "controller")];
        let faults = json!({"faults": [{"kind": "corrupt", "target": "controller", "start_s": 2.5, "injected_tick": 25000, "recovered": true, "recovery_s": 0.0005, "samples_lost": {}, "note": ""}]});
        let r = ChaosReport::build(1, &scheduled, Some(&faults), 1e-4);
        assert_eq!(r.verdict().outcome, Outcome::Pass);
        let none = ChaosReport::build(1, &[], None, 1e-4);
        assert_eq!(none.verdict().outcome, Outcome::Inconclusive);
        // An entry of another kind, or too far from the schedule, is not the fault's.
        let far = json!({"faults": [{"kind": "corrupt", "target": "controller", "start_s": 9.0, "recovered": true}]});
        assert!(!ChaosReport::build(1, &scheduled, Some(&far), 1e-4).faults[0].analysed);
    }
}
