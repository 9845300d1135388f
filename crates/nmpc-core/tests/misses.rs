//! No deadline miss at any tick, the start-up transient included, can make a built-in
//! scenario diverge: the plant's answer to a missing command (hold the last valid torque while
//! it is within the hold limit, else its safe state) and the controller's rule (no
//! integration against a command the plant did not apply), run in process with the commands
//! of chosen ticks missing ([`simulate_with_misses`]). In process and on the tick index, so
//! no host can make these fail or pass.

use nmpc_core::sim::{simulate, simulate_with_misses};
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
/// ticks before the safe state throws the arm off by radians. With the limit lifted, 20
/// commands missing from tick 3 leave it more than a radian off its reference a second later.
#[test]
fn holding_the_transients_torque_is_what_throws_the_arm_off() {
    let text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .1;
    let no_limit = format!("{text}\n[safety]\nhold_limit_n_m = [1e12, 1e12]\n");
    let s = Scenario::from_toml(&no_limit, "no-hold-limit")
        .unwrap()
        .with_duration(1.5)
        .unwrap();
    let (rows, _) = run(&s, |k| (3..23).contains(&k));
    let [track, ..] = errors_from(&rows, 1.0);
    assert!(track > 1.0, "{track:.3e}");
    // The same misses with the default hold limit: within the bound.
    let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .with_duration(1.5)
        .unwrap();
    let (rows, _) = run(&s, |k| (3..23).contains(&k));
    assert!(errors_from(&rows, 1.0)[0] <= s.bounds.tracking_error_rad);
}

/// Miss bursts in steady state (200 of every 1000 ticks missing for 1.5 s, each burst putting
/// the plant in its safe state): the integral estimate does not wind up (eta^ stays within
/// a few times its start-up value) and the arm is back within the bounds half a second later.
#[test]
fn miss_bursts_in_steady_state_do_not_wind_up_and_recover() {
    let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO)
        .unwrap()
        .with_duration(3.0)
        .unwrap();
    let (rows, diverged) = run(&s, |k| (5_000..20_000).contains(&k) && k % 1000 < 200);
    assert_eq!(diverged, None);
    let eta_at_half_s = rows[5_000].eta.abs().max();
    let eta_max = rows[5_000..20_000]
        .iter()
        .map(|r| r.eta.abs().max())
        .fold(0.0, f64::max);
    assert!(
        eta_max <= 2.0 * eta_at_half_s,
        "eta^ wound up to {eta_max:.3e} (at 0.5 s: {eta_at_half_s:.3e})"
    );
    let b = &s.bounds;
    let [track, obs_q, obs_v] = errors_from(&rows, 2.5);
    assert!(track <= b.tracking_error_rad, "{track:.3e}");
    assert!(obs_q <= b.observer_angle_error_rad, "{obs_q:.3e}");
    assert!(obs_v <= b.observer_velocity_error_rad_s, "{obs_v:.3e}");
}
