//! `launch replay DIR`: re-executes a recorded run through the loop's tasks and compares
//! every output with the record (`nmpc_node::replay`); `--scenario FILE` asks "what if":
//! the recorded timing through a changed scenario of the record's arm ([`crate::whatif`]).

use std::path::PathBuf;
use std::process::ExitCode;

use nmpc_node::replay::{self, ReplayReport, TOPICS};
use nmpc_node::{EXIT_FAILED, EXIT_IO, EXIT_OK, EXIT_USAGE};
use serde_json::json;

/// `launch replay` arguments.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The run's directory (its `record.nmpcrec`), or a record file.
    pub dir: PathBuf,
    /// What if: the recorded run's timing through this scenario (a built-in name or a TOML
    /// file; of the record's arm: a two-link scenario for a two-link record, an arm scenario
    /// of as many joints for an arm's, at the record's period) instead of the recorded one.
    /// Writes a trajectory, a report, the figures (two-link) and `comparison.json` into
    /// `--out`.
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
    let rec = match replay::open(&args.dir) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_USAGE);
        }
    };
    let scenario = match &args.scenario {
        None => rec.scenario.clone(),
        Some(name) => match crate::whatif::what_if_scenario(name, &rec) {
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
    match crate::whatif::what_if(&rec, &scenario, &report, &out, !args.no_plots) {
        Ok(()) => ExitCode::from(EXIT_OK),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_IO)
        }
    }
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
