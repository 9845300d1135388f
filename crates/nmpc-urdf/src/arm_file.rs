//! An arm scenario file: the paper's controller on the arm of a URDF file, the references
//! named per joint (`launch simulate|run --scenario FILE [--urdf URDF]`). TOML, every key
//! checked, units in the keys' names, the two-link files' names where they mean the same.
//!
//! ```toml
//! name = "my-arm"
//! duration_s = 4.0
//! [arm]
//! urdf = "my-arm.urdf"              # beside this file; `--urdf FILE` overrides it
//! locked_joints = { gripper = 0.0 } # fixed at a value, rad or m
//! actuators = "limited"             # the URDF's effort and limits; "unlimited": the paper's
//! torque_rate_limit_n_m_s = 1000.0  # every joint (a URDF has no torque rate)
//! [reference]                       # "swing", "quintic" or "sine", a value per joint
//! kind = "swing"
//! center_rad = [0.0, -0.5]
//! amplitude_rad = [0.2, 0.3]
//! omega_rad_s = [1.0, 1.5]
//! [controller]
//! horizon_s = 0.02
//! [observer]
//! ka_per_s = 1e4
//! kb_per_s2 = 1e8
//! [estimator]
//! kind = "integral"                 # l_i = pole_per_s x D0_ii at the start pose
//! pole_per_s = 200.0
//! [bounds]
//! window_start_s = 1.0
//! tracking_error_rad = 2e-3
//! observer_angle_error_rad = 1e-3
//! observer_velocity_error_rad_s = 0.1
//! ```
//!
//! A run's record keeps the file with the URDF in it (`urdf_text`), so that a replay
//! rebuilds the same arm wherever the files went.

use std::collections::BTreeMap;

use nmpc_core::controller::NmpcGains;
use nmpc_core::disturbance::{Disturbance, Pulse};
use nmpc_core::njoint::{
    friction_from_model, Actuator, ArmLoop, ControllerStage, Estimator, EstimatorLaw, Gains,
    JointVector, Nmpc, Observer, ObserverStage, PlantStage, State, StateBounds, Trajectory,
    TreeDynamics, MAX_JOINTS,
};
use nmpc_core::rbd::spec::RobotSpec;
use nmpc_core::rbd::{self, Data, Model};
use nmpc_core::reference::Reference;
use nmpc_core::scenario::Bounds;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::UrdfError;

/// The control period of an arm's loop, s (10 kHz).
pub const H: f64 = 1e-4;

/// An arm scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmFile {
    /// Its name (the run's folder `runs/<name>/...`).
    pub name: String,
    /// One line on what it shows.
    #[serde(default)]
    pub description: String,
    /// Length of the run, s.
    pub duration_s: f64,
    /// The arm and its actuators.
    pub arm: ArmSection,
    /// How the simulated arm (the plant process's truth) is integrated.
    #[serde(default)]
    pub plant: PlantSection,
    /// qr(t).
    pub reference: ReferenceSection,
    /// What the true arm carries that the controller's model does not know.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload: Option<PayloadSection>,
    /// b(t): pulses of torque on the joints.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub disturbance: Vec<DisturbanceSection>,
    /// The law (34).
    pub controller: ControllerSection,
    /// The observer (31).
    pub observer: ObserverSection,
    /// The disturbance estimator.
    pub estimator: EstimatorSection,
    /// What the monitor holds the run to.
    pub bounds: BoundsSection,
}

/// `[arm]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSection {
    /// The URDF file, relative to the scenario file's folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub urdf: Option<String>,
    /// The URDF itself (what a run's record keeps), instead of `urdf`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub urdf_text: Option<String>,
    /// Joints fixed at a value (rad or m): the tree treats them as fixed joints.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub locked_joints: BTreeMap<String, f64>,
    /// `limited`: the URDF's effort as each joint's torque limit (or
    /// `torque_limit_n_m`), `torque_rate_limit_n_m_s`, and the estimates saturated to the
    /// URDF's position and velocity limits; `unlimited`: the paper's actuators.
    pub actuators: Actuators,
    /// Torque limit per joint, N m, instead of the URDF's effort.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque_limit_n_m: Option<Vec<f64>>,
    /// Speed limit per joint, rad/s (m/s), instead of the URDF's velocity limit: the
    /// physical set the estimates are saturated to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_limit_rad_s: Option<Vec<f64>>,
    /// Torque-rate limit of every joint, N m/s (none: no rate limit).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque_rate_limit_n_m_s: Option<f64>,
    /// The arm's start pose, rad (default: the reference at t = 0), at rest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_q_rad: Option<Vec<f64>>,
}

/// `[plant]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSection {
    /// Classical RK4 steps of h / substeps per period (1 to 100).
    #[serde(default = "default_substeps")]
    pub substeps: u32,
}

impl Default for PlantSection {
    fn default() -> Self {
        Self {
            substeps: default_substeps(),
        }
    }
}

fn default_substeps() -> u32 {
    10
}

/// The actuators' kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Actuators {
    /// With limits.
    Limited,
    /// The paper's: none.
    Unlimited,
}

/// `[reference]`, one value per joint in the tree's order (`launch model FILE`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum ReferenceSection {
    /// qr_i = c_i + a_i (1 - cos(w_i t)): from c at rest.
    Swing {
        /// c, rad.
        center_rad: Vec<f64>,
        /// a, rad.
        amplitude_rad: Vec<f64>,
        /// w, rad/s.
        omega_rad_s: Vec<f64>,
    },
    /// From `from_rad` to `to_rad` on the quintic scaling over `[start_s, start_s +
    /// duration_s)`, at rest before and after.
    Quintic {
        /// The pose before, rad.
        from_rad: Vec<f64>,
        /// The pose after, rad.
        to_rad: Vec<f64>,
        /// When the move starts, s.
        start_s: f64,
        /// How long it takes, s.
        duration_s: f64,
    },
    /// The paper's qr_i = a_i sin(w t).
    Sine {
        /// a, rad.
        amplitude_rad: Vec<f64>,
        /// w, rad/s.
        omega_rad_s: f64,
    },
}

/// `[payload]`: a point mass on a link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadSection {
    /// The link it is on.
    pub link: String,
    /// Its mass, kg.
    pub mass_kg: f64,
    /// Where it is in the link's frame, m.
    pub at_m: [f64; 3],
}

/// `[[disturbance]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceSection {
    /// Torque per joint, N m.
    pub torque_n_m: Vec<f64>,
    /// Start (inclusive), s.
    pub start_s: f64,
    /// End (exclusive), s; none: to the run's end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_s: Option<f64>,
}

/// `[controller]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSection {
    /// The horizon T of (10), s.
    pub horizon_s: f64,
}

/// `[observer]`: the gains of (31), the same on every joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserverSection {
    /// ka, 1/s.
    pub ka_per_s: f64,
    /// kb, 1/s^2.
    pub kb_per_s2: f64,
    /// The observer's start: off the arm's start pose by this on every joint, rad.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_offset_rad: Option<f64>,
    /// Or its start pose itself, rad.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_q_rad: Option<Vec<f64>>,
}

/// `[estimator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum EstimatorSection {
    /// eta^ = 0.
    None,
    /// (36) with L diagonal: l_i = `pole_per_s` x D0_ii at the start pose (a pole at
    /// -pole_per_s on every joint), or `l_n_m_s_per_rad` as given.
    Integral {
        /// The pole, 1/s.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        pole_per_s: Option<f64>,
        /// L per joint.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        l_n_m_s_per_rad: Option<Vec<f64>>,
    },
}

/// `[bounds]`, checked over `[window_start_s, end of run]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundsSection {
    /// Start of the window, s.
    pub window_start_s: f64,
    /// max |q - qr|, rad.
    pub tracking_error_rad: f64,
    /// max |q - q^|, rad.
    pub observer_angle_error_rad: f64,
    /// max |q' - q'^|, rad/s.
    pub observer_velocity_error_rad_s: f64,
    /// A state beyond this is a divergence.
    #[serde(default = "default_divergence_limit")]
    pub divergence_limit: f64,
}

fn default_divergence_limit() -> f64 {
    1e6
}

/// Why an arm scenario file was refused.
#[derive(Debug, Error)]
pub enum ArmFileError {
    /// Not TOML of this format.
    #[error("{file}: {message}")]
    Parse {
        /// The file.
        file: String,
        /// What the TOML reader said (it names the key).
        message: String,
    },
    /// A key's value is out of its range.
    #[error("{file}: {key} = {value}: {why}")]
    Invalid {
        /// The file.
        file: String,
        /// The key.
        key: String,
        /// Its value.
        value: String,
        /// What it must be.
        why: String,
    },
    /// The arm's URDF was refused.
    #[error("{file}: {source}")]
    Urdf {
        /// The scenario file.
        file: String,
        /// Why.
        #[source]
        source: Box<UrdfError>,
    },
}

impl ArmFile {
    /// Parses `text` (from `file`).
    pub fn parse(text: &str, file: &str) -> Result<Self, ArmFileError> {
        toml::from_str(text).map_err(|e| ArmFileError::Parse {
            file: file.to_string(),
            message: e.to_string().trim_end().to_string(),
        })
    }

    /// The file as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("an arm file is TOML")
    }
}

/// Whether `text` is an arm scenario file (it has an `[arm]` table) rather than a
/// two-link one.
pub fn is_arm_file(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.get("arm").is_some_and(|a| a.is_table()))
}

/// Checks one key's value.
struct Check<'a> {
    file: &'a str,
}

impl Check<'_> {
    fn invalid(&self, key: &str, value: impl std::fmt::Debug, why: &str) -> ArmFileError {
        ArmFileError::Invalid {
            file: self.file.to_string(),
            key: key.to_string(),
            value: format!("{value:?}"),
            why: why.to_string(),
        }
    }

    fn positive(&self, key: &str, x: f64) -> Result<f64, ArmFileError> {
        if x.is_finite() && x > 0.0 {
            Ok(x)
        } else {
            Err(self.invalid(key, x, "must be a finite number above 0"))
        }
    }

    fn finite(&self, key: &str, x: f64) -> Result<f64, ArmFileError> {
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.invalid(key, x, "must be finite"))
        }
    }

    /// A value per joint: `n` finite numbers.
    fn joints(&self, key: &str, x: &[f64], model: &Model) -> Result<JointVector, ArmFileError> {
        let n = model.nv();
        if x.len() != n {
            let names: Vec<&str> = model.joints().iter().map(|j| j.name.as_str()).collect();
            return Err(self.invalid(
                key,
                x,
                &format!("needs {n} values, one per joint ({})", names.join(", ")),
            ));
        }
        if let Some(bad) = x.iter().find(|v| !v.is_finite()) {
            return Err(self.invalid(key, bad, "every value must be finite"));
        }
        let mut v = JointVector::zeros();
        v.as_mut_slice()[..n].copy_from_slice(x);
        Ok(v)
    }

    /// A value per joint, each above 0.
    fn positive_joints(
        &self,
        key: &str,
        x: &[f64],
        model: &Model,
    ) -> Result<JointVector, ArmFileError> {
        let v = self.joints(key, x, model)?;
        match x.iter().find(|x| **x <= 0.0) {
            Some(bad) => Err(self.invalid(key, bad, "every value must be above 0")),
            None => Ok(v),
        }
    }
}

/// The true arm: `spec` with the payload (a point mass) added to its link's inertia.
fn with_payload(
    spec: &RobotSpec,
    payload: &PayloadSection,
    check: &Check,
) -> Result<RobotSpec, ArmFileError> {
    let m = payload.mass_kg;
    if !(m.is_finite() && m >= 0.0) {
        return Err(check.invalid("payload.mass_kg", m, "must be a finite number, 0 or more"));
    }
    if let Some(bad) = payload.at_m.iter().find(|v| !v.is_finite()) {
        return Err(check.invalid("payload.at_m", bad, "every value must be finite"));
    }
    let mut spec = spec.clone();
    let Some(link) = spec.links.iter_mut().find(|l| l.name == payload.link) else {
        return Err(check.invalid(
            "payload.link",
            &payload.link,
            "no link of the URDF has this name",
        ));
    };
    let inertial = link.inertial.get_or_insert_with(Default::default);
    *inertial = inertial.with_point_mass(m, payload.at_m);
    Ok(spec)
}

/// qr(t) from `[reference]`.
fn trajectory(
    r: &ReferenceSection,
    model: &Model,
    check: &Check,
) -> Result<Trajectory, ArmFileError> {
    Ok(match r {
        ReferenceSection::Swing {
            center_rad,
            amplitude_rad,
            omega_rad_s,
        } => Trajectory::Swing {
            center: check.joints("reference.center_rad", center_rad, model)?,
            amplitude: check.joints("reference.amplitude_rad", amplitude_rad, model)?,
            omega: check.joints("reference.omega_rad_s", omega_rad_s, model)?,
        },
        ReferenceSection::Quintic {
            from_rad,
            to_rad,
            start_s,
            duration_s,
        } => Trajectory::Quintic {
            from: check.joints("reference.from_rad", from_rad, model)?,
            to: check.joints("reference.to_rad", to_rad, model)?,
            start: check.finite("reference.start_s", *start_s)?,
            duration: check.positive("reference.duration_s", *duration_s)?,
        },
        ReferenceSection::Sine {
            amplitude_rad,
            omega_rad_s,
        } => Trajectory::Paper(Reference::Sine {
            amplitude: check.joints("reference.amplitude_rad", amplitude_rad, model)?,
            omega: check.finite("reference.omega_rad_s", *omega_rad_s)?,
        }),
    })
}

/// The actuators and the physical set of `[arm]`.
fn actuators(
    arm: &ArmSection,
    model: &Model,
    check: &Check,
) -> Result<(Actuator, StateBounds), ArmFileError> {
    let n = model.nv();
    if arm.actuators == Actuators::Unlimited {
        if let Some(t) = &arm.torque_limit_n_m {
            return Err(check.invalid("arm.torque_limit_n_m", t, "needs actuators = \"limited\""));
        }
        if let Some(r) = arm.torque_rate_limit_n_m_s {
            return Err(check.invalid(
                "arm.torque_rate_limit_n_m_s",
                r,
                "needs actuators = \"limited\"",
            ));
        }
        if let Some(v) = &arm.velocity_limit_rad_s {
            return Err(check.invalid(
                "arm.velocity_limit_rad_s",
                v,
                "needs actuators = \"limited\"",
            ));
        }
        return Ok((Actuator::unlimited(n), StateBounds::unbounded(n)));
    }
    let rate = match arm.torque_rate_limit_n_m_s {
        Some(r) => check.positive("arm.torque_rate_limit_n_m_s", r)?,
        None => f64::INFINITY,
    };
    let rates = vec![rate; n];
    let actuator = match &arm.torque_limit_n_m {
        Some(t) => {
            let t = check.positive_joints("arm.torque_limit_n_m", t, model)?;
            Actuator::new(n, &t.as_slice()[..n], &rates)
        }
        None => Actuator::from_model(model, &rates),
    };
    let mut bounds = StateBounds::from_model(model, 0.0);
    if let Some(v) = &arm.velocity_limit_rad_s {
        let v = check.positive_joints("arm.velocity_limit_rad_s", v, model)?;
        bounds.v_max = v;
    }
    Ok((actuator, bounds))
}

/// The estimator law of `[estimator]` for the nominal model at the start pose `q0`.
fn estimator_law(
    e: &EstimatorSection,
    nominal: &Model,
    q0: &JointVector,
    gains: Gains,
    check: &Check,
) -> Result<EstimatorLaw, ArmFileError> {
    let n = nominal.nv();
    let (pole, l) = match e {
        EstimatorSection::None => return Ok(EstimatorLaw::None),
        EstimatorSection::Integral {
            pole_per_s,
            l_n_m_s_per_rad,
        } => (pole_per_s, l_n_m_s_per_rad),
    };
    let l = match (pole, l) {
        (Some(p), None) => {
            let p = check.positive("estimator.pole_per_s", *p)?;
            let mut data = Data::new(nominal);
            rbd::crba(nominal, &mut data, &q0.as_slice()[..n]);
            JointVector::from_fn(|i, _| if i < n { p * data.m[(i, i)] } else { 0.0 })
        }
        (None, Some(l)) => check.positive_joints("estimator.l_n_m_s_per_rad", l, nominal)?,
        _ => {
            return Err(check.invalid(
                "estimator",
                "integral",
                "give pole_per_s or l_n_m_s_per_rad, one of the two",
            ))
        }
    };
    Ok(EstimatorLaw::Integral { l, gains })
}

/// The bounds of `[bounds]`, the window to the run's end.
fn bounds(b: &BoundsSection, duration_s: f64, check: &Check) -> Result<Bounds, ArmFileError> {
    let start = b.window_start_s;
    if !(start.is_finite() && (0.0..duration_s).contains(&start)) {
        return Err(check.invalid(
            "bounds.window_start_s",
            start,
            "must be 0 or more and below duration_s",
        ));
    }
    Ok(Bounds {
        window_start_s: start,
        window_end_s: duration_s,
        tracking_error_rad: check.positive("bounds.tracking_error_rad", b.tracking_error_rad)?,
        observer_angle_error_rad: check.positive(
            "bounds.observer_angle_error_rad",
            b.observer_angle_error_rad,
        )?,
        observer_velocity_error_rad_s: check.positive(
            "bounds.observer_velocity_error_rad_s",
            b.observer_velocity_error_rad_s,
        )?,
        divergence_limit: check.positive("bounds.divergence_limit", b.divergence_limit)?,
    })
}

/// The observer's stage at its start.
fn observer_stage(
    o: &ObserverSection,
    nominal: &Model,
    q0: &JointVector,
    check: &Check,
) -> Result<ObserverStage<TreeDynamics>, ArmFileError> {
    let n = nominal.nv();
    let start = match (&o.initial_q_rad, o.initial_offset_rad) {
        (Some(q), None) => check.joints("observer.initial_q_rad", q, nominal)?,
        (None, off) => {
            let off = check.finite("observer.initial_offset_rad", off.unwrap_or(0.0))?;
            q0 + JointVector::from_fn(|i, _| if i < n { off } else { 0.0 })
        }
        (Some(_), Some(off)) => {
            return Err(check.invalid(
                "observer.initial_offset_rad",
                off,
                "give initial_offset_rad or initial_q_rad, not both",
            ))
        }
    };
    Ok(ObserverStage {
        arm: TreeDynamics::new(nominal.clone()),
        observer: Observer::uniform(
            n,
            check.positive("observer.ka_per_s", o.ka_per_s)?,
            check.positive("observer.kb_per_s2", o.kb_per_s2)?,
        ),
        x: State {
            q: start,
            v: JointVector::zeros(),
        },
        y_prev: None,
        h: H,
    })
}

/// The disturbance pulses.
fn disturbance(
    d: &[DisturbanceSection],
    model: &Model,
    check: &Check,
) -> Result<Disturbance<MAX_JOINTS>, ArmFileError> {
    let mut pulses = Vec::with_capacity(d.len());
    for p in d {
        let start = check.finite("disturbance.start_s", p.start_s)?;
        let end = p.end_s.unwrap_or(f64::INFINITY);
        if end.is_nan() || end <= start {
            return Err(check.invalid("disturbance.end_s", end, "must be after start_s"));
        }
        pulses.push(Pulse {
            torque: check.joints("disturbance.torque_n_m", &p.torque_n_m, model)?,
            start,
            end,
        });
    }
    Ok(Disturbance { pulses })
}

/// An arm scenario, ready to run: what [`build`] makes of a file and its URDF.
#[derive(Debug, Clone)]
pub struct ArmScenario {
    /// Its name.
    pub name: String,
    /// One line on what it shows.
    pub description: String,
    /// The model file it loads.
    pub model_file: String,
    /// The joints' names, in the loop's order.
    pub joints: Vec<String>,
    /// Length of the run, s.
    pub duration_s: f64,
    /// Period h, s.
    pub h: f64,
    /// The bounds a run is held to.
    pub bounds: Bounds,
    /// The torque the actuators hold at the start.
    pub u0: JointVector,
    /// The loop at its start.
    pub arm_loop: ArmLoop<TreeDynamics>,
    /// The scenario file with its URDF in it: what a run's record keeps.
    pub record_toml: String,
}

/// Builds the scenario of `file` (read from `source`) on the URDF `urdf_text` (read from
/// `urdf_source`).
pub fn build(
    file: &ArmFile,
    source: &str,
    urdf_text: &str,
    urdf_source: &str,
) -> Result<ArmScenario, ArmFileError> {
    let check = Check { file: source };
    let duration_s = check.positive("duration_s", file.duration_s)?;
    if file.name.is_empty() || file.name.contains(['/', '\\']) || file.name.starts_with('.') {
        return Err(check.invalid(
            "name",
            &file.name,
            "must be a non-empty name without / or a leading .",
        ));
    }
    let spec = crate::spec_from_str(urdf_text, urdf_source).map_err(|e| wrap(source, e))?;
    let locks: Vec<(String, f64)> = file
        .arm
        .locked_joints
        .iter()
        .map(|(k, v)| (k.clone(), *v))
        .collect();
    let model = |spec: &RobotSpec| {
        Model::build(spec, &locks).map_err(|error| {
            wrap(
                source,
                UrdfError::Model {
                    path: urdf_source.to_string(),
                    error,
                },
            )
        })
    };
    let nominal = model(&spec)?;
    let truth = match &file.payload {
        Some(p) => model(&with_payload(&spec, p, &check)?)?,
        None => nominal.clone(),
    };
    let n = nominal.nv();
    let reference = trajectory(&file.reference, &nominal, &check)?;
    let q0 = match &file.arm.initial_q_rad {
        Some(q) => check.joints("arm.initial_q_rad", q, &nominal)?,
        None => reference.at(0.0).q,
    };
    let (actuator, state_bounds) = actuators(&file.arm, &nominal, &check)?;
    let mut data = Data::new(&nominal);
    let mut u0 = JointVector::zeros();
    u0.as_mut_slice()[..n].copy_from_slice(rbd::gravity(&nominal, &mut data, &q0.as_slice()[..n]));
    let mut plant = PlantStage::new(TreeDynamics::new(truth.clone()), q0, actuator, u0, H);
    plant.friction = friction_from_model(&truth);
    if !(1..=100).contains(&file.plant.substeps) {
        return Err(check.invalid("plant.substeps", file.plant.substeps, "must be 1 to 100"));
    }
    plant.substeps = file.plant.substeps;
    plant.disturbance = disturbance(&file.disturbance, &nominal, &check)?;
    let observer = observer_stage(&file.observer, &nominal, &q0, &check)?;
    let horizon = check.positive("controller.horizon_s", file.controller.horizon_s)?;
    let gains = Gains::uniform(n, NmpcGains::from_horizon(horizon));
    let law = estimator_law(&file.estimator, &nominal, &q0, gains, &check)?;
    let controller = ControllerStage::new(
        TreeDynamics::new(nominal.clone()),
        Nmpc {
            gains,
            torque_limit: None,
        },
        Estimator::new(n, law),
        reference,
        H,
    )
    .with_actuator(actuator, state_bounds, u0);
    Ok(ArmScenario {
        name: file.name.clone(),
        description: file.description.clone(),
        model_file: urdf_source.to_string(),
        joints: nominal.joints().iter().map(|j| j.name.clone()).collect(),
        duration_s,
        h: H,
        bounds: bounds(&file.bounds, duration_s, &check)?,
        u0,
        arm_loop: ArmLoop {
            plant,
            observer,
            controller,
            stall: None,
        },
        record_toml: record_toml(file, urdf_text),
    })
}

fn wrap(source: &str, e: UrdfError) -> ArmFileError {
    ArmFileError::Urdf {
        file: source.to_string(),
        source: Box::new(e),
    }
}

/// The file as a record keeps it: the URDF in it, no path.
fn record_toml(file: &ArmFile, urdf_text: &str) -> String {
    let mut f = file.clone();
    f.arm.urdf = None;
    f.arm.urdf_text = Some(urdf_text.to_string());
    f.to_toml()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenarios::{builtin, builtin_file, builtins, from_shipped};

    fn panda_file() -> ArmFile {
        builtin_file("panda-tracking").unwrap().unwrap()
    }

    /// The error `build` gives for the Panda's file changed by `change`.
    fn refused(change: impl FnOnce(&mut ArmFile)) -> String {
        let mut f = panda_file();
        change(&mut f);
        match from_shipped(&f, "panda-tracking") {
            Ok(_) => panic!("accepted: {f:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn every_shipped_file_builds_and_its_record_rebuilds_the_same_loop() {
        for (name, desc) in builtins() {
            assert!(!desc.starts_with("(invalid"), "{name}: {desc}");
            let arm = builtin(name).unwrap().unwrap();
            assert_eq!(arm.name, name);
            assert_eq!(arm.joints.len(), arm.arm_loop.plant.actuator.n);
            let again = ArmFile::parse(&arm.record_toml, "record").unwrap();
            assert!(again.arm.urdf.is_none() && again.arm.urdf_text.is_some());
            let urdf = again.arm.urdf_text.clone().unwrap();
            let rebuilt = build(&again, "record", &urdf, "record urdf_text").unwrap();
            assert_eq!(
                format!("{:?}", rebuilt.arm_loop),
                format!("{:?}", arm.arm_loop),
                "{name}"
            );
            assert_eq!(rebuilt.record_toml, arm.record_toml, "{name}");
        }
        let panda = builtin("panda-tracking").unwrap().unwrap();
        assert_eq!(panda.joints.len(), 7);
        // The payload is the true arm's alone.
        let (truth, nominal) = (&panda.arm_loop.plant.arm, &panda.arm_loop.controller.arm);
        assert_ne!(format!("{truth:?}"), format!("{nominal:?}"));
    }

    #[test]
    fn a_bad_key_or_value_is_refused_naming_the_file_the_key_and_the_value() {
        let e = refused(|f| {
            f.reference = ReferenceSection::Sine {
                amplitude_rad: vec![1.0; 6],
                omega_rad_s: 1.0,
            }
        });
        assert!(
            e.contains("models/panda-tracking.toml: reference.amplitude_rad")
                && e.contains("needs 7 values"),
            "{e}"
        );
        assert!(e.contains("panda_joint1"), "names the joints: {e}");
        let e = refused(|f| f.controller.horizon_s = -1.0);
        assert!(e.contains("controller.horizon_s = -1.0"), "{e}");
        let e = refused(|f| f.payload.as_mut().unwrap().link = "nowhere".into());
        assert!(
            e.contains("payload.link = \"nowhere\"") && e.contains("no link"),
            "{e}"
        );
        let e = refused(|f| {
            f.arm.locked_joints.insert("no_such_joint".into(), 0.0);
        });
        assert!(e.contains("no_such_joint"), "{e}");
        let e = refused(|f| {
            f.estimator = EstimatorSection::Integral {
                pole_per_s: None,
                l_n_m_s_per_rad: None,
            }
        });
        assert!(
            e.contains("estimator") && e.contains("one of the two"),
            "{e}"
        );
        let e = refused(|f| f.arm.actuators = Actuators::Unlimited);
        assert!(
            e.contains("arm.torque_rate_limit_n_m_s") && e.contains("limited"),
            "{e}"
        );
        let e = refused(|f| f.disturbance[0].torque_n_m[3] = f64::NAN);
        assert!(
            e.contains("disturbance.torque_n_m") && e.contains("finite"),
            "{e}"
        );
        let e = refused(|f| f.bounds.window_start_s = 6.0);
        assert!(e.contains("bounds.window_start_s = 6.0"), "{e}");
        let e =
            ArmFile::parse("name = \"x\"\nduration_s = 1.0\nspeed = 3\n", "f.toml").unwrap_err();
        assert!(
            e.to_string().starts_with("f.toml: ") && e.to_string().contains("speed"),
            "{e}"
        );
    }

    #[test]
    fn an_arm_file_is_told_from_a_two_link_one() {
        assert!(is_arm_file("[arm]\nactuators = \"limited\"\n"));
        assert!(!is_arm_file("name = \"x\"\n[reference]\nkind = \"sine\"\n"));
        assert!(!is_arm_file("not toml ["));
    }
}
