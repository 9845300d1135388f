//! The loop's safety settings: the scenario's `[safety]` table as written
//! ([`SafetyConfig`]) and validated ([`Safety`]), read by the plant's
//! [`SafeSupervisor`](crate::safe::SafeSupervisor), the observer's range check and the
//! controller's staleness check.

use serde::{Deserialize, Serialize};

use crate::input::{ScenarioError, Sign, Validator};
use crate::{Vector, JOINTS};

/// What the plant does once commands have been missing or invalid for `safe_after_ticks`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SafeMode {
    /// Keep holding the last valid torque.
    Hold,
    /// G0(q) of the nominal model minus joint damping times q' (the arm holds itself up and
    /// comes to rest, slowly: 5 N m s/rad on about 10 kg m^2 is a time constant of seconds).
    GravityDamping,
    /// A drive's brake: the nominal model's inverse dynamics for q'' = -q' / tau_b,
    /// `G0(q) + C0(q, q') q' - D0(q) q' / tau_b` from the true (q, q') the drive measures, so
    /// the arm comes to rest within a few tau_b wherever it is.
    #[default]
    Brake,
    /// No torque at all.
    ZeroTorque,
}

impl SafeMode {
    /// The name used in files and reports.
    pub fn name(self) -> &'static str {
        match self {
            SafeMode::Hold => "hold",
            SafeMode::GravityDamping => "gravity-damping",
            SafeMode::Brake => "brake",
            SafeMode::ZeroTorque => "zero-torque",
        }
    }
}

/// The scenario's `[safety]` table as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Consecutive ticks without a valid command after which the plant enters its safe state
    /// (before that it holds the last valid torque, each such tick a deadline miss).
    #[serde(default = "default_safe_after_ticks")]
    pub safe_after_ticks: u32,
    /// The safe state.
    #[serde(default)]
    pub safe_mode: SafeMode,
    /// Joint damping of `gravity-damping`, N m s/rad.
    #[serde(default = "default_damping")]
    pub damping_n_m_s_per_rad: Vec<f64>,
    /// Realtime: the controller rejects estimate `k` when it gets it more than this many
    /// periods after the plant published measurement `k` (it is stale: the plant has moved
    /// on), and says so in its command.
    #[serde(default = "default_stale_estimate_ticks")]
    pub stale_estimate_ticks: u32,
    /// The observer rejects a measured angle beyond this magnitude, rad (as out of range).
    #[serde(default = "default_measurement_limit")]
    pub measurement_limit_rad: f64,
    /// The largest torque the plant holds, per joint, N m: a tick without a valid command
    /// holds the last valid torque only while every joint's is within this; a bigger one (the
    /// start-up transient's, about 1e7 N m, which held for a few ticks would throw the arm
    /// off) puts the plant in its safe state at once. The default, 1000 N m, is about eight
    /// times the largest torque the built-in references need after the first 10 ms (122 N m).
    #[serde(default = "default_hold_limit")]
    pub hold_limit_n_m: Vec<f64>,
    /// Skipped ticks in a row (the plant woke a period or more late, a stall of the host or
    /// of the plant itself, and awaited no command) after which the plant enters its safe
    /// state; before that it holds. Not the controller's silence, so not `safe_after_ticks`:
    /// 100 (10 ms at 10 kHz) by default, the length of a stall a drive would hold through.
    #[serde(default = "default_safe_after_skipped_ticks")]
    pub safe_after_skipped_ticks: u32,
    /// The time constant tau_b of `brake`, s: the safe state's velocity decays as
    /// exp(-t / tau_b) (for the nominal model). At least one period (the torque is held over a
    /// period: below that the brake overshoots). The default, 2e-4 s (2 ticks at 10 kHz), is
    /// well below the NMPC horizon (1e-3 s), so a joint the law set turning by its correction
    /// stops within a fraction of that correction's travel.
    #[serde(default = "default_brake_time_constant")]
    pub brake_time_constant_s: f64,
}

fn default_brake_time_constant() -> f64 {
    2e-4
}

fn default_safe_after_skipped_ticks() -> u32 {
    100
}

fn default_hold_limit() -> Vec<f64> {
    vec![1000.0; JOINTS]
}

fn default_safe_after_ticks() -> u32 {
    10
}

fn default_damping() -> Vec<f64> {
    vec![5.0; JOINTS]
}

fn default_stale_estimate_ticks() -> u32 {
    10
}

fn default_measurement_limit() -> f64 {
    1e3
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            safe_after_ticks: default_safe_after_ticks(),
            safe_mode: SafeMode::default(),
            damping_n_m_s_per_rad: default_damping(),
            stale_estimate_ticks: default_stale_estimate_ticks(),
            measurement_limit_rad: default_measurement_limit(),
            hold_limit_n_m: default_hold_limit(),
            safe_after_skipped_ticks: default_safe_after_skipped_ticks(),
            brake_time_constant_s: default_brake_time_constant(),
        }
    }
}

/// Validated [`SafetyConfig`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Safety {
    /// See [`SafetyConfig::safe_after_ticks`].
    pub safe_after_ticks: u32,
    /// See [`SafetyConfig::safe_mode`].
    pub safe_mode: SafeMode,
    /// See [`SafetyConfig::damping_n_m_s_per_rad`].
    pub damping: Vector<JOINTS>,
    /// See [`SafetyConfig::stale_estimate_ticks`].
    pub stale_estimate_ticks: u32,
    /// See [`SafetyConfig::measurement_limit_rad`].
    pub measurement_limit_rad: f64,
    /// See [`SafetyConfig::hold_limit_n_m`].
    pub hold_limit: Vector<JOINTS>,
    /// See [`SafetyConfig::safe_after_skipped_ticks`].
    pub safe_after_skipped_ticks: u32,
    /// See [`SafetyConfig::brake_time_constant_s`], s.
    pub brake_time_constant_s: f64,
}

impl Safety {
    /// Validates `c` for a loop of period `h` (s).
    pub(crate) fn validate(
        c: &SafetyConfig,
        h: f64,
        v: &Validator<'_>,
    ) -> Result<Self, ScenarioError> {
        if c.safe_after_ticks == 0 {
            return Err(v.invalid(
                "safety.safe_after_ticks",
                0,
                "must be 1 or more (a tick without a command is a hold first)",
            ));
        }
        if c.safe_after_skipped_ticks == 0 {
            return Err(v.invalid(
                "safety.safe_after_skipped_ticks",
                0,
                "must be 1 or more (a skipped tick holds first)",
            ));
        }
        if c.stale_estimate_ticks == 0 {
            return Err(v.invalid("safety.stale_estimate_ticks", 0, "must be 1 or more"));
        }
        v.positive("safety.measurement_limit_rad", c.measurement_limit_rad)?;
        v.positive("safety.brake_time_constant_s", c.brake_time_constant_s)?;
        if c.brake_time_constant_s < h {
            return Err(v.invalid(
                "safety.brake_time_constant_s",
                c.brake_time_constant_s,
                format!(
                    "must be at least the period ({h} s): the brake's torque is held over a period, and a shorter time constant overshoots"
                ),
            ));
        }
        Ok(Self {
            safe_after_ticks: c.safe_after_ticks,
            safe_mode: c.safe_mode,
            damping: v.vector(
                "safety.damping_n_m_s_per_rad",
                &c.damping_n_m_s_per_rad,
                Sign::NonNegative,
            )?,
            stale_estimate_ticks: c.stale_estimate_ticks,
            measurement_limit_rad: c.measurement_limit_rad,
            hold_limit: v.vector("safety.hold_limit_n_m", &c.hold_limit_n_m, Sign::Positive)?,
            safe_after_skipped_ticks: c.safe_after_skipped_ticks,
            brake_time_constant_s: c.brake_time_constant_s,
        })
    }
}
