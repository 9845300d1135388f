//! Draws every figure of this crate from synthetic data into a directory, for a look:
//! `cargo run --release -p nmpc-plot --features tools --example synthetic -- [OUT_DIR] [ROWS]`
//! (defaults: `target/nmpc-plot-synthetic`, 60000 rows at 10 kHz). Prints the time taken.

use std::path::PathBuf;
use std::time::Instant;

use nmpc_core::{Row, Vector};
use nmpc_plot::{plot_latency, plot_run, plot_series, LatencySeries, Window};

/// A trajectory shaped like the paper's runs: sine tracking with a damped error, an observer
/// converging in a millisecond, a 2.7e7 N m start-up torque peak (at tick 0 here; the real
/// runs peak at tick 1), and a disturbance on 0.5..4 s.
fn synthetic_run(n: usize) -> Vec<Row<2>> {
    let h = 1e-4;
    let a = [1.0, 0.8];
    (0..n)
        .map(|k| {
            let t = k as f64 * h;
            let dist = if (0.5..=4.0).contains(&t) { 1.0 } else { 0.0 };
            let f = |i: usize| {
                let s = 1.0 + i as f64 * 0.5;
                let qr = a[i] * t.sin();
                let dqr = a[i] * t.cos();
                let e = 0.02 * s * (-t / 0.5).exp() * (8.0 * t).sin() + 2e-4 * s * dist;
                let de =
                    0.02 * s * (-t / 0.5).exp() * (8.0 * (8.0 * t).cos() - 2.0 * (8.0 * t).sin());
                let q = qr + e;
                let dq = dqr + de;
                let qhat = q + 0.1 * (-t / 3e-4).exp() + 1e-6 * (3.0 * t).sin();
                let dqhat =
                    dq - 300.0 * s * (-t / 5e-4).exp() * (t / 2e-4).sin() + 1e-4 * (2.0 * t).cos();
                let u = if k == 0 {
                    2.7e7 * s
                } else {
                    5e3 * s * (-t / 2e-3).exp() + 150.0 * s * t.sin() + 10.0 * dist
                };
                let eta = if t < 0.5 {
                    0.0
                } else if t <= 4.0 {
                    10.0 * (1.0 - (-(t - 0.5) / 0.05).exp())
                } else {
                    10.0 * (-(t - 4.0) / 0.05).exp()
                };
                (q, dq, qhat, dqhat, qr, dqr, u, eta)
            };
            let (p, r) = (f(0), f(1));
            Row {
                t,
                q: Vector::<2>::new(p.0, r.0),
                dq: Vector::<2>::new(p.1, r.1),
                qhat: Vector::<2>::new(p.2, r.2),
                dqhat: Vector::<2>::new(p.3, r.3),
                qr: Vector::<2>::new(p.4, r.4),
                dqr: Vector::<2>::new(p.5, r.5),
                u: Vector::<2>::new(p.6, r.6),
                eta: Vector::<2>::new(p.7, r.7),
            }
        })
        .collect()
}

/// HdrHistogram-like percentile iteration of a made-up latency distribution.
fn synthetic_latency(base: f64, tail: f64, max: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = (0..=100)
        .map(|k| 100.0 * (1.0 - 0.5f64.powf(k as f64 / 5.0)))
        .take_while(|p| *p < 99.9999)
        .map(|p| (p, base + tail * (1.0 / (1.0 - p / 100.0)).ln()))
        .collect();
    out.push((100.0, max));
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .unwrap_or_else(|| "target/nmpc-plot-synthetic".to_string()),
    );
    let n: usize = args.next().map_or(Ok(60_000), |s| s.parse())?;
    let rows = synthetic_run(n);
    let marks = [Window::new(0.5, 4.0, "disturbance b = 10")];

    let start = Instant::now();
    let files = plot_run(&rows, "synthetic run (integral estimator)", &out, &marks)?;
    let run_time = start.elapsed();
    for f in &files {
        println!("wrote {}", f.display());
    }
    println!(
        "plot_run of {n} rows: {:.1} ms",
        run_time.as_secs_f64() * 1e3
    );

    let mut diverged = rows.clone();
    let k0 = diverged.len() * 3 / 4;
    for (j, r) in diverged.iter_mut().enumerate().skip(k0) {
        let g = 10f64.powf((j - k0) as f64 * 0.01);
        r.q *= g;
        r.u *= g;
        r.eta *= g;
        if g > 1e30 {
            r.q[0] = f64::NAN;
            r.u[1] = f64::INFINITY;
        }
    }
    let div_dir = out.join("diverged");
    plot_run(&diverged, "synthetic diverged run", &div_dir, &marks)?;
    println!("wrote {}", div_dir.display());

    let start = Instant::now();
    let latency = [
        LatencySeries {
            name: "loop".to_string(),
            percentiles: synthetic_latency(22.0, 3.0, 96.0),
        },
        LatencySeries {
            name: "controller compute".to_string(),
            percentiles: synthetic_latency(6.0, 1.2, 31.0),
        },
        LatencySeries {
            name: "plant wake-up lateness".to_string(),
            percentiles: synthetic_latency(3.0, 2.5, 140.0),
        },
    ];
    let lat_path = out.join("latency.png");
    plot_latency(
        &latency,
        "Loop latency by percentile (synthetic)",
        Some(100.0),
        &lat_path,
    )?;
    println!(
        "wrote {} in {:.1} ms",
        lat_path.display(),
        start.elapsed().as_secs_f64() * 1e3
    );

    let rss: Vec<(f64, f64)> = (0..3600)
        .map(|s| (s as f64, 12.0 + 0.3 * (1.0 - (-(s as f64) / 300.0).exp())))
        .collect();
    let p99: Vec<(f64, f64)> = (0..360)
        .map(|i| (i as f64 * 10.0, 40.0 + 5.0 * ((i as f64) * 0.3).sin()))
        .collect();
    let p50: Vec<(f64, f64)> = (0..360)
        .map(|i| (i as f64 * 10.0, 22.0 + ((i as f64) * 0.7).sin()))
        .collect();
    let rss_path = out.join("rss.png");
    plot_series(
        &rss_path,
        "Resident set size over the soak",
        "RSS [MiB]",
        &[("monitor".to_string(), rss)],
        false,
    )?;
    let soak_path = out.join("soak_percentiles.png");
    plot_series(
        &soak_path,
        "Loop latency per 10 s interval",
        "latency [µs]",
        &[("p50".to_string(), p50), ("p99".to_string(), p99)],
        true,
    )?;
    println!("wrote {} and {}", rss_path.display(), soak_path.display());
    Ok(())
}
