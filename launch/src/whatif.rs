//! `launch replay DIR --scenario NAME|FILE`: what if the recorded run had run another
//! scenario under its timing. What became of each recorded command (applied, late,
//! rejected, a skipped tick) is held fixed, tick by tick; the plant, the observer and the
//! controller of the changed scenario are recomputed every tick: for the paper's two-link
//! arm by [`simulate_fates`] (the algorithm in one loop), for an arm of n joints through
//! the loop's tasks ([`run_chain_fates`], as `launch simulate` runs an arm), since the
//! processes of an arm run those tasks and nothing else computes what they did.
//!
//! A what-if is of the record's arm: a two-link record takes a two-link scenario, an arm's
//! record an arm scenario of as many joints (the record's own, or a changed file: other
//! gains, other limits, another reference), both at the record's period.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use nmpc_analysis::assemble::Assembler;
use nmpc_core::assess::{Assessment, Assessor};
use nmpc_core::faults::{FaultPlan, SupervisorEvent};
use nmpc_core::njoint::MAX_JOINTS;
use nmpc_core::report::RunReport;
use nmpc_core::sim::{simulate_fates, Fate};
use nmpc_core::{parse_row_of, Row, Scenario, JOINTS};
use nmpc_msgs::record::{Entry, RecordReader};
use nmpc_msgs::{Command, Estimate, HoldReason, Measurement, PlantState, Truth};
use nmpc_node::outputs::{write_report, Trajectory, TRAJECTORY};
use nmpc_node::replay::{Recorded, ReplayReport};
use nmpc_node::tasks::chain::{run_chain_fates, ChainModel, ChainSink};
use nmpc_plot::{plot_scenario_run, PlotRows};
use serde_json::json;

/// The what-if's scenario `name` (a two-link scenario, a built-in arm scenario or an arm
/// file with its URDF), over the record's duration. Refused when it is not of the record's
/// arm (the paper's two-link arm, or an arm of as many joints) or not at its period: a
/// what-if replays the record's timing tick for tick (each tick's fate, its wake-up and its
/// latencies) on the record's joints, which means nothing on other joints or at another
/// period.
pub fn what_if_scenario(name: &str, rec: &Recorded) -> Result<Scenario> {
    let s = nmpc_urdf::loop_scenario::load(name, None)?;
    let ours = &rec.scenario;
    if s.tree.is_some() != ours.tree.is_some() || s.joints() != ours.joints() {
        let wanted = match ours.tree {
            None => "a scenario of the paper's two-link arm".to_string(),
            Some(_) => format!("an arm scenario of {} joints", ours.joints()),
        };
        anyhow::bail!(
            "{name} is {}, but the record {} was made with {}: a what-if replays the record's commands tick for tick on its joints, so its scenario must be {wanted}",
            arm_of(&s),
            rec.path.display(),
            arm_of(ours),
        );
    }
    let (theirs, ours) = (s.h * 1e6, ours.h * 1e6);
    if (theirs - ours).abs() > ours * 1e-9 {
        anyhow::bail!(
            "{}: period_us = {theirs} us, but the record {} was made at period_us = {ours} us: a what-if replays the record's timing tick for tick, so its scenario must have the record's period",
            s.source,
            rec.path.display()
        );
    }
    Ok(s.with_duration(rec.scenario.duration_s())?)
}

/// `s`'s arm, as an error names it: `the arm scenario panda-tracking (7 joints)`.
fn arm_of(s: &Scenario) -> String {
    match s.tree {
        None => format!(
            "a scenario of the paper's two-link arm ({}, {JOINTS} joints)",
            s.file.name
        ),
        Some(_) => format!("the arm scenario {} ({} joints)", s.file.name, s.joints()),
    }
}

/// What became of each command in the recorded run, from its truths: applied, late (the
/// controller computed it, the plant held), rejected (the controller rejected its estimate),
/// or a skipped tick (ticks without a truth count as applied: the record says nothing); and
/// the ticks its plant spent in the safe state.
fn recorded_fates(rec: &Recorded) -> Result<(Vec<Fate>, u64)> {
    let f = nmpc_fs::open_regular(&rec.path)?;
    let mut fates = vec![Fate::Applied; rec.scenario.ticks as usize];
    let mut rejected = vec![false; rec.scenario.ticks as usize];
    let mut safe = 0u64;
    for e in RecordReader::new(BufReader::new(f)) {
        match e.with_context(|| format!("reading {}", rec.path.display()))? {
            Entry::Command(c, _) if c.header.is_run_tick() => {
                if let Some(r) = rejected.get_mut(c.header.seq as usize) {
                    *r = c.status().is_rejected();
                }
            }
            Entry::Truth(t, _) if t.header.is_run_tick() => {
                safe += u64::from(PlantState::from_u32(t.plant_state) == PlantState::Safe);
                if let Some(f) = fates.get_mut(t.header.seq as usize) {
                    *f = fate_of(&t, rejected.get(t.header.seq as usize) == Some(&true));
                }
            }
            _ => {}
        }
    }
    Ok((fates, safe))
}

fn fate_of(t: &Truth, rejected: bool) -> Fate {
    match HoldReason::from_u32(t.hold_reason) {
        HoldReason::Applied => Fate::Applied,
        HoldReason::Skipped => Fate::Skipped,
        HoldReason::Rejected => Fate::Rejected,
        _ if rejected => Fate::Rejected,
        _ => Fate::Late,
    }
}

/// The recorded run's trajectory (its `trajectory.csv`, of n joints) read beside the
/// what-if's rows, streamed (a what-if of any length holds no trajectory in memory): the
/// first row whose angles or torques differ by their bits, and the recorded run judged by
/// its own scenario's bounds over all its rows. Without the file, or with a line that does
/// not read as a row of n joints, neither is known.
struct RecordedRows<const N: usize> {
    lines: Option<std::io::Lines<BufReader<std::fs::File>>>,
    n: usize,
    assessor: Assessor<N>,
    compared: usize,
    first_difference: Option<usize>,
    /// The file was there and every line read.
    whole: bool,
}

impl<const N: usize> RecordedRows<N> {
    fn open(dir: &Path, n: usize, assessor: Assessor<N>) -> Self {
        let mut lines = nmpc_fs::open_regular(&dir.join(TRAJECTORY))
            .ok()
            .map(|f| BufReader::new(f).lines());
        // The header.
        let whole = lines
            .as_mut()
            .is_some_and(|l| matches!(l.next(), Some(Ok(_))));
        Self {
            lines: lines.filter(|_| whole),
            n,
            assessor,
            compared: 0,
            first_difference: None,
            whole,
        }
    }

    /// The next recorded row (assessed), or `None` at the end or a line that does not read.
    fn next_row(&mut self) -> Option<Row<N>> {
        let line = self.lines.as_mut()?.next();
        let row = match line {
            None => None,
            Some(Ok(l)) => {
                let row = parse_row_of::<N>(&l, self.n);
                self.whole &= row.is_some();
                row
            }
            Some(Err(_)) => {
                self.whole = false;
                None
            }
        };
        match &row {
            Some(r) => self.assessor.push(r),
            None => self.lines = None,
        }
        row
    }

    /// The what-if's next row against the recorded one.
    fn compare(&mut self, row: &Row<N>) {
        let n = self.n;
        if let Some(r) = self.next_row() {
            let bits = |a: &nmpc_core::Vector<N>, b: &nmpc_core::Vector<N>| {
                a.iter()
                    .zip(b.iter())
                    .take(n)
                    .any(|(x, y)| x.to_bits() != y.to_bits())
            };
            if self.first_difference.is_none() && (bits(&r.q, &row.q) || bits(&r.u, &row.u)) {
                self.first_difference = Some(self.compared);
            }
            self.compared += 1;
        }
    }

    /// The first differing row and the recorded run's assessment, after its other rows.
    fn finish(mut self) -> (Option<usize>, Option<Assessment>) {
        while self.next_row().is_some() {}
        if self.whole {
            (self.first_difference, Some(self.assessor.finish()))
        } else {
            (None, None)
        }
    }
}

/// What the what-if's run gave.
struct Ran {
    assessment: Assessment,
    safe_ticks: u64,
    diverged_at: Option<u64>,
    /// Ticks without a row (assembled rows only; none unless the assembly lost some).
    unchecked: u64,
    first_difference: Option<usize>,
    original: Option<Assessment>,
    rows: PlotRows,
    wall_s: f64,
    /// How the scenario was recomputed, for `comparison.json`.
    recomputed: &'static str,
}

/// The paper's two-link arm with the record's fates ([`simulate_fates`]).
fn run_two_link(
    rec: &Recorded,
    scenario: &Scenario,
    fates: &[Fate],
    out: &Path,
    plots: bool,
) -> Result<Ran> {
    let mut csv = Trajectory::create(out, JOINTS)?;
    let mut assessor = Assessor::<JOINTS>::new(scenario.bounds);
    let mut rows = PlotRows::new(scenario.ticks, plots);
    let mut recorded = RecordedRows::open(
        recorded_dir(rec),
        JOINTS,
        Assessor::<JOINTS>::new(rec.scenario.bounds),
    );
    let mut k = 0u64;
    let mut io_error = None;
    let started = Instant::now();
    let outcome = simulate_fates(
        scenario,
        |k| fates.get(k as usize).copied().unwrap_or(Fate::Applied),
        |row| {
            assessor.push(row);
            rows.push(k, row);
            recorded.compare(row);
            k += 1;
            if io_error.is_none() {
                if let Err(e) = csv.write_row(row) {
                    io_error = Some(e);
                }
            }
        },
    );
    if let Some(e) = io_error {
        return Err(e).context("writing the what-if's trajectory");
    }
    csv.finish()?;
    let (first_difference, original) = recorded.finish();
    Ok(Ran {
        assessment: assessor.finish(),
        safe_ticks: outcome.safe_ticks,
        diverged_at: outcome.diverged_at,
        unchecked: 0,
        first_difference,
        original,
        rows,
        wall_s: started.elapsed().as_secs_f64(),
        recomputed: "the plant, the observer and the controller of the changed scenario, every tick (nmpc_core::simulate_fates): restarts and the processes' own faults are not re-applied",
    })
}

/// The rows of an arm's what-if, as the monitor assembles them from the chain's truths and
/// estimates: the trajectory, the assessment, the comparison, the safe state.
struct ArmRows<'s> {
    scenario: &'s Scenario,
    csv: Trajectory,
    assessor: Assessor<MAX_JOINTS>,
    recorded: RecordedRows<MAX_JOINTS>,
    io_error: Option<std::io::Error>,
    diverged_at: Option<u64>,
    plot: PlotRows,
}

impl ArmRows<'_> {
    fn row(&mut self, k: u64, row: &Row<MAX_JOINTS>) {
        self.assessor.push(row);
        self.recorded.compare(row);
        self.plot.push(k, row);
        if self.io_error.is_none() {
            if let Err(e) = self.csv.write_row(row) {
                self.io_error = Some(e);
            }
        }
        if self.diverged_at.is_none() && row.diverged(self.scenario.bounds.divergence_limit) {
            self.diverged_at = Some(k);
        }
    }
}

/// The chain's messages, to rows; a diverged row stops the run (its command is never
/// integrated, as `launch simulate` stops).
struct ArmSink<'s> {
    asm: Assembler<'s>,
    rows: ArmRows<'s>,
    safe_ticks: u64,
}

impl ChainSink for ArmSink<'_> {
    fn measurement(&mut self, _m: &Measurement) {}

    fn estimate(&mut self, e: &Estimate) {
        let rows = &mut self.rows;
        self.asm.push_estimate(e, &mut |k, r| rows.row(k, r));
    }

    fn command(&mut self, _c: &Command) {}

    fn truth(&mut self, t: &Truth) -> bool {
        self.safe_ticks += u64::from(PlantState::from_u32(t.plant_state) == PlantState::Safe);
        let rows = &mut self.rows;
        self.asm.push_truth(t, &mut |k, r| rows.row(k, r));
        self.rows.diverged_at.is_none()
    }

    fn event(&mut self, _e: SupervisorEvent) {}
}

/// An arm of n joints with the record's fates, through the loop's tasks
/// ([`run_chain_fates`], no fault plan).
fn run_arm(
    rec: &Recorded,
    scenario: &Scenario,
    fates: &[Fate],
    out: &Path,
    plots: bool,
) -> Result<Ran> {
    let n = scenario.joints();
    let mut sink = ArmSink {
        asm: Assembler::new(scenario, scenario.ticks),
        rows: ArmRows {
            scenario,
            csv: Trajectory::create(out, n)?,
            assessor: scenario.assessor(scenario.bounds),
            recorded: RecordedRows::open(
                recorded_dir(rec),
                n,
                rec.scenario.assessor(rec.scenario.bounds),
            ),
            io_error: None,
            diverged_at: None,
            plot: PlotRows::for_joints(scenario.ticks, n, plots),
        },
        safe_ticks: 0,
    };
    let started = Instant::now();
    let end = run_chain_fates(
        scenario,
        &FaultPlan::empty(),
        &ChainModel::for_scenario(scenario),
        |k| fates.get(k as usize).copied().unwrap_or(Fate::Applied),
        &mut sink,
    );
    let ArmSink {
        mut asm,
        mut rows,
        safe_ticks,
    } = sink;
    asm.finish(end.ticks, &mut |k, r| rows.row(k, r));
    if let Some(e) = rows.io_error {
        return Err(e).context("writing the what-if's trajectory");
    }
    rows.csv.finish()?;
    let (first_difference, original) = rows.recorded.finish();
    Ok(Ran {
        assessment: rows.assessor.finish(),
        safe_ticks,
        diverged_at: rows.diverged_at,
        unchecked: asm.stats().lost_ticks,
        first_difference,
        original,
        rows: rows.plot,
        wall_s: started.elapsed().as_secs_f64(),
        recomputed: "the plant, the observer and the controller of the changed scenario, every tick, through the loop's tasks (nmpc_node::tasks::chain::run_chain_fates): restarts and the processes' own faults are not re-applied",
    })
}

/// The recorded run's directory (its trajectory is there).
fn recorded_dir(rec: &Recorded) -> &Path {
    rec.path.parent().unwrap_or(Path::new("."))
}

/// An assessment's figures in `comparison.json`.
fn figures(a: &Assessment) -> serde_json::Value {
    json!({
        "status": a.status.name(),
        "tracking_error_max_rad": a.tracking_max_rad,
        "tracking_error_rms_rad": a.tracking_rms_rad,
        "observer_angle_error_max_rad": a.observer_angle_max_rad,
        "violating_ticks": a.violation_ticks.tracking + a.violation_ticks.observer_angle + a.violation_ticks.observer_velocity,
    })
}

/// Runs the what-if of `rec` with `scenario` (from [`what_if_scenario`]) into `out`: its
/// trajectory, `comparison.json`, the figures (two-link) and `report.json`, last.
pub fn what_if(
    rec: &Recorded,
    scenario: &Scenario,
    replayed: &ReplayReport,
    out: &Path,
    plots: bool,
) -> Result<()> {
    let _claimed = crate::output::RunDir::claim(
        out,
        nmpc_fs::Share::Private,
        &crate::output::holder("replay --scenario", "a what-if"),
    )?;
    let (fates, original_safe) = recorded_fates(rec)?;
    let late = fates.iter().filter(|f| **f != Fate::Applied).count();
    let ran = match scenario.tree {
        None => run_two_link(rec, scenario, &fates, out, plots)?,
        Some(_) => run_arm(rec, scenario, &fates, out, plots)?,
    };
    let mut report = RunReport::new(
        scenario,
        nmpc_core::report::RunMode::ReplayWhatIf,
        &ran.assessment,
        ran.wall_s,
    );
    if ran.unchecked > 0 {
        report.mark_unchecked_ticks(ran.unchecked);
    }
    let mut what_if = figures(&ran.assessment);
    what_if["safe_state_ticks"] = json!(ran.safe_ticks);
    what_if["diverged_at_tick"] = json!(ran.diverged_at);
    let comparison = json!({
        "held_fixed": "what became of each recorded command (applied, late, rejected, skipped tick), tick by tick, from the record's truths and commands",
        "recomputed": ran.recomputed,
        "commands_not_applied": late,
        "replay_first_difference": replayed.difference.as_ref().map(|d| json!({
            "tick": d.tick, "topic": d.topic, "field": d.field,
            "recorded": d.recorded, "replayed": d.replayed,
        })),
        "trajectory_first_difference_tick": ran.first_difference,
        "original_safe_state_ticks": original_safe,
        "original": ran.original.as_ref().map(figures),
        "what_if": what_if,
    });
    report.extra.insert("comparison".into(), comparison.clone());
    nmpc_fs::write_file(
        &out.join("comparison.json"),
        (serde_json::to_string_pretty(&comparison)? + "\n").as_bytes(),
    )
    .context("writing comparison.json")?;
    if plots {
        plot_scenario_run(out, scenario, ran.rows.rows(), "replay what-if", &[])?;
    }
    write_report(out, &report)?;
    nmpc_node::out!("{}", report.summary());
    match ran.first_difference {
        Some(k) => nmpc_node::outln!(
            "what-if: the trajectory first differs from the recorded one at tick {k} (t = {:.4} s); {late} command(s) of the record not applied",
            scenario.time_of(k as u64)
        ),
        None => nmpc_node::outln!("what-if: the trajectory equals the recorded one where both have rows"),
    }
    nmpc_node::outln!("output   {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::record::SegmentHeader;
    use std::path::PathBuf;

    /// A record of `name` over 0.5 s, as `open` would give it.
    fn recorded(name: &str) -> Recorded {
        let scenario = nmpc_urdf::loop_scenario::load(name, None)
            .unwrap()
            .with_duration(0.5)
            .unwrap();
        Recorded {
            path: PathBuf::from("run/record.nmpcrec"),
            header: SegmentHeader {
                abi_version: nmpc_msgs::ABI_VERSION,
                flags: 0,
                created_ns: 0,
                duration_s: scenario.duration_s(),
                run_id: "t".into(),
                scenario_source: scenario.source.clone(),
                scenario_toml: scenario.to_toml().unwrap(),
                faults_toml: String::new(),
            },
            plan: FaultPlan::empty(),
            scenario,
        }
    }

    /// The recorded scenario's file with `period_us` made `us`, in `dir`.
    fn with_period(rec: &Recorded, dir: &Path, us: &str) -> String {
        let text = rec.scenario.to_toml().unwrap();
        assert!(text.contains("period_us = 100.0"), "{text}");
        let path = dir.join(format!("period-{us}.toml"));
        std::fs::write(
            &path,
            text.replace("period_us = 100.0", &format!("period_us = {us}")),
        )
        .unwrap();
        path.to_str().unwrap().to_owned()
    }

    #[test]
    fn a_what_if_at_another_period_is_refused_naming_both() {
        let rec = recorded(nmpc_core::DEFAULT_SCENARIO);
        let dir = tempfile::tempdir().unwrap();
        let e = what_if_scenario(&with_period(&rec, dir.path(), "200.0"), &rec)
            .expect_err("a what-if at 200 us of a record at 100 us");
        let text = format!("{e:#}");
        assert!(
            text.contains("period_us = 200 us") && text.contains("period_us = 100 us"),
            "{text}"
        );
        assert!(
            text.contains("period-200.0.toml") && text.contains("record.nmpcrec"),
            "{text}"
        );
    }

    #[test]
    fn a_what_if_at_the_records_period_runs_over_the_records_duration() {
        let rec = recorded(nmpc_core::DEFAULT_SCENARIO);
        let dir = tempfile::tempdir().unwrap();
        let s = what_if_scenario(&with_period(&rec, dir.path(), "100.0"), &rec).unwrap();
        assert_eq!((s.h, s.ticks), (rec.scenario.h, rec.scenario.ticks));
    }

    #[test]
    fn an_arm_takes_an_arm_of_its_joints_and_refuses_the_two_link_arm_naming_both() {
        let arm = recorded("panda-tracking");
        let s = what_if_scenario("panda-point-to-point", &arm).unwrap();
        assert_eq!((s.joints(), s.ticks), (7, arm.scenario.ticks));
        let two = recorded(nmpc_core::DEFAULT_SCENARIO);
        for (name, rec, wants) in [
            (nmpc_core::DEFAULT_SCENARIO, &arm, ["2 joints", "7 joints"]),
            ("panda-tracking", &two, ["7 joints", "2 joints"]),
        ] {
            let e = what_if_scenario(name, rec).expect_err(name);
            let text = format!("{e:#}");
            assert!(text.starts_with(name), "{text}");
            assert!(
                wants.iter().all(|w| text.contains(w)) && text.contains("record.nmpcrec"),
                "{text}"
            );
        }
    }

    #[test]
    fn the_recorded_rows_give_the_first_difference_and_need_every_line() {
        let dir = tempfile::tempdir().unwrap();
        let s = recorded("panda-tracking").scenario;
        let mut rows: Vec<Row<MAX_JOINTS>> = (0..4).map(|k| Row::zeros(k as f64 * s.h)).collect();
        let mut csv = Trajectory::create(dir.path(), 7).unwrap();
        for r in &rows {
            csv.write_row(r).unwrap();
        }
        csv.finish().unwrap();
        let open = || RecordedRows::open(dir.path(), 7, s.assessor(s.bounds));
        rows[2].u[6] = 1e-12;
        let mut r = open();
        rows.iter().for_each(|row| r.compare(row));
        let (first, original) = r.finish();
        assert_eq!(first, Some(2));
        assert_eq!(original.map(|a| a.ticks), Some(4));
        // Fewer what-if rows (a diverged run): the recorded ones are all assessed.
        let mut r = open();
        r.compare(&rows[0]);
        assert_eq!(r.finish().1.map(|a| a.ticks), Some(4));
        // A line that is not a row of 7 joints: nothing is known.
        let path = dir.path().join(TRAJECTORY);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replacen("\n0.0", "\n0.0,1", 1)).unwrap();
        let mut r = open();
        rows.iter().for_each(|row| r.compare(row));
        let (first, original) = r.finish();
        assert!(first.is_none() && original.is_none());
    }
}
