//! The geometric Jacobian, manipulability and singularities of an assembly.

use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};
use serde::{Deserialize, Serialize};

use crate::assembly::{turn_z, Assembly, MAX_JOINTS};

/// A 6 × MAX_JOINTS Jacobian on the stack; columns past `dof()` are zero.
pub(crate) type StackJacobian = SMatrix<f64, 6, MAX_JOINTS>;

/// Why the arm is singular at a configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SingularityKind {
    /// Two turning axes lie on one line (θ5 = 0 on the paper's arm).
    WristAligned,
    /// The wrist centre is on the base axis, so the base angle is free.
    ShoulderOnBaseAxis,
    /// The elbow is stretched straight (or folded flat).
    StretchedElbow,
    /// The Jacobian loses rank for another reason.
    Other,
}

/// One singularity found at a configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Singularity {
    /// Which kind.
    pub kind: SingularityKind,
    /// The joints involved (indices from 0).
    pub joints: Vec<usize>,
    /// How close: 0 at the singularity (m or a sine, by kind).
    pub measure: f64,
}

impl Assembly {
    /// Flange pose and geometric Jacobian in one pass, without allocating.
    #[inline]
    pub(crate) fn pose_and_jacobian(
        &self,
        q: &[f64],
        jac: &mut StackJacobian,
    ) -> (Matrix3<f64>, Vector3<f64>) {
        let n = self.dof();
        let mut axes = [Vector3::zeros(); MAX_JOINTS];
        let mut origins = [Vector3::zeros(); MAX_JOINTS];
        let mut r = Matrix3::identity();
        let mut p = Vector3::zeros();
        for (i, (link, &qi)) in self.chain.iter().zip(q).enumerate() {
            p += r * link.pre_t;
            link.apply_pre(&mut r);
            if link.prismatic {
                p += r.column(2) * qi;
            } else {
                turn_z(&mut r, qi);
            }
            axes[i] = r.column(2).into_owned();
            origins[i] = p;
        }
        p += r * self.tool_t;
        r *= self.tool_r;
        for i in 0..n {
            let z = axes[i];
            if self.chain[i].prismatic {
                jac.fixed_view_mut::<3, 1>(0, i).copy_from(&z);
                jac.fixed_view_mut::<3, 1>(3, i).fill(0.0);
            } else {
                jac.fixed_view_mut::<3, 1>(0, i)
                    .copy_from(&z.cross(&(p - origins[i])));
                jac.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
            }
        }
        (r, p)
    }

    /// Geometric Jacobian (6 × dof) in the world frame at the flange
    /// origin: rows 0–2 linear velocity, rows 3–5 angular velocity.
    pub fn jacobian(&self, q: &[f64]) -> DMatrix<f64> {
        let mut j = StackJacobian::zeros();
        self.pose_and_jacobian(q, &mut j);
        DMatrix::from_fn(6, self.dof(), |r, c| j[(r, c)])
    }

    /// Yoshikawa's manipulability √det(J·Jᵀ) (√det(Jᵀ·J) below 6 joints).
    pub fn manipulability(&self, q: &[f64]) -> f64 {
        let j = self.jacobian(q);
        let g = if self.dof() >= 6 {
            &j * j.transpose()
        } else {
            j.transpose() * &j
        };
        g.determinant().max(0.0).sqrt()
    }

    /// The singularities at `q` within `tol` (m for distances, a sine for
    /// angles), each with its reason. Empty when the arm is regular.
    pub fn singularities(&self, q: &[f64], tol: f64) -> Vec<Singularity> {
        let frames = self.joint_frames(q);
        let n = frames.len();
        let mut out = Vec::new();
        let revolute = |i: usize| self.joints()[i].kind.is_revolute();
        // Two turning axes on one line: a wrist (or shoulder) alignment.
        for i in 0..n {
            for k in i + 1..n {
                if !(revolute(i) && revolute(k)) {
                    continue;
                }
                let (zi, zk) = (frames[i].0.column(2), frames[k].0.column(2));
                let d = frames[k].1 - frames[i].1;
                let m = zi.cross(&zk).norm().max(zi.cross(&d).norm());
                if m < tol {
                    out.push(Singularity {
                        kind: SingularityKind::WristAligned,
                        joints: vec![i, k],
                        measure: m,
                    });
                }
            }
        }
        // The point the position part of IK places: the wrist centre of a
        // spherical wrist, else the flange.
        let wrist = self
            .wrist_centre(q)
            .unwrap_or_else(|| self.fk(q).translation.vector);
        if n >= 2 && revolute(0) {
            let z = frames[0].0.column(2).into_owned();
            let d = wrist - frames[0].1;
            let off = (d - z * z.dot(&d)).norm();
            if off < tol {
                out.push(Singularity {
                    kind: SingularityKind::ShoulderOnBaseAxis,
                    joints: vec![0],
                    measure: off,
                });
            }
        }
        // Two parallel neighbouring axes with the wrist in line: the elbow
        // is stretched or folded.
        for i in 0..n.saturating_sub(1) {
            if !(revolute(i) && revolute(i + 1)) {
                continue;
            }
            let (zi, zk) = (
                frames[i].0.column(2).into_owned(),
                frames[i + 1].0.column(2).into_owned(),
            );
            if zi.cross(&zk).norm() > 1e-9 {
                continue;
            }
            let perp = |v: Vector3<f64>| v - zi * zi.dot(&v);
            let upper = perp(frames[i + 1].1 - frames[i].1);
            let fore = perp(wrist - frames[i + 1].1);
            if upper.norm() < 1e-9 || fore.norm() < 1e-9 {
                continue;
            }
            let s = upper.cross(&fore).norm() / (upper.norm() * fore.norm());
            if s < tol {
                out.push(Singularity {
                    kind: SingularityKind::StretchedElbow,
                    joints: vec![i, i + 1],
                    measure: s,
                });
            }
        }
        if out.is_empty() && self.dof() >= 6 {
            let sv = self.jacobian(q).singular_values();
            let min = sv.iter().cloned().fold(f64::INFINITY, f64::min);
            if min < tol {
                out.push(Singularity {
                    kind: SingularityKind::Other,
                    joints: Vec::new(),
                    measure: min,
                });
            }
        }
        out
    }

    /// Where the last three turning axes meet, if they do (a spherical wrist).
    pub fn wrist_centre(&self, q: &[f64]) -> Option<Vector3<f64>> {
        let n = self.dof();
        if n < 3 || !(n - 3..n).all(|i| self.joints()[i].kind.is_revolute()) {
            return None;
        }
        let frames = self.joint_frames(q);
        let line = |i: usize| (frames[i].1, frames[i].0.column(2).into_owned());
        crate::planes::meet(&[line(n - 3), line(n - 2), line(n - 1)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobian_matches_finite_differences() {
        for name in Assembly::builtin_names() {
            let a = Assembly::builtin(name).unwrap();
            let q: Vec<f64> = (0..a.dof()).map(|i| 0.3 + 0.4 * i as f64).collect();
            let j = a.jacobian(&q);
            let x0 = a.fk(&q);
            for i in 0..a.dof() {
                let h = 1e-7;
                let mut qp = q.clone();
                qp[i] += h;
                let x1 = a.fk(&qp);
                let v = (x1.translation.vector - x0.translation.vector) / h;
                let w = (x1.rotation * x0.rotation.inverse()).scaled_axis() / h;
                assert!(
                    (v - j.fixed_view::<3, 1>(0, i)).norm() < 1e-5,
                    "{name} v{i}"
                );
                assert!(
                    (w - j.fixed_view::<3, 1>(3, i)).norm() < 1e-5,
                    "{name} w{i}"
                );
            }
        }
    }

    #[test]
    fn paper_arm_singularities_have_their_reasons() {
        let a = Assembly::builtin("paper-6dof").unwrap();
        let kinds = |q: &[f64]| {
            a.singularities(q, 1e-6)
                .iter()
                .map(|s| s.kind)
                .collect::<Vec<_>>()
        };
        // Regular pose.
        assert!(kinds(&[0.1, -0.5, 1.0, 0.3, 0.7, 0.2]).is_empty());
        assert!(a.manipulability(&[0.1, -0.5, 1.0, 0.3, 0.7, 0.2]) > 1e-3);
        // θ5 = 0: joints 4 and 6 line up.
        assert!(kinds(&[0.1, -0.5, 1.0, 0.3, 0.0, 0.2]).contains(&SingularityKind::WristAligned));
        // Straight up: wrist centre on the base axis, elbow stretched.
        let up = kinds(&[
            0.0,
            -std::f64::consts::FRAC_PI_2,
            std::f64::consts::FRAC_PI_2,
            0.0,
            0.4,
            0.0,
        ]);
        assert!(up.contains(&SingularityKind::ShoulderOnBaseAxis), "{up:?}");
        assert!(up.contains(&SingularityKind::StretchedElbow), "{up:?}");
        assert!(a.manipulability(&[0.0, -1.2, std::f64::consts::FRAC_PI_2, 0.0, 0.5, 0.0]) < 1e-9);
    }
}
