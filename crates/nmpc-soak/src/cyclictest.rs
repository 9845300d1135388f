//! `cyclictest` (rt-tests): the machine's timer wake-up latency, the floor under the loop's
//! own wake lateness. Its command line, running it, and a parser of its `-h` histogram
//! output into percentiles.
//!
//! With `-q -h US` cyclictest prints, after the run, one line per 1 us bucket (`%06d`
//! bucket, then one `%06lu` count per thread, tab-separated, plus a summary column with
//! `-H` and several threads), then a footer:
//!
//! ```text
//! # /dev/cpu_dma_latency set to 0us
//! # Histogram
//! 000000 000000
//! 000001 000012
//! ...
//! 000399 000000
//! # Total: 000049981
//! # Min Latencies: 00001
//! # Avg Latencies: 00002
//! # Max Latencies: 00012
//! # Histogram Overflows: 00000
//! # Histogram Overflow at cycle number:
//! # Thread 0:
//! ```
//!
//! `# Total:` (bucketed samples, overflows excluded) is missing from some versions; `# Max
//! Latencies:`, `# Histogram Overflows:` and `# Total:` carry an extra summary column with
//! `-H` and several threads, `# Min` and `# Avg` never do, so the thread count is taken from
//! `# Min Latencies:`.
//!
//! Percentiles are over all samples (bucketed + overflows). A percentile that falls among the
//! overflows is only known to be at least the histogram's range: it is reported as the range
//! (a lower bound) and listed in [`LatencyPercentiles::beyond_histogram`]; the exact max is
//! `# Max Latencies:`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use serde::{Deserialize, Serialize};

/// Why cyclictest could not be run or its output parsed.
#[derive(Debug, thiserror::Error)]
pub enum CyclictestError {
    /// cyclictest could not be started.
    #[error("cannot run {}: {source}", program.display())]
    Spawn {
        /// The program.
        program: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// cyclictest exited with a failure.
    #[error("{} failed ({status}): {stderr}", program.display())]
    Failed {
        /// The program.
        program: PathBuf,
        /// The exit status, as text.
        status: String,
        /// Its standard error (trimmed).
        stderr: String,
    },
    /// The output has no histogram bucket lines (was `-h` given?).
    #[error("no histogram in the cyclictest output (run it with -h)")]
    NoHistogram,
    /// A line could not be parsed.
    #[error("cyclictest output line {line}: {what}: {text:?}")]
    Parse {
        /// 1-based line number.
        line: usize,
        /// The line.
        text: String,
        /// What was wrong.
        what: String,
    },
    /// A thread's `# Total:` disagrees with the sum of its buckets.
    #[error("cyclictest thread {thread}: # Total {total} but the buckets sum to {sum}")]
    Inconsistent {
        /// The thread.
        thread: usize,
        /// The printed total.
        total: u64,
        /// The buckets' sum.
        sum: u64,
    },
}

/// cyclictest's configuration; [`CyclictestConfig::args`] gives its command line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CyclictestConfig {
    /// Run length (`-D`, whole seconds, rounded up, at least 1).
    pub duration: Duration,
    /// SCHED_FIFO priority (`-p`; default 90); `None` runs under normal scheduling.
    pub priority: Option<u8>,
    /// Wake-up interval, us (`-i`; default 100, the loop's 10 kHz).
    pub interval_us: u32,
    /// Measuring threads (`-t`; default 1).
    pub threads: usize,
    /// CPU to pin to (`-a`; default Some(1), the loop's CPU).
    pub affinity: Option<usize>,
    /// Histogram range, us (`-h`; default 400).
    pub histogram_us: u32,
    /// Lock memory (`-m`; default true).
    pub mlock: bool,
}

impl Default for CyclictestConfig {
    fn default() -> Self {
        Self {
            duration: Duration::from_secs(5),
            priority: Some(90),
            interval_us: 100,
            threads: 1,
            affinity: Some(1),
            histogram_us: 400,
            mlock: true,
        }
    }
}

impl CyclictestConfig {
    /// The defaults (`-m -q -p 90 -i 100 -t 1 -a 1 -h 400`) for `duration`.
    pub fn for_duration(duration: Duration) -> Self {
        Self {
            duration,
            ..Self::default()
        }
    }

    /// The arguments, e.g. `-m -q -p 90 -i 100 -t 1 -a 1 -h 400 -D 5s`.
    pub fn args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if self.mlock {
            a.push("-m".to_owned());
        }
        a.push("-q".to_owned());
        if let Some(p) = self.priority {
            a.extend(["-p".to_owned(), p.to_string()]);
        }
        a.extend(["-i".to_owned(), self.interval_us.to_string()]);
        a.extend(["-t".to_owned(), self.threads.max(1).to_string()]);
        if let Some(cpu) = self.affinity {
            a.extend(["-a".to_owned(), cpu.to_string()]);
        }
        a.extend(["-h".to_owned(), self.histogram_us.to_string()]);
        let d = self.duration;
        let secs = (d.as_secs() + u64::from(d.subsec_nanos() > 0)).max(1);
        a.extend(["-D".to_owned(), format!("{secs}s")]);
        a
    }

    /// The command running `program` with [`CyclictestConfig::args`], stdin closed, output
    /// captured.
    pub fn command(&self, program: &Path) -> Command {
        let mut c = Command::new(program);
        c.args(self.args())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        c
    }
}

/// `cyclictest` on `$PATH`, if installed.
pub fn find_cyclictest() -> Option<PathBuf> {
    crate::find_on_path("cyclictest")
}

/// Percentiles of a latency distribution, us.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyPercentiles {
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// 99.99th percentile.
    pub p9999_us: f64,
    /// Maximum.
    pub max_us: f64,
    /// Percentile levels (of 50, 99, 99.9, 99.99) that fell among the histogram's
    /// overflows: their value is the histogram's range, a lower bound.
    pub beyond_histogram: Vec<f64>,
}

impl LatencyPercentiles {
    /// (percentile, us) pairs: 50, 99, 99.9, 99.99, 100 (max), as
    /// `nmpc_plot::LatencySeries::percentiles` takes them.
    pub fn as_list(&self) -> Vec<(f64, f64)> {
        vec![
            (50.0, self.p50_us),
            (99.0, self.p99_us),
            (99.9, self.p999_us),
            (99.99, self.p9999_us),
            (100.0, self.max_us),
        ]
    }
}

/// One thread's (or all threads') distribution.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ThreadLatency {
    /// The thread (`None` for the combination of all threads).
    pub thread: Option<usize>,
    /// Count per 1 us bucket, from 0 us to the histogram's range.
    pub buckets: Vec<u64>,
    /// Samples: bucketed + overflows.
    pub samples: u64,
    /// Samples at or beyond the histogram's range.
    pub overflows: u64,
    /// `# Min Latencies`, us.
    pub min_us: u64,
    /// `# Avg Latencies` (an integer in cyclictest's output; sample-weighted for the
    /// combination), us.
    pub avg_us: f64,
    /// `# Max Latencies`, us (the highest non-empty bucket when absent).
    pub max_us: u64,
    /// The percentiles.
    pub percentiles: LatencyPercentiles,
}

/// A parsed cyclictest histogram.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CyclictestResult {
    /// The histogram's range, us (overflows are at or beyond it).
    pub histogram_us: u32,
    /// Per thread.
    pub threads: Vec<ThreadLatency>,
    /// All threads together.
    pub combined: ThreadLatency,
}

/// The value at percentile `pct` (0..=100) of `buckets` (1 us each) with `overflows` more
/// samples at or beyond `range_us` and maximum `max_us`: the smallest bucket whose cumulative
/// count reaches `ceil(pct / 100 * samples)`; `(range_us, true)` when that rank is among the
/// overflows; `max_us` for 100.
pub fn percentile_us(
    buckets: &[u64],
    overflows: u64,
    range_us: u32,
    max_us: u64,
    pct: f64,
) -> (f64, bool) {
    let bucketed: u64 = buckets.iter().sum();
    let samples = bucketed + overflows;
    if samples == 0 {
        return (0.0, false);
    }
    if pct >= 100.0 {
        return (max_us as f64, false);
    }
    let rank = ((pct.max(0.0) / 100.0 * samples as f64).ceil() as u64).max(1);
    if rank > bucketed {
        return (f64::from(range_us), true);
    }
    let mut cum = 0u64;
    for (i, &c) in buckets.iter().enumerate() {
        cum += c;
        if cum >= rank {
            return (i as f64, false);
        }
    }
    (f64::from(range_us), true)
}

fn percentiles(buckets: &[u64], overflows: u64, range_us: u32, max_us: u64) -> LatencyPercentiles {
    let mut beyond = Vec::new();
    let mut at = |p: f64| {
        let (v, over) = percentile_us(buckets, overflows, range_us, max_us, p);
        if over {
            beyond.push(p);
        }
        v
    };
    let p50 = at(50.0);
    let p99 = at(99.0);
    let p999 = at(99.9);
    let p9999 = at(99.99);
    LatencyPercentiles {
        p50_us: p50,
        p99_us: p99,
        p999_us: p999,
        p9999_us: p9999,
        max_us: if buckets.iter().sum::<u64>() + overflows == 0 {
            0.0
        } else {
            max_us as f64
        },
        beyond_histogram: beyond,
    }
}

/// Parses the output of `cyclictest -q -h US` (or `-H US`). `histogram_us` is the `-h`
/// value when known; otherwise the range is the highest bucket printed + 1 (exact when
/// cyclictest prints every bucket, as rt-tests 2.x does).
pub fn parse_histogram_output(
    text: &str,
    histogram_us: Option<u32>,
) -> Result<CyclictestResult, CyclictestError> {
    let p = Lines::parse(text)?;
    if p.rows.is_empty() {
        return Err(CyclictestError::NoHistogram);
    }
    let columns = p.rows.iter().map(|(_, c)| c.len()).min().unwrap_or(0);
    let nthreads = p
        .min
        .as_ref()
        .map(Vec::len)
        .filter(|&n| n > 0)
        .or((p.thread_lines > 0).then_some(p.thread_lines))
        .unwrap_or(columns)
        .min(columns)
        .max(1);
    let highest = p.rows.iter().map(|(b, _)| *b).max().unwrap_or(0);
    let range_us = histogram_us
        .unwrap_or(highest as u32 + 1)
        .max(highest as u32 + 1);
    let threads = (0..nthreads)
        .map(|j| p.thread(j, range_us))
        .collect::<Result<Vec<_>, _>>()?;
    let combined = combined(&threads, range_us);
    Ok(CyclictestResult {
        histogram_us: range_us,
        threads,
        combined,
    })
}

/// What the lines of cyclictest's `-h` output say: the bucket rows and the summary lines.
#[derive(Default)]
struct Lines {
    rows: Vec<(usize, Vec<u64>)>,
    total: Option<Vec<u64>>,
    min: Option<Vec<u64>>,
    avg: Option<Vec<f64>>,
    max: Option<Vec<u64>>,
    overflows: Option<Vec<u64>>,
    thread_lines: usize,
}

impl Lines {
    fn parse(text: &str) -> Result<Self, CyclictestError> {
        let mut p = Lines::default();
        for (n, line) in text.lines().enumerate() {
            let n = n + 1;
            let err = |what: &str| CyclictestError::Parse {
                line: n,
                text: line.chars().take(120).collect(),
                what: what.to_owned(),
            };
            let ints = |rest: &str| -> Result<Vec<u64>, CyclictestError> {
                rest.split_whitespace()
                    .map(|v| v.parse::<u64>().map_err(|_| err("not an integer")))
                    .collect()
            };
            let t = line.trim();
            if let Some(rest) = t.strip_prefix("# Total:") {
                p.total = Some(ints(rest)?);
            } else if let Some(rest) = t.strip_prefix("# Min Latencies:") {
                p.min = Some(ints(rest)?);
            } else if let Some(rest) = t.strip_prefix("# Avg Latencies:") {
                p.avg = Some(
                    rest.split_whitespace()
                        .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
                        .collect(),
                );
            } else if let Some(rest) = t.strip_prefix("# Max Latencies:") {
                p.max = Some(ints(rest)?);
            } else if let Some(rest) = t.strip_prefix("# Histogram Overflows:") {
                p.overflows = Some(ints(rest)?);
            } else if t.starts_with("# Thread ") {
                p.thread_lines += 1;
            } else if t.starts_with(|c: char| c.is_ascii_digit()) {
                let mut fields = t.split_whitespace();
                let bucket = fields
                    .next()
                    .and_then(|b| b.parse::<usize>().ok())
                    .ok_or_else(|| err("bad bucket number"))?;
                let counts = fields
                    .map(|v| v.parse::<u64>().map_err(|_| err("bad bucket count")))
                    .collect::<Result<Vec<u64>, _>>()?;
                if counts.is_empty() {
                    return Err(err("bucket line without counts"));
                }
                p.rows.push((bucket, counts));
            }
            // Anything else (comments, `T: 0 (...)` status lines, blank lines) is ignored.
        }
        Ok(p)
    }

    /// Thread `j`'s latencies, its buckets `0..range_us`.
    fn thread(&self, j: usize, range_us: u32) -> Result<ThreadLatency, CyclictestError> {
        let mut buckets = vec![0u64; range_us as usize];
        for (b, counts) in &self.rows {
            buckets[*b] += counts[j];
        }
        let sum: u64 = buckets.iter().sum();
        if let Some(&t) = self.total.as_ref().and_then(|t| t.get(j)) {
            if t != sum {
                return Err(CyclictestError::Inconsistent {
                    thread: j,
                    total: t,
                    sum,
                });
            }
        }
        let highest_nonempty = buckets.iter().rposition(|&c| c > 0).unwrap_or(0) as u64;
        let of = self
            .overflows
            .as_ref()
            .and_then(|o| o.get(j))
            .copied()
            .unwrap_or(0);
        let mx = self
            .max
            .as_ref()
            .and_then(|m| m.get(j))
            .copied()
            .unwrap_or(if of > 0 {
                u64::from(range_us)
            } else {
                highest_nonempty
            });
        let lowest_nonempty = buckets.iter().position(|&c| c > 0).unwrap_or(0) as u64;
        Ok(ThreadLatency {
            thread: Some(j),
            percentiles: percentiles(&buckets, of, range_us, mx),
            samples: sum + of,
            overflows: of,
            min_us: self
                .min
                .as_ref()
                .and_then(|m| m.get(j))
                .copied()
                .unwrap_or(lowest_nonempty),
            avg_us: self
                .avg
                .as_ref()
                .and_then(|a| a.get(j))
                .copied()
                .unwrap_or(f64::NAN),
            max_us: mx,
            buckets,
        })
    }
}

/// The threads' latencies as one: buckets and samples summed, the average weighted.
fn combined(threads: &[ThreadLatency], range_us: u32) -> ThreadLatency {
    let mut buckets = vec![0u64; range_us as usize];
    for t in threads {
        for (b, c) in buckets.iter_mut().zip(&t.buckets) {
            *b += c;
        }
    }
    let samples: u64 = threads.iter().map(|t| t.samples).sum();
    let of: u64 = threads.iter().map(|t| t.overflows).sum();
    let mx = threads.iter().map(|t| t.max_us).max().unwrap_or(0);
    let avg_us = if samples > 0 {
        threads
            .iter()
            .map(|t| t.avg_us * t.samples as f64)
            .sum::<f64>()
            / samples as f64
    } else {
        f64::NAN
    };
    ThreadLatency {
        thread: None,
        percentiles: percentiles(&buckets, of, range_us, mx),
        samples,
        overflows: of,
        min_us: threads.iter().map(|t| t.min_us).min().unwrap_or(0),
        avg_us,
        max_us: mx,
        buckets,
    }
}

/// A finished cyclictest run.
#[derive(Debug, Clone, PartialEq)]
pub struct CyclictestRun {
    /// The command line, program first.
    pub command_line: Vec<String>,
    /// Its standard output, as printed.
    pub output: String,
    /// The parsed histogram.
    pub result: CyclictestResult,
}

/// Runs `program` (cyclictest) with `config`, waits for it and parses its histogram.
pub fn run_cyclictest(
    program: &Path,
    config: &CyclictestConfig,
) -> Result<CyclictestRun, CyclictestError> {
    let out = config
        .command(program)
        .output()
        .map_err(|source| CyclictestError::Spawn {
            program: program.to_path_buf(),
            source,
        })?;
    if !out.status.success() {
        return Err(CyclictestError::Failed {
            program: program.to_path_buf(),
            status: out.status.to_string(),
            stderr: String::from_utf8_lossy(&out.stderr).trim().to_owned(),
        });
    }
    let output = String::from_utf8_lossy(&out.stdout).into_owned();
    let result = parse_histogram_output(&output, Some(config.histogram_us))?;
    let mut command_line = vec![program.display().to_string()];
    command_line.extend(config.args());
    Ok(CyclictestRun {
        command_line,
        output,
        result,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-thread `-H 20` capture built by hand in cyclictest's format: thread 0 has 1000
    /// samples in buckets 3..=7 plus 2 overflows, thread 1 has 100 samples in bucket 5; the
    /// last column is `-H`'s sum of all threads.
    fn constructed() -> String {
        let t0 = [0u64, 0, 0, 100, 500, 300, 90, 8, 0, 0];
        let t1 = [0u64, 0, 0, 0, 0, 100, 0, 0, 0, 0];
        let mut s = String::from("# /dev/cpu_dma_latency set to 0us\n# Histogram\n");
        for i in 0..20usize {
            let a = t0.get(i).copied().unwrap_or(0);
            let b = t1.get(i).copied().unwrap_or(0);
            s.push_str(&format!("{i:06} {a:06}\t{b:06}\t{:06}\n", a + b));
        }
        s.push_str(
            "# Total: 000000998 000000100 000001098\n\
             # Min Latencies: 00003 00005\n\
             # Avg Latencies: 00004 00005\n\
             # Max Latencies: 00153 00005 00153\n\
             # Histogram Overflows: 00002 00000 00002\n\
             # Histogram Overflow at cycle number:\n\
             # Thread 0: 00417 00988\n\
             # Thread 1:\n\n",
        );
        s
    }

    #[test]
    fn command_line() {
        let c = CyclictestConfig::for_duration(Duration::from_secs(5));
        assert_eq!(
            c.args().join(" "),
            "-m -q -p 90 -i 100 -t 1 -a 1 -h 400 -D 5s"
        );
        let c = CyclictestConfig {
            duration: Duration::from_millis(1500),
            priority: None,
            affinity: None,
            mlock: false,
            threads: 2,
            ..CyclictestConfig::default()
        };
        assert_eq!(c.args().join(" "), "-q -i 100 -t 2 -h 400 -D 2s");
        let cmd = c.command(Path::new("/usr/bin/cyclictest"));
        assert_eq!(cmd.get_program(), "/usr/bin/cyclictest");
        assert_eq!(find_cyclictest(), crate::find_on_path("cyclictest"));
    }

    #[test]
    fn percentile_rule() {
        // 10 samples at 1..=10 us.
        let b = [0u64, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1];
        assert_eq!(percentile_us(&b, 0, 11, 10, 50.0), (5.0, false));
        assert_eq!(percentile_us(&b, 0, 11, 10, 99.0), (10.0, false));
        assert_eq!(percentile_us(&b, 0, 11, 10, 0.0), (1.0, false));
        assert_eq!(percentile_us(&b, 0, 11, 10, 100.0), (10.0, false));
        // 90 bucketed + 10 overflows at >= 11 us, max 500: p95 is beyond the histogram.
        let b = [0u64, 90];
        assert_eq!(percentile_us(&b, 10, 11, 500, 90.0), (1.0, false));
        assert_eq!(percentile_us(&b, 10, 11, 500, 95.0), (11.0, true));
        assert_eq!(percentile_us(&b, 10, 11, 500, 100.0), (500.0, false));
        assert_eq!(percentile_us(&[], 0, 11, 0, 50.0), (0.0, false));
    }

    #[test]
    fn parses_a_constructed_two_thread_histofall_capture() {
        let r = parse_histogram_output(&constructed(), Some(20)).unwrap();
        assert_eq!(r.histogram_us, 20);
        assert_eq!(r.threads.len(), 2); // from # Min Latencies, not the 3 columns
        let t0 = &r.threads[0];
        assert_eq!((t0.samples, t0.overflows), (1000, 2));
        assert_eq!((t0.min_us, t0.avg_us, t0.max_us), (3, 4.0, 153));
        // Ranks in 1000 samples: p50 -> 500th (bucket 4: 100 + 500 = 600 >= 500),
        // p99 -> 990th (bucket 6: 990), p99.9 -> 999th (beyond 998 bucketed).
        let p = &t0.percentiles;
        assert_eq!(
            (p.p50_us, p.p99_us, p.p999_us, p.p9999_us, p.max_us),
            (4.0, 6.0, 20.0, 20.0, 153.0)
        );
        assert_eq!(p.beyond_histogram, vec![99.9, 99.99]);
        let t1 = &r.threads[1];
        assert_eq!(
            t1.percentiles.as_list(),
            vec![
                (50.0, 5.0),
                (99.0, 5.0),
                (99.9, 5.0),
                (99.99, 5.0),
                (100.0, 5.0)
            ]
        );
        assert!(t1.percentiles.beyond_histogram.is_empty());
        let c = &r.combined;
        assert_eq!(c.thread, None);
        assert_eq!(
            (c.samples, c.overflows, c.min_us, c.max_us),
            (1100, 2, 3, 153)
        );
        assert!((c.avg_us - (4.0 * 1000.0 + 5.0 * 100.0) / 1100.0).abs() < 1e-12);
        // 1100 samples: p50 -> 550th: bucket 4 (600); p99 -> 1089th: bucket 6 (1090).
        assert_eq!((c.percentiles.p50_us, c.percentiles.p99_us), (4.0, 6.0));
        assert_eq!(c.buckets[5], 400);
    }

    #[test]
    fn parser_edge_cases() {
        // No footer, no -h range: range from the highest bucket, max from the buckets.
        let r =
            parse_histogram_output("# Histogram\n000001 000002\n000002 000002\n", None).unwrap();
        assert_eq!(r.histogram_us, 3);
        assert_eq!(r.threads[0].max_us, 2);
        assert_eq!(r.threads[0].percentiles.p50_us, 1.0);
        // Non-quiet status lines are ignored.
        let with_status = format!(
            "T: 0 (12345) P:90 I:100 C:  49981 Min: 1 Act: 2 Avg: 2 Max: 12\n{}",
            constructed()
        );
        assert!(parse_histogram_output(&with_status, None).is_ok());
        assert!(matches!(
            parse_histogram_output("# nothing\n", None),
            Err(CyclictestError::NoHistogram)
        ));
        let bad_total = constructed().replace("# Total: 000000998", "# Total: 000000999");
        assert!(matches!(
            parse_histogram_output(&bad_total, None),
            Err(CyclictestError::Inconsistent {
                thread: 0,
                total: 999,
                sum: 998
            })
        ));
        let bad = constructed().replace("000004 000500", "000004 0005x0");
        let e = parse_histogram_output(&bad, None).unwrap_err();
        assert!(matches!(e, CyclictestError::Parse { line: 7, .. }), "{e}");
    }

    /// A real capture: `cyclictest -m -q -p 90 -i 100 -t 1 -a 1 -h 400 -D 5s` on the
    /// development VM (2 vCPUs, kernel 6.18, not PREEMPT_RT), kept as a fixture.
    #[test]
    fn parses_the_real_fixture() {
        let text = include_str!("../tests/fixtures/cyclictest_h400_5s.txt");
        let r = parse_histogram_output(text, Some(400)).unwrap();
        assert_eq!(r.threads.len(), 1);
        let t = &r.threads[0];
        let bucketed: u64 = t.buckets.iter().sum();
        let total: u64 = text
            .lines()
            .find_map(|l| l.strip_prefix("# Total:"))
            .map(|v| v.trim().parse().unwrap())
            .unwrap();
        assert_eq!(bucketed, total);
        assert_eq!(t.samples, bucketed + t.overflows);
        let p = &t.percentiles;
        assert!(p.p50_us <= p.p99_us && p.p99_us <= p.p999_us && p.p999_us <= p.max_us);
        assert!(t.min_us as f64 <= p.p50_us);
        assert_eq!(r.combined.percentiles, t.percentiles);
        // The fixture's numbers, computed independently (awk over the bucket lines).
        assert_eq!(t.samples, 49_985);
        assert_eq!(t.overflows, 0);
        assert_eq!((t.min_us, t.avg_us, t.max_us), (7, 14.0, 395));
        assert_eq!(
            (p.p50_us, p.p99_us, p.p999_us, p.p9999_us, p.max_us),
            (13.0, 28.0, 62.0, 126.0, 395.0)
        );
        assert!(p.beyond_histogram.is_empty());
    }

    /// A 1 s run of the real cyclictest under normal scheduling (no `-p`, no `-a`, so it
    /// cannot disturb real-time tests running beside it) parses. Needs cyclictest (Debian:
    /// `rt-tests`; `.ci/run` installs it): without it this test fails and says so.
    #[test]
    fn runs_the_real_cyclictest() {
        let program = find_cyclictest().expect(
            "this test needs cyclictest on PATH (apt-get install rt-tests; .ci/run installs it)",
        );
        let config = CyclictestConfig {
            duration: Duration::from_secs(1),
            priority: None,
            affinity: None,
            mlock: false,
            interval_us: 1000,
            ..CyclictestConfig::default()
        };
        let run = run_cyclictest(&program, &config).unwrap();
        let t = &run.result.threads[0];
        // At most about 1000 wake-ups in 1 s (fewer when a loaded host starves a thread of
        // normal priority: not counted here), a bucket per us of the range, and the
        // figures cyclictest printed in order.
        assert!(t.samples > 0 && t.samples <= 1100, "{}", t.samples);
        assert_eq!(t.buckets.len(), config.histogram_us as usize);
        assert!(
            t.min_us as f64 <= t.avg_us && t.avg_us <= t.max_us as f64,
            "{t:?}"
        );
        assert_eq!(run.command_line[0], program.display().to_string());
    }
}
