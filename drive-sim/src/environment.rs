//! The arm's surroundings: external wrenches on the flange and spring-damper obstacles, as joint torques.
//!
//! A wrench at the flange becomes joint torques through the transpose of the
//! assembly's geometric Jacobian (`kinematics::Assembly::jacobian`).

use kinematics::Assembly;
use nalgebra::{Vector3, Vector6};
use proto::sim::{ForceRequest, ObstacleEntry, ObstacleRequest};

/// A wrench acting until a time.
#[derive(Debug, Clone, PartialEq)]
struct ActiveForce {
    /// The wrench as requested.
    request: ForceRequest,
    /// Simulated time at which it stops, s.
    until: f64,
}

/// Everything outside the arm that pushes on it.
#[derive(Debug, Clone, Default)]
pub struct Environment {
    /// Wrenches still acting.
    forces: Vec<ActiveForce>,
    /// Obstacles with their ids.
    obstacles: Vec<ObstacleEntry>,
    /// Id the next obstacle gets.
    next_id: u64,
}

/// Why a request to the environment was refused.
pub type Refusal = String;

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Environment {
    /// An empty world.
    pub fn new() -> Self {
        Self {
            next_id: 1,
            ..Self::default()
        }
    }

    /// Adds a wrench from `now` for its duration.
    pub fn add_force(&mut self, request: ForceRequest, now: f64) -> Result<(), Refusal> {
        if request.link != "flange" {
            return Err(format!(
                "unknown link {:?}: forces act on \"flange\"",
                request.link
            ));
        }
        if !finite(&request.force) || !finite(&request.torque) {
            return Err("force and torque must be finite numbers".into());
        }
        if !(request.duration_s.is_finite() && request.duration_s > 0.0) {
            return Err(format!(
                "duration_s is {}; give a positive duration in seconds",
                request.duration_s
            ));
        }
        let until = now + request.duration_s;
        self.forces.push(ActiveForce { request, until });
        Ok(())
    }

    /// Adds an obstacle and returns its id.
    pub fn add_obstacle(&mut self, obstacle: ObstacleRequest) -> Result<u64, Refusal> {
        let (stiffness, damping) = match &obstacle {
            ObstacleRequest::Plane {
                point,
                normal,
                stiffness,
                damping,
            } => {
                if !finite(point) || !finite(normal) || Vector3::from(*normal).norm() < 1e-9 {
                    return Err("a plane needs a finite point and a non-zero normal".into());
                }
                (*stiffness, *damping)
            }
            ObstacleRequest::Box {
                center,
                half_extents,
                stiffness,
                damping,
            } => {
                if !finite(center) || !half_extents.iter().all(|h| h.is_finite() && *h > 0.0) {
                    return Err("a box needs a finite center and positive half_extents".into());
                }
                (*stiffness, *damping)
            }
        };
        if !(stiffness.is_finite() && stiffness > 0.0 && damping.is_finite() && damping >= 0.0) {
            return Err(format!(
                "stiffness {stiffness} and damping {damping}: stiffness must be positive and damping not negative"
            ));
        }
        let id = self.next_id;
        self.next_id += 1;
        self.obstacles.push(ObstacleEntry { id, obstacle });
        Ok(id)
    }

    /// Removes obstacle `id`; false when there is none.
    pub fn remove_obstacle(&mut self, id: u64) -> bool {
        let before = self.obstacles.len();
        self.obstacles.retain(|o| o.id != id);
        self.obstacles.len() != before
    }

    /// Wrenches still acting.
    pub fn forces(&self) -> Vec<ForceRequest> {
        self.forces.iter().map(|f| f.request.clone()).collect()
    }

    /// Obstacles.
    pub fn obstacles(&self) -> &[ObstacleEntry] {
        &self.obstacles
    }

    /// Whether anything acts on the arm (so the Jacobian is needed at all).
    pub fn is_empty(&self) -> bool {
        self.forces.is_empty() && self.obstacles.is_empty()
    }

    /// The joint torques the world exerts at `q`, `dq` at time `now`, added to `tau`; expired forces are dropped.
    pub fn joint_torques(
        &mut self,
        assembly: &Assembly,
        q: &[f64],
        dq: &[f64],
        now: f64,
        tau: &mut [f64],
    ) {
        self.forces.retain(|f| f.until > now);
        if self.is_empty() {
            return;
        }
        let jac = assembly.jacobian(q);
        let (_, p) = assembly.fk_parts(q);
        let v: Vector3<f64> = jac.fixed_rows::<3>(0) * nalgebra::DVector::from_column_slice(dq);
        let mut wrench = Vector6::zeros();
        for f in &self.forces {
            for k in 0..3 {
                wrench[k] += f.request.force[k];
                wrench[k + 3] += f.request.torque[k];
            }
        }
        for o in &self.obstacles {
            let contact = contact_force(&o.obstacle, &p, &v);
            for k in 0..3 {
                wrench[k] += contact[k];
            }
        }
        let t = jac.transpose() * wrench;
        for (out, add) in tau.iter_mut().zip(t.iter()) {
            *out += add;
        }
    }
}

/// The spring-damper force an obstacle pushes the flange point `p` (velocity `v`) with.
fn contact_force(obstacle: &ObstacleRequest, p: &Vector3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    let (normal, depth, k, c) = match obstacle {
        ObstacleRequest::Plane {
            point,
            normal,
            stiffness,
            damping,
        } => {
            let n = Vector3::from(*normal).normalize();
            let d = (p - Vector3::from(*point)).dot(&n);
            (n, -d, *stiffness, *damping)
        }
        ObstacleRequest::Box {
            center,
            half_extents,
            stiffness,
            damping,
        } => {
            let local = p - Vector3::from(*center);
            let mut best = (Vector3::zeros(), f64::NEG_INFINITY);
            let mut inside = true;
            for a in 0..3 {
                let pen = half_extents[a] - local[a].abs();
                if pen <= 0.0 {
                    inside = false;
                }
                if best.1 == f64::NEG_INFINITY || pen < best.1 {
                    let mut n = Vector3::zeros();
                    n[a] = if local[a] >= 0.0 { 1.0 } else { -1.0 };
                    best = (n, pen);
                }
            }
            if !inside {
                return Vector3::zeros();
            }
            (best.0, best.1, *stiffness, *damping)
        }
    };
    if depth <= 0.0 {
        return Vector3::zeros();
    }
    // The surface pushes, never pulls: damping cannot make the force negative.
    let magnitude = (k * depth - c * v.dot(&normal)).max(0.0);
    normal * magnitude
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(z: f64) -> ObstacleRequest {
        ObstacleRequest::Plane {
            point: [0.0, 0.0, z],
            normal: [0.0, 0.0, 1.0],
            stiffness: 20_000.0,
            damping: 0.0,
        }
    }

    #[test]
    fn plane_pushes_only_when_penetrated() {
        let p = Vector3::new(0.0, 0.0, 0.49);
        let f = contact_force(&plane(0.5), &p, &Vector3::zeros());
        assert!((f.z - 200.0).abs() < 1e-6, "{f}");
        assert_eq!(
            contact_force(&plane(0.4), &p, &Vector3::zeros()),
            Vector3::zeros()
        );
    }

    #[test]
    fn box_pushes_out_through_the_nearest_face() {
        let b = ObstacleRequest::Box {
            center: [0.0, 0.0, 0.0],
            half_extents: [0.1, 0.1, 0.1],
            stiffness: 1000.0,
            damping: 0.0,
        };
        let f = contact_force(&b, &Vector3::new(0.095, 0.0, 0.0), &Vector3::zeros());
        assert!((f.x - 5.0).abs() < 1e-9 && f.y == 0.0 && f.z == 0.0, "{f}");
        let outside = contact_force(&b, &Vector3::new(0.2, 0.0, 0.0), &Vector3::zeros());
        assert_eq!(outside, Vector3::zeros());
    }

    #[test]
    fn a_vertical_force_maps_through_the_jacobian_and_expires() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        let q = vec![0.0, 0.3, 0.5, 0.0, 0.4, 0.0];
        let mut env = Environment::new();
        env.add_force(
            ForceRequest {
                link: "flange".into(),
                force: [0.0, 0.0, -10.0],
                torque: [0.0; 3],
                duration_s: 1.0,
            },
            0.0,
        )
        .unwrap();
        let mut tau = vec![0.0; 6];
        env.joint_torques(&a, &q, &[0.0; 6], 0.5, &mut tau);
        // Virtual work: τ·δq equals F·δp for a small joint motion.
        let dq = [1e-6, -2e-6, 1.5e-6, 0.0, 1e-6, 0.0];
        let q2: Vec<f64> = q.iter().zip(dq).map(|(a, b)| a + b).collect();
        let dp = a.fk(&q2).translation.vector - a.fk(&q).translation.vector;
        let work_joint: f64 = tau.iter().zip(dq).map(|(t, d)| t * d).sum();
        assert!(
            (work_joint - (-10.0 * dp.z)).abs() < 1e-9,
            "{work_joint} vs {}",
            -10.0 * dp.z
        );
        let mut later = vec![0.0; 6];
        env.joint_torques(&a, &q, &[0.0; 6], 1.5, &mut later);
        assert!(later.iter().all(|t| *t == 0.0));
        assert!(env.forces().is_empty());
    }

    #[test]
    fn bad_requests_are_refused() {
        let mut env = Environment::new();
        let bad = ForceRequest {
            link: "flange".into(),
            force: [0.0; 3],
            torque: [0.0; 3],
            duration_s: -1.0,
        };
        assert!(env.add_force(bad, 0.0).unwrap_err().contains("duration_s"));
        let zero_normal = ObstacleRequest::Plane {
            point: [0.0; 3],
            normal: [0.0; 3],
            stiffness: 1.0,
            damping: 1.0,
        };
        assert!(env.add_obstacle(zero_normal).is_err());
        assert!(env.is_empty());
        let id = env.add_obstacle(plane(0.0)).unwrap();
        assert!(env.remove_obstacle(id));
        assert!(!env.remove_obstacle(id));
    }
}
