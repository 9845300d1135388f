//! Node creation with a per-run prefix, service settings, and typed publisher/subscriber
//! wrappers that pair each publish-subscribe port with an event port for wake-ups.

use core::fmt::Debug;
use core::marker::PhantomData;

use iceoryx2::node::NodeCreationFailure;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;

use crate::error::IpcError;
use crate::topics::{run_config, RunId, Svc, Topic, Topics};
use crate::Message;
use nmpc_core::Role;

/// The publish-subscribe service of a topic carrying `M`.
type PubSubFactory<M> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, M, ()>;
/// The event service paired with a topic.
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<Svc>;

/// Event id sent by [`Publisher::publish`] after each sample.
pub const EVENT_SAMPLE: EventId = EventId::new(0);
/// Event id emitted by iceoryx2 when the publisher's notifier is dropped (clean shutdown).
pub const EVENT_PUBLISHER_DROPPED: EventId = EventId::new(1);
/// Event id emitted by iceoryx2 when the publisher's process was found dead (emitted by the
/// process that cleans the dead node up, e.g. the launcher).
pub const EVENT_PUBLISHER_DEAD: EventId = EventId::new(2);

pub use nmpc_core::topology::{CONTROL_HISTORY, FOLLOWER_BUFFER, LOOP_BUFFER, MONITOR_BUFFER};

/// Creates an iceoryx2 node for `run` named `name` (e.g. `"plant"`).
///
/// Node creation also cleans up dead nodes of the same prefix (iceoryx2's
/// `cleanup_dead_nodes_on_creation`), which can take tens of milliseconds: create nodes before
/// the real-time loop, never inside it. Termination signals (SIGINT/SIGTERM) are captured by
/// iceoryx2 and reported through the [`Waiter`](crate::Waiter).
///
/// The run's node id source is made private to this user once the node exists
/// ([`secure_node_id_source`](crate::trust::secure_node_id_source)). When iceoryx2 cannot make
/// a node id (`UnableToGenerateUniqueNodeId`) because the node id source is corrupt, open to
/// others or another user's, it is replaced by a fresh private one and the creation is tried
/// once more; if that fails too, [`IpcError::NodeCreateIdSource`] says what was wrong with it.
pub fn create_node(run: &RunId, name: &str) -> Result<Node<Svc>, IpcError> {
    create_node_with(run, name, SignalHandlingMode::HandleTerminationRequests)
}

/// The launcher's node: [`create_node`] without iceoryx2's SIGINT/SIGTERM handling (the
/// launcher's own handler stops the run after the current tick and names the signal).
pub fn create_launcher_node(run: &RunId, name: &str) -> Result<Node<Svc>, IpcError> {
    create_node_with(run, name, SignalHandlingMode::Disabled)
}

/// [`create_node`] with iceoryx2's handling of SIGINT/SIGTERM as `signals` says: the
/// launcher's node takes `Disabled`, so that its own handler (which stops the run after the
/// current tick and says which signal stopped it) stays the one installed.
pub fn create_node_with(
    run: &RunId,
    name: &str,
    signals: SignalHandlingMode,
) -> Result<Node<Svc>, IpcError> {
    // Before iceoryx2 creates anything under its root: a root another user controls is
    // refused (a few system calls, at a process's start, never in a loop).
    crate::trust::check_root_dir()?;
    let config = run_config(run)?;
    let node_name = NodeName::new(name).map_err(|_| IpcError::InvalidName {
        what: "node name",
        value: name.to_owned(),
    })?;
    let build = || {
        NodeBuilder::new()
            .config(&config)
            .name(&node_name)
            .signal_handling_mode(signals)
            .create::<Svc>()
    };
    let node = match build() {
        Ok(node) => node,
        Err(NodeCreationFailure::UnableToGenerateUniqueNodeId) => {
            retry_on_a_fresh_id_source(run, name, &build)?
        }
        Err(source) => {
            return Err(not_permitted(run).unwrap_or(IpcError::NodeCreate {
                name: name.to_owned(),
                source,
            }))
        }
    };
    match crate::trust::secure_node_id_source(run)? {
        crate::trust::Secured::Replaced(
            problem @ crate::trust::NodeIdSourceProblem::OpenToOthers { .. },
        ) => {
            tracing::debug!(run = %run, "made the run's node id source private (it was {problem})");
        }
        crate::trust::Secured::Replaced(problem) => {
            tracing::error!(
                run = %run,
                "the run's node id source was {problem}: replaced with a fresh private one (someone tampered with it?)"
            );
        }
        crate::trust::Secured::AlreadyPrivate | crate::trust::Secured::Missing => {}
    }
    Ok(node)
}

/// Creates a node for `run` named `name` that cleans no dead node on creation: for a process
/// that only watches a run (`launch top`), which must not take the launcher's or the
/// respawned processes' cleanup upon itself, nor pay its tens of milliseconds.
///
/// Unlike [`create_node`] it neither replaces nor secures the run's node id source (a viewer
/// changes nothing of the run); a failure is [`IpcError::NodeCreate`].
pub fn create_watcher_node(run: &RunId, name: &str) -> Result<Node<Svc>, IpcError> {
    let mut config = run_config(run)?;
    config.global.node.cleanup_dead_nodes_on_creation = false;
    let node_name = NodeName::new(name).map_err(|_| IpcError::InvalidName {
        what: "node name",
        value: name.to_owned(),
    })?;
    NodeBuilder::new()
        .config(&config)
        .name(&node_name)
        .create::<Svc>()
        .map_err(|source| {
            // iceoryx2's words (`UnableToGenerateUniqueNodeId`, `InternalError`) do not say
            // that the run is another user's: say that first when it is.
            not_permitted(run).unwrap_or(IpcError::NodeCreate {
                name: name.to_owned(),
                source,
            })
        })
}

/// When this user may not open iceoryx2's directory or `run`'s node id source because
/// another user owns it: the error that says so.
pub(crate) fn not_permitted(run: &RunId) -> Option<IpcError> {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::fs::MetadataExt;
    let config = run_config(run).ok()?;
    let root = std::path::PathBuf::from(config.global.root_path().to_string());
    let id_source = crate::trust::node_id_source_path(run).ok()?;
    let me = nmpc_fs::euid();
    let rwx = libc::R_OK | libc::W_OK | libc::X_OK;
    let rw = libc::R_OK | libc::W_OK;
    [
        ("iceoryx2's directory", root, rwx),
        ("the run's node id source", id_source, rw),
    ]
    .into_iter()
    .find_map(|(what, path, want)| {
        let m = std::fs::symlink_metadata(&path).ok()?;
        let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
        // SAFETY: a NUL-terminated path; faccessat only reads it.
        let ok = unsafe { libc::faccessat(libc::AT_FDCWD, c.as_ptr(), want, libc::AT_EACCESS) };
        (m.uid() != me && ok != 0).then(|| IpcError::NotPermitted {
            what,
            path,
            owner: nmpc_fs::describe_uid(m.uid()),
            mode: m.mode() & 0o7777,
        })
    })
}

/// iceoryx2 could not make a node id: find out why, replace the node id source when it is
/// the cause, and try once more.
fn retry_on_a_fresh_id_source(
    run: &RunId,
    name: &str,
    build: &dyn Fn() -> Result<Node<Svc>, NodeCreationFailure>,
) -> Result<Node<Svc>, IpcError> {
    let path = crate::trust::node_id_source_path(run)?;
    let problem = match crate::trust::inspect_node_id_source(run)? {
        crate::trust::NodeIdSourceState::Problem(p) => p,
        state => {
            return Err(IpcError::NodeCreateIdSource {
                name: name.to_owned(),
                path,
                problem: match state {
                    crate::trust::NodeIdSourceState::Missing => "missing".into(),
                    _ => "private and holds iceoryx2's version word".into(),
                },
                detail: "yet iceoryx2 could not make a node id from it (UnableToGenerateUniqueNodeId; see its log above)"
                    .into(),
            })
        }
    };
    tracing::error!(
        run = %run,
        node = name,
        "iceoryx2 cannot make a node id: the run's node id source {} is {problem} (someone tampered with it?); replacing it with a fresh private one",
        path.display()
    );
    let fail = |detail: String| IpcError::NodeCreateIdSource {
        name: name.to_owned(),
        path: path.clone(),
        problem: problem.to_string(),
        detail,
    };
    crate::trust::replace_node_id_source(run)
        .map_err(|e| fail(format!("replacing it failed: {e}")))?;
    build().map_err(|e| fail(format!("it was replaced, and the retry failed too: {e:?}")))
}

/// Service-level settings of one topic. Every process of a run must open a topic with the
/// same values (the first opener creates the service with them; later openers are checked
/// against them), so they come from [`ServiceQos::for_topic`] unless a test overrides them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceQos {
    /// 1: a second publisher is refused (`PublisherCreateError::ExceedsMaxSupportedPublishers`).
    pub max_publishers: usize,
    /// Subscribers the service supports (loop consumer + monitor + spares).
    pub max_subscribers: usize,
    /// Nodes that may open the service.
    pub max_nodes: usize,
    /// Largest buffer a subscriber may ask for (the monitor's).
    pub subscriber_max_buffer_size: usize,
    /// Samples a subscriber may hold borrowed at once.
    pub subscriber_max_borrowed_samples: usize,
    /// Samples kept for late-joining subscribers (0 for the loop topics).
    pub history_size: usize,
    /// Event listeners the paired event service supports.
    pub max_listeners: usize,
    /// Samples a publisher may have loaned at once.
    pub publisher_max_loaned_samples: usize,
}

impl ServiceQos {
    /// The settings used for `topic` in this system, sized from its row of the topology
    /// ([`nmpc_core::topology::TOPOLOGY`]).
    ///
    /// All topics: one publisher, safe overflow on (a full subscriber buffer drops its oldest
    /// sample; the publisher never blocks), `DiscardData` backpressure. Room for one
    /// subscriber more than the table lists: a respawned process subscribes while its dead
    /// predecessor's port may still be there. `Control` keeps its history
    /// ([`CONTROL_HISTORY`]) so a process that subscribes after the plant's `Start` still
    /// gets it. The publisher preallocates `max_subscribers * (buffer + borrowed) + history +
    /// loaned` samples (about 20 MB of shared memory for `Truth`, 616 B in ABI v4).
    pub fn for_topic(topic: Topic) -> Self {
        let link = topic.link();
        Self {
            max_publishers: 1,
            max_subscribers: link.max_subscribers() + 1,
            max_nodes: 8,
            subscriber_max_buffer_size: link.max_depth(),
            subscriber_max_borrowed_samples: 2,
            history_size: link.history,
            max_listeners: link.max_subscribers() + 1,
            publisher_max_loaned_samples: 2,
        }
    }
}

/// Options of one subscriber port.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubscriberOptions {
    /// Receive buffer depth (<= the service's `subscriber_max_buffer_size`). With safe overflow,
    /// when full the oldest sample is overwritten.
    pub buffer_size: usize,
    /// Samples of history to request on connect (<= the service's `history_size` and
    /// `buffer_size`); only `Control` keeps history.
    pub history_request: usize,
}

impl SubscriberOptions {
    /// `role`'s options for `topic` from the topology, or `None` when the topology gives
    /// `role` no subscriber of `topic`.
    pub fn of(topic: Topic, role: Role) -> Option<Self> {
        topic.link().subscription(role).map(|s| Self {
            buffer_size: s.depth,
            history_request: s.history,
        })
    }

    /// Options for a loop process ([`LOOP_BUFFER`], no history).
    pub fn for_loop() -> Self {
        Self {
            buffer_size: LOOP_BUFFER,
            history_request: 0,
        }
    }

    /// Options for the monitor ([`MONITOR_BUFFER`], no history).
    pub fn for_monitor() -> Self {
        Self {
            buffer_size: MONITOR_BUFFER,
            history_request: 0,
        }
    }

    /// Options for control messages: [`CONTROL_HISTORY`] deep, the whole history.
    pub fn for_control() -> Self {
        Self {
            buffer_size: CONTROL_HISTORY,
            history_request: CONTROL_HISTORY,
        }
    }
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|_| IpcError::InvalidName {
        what: "service name",
        value: name.to_owned(),
    })
}

fn open_pubsub<M: Message>(
    node: &Node<Svc>,
    name: &str,
    qos: &ServiceQos,
) -> Result<PubSubFactory<M>, IpcError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<M>()
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .history_size(qos.history_size)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|source| IpcError::PubSubService {
            service: name.to_owned(),
            source,
        })
}

fn open_event(node: &Node<Svc>, name: &str, qos: &ServiceQos) -> Result<EventFactory, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(qos.max_publishers)
        .max_listeners(qos.max_listeners)
        .max_nodes(qos.max_nodes)
        .event_id_max_value(EVENT_PUBLISHER_DEAD.as_value())
        .notifier_dropped_event(EVENT_PUBLISHER_DROPPED)
        .notifier_dead_event(EVENT_PUBLISHER_DEAD)
        .open_or_create()
        .map_err(|source| IpcError::EventService {
            service: name.to_owned(),
            source,
        })
}

/// How many ports a topic has right now, as iceoryx2's dynamic service config reports them
/// (a port counts from its creation until it is dropped, or until a dead process's ports are
/// cleaned up).
///
/// A subscriber created before a sample is sent receives it: the publisher connects to every
/// subscriber registered in the service inside `send()`, and the samples wait in that
/// connection until the subscriber's first `receive()` maps it. So "the expected counts are
/// reached" is the condition for starting a run without losing its first samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PortCounts {
    /// Publishers of the publish-subscribe service (0 or 1 here).
    pub publishers: usize,
    /// Subscribers of the publish-subscribe service.
    pub subscribers: usize,
    /// Notifiers of the paired event service (one per [`Publisher`]).
    pub notifiers: usize,
    /// Listeners of the paired event service (one per [`Subscriber`]).
    pub listeners: usize,
}

impl PortCounts {
    /// True when the topic has `publishers` publishers (with their notifiers) and at least
    /// `subscribers` subscribers (with their listeners). Extra subscribers (a second monitor,
    /// a test probe) are allowed; a missing or extra publisher is not.
    pub fn satisfies(&self, publishers: usize, subscribers: usize) -> bool {
        self.publishers == publishers
            && self.notifiers == publishers
            && self.subscribers >= subscribers
            && self.listeners >= subscribers
    }
}

impl core::fmt::Display for PortCounts {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "{} publisher(s) / {} notifier(s), {} subscriber(s) / {} listener(s)",
            self.publishers, self.notifiers, self.subscribers, self.listeners
        )
    }
}

/// A handle on a topic's two services that owns no port: for a process that must watch who is
/// connected to a topic it neither publishes nor subscribes (the plant watching `estimate`
/// before it starts a run). Opening it creates the services with [`ServiceQos::for_topic`] if
/// nobody has yet.
pub struct TopicWatch<M: Message> {
    ports: Box<dyn ports::WatchPorts>,
    service: String,
    _message: PhantomData<fn() -> M>,
}

impl<M: Message> Debug for TopicWatch<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("TopicWatch")
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

impl<M: Message> TopicWatch<M> {
    /// Opens (or creates) the topic of `M` in `topics` with [`ServiceQos::for_topic`].
    pub fn open(node: &Node<Svc>, topics: &Topics) -> Result<Self, IpcError> {
        Self::open_with_qos(node, topics, &ServiceQos::for_topic(M::TOPIC))
    }

    /// Like [`TopicWatch::open`] with explicit service settings.
    pub fn open_with_qos(
        node: &Node<Svc>,
        topics: &Topics,
        qos: &ServiceQos,
    ) -> Result<Self, IpcError> {
        let service = topics.service_name_of::<M>();
        Ok(Self {
            ports: M::watch_ports(node, &service, qos)?,
            service,
            _message: PhantomData,
        })
    }

    /// The topic's port counts now (reads shared memory; no system call).
    pub fn counts(&self) -> PortCounts {
        self.ports.counts()
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}

/// What [`Publisher::publish`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Published {
    /// The `publish_time_ns` stamped into the header (CLOCK_MONOTONIC ns).
    pub publish_time_ns: u64,
    /// Subscribers the sample was delivered to.
    pub delivered: usize,
}

/// The one publisher of a topic, paired with the notifier that wakes its subscribers.
pub struct Publisher<M: Message> {
    ports: Box<dyn ports::PublisherPorts<M>>,
    service: String,
}

impl<M: Message> Debug for Publisher<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Publisher")
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

impl<M: Message> Publisher<M> {
    /// Opens (or creates) the topic of `M` in `topics` and creates its publisher, with
    /// [`ServiceQos::for_topic`].
    ///
    /// Refused with [`IpcError::PublisherCreate`]
    /// (`ExceedsMaxSupportedPublishers`, see [`IpcError::is_publisher_taken`]) when the topic
    /// already has a publisher.
    pub fn create(node: &Node<Svc>, topics: &Topics) -> Result<Self, IpcError> {
        Self::create_with_qos(node, topics, &ServiceQos::for_topic(M::TOPIC))
    }

    /// Like [`Publisher::create`] with explicit service settings.
    pub fn create_with_qos(
        node: &Node<Svc>,
        topics: &Topics,
        qos: &ServiceQos,
    ) -> Result<Self, IpcError> {
        let service = topics.service_name_of::<M>();
        Ok(Self {
            ports: M::publisher_ports(node, &service, qos)?,
            service,
        })
    }

    /// Publishes `msg` zero-copy and wakes the subscribers.
    ///
    /// Stamps `header.publish_time_ns = now_ns()`, then `loan_uninit` -> `write_payload` ->
    /// `send` (the payload is written once, into shared memory), then `notify`. Never blocks:
    /// a full subscriber buffer drops its oldest sample (safe overflow).
    pub fn publish(&self, msg: &M) -> Result<Published, IpcError> {
        self.ports.send(msg, true)
    }

    /// Publishes `msg` like [`Publisher::publish`] without notifying: for a sample nobody
    /// waits for (a skipped tick's, which the reader takes with the next notified one), so
    /// that a burst of them wakes nobody up.
    pub fn publish_quiet(&self, msg: &M) -> Result<Published, IpcError> {
        self.ports.send(msg, false)
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Connects to every subscriber and listener the topic has now, instead of in the next
    /// [`Publisher::publish`] (which connects to new ones itself: this only moves the cost).
    /// Setting up a connection opens and maps shared memory, tens of microseconds or more: call
    /// it once the peers are there and before the first tick, so that tick 0 does not pay.
    pub fn connect(&self) -> Result<(), IpcError> {
        self.ports.connect(&self.service)
    }

    /// Subscribers connected to this topic now (all processes; reads shared memory). Samples
    /// published from now on reach each of them.
    pub fn subscriber_count(&self) -> usize {
        self.counts().subscribers
    }

    /// Event listeners of this topic now (one per [`Subscriber`]): who will be woken.
    pub fn listener_count(&self) -> usize {
        self.counts().listeners
    }

    /// All port counts of this topic now.
    pub fn counts(&self) -> PortCounts {
        self.ports.counts()
    }
}

/// A subscriber of a topic, paired with the event listener a [`Waiter`](crate::Waiter) waits on.
pub struct Subscriber<M: Message> {
    ports: Box<dyn ports::SubscriberPorts<M>>,
    service: String,
}

impl<M: Message> Debug for Subscriber<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Subscriber")
            .field("service", &self.service)
            .field("buffer_size", &self.ports.buffer_size())
            .finish_non_exhaustive()
    }
}

impl<M: Message> Subscriber<M> {
    /// Opens (or creates) the topic of `M` and creates a subscriber plus its listener, with
    /// [`ServiceQos::for_topic`].
    pub fn create(
        node: &Node<Svc>,
        topics: &Topics,
        options: SubscriberOptions,
    ) -> Result<Self, IpcError> {
        Self::create_with_qos(node, topics, options, &ServiceQos::for_topic(M::TOPIC))
    }

    /// Creates `role`'s subscriber of `M`'s topic with the depth and history the topology
    /// gives it ([`SubscriberOptions::of`]); [`IpcError::NotInTopology`] if it gives none.
    pub fn create_for(node: &Node<Svc>, topics: &Topics, role: Role) -> Result<Self, IpcError> {
        let options = SubscriberOptions::of(M::TOPIC, role).ok_or(IpcError::NotInTopology {
            topic: M::TOPIC.name(),
            role: role.name(),
        })?;
        Self::create(node, topics, options)
    }

    /// Like [`Subscriber::create`] with explicit service settings.
    pub fn create_with_qos(
        node: &Node<Svc>,
        topics: &Topics,
        options: SubscriberOptions,
        qos: &ServiceQos,
    ) -> Result<Self, IpcError> {
        let service = topics.service_name_of::<M>();
        Ok(Self {
            ports: M::subscriber_ports(node, &service, options, qos)?,
            service,
        })
    }

    /// Takes the oldest buffered sample, copied out (messages are a few hundred bytes).
    pub fn try_recv(&self) -> Result<Option<M>, IpcError> {
        self.ports.receive()
    }

    /// True when a sample is buffered (nothing is taken). Shared memory only.
    pub fn has_samples(&self) -> Result<bool, IpcError> {
        self.ports.has_samples(&self.service)
    }

    /// Drains the buffer and returns the newest sample and how many older ones were skipped.
    pub fn try_recv_latest(&self) -> Result<Option<(M, usize)>, IpcError> {
        let mut latest = None;
        let mut skipped = 0usize;
        while let Some(m) = self.try_recv()? {
            if latest.replace(m).is_some() {
                skipped += 1;
            }
        }
        Ok(latest.map(|m| (m, skipped)))
    }

    /// Calls `f` for every buffered sample, oldest first, on the sample in shared memory
    /// (nothing is copied); returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&M)) -> Result<usize, IpcError> {
        self.ports.drain(&mut f)
    }

    /// The event listener to attach to a [`WaitCtx`](crate::WaitCtx).
    pub fn listener(&self) -> &Listener<Svc> {
        self.ports.listener()
    }

    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Connects to the topic's publisher now (maps its data segment), instead of in the next
    /// receive: call it once the publisher is there and before the first tick. Samples already
    /// sent stay buffered.
    pub fn connect(&self) -> Result<(), IpcError> {
        self.ports.connect(&self.service)
    }

    /// Publishers of this topic now (0 or 1; reads shared memory).
    pub fn publisher_count(&self) -> usize {
        self.counts().publishers
    }

    /// Event notifiers of this topic now (one per [`Publisher`]).
    pub fn notifier_count(&self) -> usize {
        self.counts().notifiers
    }

    /// All port counts of this topic now.
    pub fn counts(&self) -> PortCounts {
        self.ports.counts()
    }
}

/// The iceoryx2 ports behind [`Publisher`], [`Subscriber`] and [`TopicWatch`], built once per
/// message type in this crate.
///
/// iceoryx2's ports and service builders are generic over the payload and the service type; a
/// generic wrapper would have every crate that opens a topic compile them anew (release builds
/// share no generic code between crates: 40 s of a 44-line binary went to it). So the wrappers
/// hold these ports as trait objects, and each message type's [`Message`] impl (the
/// [`impl_message!`](crate::impl_message) macro) builds them in a non-generic function of this
/// crate: iceoryx2's code for a message type is compiled once, here. The cost in the loop is
/// one indirect call per publish or receive.
#[doc(hidden)]
pub mod ports {
    use super::*;

    /// A publisher's ports.
    pub trait PublisherPorts<M> {
        /// Stamps `publish_time_ns`, sends `msg` zero-copy and, if `notify`, wakes the
        /// subscribers.
        fn send(&self, msg: &M, notify: bool) -> Result<Published, IpcError>;
        /// Connects to the topic's subscribers and listeners now.
        fn connect(&self, service: &str) -> Result<(), IpcError>;
        /// The topic's port counts now.
        fn counts(&self) -> PortCounts;
    }

    /// A subscriber's ports.
    pub trait SubscriberPorts<M> {
        /// Takes the oldest sample, copied out.
        fn receive(&self) -> Result<Option<M>, IpcError>;
        /// True when a sample is buffered.
        fn has_samples(&self, service: &str) -> Result<bool, IpcError>;
        /// Calls `f` on every buffered sample in shared memory; how many there were.
        fn drain(&self, f: &mut dyn FnMut(&M)) -> Result<usize, IpcError>;
        /// The paired event listener.
        fn listener(&self) -> &Listener<Svc>;
        /// The subscriber's buffer size.
        fn buffer_size(&self) -> usize;
        /// Connects to the topic's publisher now.
        fn connect(&self, service: &str) -> Result<(), IpcError>;
        /// The topic's port counts now.
        fn counts(&self) -> PortCounts;
    }

    /// A topic's two services, no port.
    pub trait WatchPorts {
        /// The topic's port counts now.
        fn counts(&self) -> PortCounts;
    }

    struct Services<M: Message> {
        pubsub: PubSubFactory<M>,
        event: EventFactory,
    }

    impl<M: Message> Services<M> {
        fn open(node: &Node<Svc>, name: &str, qos: &ServiceQos) -> Result<Self, IpcError> {
            Ok(Self {
                pubsub: open_pubsub::<M>(node, name, qos)?,
                event: open_event(node, name, qos)?,
            })
        }

        fn counts(&self) -> PortCounts {
            let ps = self.pubsub.dynamic_config();
            let ev = self.event.dynamic_config();
            PortCounts {
                publishers: ps.number_of_publishers(),
                subscribers: ps.number_of_subscribers(),
                notifiers: ev.number_of_notifiers(),
                listeners: ev.number_of_listeners(),
            }
        }
    }

    // Fields drop in order: the ports before the services they belong to.
    struct Pub<M: Message> {
        publisher: iceoryx2::port::publisher::Publisher<Svc, M, ()>,
        notifier: Notifier<Svc>,
        services: Services<M>,
    }

    struct Sub<M: Message> {
        subscriber: iceoryx2::port::subscriber::Subscriber<Svc, M, ()>,
        listener: Listener<Svc>,
        services: Services<M>,
    }

    impl<M: Message> PublisherPorts<M> for Pub<M> {
        fn send(&self, msg: &M, notify: bool) -> Result<Published, IpcError> {
            // iceoryx2's calls are counted apart (`nmpc_rt::foreign`), so that the loop's
            // summary tells their allocations from its own. The loaned sample's shared state
            // comes from the pool of our service flavour (`crate::service`), not the heap; a
            // send that connects to a new subscriber allocates its connection (in the
            // warm-up, or when a process is respawned).
            let sample =
                nmpc_rt::foreign(|| self.publisher.loan_uninit()).map_err(IpcError::Loan)?;
            let mut m = *msg;
            let publish_time_ns = nmpc_rt::now_ns();
            m.header_mut().publish_time_ns = publish_time_ns;
            let delivered =
                nmpc_rt::foreign(|| sample.write_payload(m).send()).map_err(IpcError::Send)?;
            if notify {
                nmpc_rt::foreign(|| self.notifier.notify()).map_err(IpcError::Notify)?;
            }
            Ok(Published {
                publish_time_ns,
                delivered,
            })
        }

        fn connect(&self, service: &str) -> Result<(), IpcError> {
            let err = |source| IpcError::Connect {
                service: service.to_owned(),
                source,
            };
            self.publisher.update_connections().map_err(err)?;
            self.notifier.update_connections().map_err(err)
        }

        fn counts(&self) -> PortCounts {
            self.services.counts()
        }
    }

    impl<M: Message> SubscriberPorts<M> for Sub<M> {
        fn receive(&self) -> Result<Option<M>, IpcError> {
            // Counted apart like a send: a receive that connects to a new publisher allocates
            // the connection (its name, formatted). The sample is dropped inside too: its drop
            // hands the chunk back to the publisher's connection, iceoryx2's code as well.
            nmpc_rt::foreign(|| self.subscriber.receive().map(|s| s.map(|s| *s.payload())))
                .map_err(IpcError::Receive)
        }

        fn has_samples(&self, service: &str) -> Result<bool, IpcError> {
            nmpc_rt::foreign(|| self.subscriber.has_samples()).map_err(|source| IpcError::Connect {
                service: service.to_owned(),
                source,
            })
        }

        fn drain(&self, f: &mut dyn FnMut(&M)) -> Result<usize, IpcError> {
            let mut n = 0;
            while let Some(s) =
                nmpc_rt::foreign(|| self.subscriber.receive()).map_err(IpcError::Receive)?
            {
                f(s.payload());
                // Its drop hands the chunk back to the publisher: iceoryx2's code.
                nmpc_rt::foreign(|| drop(s));
                n += 1;
            }
            Ok(n)
        }

        fn listener(&self) -> &Listener<Svc> {
            &self.listener
        }

        fn buffer_size(&self) -> usize {
            self.subscriber.buffer_size()
        }

        fn connect(&self, service: &str) -> Result<(), IpcError> {
            self.subscriber
                .update_connections()
                .map_err(|source| IpcError::Connect {
                    service: service.to_owned(),
                    source,
                })
        }

        fn counts(&self) -> PortCounts {
            self.services.counts()
        }
    }

    impl<M: Message> WatchPorts for Services<M> {
        fn counts(&self) -> PortCounts {
            Services::counts(self)
        }
    }

    /// Opens the topic's services and creates its publisher and notifier (for
    /// [`Message::publisher_ports`]).
    pub fn publisher<M: Message>(
        node: &Node<Svc>,
        name: &str,
        qos: &ServiceQos,
    ) -> Result<Box<dyn PublisherPorts<M>>, IpcError> {
        let services = Services::<M>::open(node, name, qos)?;
        // The publisher first: it is the port whose count is limited to one, so a second
        // publisher is refused before it could create a notifier.
        let publisher = services
            .pubsub
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(qos.publisher_max_loaned_samples)
            .create()
            .map_err(|source| IpcError::PublisherCreate {
                service: name.to_owned(),
                source,
            })?;
        let notifier = services
            .event
            .notifier_builder()
            .default_event_id(EVENT_SAMPLE)
            .create()
            .map_err(|source| IpcError::NotifierCreate {
                service: name.to_owned(),
                source,
            })?;
        Ok(Box::new(Pub {
            publisher,
            notifier,
            services,
        }))
    }

    /// Opens the topic's services and creates a subscriber and its listener (for
    /// [`Message::subscriber_ports`]).
    pub fn subscriber<M: Message>(
        node: &Node<Svc>,
        name: &str,
        options: SubscriberOptions,
        qos: &ServiceQos,
    ) -> Result<Box<dyn SubscriberPorts<M>>, IpcError> {
        let services = Services::<M>::open(node, name, qos)?;
        let mut builder = services
            .pubsub
            .subscriber_builder()
            .buffer_size(options.buffer_size);
        if options.history_request > 0 {
            builder = builder.history_request(options.history_request);
        }
        let subscriber = builder
            .create()
            .map_err(|source| IpcError::SubscriberCreate {
                service: name.to_owned(),
                source,
            })?;
        let listener = services
            .event
            .listener_builder()
            .create()
            .map_err(|source| IpcError::ListenerCreate {
                service: name.to_owned(),
                source,
            })?;
        Ok(Box::new(Sub {
            subscriber,
            listener,
            services,
        }))
    }

    /// Opens the topic's services (for [`Message::watch_ports`]).
    pub fn watch<M: Message>(
        node: &Node<Svc>,
        name: &str,
        qos: &ServiceQos,
    ) -> Result<Box<dyn WatchPorts>, IpcError> {
        Ok(Box::new(Services::<M>::open(node, name, qos)?))
    }
}

#[cfg(test)]
mod tests {
    use iceoryx2::prelude::ZeroCopySend;
    use iceoryx2::service::builder::publish_subscribe::{
        PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
    };

    use super::*;
    use crate::{Measurement, RemoveOnDrop, SubscriberOptions};

    /// Same layout as `Measurement` but another ABI version: must not open the service. (A
    /// unit test: a message type defined in a test crate would have that crate compile
    /// iceoryx2's port code for it, half a minute of the build.)
    #[repr(C)]
    #[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
    #[type_name("nmpc::Measurement::v99")]
    struct MeasurementV2 {
        inner: Measurement,
    }

    crate::impl_message!(MeasurementV2, Topic::Measurement, inner.header);

    #[test]
    fn other_abi_version_is_refused() {
        let run = RunId::unique("abi").unwrap();
        let _cleanup = RemoveOnDrop::new(run.clone());
        let node = create_node(&run, "t").unwrap();
        let topics = run.topics();
        let _v1 = Publisher::<Measurement>::create(&node, &topics).unwrap();
        let err =
            Subscriber::<MeasurementV2>::create(&node, &topics, SubscriberOptions::for_loop())
                .unwrap_err();
        assert!(
            matches!(
                err,
                IpcError::PubSubService {
                    source: PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        PublishSubscribeOpenError::IncompatibleTypes
                    ),
                    ..
                }
            ),
            "{err}"
        );
    }
}
