//! `launch soak`: the loop for hours, with per-interval latency logs, per-process /proc
//! samples, and a report of verdicts (memory and fd growth, latency drift, misses).

use nmpc_msgs::TimingMode;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use nmpc_msgs::RunId;
use nmpc_soak::report::{IntervalRow, SoakReport};
use nmpc_soak::verdict::SoakTargets;
use tracing::{info, warn};

use crate::placement::available_cpus;
use crate::run::{launch_loop, LaunchSpec};
use crate::supervise::ChildInfo;
use crate::EXIT_USAGE;

/// `launch soak` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct SoakArgs {
    /// A built-in scenario name or a scenario TOML file (its reference keeps the arm moving:
    /// the sine is periodic; the duration is replaced by --duration).
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    pub scenario: String,
    /// How long: a number with a unit, e.g. 8h, 10m, 45s (a bare number is seconds).
    #[arg(long, default_value = "8h", value_parser = parse_duration)]
    pub duration: Duration,
    /// Length of one interval of the logs.
    #[arg(long, default_value = "10s", value_parser = parse_duration)]
    pub interval: Duration,
    /// A fault plan inside a soak: refused (the soak monitor keeps the per-tick records of
    /// its last 20 s only, for the faults ordered by hand with `launch inject`); run fault
    /// plans with `launch run --faults`.
    #[arg(long)]
    pub faults: Option<PathBuf>,
    /// Output directory (default: `runs/soak-<scenario>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run a CPU and memory stress beside the loop (stress-ng when installed, else built in).
    #[arg(long)]
    pub stress: bool,
    /// Real-time placement file (see `launch run --help`).
    #[arg(long)]
    pub rt_config: Option<PathBuf>,
    /// Run this design of `launch bench`'s matrix (see `launch run --help`).
    #[arg(long, conflicts_with_all = ["rt_config", "no_rt"])]
    pub design: Option<String>,
    /// No real-time setup at all.
    #[arg(long)]
    pub no_rt: bool,
    /// On a host with no measured placement, do not calibrate one first (see
    /// `launch run --help`): run the built-in default.
    #[arg(long)]
    pub no_calibrate: bool,
    /// Run id (names the iceoryx2 prefix); default: a unique one.
    #[arg(long)]
    pub run_id: Option<String>,
    /// The flight recorder: the last S seconds of messages, kept in memory (about 10 MB per
    /// second) and written out as `flight-NN-REASON.nmpcrec` when an interval breaks the
    /// bounds (the first 8 times) and at the end (0: none).
    #[arg(long, value_name = "S", default_value_t = 5.0, value_parser = nmpc_node::parse_flight_recorder_s)]
    pub flight_recorder_s: f64,
    /// Show the live view (`launch top`) in the foreground; the soak's interval lines and
    /// logs go to `<out>/launch.log`. `q` leaves the view, Ctrl-C stops the soak.
    #[arg(long)]
    pub tui: bool,
}

/// Parses `8h`, `10m`, `45s`, `250ms`, `1.5h` or a bare number of seconds.
pub fn parse_duration(text: &str) -> Result<Duration, String> {
    let t = text.trim();
    let split = t.find(|c: char| c.is_ascii_alphabetic()).unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let value: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{text}` is not a duration (try 8h, 10m, 45s)"))?;
    let scale = match unit.trim() {
        "" | "s" => 1.0,
        "ms" => 1e-3,
        "m" | "min" => 60.0,
        "h" => 3600.0,
        other => {
            return Err(format!(
                "`{text}`: unknown unit `{other}` (use ms, s, m or h)"
            ))
        }
    };
    let secs = value * scale;
    if !(secs.is_finite() && secs > 0.0) {
        return Err(format!("`{text}`: must be greater than 0"));
    }
    Ok(Duration::from_secs_f64(secs))
}

/// RSS and open fds per process name, sampled when an interval completed.
type ProcSamples = (BTreeMap<String, u64>, BTreeMap<String, u64>);

/// The run's per-interval lines, read as they appear, with /proc samples taken as each
/// interval completes.
struct Follower {
    intervals_path: PathBuf,
    offset: u64,
    partial: String,
    intervals: Vec<serde_json::Value>,
    proc_log: File,
    samples: BTreeMap<usize, ProcSamples>,
    started: Instant,
    total: Duration,
    last_progress: Instant,
    tty: bool,
    printed_intervals: usize,
}

impl Follower {
    fn new(dir: &Path, total: Duration) -> Result<Self> {
        let proc_path = dir.join("procstat.jsonl");
        let proc_log = File::create(&proc_path)
            .with_context(|| format!("creating {}", proc_path.display()))?;
        Ok(Self {
            intervals_path: dir.join("intervals.jsonl"),
            offset: 0,
            partial: String::new(),
            intervals: Vec::new(),
            proc_log,
            samples: BTreeMap::new(),
            started: Instant::now(),
            total,
            last_progress: Instant::now(),
            // SAFETY: isatty only inspects the descriptor.
            tty: unsafe { libc::isatty(2) } == 1,
            printed_intervals: 0,
        })
    }

    /// Reads the interval lines written since the last call; for each, samples /proc.
    fn poll(&mut self, children: &[ChildInfo]) {
        let new = self.read_new_lines();
        for line in new {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) else {
                warn!(
                    "unreadable line in {}: {line}",
                    self.intervals_path.display()
                );
                continue;
            };
            let index = v["index"].as_u64().unwrap_or(self.intervals.len() as u64) as usize;
            let (mut rss, mut fds) = (BTreeMap::new(), BTreeMap::new());
            let mut procs = serde_json::Map::new();
            for c in children.iter().filter(|c| c.running) {
                match nmpc_soak::procstat::sample(c.pid) {
                    // An exiting process (a zombie: RSS 0, no fds) says nothing of growth.
                    Ok(s) if s.is_zombie() => {}
                    Ok(s) => {
                        rss.insert(c.name.to_string(), s.rss_bytes);
                        fds.insert(c.name.to_string(), s.open_fds);
                        procs.insert(
                            c.name.into(),
                            serde_json::json!({
                                "pid": c.pid,
                                "rss_bytes": s.rss_bytes,
                                "open_fds": s.open_fds,
                                "cpu_s": s.cpu_total_s(),
                                "voluntary_ctxt_switches": s.voluntary_ctxt_switches,
                                "involuntary_ctxt_switches": s.involuntary_ctxt_switches,
                                "threads": s.threads,
                            }),
                        );
                    }
                    Err(e) => warn!("sampling {} ({}): {e}", c.name, c.pid),
                }
            }
            let rec = serde_json::json!({
                "index": index,
                "wall_s": self.started.elapsed().as_secs_f64(),
                "processes": procs,
            });
            let _ = writeln!(self.proc_log, "{rec}");
            let _ = self.proc_log.flush();
            self.samples.insert(index, (rss, fds));
            self.intervals.push(v);
        }
        if self.last_progress.elapsed() >= Duration::from_secs(1) {
            self.last_progress = Instant::now();
            self.progress();
        }
    }

    fn read_new_lines(&mut self) -> Vec<String> {
        let Ok(mut f) = File::open(&self.intervals_path) else {
            return Vec::new();
        };
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return Vec::new();
        }
        let mut r = BufReader::new(f);
        let mut out = Vec::new();
        let mut buf = String::new();
        while let Ok(n) = r.read_line(&mut buf) {
            if n == 0 {
                break;
            }
            self.offset += n as u64;
            if buf.ends_with('\n') {
                self.partial.push_str(buf.trim_end());
                out.push(std::mem::take(&mut self.partial));
            } else {
                self.partial.push_str(&buf);
            }
            buf.clear();
        }
        out
    }

    fn progress(&mut self) {
        let ticks: u64 = self
            .intervals
            .iter()
            .filter_map(|v| v["ticks"].as_u64())
            .sum();
        let misses: u64 = self
            .intervals
            .iter()
            .filter_map(|v| v["misses"].as_u64())
            .sum();
        let last = self.intervals.last();
        let p99 = last.and_then(|v| v["loop_latency_us"]["p99"].as_f64());
        let max = last.and_then(|v| v["loop_latency_us"]["max"].as_f64());
        let line = format!(
            "soak {:>8.0}/{:.0} s  ticks {ticks}  misses {misses}  last interval p99 {} us max {} us",
            self.started.elapsed().as_secs_f64(),
            self.total.as_secs_f64(),
            p99.map_or("-".into(), |x| format!("{x:.1}")),
            max.map_or("-".into(), |x| format!("{x:.1}")),
        );
        if self.tty {
            eprint!("\r{line}   ");
        } else if self.intervals.len() > self.printed_intervals {
            // Not a terminal (a log file): one line per completed interval.
            self.printed_intervals = self.intervals.len();
            eprintln!("{line}");
        }
    }
}

/// Runs the command.
pub fn run(args: &SoakArgs, choose: crate::placement::Chooser) -> ExitCode {
    match soak(args, choose) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_USAGE)
        }
    }
}

fn soak(args: &SoakArgs, choose: crate::placement::Chooser) -> Result<u8> {
    if let Some(f) = &args.faults {
        bail!(
            "--faults {}: fault plans do not run inside a soak (its monitor keeps the per-tick records of the last 20 s only, for faults ordered by hand with `launch inject`); run them with `launch run --faults`",
            f.display()
        );
    }
    let secs = args.duration.as_secs_f64();
    let scenario = nmpc_core::Scenario::load(&args.scenario)
        .and_then(|s| s.with_duration(secs))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    if args.interval > args.duration {
        bail!(
            "--interval {:?} is longer than --duration {:?}",
            args.interval,
            args.duration
        );
    }
    let (plan, source) = choose(
        args.no_rt,
        args.rt_config.as_deref(),
        args.design.as_deref(),
        !args.no_calibrate,
    )?;
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| Path::new("runs").join(format!("soak-{}", scenario.file.name)));
    nmpc_node::outputs::create_dir(&dir)?;
    info!("placement: {source}");
    crate::placement::write_used(&dir, &plan, &source)?;
    let run = match &args.run_id {
        Some(id) => RunId::new(id).with_context(|| format!("--run-id {id:?}"))?,
        None => RunId::unique("s").context("making a run id")?,
    };
    let spec = LaunchSpec {
        scenario: args.scenario.clone(),
        duration: Some(secs),
        mode: TimingMode::Realtime,
        plan,
        dir: dir.clone(),
        run,
        no_plots: true,
        monitor_extra: vec![
            "--soak-interval-s".into(),
            args.interval.as_secs_f64().to_string(),
            "--flight-recorder-s".into(),
            args.flight_recorder_s.to_string(),
        ],
        plant_extra: Vec::new(),
        faults: scenario
            .own_fault_plan()
            .map_err(|e| anyhow::anyhow!("{e}"))?,
        faults_file: None,
        kind: "soak",
        quiet_stdout: false,
    };
    let stress = if args.stress {
        Some(start_stress(args.duration)?)
    } else {
        None
    };
    info!(duration_s = secs, interval_s = args.interval.as_secs_f64(), out = %dir.display(), "soak starting");
    let mut follower = Follower::new(&dir, args.duration)?;
    // From here on a failure is the machine's or the run's (the loop, the files), not the
    // input's: exit 3, as `launch run` says for an I/O or infrastructure failure.
    let mut tui = match args.tui {
        true => Some(crate::tui::Tui::prepare(&spec.dir)?),
        false => None,
    };
    let outcome = launch_loop(&spec, &mut |children| {
        if let Some(t) = tui.as_mut() {
            t.start_once(&spec.run);
        }
        follower.poll(children)
    });
    if let Some(t) = tui {
        t.finish();
    }
    let outcome = match outcome {
        Ok(o) => o,
        Err(e) => return Ok(infrastructure_failure(&e)),
    };
    if follower.tty {
        eprintln!();
    }
    drop(stress);
    let report = match build_report(&dir, &scenario.file.name, &follower) {
        Ok(r) => r,
        Err(e) => return Ok(infrastructure_failure(&e)),
    };
    nmpc_node::out!("{}", report.to_markdown());
    nmpc_node::outln!("output   {}", dir.display());
    Ok(soak_code(outcome.code, report.verdicts.pass))
}

/// The soak's exit code from the run's (`launch run`'s codes) and the soak's verdicts: an I/O
/// failure (3) or ticks left unchecked (4) keep their code; else 0 when the run and every
/// verdict passed, 1 otherwise.
fn soak_code(run_code: u8, verdicts_pass: bool) -> u8 {
    use nmpc_node::{EXIT_FAILED, EXIT_IO, EXIT_OK, EXIT_UNCHECKED};
    match run_code {
        EXIT_IO | EXIT_UNCHECKED => run_code,
        EXIT_OK if verdicts_pass => EXIT_OK,
        _ => EXIT_FAILED,
    }
}

fn infrastructure_failure(e: &anyhow::Error) -> u8 {
    eprintln!("error: {e:#}");
    nmpc_node::EXIT_IO
}

/// The soak's background load: stress-ng when installed, else the built-in stress.
enum Stress {
    Builtin(#[allow(dead_code)] nmpc_soak::stress::StressHandle),
    External(std::process::Child),
}

impl Drop for Stress {
    fn drop(&mut self) {
        if let Stress::External(c) = self {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn start_stress(duration: Duration) -> Result<Stress> {
    let cpus = available_cpus();
    if let Some(prog) = nmpc_soak::stress::find_stress_ng() {
        let child = nmpc_soak::stress::stress_ng_command(
            &prog,
            cpus,
            duration + Duration::from_secs(5),
            10,
        )
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", prog.display()))?;
        info!(cpus, "background load: stress-ng");
        Ok(Stress::External(child))
    } else {
        let h = nmpc_soak::stress::start(&nmpc_soak::stress::StressConfig::default())
            .context("starting the built-in stress")?;
        info!(
            threads = h.threads(),
            "background load: built-in CPU and memory stress (stress-ng not installed)"
        );
        Ok(Stress::Builtin(h))
    }
}

/// Builds the soak report from the logs the run left (also after an interrupted run).
fn build_report(dir: &Path, title: &str, follower: &Follower) -> Result<SoakReport> {
    let hlog = dir.join("latency.hlog");
    let contents =
        nmpc_soak::hlog::read_hlog(&hlog).with_context(|| format!("reading {}", hlog.display()))?;
    // Per interval: its misses, and whether its ticks in the bounds window kept the bounds.
    let per_interval: BTreeMap<usize, (u64, Option<bool>)> = follower
        .intervals
        .iter()
        .filter_map(|v| {
            let checked = v["window_ticks"].as_u64().unwrap_or(0) > 0;
            Some((
                v["index"].as_u64()? as usize,
                (
                    v["misses"].as_u64().unwrap_or(0),
                    v["bounds_ok"].as_bool().filter(|_| checked),
                ),
            ))
        })
        .collect();
    let mut rows = Vec::new();
    for (i, iv) in contents.intervals.iter().enumerate() {
        let Some(h) = iv.histogram(nmpc_soak::hlog::LOOP_LATENCY) else {
            continue;
        };
        let (rss, fds) = follower.samples.get(&i).cloned().unwrap_or_default();
        let (missed, bounds_ok) = per_interval.get(&i).copied().unwrap_or((0, None));
        rows.push(
            IntervalRow::from_histogram(i, iv.start_s(), iv.length_s(), h, missed, rss, fds)
                .with_bounds(bounds_ok),
        );
    }
    let merged = contents.merged(nmpc_soak::hlog::LOOP_LATENCY);
    let report = SoakReport::build(title, rows, merged.as_ref(), &SoakTargets::default())
        .with_budget_us(100.0);
    report
        .write_all(dir)
        .with_context(|| format!("writing the soak report into {}", dir.display()))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::{parse_duration, soak_code};
    use std::time::Duration;

    #[test]
    fn exit_codes_keep_io_and_unchecked_apart_from_the_verdicts() {
        assert_eq!(soak_code(0, true), 0);
        assert_eq!(soak_code(0, false), 1);
        assert_eq!(soak_code(1, true), 1);
        assert_eq!(soak_code(3, true), 3);
        assert_eq!(soak_code(4, false), 4);
    }

    #[test]
    fn durations_parse_with_units() {
        assert_eq!(parse_duration("8h").unwrap(), Duration::from_secs(8 * 3600));
        assert_eq!(parse_duration("10m").unwrap(), Duration::from_secs(600));
        assert_eq!(parse_duration("45s").unwrap(), Duration::from_secs(45));
        assert_eq!(parse_duration("45").unwrap(), Duration::from_secs(45));
        assert_eq!(parse_duration("250ms").unwrap(), Duration::from_millis(250));
        assert_eq!(parse_duration("1.5h").unwrap(), Duration::from_secs(5400));
        for bad in ["", "h", "-3s", "0s", "10x", "abc"] {
            assert!(parse_duration(bad).is_err(), "{bad}");
        }
    }
}
