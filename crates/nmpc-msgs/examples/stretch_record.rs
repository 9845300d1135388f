//! A long record for measuring `launch export` without hours of real time:
//! `stretch_record IN OUT N` writes IN's segment N times over as one segment of N times its
//! ticks, each copy's seqs, sample times and clock readings shifted past the one before
//! (warm-up rounds and control messages only in the first). The messages are a real run's;
//! only their ticks and times are moved. A measurement fixture, not a run: `docs/export.md`.
//!
//! `cargo run --release -p nmpc-msgs --features tools --example stretch_record -- IN OUT N`

use std::fs::File;
use std::io::{BufReader, BufWriter};

use nmpc_msgs::record::{Entry, RecordReader, RecordWriter};
use nmpc_msgs::{Header, NO_SEQ};

fn shift(h: &mut Header, ticks: u64, sample_ns: u64, clock_ns: u64) {
    if h.is_run_tick() {
        h.seq += ticks;
        h.sample_time_ns += sample_ns;
    }
    h.publish_time_ns += clock_ns;
}

fn at(v: &mut u64, clock_ns: u64) {
    if *v != 0 {
        *v += clock_ns;
    }
}

fn seq(v: &mut u64, ticks: u64) {
    if *v != NO_SEQ {
        *v += ticks;
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, input, output, n] = &args[..] else {
        return Err("usage: stretch_record IN OUT N".into());
    };
    let n: u64 = n.parse()?;
    let open =
        || -> std::io::Result<_> { Ok(RecordReader::new(BufReader::new(File::open(input)?))) };
    let Some(Entry::Segment(mut header)) = open()?.next().transpose()? else {
        return Err("no segment".into());
    };
    // The span of one copy: its ticks, its sample time, its clock readings.
    let (mut ticks, mut first_ns, mut last_ns) = (0u64, u64::MAX, 0u64);
    for e in open()? {
        if let Entry::Truth(t, r) = e? {
            ticks = ticks.max(t.header.seq + 1);
            first_ns = first_ns.min(t.wake_ns);
            last_ns = last_ns.max(r);
        }
    }
    let sample_ns = (header.duration_s * 1e9).round() as u64;
    let clock_ns = last_ns - first_ns + 1_000_000;
    header.duration_s *= n as f64;
    let mut w = RecordWriter::begin(
        BufWriter::with_capacity(1 << 20, File::create(output)?),
        &header,
    )?;
    for rep in 0..n {
        let (k, s, c) = (rep * ticks, rep * sample_ns, rep * clock_ns);
        for e in open()? {
            match e? {
                Entry::Measurement(mut m, r) if rep == 0 || m.header.is_run_tick() => {
                    shift(&mut m.header, k, s, c);
                    seq(&mut m.applied_seq, k);
                    w.measurement(&m, r + c)?;
                }
                Entry::Estimate(mut m, r) if rep == 0 || m.header.is_run_tick() => {
                    shift(&mut m.header, k, s, c);
                    at(&mut m.measurement_received_ns, c);
                    at(&mut m.measurement_published_ns, c);
                    seq(&mut m.applied_seq, k);
                    w.estimate(&m, r + c)?;
                }
                Entry::Command(mut m, r) if rep == 0 || m.header.is_run_tick() => {
                    shift(&mut m.header, k, s, c);
                    at(&mut m.estimate_received_ns, c);
                    w.command(&m, r + c)?;
                }
                Entry::Truth(mut m, r) if rep == 0 || m.header.is_run_tick() => {
                    shift(&mut m.header, k, s, c);
                    seq(&mut m.applied_seq, k);
                    for v in [
                        &mut m.wake_ns,
                        &mut m.measurement_published_ns,
                        &mut m.command_received_ns,
                    ] {
                        at(v, c);
                    }
                    w.truth(&m, r + c)?;
                }
                Entry::Control(m, r) if rep == 0 => w.control(&m, r)?,
                Entry::Supervisor(l) if rep == 0 => w.supervisor(&l, 0)?,
                _ => {}
            }
        }
    }
    let (_, entries, bytes) = w.end(last_ns + n * clock_ns)?;
    println!(
        "{output}: {entries} entries, {bytes} bytes, {} ticks",
        n * ticks
    );
    Ok(())
}
