//! HdrHistogram interval logs of several named (tagged) histograms of ns values.
//!
//! The file is the standard interval log that HdrHistogram's Java `HistogramLogWriter` writes
//! and its `HistogramLogReader` / `HistogramLogProcessor` read (log format 1.3), with one
//! line per histogram per interval, each histogram V2-deflate encoded in base64:
//!
//! ```text
//! #[Histogram log format version 1.3]
//! #[Tags: loop_latency,wake_lateness]
//! #[StartTime: 1700000000.123 (seconds since epoch)]
//! #[BaseTime: 1700000000.123 (seconds since epoch)]
//! #[MaxValueDivisor: 1000000.000]
//! "StartTimestamp","Interval_Length","Interval_Max","Interval_Compressed_Histogram"
//! Tag=loop_latency,0.000,1.000,0.042,HISTFAAAA...
//! Tag=wake_lateness,0.000,1.000,0.011,HISTFAAAA...
//! Tag=loop_latency,1.000,1.000,0.040,HISTFAAAA...
//! ...
//! ```
//!
//! Interval timestamps are seconds since `BaseTime` (the soak's start, which is also its
//! `StartTime`). `Interval_Max` is the interval's max divided by [`MAX_VALUE_DIVISOR`]
//! (ns -> ms, as Java's writer does by default); it is for humans only, readers take the max
//! from the histogram. `#[Tags: ...]` is a comment for every other reader; [`parse_hlog`] uses
//! it to know which tags make an interval complete.
//!
//! To read a tag with Java's tool (values in ns, output in ms by default):
//! `java -cp hdrhistogram.jar org.HdrHistogram.HistogramLogProcessor -i soak.hlog -tag loop_latency`
//! (without `-tag` it only reads untagged histograms, and this writer writes none).
//!
//! [`HlogWriter`] writes each line with one `write(2)` the moment it is complete (and, by
//! default, `fdatasync`s it), so a soak killed mid-way leaves a file that reads back up to
//! its last complete line; [`parse_hlog`] skips a trailing partial line and drops a last
//! interval that lacks some of its tags.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use hdrhistogram::serialization::interval_log::{
    IntervalLogIterator, IntervalLogWriterBuilder, LogEntry, LogIteratorError, Tag,
};
use hdrhistogram::serialization::{Deserializer, V2DeflateSerializer};
use hdrhistogram::Histogram;

/// Tag of the end-to-end loop latency (plant wake-up to command applied), ns.
pub const LOOP_LATENCY: &str = "loop_latency";
/// Tag of the hop measurement published (plant) -> received (observer), ns.
pub const HOP_MEASUREMENT_OBSERVER: &str = "hop_measurement_observer";
/// Tag of the hop estimate published (observer) -> received (controller), ns.
pub const HOP_ESTIMATE_CONTROLLER: &str = "hop_estimate_controller";
/// Tag of the hop command published (controller) -> received (plant), ns.
pub const HOP_COMMAND_PLANT: &str = "hop_command_plant";
/// Tag of the plant's wake-up lateness against its absolute deadline, ns.
pub const WAKE_LATENESS: &str = "wake_lateness";
/// The soak's standard tags, in the order they are written.
pub const SOAK_TAGS: [&str; 5] = [
    LOOP_LATENCY,
    HOP_MEASUREMENT_OBSERVER,
    HOP_ESTIMATE_CONTROLLER,
    HOP_COMMAND_PLANT,
    WAKE_LATENESS,
];

/// The interval log format version written in the header (Java's current one).
pub const FORMAT_VERSION: &str = "1.3";
/// The column legend line of the format, written after the header.
pub const LEGEND: &str =
    "\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"";
/// `Interval_Max` is the max in ns divided by this (so in ms, Java's default ratio).
pub const MAX_VALUE_DIVISOR: f64 = 1_000_000.0;
/// Prefix of the header comment listing the tags of every interval, comma-separated.
pub const TAGS_HEADER: &str = "#[Tags: ";

/// Why an interval log could not be written or read; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum HlogError {
    /// The file could not be created, written, synced or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The log file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// A tag is empty or contains one of `,`, ` `, `\r`, `\n` (which the format forbids).
    #[error("{}: invalid tag {tag:?} (empty, or contains ',', ' ', CR or LF)", path.display())]
    InvalidTag {
        /// The log file.
        path: PathBuf,
        /// The tag.
        tag: String,
    },
    /// A tag was given twice (to the writer, or in one interval).
    #[error("{}: tag {tag:?} given twice", path.display())]
    DuplicateTag {
        /// The log file.
        path: PathBuf,
        /// The tag.
        tag: String,
    },
    /// The writer was created without tags.
    #[error("{}: an interval log needs at least one tag", path.display())]
    NoTags {
        /// The log file.
        path: PathBuf,
    },
    /// An interval was given a histogram for a tag the log was not created with.
    #[error("{}: unknown tag {tag:?} (the log's tags are {known:?})", path.display())]
    UnknownTag {
        /// The log file.
        path: PathBuf,
        /// The tag.
        tag: String,
        /// The log's tags.
        known: Vec<String>,
    },
    /// An interval lacks the histogram of one of the log's tags.
    #[error("{}: interval lacks the histogram of tag {tag:?}", path.display())]
    MissingTag {
        /// The log file.
        path: PathBuf,
        /// The tag.
        tag: String,
    },
    /// A histogram could not be encoded.
    #[error("{}: cannot encode the histogram of tag {tag:?}: {message}", path.display())]
    Encode {
        /// The log file.
        path: PathBuf,
        /// The tag.
        tag: String,
        /// The serializer's error, as text.
        message: String,
    },
    /// A complete (newline-terminated) line is not a valid log line.
    #[error("{}:{line}: not an interval log line: {text:?}", path.display())]
    Parse {
        /// The log file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The start of the line.
        text: String,
    },
    /// A line's histogram could not be decoded.
    #[error("{}:{line}: cannot decode the histogram of tag {tag:?}: {message}", path.display())]
    Decode {
        /// The log file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The line's tag ("" when untagged).
        tag: String,
        /// What failed.
        message: String,
    },
    /// A value could not be recorded.
    #[error("{}: cannot record {value} in tag {tag:?}: {message}", path.display())]
    Record {
        /// The log file (or the recorder's name).
        path: PathBuf,
        /// The tag.
        tag: String,
        /// The value, ns.
        value: u64,
        /// Why.
        message: String,
    },
}

/// Options of [`HlogWriter::create_with`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HlogOptions {
    /// `fdatasync` the file after every line (default true), so complete lines survive a
    /// machine crash too, not only a killed process (for which the `write(2)` suffices).
    pub fsync: bool,
    /// Comment lines written at the top of the file (each prefixed with `#`).
    pub comments: Vec<String>,
}

impl Default for HlogOptions {
    fn default() -> Self {
        Self {
            fsync: true,
            comments: Vec::new(),
        }
    }
}

/// Writes an interval log of a fixed set of tags, one line per tag per interval, each line
/// written (and by default synced) as soon as it is formatted.
pub struct HlogWriter {
    file: File,
    path: PathBuf,
    tags: Vec<String>,
    serializer: V2DeflateSerializer,
    line: Vec<u8>,
    fsync: bool,
    intervals_written: u64,
}

impl std::fmt::Debug for HlogWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HlogWriter")
            .field("path", &self.path)
            .field("tags", &self.tags)
            .field("fsync", &self.fsync)
            .field("intervals_written", &self.intervals_written)
            .finish_non_exhaustive()
    }
}

fn validate_tags(path: &Path, tags: &[&str]) -> Result<Vec<String>, HlogError> {
    if tags.is_empty() {
        return Err(HlogError::NoTags {
            path: path.to_path_buf(),
        });
    }
    let mut out: Vec<String> = Vec::with_capacity(tags.len());
    for &t in tags {
        if t.is_empty() || Tag::new(t).is_none() {
            return Err(HlogError::InvalidTag {
                path: path.to_path_buf(),
                tag: t.to_owned(),
            });
        }
        if out.iter().any(|o| o == t) {
            return Err(HlogError::DuplicateTag {
                path: path.to_path_buf(),
                tag: t.to_owned(),
            });
        }
        out.push(t.to_owned());
    }
    Ok(out)
}

impl HlogWriter {
    /// Creates (truncating) `path` for `tags`, with StartTime = BaseTime = `start_time`, and
    /// writes the header; lines are synced ([`HlogOptions::default`]).
    pub fn create(path: &Path, tags: &[&str], start_time: SystemTime) -> Result<Self, HlogError> {
        Self::create_with(path, tags, start_time, &HlogOptions::default())
    }

    /// [`HlogWriter::create`] with `options`.
    pub fn create_with(
        path: &Path,
        tags: &[&str],
        start_time: SystemTime,
        options: &HlogOptions,
    ) -> Result<Self, HlogError> {
        let tags = validate_tags(path, tags)?;
        let io = |source| HlogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = nmpc_fs::create_file(path).map_err(io)?;
        let mut serializer = V2DeflateSerializer::new();
        let mut header = Vec::new();
        {
            let mut builder = IntervalLogWriterBuilder::new();
            for c in &options.comments {
                builder.add_comment(c);
            }
            builder
                .add_comment(&format!("[Histogram log format version {FORMAT_VERSION}]"))
                .add_comment(&format!("[Tags: {}]", tags.join(",")))
                .with_start_time(start_time)
                .with_base_time(start_time)
                .with_max_value_divisor(MAX_VALUE_DIVISOR);
            builder
                .begin_log_with(&mut header, &mut serializer)
                .map_err(io)?;
        }
        header.extend_from_slice(LEGEND.as_bytes());
        header.push(b'\n');
        let mut w = Self {
            file,
            path: path.to_path_buf(),
            tags,
            serializer,
            line: Vec::with_capacity(4096),
            fsync: options.fsync,
            intervals_written: 0,
        };
        w.emit(&header)?;
        Ok(w)
    }

    /// Opens the log `path` that a writer of the same `tags` began (a restarted monitor's
    /// predecessor), to append further intervals to it: its header stays, none is written.
    /// A missing file is created with the header of [`HlogWriter::create`] at `start_time`.
    pub fn append(path: &Path, tags: &[&str], start_time: SystemTime) -> Result<Self, HlogError> {
        if std::fs::symlink_metadata(path).is_err() {
            return Self::create(path, tags, start_time);
        }
        let tags = validate_tags(path, tags)?;
        let file = nmpc_fs::append_file(path).map_err(|source| HlogError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
            tags,
            serializer: V2DeflateSerializer::new(),
            line: Vec::with_capacity(4096),
            fsync: HlogOptions::default().fsync,
            intervals_written: 0,
        })
    }

    /// The log file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The log's tags, in the order their lines are written.
    pub fn tags(&self) -> &[String] {
        &self.tags
    }

    /// How many complete intervals have been written.
    pub fn intervals_written(&self) -> u64 {
        self.intervals_written
    }

    /// Writes one interval starting `start_offset` after the log's BaseTime and lasting
    /// `length`: one line per tag of the log, in the log's tag order. `histograms` must hold
    /// each of the log's tags exactly once (any order); nothing is written otherwise.
    pub fn write_interval(
        &mut self,
        start_offset: Duration,
        length: Duration,
        histograms: &[(&str, &Histogram<u64>)],
    ) -> Result<(), HlogError> {
        for (i, (tag, _)) in histograms.iter().enumerate() {
            if !self.tags.iter().any(|t| t == tag) {
                return Err(HlogError::UnknownTag {
                    path: self.path.clone(),
                    tag: (*tag).to_owned(),
                    known: self.tags.clone(),
                });
            }
            if histograms[..i].iter().any(|(t, _)| t == tag) {
                return Err(HlogError::DuplicateTag {
                    path: self.path.clone(),
                    tag: (*tag).to_owned(),
                });
            }
        }
        let mut ordered = Vec::with_capacity(self.tags.len());
        for tag in &self.tags {
            match histograms.iter().find(|(t, _)| t == tag) {
                Some((_, h)) => ordered.push(*h),
                None => {
                    return Err(HlogError::MissingTag {
                        path: self.path.clone(),
                        tag: tag.clone(),
                    })
                }
            }
        }
        for (i, h) in ordered.into_iter().enumerate() {
            self.format_line(i, h, start_offset, length)?;
            let line = std::mem::take(&mut self.line);
            let r = self.emit(&line);
            self.line = line;
            r?;
        }
        self.intervals_written += 1;
        Ok(())
    }

    /// Formats the line of tag `i` into `self.line` with the crate's own writer.
    fn format_line(
        &mut self,
        i: usize,
        h: &Histogram<u64>,
        start_offset: Duration,
        length: Duration,
    ) -> Result<(), HlogError> {
        let tag = &self.tags[i];
        self.line.clear();
        {
            let mut writer = IntervalLogWriterBuilder::new()
                .with_max_value_divisor(MAX_VALUE_DIVISOR)
                .begin_log_with(&mut self.line, &mut self.serializer)
                .map_err(|source| HlogError::Io {
                    path: self.path.clone(),
                    source,
                })?;
            writer
                .write_histogram(h, start_offset, length, Tag::new(tag))
                .map_err(|e| HlogError::Encode {
                    path: self.path.clone(),
                    tag: tag.clone(),
                    message: e.to_string(),
                })?;
        }
        // The builder always starts with its `#[MaxValueDivisor: ...]` header line: drop it.
        if self.line.first() == Some(&b'#') {
            if let Some(nl) = self.line.iter().position(|&b| b == b'\n') {
                self.line.drain(..=nl);
            }
        }
        Ok(())
    }

    /// Writes `bytes` with one `write_all` and syncs it when asked to.
    fn emit(&mut self, bytes: &[u8]) -> Result<(), HlogError> {
        let io = |source| HlogError::Io {
            path: self.path.clone(),
            source,
        };
        self.file.write_all(bytes).map_err(io)?;
        self.file.flush().map_err(io)?;
        if self.fsync {
            self.file.sync_data().map_err(io)?;
        }
        Ok(())
    }
}

/// One histogram per tag for the current interval, to record into and then write with
/// [`IntervalRecorder::write_and_reset`].
#[derive(Debug, Clone)]
pub struct IntervalRecorder {
    tags: Vec<String>,
    hists: Vec<Histogram<u64>>,
}

impl IntervalRecorder {
    /// Histograms of 1 ns ..= `highest_ns` at `sigfig` significant digits for `tags`.
    pub fn new(tags: &[&str], highest_ns: u64, sigfig: u8) -> Result<Self, HlogError> {
        let path = PathBuf::from("<recorder>");
        let tags = validate_tags(&path, tags)?;
        let h = Histogram::new_with_bounds(1, highest_ns.max(2), sigfig).map_err(|e| {
            HlogError::Record {
                path,
                tag: String::new(),
                value: highest_ns,
                message: format!("cannot create histogram: {e:?}"),
            }
        })?;
        Ok(Self {
            hists: vec![h; tags.len()],
            tags,
        })
    }

    /// The tags, in order.
    pub fn tags(&self) -> &[String] {
        &self.tags
    }

    /// Records `value_ns` in `tag`'s histogram, clamped to its range.
    pub fn record(&mut self, tag: &str, value_ns: u64) -> Result<(), HlogError> {
        match self.tags.iter().position(|t| t == tag) {
            Some(i) => {
                let h = &mut self.hists[i];
                h.saturating_record(value_ns.clamp(1, h.high()));
                Ok(())
            }
            None => Err(HlogError::UnknownTag {
                path: PathBuf::from("<recorder>"),
                tag: tag.to_owned(),
                known: self.tags.clone(),
            }),
        }
    }

    /// The current histogram of `tag`.
    pub fn histogram(&self, tag: &str) -> Option<&Histogram<u64>> {
        self.tags
            .iter()
            .position(|t| t == tag)
            .map(|i| &self.hists[i])
    }

    /// Writes the current histograms as one interval and empties them.
    pub fn write_and_reset(
        &mut self,
        writer: &mut HlogWriter,
        start_offset: Duration,
        length: Duration,
    ) -> Result<(), HlogError> {
        let pairs: Vec<(&str, &Histogram<u64>)> = self
            .tags
            .iter()
            .map(String::as_str)
            .zip(self.hists.iter())
            .collect();
        writer.write_interval(start_offset, length, &pairs)?;
        for h in &mut self.hists {
            h.reset();
        }
        Ok(())
    }
}

/// One interval read back: its histograms by tag ("" for untagged lines).
#[derive(Debug, Clone)]
pub struct HlogInterval {
    /// Start, since BaseTime (or since the epoch when the log has no BaseTime).
    pub start_offset: Duration,
    /// Length (of the first line of the interval).
    pub length: Duration,
    /// Histogram (ns) per tag.
    pub histograms: BTreeMap<String, Histogram<u64>>,
}

impl HlogInterval {
    /// Start in seconds since BaseTime.
    pub fn start_s(&self) -> f64 {
        self.start_offset.as_secs_f64()
    }

    /// Length in seconds.
    pub fn length_s(&self) -> f64 {
        self.length.as_secs_f64()
    }

    /// The histogram of `tag`.
    pub fn histogram(&self, tag: &str) -> Option<&Histogram<u64>> {
        self.histograms.get(tag)
    }
}

/// An interval log read back by [`parse_hlog`].
#[derive(Debug, Clone)]
pub struct HlogContents {
    /// `#[StartTime: ...]`, since the epoch.
    pub start_time: Option<Duration>,
    /// `#[BaseTime: ...]`, since the epoch.
    pub base_time: Option<Duration>,
    /// The tags of a complete interval: from `#[Tags: ...]`, else in order of appearance.
    pub tags: Vec<String>,
    /// The complete intervals, in file order.
    pub intervals: Vec<HlogInterval>,
    /// Bytes of a trailing partial line that were skipped (0 for a cleanly closed log).
    pub truncated_tail_bytes: usize,
    /// Whether a last interval lacking some tags was dropped.
    pub dropped_incomplete_interval: bool,
}

impl HlogContents {
    /// All intervals of `tag` merged into one histogram (`None` if no interval has it).
    pub fn merged(&self, tag: &str) -> Option<Histogram<u64>> {
        let mut out: Option<Histogram<u64>> = None;
        for h in self.intervals.iter().filter_map(|i| i.histogram(tag)) {
            match &mut out {
                None => {
                    let mut m = h.clone();
                    m.auto(true);
                    out = Some(m);
                }
                Some(m) => {
                    // Auto-resizing: adding cannot run out of range.
                    let _ = m.add(h);
                }
            }
        }
        out
    }

    /// (interval start s, histogram) of `tag`, in order.
    pub fn series(&self, tag: &str) -> Vec<(f64, &Histogram<u64>)> {
        self.intervals
            .iter()
            .filter_map(|i| i.histogram(tag).map(|h| (i.start_s(), h)))
            .collect()
    }
}

/// Reads the interval log at `path` (see [`parse_hlog`]).
pub fn read_hlog(path: &Path) -> Result<HlogContents, HlogError> {
    let bytes = std::fs::read(path).map_err(|source| HlogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_hlog(&bytes, path)
}

/// Parses an interval log (`path` only names it in errors) with hdrhistogram's
/// `IntervalLogIterator`, decoding every histogram, grouping consecutive lines with the same
/// start timestamp (and distinct tags) into intervals.
///
/// A trailing line without its newline (a soak killed while writing it) is skipped and
/// counted in [`HlogContents::truncated_tail_bytes`]; a last interval that then lacks one of
/// the log's tags is dropped. Any other unparsable line is an error.
pub fn parse_hlog(bytes: &[u8], path: &Path) -> Result<HlogContents, HlogError> {
    let declared = declared_tags(bytes);
    let mut out = HlogContents {
        start_time: None,
        base_time: None,
        tags: declared.clone().unwrap_or_default(),
        intervals: Vec::new(),
        truncated_tail_bytes: 0,
        dropped_incomplete_interval: false,
    };
    let mut deserializer = Deserializer::new();
    let mut iter = IntervalLogIterator::new(bytes);
    let mut consumed = 0usize;
    loop {
        let entry = match iter.next() {
            None => break,
            Some(Ok(e)) => e,
            Some(Err(LogIteratorError::ParseError { offset })) => {
                let rest = &bytes[offset.min(bytes.len())..];
                if rest.contains(&b'\n') {
                    let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
                    let text = String::from_utf8_lossy(&rest[..end.min(120)]).into_owned();
                    return Err(HlogError::Parse {
                        path: path.to_path_buf(),
                        line: line_number(bytes, offset),
                        text,
                    });
                }
                out.truncated_tail_bytes = rest.len();
                break;
            }
        };
        match entry {
            LogEntry::StartTime(t) => out.start_time = Some(t),
            LogEntry::BaseTime(t) => out.base_time = Some(t),
            LogEntry::Interval(ilh) => {
                let tag = ilh.tag().map(|t| t.as_str().to_owned()).unwrap_or_default();
                // The line is the first one at or after `consumed` that holds the histogram.
                let at = find_from(bytes, consumed, ilh.encoded_histogram().as_bytes());
                let line = line_number(bytes, at);
                consumed = at + ilh.encoded_histogram().len();
                let decode_err = |message: String| HlogError::Decode {
                    path: path.to_path_buf(),
                    line,
                    tag: tag.clone(),
                    message,
                };
                let raw = base64_decode(ilh.encoded_histogram()).map_err(decode_err)?;
                let h: Histogram<u64> = deserializer
                    .deserialize(&mut &raw[..])
                    .map_err(|e| decode_err(e.to_string()))?;
                if declared.is_none() && !out.tags.contains(&tag) {
                    out.tags.push(tag.clone());
                }
                let start = ilh.start_timestamp();
                let same_interval = out
                    .intervals
                    .last()
                    .is_some_and(|i| i.start_offset == start && !i.histograms.contains_key(&tag));
                if !same_interval {
                    out.intervals.push(HlogInterval {
                        start_offset: start,
                        length: ilh.duration(),
                        histograms: BTreeMap::new(),
                    });
                }
                if let Some(last) = out.intervals.last_mut() {
                    last.histograms.insert(tag, h);
                }
            }
        }
    }
    let incomplete = out
        .intervals
        .last()
        .is_some_and(|i| out.tags.iter().any(|t| !i.histograms.contains_key(t)));
    if incomplete {
        out.intervals.pop();
        out.dropped_incomplete_interval = true;
    }
    Ok(out)
}

/// The tags of a `#[Tags: a,b]` header line, if the log has one.
fn declared_tags(bytes: &[u8]) -> Option<Vec<String>> {
    let text = std::str::from_utf8(bytes).ok().or_else(|| {
        // A truncated multi-byte character can only be at the very end.
        let valid = std::str::from_utf8(bytes).err()?.valid_up_to();
        std::str::from_utf8(&bytes[..valid]).ok()
    })?;
    let line = text.lines().find(|l| l.starts_with(TAGS_HEADER))?;
    let inner = line[TAGS_HEADER.len()..].strip_suffix(']')?;
    Some(
        inner
            .split(',')
            .filter(|t| !t.is_empty())
            .map(str::to_owned)
            .collect(),
    )
}

fn find_from(haystack: &[u8], from: usize, needle: &[u8]) -> usize {
    if needle.is_empty() {
        return from.min(haystack.len());
    }
    haystack[from.min(haystack.len())..]
        .windows(needle.len())
        .position(|w| w == needle)
        .map_or(from, |p| from + p)
}

fn line_number(bytes: &[u8], offset: usize) -> usize {
    bytes[..offset.min(bytes.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// Decodes standard (RFC 4648, `+/`, padded) base64, ignoring trailing CR/whitespace.
fn base64_decode(s: &str) -> Result<Vec<u8>, String> {
    fn val(c: u8) -> Option<u32> {
        match c {
            b'A'..=b'Z' => Some(u32::from(c - b'A')),
            b'a'..=b'z' => Some(u32::from(c - b'a') + 26),
            b'0'..=b'9' => Some(u32::from(c - b'0') + 52),
            b'+' => Some(62),
            b'/' => Some(63),
            _ => None,
        }
    }
    let s = s.trim_end().trim_end_matches('=').as_bytes();
    if s.len() % 4 == 1 {
        return Err(format!("invalid base64 length {}", s.len()));
    }
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    for chunk in s.chunks(4) {
        let mut acc = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            let v = val(c).ok_or_else(|| format!("invalid base64 character {:?}", c as char))?;
            acc |= v << (18 - 6 * i);
        }
        let bytes = acc.to_be_bytes();
        out.extend_from_slice(&bytes[1..chunk.len()]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::UNIX_EPOCH;

    fn hist(values: &[u64]) -> Histogram<u64> {
        let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
        for &v in values {
            h.record(v).unwrap();
        }
        h
    }

    fn start() -> SystemTime {
        UNIX_EPOCH + Duration::from_millis(1_700_000_000_250)
    }

    #[test]
    fn base64_round_trips_known_vectors() {
        assert_eq!(base64_decode("").unwrap(), b"");
        assert_eq!(base64_decode("Zg==").unwrap(), b"f");
        assert_eq!(base64_decode("Zm8=").unwrap(), b"fo");
        assert_eq!(base64_decode("Zm9v").unwrap(), b"foo");
        assert_eq!(base64_decode("Zm9vYmFy").unwrap(), b"foobar");
        assert_eq!(base64_decode("+/+/").unwrap(), [0xfb, 0xff, 0xbf]);
        assert!(base64_decode("Zm9v!").is_err());
        assert!(base64_decode("Z").is_err());
    }

    #[test]
    fn header_and_lines_follow_the_standard_format() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.hlog");
        let mut w = HlogWriter::create(&path, &[LOOP_LATENCY, WAKE_LATENESS], start()).unwrap();
        let a = hist(&[20_000, 40_000]);
        let b = hist(&[5_000]);
        w.write_interval(
            Duration::ZERO,
            Duration::from_secs(1),
            &[(WAKE_LATENESS, &b), (LOOP_LATENCY, &a)],
        )
        .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "#[Histogram log format version 1.3]");
        assert_eq!(lines[1], "#[Tags: loop_latency,wake_lateness]");
        assert_eq!(
            lines[2],
            "#[StartTime: 1700000000.250 (seconds since epoch)]"
        );
        assert_eq!(
            lines[3],
            "#[BaseTime: 1700000000.250 (seconds since epoch)]"
        );
        assert_eq!(lines[4], "#[MaxValueDivisor: 1000000.000]");
        assert_eq!(lines[5], LEGEND);
        // Lines in the log's tag order whatever the order given; max in ms.
        assert!(lines[6].starts_with("Tag=loop_latency,0.000,1.000,0.040,HISTF"));
        assert!(lines[7].starts_with("Tag=wake_lateness,0.000,1.000,0.005,HISTF"));
        assert_eq!(lines.len(), 8);
        assert!(text.ends_with('\n'));
        assert_eq!(w.intervals_written(), 1);
    }

    #[test]
    fn a_log_appended_to_by_a_second_writer_reads_as_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.hlog");
        let tags = [LOOP_LATENCY, WAKE_LATENESS];
        let (a, b) = (hist(&[20_000]), hist(&[5_000, 6_000]));
        let one = |w: &mut HlogWriter, i: u64| {
            w.write_interval(
                Duration::from_secs(i),
                Duration::from_secs(1),
                &[(LOOP_LATENCY, &a), (WAKE_LATENESS, &b)],
            )
            .unwrap();
        };
        let mut w = HlogWriter::create(&path, &tags, start()).unwrap();
        one(&mut w, 0);
        drop(w);
        let mut w = HlogWriter::append(&path, &tags, start()).unwrap();
        one(&mut w, 1);
        one(&mut w, 2);
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.matches("#[StartTime").count(), 1, "{text}");
        let log = read_hlog(&path).unwrap();
        assert_eq!(log.intervals.len(), 3);
        assert_eq!(log.intervals[2].start_s(), 2.0);
        // No file yet: created with its header.
        let fresh = dir.path().join("new.hlog");
        drop(HlogWriter::append(&fresh, &tags, start()).unwrap());
        assert!(std::fs::read_to_string(&fresh)
            .unwrap()
            .starts_with("#[Histogram"));
    }

    #[test]
    fn write_interval_rejects_bad_tag_sets_without_writing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.hlog");
        assert!(matches!(
            HlogWriter::create(&path, &[], start()),
            Err(HlogError::NoTags { .. })
        ));
        assert!(matches!(
            HlogWriter::create(&path, &["a b"], start()),
            Err(HlogError::InvalidTag { .. })
        ));
        assert!(matches!(
            HlogWriter::create(&path, &["a", "a"], start()),
            Err(HlogError::DuplicateTag { .. })
        ));
        let mut w = HlogWriter::create(&path, &["a", "b"], start()).unwrap();
        let before = std::fs::metadata(&path).unwrap().len();
        let h = hist(&[1]);
        let d = Duration::from_secs(1);
        assert!(matches!(
            w.write_interval(Duration::ZERO, d, &[("a", &h)]),
            Err(HlogError::MissingTag { tag, .. }) if tag == "b"
        ));
        assert!(matches!(
            w.write_interval(Duration::ZERO, d, &[("a", &h), ("b", &h), ("c", &h)]),
            Err(HlogError::UnknownTag { tag, .. }) if tag == "c"
        ));
        assert!(matches!(
            w.write_interval(Duration::ZERO, d, &[("a", &h), ("a", &h)]),
            Err(HlogError::DuplicateTag { .. })
        ));
        assert_eq!(std::fs::metadata(&path).unwrap().len(), before);
        let e = w
            .write_interval(Duration::ZERO, d, &[("a", &h)])
            .unwrap_err();
        assert!(e.to_string().contains("b.hlog"), "{e}");
    }

    /// The brief's test: 3 intervals x 2 tags, the file cut in the middle of its last line,
    /// read back as 2 complete intervals with exact counts and max.
    #[test]
    fn truncated_log_reads_back_complete_intervals() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("soak.hlog");
        let tags = [LOOP_LATENCY, HOP_COMMAND_PLANT];
        let mut w = HlogWriter::create(&path, &tags, start()).unwrap();
        let mut expected = Vec::new();
        for i in 0..3u64 {
            let loop_values: Vec<u64> = (0..(100 + i * 10)).map(|k| 20_000 + k * 7 + i).collect();
            let hop_values: Vec<u64> = (0..(50 + i)).map(|k| 3_000 + k * 13).collect();
            let a = hist(&loop_values);
            let b = hist(&hop_values);
            w.write_interval(
                Duration::from_secs(i),
                Duration::from_secs(1),
                &[(LOOP_LATENCY, &a), (HOP_COMMAND_PLANT, &b)],
            )
            .unwrap();
            expected.push((a.len(), a.max(), b.len(), b.max()));
        }
        drop(w);
        let full = std::fs::read(&path).unwrap();

        // The clean file: 3 intervals.
        let c = parse_hlog(&full, &path).unwrap();
        assert_eq!(c.intervals.len(), 3);
        assert_eq!(c.truncated_tail_bytes, 0);
        assert!(!c.dropped_incomplete_interval);
        assert_eq!(c.tags, vec![LOOP_LATENCY, HOP_COMMAND_PLANT]);
        assert_eq!(c.base_time, Some(Duration::from_millis(1_700_000_000_250)));
        assert_eq!(c.start_time, c.base_time);

        // Cut in the middle of the last line (interval 3's second tag).
        let last_line_start = full[..full.len() - 1]
            .iter()
            .rposition(|&b| b == b'\n')
            .unwrap()
            + 1;
        let cut = last_line_start + (full.len() - last_line_start) / 2;
        std::fs::write(&path, &full[..cut]).unwrap();
        let c = read_hlog(&path).unwrap();
        assert_eq!(c.intervals.len(), 2);
        assert_eq!(c.truncated_tail_bytes, cut - last_line_start);
        assert!(c.dropped_incomplete_interval);
        for (i, interval) in c.intervals.iter().enumerate() {
            let (n_a, max_a, n_b, max_b) = expected[i];
            assert_eq!(interval.start_offset, Duration::from_secs(i as u64));
            assert_eq!(interval.length, Duration::from_secs(1));
            let a = interval.histogram(LOOP_LATENCY).unwrap();
            let b = interval.histogram(HOP_COMMAND_PLANT).unwrap();
            assert_eq!((a.len(), a.max()), (n_a, max_a));
            assert_eq!((b.len(), b.max()), (n_b, max_b));
        }
        let merged = c.merged(LOOP_LATENCY).unwrap();
        assert_eq!(merged.len(), expected[0].0 + expected[1].0);
        assert_eq!(c.series(HOP_COMMAND_PLANT).len(), 2);

        // Cut right after a complete line inside interval 3: no partial line, but interval 3
        // lacks a tag and is dropped.
        std::fs::write(&path, &full[..last_line_start]).unwrap();
        let c = read_hlog(&path).unwrap();
        assert_eq!(c.intervals.len(), 2);
        assert_eq!(c.truncated_tail_bytes, 0);
        assert!(c.dropped_incomplete_interval);

        // Cut in the middle of the header's legend: no intervals, no error.
        let legend_at = find_from(&full, 0, LEGEND.as_bytes());
        let c = parse_hlog(&full[..legend_at + 5], &path).unwrap();
        assert!(c.intervals.is_empty());
        assert!(c.truncated_tail_bytes > 0);
    }

    #[test]
    fn a_corrupt_complete_line_is_an_error_naming_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.hlog");
        let mut w = HlogWriter::create(&path, &["a"], start()).unwrap();
        w.write_interval(
            Duration::ZERO,
            Duration::from_secs(1),
            &[("a", &hist(&[5]))],
        )
        .unwrap();
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("garbage line\nTag=a,1.000,1.000,0.000,HISTF\n");
        let e = parse_hlog(text.as_bytes(), &path).unwrap_err();
        assert!(matches!(e, HlogError::Parse { line: 8, .. }), "{e}");
        assert!(e.to_string().contains("c.hlog:8"), "{e}");

        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("Tag=a,1.000,1.000,0.000,AAAAAAAA\n");
        let e = parse_hlog(text.as_bytes(), &path).unwrap_err();
        assert!(matches!(e, HlogError::Decode { line: 8, .. }), "{e}");
    }

    #[test]
    fn recorder_writes_and_resets() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.hlog");
        let tags = SOAK_TAGS;
        let mut w = HlogWriter::create_with(
            &path,
            &tags,
            start(),
            &HlogOptions {
                fsync: false,
                comments: vec!["soak of run x".into()],
            },
        )
        .unwrap();
        let mut r = IntervalRecorder::new(&tags, 1_000_000_000, 3).unwrap();
        for k in 0..4u64 {
            for v in 0..=k {
                r.record(LOOP_LATENCY, 10_000 + v).unwrap();
            }
            r.record(WAKE_LATENESS, 0).unwrap(); // clamped to 1
            r.record(WAKE_LATENESS, u64::MAX).unwrap(); // clamped to the top
            assert!(r.record("nope", 1).is_err());
            r.write_and_reset(&mut w, Duration::from_secs(k), Duration::from_secs(1))
                .unwrap();
            assert_eq!(r.histogram(LOOP_LATENCY).unwrap().len(), 0);
        }
        let c = read_hlog(&path).unwrap();
        assert!(std::fs::read_to_string(&path)
            .unwrap()
            .starts_with("#soak of run x\n#[Histogram log format version 1.3]\n"));
        assert_eq!(c.intervals.len(), 4);
        for (k, i) in c.intervals.iter().enumerate() {
            assert_eq!(i.histogram(LOOP_LATENCY).unwrap().len(), k as u64 + 1);
            let wl = i.histogram(WAKE_LATENESS).unwrap();
            assert_eq!(wl.len(), 2);
            assert_eq!(wl.min(), 1);
        }
    }

    #[test]
    fn logs_without_tags_header_group_by_timestamp() {
        // As another writer might produce: no #[Tags], untagged and tagged lines.
        let mut buf = Vec::new();
        let mut ser = V2DeflateSerializer::new();
        {
            let mut w = IntervalLogWriterBuilder::new()
                .begin_log_with(&mut buf, &mut ser)
                .unwrap();
            for k in 0..2u64 {
                let t = Duration::from_secs(100 + k);
                w.write_histogram(&hist(&[k + 1]), t, Duration::from_secs(1), None)
                    .unwrap();
                w.write_histogram(&hist(&[7, 8]), t, Duration::from_secs(1), Tag::new("x"))
                    .unwrap();
            }
        }
        let c = parse_hlog(&buf, Path::new("mem")).unwrap();
        assert_eq!(c.tags, vec!["".to_owned(), "x".to_owned()]);
        assert_eq!(c.intervals.len(), 2);
        assert_eq!(c.intervals[1].histogram("").unwrap().max(), 2);
        assert_eq!(c.intervals[1].histogram("x").unwrap().len(), 2);
        assert!(c.base_time.is_none());
    }

    /// HdrHistogram's own `HistogramLogProcessor` (Java) reads the log: total count and max
    /// per tag match. Needs Java and HdrHistogram's jar (Debian: `default-jre-headless`,
    /// `libhdrhistogram-java`; `.ci/run` installs them): without them this test fails and
    /// says so, it does not pass unchecked.
    #[test]
    fn java_histogram_log_processor_reads_the_log() {
        let jar = Path::new("/usr/share/java/hdrhistogram.jar");
        assert!(
            crate::find_on_path("java").is_some() && jar.exists(),
            "this test needs java and {} (apt-get install default-jre-headless libhdrhistogram-java; .ci/run installs them)",
            jar.display()
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("j.hlog");
        let tags = [LOOP_LATENCY, HOP_MEASUREMENT_OBSERVER];
        let mut w = HlogWriter::create(&path, &tags, SystemTime::now()).unwrap();
        for k in 0..3u64 {
            let a = hist(&(0..1000).map(|v| 15_000 + v * 11 + k).collect::<Vec<_>>());
            let b = hist(&[2_000, 3_000 + k]);
            w.write_interval(
                Duration::from_secs(k),
                Duration::from_secs(1),
                &[(LOOP_LATENCY, &a), (HOP_MEASUREMENT_OBSERVER, &b)],
            )
            .unwrap();
        }
        let out = std::process::Command::new("java")
            .arg("-cp")
            .arg(jar)
            .arg("org.HdrHistogram.HistogramLogProcessor")
            .arg("-i")
            .arg(&path)
            .args(["-tag", LOOP_LATENCY, "-o"])
            .arg(dir.path().join("out"))
            .args(["-outputValueUnitRatio", "1000"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let hgrm = std::fs::read_to_string(dir.path().join("out.hgrm")).unwrap();
        assert!(hgrm.contains("Total count    =         3000"), "{hgrm}");
        // Max 15_000 + 999 * 11 + 2 = 25_991 ns, to 3 significant digits (bucket 25.984..26.0).
        let max_line = hgrm.lines().find(|l| l.starts_with("#[Max")).unwrap();
        assert!(max_line.contains("25.9"), "{max_line}");
        let intervals = std::fs::read_to_string(dir.path().join("out")).unwrap();
        assert_eq!(
            intervals
                .lines()
                .filter(|l| l.trim_start().starts_with(|c: char| c.is_ascii_digit()))
                .count(),
            3,
            "{intervals}"
        );
    }
}
