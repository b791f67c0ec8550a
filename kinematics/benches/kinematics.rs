//! Criterion benchmarks: FK, analytic and numerical IK, Jacobian and dynamics on the reference arms.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use kinematics::{AnalyticSolutions, Assembly, IkOptions};

fn configs(arm: &Assembly, count: usize) -> Vec<Vec<f64>> {
    (0..count)
        .map(|k| {
            (0..arm.dof())
                .map(|i| ((k * 7 + i * 13) as f64 * 0.61).sin() * 2.5)
                .map(|v| v.clamp(arm.joints()[0].lower, arm.joints()[0].upper))
                .collect()
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let paper = Assembly::builtin("paper-6dof").unwrap();
    let seven = Assembly::builtin("ref-7dof").unwrap();
    let qs = configs(&paper, 64);
    let q7 = configs(&seven, 64)
        .into_iter()
        .map(|q| {
            q.iter()
                .zip(seven.joints())
                .map(|(v, j)| v.clamp(j.lower, j.upper))
                .collect()
        })
        .collect::<Vec<Vec<f64>>>();
    let targets: Vec<_> = qs.iter().map(|q| paper.fk(q)).collect();
    let targets7: Vec<_> = q7.iter().map(|q| seven.fk(q)).collect();
    let mut k = 0;
    c.bench_function("fk paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % qs.len();
            black_box(paper.fk(black_box(&qs[k])))
        })
    });
    c.bench_function("fk_parts paper-6dof (matrix, no quaternion)", |b| {
        b.iter(|| {
            k = (k + 1) % qs.len();
            black_box(paper.fk_parts(black_box(&qs[k])))
        })
    });
    c.bench_function("fk ref-7dof", |b| {
        b.iter(|| {
            k = (k + 1) % q7.len();
            black_box(seven.fk(black_box(&q7[k])))
        })
    });
    c.bench_function("jacobian paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % qs.len();
            black_box(paper.jacobian(black_box(&qs[k])))
        })
    });
    let seed = [0.0; 6];
    let opts = IkOptions::default();
    c.bench_function("ik analytic all solutions paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % targets.len();
            black_box(paper.ik_with(black_box(&targets[k]), &seed, &opts))
        })
    });
    let mut out = AnalyticSolutions::new();
    c.bench_function(
        "ik analytic into, all solutions paper-6dof (no allocation)",
        |b| {
            b.iter(|| {
                k = (k + 1) % targets.len();
                black_box(paper.ik_analytic_into(black_box(&targets[k]), &seed, &opts, &mut out));
                black_box(out.solutions().len())
            })
        },
    );
    c.bench_function("ik numeric paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % targets.len();
            black_box(paper.ik_numeric(black_box(&targets[k]), &seed, &opts))
        })
    });
    let seed7 = [0.0; 7];
    c.bench_function("ik numeric ref-7dof", |b| {
        b.iter(|| {
            k = (k + 1) % targets7.len();
            black_box(seven.ik_numeric(black_box(&targets7[k]), &seed7, &opts))
        })
    });
    let payload = paper.payload();
    let mut tau = [0.0; 6];
    let dq = [0.3, -0.2, 0.5, 0.1, -0.4, 0.2];
    let ddq = [1.0, -0.5, 0.2, 0.8, -0.3, 0.6];
    c.bench_function("rnea paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % qs.len();
            paper.rnea_into(
                black_box(&qs[k]),
                &dq,
                &ddq,
                &payload,
                kinematics::GRAVITY,
                &mut tau,
            );
            black_box(tau)
        })
    });
    c.bench_function("gravity paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % qs.len();
            paper.gravity_torques_into(black_box(&qs[k]), &payload, &mut tau);
            black_box(tau)
        })
    });
    let mut ddq_out = [0.0; 6];
    c.bench_function("forward dynamics paper-6dof", |b| {
        b.iter(|| {
            k = (k + 1) % qs.len();
            paper.forward_dynamics_into(black_box(&qs[k]), &dq, &tau, &payload, &mut ddq_out);
            black_box(ddq_out)
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
