//! [`IpcError`]: every failure of the helper layer, wrapping iceoryx2's own error types.

use iceoryx2::node::{NodeCleanupFailure, NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::{ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::port::update_connections::ConnectionFailure;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;

/// What to check when iceoryx2 cannot create a node: after a run of another user (root),
/// iceoryx2's directory `/tmp/iceoryx2` is that user's, mode 0750.
fn node_create_hint(e: &NodeCreationFailure) -> &'static str {
    match e {
        NodeCreationFailure::InternalError | NodeCreationFailure::InsufficientPermissions => {
            " (hint: iceoryx2 keeps its files under /tmp/iceoryx2; if another user, e.g. root, \
             ran first, that directory is theirs with mode 0750 and this user cannot use it: \
             check `ls -ld /tmp/iceoryx2`, run as that user, or have it removed when no run \
             is active)"
        }
        _ => "",
    }
}

/// Failure of an `nmpc-msgs` helper.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// A request-response service (`<run>/inject`) failed.
    #[error("{service}: {detail}")]
    RequestResponse {
        /// The service.
        service: String,
        /// What failed, with iceoryx2's error.
        detail: String,
    },
    /// A run id that is not 1..=40 ASCII letters/digits.
    #[error("invalid run id {0:?}: use 1..=40 ASCII letters and digits")]
    InvalidRunId(String),
    /// A process asked for a subscriber the topology does not give it
    /// (`nmpc_core::topology::TOPOLOGY`): a programming error, reported instead of guessed.
    #[error("the topology gives the {role} no subscriber of {topic}")]
    NotInTopology {
        /// The topic.
        topic: &'static str,
        /// Who asked.
        role: &'static str,
    },
    /// A name iceoryx2 rejected (service, node or prefix).
    #[error("invalid {what} {value:?}")]
    InvalidName {
        /// Which kind of name.
        what: &'static str,
        /// The rejected value.
        value: String,
    },
    /// Node creation failed.
    #[error("creating node {name:?} failed: {source}{}", node_create_hint(source))]
    NodeCreate {
        /// Node name.
        name: String,
        /// iceoryx2's error.
        #[source]
        source: NodeCreationFailure,
    },
    /// Node creation failed because the run's node id source (iceoryx2's global management
    /// segment in `/dev/shm`) is unusable, and replacing it did not help.
    #[error("creating node {name:?} failed: the run's node id source {path:?} is {problem} (tampered with? the trust model is in README, \"Security and limits\"); {detail}")]
    NodeCreateIdSource {
        /// Node name.
        name: String,
        /// The node id source.
        path: std::path::PathBuf,
        /// What is wrong with it.
        problem: String,
        /// What replacing it and the retry gave.
        detail: String,
    },
    /// The run's node id source has a problem and could not be replaced.
    #[error("the run's node id source {path:?} is {problem} and could not be replaced: {repair}")]
    NodeIdSource {
        /// The node id source.
        path: std::path::PathBuf,
        /// What is wrong with it.
        problem: String,
        /// Why replacing it failed.
        repair: String,
    },
    /// A file of the run (or iceoryx2's directory) is another user's and this user may not
    /// open it: the run is that user's (its files are private to whoever started it).
    #[error("{what} {path:?} is {owner}'s (mode {mode:04o}): this user cannot open it (permission denied); a run's files are private to the user who started it: watch or change the run as that user")]
    NotPermitted {
        /// Which file: iceoryx2's directory, the run's node id source.
        what: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// Its owner (uid and name).
        owner: String,
        /// Its permission bits.
        mode: u32,
    },
    /// The iceoryx2 root directory could be written by another user.
    #[error("iceoryx2's directory {path:?} is {why}: another user could delete or replace the run's files; remove it (as its owner or root) and run again")]
    UnsafeRootDir {
        /// The directory.
        path: std::path::PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// Another launcher holds the run's lock.
    #[error("run {run} is running already (its launcher holds {path:?}): choose another run id")]
    RunLocked {
        /// The run.
        run: String,
        /// The lock file.
        path: std::path::PathBuf,
    },
    /// A file of the run that another user owns.
    #[error("{path:?} is owned by uid {uid}, not by this user: another user created a file of this run (its id was known in advance); choose another run id")]
    ForeignFile {
        /// The file.
        path: std::path::PathBuf,
        /// Its owner.
        uid: u32,
    },
    /// Opening/creating the publish-subscribe service failed (incl. an incompatible type,
    /// i.e. another ABI version, or incompatible QoS).
    #[error("open_or_create publish-subscribe service {service:?} failed: {source:?}")]
    PubSubService {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: PublishSubscribeOpenOrCreateError,
    },
    /// Opening/creating the event service failed.
    #[error("open_or_create event service {service:?} failed: {source:?}")]
    EventService {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: EventOpenOrCreateError,
    },
    /// Creating the publisher failed. A second publisher on a service is refused with
    /// `PublisherCreateError::ExceedsMaxSupportedPublishers` (see [`IpcError::is_publisher_taken`]).
    #[error("creating publisher on {service:?} failed: {source:?}")]
    PublisherCreate {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: PublisherCreateError,
    },
    /// Creating the subscriber failed (e.g. buffer larger than the service allows).
    #[error("creating subscriber on {service:?} failed: {source:?}")]
    SubscriberCreate {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: SubscriberCreateError,
    },
    /// Creating the event notifier failed.
    #[error("creating notifier on {service:?} failed: {source:?}")]
    NotifierCreate {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: NotifierCreateError,
    },
    /// Creating the event listener failed.
    #[error("creating listener on {service:?} failed: {source:?}")]
    ListenerCreate {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: ListenerCreateError,
    },
    /// `loan_uninit` failed.
    #[error("loan failed: {0:?}")]
    Loan(#[source] LoanError),
    /// `send` failed.
    #[error("send failed: {0:?}")]
    Send(#[source] SendError),
    /// `notify` failed.
    #[error("notify failed: {0:?}")]
    Notify(#[source] NotifierNotifyError),
    /// Establishing a port's connections (`update_connections`) failed.
    #[error("updating the connections of {service:?} failed: {source:?}")]
    Connect {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: ConnectionFailure,
    },
    /// `receive` failed.
    #[error("receive failed: {0:?}")]
    Receive(#[source] ReceiveError),
    /// Draining a listener failed.
    #[error("listener wait failed: {0:?}")]
    ListenerWait(#[source] ListenerWaitError),
    /// An epoll call of a [`WaitCtx`](crate::WaitCtx) failed (creating it, attaching a
    /// listener, waiting).
    #[error("epoll {op} failed: {source}")]
    Epoll {
        /// The call.
        op: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A timerfd call failed.
    #[error("timerfd {op} failed: {source}")]
    Timer {
        /// The call.
        op: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Listing nodes failed.
    #[error("listing nodes failed: {0:?}")]
    NodeList(#[source] NodeListFailure),
    /// Cleaning a dead node failed.
    #[error("cleaning dead node failed: {0:?}")]
    NodeCleanup(#[source] NodeCleanupFailure),
    /// [`remove_run_resources`](crate::remove_run_resources) refused because nodes of the run
    /// are still alive.
    #[error("run {run} still has {alive} live node(s); stop them first")]
    RunStillAlive {
        /// The run.
        run: String,
        /// Number of live nodes.
        alive: usize,
    },
    /// A filesystem operation failed.
    #[error("{op} {path:?} failed: {source}")]
    Io {
        /// The operation.
        op: &'static str,
        /// The path.
        path: std::path::PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

impl IpcError {
    /// True when a publisher was refused because the service already has its one publisher.
    pub fn is_publisher_taken(&self) -> bool {
        matches!(
            self,
            IpcError::PublisherCreate {
                source: PublisherCreateError::ExceedsMaxSupportedPublishers,
                ..
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_node_that_cannot_be_created_hints_at_another_users_iceoryx2_directory() {
        let e = IpcError::NodeCreate {
            name: "plant".into(),
            source: NodeCreationFailure::InternalError,
        }
        .to_string();
        assert!(e.contains("/tmp/iceoryx2") && e.contains("0750"), "{e}");
        let e = IpcError::NodeCreate {
            name: "plant".into(),
            source: NodeCreationFailure::UnableToGenerateUniqueNodeId,
        }
        .to_string();
        assert!(!e.contains("hint"), "{e}");
    }
}
