//! Run identity ([`RunId`]), the iceoryx2 prefix and configuration it implies
//! ([`run_config`], the service flavour [`Svc`]), and the service names ([`Topics`]).

use core::fmt;
use std::sync::atomic::{AtomicU32, Ordering};

use iceoryx2::config::Config;
use iceoryx2::prelude::*;

use crate::abi::{Command, Control, Estimate, Measurement, Truth};
use crate::error::IpcError;
use crate::Message;

pub use crate::service::Svc;

/// The environment variable that moves iceoryx2's root directory (`global.root-path`, by
/// default `/tmp/iceoryx2`) for every process of a run (the launcher's children inherit
/// it): for a machine whose shared `/tmp/iceoryx2` is another user's, and for the tests,
/// which must not replace the machine's. An absolute path; it is checked like the default
/// ([`check_root_dir`](crate::check_root_dir)).
pub const ROOT_ENV: &str = "NMPC_IOX2_ROOT";

/// Builds the iceoryx2 [`Config`] of a run: the built-in defaults (no config file is read, so
/// runs are reproducible) with `global.prefix = run.prefix()`,
/// `global.node.cleanup_dead_nodes_on_destruction = false`, and the root path of
/// [`ROOT_ENV`] when it is set.
///
/// The prefix isolates runs: two runs on one machine, or parallel tests, never see each
/// other's services, nodes or shared memory.
pub fn run_config(run: &RunId) -> Result<Config, IpcError> {
    let mut config = Config::default();
    // Dead nodes are cleaned when a node is created (crash recovery) and by the launcher; not
    // when a node is dropped, where peers that shut down at the same moment look "dead" for an
    // instant and get raced.
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    let prefix = run.prefix();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|_| IpcError::InvalidName {
        what: "iceoryx2 prefix",
        value: prefix.clone(),
    })?;
    if let Some(root) = std::env::var_os(ROOT_ENV).filter(|r| !r.is_empty()) {
        let text = root.to_string_lossy();
        let invalid = || IpcError::InvalidName {
            what: "iceoryx2 root path (NMPC_IOX2_ROOT, an absolute path)",
            value: text.to_string(),
        };
        if !text.starts_with('/') {
            return Err(invalid());
        }
        let path = iceoryx2::prelude::Path::new(text.as_bytes()).map_err(|_| invalid())?;
        config.global.set_root_path(&path);
    }
    Ok(config)
}

/// Longest accepted [`RunId`].
pub const MAX_RUN_ID_LEN: usize = 40;

/// Identifies one run. ASCII letters and digits only, 1..=40 characters.
///
/// The restriction makes the iceoryx2 prefix `nmpc_<id>.` unambiguous: because `.` can not
/// appear in an id, no run's prefix is a prefix of another run's prefix, so
/// [`remove_run_resources`](crate::remove_run_resources) can never delete a neighbour's files.
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    /// Validates `id`.
    pub fn new(id: &str) -> Result<Self, IpcError> {
        if id.is_empty()
            || id.len() > MAX_RUN_ID_LEN
            || !id.bytes().all(|b| b.is_ascii_alphanumeric())
        {
            return Err(IpcError::InvalidRunId(id.to_owned()));
        }
        Ok(Self(id.to_owned()))
    }

    /// A run id that is unique on this machine for practical purposes:
    /// `<tag>p<pid>t<ns>c<counter>` (tag must be alphanumeric). For tests and scratch runs.
    pub fn unique(tag: &str) -> Result<Self, IpcError> {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let t = nmpc_rt::now_ns() % 1_000_000_000_000;
        Self::new(&format!("{tag}p{}t{t}c{n}", std::process::id()))
    }

    /// The id.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The iceoryx2 `global.prefix` of this run: `nmpc_<id>.`. Every shared-memory object,
    /// socket and node file of the run starts with it.
    pub fn prefix(&self) -> String {
        format!("nmpc_{}.", self.0)
    }

    /// The service names of this run.
    pub fn topics(&self) -> Topics {
        Topics { run: self.clone() }
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl fmt::Debug for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "RunId({})", self.0)
    }
}

impl core::str::FromStr for RunId {
    type Err = IpcError;
    fn from_str(s: &str) -> Result<Self, IpcError> {
        Self::new(s)
    }
}

pub use nmpc_core::topology::Topic;

/// The payload type name registered for `topic` (from the message's `type_name`).
pub fn type_name_of_topic(topic: Topic) -> &'static str {
    match topic {
        Topic::Measurement => crate::type_name_of::<Measurement>(),
        Topic::Estimate => crate::type_name_of::<Estimate>(),
        Topic::Command => crate::type_name_of::<Command>(),
        Topic::Truth => crate::type_name_of::<Truth>(),
        Topic::Control => crate::type_name_of::<Control>(),
        Topic::Faults => crate::type_name_of::<crate::FaultOrder>(),
    }
}

/// Names the services of one run: `<run>/measurement`, `<run>/estimate`, `<run>/command`,
/// `<run>/truth`, `<run>/control`.
///
/// Each topic is a publish-subscribe service **and** an event service of the same name (the
/// messaging pattern is part of iceoryx2's service identity, so they do not collide): the
/// publisher notifies the event service after each send, and the subscriber's process waits on
/// a `Listener` of it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    run: RunId,
}

impl Topics {
    /// The run these topics belong to.
    pub fn run(&self) -> &RunId {
        &self.run
    }

    /// Service name of `topic`.
    pub fn service_name(&self, topic: Topic) -> String {
        format!("{}/{}", self.run, topic.name())
    }

    /// Service name of the topic that carries `M`.
    pub fn service_name_of<M: Message>(&self) -> String {
        self.service_name(M::TOPIC)
    }

    /// `<run>/measurement`.
    pub fn measurement(&self) -> String {
        self.service_name(Topic::Measurement)
    }

    /// `<run>/estimate`.
    pub fn estimate(&self) -> String {
        self.service_name(Topic::Estimate)
    }

    /// `<run>/command`.
    pub fn command(&self) -> String {
        self.service_name(Topic::Command)
    }

    /// `<run>/truth`.
    pub fn truth(&self) -> String {
        self.service_name(Topic::Truth)
    }

    /// `<run>/control`.
    pub fn control(&self) -> String {
        self.service_name(Topic::Control)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_id_validation() {
        assert!(RunId::new("run42").is_ok());
        for bad in [
            "",
            "a_b",
            "a.b",
            "a/b",
            "ä",
            &"x".repeat(MAX_RUN_ID_LEN + 1),
        ] {
            assert!(
                matches!(RunId::new(bad), Err(IpcError::InvalidRunId(_))),
                "{bad}"
            );
        }
        let a = RunId::unique("t").unwrap();
        let b = RunId::unique("t").unwrap();
        assert_ne!(a, b);
        assert_eq!(a.prefix(), format!("nmpc_{a}."));
    }

    #[test]
    fn prefixes_never_nest() {
        let a = RunId::new("a").unwrap().prefix();
        let ab = RunId::new("ab").unwrap().prefix();
        assert!(!ab.starts_with(&a) && !a.starts_with(&ab));
    }

    #[test]
    fn topic_names() {
        let t = RunId::new("r1").unwrap().topics();
        assert_eq!(t.measurement(), "r1/measurement");
        assert_eq!(t.estimate(), "r1/estimate");
        assert_eq!(t.command(), "r1/command");
        assert_eq!(t.truth(), "r1/truth");
        assert_eq!(t.control(), "r1/control");
        assert_eq!(t.service_name_of::<Command>(), "r1/command");
        assert_eq!(type_name_of_topic(Topic::Truth), "nmpc::Truth::v4");
    }
}
