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
use crate::subproblems::{
    phase, rot, rotation, sp1, sp3, sp4, trig_pairs, unit_lanes, Angle, Pending, UnitAxis, EPS,
};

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
// One per assembly, so the variants' sizes do not matter, and unboxed the
// hot path reads the spherical wrist without following a pointer.
#[allow(clippy::large_enum_variant)]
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
    /// The same axes with their shapes, for the turns of [`Self::solve`].
    ax: [UnitAxis; 6],
    p01: Vector3<f64>,
    p12: Vector3<f64>,
    p23: Vector3<f64>,
    p34: Vector3<f64>,
    p6t: Vector3<f64>,
    r_home: Matrix3<f64>,
    /// `r_home` is the identity (the flange frame is clocked to the
    /// world's at θ = 0, as paper-6dof's is): no product to take.
    home_identity: bool,
    /// Lateral offset of the wrist centre from the arm plane.
    d: f64,
    /// Sign of joint 3's axis against joint 2's.
    s12: f64,
    /// `h2·h1`, the shoulder's tilt against the base axis.
    h10: f64,
    /// A unit vector across the flange roll axis.
    u: UnitAxis,
    /// The elbow triangle's fixed part (subproblem 3 on joint 3), if the
    /// forearm does not lie on joint 3's axis.
    elbow: Option<Elbow>,
    /// The wrist's fixed part (subproblem 2 on joints 4 and 5).
    wrist: Wrist,
    /// The wrist's second solution is the flip (θ4 + π, −θ5, θ6 + π) of
    /// the first: joint 5 is square to joints 4 and 6, which are in line
    /// at θ = 0.
    flip: bool,
    /// Tests: take the closed form's angles one at a time with the
    /// scalar `atan2`, as before the batches.
    #[cfg(test)]
    scalar_atan2: bool,
}

/// `a·cos θ + b·sin θ = c0 − ‖v‖²/2` for joint 3's angle θ: everything but
/// the distance `‖v‖` from the shoulder to the wrist centre is fixed.
#[derive(Debug, Clone, PartialEq)]
struct Elbow {
    /// `√(a² + b²)`.
    r: f64,
    /// The phase `atan2(b, a)` with its sine and cosine.
    phi: Angle,
    /// The constant part of the right-hand side.
    c0: f64,
}

/// Subproblem 2 for `rot(−h4, θ4)·t = rot(h5, θ5)·h6`: the parts that do
/// not depend on the target direction `t`.
#[derive(Debug, Clone, PartialEq)]
struct Wrist {
    /// `k1 = −h4`.
    k1: UnitAxis,
    /// `k2 = h5`.
    k2: UnitAxis,
    /// `k1·k2`.
    mu: f64,
    /// `1/(1 − mu²)`, so that the wrist multiplies instead of dividing.
    inv_s2: f64,
    /// `k2·h6`.
    a2: f64,
    /// `k1 × k2`.
    n: Vector3<f64>,
    /// `1/‖n‖²`.
    inv_n2: f64,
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

/// The most joints an analytic decomposition has (a spherical wrist's 6).
pub(crate) const MAX_ANALYTIC: usize = 6;

/// One candidate from an analytic solver, before verification.
pub(crate) type Candidate = [f64; MAX_ANALYTIC];

/// A candidate's `(sin θ, cos θ)` per joint: the pair each angle was
/// taken from (`θ = atan2(s, c)`, or a sum of such angles whose pair
/// follows by the angle-sum identities, or a flip by π and a sign). The
/// FK check evaluates the chain over these.
pub(crate) type Pairs = [(f64, f64); MAX_ANALYTIC];

/// Up to 8 candidates on the stack (the most either shape gives).
pub(crate) struct Candidates {
    pub(crate) items: [Candidate; 8],
    /// `sc[k][i]`: the sine and cosine of `items[k][i]`.
    pub(crate) sc: [Pairs; 8],
    pub(crate) len: usize,
}

impl Candidates {
    pub(crate) fn new() -> Candidates {
        Candidates {
            // Zeros, a plain clear (only pushed entries are read).
            items: [[0.0; MAX_ANALYTIC]; 8],
            sc: [[(0.0, 0.0); MAX_ANALYTIC]; 8],
            len: 0,
        }
    }

    fn push(&mut self, c: Candidate, sc: Pairs) {
        if self.len < self.items.len() {
            self.items[self.len] = c;
            self.sc[self.len] = sc;
            self.len += 1;
        }
    }

    /// A candidate whose pairs the solver did not carry: they are taken
    /// from the angles.
    fn push_angles(&mut self, c: Candidate) {
        let mut sc = [(0.0, 1.0); MAX_ANALYTIC];
        for (pair, &q) in sc.iter_mut().zip(&c) {
            *pair = crate::trig::sin_cos(q);
        }
        self.push(c, sc);
    }

    pub(crate) fn as_slice(&self) -> &[Candidate] {
        &self.items[..self.len]
    }

    /// Test hook: corrupts candidate `k`'s joint `i` by `by` rad, angle
    /// and pair alike (what a wrong closed form would give).
    #[cfg(test)]
    pub(crate) fn corrupt(&mut self, k: usize, i: usize, by: f64) {
        self.items[k][i] += by;
        self.sc[k][i] = crate::trig::sin_cos(self.items[k][i]);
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

    /// How many leading joints the candidates of one arm configuration
    /// share ([`Decomposition::solve`] gives them grouped by these).
    pub(crate) fn arm_joints(&self) -> usize {
        match self {
            Decomposition::SphericalWrist(_) => 3,
            Decomposition::Planar(_) => 1,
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
        // Axes along coordinate axes to 1e-12 are snapped to them, so
        // that the specialised turns and the vectors agree exactly.
        let ax: [UnitAxis; 6] = std::array::from_fn(|i| UnitAxis::new(axes[i].0));
        let h: [Vector3<f64>; 6] = std::array::from_fn(|i| ax[i].v);
        let o: [Vector3<f64>; 6] = std::array::from_fn(|i| axes[i].1);
        let w = meet(&[(o[3], h[3]), (o[4], h[4]), (o[5], h[5])])?;
        if !parallel(&h[1], &h[2]) || parallel(&h[0], &h[1]) {
            return None;
        }
        let (p12, p23, p34) = (o[1] - o[0], o[2] - o[1], w - o[2]);
        // Subproblem 3's fixed part for ‖rot(h3, θ)·p34 + p23‖ = ‖v‖.
        let p34p = p34 - h[2] * h[2].dot(&p34);
        let (phi, r) = phase(-p23.dot(&p34p), -p23.dot(&h[2].cross(&p34)));
        let elbow = (r >= EPS).then(|| Elbow {
            r,
            phi,
            c0: (p34.norm_squared() + p23.norm_squared()) / 2.0 + p23.dot(&h[2]) * h[2].dot(&p34),
        });
        let (k1, k2) = (-h[3], h[4]);
        let mu = k1.dot(&k2);
        let n = k1.cross(&k2);
        let square = |a: &Vector3<f64>, b: &Vector3<f64>| a.dot(b).abs() < 1e-12;
        Some(SphericalWrist {
            h,
            ax,
            p01: o[0],
            p12,
            p23,
            p34,
            p6t: p_home - w,
            r_home,
            home_identity: r_home == Matrix3::identity(),
            d: h[1].dot(&(p12 + p23 + p34)),
            s12: h[2].dot(&h[1]).signum(),
            h10: h[1].dot(&h[0]),
            u: UnitAxis::new(across(&h[5])),
            elbow,
            wrist: Wrist {
                k1: UnitAxis::new(k1),
                k2: UnitAxis::new(k2),
                mu,
                inv_s2: 1.0 / (1.0 - mu * mu),
                a2: k2.dot(&h[5]),
                n,
                inv_n2: 1.0 / n.norm_squared(),
            },
            flip: square(&h[3], &h[4]) && square(&h[4], &h[5]) && parallel(&h[3], &h[5]),
            #[cfg(test)]
            scalar_atan2: false,
        })
    }

    /// Every candidate, computing each trigonometric function once: the
    /// sines and cosines of the later steps come from the earlier ones by
    /// angle-sum identities and from the subproblems' own square roots,
    /// and the wrist flip is free where the wrist allows it.
    fn solve(&self, r: &Matrix3<f64>, p: &Vector3<f64>, seed: &[f64], out: &mut Candidates) {
        let (h, ax) = (&self.h, &self.ax);
        let Some(elbow) = &self.elbow else {
            return;
        };
        let rt = if self.home_identity {
            *r
        } else {
            r * self.r_home.transpose()
        };
        let p16 = p - rt * self.p6t - self.p01;
        // The wrist only needs two directions of the remaining rotation
        // R36 = rot(h2, −σ)·rot(h1, θ)·rt: turning the vectors is cheaper
        // than multiplying matrices.
        let (t6, u6) = (ax[5].through(&rt), self.u.through(&rt));
        // Plane 1's attitude about the base: the wrist centre must lie in
        // the plane the parallel joints move in (subproblem 4).
        let h0p = ax[0].dot(&p16);
        let pp = p16 - h[0] * h0p;
        let (a0, b0) = (ax[1].dot(&pp), ax[1].dot(&h[0].cross(&p16)));
        let r0 = (a0 * a0 + b0 * b0).sqrt();
        let inv0 = if r0 > 0.0 { 1.0 / r0 } else { 0.0 };
        let c0 = self.d - self.h10 * h0p;
        // Every angle below is `atan2` of a pair the closed form finds
        // (or a sum of such), and no step needs the angle itself, only
        // its sine and cosine: each pass collects its pairs and takes
        // their `atan2` together, several lanes per instruction.
        let (t0s, k0) = match trig_pairs(r0, (b0 * inv0, a0 * inv0), c0) {
            Some((sc, k, (dy, dx))) => {
                let [phi0, d0] = self.atan2s([b0, dy], [a0, dx]);
                (
                    [(phi0 + d0, sc[0].0, sc[0].1), (phi0 - d0, sc[1].0, sc[1].1)],
                    k,
                )
            }
            None => {
                // Wrist centre on the base axis: keep the seed's base angle.
                let (s, c) = crate::trig::sin_cos(-seed[0]);
                ([(-seed[0], s, c); 2], 1)
            }
        };
        // The arm configurations (shoulder × elbow, at most 4), then each
        // one's wrist, in separate passes: one configuration is a long
        // chain of dependent steps, and passes let the processor overlap
        // the configurations' chains instead of running them one by one.
        // Each shoulder: the wrist centre and the two wrist directions
        // after the base turn, and the elbow angles (φ ± δ, δ per shoulder).
        let mut elbows = [(
            (-0.0, 0.0, 1.0),
            Vector3::zeros(),
            Vector3::zeros(),
            Vector3::zeros(),
            (0.0, 0.0, 1.0),
        ); 4];
        let mut count = 0;
        let (mut dy, mut dx) = ([0.0; 2], [1.0; 2]);
        // Which shoulder's δ each configuration takes, and its sign.
        let mut delta = [(0, 1.0); 4];
        for (m, &(t0, s0, c0)) in t0s[..k0].iter().enumerate() {
            let v = ax[0].rot(s0, c0, &p16) - self.p12;
            let (t1, u1) = (ax[0].rot(s0, c0, &t6), ax[0].rot(s0, c0, &u6));
            // Position matching in plane 1: the elbow triangle.
            let (phi, half) = ((elbow.phi.1, elbow.phi.2), v.norm_squared() / 2.0);
            let Some((q2s, k2, (y, x))) = trig_pairs(elbow.r, phi, elbow.c0 - half) else {
                continue;
            };
            (dy[m], dx[m]) = (y, x);
            for (j, &(s2, c2)) in q2s[..k2].iter().enumerate() {
                elbows[count] = ((t0, s0, c0), v, t1, u1, (0.0, s2, c2));
                delta[count] = (m, if j == 0 { 1.0 } else { -1.0 });
                count += 1;
            }
        }
        let d2 = self.atan2s(dy, dx);
        for (e, &(m, sign)) in elbows[..count].iter_mut().zip(&delta) {
            e.4 .0 = elbow.phi.0 + sign * d2[m];
        }
        // Each configuration's shoulder angle (subproblem 1), its angle,
        // sine and cosine taken for all at once, then the wrist's two
        // directions after the arm.
        let (mut y1, mut x1, mut n1) = ([0.0; 4], [1.0; 4], [1.0; 4]);
        let mut solved1 = [false; 4];
        for (i, &(_, v, _, _, (_, s2, c2))) in elbows[..count].iter().enumerate() {
            let reach = self.p23 + ax[2].rot(s2, c2, &self.p34);
            if let Some((y, x, n)) = ax[1].sp1_yx(&reach, &v) {
                (y1[i], x1[i], n1[i], solved1[i]) = (y, x, n, true);
            }
        }
        let ((s1s, c1s), q1s) = (unit_lanes(&y1, &x1, &n1), self.atan2s(y1, x1));
        let mut arms = [(Vector3::zeros(), Vector3::zeros(), [(0.0, 0.0, 1.0); 3]); 4];
        for (i, (&((t0, s0, c0), _, t1, u1, q2), arm)) in
            elbows[..count].iter().zip(&mut arms).enumerate()
        {
            let (_, s2, c2) = q2;
            let q1 = if solved1[i] {
                (q1s[i], s1s[i], c1s[i])
            } else {
                let (s, c) = crate::trig::sin_cos(seed[1]);
                (seed[1], s, c)
            };
            let (_, s1, c1) = q1;
            // Joints 2 and 3 are parallel: one turn of their sum, whose
            // sine and cosine follow from theirs.
            let s2s = self.s12 * s2;
            let (ss, cs) = (s1 * c2 + c1 * s2s, c1 * c2 - s1 * s2s);
            let target = ax[1].rot(-ss, cs, &t1);
            let w0 = ax[1].rot(-ss, cs, &u1);
            // θ1 = −t0: its sine changes sign.
            *arm = (target, w0, [(-t0, -s0, c0), q1, q2]);
        }
        // Every configuration's wrist pairs (θ4, θ5), their angles, sines
        // and cosines in one batch: lane `8·j + 2·i + m` is configuration
        // i's pair j's joint 4 + m. With the free flip each configuration
        // has one pair, and only the first half is taken.
        let mut pairs = [WristPairs::NONE; 4];
        let (mut yw, mut xw, mut nw) = ([0.0; 16], [1.0; 16], [1.0; 16]);
        for (i, (arm, pair)) in arms[..count].iter().zip(&mut pairs).enumerate() {
            *pair = self.wrist_pairs(&arm.0, seed);
            for (j, p) in pair.pending.iter().enumerate() {
                for (m, &(y, x, n)) in p.iter().enumerate() {
                    let l = 8 * j + 2 * i + m;
                    (yw[l], xw[l], nw[l]) = (y, x, n);
                }
            }
        }
        let [qw, sw, cw] = self.take::<16, 8>(&yw, &xw, &nw, self.flip);
        for (i, pair) in pairs[..count].iter_mut().enumerate() {
            if pair.taken {
                continue;
            }
            for (j, (q3, q4)) in pair.angles.iter_mut().enumerate() {
                let l = 8 * j + 2 * i;
                *q3 = (qw[l], sw[l], cw[l]);
                *q4 = (qw[l + 1], sw[l + 1], cw[l + 1]);
            }
        }
        // The flange roll of every configuration's pairs (subproblem 1
        // that takes `u` to `w0` after the arm and the pair's turns), in
        // one batch: lane `4·j + i` is configuration i's pair j.
        let (mut y5, mut x5, mut n5) = ([0.0; 8], [1.0; 8], [1.0; 8]);
        let mut solved5 = [false; 8];
        for (i, (arm, pair)) in arms[..count].iter().zip(&pairs).enumerate() {
            for (j, &((_, s3, c3), (_, s4, c4))) in pair.angles[..pair.count].iter().enumerate() {
                let w = ax[4].rot(-s4, c4, &ax[3].rot(-s3, c3, &arm.1));
                if let Some((y, x, n)) = ax[5].sp1_yx(&self.u.v, &w) {
                    let l = 4 * j + i;
                    (y5[l], x5[l], n5[l], solved5[l]) = (y, x, n, true);
                }
            }
        }
        let [q5s, s5s, c5s] = self.take::<8, 4>(&y5, &x5, &n5, self.flip);
        let mut rolls = [[(0.0, 0.0, 1.0); 2]; 4];
        for (i, (pair, roll)) in pairs[..count].iter().zip(&mut rolls).enumerate() {
            for (j, r) in roll[..pair.count].iter_mut().enumerate() {
                let l = 4 * j + i;
                *r = if solved5[l] {
                    (q5s[l], s5s[l], c5s[l])
                } else {
                    let (s, c) = crate::trig::sin_cos(seed[5]);
                    (seed[5], s, c)
                };
            }
        }
        for ((arm, pair), roll) in arms[..count].iter().zip(&pairs).zip(&rolls) {
            for (&angles, &q5) in pair.angles[..pair.count].iter().zip(roll) {
                Self::push(arm.2, angles, q5, pair.flip, out);
            }
        }
    }

    /// `atan2` of each lane: [`crate::trig::atan2_lanes`], or in tests
    /// that ask for it the scalar `atan2` the closed form used before the
    /// batches, to compare the two.
    #[inline(always)]
    fn atan2s<const N: usize>(&self, y: [f64; N], x: [f64; N]) -> [f64; N] {
        #[cfg(test)]
        if self.scalar_atan2 {
            return std::array::from_fn(|i| crate::trig::atan2(y[i], x[i]));
        }
        crate::trig::atan2_lanes(y, x)
    }

    /// The angles, sines and cosines of pending lanes ([`Pending`]), all
    /// `N`, or with `half` only the first `H = N/2` (the rest left 0).
    #[inline(always)]
    fn take<const N: usize, const H: usize>(
        &self,
        y: &[f64; N],
        x: &[f64; N],
        n: &[f64; N],
        half: bool,
    ) -> [[f64; N]; 3] {
        if half {
            let (y, x, n): ([f64; H], [f64; H], [f64; H]) = (first(y), first(x), first(n));
            let (s, c) = unit_lanes(&y, &x, &n);
            let q = self.atan2s(y, x);
            let mut out = [[0.0; N]; 3];
            for (o, h) in out.iter_mut().zip([q, s, c]) {
                o[..H].copy_from_slice(&h);
            }
            out
        } else {
            self.take_all(y, x, n)
        }
    }

    /// [`Self::take`] of all `N` lanes: the wrist without the free flip.
    /// Out of line, so that the flip's path (paper-6dof's) stays compact
    /// in the instruction cache.
    #[inline(never)]
    fn take_all<const N: usize>(&self, y: &[f64; N], x: &[f64; N], n: &[f64; N]) -> [[f64; N]; 3] {
        let (s, c) = unit_lanes(y, x, n);
        [self.atan2s(*y, *x), s, c]
    }

    /// The wrist's forearm and wrist angles for one arm configuration
    /// whose remaining rotation R36 takes the flange axis to `target`:
    /// attitude matching in plane 2 (subproblem 2). The angles come back
    /// pending (see [`WristPairs`]) unless the wrist is aligned.
    #[inline]
    fn wrist_pairs(&self, target: &Vector3<f64>, seed: &[f64]) -> WristPairs {
        let h = &self.h;
        let wr = &self.wrist;
        // Subproblem 2: rot(k1, θ4)·target = rot(k2, θ5)·h6.
        let a1 = wr.k1.dot(target);
        let alpha = (a1 - wr.mu * wr.a2) * wr.inv_s2;
        let beta = (wr.a2 - wr.mu * a1) * wr.inv_s2;
        let g2 = (target.norm_squared() - alpha * alpha - beta * beta - 2.0 * alpha * beta * wr.mu)
            * wr.inv_n2;
        let base = wr.k1.v * alpha + wr.k2.v * beta;
        let solve = |c: Vector3<f64>| self.wrist_angles(target, &c);
        // With the flip, the second pair is the first's mirror; else both
        // are solved (and either failing means a free angle).
        let mut flip = false;
        let found = if g2 <= EPS * EPS {
            solve(base).map(|one| ([one, one], 1))
        } else {
            let g = g2.sqrt();
            match solve(base + wr.n * g) {
                Some(one) if self.flip => {
                    flip = true;
                    Some(([one, one], 1))
                }
                Some(one) => solve(base - wr.n * g).map(|two| ([one, two], 2)),
                None => None,
            }
        };
        if let Some((p, count)) = found {
            return WristPairs {
                pending: [[p[0].0, p[0].1], [p[1].0, p[1].1]],
                count,
                flip,
                ..WristPairs::NONE
            };
        }
        // Wrist aligned (θ5 = 0): keep the seed's forearm roll.
        let (s3, c3) = crate::trig::sin_cos(seed[3]);
        let t = self.ax[3].rot(-s3, c3, target);
        let q4 = self.ax[4].sp1_sc(&h[5], &t).unwrap_or_else(|| {
            let (s, c) = crate::trig::sin_cos(seed[4]);
            (seed[4], s, c)
        });
        WristPairs {
            angles: [((seed[3], s3, c3), q4); 2],
            taken: true,
            ..WristPairs::NONE
        }
    }

    /// θ4 and θ5 that take `target` and h6 to `c` (subproblem 1 twice),
    /// their `atan2` still to take. Inlined: a call would spill every live
    /// register (none survive a call in the x86-64 ABI), once per arm
    /// configuration.
    #[inline(always)]
    fn wrist_angles(&self, target: &Vector3<f64>, c: &Vector3<f64>) -> Option<(Pending, Pending)> {
        let wr = &self.wrist;
        Some((wr.k1.sp1_yx(target, c)?, wr.k2.sp1_yx(&self.h[5], c)?))
    }

    /// The candidate of an arm configuration `arm` (its angles with their
    /// sines and cosines), a wrist pair and its flange roll, and with
    /// `flip` the flipped one. Each candidate goes out with the sine and
    /// cosine of every angle; the flip's follow by sign changes (θ + π
    /// negates both, −θ the sine).
    #[inline(always)]
    fn push(
        arm: [Angle; 3],
        ((q3, s3, c3), (q4, s4, c4)): (Angle, Angle),
        (q5, s5, c5): Angle,
        flip: bool,
        out: &mut Candidates,
    ) {
        let [(q0, s0, c0), (q1, s1, c1), (q2, s2, c2)] = arm;
        out.push(
            [q0, q1, q2, q3, q4, q5],
            [(s0, c0), (s1, c1), (s2, c2), (s3, c3), (s4, c4), (s5, c5)],
        );
        if flip {
            let pi = std::f64::consts::PI;
            out.push(
                [q0, q1, q2, q3 + pi, -q4, q5 + pi],
                [
                    (s0, c0),
                    (s1, c1),
                    (s2, c2),
                    (-s3, -c3),
                    (-s4, c4),
                    (-s5, -c5),
                ],
            );
        }
    }
}

/// The first half of a batch of lanes.
#[inline(always)]
fn first<const N: usize, const H: usize>(lanes: &[f64; N]) -> [f64; H] {
    std::array::from_fn(|i| lanes[i])
}

#[cfg(test)]
impl SphericalWrist {
    /// The same decomposition with every axis turned by Rodrigues'
    /// formula: the general path the specialised turns must agree with.
    fn general(&self) -> SphericalWrist {
        let mut g = self.clone();
        g.ax = self.ax.map(|a| UnitAxis::general(a.v));
        g.wrist.k1 = UnitAxis::general(self.wrist.k1.v);
        g.wrist.k2 = UnitAxis::general(self.wrist.k2.v);
        g.u = UnitAxis::general(self.u.v);
        g.home_identity = false;
        g
    }
}

/// What [`SphericalWrist::wrist_pairs`] finds for one arm configuration.
#[derive(Clone, Copy)]
struct WristPairs {
    /// Up to two (θ4, θ5), each with its sine and cosine, once the batch
    /// has taken them from `pending` (or `taken`).
    angles: [(Angle, Angle); 2],
    /// What each angle of `angles` is taken from.
    pending: [[Pending; 2]; 2],
    /// How many pairs.
    count: usize,
    /// The flip (θ4 + π, −θ5, θ6 + π) doubles the pair.
    flip: bool,
    /// The angles are final (the aligned wrist's free choice).
    taken: bool,
}

impl WristPairs {
    const NONE: WristPairs = WristPairs {
        angles: [((0.0, 0.0, 1.0), (0.0, 0.0, 1.0)); 2],
        pending: [[(0.0, 1.0, 1.0); 2]; 2],
        count: 1,
        flip: false,
        taken: false,
    };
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
                let mut c = [q0, q1, q2, q3, 0.0, 0.0];
                if self.roll {
                    let r4 = (rotation(&h[0], q0) * rotation(&h[1], phi)).transpose()
                        * r
                        * self.r_home.transpose();
                    let u = across(&h[4]);
                    c[4] = sp1(&h[4], &u, &(r4 * u)).unwrap_or(seed[4]);
                }
                out.push_angles(c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same angle up to whole turns.
    fn same(a: f64, b: f64) -> bool {
        let d = (a - b).rem_euclid(std::f64::consts::TAU);
        d.min(std::f64::consts::TAU - d) < 1e-9
    }

    /// paper-6dof with a link that twists the forearm by 25° before j4
    /// (j5's axis is then no coordinate axis) and, with `tilt`, one that
    /// tilts the whole arm on its base (no axis is one).
    fn skewed(tilt: bool) -> Assembly {
        let mut text = include_str!("../data/assemblies/paper-6dof.toml").replace(
            "[[module]]\njoint = \"rotary\"\nname = \"j4\"",
            "[[module]]\nlink = \"tube\"\ntheta_deg = 25.0\n\n[[module]]\njoint = \"rotary\"\nname = \"j4\"",
        );
        if tilt {
            text = text.replace(
                "payload_kg = 1.0\n",
                "payload_kg = 1.0\n\n[[module]]\nlink = \"tube\"\ntheta_deg = 30.0\nbeta_deg = 20.0\n",
            );
        }
        Assembly::from_toml_str(&text, "skewed.toml", &crate::Catalog::builtin()).unwrap()
    }

    /// The `k`th of a fixed spread of configurations, and the candidates
    /// `one` and `other` give for its pose (the same number of them).
    fn both(
        arm: &Assembly,
        one: &SphericalWrist,
        other: &SphericalWrist,
        k: usize,
    ) -> (Vec<f64>, Candidates, Candidates) {
        let q: Vec<f64> = (0..6)
            .map(|i| ((k * 7 + i * 13) as f64 * 0.37).sin() * 3.0)
            .collect();
        let (r, p) = arm.fk_parts(&q);
        let seed = [0.1; 6];
        let (mut a, mut b) = (Candidates::new(), Candidates::new());
        one.solve(&r, &p, &seed, &mut a);
        other.solve(&r, &p, &seed, &mut b);
        assert_eq!(a.len, b.len, "{q:?}");
        (q, a, b)
    }

    #[test]
    fn coordinate_axes_are_recognised_and_turn_as_the_general_ones() {
        use crate::subproblems::Shape;
        let cases = [
            (Assembly::builtin("paper-6dof").unwrap(), 0),
            (skewed(false), 1),
            (skewed(true), 6),
        ];
        for (arm, general_axes) in cases {
            let Some(Decomposition::SphericalWrist(fast)) = arm.planes.clone() else {
                panic!("{} has a spherical wrist", arm.name());
            };
            let shapes = fast.ax.map(|a| a.shape());
            let count = shapes.iter().filter(|s| **s == Shape::General).count();
            assert_eq!(count, general_axes, "{shapes:?}");
            let slow = fast.general();
            for k in 0..500 {
                let (q, a, b) = both(&arm, &fast, &slow, k);
                assert!(a.len > 0, "{q:?}");
                for (c, d) in a.as_slice().iter().zip(b.as_slice()) {
                    assert!((0..6).all(|i| same(c[i], d[i])), "{c:?} {d:?} for {q:?}");
                }
            }
        }
    }

    #[test]
    fn the_free_wrist_flip_gives_the_solved_second_pair() {
        let arm = Assembly::builtin("paper-6dof").unwrap();
        let Some(Decomposition::SphericalWrist(fast)) = arm.planes.clone() else {
            panic!("paper-6dof has a spherical wrist");
        };
        assert!(fast.flip, "paper-6dof's wrist is square and in line");
        let solved = SphericalWrist {
            flip: false,
            ..fast.clone()
        };
        let mut flips = 0;
        for k in 0..500 {
            let (q, a, b) = both(&arm, &fast, &solved, k);
            for c in a.as_slice() {
                assert!(
                    b.as_slice()
                        .iter()
                        .any(|d| (0..6).all(|i| same(c[i], d[i]))),
                    "{c:?} from the flip is not a solved candidate for {q:?}"
                );
            }
            flips += usize::from(a.len == 8);
        }
        assert!(flips > 400, "only {flips} poses had eight candidates");
    }

    #[test]
    fn batched_atan2_gives_the_scalar_path_s_solutions() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let opts = crate::IkOptions {
            keep_outside_limits: true,
            ..Default::default()
        };
        let (mut checked, mut solutions) = (0, 0);
        for (arm, flip) in [
            (Assembly::builtin("paper-6dof").unwrap(), true),
            (Assembly::builtin("paper-6dof").unwrap(), false),
            (skewed(false), true),
            (skewed(true), true),
        ] {
            let Some(Decomposition::SphericalWrist(fast)) = arm.planes.clone() else {
                panic!("{} has a spherical wrist", arm.name());
            };
            // The flip off solves both wrist pairs (16 and 8 lanes).
            let fast = SphericalWrist {
                flip: fast.flip && flip,
                ..fast
            };
            let scalar = SphericalWrist {
                scalar_atan2: true,
                ..fast.clone()
            };
            let mut one = arm.clone();
            one.planes = Some(Decomposition::SphericalWrist(fast));
            let mut other = arm.clone();
            other.planes = Some(Decomposition::SphericalWrist(scalar));
            let (mut a, mut b) = (
                crate::AnalyticSolutions::new(),
                crate::AnalyticSolutions::new(),
            );
            for k in 0..3000 {
                // Random configurations over several turns, the wrist near
                // aligned and the wrist centre near the base axis now and
                // then, and random seeds.
                let mut q: Vec<f64> = (0..6).map(|_| rng.random_range(-4.0..4.0)).collect();
                if k % 5 == 1 {
                    q[4] = rng.random_range(-1e-6..1e-6);
                }
                let seed: Vec<f64> = (0..6).map(|_| rng.random_range(-3.5..3.5)).collect();
                let target = arm.fk(&q);
                assert!(one.ik_analytic_into(&target, &seed, &opts, &mut a));
                assert!(other.ik_analytic_into(&target, &seed, &opts, &mut b));
                let (sa, sb) = (a.solutions(), b.solutions());
                assert_eq!(sa.len(), sb.len(), "{q:?} seed {seed:?}");
                for (x, y) in sa.iter().zip(sb) {
                    assert_eq!(x.within_limits, y.within_limits, "{q:?}");
                    for i in 0..6 {
                        assert!(
                            (x.q[i] - y.q[i]).abs() <= 1e-12,
                            "joint {i}: {:?} against {:?} for {q:?} seed {seed:?}",
                            x.q,
                            y.q
                        );
                    }
                    assert!((x.position_error - y.position_error).abs() < 1e-12);
                    assert!((x.orientation_error - y.orientation_error).abs() < 1e-12);
                }
                checked += 1;
                solutions += sa.len();
            }
        }
        assert!(
            solutions > 6 * checked,
            "{solutions} solutions for {checked} poses"
        );
    }
}
