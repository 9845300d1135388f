//! `launch soak --chaos SEED`: every fault kind the plans have, at seeded random times.
//!
//! [`schedule`] is pure: the same seed, duration and period give the same faults, whatever
//! the host. The soak's launcher orders them one by one as hand faults (the path of
//! `launch inject`, so the soak's monitor analyses each over its own window:
//! `nmpc_analysis::faults::SoakFaults`), and [`plan_file`] writes the same schedule as a fault plan
//! that `launch simulate --faults` and `launch run --faults` run.
//!
//! Spacing: a fault starts only once the previous one's analysis window (from
//! [`PRE_S`] before its start to [`POST_S`] after its end) has passed, plus a random
//! [`JITTER_S`], so that each fault recovers, and is judged, alone.

use nmpc_core::faults::{
    CorruptValue, DelayMode, FaultConfig, FaultKind, FaultPlanFile, RestartConfig,
    RestartPolicyKind, RestartTable, MAX_HAND_FAULTS,
};
use nmpc_core::Role;

/// No fault before this time, s: the warm-up and the bounds window's start are behind.
pub const LEAD_IN_S: f64 = 2.0;
/// A fault's analysis window starts this long before it ...
pub const PRE_S: f64 = nmpc_core::faults::SOAK_PRE_S;
/// ... and ends this long after its end.
pub const POST_S: f64 = nmpc_core::faults::SOAK_POST_S;
/// Up to this much more between two faults, s (uniform).
pub const JITTER_S: f64 = 2.0;
/// A kill's active time for the spacing, s: the respawn's backoff and set-up.
const KILL_ACTIVE_S: f64 = 0.5;

/// What to schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChaosConfig {
    /// The seed: the same one gives the same schedule.
    pub seed: u64,
    /// The soak's length, s.
    pub duration_s: f64,
    /// The loop's period, s (stop durations and fault lengths are whole ticks).
    pub h: f64,
    /// Whether a plant kill is among the faults: it ends the run (the plant holds the true
    /// arm's state and is never respawned), so it is the schedule's last fault.
    pub kill_plant: bool,
}

/// Every (kind, target) pair the plans allow, but the plant's kill.
pub const PAIRS: [(FaultKind, Role); 16] = {
    use FaultKind::*;
    use Role::*;
    [
        (Kill, Observer),
        (Kill, Controller),
        (Kill, Monitor),
        (Stop, Plant),
        (Stop, Observer),
        (Stop, Controller),
        (Stop, Monitor),
        (Delay, Plant),
        (Delay, Observer),
        (Delay, Controller),
        (Drop, Plant),
        (Drop, Observer),
        (Drop, Controller),
        (Corrupt, Plant),
        (Corrupt, Observer),
        (Corrupt, Controller),
    ]
};

/// SplitMix64: small, fast and fully determined by its seed (the schedule must not depend on
/// a library's version).
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `lo..=hi`.
    fn int(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next_u64() % (hi - lo + 1)
    }

    /// A permutation of `0..n` (Fisher-Yates).
    fn shuffled(&mut self, n: usize) -> Vec<usize> {
        let mut v: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = self.int(0, i as u64) as usize;
            v.swap(i, j);
        }
        v
    }
}

/// One fault of `kind` to `target` at `start_s`, its parameters drawn from `rng` within what
/// a healthy loop recovers from: stops of 20-200 ms, 5-100 ticks of 50-400 us delay (sleep or
/// spin), 1-20 ticks dropped, 1-10 ticks corrupt (NaN, inf or out of range).
fn fault(rng: &mut Rng, kind: FaultKind, target: Role, start_s: f64, h: f64) -> FaultConfig {
    let mut f = FaultConfig {
        kind,
        target,
        start_s,
        duration_s: None,
        ticks: None,
        extra_us: None,
        mode: None,
        value: None,
    };
    match kind {
        FaultKind::Kill => {}
        FaultKind::Stop => {
            let ticks = rng.int((0.02 / h).ceil() as u64, (0.2 / h).ceil() as u64);
            f.duration_s = Some(ticks as f64 * h);
        }
        FaultKind::Delay => {
            f.ticks = Some(rng.int(5, 100));
            f.extra_us = Some(rng.int(50, 400) as f64);
            f.mode = Some(if rng.int(0, 1) == 0 {
                DelayMode::Sleep
            } else {
                DelayMode::Spin
            });
        }
        FaultKind::Drop => f.ticks = Some(rng.int(1, 20)),
        FaultKind::Corrupt => {
            f.ticks = Some(rng.int(1, 10));
            f.value = Some(
                [
                    CorruptValue::Nan,
                    CorruptValue::Inf,
                    CorruptValue::OutOfRange,
                ][rng.int(0, 2) as usize],
            );
        }
    }
    f
}

/// How long `f` acts, s (a kill: its respawn's allowance).
pub fn active_s(f: &FaultConfig, h: f64) -> f64 {
    match f.kind {
        FaultKind::Kill => KILL_ACTIVE_S,
        FaultKind::Stop => f.duration_s.unwrap_or(0.0),
        _ => f.ticks.unwrap_or(0) as f64 * h,
    }
}

/// The faults of `cfg`, in start order: the pairs of [`PAIRS`] in rounds, each round a fresh
/// permutation (so that every kind comes early, and each pair as often as the others), one
/// after the other as the spacing allows until the run's end leaves no room for the next
/// one's window; then the plant's kill if asked, as the last. The first round begins with
/// the kills (in the permutation's order): a process's open fds change once when a peer of
/// it is first respawned (the new process's ports are not the first one's: +3 fds at the
/// plant, measured, steady after), so the soak's fd and RSS series begin once every
/// respawned role has been killed once ([`settled_s`]), as early as the spacing allows.
pub fn schedule(cfg: &ChaosConfig) -> Vec<FaultConfig> {
    let mut rng = Rng(cfg.seed);
    let mut out: Vec<FaultConfig> = Vec::new();
    let mut t = LEAD_IN_S + PRE_S;
    let mut round: Vec<usize> = Vec::new();
    // Room for the plant's kill and its window at the end, when asked.
    let limit = cfg.duration_s
        - if cfg.kill_plant {
            PRE_S + JITTER_S + KILL_ACTIVE_S + POST_S
        } else {
            0.0
        };
    let mut first_round = true;
    // Every fault is a hand fault of the run: at most its room for them (the plant's kill
    // among them).
    let room = MAX_HAND_FAULTS - usize::from(cfg.kill_plant);
    while out.len() < room {
        if round.is_empty() {
            round = rng.shuffled(PAIRS.len());
            if first_round {
                // Popped from the end: the kills last in the vector come first.
                round.sort_by_key(|&i| PAIRS[i].0 == FaultKind::Kill);
                first_round = false;
            }
        }
        let (kind, target) = PAIRS[round[round.len() - 1]];
        let start_s = (t / cfg.h).round() * cfg.h;
        let f = fault(&mut rng, kind, target, start_s, cfg.h);
        let end = start_s + active_s(&f, cfg.h) + POST_S;
        if end >= limit {
            break;
        }
        round.pop();
        t = end + PRE_S + rng.unit() * JITTER_S;
        out.push(f);
    }
    if cfg.kill_plant {
        let start_s = (t / cfg.h).round() * cfg.h;
        if start_s < cfg.duration_s {
            out.push(fault(
                &mut rng,
                FaultKind::Kill,
                Role::Plant,
                start_s,
                cfg.h,
            ));
        }
    }
    out
}

/// When the soak's fd and RSS series may begin, s: the end of the window of the last of the
/// first kills of each respawned role (0 with none; see [`schedule`]).
pub fn settled_s(faults: &[FaultConfig], h: f64) -> f64 {
    [Role::Observer, Role::Controller, Role::Monitor]
        .iter()
        .filter_map(|&p| {
            faults
                .iter()
                .find(|f| f.kind == FaultKind::Kill && f.target == p)
                .map(|f| f.start_s + active_s(f, h) + POST_S)
        })
        .fold(0.0, f64::max)
}

/// The restart policies the schedule needs: each process it kills respawns on a crash (after
/// 10 ms, doubled only for deaths within a second of a respawn), as often as it is killed.
pub fn restarts(faults: &[FaultConfig]) -> RestartTable {
    let mut table = RestartTable::default();
    for p in [Role::Observer, Role::Controller, Role::Monitor] {
        let kills = faults
            .iter()
            .filter(|f| f.kind == FaultKind::Kill && f.target == p)
            .count();
        if kills == 0 {
            continue;
        }
        let cfg = RestartConfig {
            policy: RestartPolicyKind::OnCrash,
            max_restarts: u32::try_from(kills).unwrap_or(u32::MAX),
            backoff_reset_s: Some(1.0),
            ..RestartConfig::default()
        };
        match p {
            Role::Observer => table.observer = cfg,
            Role::Controller => table.controller = cfg,
            _ => table.monitor = cfg,
        }
    }
    table
}

/// The schedule as a fault plan file (`chaos-SEED`), for `launch simulate --faults`.
pub fn plan_file(cfg: &ChaosConfig, faults: &[FaultConfig]) -> FaultPlanFile {
    FaultPlanFile {
        name: Some(format!("chaos-{}", cfg.seed)),
        description: format!(
            "launch soak --chaos {}: {} faults in {} s{}",
            cfg.seed,
            faults.len(),
            cfg.duration_s,
            if cfg.kill_plant {
                ", the plant's kill last"
            } else {
                ""
            }
        ),
        fault: faults.to_vec(),
        restart: restarts(faults),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::faults::FaultPlan;
    use std::collections::BTreeSet;

    fn cfg(seed: u64, duration_s: f64) -> ChaosConfig {
        ChaosConfig {
            seed,
            duration_s,
            h: 1e-4,
            kill_plant: false,
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_schedule_and_another_seed_another() {
        assert_eq!(schedule(&cfg(42, 90.0)), schedule(&cfg(42, 90.0)));
        assert_ne!(schedule(&cfg(42, 90.0)), schedule(&cfg(43, 90.0)));
    }

    #[test]
    fn ninety_seconds_hold_ten_faults_of_four_kinds_each_alone_in_its_window() {
        for seed in 0..50 {
            let c = cfg(seed, 90.0);
            let faults = schedule(&c);
            let kinds: BTreeSet<&str> = faults.iter().map(|f| f.kind.name()).collect();
            assert!(faults.len() >= 10, "seed {seed}: {} faults", faults.len());
            assert!(kinds.len() >= 4, "seed {seed}: {kinds:?}");
            assert!(faults[0].start_s >= LEAD_IN_S);
            for w in faults.windows(2) {
                let end = w[0].start_s + active_s(&w[0], c.h) + POST_S;
                assert!(
                    w[1].start_s - PRE_S >= end - 1e-9,
                    "seed {seed}: {:?} then {:?}",
                    w[0],
                    w[1]
                );
            }
            let last = faults.last().unwrap();
            assert!(last.start_s + active_s(last, c.h) + POST_S < c.duration_s);
            assert!(faults
                .iter()
                .all(|f| f.target != Role::Plant || f.kind != FaultKind::Kill));
            // The kills of the three respawned roles come first; the series settle after them.
            assert!(
                faults[..3].iter().all(|f| f.kind == FaultKind::Kill),
                "seed {seed}: {:?}",
                &faults[..3]
            );
            let settled = settled_s(&faults, c.h);
            assert!(
                (faults[2].start_s..faults[3].start_s).contains(&settled),
                "seed {seed}: {settled}"
            );
        }
    }

    #[test]
    fn an_hour_brings_every_pair_and_the_plants_kill_comes_last_when_asked() {
        let c = ChaosConfig {
            kill_plant: true,
            ..cfg(7, 3600.0)
        };
        let faults = schedule(&c);
        let pairs: BTreeSet<(&str, &str)> = faults
            .iter()
            .map(|f| (f.kind.name(), f.target.name()))
            .collect();
        assert_eq!(pairs.len(), PAIRS.len() + 1, "{pairs:?}");
        let last = faults.last().unwrap();
        assert_eq!((last.kind, last.target), (FaultKind::Kill, Role::Plant));
        assert_eq!(
            faults
                .iter()
                .filter(|f| f.target == Role::Plant && f.kind == FaultKind::Kill)
                .count(),
            1
        );
    }

    #[test]
    fn an_hours_schedule_fits_the_runs_room_for_hand_faults_and_a_long_one_stops_there() {
        // An hour: every fault fits (the 32 of old ran out after 15 minutes).
        let hour = schedule(&cfg(42, 3600.0));
        assert!(
            hour.len() > 300 && hour.len() < MAX_HAND_FAULTS,
            "{} faults",
            hour.len()
        );
        assert!(hour.last().unwrap().start_s > 3500.0);
        // Eight hours: stopped at the room, the plant's kill still last when asked.
        assert_eq!(schedule(&cfg(42, 8.0 * 3600.0)).len(), MAX_HAND_FAULTS);
        let with_plant = schedule(&ChaosConfig {
            kill_plant: true,
            ..cfg(42, 8.0 * 3600.0)
        });
        assert_eq!(with_plant.len(), MAX_HAND_FAULTS);
        let last = with_plant.last().unwrap();
        assert_eq!((last.kind, last.target), (FaultKind::Kill, Role::Plant));
    }

    #[test]
    fn the_plan_file_is_a_valid_plan_that_respawns_every_kill() {
        let c = cfg(42, 90.0);
        let faults = schedule(&c);
        let file = plan_file(&c, &faults);
        let text = toml::to_string(&file).unwrap();
        let back: FaultPlanFile = toml::from_str(&text).unwrap();
        assert_eq!(back, file);
        let plan = FaultPlan::validate(&back, "chaos-42.toml", "chaos-42", c.h, c.duration_s)
            .expect("the chaos plan validates");
        assert_eq!(plan.faults.len(), faults.len());
        for p in [Role::Observer, Role::Controller, Role::Monitor] {
            let kills = faults
                .iter()
                .filter(|f| f.kind == FaultKind::Kill && f.target == p)
                .count() as u32;
            let r = plan.restart.of(p);
            if kills > 0 {
                assert_eq!(r.policy, RestartPolicyKind::OnCrash);
                assert_eq!(r.max_restarts, kills);
            }
        }
    }

    #[test]
    fn fault_parameters_stay_in_their_ranges() {
        let faults = schedule(&cfg(3, 3600.0));
        for f in &faults {
            match f.kind {
                FaultKind::Stop => {
                    let d = f.duration_s.unwrap();
                    assert!((0.02 - 1e-9..=0.2 + 1e-4).contains(&d), "{f:?}");
                }
                FaultKind::Delay => {
                    assert!((5..=100).contains(&f.ticks.unwrap()));
                    assert!((50.0..=400.0).contains(&f.extra_us.unwrap()));
                    assert!(f.mode.is_some());
                }
                FaultKind::Drop => assert!((1..=20).contains(&f.ticks.unwrap())),
                FaultKind::Corrupt => {
                    assert!((1..=10).contains(&f.ticks.unwrap()));
                    assert!(f.value.is_some());
                }
                FaultKind::Kill => assert!(f.ticks.is_none() && f.duration_s.is_none()),
            }
        }
    }
}
