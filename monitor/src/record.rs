//! The monitor's side of the run record ([`nmpc_msgs::record`]): every message it receives,
//! with its receive time.
//!
//! - A run (`launch run`): streamed to `record.nmpcrec` in the run's directory through a 1 MiB
//!   buffer (whole entries only, so a killed monitor's segment ends at an entry), the
//!   launcher's supervision events at the end. A respawned monitor appends its own segment.
//! - A soak: a **flight recorder**, the last N seconds in memory (whole entries in 1 MiB
//!   chunks, the oldest chunk dropped when full), written out as `flight-NN-REASON.nmpcrec`
//!   a fifth of N after an interval first breaks the bounds (the first [`MAX_DUMPS`] times:
//!   the seconds before the break and the first after it), and at the end of the
//!   run (its stop, a stall, Ctrl-C). Such a record begins mid-run: it can be read, not
//!   replayed from tick 0.
//!
//! A write error stops the recording (the run goes on) and is reported at the end: the
//! record is then incomplete, never silently.

use std::collections::VecDeque;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nmpc_core::Scenario;
use nmpc_msgs::record::{
    end_entry, RecordWriter, SegmentHeader, FLAG_FLIGHT, FLAG_RESTARTED, RECORD_FILE,
};
use nmpc_msgs::{Command, Control, Estimate, Measurement, RunId, Truth, ABI_VERSION};
use serde::Serialize;
use tracing::{info, warn};

/// The record's buffer, and a flight recorder's chunk: about 0.1 s of a 10 kHz run.
const BUFFER: usize = 1 << 20;

/// Bytes a 10 kHz run records per tick (its four messages and their entry heads), for sizing
/// a flight recorder.
const BYTES_PER_TICK: u64 = 1024;

/// A flight recorder writes out at most this many bounds violations (the end always).
pub const MAX_DUMPS: usize = 8;

/// What the recording did, for `report.json`'s `record` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordSummary {
    /// The file (in the run's directory); a flight recorder's: its dumps.
    pub files: Vec<String>,
    /// Entries of this monitor's segment (a flight recorder: received in all).
    pub entries: u64,
    /// Bytes of this monitor's segment (a flight recorder: received in all).
    pub bytes: u64,
    /// A flight recorder's length, s (`None`: the whole run is recorded).
    pub flight_s: Option<f64>,
    /// The write error that stopped the recording, if one did.
    pub error: Option<String>,
}

/// A flight recorder's memory: the segment header apart, then whole entries in chunks of
/// [`BUFFER`] bytes, at most `max_chunks` of them (the oldest dropped, its allocation reused).
#[derive(Debug)]
pub struct Ring {
    header: Option<Vec<u8>>,
    chunks: VecDeque<(Vec<u8>, u64)>,
    max_chunks: usize,
}

impl Ring {
    fn new(max_chunks: usize) -> Self {
        Self {
            header: None,
            chunks: VecDeque::with_capacity(max_chunks),
            max_chunks: max_chunks.max(2),
        }
    }

    /// The header, the kept entries and an `End`: a valid record of the last seconds.
    fn write_out(&self, path: &Path, now_ns: u64) -> std::io::Result<()> {
        let mut f = BufWriter::with_capacity(BUFFER, nmpc_fs::create_file(path)?);
        f.write_all(self.header.as_deref().unwrap_or_default())?;
        let mut n = 0;
        for (c, entries) in &self.chunks {
            f.write_all(c)?;
            n += entries;
        }
        f.write_all(&end_entry(n, now_ns))?;
        f.into_inner().map_err(|e| e.into_error())?.sync_data()
    }
}

impl Write for Ring {
    /// One call per entry (the writer's `write_all` of a whole entry); the first is the
    /// segment header.
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.header.is_none() {
            self.header = Some(buf.to_vec());
            return Ok(buf.len());
        }
        let full = self
            .chunks
            .back()
            .is_none_or(|(c, _)| c.len() + buf.len() > BUFFER);
        if full {
            let chunk = if self.chunks.len() >= self.max_chunks {
                let (mut c, _) = self.chunks.pop_front().expect("max_chunks >= 2");
                c.clear();
                c
            } else {
                Vec::with_capacity(BUFFER)
            };
            self.chunks.push_back((chunk, 0));
        }
        let (c, n) = self.chunks.back_mut().expect("a chunk");
        c.extend_from_slice(buf);
        *n += 1;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Where the entries go.
enum Out {
    File(BufWriter<File>),
    Ring(Ring),
}

impl Write for Out {
    #[inline]
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Out::File(f) => f.write(buf),
            Out::Ring(r) => r.write(buf),
        }
    }

    #[inline]
    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        match self {
            Out::File(f) => f.write_all(buf),
            Out::Ring(r) => r.write_all(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Out::File(f) => f.flush(),
            Out::Ring(_) => Ok(()),
        }
    }
}

/// The recording of one monitor instance.
pub struct RunRecord {
    writer: Option<RecordWriter<Out>>,
    dir: PathBuf,
    files: Vec<String>,
    flight_s: Option<f64>,
    dumps: usize,
    entries: u64,
    bytes: u64,
    error: Option<String>,
    on: bool,
}

fn header(
    run: &RunId,
    scenario: &Scenario,
    faults_file: Option<&Path>,
    flags: u32,
    now_ns: u64,
) -> Result<SegmentHeader> {
    let scenario_toml = scenario.to_toml().context("writing the scenario as TOML")?;
    let faults_toml = match faults_file {
        Some(p) => std::fs::read_to_string(p)
            .with_context(|| format!("reading the fault plan {}", p.display()))?,
        None => String::new(),
    };
    Ok(SegmentHeader {
        abi_version: ABI_VERSION,
        flags,
        created_ns: now_ns,
        duration_s: scenario.duration_s(),
        run_id: run.as_str().to_string(),
        scenario_source: scenario.source.clone(),
        scenario_toml,
        faults_toml,
    })
}

impl RunRecord {
    /// Begins this monitor's segment of `record.nmpcrec` in `dir` (truncating the file for a
    /// first monitor, appending for a respawned one): the run id, the scenario as TOML and
    /// the fault plan file's text (empty for the scenario's own plan).
    pub fn create(
        dir: &Path,
        run: &RunId,
        scenario: &Scenario,
        faults_file: Option<&Path>,
        restarted: bool,
        now_ns: u64,
    ) -> Result<Self> {
        let path = dir.join(RECORD_FILE);
        let flags = if restarted { FLAG_RESTARTED } else { 0 };
        let header = header(run, scenario, faults_file, flags, now_ns)?;
        let out = if restarted {
            nmpc_fs::append_file(&path)
        } else {
            nmpc_fs::create_file(&path)
        }
        .with_context(|| format!("creating {}", path.display()))?;
        let writer = RecordWriter::begin(Out::File(BufWriter::with_capacity(BUFFER, out)), &header)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self {
            writer: Some(writer),
            dir: dir.to_path_buf(),
            files: vec![RECORD_FILE.to_string()],
            flight_s: None,
            dumps: 0,
            entries: 0,
            bytes: 0,
            error: None,
            on: true,
        })
    }

    /// A flight recorder of the last `seconds` of a run (a soak's), written out into `dir`
    /// by [`RunRecord::dump`].
    pub fn flight(
        dir: &Path,
        run: &RunId,
        scenario: &Scenario,
        seconds: f64,
        now_ns: u64,
    ) -> Result<Self> {
        let header = header(run, scenario, None, FLAG_FLIGHT, now_ns)?;
        let bytes = (seconds / scenario.h).ceil() as u64 * BYTES_PER_TICK;
        let chunks = bytes.div_ceil(BUFFER as u64) as usize + 1;
        let writer = RecordWriter::begin(Out::Ring(Ring::new(chunks)), &header)
            .context("starting the flight recorder")?;
        info!(
            seconds,
            memory_mb = chunks * BUFFER / 1_000_000,
            "flight recorder: the last {seconds} s of messages, written out on a bounds violation and at the end"
        );
        Ok(Self {
            writer: Some(writer),
            dir: dir.to_path_buf(),
            files: Vec::new(),
            flight_s: Some(seconds),
            dumps: 0,
            entries: 0,
            bytes: 0,
            error: None,
            on: true,
        })
    }

    /// No recording (`--no-record`).
    pub fn off() -> Self {
        Self {
            writer: None,
            dir: PathBuf::new(),
            files: Vec::new(),
            flight_s: None,
            dumps: 0,
            entries: 0,
            bytes: 0,
            error: None,
            on: false,
        }
    }

    #[inline]
    fn put(&mut self, f: impl FnOnce(&mut RecordWriter<Out>) -> std::io::Result<()>) {
        if let Some(w) = &mut self.writer {
            if let Err(e) = f(w) {
                self.error = Some(format!("writing the record in {}: {e}", self.dir.display()));
                self.entries = w.entries();
                self.bytes = w.bytes();
                self.writer = None;
            }
        }
    }

    /// A measurement received at `now_ns`.
    #[inline]
    pub fn measurement(&mut self, m: &Measurement, now_ns: u64) {
        self.put(|w| w.measurement(m, now_ns));
    }

    /// An estimate received at `now_ns`.
    #[inline]
    pub fn estimate(&mut self, e: &Estimate, now_ns: u64) {
        self.put(|w| w.estimate(e, now_ns));
    }

    /// A command received at `now_ns`.
    #[inline]
    pub fn command(&mut self, c: &Command, now_ns: u64) {
        self.put(|w| w.command(c, now_ns));
    }

    /// A truth received at `now_ns`.
    #[inline]
    pub fn truth(&mut self, t: &Truth, now_ns: u64) {
        self.put(|w| w.truth(t, now_ns));
    }

    /// A control message received at `now_ns`.
    #[inline]
    pub fn control(&mut self, c: &Control, now_ns: u64) {
        self.put(|w| w.control(c, now_ns));
    }

    /// How long after a trigger its flight record is written, ns: a fifth of the ring (1 s
    /// of the default 5 s), so that it holds the seconds before the trigger and the first
    /// after it; 0 without a flight recorder.
    pub fn flight_post_ns(&self) -> u64 {
        self.flight_s.map_or(0, |s| (s * 0.2 * 1e9) as u64)
    }

    /// A flight recorder writes out what it holds as `flight-NN-REASON.nmpcrec` (a bounds
    /// violation: the first [`MAX_DUMPS`]; `last`: the end of the run, always). Nothing for
    /// a streamed record.
    pub fn dump(&mut self, reason: &str, last: bool, now_ns: u64) {
        let Some(w) = &mut self.writer else { return };
        let Out::Ring(ring) = w.get_mut() else { return };
        if !last && self.dumps >= MAX_DUMPS {
            return;
        }
        self.dumps += 1;
        let name = format!("flight-{:02}-{reason}.nmpcrec", self.dumps);
        let path = self.dir.join(&name);
        match ring.write_out(&path, now_ns) {
            Ok(()) => {
                info!(file = %path.display(), "flight recorder written out ({reason})");
                self.files.push(name);
            }
            Err(e) => {
                warn!("flight recorder: writing {}: {e}", path.display());
                self.error = Some(format!("writing {}: {e}", path.display()));
            }
        }
    }

    /// Ends the segment: the launcher's supervision log's lines (`supervisor.jsonl`'s, as
    /// read at the end), the end mark, a flush and an fdatasync; a flight recorder writes out
    /// its last seconds as `end_reason`. `None` when off.
    pub fn finish(
        mut self,
        supervisor_lines: &str,
        end_reason: &str,
        now_ns: u64,
    ) -> Option<RecordSummary> {
        if !self.on {
            return None;
        }
        for line in supervisor_lines.lines().filter(|l| !l.trim().is_empty()) {
            self.put(|w| w.supervisor(line, now_ns));
        }
        if self.flight_s.is_some() {
            self.dump(end_reason, true, now_ns);
            if let Some(w) = self.writer.take() {
                self.entries = w.entries();
                self.bytes = w.bytes();
            }
        } else if let Some(w) = self.writer.take() {
            self.entries = w.entries();
            self.bytes = w.bytes();
            let ended = w.end(now_ns).and_then(|(out, entries, bytes)| {
                self.entries = entries;
                self.bytes = bytes;
                match out {
                    Out::File(b) => b
                        .into_inner()
                        .map_err(|e| e.into_error())
                        .and_then(|f| f.sync_data()),
                    Out::Ring(_) => Ok(()),
                }
            });
            if let Err(e) = ended {
                self.error = Some(format!(
                    "writing {}: {e}",
                    self.dir.join(RECORD_FILE).display()
                ));
            }
        }
        Some(RecordSummary {
            files: std::mem::take(&mut self.files),
            entries: self.entries,
            bytes: self.bytes,
            flight_s: self.flight_s,
            error: self.error.take(),
        })
    }
}

impl Drop for RunRecord {
    fn drop(&mut self) {
        // A monitor that ends without `finish` (an error) still leaves whole entries.
        if let Some(w) = &mut self.writer {
            let _ = w.flush();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nmpc_msgs::record::{Entry, RecordReader};
    use nmpc_msgs::Header;

    #[test]
    fn a_flight_recorder_keeps_the_last_chunks_as_a_valid_record() {
        let dir = tempfile::tempdir().unwrap();
        let s = Scenario::load(nmpc_core::DEFAULT_SCENARIO).unwrap();
        let run = RunId::new("t1").unwrap();
        // 0.05 s at 10 kHz: 500 ticks, about 0.5 MB: two chunks.
        let mut r = RunRecord::flight(dir.path(), &run, &s, 0.05, 0).unwrap();
        for k in 0..20_000u64 {
            let t = Truth {
                header: Header::new(k, k * 100_000),
                ..Default::default()
            };
            r.truth(&t, k);
        }
        r.dump("bounds", false, 1);
        let summary = r.finish("", "stop", 2).unwrap();
        assert_eq!(summary.files.len(), 2, "{summary:?}");
        assert_eq!(summary.entries, 20_000);
        for f in &summary.files {
            let bytes = std::fs::read(dir.path().join(f)).unwrap();
            let e: Vec<Entry> = RecordReader::new(&bytes[..])
                .collect::<Result<_, _>>()
                .unwrap();
            let Entry::Segment(h) = &e[0] else {
                panic!("{:?}", e[0])
            };
            assert_eq!(h.flags, FLAG_FLIGHT);
            let seqs: Vec<u64> = e
                .iter()
                .filter_map(|x| match x {
                    Entry::Truth(t, _) => Some(t.header.seq),
                    _ => None,
                })
                .collect();
            // The newest ticks, in order, and at least the asked-for 500 of them.
            assert_eq!(*seqs.last().unwrap(), 19_999);
            assert!(seqs.len() >= 500 && seqs.len() < 20_000, "{}", seqs.len());
            assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1));
            assert!(matches!(e.last(), Some(Entry::End(n)) if *n == seqs.len() as u64));
        }
    }
}
