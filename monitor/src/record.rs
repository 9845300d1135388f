//! The monitor's side of the run record (`record.nmpcrec`, [`nmpc_msgs::record`]): every
//! message it receives, with its receive time, streamed to the run's directory through a
//! 1 MiB buffer (whole entries only, so a killed monitor's segment ends at an entry), and the
//! launcher's supervision events at the end. A respawned monitor appends its own segment.
//!
//! A write error stops the recording (the run goes on) and is reported at the end: the
//! record is then incomplete, never silently.

use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use nmpc_core::Scenario;
use nmpc_msgs::record::{RecordWriter, SegmentHeader, RECORD_FILE};
use nmpc_msgs::{Command, Control, Estimate, Measurement, RunId, Truth, ABI_VERSION};
use serde::Serialize;

/// The record's buffer: about 0.1 s of a 10 kHz run.
const BUFFER: usize = 1 << 20;

/// What the recording did, for `report.json`'s `record` section.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RecordSummary {
    /// The file (in the run's directory).
    pub file: String,
    /// Entries of this monitor's segment.
    pub entries: u64,
    /// Bytes of this monitor's segment.
    pub bytes: u64,
    /// The write error that stopped the recording, if one did.
    pub error: Option<String>,
}

/// The recording of one monitor instance.
pub struct RunRecord {
    writer: Option<RecordWriter<BufWriter<File>>>,
    path: PathBuf,
    entries: u64,
    bytes: u64,
    error: Option<String>,
}

impl RunRecord {
    /// Begins this monitor's segment in `dir` (truncating the file for a first monitor,
    /// appending for a respawned one): the run id, the scenario as TOML (with the run's
    /// duration) and the fault plan file's text (empty for the scenario's own plan).
    pub fn create(
        dir: &Path,
        run: &RunId,
        scenario: &Scenario,
        faults_file: Option<&Path>,
        restarted: bool,
        now_ns: u64,
    ) -> Result<Self> {
        let path = dir.join(RECORD_FILE);
        let scenario_toml = scenario.to_toml().context("writing the scenario as TOML")?;
        let faults_toml = match faults_file {
            Some(p) => std::fs::read_to_string(p)
                .with_context(|| format!("reading the fault plan {}", p.display()))?,
            None => String::new(),
        };
        let out = OpenOptions::new()
            .create(true)
            .write(true)
            .append(restarted)
            .truncate(!restarted)
            .open(&path)
            .with_context(|| format!("creating {}", path.display()))?;
        let header = SegmentHeader {
            abi_version: ABI_VERSION,
            instance: u32::from(restarted),
            created_ns: now_ns,
            duration_s: scenario.duration_s(),
            run_id: run.as_str().to_string(),
            scenario_source: scenario.source.clone(),
            scenario_toml,
            faults_toml,
        };
        let writer = RecordWriter::begin(BufWriter::with_capacity(BUFFER, out), &header)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self {
            writer: Some(writer),
            path,
            entries: 0,
            bytes: 0,
            error: None,
        })
    }

    /// No recording (`--no-record`).
    pub fn off() -> Self {
        Self {
            writer: None,
            path: PathBuf::new(),
            entries: 0,
            bytes: 0,
            error: None,
        }
    }

    #[inline]
    fn put(&mut self, f: impl FnOnce(&mut RecordWriter<BufWriter<File>>) -> std::io::Result<()>) {
        if let Some(w) = &mut self.writer {
            if let Err(e) = f(w) {
                self.error = Some(format!("writing {}: {e}", self.path.display()));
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

    /// Ends the segment: the launcher's supervision log's lines (`supervisor.jsonl`'s, as
    /// read at the end), the end mark, a flush and an fdatasync. `None` when off.
    pub fn finish(mut self, supervisor_lines: &str, now_ns: u64) -> Option<RecordSummary> {
        if self.path.as_os_str().is_empty() {
            return None;
        }
        for line in supervisor_lines.lines().filter(|l| !l.trim().is_empty()) {
            self.put(|w| w.supervisor(line, now_ns));
        }
        if let Some(w) = self.writer.take() {
            self.entries = w.entries();
            self.bytes = w.bytes();
            let ended = w.end(now_ns).and_then(|(b, entries, bytes)| {
                self.entries = entries;
                self.bytes = bytes;
                b.into_inner()
                    .map_err(|e| e.into_error())
                    .and_then(|f| f.sync_data())
            });
            if let Err(e) = ended {
                self.error = Some(format!("writing {}: {e}", self.path.display()));
            }
        }
        Some(RecordSummary {
            file: RECORD_FILE.to_string(),
            entries: self.entries,
            bytes: self.bytes,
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
