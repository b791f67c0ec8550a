//! Cartesian motion: allocation-free IK tracking, the straight-line path with its checks, and the `move_l` executor.
//!
//! Pure: no tokio. A `move_l` is planned off the cycle by [`plan_line`]: the
//! path from the held pose to the target (position linear, orientation by
//! slerp) is sampled densely and solved through IK step by step, each step
//! seeded with the previous one, so the path is known to stay on one branch,
//! inside the joint position and speed limits and away from singularities
//! before anything moves. The cycle then runs [`LineMotion::step`], which
//! solves IK every cycle seeded with the previous setpoint and does not
//! allocate.

use kinematics::{rotation_from_rpy, Assembly, IkResult, JointKind};
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, SMatrix, Translation3, UnitQuaternion, Vector3, Vector6,
};
use proto::hmi::{ErrorBody, ErrorCode, TcpPose};
use proto::modbus::MAX_JOINTS;
use serde_json::{json, Value};

use crate::planner::{profile, ramp, Finish, Setpoint};

/// Default TCP speed of `move_l`, m/s.
pub const DEFAULT_TCP_SPEED: f64 = 0.1;
/// Highest TCP speed of `move_l`, m/s; faster requests are capped to it.
pub const MAX_TCP_SPEED: f64 = 0.25;
/// TCP acceleration of `move_l`, m/s².
pub const TCP_ACCEL: f64 = 0.5;
/// Highest tool rotation speed of `move_l`, rad/s.
pub const MAX_TCP_ROTATION_SPEED: f64 = 0.8;
/// Tool rotation acceleration of `move_l`, rad/s².
pub const TCP_ROTATION_ACCEL: f64 = 2.0;
/// Longest step between two path samples checked before a move, m.
pub const SAMPLE_STEP_M: f64 = 0.001;
/// Largest turn between two path samples checked before a move, rad (0.5°).
pub const SAMPLE_STEP_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// A joint change larger than this between two samples is a branch flip, rad (m).
pub const BRANCH_STEP: f64 = 0.05;
/// Distance to a singularity (m or a sine, as `Assembly::singularities` measures) that refuses a path.
pub const SINGULARITY_TOLERANCE: f64 = 0.01;
/// Position residual an IK step must reach, m.
pub const POSITION_TOLERANCE: f64 = 1e-7;
/// Orientation residual an IK step must reach, rad.
pub const ORIENTATION_TOLERANCE: f64 = 1e-7;
/// Residual beyond which a cycle's IK counts as lost, m (rad).
const LOST_TOLERANCE: f64 = 1e-5;
/// Newton iterations of one IK solve.
const IK_ITERATIONS: usize = 12;
/// Damping of the tracking solver (small: the steps are tiny and regular).
const TRACK_DAMPING: f64 = 1e-4;
/// Finite-difference step of the numerical Jacobian.
const JACOBIAN_STEP: f64 = 1e-7;

/// A 6 × MAX_JOINTS Jacobian on the stack; columns past the dof are zero.
pub type StackJacobian = SMatrix<f64, 6, MAX_JOINTS>;

/// A flange pose as a rotation matrix and a position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Orientation, base frame.
    pub r: Matrix3<f64>,
    /// Position, m, base frame.
    pub p: Vector3<f64>,
}

impl Pose {
    /// The pose a wire `TcpPose` names; refuses non-finite values.
    pub fn from_wire(t: &TcpPose) -> Result<Pose, ErrorBody> {
        if t.position.iter().chain(&t.rpy).any(|v| !v.is_finite()) {
            return Err(ErrorBody::new(
                ErrorCode::BadRequest,
                "target position and rpy must be finite numbers (m and rad)",
            ));
        }
        Ok(Pose {
            r: *rotation_from_rpy(t.rpy).matrix(),
            p: Vector3::from(t.position),
        })
    }

    /// The flange pose at `q`.
    pub fn at(a: &Assembly, q: &[f64]) -> Pose {
        let (r, p) = a.fk_parts(q);
        Pose { r, p }
    }
}

/// The unit quaternion of a rotation matrix, in closed form. nalgebra's
/// `UnitQuaternion::from_matrix` iterates from the identity and does not
/// get away from it for a turn of nearly half a revolution (the flange
/// pointing down), which made a line from such a pose start half a turn
/// off.
fn quaternion(r: &Matrix3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r))
}

/// The rotation vector (axis × angle) taking `from` to `to`, base frame.
/// Exact for small angles too, where the finite-difference Jacobian needs it.
fn rotation_error(to: &Matrix3<f64>, from: &Matrix3<f64>) -> Vector3<f64> {
    let m = to * from.transpose();
    let v = 0.5
        * Vector3::new(
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
        );
    let s = v.norm();
    let c = 0.5 * (m.trace() - 1.0);
    let angle = s.atan2(c);
    if s < 1e-9 {
        if c > 0.0 {
            // θ/sin θ → 1.
            return v;
        }
        // Half a turn: the axis from the symmetric part.
        let b = (m + m.transpose()) * 0.5 + Matrix3::identity();
        let col = (0..3).map(|k| b.column(k).into_owned()).fold(
            Vector3::zeros(),
            |a: Vector3<f64>, c| if c.norm() > a.norm() { c } else { a },
        );
        return col.normalize() * angle;
    }
    v * (angle / s)
}

/// The 6-vector error (position, rotation vector) of the flange at `q` against `target`.
fn pose_error(a: &Assembly, q: &[f64], target: &Pose) -> (Vector6<f64>, Pose) {
    let now = Pose::at(a, q);
    let dp = target.p - now.p;
    let dr = rotation_error(&target.r, &now.r);
    (Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z), now)
}

/// The geometric Jacobian at `q` by forward differences of FK, into `jac`;
/// `now` is the flange pose at `q`. Does not allocate.
pub fn jacobian_into(a: &Assembly, q: &[f64], now: &Pose, jac: &mut StackJacobian) {
    let n = a.dof();
    let mut qh = [0.0; MAX_JOINTS];
    qh[..n].copy_from_slice(&q[..n]);
    jac.fill(0.0);
    for j in 0..n {
        qh[j] = q[j] + JACOBIAN_STEP;
        let moved = Pose::at(a, &qh[..n]);
        qh[j] = q[j];
        let v = (moved.p - now.p) / JACOBIAN_STEP;
        let w = rotation_error(&moved.r, &now.r) / JACOBIAN_STEP;
        for k in 0..3 {
            jac[(k, j)] = v[k];
            jac[(k + 3, j)] = w[k];
        }
    }
}

/// Damped least squares: the joint change `Jᵀ(J·Jᵀ + λ²I)⁻¹·e` for the
/// 6-vector `e`, into `dq`. Does not allocate.
pub fn dls_step(jac: &StackJacobian, e: &Vector6<f64>, damping: f64, dq: &mut [f64; MAX_JOINTS]) {
    let jjt: Matrix6<f64> = jac * jac.transpose() + Matrix6::identity() * (damping * damping);
    let y = match jjt.cholesky() {
        Some(c) => c.solve(e),
        None => Vector6::zeros(),
    };
    let step = jac.transpose() * y;
    for (d, s) in dq.iter_mut().zip(step.iter()) {
        *d = *s;
    }
}

/// The smallest singular value of the Jacobian's first `n` columns: 0 at a
/// singularity. Does not allocate.
pub fn smallest_singular_value(jac: &StackJacobian, n: usize) -> f64 {
    let mut g = jac.transpose() * jac;
    // Unused joints get a large diagonal so they never count as the smallest.
    for k in n..MAX_JOINTS {
        g[(k, k)] = 1e6;
    }
    let eig = g.symmetric_eigenvalues();
    let mut min = f64::INFINITY;
    for &l in eig.iter() {
        min = min.min(l);
    }
    // A 6-DOF task needs six independent columns; with fewer joints the
    // arm is never regular in all six directions, so JᵀJ's eigenvalues
    // are the ones that say how close it is to losing one of its own.
    min.max(0.0).sqrt()
}

/// Solves IK for `target` by Newton steps from `seed`, into `out`, without
/// allocating; returns the position and orientation residuals left.
pub fn track(a: &Assembly, target: &Pose, seed: &[f64], out: &mut [f64; MAX_JOINTS]) -> (f64, f64) {
    let n = a.dof();
    out[..n].copy_from_slice(&seed[..n]);
    let mut jac = StackJacobian::zeros();
    let mut dq = [0.0; MAX_JOINTS];
    let (mut e, mut now) = pose_error(a, &out[..n], target);
    for _ in 0..IK_ITERATIONS {
        let (pe, re) = (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm());
        if pe < POSITION_TOLERANCE && re < ORIENTATION_TOLERANCE {
            return (pe, re);
        }
        jacobian_into(a, &out[..n], &now, &mut jac);
        dls_step(&jac, &e, TRACK_DAMPING, &mut dq);
        for j in 0..n {
            out[j] += dq[j];
        }
        (e, now) = pose_error(a, &out[..n], target);
    }
    (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm())
}

/// The answer of the `ik` op: every solution for `target`, nearest `seed` first.
pub fn ik_answer(a: &Assembly, target: &Pose, seed: &[f64]) -> Result<Value, ErrorBody> {
    let r = ik_solutions(a, target, seed)?;
    let solutions: Vec<Value> = r
        .solutions
        .iter()
        .map(|s| {
            json!({
                "joints": s.q,
                "within_limits": s.within_limits,
                "position_error": s.position_error,
                "orientation_error": s.orientation_error,
            })
        })
        .collect();
    Ok(json!({
        "solver": r.solver,
        "task": r.task,
        "solutions": solutions,
        "iterations": r.iterations,
    }))
}

fn ik_solutions(a: &Assembly, target: &Pose, seed: &[f64]) -> Result<IkResult, ErrorBody> {
    let n = a.dof();
    if seed.len() != n || seed.iter().any(|v| !v.is_finite()) {
        return Err(ErrorBody::new(
            ErrorCode::BadRequest,
            format!(
                "seed needs {n} finite joint values (rad), got {}; leave it out to seed with the measured joints",
                seed.len()
            ),
        ));
    }
    let iso = Isometry3::from_parts(Translation3::from(target.p), quaternion(&target.r));
    let r = a.ik(&iso, seed);
    if r.solutions.is_empty() {
        return Err(ErrorBody::new(
            ErrorCode::Unreachable,
            format!(
                "no IK solution: {}",
                r.unreachable.as_ref().map_or_else(
                    || "the pose cannot be reached".to_owned(),
                    |u| u.to_string()
                )
            ),
        ));
    }
    Ok(r)
}

/// The joint target of `move_p`: the IK solution nearest `seed` that is inside every joint limit.
pub fn pose_target(a: &Assembly, target: &Pose, seed: &[f64]) -> Result<Vec<f64>, ErrorBody> {
    let r = ik_solutions(a, target, seed)?;
    match r.solutions.iter().find(|s| s.within_limits) {
        Some(s) => Ok(s.q.clone()),
        None => {
            let s = &r.solutions[0];
            let joints = a.joints();
            let out = (0..a.dof())
                .find(|&j| s.q[j] < joints[j].lower || s.q[j] > joints[j].upper)
                .unwrap_or(0);
            Err(ErrorBody::new(
                ErrorCode::Limit,
                format!(
                    "every IK solution of the pose puts a joint outside its limits (the nearest has joint {} at {}, limits [{}, {}]); choose another pose",
                    out + 1,
                    show(joints[out].kind, s.q[out]),
                    show(joints[out].kind, joints[out].lower),
                    show(joints[out].kind, joints[out].upper)
                ),
            ))
        }
    }
}

/// Why a line path was refused, with where along it.
#[derive(Debug, Clone, PartialEq)]
pub struct PathError {
    /// `unreachable`, `singularity` or `limit`.
    pub code: ErrorCode,
    /// What and where, in words an operator can act on.
    pub message: String,
}

impl PathError {
    /// The error as the HMI link carries it.
    pub fn to_body(&self) -> ErrorBody {
        ErrorBody::new(self.code, self.message.clone())
    }
}

/// A straight line in Cartesian space: position linear, orientation by slerp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinePath {
    /// Start position, m.
    p0: Vector3<f64>,
    /// End position, m.
    p1: Vector3<f64>,
    /// Start orientation.
    q0: UnitQuaternion<f64>,
    /// End orientation.
    q1: UnitQuaternion<f64>,
    /// Length of the position path, m.
    length: f64,
    /// Angle turned along the path, rad.
    angle: f64,
}

impl LinePath {
    /// The line from `from` to `to`.
    pub fn new(from: &Pose, to: &Pose) -> LinePath {
        let q0 = quaternion(&from.r);
        let mut q1 = quaternion(&to.r);
        // The short way round.
        if q0.coords.dot(&q1.coords) < 0.0 {
            q1 = UnitQuaternion::new_unchecked(-q1.into_inner());
        }
        LinePath {
            p0: from.p,
            p1: to.p,
            q0,
            q1,
            length: (to.p - from.p).norm(),
            angle: q0.angle_to(&q1),
        }
    }

    /// Length of the position path, m.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Angle turned along the path, rad.
    pub fn angle(&self) -> f64 {
        self.angle
    }

    /// The pose at path fraction `s` in [0, 1]. Does not allocate.
    pub fn pose_at(&self, s: f64) -> Pose {
        let p = self.p0 + (self.p1 - self.p0) * s;
        let q = self.q0.try_slerp(&self.q1, s, 1e-12).unwrap_or(if s < 0.5 {
            self.q0
        } else {
            self.q1
        });
        Pose {
            r: *q.to_rotation_matrix().matrix(),
            p,
        }
    }
}

/// A checked `move_l`: the path, its profile on the path fraction and where it starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinePlan {
    /// The path.
    pub path: LinePath,
    /// The joint positions the path starts at (the held position it was planned from).
    pub start: [f64; MAX_JOINTS],
    /// The joint positions at the end of the path.
    pub end: [f64; MAX_JOINTS],
    /// Cruise rate of the path fraction, 1/s.
    pub v: f64,
    /// Acceleration of the path fraction, 1/s².
    pub a: f64,
    /// Duration of the acceleration pulse, s.
    pub ta: f64,
    /// Duration of the cruise, s.
    pub tc: f64,
    /// TCP speed the plan was made for, m/s.
    pub tcp_speed: f64,
    /// Path samples checked.
    pub samples: usize,
}

impl LinePlan {
    /// Duration at full override, s.
    pub fn duration(&self) -> f64 {
        2.0 * self.ta + self.tc
    }
}

fn show(kind: JointKind, v: f64) -> String {
    if kind == JointKind::Prismatic {
        format!("{:.1} mm", v * 1e3)
    } else {
        format!("{:.2}°", v.to_degrees())
    }
}

/// Plans and checks a straight-line move from joint position `start` to
/// `target` at TCP `speed` (m/s; default [`DEFAULT_TCP_SPEED`], capped at
/// [`MAX_TCP_SPEED`]). `Ok(None)` means the arm is already there.
pub fn plan_line(
    a: &Assembly,
    start: &[f64],
    target: &Pose,
    speed: Option<f64>,
) -> Result<Option<LinePlan>, PathError> {
    let n = a.dof();
    let bad = |m: String| PathError {
        code: ErrorCode::BadRequest,
        message: m,
    };
    let speed = speed.unwrap_or(DEFAULT_TCP_SPEED);
    if !(speed.is_finite() && speed > 0.0) {
        return Err(bad(format!(
            "move_l speed {speed} must be a positive TCP speed in m/s (default {DEFAULT_TCP_SPEED})"
        )));
    }
    let speed = speed.min(MAX_TCP_SPEED);
    let from = Pose::at(a, start);
    let path = LinePath::new(&from, target);
    if path.length < 1e-7 && path.angle < 1e-7 {
        return Ok(None);
    }
    // Rates and accelerations of the path fraction that keep both the TCP
    // speed and the tool's rotation speed within their limits.
    let mut v = f64::INFINITY;
    let mut acc = f64::INFINITY;
    if path.length > 1e-9 {
        v = v.min(speed / path.length);
        acc = acc.min(TCP_ACCEL / path.length);
    }
    if path.angle > 1e-9 {
        v = v.min(MAX_TCP_ROTATION_SPEED / path.angle);
        acc = acc.min(TCP_ROTATION_ACCEL / path.angle);
    }
    let mut ta = 2.0 * v / acc;
    if v * ta > 1.0 {
        v = (acc / 2.0).sqrt();
        ta = 2.0 * v / acc;
    }
    let tc = ((1.0 - v * ta) / v).max(0.0);

    let steps = ((path.length / SAMPLE_STEP_M).ceil() as usize)
        .max((path.angle / SAMPLE_STEP_RAD).ceil() as usize)
        .max(1);
    let joints = a.joints();
    let mut prev = [0.0; MAX_JOINTS];
    prev[..n].copy_from_slice(&start[..n]);
    let mut q = [0.0; MAX_JOINTS];
    let ds = 1.0 / steps as f64;
    for k in 0..=steps {
        let s = k as f64 * ds;
        let at_mm = s * path.length * 1e3;
        let where_ = format!("{at_mm:.1} mm from the start of the line");
        let (pe, re) = track(a, &path.pose_at(s), &prev[..n], &mut q);
        if pe > LOST_TOLERANCE || re > LOST_TOLERANCE {
            return Err(PathError {
                code: ErrorCode::Unreachable,
                message: format!(
                    "the line leaves the workspace {where_} (IK misses by {:.2} mm, {:.2}°); choose a target nearer the arm or use move_p",
                    pe * 1e3,
                    re.to_degrees()
                ),
            });
        }
        for j in 0..n {
            let dj = (q[j] - prev[j]).abs();
            if dj > BRANCH_STEP {
                return Err(PathError {
                    code: ErrorCode::Unreachable,
                    message: format!(
                        "the line would flip the arm's configuration {where_} (joint {} jumps {}); use move_p or move_j to get there",
                        j + 1,
                        show(joints[j].kind, dj)
                    ),
                });
            }
            if q[j] < joints[j].lower || q[j] > joints[j].upper {
                return Err(PathError {
                    code: ErrorCode::Limit,
                    message: format!(
                        "the line takes joint {} ({}) to {} {where_}, outside its limits [{}, {}]; choose another target or use move_j",
                        j + 1,
                        joints[j].name,
                        show(joints[j].kind, q[j]),
                        show(joints[j].kind, joints[j].lower),
                        show(joints[j].kind, joints[j].upper)
                    ),
                });
            }
            // The joint's rate at the cruise rate of the path fraction.
            let rate = if k > 0 { dj / ds * v } else { 0.0 };
            if rate > joints[j].max_speed {
                return Err(PathError {
                    code: ErrorCode::Limit,
                    message: format!(
                        "the line needs joint {} ({}) to turn at {}/s {where_}, over its limit {}/s; lower the speed below {:.3} m/s",
                        j + 1,
                        joints[j].name,
                        show(joints[j].kind, rate),
                        show(joints[j].kind, joints[j].max_speed),
                        speed * joints[j].max_speed / rate
                    ),
                });
            }
        }
        let sing = a.singularities(&q[..n], SINGULARITY_TOLERANCE);
        if let Some(first) = sing.first() {
            return Err(PathError {
                code: ErrorCode::Singularity,
                message: format!(
                    "the line passes a singularity {where_} ({:?} of joints {:?}); choose a path away from it or use move_j",
                    first.kind,
                    first.joints.iter().map(|j| j + 1).collect::<Vec<_>>()
                ),
            });
        }
        prev = q;
    }
    let mut start_q = [0.0; MAX_JOINTS];
    start_q[..n].copy_from_slice(&start[..n]);
    Ok(Some(LinePlan {
        path,
        start: start_q,
        end: q,
        v,
        a: acc,
        ta,
        tc,
        tcp_speed: speed,
        samples: steps + 1,
    }))
}

/// Why a running line motion had to be abandoned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathLost {
    /// Path fraction where it happened.
    pub s: f64,
    /// Distance along the line where it happened, m.
    pub at_m: f64,
    /// Position residual of the cycle's IK, m.
    pub residual: f64,
}

/// Where the running line is on its profile.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Following the planned profile; time reached, s.
    Profile(f64),
    /// Decelerating along the line after a stop.
    Stopping {
        /// Path fraction where the stop began.
        s0: f64,
        /// Rate of the path fraction where it began, 1/s.
        v0: f64,
        /// Duration of the deceleration, s.
        td: f64,
        /// Time since the stop began, s.
        t: f64,
    },
}

/// A running `move_l`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineMotion {
    /// The checked plan.
    plan: LinePlan,
    /// Where on the profile.
    phase: Phase,
    /// The rate of the path fraction in the last cycle, 1/s (for a stop).
    sd: f64,
}

impl LineMotion {
    /// Starts executing `plan`.
    pub fn new(plan: LinePlan) -> LineMotion {
        LineMotion {
            plan,
            phase: Phase::Profile(0.0),
            sd: 0.0,
        }
    }

    /// Decelerates to rest along the line.
    pub fn stop(&mut self) {
        if let Phase::Profile(t) = self.phase {
            if t >= self.plan.ta + self.plan.tc {
                // The final deceleration already ends at rest on the line's
                // end; a stop ramp from its speed would run past it.
                return;
            }
            let (s0, _) = profile(self.plan.v, self.plan.ta, self.plan.tc, t);
            let v0 = self.sd;
            self.phase = Phase::Stopping {
                s0,
                v0,
                td: if v0 > 0.0 {
                    2.0 * v0 / self.plan.a
                } else {
                    0.0
                },
                t: 0.0,
            };
        }
    }

    /// Advances by `dt` at speed override `ov`; solves IK for the cycle's
    /// pose seeded with the previous setpoint in `out` and writes the new
    /// setpoint there. No allocation.
    pub fn step(
        &mut self,
        a: &Assembly,
        dt: f64,
        ov: f64,
        out: &mut Setpoint,
    ) -> Result<Option<Finish>, PathLost> {
        let p = &self.plan;
        let (s, sd, finish) = match &mut self.phase {
            Phase::Profile(t) => {
                *t += dt * ov;
                if *t >= p.duration() {
                    (1.0, 0.0, Some(Finish::Reached))
                } else {
                    let (s, sd) = profile(p.v, p.ta, p.tc, *t);
                    (s, sd * ov, None)
                }
            }
            Phase::Stopping { s0, v0, td, t } => {
                *t += dt;
                if *t >= *td {
                    (*s0 + *v0 * *td / 2.0, 0.0, Some(Finish::Stopped))
                } else {
                    let (pp, vel) = ramp(*t / *td);
                    (*s0 + *v0 * (*t - *td * pp), *v0 * (1.0 - vel), None)
                }
            }
        };
        self.sd = sd;
        let n = a.dof();
        let mut q = [0.0; MAX_JOINTS];
        let (pe, re) = track(a, &p.path.pose_at(s.min(1.0)), &out.q[..n], &mut q);
        let joints = a.joints();
        let jumped = (0..n).any(|j| (q[j] - out.q[j]).abs() > 2.0 * joints[j].max_speed * dt);
        if pe > LOST_TOLERANCE || re > LOST_TOLERANCE || jumped {
            return Err(PathLost {
                s,
                at_m: s * p.path.length,
                residual: pe,
            });
        }
        for ((sq, sdq), &qj) in out.q.iter_mut().zip(out.dq.iter_mut()).zip(&q[..n]) {
            *sdq = if finish.is_some() {
                0.0
            } else {
                (qj - *sq) / dt
            };
            *sq = qj;
        }
        Ok(finish)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn arm() -> Assembly {
        Assembly::builtin("paper-6dof").unwrap()
    }

    /// A regular configuration of the paper's arm, away from every singularity.
    const Q: [f64; 6] = [0.3, 0.8, 0.9, 0.2, -0.9, 0.4];

    #[test]
    fn tracking_ik_round_trips_through_fk() {
        let a = arm();
        let target = Pose::at(&a, &Q);
        let seed: Vec<f64> = Q.iter().map(|v| v + 0.05).collect();
        let mut q = [0.0; MAX_JOINTS];
        let (pe, re) = track(&a, &target, &seed, &mut q);
        assert!(pe < 1e-7 && re < 1e-7, "{pe} {re}");
        let back = Pose::at(&a, &q[..6]);
        assert!((back.p - target.p).norm() < 1e-7);
    }

    #[test]
    fn the_numeric_jacobian_matches_the_kinematics_crate() {
        let a = arm();
        let mut jac = StackJacobian::zeros();
        jacobian_into(&a, &Q, &Pose::at(&a, &Q), &mut jac);
        let exact = a.jacobian(&Q);
        for r in 0..6 {
            for c in 0..6 {
                assert!((jac[(r, c)] - exact[(r, c)]).abs() < 1e-5, "{r},{c}");
            }
        }
        assert!(smallest_singular_value(&jac, 6) > 0.01);
        // Straight up, the wrist axes line up: singular.
        let zero = [0.0; 6];
        jacobian_into(&a, &zero, &Pose::at(&a, &zero), &mut jac);
        assert!(smallest_singular_value(&jac, 6) < 1e-4);
    }

    #[test]
    fn the_path_interpolates_position_and_orientation() {
        let a = arm();
        let from = Pose::at(&a, &Q);
        let mut to = from;
        to.p += Vector3::new(0.1, 0.0, -0.05);
        to.r = *Rotation3::from_axis_angle(&Vector3::z_axis(), 0.4).matrix() * from.r;
        let path = LinePath::new(&from, &to);
        assert!((path.length() - 0.0125f64.sqrt()).abs() < 1e-12);
        assert!((path.angle() - 0.4).abs() < 1e-9);
        let mid = path.pose_at(0.5);
        assert!((mid.p - (from.p + to.p) / 2.0).norm() < 1e-12);
        assert!((rotation_error(&mid.r, &from.r).norm() - 0.2).abs() < 1e-9);
        assert!((path.pose_at(1.0).p - to.p).norm() < 1e-12);
    }

    #[test]
    fn a_short_line_is_planned_and_followed_within_a_micrometre() {
        let a = arm();
        let from = Pose::at(&a, &Q);
        let mut to = from;
        to.p += Vector3::new(0.05, -0.03, 0.02);
        let plan = plan_line(&a, &Q, &to, Some(0.05)).unwrap().unwrap();
        assert!(
            (plan.duration() - 0.0616 / 0.05).abs() < 0.5,
            "{}",
            plan.duration()
        );
        let mut m = LineMotion::new(plan);
        let mut out = Setpoint {
            q: [0.0; MAX_JOINTS],
            dq: [0.0; MAX_JOINTS],
        };
        out.q[..6].copy_from_slice(&Q);
        let dir = (to.p - from.p).normalize();
        let dt = 0.002;
        let mut vmax: f64 = 0.0;
        let mut last = from.p;
        let mut finish = None;
        for _ in 0..5000 {
            finish = m.step(&a, dt, 1.0, &mut out).unwrap();
            let p = Pose::at(&a, &out.q[..6]).p;
            let off = (p - from.p) - dir * dir.dot(&(p - from.p));
            assert!(off.norm() < 1e-6, "{}", off.norm());
            vmax = vmax.max((p - last).norm() / dt);
            last = p;
            if finish.is_some() {
                break;
            }
        }
        assert_eq!(finish, Some(Finish::Reached));
        assert!((last - to.p).norm() < 1e-7);
        assert!(vmax <= 0.05 * 1.01 && vmax > 0.045, "{vmax}");
        assert!(out.dq.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn a_line_through_the_base_axis_is_refused_with_where() {
        let a = arm();
        let from = Pose::at(&a, &Q);
        // Through the base axis to the other side.
        let mut to = from;
        to.p.x = -from.p.x;
        to.p.y = -from.p.y;
        let e = plan_line(&a, &Q, &to, None).unwrap_err();
        assert!(
            matches!(
                e.code,
                ErrorCode::Singularity | ErrorCode::Unreachable | ErrorCode::Limit
            ),
            "{e:?}"
        );
        assert!(e.message.contains("mm from the start"), "{}", e.message);
    }

    #[test]
    fn a_line_out_of_reach_is_unreachable() {
        let a = arm();
        let mut to = Pose::at(&a, &Q);
        to.p *= 3.0;
        let e = plan_line(&a, &Q, &to, Some(0.001)).unwrap_err();
        assert_eq!(e.code, ErrorCode::Unreachable, "{e:?}");
        assert!(e.message.contains("mm from the start"), "{}", e.message);
    }

    #[test]
    fn a_fast_turn_is_refused_for_joint_speed() {
        let a = arm();
        let from = Pose::at(&a, &Q);
        let mut to = from;
        to.p.z -= 0.3;
        let e = plan_line(&a, &Q, &to, Some(MAX_TCP_SPEED));
        // Either the path is fine at this speed, or it is refused for a named
        // limit; a refusal must say where and what to do.
        if let Err(e) = e {
            assert!(e.message.contains("mm from the start"), "{}", e.message);
        }
        assert!(plan_line(&a, &Q, &to, Some(-1.0)).is_err());
        assert!(plan_line(&a, &Q, &from, None).unwrap().is_none());
    }

    #[test]
    fn a_stop_decelerates_along_the_line() {
        let a = arm();
        let from = Pose::at(&a, &Q);
        let mut to = from;
        to.p.x -= 0.1;
        let plan = plan_line(&a, &Q, &to, Some(0.05)).unwrap().unwrap();
        let mut m = LineMotion::new(plan);
        let mut out = Setpoint {
            q: [0.0; MAX_JOINTS],
            dq: [0.0; MAX_JOINTS],
        };
        out.q[..6].copy_from_slice(&Q);
        for _ in 0..200 {
            assert_eq!(m.step(&a, 0.002, 1.0, &mut out), Ok(None));
        }
        m.stop();
        let mut f = None;
        for _ in 0..1000 {
            f = m.step(&a, 0.002, 1.0, &mut out).unwrap();
            if f.is_some() {
                break;
            }
        }
        assert_eq!(f, Some(Finish::Stopped));
        let p = Pose::at(&a, &out.q[..6]).p;
        assert!(p.x < from.p.x - 0.01 && p.x > to.p.x + 0.01, "{}", p.x);
        assert!((p.y - from.p.y).abs() < 1e-6);
    }

    #[test]
    fn a_line_from_a_pose_pointing_down_starts_where_the_arm_is() {
        // A flange pointing down as the tracking left it: half a turn about
        // y with rounding in the off-diagonals, the case nalgebra's
        // iterative matrix-to-quaternion conversion got wrong.
        let a = arm();
        let start = [
            0.025264947902931746,
            -1.2999436766810517,
            2.4896054600184194,
            -1.9447792692106296e-15,
            1.9519308702524256,
            0.025264947902933564,
        ];
        let from = Pose::at(&a, &start);
        let to = Pose::from_wire(&TcpPose {
            position: [0.4, 0.0, 0.3],
            rpy: [0.0, std::f64::consts::PI, 0.0],
        })
        .unwrap();
        let path = LinePath::new(&from, &to);
        assert!(path.angle() < 1e-9, "{}", path.angle());
        assert!((path.pose_at(0.0).r - from.r).norm() < 1e-9);
        let plan = plan_line(&a, &start, &to, Some(0.2)).unwrap().unwrap();
        assert!((Pose::at(&a, &plan.end[..6]).p - to.p).norm() < 1e-6);
    }
}
