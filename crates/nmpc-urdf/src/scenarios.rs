//! The built-in scenarios of an arm from its URDF (issue 24 item 7): the 7-joint Panda of
//! `models/panda.urdf` (fingers locked) with actuators as real as the Panda's, run by
//! nmpc-core's n-joint loop ([`ArmLoop`]). Built in Rust, not TOML, for now: the
//! two-link scenarios' file format has no n-joint keys yet.
//!
//! What every Panda scenario shares, and why:
//! - The actuators: 87 N m on joints 1-4, 12 N m on 5-7 (the URDF's effort), 1000 N m/s
//!   on every joint (the datasheet's torque rate); the estimates saturated to the URDF's
//!   position and velocity limits. The actuators hold the arm's gravity torque (as the
//!   controller's model knows it) at the start, at the ready pose.
//! - The law's horizon T = 20 ms (10), not the paper's 1 ms: with k1 = 3.3e6 the answer to
//!   a 1 mrad error is thousands of N m/s, and a 0.1 N m step per tick cannot follow it.
//!   T = 20 ms puts the error's poles at -62 +- 66i 1/s.
//! - The paper's observer (eps = 1e-4), started 0.05 rad off on every joint: it peaks.
//! - The integral estimator (36) per joint, l_i = 200 1/s x D0_ii at the ready pose (a
//!   pole of -200 1/s on every joint, |lambda| h = 0.02): one L for all would put the
//!   light wrist's pole beyond the tick (panda_loop.rs). Its eta^ is bounded to the torque
//!   limits: an estimate beyond them could not be countered.
//! - A 1 kg payload on the hand, 8 cm out along its z, that the controller's model does
//!   not know, and a disturbance of 2 N m on every joint, as the paper's 10 N m on its
//!   arm of 10 kg links.

use nmpc_core::controller::NmpcGains;
use nmpc_core::disturbance::{Disturbance, Pulse};
use nmpc_core::njoint::{
    friction_from_model, Actuator, ArmLoop, ControllerStage, Estimator, EstimatorLaw, Gains,
    JointVector, Nmpc, Observer, ObserverStage, PlantStage, State, StateBounds, Trajectory,
    TreeDynamics,
};
use nmpc_core::rbd::{self, Data, Model};
use nmpc_core::scenario::Bounds;

use crate::UrdfError;

/// The project's Panda (see the file's comment for its sources).
pub const PANDA_URDF: &str = include_str!("../../../models/panda.urdf");
/// The Panda's torque-rate limit, N m/s.
pub const PANDA_RATE_N_M_S: f64 = 1000.0;
/// The Panda's "ready" pose, inside every joint's range.
pub const PANDA_READY: [f64; 7] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];
/// The law's horizon, s.
pub const PANDA_HORIZON_S: f64 = 0.02;
/// The control period, s (10 kHz).
pub const H: f64 = 1e-4;

/// How a Panda loop is set up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PandaSetup {
    /// qr(t).
    pub reference: Trajectory,
    /// The payload on the hand the controller's model does not know, kg.
    pub payload_kg: f64,
    /// The disturbance on every joint, N m, from `disturbance_from_s` on.
    pub disturbance_n_m: f64,
    /// When the disturbance starts, s.
    pub disturbance_from_s: f64,
    /// The Panda's actuators and the physical set (else the paper's: neither).
    pub limited: bool,
    /// The loop stalls for 10 ms from this time, s.
    pub stall_at_s: Option<f64>,
}

/// A built-in arm scenario, ready to run.
#[derive(Debug, Clone)]
pub struct ArmScenario {
    /// Its name.
    pub name: &'static str,
    /// One line on what it shows.
    pub description: &'static str,
    /// The model file it loads.
    pub model_file: &'static str,
    /// The joints' names, in the loop's order.
    pub joints: Vec<String>,
    /// Length of the run, s.
    pub duration_s: f64,
    /// Period h, s.
    pub h: f64,
    /// The bounds a run is held to (the window: from 1 s to the end).
    pub bounds: Bounds,
    /// The torque the actuators hold at the start.
    pub u0: JointVector,
    /// The loop at its start.
    pub arm_loop: ArmLoop<TreeDynamics>,
}

/// The built-in arm scenarios: name and description.
pub const BUILTIN: [(&str, &str); 2] = [
    (
        "panda-tracking",
        "7-joint Panda, swings on all joints from the ready pose, 1 kg payload unknown to the model, 2 N m from 0.5 s, integral estimator, Panda actuators (87/12 N m, 1000 N m/s)",
    ),
    (
        "panda-point-to-point",
        "7-joint Panda, a quintic move on all joints over 1.5 s, 1 kg payload unknown to the model, a 2 N m step at 2 s, integral estimator, Panda actuators",
    ),
];

/// The Panda (fingers locked at 0.02 m) with `payload_kg` more on its hand, 8 cm out along
/// the hand's z.
pub fn panda_model(payload_kg: f64) -> Result<Model, UrdfError> {
    let mut spec = crate::spec_from_str(PANDA_URDF, "models/panda.urdf")?;
    if let Some(i) = spec
        .links
        .iter_mut()
        .find(|l| l.name == "panda_hand")
        .and_then(|l| l.inertial.as_mut())
    {
        let (m0, z0) = (i.mass, i.origin.xyz[2]);
        i.mass = m0 + payload_kg;
        i.origin.xyz[2] = (m0 * z0 + payload_kg * 0.08) / i.mass;
    }
    let locks = [
        ("panda_finger_joint1".to_string(), 0.02),
        ("panda_finger_joint2".to_string(), 0.02),
    ];
    Model::build(&spec, &locks).map_err(|error| UrdfError::Model {
        path: "models/panda.urdf".to_string(),
        error,
    })
}

/// A vector of the capacity from the first entries `x`.
pub fn joints(x: &[f64]) -> JointVector {
    let mut v = JointVector::zeros();
    v.as_mut_slice()[..x.len()].copy_from_slice(x);
    v
}

/// The integral estimator (36) per joint: l_i = 200 1/s x D0_ii at the ready pose.
fn integral_law(nominal: &Model, gains: Gains) -> EstimatorLaw {
    let n = nominal.nv();
    let mut data = Data::new(nominal);
    rbd::crba(nominal, &mut data, &PANDA_READY);
    let l = JointVector::from_fn(|i, _| if i < n { 200.0 * data.m[(i, i)] } else { 0.0 });
    EstimatorLaw::Integral { l, gains }
}

/// The Panda's loop as `setup` says, and the torque its actuators hold at the start.
pub fn panda_loop(setup: &PandaSetup) -> Result<(ArmLoop<TreeDynamics>, JointVector), UrdfError> {
    let nominal = panda_model(0.0)?;
    let truth = panda_model(setup.payload_kg)?;
    let n = nominal.nv();
    let (actuator, bounds) = if setup.limited {
        (
            Actuator::from_model(&nominal, &[PANDA_RATE_N_M_S; 7]),
            StateBounds::from_model(&nominal, 0.0),
        )
    } else {
        (Actuator::unlimited(n), StateBounds::unbounded(n))
    };
    let q0 = joints(&PANDA_READY);
    let mut data = Data::new(&nominal);
    let u0 = joints(rbd::gravity(&nominal, &mut data, &PANDA_READY));
    let mut plant = PlantStage::new(TreeDynamics::new(truth.clone()), q0, actuator, u0, H);
    plant.friction = friction_from_model(&truth);
    plant.disturbance = Disturbance {
        pulses: vec![Pulse {
            torque: joints(&[setup.disturbance_n_m; 7]),
            start: setup.disturbance_from_s,
            end: f64::INFINITY,
        }],
    };
    let observer = ObserverStage {
        arm: TreeDynamics::new(nominal.clone()),
        observer: Observer::uniform(n, 1e4, 1e8),
        x: State {
            q: q0 + joints(&[0.05; 7]),
            v: JointVector::zeros(),
        },
        y_prev: None,
        h: H,
    };
    let gains = Gains::uniform(n, NmpcGains::from_horizon(PANDA_HORIZON_S));
    let nmpc = Nmpc {
        gains,
        torque_limit: None,
    };
    let estimator = Estimator::new(n, integral_law(&nominal, gains));
    let controller = ControllerStage::new(
        TreeDynamics::new(nominal),
        nmpc,
        estimator,
        setup.reference,
        H,
    )
    .with_actuator(actuator, bounds, u0);
    let stall = setup.stall_at_s.map(|s| {
        let k = (s / H).round() as u64;
        (k, k + 100)
    });
    let arm_loop = ArmLoop {
        plant,
        observer,
        controller,
        stall,
    };
    Ok((arm_loop, u0))
}

/// The swing every joint makes in `panda-tracking`: qr = ready + a (1 - cos w t).
pub fn panda_swing() -> Trajectory {
    Trajectory::Swing {
        center: joints(&PANDA_READY),
        amplitude: joints(&[0.3, 0.2, 0.3, 0.3, 0.4, 0.3, 0.5]),
        omega: joints(&[1.0, 1.3, 1.1, 0.9, 1.5, 1.2, 1.7]),
    }
}

/// The move of `panda-point-to-point`: from the ready pose by these offsets over 1.5 s
/// from 0.2 s.
pub fn panda_move() -> Trajectory {
    let from = joints(&PANDA_READY);
    Trajectory::Quintic {
        from,
        to: from + joints(&[0.8, 0.4, -0.6, 0.5, 1.0, -0.5, 1.2]),
        start: 0.2,
        duration: 1.5,
    }
}

/// The name and description of the built-in arm scenario `name`, without building it.
pub fn builtin_entry(name: &str) -> Option<(&'static str, &'static str)> {
    BUILTIN.iter().find(|(n, _)| *n == name).copied()
}

/// The built-in arm scenario `name`, or `None` when there is none of that name.
pub fn builtin(name: &str) -> Option<Result<ArmScenario, UrdfError>> {
    let (name, description) = builtin_entry(name)?;
    let setup = match name {
        "panda-tracking" => PandaSetup {
            reference: panda_swing(),
            payload_kg: 1.0,
            disturbance_n_m: 2.0,
            disturbance_from_s: 0.5,
            limited: true,
            stall_at_s: None,
        },
        _ => PandaSetup {
            reference: panda_move(),
            payload_kg: 1.0,
            disturbance_n_m: 2.0,
            disturbance_from_s: 2.0,
            limited: true,
            stall_at_s: None,
        },
    };
    // A step inside the bounds window moves the light wrist (D0_77 k1 about 80 N m/rad)
    // by 7e-3 rad for 2 N m before eta^ takes it: the move's bound is 1e-2 rad. The
    // swing's disturbance starts before the window.
    let tracking_error_rad = if name == "panda-tracking" { 2e-3 } else { 1e-2 };
    Some(panda_loop(&setup).map(|(arm_loop, u0)| {
        ArmScenario {
            name,
            description,
            model_file: "models/panda.urdf",
            joints: arm_loop
                .controller
                .arm
                .model()
                .joints()
                .iter()
                .map(|j| j.name.clone())
                .collect(),
            duration_s: 6.0,
            h: H,
            bounds: Bounds {
                window_start_s: 1.0,
                window_end_s: 6.0,
                tracking_error_rad,
                observer_angle_error_rad: 1e-3,
                observer_velocity_error_rad_s: 0.1,
                divergence_limit: 1e6,
            },
            u0,
            arm_loop,
        }
    }))
}
