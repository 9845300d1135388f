//! `launch export RUN --mcap`: the record as MCAP (Foxglove, `mcap` readers), in one
//! streaming pass.
//!
//! One channel per recorded topic (`/measurement`, `/estimate`, `/command`, `/truth`,
//! `/control`), and `/supervisor` (the launcher's events) and `/faults` (the report's fault
//! outcomes); JSON messages, each channel with a JSON schema naming every field with its unit
//! (`topics.rs`, `fields.rs`). A message's log time is when the monitor received it and its
//! publish time its header's, both the run's CLOCK_MONOTONIC; a supervisor event's are its
//! `t_ns`, a fault's the time of its injected tick. Chunked (1 MiB) and zstd-compressed on
//! worker threads while the next chunk fills (`mcap_file.rs`); memory is a few chunks, the
//! summary's chunk indexes and a few small rings, whatever the record's length.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::Path;

use nmpc_core::faults::SUPERVISOR_LOG;
use nmpc_core::Role;
use nmpc_msgs::record::Entry;
use nmpc_msgs::{ControlCommand, JointVec, NO_SEQ};
use serde_json::{json, Value};

use super::fields::{Fields, JsonFields, SchemaFields};
use super::mcap_file::{self, McapWriter};
use super::{topics, ExportError, Input, Output, PassStats, Progress};

/// The channels, in the order of [`Topic`].
pub const CHANNELS: [&str; 11] = [
    "/measurement",
    "/estimate",
    "/command",
    "/truth",
    "/control",
    "/supervisor",
    "/faults",
    "/warm_up/measurement",
    "/warm_up/estimate",
    "/warm_up/command",
    "/warm_up/truth",
];

#[derive(Debug, Clone, Copy)]
enum Topic {
    Measurement = 0,
    Estimate = 1,
    Command = 2,
    Truth = 3,
    Control = 4,
    Supervisor = 5,
    Faults = 6,
}

/// The channel of a loop message: its topic's, or for a warm-up round's (before tick 0,
/// `Header::kind`), its topic's under `/warm_up/`, so that the loop channels hold the run's
/// ticks alone and nothing recorded is left out.
fn channel_of(topic: Topic, h: &nmpc_msgs::Header) -> usize {
    let i = topic as usize;
    if h.is_warm_up() && i <= Topic::Truth as usize {
        7 + i
    } else {
        i
    }
}

/// Ring of the newest estimates and commands by tick (truth `k` follows them closely).
const RING: usize = 256;

#[derive(Clone, Copy)]
struct Seen {
    k: u64,
    published_ns: u64,
    q: JointVec,
}

const UNSEEN: Seen = Seen {
    k: NO_SEQ,
    published_ns: 0,
    q: JointVec::zeros(0),
};

struct Ring([Seen; RING]);

impl Ring {
    fn put(&mut self, k: u64, published_ns: u64, q: JointVec) {
        self.0[(k % RING as u64) as usize] = Seen { k, published_ns, q };
    }

    fn get(&self, k: u64) -> Option<&Seen> {
        let s = &self.0[(k % RING as u64) as usize];
        (s.k == k).then_some(s)
    }
}

/// What the export wrote.
#[derive(Debug, Clone, Default)]
pub struct McapSummary {
    /// Messages per channel.
    pub messages: BTreeMap<&'static str, u64>,
    /// The file's size.
    pub bytes: u64,
    /// What the MCAP writer wrote: chunks, their uncompressed bytes.
    pub written: mcap_file::Written,
}

struct Writer<'a, W: Write> {
    out: McapWriter<W>,
    channels: [Option<u16>; CHANNELS.len()],
    counts: [u64; CHANNELS.len()],
    json: JsonFields,
    input: &'a Input,
}

impl<W: Write> Writer<'_, W> {
    /// Writes the message `fields` make, on `topic`'s channel (declared at its first message,
    /// with the schema the same `fields` make, so with that message's joint count).
    fn write(
        &mut self,
        topic: Topic,
        header: &nmpc_msgs::Header,
        log_time: u64,
        fields: impl Fn(&mut dyn Fields),
    ) -> Result<(), std::io::Error> {
        let (publish_time, sequence) = (header.publish_time_ns, header.seq);
        let i = channel_of(topic, header);
        let id = match self.channels[i] {
            Some(id) => id,
            None => {
                let mut s = SchemaFields::default();
                fields(&mut s);
                let schema = s.schema(&schema_name(topic), describe(topic));
                let id = self.declare(i, &schema_name(topic), &schema)?;
                self.channels[i] = Some(id);
                id
            }
        };
        self.json.begin();
        fields(&mut self.json);
        self.put(id, i, log_time, publish_time, sequence)
    }

    fn declare(&mut self, i: usize, name: &str, schema: &Value) -> Result<u16, std::io::Error> {
        let bytes = serde_json::to_vec(schema).expect("a JSON value serializes");
        let sid = self.out.add_schema(name, "jsonschema", &bytes)?;
        let mut meta = BTreeMap::new();
        meta.insert("run_id".to_string(), self.input.rec.header.run_id.clone());
        self.out.add_channel(sid, CHANNELS[i], "json", &meta)
    }

    fn put(
        &mut self,
        id: u16,
        i: usize,
        log_time: u64,
        publish_time: u64,
        sequence: u64,
    ) -> Result<(), std::io::Error> {
        self.out.message(
            id,
            sequence as u32,
            log_time,
            publish_time,
            self.json.finish(),
        )?;
        self.counts[i] += 1;
        Ok(())
    }

    /// A message that is JSON already (a supervisor event, a fault outcome).
    fn write_value(
        &mut self,
        topic: Topic,
        schema: &Value,
        log_time: u64,
        value: &Value,
    ) -> Result<(), std::io::Error> {
        let i = topic as usize;
        let id = match self.channels[i] {
            Some(id) => id,
            None => {
                let id = self.declare(i, &schema_name(topic), schema)?;
                self.channels[i] = Some(id);
                id
            }
        };
        let bytes = serde_json::to_vec(value).expect("a JSON value serializes");
        let sequence = self.counts[i] as u32;
        self.out.message(id, sequence, log_time, log_time, &bytes)?;
        self.counts[i] += 1;
        Ok(())
    }
}

fn schema_name(topic: Topic) -> String {
    format!("nmpc.{}", &CHANNELS[topic as usize][1..])
}

fn describe(topic: Topic) -> &'static str {
    match topic {
        Topic::Measurement => "plant -> observer, monitor: measurement k (docs/processes.md)",
        Topic::Estimate => "observer -> controller, monitor: estimate k",
        Topic::Command => "controller -> plant, monitor: command k",
        Topic::Truth => "plant -> monitor: ground truth and the plant's timing of tick k, with the reference and the errors",
        Topic::Control => "launcher -> everyone: run control (Start, Stop, Abort)",
        Topic::Supervisor => "the launcher's supervision events (supervisor.jsonl)",
        Topic::Faults => "what each fault did to the run (report.json's faults)",
    }
}

/// Writes `input`'s record as MCAP to `path`.
pub fn export(
    input: &Input,
    path: &Path,
    progress: &mut Progress,
) -> Result<(McapSummary, PassStats), ExportError> {
    let output = Output::create(path)?;
    let file = output.file()?;
    let mcap_err = |e: std::io::Error| ExportError::write(path, e);
    let out = McapWriter::new(
        BufWriter::with_capacity(1 << 20, file),
        "",
        mcap_file::Options::default(),
    )
    .map_err(mcap_err)?;
    let mut w = Writer {
        out,
        channels: [None; CHANNELS.len()],
        counts: [0; CHANNELS.len()],
        json: JsonFields::default(),
        input,
    };
    let mut estimates = Box::new(Ring([UNSEEN; RING]));
    let mut commands = Box::new(Ring([UNSEEN; RING]));
    let mut t0_h = None;
    let mut recorded_events = Vec::new();
    let stats = input.pass(progress, |e| {
        entry(
            &mut w,
            e,
            &mut estimates,
            &mut commands,
            &mut t0_h,
            &mut recorded_events,
        )
        .map_err(mcap_err)
    })?;
    let events = supervisor_events(input, recorded_events)?;
    for (t_ns, v) in &events {
        w.write_value(Topic::Supervisor, &supervisor_schema(), *t_ns, v)
            .map_err(mcap_err)?;
    }
    for v in input.fault_outcomes()? {
        let tick = v["injected_tick"].as_u64().unwrap_or(0);
        let (t0, h) = t0_h.unwrap_or((0, 0));
        w.write_value(Topic::Faults, &faults_schema(), t0 + tick * h, &v)
            .map_err(mcap_err)?;
    }
    let counts = w.counts;
    let (mut inner, written) = w.out.finish().map_err(mcap_err)?;
    inner.flush().map_err(mcap_err)?;
    drop(inner);
    let bytes = output.commit()?;
    let messages = CHANNELS.iter().copied().zip(counts).collect();
    let summary = McapSummary {
        messages,
        bytes,
        written,
    };
    Ok((summary, stats))
}

/// One record entry into the MCAP.
fn entry<W: Write>(
    w: &mut Writer<'_, W>,
    e: &Entry,
    estimates: &mut Ring,
    commands: &mut Ring,
    t0_h: &mut Option<(u64, u64)>,
    recorded_events: &mut Vec<String>,
) -> Result<(), std::io::Error> {
    match e {
        Entry::Measurement(m, at) => w.write(Topic::Measurement, &m.header, *at, |s| {
            topics::measurement(m, s)
        }),
        Entry::Estimate(est, at) => {
            if est.header.is_run_tick() {
                estimates.put(est.header.seq, est.header.publish_time_ns, est.qhat);
            }
            w.write(Topic::Estimate, &est.header, *at, |s| {
                topics::estimate(est, s)
            })
        }
        Entry::Command(c, at) => {
            let k = c.header.seq;
            let est = estimates.get(k).map(|s| s.published_ns);
            if c.header.is_run_tick() {
                commands.put(k, c.header.publish_time_ns, JointVec::zeros(0));
            }
            w.write(Topic::Command, &c.header, *at, |s| {
                topics::command(c, est.filter(|_| c.header.is_run_tick()), s)
            })
        }
        Entry::Truth(t, at) => {
            let k = t.header.seq;
            let run = t.header.is_run_tick();
            let ctx = topics::TruthCtx {
                scenario: &w.input.rec.scenario,
                qhat: estimates.get(k).filter(|_| run).map(|s| &s.q),
                command_published_ns: commands.get(k).filter(|_| run).map(|s| s.published_ns),
            };
            let ctx = &ctx;
            w.write(Topic::Truth, &t.header, *at, |s| topics::truth(t, ctx, s))
        }
        Entry::Control(c, at) => {
            if c.command() == Ok(ControlCommand::Start) {
                t0_h.get_or_insert((c.t0_ns, c.period_ns));
            }
            w.write(Topic::Control, &c.header, *at, |s| topics::control(c, s))
        }
        Entry::Supervisor(line) => {
            recorded_events.push(line.clone());
            Ok(())
        }
        Entry::Segment(_) | Entry::End(_) | Entry::CutShort { .. } => Ok(()),
    }
}

/// The supervision events, from `supervisor.jsonl` when the run's folder has one (the
/// launcher's own log, whole), else the record's copies; each with its `t_ns`.
fn supervisor_events(
    input: &Input,
    recorded: Vec<String>,
) -> Result<Vec<(u64, Value)>, ExportError> {
    let path = input.dir.join(SUPERVISOR_LOG);
    let lines = match std::fs::read_to_string(&path) {
        Ok(text) => text.lines().map(str::to_owned).collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => recorded,
        Err(e) => {
            return Err(ExportError::Input {
                path,
                what: e.to_string(),
            })
        }
    };
    Ok(lines
        .iter()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(Value::is_object)
        .map(|v| (v["t_ns"].as_u64().unwrap_or(0), v))
        .collect())
}

fn props(fields: &[(&str, &str, &str)]) -> Value {
    let map: serde_json::Map<String, Value> = fields
        .iter()
        .map(|(k, t, d)| {
            let kind: Value = match *t {
                "any" => json!(["object", "string", "number", "integer", "boolean", "null"]),
                t => json!([t, "null"]),
            };
            (k.to_string(), json!({"type": kind, "description": d}))
        })
        .collect();
    Value::Object(map)
}

fn supervisor_schema() -> Value {
    let processes = Role::PROCESSES.map(|p| p.name()).join(", ");
    let event = props(&[
        ("kind", "string", "ordered, injected, continued, exited, cleaned, restarted, not-restarted, stop-requested"),
        ("fault", "integer", "the fault's index in the plan"),
        ("signal", "string", "the signal's name"),
        ("status", "string", "the exit status as the OS gave it"),
        ("expected", "boolean", "true when the launcher expected the exit"),
        ("dead_nodes", "integer", "dead nodes removed [count]"),
        ("took_ns", "integer", "how long the cleaning took [ns]"),
        ("attempt", "integer", "respawns of this process so far [count]"),
        ("pid", "integer", "the new pid"),
        ("reason", "string", "why the process is not respawned"),
        ("by", "string", "who ordered the fault"),
        ("start_tick", "integer", "the ordered fault's first tick"),
        ("config", "any", "the ordered fault as a plan writes it"),
    ]);
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": schema_name(Topic::Supervisor),
        "description": describe(Topic::Supervisor),
        "type": "object",
        "required": ["t_ns", "process", "event"],
        "properties": {
            "t_ns": {"type": "integer", "description": "CLOCK_MONOTONIC of the event [ns]"},
            "tick": {"type": ["integer", "null"], "description": "the tick due at t_ns"},
            "process": {"type": "string", "description": format!("the process concerned: {processes}")},
            "event": {"type": "object", "description": "what happened", "required": ["kind"], "properties": event},
        },
    })
}

fn faults_schema() -> Value {
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": schema_name(Topic::Faults),
        "description": describe(Topic::Faults),
        "type": "object",
        "required": ["index", "kind", "target", "injected_tick"],
        "properties": props(&[
            ("index", "integer", "the fault's index in the plan"),
            ("source", "string", "plan or hand"),
            ("kind", "string", "kill, stop, delay, drop, corrupt"),
            ("target", "string", "the target process"),
            ("start_s", "number", "planned start [s]"),
            ("injected_tick", "integer", "tick at which it was injected"),
            ("ended_tick", "integer", "last tick (exclusive) of its own action"),
            ("detected_tick", "integer", "first tick a process reported something wrong"),
            ("detected_by", "string", "who detected it"),
            ("detection_latency_ticks", "integer", "detected_tick - injected_tick [ticks]"),
            ("recovered_tick", "integer", "first tick from which the loop was within its bounds"),
            ("recovery_ticks", "integer", "recovered_tick - injected_tick [ticks]"),
            ("recovery_s", "number", "the same [s]"),
            ("recovered", "boolean", "true when the loop recovered before the window ended"),
            ("max_tracking_error_rad", "number", "largest |q - qr| over the window [rad]"),
            ("max_observer_angle_error_rad", "number", "largest |q^ - q| over the window [rad]"),
            ("max_observer_velocity_error_rad_s", "number", "largest |v^ - q'| over the window [rad/s]"),
            ("deadline_misses", "integer", "deadline misses over the window [count]"),
            ("invalid_commands", "integer", "holds of an invalid command [count]"),
            ("safe_state_ticks", "integer", "ticks in the safe state [ticks]"),
            ("observer_predicted_ticks", "integer", "ticks the observer predicted over [ticks]"),
            ("controller_rejected_ticks", "integer", "ticks whose estimate the controller rejected [ticks]"),
            ("samples_lost", "any", "samples that never reached the monitor, per topic [count]"),
            ("restarts", "integer", "respawns of the target [count]"),
            ("window_end_tick", "integer", "the window analysed ends here (exclusive)"),
            ("note", "string", "anything else worth saying"),
        ]),
    })
}
