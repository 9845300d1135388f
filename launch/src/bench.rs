//! `launch bench`: the characterization matrix. The realtime loop under each placement,
//! scheduling, dma-latency and wake strategy, with cyclictest beside it for the timer floor.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use nmpc_msgs::RunId;
use serde::Serialize;
use tracing::{info, warn};

use crate::placement::{available_cpus, designs, Host, Measured, SavedPlacement};
use crate::run::{launch_loop, LaunchSpec, RunMode};
use crate::soak::parse_duration;
use crate::EXIT_USAGE;

/// `launch bench` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Length of each configuration's run.
    #[arg(long, default_value = "30s", value_parser = parse_duration)]
    pub duration: Duration,
    /// The scenario each configuration runs.
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    pub scenario: String,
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

/// The figures of one configuration.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    /// Configuration name.
    pub name: String,
    /// What it sets.
    pub description: String,
    /// Exit code of the run.
    pub exit_code: u8,
    /// Ticks recorded.
    pub ticks: u64,
    /// Loop latency percentiles, us: p50, p99, p99.9, p99.99, max.
    pub loop_latency_us: BTreeMap<String, f64>,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Deadline misses per million ticks.
    pub misses_per_million: f64,
    /// CPU use per process, percent of one CPU over the run.
    pub cpu_percent: BTreeMap<String, f64>,
    /// Where the run's outputs are.
    pub dir: PathBuf,
}

/// Runs the command.
pub fn run(args: &BenchArgs) -> ExitCode {
    match bench(args) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_USAGE)
        }
    }
}

fn bench(args: &BenchArgs) -> Result<u8> {
    let secs = args.duration.as_secs_f64();
    let scenario = nmpc_core::Scenario::load(&args.scenario)
        .and_then(|s| s.with_duration(secs))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // The scenario's own fault plan, if it has one (each child reads it from the scenario).
    let faults =
        nmpc_core::faults::FaultPlan::of_scenario(&scenario).map_err(|e| anyhow::anyhow!("{e}"))?;
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| Path::new("runs").join("bench"));
    nmpc_node::outputs::create_dir(&dir)?;
    let configs: Vec<_> = designs(available_cpus())
        .into_iter()
        .filter(|c| args.only.is_empty() || args.only.iter().any(|o| c.name.contains(o.as_str())))
        .collect();
    if configs.is_empty() {
        anyhow::bail!("--only {:?} matches no configuration", args.only);
    }
    let _stress = if args.stress {
        Some(
            nmpc_soak::stress::start(&nmpc_soak::stress::StressConfig::default())
                .context("starting the stress")?,
        )
    } else {
        None
    };
    let mut rows = Vec::new();
    for c in &configs {
        info!(config = %c.name, seconds = secs, "bench configuration");
        let cdir = dir.join(c.name);
        nmpc_node::outputs::create_dir(&cdir)?;
        let spec = LaunchSpec {
            scenario: args.scenario.clone(),
            duration: Some(secs),
            mode: RunMode::Realtime,
            plan: c.plan.clone(),
            dir: cdir.clone(),
            run: RunId::unique("b").context("making a run id")?,
            no_plots: true,
            monitor_extra: vec![],
            plant_extra: vec![],
            faults: faults.clone(),
            faults_file: None,
        };
        let mut cpu: BTreeMap<String, f64> = BTreeMap::new();
        let mut last_sample = std::time::Instant::now();
        let outcome = launch_loop(&spec, &mut |children| {
            if last_sample.elapsed() < Duration::from_millis(500) {
                return;
            }
            last_sample = std::time::Instant::now();
            for ch in children.iter().filter(|ch| ch.running) {
                if let Ok(s) = nmpc_soak::procstat::sample(ch.pid) {
                    cpu.insert(ch.name.to_string(), s.cpu_total_s());
                }
            }
        })?;
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(cdir.join("report.json"))
                .with_context(|| format!("{}/report.json", cdir.display()))?,
        )?;
        let t = &report["timing"];
        let lat = &t["loop_latency_us"];
        let ticks = report["ticks_recorded"].as_u64().unwrap_or(0);
        let misses = t["deadline_misses"].as_u64().unwrap_or(0);
        let wall = outcome.wall.as_secs_f64();
        rows.push(BenchRow {
            name: c.name.to_string(),
            description: c.description.clone(),
            exit_code: outcome.code,
            ticks,
            loop_latency_us: ["p50", "p90", "p99", "p99_9", "p99_99", "max"]
                .iter()
                .filter_map(|k| Some((k.to_string(), lat[*k].as_f64()?)))
                .collect(),
            deadline_misses: misses,
            misses_per_million: if ticks > 0 {
                misses as f64 * 1e6 / ticks as f64
            } else {
                f64::NAN
            },
            cpu_percent: cpu
                .into_iter()
                .map(|(k, v)| (k, 100.0 * v / wall))
                .collect(),
            dir: cdir,
        });
    }
    let floor = cyclictest_floor(args.duration.min(Duration::from_secs(30)));
    write_outputs(&dir, &rows, floor.as_ref())?;
    if let Some(b) = best(&rows) {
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
                        duration_s: secs,
                        misses_per_million: b.misses_per_million,
                        loop_p50_us: b.loop_latency_us.get("p50").copied().unwrap_or(f64::NAN),
                        loop_p99_us: b.loop_latency_us.get("p99").copied().unwrap_or(f64::NAN),
                    },
                    plan,
                };
                saved.write(&path)?;
                println!(
                    "saved    {} as this host's placement for `launch run`: {}",
                    b.name,
                    path.display()
                );
            }
            (true, false, None) => warn!("no home directory: the best design is not saved"),
            _ => println!(
                "not saved as this host's placement (only a whole matrix without --stress is; --no-save skips it)"
            ),
        }
    }
    Ok(0)
}

/// cyclictest's percentiles on the loop's CPU, when it is installed.
fn cyclictest_floor(duration: Duration) -> Option<BTreeMap<String, f64>> {
    let Some(prog) = nmpc_soak::cyclictest::find_cyclictest() else {
        warn!(
            "cyclictest is not installed (apt-get install rt-tests): no timer floor in the table"
        );
        return None;
    };
    let mut cfg = nmpc_soak::cyclictest::CyclictestConfig::for_duration(duration);
    cfg.affinity = Some(available_cpus().saturating_sub(1));
    info!(
        seconds = duration.as_secs_f64(),
        "cyclictest for the timer floor"
    );
    match nmpc_soak::cyclictest::run_cyclictest(&prog, &cfg) {
        Ok(run) => {
            let p = &run.result.combined.percentiles;
            Some(BTreeMap::from([
                ("p50".to_string(), p.p50_us),
                ("p99".to_string(), p.p99_us),
                ("p99_9".to_string(), p.p999_us),
                ("p99_99".to_string(), p.p9999_us),
                ("max".to_string(), p.max_us),
            ]))
        }
        Err(e) => {
            warn!("cyclictest failed: {e}");
            None
        }
    }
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
    rows: &[BenchRow],
    floor: Option<&BTreeMap<String, f64>>,
) -> Result<()> {
    let f = |m: &BTreeMap<String, f64>, k: &str| {
        m.get(k).map_or("-".to_string(), |v| format!("{v:.1}"))
    };
    let mut md = String::new();
    let _ = writeln!(md, "| configuration | p50 us | p99 us | p99.9 us | p99.99 us | max us | misses per million | CPU % (plant / observer / controller / monitor) |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for r in rows {
        let l = &r.loop_latency_us;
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
            "| {} | {} | {} | {} | {} | {} | {:.0} | {} |",
            r.name,
            f(l, "p50"),
            f(l, "p99"),
            f(l, "p99_9"),
            f(l, "p99_99"),
            f(l, "max"),
            r.misses_per_million,
            cpu
        );
    }
    if let Some(fl) = floor {
        let _ = writeln!(
            md,
            "| cyclictest (timer floor, wake-up latency) | {} | {} | {} | {} | {} | - | - |",
            f(fl, "p50"),
            f(fl, "p99"),
            f(fl, "p99_9"),
            f(fl, "p99_99"),
            f(fl, "max")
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
    std::fs::write(dir.join("bench.md"), &md)
        .with_context(|| format!("writing {}/bench.md", dir.display()))?;
    let json = serde_json::json!({ "configurations": rows, "cyclictest_us": floor, "best": best(rows).map(|b| &b.name) });
    std::fs::write(dir.join("bench.json"), serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("writing {}/bench.json", dir.display()))?;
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
                .filter_map(|(k, p)| Some((*p, *fl.get(*k)?)))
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
    print!("{md}");
    println!("output   {}", dir.display());
    Ok(())
}
