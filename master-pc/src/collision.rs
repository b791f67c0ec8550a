//! Collision detection: the external torque per joint from the torque sensors and the arm's model, against per-joint thresholds.
//!
//! Pure: no tokio, no allocation in [`CollisionDetector::update`]. The
//! external torque is the measured joint torque less the model's: gravity at
//! the measured position plus the inverse dynamics (RNEA) of the setpoint
//! motion the drives follow, with the catalog payload. A first-order
//! low-pass filter takes out sensor noise; a filtered value over its joint's
//! threshold is a collision.

use kinematics::{Assembly, Payload, GRAVITY};
use proto::modbus::MAX_JOINTS;

/// Default threshold of the largest module, N·m.
pub const DEFAULT_THRESHOLD_NM: f64 = 15.0;
/// No joint's threshold is below this, N·m: the model's error on a small
/// wrist joint (unmodelled cable and following error) stays under it.
pub const MIN_THRESHOLD_NM: f64 = 2.0;
/// Time constant of the estimate's low-pass filter, s.
pub const FILTER_S: f64 = 0.006;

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

/// The external-torque estimator and threshold check.
#[derive(Debug, Clone)]
pub struct CollisionDetector {
    /// Per-joint thresholds, N·m.
    thresholds: [f64; MAX_JOINTS],
    /// The filtered external torque estimate, N·m.
    tau_ext: [f64; MAX_JOINTS],
    /// The load at the flange the model includes.
    payload: Payload,
    /// Whether the filter holds a value (reset when the arm stops following setpoints).
    primed: bool,
}

impl CollisionDetector {
    /// A detector with `thresholds` for `payload`.
    pub fn new(thresholds: [f64; MAX_JOINTS], payload: Payload) -> Self {
        Self {
            thresholds,
            tau_ext: [0.0; MAX_JOINTS],
            payload,
            primed: false,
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

    /// Forgets the filter's state (after a change of model, such as a new payload).
    pub fn reset(&mut self) {
        self.primed = false;
        self.tau_ext = [0.0; MAX_JOINTS];
    }

    /// Updates the estimate from the measured `q` and `tau` and the setpoint
    /// motion `dq`, `ddq` the drives were following; returns the first joint
    /// over its threshold (the caller counts it only in position mode with
    /// the drives enabled). No allocation.
    pub fn update(
        &mut self,
        a: &Assembly,
        q: &[f64],
        tau: &[f64],
        dq: &[f64],
        ddq: &[f64],
        dt: f64,
    ) -> Option<Collision> {
        let n = a.dof();
        let mut model = [0.0; MAX_JOINTS];
        a.rnea_into(
            &q[..n],
            &dq[..n],
            &ddq[..n],
            &self.payload,
            GRAVITY,
            &mut model[..n],
        );
        let k = dt / (FILTER_S + dt);
        let mut hit = None;
        for j in 0..n {
            let raw = tau[j] - model[j];
            self.tau_ext[j] = if self.primed {
                self.tau_ext[j] + k * (raw - self.tau_ext[j])
            } else {
                raw
            };
            if hit.is_none() && self.tau_ext[j].abs() > self.thresholds[j] {
                hit = Some(Collision {
                    joint: j,
                    torque: self.tau_ext[j],
                    threshold: self.thresholds[j],
                });
            }
        }
        self.primed = true;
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

    #[test]
    fn the_model_torque_is_no_collision_and_a_push_is() {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let dq = [0.1, -0.2, 0.3, 0.0, 0.1, 0.0];
        let ddq = [0.5, 0.5, -0.5, 0.2, 0.0, 0.1];
        let mut tau = [0.0; 6];
        a.rnea_into(&Q, &dq, &ddq, &a.payload(), GRAVITY, &mut tau);
        for _ in 0..100 {
            assert_eq!(d.update(&a, &Q, &tau, &dq, &ddq, DT), None);
        }
        assert!(d.tau_ext()[1].abs() < 1e-9);
        // 30 N·m of external torque on joint 2 crosses its 15 N·m in a few cycles.
        tau[1] += 30.0;
        let mut cycles = 0;
        let hit = loop {
            cycles += 1;
            if let Some(c) = d.update(&a, &Q, &tau, &dq, &ddq, DT) {
                break c;
            }
            assert!(cycles < 20);
        };
        assert_eq!(hit.joint, 1);
        assert!(hit.torque > hit.threshold);
        assert!(cycles <= 3, "{cycles}");
    }

    #[test]
    fn a_reset_forgets_the_estimate() {
        let a = arm();
        let mut d = CollisionDetector::new(thresholds(&a, 15.0), a.payload());
        let tau = [100.0; 6];
        let z = [0.0; 6];
        assert!(d.update(&a, &Q, &tau, &z, &z, DT).is_some());
        assert!(d.tau_ext()[0] > 15.0);
        d.reset();
        assert_eq!(d.tau_ext()[0], 0.0);
    }
}
