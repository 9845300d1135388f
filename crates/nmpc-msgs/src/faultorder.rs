//! Faults ordered by hand while a run is live (`launch inject`, `launch top`'s keys):
//!
//! - [`InjectRequest`] / [`InjectResponse`]: the request-response service `<run>/inject`
//!   ([`InjectServer`] in the run's launcher, polled in its supervision loop without blocking;
//!   any number of [`InjectClient`]s), one request per fault, answered with the fault's index
//!   and start tick or why it was refused;
//! - [`FaultOrder`]: what the launcher then publishes on the `faults` topic (history
//!   [`nmpc_core::topology::FAULTS_HISTORY`]), from which the loop processes merge an
//!   in-process fault into their `TickFaults` and the monitor appends every fault to its plan.
//!
//! Fixed-size, `#[repr(C)]`, `Copy`, versioned type names like [`crate::abi`]'s; enums travel
//! as `u32` codes and are decoded with a check.

use iceoryx2::prelude::*;
use nmpc_core::faults::{CorruptValue, DelayMode, Fault, FaultAction, FaultKind, FaultSource};
use nmpc_core::Role;

use crate::abi::Header;
use crate::error::IpcError;
use crate::topics::{RunId, Svc};

/// Code of a [`FaultKind`] in a message.
pub fn kind_code(k: FaultKind) -> u32 {
    match k {
        FaultKind::Kill => 0,
        FaultKind::Stop => 1,
        FaultKind::Delay => 2,
        FaultKind::Drop => 3,
        FaultKind::Corrupt => 4,
    }
}

/// The [`FaultKind`] of a code.
pub fn kind_of(code: u32) -> Option<FaultKind> {
    [
        FaultKind::Kill,
        FaultKind::Stop,
        FaultKind::Delay,
        FaultKind::Drop,
        FaultKind::Corrupt,
    ]
    .get(code as usize)
    .copied()
}

fn process_of(code: u32) -> Option<Role> {
    Role::PROCESSES.get(code as usize).copied()
}

fn mode_code(m: DelayMode) -> u32 {
    match m {
        DelayMode::Sleep => 0,
        DelayMode::Spin => 1,
    }
}

fn mode_of(code: u32) -> Option<DelayMode> {
    [DelayMode::Sleep, DelayMode::Spin]
        .get(code as usize)
        .copied()
}

fn value_code(v: CorruptValue) -> u32 {
    match v {
        CorruptValue::Nan => 0,
        CorruptValue::Inf => 1,
        CorruptValue::OutOfRange => 2,
    }
}

fn value_of(code: u32) -> Option<CorruptValue> {
    [
        CorruptValue::Nan,
        CorruptValue::Inf,
        CorruptValue::OutOfRange,
    ]
    .get(code as usize)
    .copied()
}

/// `launcher -> plant, observer, controller, monitor`: one fault ordered by hand, as the
/// launcher validated it and appended it to its plan.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("nmpc::FaultOrder::v4")]
pub struct FaultOrder {
    /// `seq` counts the run's orders from 0; `sample_time_ns` is the start tick's sample time.
    pub header: Header,
    /// Index of the fault in the launcher's plan.
    pub index: u32,
    /// A [`FaultKind`] ([`kind_code`]).
    pub kind: u32,
    /// A [`Role`] ([`Role::index`]).
    pub target: u32,
    /// Delay: 0 sleep, 1 spin.
    pub mode: u32,
    /// Corrupt: 0 nan, 1 inf, 2 out-of-range.
    pub value: u32,
    /// Always 0.
    pub _pad: u32,
    /// First tick.
    pub start_tick: u64,
    /// Delay, drop, corrupt: ticks.
    pub ticks: u64,
    /// Delay: extra ns per tick.
    pub extra_ns: u64,
    /// Stop: ns stopped.
    pub duration_ns: u64,
}

/// A [`FaultOrder`] that does not decode (a code out of range).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("fault order {seq}: field {field} = {value} is not a valid code")]
pub struct BadOrder {
    /// The order's seq.
    pub seq: u64,
    /// The field.
    pub field: &'static str,
    /// Its value.
    pub value: u64,
}

impl FaultOrder {
    /// The order of `f` (the `seq`-th of the run; `h` the period, s).
    pub fn of(f: &Fault, seq: u64, h: f64) -> Self {
        let mut o = Self {
            header: Header::new(seq, (f.start_tick as f64 * h * 1e9).round() as u64),
            index: f.index as u32,
            kind: kind_code(f.kind),
            target: f.target.index() as u32,
            start_tick: f.start_tick,
            ..Self::default()
        };
        match f.action {
            FaultAction::Kill => {}
            FaultAction::Stop { duration_ns } => o.duration_ns = duration_ns,
            FaultAction::Delay {
                extra_ns,
                mode,
                ticks,
            } => {
                o.extra_ns = extra_ns;
                o.mode = mode_code(mode);
                o.ticks = ticks;
            }
            FaultAction::Drop { ticks } => o.ticks = ticks,
            FaultAction::Corrupt { value, ticks } => {
                o.value = value_code(value);
                o.ticks = ticks;
            }
        }
        o
    }

    /// The fault (`source` = hand; `h` the period, s). Allocates nothing.
    pub fn fault(&self, h: f64) -> Result<Fault, BadOrder> {
        let bad = |field, value: u32| BadOrder {
            seq: self.header.seq,
            field,
            value: value.into(),
        };
        let kind = kind_of(self.kind).ok_or(bad("kind", self.kind))?;
        let target = process_of(self.target).ok_or(bad("target", self.target))?;
        let action = match kind {
            FaultKind::Kill => FaultAction::Kill,
            FaultKind::Stop => FaultAction::Stop {
                duration_ns: self.duration_ns,
            },
            FaultKind::Delay => FaultAction::Delay {
                extra_ns: self.extra_ns,
                mode: mode_of(self.mode).ok_or(bad("mode", self.mode))?,
                ticks: self.ticks,
            },
            FaultKind::Drop => FaultAction::Drop { ticks: self.ticks },
            FaultKind::Corrupt => FaultAction::Corrupt {
                value: value_of(self.value).ok_or(bad("value", self.value))?,
                ticks: self.ticks,
            },
        };
        Ok(Fault {
            index: self.index as usize,
            kind,
            target,
            start_s: self.start_tick as f64 * h,
            start_tick: self.start_tick,
            action,
            source: FaultSource::Hand,
        })
    }
}

/// Longest text of an [`InjectResponse`] (a longer one is cut at a character boundary).
pub const RESPONSE_TEXT: usize = 448;

/// `launch inject -> launcher`: one fault as a plan's `[[fault]]` writes it, without its start
/// (the launcher gives it one a little in the future). `has_*` says which option was given
/// (a plan's key that is absent), so that the launcher validates exactly what was written.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::InjectRequest::v4")]
pub struct InjectRequest {
    /// [`crate::ABI_VERSION`] of the client.
    pub abi_version: u32,
    /// A [`FaultKind`] ([`kind_code`]).
    pub kind: u32,
    /// A [`Role`] ([`Role::index`]).
    pub target: u32,
    /// 1 when `ticks` was given.
    pub has_ticks: u32,
    /// 1 when `duration_s` was given.
    pub has_duration: u32,
    /// 1 when `extra_us` was given.
    pub has_extra: u32,
    /// 1 when `mode` was given; then 0 sleep, 1 spin in `mode`.
    pub has_mode: u32,
    /// Delay mode code.
    pub mode: u32,
    /// 1 when `value` was given; then its code in `value`.
    pub has_value: u32,
    /// Corrupt value code.
    pub value: u32,
    /// `ticks`.
    pub ticks: u64,
    /// `duration_s`.
    pub duration_s: f64,
    /// `extra_us`.
    pub extra_us: f64,
}

/// What the launcher answers ([`InjectResponse::status`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum InjectStatus {
    /// Accepted: appended to the plan as `index`, starting at `start_tick`.
    Accepted = 0,
    /// The fault is invalid (the text names the key and the value).
    Invalid = 1,
    /// Valid, but not now: the run has not started, is ending, is lockstep, the target is
    /// not running, it overlaps another fault, too many hand faults (the text says which).
    Refused = 2,
}

/// `launcher -> launch inject`: the answer to one [`InjectRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("nmpc::InjectResponse::v4")]
pub struct InjectResponse {
    /// An [`InjectStatus`] as `u32`.
    pub status: u32,
    /// Index of the fault in the plan (accepted).
    pub index: u32,
    /// First tick (accepted).
    pub start_tick: u64,
    /// The tick due when the launcher took the request.
    pub now_tick: u64,
    /// Its start, s of sample time.
    pub start_s: f64,
    /// Bytes of `text` used.
    pub text_len: u32,
    /// Always 0.
    pub _pad: u32,
    /// Why it was refused (UTF-8), or what was done.
    pub text: [u8; RESPONSE_TEXT],
}

impl Default for InjectResponse {
    fn default() -> Self {
        Self {
            status: InjectStatus::Refused as u32,
            index: 0,
            start_tick: 0,
            now_tick: 0,
            start_s: 0.0,
            text_len: 0,
            _pad: 0,
            text: [0; RESPONSE_TEXT],
        }
    }
}

impl InjectResponse {
    /// A response of `status` saying `text` (cut to [`RESPONSE_TEXT`] bytes).
    pub fn new(status: InjectStatus, text: &str) -> Self {
        let mut r = Self {
            status: status as u32,
            ..Self::default()
        };
        let mut n = text.len().min(RESPONSE_TEXT);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        r.text[..n].copy_from_slice(&text.as_bytes()[..n]);
        r.text_len = n as u32;
        r
    }

    /// The decoded status (`None`: unknown).
    pub fn status(&self) -> Option<InjectStatus> {
        match self.status {
            0 => Some(InjectStatus::Accepted),
            1 => Some(InjectStatus::Invalid),
            2 => Some(InjectStatus::Refused),
            _ => None,
        }
    }

    /// The text.
    pub fn text(&self) -> String {
        let n = (self.text_len as usize).min(RESPONSE_TEXT);
        String::from_utf8_lossy(&self.text[..n]).into_owned()
    }
}

/// The request-response service of a run's hand faults: `<run>/inject`.
pub fn inject_service(run: &RunId) -> String {
    format!("{run}/inject")
}

type RrFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    Svc,
    InjectRequest,
    (),
    InjectResponse,
    (),
>;

fn rr_error(service: &str, what: &str, e: impl core::fmt::Debug) -> IpcError {
    IpcError::RequestResponse {
        service: service.to_owned(),
        detail: format!("{what}: {e:?}"),
    }
}

fn open_rr(node: &Node<Svc>, service: &str) -> Result<RrFactory, IpcError> {
    let name = ServiceName::new(service).map_err(|_| IpcError::InvalidName {
        what: "service name",
        value: service.to_owned(),
    })?;
    node.service_builder(&name)
        .request_response::<InjectRequest, InjectResponse>()
        .max_servers(1)
        .max_clients(8)
        .max_active_requests_per_client(1)
        .max_response_buffer_size(1)
        .max_nodes(16)
        .open_or_create()
        .map_err(|e| rr_error(service, "opening the service", e))
}

/// The launcher's end of `<run>/inject`: one server per run.
pub struct InjectServer {
    server: iceoryx2::port::server::Server<Svc, InjectRequest, (), InjectResponse, ()>,
    _service: RrFactory,
    name: String,
}

impl InjectServer {
    /// Creates the run's server (a second one is refused).
    pub fn create(node: &Node<Svc>, run: &RunId) -> Result<Self, IpcError> {
        let name = inject_service(run);
        let service = open_rr(node, &name)?;
        let server = service
            .server_builder()
            .create()
            .map_err(|e| rr_error(&name, "creating the server", e))?;
        Ok(Self {
            server,
            _service: service,
            name,
        })
    }

    /// Answers every pending request with `answer` (never blocks); returns how many.
    pub fn serve(
        &self,
        answer: &mut dyn FnMut(&InjectRequest) -> InjectResponse,
    ) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(active) = self
            .server
            .receive()
            .map_err(|e| rr_error(&self.name, "receiving a request", e))?
        {
            let response = answer(active.payload());
            active
                .send_copy(response)
                .map_err(|e| rr_error(&self.name, "answering a request", e))?;
            n += 1;
        }
        Ok(n)
    }
}

/// A client of a run's `<run>/inject` (`launch inject`).
pub struct InjectClient {
    client: iceoryx2::port::client::Client<Svc, InjectRequest, (), InjectResponse, ()>,
    service: RrFactory,
    name: String,
}

impl InjectClient {
    /// Opens the run's service and a client port.
    pub fn create(node: &Node<Svc>, run: &RunId) -> Result<Self, IpcError> {
        let name = inject_service(run);
        let service = open_rr(node, &name)?;
        let client = service
            .client_builder()
            .create()
            .map_err(|e| rr_error(&name, "creating the client", e))?;
        Ok(Self {
            client,
            service,
            name,
        })
    }

    /// Servers of the service now (0: no launcher answers).
    pub fn server_count(&self) -> usize {
        self.service.dynamic_config().number_of_servers()
    }

    /// Sends `req` and waits up to `timeout` for the answer (`Ok(None)`: none came), polling
    /// every millisecond.
    pub fn request(
        &self,
        req: &InjectRequest,
        timeout: std::time::Duration,
    ) -> Result<Option<InjectResponse>, IpcError> {
        let pending = self
            .client
            .send_copy(*req)
            .map_err(|e| rr_error(&self.name, "sending the request", e))?;
        let end = std::time::Instant::now() + timeout;
        loop {
            if let Some(r) = pending
                .receive()
                .map_err(|e| rr_error(&self.name, "receiving the answer", e))?
            {
                return Ok(Some(*r.payload()));
            }
            if std::time::Instant::now() >= end {
                return Ok(None);
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_core::faults::FaultPlan;

    #[test]
    fn an_order_carries_its_fault_exactly() {
        let text = "[[fault]]\nkind = \"delay\"\ntarget = \"controller\"\nstart_s = 0.5\nticks = 20\nextra_us = 150\nmode = \"spin\"\n\
                    [[fault]]\nkind = \"stop\"\ntarget = \"observer\"\nstart_s = 1.0\nduration_s = 0.05\n\
                    [[fault]]\nkind = \"corrupt\"\ntarget = \"plant\"\nstart_s = 2.0\nticks = 5\nvalue = \"out-of-range\"\n\
                    [[fault]]\nkind = \"kill\"\ntarget = \"monitor\"\nstart_s = 3.0\n\
                    [[fault]]\nkind = \"drop\"\ntarget = \"observer\"\nstart_s = 4.0\nticks = 7\n";
        let plan = FaultPlan::from_toml(text, "t", "t", 1e-4, 6.0).unwrap();
        for (seq, f) in plan.faults.iter().enumerate() {
            let o = FaultOrder::of(f, seq as u64, 1e-4);
            let back = o.fault(1e-4).unwrap();
            assert_eq!(back.source, FaultSource::Hand);
            assert_eq!(
                Fault {
                    source: FaultSource::Plan,
                    start_s: f.start_s,
                    ..back
                },
                *f
            );
        }
        let bad = FaultOrder {
            kind: 9,
            ..FaultOrder::default()
        };
        assert_eq!(bad.fault(1e-4).unwrap_err().field, "kind");
    }

    #[test]
    fn a_response_text_is_cut_at_a_character_boundary() {
        let long = "é".repeat(RESPONSE_TEXT);
        let r = InjectResponse::new(InjectStatus::Invalid, &long);
        assert!(r.text().len() <= RESPONSE_TEXT);
        assert!(r.text().chars().all(|c| c == 'é'));
        assert_eq!(r.status(), Some(InjectStatus::Invalid));
    }

    #[test]
    fn layout() {
        assert_eq!(core::mem::size_of::<FaultOrder>(), 32 + 24 + 32);
        assert_eq!(core::mem::size_of::<InjectRequest>(), 40 + 24);
        assert_eq!(core::mem::size_of::<InjectResponse>(), 40 + RESPONSE_TEXT);
    }

    #[test]
    fn a_request_reaches_the_server_and_its_answer_the_client() {
        let run = RunId::unique("injrr").unwrap();
        let _cleanup = crate::RemoveOnDrop::new(run.clone());
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let server_run = run.clone();
        let server = std::thread::spawn(move || {
            let node = crate::create_node(&server_run, "launcher").unwrap();
            let server = InjectServer::create(&node, &server_run).unwrap();
            assert!(
                InjectServer::create(&node, &server_run).is_err(),
                "one server"
            );
            ready_tx.send(()).unwrap();
            let end = std::time::Instant::now() + std::time::Duration::from_secs(5);
            let mut served = 0;
            while served == 0 && std::time::Instant::now() < end {
                served = server
                    .serve(&mut |r| {
                        let mut a = InjectResponse::new(InjectStatus::Accepted, "ok");
                        a.index = r.target + 40;
                        a
                    })
                    .unwrap();
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            served
        });
        ready_rx.recv().unwrap();
        let node = crate::create_node(&run, "inject").unwrap();
        let client = InjectClient::create(&node, &run).unwrap();
        assert_eq!(client.server_count(), 1);
        let req = InjectRequest {
            kind: kind_code(FaultKind::Kill),
            target: 2,
            ..InjectRequest::default()
        };
        let answer = client
            .request(&req, std::time::Duration::from_secs(5))
            .unwrap()
            .expect("answered");
        assert_eq!(answer.index, 42);
        assert_eq!(answer.text(), "ok");
        assert_eq!(server.join().unwrap(), 1);
    }
}
