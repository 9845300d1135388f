//! The rigid-body algorithms of `nmpc_core::rbd` on the 7-joint Panda (`models/panda.urdf`,
//! fingers locked): RNEA, CRBA, forward dynamics (CRBA + Cholesky, and ABA), gravity,
//! C qd, the Coriolis matrix. Targets (issue 24): RNEA <= 1 us, CRBA <= 1.5 us, forward
//! dynamics <= 3 us. `tools/pinocchio_bench.py` times Pinocchio's own on the same model and
//! state (from Python: an upper bound of its cost).

use std::path::Path;

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nmpc_core::rbd::{self, Data};

fn panda() -> rbd::Model {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/panda.urdf");
    let fingers = [
        ("panda_finger_joint1".to_string(), 0.02),
        ("panda_finger_joint2".to_string(), 0.02),
    ];
    nmpc_urdf::load(&file, &fingers).unwrap()
}

fn dynamics(c: &mut Criterion) {
    let model = panda();
    assert_eq!(model.nv(), 7);
    let mut data = Data::new(&model);
    let q = [0.1, -0.4, 0.3, -1.8, 0.2, 1.6, 0.7];
    let qd = [0.5, -0.3, 0.8, 0.2, -1.1, 0.6, 1.3];
    let qdd = [1.0, -2.0, 0.5, 3.0, -1.5, 2.5, -0.7];
    let tau = rbd::rnea(&model, &mut data, &q, &qd, &qdd).to_vec();
    let mut g = c.benchmark_group("panda7");
    g.bench_function("rnea", |b| {
        b.iter(|| {
            rbd::rnea(
                &model,
                &mut data,
                black_box(&q),
                black_box(&qd),
                black_box(&qdd),
            )[6]
        })
    });
    g.bench_function("crba", |b| {
        b.iter(|| {
            rbd::crba(&model, &mut data, black_box(&q));
            data.m[(6, 6)]
        })
    });
    g.bench_function("forward_dynamics_crba_cholesky", |b| {
        b.iter(|| {
            rbd::forward_dynamics(
                &model,
                &mut data,
                black_box(&q),
                black_box(&qd),
                black_box(&tau),
            )
            .unwrap()[6]
        })
    });
    g.bench_function("aba", |b| {
        b.iter(|| {
            rbd::aba(
                &model,
                &mut data,
                black_box(&q),
                black_box(&qd),
                black_box(&tau),
            )
            .unwrap()[6]
        })
    });
    g.bench_function("gravity", |b| {
        b.iter(|| rbd::gravity(&model, &mut data, black_box(&q))[6])
    });
    g.bench_function("coriolis_c_qd", |b| {
        b.iter(|| rbd::coriolis(&model, &mut data, black_box(&q), black_box(&qd))[6])
    });
    g.bench_function("coriolis_matrix", |b| {
        b.iter(|| {
            rbd::coriolis_matrix(&model, &mut data, black_box(&q), black_box(&qd));
            data.c[(6, 6)]
        })
    });
    g.finish();
}

criterion_group!(benches, dynamics);
criterion_main!(benches);
