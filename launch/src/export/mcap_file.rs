//! A streaming MCAP writer (<https://mcap.dev/spec>, format version 0) whose chunks are
//! compressed on worker threads while the next chunk fills: the export's hot path.
//!
//! Why not the `mcap` crate's writer: it compresses each chunk on the thread that writes the
//! messages (a 1 MiB chunk is one zstd job, waited for at its end) and streams every message
//! through zstd in seven small writes, each taking its multithreaded context's lock; measured
//! on a 10 kHz record (`docs/export.md`), formatting and compressing then run one after the
//! other at 3 us per message. Here the messages are appended to a plain buffer, a full chunk
//! is compressed whole (zstd level 1, one call) by one of `workers` threads, and the chunks
//! are written in order as they come back: formatting and compression overlap, and the CPU
//! per message falls. The file is the same kind the crate writes (and its reader reads it
//! back in the tests below): the header, schemas and channels inside the chunks before
//! their first message, zstd chunks each followed by its message indexes, then the summary
//! (schemas, channels, statistics, chunk indexes, summary offsets) and the footer, with the
//! chunks', data section's and summary's CRC-32s.
//!
//! Memory: the open chunk, at most `workers + 1` in flight, and the summary's chunk indexes
//! (about 110 bytes per 1 MiB chunk, which an indexed MCAP keeps to its end), whatever the
//! run's length.

use std::collections::BTreeMap;
use std::io::{self, Write};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;

/// The file's first and last 8 bytes.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Record opcodes (the spec's).
mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// The compression chunks are written with.
const COMPRESSION: &str = "zstd";

/// How the file is written.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    /// A chunk is closed once its records reach this many bytes (uncompressed).
    pub chunk_size: usize,
    /// zstd's level (1: the fastest of the positive levels; a third of level 3's time for a
    /// few per cent more bytes on JSON this repetitive).
    pub level: i32,
    /// Compression threads (at least 1).
    pub workers: usize,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            chunk_size: 1 << 20,
            level: 1,
            workers: std::thread::available_parallelism().map_or(2, |n| n.get().min(4)),
        }
    }
}

/// What was written, for the caller's summary.
#[derive(Debug, Clone, Copy, Default)]
pub struct Written {
    /// Chunks.
    pub chunks: u32,
    /// Bytes, uncompressed, of the chunks' records.
    pub chunked_bytes: u64,
}

fn u16le(b: &mut Vec<u8>, v: u16) {
    b.extend_from_slice(&v.to_le_bytes());
}

fn u32le(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}

fn u64le(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}

fn string(b: &mut Vec<u8>, s: &str) {
    u32le(b, s.len() as u32);
    b.extend_from_slice(s.as_bytes());
}

/// A field whose length prefix is a u32 of the bytes `body` writes (the spec's maps and
/// arrays).
fn sized32(b: &mut Vec<u8>, body: impl FnOnce(&mut Vec<u8>)) {
    let at = b.len();
    u32le(b, 0);
    body(b);
    let n = (b.len() - at - 4) as u32;
    b[at..at + 4].copy_from_slice(&n.to_le_bytes());
}

/// A record: its opcode, its u64 length, the body `body` writes.
fn record(b: &mut Vec<u8>, op: u8, body: impl FnOnce(&mut Vec<u8>)) {
    b.push(op);
    let at = b.len();
    u64le(b, 0);
    body(b);
    let n = (b.len() - at - 8) as u64;
    b[at..at + 8].copy_from_slice(&n.to_le_bytes());
}

/// The chunk being filled.
#[derive(Default)]
struct Open {
    records: Vec<u8>,
    /// Per channel id: (log time, offset of the message in `records`).
    index: Vec<Vec<(u64, u64)>>,
    bounds: Option<(u64, u64)>,
}

/// A full chunk, to compress.
struct Job {
    seq: u64,
    records: Vec<u8>,
    /// A buffer to compress into (recycled).
    packed: Vec<u8>,
    /// The chunk's message index records, back to back, and each one's channel and offset
    /// in `index`.
    index: Vec<u8>,
    index_at: Vec<(u16, u64)>,
    bounds: (u64, u64),
}

/// A compressed chunk.
struct Done {
    job: Job,
    crc: u32,
}

/// The compression threads: jobs in, compressed chunks out (in any order).
struct Pool {
    jobs: Option<mpsc::Sender<Job>>,
    done: mpsc::Receiver<io::Result<Done>>,
    threads: Vec<JoinHandle<()>>,
}

impl Pool {
    fn new(workers: usize, level: i32) -> io::Result<Self> {
        let (jobs, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let (tx, done) = mpsc::channel();
        let mut threads = Vec::new();
        for i in 0..workers.max(1) {
            let (rx, tx) = (Arc::clone(&rx), tx.clone());
            let mut z = zstd::bulk::Compressor::new(level)?;
            let t = std::thread::Builder::new()
                .name(format!("mcap-zstd-{i}"))
                .spawn(move || loop {
                    let next = rx.lock().map(|r| r.recv());
                    let Ok(Ok(mut job)) = next else { return };
                    let crc = crc32fast::hash(&job.records);
                    job.packed.clear();
                    job.packed
                        .reserve(zstd::zstd_safe::compress_bound(job.records.len()));
                    let r = z
                        .compress_to_buffer(&job.records[..], &mut job.packed)
                        .map(|_| Done { job, crc });
                    if tx.send(r).is_err() {
                        return;
                    }
                })?;
            threads.push(t);
        }
        Ok(Self {
            jobs: Some(jobs),
            done,
            threads,
        })
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.jobs = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn stopped() -> io::Error {
    io::Error::other("an MCAP compression thread stopped")
}

/// The writer. `finish` completes the file; dropped unfinished, it leaves an incomplete one
/// (the export writes through `FILE.part`, removed then).
pub struct McapWriter<W: Write> {
    out: W,
    /// Bytes written to `out`.
    pos: u64,
    /// CRC-32 of the data section so far (from the magic on).
    crc: crc32fast::Hasher,
    opts: Options,
    open: Open,
    pool: Pool,
    sent: u64,
    written: u64,
    /// Compressed chunks back before the ones before them.
    early: BTreeMap<u64, Done>,
    /// Buffers to reuse.
    spare: Vec<Vec<u8>>,
    /// The summary's schema and channel records, its chunk index records.
    schemas: Vec<u8>,
    channels: Vec<u8>,
    chunk_indexes: Vec<u8>,
    n_schemas: u16,
    n_channels: u16,
    messages: BTreeMap<u16, u64>,
    bounds: Option<(u64, u64)>,
    chunks: u32,
    chunked_bytes: u64,
}

fn widen(b: Option<(u64, u64)>, t: u64) -> (u64, u64) {
    b.map_or((t, t), |(s, e)| (s.min(t), e.max(t)))
}

impl<W: Write> McapWriter<W> {
    /// Starts the file: the magic and the header record (`profile`, this library).
    pub fn new(out: W, profile: &str, opts: Options) -> io::Result<Self> {
        let mut w = Self {
            out,
            pos: 0,
            crc: crc32fast::Hasher::new(),
            opts,
            open: Open::default(),
            pool: Pool::new(opts.workers, opts.level)?,
            sent: 0,
            written: 0,
            early: BTreeMap::new(),
            spare: Vec::new(),
            schemas: Vec::new(),
            channels: Vec::new(),
            chunk_indexes: Vec::new(),
            n_schemas: 0,
            n_channels: 0,
            messages: BTreeMap::new(),
            bounds: None,
            chunks: 0,
            chunked_bytes: 0,
        };
        let mut b = MAGIC.to_vec();
        record(&mut b, op::HEADER, |b| {
            string(b, profile);
            string(b, concat!("launch/", env!("CARGO_PKG_VERSION")));
        });
        w.emit(&b)?;
        Ok(w)
    }

    /// Writes `bytes` to the file, in the data section's CRC.
    fn emit(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.out.write_all(bytes)?;
        self.crc.update(bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Declares a schema (its id, from 1).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        self.n_schemas += 1;
        let id = self.n_schemas;
        let mut b = Vec::new();
        record(&mut b, op::SCHEMA, |b| {
            u16le(b, id);
            string(b, name);
            string(b, encoding);
            u32le(b, data.len() as u32);
            b.extend_from_slice(data);
        });
        self.open.records.extend_from_slice(&b);
        self.schemas.extend_from_slice(&b);
        Ok(id)
    }

    /// Declares a channel (its id, from 0) of schema `schema_id`.
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> io::Result<u16> {
        let id = self.n_channels;
        self.n_channels += 1;
        let mut b = Vec::new();
        record(&mut b, op::CHANNEL, |b| {
            u16le(b, id);
            u16le(b, schema_id);
            string(b, topic);
            string(b, encoding);
            sized32(b, |b| {
                for (k, v) in metadata {
                    string(b, k);
                    string(b, v);
                }
            });
        });
        self.open.records.extend_from_slice(&b);
        self.channels.extend_from_slice(&b);
        Ok(id)
    }

    /// Appends a message on channel `channel` (an id [`Self::add_channel`] gave); closes the
    /// chunk when it is full.
    pub fn message(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> io::Result<()> {
        let o = &mut self.open;
        let at = o.records.len() as u64;
        let i = usize::from(channel);
        if o.index.len() <= i {
            o.index.resize_with(i + 1, Vec::new);
        }
        o.index[i].push((log_time, at));
        o.bounds = Some(widen(o.bounds, log_time));
        let b = &mut o.records;
        b.push(op::MESSAGE);
        u64le(b, (2 + 4 + 8 + 8 + data.len()) as u64);
        u16le(b, channel);
        u32le(b, sequence);
        u64le(b, log_time);
        u64le(b, publish_time);
        b.extend_from_slice(data);
        *self.messages.entry(channel).or_default() += 1;
        if o.records.len() >= self.opts.chunk_size {
            self.close_chunk()?;
        }
        Ok(())
    }

    /// An empty buffer, reused when one came back.
    fn spare(&mut self) -> Vec<u8> {
        let mut b = self.spare.pop().unwrap_or_default();
        b.clear();
        b
    }

    /// Hands the open chunk (if it holds anything) to the compression threads, then writes
    /// what came back; waits while more than `workers + 1` chunks are in flight.
    fn close_chunk(&mut self) -> io::Result<()> {
        if self.open.records.is_empty() {
            return Ok(());
        }
        // A chunk of schemas and channels alone (no message) has no time span: (0, 0).
        let bounds = self.open.bounds.take().unwrap_or((0, 0));
        let (mut index, packed) = (self.spare(), self.spare());
        let mut index_at = Vec::new();
        for (ch, entries) in self.open.index.iter_mut().enumerate() {
            if entries.is_empty() {
                continue;
            }
            index_at.push((ch as u16, index.len() as u64));
            record(&mut index, op::MESSAGE_INDEX, |b| {
                u16le(b, ch as u16);
                sized32(b, |b| {
                    for &(t, off) in entries.iter() {
                        u64le(b, t);
                        u64le(b, off);
                    }
                });
            });
            entries.clear();
        }
        let fresh = self.spare();
        let records = std::mem::replace(&mut self.open.records, fresh);
        let job = Job {
            seq: self.sent,
            records,
            packed,
            index,
            index_at,
            bounds,
        };
        self.pool
            .jobs
            .as_ref()
            .ok_or_else(stopped)?
            .send(job)
            .map_err(|_| stopped())?;
        self.sent += 1;
        while self.sent - self.written > self.opts.workers as u64 + 1 {
            self.receive(true)?;
        }
        while self.receive(false)? {}
        Ok(())
    }

    /// Takes one compressed chunk (waiting for it when `wait`) and writes every chunk now
    /// next in order; false when none was ready.
    fn receive(&mut self, wait: bool) -> io::Result<bool> {
        let r = if wait {
            self.pool.done.recv().map_err(|_| stopped())?
        } else {
            match self.pool.done.try_recv() {
                Ok(r) => r,
                Err(mpsc::TryRecvError::Empty) => return Ok(false),
                Err(mpsc::TryRecvError::Disconnected) => return Err(stopped()),
            }
        };
        let d = r?;
        self.early.insert(d.job.seq, d);
        while let Some(d) = self.early.remove(&self.written) {
            self.write_chunk(d)?;
            self.written += 1;
        }
        Ok(true)
    }

    /// The chunk record, its message indexes; its chunk index for the summary.
    fn write_chunk(&mut self, d: Done) -> io::Result<()> {
        let Done { job, crc } = d;
        let start = self.pos;
        let mut head = self.spare();
        let chunk_len = 8 + 8 + 8 + 4 + 4 + COMPRESSION.len() + 8 + job.packed.len();
        head.push(op::CHUNK);
        u64le(&mut head, chunk_len as u64);
        u64le(&mut head, job.bounds.0);
        u64le(&mut head, job.bounds.1);
        u64le(&mut head, job.records.len() as u64);
        u32le(&mut head, crc);
        string(&mut head, COMPRESSION);
        u64le(&mut head, job.packed.len() as u64);
        self.emit(&head)?;
        self.emit(&job.packed)?;
        let index_start = self.pos;
        self.emit(&job.index)?;
        if !job.index_at.is_empty() {
            // (A chunk of schemas and channels alone has no messages, so no time span.)
            self.bounds = Some(widen(self.bounds, job.bounds.0));
            self.bounds = Some(widen(self.bounds, job.bounds.1));
        }
        record(&mut self.chunk_indexes, op::CHUNK_INDEX, |b| {
            u64le(b, job.bounds.0);
            u64le(b, job.bounds.1);
            u64le(b, start);
            u64le(b, 1 + 8 + chunk_len as u64);
            sized32(b, |b| {
                for &(ch, off) in &job.index_at {
                    u16le(b, ch);
                    u64le(b, index_start + off);
                }
            });
            u64le(b, job.index.len() as u64);
            string(b, COMPRESSION);
            u64le(b, job.packed.len() as u64);
            u64le(b, job.records.len() as u64);
        });
        self.chunks += 1;
        self.chunked_bytes += job.records.len() as u64;
        self.spare
            .extend([job.records, job.packed, job.index, head]);
        Ok(())
    }

    /// Closes the last chunk, waits for every chunk, writes the summary and the footer; the
    /// inner writer (not flushed) and what was written.
    pub fn finish(mut self) -> io::Result<(W, Written)> {
        self.close_chunk()?;
        while self.written < self.sent {
            self.receive(true)?;
        }
        let mut b = Vec::new();
        let data_crc = self.crc.clone().finalize();
        record(&mut b, op::DATA_END, |b| u32le(b, data_crc));
        self.emit(&b)?;
        let summary = self.summary();
        self.out.write_all(&summary)?;
        self.pos += summary.len() as u64;
        let written = Written {
            chunks: self.chunks,
            chunked_bytes: self.chunked_bytes,
        };
        Ok((self.into_inner(), written))
    }

    fn into_inner(self) -> W {
        let Self { out, pool, .. } = self;
        drop(pool);
        out
    }

    /// The summary section, its offsets, the footer and the closing magic, starting at
    /// `self.pos`.
    fn summary(&self) -> Vec<u8> {
        let start = self.pos;
        let mut b = Vec::new();
        let mut groups = Vec::new();
        let mut group = |b: &mut Vec<u8>, op: u8, bytes: &[u8]| {
            if !bytes.is_empty() {
                groups.push((op, start + b.len() as u64, bytes.len() as u64));
                b.extend_from_slice(bytes);
            }
        };
        group(&mut b, op::SCHEMA, &self.schemas);
        group(&mut b, op::CHANNEL, &self.channels);
        let mut stats = Vec::new();
        record(&mut stats, op::STATISTICS, |s| {
            let (t0, t1) = self.bounds.unwrap_or((0, 0));
            u64le(s, self.messages.values().sum());
            u16le(s, self.n_schemas);
            u32le(s, u32::from(self.n_channels));
            u32le(s, 0); // attachments
            u32le(s, 0); // metadata
            u32le(s, self.chunks);
            u64le(s, t0);
            u64le(s, t1);
            sized32(s, |s| {
                for (&ch, &n) in &self.messages {
                    u16le(s, ch);
                    u64le(s, n);
                }
            });
        });
        group(&mut b, op::STATISTICS, &stats);
        group(&mut b, op::CHUNK_INDEX, &self.chunk_indexes);
        let offsets_start = start + b.len() as u64;
        for (op, at, len) in groups {
            record(&mut b, op::SUMMARY_OFFSET, |b| {
                b.push(op);
                u64le(b, at);
                u64le(b, len);
            });
        }
        // The footer's CRC covers the summary up to and with its own offset fields.
        b.push(op::FOOTER);
        u64le(&mut b, 8 + 8 + 4);
        u64le(&mut b, start);
        u64le(&mut b, offsets_start);
        let crc = crc32fast::hash(&b);
        u32le(&mut b, crc);
        b.extend_from_slice(MAGIC);
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file of `n` messages over two channels, small chunks so that there are many, two
    /// workers so that they come back out of order.
    fn file(n: u64, opts: Options) -> (Vec<u8>, Written) {
        let mut w = McapWriter::new(Vec::new(), "", opts).unwrap();
        let meta = BTreeMap::from([("run_id".to_string(), "r1".to_string())]);
        let s = w
            .add_schema("t.a", "jsonschema", b"{\"type\":\"object\"}")
            .unwrap();
        let a = w.add_channel(s, "/a", "json", &meta).unwrap();
        let mut b = None;
        for k in 0..n {
            if k == 5 {
                let s = w.add_schema("t.b", "jsonschema", b"{}").unwrap();
                b = Some(w.add_channel(s, "/b", "json", &meta).unwrap());
            }
            let msg = format!("{{\"k\":{k},\"x\":{}}}", k as f64 * 0.1);
            let ch = if k % 3 == 0 { b.unwrap_or(a) } else { a };
            w.message(ch, k as u32, 1000 + k, 2000 + k, msg.as_bytes())
                .unwrap();
        }
        w.finish().unwrap()
    }

    fn small() -> Options {
        Options {
            chunk_size: 4096,
            level: 1,
            workers: 2,
        }
    }

    #[test]
    fn the_mcap_crates_reader_reads_every_message_in_order_with_crcs_checked() {
        let (bytes, written) = file(3000, small());
        assert!(written.chunks > 20, "{}", written.chunks);
        let mut k = 0;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            assert_eq!(v["k"], k);
            assert_eq!(
                (m.log_time, m.publish_time, m.sequence),
                (1000 + k, 2000 + k, k as u32)
            );
            let topic = if k % 3 == 0 && k >= 5 { "/b" } else { "/a" };
            assert_eq!(m.channel.topic, topic, "{k}");
            assert_eq!(m.channel.message_encoding, "json");
            assert_eq!(m.channel.metadata["run_id"], "r1");
            assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "jsonschema");
            k += 1;
        }
        assert_eq!(k, 3000);
    }

    #[test]
    fn every_crc_checks_out() {
        use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let (bytes, _) = file(500, small());
        let opts = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_check_finishes_after_end_magic(true);
        let mut r = LinearReader::new_with_options(opts);
        let (mut at, mut messages, mut footer) = (0, 0, false);
        while let Some(e) = r.next_event() {
            match e.unwrap() {
                LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(bytes.len() - at);
                    r.insert(n).copy_from_slice(&bytes[at..at + n]);
                    r.notify_read(n);
                    at += n;
                }
                LinearReadEvent::Record { opcode, .. } => {
                    messages += u32::from(opcode == op::MESSAGE);
                    footer |= opcode == op::FOOTER;
                }
            }
        }
        assert_eq!((messages, footer), (500, true));
    }

    #[test]
    fn the_summary_indexes_every_chunk_and_message() {
        let (bytes, written) = file(3000, small());
        let s = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        let stats = s.stats.as_ref().unwrap();
        assert_eq!(stats.message_count, 3000);
        assert_eq!(stats.chunk_count, written.chunks);
        assert_eq!(
            (stats.message_start_time, stats.message_end_time),
            (1000, 3999)
        );
        assert_eq!(
            stats.channel_message_counts,
            BTreeMap::from([(0, 3000 - 998), (1, 998)])
        );
        assert_eq!((s.schemas.len(), s.channels.len()), (2, 2));
        assert_eq!(s.chunk_indexes.len() as u32, written.chunks);
        let mut seen = 0;
        for ci in &s.chunk_indexes {
            assert_eq!(ci.compression, "zstd");
            let idx = s.read_message_indexes(&bytes, ci).unwrap();
            for (ch, entries) in idx {
                for e in entries {
                    let m = s.seek_message(&bytes, ci, &e).unwrap();
                    assert_eq!((m.channel.id, m.log_time), (ch.id, e.log_time));
                    assert!(
                        e.log_time >= ci.message_start_time && e.log_time <= ci.message_end_time
                    );
                    seen += 1;
                }
            }
        }
        assert_eq!(seen, 3000);
    }

    #[test]
    fn the_file_does_not_depend_on_the_number_of_workers() {
        let one = file(
            2000,
            Options {
                workers: 1,
                ..small()
            },
        )
        .0;
        let four = file(
            2000,
            Options {
                workers: 4,
                ..small()
            },
        )
        .0;
        assert!(one == four, "the files differ");
    }

    #[test]
    fn a_file_without_messages_is_whole() {
        let w = McapWriter::new(Vec::new(), "", small()).unwrap();
        let (bytes, written) = w.finish().unwrap();
        assert_eq!(written.chunks, 0);
        let s = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(s.stats.unwrap().message_count, 0);
        assert_eq!(mcap::MessageStream::new(&bytes).unwrap().count(), 0);
    }
}
