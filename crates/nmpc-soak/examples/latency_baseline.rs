//! The machine's wake-up latency floor: runs `cyclictest -m -q -p 90 -i 100 -t 1 -a 1 -h 400
//! -D <secs>s`, optionally under the built-in stress, and prints its percentiles.
//!
//! `cargo run -p nmpc-soak --features tools --example latency_baseline -- [SECS] [--stress] [--png FILE]`

use std::path::PathBuf;
use std::time::Duration;

use nmpc_soak::cyclictest::{find_cyclictest, run_cyclictest, CyclictestConfig};
use nmpc_soak::stress::{self, StressConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut secs = 5u64;
    let mut with_stress = false;
    let mut png: Option<PathBuf> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--stress" => with_stress = true,
            "--png" => png = args.next().map(PathBuf::from),
            s => secs = s.parse()?,
        }
    }
    let program = find_cyclictest().ok_or("cyclictest not on PATH (apt-get install rt-tests)")?;
    let config = CyclictestConfig::for_duration(Duration::from_secs(secs));
    let load = if with_stress {
        Some(stress::start(&StressConfig::default())?)
    } else {
        None
    };
    let run = run_cyclictest(&program, &config);
    let summary = load.map(stress::StressHandle::stop);
    let run = run?;
    let t = &run.result.combined;
    let p = &t.percentiles;
    println!("{}", run.command_line.join(" "));
    if let Some(s) = summary {
        println!(
            "under built-in stress: {} threads at nice {:?}, {:.2e} strided writes",
            s.threads, s.nice, s.writes as f64
        );
    }
    println!(
        "samples {} overflows {} min {} avg {} | p50 {} p99 {} p99.9 {} p99.99 {} max {} us{}",
        t.samples,
        t.overflows,
        t.min_us,
        t.avg_us,
        p.p50_us,
        p.p99_us,
        p.p999_us,
        p.p9999_us,
        p.max_us,
        if p.beyond_histogram.is_empty() {
            String::new()
        } else {
            format!(" (>= for {:?})", p.beyond_histogram)
        }
    );
    if let Some(png) = png {
        nmpc_plot::plot_latency(
            &[nmpc_plot::LatencySeries {
                name: "cyclictest".into(),
                percentiles: p.as_list(),
            }],
            "cyclictest wake-up latency",
            Some(100.0),
            &png,
        )?;
    }
    Ok(())
}
