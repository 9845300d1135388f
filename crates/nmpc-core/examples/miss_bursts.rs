//! Dense miss bursts over every built-in scenario (docs/not-yet.md, issue 9): seeded
//! pseudo-random patterns of missing commands over a 0.5 s window, the loop run in process
//! with those fates (`simulate_fates`, bit for bit what the processes compute with them),
//! counting runs that diverge and runs whose errors are out of the scenario's bounds 0.5 s
//! after the burst.
//!
//!     cargo run --release -p nmpc-core --example miss_bursts -- [patterns] [scenario...]
//!
//! Defaults: 600 patterns, every built-in scenario. Pattern `i` of seed `i` is the same for
//! every scenario and every build (`nmpc_core::sim::MissBurst`, also used by tests/misses.rs).
//! `$MISS_BURSTS_SAFETY` adds a `[safety]` table (e.g. `safe_mode = "gravity-damping"`, the
//! safe state before issue 9), `$MISS_BURSTS_AT` sets the bursts' starts (s, default 1.5,0.0).

use nmpc_core::sim::{simulate_fates, MissBurst};
use nmpc_core::{Row, Scenario, JOINTS};

/// One burst's run: (seed, diverged at, errors after, max |q'|, commands missing).
type Outcome = (u64, Option<u64>, [f64; 3], f64, u64);

/// max over the rows in [from_s, to_s] of max_i |q_i - qr_i|, |q^_i - q_i|, |v^_i - q'_i|.
fn errors(rows: &[Row<JOINTS>], from_s: f64, to_s: f64) -> [f64; 3] {
    let mut e = [0.0f64; 3];
    for r in rows.iter().filter(|r| r.t >= from_s && r.t <= to_s) {
        for i in 0..JOINTS {
            e[0] = e[0].max((r.q[i] - r.qr[i]).abs());
            e[1] = e[1].max((r.qhat[i] - r.q[i]).abs());
            e[2] = e[2].max((r.dqhat[i] - r.dq[i]).abs());
        }
    }
    e
}

/// The built-in scenario `name`, with the `[safety]` table of `$MISS_BURSTS_SAFETY` when set
/// (TOML lines, e.g. `safe_mode = "gravity-damping"`: the safe state before issue 9).
fn scenario(name: &str) -> Scenario {
    let Ok(extra) = std::env::var("MISS_BURSTS_SAFETY") else {
        return Scenario::load(name).unwrap();
    };
    let text = nmpc_core::scenario::BUILTIN
        .iter()
        .find(|(n, _)| *n == name)
        .unwrap_or_else(|| panic!("no built-in scenario {name}"))
        .1;
    Scenario::from_toml(&format!("{text}\n[safety]\n{extra}\n"), name).unwrap()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let patterns: u64 = args.first().map_or(600, |a| a.parse().expect("patterns"));
    let names: Vec<String> = if args.len() > 1 {
        args[1..].to_vec()
    } else {
        nmpc_core::scenario::builtin_names()
            .into_iter()
            .map(String::from)
            .collect()
    };
    // A burst over [a, a + 0.5 s), checked over [a + 1 s, a + 1.5 s]: 0.5 s after it.
    // `$MISS_BURSTS_AT`: the bursts' starts, s, comma-separated (default 1.5,0.0).
    let starts: Vec<f64> = std::env::var("MISS_BURSTS_AT")
        .unwrap_or_else(|_| "1.5,0.0".into())
        .split(',')
        .map(|x| x.trim().parse().expect("MISS_BURSTS_AT"))
        .collect();
    let windows: Vec<_> = starts.iter().map(|&a| (a, 0.5, a + 1.0, a + 1.5)).collect();
    let mut total = [0u32; 3];
    for name in &names {
        for &(from_s, len_s, check_from, check_to) in &windows {
            let s = scenario(name).with_duration(check_to).unwrap();
            let start = (from_s / s.h).round() as u64;
            let len = (len_s / s.h).round() as u64;
            let b = s.bounds;
            // Two threads, patterns split by parity: (pattern, diverged at, errors, max |q'|).
            let results: Vec<Outcome> = std::thread::scope(|sc| {
                let hs: Vec<_> = (0..2u64)
                    .map(|t| {
                        let s = &s;
                        sc.spawn(move || {
                            let mut rows = Vec::with_capacity(s.ticks as usize);
                            (t..patterns)
                                .step_by(2)
                                .map(|i| {
                                    let p = MissBurst::seeded(i, start, len);
                                    let missing = p.missing();
                                    rows.clear();
                                    let o = simulate_fates(s, |k| p.fate(k), |r| rows.push(*r));
                                    let e = errors(&rows, check_from, check_to);
                                    let v =
                                        rows.iter().map(|r| r.dq.abs().max()).fold(0.0, f64::max);
                                    (i, o.diverged_at, e, v, missing as u64)
                                })
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                let mut all: Vec<_> = hs.into_iter().flat_map(|h| h.join().unwrap()).collect();
                all.sort_by_key(|r| r.0);
                all
            });
            let (mut diverged, mut out, mut far, mut worst) = (0, 0, 0, [0.0f64; 3]);
            let mut examples = Vec::new();
            let missing: u64 = results.iter().map(|r| r.4).sum();
            for &(i, div, e, v, _) in &results {
                if div.is_some() {
                    diverged += 1;
                    examples.push(format!("#{i} diverged at tick {div:?}"));
                    continue;
                }
                for j in 0..3 {
                    worst[j] = worst[j].max(e[j]);
                }
                if e[0] > b.tracking_error_rad
                    || e[1] > b.observer_angle_error_rad
                    || e[2] > b.observer_velocity_error_rad_s
                {
                    out += 1;
                    if e[0] > 0.1 {
                        far += 1;
                    }
                    examples.push(format!(
                        "#{i} {:.2e} rad {:.2e} rad {:.2e} rad/s (max |q'| {v:.0} rad/s)",
                        e[0], e[1], e[2]
                    ));
                }
            }
            println!(
                "{name} burst {from_s}-{} s: {diverged} diverged, {out} out of bounds ({far} of them > 0.1 rad off) of {patterns} ({:.0} % missing); worst errors 0.5-1 s after {:.2e} rad, {:.2e} rad, {:.2e} rad/s",
                from_s + len_s,
                100.0 * missing as f64 / (patterns * len) as f64,
                worst[0],
                worst[1],
                worst[2],
            );
            for x in examples.iter().take(8) {
                println!("    {x}");
            }
            total[0] += diverged;
            total[1] += out;
            total[2] += far;
        }
    }
    println!(
        "total: {} diverged, {} out of bounds ({} of them > 0.1 rad off)",
        total[0], total[1], total[2]
    );
}
