//! `launch export RUN`: a run's record, after the run, as MCAP (`--mcap`, for Foxglove and
//! the `mcap` readers) and as a Chrome trace-event timeline (`--trace`, for Perfetto and
//! chrome://tracing). Never on the real-time path: writing MCAP inside the loop costs the
//! loop jitter, so the monitor keeps its own record and this converts it afterwards.
//!
//! Both stream the record ([`nmpc_node::replay::reader`], the replay's): memory does not
//! grow with the run's length. A record cut short (its monitor killed) exports what it
//! holds, and the summary says so. Exit codes as [`nmpc_core::exit`]: 0 exported, 2 bad
//! input (no record, a corrupted one, another ABI version, a bad `--window`, an unreadable
//! `report.json` or `stalls.json`), 3 an output could not be written.

mod fields;
mod mcap_file;
mod mcap_out;
mod stalls;
mod topics;
mod trace;

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use nmpc_msgs::record::{Entry, RecordError};
use nmpc_node::replay::{self, Recorded, ReplayError};
use nmpc_node::{EXIT_IO, EXIT_OK, EXIT_USAGE};
use serde_json::{json, Value};

pub use trace::Window;

/// `launch export` arguments.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Both stream the record (memory does not follow its length); a record cut short (a killed monitor) exports what it holds and the summary says so. docs/export.md shows how to open them.\n\nExit codes: 0 exported; 2 bad input (no record, a corrupted one, another ABI version, a bad --window, an unreadable report.json or stalls.json); 3 an output could not be written."
)]
pub struct ExportArgs {
    /// The run's directory (its `record.nmpcrec`, and `supervisor.jsonl`, `report.json`,
    /// `stalls.json` when present), or a record file.
    pub run: PathBuf,
    /// Write the record as MCAP: one channel per topic, JSON messages with JSON schemas
    /// (units in the field names), zstd chunks. FILE defaults to `RUN/record.mcap`.
    #[arg(long, value_name = "FILE", num_args = 0..=1)]
    pub mcap: Option<Option<PathBuf>>,
    /// Write a Chrome trace-event JSON timeline (Perfetto, chrome://tracing) of each tick's
    /// stages, one track per process, misses and faults as instants, stalls as spans. FILE
    /// defaults to `RUN/trace.json`.
    #[arg(long, value_name = "FILE", num_args = 0..=1)]
    pub trace: Option<Option<PathBuf>>,
    /// The trace's window of run time, s (`1.5..3.5`); default: 2 s around the worst burst
    /// of deadline misses (or around the slowest loop latency when nothing missed).
    #[arg(long, value_name = "S..S", value_parser = trace::parse_window, requires = "trace")]
    pub window: Option<Window>,
    /// Print progress (stderr) and the summary (stdout) as JSON lines.
    #[arg(long)]
    pub json: bool,
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The record does not open (missing, not a record, its scenario does not load).
    #[error(transparent)]
    Open(#[from] ReplayError),
    /// The record is corrupted, or of another ABI version.
    #[error("{path}: {source}")]
    Record {
        /// The record.
        path: PathBuf,
        /// What was wrong.
        source: RecordError,
    },
    /// Another input of the run's folder is unreadable or malformed.
    #[error("{path}: {what}")]
    Input {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        what: String,
    },
    /// An output could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The output.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

impl ExportError {
    fn write(path: &Path, source: std::io::Error) -> Self {
        Self::Write {
            path: path.to_path_buf(),
            source,
        }
    }

    /// The exit code (`nmpc_core::exit`).
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Open(ReplayError::Open { source, .. })
                if source.kind() != std::io::ErrorKind::NotFound
                    && source.kind() != std::io::ErrorKind::InvalidInput
                    && source.kind() != std::io::ErrorKind::PermissionDenied =>
            {
                EXIT_IO
            }
            Self::Record {
                source: RecordError::Io(_),
                ..
            } => EXIT_IO,
            Self::Open(_) | Self::Record { .. } | Self::Input { .. } => EXIT_USAGE,
            Self::Write { .. } => EXIT_IO,
        }
    }
}

/// An opened run: its record (scenario loaded) and its folder.
#[derive(Debug)]
pub struct Input {
    /// The record and its scenario.
    pub rec: Recorded,
    /// The run's folder (the record's).
    pub dir: PathBuf,
}

/// What a pass over the record saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PassStats {
    /// Entries read.
    pub entries: u64,
    /// Monitor segments.
    pub segments: u32,
    /// Segments cut short (a killed monitor's).
    pub cut_short: u32,
}

impl Input {
    /// Opens `run` (a run's folder or a record file).
    pub fn open(run: &Path) -> Result<Self, ExportError> {
        let rec = replay::open_header(run)?;
        let dir = rec
            .path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        Ok(Self { rec, dir })
    }

    /// One streaming pass over the record's entries.
    pub fn pass(
        &self,
        progress: &mut Progress,
        mut f: impl FnMut(&Entry) -> Result<(), ExportError>,
    ) -> Result<PassStats, ExportError> {
        let mut r = replay::reader(&self.rec.path)?;
        let mut stats = PassStats::default();
        loop {
            let e = match r.next_entry() {
                Ok(Some(e)) => e,
                Ok(None) => break,
                Err(source) => {
                    return Err(ExportError::Record {
                        path: self.rec.path.clone(),
                        source,
                    })
                }
            };
            stats.entries += 1;
            match &e {
                Entry::Segment(_) => stats.segments += 1,
                Entry::CutShort { .. } => stats.cut_short += 1,
                Entry::Truth(t, _) => progress.tick(t.header.seq),
                _ => {}
            }
            f(&e)?;
        }
        Ok(stats)
    }

    /// `report.json`'s `faults` (none when the folder has no report: a run whose launcher
    /// was killed).
    pub fn fault_outcomes(&self) -> Result<Vec<Value>, ExportError> {
        let path = self.dir.join(nmpc_node::outputs::REPORT);
        let Some(bytes) = read_optional(&path, 256 << 20)? else {
            return Ok(Vec::new());
        };
        let v: Value = serde_json::from_slice(&bytes).map_err(|e| ExportError::Input {
            path: path.clone(),
            what: format!("not JSON: {e}"),
        })?;
        Ok(match v.get("faults") {
            Some(Value::Array(a)) => a.iter().filter(|f| f.is_object()).cloned().collect(),
            _ => Vec::new(),
        })
    }
}

/// Progress of a pass, every tenth of the run's ticks, on stderr.
#[derive(Debug)]
pub struct Progress {
    stage: &'static str,
    ticks: u64,
    next: u64,
    json: bool,
    started: Instant,
}

impl Progress {
    fn new(stage: &'static str, ticks: u64, json: bool) -> Self {
        Self {
            stage,
            ticks: ticks.max(1),
            next: ticks.max(1) / 10,
            json,
            started: Instant::now(),
        }
    }

    fn tick(&mut self, k: u64) {
        if k < self.next || self.next == 0 {
            return;
        }
        let done = (k + 1) as f64 / self.ticks as f64;
        self.next = k + self.ticks / 10;
        let s = self.started.elapsed().as_secs_f64();
        if self.json {
            eprintln!(
                "{}",
                json!({"progress": self.stage, "fraction": (done * 100.0).round() / 100.0, "elapsed_s": s})
            );
        } else {
            tracing::info!("{}: {:.0}% ({s:.1} s)", self.stage, done * 100.0);
        }
    }
}

/// An output written through `FILE.part`, renamed into place when whole: a failed export
/// leaves no half file under the name a viewer would open.
pub struct Output {
    path: PathBuf,
    part: PathBuf,
    done: bool,
}

impl Output {
    fn create(path: &Path) -> Result<Self, ExportError> {
        let mut part = path.as_os_str().to_owned();
        part.push(".part");
        Ok(Self {
            path: path.to_path_buf(),
            part: PathBuf::from(part),
            done: false,
        })
    }

    fn file(&self) -> Result<File, ExportError> {
        nmpc_fs::create_file(&self.part).map_err(|e| ExportError::write(&self.path, e))
    }

    /// Renames the part into place; the file's size.
    fn commit(mut self) -> Result<u64, ExportError> {
        std::fs::rename(&self.part, &self.path).map_err(|e| ExportError::write(&self.path, e))?;
        self.done = true;
        Ok(std::fs::metadata(&self.path).map_or(0, |m| m.len()))
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_file(&self.part);
        }
    }
}

/// Runs the command.
pub fn run(args: &ExportArgs) -> ExitCode {
    if args.mcap.is_none() && args.trace.is_none() {
        eprintln!("error: say what to export: --mcap [FILE] and/or --trace [FILE]");
        return ExitCode::from(EXIT_USAGE);
    }
    match export(args) {
        Ok(summary) => {
            if args.json {
                nmpc_node::outln!("{summary}");
            } else {
                print_summary(&summary);
            }
            ExitCode::from(EXIT_OK)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

fn export(args: &ExportArgs) -> Result<Value, ExportError> {
    let input = Input::open(&args.run)?;
    let ticks = input.rec.scenario.ticks;
    let mut summary = json!({
        "record": input.rec.path,
        "run_id": input.rec.header.run_id,
        "ticks": ticks,
    });
    let mut stats = PassStats::default();
    if let Some(file) = &args.mcap {
        let path = file
            .clone()
            .unwrap_or_else(|| input.dir.join("record.mcap"));
        let started = Instant::now();
        let mut progress = Progress::new("mcap", ticks, args.json);
        let (m, s) = mcap_out::export(&input, &path, &mut progress)?;
        stats = s;
        summary["mcap"] = json!({
            "path": path,
            "messages": m.messages,
            "bytes": m.bytes,
            "chunks": m.written.chunks,
            "uncompressed_bytes": m.written.chunked_bytes,
            "seconds": started.elapsed().as_secs_f64(),
        });
    }
    if let Some(file) = &args.trace {
        let path = file.clone().unwrap_or_else(|| input.dir.join("trace.json"));
        let started = Instant::now();
        let mut progress = Progress::new("trace", ticks, args.json);
        let (t, s) = trace::export(&input, &path, args.window, &mut progress)?;
        stats = s;
        let mut v = t.to_json();
        v["path"] = json!(path);
        v["seconds"] = json!(started.elapsed().as_secs_f64());
        summary["trace"] = v;
    }
    summary["segments"] = json!(stats.segments);
    summary["cut_short"] = json!(stats.cut_short > 0);
    if stats.cut_short > 0 {
        summary["note"] = json!(format!(
            "the record was cut short ({} of {} segment(s): a killed monitor's): exported what it holds",
            stats.cut_short, stats.segments
        ));
    }
    Ok(summary)
}

fn print_summary(s: &Value) {
    if let Some(m) = s.get("mcap") {
        let counts = m["messages"]
            .as_object()
            .map(|o| {
                o.iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .unwrap_or_default();
        nmpc_node::outln!(
            "mcap   {} ({} bytes, {:.1} s): {counts}",
            m["path"].as_str().unwrap_or(""),
            m["bytes"],
            m["seconds"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(t) = s.get("trace") {
        nmpc_node::outln!(
            "trace  {} ({} events, window {}..{} s: {}, {:.1} s)",
            t["path"].as_str().unwrap_or(""),
            t["events"],
            t["window_s"][0],
            t["window_s"][1],
            t["window_reason"].as_str().unwrap_or(""),
            t["seconds"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(n) = s.get("note").and_then(Value::as_str) {
        nmpc_node::outln!("note   {n}");
    }
}

/// The bytes of the regular file `path` (at most `limit`), `None` when there is no such file;
/// any other failure is bad input naming the file.
pub(crate) fn read_optional(path: &Path, limit: u64) -> Result<Option<Vec<u8>>, ExportError> {
    match nmpc_fs::read_regular(path, limit) {
        Ok(b) => Ok(Some(b)),
        Err(nmpc_fs::InputError::Io { source, .. })
            if source.kind() == std::io::ErrorKind::NotFound =>
        {
            Ok(None)
        }
        Err(e) => Err(ExportError::Input {
            path: path.to_path_buf(),
            what: e.to_string(),
        }),
    }
}
