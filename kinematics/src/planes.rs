//! Configuration planes: the analytic IK the paper derives, found from an assembly's axes.
//!
//! Two chain shapes are recognised from the joint axes at θ = 0, whatever
//! the assembly is called:
//! - a turning joint, then a plane of two parallel turning joints, then a
//!   spherical wrist (paper-6dof and any arm like it): every pose, up to 8
//!   solutions (shoulder × elbow × wrist);
//! - a turning joint, then a plane of three parallel turning joints,
//!   optionally a roll joint whose axis runs through the flange (ref-4dof,
//!   ref-5dof): the reduced task of position plus tool pitch (plus roll).
//!
//! Each plane's rotations are matched first (attitude matching), then the
//! plane's two-link triangle places the matching point (position matching),
//! using the subproblems of [`crate::subproblems`].

use nalgebra::{Matrix3, Vector3};

use crate::assembly::Assembly;
use crate::subproblems::{rot, rotation, sp1, sp2, sp3, sp4};

/// Where two or more lines `(point, unit direction)` meet, if they do.
pub(crate) fn meet(lines: &[(Vector3<f64>, Vector3<f64>)]) -> Option<Vector3<f64>> {
    let (p0, d0) = lines[0];
    let (p1, d1) = lines[1];
    let n = d0.cross(&d1);
    if n.norm() < 1e-9 {
        return None;
    }
    // Closest point on line 0 to line 1.
    let t = (p1 - p0).cross(&d1).dot(&n) / n.norm_squared();
    let x = p0 + d0 * t;
    let on = |(p, d): &(Vector3<f64>, Vector3<f64>)| {
        let v = x - p;
        (v - d * d.dot(&v)).norm() < 1e-9
    };
    lines.iter().all(on).then_some(x)
}

/// A joint's axis and a point on it at θ = 0, in the world.
type Axis = (Vector3<f64>, Vector3<f64>);

/// The shape an assembly's IK decomposes into.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Decomposition {
    /// Base turn, a plane of two parallel joints, a spherical wrist.
    SphericalWrist(SphericalWrist),
    /// Base turn and a plane of three parallel joints, optional roll.
    Planar(Planar),
}

/// The paper's R·(S S)·(R S)·R structure, in product-of-exponentials form.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SphericalWrist {
    h: [Vector3<f64>; 6],
    p01: Vector3<f64>,
    p12: Vector3<f64>,
    p23: Vector3<f64>,
    p34: Vector3<f64>,
    p6t: Vector3<f64>,
    r_home: Matrix3<f64>,
    /// Lateral offset of the wrist centre from the arm plane.
    d: f64,
    /// Sign of joint 3's axis against joint 2's.
    s12: f64,
    /// A unit vector across the flange roll axis.
    u: Vector3<f64>,
}

/// R·(S S S)·[R]: position, tool pitch and, with the roll joint, roll.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Planar {
    h: [Vector3<f64>; 5],
    roll: bool,
    p01: Vector3<f64>,
    p12: Vector3<f64>,
    p23: Vector3<f64>,
    p34: Vector3<f64>,
    p4t: Vector3<f64>,
    /// Sign of joints 3 and 4's axes against joint 2's.
    s3: f64,
    s4: f64,
    /// The tool axis whose pitch the plane controls, world, at θ = 0.
    a_home: Vector3<f64>,
    r_home: Matrix3<f64>,
    d: f64,
}

/// One candidate from an analytic solver, before verification.
pub(crate) type Candidate = [f64; 8];

/// Up to 8 candidates on the stack (the most either shape gives).
pub(crate) struct Candidates {
    pub(crate) items: [Candidate; 8],
    pub(crate) len: usize,
}

impl Candidates {
    pub(crate) fn new() -> Candidates {
        Candidates {
            items: [[0.0; 8]; 8],
            len: 0,
        }
    }

    fn push(&mut self, c: Candidate) {
        if self.len < self.items.len() {
            self.items[self.len] = c;
            self.len += 1;
        }
    }

    pub(crate) fn as_slice(&self) -> &[Candidate] {
        &self.items[..self.len]
    }
}

fn parallel(a: &Vector3<f64>, b: &Vector3<f64>) -> bool {
    a.cross(b).norm() < 1e-9
}

/// A unit vector across `k`.
fn across(k: &Vector3<f64>) -> Vector3<f64> {
    let t = if k.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    k.cross(&t).normalize()
}

impl Decomposition {
    /// Recognises a decomposition from the assembly's axes, or `None`.
    pub(crate) fn find(asm: &Assembly) -> Option<Decomposition> {
        let n = asm.dof();
        if !asm.joints().iter().all(|j| j.kind.is_revolute()) {
            return None;
        }
        let zero = vec![0.0; n];
        let axes: Vec<Axis> = asm
            .joint_frames(&zero)
            .iter()
            .map(|(r, p)| (r.column(2).into_owned(), *p))
            .collect();
        let home = asm.fk_parts(&zero);
        match n {
            6 => SphericalWrist::find(&axes, home).map(Decomposition::SphericalWrist),
            4 | 5 => Planar::find(&axes, home).map(Decomposition::Planar),
            _ => None,
        }
    }

    /// Every candidate for the target, seeded for free angles.
    pub(crate) fn solve(
        &self,
        r: &Matrix3<f64>,
        p: &Vector3<f64>,
        seed: &[f64],
        out: &mut Candidates,
    ) {
        match self {
            Decomposition::SphericalWrist(s) => s.solve(r, p, seed, out),
            Decomposition::Planar(s) => s.solve(r, p, seed, out),
        }
    }

    /// The components of the pose the decomposition honours.
    pub(crate) fn task(&self) -> crate::ik::Task {
        match self {
            Decomposition::SphericalWrist(_) => crate::ik::Task::FullPose,
            Decomposition::Planar(p) if p.roll => crate::ik::Task::PositionPitchRoll,
            Decomposition::Planar(_) => crate::ik::Task::PositionPitch,
        }
    }
}

impl SphericalWrist {
    fn find(
        axes: &[Axis],
        (r_home, p_home): (Matrix3<f64>, Vector3<f64>),
    ) -> Option<SphericalWrist> {
        let h: [Vector3<f64>; 6] = std::array::from_fn(|i| axes[i].0);
        let o: [Vector3<f64>; 6] = std::array::from_fn(|i| axes[i].1);
        let w = meet(&[(o[3], h[3]), (o[4], h[4]), (o[5], h[5])])?;
        if !parallel(&h[1], &h[2]) || parallel(&h[0], &h[1]) {
            return None;
        }
        let (p12, p23, p34) = (o[1] - o[0], o[2] - o[1], w - o[2]);
        Some(SphericalWrist {
            h,
            p01: o[0],
            p12,
            p23,
            p34,
            p6t: p_home - w,
            r_home,
            d: h[1].dot(&(p12 + p23 + p34)),
            s12: h[2].dot(&h[1]).signum(),
            u: across(&h[5]),
        })
    }

    fn solve(&self, r: &Matrix3<f64>, p: &Vector3<f64>, seed: &[f64], out: &mut Candidates) {
        let h = &self.h;
        let rt = r * self.r_home.transpose();
        let p16 = p - rt * self.p6t - self.p01;
        // Plane 1's attitude about the base: the wrist centre must lie in
        // the plane the parallel joints move in.
        let q0s = match sp4(&h[1], &h[0], &p16, self.d) {
            Some((t, k, _)) => (t, k),
            // Wrist centre on the base axis: keep the seed's base angle.
            None => ([-seed[0], 0.0], 1),
        };
        for &t0 in &q0s.0[..q0s.1] {
            let q0 = -t0;
            let v = rot(&h[0], -q0, &p16) - self.p12;
            let r0t = rotation(&h[0], -q0) * rt;
            // Position matching in plane 1: the elbow triangle.
            let Some((q2s, k2, _)) = sp3(&h[2], &self.p34, &(-self.p23), v.norm()) else {
                continue;
            };
            for &q2 in &q2s[..k2] {
                let reach = self.p23 + rot(&h[2], q2, &self.p34);
                let q1 = sp1(&h[1], &reach, &v).unwrap_or(seed[1]);
                // Joints 2 and 3 are parallel: one turn of their sum.
                let r36 = rotation(&h[1], -(q1 + self.s12 * q2)) * r0t;
                // Attitude matching in plane 2 and the flange roll.
                let target = r36 * h[5];
                let (pairs, count) = match sp2(&(-h[3]), &target, &h[4], &h[5]) {
                    Some(found) => found,
                    None => {
                        // Wrist aligned (θ5 = 0): keep the seed's forearm roll.
                        let q3 = seed[3];
                        let q4 = sp1(&h[4], &h[5], &rot(&h[3], -q3, &target)).unwrap_or(seed[4]);
                        ([(q3, q4); 2], 1)
                    }
                };
                let w = r36 * self.u;
                for &(q3, q4) in &pairs[..count] {
                    let w = rot(&h[4], -q4, &rot(&h[3], -q3, &w));
                    let q5 = sp1(&h[5], &self.u, &w).unwrap_or(seed[5]);
                    out.push([q0, q1, q2, q3, q4, q5, 0.0, 0.0]);
                }
            }
        }
    }
}

impl Planar {
    fn find(axes: &[Axis], (r_home, p_home): (Matrix3<f64>, Vector3<f64>)) -> Option<Planar> {
        let n = axes.len();
        let h: [Vector3<f64>; 5] =
            std::array::from_fn(|i| axes.get(i).map_or(Vector3::zeros(), |a| a.0));
        let o: [Vector3<f64>; 5] =
            std::array::from_fn(|i| axes.get(i).map_or(Vector3::zeros(), |a| a.1));
        if parallel(&h[0], &h[1]) || !parallel(&h[1], &h[2]) || !parallel(&h[1], &h[3]) {
            return None;
        }
        let roll = n == 5;
        let a_home = if roll {
            // The roll axis must carry the flange point and lie in the plane.
            let v = p_home - o[4];
            if (v - h[4] * h[4].dot(&v)).norm() > 1e-9 || h[4].dot(&h[1]).abs() > 1e-9 {
                return None;
            }
            h[4]
        } else {
            let z = r_home.column(2).into_owned();
            let a = z - h[1] * h[1].dot(&z);
            if a.norm() < 1e-6 {
                return None;
            }
            a.normalize()
        };
        let (p12, p23, p34, p4t) = (o[1] - o[0], o[2] - o[1], o[3] - o[2], p_home - o[3]);
        Some(Planar {
            h,
            roll,
            p01: o[0],
            p12,
            p23,
            p34,
            p4t,
            s3: h[2].dot(&h[1]).signum(),
            s4: h[3].dot(&h[1]).signum(),
            a_home,
            r_home,
            d: h[1].dot(&(p12 + p23 + p34 + p4t)),
        })
    }

    fn solve(&self, r: &Matrix3<f64>, p: &Vector3<f64>, seed: &[f64], out: &mut Candidates) {
        let h = &self.h;
        let a_t = r * self.r_home.transpose() * self.a_home;
        let p1 = p - self.p01;
        let q0s = match sp4(&h[1], &h[0], &p1, self.d) {
            Some((t, k, _)) => (t, k),
            None => ([-seed[0], 0.0], 1),
        };
        for &t0 in &q0s.0[..q0s.1] {
            let q0 = -t0;
            // Attitude matching in the plane: the pitch angle it can give.
            let a_local = rot(&h[0], -q0, &a_t);
            let phi = sp1(&h[1], &self.a_home, &a_local)
                .unwrap_or(seed[1] + self.s3 * seed[2] + self.s4 * seed[3]);
            let v = rot(&h[0], -q0, &p1) - rot(&h[1], phi, &self.p4t) - self.p12;
            let Some((q2s, k2, _)) = sp3(&h[2], &self.p34, &(-self.p23), v.norm()) else {
                continue;
            };
            for &q2 in &q2s[..k2] {
                let reach = self.p23 + rot(&h[2], q2, &self.p34);
                let q1 = sp1(&h[1], &reach, &v).unwrap_or(seed[1]);
                let q3 = self.s4 * (phi - q1 - self.s3 * q2);
                let mut c = [q0, q1, q2, q3, 0.0, 0.0, 0.0, 0.0];
                if self.roll {
                    let r4 = (rotation(&h[0], q0) * rotation(&h[1], phi)).transpose()
                        * r
                        * self.r_home.transpose();
                    let u = across(&h[4]);
                    c[4] = sp1(&h[4], &u, &(r4 * u)).unwrap_or(seed[4]);
                }
                out.push(c);
            }
        }
    }
}
