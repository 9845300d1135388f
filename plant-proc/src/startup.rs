//! Before tick 0: which ports every topic of a run must have (docs/processes.md step 3), and the
//! bounded, 1 ms polled wait until they are all there.

use std::time::Duration;

use nmpc_msgs::iceoryx2::node::NodeWaitFailure;
use nmpc_msgs::iceoryx2::prelude::Node;
use nmpc_msgs::{PortCounts, Svc, Topic};

/// The ports one topic needs before a run may start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Expected {
    /// The topic.
    pub topic: Topic,
    /// Publishers (always 1), and who that is.
    pub publishers: usize,
    /// Who publishes.
    pub publisher: &'static str,
    /// Subscribers at least, and who they are.
    pub subscribers: usize,
    /// Who subscribes.
    pub subscriber_names: &'static str,
}

/// docs/processes.md step 3: measurement (1, 2), estimate (1, 2), command (1, 2), truth (1, 1),
/// control (1, 3). The order is the order of [`PortCounts`] arrays below.
pub const EXPECTED: [Expected; 5] = [
    Expected {
        topic: Topic::Measurement,
        publishers: 1,
        publisher: "plant",
        subscribers: 2,
        subscriber_names: "observer, monitor",
    },
    Expected {
        topic: Topic::Estimate,
        publishers: 1,
        publisher: "observer",
        subscribers: 2,
        subscriber_names: "controller, monitor",
    },
    Expected {
        topic: Topic::Command,
        publishers: 1,
        publisher: "controller",
        subscribers: 2,
        subscriber_names: "plant, monitor",
    },
    Expected {
        topic: Topic::Truth,
        publishers: 1,
        publisher: "plant",
        subscribers: 1,
        subscriber_names: "monitor",
    },
    Expected {
        topic: Topic::Control,
        publishers: 1,
        publisher: "plant",
        subscribers: 3,
        subscriber_names: "observer, controller, monitor",
    },
];

/// True when every topic has its expected ports (`counts[i]` belongs to `EXPECTED[i]`).
pub fn all_connected(counts: &[PortCounts; 5]) -> bool {
    EXPECTED
        .iter()
        .zip(counts)
        .all(|(e, c)| c.satisfies(e.publishers, e.subscribers))
}

/// One line per topic that lacks ports, naming who is expected, e.g.
/// `estimate: 0 of 1 publisher (observer) [0 notifier(s)]; 1 of 2 subscribers (controller, monitor) [1 listener(s)]`.
pub fn describe_missing(counts: &[PortCounts; 5]) -> Vec<String> {
    EXPECTED
        .iter()
        .zip(counts)
        .filter(|(e, c)| !c.satisfies(e.publishers, e.subscribers))
        .map(|(e, c)| {
            format!(
                "{}: {} of {} publisher ({}) [{} notifier(s)]; {} of {} subscribers ({}) [{} listener(s)]",
                e.topic.name(),
                c.publishers,
                e.publishers,
                e.publisher,
                c.notifiers,
                c.subscribers,
                e.subscribers,
                e.subscriber_names,
                c.listeners
            )
        })
        .collect()
}

/// How the wait for the peers ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StartWait {
    /// Every topic has its ports.
    Ready {
        /// How long it took.
        waited: Duration,
    },
    /// The timeout passed first; the counts at that moment.
    TimedOut([PortCounts; 5]),
    /// SIGINT/SIGTERM while waiting.
    Terminated,
}

/// Polls `counts()` every millisecond (with `node.wait`, which also reports termination
/// requests) until [`all_connected`] or `timeout`. Outside any real-time loop.
pub fn wait_for_peers(
    node: &Node<Svc>,
    timeout: Duration,
    mut counts: impl FnMut() -> [PortCounts; 5],
) -> StartWait {
    let start = std::time::Instant::now();
    loop {
        let now = counts();
        if all_connected(&now) {
            return StartWait::Ready {
                waited: start.elapsed(),
            };
        }
        if start.elapsed() >= timeout {
            return StartWait::TimedOut(now);
        }
        match node.wait(Duration::from_millis(1)) {
            Ok(()) => {}
            Err(NodeWaitFailure::TerminationRequest) => return StartWait::Terminated,
            // SIGINT (or another signal) interrupted the sleep: the next wait reports a
            // termination request if that is what it was.
            Err(NodeWaitFailure::Interrupt) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn full() -> [PortCounts; 5] {
        EXPECTED.map(|e| PortCounts {
            publishers: e.publishers,
            subscribers: e.subscribers,
            notifiers: e.publishers,
            listeners: e.subscribers,
        })
    }

    #[test]
    fn the_table_is_the_protocol() {
        let topics: Vec<_> = EXPECTED.iter().map(|e| e.topic).collect();
        assert_eq!(topics, Topic::ALL.to_vec());
        let subs: Vec<_> = EXPECTED.iter().map(|e| e.subscribers).collect();
        assert_eq!(subs, [2, 2, 2, 1, 3]);
        assert!(EXPECTED.iter().all(|e| e.publishers == 1));
    }

    #[test]
    fn connected_only_when_every_topic_has_its_ports() {
        let c = full();
        assert!(all_connected(&c));
        assert!(describe_missing(&c).is_empty());
        // An extra subscriber (a second monitor) is fine.
        let mut extra = c;
        extra[3].subscribers += 1;
        extra[3].listeners += 1;
        assert!(all_connected(&extra));
        // The observer is missing: no estimate publisher, one measurement and control
        // subscriber short.
        let mut no_observer = c;
        no_observer[0].subscribers = 1;
        no_observer[0].listeners = 1;
        no_observer[1] = PortCounts {
            publishers: 0,
            notifiers: 0,
            ..c[1]
        };
        no_observer[4].subscribers = 2;
        no_observer[4].listeners = 2;
        assert!(!all_connected(&no_observer));
        let lines = describe_missing(&no_observer);
        assert_eq!(lines.len(), 3, "{lines:#?}");
        assert!(lines[0].starts_with("measurement: 1 of 1 publisher"));
        assert!(lines[0].contains("1 of 2 subscribers (observer, monitor)"));
        assert!(lines[1].starts_with("estimate: 0 of 1 publisher (observer)"));
        assert!(lines[2].starts_with("control:"));
        // A subscriber whose listener is not created yet does not count as connected.
        let mut half = c;
        half[2].listeners = 1;
        assert!(!all_connected(&half));
    }
}
