//! Collision detection: the external torque per joint from the torque sensors and the arm's model, against per-joint thresholds.
//!
//! Pure: no tokio, no allocation in [`CollisionDetector::update`]. The
//! external torque is estimated by a De Luca momentum observer on the
//! measured motion, with the `kinematics` crate's RNEA and the catalog
//! payload: the measured joint torque less what the arm's own motion and
//! gravity explain, low-pass filtered by the observer's gain. It needs no
//! acceleration, so it does not depend on how closely the drives follow the
//! setpoints. A value over its joint's threshold is a collision.

use kinematics::{Assembly, Payload, GRAVITY};
use proto::modbus::MAX_JOINTS;

/// Threshold of the largest module, N·m, where `--collision-threshold-nm` is given without a better value in mind.
pub const DEFAULT_THRESHOLD_NM: f64 = 15.0;
/// No joint's threshold is below this, N·m: the model's error on a small
/// wrist joint (unmodelled cable and following error) stays under it.
pub const MIN_THRESHOLD_NM: f64 = 2.0;
/// Time constant of the observer (1/K), s.
pub const FILTER_S: f64 = 0.015;

/// A detected collision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Collision {
    /// Joint index, from 0.
    pub joint: usize,
    /// The filtered external torque, N·m.
    pub torque: f64,
    /// The joint's threshold, N·m.
    pub threshold: f64,
}

/// Per-joint thresholds: `largest` on the module with the highest rated
/// torque, the others scaled by their rated torque, never below
/// [`MIN_THRESHOLD_NM`].
pub fn thresholds(a: &Assembly, largest: f64) -> [f64; MAX_JOINTS] {
    let top = a
        .joints()
        .iter()
        .map(|j| j.rated_torque)
        .fold(0.0, f64::max);
    let mut t = [f64::INFINITY; MAX_JOINTS];
    for (slot, j) in t.iter_mut().zip(a.joints()) {
        *slot = if top > 0.0 {
            (largest * j.rated_torque / top).max(MIN_THRESHOLD_NM.min(largest))
        } else {
            largest
        };
    }
    t
}

/// The external-torque estimator (a De Luca momentum observer) and threshold check.
#[derive(Debug, Clone)]
pub struct CollisionDetector {
    /// Per-joint thresholds, N·m.
    thresholds: [f64; MAX_JOINTS],
    /// The observer's residual: the filtered external torque estimate, N·m.
    tau_ext: [f64; MAX_JOINTS],
    /// The load at the flange the model includes.
    payload: Payload,
    /// Measured positions of the previous update, for the velocity.
    q_prev: [f64; MAX_JOINTS],
    /// Generalized momentum M(q)·q̇ when the observer started.
    p0: [f64; MAX_JOINTS],
    /// The observer's integral of τ − β(q, q̇) − r.
    integral: [f64; MAX_JOINTS],
    /// Updates since the start: the velocity needs one previous position,
    /// the momentum's start one velocity.
    samples: u8,
}

impl CollisionDetector {
    /// A detector with `thresholds` for `payload`.
    pub fn new(thresholds: [f64; MAX_JOINTS], payload: Payload) -> Self {
        Self {
            thresholds,
            tau_ext: [0.0; MAX_JOINTS],
            payload,
            q_prev: [0.0; MAX_JOINTS],
            p0: [0.0; MAX_JOINTS],
            integral: [0.0; MAX_JOINTS],
            samples: 0,
        }
    }

    /// The per-joint thresholds, N·m.
    pub fn thresholds(&self) -> &[f64; MAX_JOINTS] {
        &self.thresholds
    }

    /// The filtered external torque estimate, N·m.
    pub fn tau_ext(&self) -> &[f64; MAX_JOINTS] {
        &self.tau_ext
    }

    /// Restarts the observer (after a change of model, such as a new payload,
    /// or a gap in the feedback).
    pub fn reset(&mut self) {
        self.samples = 0;
        self.tau_ext = [0.0; MAX_JOINTS];
    }

    /// Link-side M(q)·v: RNEA with the accelerations `v`, no velocity and no
    /// gravity, less the rotor's share the torque disc does not carry.
    fn mass_times(&self, a: &Assembly, q: &[f64], v: &[f64], out: &mut [f64]) {
        let n = a.dof();
        let zero = [0.0; MAX_JOINTS];
        a.rnea_into(q, &zero[..n], v, &self.payload, 0.0, out);
        for ((o, j), vj) in out.iter_mut().zip(a.joints()).zip(v) {
            *o -= j.armature * vj;
        }
    }

    /// Updates the observer from the measured positions `q` and torques
    /// `tau`, `dt` seconds after the last update; returns the first joint
    /// over its threshold (the caller counts it only in position mode with
    /// the drives enabled). No allocation.
    ///
    /// With the momentum p = M(q)·q̇ and β = g(q) + C(q, q̇)·q̇ − Ṁ(q)·q̇,
    /// the residual r = K·(∫(τ − β − r) dt − (p − p₀)) is τ less the torque
    /// the motion explains, through a first-order low pass of rate K; it
    /// needs the velocity but no acceleration.
    pub fn update(&mut self, a: &Assembly, q: &[f64], tau: &[f64], dt: f64) -> Option<Collision> {
        let n = a.dof();
        if self.samples == 0 {
            self.q_prev[..n].copy_from_slice(&q[..n]);
        }
        let mut dq = [0.0; MAX_JOINTS];
        for ((d, now), before) in dq.iter_mut().zip(&q[..n]).zip(&self.q_prev) {
            *d = (now - before) / dt;
        }
        let zero = [0.0; MAX_JOINTS];
        let mut p = [0.0; MAX_JOINTS];
        self.mass_times(a, &q[..n], &dq[..n], &mut p[..n]);
        let mut p_before = [0.0; MAX_JOINTS];
        let q_prev = self.q_prev;
        self.mass_times(a, &q_prev[..n], &dq[..n], &mut p_before[..n]);
        // g + C·q̇ in one RNEA pass.
        let mut bias = [0.0; MAX_JOINTS];
        a.rnea_into(
            &q[..n],
            &dq[..n],
            &zero[..n],
            &self.payload,
            GRAVITY,
            &mut bias[..n],
        );
        self.q_prev[..n].copy_from_slice(&q[..n]);
        if self.samples < 2 {
            self.p0 = p;
            self.integral = [0.0; MAX_JOINTS];
            self.tau_ext = [0.0; MAX_JOINTS];
            self.samples += 1;
            return None;
        }
        let k = 1.0 / FILTER_S;
        let mut hit = None;
        for j in 0..n {
            let mdot_dq = (p[j] - p_before[j]) / dt;
            let beta = bias[j] - mdot_dq;
            self.integral[j] += (tau[j] - beta - self.tau_ext[j]) * dt;
            self.tau_ext[j] = k * (self.integral[j] - (p[j] - self.p0[j]));
            if hit.is_none() && self.tau_ext[j].abs() > self.thresholds[j] {
                hit = Some(Collision {
                    joint: j,
                    torque: self.tau_ext[j],
                    threshold: self.thresholds[j],
                });
            }
        }
        hit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q: [f64; 6] = [0.3, -0.6, 1.2, 0.2, 0.7, -0.4];
    const DT: f64 = 0.002;

    fn arm() -> Assembly {
        Assembly::builtin("paper-6dof").unwrap()
    }

    #[test]
    fn thresholds_scale_with_rated_torque() {
        let a = arm();
        let t = thresholds(&a, 15.0);
        let top = a
            .joints()
            .iter()
            .map(|j| j.rated_torque)
            .fold(0.0, f64::max);
        for (j, joint) in a.joints().iter().enumerate() {
            let expect = (15.0 * joint.rated_torque / top).max(MIN_THRESHOLD_NM);
            assert!((t[j] - expect).abs() < 1e-12);
        }
        assert_eq!(t.iter().take(6).cloned().fold(0.0, f64::max), 15.0);
    }

    /// Moves the arm on a smooth path and feeds the observer the torques the
    /// torque discs read (link-side inverse dynamics), plus `push` from
    /// cycle `from` on; returns the cycle of the first collision.
    fn run(push: [f64; 6], from: usize, cycles: usize) -> (Option<(usize, Collision)>, f64) {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let mut worst: f64 = 0.0;
        for k in 0..cycles {
            let t = k as f64 * DT;
            let mut q = [0.0; 6];
            let mut dq = [0.0; 6];
            let mut ddq = [0.0; 6];
            for j in 0..6 {
                let w = 2.0 + j as f64 * 0.3;
                q[j] = Q[j] + 0.3 * (w * t).sin();
                dq[j] = 0.3 * w * (w * t).cos();
                ddq[j] = -0.3 * w * w * (w * t).sin();
            }
            let mut tau = [0.0; 6];
            a.rnea_into(&q, &dq, &ddq, &a.payload(), GRAVITY, &mut tau);
            for j in 0..6 {
                tau[j] -= a.joints()[j].armature * ddq[j];
                if k >= from {
                    tau[j] += push[j];
                }
            }
            if let Some(c) = d.update(&a, &q, &tau, DT) {
                return (Some((k, c)), worst);
            }
            if k > 10 && k < from {
                worst = worst.max(d.tau_ext()[..6].iter().fold(0.0, |m, v| m.max(v.abs())));
            }
        }
        (None, worst)
    }

    #[test]
    fn the_arm_s_own_motion_is_no_collision() {
        let (hit, worst) = run([0.0; 6], usize::MAX, 2000);
        assert_eq!(hit, None);
        // Finite differences of the positions leave a small model error.
        assert!(worst < 1.0, "{worst}");
    }

    #[test]
    fn a_push_during_motion_is_detected_within_a_few_cycles() {
        let mut push = [0.0; 6];
        push[1] = 30.0;
        let (hit, _) = run(push, 500, 2000);
        let (k, c) = hit.expect("detected");
        assert_eq!(c.joint, 1);
        assert!(c.torque > c.threshold);
        // 30 N·m crosses 15 N·m after ln 2 time constants (about 10 ms).
        assert!((500..=508).contains(&k), "{k}");
    }

    #[test]
    fn a_reset_forgets_the_estimate() {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let tau = [100.0; 6];
        for _ in 0..50 {
            d.update(&a, &Q, &tau, DT);
        }
        assert!(d.tau_ext()[0].abs() > 15.0);
        d.reset();
        assert_eq!(d.tau_ext()[0], 0.0);
    }
}
