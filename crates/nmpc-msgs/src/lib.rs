//! Message ABI and typed iceoryx2 (0.10) helpers for the NMPC processes.
//!
//! * [`abi`]: the versioned, fixed-size, `#[repr(C)]` zero-copy messages ([`Measurement`],
//!   [`Estimate`], [`Command`], [`Truth`], [`Control`]) with their common [`Header`].
//! * [`topics`]: [`RunId`] (which also yields the iceoryx2 prefix that isolates a run) and
//!   [`Topics`] (`<run>/measurement`, ...).
//! * [`ipc`]: [`create_node`], [`ServiceQos`], and the [`Publisher`]/[`Subscriber`] pair
//!   that couples each publish-subscribe port with an event port for wake-ups, and
//!   [`PortCounts`]/[`TopicWatch`] to see who is connected to a topic (the plant waits for the
//!   expected counts before it starts a run).
//! * [`wait`]: [`WaitCtx`]/[`Waiter`]: an epoll instance with the subscribers' listeners plus
//!   a timerfd, i.e. "wait for the next sample, but not past this absolute deadline", without
//!   allocating.
//! * [`faultorder`]: faults ordered by hand while a run is live: the request-response service
//!   `<run>/inject` ([`InjectServer`], [`InjectClient`]) and the `faults` topic's [`FaultOrder`].
//! * [`admin`]: list/clean dead nodes and remove a run's shared memory (launcher, monitor).
//! * [`leftovers`]: find and remove what dead runs left ([`leftover_runs`], [`remove_dead_runs`]).
//! * [`trust`]: the run's files private to its user: the node id source, the launcher's
//!   lock, the iceoryx2 directory's ownership.
//!
//! ## Wake-up design
//!
//! iceoryx2 publish-subscribe has no wake-up of its own. Each topic therefore is two services
//! with the same name: publish-subscribe (the data, in shared memory) and event (the wake-up).
//! [`Publisher::publish`] does `loan_uninit -> write_payload -> send` and then
//! `Notifier::notify`; the subscriber's process waits (epoll, [`Waiter`]) on the `Listener` of the
//! event service (a unix datagram socket underneath) and on a `timerfd` armed with the absolute
//! deadline. On wake-up it drains the listener and takes the sample from the subscriber.
//!
//! A notification costs the publisher a system call only when the listener has drained the
//! previous one (iceoryx2 keeps the listener's state in shared memory and skips the send while
//! a notification is pending). A stage that finds its input in shared memory without waiting
//! ([`WaitPlan`]: released by the clock when the input is due, then a bounded spin) never
//! drains, so the publishes feeding it cost no system call; only when it falls back to the
//! event does the next notification wake it.
//!
//! ```no_run
//! use nmpc_msgs::*;
//! # fn main() -> Result<(), IpcError> {
//! let run = RunId::new("demo")?;
//! let node = create_node(&run, "controller")?;
//! let topics = run.topics();
//! let estimates = Subscriber::<Estimate>::create(&node, &topics, SubscriberOptions::for_loop())?;
//! let commands = Publisher::<Command>::create(&node, &topics)?;
//! let ctx = WaitCtx::new()?;
//! let waiter = ctx.waiter(&[estimates.listener()])?;
//! let deadline = nmpc_rt::now_ns() + 1_000_000;
//! match waiter.recv_until(&estimates, deadline)? {
//!     Recv::Sample(est) => {
//!         let mut cmd = Command { header: Header::new(est.header.seq, est.header.sample_time_ns), ..Command::default() };
//!         cmd.u = JointVec::from([1.0, 2.0]);
//!         commands.publish(&cmd)?;
//!     }
//!     Recv::DeadlineReached | Recv::PublisherGone => {}
//!     Recv::TerminationRequested => return Ok(()),
//! }
//! # Ok(()) }
//! ```

#![warn(missing_docs)]

pub mod abi;
pub mod admin;
pub mod error;
pub mod faultorder;
pub mod ipc;
pub mod leftovers;
pub mod record;
pub mod service;
pub mod status;
mod sweep;
pub mod topics;
pub mod trust;
pub mod wait;

pub use abi::{
    flag, to_flag, Command, CommandStatus, Control, ControlCommand, Estimate, EstimateStatus,
    Header, HoldReason, JointVec, Measurement, PlantState, TickKind, TimingMode, TooManyJoints,
    Truth, ABI_VERSION, MAX_JOINTS, NO_SEQ,
};
pub use admin::{
    cleanup_dead_nodes, foreign_run_files, list_nodes, remove_run_resources, run_files,
    CleanupReport, NodeInfo, NodeLiveness, RemovalReport, RemoveOnDrop, SHM_DIR,
};
pub use error::IpcError;
pub use faultorder::{
    FaultOrder, InjectClient, InjectRequest, InjectResponse, InjectServer, InjectStatus,
};
pub use ipc::{
    create_launcher_node, create_node, create_watcher_node, PortCounts, Published, Publisher,
    ServiceQos, Subscriber, SubscriberOptions, TopicWatch, CONTROL_HISTORY, EVENT_PUBLISHER_DEAD,
    EVENT_PUBLISHER_DROPPED, EVENT_SAMPLE, FOLLOWER_BUFFER, LOOP_BUFFER, MONITOR_BUFFER,
};
pub use leftovers::{
    leftover_runs, remove_dead_runs, remove_if_unused, Cleaned, RunOnDisk, Verdict, RUN_PREFIX,
};
pub use topics::{
    run_config, type_name_of_topic, RunId, Svc, Topic, Topics, MAX_RUN_ID_LEN, ROOT_ENV,
};
pub use trust::{
    check_root_dir, inspect_node_id_source, launcher_lock_held, node_id_source_path,
    replace_node_id_source, secure_node_id_source, NodeIdSourceProblem, NodeIdSourceState, RunLock,
    Secured,
};
pub use wait::{
    capture_termination_signals, set_spin_yields, sleep_until_or_terminated, spin_recv,
    spin_until_available, termination_requested, DeferTermination, Recv, SeqRecv, TimerFd, WaitCtx,
    WaitEvent, WaitPlan, Waiter,
};

/// The iceoryx2 crate this ABI is built on, re-exported so that other crates use the very
/// same version (`nmpc_msgs::iceoryx2::prelude::*`).
pub use iceoryx2;

use iceoryx2::prelude::ZeroCopySend;

/// A message type of this ABI: fixed-size, `Copy`, zero-copy, bound to one [`Topic`].
///
/// Implement it with [`impl_message!`]: besides the topic and the header, the impl builds the
/// iceoryx2 ports of the type's [`Publisher`], [`Subscriber`] and [`TopicWatch`] in
/// non-generic functions of the implementing crate, so that iceoryx2's generic code for the
/// type is compiled there once, not again in every crate that opens the topic
/// ([`ipc::ports`]).
pub trait Message: Copy + core::fmt::Debug + ZeroCopySend + Send + 'static {
    /// The topic that carries this message.
    const TOPIC: Topic;
    /// The common header.
    fn header(&self) -> &Header;
    /// The common header, mutable.
    fn header_mut(&mut self) -> &mut Header;
    /// Builds the ports of a [`Publisher`] of this type ([`ipc::ports::publisher`]).
    #[doc(hidden)]
    fn publisher_ports(
        node: &iceoryx2::node::Node<Svc>,
        service: &str,
        qos: &ServiceQos,
    ) -> Result<Box<dyn ipc::ports::PublisherPorts<Self>>, IpcError>;
    /// Builds the ports of a [`Subscriber`] of this type ([`ipc::ports::subscriber`]).
    #[doc(hidden)]
    fn subscriber_ports(
        node: &iceoryx2::node::Node<Svc>,
        service: &str,
        options: SubscriberOptions,
        qos: &ServiceQos,
    ) -> Result<Box<dyn ipc::ports::SubscriberPorts<Self>>, IpcError>;
    /// Opens the services of a [`TopicWatch`] of this type ([`ipc::ports::watch`]).
    #[doc(hidden)]
    fn watch_ports(
        node: &iceoryx2::node::Node<Svc>,
        service: &str,
        qos: &ServiceQos,
    ) -> Result<Box<dyn ipc::ports::WatchPorts>, IpcError>;
}

/// Implements [`Message`] for `$t` on `$topic`, its header in field `$($field).+`
/// (`header` unless given).
///
/// ```ignore
/// nmpc_msgs::impl_message!(MyMeasurement, Topic::Measurement, inner.header);
/// ```
#[macro_export]
macro_rules! impl_message {
    ($t:ty, $topic:expr) => {
        $crate::impl_message!($t, $topic, header);
    };
    ($t:ty, $topic:expr, $($field:ident).+) => {
        impl $crate::Message for $t {
            const TOPIC: $crate::Topic = $topic;
            fn header(&self) -> &$crate::Header {
                &self.$($field).+
            }
            fn header_mut(&mut self) -> &mut $crate::Header {
                &mut self.$($field).+
            }
            #[inline(never)]
            fn publisher_ports(
                node: &$crate::iceoryx2::node::Node<$crate::Svc>,
                service: &str,
                qos: &$crate::ServiceQos,
            ) -> ::core::result::Result<
                ::std::boxed::Box<dyn $crate::ipc::ports::PublisherPorts<Self>>,
                $crate::IpcError,
            > {
                $crate::ipc::ports::publisher::<Self>(node, service, qos)
            }
            #[inline(never)]
            fn subscriber_ports(
                node: &$crate::iceoryx2::node::Node<$crate::Svc>,
                service: &str,
                options: $crate::SubscriberOptions,
                qos: &$crate::ServiceQos,
            ) -> ::core::result::Result<
                ::std::boxed::Box<dyn $crate::ipc::ports::SubscriberPorts<Self>>,
                $crate::IpcError,
            > {
                $crate::ipc::ports::subscriber::<Self>(node, service, options, qos)
            }
            #[inline(never)]
            fn watch_ports(
                node: &$crate::iceoryx2::node::Node<$crate::Svc>,
                service: &str,
                qos: &$crate::ServiceQos,
            ) -> ::core::result::Result<
                ::std::boxed::Box<dyn $crate::ipc::ports::WatchPorts>,
                $crate::IpcError,
            > {
                $crate::ipc::ports::watch::<Self>(node, service, qos)
            }
        }
    };
}

impl_message!(Measurement, Topic::Measurement);
impl_message!(Estimate, Topic::Estimate);
impl_message!(Command, Topic::Command);
impl_message!(Truth, Topic::Truth);
impl_message!(Control, Topic::Control);
impl_message!(faultorder::FaultOrder, Topic::Faults);

/// The iceoryx2 type name of `T` (the `#[type_name]` it was derived with).
pub fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns a string; the unsafety of the trait concerns the layout
    // contract of implementors, which the derive upholds for our `#[repr(C)]` types.
    unsafe { <T as ZeroCopySend>::type_name() }
}
