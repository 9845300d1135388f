//! Before tick 0: which ports every topic of a run must have (docs/processes.md step 3), and the
//! bounded, 1 ms polled wait until they are all there.

use std::time::Duration;

use nmpc_msgs::iceoryx2::node::NodeWaitFailure;
use nmpc_msgs::iceoryx2::prelude::Node;
use nmpc_msgs::{PortCounts, Svc, Topic};

/// The ports `topic` needs before a run may start: its publisher and the subscribers the
/// topology marks as needed at the start ([`nmpc_core::topology::When::AtStart`]).
fn needed(topic: Topic) -> (usize, usize) {
    let link = topic.link();
    (
        usize::from(link.publisher_needed_at_start()),
        link.needed_at_start().count(),
    )
}

/// Who those subscribers are, e.g. `observer, monitor`.
fn needed_names(topic: Topic) -> String {
    let names: Vec<&str> = topic
        .link()
        .needed_at_start()
        .map(|s| s.role.name())
        .collect();
    names.join(", ")
}

/// True when every topic has its expected ports (`counts[i]` belongs to `Topic::ALL[i]`).
pub fn all_connected(counts: &[PortCounts; 6]) -> bool {
    Topic::ALL.iter().zip(counts).all(|(&t, c)| connected(t, c))
}

/// `topic`'s ports are there: its publisher, exactly one (none or one for a publisher the
/// start does not wait for, the launcher's), and the subscribers needed at the start.
fn connected(topic: Topic, c: &PortCounts) -> bool {
    let (p, s) = needed(topic);
    c.satisfies(p, s) || (p == 0 && c.satisfies(1, s))
}

/// One line per topic that lacks ports, naming who is expected, e.g.
/// `estimate: 0 of 1 publisher (observer) [0 notifier(s)]; 1 of 2 subscribers (controller, monitor) [1 listener(s)]`.
pub fn describe_missing(counts: &[PortCounts; 6]) -> Vec<String> {
    Topic::ALL
        .iter()
        .zip(counts)
        .filter(|(&t, c)| !connected(t, c))
        .map(|(&t, c)| {
            let (p, s) = needed(t);
            format!(
                "{}: {} of {} publisher ({}) [{} notifier(s)]; {} of {} subscribers ({}) [{} listener(s)]",
                t.name(),
                c.publishers,
                p,
                t.link().publisher.name(),
                c.notifiers,
                c.subscribers,
                s,
                needed_names(t),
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
    TimedOut([PortCounts; 6]),
    /// SIGINT/SIGTERM while waiting.
    Terminated,
}

/// Polls `counts()` every millisecond (with `node.wait`, which also reports termination
/// requests) until [`all_connected`] or `timeout`. Outside any real-time loop.
pub fn wait_for_peers(
    node: &Node<Svc>,
    timeout: Duration,
    mut counts: impl FnMut() -> [PortCounts; 6],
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

    fn full() -> [PortCounts; 6] {
        Topic::ALL.map(|t| {
            let (p, s) = needed(t);
            PortCounts {
                publishers: p,
                subscribers: s,
                notifiers: p,
                listeners: s,
            }
        })
    }

    #[test]
    fn the_start_check_is_the_topologys() {
        assert_eq!(Topic::ALL.map(|t| needed(t).1), [2, 2, 2, 1, 3, 0]);
        assert_eq!(
            needed(Topic::Faults).0,
            0,
            "the launcher's publisher is not awaited"
        );
        assert_eq!(
            needed_names(Topic::Control),
            "observer, controller, monitor"
        );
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
