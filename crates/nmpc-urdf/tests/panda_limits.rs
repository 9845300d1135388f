//! The paper's method on the 7-joint Panda of `models/panda.urdf` with actuators as real as
//! the Panda's (issue 24 item 6): 87 N m on joints 1-4, 12 N m on 5-7 (the URDF's effort),
//! 1000 N m/s on every joint. In-process, pure math: nmpc-core's n-joint plant, observer
//! and controller stages (`njoint`) in the order of docs/design.md section 5 at 10 kHz; the true
//! arm carries a payload the controller's model does not know and a disturbance as in the
//! paper; the observer starts off the arm and peaks, as the paper's does.

use nmpc_core::njoint::{TorqueMeter, MAX_JOINTS};
use nmpc_urdf::arm_file::{Actuators, ReferenceSection};
use nmpc_urdf::scenarios::{builtin_file, from_shipped, H};

/// The Panda's torque rate, N m/s (`models/panda-tracking.toml`).
const RATE: f64 = 1000.0;

/// What a run measured.
#[derive(Debug, Default)]
struct Outcome {
    /// max |q - qr| per joint over the last `window_s` of the run, rad.
    late_error: [f64; MAX_JOINTS],
    /// max |q - qr| over all joints per 10 ms from the stall on, rad.
    error_trace: Vec<f64>,
    /// max |u_i| applied per joint, N m.
    max_torque: [f64; MAX_JOINTS],
    /// max |u_i(t_k) - u_i(t_{k-1})| / h per joint, N m/s.
    max_rate: [f64; MAX_JOINTS],
    /// The share of ticks on which each joint's command saturated (the controller's count).
    share: [f64; MAX_JOINTS],
    /// The share of ticks the plant's actuators cut a command (0: the controller commands
    /// what they can give).
    plant_share: [f64; MAX_JOINTS],
    /// max |u_0 - u(start)| over the joints: the first command's step from the torque
    /// the actuators held, N m.
    first_step: f64,
}

/// The loop's options.
struct Setup {
    reference: ReferenceSection,
    seconds: f64,
    /// The loop stalls over [start, start + 10 ms).
    stall_at: Option<f64>,
    window_s: f64,
    /// The Panda's actuators and the physical set (else the paper's: neither).
    limited: bool,
}

/// Runs the loop of `panda-tracking` (a 1 kg payload unknown to the model, 2 N m on every
/// joint from 0.5 s) with the reference, actuators and stall `setup` says.
fn run(setup: &Setup) -> Outcome {
    let mut file = builtin_file("panda-tracking").unwrap().unwrap();
    file.reference = setup.reference.clone();
    if !setup.limited {
        file.arm.actuators = Actuators::Unlimited;
        file.arm.torque_rate_limit_n_m_s = None;
    }
    let scenario = from_shipped(&file, "panda-tracking").unwrap();
    let (mut arm, u0) = (scenario.arm_loop, scenario.u0);
    arm.stall = setup.stall_at.map(|s| {
        let k = (s / H).round() as u64;
        (k, k + 100)
    });
    assert_eq!(RATE, file.arm.torque_rate_limit_n_m_s.unwrap_or(RATE));
    if setup.limited {
        let limit = &arm.plant.actuator.torque_limit.as_slice()[..7];
        assert_eq!(limit, [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]);
    }
    let mut out = Outcome::default();
    let ticks = (setup.seconds / H).round() as u64;
    let late = ticks - (setup.window_s / H).round() as u64;
    let mut meter = TorqueMeter::new(u0, H);
    let diverged = arm.run(ticks, 1e3, |tick| {
        let u = tick.applied.u;
        meter.push(&u);
        if tick.k == 0 {
            out.first_step = (u - u0).amax();
        }
        let e = tick.q - tick.reference.q;
        for i in 0..7 {
            assert!(
                e[i].abs() < 1.0,
                "joint {i} at tick {}: error {}",
                tick.k,
                e[i]
            );
            if tick.k >= late {
                out.late_error[i] = out.late_error[i].max(e[i].abs());
            }
        }
        if let Some(s) = setup.stall_at {
            let slot = ((tick.t - s) / 0.01).floor();
            if slot >= 0.0 && !tick.stalled {
                let slot = slot as usize;
                out.error_trace
                    .resize(out.error_trace.len().max(slot + 1), 0.0);
                out.error_trace[slot] = out.error_trace[slot].max(e.amax());
            }
        }
    });
    assert_eq!(diverged, None);
    out.max_torque = meter.max_torque;
    out.max_rate = meter.max_rate;
    for i in 0..MAX_JOINTS {
        out.share[i] = arm.controller.saturation.share(i);
        out.plant_share[i] = arm.plant.saturation.share(i);
    }
    out
}

fn swing() -> ReferenceSection {
    builtin_file("panda-tracking").unwrap().unwrap().reference
}

fn quintic_move() -> ReferenceSection {
    builtin_file("panda-point-to-point")
        .unwrap()
        .unwrap()
        .reference
}

/// Every torque within its limit, every step within rate x h (to the rounding of
/// `prev + rate h`).
fn assert_within_limits(out: &Outcome) {
    let limit = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0];
    for (i, lim) in limit.iter().enumerate() {
        let (torque, rate) = (out.max_torque[i], out.max_rate[i]);
        assert!(torque <= *lim, "joint {i}: {torque} N m");
        assert!(rate <= RATE * (1.0 + 1e-9), "joint {i}: {rate} N m/s");
    }
    // The controller commands what the actuators can give: they never cut a command.
    assert!(
        out.plant_share.iter().all(|&s| s == 0.0),
        "{:?}",
        out.plant_share
    );
}

#[test]
fn the_panda_tracks_smooth_references_within_its_actuators_limits() {
    let out = run(&Setup {
        reference: swing(),
        seconds: 3.0,
        stall_at: None,
        window_s: 1.0,
        limited: true,
    });
    eprintln!("{out:#?}");
    assert_within_limits(&out);
    // The observer's peaking is cut by the physical set and the actuators: the first
    // command is the held gravity torque plus one rate step at most.
    assert!(
        out.first_step <= RATE * H * (1.0 + 1e-9),
        "{}",
        out.first_step
    );
    for i in 0..7 {
        assert!(
            out.late_error[i] < 2e-3,
            "joint {i}: late error {:e} rad",
            out.late_error[i]
        );
        assert!(
            out.share[i] < 0.05,
            "joint {i} saturated on {:.1}% of ticks",
            100.0 * out.share[i]
        );
    }
    // It did saturate at the start (the observer's peaking, held to the rate limit).
    assert!(out.share.iter().any(|&s| s > 0.0));
}

#[test]
fn a_quintic_move_with_a_step_disturbance_settles_within_limits() {
    let out = run(&Setup {
        reference: quintic_move(),
        seconds: 3.0,
        stall_at: None,
        window_s: 0.5,
        limited: true,
    });
    eprintln!("{out:#?}");
    assert_within_limits(&out);
    for i in 0..7 {
        assert!(
            out.late_error[i] < 1e-3,
            "joint {i}: late error {:e} rad",
            out.late_error[i]
        );
    }
}

/// A 10 ms stall (the plant's view frozen) gives no torque beyond the limits, and the
/// tracking error is back within its bound within 100 ms after it.
#[test]
fn a_ten_millisecond_stall_stays_within_limits_and_recovers() {
    let stall = 1.5;
    let out = run(&Setup {
        reference: swing(),
        seconds: 2.0,
        stall_at: Some(stall),
        window_s: 0.3,
        limited: true,
    });
    eprintln!("{out:#?}");
    assert_within_limits(&out);
    // Slot 0 is the stall; slots 1..=10 the 100 ms after it; the bound is the one the
    // tracking test holds.
    let after = &out.error_trace[11..];
    assert!(after.iter().all(|&e| e < 2e-3), "{:?}", out.error_trace);
}

/// The same loop with the paper's unlimited actuators and raw estimates: the observer's
/// peaking goes to the torque, far beyond what a Panda's joints give. What the limits cure.
#[test]
fn without_the_actuator_model_the_peaking_reaches_the_torque() {
    let out = run(&Setup {
        reference: swing(),
        seconds: 0.2,
        stall_at: None,
        window_s: 0.1,
        limited: false,
    });
    eprintln!(
        "unlimited: max torque per joint {:?} N m",
        &out.max_torque[..7]
    );
    assert!(out.max_torque[..4].iter().any(|&u| u > 10.0 * 87.0));
    assert!(out.max_rate[..7].iter().all(|&r| r > 10.0 * RATE));
}
