//! The loop's timing targets, relative to this host's floor measured in the same sitting
//! (docs/stalls.md): cyclictest on the plant's CPU for the timer; for the hypervisor's
//! steal, the larger of `/proc/stat`'s over the run and the time a thread spinning on the
//! plant's CPU after the run lost ([`nmpc_rt::noise`]: on a KVM guest most of what the
//! hypervisor takes shows in no guest counter). `launch bench` judges its designs by them,
//! `launch run` its run.
//!
//! - loop p50 <= 3 x cyclictest p50;
//! - loop p99 <= cyclictest p99 + 30 us;
//! - misses per million <= 2 x (cyclictest's wake-ups a period or more late per million +
//!   the steal per million of the run's CPU time) + 50;
//! - max wake lateness < 5 ms.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use serde::Serialize;
use tracing::{info, warn};

/// cyclictest's figures on the plant's CPU (the last): the timer floor.
#[derive(Debug, Clone, Serialize)]
pub struct Floor {
    /// Percentiles, us (`p50`, `p99`, `p99_9`, `p99_99`, `max`).
    pub percentiles_us: BTreeMap<String, f64>,
    /// Wake-ups, and how many of them were a period (100 us) or more late: what a plant with
    /// nothing else to do would have had to skip.
    pub samples: u64,
    /// See [`Floor::samples`].
    pub late_by_a_period: u64,
    /// What a thread spinning on the same CPU lost ([`spin_floor`]; `None`: not measured).
    pub spin: Option<nmpc_rt::SpinLoss>,
}

impl Floor {
    /// Wake-ups a period or more late per million.
    pub fn late_per_million(&self) -> f64 {
        self.late_by_a_period as f64 * 1e6 / self.samples.max(1) as f64
    }

    fn p(&self, k: &str) -> f64 {
        self.percentiles_us.get(k).copied().unwrap_or(f64::NAN)
    }

    /// The spinning thread's lost time per million (0 when not measured).
    pub fn spin_lost_per_million(&self) -> f64 {
        self.spin.map_or(0.0, |s| s.lost_per_million())
    }
}

/// How long the spinning probe spins after cyclictest (in chunks: [`nmpc_rt::noise::CHUNK`]).
pub const SPIN_FLOOR: Duration = Duration::from_secs(1);

/// [`nmpc_rt::spin_loss`] on the plant's CPU for [`SPIN_FLOOR`] at SCHED_FIFO 1; `None` (a
/// warning) when it fails.
pub fn spin_floor() -> Option<nmpc_rt::SpinLoss> {
    let cpu = crate::placement::available_cpus().saturating_sub(1);
    match nmpc_rt::spin_loss(cpu, SPIN_FLOOR, true) {
        Ok(s) => Some(s),
        Err(e) => {
            warn!("the spinning probe failed: {e}");
            None
        }
    }
}

/// Runs cyclictest `prog` for `duration` on the last CPU (the plant's in every design) and
/// returns its floor; `None` (a warning) when it fails.
pub fn cyclictest_floor(prog: &Path, duration: Duration) -> Option<Floor> {
    let mut cfg = nmpc_soak::cyclictest::CyclictestConfig::for_duration(duration);
    cfg.affinity = Some(crate::placement::available_cpus().saturating_sub(1));
    // Wide enough that the tail is inside it (a stall of the host is milliseconds).
    cfg.histogram_us = 20_000;
    info!(
        seconds = duration.as_secs_f64(),
        "cyclictest for the timer floor"
    );
    match nmpc_soak::cyclictest::run_cyclictest(prog, &cfg) {
        Ok(run) => {
            let c = &run.result.combined;
            let p = &c.percentiles;
            let late = c.buckets.iter().skip(100).sum::<u64>() + c.overflows;
            Some(Floor {
                percentiles_us: BTreeMap::from([
                    ("p50".to_string(), p.p50_us),
                    ("p99".to_string(), p.p99_us),
                    ("p99_9".to_string(), p.p999_us),
                    ("p99_99".to_string(), p.p9999_us),
                    ("max".to_string(), p.max_us),
                ]),
                samples: c.samples,
                late_by_a_period: late,
                spin: spin_floor(),
            })
        }
        Err(e) => {
            warn!("cyclictest failed: {e}");
            None
        }
    }
}

/// A run's (or a design's) figures the targets judge.
#[derive(Debug, Clone, Copy)]
pub struct Figures {
    /// Loop latency p50 and p99, us.
    pub loop_p50_us: f64,
    /// See [`Figures::loop_p50_us`].
    pub loop_p99_us: f64,
    /// Deadline misses per million ticks.
    pub misses_per_million: f64,
    /// The hypervisor's steal over the run by `/proc/stat`, per million of the machine's CPU
    /// time (the floor's spinning probe gives the larger figure on a KVM guest).
    pub steal_per_million: f64,
    /// The plant's largest wake lateness, us.
    pub wake_lateness_max_us: f64,
}

/// One target, judged.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Target {
    /// `loop_p50`, `loop_p99`, `misses_per_million` or `max_wake_lateness`.
    pub name: &'static str,
    /// The run's figure.
    pub value: f64,
    /// Its limit, from the floor.
    pub limit: f64,
    /// `value <= limit` (`<` for the lateness); false when either is not a number.
    pub met: bool,
    /// The line printed: the figure, the limit and the floor figure it comes from.
    pub text: String,
}

/// The four targets for `f` against `floor`.
pub fn judge(f: &Figures, floor: &Floor) -> Vec<Target> {
    let (c50, c99, late) = (floor.p("p50"), floor.p("p99"), floor.late_per_million());
    let spun = floor.spin_lost_per_million();
    let steal = f.steal_per_million.max(spun);
    let misses_limit = 2.0 * (late + steal) + 50.0;
    let t = |name, value: f64, limit: f64, met: bool, text: String| Target {
        name,
        value,
        limit,
        met,
        text: format!("{text}: {}", if met { "met" } else { "NOT met" }),
    };
    vec![
        t(
            "loop_p50",
            f.loop_p50_us,
            3.0 * c50,
            f.loop_p50_us <= 3.0 * c50,
            format!(
                "loop p50 {:.1} us <= 3 x cyclictest p50 {c50:.1} us = {:.1} us",
                f.loop_p50_us,
                3.0 * c50
            ),
        ),
        t(
            "loop_p99",
            f.loop_p99_us,
            c99 + 30.0,
            f.loop_p99_us <= c99 + 30.0,
            format!(
                "loop p99 {:.1} us <= cyclictest p99 {c99:.1} us + 30 us = {:.1} us",
                f.loop_p99_us,
                c99 + 30.0
            ),
        ),
        t(
            "misses_per_million",
            f.misses_per_million,
            misses_limit,
            f.misses_per_million <= misses_limit,
            format!(
                "misses {:.0} per million <= 2 x (cyclictest late {late:.0} + steal {steal:.0} per million) + 50 = {misses_limit:.0} (steal: the larger of /proc/stat's {:.0} and a spinning thread's lost time {spun:.0})",
                f.misses_per_million, f.steal_per_million
            ),
        ),
        t(
            "max_wake_lateness",
            f.wake_lateness_max_us,
            5000.0,
            f.wake_lateness_max_us < 5000.0,
            format!(
                "max wake lateness {:.0} us < 5000 us",
                f.wake_lateness_max_us
            ),
        ),
    ]
}

/// The hypervisor's steal `steal_s` over `wall_s`, per million of the machine's CPU time.
pub fn steal_per_million(steal_s: f64, wall_s: f64) -> f64 {
    1e6 * steal_s / (wall_s * crate::placement::available_cpus() as f64).max(1e-9)
}

/// After a realtime run in `dir`: cyclictest for `floor_s`, the run's figures from its
/// `report.json` judged against it, the lines printed and `targets` added to the report.
/// Without cyclictest the targets are not judged, and it says so.
pub fn judge_run(dir: &Path, floor_s: f64, steal_per_million: f64) -> anyhow::Result<()> {
    let report = crate::report_file::read(dir)?
        .ok_or_else(|| anyhow::anyhow!("{}: no report.json", dir.display()))?;
    let Some(prog) = nmpc_soak::cyclictest::find_cyclictest() else {
        nmpc_node::outln!("targets  not judged: no cyclictest for the floor (Debian: rt-tests)");
        return Ok(());
    };
    let Some(floor) = cyclictest_floor(&prog, Duration::from_secs_f64(floor_s)) else {
        nmpc_node::outln!("targets  not judged: cyclictest failed (see the warning above)");
        return Ok(());
    };
    let t = &report["timing"];
    let ticks = report["ticks_recorded"].as_u64().unwrap_or(0);
    let figures = Figures {
        loop_p50_us: t["loop_latency_us"]["p50"].as_f64().unwrap_or(f64::NAN),
        loop_p99_us: t["loop_latency_us"]["p99"].as_f64().unwrap_or(f64::NAN),
        misses_per_million: match ticks {
            0 => f64::NAN,
            n => t["deadline_misses"].as_u64().unwrap_or(0) as f64 * 1e6 / n as f64,
        },
        steal_per_million,
        wake_lateness_max_us: t["wake_lateness_us"]["max"].as_f64().unwrap_or(f64::NAN),
    };
    let judged = judge(&figures, &floor);
    let met = judged.iter().filter(|x| x.met).count();
    nmpc_node::outln!(
        "targets  {met} of {} met against this host's floor (cyclictest {floor_s:.0} s after the run, on CPU {}):",
        judged.len(),
        crate::placement::available_cpus().saturating_sub(1)
    );
    for x in &judged {
        nmpc_node::outln!("  - {}", x.text);
    }
    crate::report_file::insert(
        dir,
        report,
        "targets",
        serde_json::json!({
            "floor": floor,
            "floor_s": floor_s,
            "steal_per_million": steal_per_million,
            "judged": judged,
        }),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floor(p50: f64, p99: f64, late: u64, samples: u64) -> Floor {
        Floor {
            percentiles_us: BTreeMap::from([("p50".into(), p50), ("p99".into(), p99)]),
            samples,
            late_by_a_period: late,
            spin: None,
        }
    }

    #[test]
    fn each_target_is_judged_against_its_floor_figure() {
        // cyclictest: p50 10, p99 40, 300 of a million a period late; steal 100 per million.
        let fl = floor(10.0, 40.0, 300, 1_000_000);
        let f = Figures {
            loop_p50_us: 30.0,
            loop_p99_us: 70.0,
            misses_per_million: 850.0,
            steal_per_million: 100.0,
            wake_lateness_max_us: 4999.0,
        };
        let t = judge(&f, &fl);
        let limits: Vec<f64> = t.iter().map(|x| x.limit).collect();
        assert_eq!(limits, vec![30.0, 70.0, 850.0, 5000.0]);
        assert!(t.iter().all(|x| x.met), "{t:#?}");
        assert!(
            t[2].text.contains("cyclictest late 300 + steal 100"),
            "{}",
            t[2].text
        );
        let worse = Figures {
            loop_p50_us: 30.1,
            loop_p99_us: 70.1,
            misses_per_million: 851.0,
            steal_per_million: 100.0,
            wake_lateness_max_us: 5000.0,
        };
        let t = judge(&worse, &fl);
        assert!(t.iter().all(|x| !x.met), "{t:#?}");
        assert!(t.iter().all(|x| x.text.ends_with("NOT met")));
    }

    #[test]
    fn the_steal_is_the_larger_of_proc_stat_and_the_spinning_probe() {
        // A spinning thread lost 2.9 % of its second (the hypervisor's holes no guest counter
        // shows); /proc/stat counted 100 per million.
        let mut fl = floor(10.0, 40.0, 300, 1_000_000);
        fl.spin = Some(nmpc_rt::SpinLoss {
            cpu: 1,
            fifo: true,
            spun_ns: 1_000_000_000,
            lost_ns: 29_000_000,
            holes: 600,
            longest_ns: 187_000,
            threshold_ns: 3_000,
        });
        let f = Figures {
            loop_p50_us: 30.0,
            loop_p99_us: 70.0,
            misses_per_million: 28_500.0,
            steal_per_million: 100.0,
            wake_lateness_max_us: 4999.0,
        };
        let t = judge(&f, &fl);
        assert_eq!(t[2].limit, 2.0 * (300.0 + 29_000.0) + 50.0);
        assert!(t[2].met, "{:?}", t[2]);
        assert!(
            t[2].text.contains("/proc/stat's 100") && t[2].text.contains("lost time 29000"),
            "{}",
            t[2].text
        );
        // A probe that lost less than /proc/stat counted leaves /proc/stat's figure.
        fl.spin.as_mut().unwrap().lost_ns = 10_000;
        assert_eq!(judge(&f, &fl)[2].limit, 2.0 * (300.0 + 100.0) + 50.0);
    }

    #[test]
    fn a_figure_that_is_not_a_number_is_not_met() {
        let fl = floor(f64::NAN, 40.0, 0, 0);
        let f = Figures {
            loop_p50_us: 10.0,
            loop_p99_us: f64::NAN,
            misses_per_million: f64::NAN,
            steal_per_million: 0.0,
            wake_lateness_max_us: f64::NAN,
        };
        assert!(judge(&f, &fl).iter().all(|x| !x.met));
    }
}
