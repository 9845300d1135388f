//! `launch bench`: the characterization matrix. The realtime loop under each placement,
//! scheduling, dma-latency and wake strategy, with cyclictest beside it for the timer floor.

use nmpc_msgs::TimingMode;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use nmpc_msgs::RunId;
use serde::Serialize;
use tracing::{info, warn};

use crate::engine::{launch_loop, LaunchSpec};
use crate::placement::{available_cpus, designs, Design, Host, Measured, SavedPlacement};
use crate::soak::parse_duration;
use crate::targets::Floor;
use nmpc_node::EXIT_USAGE;

/// `launch bench` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Realtime per configuration, in all: split over the rounds.
    #[arg(long, default_value = "60s", value_parser = parse_duration)]
    pub duration: Duration,
    /// Rounds: every configuration, then cyclictest, runs once per round for
    /// `duration / rounds`, so that a change of the host's load over the bench falls on every
    /// configuration alike (their figures are the medians over the rounds).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub rounds: u32,
    /// The scenario each configuration runs: a built-in name or a scenario TOML file (the
    /// paper's two-link arm, or an arm scenario file, see `models/*.toml`).
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    pub scenario: String,
    /// The arm's URDF, instead of the one the arm scenario file names.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// Output directory (default: runs/bench).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only the configurations whose names contain one of these (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Run a CPU and memory stress beside every configuration.
    #[arg(long)]
    pub stress: bool,
    /// Do not save the best design as this host's placement for `launch run` (it is saved
    /// when every design of the matrix ran, without `--only` and without `--stress`).
    #[arg(long)]
    pub no_save: bool,
}

/// The percentiles a bench table gives, with their keys in `report.json`.
const PERCENTILES: [&str; 6] = ["p50", "p90", "p99", "p99_9", "p99_99", "max"];

/// The figures of one configuration over its rounds.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    /// Configuration name.
    pub name: String,
    /// What it sets.
    pub description: String,
    /// Exit codes of its runs, one per round.
    pub exit_codes: Vec<u8>,
    /// Ticks recorded, all rounds.
    pub ticks: u64,
    /// Loop latency percentiles, us: the median over the rounds of each (`max`: the largest).
    pub loop_latency_us: BTreeMap<String, f64>,
    /// Plant wake-up lateness percentiles, us, the same way.
    pub wake_lateness_us: BTreeMap<String, f64>,
    /// Deadline misses, all rounds.
    pub deadline_misses: u64,
    /// Of them, ticks skipped (the plant woke a period or more late).
    pub skipped: u64,
    /// Deadline misses per million ticks, all rounds.
    pub misses_per_million: f64,
    /// The share of the machine's CPU time the hypervisor took ("steal") over its runs, per
    /// million: time in which no stage of any CPU could run.
    pub steal_per_million: f64,
    /// CPU use per process, percent of one CPU over its runs.
    pub cpu_percent: BTreeMap<String, f64>,
    /// Where each round's outputs are.
    pub dirs: Vec<PathBuf>,
}

/// Runs the command.
pub fn run(args: &BenchArgs) -> ExitCode {
    crate::engine::install_signal_handlers();
    match bench(args) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_USAGE)
        }
    }
}

/// The figures of one realtime run of a design ([`run_design`]).
#[derive(Debug)]
pub struct DesignRun {
    /// The run's exit code (`launch run`'s codes).
    pub code: u8,
    /// Ticks recorded, deadline misses, and of them ticks skipped.
    pub ticks: u64,
    /// See [`DesignRun::ticks`].
    pub misses: u64,
    /// See [`DesignRun::ticks`].
    pub skipped: u64,
    /// Loop latency and plant wake lateness percentiles, us.
    pub loop_us: BTreeMap<String, f64>,
    /// See [`DesignRun::loop_us`].
    pub late_us: BTreeMap<String, f64>,
    /// CPU time per process, s.
    pub cpu_s: BTreeMap<String, f64>,
    /// Wall time, s.
    pub wall_s: f64,
    /// The time the hypervisor took from the machine's CPUs over the run, all CPUs, s
    /// (`nmpc_soak::procstat::steal_s`; 0 when /proc/stat cannot be read).
    pub steal_s: f64,
}

impl DesignRun {
    /// Deadline misses per million ticks.
    pub fn misses_per_million(&self) -> f64 {
        per_million(self.misses, self.ticks)
    }

    /// The share of the machine's CPU time the hypervisor took over the run, per million.
    pub fn steal_per_million(&self) -> f64 {
        crate::targets::steal_per_million(self.steal_s, self.wall_s)
    }
}

/// `n` of `of` per million (NaN when `of` is 0).
fn per_million(n: u64, of: u64) -> f64 {
    if of > 0 {
        n as f64 * 1e6 / of as f64
    } else {
        f64::NAN
    }
}

/// A scenario as the children take it: a name or file, and the `--urdf` given with it.
#[derive(Debug, Clone, Copy)]
pub struct ScenarioRef<'a> {
    /// A built-in scenario's name or a scenario file.
    pub name: &'a str,
    /// The arm's URDF instead of the one an arm scenario file names.
    pub urdf: Option<&'a Path>,
}

/// Runs `plan` once in realtime for `secs` of `scenario` into `dir` (the loop alone: no
/// record, no plots; the children's stdout to nowhere when `quiet`) and reads its figures
/// from the run's `report.json`.
pub fn run_design(
    plan: &crate::placement::RtPlan,
    scenario: ScenarioRef<'_>,
    secs: f64,
    dir: &Path,
    faults: &nmpc_core::faults::FaultPlan,
    kind: &'static str,
    quiet: bool,
) -> Result<DesignRun> {
    let holder = crate::output::holder(kind, "a design of the matrix");
    let _claimed = crate::output::RunDir::claim(dir, nmpc_fs::Share::Private, &holder)?;
    let spec = LaunchSpec {
        scenario: scenario.name.to_string(),
        urdf: scenario.urdf.map(Path::to_path_buf),
        duration: Some(secs),
        mode: TimingMode::Realtime,
        plan: plan.clone(),
        dir: dir.to_path_buf(),
        run: RunId::unique("b").context("making a run id")?,
        no_plots: true,
        // The loop alone: a 60 s record (600 MB) is not what a bench measures.
        monitor_extra: vec!["--no-record".into()],
        plant_extra: vec![],
        faults: faults.clone(),
        faults_file: None,
        kind,
        quiet_stdout: quiet,
        chaos: Vec::new(),
    };
    let mut cpu_s: BTreeMap<String, f64> = BTreeMap::new();
    let mut last_sample = std::time::Instant::now();
    let steal0 = nmpc_soak::procstat::steal_s().unwrap_or(0.0);
    let outcome = launch_loop(&spec, &mut |children| {
        if last_sample.elapsed() < Duration::from_millis(500) {
            return;
        }
        last_sample = std::time::Instant::now();
        for ch in children.iter().filter(|ch| ch.running) {
            if let Ok(s) = nmpc_soak::procstat::sample(ch.pid) {
                cpu_s.insert(ch.name.to_string(), s.cpu_total_s());
            }
        }
    })?;
    let steal_s = (nmpc_soak::procstat::steal_s().unwrap_or(steal0) - steal0).max(0.0);
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("report.json"))
            .with_context(|| format!("{}/report.json", dir.display()))?,
    )?;
    let t = &report["timing"];
    Ok(DesignRun {
        code: outcome.code,
        ticks: report["ticks_recorded"].as_u64().unwrap_or(0),
        misses: t["deadline_misses"].as_u64().unwrap_or(0),
        skipped: t["skipped"]["ticks"].as_u64().unwrap_or(0),
        loop_us: percentiles_of(&t["loop_latency_us"]),
        late_us: percentiles_of(&t["wake_lateness_us"]),
        cpu_s,
        wall_s: outcome.wall.as_secs_f64(),
        steal_s,
    })
}

fn percentiles_of(v: &serde_json::Value) -> BTreeMap<String, f64> {
    PERCENTILES
        .iter()
        .filter_map(|k| Some((k.to_string(), v[*k].as_f64()?)))
        .collect()
}

/// Per key the median over the rounds (`max`: the largest).
fn combine(rounds: &[BTreeMap<String, f64>]) -> BTreeMap<String, f64> {
    PERCENTILES
        .iter()
        .filter_map(|k| {
            let mut v: Vec<f64> = rounds.iter().filter_map(|r| r.get(*k).copied()).collect();
            if v.is_empty() {
                return None;
            }
            v.sort_by(f64::total_cmp);
            let x = if *k == "max" {
                v[v.len() - 1]
            } else {
                v[v.len() / 2]
            };
            Some((k.to_string(), x))
        })
        .collect()
}

impl BenchRow {
    /// A design's row from its runs: counts summed, percentiles the median over the runs
    /// (`max` the largest), CPU use and steal over their summed wall time.
    fn of_runs(name: &str, description: &str, runs: Vec<(DesignRun, PathBuf)>) -> Self {
        let sum = |f: fn(&DesignRun) -> u64| runs.iter().map(|(r, _)| f(r)).sum::<u64>();
        let (ticks, misses) = (sum(|r| r.ticks), sum(|r| r.misses));
        let wall_s: f64 = runs.iter().map(|(r, _)| r.wall_s).sum();
        let steal_s: f64 = runs.iter().map(|(r, _)| r.steal_s).sum();
        let mut cpu_s: BTreeMap<String, f64> = BTreeMap::new();
        for (r, _) in &runs {
            for (k, v) in &r.cpu_s {
                *cpu_s.entry(k.clone()).or_default() += v;
            }
        }
        let loops: Vec<_> = runs.iter().map(|(r, _)| r.loop_us.clone()).collect();
        let lates: Vec<_> = runs.iter().map(|(r, _)| r.late_us.clone()).collect();
        Self {
            name: name.to_string(),
            description: description.to_string(),
            exit_codes: runs.iter().map(|(r, _)| r.code).collect(),
            ticks,
            loop_latency_us: combine(&loops),
            wake_lateness_us: combine(&lates),
            deadline_misses: misses,
            skipped: sum(|r| r.skipped),
            misses_per_million: per_million(misses, ticks),
            steal_per_million: crate::targets::steal_per_million(steal_s, wall_s),
            cpu_percent: cpu_s
                .into_iter()
                .map(|(k, v)| (k, 100.0 * v / wall_s.max(1e-9)))
                .collect(),
            dirs: runs.into_iter().map(|(_, d)| d).collect(),
        }
    }
}

fn bench(args: &BenchArgs) -> Result<u8> {
    let per_round = args.duration / args.rounds;
    let secs = per_round.as_secs_f64();
    if secs < 1.0 {
        anyhow::bail!(
            "--duration {:?} over {} rounds leaves {secs:.2} s per run: at least 1 s",
            args.duration,
            args.rounds
        );
    }
    let scenario = nmpc_urdf::loop_scenario::load(&args.scenario, args.urdf.as_deref())
        .and_then(|s| Ok(s.with_duration(secs)?))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // The scenario's own fault plan, if it has one (each child reads it from the scenario).
    let faults = scenario
        .own_fault_plan()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let id = RunId::unique("b").context("making a run id")?;
    let holder = crate::output::holder("bench", id.as_str());
    let base = Path::new("runs").join("bench");
    let claimed = crate::output::claim_out(
        args.out.as_deref(),
        &base,
        id.as_str(),
        nmpc_fs::Share::Private,
        &holder,
    )?;
    let dir = claimed.path().to_path_buf();
    let configs: Vec<_> = designs(available_cpus())
        .into_iter()
        .filter(|c| args.only.is_empty() || args.only.iter().any(|o| c.name.contains(o.as_str())))
        .collect();
    if configs.is_empty() {
        anyhow::bail!("--only {:?} matches no configuration", args.only);
    }
    let cyclictest = nmpc_soak::cyclictest::find_cyclictest();
    if cyclictest.is_none() {
        warn!(
            "cyclictest is not installed (apt-get install rt-tests): no timer floor in the table"
        );
    }
    let _stress = if args.stress {
        Some(
            nmpc_soak::stress::start(&nmpc_soak::stress::StressConfig::default())
                .context("starting the stress")?,
        )
    } else {
        None
    };
    // Per design, its runs (one per round) and their output directories.
    let mut runs: Vec<Vec<(DesignRun, PathBuf)>> = configs.iter().map(|_| Vec::new()).collect();
    let mut floor_rounds: Vec<Floor> = Vec::new();
    for round in 0..args.rounds {
        for (c, done) in configs.iter().zip(runs.iter_mut()) {
            info!(config = %c.name, round = round + 1, rounds = args.rounds, seconds = secs, "bench configuration");
            let cdir = dir.join(c.name).join(format!("round-{}", round + 1));
            let r = run_design(
                &c.plan,
                ScenarioRef {
                    name: &args.scenario,
                    urdf: args.urdf.as_deref(),
                },
                secs,
                &cdir,
                &faults,
                "bench",
                false,
            )?;
            done.push((r, cdir));
            if let Some(sig) = crate::engine::stop_signal() {
                eprintln!(
                    "stopped by {} in round {}: the bench is incomplete; nothing is written or saved",
                    crate::faults::signal_name(sig),
                    round + 1
                );
                return Ok(nmpc_node::EXIT_UNCHECKED);
            }
        }
        if let Some(prog) = &cyclictest {
            if let Some(f) = crate::targets::cyclictest_floor(prog, per_round) {
                floor_rounds.push(f);
            }
        }
    }
    let rows: Vec<BenchRow> = configs
        .iter()
        .zip(runs)
        .map(|(c, r)| BenchRow::of_runs(c.name, &c.description, r))
        .collect();
    let floor = combine_floors(&floor_rounds);
    write_outputs(&dir, args, &rows, floor.as_ref())?;
    if let Some(b) = best(&rows) {
        save_best(args, &configs, b)?;
    }
    Ok(nmpc_node::EXIT_OK)
}

/// Saves the best design `b` as this host's placement for `launch run`, when the bench ran
/// the whole matrix without --stress and not --no-save; says what it did.
fn save_best(args: &BenchArgs, configs: &[Design], b: &BenchRow) -> Result<()> {
    let whole = args.only.is_empty() && !args.stress;
    match (whole, args.no_save, crate::placement::saved_placement_path()) {
        (true, false, Some(path)) => {
            let plan = configs
                .iter()
                .find(|c| c.name == b.name)
                .map(|c| c.plan.clone())
                .context("the best design is in the matrix")?;
            let saved = SavedPlacement {
                host: Host::this(),
                measured: Measured {
                    design: b.name.clone(),
                    unix_time_s: std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)
                        .map_or(0, |d| d.as_secs()),
                    duration_s: args.duration.as_secs_f64(),
                    misses_per_million: b.misses_per_million,
                    loop_p50_us: b.loop_latency_us.get("p50").copied().unwrap_or(f64::NAN),
                    loop_p99_us: b.loop_latency_us.get("p99").copied().unwrap_or(f64::NAN),
                    by: crate::placement::MeasuredBy::Bench,
                    candidates: Vec::new(),
                },
                plan,
            };
            saved.write(&path)?;
            nmpc_node::outln!(
                "saved    {} as this host's placement for `launch run`: {}",
                b.name,
                path.display()
            );
        }
        (true, false, None) => warn!("no home directory: the best design is not saved"),
        _ => nmpc_node::outln!(
            "not saved as this host's placement (only a whole matrix without --stress is; --no-save skips it)"
        ),
    }
    Ok(())
}

/// The medians over the rounds of cyclictest's floor (`max`: the largest), the counts summed.
fn combine_floors(rounds: &[Floor]) -> Option<Floor> {
    if rounds.is_empty() {
        return None;
    }
    let per: Vec<_> = rounds.iter().map(|f| f.percentiles_us.clone()).collect();
    Some(Floor {
        percentiles_us: combine(&per),
        samples: rounds.iter().map(|f| f.samples).sum(),
        late_by_a_period: rounds.iter().map(|f| f.late_by_a_period).sum(),
        spin: rounds
            .iter()
            .filter_map(|f| f.spin)
            .reduce(nmpc_rt::SpinLoss::merge),
    })
}

/// The best configuration: fewest misses per million, then the lowest p99.99.
pub fn best(rows: &[BenchRow]) -> Option<&BenchRow> {
    rows.iter().filter(|r| r.ticks > 0).min_by(|a, b| {
        let key = |r: &BenchRow| {
            (
                r.misses_per_million,
                r.loop_latency_us
                    .get("p99_99")
                    .copied()
                    .unwrap_or(f64::INFINITY),
            )
        };
        key(a)
            .partial_cmp(&key(b))
            .unwrap_or(std::cmp::Ordering::Equal)
    })
}

fn write_outputs(
    dir: &Path,
    args: &BenchArgs,
    rows: &[BenchRow],
    floor: Option<&Floor>,
) -> Result<()> {
    let host = Host::this();
    let md = bench_markdown(&host, args, rows, floor);
    nmpc_fs::write_file(&dir.join("bench.md"), md.as_bytes())
        .with_context(|| format!("writing {}/bench.md", dir.display()))?;
    let json = serde_json::json!({
        "host": host,
        "duration_s": args.duration.as_secs_f64(),
        "rounds": args.rounds,
        "configurations": rows,
        "cyclictest": floor,
        "best": best(rows).map(|b| &b.name),
    });
    nmpc_fs::write_file(
        &dir.join("bench.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )
    .with_context(|| format!("writing {}/bench.json", dir.display()))?;
    plot_bench(dir, rows, floor)?;
    nmpc_node::out!("{md}");
    nmpc_node::outln!("output   {}", dir.display());
    Ok(())
}

/// `bench.md`: the host, a row per design and the floor's, the designs, the best, and the
/// timing targets of the built-in default and the best.
fn bench_markdown(
    host: &Host,
    args: &BenchArgs,
    rows: &[BenchRow],
    floor: Option<&Floor>,
) -> String {
    let f = |m: &BTreeMap<String, f64>, k: &str| {
        m.get(k).map_or("-".to_string(), |v| format!("{v:.1}"))
    };
    let mut md = String::new();
    let _ = writeln!(
        md,
        "Host: {host}. Each configuration ran {:.0} s of realtime in {} rounds of {:.0} s, interleaved with cyclictest on CPU {} (percentiles: the median over the rounds; max: the largest).\n",
        args.duration.as_secs_f64(),
        args.rounds,
        (args.duration / args.rounds).as_secs_f64(),
        available_cpus().saturating_sub(1)
    );
    let _ = writeln!(md, "| configuration | loop p50 us | p99 us | p99.9 us | p99.99 us | max us | misses per million (skipped) | steal per million | wake lateness p50 / p99 / max us | CPU % (plant / observer / controller / monitor) |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let l = &r.loop_latency_us;
        let w = &r.wake_lateness_us;
        let cpu = ["plant", "observer", "controller", "monitor"]
            .iter()
            .map(|p| {
                r.cpu_percent
                    .get(*p)
                    .map_or("-".into(), |v| format!("{v:.0}"))
            })
            .collect::<Vec<_>>()
            .join(" / ");
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {:.0} ({:.0}) | {:.0} | {} / {} / {} | {} |",
            r.name,
            f(l, "p50"),
            f(l, "p99"),
            f(l, "p99_9"),
            f(l, "p99_99"),
            f(l, "max"),
            r.misses_per_million,
            r.skipped as f64 * 1e6 / r.ticks.max(1) as f64,
            r.steal_per_million,
            f(w, "p50"),
            f(w, "p99"),
            f(w, "max"),
            cpu
        );
    }
    if let Some(fl) = floor {
        let p = &fl.percentiles_us;
        let _ = writeln!(
            md,
            "| cyclictest (timer floor, wake-up latency) | {} | {} | {} | {} | {} | ({:.0} wake-ups a period late) | - | - | - |",
            f(p, "p50"),
            f(p, "p99"),
            f(p, "p99_9"),
            f(p, "p99_99"),
            f(p, "max"),
            fl.late_per_million()
        );
    }
    let _ = writeln!(md);
    for r in rows {
        let _ = writeln!(md, "- `{}`: {}", r.name, r.description);
    }
    if let Some(b) = best(rows) {
        let _ = writeln!(
            md,
            "\nBest: `{}` (fewest misses per million, then lowest p99.99).",
            b.name
        );
    }
    let _ = writeln!(
        md,
        "\nSteal per million: the share of the machine's CPU time that the hypervisor took over the configuration's runs (`/proc/stat`), time in which no process of this machine ran; a host that throttles its guest (a CPU quota of the VM) shows it."
    );
    // The targets, for the built-in default and for the design this bench found best (the
    // one `launch run` uses on this host once it is saved).
    let default = crate::placement::builtin_default(available_cpus()).name;
    let mut judged = vec![default];
    if let Some(b) = best(rows).filter(|b| b.name != default) {
        judged.push(b.name.as_str());
    }
    for name in judged {
        if let (Some(d), Some(fl)) = (rows.iter().find(|r| r.name == name), floor) {
            for line in targets(d, fl, name == default) {
                let _ = writeln!(md, "{line}");
            }
        }
    }
    md
}

/// `bench_latency.png`: each design's loop latency by percentile, and cyclictest's.
fn plot_bench(dir: &Path, rows: &[BenchRow], floor: Option<&Floor>) -> Result<()> {
    let pct = [
        ("p50", 50.0),
        ("p90", 90.0),
        ("p99", 99.0),
        ("p99_9", 99.9),
        ("p99_99", 99.99),
        ("max", 100.0),
    ];
    let mut series: Vec<nmpc_plot::LatencySeries> = rows
        .iter()
        .map(|r| nmpc_plot::LatencySeries {
            name: r.name.clone(),
            percentiles: pct
                .iter()
                .filter_map(|(k, p)| Some((*p, *r.loop_latency_us.get(*k)?)))
                .collect(),
        })
        .collect();
    if let Some(fl) = floor {
        series.push(nmpc_plot::LatencySeries {
            name: "cyclictest".into(),
            percentiles: pct
                .iter()
                .filter_map(|(k, p)| Some((*p, *fl.percentiles_us.get(*k)?)))
                .collect(),
        });
    }
    series.retain(|s| !s.percentiles.is_empty());
    if !series.is_empty() {
        nmpc_plot::plot_latency(
            &series,
            "loop latency per configuration",
            Some(100.0),
            &dir.join("bench_latency.png"),
        )
        .context("plotting bench_latency.png")?;
    }
    Ok(())
}

/// The timing targets ([`crate::targets`]) for design row `d` against the same bench's
/// cyclictest, a title and one line each with its verdict.
pub fn targets(d: &BenchRow, fl: &Floor, builtin: bool) -> Vec<String> {
    let get = |m: &BTreeMap<String, f64>, k: &str| m.get(k).copied().unwrap_or(f64::NAN);
    let figures = crate::targets::Figures {
        loop_p50_us: get(&d.loop_latency_us, "p50"),
        loop_p99_us: get(&d.loop_latency_us, "p99"),
        misses_per_million: d.misses_per_million,
        steal_per_million: d.steal_per_million,
        wake_lateness_max_us: get(&d.wake_lateness_us, "max"),
    };
    let mut lines = vec![format!(
        "\nTargets for {} `{}`:",
        if builtin {
            "the built-in default"
        } else {
            "this bench's best (this host's default once saved)"
        },
        d.name
    )];
    lines.extend(
        crate::targets::judge(&figures, fl)
            .into_iter()
            .map(|t| format!("- {}", t.text)),
    );
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(ticks: u64, misses: u64, p50: f64, max: f64, steal_s: f64) -> DesignRun {
        let pct = |p50: f64, max: f64| {
            BTreeMap::from([("p50".to_string(), p50), ("max".to_string(), max)])
        };
        DesignRun {
            code: 0,
            ticks,
            misses,
            skipped: misses / 2,
            loop_us: pct(p50, max),
            late_us: pct(p50 / 2.0, max / 2.0),
            cpu_s: BTreeMap::from([("plant".to_string(), 1.0)]),
            wall_s: 10.0,
            steal_s,
        }
    }

    #[test]
    fn a_row_sums_its_runs_counts_and_takes_the_median_and_the_largest_max() {
        let runs = vec![
            (run(100_000, 10, 30.0, 500.0, 0.0), PathBuf::from("a")),
            (run(100_000, 30, 50.0, 900.0, 0.2), PathBuf::from("b")),
            (run(100_000, 20, 40.0, 700.0, 0.1), PathBuf::from("c")),
        ];
        let r = BenchRow::of_runs("d", "what", runs);
        assert_eq!((r.ticks, r.deadline_misses, r.skipped), (300_000, 60, 30));
        assert_eq!(r.misses_per_million, 200.0);
        assert_eq!(r.loop_latency_us["p50"], 40.0);
        assert_eq!(r.loop_latency_us["max"], 900.0);
        assert_eq!(r.wake_lateness_us["max"], 450.0);
        // 0.3 s of steal in 30 s of wall time on this machine's CPUs.
        let cpus = available_cpus() as f64;
        assert!((r.steal_per_million - 1e6 * 0.3 / (30.0 * cpus)).abs() < 1e-6);
        assert!((r.cpu_percent["plant"] - 10.0).abs() < 1e-9);
        assert_eq!(r.dirs.len(), 3);
        assert_eq!(r.exit_codes, vec![0, 0, 0]);
    }
}
