//! The run's live status: what the monitor publishes about ten times a second on
//! `<run>/status` for viewers (`launch top`, here or on another host through a tunnel).
//!
//! It is not a loop topic: no loop process publishes or reads it, the plant's start check
//! does not wait for it, and a viewer that comes, goes or stalls changes nothing in the loop
//! (its subscriber buffer is small and overflows safely). The service's settings are
//! iceoryx2's defaults, so that iceoryx2's zenoh tunnel can carry it to another host
//! unchanged (a mirror there is made with the defaults). The message is `#[repr(C)]`,
//! `Copy`, fixed size and versioned like the loop's ([`crate::abi`]): its type name carries
//! the ABI version.

use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;

use crate::abi::Header;
use crate::error::IpcError;
use crate::topics::{RunId, Svc};

/// The status service's last path element: `<run>/status`.
pub const STATUS_SERVICE: &str = "status";

/// Processes in [`Status::processes`], in this order (`nmpc_core::Role::PROCESSES`).
pub const STATUS_PROCESSES: usize = 4;

/// Newest supervision events kept in [`Status::events`].
pub const STATUS_EVENTS: usize = 16;

/// Percentiles of one latency histogram, ns (0 when it has no value).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("nmpc::Percentiles::v4")]
pub struct Percentiles {
    /// Values in the histogram.
    pub count: u64,
    /// Median.
    pub p50_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p99_9_ns: u64,
    /// Largest value.
    pub max_ns: u64,
}

/// The state of a loop process as the monitor sees it ([`ProcessRow::state`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ProcState {
    /// Not known (yet).
    Unknown = 0,
    /// Running (or sleeping).
    Running = 1,
    /// Stopped (SIGSTOP).
    Stopped = 2,
    /// Its node is dead or its process is gone (killed, crashed, not yet respawned).
    Gone = 3,
}

impl ProcState {
    /// The state of a raw value (unknown for a value this code does not know).
    pub fn from_u32(v: u32) -> Self {
        match v {
            1 => Self::Running,
            2 => Self::Stopped,
            3 => Self::Gone,
            _ => Self::Unknown,
        }
    }

    /// Its name in the view.
    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "?",
            Self::Running => "running",
            Self::Stopped => "stopped",
            Self::Gone => "gone",
        }
    }
}

/// One process of the run.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("nmpc::ProcessRow::v4")]
pub struct ProcessRow {
    /// Its pid (0: not known).
    pub pid: u32,
    /// A [`ProcState`] as `u32`.
    pub state: u32,
    /// CPU used over the last second, per mille of one CPU.
    pub cpu_permille: u32,
    /// Times the launcher respawned it.
    pub restarts: u32,
    /// Resident memory, bytes.
    pub rss_bytes: u64,
}

/// What a supervision event was ([`EventRow::kind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum EventKind {
    /// Not known to this code.
    Other = 0,
    /// A fault was injected (signal sent, or an in-process fault began).
    Injected = 1,
    /// A stopped process was continued.
    Continued = 2,
    /// A process exited or was killed.
    Exited = 3,
    /// A process was respawned.
    Restarted = 4,
    /// A process is not respawned.
    NotRestarted = 5,
    /// A fault was ordered by hand (`launch inject`, a key of `launch top`); `tick` is its
    /// first tick.
    Ordered = 6,
    /// The launcher cleaned a dead process's iceoryx2 resources (before its respawn).
    Cleaned = 7,
}

impl EventKind {
    /// The kind of a raw value.
    pub fn from_u32(v: u32) -> Self {
        match v {
            1 => Self::Injected,
            2 => Self::Continued,
            3 => Self::Exited,
            4 => Self::Restarted,
            5 => Self::NotRestarted,
            6 => Self::Ordered,
            7 => Self::Cleaned,
            _ => Self::Other,
        }
    }

    /// Its name in the view.
    pub fn name(self) -> &'static str {
        match self {
            Self::Other => "event",
            Self::Injected => "injected",
            Self::Continued => "continued",
            Self::Exited => "exited",
            Self::Restarted => "restarted",
            Self::NotRestarted => "not restarted",
            Self::Ordered => "ordered by hand",
            Self::Cleaned => "cleaned",
        }
    }
}

/// No fault index / no tick.
pub const NONE: u64 = u64::MAX;

/// One supervision event (the launcher's `supervisor.jsonl`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("nmpc::EventRow::v4")]
pub struct EventRow {
    /// The tick it happened at ([`NONE`]: before the start).
    pub tick: u64,
    /// The fault's index in the plan ([`NONE`]: none).
    pub fault: u64,
    /// An [`EventKind`] as `u32`.
    pub kind: u32,
    /// The process, its index in `Role::PROCESSES`.
    pub process: u32,
}

/// Where the run is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum RunPhase {
    /// The monitor waits for the plant's start.
    Waiting = 0,
    /// Ticks are running.
    Running = 1,
    /// The plant stopped; the monitor drains and writes the outputs.
    Ending = 2,
}

impl RunPhase {
    /// The phase of a raw value (waiting for one this code does not know).
    pub fn from_u32(v: u32) -> Self {
        match v {
            1 => Self::Running,
            2 => Self::Ending,
            _ => Self::Waiting,
        }
    }

    /// Its name in the view.
    pub fn name(self) -> &'static str {
        match self {
            Self::Waiting => "waiting for the start",
            Self::Running => "running",
            Self::Ending => "ending",
        }
    }
}

/// The run's live status (monitor -> viewers), about ten times a second.
///
/// "Run" figures are over the whole run so far, "last" ones over about the last second of
/// arrivals. Latencies follow the report's rules (a missed deadline counts as at least the
/// budget). Errors are maxima of `|q - q_r|`, `|q^ - q|`, `|v^ - q'|` over the joints, the
/// run's within the scenario's bounds window.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::Status::v4")]
pub struct Status {
    /// `seq` counts the statuses of this monitor; `sample_time_ns` is the newest tick's;
    /// `publish_time_ns` is stamped at the send.
    pub header: Header,
    /// A [`RunPhase`] as `u32`.
    pub phase: u32,
    /// A `TimingMode` as `u32` (0 before the start).
    pub mode: u32,
    /// `CLOCK_MONOTONIC` ns when tick 0 was due (0 before the start).
    pub t0_ns: u64,
    /// The period, ns.
    pub period_ns: u64,
    /// Ticks planned.
    pub ticks_planned: u64,
    /// Ticks whose truth arrived.
    pub ticks_done: u64,
    /// Loop latency (measurement published to command received), whole run.
    pub loop_run: Percentiles,
    /// Loop latency, last second.
    pub loop_last: Percentiles,
    /// The three hops (measurement -> observer, estimate -> controller, command -> plant),
    /// whole run.
    pub hops_run: [Percentiles; 3],
    /// The three hops, last second.
    pub hops_last: [Percentiles; 3],
    /// The plant's wake lateness, whole run.
    pub wake_run: Percentiles,
    /// The plant's wake lateness, last second.
    pub wake_last: Percentiles,
    /// Deadlines missed, whole run.
    pub misses: u64,
    /// Deadlines missed, last second.
    pub misses_last: u64,
    /// Ticks whose truth arrived, last second.
    pub ticks_last: u64,
    /// Ticks that held a torque (any hold reason), whole run.
    pub holds: u64,
    /// Ticks skipped (the plant woke a period or more late), whole run.
    pub skipped: u64,
    /// Ticks in the safe state, whole run.
    pub safe_ticks: u64,
    /// Loop samples lost (gaps) so far, all topics.
    pub lost: u64,
    /// The newest truth's `PlantState` as `u32`.
    pub plant_state: u32,
    /// 1 while every error within the bounds window has been within its bound.
    pub bounds_ok: u32,
    /// Tracking, observer angle and observer velocity errors, whole run (bounds window).
    pub errors_run: [f64; 3],
    /// The same, last second (any tick).
    pub errors_last: [f64; 3],
    /// Their bounds (rad, rad, rad/s).
    pub bounds: [f64; 3],
    /// The loop's processes and the monitor, in `Role::PROCESSES` order.
    pub processes: [ProcessRow; STATUS_PROCESSES],
    /// The newest supervision events, oldest first; `events_total` of them so far.
    pub events: [EventRow; STATUS_EVENTS],
    /// Supervision events so far (the first `min(events_total, STATUS_EVENTS)` are kept).
    pub events_total: u64,
    /// Faults in the run's plan.
    pub faults_planned: u64,
}

impl Status {
    /// The kept events, oldest first.
    pub fn events(&self) -> &[EventRow] {
        let n = usize::try_from(self.events_total).map_or(STATUS_EVENTS, |n| n.min(STATUS_EVENTS));
        &self.events[..n]
    }

    /// Appends an event, dropping the oldest when full.
    pub fn push_event(&mut self, e: EventRow) {
        let n = usize::try_from(self.events_total).map_or(STATUS_EVENTS, |n| n.min(STATUS_EVENTS));
        if n == STATUS_EVENTS {
            self.events.copy_within(1.., 0);
            self.events[STATUS_EVENTS - 1] = e;
        } else {
            self.events[n] = e;
        }
        self.events_total += 1;
    }
}

/// `<run>/status`.
pub fn status_service(run: &RunId) -> String {
    format!("{run}/{STATUS_SERVICE}")
}

fn open(node: &Node<Svc>, run: &RunId) -> Result<StatusService, IpcError> {
    let name = status_service(run);
    let service = ServiceName::new(&name).map_err(|_| IpcError::InvalidName {
        what: "service name",
        value: name.clone(),
    })?;
    // iceoryx2's defaults (the run's config is iceoryx2's default one with the run's
    // prefix): a tunnel that mirrors the service on another host makes it with its config's
    // defaults, and a viewer there must open it with the same settings. They are: 2
    // publishers (the monitor's, and a tunnel's relay), 8 subscribers, buffers of 2, no
    // history, safe overflow.
    node.service_builder(&service)
        .publish_subscribe::<Status>()
        .open_or_create()
        .map_err(|source| IpcError::PubSubService {
            service: name,
            source,
        })
}

type StatusService =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, Status, ()>;

/// The monitor's status publisher (the service's only one).
pub struct StatusPublisher {
    publisher: IoxPublisher<Svc, Status, ()>,
    _service: StatusService,
    seq: u64,
}

impl StatusPublisher {
    /// Opens (or creates) `<run>/status` and its publisher.
    pub fn create(node: &Node<Svc>, run: &RunId) -> Result<Self, IpcError> {
        let service = open(node, run)?;
        let publisher =
            service
                .publisher_builder()
                .create()
                .map_err(|source| IpcError::PublisherCreate {
                    service: status_service(run),
                    source,
                })?;
        Ok(Self {
            publisher,
            _service: service,
            seq: 0,
        })
    }

    /// Publishes `status` with the next seq and the send time.
    pub fn publish(&mut self, mut status: Status) -> Result<(), IpcError> {
        status.header.seq = self.seq;
        status.header.abi_version = crate::abi::ABI_VERSION;
        status.header.publish_time_ns = nmpc_rt::now_ns();
        self.seq += 1;
        self.publisher
            .send_copy(status)
            .map(|_| ())
            .map_err(IpcError::Send)
    }
}

/// A viewer's status subscriber.
pub struct StatusSubscriber {
    subscriber: IoxSubscriber<Svc, Status, ()>,
    _service: StatusService,
}

impl StatusSubscriber {
    /// Opens (or creates) `<run>/status` and subscribes (the next status comes within a
    /// tenth of a second).
    pub fn create(node: &Node<Svc>, run: &RunId) -> Result<Self, IpcError> {
        let service = open(node, run)?;
        let subscriber =
            service
                .subscriber_builder()
                .create()
                .map_err(|source| IpcError::SubscriberCreate {
                    service: status_service(run),
                    source,
                })?;
        Ok(Self {
            subscriber,
            _service: service,
        })
    }

    /// The newest status that arrived since the last call, if any.
    pub fn newest(&self) -> Result<Option<Status>, IpcError> {
        let mut last = None;
        while let Some(s) = self.subscriber.receive().map_err(IpcError::Receive)? {
            last = Some(*s.payload());
        }
        Ok(last)
    }

    /// The next status that arrived, if any (every one, in order).
    pub fn next(&self) -> Result<Option<Status>, IpcError> {
        Ok(self
            .subscriber
            .receive()
            .map_err(IpcError::Receive)?
            .map(|s| *s.payload()))
    }

    /// Publishers connected (1 while the monitor lives).
    pub fn publisher_count(&self) -> usize {
        self._service.dynamic_config().number_of_publishers()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::size_of;

    #[test]
    fn the_layout_is_pinned_and_versioned() {
        assert_eq!(size_of::<Percentiles>(), 40);
        assert_eq!(size_of::<ProcessRow>(), 24);
        assert_eq!(size_of::<EventRow>(), 24);
        assert_eq!(
            size_of::<Status>(),
            32 + 8 + 4 * 8 + 10 * 40 + 7 * 8 + 8 + 9 * 8 + 4 * 24 + 16 * 24 + 16
        );
        // SAFETY: reading the type name has no preconditions.
        let name = unsafe { <Status as ZeroCopySend>::type_name() };
        assert_eq!(name, format!("nmpc::Status::v{}", crate::abi::ABI_VERSION));
    }

    #[test]
    fn events_keep_the_newest() {
        let mut s = Status::default();
        for i in 0..20u64 {
            s.push_event(EventRow {
                tick: i,
                ..EventRow::default()
            });
        }
        assert_eq!(s.events_total, 20);
        let ticks: Vec<u64> = s.events().iter().map(|e| e.tick).collect();
        assert_eq!(ticks, (4..20).collect::<Vec<_>>());
    }

    #[test]
    fn a_viewer_gets_the_newest_status() {
        let run = RunId::unique("stat").unwrap();
        let node = crate::create_node(&run, "t").unwrap();
        let mut p = StatusPublisher::create(&node, &run).unwrap();
        let mut s = Status {
            ticks_done: 7,
            ..Status::default()
        };
        p.publish(s).unwrap();
        s.ticks_done = 9;
        p.publish(s).unwrap();
        let v = StatusSubscriber::create(&node, &run).unwrap();
        // iceoryx2 connects a late subscriber at the publisher's next send.
        s.ticks_done = 11;
        p.publish(s).unwrap();
        let got = v.newest().unwrap().expect("the newest status");
        assert_eq!((got.ticks_done, got.header.seq), (11, 2));
        assert_eq!(v.newest().unwrap(), None);
        assert_eq!(v.publisher_count(), 1);
        drop((p, v, node));
        let _ = crate::remove_run_resources(&run);
    }
}
