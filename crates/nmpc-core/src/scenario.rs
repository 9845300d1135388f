//! Scenario files: everything a run sets, as typed TOML (`deny_unknown_fields`, units in the
//! key names), validated once at load into a [`Scenario`].

use std::path::Path;
use std::time::Duration;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::controller::{Nmpc, NmpcGains};
use crate::disturbance::{Disturbance, Pulse};
use crate::estimator::EstimatorLaw;
use crate::faults::{FaultConfig, FaultPlan, FaultPlanFile, RestartTable};
use crate::input::{read_input_file, ScenarioError, Sign, Validator};
use crate::lyapunov::solve_lyapunov;
use crate::model::{Friction, Payload, TwoLinkArm};
use crate::observer::HighGainObserver;
use crate::reference::Reference;
use crate::safety::{Safety, SafetyConfig};
use crate::{Matrix, Vector, JOINTS};

/// The built-in scenarios: name and TOML text.
pub const BUILTIN: &[(&str, &str)] = &[
    (
        "paper-nominal",
        include_str!("../scenarios/paper-nominal.toml"),
    ),
    (
        "paper-disturbance-none",
        include_str!("../scenarios/paper-disturbance-none.toml"),
    ),
    (
        "paper-disturbance-lyapunov",
        include_str!("../scenarios/paper-disturbance-lyapunov.toml"),
    ),
    (
        "paper-disturbance-lyapunov-q18",
        include_str!("../scenarios/paper-disturbance-lyapunov-q18.toml"),
    ),
    (
        "paper-disturbance-lyapunov-p2x2",
        include_str!("../scenarios/paper-disturbance-lyapunov-p2x2.toml"),
    ),
    (
        "paper-disturbance-integral",
        include_str!("../scenarios/paper-disturbance-integral.toml"),
    ),
    (
        "paper-mismatch-none",
        include_str!("../scenarios/paper-mismatch-none.toml"),
    ),
    (
        "paper-mismatch-lyapunov",
        include_str!("../scenarios/paper-mismatch-lyapunov.toml"),
    ),
    (
        "paper-mismatch-lyapunov-q18",
        include_str!("../scenarios/paper-mismatch-lyapunov-q18.toml"),
    ),
    (
        "paper-mismatch-lyapunov-p2x2",
        include_str!("../scenarios/paper-mismatch-lyapunov-p2x2.toml"),
    ),
    (
        "paper-mismatch-integral",
        include_str!("../scenarios/paper-mismatch-integral.toml"),
    ),
    (
        "step-disturbance-none",
        include_str!("../scenarios/step-disturbance-none.toml"),
    ),
];

/// The scenario run when none is named.
pub const DEFAULT_SCENARIO: &str = "paper-disturbance-integral";

/// Names of the built-in scenarios.
pub fn builtin_names() -> Vec<&'static str> {
    BUILTIN.iter().map(|(n, _)| *n).collect()
}

/// A scenario file as written (see `scenarios/*.toml` for the annotated built-ins).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Name used in reports.
    pub name: String,
    /// One line on what the scenario shows.
    #[serde(default)]
    pub description: String,
    /// Length of the run, s.
    pub duration_s: f64,
    /// Control period h, us (10 kHz = 100 us).
    #[serde(default = "default_period_us")]
    pub period_us: f64,
    /// The nominal model D0, C0, G0 used by the controller and the observer.
    #[serde(default = "TwoLinkArm::paper_nominal")]
    pub model: TwoLinkArm,
    /// The true plant.
    #[serde(default)]
    pub plant: PlantConfig,
    /// External disturbance pulses b(t).
    #[serde(default)]
    pub disturbance: Vec<PulseConfig>,
    /// The reference trajectory.
    pub reference: ReferenceConfig,
    /// The NMPC law.
    #[serde(default)]
    pub controller: ControllerConfig,
    /// The disturbance estimator.
    pub estimator: EstimatorConfig,
    /// The high-gain observer.
    #[serde(default)]
    pub observer: ObserverConfig,
    /// Initial state of the true arm.
    #[serde(default)]
    pub initial: InitialConfig,
    /// The monitor's bounds.
    pub bounds: BoundsConfig,
    /// The steady-state figures the report gives (optional).
    #[serde(default)]
    pub steady: Option<SteadyConfig>,
    /// What the loop processes do about missing or invalid inputs (defaults if absent).
    #[serde(default)]
    pub safety: SafetyConfig,
    /// The scenario's own fault plan (`launch run --faults FILE` replaces it).
    #[serde(default)]
    pub fault: Vec<FaultConfig>,
    /// Restart policies of the scenario's own fault plan.
    #[serde(default)]
    pub restart: RestartTable,
}

fn default_period_us() -> f64 {
    100.0
}

/// The true plant: the nominal model plus a payload on link 2, with friction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// Parameter mismatch added to the nominal model's link 2 (default: none).
    #[serde(default)]
    pub payload: Payload,
    /// Friction Fr = Fc sign(q') + Fv q' (default: none).
    #[serde(default)]
    pub friction: FrictionConfig,
    /// RK4 substeps per period (docs/design.md: 10).
    #[serde(default = "default_substeps")]
    pub substeps: u32,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            payload: Payload::default(),
            friction: FrictionConfig::default(),
            substeps: default_substeps(),
        }
    }
}

fn default_substeps() -> u32 {
    10
}

/// Diagonal friction coefficients.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FrictionConfig {
    /// Fc per joint, N m (default 0).
    #[serde(default)]
    pub coulomb_n_m: Option<Vec<f64>>,
    /// Fv per joint, N m s / rad (default 0).
    #[serde(default)]
    pub viscous_n_m_s_per_rad: Option<Vec<f64>>,
}

/// A disturbance pulse b on [start_s, end_s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PulseConfig {
    /// Torque per joint, N m.
    pub torque_n_m: Vec<f64>,
    /// Start, s (inclusive).
    pub start_s: f64,
    /// End, s (exclusive).
    pub end_s: f64,
}

/// Which reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReferenceKind {
    /// qr_i = a_i sin(w t).
    Sine,
    /// A quintic step to a_i over `rise_time_s`, held after.
    Step,
}

/// The reference trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceConfig {
    /// `sine` or `step`.
    pub kind: ReferenceKind,
    /// a_i, rad.
    pub amplitude_rad: Vec<f64>,
    /// w, rad/s (sine only).
    #[serde(default)]
    pub omega_rad_s: Option<f64>,
    /// Rise time, s (step only).
    #[serde(default)]
    pub rise_time_s: Option<f64>,
}

/// The NMPC law.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// Prediction horizon T = T2 - T1, s (paper: 1e-3).
    #[serde(default = "default_horizon")]
    pub horizon_s: f64,
    /// Optional per-joint symmetric torque limit, N m.
    #[serde(default)]
    pub torque_limit_n_m: Option<Vec<f64>>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            horizon_s: default_horizon(),
            torque_limit_n_m: None,
        }
    }
}

fn default_horizon() -> f64 {
    1e-3
}

/// Which estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EstimatorKind {
    /// eta^ = 0.
    None,
    /// (35).
    Lyapunov,
    /// (36).
    Integral,
}

/// Where the P of the Lyapunov estimator (35) comes from, and so which of its blocks act.
///
/// (35) is eta^' = Gamma^-1 D0(q^)^-T B^T P e^ with e^ = [e_q; e_v] and B = [0; I], so only
/// P's lower block row [P21 P22] of the 2n x 2n P acts: B^T P e^ = P21 e_q + P22 e_v.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PSource {
    /// `literal`: P = diag(`p_diag`), 2n x 2n, as the paper sets it (1e6 I) read as the P of
    /// (19). Diagonal, so P21 = 0 and (35) weights the velocity error alone: P22 e_v. It need
    /// not satisfy (18) (the paper's does not).
    #[serde(rename = "literal")]
    Literal,
    /// `lyapunov-18`: P solves (18), A1^T P + P A1 = -Q, for
    /// Q = diag(`q_position_diag`, `q_velocity_diag`) (the weights of e_q and e_v in
    /// V' = -e^T Q e); (35) uses both P21 and P22.
    #[serde(rename = "lyapunov-18")]
    Lyapunov18,
    /// `position-error`: the paper's printed n x n P (`p_position_diag`) acting on the
    /// position error alone: B^T P e^ = P e_q (P21 = P, P22 = 0).
    #[serde(rename = "position-error")]
    PositionError,
}

impl PSource {
    /// The name as written in a scenario file.
    pub fn name(self) -> &'static str {
        match self {
            PSource::Literal => "literal",
            PSource::Lyapunov18 => "lyapunov-18",
            PSource::PositionError => "position-error",
        }
    }
}

/// The disturbance estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    /// `none`, `lyapunov` or `integral`.
    pub kind: EstimatorKind,
    /// lyapunov: where P of (35) comes from (required): `literal`, `lyapunov-18` or
    /// `position-error` (see [`PSource`]).
    #[serde(default)]
    pub p_source: Option<PSource>,
    /// lyapunov, `literal`: P's diagonal over [e_q; e_v] (2n values; paper: 1e6).
    #[serde(default)]
    pub p_diag: Option<Vec<f64>>,
    /// lyapunov, `lyapunov-18`: the position block of Q = diag(Qq, Qv) in (18), as its
    /// diagonal (n values).
    #[serde(default)]
    pub q_position_diag: Option<Vec<f64>>,
    /// lyapunov, `lyapunov-18`: the velocity block Qv of Q in (18), as its diagonal (n values).
    #[serde(default)]
    pub q_velocity_diag: Option<Vec<f64>>,
    /// lyapunov, `position-error`: the n x n P on e_q, as its diagonal (n values; paper: 1e6).
    #[serde(default)]
    pub p_position_diag: Option<Vec<f64>>,
    /// lyapunov: Gamma's diagonal (n values; paper: 1).
    #[serde(default)]
    pub gamma_diag: Option<Vec<f64>>,
    /// integral: L's diagonal, N m s / rad (paper: 100, or 70 with mismatch).
    #[serde(default)]
    pub l_n_m_s_per_rad: Option<Vec<f64>>,
}

/// The high-gain observer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserverConfig {
    /// ka, 1/s (paper: 1e4).
    #[serde(default = "default_ka")]
    pub ka_per_s: f64,
    /// kb, 1/s^2 (paper: 1e8).
    #[serde(default = "default_kb")]
    pub kb_per_s2: f64,
    /// q^(0), rad (paper: 0.1).
    #[serde(default = "default_qhat0")]
    pub initial_q_rad: Vec<f64>,
    /// v^(0), rad/s (paper: 0).
    #[serde(default = "zeros")]
    pub initial_v_rad_s: Vec<f64>,
}

impl Default for ObserverConfig {
    fn default() -> Self {
        Self {
            ka_per_s: default_ka(),
            kb_per_s2: default_kb(),
            initial_q_rad: default_qhat0(),
            initial_v_rad_s: zeros(),
        }
    }
}

fn default_ka() -> f64 {
    1e4
}
fn default_kb() -> f64 {
    1e8
}
fn default_qhat0() -> Vec<f64> {
    vec![0.1; JOINTS]
}
fn zeros() -> Vec<f64> {
    vec![0.0; JOINTS]
}

/// Initial state of the true arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialConfig {
    /// q(0), rad.
    #[serde(default = "zeros")]
    pub q_rad: Vec<f64>,
    /// q'(0), rad/s.
    #[serde(default = "zeros")]
    pub dq_rad_s: Vec<f64>,
}

impl Default for InitialConfig {
    fn default() -> Self {
        Self {
            q_rad: zeros(),
            dq_rad_s: zeros(),
        }
    }
}

/// The monitor's bounds and the window they apply in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundsConfig {
    /// Start of the window the bounds apply in, s.
    pub window_start_s: f64,
    /// End of the window, s (default: the end of the run).
    #[serde(default)]
    pub window_end_s: Option<f64>,
    /// Largest allowed |q_i - qr_i| in the window, rad.
    pub tracking_error_rad: f64,
    /// Largest allowed |q_i - q^_i| in the window, rad.
    pub observer_angle_error_rad: f64,
    /// Largest allowed |q'_i - v^_i| in the window, rad/s.
    pub observer_velocity_error_rad_s: f64,
    /// Any recorded value beyond this magnitude (or non-finite) is a divergence.
    #[serde(default = "default_divergence")]
    pub divergence_limit: f64,
}

fn default_divergence() -> f64 {
    1e8
}

/// The steady-state figures a report gives beside the bounds: the mean |q - qr| over a window
/// (where the disturbance is on and the start-up has long settled) and eta^ at one time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SteadyConfig {
    /// Start of the window of the mean |q - qr|, s (inclusive).
    pub mean_error_from_s: f64,
    /// End of that window, s (inclusive).
    pub mean_error_to_s: f64,
    /// When eta^ is reported, s (the tick round(eta_at_s / h)).
    pub eta_at_s: f64,
}

/// The validated steady-state window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Steady {
    /// Start of the window of the mean |q - qr|, s.
    pub mean_error_from_s: f64,
    /// End of that window, s.
    pub mean_error_to_s: f64,
    /// When eta^ is reported, s.
    pub eta_at_s: f64,
    /// The tick of `eta_at_s`.
    pub eta_tick: u64,
}

/// The validated bounds, in the form the monitor checks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bounds {
    /// Window start, s.
    pub window_start_s: f64,
    /// Window end, s.
    pub window_end_s: f64,
    /// Max |e_q|, rad.
    pub tracking_error_rad: f64,
    /// Max |q - q^|, rad.
    pub observer_angle_error_rad: f64,
    /// Max |q' - v^|, rad/s.
    pub observer_velocity_error_rad_s: f64,
    /// Divergence limit.
    pub divergence_limit: f64,
}

/// A validated scenario: everything the loop needs, typed.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The file as written (for reports).
    pub file: ScenarioFile,
    /// Where it came from: a path or `builtin:NAME`.
    pub source: String,
    /// Period h, s.
    pub h: f64,
    /// Ticks N = round(duration / h).
    pub ticks: u64,
    /// The nominal model (controller and observer).
    pub model: TwoLinkArm,
    /// The true arm.
    pub plant_model: TwoLinkArm,
    /// The true friction.
    pub friction: Friction<JOINTS>,
    /// Plant RK4 substeps per period.
    pub substeps: u32,
    /// b(t).
    pub disturbance: Disturbance<JOINTS>,
    /// qr(t).
    pub reference: Reference<JOINTS>,
    /// The NMPC law.
    pub controller: Nmpc<JOINTS>,
    /// The estimator law.
    pub estimator: EstimatorLaw<JOINTS>,
    /// The observer gains.
    pub observer: HighGainObserver,
    /// q^(0).
    pub observer_q0: Vector<JOINTS>,
    /// v^(0).
    pub observer_v0: Vector<JOINTS>,
    /// q(0).
    pub q0: Vector<JOINTS>,
    /// q'(0).
    pub dq0: Vector<JOINTS>,
    /// The monitor's bounds.
    pub bounds: Bounds,
    /// The loop's safety settings.
    pub safety: Safety,
    /// The steady-state figures to report, if the scenario asks for them.
    pub steady: Option<Steady>,
    /// What the run does other than the file (or `--duration`) may suggest, for the binaries
    /// to warn about: a duration rounded to whole periods, a disturbance or a bounds window
    /// that a shorter `--duration` cuts off.
    pub notes: Vec<String>,
    /// An arm of n joints from its URDF ([`crate::njoint::TreeArm`]): when set, it is the
    /// loop's arm, and the two-link fields above (models, friction, disturbance, reference,
    /// gains, initial state, the safety's damping and hold limit) are not used.
    pub tree: Option<std::sync::Arc<crate::njoint::TreeArm>>,
}

/// `round(h * 1e9)`: the period `h` (s) in ns (100_000 for 10 kHz), converted here once for
/// every process, the chain and the analysis.
#[inline]
pub fn period_ns(h: f64) -> u64 {
    (h * 1e9).round() as u64
}

impl Scenario {
    /// Its period in ns ([`period_ns`] of `h`).
    #[inline]
    pub fn period_ns(&self) -> u64 {
        period_ns(self.h)
    }

    /// A built-in scenario by name, or a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if let Some((name, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Self::from_toml(text, &format!("builtin:{name}"));
        }
        let path = Path::new(name_or_path);
        if path.exists() {
            return Self::from_file(path);
        }
        Err(ScenarioError::Unknown {
            name: name_or_path.to_string(),
            builtin: builtin_names(),
        })
    }

    /// A scenario from a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ScenarioError> {
        let source_name = path.display().to_string();
        let text = read_input_file(path)?;
        Self::from_toml(&text, &source_name)
    }

    /// A scenario from TOML text; `source_name` names it in errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, ScenarioError> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            source_name: source_name.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        Self::validate(file, source_name, None)
    }

    /// A scenario from a file's structure; `source_name` names it in errors.
    pub fn from_file_struct(file: ScenarioFile, source_name: &str) -> Result<Self, ScenarioError> {
        Self::validate(file, source_name, None)
    }

    /// The scenario's file as TOML (what a run record keeps of its scenario);
    /// [`Scenario::from_record`] reads it back with the run's duration. An arm's is its arm
    /// file with the URDF in it ([`TreeArm::record_toml`], read back by nmpc-urdf).
    pub fn to_toml(&self) -> Result<String, toml::ser::Error> {
        if let Some(tree) = &self.tree {
            return Ok(tree.record_toml.clone());
        }
        toml::to_string(&self.file)
    }

    /// The scenario of a run record: its file's TOML (from [`Scenario::to_toml`]) and the
    /// run's duration, s (`ticks` periods; applied as `--duration` when the file's differs).
    pub fn from_record(
        text: &str,
        source_name: &str,
        duration_s: f64,
    ) -> Result<Self, ScenarioError> {
        let s = Self::from_toml(text, source_name)?;
        if (s.run_duration_s() - duration_s).abs() > s.h / 2.0 {
            s.with_duration(duration_s)
        } else {
            Ok(s)
        }
    }

    /// The run's duration, s: `ticks` periods.
    pub fn duration_s(&self) -> f64 {
        self.run_duration_s()
    }

    /// The control period as a `Duration`.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(self.h)
    }

    /// t_k = k h (docs/design.md section 5: computed as `k as f64 * h`).
    #[inline]
    pub fn time_of(&self, k: u64) -> f64 {
        k as f64 * self.h
    }

    /// The fault plan written in the scenario (`[[fault]]`, `[restart]`; empty when it has
    /// none).
    pub fn own_fault_plan(&self) -> Result<FaultPlan, ScenarioError> {
        let own = FaultPlanFile {
            name: Some(format!("{} (its own plan)", self.file.name)),
            description: String::new(),
            fault: self.file.fault.clone(),
            restart: self.file.restart,
        };
        FaultPlan::validate(
            &own,
            &self.source,
            &self.file.name,
            self.h,
            self.run_duration_s(),
        )
    }

    /// The fault plan of a run: the file's if one is given (it replaces the scenario's as a
    /// whole; a fault must start inside the run), else [`Scenario::own_fault_plan`].
    pub fn fault_plan(&self, file: Option<&Path>) -> Result<FaultPlan, ScenarioError> {
        match file {
            Some(path) => FaultPlan::from_file(path, self.h, self.run_duration_s()),
            None => self.own_fault_plan(),
        }
    }

    /// The run's duration, s: `ticks` periods.
    fn run_duration_s(&self) -> f64 {
        self.ticks as f64 * self.h
    }

    /// Replaces the duration (e.g. `--duration`). The bounds window keeps its start and is
    /// clipped to the shorter run; it may then be empty, which the assessment reports.
    pub fn with_duration(self, duration_s: f64) -> Result<Self, ScenarioError> {
        let source = self.source.clone();
        let tree = self.tree.clone();
        let mut s = Self::validate(self.file, &source, Some(duration_s))?;
        s.tree = tree;
        Ok(s)
    }

    fn validate(
        file: ScenarioFile,
        source_name: &str,
        duration_override: Option<f64>,
    ) -> Result<Self, ScenarioError> {
        let v = Validator { source_name };
        let mut notes = Vec::new();
        let (h, ticks) = v.ticks(&file, duration_override, &mut notes)?;
        let run_end_s = ticks as f64 * h;

        let model = v.arm("model", &file.model)?;
        let p = &file.plant.payload;
        v.finite("plant.payload.delta_mass_kg", p.delta_mass_kg)?;
        v.finite("plant.payload.delta_com_m", p.delta_com_m)?;
        v.finite("plant.payload.delta_inertia_kg_m2", p.delta_inertia_kg_m2)?;
        let plant_model = v.arm("plant (model + payload)", &model.with_payload(p))?;
        if file.plant.substeps == 0 || file.plant.substeps > 1000 {
            return Err(v.invalid("plant.substeps", file.plant.substeps, "must be 1 to 1000"));
        }
        let friction = Friction {
            coulomb: v.vector_or_zero(
                "plant.friction.coulomb_n_m",
                file.plant.friction.coulomb_n_m.as_deref(),
                Sign::NonNegative,
            )?,
            viscous: v.vector_or_zero(
                "plant.friction.viscous_n_m_s_per_rad",
                file.plant.friction.viscous_n_m_s_per_rad.as_deref(),
                Sign::NonNegative,
            )?,
        };

        let pulses = v.pulses(&file.disturbance, file.duration_s, run_end_s, &mut notes)?;

        let reference = v.reference(&file.reference)?;

        let c = &file.controller;
        v.positive("controller.horizon_s", c.horizon_s)?;
        let gains = NmpcGains::from_horizon(c.horizon_s);
        let torque_limit = match &c.torque_limit_n_m {
            None => None,
            Some(l) => Some(v.vector("controller.torque_limit_n_m", l, Sign::Positive)?),
        };
        let controller = Nmpc {
            gains,
            torque_limit,
        };

        let estimator = v.estimator(&file.estimator, &gains)?;

        let o = &file.observer;
        v.positive("observer.ka_per_s", o.ka_per_s)?;
        v.positive("observer.kb_per_s2", o.kb_per_s2)?;
        let observer = HighGainObserver {
            ka: o.ka_per_s,
            kb: o.kb_per_s2,
        };
        let observer_q0 = v.vector("observer.initial_q_rad", &o.initial_q_rad, Sign::Any)?;
        let observer_v0 = v.vector("observer.initial_v_rad_s", &o.initial_v_rad_s, Sign::Any)?;
        let q0 = v.vector("initial.q_rad", &file.initial.q_rad, Sign::Any)?;
        let dq0 = v.vector("initial.dq_rad_s", &file.initial.dq_rad_s, Sign::Any)?;

        let bounds = v.bounds(&file.bounds, file.duration_s, (ticks, h), &mut notes)?;

        let steady = match &file.steady {
            None => None,
            Some(st) => Some(v.steady(st, file.duration_s, h)?),
        };

        let safety = Safety::validate(&file.safety, h, &v)?;
        // The scenario's own fault plan must be valid too (checked now, built when asked).
        FaultPlan::validate(
            &FaultPlanFile {
                name: None,
                description: String::new(),
                fault: file.fault.clone(),
                restart: file.restart,
            },
            source_name,
            &file.name,
            h,
            ticks as f64 * h,
        )?;

        Ok(Self {
            source: source_name.to_string(),
            safety,
            h,
            ticks,
            model,
            plant_model,
            friction,
            substeps: file.plant.substeps,
            disturbance: Disturbance { pulses },
            reference,
            controller,
            estimator,
            observer,
            observer_q0,
            observer_v0,
            q0,
            dq0,
            bounds,
            steady,
            notes,
            tree: None,
            file,
        })
    }
}

/// What an optional `[estimator]` key belongs to: a kind, or (for the Lyapunov estimator)
/// one `p_source`.
#[derive(Clone, Copy)]
enum KeyOwner {
    Kind(EstimatorKind),
    Source(PSource),
}

/// The scenario's own checks (the generic ones are in [`crate::input`]).
impl Validator<'_> {
    /// The period h (s) and the run's ticks: the file's duration, or `duration_override`
    /// (`--duration`), in whole periods (one that is not is noted), 1 to 1e12 of them.
    fn ticks(
        &self,
        file: &ScenarioFile,
        duration_override: Option<f64>,
        notes: &mut Vec<String>,
    ) -> Result<(f64, u64), ScenarioError> {
        let v = self;
        v.positive("duration_s", file.duration_s)?;
        let duration_s = match duration_override {
            Some(d) => {
                if !(d.is_finite() && d > 0.0) {
                    return Err(v.invalid(
                        "--duration",
                        d,
                        "must be a number of seconds greater than 0",
                    ));
                }
                d
            }
            None => file.duration_s,
        };
        v.positive("period_us", file.period_us)?;
        // Division, not multiplication by 1e-6: 100 us gives h = 1e-4 exactly as an f64.
        let h = file.period_us / 1e6;
        let ticks = (duration_s / h).round();
        if !(1.0..=1e12).contains(&ticks) {
            return Err(v.invalid(
                "duration_s",
                duration_s,
                format!(
                    "gives {ticks} ticks of {} us; need 1 to 1e12",
                    file.period_us
                ),
            ));
        }
        let ticks = ticks as u64;
        let run_end_s = ticks as f64 * h;
        let exact = duration_s / h;
        if (exact - exact.round()).abs() > 1e-6 {
            notes.push(format!(
                "the duration {duration_s} s is not a whole number of {} us periods: the run has {ticks} ticks, {run_end_s} s",
                file.period_us
            ));
        }
        Ok((h, ticks))
    }

    /// The disturbance pulses (`[[disturbance]]`), each acting before the scenario's end
    /// (`file_end` s); one that starts at or after the run's end (`run_end_s`) is noted.
    fn pulses(
        &self,
        pulses: &[PulseConfig],
        file_end: f64,
        run_end_s: f64,
        notes: &mut Vec<String>,
    ) -> Result<Vec<Pulse<JOINTS>>, ScenarioError> {
        let v = self;
        let mut out = Vec::new();
        for (i, p) in pulses.iter().enumerate() {
            let key = |k: &str| format!("disturbance[{i}].{k}");
            let torque = v.vector(&key("torque_n_m"), &p.torque_n_m, Sign::Any)?;
            v.finite(&key("start_s"), p.start_s)?;
            v.finite(&key("end_s"), p.end_s)?;
            if p.end_s <= p.start_s {
                return Err(v.invalid(&key("end_s"), p.end_s, "must be after start_s"));
            }
            if p.start_s >= file_end {
                return Err(v.invalid(
                    &key("start_s"),
                    p.start_s,
                    format!(
                        "must be before the scenario's end, duration_s = {} s: it would never act",
                        file_end
                    ),
                ));
            }
            if p.start_s >= run_end_s {
                notes.push(format!(
                    "disturbance[{i}] starts at {} s, at or after the run's end ({run_end_s} s): it never acts in this run",
                    p.start_s
                ));
            }
            out.push(Pulse {
                torque,
                start: p.start_s,
                end: p.end_s,
            });
        }

        Ok(out)
    }

    /// The reference (`[reference]`): a sine needs its frequency, a step its rise time, and
    /// neither takes the other's key.
    fn reference(&self, r: &ReferenceConfig) -> Result<Reference<JOINTS>, ScenarioError> {
        let v = self;
        let amplitude = v.vector("reference.amplitude_rad", &r.amplitude_rad, Sign::Any)?;
        Ok(match r.kind {
            ReferenceKind::Sine => {
                v.only_for(
                    "reference.rise_time_s",
                    r.rise_time_s.is_some(),
                    "kind = \"step\"",
                )?;
                let omega = r.omega_rad_s.ok_or_else(|| {
                    v.invalid(
                        "reference.omega_rad_s",
                        "(missing)",
                        "required for kind = \"sine\"",
                    )
                })?;
                v.finite("reference.omega_rad_s", omega)?;
                Reference::Sine { amplitude, omega }
            }
            ReferenceKind::Step => {
                v.only_for(
                    "reference.omega_rad_s",
                    r.omega_rad_s.is_some(),
                    "kind = \"sine\"",
                )?;
                let rise = r.rise_time_s.ok_or_else(|| {
                    v.invalid(
                        "reference.rise_time_s",
                        "(missing)",
                        "required for kind = \"step\"",
                    )
                })?;
                v.positive("reference.rise_time_s", rise)?;
                Reference::Step {
                    amplitude,
                    rise_time: rise,
                }
            }
        })
    }

    /// The bounds (`[bounds]`): the window within the scenario's duration (`file_end` s) and
    /// clipped to the run of `ticks` ticks of `h` s (a window after the last tick is noted:
    /// no tick is checked), every bound positive.
    fn bounds(
        &self,
        b: &BoundsConfig,
        file_end: f64,
        (ticks, h): (u64, f64),
        notes: &mut Vec<String>,
    ) -> Result<Bounds, ScenarioError> {
        let v = self;
        let run_end_s = ticks as f64 * h;
        v.finite("bounds.window_start_s", b.window_start_s)?;
        if b.window_start_s < 0.0 || b.window_start_s >= file_end {
            return Err(v.invalid(
                "bounds.window_start_s",
                b.window_start_s,
                format!("must be in [0, {file_end}) s, the scenario's duration_s"),
            ));
        }
        let window_end_s = match b.window_end_s {
            None => file_end,
            Some(end) => {
                v.finite("bounds.window_end_s", end)?;
                if end <= b.window_start_s {
                    return Err(v.invalid(
                        "bounds.window_end_s",
                        end,
                        "must be after window_start_s",
                    ));
                }
                end
            }
        };
        // A shorter run (--duration) clips the window; it may then be empty.
        let window_end_s = window_end_s.min(run_end_s);
        // The last tick is at (ticks - 1) h.
        let last_tick_s = (ticks - 1) as f64 * h;
        if b.window_start_s > last_tick_s {
            notes.push(format!(
                "the bounds window starts at {} s, after the run's last tick ({last_tick_s:.4} s): no tick is checked against the bounds (status unchecked)",
                b.window_start_s
            ));
        }
        v.positive("bounds.tracking_error_rad", b.tracking_error_rad)?;
        v.positive(
            "bounds.observer_angle_error_rad",
            b.observer_angle_error_rad,
        )?;
        v.positive(
            "bounds.observer_velocity_error_rad_s",
            b.observer_velocity_error_rad_s,
        )?;
        v.positive("bounds.divergence_limit", b.divergence_limit)?;
        Ok(Bounds {
            window_start_s: b.window_start_s,
            window_end_s,
            tracking_error_rad: b.tracking_error_rad,
            observer_angle_error_rad: b.observer_angle_error_rad,
            observer_velocity_error_rad_s: b.observer_velocity_error_rad_s,
            divergence_limit: b.divergence_limit,
        })
    }

    /// The `[steady]` table: a window inside [0, duration_s] and a time in it.
    fn steady(&self, st: &SteadyConfig, duration_s: f64, h: f64) -> Result<Steady, ScenarioError> {
        let in_run = |key: &str, x: f64| {
            self.finite(key, x)?;
            if (0.0..=duration_s).contains(&x) {
                Ok(())
            } else {
                Err(self.invalid(
                    key,
                    x,
                    format!("must be in [0, {duration_s}] s, the scenario's duration_s"),
                ))
            }
        };
        in_run("steady.mean_error_from_s", st.mean_error_from_s)?;
        in_run("steady.mean_error_to_s", st.mean_error_to_s)?;
        in_run("steady.eta_at_s", st.eta_at_s)?;
        if st.mean_error_to_s <= st.mean_error_from_s {
            return Err(self.invalid(
                "steady.mean_error_to_s",
                st.mean_error_to_s,
                "must be after mean_error_from_s",
            ));
        }
        Ok(Steady {
            mean_error_from_s: st.mean_error_from_s,
            mean_error_to_s: st.mean_error_to_s,
            eta_at_s: st.eta_at_s,
            eta_tick: (st.eta_at_s / h).round() as u64,
        })
    }

    /// Each optional `[estimator]` key is given only with the kind (and, for the Lyapunov
    /// estimator, the `p_source`) it belongs to.
    fn estimator_keys(&self, e: &EstimatorConfig) -> Result<(), ScenarioError> {
        let lyapunov = "kind = \"lyapunov\"";
        // Each optional key belongs to one kind (and, for lyapunov, one p_source).
        use KeyOwner::{Kind, Source};
        let (lyapunov_kind, integral) =
            (Kind(EstimatorKind::Lyapunov), Kind(EstimatorKind::Integral));
        let (literal, q18) = (Source(PSource::Literal), Source(PSource::Lyapunov18));
        let position = Source(PSource::PositionError);
        let keys = [
            ("p_diag", &e.p_diag, literal),
            ("q_position_diag", &e.q_position_diag, q18),
            ("q_velocity_diag", &e.q_velocity_diag, q18),
            ("p_position_diag", &e.p_position_diag, position),
            ("gamma_diag", &e.gamma_diag, lyapunov_kind),
            ("l_n_m_s_per_rad", &e.l_n_m_s_per_rad, integral),
        ];
        if let (Some(p), false) = (e.p_source, e.kind == EstimatorKind::Lyapunov) {
            return Err(self.invalid(
                "estimator.p_source",
                format!("{:?}", p.name()),
                format!("applies only with {lyapunov}"),
            ));
        }
        for (key, value, owner) in keys {
            let Some(value) = value.as_deref() else {
                continue;
            };
            let key = format!("estimator.{key}");
            let kind = match owner {
                Kind(kind) => kind,
                Source(_) => EstimatorKind::Lyapunov,
            };
            if e.kind != kind {
                let owner = match kind {
                    EstimatorKind::Lyapunov => lyapunov,
                    _ => "kind = \"integral\"",
                };
                return Err(self.invalid(
                    &key,
                    format!("{value:?}"),
                    format!("applies only with {owner}"),
                ));
            }
            if let (Source(want), Some(got)) = (owner, e.p_source) {
                if want != got {
                    return Err(self.invalid(
                        &key,
                        format!("{value:?}"),
                        format!(
                            "applies only with p_source = {:?}, not {:?}",
                            want.name(),
                            got.name()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The estimator law of `[estimator]`: every key checked against `kind` and, for the
    /// Lyapunov estimator (35), against `p_source`, each refusal naming the key and its value.
    fn estimator(
        &self,
        e: &EstimatorConfig,
        gains: &NmpcGains,
    ) -> Result<EstimatorLaw<JOINTS>, ScenarioError> {
        self.estimator_keys(e)?;
        let lyapunov = "kind = \"lyapunov\"";
        let required = |key: &str, value: &Option<Vec<f64>>, len: usize, source: PSource| {
            let value = value.as_deref().ok_or_else(|| {
                self.invalid(
                    &format!("estimator.{key}"),
                    "(missing)",
                    format!("required with p_source = {:?}", source.name()),
                )
            })?;
            self.slice(&format!("estimator.{key}"), value, len, Sign::Positive)
        };
        Ok(match e.kind {
            EstimatorKind::None => EstimatorLaw::None,
            EstimatorKind::Lyapunov => {
                let source = e.p_source.ok_or_else(|| {
                    self.invalid(
                        "estimator.p_source",
                        "(missing)",
                        format!(
                            "{lyapunov} needs p_source = \"literal\" (P = diag(p_diag)), \
                             \"lyapunov-18\" (P from (18) for Q = diag(q_position_diag, \
                             q_velocity_diag)) or \"position-error\" (B^T P e = P e_q, \
                             P = diag(p_position_diag))"
                        ),
                    )
                })?;
                let gamma = match &e.gamma_diag {
                    Some(g) => self.vector("estimator.gamma_diag", g, Sign::Positive)?,
                    None => Vector::repeat(1.0),
                };
                let gamma_inv = Matrix::from_diagonal(&gamma.map(|g| 1.0 / g));
                match source {
                    PSource::Literal => {
                        let d = required("p_diag", &e.p_diag, 2 * JOINTS, source)?;
                        let p = DMatrix::from_diagonal(&DVector::from_vec(d));
                        EstimatorLaw::lyapunov(&p, gamma_inv)
                    }
                    PSource::Lyapunov18 => {
                        let qq = required("q_position_diag", &e.q_position_diag, JOINTS, source)?;
                        let qv = required("q_velocity_diag", &e.q_velocity_diag, JOINTS, source)?;
                        let q = DMatrix::from_diagonal(&DVector::from_iterator(
                            2 * JOINTS,
                            qq.iter().chain(&qv).copied(),
                        ));
                        let p = solve_lyapunov(&gains.a1(JOINTS), &q).map_err(|err| {
                            self.invalid(
                                "estimator.q_position_diag",
                                format!("{qq:?} (q_velocity_diag = {qv:?})"),
                                err.to_string(),
                            )
                        })?;
                        EstimatorLaw::lyapunov(&p, gamma_inv)
                    }
                    PSource::PositionError => {
                        let d = required("p_position_diag", &e.p_position_diag, JOINTS, source)?;
                        EstimatorLaw::lyapunov_on_position(
                            Matrix::from_diagonal(&Vector::from_vec(d)),
                            gamma_inv,
                        )
                    }
                }
            }
            EstimatorKind::Integral => {
                let l = e.l_n_m_s_per_rad.as_ref().ok_or_else(|| {
                    self.invalid(
                        "estimator.l_n_m_s_per_rad",
                        "(missing)",
                        "required for kind = \"integral\"",
                    )
                })?;
                let l = self.vector("estimator.l_n_m_s_per_rad", l, Sign::Positive)?;
                EstimatorLaw::Integral {
                    l: Matrix::from_diagonal(&l),
                    gains: *gains,
                }
            }
        })
    }

    fn arm(&self, key: &str, arm: &TwoLinkArm) -> Result<TwoLinkArm, ScenarioError> {
        for (name, l) in [("link1", &arm.link1), ("link2", &arm.link2)] {
            self.positive(&format!("{key}.{name}.mass_kg"), l.mass_kg)?;
            self.positive(&format!("{key}.{name}.length_m"), l.length_m)?;
            self.positive(&format!("{key}.{name}.inertia_kg_m2"), l.inertia_kg_m2)?;
            self.finite(&format!("{key}.{name}.com_m"), l.com_m)?;
            if l.com_m < 0.0 {
                return Err(self.invalid(
                    &format!("{key}.{name}.com_m"),
                    l.com_m,
                    "must be 0 or more",
                ));
            }
        }
        self.finite(&format!("{key}.gravity_m_s2"), arm.gravity_m_s2)?;
        Ok(*arm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_period_converts_to_whole_ns() {
        assert_eq!(period_ns(1e-4), 100_000);
        assert_eq!(period_ns(250e-6), 250_000);
        assert_eq!(
            Scenario::load(DEFAULT_SCENARIO).unwrap().period_ns(),
            100_000
        );
    }

    #[test]
    fn every_builtin_reads_back_from_its_toml_bit_for_bit() {
        for name in builtin_names() {
            let s = Scenario::load(name).unwrap().with_duration(0.05).unwrap();
            let back =
                Scenario::from_record(&s.to_toml().unwrap(), "record", s.duration_s()).unwrap();
            assert_eq!(
                (back.ticks, back.h.to_bits()),
                (s.ticks, s.h.to_bits()),
                "{name}"
            );
            let rows = |s: &Scenario| {
                let mut v = Vec::new();
                crate::simulate(s, |r| v.push(r.q[0].to_bits() ^ r.u[1].to_bits()));
                v
            };
            assert_eq!(rows(&back), rows(&s), "{name}");
        }
    }
}
