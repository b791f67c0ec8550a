//! Inverse kinematics: the analytic configuration-plane solver where the chain has one, numerical otherwise.

use std::f64::consts::{PI, TAU};

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, SMatrix, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::assembly::{Assembly, Cols, MAX_JOINTS};
use crate::jacobian::StackJacobian;
use crate::planes::{Candidate, Candidates, Pairs, MAX_ANALYTIC};

/// Which solver produced a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Solver {
    /// Closed form by configuration planes.
    Analytic,
    /// Damped least squares with restarts.
    Numeric,
}

/// The components of the target pose a solver honours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    /// Position and orientation.
    FullPose,
    /// Position and the tool axis' pitch in the arm's vertical plane.
    PositionPitch,
    /// Position, pitch and roll about the tool axis.
    PositionPitchRoll,
}

/// Why no solution was returned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Unreachable {
    /// The position is out of reach; the nearest the arm gets, m.
    OutOfReach {
        /// Distance left between flange and target, m.
        by: f64,
    },
    /// A 4- or 5-DOF arm reaches the honoured components but not the
    /// rest of the orientation.
    Orientation {
        /// What the arm honours.
        task: Task,
        /// The orientation error left, rad.
        error: f64,
        /// The best solutions for the honoured components.
        nearest: Vec<IkSolution>,
    },
    /// The numerical solver did not converge from any start.
    NoConvergence {
        /// Best position error, m.
        position: f64,
        /// Best orientation error, rad.
        orientation: f64,
    },
}

impl std::fmt::Display for Unreachable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Unreachable::OutOfReach { by } => {
                write!(f, "out of reach by {:.1} mm; move the target closer to the base", by * 1000.0)
            }
            Unreachable::Orientation { task, error, .. } => {
                let what = match task {
                    Task::PositionPitch => "a 4-DOF arm honours position and tool pitch only",
                    Task::PositionPitchRoll => "a 5-DOF arm honours position, tool pitch and roll only",
                    Task::FullPose => "the orientation cannot be reached",
                };
                write!(
                    f,
                    "orientation unreachable: {what}, the rest is off by {:.3}°; give an orientation the arm can take",
                    error.to_degrees()
                )
            }
            Unreachable::NoConvergence { position, orientation } => write!(
                f,
                "no solution found (best {:.3} mm, {:.4}° off); the pose is likely out of reach or outside the joint limits",
                position * 1000.0,
                orientation.to_degrees()
            ),
        }
    }
}

/// One joint solution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IkSolution {
    /// Joint values, rad (m for prismatic joints).
    pub q: Vec<f64>,
    /// True when every joint is inside its limits.
    pub within_limits: bool,
    /// Flange position error against the target, m.
    pub position_error: f64,
    /// Orientation error against the target, rad.
    pub orientation_error: f64,
}

/// The answer of an IK call.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IkResult {
    /// The solver that ran.
    pub solver: Solver,
    /// What the solutions honour.
    pub task: Task,
    /// Solutions, nearest the seed first; empty when unreachable.
    pub solutions: Vec<IkSolution>,
    /// Iterations the numerical solver took (0 for analytic).
    pub iterations: usize,
    /// Restarts the numerical solver used.
    pub restarts: usize,
    /// Residual of the first solution (position m + orientation rad), or
    /// of the best attempt when there is none.
    pub residual: f64,
    /// Why there is no solution, if there is none.
    pub unreachable: Option<Unreachable>,
}

/// Settings of an IK call.
#[derive(Debug, Clone, PartialEq)]
pub struct IkOptions {
    /// Position tolerance, m.
    pub position_tolerance: f64,
    /// Orientation tolerance, rad.
    pub orientation_tolerance: f64,
    /// Iterations per start of the numerical solver.
    pub max_iterations: usize,
    /// Random restarts after the seed.
    pub max_restarts: usize,
    /// Seed of the restart generator, so results repeat.
    pub rng_seed: u64,
    /// Solutions outside the joint limits are dropped when false.
    pub keep_outside_limits: bool,
}

impl Default for IkOptions {
    fn default() -> IkOptions {
        IkOptions {
            position_tolerance: 1e-6,
            orientation_tolerance: 1e-6,
            max_iterations: 60,
            max_restarts: 40,
            rng_seed: 0x6d6f_6461_726d,
            keep_outside_limits: true,
        }
    }
}

/// Position and orientation error of a pose against a target.
fn pose_error(
    r: &Matrix3<f64>,
    p: &Vector3<f64>,
    tr: &Matrix3<f64>,
    tp: &Vector3<f64>,
) -> (f64, f64) {
    let pe = (tp - p).norm();
    // atan2 of the rotation's sine and cosine parts: exact near 0 and π,
    // where acos of the trace loses digits or leaves its domain.
    let m = tr * r.transpose();
    let s = 0.5
        * Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        )
        .norm();
    let c = 0.5 * (m.trace() - 1.0);
    // A verified solution leaves an angle near 0, where atan x = x to
    // double precision (the x³/3 term is below 1e-24 of it); elsewhere
    // the fast atan2.
    let angle = if c > 0.0 && s <= c * 1e-8 {
        s / c
    } else {
        crate::trig::atan2(s, c)
    };
    (pe, angle)
}

/// Brings an angle into the joint's range, the copy nearest the seed, and
/// says whether it is inside the range (so the limits need no second look).
#[inline]
fn fold(q: f64, seed: f64, lo: f64, hi: f64) -> (f64, bool) {
    let inside = |c: f64| c >= lo - 1e-12 && c <= hi + 1e-12;
    let turns = (q - seed) * (1.0 / TAU);
    if turns.is_nan() || turns.abs() >= 1e12 {
        // Not finite (or absurd): nothing to fold.
        return (q, inside(q));
    }
    // Nearest whole turn without `f64::round` (a libm call on baseline
    // x86-64) or a saturating cast: adding 1.5·2⁵² rounds to an integer.
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let base = q - TAU * ((turns + ROUND) - ROUND);
    // `base` is the copy nearest the seed; if it is outside, the nearest
    // inside is one turn either way (or none: then keep it in (−π, π]).
    if inside(base) {
        return (base, true);
    }
    let (down, up) = (base - TAU, base + TAU);
    match (inside(down), inside(up)) {
        (true, true) if (up - seed).abs() < (seed - down).abs() => (up, true),
        (true, _) => (down, true),
        (_, true) => (up, true),
        _ => ((q + PI).rem_euclid(TAU) - PI, false),
    }
}

/// [`fold`] for every joint of a candidate at once, two joints per SSE2
/// instruction, where the copy nearest the seed is inside the limits (the
/// usual case); the other joints take [`fold`] itself.
struct FoldLanes {
    /// How many joints the arm has.
    n: usize,
    seed: [f64; MAX_ANALYTIC],
    /// The limits with the fold's 1e-12 of slack; the slots past the
    /// arm's joints (a candidate has 6) fold as unlimited.
    lo: [f64; MAX_ANALYTIC],
    hi: [f64; MAX_ANALYTIC],
    /// The limits as they are, for [`fold`].
    limits: [(f64, f64); MAX_ANALYTIC],
}

impl FoldLanes {
    /// For an arm of at most [`MAX_ANALYTIC`] joints and a seed.
    fn new(asm: &Assembly, seed: &[f64]) -> FoldLanes {
        let mut lanes = FoldLanes {
            n: asm.dof().min(MAX_ANALYTIC),
            seed: [0.0; MAX_ANALYTIC],
            lo: [f64::NEG_INFINITY; MAX_ANALYTIC],
            hi: [f64::INFINITY; MAX_ANALYTIC],
            limits: [(0.0, 0.0); MAX_ANALYTIC],
        };
        for (i, j) in asm.joints().iter().enumerate().take(lanes.n) {
            lanes.seed[i] = seed[i];
            (lanes.lo[i], lanes.hi[i]) = (j.lower - 1e-12, j.upper + 1e-12);
            lanes.limits[i] = (j.lower, j.upper);
        }
        lanes
    }

    /// The candidate `c` folded into `out` as [`fold`] folds each joint;
    /// returns a bit per joint inside its limits.
    #[inline(always)]
    fn fold_into(&self, c: &Candidate, out: &mut [f64; MAX_JOINTS]) -> u32 {
        let mut settled = [false; MAX_ANALYTIC];
        for i in 0..MAX_ANALYTIC {
            let turns = (c[i] - self.seed[i]) * (1.0 / TAU);
            // As in `fold`: adding 1.5·2⁵² rounds to a whole turn.
            const ROUND: f64 = 6_755_399_441_055_744.0;
            let base = c[i] - TAU * ((turns + ROUND) - ROUND);
            // `&`, not `&&`: no branch; false for NaN.
            settled[i] = (turns.abs() < 1e12) & (base >= self.lo[i]) & (base <= self.hi[i]);
            // `+ 0.0` turns −0 into 0 for the printed tables.
            out[i] = base + 0.0;
        }
        let mut bits = 0;
        for (i, &s) in settled.iter().enumerate() {
            bits |= u32::from(s) << i;
        }
        let all = (1u32 << self.n) - 1;
        if bits & all != all {
            // Outside the limits, or not finite: one joint at a time.
            let settled = bits;
            for i in (0..self.n).filter(|&i| settled & (1 << i) == 0) {
                let (lo, hi) = self.limits[i];
                let (v, ins) = fold(c[i], self.seed[i], lo, hi);
                out[i] = v + 0.0;
                bits |= u32::from(ins) << i;
            }
        }
        bits & all
    }
}

/// One analytic solution, on the stack.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnalyticSolution {
    /// Joint values, rad; entries from `dof` on are 0.
    pub q: [f64; MAX_JOINTS],
    /// How many entries of `q` are joints.
    pub dof: usize,
    /// True when every joint is inside its limits.
    pub within_limits: bool,
    /// Flange position error against the target, m.
    pub position_error: f64,
    /// Orientation error against the target, rad.
    pub orientation_error: f64,
    /// Squared distance from the seed, rad².
    dist: f64,
}

impl AnalyticSolution {
    const EMPTY: AnalyticSolution = AnalyticSolution {
        q: [0.0; MAX_JOINTS],
        dof: 0,
        within_limits: false,
        position_error: 0.0,
        orientation_error: 0.0,
        dist: 0.0,
    };

    /// The joint values, one per joint.
    pub fn joints(&self) -> &[f64] {
        &self.q[..self.dof]
    }

    /// The same solution as the allocating API returns it.
    pub fn to_solution(&self) -> IkSolution {
        IkSolution {
            q: self.joints().to_vec(),
            within_limits: self.within_limits,
            position_error: self.position_error,
            orientation_error: self.orientation_error,
        }
    }
}

/// The analytic solver's answer without allocation: up to 8 verified
/// solutions in place, filled by [`Assembly::ik_analytic_into`] and reusable
/// from call to call.
#[derive(Debug, Clone)]
pub struct AnalyticSolutions {
    /// What the solutions honour.
    task: Task,
    /// The checked solutions: first those that solve the whole target,
    /// nearest the seed first, then (reduced arms only) those that honour
    /// only the task, smallest orientation error first.
    items: [AnalyticSolution; 8],
    /// How many items solve the whole target.
    full: usize,
    /// How many items there are.
    len: usize,
    /// The smallest position error of any finite candidate, m (∞ if none).
    closest: f64,
    /// The target's distance from the base, m: how far out of reach it is
    /// when no candidate was finite.
    target_distance: f64,
}

impl Default for AnalyticSolutions {
    fn default() -> AnalyticSolutions {
        AnalyticSolutions::new()
    }
}

impl AnalyticSolutions {
    /// An empty answer, to pass to [`Assembly::ik_analytic_into`].
    pub fn new() -> AnalyticSolutions {
        AnalyticSolutions {
            task: Task::FullPose,
            items: [AnalyticSolution::EMPTY; 8],
            full: 0,
            len: 0,
            closest: f64::INFINITY,
            target_distance: 0.0,
        }
    }

    /// What the solutions honour.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The solutions of the whole target, nearest the seed first; empty
    /// when it is unreachable.
    pub fn solutions(&self) -> &[AnalyticSolution] {
        &self.items[..self.full]
    }

    /// For a reduced arm that honours its task but not the rest of the
    /// orientation: those solutions, smallest orientation error first.
    /// Empty when there are full solutions or none at all.
    pub fn nearest(&self) -> &[AnalyticSolution] {
        if self.full > 0 {
            &[]
        } else {
            &self.items[..self.len]
        }
    }

    /// How far the target is out of reach, m, when no candidate reaches
    /// its position; `None` when one does.
    pub fn out_of_reach_by(&self) -> Option<f64> {
        (self.len == 0).then(|| {
            if self.closest.is_finite() {
                self.closest
            } else {
                self.target_distance
            }
        })
    }

    /// Position plus orientation error of the first solution, or the
    /// closest position error when there is none.
    pub fn residual(&self) -> f64 {
        self.solutions()
            .first()
            .map_or(self.closest, |s| s.position_error + s.orientation_error)
    }

    /// The same answer as [`Assembly::ik_analytic`] gives (allocates).
    pub fn to_result(&self) -> IkResult {
        let unreachable = if let Some(by) = self.out_of_reach_by() {
            Some(Unreachable::OutOfReach { by })
        } else if self.full == 0 {
            let nearest: Vec<IkSolution> = self.nearest().iter().map(|s| s.to_solution()).collect();
            Some(Unreachable::Orientation {
                task: self.task,
                error: nearest[0].orientation_error,
                nearest,
            })
        } else {
            None
        };
        IkResult {
            solver: Solver::Analytic,
            task: self.task,
            solutions: self.solutions().iter().map(|s| s.to_solution()).collect(),
            iterations: 0,
            restarts: 0,
            residual: self.residual(),
            unreachable,
        }
    }
}

/// Sorts by `key`, stable, in place and without allocating (insertion
/// sort: at most 8 items).
fn sort_small<T>(items: &mut [T], key: impl Fn(&T) -> f64) {
    for i in 1..items.len() {
        let mut j = i;
        while j > 0 && key(&items[j - 1]).total_cmp(&key(&items[j])).is_gt() {
            items.swap(j - 1, j);
            j -= 1;
        }
    }
}

/// FK of candidates against one target, sharing the arm joints they have
/// in common. It is the whole chain, the same steps as
/// [`Assembly::fk_parts`], evaluated over each candidate's own sines and
/// cosines: the pairs its returned angles were taken from (each angle is
/// `atan2` of its pair, or a sum or flip of such angles, and folding adds
/// whole turns; debug builds check every angle against its pair). Only
/// the frame the comparison is made in changes: with `A`, `a` the frame
/// after the shared joints and `Rw`, `w` the rest of the chain (tool
/// included), the flange is `R = A·Rw`, `p = a + A·w`, so
/// `‖tp − p‖ = ‖Aᵀ·(tp − a) − w‖` and `tr·Rᵀ` is `Aᵀ·tr·Rwᵀ` turned by `A`
/// (the same rotation angle). The target is moved into `A` once per arm
/// configuration instead of every candidate's flange into the world.
/// Frames are held as columns ([`Cols`]), as the FK holds them.
struct FkCheck<'a> {
    /// The arm.
    asm: &'a Assembly,
    /// How many leading joints candidates share.
    split: usize,
    /// `tr·tool_rᵀ`: the target orientation with the tool taken off.
    trt: Matrix3<f64>,
    /// The target position, world.
    tp: Vector3<f64>,
    /// The shared joints' values and sines and cosines the frames below
    /// are for.
    prev: [(f64, (f64, f64)); MAX_SHARED],
    /// The frame after each shared joint for `prev`.
    frames: [(Cols, Vector3<f64>); MAX_SHARED],
    /// How many entries of `prev` and `frames` are valid.
    valid: usize,
    /// Whether [`FkCheck::shared`] has given a target yet.
    started: bool,
}

/// The most leading joints candidates share (a spherical wrist's arm):
/// the shared frames are kept for no more, so that setting up a check
/// writes 3 frames, not [`MAX_JOINTS`].
const MAX_SHARED: usize = 3;

/// The identity as columns.
const IDENTITY: Cols = [
    Vector3::new(1.0, 0.0, 0.0),
    Vector3::new(0.0, 1.0, 0.0),
    Vector3::new(0.0, 0.0, 1.0),
];

fn columns(m: &Matrix3<f64>) -> Cols {
    [m.column(0).into(), m.column(1).into(), m.column(2).into()]
}

impl<'a> FkCheck<'a> {
    fn new(asm: &'a Assembly, split: usize, tr: &Matrix3<f64>, tp: &Vector3<f64>) -> FkCheck<'a> {
        let trt = tr * asm.tool_r.transpose();
        FkCheck {
            asm,
            split: split.min(asm.dof()).min(MAX_SHARED),
            trt,
            tp: *tp,
            prev: [(0.0, (0.0, 1.0)); MAX_SHARED],
            frames: [(IDENTITY, Vector3::zeros()); MAX_SHARED],
            valid: 0,
            started: false,
        }
    }

    /// The target in the frame `A` after `q`'s shared joints (and the
    /// next joint's fixed transform): `Aᵀ·tr·tool_rᵀ` and `Aᵀ·(tp − a)`.
    /// `sc` holds the sines and cosines of `q`. The frames of the joints
    /// `q` shares with the last call's (the same values and pairs, bit
    /// for bit) are reused, and when it shares all of them the target is
    /// the last call's: `None`.
    #[inline]
    fn shared(&mut self, q: &[f64], sc: &Pairs) -> Option<(Cols, Vector3<f64>)> {
        let chain = &self.asm.chain;
        let k = self.split;
        let same = |a: (f64, (f64, f64)), b: (f64, (f64, f64))| {
            a.0.to_bits() == b.0.to_bits()
                && a.1 .0.to_bits() == b.1 .0.to_bits()
                && a.1 .1.to_bits() == b.1 .1.to_bits()
        };
        let mut start = 0;
        while start < self.valid && same(self.prev[start], (q[start], sc[start])) {
            start += 1;
        }
        if self.started && start >= k {
            return None;
        }
        self.started = true;
        let (mut r, mut p) = if start == 0 {
            (IDENTITY, Vector3::zeros())
        } else {
            self.frames[start - 1]
        };
        for i in start..k {
            let (s, c) = sc[i];
            chain[i].step_cols(&mut r, &mut p, q[i], s, c);
            self.frames[i] = (r, p);
            self.prev[i] = (q[i], sc[i]);
        }
        self.valid = k;
        // A also takes the next joint's fixed transform, so the rest
        // of the chain starts with a bare turn.
        if let Some(next) = chain.get(k) {
            next.fixed_cols(&mut r, &mut p);
        }
        let a = Matrix3::from_columns(&r);
        Some((
            columns(&(a.transpose() * self.trt)),
            a.transpose() * (self.tp - p),
        ))
    }

    /// Position and orientation error of the flange at `q` against the
    /// target as [`FkCheck::shared`] gave it for `q`'s shared joints
    /// (`m`, `tl`), before their square roots ([`Squared::roots`]).
    /// `sc` holds `(sin, cos)` of `q`.
    #[inline]
    fn rest(&self, q: &[f64], sc: &Pairs, (m, tl): &(Cols, Vector3<f64>)) -> Squared {
        let chain = &self.asm.chain;
        let k = self.split;
        // The next joint's motion from the identity, built as whole
        // values (set entry by entry, the frame went through memory).
        let (mut r, mut p) = match chain.get(k) {
            Some(next) if next.prismatic => (IDENTITY, Vector3::new(0.0, 0.0, q[k])),
            Some(_) => {
                let (s, c) = sc[k];
                (
                    [
                        Vector3::new(c, s, 0.0),
                        Vector3::new(-s, c, 0.0),
                        Vector3::z(),
                    ],
                    Vector3::zeros(),
                )
            }
            None => (IDENTITY, Vector3::zeros()),
        };
        for i in k + 1..q.len() {
            let (s, c) = sc[i];
            chain[i].step_cols(&mut r, &mut p, q[i], s, c);
        }
        // The tool's offset; its rotation is in `m` already.
        self.asm.tool.offset_cols(&r, &mut p);
        let (orient, small) = angle_between(&r, m, || {
            pose_error(
                &Matrix3::from_columns(&r),
                &p,
                &Matrix3::from_columns(m),
                tl,
            )
            .1
        });
        Squared {
            position: (tl - p).norm_squared(),
            orient,
            small,
        }
    }
}

/// A candidate's errors before their square roots, which are taken for
/// all candidates in one pass after the chains (independent of each
/// other there) instead of at the end of each chain, where the next
/// candidate's work waited on them.
#[derive(Debug, Clone, Copy)]
struct Squared {
    /// The squared position error, m².
    position: f64,
    /// `x² = sin²(θ/2)` of the orientation error θ when `small`, else θ.
    orient: f64,
    /// θ is below 2·10⁻⁸ and given as `x²`.
    small: bool,
}

impl Squared {
    /// A candidate that was not checked (not finite).
    const NONE: Squared = Squared {
        position: f64::INFINITY,
        orient: f64::INFINITY,
        small: false,
    };

    /// Position error, m, and orientation error, rad.
    #[inline(always)]
    fn roots(&self) -> (f64, f64) {
        let root = (if self.small { self.orient } else { 0.0 }).sqrt();
        (
            self.position.sqrt(),
            if self.small { 2.0 * root } else { self.orient },
        )
    }
}

/// The angle of the rotation between `a` and `b`, from their Frobenius
/// distance: `‖a − b‖²_F = 6 − 2·tr(aᵀ·b) = 4·(1 − cos θ) = 8·sin²(θ/2)`.
/// The differences are taken entry by entry, so a small angle keeps all
/// its digits, and `θ = 2·asin x = 2·x` to double precision for
/// `x = sin(θ/2) < 10⁻⁸` (the next term is x³/3). That is every verified
/// solution; 9 multiplies and one square root instead of a 3 × 3 product,
/// two square roots and a division. Larger angles (rejected or reduced-task
/// candidates) take `exact`, the atan2 form, which keeps its digits near π.
/// Returns `(x², true)` for a small angle (θ = 2·√(x²), taken later by
/// [`Squared::roots`]), else `(θ, false)`.
#[inline(always)]
fn angle_between(a: &Cols, b: &Cols, exact: impl FnOnce() -> f64) -> (f64, bool) {
    let d2 =
        (a[0] - b[0]).norm_squared() + (a[1] - b[1]).norm_squared() + (a[2] - b[2]).norm_squared();
    // The test on x² = d2/8 < 10⁻¹⁶ (x < 10⁻⁸), so that the branch
    // does not wait on the square root.
    let x2 = d2 * 0.125;
    if x2 < 1e-16 {
        (x2, true)
    } else {
        (exact(), false)
    }
}

/// SplitMix64: a tiny deterministic generator for restarts.
struct Restarts(u64);

impl Restarts {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

impl Assembly {
    /// Every IK solution for the flange pose `target`, nearest `seed` first,
    /// with the default options. Uses the analytic configuration-plane
    /// solver when the chain has one, else the numerical solver.
    pub fn ik(&self, target: &Isometry3<f64>, seed: &[f64]) -> IkResult {
        self.ik_with(target, seed, &IkOptions::default())
    }

    /// The name of the solver [`Assembly::ik`] uses for this assembly.
    pub fn ik_solver(&self) -> Solver {
        if self.planes.is_some() {
            Solver::Analytic
        } else {
            Solver::Numeric
        }
    }

    /// [`Assembly::ik`] with explicit options.
    pub fn ik_with(&self, target: &Isometry3<f64>, seed: &[f64], opts: &IkOptions) -> IkResult {
        assert_eq!(seed.len(), self.dof(), "ik needs one seed value per joint");
        match self.ik_analytic(target, seed, opts) {
            Some(result) => result,
            None => self.ik_numeric(target, seed, opts),
        }
    }

    /// The analytic solver alone; `None` when the chain has no
    /// configuration-plane decomposition. Allocates the result; see
    /// [`Assembly::ik_analytic_into`] for the same without allocation.
    pub fn ik_analytic(
        &self,
        target: &Isometry3<f64>,
        seed: &[f64],
        opts: &IkOptions,
    ) -> Option<IkResult> {
        let mut out = AnalyticSolutions::new();
        self.ik_analytic_into(target, seed, opts, &mut out)
            .then(|| out.to_result())
    }

    /// The analytic solver into `out`, without allocating: every solution,
    /// each verified by FK of its returned angles, nearest `seed` first.
    /// Returns false (and leaves `out` empty) when the chain has no
    /// configuration-plane decomposition.
    pub fn ik_analytic_into(
        &self,
        target: &Isometry3<f64>,
        seed: &[f64],
        opts: &IkOptions,
        out: &mut AnalyticSolutions,
    ) -> bool {
        assert_eq!(seed.len(), self.dof(), "ik needs one seed value per joint");
        out.full = 0;
        out.len = 0;
        out.closest = f64::INFINITY;
        let Some(planes) = self.planes.as_ref() else {
            return false;
        };
        let tr = *target.rotation.to_rotation_matrix().matrix();
        let tp = target.translation.vector;
        let mut candidates = Candidates::new();
        planes.solve(&tr, &tp, seed, &mut candidates);
        self.check_into(&candidates, planes, &tr, &tp, seed, opts, out);
        true
    }

    /// Checks the closed form's `candidates` by FK against the target
    /// (`tr`, `tp`) and puts those that pass into `out`, folded near the
    /// seed, nearest first. Each candidate's FK is evaluated over the
    /// sines and cosines its angles were taken from (see [`FkCheck`]).
    #[allow(clippy::too_many_arguments)]
    fn check_into(
        &self,
        candidates: &Candidates,
        planes: &crate::planes::Decomposition,
        tr: &Matrix3<f64>,
        tp: &Vector3<f64>,
        seed: &[f64],
        opts: &IkOptions,
        out: &mut AnalyticSolutions,
    ) {
        let n = self.dof();
        let task = planes.task();
        out.task = task;
        out.target_distance = tp.norm();
        // Candidates come grouped by arm configuration, so checking them by
        // FK can share the frames of the arm joints.
        let mut fk = FkCheck::new(self, planes.arm_joints(), tr, tp);
        // Three passes over the candidates: fold them all, check them all
        // by FK, then decide. One candidate's fold and check are a long
        // chain of dependent steps (about 130 cycles); done one candidate
        // at a time, with decisions between them, the processor could not
        // start the next before the last was nearly done. In passes, the
        // candidates' chains are independent and overlap.
        let cands = candidates.as_slice();
        let mut qs = [[0.0; MAX_JOINTS]; 8];
        // Bit i: joint i inside its limits (the fold knows).
        let mut inside = [0u32; 8];
        let mut finite = [false; 8];
        let lanes = FoldLanes::new(self, seed);
        for (k, c) in cands.iter().enumerate() {
            // The folded angles go straight into `qs[k]`: gathered in a
            // local array, the copy read them back 16 bytes at a time over
            // 8-byte stores, which the processor cannot forward (a stall
            // per pair).
            inside[k] = lanes.fold_into(c, &mut qs[k]);
            finite[k] = qs[k][..n].iter().all(|v| v.is_finite());
        }
        // The sines and cosines the closed form took the angles from.
        let sc = &candidates.sc;
        #[cfg(debug_assertions)]
        for (q, sc) in qs[..cands.len()].iter().zip(sc) {
            // Folding adds whole turns, so each folded angle still has
            // its pair's sine and cosine (to the rounding of the turns).
            for i in 0..n {
                let (s, c) = crate::trig::sin_cos(q[i]);
                let tol = 1e-12 * (1.0 + q[i].abs());
                debug_assert!(
                    !q[i].is_finite() || ((s - sc[i].0).abs() < tol && (c - sc[i].1).abs() < tol),
                    "angle {} of joint {i} is not atan2 of its pair {:?}",
                    q[i],
                    sc[i]
                );
            }
        }
        // The target in the frame after each candidate's shared joints,
        // once per arm configuration, then every candidate's own joints:
        // two passes, so that the arm configurations' chains overlap, and
        // then the candidates'.
        // Each distinct arm configuration's target is computed and
        // stored once; a candidate keeps the index of its own.
        let mut targets = [([Vector3::zeros(); 3], Vector3::zeros()); 8];
        let mut arm_of = [0usize; 8];
        let mut arms = 0;
        for k in 0..cands.len() {
            if finite[k] {
                if let Some(t) = fk.shared(&qs[k][..n], &sc[k]) {
                    targets[arms] = t;
                    arms += 1;
                }
                arm_of[k] = arms - 1;
            }
        }
        let mut squared = [Squared::NONE; 8];
        for k in 0..cands.len() {
            if finite[k] {
                squared[k] = fk.rest(&qs[k][..n], &sc[k], &targets[arm_of[k]]);
            }
        }
        let mut errors = [(0.0, 0.0); 8];
        for (e, s) in errors.iter_mut().zip(&squared) {
            *e = s.roots();
        }
        let mut count = 0;
        // The accepted candidates in the order found, and their squared
        // distances from the seed; placed into `out` below.
        let mut accepted = [0usize; 8];
        // Unused entries stay infinite, so the placing below can count
        // over all 8 without a bound that depends on `count`.
        let mut dists = [f64::INFINITY; 8];
        let all_inside = (1u32 << n) - 1;
        for k in 0..cands.len() {
            if !finite[k] {
                continue;
            }
            let q = &qs[k];
            let (pe, re) = errors[k];
            out.closest = out.closest.min(pe);
            // Verified by FK: the position always, the orientation where
            // the task asks for all of it.
            if pe > opts.position_tolerance
                || (task == Task::FullPose && re > opts.orientation_tolerance)
            {
                continue;
            }
            if accepted[..count].iter().any(|&j| {
                qs[j][..n]
                    .iter()
                    .zip(&q[..n])
                    .all(|(a, b)| (a - b).abs() < 1e-9)
            }) {
                continue;
            }
            if inside[k] != all_inside && !opts.keep_outside_limits {
                continue;
            }
            accepted[count] = k;
            dists[count] = q[..n]
                .iter()
                .zip(seed)
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            count += 1;
        }
        // Nearest the seed first, stable: each solution's place is the
        // number of solutions before it in that order (nearer, or as near
        // and found earlier), counted without jumps (a sort's comparisons
        // of random distances are jumps the processor mispredicts), and
        // each solution is written once, in its place.
        // All 8 places are counted at once, each comparison for two
        // solutions per SSE2 instruction: written without `&&` and with
        // the slot numbers as floats (baseline x86-64 has no 64-bit
        // integer compare). One place at a time, the compiler kept one
        // flag per comparison and spilled them to the stack.
        const SLOTS: [f64; 8] = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0];
        let mut places = [0u64; 8];
        for (&e, &j) in dists.iter().zip(&SLOTS) {
            for ((place, &d), &slot) in places.iter_mut().zip(&dists).zip(&SLOTS) {
                *place += u64::from((e < d) | ((e == d) & (j < slot)));
            }
        }
        for i in 0..count {
            let place = places[i] as usize;
            let k = accepted[i];
            let (pe, re) = errors[k];
            out.items[place] = AnalyticSolution {
                q: qs[k],
                dof: n,
                within_limits: inside[k] == all_inside,
                position_error: pe,
                orientation_error: re,
                dist: dists[i],
            };
        }
        let items = &mut out.items[..count];
        out.len = count;
        out.full = count;
        if task != Task::FullPose {
            // A reduced arm's candidates all honour its task; only those
            // that also reach the rest of the orientation solve the pose.
            // Stable partition: those first, in seed order.
            let tol = opts.orientation_tolerance;
            let mut full = 0;
            for i in 0..count {
                if items[i].orientation_error <= tol {
                    items[full..=i].rotate_right(1);
                    full += 1;
                }
            }
            out.full = full;
            if full == 0 {
                sort_small(items, |s| s.orientation_error);
            }
        }
    }

    /// The numerical solver alone: damped least squares (Levenberg–
    /// Marquardt damping) on the 6-D pose error, inside the joint limits,
    /// from the seed and then from random restarts; for redundant arms a
    /// null-space pull toward the seed keeps the solution seed-nearest.
    pub fn ik_numeric(&self, target: &Isometry3<f64>, seed: &[f64], opts: &IkOptions) -> IkResult {
        let n = self.dof();
        let tr = *target.rotation.to_rotation_matrix().matrix();
        let tp = target.translation.vector;
        let mut rng = Restarts(opts.rng_seed);
        let mut q = [0.0; MAX_JOINTS];
        let mut jac = StackJacobian::zeros();
        let mut iterations = 0;
        let mut best = (f64::INFINITY, f64::INFINITY);
        for attempt in 0..=opts.max_restarts {
            for i in 0..n {
                let j = &self.joints()[i];
                q[i] = if attempt == 0 {
                    seed[i].clamp(j.lower, j.upper)
                } else {
                    j.lower + (j.upper - j.lower) * rng.next()
                };
            }
            let mut lambda = 1e-3;
            let (mut r, mut p) = self.pose_and_jacobian(&q[..n], &mut jac);
            let mut err = error_twist(&r, &p, &tr, &tp);
            let mut cost = err.norm_squared();
            for _ in 0..opts.max_iterations {
                iterations += 1;
                let (pe, re) = (err.fixed_rows::<3>(0).norm(), err.fixed_rows::<3>(3).norm());
                if pe + re < best.0 + best.1 {
                    best = (pe, re);
                }
                if pe <= opts.position_tolerance && re <= opts.orientation_tolerance {
                    let qv = q[..n].to_vec();
                    let (pe, re) = pose_error(&r, &p, &tr, &tp);
                    return IkResult {
                        solver: Solver::Numeric,
                        task: Task::FullPose,
                        solutions: vec![IkSolution {
                            within_limits: self.within_limits(&qv, 1e-12),
                            q: qv,
                            position_error: pe,
                            orientation_error: re,
                        }],
                        iterations,
                        restarts: attempt,
                        residual: pe + re,
                        unreachable: None,
                    };
                }
                // The pull toward the seed only on the start from the seed:
                // restarts are for reaching the target at all.
                let dq = self.dls_step(&jac, &err, lambda, &q[..n], seed, attempt == 0);
                let mut trial = q;
                for i in 0..n {
                    let j = &self.joints()[i];
                    let v = q[i] + dq[i];
                    trial[i] = if j.kind.is_revolute() && j.upper - j.lower >= TAU - 1e-9 {
                        fold(v, v, j.lower, j.upper).0
                    } else {
                        v.clamp(j.lower, j.upper)
                    };
                }
                let mut tjac = StackJacobian::zeros();
                let (r2, p2) = self.pose_and_jacobian(&trial[..n], &mut tjac);
                let e2 = error_twist(&r2, &p2, &tr, &tp);
                let c2 = e2.norm_squared();
                if c2 < cost {
                    q = trial;
                    jac = tjac;
                    r = r2;
                    p = p2;
                    err = e2;
                    cost = c2;
                    lambda = (lambda * 0.3).max(1e-9);
                } else {
                    lambda *= 10.0;
                    if lambda > 1e3 {
                        break;
                    }
                }
            }
        }
        IkResult {
            solver: Solver::Numeric,
            task: Task::FullPose,
            solutions: Vec::new(),
            iterations,
            restarts: opts.max_restarts,
            residual: best.0 + best.1,
            unreachable: Some(Unreachable::NoConvergence {
                position: best.0,
                orientation: best.1,
            }),
        }
    }

    /// One damped least-squares step `Jᵀ·(J·Jᵀ + λ·I)⁻¹·e`, plus for
    /// redundant arms the pull toward the seed projected into the null space.
    fn dls_step(
        &self,
        jac: &StackJacobian,
        err: &Vector6<f64>,
        lambda: f64,
        q: &[f64],
        seed: &[f64],
        pull: bool,
    ) -> [f64; MAX_JOINTS] {
        let n = self.dof();
        let mut a: Matrix6<f64> = jac * jac.transpose();
        let scale = a.trace() / 6.0;
        for k in 0..6 {
            a[(k, k)] += lambda * scale.max(1e-9);
        }
        let mut out = [0.0; MAX_JOINTS];
        let Some(chol) = a.cholesky() else {
            return out;
        };
        let y = chol.solve(err);
        let mut dq: SMatrix<f64, MAX_JOINTS, 1> = jac.transpose() * y;
        if n > 6 && pull {
            // Null-space pull: z − J⁺·J·z with J⁺ = Jᵀ·(J·Jᵀ + λI)⁻¹.
            let mut z = SMatrix::<f64, MAX_JOINTS, 1>::zeros();
            for i in 0..n {
                z[i] = 0.2 * (seed[i] - q[i]);
            }
            let jz = jac * z;
            let back = jac.transpose() * chol.solve(&jz);
            dq += z - back;
        }
        for i in 0..n {
            out[i] = dq[i];
        }
        out
    }
}

/// The 6-D error from pose to target: position, then the rotation vector.
#[inline]
fn error_twist(
    r: &Matrix3<f64>,
    p: &Vector3<f64>,
    tr: &Matrix3<f64>,
    tp: &Vector3<f64>,
) -> Vector6<f64> {
    let dp = tp - p;
    let w = Rotation3::from_matrix_unchecked(tr * r.transpose()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, w.x, w.y, w.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form's candidates for the pose of `q` on paper-6dof.
    fn candidates(arm: &Assembly, q: &[f64]) -> (Matrix3<f64>, Vector3<f64>, Candidates) {
        let (tr, tp) = arm.fk_parts(q);
        let mut c = Candidates::new();
        arm.planes
            .as_ref()
            .unwrap()
            .solve(&tr, &tp, &[0.0; 6], &mut c);
        (tr, tp, c)
    }

    /// What the check returns for `c`, as joint vectors.
    fn checked(
        arm: &Assembly,
        tr: &Matrix3<f64>,
        tp: &Vector3<f64>,
        c: &Candidates,
    ) -> Vec<[f64; 6]> {
        let mut out = AnalyticSolutions::new();
        let planes = arm.planes.as_ref().unwrap();
        arm.check_into(
            c,
            planes,
            tr,
            tp,
            &[0.0; 6],
            &IkOptions::default(),
            &mut out,
        );
        out.solutions()
            .iter()
            .map(|s| std::array::from_fn(|i| s.q[i]))
            .collect()
    }

    /// The check evaluates FK over the candidates' own sines and cosines,
    /// so a candidate the closed form got wrong (angle and pair alike) in
    /// any joint is dropped, whether off by 10⁻⁵ rad or by π, whichever
    /// candidate it is (a flip, the first of an arm configuration, or one
    /// whose arm frame the others share), and the rest still pass.
    #[test]
    fn a_corrupted_candidate_is_rejected_by_the_fk_check() {
        let arm = Assembly::builtin("paper-6dof").unwrap();
        let q = [0.4, -0.7, 1.1, 0.5, -0.9, 0.3];
        let (tr, tp, clean) = candidates(&arm, &q);
        assert_eq!(clean.len, 8);
        let all = checked(&arm, &tr, &tp, &clean);
        assert_eq!(all.len(), 8);
        for k in 0..8 {
            for i in 0..6 {
                for by in [1e-5, -0.3, std::f64::consts::PI] {
                    let mut bad = Candidates::new();
                    bad.items = clean.items;
                    bad.sc = clean.sc;
                    bad.len = clean.len;
                    bad.corrupt(k, i, by);
                    let got = checked(&arm, &tr, &tp, &bad);
                    let wrong: [f64; 6] = std::array::from_fn(|j| bad.items[k][j]);
                    let same = |a: &[f64; 6], b: &[f64; 6]| {
                        a.iter().zip(b).all(|(x, y)| {
                            let d = (x - y).rem_euclid(TAU);
                            d.min(TAU - d) < 1e-12
                        })
                    };
                    assert!(
                        !got.iter().any(|s| same(s, &wrong)),
                        "candidate {k} with joint {i} off by {by} passed the check"
                    );
                    assert_eq!(got.len(), 7, "candidate {k}, joint {i}, {by}");
                }
            }
        }
    }

    #[test]
    fn the_fold_in_lanes_folds_as_fold_does() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let narrow = include_str!("../data/assemblies/paper-6dof.toml")
            .replace("lower = -180.0", "lower = -100.0")
            .replace("upper = 180.0", "upper = 60.0");
        let arms = [
            Assembly::builtin("paper-6dof").unwrap(),
            Assembly::from_toml_str(&narrow, "narrow.toml", &crate::Catalog::builtin()).unwrap(),
            Assembly::builtin("ref-4dof").unwrap(),
            Assembly::builtin("ref-5dof").unwrap(),
        ];
        let mut slow = 0;
        for arm in &arms {
            let n = arm.dof();
            for k in 0..20_000 {
                let seed: Vec<f64> = (0..n).map(|_| rng.random_range(-7.0..7.0)).collect();
                let mut c = [0.0; MAX_ANALYTIC];
                for v in &mut c[..n] {
                    *v = match k % 50 {
                        0 => f64::NAN,
                        1 => f64::INFINITY,
                        2 => 1e13,
                        3 => -0.0,
                        _ => rng.random_range(-20.0..20.0),
                    };
                }
                let mut out = [0.0; MAX_JOINTS];
                let bits = FoldLanes::new(arm, &seed).fold_into(&c, &mut out);
                for i in 0..n {
                    let j = &arm.joints()[i];
                    let (v, ins) = fold(c[i], seed[i], j.lower, j.upper);
                    let v = v + 0.0;
                    assert!(
                        v.to_bits() == out[i].to_bits() || (v.is_nan() && out[i].is_nan()),
                        "{} joint {i}: {} folded to {} against {v} (seed {})",
                        arm.name(),
                        c[i],
                        out[i],
                        seed[i]
                    );
                    assert_eq!(
                        bits & (1 << i) != 0,
                        ins,
                        "{} joint {i}: {}",
                        arm.name(),
                        c[i]
                    );
                    slow += usize::from(!ins);
                }
                assert_eq!(bits >> n, 0);
            }
        }
        // The narrow limits and the seeds far out take the one-joint path.
        assert!(slow > 10_000, "{slow}");
    }
}
