//! The run record (`record.nmpcrec`): every message a monitor received, with the time it
//! received it, in a versioned binary format that `launch replay` reads back
//! (`docs/record-format.md` gives it byte by byte).
//!
//! A file is one or more **segments**, one per monitor instance (a respawned monitor appends
//! its own). A segment is a header (magic, format version, the ABI version, flags (a respawned monitor, a flight dump), the
//! run id, the scenario and the fault plan as TOML) and then **entries**, each
//! `kind u8, 0 u8, 0 u16, length u32, received_ns u64, payload, crc32 u32` (little endian; the
//! CRC-32/IEEE covers the 16 bytes before the payload and the payload). A message's payload is
//! its `#[repr(C)]` bytes (the ABI's types have no padding: the size tests in `abi.rs`); the
//! launcher's supervision events are JSON lines; an `End` entry closes a segment (a segment
//! without one was cut short: its monitor was killed).
//!
//! Pure: a writer over any `Write`, a reader over any `Read`, no IPC.

use std::io::{self, Read, Write};

use crate::abi::{Command, Control, Estimate, Measurement, Truth, ABI_VERSION};

/// The file's name in a run's directory.
pub const RECORD_FILE: &str = "record.nmpcrec";

/// A segment's first eight bytes.
pub const MAGIC: [u8; 8] = *b"NMPCREC\0";

/// The version of this format (not of the ABI, which each segment names too).
pub const FORMAT_VERSION: u32 = 1;

/// Largest payload the reader accepts (a supervision event line, a scenario): 16 MiB.
pub const MAX_PAYLOAD: u32 = 16 << 20;

/// What an entry holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum EntryKind {
    /// A [`Measurement`].
    Measurement = 1,
    /// An [`Estimate`].
    Estimate = 2,
    /// A [`Command`].
    Command = 3,
    /// A [`Truth`].
    Truth = 4,
    /// A [`Control`].
    Control = 5,
    /// One of the launcher's supervision events, a JSON line (`supervisor.jsonl`'s).
    Supervisor = 6,
    /// The end of a segment; its payload is the segment's entry count before it (u64).
    End = 7,
}

impl EntryKind {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::Measurement,
            2 => Self::Estimate,
            3 => Self::Command,
            4 => Self::Truth,
            5 => Self::Control,
            6 => Self::Supervisor,
            7 => Self::End,
            _ => return None,
        })
    }

    /// The payload size a message kind must have (`None`: variable).
    fn fixed_len(self) -> Option<usize> {
        Some(match self {
            Self::Measurement => size_of::<Measurement>(),
            Self::Estimate => size_of::<Estimate>(),
            Self::Command => size_of::<Command>(),
            Self::Truth => size_of::<Truth>(),
            Self::Control => size_of::<Control>(),
            Self::End => 8,
            Self::Supervisor => return None,
        })
    }
}

/// A message type the record holds as its bytes.
///
/// # Safety
/// Only for the ABI's `#[repr(C)]` messages, which have no padding bytes (`abi.rs`'s size
/// tests: every size is the sum of its fields) and whose fields are integers and floats, so
/// that every byte pattern of the right length is a value.
unsafe trait Plain: Copy {
    const KIND: EntryKind;
}

// SAFETY: see `Plain`: no padding, integer and float fields only.
unsafe impl Plain for Measurement {
    const KIND: EntryKind = EntryKind::Measurement;
}
// SAFETY: as above.
unsafe impl Plain for Estimate {
    const KIND: EntryKind = EntryKind::Estimate;
}
// SAFETY: as above.
unsafe impl Plain for Command {
    const KIND: EntryKind = EntryKind::Command;
}
// SAFETY: as above.
unsafe impl Plain for Truth {
    const KIND: EntryKind = EntryKind::Truth;
}
// SAFETY: as above.
unsafe impl Plain for Control {
    const KIND: EntryKind = EntryKind::Control;
}

fn bytes_of<T: Plain>(v: &T) -> &[u8] {
    // SAFETY: `T: Plain` has no padding, so all `size_of::<T>()` bytes are initialised.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), size_of::<T>()) }
}

fn from_bytes<T: Plain>(b: &[u8]) -> T {
    debug_assert_eq!(b.len(), size_of::<T>());
    // SAFETY: the length is checked by the reader (`fixed_len`), and every byte pattern is a
    // `T: Plain`; `read_unaligned` because a `Vec<u8>` is not aligned for `T`.
    unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
}

/// CRC-32/IEEE (the one of zlib and PNG), continued from `crc` (start with 0).
pub fn crc32(crc: u32, bytes: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new_with_initial(crc);
    h.update(bytes);
    h.finalize()
}

/// One entry's bytes (head, payload, CRC) into `out` (cleared first).
fn encode_entry(kind: EntryKind, received_ns: u64, payload: &[u8], out: &mut Vec<u8>) {
    out.clear();
    out.push(kind as u8);
    out.extend_from_slice(&[0, 0, 0]);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&received_ns.to_le_bytes());
    out.extend_from_slice(payload);
    let crc = crc32(0, out);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// The bytes of an `End` entry closing a segment of `entries` entries (what a flight
/// recorder appends to the entries it kept when it writes them out).
pub fn end_entry(entries: u64, now_ns: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(28);
    encode_entry(EntryKind::End, now_ns, &entries.to_le_bytes(), &mut out);
    out
}

/// [`SegmentHeader::flags`]: the segment is a respawned monitor's.
pub const FLAG_RESTARTED: u32 = 1;
/// [`SegmentHeader::flags`]: the segment is a flight recorder's dump (the last seconds of a
/// soak, not from tick 0).
pub const FLAG_FLIGHT: u32 = 2;

/// What a segment says about its run.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentHeader {
    /// The ABI version of its messages.
    pub abi_version: u32,
    /// [`FLAG_RESTARTED`], [`FLAG_FLIGHT`].
    pub flags: u32,
    /// When the segment was begun, CLOCK_MONOTONIC ns.
    pub created_ns: u64,
    /// The run's duration, s (the scenario's ticks times its period).
    pub duration_s: f64,
    /// The run's id.
    pub run_id: String,
    /// Where the scenario came from (`builtin:NAME` or a path), for messages.
    pub scenario_source: String,
    /// The scenario as TOML (its file as validated, with the run's duration).
    pub scenario_toml: String,
    /// The fault plan file's TOML, empty for the scenario's own plan.
    pub faults_toml: String,
}

/// Writes a record: [`RecordWriter::begin`] a segment, then entries, then
/// [`RecordWriter::end`].
#[derive(Debug)]
pub struct RecordWriter<W: Write> {
    out: W,
    entries: u64,
    bytes: u64,
    scratch: Vec<u8>,
}

impl<W: Write> RecordWriter<W> {
    /// Begins a segment on `out` (a file opened for appending, for a respawned monitor).
    pub fn begin(mut out: W, header: &SegmentHeader) -> io::Result<Self> {
        let mut h = Vec::with_capacity(64 + header.scenario_toml.len());
        h.extend_from_slice(&MAGIC);
        h.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        h.extend_from_slice(&header.abi_version.to_le_bytes());
        h.extend_from_slice(&header.flags.to_le_bytes());
        h.extend_from_slice(&header.created_ns.to_le_bytes());
        h.extend_from_slice(&header.duration_s.to_bits().to_le_bytes());
        for s in [
            &header.run_id,
            &header.scenario_source,
            &header.scenario_toml,
            &header.faults_toml,
        ] {
            h.extend_from_slice(&(s.len() as u32).to_le_bytes());
            h.extend_from_slice(s.as_bytes());
        }
        let crc = crc32(0, &h);
        h.extend_from_slice(&crc.to_le_bytes());
        out.write_all(&h)?;
        Ok(Self {
            out,
            entries: 0,
            bytes: h.len() as u64,
            scratch: Vec::with_capacity(512),
        })
    }

    /// One entry, written with one `write_all` (so that a buffered writer flushes only whole
    /// entries: a killed monitor's segment ends at an entry boundary).
    fn entry(&mut self, kind: EntryKind, received_ns: u64, payload: &[u8]) -> io::Result<()> {
        encode_entry(kind, received_ns, payload, &mut self.scratch);
        self.out.write_all(&self.scratch)?;
        self.entries += 1;
        self.bytes += self.scratch.len() as u64;
        Ok(())
    }

    /// A measurement received at `received_ns`.
    #[inline]
    pub fn measurement(&mut self, m: &Measurement, received_ns: u64) -> io::Result<()> {
        self.message(m, received_ns)
    }

    /// An estimate received at `received_ns`.
    #[inline]
    pub fn estimate(&mut self, e: &Estimate, received_ns: u64) -> io::Result<()> {
        self.message(e, received_ns)
    }

    /// A command received at `received_ns`.
    #[inline]
    pub fn command(&mut self, c: &Command, received_ns: u64) -> io::Result<()> {
        self.message(c, received_ns)
    }

    /// A truth received at `received_ns`.
    #[inline]
    pub fn truth(&mut self, t: &Truth, received_ns: u64) -> io::Result<()> {
        self.message(t, received_ns)
    }

    /// A control message received at `received_ns`.
    #[inline]
    pub fn control(&mut self, c: &Control, received_ns: u64) -> io::Result<()> {
        self.message(c, received_ns)
    }

    #[inline]
    fn message<T: Plain>(&mut self, m: &T, received_ns: u64) -> io::Result<()> {
        self.entry(T::KIND, received_ns, bytes_of(m))
    }

    /// One supervision event (a JSON line without its newline).
    pub fn supervisor(&mut self, json_line: &str, received_ns: u64) -> io::Result<()> {
        self.entry(EntryKind::Supervisor, received_ns, json_line.as_bytes())
    }

    /// Entries written so far in this segment.
    pub fn entries(&self) -> u64 {
        self.entries
    }

    /// Bytes written so far in this segment.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// The output.
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.out
    }

    /// Flushes what is buffered (whole entries), without ending the segment.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// Closes the segment (its `End` entry) and flushes; returns the output and the
    /// segment's entries and bytes, the `End` included.
    pub fn end(mut self, now_ns: u64) -> io::Result<(W, u64, u64)> {
        let n = self.entries;
        self.entry(EntryKind::End, now_ns, &n.to_le_bytes())?;
        self.out.flush()?;
        Ok((self.out, self.entries, self.bytes))
    }
}

/// Why a record could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be read.
    #[error("reading the record: {0}")]
    Io(#[from] io::Error),
    /// No segment header where one must be.
    #[error("byte {offset}: not a run record (no NMPCREC magic)")]
    BadMagic {
        /// Where.
        offset: u64,
    },
    /// A format this build does not read.
    #[error(
        "byte {offset}: record format version {found}, this build reads version {FORMAT_VERSION}"
    )]
    FormatVersion {
        /// Where.
        offset: u64,
        /// The version found.
        found: u32,
    },
    /// Messages of another ABI.
    #[error("byte {offset}: the record's messages are of ABI version {found}, this build's are version {expected}; replay it with the build that recorded it")]
    AbiVersion {
        /// Where.
        offset: u64,
        /// The version found.
        found: u32,
        /// This build's.
        expected: u32,
    },
    /// The file ends inside a header or an entry other than at the end of a segment cut short.
    #[error("byte {offset}: the record ends inside {what}")]
    Truncated {
        /// Where.
        offset: u64,
        /// Inside what.
        what: &'static str,
    },
    /// A checksum does not match: the bytes were changed.
    #[error("byte {offset}: {what}'s checksum does not match (stored {stored:#010x}, computed {computed:#010x}): the record is corrupted")]
    Checksum {
        /// Where.
        offset: u64,
        /// What it covered.
        what: &'static str,
        /// The stored CRC.
        stored: u32,
        /// The computed CRC.
        computed: u32,
    },
    /// An entry of an unknown kind or a wrong length whose checksum could not be read or
    /// matches (a changed byte of an entry's header whose checksum does not match is a
    /// [`RecordError::Checksum`]).
    #[error(
        "byte {offset}: entry kind {kind} with {len} payload bytes is not one this format has (the record is corrupted, or of a newer format)"
    )]
    BadEntry {
        /// Where.
        offset: u64,
        /// Its kind byte.
        kind: u8,
        /// Its length.
        len: u32,
    },
    /// Text that is not UTF-8.
    #[error("byte {offset}: {what} is not UTF-8")]
    NotText {
        /// Where.
        offset: u64,
        /// What.
        what: &'static str,
    },
}

/// One entry of a record.
///
/// The messages are held by value (a `Truth` is 616 bytes in ABI v4): a reader hands out one
/// entry at a time, and boxing them would allocate once per message read.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)]
pub enum Entry {
    /// A segment begins (a monitor instance).
    Segment(SegmentHeader),
    /// A measurement and when the monitor received it.
    Measurement(Measurement, u64),
    /// An estimate.
    Estimate(Estimate, u64),
    /// A command.
    Command(Command, u64),
    /// A truth.
    Truth(Truth, u64),
    /// A control message.
    Control(Control, u64),
    /// A supervision event's JSON line.
    Supervisor(String),
    /// The segment's end, with its entry count.
    End(u64),
    /// The segment ended without its `End`, after `entries` whole entries: its monitor was
    /// killed (its last entry may be torn). Another segment (the respawned monitor's) may
    /// follow.
    CutShort {
        /// Whole entries of the last segment.
        entries: u64,
    },
}

/// Reads a record entry by entry (streaming: memory stays small for any length).
pub struct RecordReader<R: Read> {
    input: R,
    /// Bytes read from `input` but not used yet (a segment's magic found where an entry was
    /// expected).
    pending: Vec<u8>,
    offset: u64,
    in_segment: bool,
    entries: u64,
    done: bool,
    buf: Vec<u8>,
    /// The last whole entry's bytes, reused for the next (no allocation per entry).
    entry: Vec<u8>,
}

impl<R: Read> RecordReader<R> {
    /// A reader of `input` (use a `BufReader` for a file).
    pub fn new(input: R) -> Self {
        Self {
            input,
            pending: Vec::new(),
            offset: 0,
            in_segment: false,
            entries: 0,
            done: false,
            buf: Vec::with_capacity(512),
            entry: Vec::with_capacity(512),
        }
    }

    /// Reads up to `n` bytes into `buf` (fewer only at the end of the input); returns how
    /// many. Does not move `offset`.
    fn fill(&mut self, n: usize) -> Result<usize, RecordError> {
        self.buf.clear();
        let from_pending = n.min(self.pending.len());
        self.buf.extend(self.pending.drain(..from_pending));
        let mut got = self.buf.len();
        self.buf.resize(n, 0);
        while got < n {
            match self.input.read(&mut self.buf[got..]) {
                Ok(0) => break,
                Ok(k) => got += k,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        self.buf.truncate(got);
        Ok(got)
    }

    /// Exactly `n` bytes into `buf`, or [`RecordError::Truncated`].
    fn take(&mut self, n: usize, what: &'static str) -> Result<(), RecordError> {
        let got = self.fill(n)?;
        if got < n {
            return Err(RecordError::Truncated {
                offset: self.offset + got as u64,
                what,
            });
        }
        self.offset += n as u64;
        Ok(())
    }

    fn u32_field(&mut self, all: &mut Vec<u8>) -> Result<u32, RecordError> {
        self.take(4, "a segment header")?;
        all.extend_from_slice(&self.buf);
        Ok(u32::from_le_bytes(
            self.buf[..4].try_into().expect("4 bytes"),
        ))
    }

    /// The segment header after its magic (at `start`).
    fn segment_header(&mut self, start: u64) -> Result<SegmentHeader, RecordError> {
        let mut all = MAGIC.to_vec();
        let version = self.u32_field(&mut all)?;
        if version != FORMAT_VERSION {
            return Err(RecordError::FormatVersion {
                offset: start + 8,
                found: version,
            });
        }
        let abi = self.u32_field(&mut all)?;
        let flags = self.u32_field(&mut all)?;
        self.take(8, "a segment header")?;
        all.extend_from_slice(&self.buf);
        let created_ns = u64::from_le_bytes(self.buf[..8].try_into().expect("8 bytes"));
        self.take(8, "a segment header")?;
        all.extend_from_slice(&self.buf);
        let duration_s = f64::from_bits(u64::from_le_bytes(
            self.buf[..8].try_into().expect("8 bytes"),
        ));
        let mut texts = Vec::with_capacity(4);
        for what in [
            "the run id",
            "the scenario source",
            "the scenario",
            "the fault plan",
        ] {
            let len = self.u32_field(&mut all)?;
            if len > MAX_PAYLOAD {
                return Err(RecordError::BadEntry {
                    offset: self.offset - 4,
                    kind: 0,
                    len,
                });
            }
            let at = self.offset;
            self.take(len as usize, "a segment header")?;
            all.extend_from_slice(&self.buf);
            let text = String::from_utf8(self.buf.clone())
                .map_err(|_| RecordError::NotText { offset: at, what })?;
            texts.push(text);
        }
        let computed = crc32(0, &all);
        self.take(4, "a segment header")?;
        let stored = u32::from_le_bytes(self.buf[..4].try_into().expect("4 bytes"));
        if stored != computed {
            return Err(RecordError::Checksum {
                offset: start,
                what: "the segment header",
                stored,
                computed,
            });
        }
        // Checked after the checksum: a corrupted version word reads as corruption.
        if abi != ABI_VERSION {
            return Err(RecordError::AbiVersion {
                offset: start + 12,
                found: abi,
                expected: ABI_VERSION,
            });
        }
        let mut t = texts.into_iter();
        Ok(SegmentHeader {
            abi_version: abi,
            flags,
            created_ns,
            duration_s,
            run_id: t.next().unwrap_or_default(),
            scenario_source: t.next().unwrap_or_default(),
            scenario_toml: t.next().unwrap_or_default(),
            faults_toml: t.next().unwrap_or_default(),
        })
    }

    /// The segment ended early at `self.offset`; the bytes in `buf` are not an entry. If a
    /// segment's magic is among them (a respawned monitor's segment after a torn entry), the
    /// record goes on from there; else, when they are the end of the input, it was cut
    /// there; anything else is corruption (`err`).
    fn cut_short(&mut self, err: RecordError) -> Result<Option<Entry>, RecordError> {
        if let Some(i) = self.buf.windows(MAGIC.len()).position(|w| w == MAGIC) {
            let mut rest = self.buf.split_off(i);
            rest.append(&mut self.pending);
            self.pending = rest;
            self.offset += i as u64;
            self.in_segment = false;
            return Ok(Some(Entry::CutShort {
                entries: self.entries,
            }));
        }
        Err(err)
    }

    /// The next entry, `None` at the end of the record.
    pub fn next_entry(&mut self) -> Result<Option<Entry>, RecordError> {
        if self.done {
            return Ok(None);
        }
        let start = self.offset;
        if !self.in_segment {
            let got = self.fill(MAGIC.len())?;
            if got == 0 && start > 0 {
                self.done = true;
                return Ok(None);
            }
            if got < MAGIC.len() || self.buf[..] != MAGIC {
                return Err(RecordError::BadMagic { offset: start });
            }
            self.offset += MAGIC.len() as u64;
            let h = self.segment_header(start)?;
            self.in_segment = true;
            self.entries = 0;
            return Ok(Some(Entry::Segment(h)));
        }
        let got = self.fill(16)?;
        if got == 0 {
            // The input ends at an entry boundary without the End: a killed monitor.
            self.done = true;
            return Ok(Some(Entry::CutShort {
                entries: self.entries,
            }));
        }
        if got < 16 {
            self.done = true;
            return Ok(Some(Entry::CutShort {
                entries: self.entries,
            }));
        }
        let head: [u8; 16] = self.buf[..16].try_into().expect("16 bytes");
        let len = u32::from_le_bytes(head[4..8].try_into().expect("4 bytes"));
        let received_ns = u64::from_le_bytes(head[8..16].try_into().expect("8 bytes"));
        let kind = EntryKind::from_u8(head[0]);
        let ok_len = match kind.and_then(EntryKind::fixed_len) {
            Some(n) => len as usize == n,
            None => kind.is_some() && len <= MAX_PAYLOAD,
        };
        if !ok_len || head[1..4] != [0, 0, 0] {
            // An entry's header with a kind or a length this format does not have: a changed
            // byte of the header (then the entry's checksum, where its length can be read,
            // does not match) or an entry of a newer format (then it does).
            let mut entry = head.to_vec();
            if len <= MAX_PAYLOAD {
                let got = self.fill(len as usize + 4)?;
                entry.extend_from_slice(&self.buf);
                if got == len as usize + 4 {
                    if let Some(err) = entry_checksum(&entry, start) {
                        self.buf = entry;
                        return self.cut_short(err);
                    }
                }
            }
            self.buf = entry;
            return self.cut_short(RecordError::BadEntry {
                offset: start,
                kind: head[0],
                len,
            });
        }
        let mut entry = std::mem::take(&mut self.entry);
        entry.clear();
        entry.extend_from_slice(&head);
        let got = self.fill(len as usize + 4)?;
        entry.extend_from_slice(&self.buf);
        if got < len as usize + 4 {
            // The input ends inside this entry: torn by a kill.
            self.buf = entry;
            return match self.cut_short(RecordError::Truncated {
                offset: start,
                what: "an entry",
            }) {
                Ok(e) => Ok(e),
                Err(_) => {
                    self.done = true;
                    Ok(Some(Entry::CutShort {
                        entries: self.entries,
                    }))
                }
            };
        }
        let body = 16 + len as usize;
        if let Some(err) = entry_checksum(&entry, start) {
            self.buf = entry;
            return self.cut_short(err);
        }
        self.offset += body as u64 + 4;
        self.entries += 1;
        let payload = &entry[16..body];
        let kind = kind.expect("checked above");
        let e = match kind {
            EntryKind::Measurement => Entry::Measurement(from_bytes(payload), received_ns),
            EntryKind::Estimate => Entry::Estimate(from_bytes(payload), received_ns),
            EntryKind::Command => Entry::Command(from_bytes(payload), received_ns),
            EntryKind::Truth => Entry::Truth(from_bytes(payload), received_ns),
            EntryKind::Control => Entry::Control(from_bytes(payload), received_ns),
            EntryKind::Supervisor => {
                Entry::Supervisor(String::from_utf8(payload.to_vec()).map_err(|_| {
                    RecordError::NotText {
                        offset: start + 16,
                        what: "a supervision event",
                    }
                })?)
            }
            EntryKind::End => {
                self.in_segment = false;
                Entry::End(u64::from_le_bytes(payload.try_into().expect("8 bytes")))
            }
        };
        self.entry = entry;
        Ok(Some(e))
    }
}

/// The checksum error of a whole entry read at `offset` (its 16-byte head, its payload and its
/// CRC), `None` when the stored CRC matches.
fn entry_checksum(entry: &[u8], offset: u64) -> Option<RecordError> {
    let body = entry.len().checked_sub(4)?;
    let stored = u32::from_le_bytes(entry[body..].try_into().expect("4 bytes"));
    let computed = crc32(0, &entry[..body]);
    (stored != computed).then_some(RecordError::Checksum {
        offset,
        what: "an entry",
        stored,
        computed,
    })
}

impl<R: Read> Iterator for RecordReader<R> {
    type Item = Result<Entry, RecordError>;
    fn next(&mut self) -> Option<Self::Item> {
        match self.next_entry() {
            Ok(Some(e)) => Some(Ok(e)),
            Ok(None) => None,
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abi::{ControlCommand, Header, JointVec, TimingMode};

    fn header(flags: u32) -> SegmentHeader {
        SegmentHeader {
            abi_version: ABI_VERSION,
            flags,
            created_ns: 42,
            duration_s: 0.5,
            run_id: "r1".into(),
            scenario_source: "builtin:paper".into(),
            scenario_toml: "name = \"x\"\n".into(),
            faults_toml: String::new(),
        }
    }

    fn sample() -> Vec<u8> {
        let mut w = RecordWriter::begin(Vec::new(), &header(0)).unwrap();
        let m = Measurement {
            header: Header::new(3, 300_000),
            y: JointVec::from([0.25, f64::NAN]),
            applied_seq: 2,
            ..Default::default()
        };
        w.measurement(&m, 7).unwrap();
        w.estimate(&Estimate::default(), 8).unwrap();
        w.command(&Command::default(), 9).unwrap();
        w.truth(&Truth::default(), 10).unwrap();
        w.control(&Control::start(0, TimingMode::Realtime, 1, 100_000, 5), 11)
            .unwrap();
        w.supervisor("{\"t_ns\":1}", 12).unwrap();
        assert_eq!(w.entries(), 6);
        w.end(13).unwrap().0
    }

    fn read_all(b: &[u8]) -> Result<Vec<Entry>, RecordError> {
        RecordReader::new(b).collect()
    }

    #[test]
    fn crc32_is_the_ieee_one() {
        assert_eq!(crc32(0, b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(crc32(0, b"1234"), b"56789"), 0xCBF4_3926);
    }

    #[test]
    fn a_record_reads_back_bit_for_bit() {
        let bytes = sample();
        let e = read_all(&bytes).unwrap();
        assert_eq!(e.len(), 8);
        assert_eq!(e[0], Entry::Segment(header(0)));
        let Entry::Measurement(m, 7) = &e[1] else {
            panic!("{:?}", e[1])
        };
        assert_eq!(m.header.seq, 3);
        assert_eq!(m.y[0].to_bits(), 0.25f64.to_bits());
        assert!(m.y[1].is_nan());
        assert!(matches!(e[5], Entry::Control(c, 11) if c.command == ControlCommand::Start as u32));
        assert_eq!(e[6], Entry::Supervisor("{\"t_ns\":1}".into()));
        assert_eq!(e[7], Entry::End(6));
    }

    #[test]
    fn a_respawned_monitor_appends_a_segment() {
        let mut bytes = sample();
        let w = RecordWriter::begin(bytes.clone(), &header(1)).unwrap();
        bytes = w.end(1).unwrap().0;
        let e = read_all(&bytes).unwrap();
        assert_eq!(e.len(), 10);
        assert_eq!(e[8], Entry::Segment(header(1)));
        assert_eq!(e[9], Entry::End(0));
    }

    #[test]
    fn a_killed_monitors_segment_is_cut_short_not_an_error() {
        let bytes = sample();
        // Cut inside the truth entry (the fourth entry).
        let cut = bytes.len() - 200;
        let e = read_all(&bytes[..cut]).unwrap();
        assert!(matches!(e.last(), Some(Entry::CutShort { .. })), "{e:?}");
    }

    #[test]
    fn a_segment_torn_by_a_kill_and_then_a_respawns_segment_both_read() {
        let bytes = sample();
        let mut torn = bytes[..bytes.len() - 200].to_vec();
        torn = RecordWriter::begin(torn, &header(1))
            .unwrap()
            .end(5)
            .unwrap()
            .0;
        let e = read_all(&torn).unwrap();
        let cut = e
            .iter()
            .position(|x| matches!(x, Entry::CutShort { .. }))
            .expect("cut short");
        assert_eq!(e[cut + 1], Entry::Segment(header(1)));
        assert_eq!(e.last(), Some(&Entry::End(0)));
    }

    #[test]
    fn a_segment_closed_by_end_entry_reads_like_one_the_writer_ended() {
        let mut w = RecordWriter::begin(Vec::new(), &header(FLAG_FLIGHT)).unwrap();
        w.truth(&Truth::default(), 1).unwrap();
        let mut bytes = std::mem::take(w.get_mut());
        bytes.extend_from_slice(&end_entry(1, 2));
        let e = read_all(&bytes).unwrap();
        assert_eq!(e.len(), 3);
        assert!(matches!(&e[0], Entry::Segment(h) if h.flags == FLAG_FLIGHT));
        assert_eq!(e[2], Entry::End(1));
    }

    #[test]
    fn a_changed_byte_is_refused_as_corruption() {
        let mut bytes = sample();
        let header_len = 8 + 28 + 4 * 4 + 2 + 13 + 11 + 4;
        // A byte of the measurement's y.
        bytes[header_len + 16 + 40] ^= 0x01;
        let err = read_all(&bytes).unwrap_err();
        assert!(
            matches!(
                err,
                RecordError::Checksum {
                    what: "an entry",
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("corrupted"), "{err}");
    }

    #[test]
    fn a_changed_byte_of_an_entry_header_is_refused_as_corruption_too() {
        let header_len = 8 + 28 + 4 * 4 + 2 + 13 + 11 + 4;
        // The measurement's kind byte (1 -> 65): its checksum does not match.
        let mut bytes = sample();
        bytes[header_len] ^= 0x40;
        let err = read_all(&bytes).unwrap_err();
        assert!(
            matches!(err, RecordError::Checksum { what: "an entry", offset, .. } if offset == header_len as u64),
            "{err}"
        );
        assert!(err.to_string().contains("corrupted"), "{err}");
        // Its length beyond what the file holds: no checksum to read, named as it is.
        let mut bytes = sample();
        bytes[header_len + 6] ^= 0x40;
        let err = read_all(&bytes).unwrap_err();
        assert!(
            matches!(err, RecordError::BadEntry { kind: 1, .. }),
            "{err}"
        );
        assert!(
            err.to_string().contains("corrupted, or of a newer format"),
            "{err}"
        );
        // A well-formed entry of a kind this format does not have (a newer one's): its
        // checksum matches, and it is named as an unknown entry.
        let mut bytes = sample();
        let mut entry = vec![99u8, 0, 0, 0];
        entry.extend_from_slice(&3u32.to_le_bytes());
        entry.extend_from_slice(&7u64.to_le_bytes());
        entry.extend_from_slice(b"new");
        let crc = crc32(0, &entry);
        entry.extend_from_slice(&crc.to_le_bytes());
        bytes.splice(header_len..header_len, entry);
        let err = read_all(&bytes).unwrap_err();
        assert!(
            matches!(
                err,
                RecordError::BadEntry {
                    kind: 99,
                    len: 3,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn an_older_abi_version_is_refused_naming_both() {
        // ABI v3 held 6 joints a vector: its messages are shorter, and never misread.
        let mut h = header(0);
        h.abi_version = ABI_VERSION - 1;
        let mut w = RecordWriter::begin(Vec::new(), &h).unwrap();
        w.measurement(&Measurement::default(), 5).unwrap();
        let bytes = w.end(1).unwrap().0;
        let err = read_all(&bytes).unwrap_err();
        assert!(
            matches!(err, RecordError::AbiVersion { found, expected, .. }
                if found == ABI_VERSION - 1 && expected == ABI_VERSION),
            "{err}"
        );
        let text = err.to_string();
        assert!(
            text.contains(&format!("ABI version {}", ABI_VERSION - 1))
                && text.contains(&format!("version {ABI_VERSION}")),
            "{text}"
        );
    }

    #[test]
    fn another_abi_version_and_another_file_are_refused() {
        let mut h = header(0);
        h.abi_version = ABI_VERSION + 1;
        let bytes = RecordWriter::begin(Vec::new(), &h)
            .unwrap()
            .end(0)
            .unwrap()
            .0;
        let err = read_all(&bytes).unwrap_err();
        assert!(
            matches!(err, RecordError::AbiVersion { found, .. } if found == ABI_VERSION + 1),
            "{err}"
        );
        assert!(err.to_string().contains("ABI version"), "{err}");
        let err = read_all(b"t,q1,q2\n0,0,0\n").unwrap_err();
        assert!(matches!(err, RecordError::BadMagic { offset: 0 }), "{err}");
        let err = read_all(b"").unwrap_err();
        assert!(matches!(err, RecordError::BadMagic { offset: 0 }), "{err}");
    }
}
