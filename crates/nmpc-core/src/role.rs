//! The roles of a run: the four processes the launcher starts and the launcher itself. One
//! type for every place that names one: a topic's publisher and subscribers
//! ([`crate::topology`]), a fault's target and a restart policy's key ([`crate::faults`]),
//! the supervisor log, per-process arrays.

use serde::{Deserialize, Serialize};

/// Who a run's part is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// `plant-proc`.
    Plant,
    /// `observer-proc`.
    Observer,
    /// `controller-proc`.
    Controller,
    /// `monitor`.
    Monitor,
    /// `launch`: it starts and supervises the others, orders the faults, and watches the
    /// control topic to place its events on the loop's ticks. Never a fault's target.
    Launcher,
}

impl Role {
    /// The processes the launcher starts, in [`Role::index`] order: a fault's possible
    /// targets, the restart policies' keys, the slots of per-process arrays.
    pub const PROCESSES: [Role; 4] = [Role::Plant, Role::Observer, Role::Controller, Role::Monitor];

    /// Its name in files, logs and reports.
    pub const fn name(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Observer => "observer",
            Role::Controller => "controller",
            Role::Monitor => "monitor",
            Role::Launcher => "launcher",
        }
    }

    /// Its slot in per-process arrays of [`Role::PROCESSES`]' length (the launcher's is 4,
    /// past their end: it has none).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The role of a name.
    pub fn from_name(name: &str) -> Option<Self> {
        [Role::Launcher]
            .into_iter()
            .chain(Self::PROCESSES)
            .find(|p| p.name() == name)
    }

    /// True for the three processes of the loop (they can delay, drop and corrupt).
    pub const fn in_loop(self) -> bool {
        matches!(self, Role::Plant | Role::Observer | Role::Controller)
    }

    /// True for the processes the launcher starts (all but itself).
    pub const fn is_process(self) -> bool {
        !matches!(self, Role::Launcher)
    }
}

impl core::fmt::Display for Role {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_the_processes_fill_their_slots() {
        for (i, p) in Role::PROCESSES.into_iter().enumerate() {
            assert_eq!(p.index(), i);
            assert_eq!(Role::from_name(p.name()), Some(p));
            assert!(p.is_process());
            let json = serde_json::to_string(&p).unwrap();
            assert_eq!(json, format!("\"{}\"", p.name()));
        }
        assert_eq!(Role::from_name("launcher"), Some(Role::Launcher));
        assert!(!Role::Launcher.is_process() && !Role::Launcher.in_loop());
        assert!(!Role::Monitor.in_loop() && Role::Plant.in_loop());
        assert_eq!(Role::from_name("Plant"), None);
    }
}
