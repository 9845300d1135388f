//! Where and how the loop's processes run: their CPU, scheduling and wake-up ([`RtPlan`],
//! the TOML of `launch run --rt-config FILE`), the designs `launch bench` measures side by
//! side ([`designs`]), and the placement `launch run` uses by default: the best design that
//! `launch bench` measured on this host ([`SavedPlacement`], written by `launch bench`), or,
//! when this host was never measured, the built-in default ([`DEFAULT_DESIGN`]).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use nmpc_node::pacing::{Wake, MAX_SPIN_US, MAX_YIELDING_SPIN_US};
use serde::{Deserialize, Serialize};

/// Placement, scheduling and wake-up of one process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ProcessRt {
    /// SCHED_FIFO priority (1-99); none keeps normal scheduling.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub priority: Option<i32>,
    /// CPU to pin to; none leaves the affinity alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu: Option<usize>,
    /// How the process waits for its input: `event` or `clock` (`nmpc_node::pacing`).
    #[serde(default)]
    pub wake: Wake,
    /// `clock`, observer and controller: wake this long before the input is due, us.
    #[serde(default)]
    pub release_lead_us: u64,
    /// `clock`, plant: look for command k first this long after publishing measurement k, us.
    #[serde(default)]
    pub command_release_us: u64,
    /// Poll for the input this long before blocking on its event, us (at most 50).
    #[serde(default)]
    pub spin_us: u64,
    /// Plant, under SCHED_FIFO: wait for the command at this priority, below the observer's
    /// and the controller's on its CPU, handing the CPU to them (none: at its own priority).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wait_priority: Option<i32>,
    /// Yield the CPU between two looks of the spin: for a stage that shares its CPU with
    /// another one of the loop (under SCHED_FIFO a yield reaches only processes of the same
    /// priority).
    #[serde(default)]
    pub spin_yields: bool,
}

impl ProcessRt {
    /// The process's wake-up arguments.
    pub fn wake_args(&self) -> Vec<String> {
        let mut a = vec!["--wake".to_string(), self.wake.name().to_string()];
        if self.spin_us > 0 {
            a.extend(["--spin-us".into(), self.spin_us.to_string()]);
        }
        if self.release_lead_us > 0 {
            a.extend(["--release-lead-us".into(), self.release_lead_us.to_string()]);
        }
        if self.spin_yields {
            a.push("--spin-yields".into());
        }
        a
    }
}

/// The real-time setup of a run.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RtPlan {
    /// The plant.
    #[serde(default)]
    pub plant: ProcessRt,
    /// The observer.
    #[serde(default)]
    pub observer: ProcessRt,
    /// The controller.
    #[serde(default)]
    pub controller: ProcessRt,
    /// The monitor.
    #[serde(default)]
    pub monitor: ProcessRt,
    /// mlockall in every process.
    #[serde(default)]
    pub mlock: bool,
    /// Hold /dev/cpu_dma_latency at 0 for the run.
    #[serde(default)]
    pub dma_latency: bool,
    /// Timer slack of normally scheduled loop processes, ns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timer_slack_ns: Option<u64>,
    /// How long after publishing measurement k the plant waits for command k, us (the loop's
    /// latency budget: the period).
    #[serde(default = "default_budget")]
    pub budget_us: u64,
    /// The nice value the launcher runs the run's processes at (they inherit it from the
    /// launcher, respawns included; SCHED_FIFO stages ignore it): the monitor, and every
    /// process while it starts, then outweigh an ordinary load of the machine (at -20 a
    /// busy nice-0 process gets about 1 % of a CPU the monitor needs), so that the monitor
    /// keeps up and a respawn comes up in milliseconds under load.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nice: Option<i32>,
}

/// How long a lockstep stage polls (yielding the CPU between looks) before it blocks, us.
pub const LOCKSTEP_SPIN_US: u64 = MAX_YIELDING_SPIN_US;

fn default_budget() -> u64 {
    100
}

impl RtPlan {
    /// Nothing real-time: the system's defaults.
    pub fn none() -> Self {
        Self {
            plant: ProcessRt::default(),
            observer: ProcessRt::default(),
            controller: ProcessRt::default(),
            monitor: ProcessRt::default(),
            mlock: false,
            dma_latency: false,
            timer_slack_ns: None,
            budget_us: default_budget(),
            nice: None,
        }
    }

    /// Reads a placement file (a regular file: a FIFO or a device is refused unread).
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = nmpc_fs::read_regular(path, nmpc_core::input::MAX_INPUT_FILE_BYTES)?;
        let text = String::from_utf8(bytes)
            .map_err(|_| anyhow::anyhow!("{}: not UTF-8 text", path.display()))?;
        let plan: Self = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        plan.validate(path)?;
        Ok(plan)
    }

    /// The placement of a lockstep run made from this one (its memory locking and dma latency
    /// setting): lockstep has no deadline to keep, only every hop to wait for, as fast as the
    /// machine allows, so it has its own layout. Normal scheduling (a lockstep loop never waits
    /// for a clock: under SCHED_FIFO it would keep its CPUs busy until RT throttling cuts in),
    /// and every stage polls for its input, yielding its CPU between two looks, for up to
    /// [`LOCKSTEP_SPIN_US`] before it blocks on the event: the input comes within it, and a
    /// look costs a system call but no wake-up, so that no hop waits for a wake-up (which
    /// once late would make every later spin expire before its input). With two CPUs or more,
    /// the plant on the last CPU, the observer and the controller on CPU 0.
    pub fn for_lockstep(&self, cpus: usize) -> Self {
        let on = |cpu: usize| ProcessRt {
            cpu: Some(cpu),
            spin_us: LOCKSTEP_SPIN_US,
            spin_yields: true,
            ..ProcessRt::default()
        };
        let last = cpus.saturating_sub(1);
        Self {
            plant: on(last),
            observer: on(0),
            controller: on(0),
            monitor: ProcessRt {
                priority: None,
                ..self.monitor
            },
            ..self.clone()
        }
    }

    /// Checks every value against this machine, naming the file, the key and the value.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let cpus = available_cpus();
        for (name, p) in self.processes() {
            let max_spin = if p.spin_yields && p.priority.is_none() {
                MAX_YIELDING_SPIN_US
            } else {
                MAX_SPIN_US
            };
            if p.spin_us > max_spin {
                bail!(
                    "{}: `{name}.spin_us` = {}: at most {max_spin} (a spin longer than half a period keeps a FIFO CPU busy towards RT throttling; only a yielding spin under normal scheduling may last up to {MAX_YIELDING_SPIN_US})",
                    path.display(),
                    p.spin_us
                );
            }
            if p.release_lead_us > 50 {
                bail!(
                    "{}: `{name}.release_lead_us` = {}: at most 50",
                    path.display(),
                    p.release_lead_us
                );
            }
            if p.command_release_us > self.budget_us {
                bail!(
                    "{}: `{name}.command_release_us` = {}: beyond `budget_us` = {} (the command could never be in time)",
                    path.display(),
                    p.command_release_us,
                    self.budget_us
                );
            }
            if name == "monitor"
                && (p.wake != Wake::Event || p.spin_us > 0 || p.release_lead_us > 0)
            {
                bail!(
                    "{}: `monitor.wake`/`spin_us`/`release_lead_us`: the monitor is not in the loop (it polls every millisecond); only `priority` and `cpu` apply",
                    path.display()
                );
            }
            if name != "plant" && p.command_release_us > 0 {
                bail!(
                    "{}: `{name}.command_release_us` = {}: only the plant waits for a command",
                    path.display(),
                    p.command_release_us
                );
            }
            if let Some(w) = p.wait_priority {
                if name != "plant" {
                    bail!(
                        "{}: `{name}.wait_priority` = {w}: only the plant waits for a command",
                        path.display()
                    );
                }
                match p.priority {
                    Some(run) if (1..run).contains(&w) => {}
                    Some(run) => bail!(
                        "{}: `plant.wait_priority` = {w}: must be 1 to {} (below `plant.priority` = {run})",
                        path.display(),
                        run - 1
                    ),
                    None => bail!(
                        "{}: `plant.wait_priority` = {w}: needs `plant.priority` (a SCHED_FIFO plant)",
                        path.display()
                    ),
                }
                for (follower, f) in [("observer", self.observer), ("controller", self.controller)]
                {
                    if let (Some(fp), true) = (f.priority, f.cpu == p.cpu) {
                        if w >= fp {
                            bail!(
                                "{}: `plant.wait_priority` = {w}: not below `{follower}.priority` = {fp} on the plant's CPU (the plant's poll would keep the {follower} from running)",
                                path.display()
                            );
                        }
                    }
                }
            }
            if let Some(prio) = p.priority {
                if !(1..=99).contains(&prio) {
                    bail!(
                        "{}: `{name}.priority` = {prio}: must be 1 to 99",
                        path.display()
                    );
                }
            }
            if let Some(cpu) = p.cpu {
                if cpu >= cpus {
                    bail!(
                        "{}: `{name}.cpu` = {cpu}: this machine has CPUs 0 to {}",
                        path.display(),
                        cpus - 1
                    );
                }
            }
        }
        if self.budget_us == 0 {
            bail!(
                "{}: `budget_us` = 0: must be greater than 0",
                path.display()
            );
        }
        if let Some(n) = self.nice {
            if !(nmpc_rt::NICE_MIN..=19).contains(&n) {
                bail!("{}: `nice` = {n}: must be -20 to 19", path.display());
            }
        }
        Ok(())
    }

    /// The loop's CPUs: those its three stages are pinned to, every CPU when one is not
    /// pinned.
    pub fn loop_cpus(&self) -> Vec<u32> {
        let pinned: Option<Vec<u32>> = [&self.plant, &self.observer, &self.controller]
            .iter()
            .map(|p| p.cpu.map(|c| c as u32))
            .collect();
        let mut cpus = pinned.unwrap_or_else(|| (0..available_cpus() as u32).collect::<Vec<_>>());
        cpus.sort_unstable();
        cpus.dedup();
        cpus
    }

    /// The processes' settings by role.
    pub fn processes(&self) -> [(&'static str, ProcessRt); 4] {
        [
            ("plant", self.plant),
            ("observer", self.observer),
            ("controller", self.controller),
            ("monitor", self.monitor),
        ]
    }
}

/// Number of CPUs this process may run on.
pub fn available_cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The design `launch run` uses on a host `launch bench` never measured: chosen by
/// measurement on the slow host of this machine kind (docs/realtime.md, "The wake chain"): all three
/// loop processes under SCHED_FIFO, the plant alone on the last CPU polling for its command up
/// to 50 us after publishing the measurement; on CPU 0 the observer and below it the
/// controller, both released by the clock 10 us before the tick is due, the observer polling
/// for its measurement up to 50 us; the controller runs as soon as the observer, done,
/// sleeps, and finds the estimate in shared memory (it never polls: a poll of it could only
/// burn the CPU its input comes from). Every wait falls back to the event.
pub const DEFAULT_DESIGN: &str = "clock-split-spin";

/// A named placement of the matrix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Design {
    /// Short name.
    pub name: &'static str,
    /// What it sets.
    pub description: String,
    /// The placement.
    pub plan: RtPlan,
}

fn fifo(priority: i32, cpu: usize) -> ProcessRt {
    ProcessRt {
        priority: Some(priority),
        cpu: Some(cpu),
        ..ProcessRt::default()
    }
}

fn clock(p: ProcessRt, lead_us: u64, spin_us: u64) -> ProcessRt {
    ProcessRt {
        wake: Wake::Clock,
        release_lead_us: lead_us,
        spin_us,
        ..p
    }
}

fn spin(p: ProcessRt, spin_us: u64) -> ProcessRt {
    ProcessRt { spin_us, ..p }
}

fn plan(plant: ProcessRt, observer: ProcessRt, controller: ProcessRt) -> RtPlan {
    RtPlan {
        plant,
        observer,
        controller,
        monitor: ProcessRt {
            cpu: Some(0),
            ..ProcessRt::default()
        },
        mlock: true,
        dma_latency: true,
        timer_slack_ns: None,
        budget_us: default_budget(),
        nice: Some(nmpc_rt::NICE_MIN),
    }
}

/// The wake-chain designs `launch bench` measures, for a machine with `cpus` CPUs (the split
/// ones need two). The monitor runs on CPU 0 under normal scheduling in every one.
pub fn designs(cpus: usize) -> Vec<Design> {
    let last = cpus.saturating_sub(1);
    let mut v = vec![
        Design {
            name: "event-one-cpu",
            description: format!("plant, observer, controller on CPU {last}, SCHED_FIFO 80/79/79, each woken by its input's event (the previous default)"),
            plan: plan(fifo(80, last), fifo(79, last), fifo(79, last)),
        },
        Design {
            name: "event-one-cpu-followers-above",
            description: "as event-one-cpu, the observer and the controller above the plant (78/79/80): each publish preempts to its reader at once".into(),
            plan: plan(fifo(78, last), fifo(79, last), fifo(80, last)),
        },
        Design {
            name: "clock-one-cpu-handoff",
            description: format!("all on CPU {last}, SCHED_FIFO 80/79/78; the observer and the controller released by the clock at the tick's deadline; the plant, once it has published the measurement, drops to FIFO 77 (below them: they run at once, each finding its input in shared memory) and polls up to 50 us for the command, which is there when it runs again; back to 80 as soon as it has it. No hop is an event wake-up, and the other CPU is left idle"),
            plan: plan(
                ProcessRt {
                    wait_priority: Some(77),
                    ..spin(fifo(80, last), 50)
                },
                clock(fifo(79, last), 0, 0),
                clock(fifo(78, last), 0, 0),
            ),
        },
        Design {
            name: "clock-one-cpu",
            description: format!("all on CPU {last}, SCHED_FIFO 80/79/78; the observer and the controller released by the clock at the tick's deadline (one timer wakes all three), reading shared memory; the plant waits on the command's event"),
            plan: plan(fifo(80, last), clock(fifo(79, last), 0, 0), clock(fifo(78, last), 0, 0)),
        },
    ];
    if cpus >= 2 {
        v.extend([
            Design {
                name: "event-split",
                description: format!("plant on CPU {last}, observer and controller on CPU 0, SCHED_FIFO 80/80/79, woken by events"),
                plan: plan(fifo(80, last), fifo(80, 0), fifo(79, 0)),
            },
            Design {
                name: "spin-split",
                description: "as event-split, every stage polls for its input up to 50 us before it blocks (spin-then-wait)".into(),
                plan: plan(spin(fifo(80, last), 50), spin(fifo(80, 0), 50), spin(fifo(79, 0), 50)),
            },
            Design {
                name: "clock-split",
                description: "as event-split, the observer and the controller released by the clock 10 us before the tick's deadline, then the event".into(),
                plan: plan(fifo(80, last), clock(fifo(80, 0), 10, 0), clock(fifo(79, 0), 10, 0)),
            },
            Design {
                name: "clock-split-spin",
                description: "as clock-split, and the plant and the observer poll for their input up to 50 us (the plant from its measurement's publication, the observer from its release; not when behind the schedule) before the event; the controller does not poll: its input comes from its own CPU, where the observer, above it, runs first".into(),
                plan: plan(spin(fifo(80, last), 50), clock(fifo(80, 0), 10, 50), clock(fifo(79, 0), 10, 0)),
            },
            Design {
                name: "clock-split-spin-monitor-with-plant",
                description: format!("as clock-split-spin, the monitor on CPU {last} with the plant instead of CPU 0 with the observer and the controller (on a kernel without preemption, a normally scheduled process's system calls hold up the real-time ones of its CPU)"),
                plan: RtPlan {
                    monitor: ProcessRt {
                        cpu: Some(last),
                        ..ProcessRt::default()
                    },
                    ..plan(spin(fifo(80, last), 50), clock(fifo(80, 0), 10, 50), clock(fifo(79, 0), 10, 0))
                },
            },
            Design {
                name: "split-clock-spin",
                description: "as clock-split-spin, but the controller above the observer (FIFO 81) and woken by the estimate's event (the publish preempts to it)".into(),
                plan: plan(spin(fifo(80, last), 50), clock(fifo(80, 0), 10, 50), fifo(81, 0)),
            },
        ]);
    }
    v.push(Design {
        name: "normal",
        description: "no real-time setup at all (the system's defaults), woken by events".into(),
        plan: RtPlan::none(),
    });
    v
}

/// The built-in default of a machine with `cpus` CPUs: [`DEFAULT_DESIGN`], or on one CPU the
/// best design that fits it.
pub fn builtin_default(cpus: usize) -> Design {
    let all = designs(cpus);
    let name = if cpus >= 2 {
        DEFAULT_DESIGN
    } else {
        "clock-one-cpu-handoff"
    };
    all.into_iter()
        .find(|d| d.name == name)
        .expect("the default design is in the matrix")
}

/// What identifies a host for a saved placement: a measurement holds for the same CPU model,
/// CPU count and kernel.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Host {
    /// `model name` of /proc/cpuinfo.
    pub cpu_model: String,
    /// CPUs this process may run on.
    pub cpus: usize,
    /// `uname -r`.
    pub kernel: String,
}

impl Host {
    /// This host.
    pub fn this() -> Self {
        let cpu_model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split_once(':'))
                    .map(|(_, v)| v.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|_| "unknown".into());
        Self {
            cpu_model,
            cpus: available_cpus(),
            kernel,
        }
    }
}

impl std::fmt::Display for Host {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}, {} CPU(s), kernel {}",
            self.cpu_model, self.cpus, self.kernel
        )
    }
}

/// How the saved design did in `launch bench`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Measured {
    /// The design's name.
    pub design: String,
    /// When, seconds since the Unix epoch.
    pub unix_time_s: u64,
    /// Length of each configuration's run, s.
    pub duration_s: f64,
    /// Its deadline misses per million ticks.
    pub misses_per_million: f64,
    /// Its loop latency p50 and p99, us.
    pub loop_p50_us: f64,
    /// See [`Measured::loop_p50_us`].
    pub loop_p99_us: f64,
    /// How: the whole matrix of `launch bench`, or the short calibration of a first run
    /// (`crate::calibrate`). Files written before this field existed are benches.
    #[serde(default)]
    pub by: MeasuredBy,
    /// A calibration's candidates and their figures (empty for a bench: see its
    /// `bench.md`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub candidates: Vec<Candidate>,
}

/// How a saved placement was measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MeasuredBy {
    /// `launch bench`: every design.
    #[default]
    Bench,
    /// The calibration of a first `launch run` or `launch soak` on the host: a few
    /// candidates, a few seconds each.
    Calibration,
}

/// One candidate of a calibration and its figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Candidate {
    /// The design's name.
    pub design: String,
    /// Its deadline misses per million ticks.
    pub misses_per_million: f64,
    /// The hypervisor's steal over its run, per million of the machine's CPU time.
    pub steal_per_million: f64,
}

/// The placement `launch bench` chose on a host, as saved for `launch run`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedPlacement {
    /// The host it was measured on.
    pub host: Host,
    /// What was measured.
    pub measured: Measured,
    /// The placement.
    pub plan: RtPlan,
}

/// Where `launch bench` saves its choice and `launch run` looks for it:
/// `$NMPC_STATE_DIR/placement.toml`, else `$XDG_STATE_HOME/nmpc-arm/placement.toml`, else
/// `<home>/.local/state/nmpc-arm/placement.toml` with the home directory of the user
/// database (not `$HOME`, which whoever starts the launcher sets). Wherever it is, it is read
/// only when it is this user's file in this user's directory ([`SavedPlacement::read`]): the
/// placement sets SCHED_FIFO priorities and CPUs, which nobody else may choose.
pub fn saved_placement_path() -> Option<PathBuf> {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(d) = env("NMPC_STATE_DIR") {
        return Some(d.join("placement.toml"));
    }
    let base = env("XDG_STATE_HOME")
        .or_else(|| nmpc_fs::home_of(nmpc_fs::euid()).map(|h| h.join(".local/state")))?;
    Some(base.join("nmpc-arm").join("placement.toml"))
}

/// The directory and file name of a saved placement's path.
fn split_state_path(path: &Path) -> Result<(&Path, &str)> {
    let dir = path.parent().context("a placement path has a directory")?;
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .context("a placement path has a file name")?;
    Ok((dir, name))
}

impl SavedPlacement {
    /// Writes it to `path` (creating the directory, 0700, once it is known to be this
    /// user's alone), with a comment saying what it is.
    pub fn write(&self, path: &Path) -> Result<()> {
        let (dir, name) = split_state_path(path)?;
        let dir = nmpc_fs::OutDir::create(dir, nmpc_fs::Share::Private)
            .with_context(|| format!("saving the placement to {}", path.display()))?;
        let text = format!(
            "# The placement `launch run` uses on this host: {}. Rerun\n# `launch bench` to measure every design again; delete this file to calibrate again at the\n# next realtime run (or `--no-calibrate`: the built-in default).\n{}",
            match self.measured.by {
                MeasuredBy::Bench => "the best design of `launch bench`\n# (fewest deadline misses per million, then the lowest p99.99)",
                MeasuredBy::Calibration => "the best candidate of the calibration of the first\n# realtime run here (the lowest of misses and hypervisor steal per million)",
            },
            toml::to_string(self).context("writing the placement as TOML")?
        );
        // Written beside and renamed over: a run starting meanwhile reads the old file or the
        // new one, never half of one.
        dir.write_atomically(name, |w| std::io::Write::write_all(w, text.as_bytes()))
            .with_context(|| format!("writing {}", path.display()))
    }

    /// Reads and validates `path`, only when it is this user's file in this user's directory
    /// (checked from `/`, see `nmpc_fs::walk`), not writable by anyone else.
    pub fn read(path: &Path) -> Result<Self> {
        let (dir, name) = split_state_path(path)?;
        let bytes = nmpc_fs::OutDir::open(dir)
            .map_err(anyhow::Error::from)
            .and_then(|d| {
                d.read_own_file(name, nmpc_core::input::MAX_INPUT_FILE_BYTES)
                    .map_err(anyhow::Error::from)
            })
            .with_context(|| format!("{}: not read", path.display()))?;
        let text = String::from_utf8(bytes)
            .map_err(|_| anyhow::anyhow!("{}: not UTF-8 text", path.display()))?;
        let saved: Self = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        saved.plan.validate(path)?;
        Ok(saved)
    }
}

/// Where the placement of a run came from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// `--no-rt`.
    NoRt,
    /// `--rt-config FILE`.
    File(PathBuf),
    /// `--design NAME`: a design of the matrix.
    Design(&'static str),
    /// The saved choice of `launch bench` on this host.
    Measured(PathBuf, Measured),
    /// The built-in default, why the saved one was not used, and where a measurement of
    /// this host may be saved (none when a file is there that cannot be read: it is left
    /// for its owner to look at).
    BuiltIn(&'static str, String, Option<PathBuf>),
}

impl std::fmt::Display for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Source::NoRt => write!(f, "none (--no-rt: the system's defaults)"),
            Source::File(p) => write!(f, "from {} (--rt-config)", p.display()),
            Source::Design(name) => write!(f, "{name}, a design of `launch bench`'s matrix (--design)"),
            Source::Measured(p, m) if m.by == MeasuredBy::Calibration => write!(
                f,
                "{}, calibrated on this host ({:.0} s per candidate: {}; {}; `launch bench` measures every design)",
                m.design,
                m.duration_s,
                m.candidates
                    .iter()
                    .map(|c| format!(
                        "{} {:.0} misses and {:.0} steal per million",
                        c.design, c.misses_per_million, c.steal_per_million
                    ))
                    .collect::<Vec<_>>()
                    .join(", "),
                p.display()
            ),
            Source::Measured(p, m) => write!(
                f,
                "{}, the best of `launch bench` on this host ({:.0} s per design: {:.0} misses per million, loop p50 {:.1} us, p99 {:.1} us; {})",
                m.design,
                m.duration_s,
                m.misses_per_million,
                m.loop_p50_us,
                m.loop_p99_us,
                p.display()
            ),
            Source::BuiltIn(name, why, _) => write!(f, "{name}, the built-in default ({why})"),
        }
    }
}

/// How a command chooses its placement: `(no_rt, rt_config, design, calibrate)` -> the plan and
/// where it came from. `main` passes [`crate::calibrate::choose`] to `launch run` and
/// `launch soak` (which may run a calibration through the loop they also run), so that
/// neither imports the calibration.
pub type Chooser = fn(bool, Option<&Path>, Option<&str>, bool) -> Result<(RtPlan, Source)>;

/// The placement of a run: `--no-rt`, `--rt-config FILE`, `--design NAME`, else the saved choice of
/// `launch bench` when it was measured on this host, else the built-in default. A saved file
/// that cannot be read, or was measured on another host, is named in the reason and not used.
pub fn choose(
    no_rt: bool,
    rt_config: Option<&Path>,
    design: Option<&str>,
) -> Result<(RtPlan, Source)> {
    if no_rt {
        return Ok((RtPlan::none(), Source::NoRt));
    }
    if let Some(path) = rt_config {
        return Ok((RtPlan::from_file(path)?, Source::File(path.to_path_buf())));
    }
    if let Some(name) = design {
        let cpus = available_cpus();
        let all = designs(cpus);
        return match all.iter().find(|d| d.name == name) {
            Some(d) => Ok((d.plan.clone(), Source::Design(d.name))),
            None => bail!(
                "--design {name:?}: not a design of this machine's matrix (with {cpus} CPU(s): {})",
                all.iter().map(|d| d.name).collect::<Vec<_>>().join(", ")
            ),
        };
    }
    let default = builtin_default(available_cpus());
    let (why, save_to) = match saved_placement_path() {
        None => ("no home directory to look for a measurement in".to_string(), None),
        Some(path) if !path.exists() => (
            format!(
                "this host was not measured: `launch bench` measures the designs and saves the best to {}",
                path.display()
            ),
            Some(path),
        ),
        Some(path) => match SavedPlacement::read(&path) {
            Ok(saved) if saved.host == Host::this() => {
                return Ok((saved.plan, Source::Measured(path, saved.measured)))
            }
            Ok(saved) => (
                format!(
                    "{} was measured on another host ({}); this one is {}: rerun `launch bench`",
                    path.display(),
                    saved.host,
                    Host::this()
                ),
                Some(path),
            ),
            Err(e) => (format!("{e:#}: not used"), None),
        },
    };
    Ok((default.plan, Source::BuiltIn(default.name, why, save_to)))
}

/// Writes the placement a run used to `<dir>/placement.toml`, with where it came from.
pub fn write_used(dir: &Path, plan: &RtPlan, source: &Source) -> Result<()> {
    let path = dir.join("placement.toml");
    let text = format!(
        "# The placement this run used: {source}\n{}",
        toml::to_string(plan).context("writing the placement as TOML")?
    );
    nmpc_fs::write_file(&path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_placement_file_is_the_built_in_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("rt-default.toml");
        let plan: RtPlan = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(plan, builtin_default(2).plan);
        assert_eq!(builtin_default(2).name, DEFAULT_DESIGN);
        // One CPU: a design that fits it.
        assert!(builtin_default(1)
            .plan
            .processes()
            .iter()
            .all(|(_, p)| p.cpu.is_none_or(|c| c == 0)));
    }

    #[test]
    fn every_design_is_valid_and_named_once() {
        for cpus in [1, 2] {
            let all = designs(cpus);
            for d in &all {
                d.plan.validate(Path::new(d.name)).unwrap();
                assert_eq!(all.iter().filter(|e| e.name == d.name).count(), 1);
            }
        }
        // Lockstep's own layout is valid too (yielding spins under normal scheduling).
        builtin_default(2)
            .plan
            .for_lockstep(2)
            .validate(Path::new("lockstep"))
            .unwrap();
    }

    #[test]
    fn bad_placement_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            ("[plant]\npriority = 120\n", "plant.priority"),
            ("[monitor]\ncpu = 4096\n", "monitor.cpu"),
            ("budget_us = 0\n", "budget_us"),
            ("[plant]\nprio = 3\n", "prio"),
            ("mlock = \"yes\"\n", "mlock"),
            ("[observer]\nspin_us = 80\n", "observer.spin_us"),
            ("[observer]\nwake = \"sometimes\"\n", "sometimes"),
            ("[monitor]\nwake = \"clock\"\n", "monitor.wake"),
            (
                "[controller]\ncommand_release_us = 5\n",
                "controller.command_release_us",
            ),
            (
                "[plant]\ncommand_release_us = 500\n",
                "plant.command_release_us",
            ),
            ("[observer]\nwait_priority = 5\n", "observer.wait_priority"),
            ("[plant]\nwait_priority = 5\n", "plant.wait_priority"),
            (
                "[plant]\npriority = 80\nwait_priority = 80\n",
                "plant.wait_priority",
            ),
            (
                "[plant]\npriority = 80\ncpu = 0\nwait_priority = 78\n[observer]\npriority = 79\ncpu = 0\n[controller]\npriority = 78\ncpu = 0\n",
                "controller.priority",
            ),
        ];
        for (text, key) in cases {
            let path = dir.path().join("bad.toml");
            std::fs::write(&path, text).unwrap();
            let e = format!("{:#}", RtPlan::from_file(&path).unwrap_err());
            assert!(e.contains("bad.toml") && e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn a_saved_placement_is_used_on_its_host_only() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("placement.toml");
        let design = designs(2).remove(0);
        let saved = SavedPlacement {
            host: Host::this(),
            measured: Measured {
                design: design.name.to_string(),
                unix_time_s: 1,
                duration_s: 60.0,
                misses_per_million: 12.0,
                loop_p50_us: 20.0,
                loop_p99_us: 40.0,
                by: MeasuredBy::Calibration,
                candidates: vec![Candidate {
                    design: design.name.to_string(),
                    misses_per_million: 12.0,
                    steal_per_million: 3.0,
                }],
            },
            plan: design.plan.clone(),
        };
        saved.write(&path).unwrap();
        assert_eq!(SavedPlacement::read(&path).unwrap(), saved);
        // Another host's measurement is read but not this host's.
        let mut other = saved.clone();
        other.host.cpu_model = "some other CPU".into();
        other.write(&path).unwrap();
        assert_ne!(SavedPlacement::read(&path).unwrap().host, Host::this());
    }
}
