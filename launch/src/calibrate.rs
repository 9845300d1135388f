//! The placement of a host that was never measured, measured at its first run: a short
//! calibration of a few candidate designs, the best saved for the next runs.
//!
//! Why: which wake chain holds its deadlines depends on the host (docs/realtime.md, "The wake chain, and
//! the placement it runs in"). On one host of this machine kind the split designs won; on
//! another the hypervisor throttled the whole VM for 100 ms whenever both of its CPUs were
//! busy (a CPU quota below two CPUs), which a design that keeps both CPUs waking at 10 kHz
//! triggers and a design on one CPU does not. So no built-in choice holds on every host, and
//! a first run measures before it trusts one.
//!
//! How: each of [`CANDIDATES`] runs [`CALIBRATION_S`] of the default scenario in realtime;
//! its score is the larger of its deadline misses per million and the hypervisor's steal
//! over its run per million of the machine's CPU time (time stolen from the VM is time the
//! loop cannot run in: a few seconds may see no stall yet, but the steal counter already
//! shows the quota being hit). The lowest score wins and is saved where `launch bench` saves
//! its choice, marked as a calibration, so that every later run reads it at once.
//! `launch bench` measures every design and replaces it.

use std::path::Path;

use anyhow::{Context, Result};
use tracing::info;

use crate::bench::run_design;
use crate::placement::{
    available_cpus, designs, Candidate, Host, Measured, MeasuredBy, RtPlan, SavedPlacement, Source,
};

/// The candidates: the best design of each host measured so far (docs/measured/README.md).
pub const CANDIDATES: [&str; 2] = ["clock-split-spin", "clock-one-cpu-handoff"];

/// Realtime per candidate, s.
pub const CALIBRATION_S: f64 = 3.0;

/// The environment variable that turns the calibration off (any value but empty or `0`): the
/// system tests set it, to run the built-in default the project ships.
pub const NO_CALIBRATION_ENV: &str = "NMPC_NO_CALIBRATION";

/// The placement of a run ([`crate::placement::choose`]); when the host has no measurement
/// of its own and `calibrate` holds (and [`NO_CALIBRATION_ENV`] is not set), calibrates it
/// first. A calibration that fails to save still gives its choice to this run.
pub fn choose(
    no_rt: bool,
    rt_config: Option<&Path>,
    design: Option<&str>,
    calibrate: bool,
) -> Result<(RtPlan, Source)> {
    let (plan, source) = crate::placement::choose(no_rt, rt_config, design)?;
    let off = std::env::var_os(NO_CALIBRATION_ENV).is_some_and(|v| !v.is_empty() && v != "0");
    match source {
        Source::BuiltIn(_, _, Some(path)) if calibrate && !off && available_cpus() >= 2 => {
            run_calibration(&path)
        }
        _ => Ok((plan, source)),
    }
}

/// A candidate's score: the larger of its misses and its steal, per million.
pub fn score(c: &Candidate) -> f64 {
    // A candidate that recorded no tick (NaN misses) has no score (f64::max would drop it).
    if c.misses_per_million.is_nan() {
        return f64::INFINITY;
    }
    c.misses_per_million.max(c.steal_per_million)
}

/// The candidate of the lowest score (the first of equals).
pub fn pick(cands: &[Candidate]) -> Option<&Candidate> {
    cands.iter().min_by(|a, b| score(a).total_cmp(&score(b)))
}

fn run_calibration(save_to: &Path) -> Result<(RtPlan, Source)> {
    let all = designs(available_cpus());
    let cands: Vec<_> = CANDIDATES
        .iter()
        .filter_map(|n| all.iter().find(|d| d.name == *n))
        .collect();
    info!(
        "calibrating: this host has no measured placement ({}); {} designs, {CALIBRATION_S} s each, before the run (`--no-calibrate` skips it; `launch bench` measures every design)",
        save_to.display(),
        cands.len()
    );
    let scenario = nmpc_core::DEFAULT_SCENARIO;
    let faults = nmpc_core::Scenario::load(scenario)
        .and_then(|s| s.own_fault_plan())
        .map_err(|e| anyhow::anyhow!("calibrating: {e}"))?;
    // A directory of a random name, 0700 (tempfile): a predictable name in the shared /tmp
    // could be another user's.
    let tmp_dir = tempfile::Builder::new()
        .prefix("nmpc-calibration-")
        .tempdir()
        .context("calibrating: creating a scratch directory")?;
    let tmp = tmp_dir.path().to_path_buf();
    let mut figures = Vec::new();
    let mut runs = Vec::new();
    for d in &cands {
        let r = run_design(
            &d.plan,
            crate::bench::ScenarioRef {
                name: scenario,
                urdf: None,
            },
            CALIBRATION_S,
            &tmp.join(d.name),
            &faults,
            "calibration",
            // Nothing printed of its own: its figures are read from the files.
            true,
        )
        .with_context(|| format!("calibrating: running {}", d.name))?;
        let c = Candidate {
            design: d.name.to_string(),
            misses_per_million: r.misses_per_million(),
            steal_per_million: r.steal_per_million(),
        };
        info!(
            "calibration: {}: {:.0} misses per million, steal {:.0} per million, loop p50 {:.1} us",
            c.design,
            c.misses_per_million,
            c.steal_per_million,
            r.loop_us.get("p50").copied().unwrap_or(f64::NAN)
        );
        figures.push(c);
        runs.push(r);
    }
    drop(tmp_dir);
    if let Some(sig) = crate::engine::stop_signal() {
        anyhow::bail!(
            "calibrating: stopped by {}: nothing measured, nothing saved",
            crate::faults::signal_name(sig)
        );
    }
    let best = pick(&figures).context("calibrating: no candidate ran")?;
    let i = figures
        .iter()
        .position(|c| c.design == best.design)
        .unwrap_or(0);
    let measured = Measured {
        design: best.design.clone(),
        unix_time_s: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
        duration_s: CALIBRATION_S,
        misses_per_million: best.misses_per_million,
        loop_p50_us: runs[i].loop_us.get("p50").copied().unwrap_or(f64::NAN),
        loop_p99_us: runs[i].loop_us.get("p99").copied().unwrap_or(f64::NAN),
        by: MeasuredBy::Calibration,
        candidates: figures.clone(),
    };
    let plan = cands[i].plan.clone();
    let saved = SavedPlacement {
        host: Host::this(),
        measured: measured.clone(),
        plan: plan.clone(),
    };
    if let Err(e) = saved.write(save_to) {
        tracing::warn!(
            "calibration: {e:#}: not saved (this run uses it; the next calibrates again)"
        );
    }
    Ok((plan, Source::Measured(save_to.to_path_buf(), measured)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cand(design: &str, misses: f64, steal: f64) -> Candidate {
        Candidate {
            design: design.into(),
            misses_per_million: misses,
            steal_per_million: steal,
        }
    }

    #[test]
    fn steal_counts_against_a_candidate_that_missed_little_so_far() {
        // Few misses in its seconds, but the hypervisor took 5 % of the CPUs meanwhile: the
        // stalls that steal means are coming; the other candidate missed more, stole nothing.
        let split = cand("split", 200.0, 50_000.0);
        let one = cand("one", 900.0, 0.0);
        assert_eq!(pick(&[split.clone(), one.clone()]).unwrap().design, "one");
        // Without steal, misses decide.
        let split = cand("split", 200.0, 0.0);
        assert_eq!(pick(&[split, one.clone()]).unwrap().design, "split");
        // A candidate that recorded no tick (NaN) never wins.
        assert_eq!(
            pick(&[cand("none", f64::NAN, 0.0), one]).unwrap().design,
            "one"
        );
        assert!(pick(&[]).is_none());
    }

    #[test]
    fn the_candidates_are_designs_of_the_matrix() {
        let all = designs(2);
        for c in CANDIDATES {
            assert!(all.iter().any(|d| d.name == c), "{c}");
        }
        assert!(CANDIDATES.contains(&crate::placement::DEFAULT_DESIGN));
    }
}
