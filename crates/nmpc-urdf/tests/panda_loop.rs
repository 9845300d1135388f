//! The paper's method on the 7-joint Panda of `models/panda.urdf` (fingers locked), in
//! simulation and as pure math: nmpc-core's n-joint observer and controller stages
//! (`njoint`), the loop of docs/design.md section 5 at 10 kHz with the paper's gains, the true
//! arm integrated by RK4 (10 substeps of h/10) on the tree's forward dynamics. No torque
//! limits (issue 24 item 6 adds them): this checks the math for n = 7, not an actuator.

use std::path::PathBuf;

use nmpc_core::controller::NmpcGains;
use nmpc_core::njoint::{
    Arm, ControllerStage, Estimator, EstimatorLaw, Gains, JointVector, Nmpc, Observer,
    ObserverStage, State, Trajectory, TreeDynamics,
};
use nmpc_core::rbd::Model;
use nmpc_core::reference::Reference;

const H: f64 = 1e-4;
const FINGERS: [(&str, f64); 2] = [("panda_finger_joint1", 0.02), ("panda_finger_joint2", 0.02)];

fn locks() -> Vec<(String, f64)> {
    FINGERS.iter().map(|(n, v)| (n.to_string(), *v)).collect()
}

fn panda_text() -> String {
    let file = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/panda.urdf");
    std::fs::read_to_string(file).unwrap()
}

/// The Panda, or with `payload_kg` more on its hand 8 cm out along the hand's z.
fn panda(payload_kg: f64) -> Model {
    let mut spec = nmpc_urdf::spec_from_str(&panda_text(), "panda.urdf").unwrap();
    let hand = spec
        .links
        .iter_mut()
        .find(|l| l.name == "panda_hand")
        .unwrap();
    let i = hand.inertial.as_mut().unwrap();
    let m0 = i.mass;
    let z0 = i.origin.xyz[2];
    i.mass = m0 + payload_kg;
    i.origin.xyz[2] = (m0 * z0 + payload_kg * 0.08) / i.mass;
    Model::build(&spec, &locks()).unwrap()
}

/// One period of the true arm with `tau` held: classical RK4, 10 substeps (a state the
/// dynamics cannot take, a non-finite one, gives NaN).
fn advance(arm: &mut TreeDynamics, q: &mut JointVector, v: &mut JointVector, tau: &JointVector) {
    let dt = H / 10.0;
    let mut acc = |q: &JointVector, v: &JointVector| {
        let mut a = JointVector::zeros();
        if !arm.forward_dynamics(q, v, tau, &mut a) {
            a.fill(f64::NAN);
        }
        a
    };
    for _ in 0..10 {
        let a1 = acc(q, v);
        let (q2, v2) = (*q + *v * (0.5 * dt), *v + a1 * (0.5 * dt));
        let a2 = acc(&q2, &v2);
        let (q3, v3) = (*q + v2 * (0.5 * dt), *v + a2 * (0.5 * dt));
        let a3 = acc(&q3, &v3);
        let (q4, v4) = (*q + v3 * dt, *v + a3 * dt);
        let a4 = acc(&q4, &v4);
        *q += (*v + (v2 + v3) * 2.0 + v4) * (dt / 6.0);
        *v += (a1 + (a2 + a3) * 2.0 + a4) * (dt / 6.0);
    }
}

struct Outcome {
    /// max |q - qr| over the last half of the run, rad.
    late_error: f64,
    /// max |u| over the run, N m.
    max_torque: f64,
    /// The tick at which |q| passed 1e3 rad or stopped being finite.
    diverged_at: Option<u64>,
}

/// Runs `ticks` ticks of the loop: the observer starts 0.01 rad off on every joint, the
/// reference is a sine of 0.3 rad at 1 rad/s on every joint, `disturbance` N m act on every
/// joint from 0.1 s on.
fn run(payload_kg: f64, law: EstimatorLaw, disturbance: f64, ticks: u64) -> Outcome {
    let nominal = panda(0.0);
    let n = nominal.nv();
    assert_eq!(n, 7);
    let mut plant = TreeDynamics::new(panda(payload_kg));
    let only = |x: f64| JointVector::from_fn(|i, _| if i < n { x } else { 0.0 });
    let mut obs = ObserverStage {
        arm: TreeDynamics::new(nominal.clone()),
        observer: Observer::uniform(n, 1e4, 1e8),
        x: State {
            q: only(0.01),
            v: JointVector::zeros(),
        },
        y_prev: None,
        h: H,
    };
    let mut ctl = ControllerStage::new(
        TreeDynamics::new(nominal),
        Nmpc {
            gains: Gains::uniform(n, NmpcGains::from_horizon(1e-3)),
            torque_limit: None,
        },
        Estimator::new(n, law),
        Trajectory::Paper(Reference::Sine {
            amplitude: only(0.3),
            omega: 1.0,
        }),
        H,
    );
    let (mut q, mut v, mut ue) = (
        JointVector::zeros(),
        JointVector::zeros(),
        JointVector::zeros(),
    );
    let mut out = Outcome {
        late_error: 0.0,
        max_torque: 0.0,
        diverged_at: None,
    };
    for k in 0..ticks {
        let t = k as f64 * H;
        let x = obs.update(&q, &ue);
        let c = ctl.update(k, t, &x);
        out.max_torque = out.max_torque.max(c.torque.u.amax());
        if k >= ticks / 2 {
            out.late_error = out.late_error.max((q - c.reference.q).amax());
        }
        let b = if t >= 0.1 {
            only(disturbance)
        } else {
            JointVector::zeros()
        };
        advance(&mut plant, &mut q, &mut v, &(c.torque.u + b));
        if !q.iter().all(|v| v.is_finite() && v.abs() < 1e3) {
            out.diverged_at = Some(k);
            return out;
        }
        ue = c.torque.u + c.eta;
    }
    out
}

#[test]
fn the_papers_loop_tracks_on_the_seven_joint_panda() {
    let out = run(0.0, EstimatorLaw::None, 0.0, 4000);
    assert_eq!(out.diverged_at, None);
    eprintln!(
        "nominal: late error {:e} rad, max torque {:.1} N m",
        out.late_error, out.max_torque
    );
    assert!(out.late_error < 1e-6, "{:e}", out.late_error);
}

/// The integral law (36) per joint. With one L for all, the paper's L = 100 I, the Panda's
/// loop diverges within its first 10 ms (at tick 28): eta^ = L s with
/// s = e_v + k2 e_q + k1 z obeys D0 s' = b - L s, a pole at -l_i / D0_ii, about -2e4 1/s on
/// the wrist (D0_ii about 5e-3 kg m^2): |lambda| h = 2, beyond the tick. The two-link arm's
/// D0 of 1-10 kg m^2 puts the same L's pole at -10 to -100 1/s. So here
/// l_i = 200 1/s x D0_ii at the start.
#[test]
fn the_integral_estimator_removes_a_payload_and_a_disturbance_on_the_panda() {
    let nominal = panda(0.0);
    let n = nominal.nv();
    let mut data = nmpc_core::rbd::Data::new(&nominal);
    nmpc_core::rbd::crba(&nominal, &mut data, &[0.0; 7]);
    let l = JointVector::from_fn(|i, _| if i < n { 200.0 * data.m[(i, i)] } else { 0.0 });
    let law = EstimatorLaw::Integral {
        l,
        gains: Gains::uniform(n, NmpcGains::from_horizon(1e-3)),
    };
    let without = run(1.0, EstimatorLaw::None, 2.0, 4000);
    let with = run(1.0, law, 2.0, 4000);
    assert_eq!((without.diverged_at, with.diverged_at), (None, None));
    eprintln!(
        "1 kg payload, 2 N m from 0.1 s: late error {:e} rad without an estimator, {:e} with the integral one (l = {:?}); max torque {:.1} N m",
        without.late_error, with.late_error, &l.as_slice()[..n], with.max_torque
    );
    assert!(with.late_error < without.late_error / 10.0);
    let paper = EstimatorLaw::Integral {
        l: JointVector::from_fn(|i, _| if i < n { 100.0 } else { 0.0 }),
        gains: Gains::uniform(n, NmpcGains::from_horizon(1e-3)),
    };
    let uniform = run(1.0, paper, 2.0, 4000);
    eprintln!(
        "the paper's L = 100 I: diverged at tick {:?}",
        uniform.diverged_at
    );
    assert!(
        uniform.diverged_at.is_some_and(|k| k < 100),
        "{:?}",
        uniform.diverged_at
    );
}
