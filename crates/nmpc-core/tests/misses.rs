//! No deadline miss at any tick, the start-up transient included, can make a built-in
//! scenario diverge: the plant's answer to a missing command (hold the last valid torque while
//! it is within the hold limit, else its safe state) and the controller's rule (no
//! integration against a command the plant did not apply), run in process with the commands
//! of chosen ticks missing ([`simulate_with_misses`]). In process and on the tick index, so
//! no host can make these fail or pass.

use nmpc_core::sim::{simulate, simulate_fates, simulate_with_misses, MissBurst};
use nmpc_core::{Row, Scenario, JOINTS};

/// max over the rows from `from_s` of max_i |q_i - qr_i|, |q^_i - q_i|, |v^_i - q'_i|.
fn errors_from(rows: &[Row<JOINTS>], from_s: f64) -> [f64; 3] {
    let mut e = [0.0f64; 3];
    for r in rows.iter().filter(|r| r.t >= from_s) {
        for i in 0..JOINTS {
            e[0] = e[0].max((r.q[i] - r.qr[i]).abs());
            e[1] = e[1].max((r.qhat[i] - r.q[i]).abs());
            e[2] = e[2].max((r.dqhat[i] - r.dq[i]).abs());
        }
    }
    e
}

fn run(s: &Scenario, missed: impl FnMut(u64) -> bool) -> (Vec<Row<JOINTS>>, Option<u64>) {
    let mut rows = Vec::new();
    let o = simulate_with_misses(s, missed, |r| rows.push(*r));
    (rows, o.diverged_at)
}

/// Commands missing for `len` ticks from every third... seventh tick of the first 120 (the
/// start-up transient: torques up to 2.7e7 N m, changing sign from tick to tick), for each
/// length: the run never diverges and is within every bound of the scenario from 1 s on.
fn misses_in_the_transient_do_not_diverge(name: &str) {
    let s = Scenario::load(name).unwrap().with_duration(1.5).unwrap();
    let b = &s.bounds;
    for len in [1u64, 3, 10, 20, 50] {
        for start in (0..120u64).step_by(7) {
            let (rows, diverged) = run(&s, |k| k >= start && k < start + len);
            assert_eq!(diverged, None, "{name}: {len} missing from tick {start}");
            let [track, obs_q, obs_v] = errors_from(&rows, 1.0);
            assert!(
                track <= b.tracking_error_rad
                    && obs_q <= b.observer_angle_error_rad
                    && obs_v <= b.observer_velocity_error_rad_s,
                "{name}: {len} missing from tick {start}: errors over [1.0, 1.5] s {track:.3e} rad, {obs_q:.3e} rad, {obs_v:.3e} rad/s"
            );
        }
    }
}

#[test]
fn misses_in_the_transient_do_not_diverge_default_scenario() {
    misses_in_the_transient_do_not_diverge(nmpc_core::DEFAULT_SCENARIO);
}

#[test]
fn misses_in_the_transient_do_not_diverge_nominal() {
    misses_in_the_transient_do_not_diverge("paper-nominal");
}

#[test]
fn misses_in_the_transient_do_not_diverge_uncompensated() {
    misses_in_the_transient_do_not_diverge("paper-disturbance-none");
}

#[test]
fn misses_in_the_transient_do_not_diverge_mismatch() {
    misses_in_the_transient_do_not_diverge("paper-mismatch-integral");
}

#[test]
fn misses_in_the_transient_do_not_diverge_step() {
    misses_in_the_transient_do_not_diverge("step-disturbance-none");
}

#[test]
fn without_a_miss_the_rows_are_the_simulations_bit_for_bit() {
    let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .with_duration(0.2)
        .unwrap();
    let mut a = Vec::new();
    simulate(&s, |r| a.push(*r));
    let (b, diverged) = run(&s, |_| false);
    assert_eq!(diverged, None);
    assert_eq!(a.len(), b.len());
    let bits =
        |r: &Row<JOINTS>| [r.q, r.dq, r.qhat, r.dqhat, r.u, r.eta].map(|v| v.map(f64::to_bits));
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(bits(x), bits(y), "t = {}", x.t);
    }
}

/// The fault plan of the issue, in process: the controller late over ticks 0-20 (every
/// command of the start-up transient missing). The arm is within every bound of the scenario
/// over its bounds window.
#[test]
fn a_controller_late_over_ticks_0_to_20_ends_in_bounds() {
    let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .with_duration(2.0)
        .unwrap();
    let (rows, diverged) = run(&s, |k| k <= 20);
    assert_eq!(diverged, None);
    let b = &s.bounds;
    let [track, obs_q, obs_v] = errors_from(&rows, b.window_start_s);
    assert!(track <= b.tracking_error_rad, "{track:.3e}");
    assert!(obs_q <= b.observer_angle_error_rad, "{obs_q:.3e}");
    assert!(obs_v <= b.observer_velocity_error_rad_s, "{obs_v:.3e}");
}

/// Why the hold limit: holding the start-up transient's torque (about 1e7 N m) for the 10
/// ticks before the safe state throws the arm off by radians. With the limit lifted and the
/// old safe state (`gravity-damping`, which does not stop a fast arm), 20 commands missing
/// from tick 3 leave it more than a radian off its reference a second later; the brake
/// catches even that (within the bound a second later), and the hold limit alone is enough
/// with either.
#[test]
fn holding_the_transients_torque_is_what_throws_the_arm_off() {
    let text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .1;
    let with = |safety: &str| {
        Scenario::from_toml(&format!("{text}\n[safety]\n{safety}\n"), "safety")
            .unwrap()
            .with_duration(1.5)
            .unwrap()
    };
    let misses = |k: u64| (3..23).contains(&k);
    let s = with("hold_limit_n_m = [1e12, 1e12]\nsafe_mode = \"gravity-damping\"");
    let [track, ..] = errors_from(&run(&s, misses).0, 1.0);
    assert!(track > 1.0, "{track:.3e}");
    let bound = s.bounds.tracking_error_rad;
    for safety in [
        "hold_limit_n_m = [1e12, 1e12]",
        "safe_mode = \"gravity-damping\"",
        "",
    ] {
        let [track, ..] = errors_from(&run(&with(safety), misses).0, 1.0);
        assert!(track <= bound, "{safety}: {track:.3e}");
    }
}

/// Miss bursts in steady state (200 of every 1000 ticks missing for 1.5 s, each burst putting
/// the plant in its safe state): the integral estimate does not wind up for good (its integral
/// state z of (36), read back from the rows' eta^ = L (e_v + k2 e_q + k1 z), is within twice
/// its value at 0.5 s once the bursts are over) and the arm is back within the bounds half a
/// second later. During the bursts eta^ and z do rise: the brake stops the arm while the
/// reference moves on (up to 1 rad/s), so each re-entry starts about 0.02 rad off, and (36)
/// answers that error through its proportional terms (eta^ up to 6.8e3 N m) and integrates it
/// over the law's 1 ms correction (z up to 14 times its 0.5 s value); with `gravity-damping`
/// (the arm coasting on) eta^ stayed within twice its 0.5 s value.
#[test]
fn miss_bursts_in_steady_state_do_not_wind_up_and_recover() {
    let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .with_duration(3.0)
        .unwrap();
    let missed = |k: u64| (5_000..20_000).contains(&k) && k % 1000 < 200;
    let (rows, diverged) = run(&s, missed);
    assert_eq!(diverged, None);
    let g = s.controller.gains;
    let l = 100.0; // the scenario's l_n_m_s_per_rad
    let z = |r: &Row<JOINTS>| {
        let (e_q, e_v) = (r.qhat - r.qr, r.dqhat - r.dqr);
        ((r.eta / l - e_v - e_q * g.k2) / g.k1).abs().max()
    };
    let (z_at_half_s, z_after) = (z(&rows[5_000]), z(&rows[25_000]));
    assert!(
        z_after <= 2.0 * z_at_half_s,
        "z wound up to {z_after:.3e} at 2.5 s (at 0.5 s: {z_at_half_s:.3e})"
    );
    let b = &s.bounds;
    let [track, obs_q, obs_v] = errors_from(&rows, 2.5);
    assert!(track <= b.tracking_error_rad, "{track:.3e}");
    assert!(obs_q <= b.observer_angle_error_rad, "{obs_q:.3e}");
    assert!(obs_v <= b.observer_velocity_error_rad_s, "{obs_v:.3e}");
}

/// A dense burst (`MissBurst`: about half the commands of 0.5 s missing, in stretches of up to
/// 400 ticks, late, rejected, skipped or every other one) from `start_s`: the run never
/// diverges and is within every bound of the scenario over [end of burst + 2 s, + 2.5 s]
/// (0.5 s was not enough for every scenario: the errors decay with a time constant of about a
/// second in one of them, see
/// [`a_burst_in_the_lyapunov_p2x2_start_up_needs_more_than_half_a_second`]).
fn a_dense_burst_recovers(s: &Scenario, seed: u64, start_s: f64) {
    let s = s.clone().with_duration(start_s + 3.0).unwrap();
    let burst = MissBurst::seeded(seed, (start_s / s.h).round() as u64, 5_000);
    let mut rows = Vec::new();
    let o = simulate_fates(&s, |k| burst.fate(k), |r| rows.push(*r));
    let name = &s.source;
    assert_eq!(o.diverged_at, None, "{name}: burst {seed} at {start_s} s");
    let b = &s.bounds;
    let [track, obs_q, obs_v] = errors_from(&rows, start_s + 2.5);
    assert!(
        track <= b.tracking_error_rad
            && obs_q <= b.observer_angle_error_rad
            && obs_v <= b.observer_velocity_error_rad_s,
        "{name}: burst {seed} at {start_s} s ({} of 5000 missing): errors from 2 s after it {track:.3e} rad, {obs_q:.3e} rad, {obs_v:.3e} rad/s",
        burst.missing()
    );
}

/// Bursts that lost the arm with the old safe state (`gravity-damping`: a joint that the
/// law's 1e6 N m correction set turning at about 100 rad/s ran on for hundreds of radians):
/// the default scenario's seeds 11 and 96 of `examples/miss_bursts.rs` over the start-up
/// transient, 540 from 1.5 s (and 116 from 1.5 s, out of the observer's velocity bound 0.5 s
/// after it). With the brake they recover.
#[test]
fn dense_bursts_that_lost_the_arm_recover_default_scenario() {
    let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO).unwrap();
    for (seed, start_s) in LOST {
        a_dense_burst_recovers(&s, seed, start_s);
    }
    a_dense_burst_recovers(&s, 116, 1.5);
}

/// The default scenario's bursts (seed, start) that lost the arm with `gravity-damping`.
const LOST: [(u64, f64); 3] = [(11, 0.0), (96, 0.0), (540, 1.5)];

/// The same bursts with the old safe state lose the arm (so the brake is what holds it).
#[test]
fn with_gravity_damping_the_same_bursts_lose_the_arm() {
    let text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .1;
    let old = format!("{text}\n[safety]\nsafe_mode = \"gravity-damping\"\n");
    for (seed, start_s) in LOST {
        let s = Scenario::from_toml(&old, "gravity-damping")
            .unwrap()
            .with_duration(start_s + 1.5)
            .unwrap();
        let burst = MissBurst::seeded(seed, (start_s / s.h).round() as u64, 5_000);
        let mut rows = Vec::new();
        simulate_fates(&s, |k| burst.fate(k), |r| rows.push(*r));
        let [track, ..] = errors_from(&rows, start_s + 1.0);
        assert!(track > 1.0, "seed {seed} at {start_s} s: {track:.3e} rad");
    }
}

/// The property test's counterexample (a fresh-clone CI run, 17 December 2026): a burst over
/// `paper-mismatch-lyapunov-p2x2`'s start-up, from 0.212 s, left the observer's velocity error
/// at 1.1-1.7e-2 rad/s (bound 1e-2) half a second after it; the arm itself was 4e-5 rad off
/// and nothing diverged. The error decays with a time constant of about a second (1.7e-2,
/// 1.3e-2, 9.5e-3, 2.8e-3 rad/s from 0.5, 1, 1.5 and 2.5 s after the burst; 2.5e-4 without
/// it): within every bound from 2 s after the burst.
#[test]
fn a_burst_in_the_lyapunov_p2x2_start_up_needs_more_than_half_a_second() {
    let s = Scenario::load("paper-mismatch-lyapunov-p2x2").unwrap();
    let (seed, start_s) = (2_808_804_213_391_868_278, 0.212);
    let short = s.clone().with_duration(start_s + 1.5).unwrap();
    let burst = MissBurst::seeded(seed, (start_s / s.h).round() as u64, 5_000);
    let mut rows = Vec::new();
    simulate_fates(&short, |k| burst.fate(k), |r| rows.push(*r));
    let [_, _, obs_v] = errors_from(&rows, start_s + 1.0);
    assert!(
        obs_v > short.bounds.observer_velocity_error_rad_s,
        "{obs_v:.3e}"
    );
    a_dense_burst_recovers(&s, seed, start_s);
}

proptest::proptest! {
    // A fixed seed: the same 24 bursts on every run (a fresh seed per run found the
    // counterexample above once in CI; a test's verdict must not change from run to run).
    // Change the seed to explore further.
    #![proptest_config(proptest::prelude::ProptestConfig {
        cases: 24,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x6e6d_7063_0009),
        failure_persistence: None,
        ..proptest::prelude::ProptestConfig::default()
    })]

    /// Any dense burst, anywhere in the first 2 s (the start-up transient included), over any
    /// built-in scenario: no divergence, and back within the bounds 2 s after it. Except
    /// `paper-mismatch-lyapunov`, which diverges by itself at 0.094 s (the literal P of (35),
    /// the paper's own finding), no miss needed.
    #[test]
    fn any_dense_burst_recovers(
        seed in proptest::prelude::any::<u64>(),
        start_ms in 0u64..2000,
        which in 0usize..nmpc_core::scenario::BUILTIN.len(),
    ) {
        let s = Scenario::load(nmpc_core::scenario::BUILTIN[which].0).unwrap();
        let alone = simulate(&s.clone().with_duration(0.2).unwrap(), |_| {});
        proptest::prop_assume!(alone.diverged_at.is_none());
        a_dense_burst_recovers(&s, seed, start_ms as f64 * 1e-3);
    }
}
