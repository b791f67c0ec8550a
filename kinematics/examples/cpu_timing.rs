//! Per-call on-CPU time of FK, IK and dynamics, robust to a shared, loaded machine.
//!
//! Criterion measures wall-clock time, which on a busy two-core machine
//! includes time the thread spends descheduled. This reads the thread's
//! own CPU time from `/proc/thread-self/schedstat` (Linux) around long
//! batches, and prints both figures.
//!
//! `cargo run --release -p kinematics --example cpu_timing [-- NAME-FILTER]`

use std::hint::black_box;
use std::time::Instant;

use kinematics::{AnalyticSolutions, Assembly, IkOptions, GRAVITY};

/// Nanoseconds this thread has run on a CPU.
fn cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

/// Runs `f` in 9 batches of at least 0.25 s each (the kernel accounts CPU
/// time in scheduler ticks, so short batches would be quantised); prints
/// the median batch's per-call CPU time and wall time, in ns.
fn time(name: &str, mut f: impl FnMut(usize)) {
    if let Some(filter) = std::env::args().nth(1) {
        if !name.contains(&filter) {
            return;
        }
    }
    let mut n = 1000;
    loop {
        let t = Instant::now();
        for i in 0..n {
            f(i);
        }
        if t.elapsed().as_secs_f64() > 0.05 {
            break;
        }
        n *= 2;
    }
    let n = n * 5;
    let mut cpu = Vec::new();
    let mut wall = Vec::new();
    for _ in 0..9 {
        let (c0, w0) = (cpu_ns(), Instant::now());
        for i in 0..n {
            f(i);
        }
        wall.push(w0.elapsed().as_nanos() as f64 / n as f64);
        cpu.push((cpu_ns() - c0) as f64 / n as f64);
    }
    cpu.sort_by(f64::total_cmp);
    wall.sort_by(f64::total_cmp);
    println!("{name:45} cpu {:9.1} ns   wall {:9.1} ns", cpu[4], wall[4]);
}

fn main() {
    let paper = Assembly::builtin("paper-6dof").unwrap();
    let seven = Assembly::builtin("ref-7dof").unwrap();
    let qs: Vec<Vec<f64>> = (0..64)
        .map(|k| {
            (0..6)
                .map(|i| ((k * 7 + i * 13) as f64 * 0.61).sin() * 2.5)
                .collect()
        })
        .collect();
    let q7: Vec<Vec<f64>> = (0..64)
        .map(|k| {
            (0..7)
                .map(|i| ((k * 7 + i * 13) as f64 * 0.61).sin() * 2.0)
                .collect()
        })
        .collect();
    let targets: Vec<_> = qs.iter().map(|q| paper.fk(q)).collect();
    let targets7: Vec<_> = q7.iter().map(|q| seven.fk(q)).collect();
    let opts = IkOptions::default();
    let payload = paper.payload();
    let dq = [0.3, -0.2, 0.5, 0.1, -0.4, 0.2];
    let ddq = [1.0, -0.5, 0.2, 0.8, -0.3, 0.6];
    let mut tau = [0.0; 6];
    let mut out = [0.0; 6];
    time("fk paper-6dof (Isometry3)", |i| {
        black_box(paper.fk(black_box(&qs[i & 63])));
    });
    time("fk_parts paper-6dof (matrix)", |i| {
        black_box(paper.fk_parts(black_box(&qs[i & 63])));
    });
    time("fk ref-7dof", |i| {
        black_box(seven.fk(black_box(&q7[i & 63])));
    });
    time("ik analytic, all solutions, paper-6dof", |i| {
        black_box(paper.ik_with(black_box(&targets[i & 63]), &[0.0; 6], &opts));
    });
    let mut solutions = AnalyticSolutions::new();
    time("ik analytic into, all solutions, paper-6dof", |i| {
        paper.ik_analytic_into(
            black_box(&targets[i & 63]),
            &[0.0; 6],
            &opts,
            &mut solutions,
        );
        black_box(solutions.solutions().len());
    });
    time("ik numeric paper-6dof", |i| {
        black_box(paper.ik_numeric(black_box(&targets[i & 63]), &[0.0; 6], &opts));
    });
    time("ik numeric ref-7dof", |i| {
        black_box(seven.ik_numeric(black_box(&targets7[i & 63]), &[0.0; 7], &opts));
    });
    time("rnea paper-6dof", |i| {
        paper.rnea_into(
            black_box(&qs[i & 63]),
            &dq,
            &ddq,
            &payload,
            GRAVITY,
            &mut tau,
        );
        black_box(tau);
    });
    time("gravity paper-6dof", |i| {
        paper.gravity_torques_into(black_box(&qs[i & 63]), &payload, &mut tau);
        black_box(tau);
    });
    time("forward dynamics paper-6dof", |i| {
        paper.forward_dynamics_into(black_box(&qs[i & 63]), &dq, &tau, &payload, &mut out);
        black_box(out);
    });
}
