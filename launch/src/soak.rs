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
use nmpc_soak::verdict::{Outcome, SoakTargets};
use tracing::{info, warn};

use crate::engine::{launch_loop, LaunchSpec};
use crate::placement::available_cpus;
use crate::supervise::ChildInfo;
use nmpc_node::EXIT_USAGE;

/// What `launch soak --help` ends with: the verdicts' outcomes and the exit codes.
const SOAK_AFTER_HELP: &str = "\
Verdicts (soak_report.md, soak_report.json): each is pass, FAIL or inconclusive, and its
explanation says why. RSS and fd growth count only the /proc samples taken while every
process was in its loop (the run's last interval, written once the loop had ended, and any
sample taken while a process was exiting are shown marked (s) and left out). p99_drift fails
only a rise: the lower end of a 90 % confidence interval on the Theil-Sen slope of the
intervals' p99 (the intervals' own spread, the host's noise; widened by Hamed and Rao's
factor when neighbouring intervals follow each other, as the host's spells make them) above
--p99-drift-max-pct; a fall never fails. A verdict the run is too short to tell (too few
intervals after the warm-up: at least 4 for p99_drift, 2 in-loop samples for a growth) is
inconclusive.

--chaos SEED: the faults of the seed's schedule (chaos-plan.toml) are ordered as hand faults,
each judged over its own window (0.5 s before it to 5 s after its end), whose ticks the
intervals' misses and bounds leave out; chaos_recovery fails a fault not recovered. A
respawned process is a new series of RSS and fds (its longest life is judged), and the
warm-up lasts until each respawned role was killed once: a survivor's fds change once when
a peer is first respawned (measured: +3 at the plant), not with every respawn.

Exit codes: 0 every verdict passed; 1 one failed (or the run failed: a run whose bounds
broke only within 0.5 s after a missed tick, which the bounds verdict passes, has not); 2
bad input; 3 an I/O
or infrastructure failure; 4 not completely checked: a verdict inconclusive (none failed),
or ticks left unchecked, or the soak stopped by SIGINT/SIGTERM.";

/// `launch soak` arguments.
#[derive(clap::Args, Debug, Clone)]
#[command(after_help = SOAK_AFTER_HELP)]
pub struct SoakArgs {
    /// A built-in scenario name or a scenario TOML file (its reference keeps the arm moving:
    /// the sine is periodic; the duration is replaced by --duration).
    #[arg(long, default_value = nmpc_core::DEFAULT_SCENARIO)]
    pub scenario: String,
    /// The arm's URDF, instead of the one the arm scenario file names.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// How long: a number with a unit, e.g. 8h, 10m, 45s (a bare number is seconds).
    #[arg(long, default_value = "8h", value_parser = parse_duration)]
    pub duration: Duration,
    /// Length of one interval of the logs.
    #[arg(long, default_value = "10s", value_parser = parse_duration)]
    pub interval: Duration,
    /// The p99 drift's target, %: a rise whose confidence interval's lower end is above it
    /// fails. `inf` judges no timing drift at all (a host whose timing is not under test,
    /// as in CI, where the soak's verdicts should judge leaks).
    #[arg(long, value_name = "PCT", default_value_t = SoakTargets::default().p99_drift_pct_max, value_parser = parse_drift_pct)]
    pub p99_drift_max_pct: f64,
    /// A fault plan inside a soak: refused (the soak monitor keeps the per-tick records of
    /// its last 20 s only, for the faults ordered by hand with `launch inject`); run fault
    /// plans with `launch run --faults`, or let --chaos order faults.
    #[arg(long)]
    pub faults: Option<PathBuf>,
    /// A chaos soak: every fault kind of the plans (kill, stop, delay, drop, corrupt of each
    /// process, the monitor's included), at random times drawn from SEED, each after the
    /// previous one's window; each is analysed over its own window, and the verdict
    /// `chaos_recovery` fails any that did not recover. The schedule is written to
    /// `<out>/chaos-plan.toml` (`launch simulate --faults` runs it).
    #[arg(long, value_name = "SEED")]
    pub chaos: Option<u64>,
    /// With --chaos: the plant's kill too, as the last fault (it ends the soak: the plant is
    /// never respawned).
    #[arg(long, requires = "chaos")]
    pub chaos_plant: bool,
    /// Output directory (default: `runs/soak-<scenario>/<run id>/`, with
    /// `runs/soak-<scenario>/latest` pointing at it; see `launch run --help`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Let the members of GROUP read the soak's outputs (see `launch run --help`).
    #[arg(long, value_name = "GROUP")]
    pub share_with: Option<String>,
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
    /// The flight recorder: the last S seconds of messages, kept in memory (about 16 MB per
    /// second) and written out as `flight-NN-REASON.nmpcrec` a fifth of S after an interval
    /// first breaks the bounds (the first 8 times: the break and the way back) and at the
    /// end (0: none).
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

/// `--p99-drift-max-pct`: a number >= 0, `inf` allowed.
fn parse_drift_pct(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(v) if v >= 0.0 => Ok(v),
        _ => Err(format!("`{text}` is not a percentage >= 0 (or inf)")),
    }
}

/// RSS and open fds per process name, sampled when an interval completed.
#[derive(Debug, Clone, Default)]
struct ProcSamples {
    rss: BTreeMap<String, u64>,
    fds: BTreeMap<String, u64>,
    /// The pid sampled (a respawned process is a new series).
    pids: BTreeMap<String, u32>,
    /// Why the samples were not taken with every process in its loop (`None`: they were):
    /// then they show the shutdown (a monitor opening its output files, processes gone), not
    /// the loop, and the verdicts leave them out.
    after_loop: Option<String>,
}

/// Why /proc samples taken now would not show every process in its loop, if so: interval
/// `index` is the run's last (`last_index`, written by the monitor once the loop had ended),
/// the soak is stopping, the run has ended (no processes: the lines read after it), or a
/// process is not running (exited, reaped, being restarted).
fn not_in_loop(index: usize, last_index: usize, children: &[ChildInfo]) -> Option<String> {
    if children.is_empty() {
        return Some(format!("interval {index} was read once the run had ended"));
    }
    if index >= last_index {
        return Some(format!(
            "interval {index} is the run's last, written once the loop had ended"
        ));
    }
    if let Some(sig) = crate::engine::stop_signal() {
        return Some(format!("the soak is stopping (signal {sig})"));
    }
    let gone: Vec<&str> = children
        .iter()
        .filter(|c| !c.running)
        .map(|c| c.name)
        .collect();
    (!gone.is_empty()).then(|| format!("not running: {}", gone.join(", ")))
}

/// The index of the last interval of a soak of `duration` in intervals of `interval`: the
/// monitor's grid, interval `i` covering `[i S, (i + 1) S)` of sample time.
fn last_interval(duration: Duration, interval: Duration) -> usize {
    let (d, s) = (duration.as_nanos(), interval.as_nanos().max(1));
    (d.div_ceil(s).max(1) - 1) as usize
}

/// The run's per-interval lines, read as they appear, with /proc samples taken as each
/// interval completes.
struct Follower {
    intervals_path: PathBuf,
    offset: u64,
    partial: String,
    intervals: Vec<serde_json::Value>,
    proc_log: File,
    samples: BTreeMap<usize, ProcSamples>,
    /// The run's last interval (see [`last_interval`]): its samples are the shutdown's.
    last_index: usize,
    started: Instant,
    total: Duration,
    last_progress: Instant,
    tty: bool,
    printed_intervals: usize,
}

impl Follower {
    fn new(dir: &Path, total: Duration, interval: Duration) -> Result<Self> {
        let proc_path = dir.join("procstat.jsonl");
        let proc_log = nmpc_fs::create_file(&proc_path)
            .with_context(|| format!("creating {}", proc_path.display()))?;
        Ok(Self {
            intervals_path: dir.join("intervals.jsonl"),
            offset: 0,
            partial: String::new(),
            intervals: Vec::new(),
            proc_log,
            samples: BTreeMap::new(),
            last_index: last_interval(total, interval),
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
            self.sample(index, children);
            self.intervals.push(v);
        }
        if self.last_progress.elapsed() >= Duration::from_secs(1) {
            self.last_progress = Instant::now();
            self.progress();
        }
    }

    /// Samples /proc for interval `index` into `samples` and `procstat.jsonl`, marked when a
    /// process was not in its loop.
    fn sample(&mut self, index: usize, children: &[ChildInfo]) {
        let mut after_loop = not_in_loop(index, self.last_index, children);
        let mut out = ProcSamples::default();
        let mut procs = serde_json::Map::new();
        for c in children.iter().filter(|c| c.running) {
            match nmpc_soak::procstat::sample(c.pid) {
                // An exiting process (a zombie: RSS 0, no fds) says nothing of growth, and
                // the others' samples are no longer the loop's.
                Ok(s) if s.is_zombie() => {
                    after_loop.get_or_insert_with(|| format!("{} is exiting", c.name));
                }
                Ok(s) => {
                    out.rss.insert(c.name.to_string(), s.rss_bytes);
                    out.fds.insert(c.name.to_string(), s.open_fds);
                    out.pids.insert(c.name.to_string(), c.pid);
                    procs.insert(
                        c.name.into(),
                        serde_json::json!({
                            "pid": c.pid,
                            "rss_bytes": s.rss_bytes,
                            "open_fds": s.open_fds,
                            "flight_dump_fds": s.flight_dump_fds,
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
            "in_loop": after_loop.is_none(),
            "not_in_loop": after_loop,
            "processes": procs,
        });
        let _ = writeln!(self.proc_log, "{rec}");
        let _ = self.proc_log.flush();
        out.after_loop = after_loop;
        self.samples.insert(index, out);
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
    crate::engine::install_signal_handlers();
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
    let scenario = nmpc_urdf::loop_scenario::load(&args.scenario, args.urdf.as_deref())
        .and_then(|s| Ok(s.with_duration(secs)?))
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
    if let Some(sig) = crate::engine::stop_signal() {
        crate::engine::stopped_before_start(sig);
        return Ok(nmpc_node::EXIT_UNCHECKED);
    }
    let run = match &args.run_id {
        Some(id) => RunId::new(id).with_context(|| format!("--run-id {id:?}"))?,
        None => RunId::unique("s").context("making a run id")?,
    };
    let base = Path::new("runs").join(format!("soak-{}", scenario.file.name));
    let share = crate::output::share_of(args.share_with.as_deref())?;
    let holder = crate::output::holder("soak", run.as_str());
    let claimed =
        match crate::output::claim_out(args.out.as_deref(), &base, run.as_str(), share, &holder) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("error: {e}");
                return Ok(e.exit_code());
            }
        };
    let dir = claimed.path().to_path_buf();
    info!("placement: {source}");
    crate::placement::write_used(&dir, &plan, &source)?;
    let chaos = match args.chaos {
        Some(seed) => Some(chaos_schedule(args, seed, &scenario, &dir)?),
        None => None,
    };
    let mut faults = scenario
        .own_fault_plan()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some((_, file)) = &chaos {
        faults.restart = file.restart;
    }
    let spec = LaunchSpec {
        scenario: args.scenario.clone(),
        urdf: args.urdf.clone(),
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
        faults,
        faults_file: None,
        kind: "soak",
        quiet_stdout: false,
        chaos: chaos
            .as_ref()
            .map_or_else(Vec::new, |(_, file)| file.fault.clone()),
    };
    let stress = if args.stress {
        Some(start_stress(args.duration)?)
    } else {
        None
    };
    info!(duration_s = secs, interval_s = args.interval.as_secs_f64(), out = %dir.display(), "soak starting");
    let mut follower = Follower::new(&dir, args.duration, args.interval)?;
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
    // The lines the monitor wrote as the run ended (its last interval's at least): their
    // misses and bounds are the loop's; their samples would be the shutdown's, none is taken.
    follower.poll(&[]);
    if follower.tty {
        eprintln!();
    }
    drop(stress);
    Ok(judge(args, &dir, &scenario, &follower, chaos, outcome.code))
}

/// The soak's verdicts over what the run left, its report and its exit code (the run's
/// `run_code` as the soak counts it, with the verdicts').
fn judge(
    args: &SoakArgs,
    dir: &Path,
    scenario: &nmpc_core::Scenario,
    follower: &Follower,
    chaos: Option<(u64, nmpc_core::faults::FaultPlanFile)>,
    outcome_code: u8,
) -> u8 {
    let mut targets = SoakTargets {
        p99_drift_pct_max: args.p99_drift_max_pct,
        ..SoakTargets::default()
    };
    if let Some((_, file)) = &chaos {
        // The series begin once every respawned role was killed once (see chaos::schedule).
        let settled = crate::chaos::settled_s(&file.fault, scenario.h);
        let intervals = (settled / args.interval.as_secs_f64()).ceil() as usize;
        targets.warmup_min_intervals = targets.warmup_min_intervals.max(intervals);
    }
    let chaos = chaos.map(|(seed, file)| (seed, file.fault, scenario.h));
    let run_report = run_report(dir);
    let report = match build_report(
        dir,
        &scenario.file.name,
        follower,
        &targets,
        chaos,
        run_report.as_ref(),
    ) {
        Ok(r) => r,
        Err(e) => return infrastructure_failure(&e),
    };
    nmpc_node::out!("{}", report.to_markdown());
    let run_status = run_report
        .as_ref()
        .and_then(|r| r.get("status")?.as_str().map(str::to_string));
    let run_code = run_code_for_soak(
        outcome_code,
        run_status.as_deref(),
        report.verdicts.get("bounds"),
    );
    if run_code != outcome_code {
        nmpc_node::outln!(
            "run      status {}: every break of the bounds came within {} s after a tick the loop missed (the bounds verdict above): the soak's to judge, not a failure",
            run_status.as_deref().unwrap_or("-"),
            nmpc_soak::verdict::MISS_SHADOW_S
        );
    }
    nmpc_node::outln!("output   {}", dir.display());
    soak_code(run_code, report.verdicts.outcome)
}

/// The run's `report.json`, read once for the chaos section and the run's status (`None`
/// when there is none to read: a monitor that died before writing it).
fn run_report(dir: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("report.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// The run's code as the soak counts it. The monitor judges the bounds on every row; the
/// soak judges them per interval, and a break within a missed tick's shadow (the plant held
/// its torque while the host held the loop off) is a timing hold, not the controller's: a
/// run that failed on its bounds alone (`bounds_violated`), every break of which the bounds
/// verdict passed that way, has passed. Any other failure (a divergence, a crash) stands.
fn run_code_for_soak(
    run_code: u8,
    run_status: Option<&str>,
    bounds: Option<&nmpc_soak::verdict::Verdict>,
) -> u8 {
    let bounds_held = bounds.is_some_and(|b| b.outcome == Outcome::Pass && b.value.is_some());
    let bounds_violated = nmpc_core::Status::BoundsViolated.name();
    if run_code == nmpc_node::EXIT_FAILED && run_status == Some(bounds_violated) && bounds_held {
        nmpc_node::EXIT_OK
    } else {
        run_code
    }
}

/// The soak's exit code from the run's (`launch run`'s codes) and the soak's verdicts: an I/O
/// failure (3) or ticks left unchecked (4) keep their code; else 0 when the run and every
/// verdict passed, 4 ("not completely checked") when none failed but one could not tell
/// (a run too short for it), 1 otherwise.
fn soak_code(run_code: u8, verdicts: Outcome) -> u8 {
    use nmpc_node::{EXIT_FAILED, EXIT_IO, EXIT_OK, EXIT_UNCHECKED};
    match (run_code, verdicts) {
        (EXIT_IO | EXIT_UNCHECKED, _) => run_code,
        (EXIT_OK, Outcome::Pass) => EXIT_OK,
        (EXIT_OK, Outcome::Inconclusive) => EXIT_UNCHECKED,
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

/// The chaos schedule of `seed` for the soak (the seed and its plan file), written to
/// `dir/chaos-plan.toml`; refused when the soak is too short for a single fault.
fn chaos_schedule(
    args: &SoakArgs,
    seed: u64,
    scenario: &nmpc_core::Scenario,
    dir: &Path,
) -> Result<(u64, nmpc_core::faults::FaultPlanFile)> {
    let cfg = crate::chaos::ChaosConfig {
        seed,
        duration_s: args.duration.as_secs_f64(),
        h: scenario.h,
        kill_plant: args.chaos_plant,
    };
    let faults = crate::chaos::schedule(&cfg);
    if faults.is_empty() {
        bail!(
            "--chaos {seed}: --duration {:?} leaves no room for a single fault and its window (at least {} s)",
            args.duration,
            crate::chaos::LEAD_IN_S + crate::chaos::PRE_S + crate::chaos::POST_S + 1.0
        );
    }
    let file = crate::chaos::plan_file(&cfg, &faults);
    let text = toml::to_string(&file).context("writing the chaos plan")?;
    let path = dir.join(CHAOS_PLAN);
    nmpc_fs::write_file(&path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    if faults.len() >= nmpc_core::faults::MAX_HAND_FAULTS {
        let last = faults.last().map_or(0.0, |f| f.start_s);
        warn!(
            "--chaos {seed}: the schedule stops at {} faults (the most hand faults a run takes): the soak's last {:.0} s run without chaos",
            faults.len(),
            args.duration.as_secs_f64() - last
        );
    }
    let kinds: std::collections::BTreeSet<&str> = faults.iter().map(|f| f.kind.name()).collect();
    info!(
        seed,
        faults = faults.len(),
        kinds = kinds.len(),
        plan = %path.display(),
        "chaos: the schedule"
    );
    Ok((seed, file))
}

/// The chaos schedule's file in the soak's folder.
pub const CHAOS_PLAN: &str = "chaos-plan.toml";

/// The chaos section: the schedule joined with the monitor's fault entries in report.json.
fn chaos_report(
    run_report: Option<&serde_json::Value>,
    (seed, faults, h): (u64, Vec<nmpc_core::faults::FaultConfig>, f64),
) -> nmpc_soak::chaos::ChaosReport {
    let scheduled: Vec<nmpc_soak::chaos::Scheduled> = faults
        .iter()
        .map(|f| nmpc_soak::chaos::Scheduled {
            start_s: f.start_s,
            kind: f.kind.name().to_string(),
            target: f.target.name().to_string(),
        })
        .collect();
    nmpc_soak::chaos::ChaosReport::build(seed, &scheduled, run_report.map(|r| &r["faults"]), h)
}

/// Builds the soak report from the logs the run left (also after an interrupted run), with
/// a chaos soak's faults.
fn build_report(
    dir: &Path,
    title: &str,
    follower: &Follower,
    targets: &SoakTargets,
    chaos: Option<(u64, Vec<nmpc_core::faults::FaultConfig>, f64)>,
    run_report: Option<&serde_json::Value>,
) -> Result<SoakReport> {
    let hlog = dir.join("latency.hlog");
    let contents =
        nmpc_soak::hlog::read_hlog(&hlog).with_context(|| format!("reading {}", hlog.display()))?;
    // Per interval: its misses, whether its ticks in the bounds window kept the bounds, and
    // whether every one that broke them was in a missed tick's shadow.
    let per_interval: BTreeMap<usize, (u64, Option<bool>, bool)> = follower
        .intervals
        .iter()
        .filter_map(|v| {
            let checked = v["window_ticks"].as_u64().unwrap_or(0) > 0;
            let broken = v["bounds_broken_ticks"].as_u64().unwrap_or(0);
            let after_miss = v["bounds_broken_after_miss_ticks"].as_u64().unwrap_or(0);
            Some((
                v["index"].as_u64()? as usize,
                (
                    v["misses"].as_u64().unwrap_or(0),
                    v["bounds_ok"].as_bool().filter(|_| checked),
                    broken > 0 && after_miss == broken,
                ),
            ))
        })
        .collect();
    let mut rows = Vec::new();
    for (i, iv) in contents.intervals.iter().enumerate() {
        let Some(h) = iv.histogram(nmpc_soak::hlog::LOOP_LATENCY) else {
            continue;
        };
        let s = follower.samples.get(&i).cloned().unwrap_or_default();
        let (missed, bounds_ok, after_miss_only) =
            per_interval.get(&i).copied().unwrap_or((0, None, false));
        rows.push(
            IntervalRow::from_histogram(i, iv.start_s(), iv.length_s(), h, missed, s.rss, s.fds)
                .with_bounds(bounds_ok, after_miss_only)
                .with_pids(s.pids)
                .with_sampled_after_loop(s.after_loop.is_some()),
        );
    }
    let merged = contents.merged(nmpc_soak::hlog::LOOP_LATENCY);
    let mut report = SoakReport::build(title, rows, merged.as_ref(), targets).with_budget_us(100.0);
    if let Some(c) = chaos {
        report = report.with_chaos(chaos_report(run_report, c));
    }
    report
        .write_all(dir)
        .with_context(|| format!("writing the soak report into {}", dir.display()))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::{
        last_interval, not_in_loop, parse_drift_pct, parse_duration, run_code_for_soak, soak_code,
    };
    use crate::supervise::ChildInfo;
    use nmpc_soak::verdict::Outcome;
    use std::time::Duration;

    #[test]
    fn a_run_failed_on_bounds_the_bounds_verdict_passed_is_the_soaks_to_judge() {
        let bounds = |outcome: Outcome, value: Option<f64>| nmpc_soak::verdict::Verdict {
            name: "bounds".into(),
            value,
            unit: "intervals".into(),
            target: Some(0.0),
            comparison: nmpc_soak::verdict::Comparison::AtMost,
            pass: outcome == Outcome::Pass,
            outcome,
            explanation: String::new(),
        };
        let held = bounds(Outcome::Pass, Some(0.0));
        assert_eq!(
            run_code_for_soak(1, Some("bounds_violated"), Some(&held)),
            0
        );
        // A divergence, or a failure of another kind, stands.
        assert_eq!(run_code_for_soak(1, Some("diverged"), Some(&held)), 1);
        assert_eq!(run_code_for_soak(1, Some("ok"), Some(&held)), 1);
        assert_eq!(run_code_for_soak(1, None, Some(&held)), 1);
        // A bounds verdict that failed, or could not tell (no interval checked), does not.
        let broke = bounds(Outcome::Fail, Some(2.0));
        assert_eq!(
            run_code_for_soak(1, Some("bounds_violated"), Some(&broke)),
            1
        );
        let none = bounds(Outcome::Pass, None);
        assert_eq!(
            run_code_for_soak(1, Some("bounds_violated"), Some(&none)),
            1
        );
        assert_eq!(run_code_for_soak(1, Some("bounds_violated"), None), 1);
        // Other codes pass through.
        assert_eq!(
            run_code_for_soak(3, Some("bounds_violated"), Some(&held)),
            3
        );
        assert_eq!(run_code_for_soak(0, Some("ok"), Some(&held)), 0);
    }

    #[test]
    fn exit_codes_keep_io_and_unchecked_apart_from_the_verdicts() {
        assert_eq!(soak_code(0, Outcome::Pass), 0);
        assert_eq!(soak_code(0, Outcome::Fail), 1);
        assert_eq!(soak_code(0, Outcome::Inconclusive), 4);
        assert_eq!(soak_code(1, Outcome::Pass), 1);
        assert_eq!(soak_code(1, Outcome::Inconclusive), 1);
        assert_eq!(soak_code(3, Outcome::Pass), 3);
        assert_eq!(soak_code(4, Outcome::Fail), 4);
    }

    #[test]
    fn the_last_interval_and_a_process_gone_are_not_in_the_loop() {
        let s = Duration::from_secs;
        assert_eq!(last_interval(s(30), s(5)), 5);
        assert_eq!(last_interval(s(6), s(2)), 2);
        assert_eq!(last_interval(s(7), s(2)), 3);
        assert_eq!(last_interval(s(1), s(1)), 0);
        let child = |name, running| ChildInfo {
            name,
            pid: 1,
            running,
        };
        assert!(not_in_loop(1, 5, &[]).unwrap().contains("ended"));
        let all = [child("plant", true), child("monitor", true)];
        assert_eq!(not_in_loop(4, 5, &all), None);
        assert!(not_in_loop(5, 5, &all).unwrap().contains("last"));
        let gone = [child("plant", false), child("monitor", true)];
        assert_eq!(
            not_in_loop(1, 5, &gone).as_deref(),
            Some("not running: plant")
        );
        assert_eq!(parse_drift_pct("inf"), Ok(f64::INFINITY));
        assert_eq!(parse_drift_pct("20"), Ok(20.0));
        assert!(parse_drift_pct("-1").is_err() && parse_drift_pct("x").is_err());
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
