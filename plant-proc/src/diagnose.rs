//! Naming the silent peer when a lockstep watchdog expires (after the loop, so allocation and
//! file reads are fine here).

use nmpc_msgs::{Command, Estimate, NodeInfo, NodeLiveness, RunId, Subscriber, TopicWatch};

use crate::ticks::Incoming;

/// What the plant can tell about one peer process from the run's node list and `/proc`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PeerState {
    /// No node of that name in the run: it exited (cleanly) or never started.
    Absent,
    /// Its node is there but its process is gone (killed or crashed).
    Dead {
        /// Its process id, when readable.
        pid: Option<i32>,
    },
    /// Its process exists.
    Alive {
        /// Its process id.
        pid: i32,
        /// The state letter of `/proc/<pid>/stat` (`S` sleeping, `R` running, `T` stopped,
        /// `Z` zombie, ...), when readable.
        state: Option<char>,
    },
    /// iceoryx2 could not tell.
    Unknown,
}

impl PeerState {
    /// The state of the node named `name` in `nodes`, reading `/proc` through `proc_state`.
    pub fn of(nodes: &[NodeInfo], name: &str, proc_state: impl Fn(i32) -> Option<char>) -> Self {
        let Some(n) = nodes.iter().find(|n| n.name.as_deref() == Some(name)) else {
            return PeerState::Absent;
        };
        match (n.liveness, n.pid) {
            (NodeLiveness::Alive, Some(pid)) => PeerState::Alive {
                pid,
                state: proc_state(pid),
            },
            (NodeLiveness::Dead, pid) => PeerState::Dead { pid },
            _ => PeerState::Unknown,
        }
    }

    /// True when the process cannot be answering: gone, dead, stopped or a zombie.
    pub fn is_out(&self) -> bool {
        match self {
            PeerState::Absent | PeerState::Dead { .. } => true,
            PeerState::Alive { state, .. } => matches!(state, Some('T' | 't' | 'Z' | 'X')),
            PeerState::Unknown => false,
        }
    }

    fn describe(&self) -> String {
        match self {
            PeerState::Absent => "has no node (exited or never started)".into(),
            PeerState::Dead { pid: Some(p) } => format!("is dead (pid {p})"),
            PeerState::Dead { pid: None } => "is dead".into(),
            PeerState::Alive { pid, state } => {
                let s = match state {
                    Some('T' | 't') => "stopped".to_string(),
                    Some('Z' | 'X') => "a zombie".to_string(),
                    Some('R') => "running".to_string(),
                    Some('S') => "sleeping".to_string(),
                    Some('D') => "in uninterruptible sleep".to_string(),
                    Some(c) => format!("in state {c}"),
                    None => "in an unreadable state".to_string(),
                };
                format!("is alive but {s} (pid {pid})")
            }
            PeerState::Unknown => "is in an unknown state".into(),
        }
    }
}

/// The state letter of `/proc/<pid>/stat` (the field after the parenthesised command name).
pub fn proc_state(pid: i32) -> Option<char> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    parse_stat_state(&stat)
}

fn parse_stat_state(stat: &str) -> Option<char> {
    stat.rsplit_once(')')?.1.trim_start().chars().next()
}

/// What the plant saw of its peers when command `k` did not come.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Evidence {
    /// The tick whose command is missing.
    pub tick: u64,
    /// The watchdog, ms.
    pub watchdog_ms: u64,
    /// How long the plant actually waited, ms.
    pub waited_ms: u64,
    /// The controller's command publisher was reported gone (dropped or dead).
    pub command_publisher_gone: bool,
    /// Publishers of `estimate` (the observer's) now.
    pub estimate_publishers: usize,
    /// Publishers of `command` (the controller's) now.
    pub command_publishers: usize,
    /// Subscribers that measurement `k` was delivered to.
    pub measurement_delivered: usize,
    /// The observer process.
    pub observer: PeerState,
    /// The controller process.
    pub controller: PeerState,
}

/// One error line naming the silent peer: the first one of the chain plant -> observer ->
/// controller that cannot be answering, or both when both look alive.
pub fn diagnose(e: &Evidence) -> String {
    let head = format!(
        "no command {} within the {} ms watchdog (waited {} ms)",
        e.tick, e.watchdog_ms, e.waited_ms
    );
    let observer_out = e.observer.is_out() || e.estimate_publishers == 0;
    let controller_out =
        e.controller.is_out() || e.command_publishers == 0 || e.command_publisher_gone;
    let context = format!(
        "observer {}, controller {}; estimate publishers {}, command publishers {}, measurement {} delivered to {} subscriber(s)",
        e.observer.describe(),
        e.controller.describe(),
        e.estimate_publishers,
        e.command_publishers,
        e.tick,
        e.measurement_delivered
    );
    if observer_out {
        format!("{head}: the observer is silent ({context})")
    } else if controller_out {
        format!("{head}: the controller is silent ({context})")
    } else {
        format!("{head}: the observer or the controller is silent (both look alive: {context})")
    }
}

/// The error line of a lockstep failure, naming the silent peer.
pub fn explain(
    f: &crate::ticks::Failure,
    watchdog_ms: u64,
    run_id: &RunId,
    estimate: &TopicWatch<Estimate>,
    command: &Subscriber<Command>,
) -> String {
    if let Incoming::Unexpected { seq } = f.incoming {
        return format!(
            "protocol error: waiting for command {} got command {seq}",
            f.tick
        );
    }
    let nodes = nmpc_msgs::list_nodes(run_id).unwrap_or_default();
    let evidence = Evidence {
        tick: f.tick,
        watchdog_ms,
        waited_ms: f.waited_ns / 1_000_000,
        command_publisher_gone: f.incoming == Incoming::PublisherGone,
        estimate_publishers: estimate.counts().publishers,
        command_publishers: command.publisher_count(),
        measurement_delivered: f.measurement_delivered,
        observer: PeerState::of(&nodes, "observer", proc_state),
        controller: PeerState::of(&nodes, "controller", proc_state),
    };
    diagnose(&evidence)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(name: &str, liveness: NodeLiveness, pid: i32) -> NodeInfo {
        NodeInfo {
            id: "x".into(),
            liveness,
            name: Some(name.into()),
            pid: Some(pid),
            executable: None,
        }
    }

    fn evidence(observer: PeerState, controller: PeerState) -> Evidence {
        Evidence {
            tick: 17,
            watchdog_ms: 2000,
            waited_ms: 2001,
            command_publisher_gone: false,
            estimate_publishers: 1,
            command_publishers: 1,
            measurement_delivered: 2,
            observer,
            controller,
        }
    }

    #[test]
    fn stat_state_parsing_survives_odd_names() {
        assert_eq!(parse_stat_state("123 (observer-proc) S 1 2 3"), Some('S'));
        assert_eq!(parse_stat_state("123 (a) b) T 1"), Some('T'));
        assert_eq!(parse_stat_state("garbage"), None);
        // Our own process is running (or at least readable).
        assert!(proc_state(std::process::id() as i32).is_some());
    }

    #[test]
    fn peer_states_from_the_node_list() {
        let nodes = [
            node("observer", NodeLiveness::Alive, 10),
            node("controller", NodeLiveness::Dead, 11),
        ];
        assert_eq!(
            PeerState::of(&nodes, "observer", |_| Some('T')),
            PeerState::Alive {
                pid: 10,
                state: Some('T')
            }
        );
        assert_eq!(
            PeerState::of(&nodes, "controller", |_| None),
            PeerState::Dead { pid: Some(11) }
        );
        assert_eq!(
            PeerState::of(&nodes, "monitor", |_| None),
            PeerState::Absent
        );
    }

    #[test]
    fn names_the_first_silent_peer() {
        let sleeping = |pid| PeerState::Alive {
            pid,
            state: Some('S'),
        };
        let stopped = |pid| PeerState::Alive {
            pid,
            state: Some('T'),
        };
        let d = diagnose(&evidence(stopped(1), sleeping(2)));
        assert!(
            d.starts_with(
                "no command 17 within the 2000 ms watchdog (waited 2001 ms): the observer is silent"
            ),
            "{d}"
        );
        assert!(d.contains("observer is alive but stopped (pid 1)"), "{d}");
        let d = diagnose(&evidence(sleeping(1), PeerState::Dead { pid: Some(2) }));
        assert!(d.contains("the controller is silent"), "{d}");
        let d = diagnose(&evidence(sleeping(1), PeerState::Absent));
        assert!(d.contains("the controller is silent"), "{d}");
        let mut gone = evidence(sleeping(1), sleeping(2));
        gone.command_publisher_gone = true;
        assert!(diagnose(&gone).contains("the controller is silent"));
        let mut no_estimates = evidence(sleeping(1), sleeping(2));
        no_estimates.estimate_publishers = 0;
        assert!(diagnose(&no_estimates).contains("the observer is silent"));
        let d = diagnose(&evidence(sleeping(1), sleeping(2)));
        assert!(
            d.contains("the observer or the controller is silent"),
            "{d}"
        );
    }
}
