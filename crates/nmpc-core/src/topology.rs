//! The run's topology, declared once (docs/design.md section 6): the six topics, who publishes
//! each, who subscribes and how deep, the history a topic keeps, and the order in which a
//! process creates its ports. Every process reads its subscribers' depths from here
//! (`nmpc_msgs::SubscriberOptions::of`), the services' limits are sized from it
//! (`nmpc_msgs::ServiceQos::for_topic`), and the plant's start check waits for the ports it
//! lists as needed at the start. `docs/architecture.md` shows [`markdown_table`] (a test keeps
//! the two equal).
//!
//! Creation order ([`ports_of`]): a process makes its publishers first, then its input
//! subscribers, and its `control` subscriber last, so that when the `Start` reaches it its
//! other ports are there. The monitor is the exception: it subscribes against the loop's
//! causal order (`control`, `truth`, `command`, `estimate`, `measurement` last), so that every
//! sample of a tick published after that tick's measurement reached it is delivered (what a
//! restarted monitor relies on). The plant's start check waits for every port it needs on
//! every topic, so neither order can start a run early.

use crate::role::Role;

/// The six topics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// plant -> observer, monitor: measurement `k`.
    Measurement,
    /// observer -> controller, monitor: estimate `k`.
    Estimate,
    /// controller -> plant, monitor: command `k`.
    Command,
    /// plant -> monitor: truth `k`.
    Truth,
    /// plant -> everyone: `Start`, `Stop`, `Abort`.
    Control,
    /// launcher -> the loop and the monitor: the faults ordered by hand (`launch inject`).
    Faults,
}

impl Topic {
    /// Every topic, in [`TOPOLOGY`] order.
    pub const ALL: [Topic; 6] = [
        Topic::Measurement,
        Topic::Estimate,
        Topic::Command,
        Topic::Truth,
        Topic::Control,
        Topic::Faults,
    ];

    /// The loop's four topics (one sample per tick), in the loop's causal order.
    pub const LOOP: [Topic; 4] = [
        Topic::Measurement,
        Topic::Estimate,
        Topic::Command,
        Topic::Truth,
    ];

    /// Its name: the last path element of its service name, and its name in reports.
    pub const fn name(self) -> &'static str {
        match self {
            Topic::Measurement => "measurement",
            Topic::Estimate => "estimate",
            Topic::Command => "command",
            Topic::Truth => "truth",
            Topic::Control => "control",
            Topic::Faults => "faults",
        }
    }

    /// Its row of [`TOPOLOGY`].
    pub fn link(self) -> &'static Link {
        &TOPOLOGY[self as usize]
    }
}

impl core::fmt::Display for Topic {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Depth of a follower's input (the observer's measurements, the controller's estimates):
/// 4096 ticks, 0.4 s at 10 kHz. The followers need *every* tick in order (the observer
/// integrates from `y_{k-1}` to `y_k`, the integral estimator sums every `e_q`); after a stall
/// they wake to a backlog and work through it in order instead of jumping a gap. A host can
/// stall one of them for 100 ms and more: on the AMD EPYC host the VM's CPU quota stopped a
/// vCPU for about 100.2 ms at a time, and with 1024 (0.1 s) the controller, which runs only
/// once the observer above it has worked off its own backlog, lost 1 to 4 estimates after
/// such a stop (two fresh-clone test runs of 17 December 2026).
pub const FOLLOWER_BUFFER: usize = 4096;

/// Depth of the plant's command subscriber (and of a restarted controller's measurement
/// subscriber): small, because it wants only the newest sample; stale ones are discarded by
/// sequence number.
pub const LOOP_BUFFER: usize = 4;

/// Depth of the monitor's subscribers: 8192 samples = 0.8 s at 10 kHz, so a monitor that
/// runs a few hundred ms late loses nothing.
pub const MONITOR_BUFFER: usize = 8192;

/// Samples of `control` kept for a late subscriber (and the depth of its subscribers): a
/// process that subscribes after the `Start` still gets it.
pub const CONTROL_HISTORY: usize = 16;

/// Samples of `faults` kept for a late subscriber (and the depth of its subscribers): every
/// order a run may get ([`crate::faults::MAX_HAND_FAULTS`]), so that a respawned process gets
/// the ones it missed.
pub const FAULTS_HISTORY: usize = crate::faults::MAX_HAND_FAULTS;

/// When a subscription exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum When {
    /// Always, and the plant's start check waits for it.
    AtStart,
    /// Always, but made after the start (the plant does not wait for it).
    AfterStart,
    /// Only in a respawned process (`--restarted`).
    Restarted,
}

/// One subscriber of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Subscription {
    /// Who subscribes.
    pub role: Role,
    /// Its buffer depth, samples (safe overflow: a full buffer loses its oldest sample).
    pub depth: usize,
    /// Samples of history it asks for on connect.
    pub history: usize,
    /// When it exists.
    pub when: When,
}

/// One topic's row of the topology.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Link {
    /// The topic.
    pub topic: Topic,
    /// Its only publisher.
    pub publisher: Role,
    /// Its subscribers.
    pub subscribers: &'static [Subscription],
    /// Samples the service keeps for late subscribers.
    pub history: usize,
}

const fn sub(role: Role, depth: usize, when: When) -> Subscription {
    Subscription {
        role,
        depth,
        history: 0,
        when,
    }
}

const fn control_sub(role: Role, when: When) -> Subscription {
    Subscription {
        role,
        depth: CONTROL_HISTORY,
        history: CONTROL_HISTORY,
        when,
    }
}

const fn faults_sub(role: Role) -> Subscription {
    Subscription {
        role,
        depth: FAULTS_HISTORY,
        history: FAULTS_HISTORY,
        // Not awaited by the start check (a test's run without a monitor starts as before):
        // the topic's history brings an order to a subscriber that connects later.
        when: When::AfterStart,
    }
}

/// The topology, one row per topic in [`Topic::ALL`] order.
pub const TOPOLOGY: [Link; 6] = [
    Link {
        topic: Topic::Measurement,
        publisher: Role::Plant,
        subscribers: &[
            sub(Role::Observer, FOLLOWER_BUFFER, When::AtStart),
            sub(Role::Monitor, MONITOR_BUFFER, When::AtStart),
            sub(Role::Controller, LOOP_BUFFER, When::Restarted),
        ],
        history: 0,
    },
    Link {
        topic: Topic::Estimate,
        publisher: Role::Observer,
        subscribers: &[
            sub(Role::Controller, FOLLOWER_BUFFER, When::AtStart),
            sub(Role::Monitor, MONITOR_BUFFER, When::AtStart),
        ],
        history: 0,
    },
    Link {
        topic: Topic::Command,
        publisher: Role::Controller,
        subscribers: &[
            sub(Role::Plant, LOOP_BUFFER, When::AtStart),
            sub(Role::Monitor, MONITOR_BUFFER, When::AtStart),
        ],
        history: 0,
    },
    Link {
        topic: Topic::Truth,
        publisher: Role::Plant,
        subscribers: &[sub(Role::Monitor, MONITOR_BUFFER, When::AtStart)],
        history: 0,
    },
    Link {
        topic: Topic::Control,
        publisher: Role::Plant,
        subscribers: &[
            control_sub(Role::Observer, When::AtStart),
            control_sub(Role::Controller, When::AtStart),
            control_sub(Role::Monitor, When::AtStart),
            control_sub(Role::Launcher, When::AfterStart),
        ],
        history: CONTROL_HISTORY,
    },
    // The launcher's publisher is not awaited by the plant's start check (a run started
    // without a launcher, by a test, has none); its history brings every order to a
    // subscriber that comes later.
    Link {
        topic: Topic::Faults,
        publisher: Role::Launcher,
        subscribers: &[
            faults_sub(Role::Plant),
            faults_sub(Role::Observer),
            faults_sub(Role::Controller),
            faults_sub(Role::Monitor),
        ],
        history: FAULTS_HISTORY,
    },
];

impl Link {
    /// `role`'s subscription to this topic, if it has one.
    pub fn subscription(&self, role: Role) -> Option<&'static Subscription> {
        self.subscribers.iter().find(|s| s.role == role)
    }

    /// True when the plant's start check waits for the topic's publisher (not for the
    /// launcher's `faults`).
    pub fn publisher_needed_at_start(&self) -> bool {
        self.publisher != Role::Launcher
    }

    /// The subscribers the plant's start check waits for.
    pub fn needed_at_start(&self) -> impl Iterator<Item = &'static Subscription> {
        self.subscribers.iter().filter(|s| s.when == When::AtStart)
    }

    /// The most subscribers the topic can have at once.
    pub fn max_subscribers(&self) -> usize {
        self.subscribers.len()
    }

    /// The deepest subscriber buffer.
    pub fn max_depth(&self) -> usize {
        self.subscribers.iter().map(|s| s.depth).max().unwrap_or(0)
    }
}

/// A port of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Port {
    /// It publishes the topic.
    Publishes(Topic),
    /// It subscribes to the topic.
    Subscribes(Topic, Subscription),
}

/// `role`'s ports in the order it creates them (`restarted`: a respawned process): its
/// publishers, then its subscribers, `control` last; the monitor's subscribers in reverse
/// causal order (see the module's doc).
pub fn ports_of(role: Role, restarted: bool) -> Vec<Port> {
    let publishes = TOPOLOGY
        .iter()
        .filter(|l| l.publisher == role)
        .map(|l| Port::Publishes(l.topic));
    let subscribes = TOPOLOGY.iter().filter_map(|l| {
        l.subscription(role)
            .filter(|s| restarted || s.when != When::Restarted)
            .map(|s| Port::Subscribes(l.topic, *s))
    });
    let mut ports: Vec<Port> = publishes.collect();
    if role == Role::Monitor {
        let mut subs: Vec<Port> = subscribes.collect();
        subs.reverse();
        ports.extend(subs);
    } else {
        let (control, inputs): (Vec<Port>, Vec<Port>) =
            subscribes.partition(|p| matches!(p, Port::Subscribes(Topic::Control, _)));
        ports.extend(inputs);
        ports.extend(control);
    }
    ports
}

/// The topology as the markdown table of `docs/architecture.md`.
pub fn markdown_table() -> String {
    let mut out =
        String::from("| topic | publisher | subscribers (depth) | history |\n|---|---|---|---|\n");
    for l in &TOPOLOGY {
        let subs: Vec<String> = l
            .subscribers
            .iter()
            .map(|s| {
                let when = match s.when {
                    When::AtStart => "",
                    When::AfterStart => ", after the start",
                    When::Restarted => ", when restarted",
                };
                format!("{} ({}{when})", s.role.name(), s.depth)
            })
            .collect();
        out.push_str(&format!(
            "| `{}` | {} | {} | {} |\n",
            l.topic.name(),
            l.publisher.name(),
            subs.join(", "),
            l.history
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_is_in_topic_order_with_one_publisher_each() {
        for (i, t) in Topic::ALL.into_iter().enumerate() {
            assert_eq!(TOPOLOGY[i].topic, t);
            assert_eq!(t.link().topic, t);
            assert!(TOPOLOGY[i].subscription(TOPOLOGY[i].publisher).is_none());
        }
    }

    #[test]
    fn only_control_and_faults_keep_history_and_their_subscribers_ask_for_it() {
        for l in &TOPOLOGY {
            let keeps = matches!(l.topic, Topic::Control | Topic::Faults);
            assert_eq!(l.history > 0, keeps, "{}", l.topic);
            for s in l.subscribers {
                assert!(s.history <= l.history && s.history <= s.depth);
            }
        }
    }

    #[test]
    fn every_loop_process_makes_its_control_subscriber_last() {
        for role in [
            Role::Plant,
            Role::Observer,
            Role::Controller,
            Role::Launcher,
        ] {
            for restarted in [false, true] {
                let ports = ports_of(role, restarted);
                let first_sub = ports
                    .iter()
                    .position(|p| matches!(p, Port::Subscribes(..)))
                    .unwrap_or(ports.len());
                assert!(ports[..first_sub]
                    .iter()
                    .all(|p| matches!(p, Port::Publishes(_))));
                if let Some(c) = ports
                    .iter()
                    .position(|p| matches!(p, Port::Subscribes(Topic::Control, _)))
                {
                    assert_eq!(c, ports.len() - 1, "{role:?}");
                }
            }
        }
    }

    #[test]
    fn the_processes_ports() {
        use Port::*;
        let topics = |role, restarted| -> Vec<(bool, Topic)> {
            ports_of(role, restarted)
                .into_iter()
                .map(|p| match p {
                    Publishes(t) => (true, t),
                    Subscribes(t, _) => (false, t),
                })
                .collect()
        };
        assert_eq!(
            topics(Role::Plant, false),
            [
                (true, Topic::Measurement),
                (true, Topic::Truth),
                (true, Topic::Control),
                (false, Topic::Command),
                (false, Topic::Faults)
            ]
        );
        assert_eq!(
            topics(Role::Controller, false),
            [
                (true, Topic::Command),
                (false, Topic::Estimate),
                (false, Topic::Faults),
                (false, Topic::Control)
            ]
        );
        assert_eq!(
            topics(Role::Controller, true),
            [
                (true, Topic::Command),
                (false, Topic::Measurement),
                (false, Topic::Estimate),
                (false, Topic::Faults),
                (false, Topic::Control)
            ]
        );
        let monitor: Vec<Topic> = topics(Role::Monitor, false).iter().map(|p| p.1).collect();
        assert_eq!(
            monitor,
            [
                Topic::Faults,
                Topic::Control,
                Topic::Truth,
                Topic::Command,
                Topic::Estimate,
                Topic::Measurement
            ]
        );
    }

    #[test]
    fn the_start_check_waits_for_the_loop_and_the_monitor() {
        let needed = |t: Topic| t.link().needed_at_start().count();
        assert_eq!(
            Topic::ALL.map(needed),
            [2, 2, 2, 1, 3, 0],
            "measurement (observer, monitor), estimate, command, truth, control, faults"
        );
    }

    #[test]
    fn the_architecture_doc_shows_this_table() {
        let doc = include_str!("../../../docs/architecture.md");
        assert!(
            doc.contains(&markdown_table()),
            "docs/architecture.md must contain the topology table as nmpc_core::topology::markdown_table() renders it:\n{}",
            markdown_table()
        );
    }
}
