//! Numerical IK success rate and time distribution on random reachable poses (the benchmark).
//!
//! `cargo run --release -p kinematics --example ik_success [-- COUNT]`

use std::time::Instant;

use kinematics::{Assembly, IkOptions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn main() {
    let count: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10_000);
    let opts = IkOptions::default();
    for name in ["paper-6dof", "ref-7dof"] {
        let arm = Assembly::builtin(name).expect("builtin assembly");
        let mut rng = ChaCha8Rng::seed_from_u64(2026);
        // Seeds from the middle of each joint's range, as the issue asks.
        let seed: Vec<f64> = arm
            .joints()
            .iter()
            .map(|j| (j.lower + j.upper) / 2.0)
            .collect();
        let mut times = Vec::with_capacity(count);
        let mut ok = 0;
        let mut restarts = 0;
        let mut iterations = 0;
        for _ in 0..count {
            let q: Vec<f64> = arm
                .joints()
                .iter()
                .map(|j| rng.random_range(j.lower..j.upper))
                .collect();
            let target = arm.fk(&q);
            let t = Instant::now();
            let res = arm.ik_numeric(&target, &seed, &opts);
            times.push(t.elapsed().as_secs_f64() * 1e6);
            restarts += res.restarts;
            iterations += res.iterations;
            if let Some(s) = res.solutions.first() {
                // Checked again here by FK, independent of the solver.
                let x = arm.fk(&s.q);
                let pe = (x.translation.vector - target.translation.vector).norm();
                let re = x.rotation.angle_to(&target.rotation);
                if pe <= 1e-6 && re <= 1e-6 && arm.within_limits(&s.q, 0.0) {
                    ok += 1;
                }
            }
        }
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / count as f64;
        let pct = |p: f64| times[((count as f64 * p) as usize).min(count - 1)];
        println!(
            "{name}: success {:.2} % ({ok}/{count}) at 1e-6 m / 1e-6 rad; time µs: mean {mean:.1}, median {:.1}, p90 {:.1}, p99 {:.1}, max {:.1}; mean iterations {:.1}, mean restarts {:.2}",
            100.0 * ok as f64 / count as f64,
            pct(0.5),
            pct(0.9),
            pct(0.99),
            times[count - 1],
            iterations as f64 / count as f64,
            restarts as f64 / count as f64,
        );
    }
}
