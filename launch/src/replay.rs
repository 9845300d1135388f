//! `launch replay DIR`: re-executes a recorded run through the loop's tasks and compares
//! every output with the record (`nmpc_node::replay`); `--scenario FILE` asks "what if":
//! the recorded timing through a changed scenario.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use nmpc_core::assess::Assessor;
use nmpc_core::report::RunReport;
use nmpc_core::sim::{simulate_fates, Fate};
use nmpc_core::{Row, Scenario, JOINTS};
use nmpc_msgs::record::{Entry, RecordReader};
use nmpc_msgs::{HoldReason, PlantState, Truth};
use nmpc_node::outputs::{write_report, Trajectory};
use nmpc_node::replay::{self, Recorded, ReplayReport, TOPICS};
use nmpc_node::{EXIT_FAILED, EXIT_IO, EXIT_OK, EXIT_USAGE};
use nmpc_plot::{plot_scenario_run, PlotRows};
use serde_json::json;

/// `launch replay` arguments.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The run's directory (its `record.nmpcrec`), or a record file.
    pub dir: PathBuf,
    /// What if: the recorded run's timing through this scenario (a built-in name or a TOML
    /// file) instead of the recorded one. Writes a trajectory, a report, the figures and
    /// `comparison.json` into `--out`.
    #[arg(long, value_name = "NAME|FILE")]
    pub scenario: Option<String>,
    /// The what-if's output directory (default: `DIR/whatif`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Skip the what-if's PNG figures.
    #[arg(long)]
    pub no_plots: bool,
    /// Print the replay's result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Runs the command: exit 0 when the replay is identical (a what-if: when it ran), 1 when it
/// differs or could not replay the whole record, 2 for a record or scenario that does not
/// load (corrupted, another ABI version, missing), 3 when an output could not be written.
pub fn run(args: &ReplayArgs) -> ExitCode {
    let arm = args
        .scenario
        .as_deref()
        .map(|name| crate::output::two_link_only(name, "replay --scenario"));
    if let Some(Err(e)) = arm {
        eprintln!("error: {e}");
        return ExitCode::from(EXIT_USAGE);
    }
    let rec = match replay::open(&args.dir) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let scenario = match &args.scenario {
        None => rec.scenario.clone(),
        Some(name) => match what_if_scenario(name, &rec) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("error: {e:#}");
                return ExitCode::from(EXIT_USAGE);
            }
        },
    };
    let mb = std::fs::metadata(&rec.path).map_or(0, |m| m.len()) / 1_000_000;
    tracing::info!(
        "replaying {} ({mb} MB, {} ticks): the observer, the controller and the plant, one pass each",
        rec.path.display(),
        rec.scenario.ticks
    );
    let report = match replay::replay(&rec, &scenario) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    if args.json {
        nmpc_node::outln!("{}", as_json(&report));
    } else {
        print_report(&report, args.scenario.is_some());
    }
    if args.scenario.is_none() {
        return ExitCode::from(if report.identical() {
            EXIT_OK
        } else {
            EXIT_FAILED
        });
    }
    let out = args.out.clone().unwrap_or_else(|| args.dir.join("whatif"));
    match what_if(&rec, &scenario, &report, &out, !args.no_plots) {
        Ok(()) => ExitCode::from(EXIT_OK),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_IO)
        }
    }
}

/// The what-if's scenario `name`, over the record's duration. Refused when its period is not
/// the record's: a what-if replays the record's timing tick for tick (each tick's fate, its
/// wake-up and its latencies), which means nothing at another period.
fn what_if_scenario(name: &str, rec: &Recorded) -> Result<Scenario> {
    let s = Scenario::load(name)?;
    let (theirs, ours) = (s.h * 1e6, rec.scenario.h * 1e6);
    if (theirs - ours).abs() > ours * 1e-9 {
        anyhow::bail!(
            "{}: period_us = {theirs} us, but the record {} was made at period_us = {ours} us: a what-if replays the record's timing tick for tick, so its scenario must have the record's period",
            s.source,
            rec.path.display()
        );
    }
    Ok(s.with_duration(rec.scenario.duration_s())?)
}

fn as_json(r: &ReplayReport) -> serde_json::Value {
    let per_topic = |v: &[u64; 4]| {
        TOPICS
            .iter()
            .zip(v)
            .map(|(t, n)| (t.to_string(), json!(n)))
            .collect::<serde_json::Map<_, _>>()
    };
    json!({
        "identical": r.identical(),
        "ticks": r.ticks,
        "restarts": r.restarts,
        "restarted_tasks": r.incarnations,
        "compared": per_topic(&r.compared),
        "not_in_record": per_topic(&r.unverified),
        "segments": r.segments,
        "segments_cut_short": r.cut_short,
        "first_difference": r.difference.as_ref().map(|d| json!({
            "tick": d.tick, "topic": d.topic, "field": d.field,
            "recorded": d.recorded, "replayed": d.replayed,
        })),
        "incomplete": r.incomplete,
    })
}

fn print_report(r: &ReplayReport, what_if: bool) {
    if r.identical() {
        nmpc_node::outln!(
            "replay identical: {} ticks, {} restarts",
            r.ticks,
            r.restarts
        );
    }
    if let Some(d) = &r.difference {
        nmpc_node::outln!(
            "replay {}differs at tick {}: {}.{} recorded {}, replayed {}",
            if what_if {
                "with the changed scenario "
            } else {
                ""
            },
            d.tick,
            d.topic,
            d.field,
            d.recorded,
            d.replayed
        );
    }
    for why in &r.incomplete {
        nmpc_node::outln!("replay incomplete: {why}");
    }
    let list = |v: &[u64; 4]| {
        TOPICS
            .iter()
            .zip(v)
            .map(|(t, n)| format!("{t} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    nmpc_node::outln!("compared      {}", list(&r.compared));
    if r.unverified.iter().any(|&n| n > 0) {
        nmpc_node::outln!(
            "not in record {} (made by the replay, lost by the monitor)",
            list(&r.unverified)
        );
    }
    nmpc_node::outln!(
        "record        {} segment(s), {} cut short (a killed monitor); {} restarted task(s) replayed",
        r.segments,
        r.cut_short,
        r.incarnations
    );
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
    for e in RecordReader::new(std::io::BufReader::new(f)) {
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

/// The recorded run's rows (from its trajectory.csv), for the comparison.
fn recorded_rows(dir: &Path) -> Option<Vec<Row<JOINTS>>> {
    let text = std::fs::read_to_string(dir.join(nmpc_node::outputs::TRAJECTORY)).ok()?;
    text.lines()
        .skip(1)
        .map(nmpc_core::parse_row::<JOINTS>)
        .collect()
}

fn what_if(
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
    let mut csv = Trajectory::create(out, JOINTS)?;
    let mut assessor = Assessor::<JOINTS>::new(scenario.bounds);
    let mut rows = PlotRows::new(scenario.ticks, plots);
    let mut kept: Vec<Row<JOINTS>> = Vec::new();
    let mut k = 0u64;
    let mut io_error = None;
    let started = std::time::Instant::now();
    let outcome = simulate_fates(
        scenario,
        |k| fates.get(k as usize).copied().unwrap_or(Fate::Applied),
        |row| {
            assessor.push(row);
            rows.push(k, row);
            kept.push(*row);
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
    let assessment = assessor.finish();
    let mut report = RunReport::new(
        scenario,
        "replay-what-if",
        &assessment,
        started.elapsed().as_secs_f64(),
    );
    // The recorded run, judged by its own scenario's bounds over the same rows.
    let dir = rec.path.parent().unwrap_or(Path::new("."));
    let original = recorded_rows(dir);
    let first_row_difference = original.as_ref().and_then(|o| {
        o.iter().zip(&kept).position(|(a, b)| {
            a.q.iter()
                .zip(b.q.iter())
                .any(|(x, y)| x.to_bits() != y.to_bits())
                || a.u
                    .iter()
                    .zip(b.u.iter())
                    .any(|(x, y)| x.to_bits() != y.to_bits())
        })
    });
    let original_assessment = original.as_ref().map(|rows| {
        let mut a = Assessor::<JOINTS>::new(rec.scenario.bounds);
        for r in rows {
            a.push(r);
        }
        a.finish()
    });
    let comparison = json!({
        "held_fixed": "what became of each recorded command (applied, late, rejected, skipped tick), tick by tick, from the record's truths and commands",
        "recomputed": "the plant, the observer and the controller of the changed scenario, every tick (nmpc_core::simulate_fates): restarts and the processes' own faults are not re-applied",
        "commands_not_applied": late,
        "replay_first_difference": replayed.difference.as_ref().map(|d| json!({
            "tick": d.tick, "topic": d.topic, "field": d.field,
            "recorded": d.recorded, "replayed": d.replayed,
        })),
        "trajectory_first_difference_tick": first_row_difference,
        "original_safe_state_ticks": original_safe,
        "original": original_assessment.as_ref().map(|a| json!({
            "status": a.status.name(),
            "tracking_error_max_rad": a.tracking_max_rad,
            "tracking_error_rms_rad": a.tracking_rms_rad,
            "observer_angle_error_max_rad": a.observer_angle_max_rad,
            "violating_ticks": a.violation_ticks.tracking + a.violation_ticks.observer_angle + a.violation_ticks.observer_velocity,
        })),
        "what_if": {
            "status": assessment.status.name(),
            "tracking_error_max_rad": assessment.tracking_max_rad,
            "tracking_error_rms_rad": assessment.tracking_rms_rad,
            "observer_angle_error_max_rad": assessment.observer_angle_max_rad,
            "violating_ticks": assessment.violation_ticks.tracking + assessment.violation_ticks.observer_angle + assessment.violation_ticks.observer_velocity,
            "safe_state_ticks": outcome.safe_ticks,
            "diverged_at_tick": outcome.diverged_at,
        },
    });
    report.extra.insert("comparison".into(), comparison.clone());
    nmpc_fs::write_file(
        &out.join("comparison.json"),
        (serde_json::to_string_pretty(&comparison)? + "\n").as_bytes(),
    )
    .context("writing comparison.json")?;
    if plots {
        plot_scenario_run(out, scenario, rows.rows(), "replay what-if", &[])?;
    }
    write_report(out, &report)?;
    nmpc_node::out!("{}", report.summary());
    match first_row_difference {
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
    use nmpc_core::faults::FaultPlan;
    use nmpc_msgs::record::SegmentHeader;

    /// A record of the default scenario (100 us) over 0.5 s, as `open` would give it.
    fn recorded() -> Recorded {
        let scenario = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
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
        let rec = recorded();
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
        let rec = recorded();
        let dir = tempfile::tempdir().unwrap();
        let s = what_if_scenario(&with_period(&rec, dir.path(), "100.0"), &rec).unwrap();
        assert_eq!((s.h, s.ticks), (rec.scenario.h, rec.scenario.ticks));
    }
}
