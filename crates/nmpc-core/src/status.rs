//! The statuses a loop message carries (docs/design.md section 6): what the plant applied
//! ([`PlantState`]) and why it held ([`HoldReason`]), how the observer made an estimate
//! ([`EstimateStatus`]) and what the controller made of it ([`CommandStatus`]).
//!
//! One home for each: the ABI (`nmpc_msgs`) carries them as `u32` fields (`status as u32`; the
//! discriminants below are the wire values) and re-exports these types; the fault analysis
//! (`nmpc_analysis::fault_report`) reads them as they are.

/// What the plant applies over `[t_k, t_{k+1})` (`Truth::plant_state`, `Measurement::plant_state`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PlantState {
    /// Command `k` applied.
    #[default]
    Normal = 0,
    /// No valid command: the last valid torque held (fewer than `safe_after_ticks` in a row).
    Holding = 1,
    /// The safe state (`safe_after_ticks` or more without a valid command).
    Safe = 2,
}

impl PlantState {
    /// From the `u32` form (unknown values read as `Safe`).
    pub fn from_u32(v: u32) -> Self {
        match v {
            0 => Self::Normal,
            1 => Self::Holding,
            _ => Self::Safe,
        }
    }
}

/// Why a plant held its torque instead of applying command `k` (`Truth::hold_reason`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HoldReason {
    /// Command `k` was applied.
    #[default]
    Applied = 0,
    /// No command `k` arrived within the budget (a deadline miss).
    Missing = 1,
    /// Command `k` had a NaN or infinite entry.
    NotFinite = 2,
    /// Command `k` exceeded the divergence or torque limit.
    OutOfRange = 3,
    /// Command `k` did not belong to tick `k` (sample time) or was published before
    /// measurement `k` (it cannot answer it).
    Stale = 4,
    /// The controller marked command `k` as rejected (its estimate was stale or invalid).
    Rejected = 5,
    /// Tick `k` was skipped: the plant woke a whole period or more late, so it ran the tick
    /// without asking the controller. Counted as a deadline miss.
    Skipped = 6,
}

impl HoldReason {
    /// How many reasons there are (array sizes indexed by `reason as usize`).
    pub const COUNT: usize = 7;

    /// The reason from its `u32` form (unknown values read as `Missing`).
    pub fn from_u32(v: u32) -> Self {
        match v {
            0 => Self::Applied,
            2 => Self::NotFinite,
            3 => Self::OutOfRange,
            4 => Self::Stale,
            5 => Self::Rejected,
            6 => Self::Skipped,
            _ => Self::Missing,
        }
    }

    /// True for a hold of a command that arrived but could not be applied.
    pub fn is_invalid_command(self) -> bool {
        matches!(
            self,
            Self::NotFinite | Self::OutOfRange | Self::Stale | Self::Rejected
        )
    }
}

/// How the observer made estimate `k` (`Estimate::status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EstimateStatus {
    /// Corrected by measurement `k` (normal).
    #[default]
    Corrected = 0,
    /// Measurement `k` was invalid (not finite, out of range, wrong joint count) or missing:
    /// the estimate is the model's prediction from `k - 1`.
    Predicted = 1,
    /// A restarted observer's first estimate: initialised from measurement `k`.
    Restarted = 2,
}

impl EstimateStatus {
    /// From the `u32` form (unknown values read as `Predicted`: not a corrected estimate).
    pub fn from_u32(v: u32) -> Self {
        match v {
            0 => Self::Corrected,
            2 => Self::Restarted,
            _ => Self::Predicted,
        }
    }
}

/// What the controller made of estimate `k` (`Command::status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CommandStatus {
    /// A valid command.
    #[default]
    Valid = 0,
    /// A valid command, the first of a restarted controller (its estimator resumed from the
    /// plant's applied eta^).
    Resumed = 1,
    /// Estimate `k` came too late (stale): rejected, no torque computed (u = 0, do not apply).
    StaleEstimate = 2,
    /// Estimate `k` was invalid (not finite, wrong joint count): rejected (u = 0, do not
    /// apply).
    InvalidEstimate = 3,
    /// Tick `k` was skipped by the plant (it awaited no command): no torque computed, the
    /// command is published for the record only (u = 0, never applied).
    SkippedTick = 4,
}

impl CommandStatus {
    /// From the `u32` form (unknown values read as `InvalidEstimate`: never applied).
    pub fn from_u32(v: u32) -> Self {
        match v {
            0 => Self::Valid,
            1 => Self::Resumed,
            2 => Self::StaleEstimate,
            4 => Self::SkippedTick,
            _ => Self::InvalidEstimate,
        }
    }

    /// True for a command to apply.
    pub fn is_valid(self) -> bool {
        matches!(self, Self::Valid | Self::Resumed)
    }

    /// True when the controller rejected its estimate.
    pub fn is_rejected(self) -> bool {
        matches!(self, Self::StaleEstimate | Self::InvalidEstimate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_status_round_trips_through_its_wire_value() {
        for s in [PlantState::Normal, PlantState::Holding, PlantState::Safe] {
            assert_eq!(PlantState::from_u32(s as u32), s);
        }
        let reasons = [
            HoldReason::Applied,
            HoldReason::Missing,
            HoldReason::NotFinite,
            HoldReason::OutOfRange,
            HoldReason::Stale,
            HoldReason::Rejected,
            HoldReason::Skipped,
        ];
        assert_eq!(reasons.len(), HoldReason::COUNT);
        for (i, r) in reasons.into_iter().enumerate() {
            assert_eq!(r as usize, i);
            assert_eq!(HoldReason::from_u32(r as u32), r);
        }
        for s in [
            EstimateStatus::Corrected,
            EstimateStatus::Predicted,
            EstimateStatus::Restarted,
        ] {
            assert_eq!(EstimateStatus::from_u32(s as u32), s);
        }
        for s in [
            CommandStatus::Valid,
            CommandStatus::Resumed,
            CommandStatus::StaleEstimate,
            CommandStatus::InvalidEstimate,
            CommandStatus::SkippedTick,
        ] {
            assert_eq!(CommandStatus::from_u32(s as u32), s);
        }
    }

    #[test]
    fn unknown_wire_values_read_as_the_cautious_status() {
        assert_eq!(PlantState::from_u32(99), PlantState::Safe);
        assert_eq!(HoldReason::from_u32(99), HoldReason::Missing);
        assert_eq!(EstimateStatus::from_u32(99), EstimateStatus::Predicted);
        assert_eq!(CommandStatus::from_u32(99), CommandStatus::InvalidEstimate);
        assert!(!CommandStatus::from_u32(99).is_valid());
    }
}
