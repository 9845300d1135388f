//! Criterion benchmarks: one observer step, one controller step, one plant period
//! (10 RK4 substeps), and whole-scenario simulate throughput (compute only: every row is
//! dropped), for `paper-mismatch-integral` and for the default scenario, the one that
//! `launch simulate` runs when none is named; and one trajectory row written as CSV, by the
//! writer the outputs use and, for comparison, with Rust's `{}`.

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use nmpc_core::observer::ObserverState;
use nmpc_core::stages::{ControllerStage, ObserverStage, PlantStage};
use nmpc_core::{simulate, CsvWriter, Row, Scenario, Vector, DEFAULT_SCENARIO, JOINTS};

fn steps(c: &mut Criterion) {
    let s = Scenario::load("paper-mismatch-integral").unwrap();
    let y0 = Vector::<JOINTS>::new(0.3, -0.2);
    let y1 = Vector::<JOINTS>::new(0.3001, -0.2001);
    let u = Vector::<JOINTS>::new(120.0, 25.0);

    let obs = ObserverStage::new(&s);
    let x = ObserverState {
        q: Vector::<JOINTS>::new(0.3, -0.2),
        v: Vector::<JOINTS>::new(1.0, 0.8),
    };
    c.bench_function("observer_step", |b| {
        b.iter(|| {
            obs.observer.step(
                &obs.model,
                black_box(&x),
                black_box(&y0),
                black_box(&y1),
                black_box(&u),
                obs.h,
            )
        })
    });

    let mut ctrl = ControllerStage::new(&s);
    let mut k = 1u64;
    c.bench_function("controller_step", |b| {
        b.iter(|| {
            k += 1;
            ctrl.update(black_box(k), black_box(k as f64 * 1e-4), black_box(&x))
        })
    });

    let mut plant = PlantStage::new(&s);
    plant.arm.q = y0;
    plant.arm.dq = Vector::<JOINTS>::new(1.0, 0.8);
    c.bench_function("plant_period_10_rk4", |b| {
        b.iter(|| {
            let saved = (plant.arm.q, plant.arm.dq);
            plant.advance(black_box(1.0), black_box(&u));
            let out = plant.arm.q;
            (plant.arm.q, plant.arm.dq) = saved;
            out
        })
    });
}

fn scenario(c: &mut Criterion) {
    let mut g = c.benchmark_group("simulate");
    g.sample_size(10);
    for name in ["paper-mismatch-integral", DEFAULT_SCENARIO] {
        let s = Scenario::load(name).unwrap();
        g.throughput(Throughput::Elements(s.ticks));
        let id = format!("{name}_{:.0}s", s.ticks as f64 * s.h);
        g.bench_function(id, |b| {
            b.iter(|| {
                let mut last = 0.0;
                simulate(&s, |r| last = r.q[0]);
                last
            })
        });
    }
    g.finish();
}

fn csv_row(c: &mut Criterion) {
    // A row from the middle of the default scenario: 17 values of 16 to 20 digits.
    let s = Scenario::load(DEFAULT_SCENARIO).unwrap();
    let mut rows = Vec::<Row<JOINTS>>::new();
    simulate(&s, |r| rows.push(*r));
    let row = rows[rows.len() / 2];
    let mut csv = CsvWriter::new(std::io::sink(), JOINTS).unwrap();
    c.bench_function("csv_row", |b| {
        b.iter(|| csv.write_row(black_box(&row)).unwrap())
    });
    let mut line = String::with_capacity(512);
    c.bench_function("csv_row_display", |b| {
        b.iter(|| {
            use std::fmt::Write as _;
            line.clear();
            for (i, x) in black_box(&row).values().enumerate() {
                if i > 0 {
                    line.push(',');
                }
                let _ = write!(line, "{x}");
            }
            line.push('\n');
            line.len()
        })
    });
}

criterion_group!(benches, steps, scenario, csv_row);
criterion_main!(benches);
