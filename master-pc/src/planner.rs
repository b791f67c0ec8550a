//! The joint-space planner: synchronized, jerk-bounded joint moves, stops and the speed override.
//!
//! Pure: no tokio. A move runs every joint along the straight line from the
//! start to the target in joint space, all on one normalized profile s(t) from
//! 0 to 1, so all joints start and finish together. The profile accelerates
//! with a sin² acceleration pulse (continuous acceleration, bounded jerk),
//! cruises, and decelerates symmetrically; its speed and acceleration are
//! chosen so that no joint exceeds its fraction of the speed limit or its
//! acceleration limit.

use std::f64::consts::PI;

use kinematics::{Assembly, JointKind};
use proto::hmi::{ErrorBody, ErrorCode};
use proto::modbus::MAX_JOINTS;

/// Seconds a joint takes to reach its full speed limit at the acceleration limit.
pub const ACCEL_TIME_S: f64 = 0.3;
/// Speed fraction of `move_j` when the request gives none.
pub const DEFAULT_SPEED: f64 = 0.25;
/// Fastest change of the speed override, per second, so that a new override
/// never steps the velocity.
pub const OVERRIDE_SLEW_PER_S: f64 = 2.0;
/// Moves shorter than this (rad or m on every joint) are already there.
const MIN_DISTANCE: f64 = 1e-9;

/// Limits of one axis, SI.
#[derive(Debug, Clone)]
pub struct Axis {
    /// Joint name, for error messages.
    pub name: String,
    /// Lower position limit.
    pub lower: f64,
    /// Upper position limit.
    pub upper: f64,
    /// Speed limit.
    pub max_speed: f64,
    /// Acceleration limit.
    pub max_accel: f64,
    /// Prismatic axes are reported in mm, revolute ones in degrees.
    pub prismatic: bool,
}

impl Axis {
    fn show(&self, v: f64) -> String {
        if self.prismatic {
            format!("{:.1} mm", v * 1e3)
        } else {
            format!("{:.2}°", v.to_degrees())
        }
    }
}

/// Why a move was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanError {
    /// The target has the wrong number of joints.
    JointCount {
        /// Joints of the assembly.
        expected: usize,
        /// Joints in the request.
        got: usize,
    },
    /// A value is not a finite number.
    NotFinite {
        /// What was not finite.
        what: &'static str,
    },
    /// The speed fraction is outside (0, 1].
    Speed(f64),
    /// A target is outside its joint's limits.
    Limit {
        /// Joint index, from 0.
        joint: usize,
        /// Message with the name, value and limits in degrees (mm).
        message: String,
    },
}

impl PlanError {
    /// The error as it goes on the wire.
    pub fn to_body(&self) -> ErrorBody {
        match self {
            PlanError::JointCount { expected, got } => ErrorBody::new(
                ErrorCode::BadRequest,
                format!("target has {got} joints but the assembly has {expected}; send one value per joint"),
            ),
            PlanError::NotFinite { what } => ErrorBody::new(
                ErrorCode::BadRequest,
                format!("{what} must be finite numbers"),
            ),
            PlanError::Speed(v) => ErrorBody::new(
                ErrorCode::BadRequest,
                format!("speed {v} is outside (0, 1]; give a fraction of the joint speed limits"),
            ),
            PlanError::Limit { message, .. } => ErrorBody::new(ErrorCode::Limit, message.clone()),
        }
    }
}

/// The planner's output for one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Position setpoints, SI.
    pub q: [f64; MAX_JOINTS],
    /// Velocity feed-forward, SI per second.
    pub dq: [f64; MAX_JOINTS],
}

/// How a motion ended, reported by [`Planner::step`] in the cycle it ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Finish {
    /// The target was reached.
    Reached,
    /// A stop brought it to rest short of the target.
    Stopped,
}

/// Fraction of distance and of cruise speed covered after fraction `u` of a
/// sin² acceleration pulse that takes the speed from 0 to 1.
pub(crate) fn ramp(u: f64) -> (f64, f64) {
    let two_pi_u = 2.0 * PI * u;
    (
        u * u / 2.0 + (two_pi_u.cos() - 1.0) / (4.0 * PI * PI),
        u - two_pi_u.sin() / (2.0 * PI),
    )
}

#[derive(Debug, Clone, Copy)]
enum Motion {
    /// Following the planned profile.
    Profile {
        /// Normalized cruise speed, 1/s.
        v: f64,
        /// Duration of the acceleration (and of the deceleration) pulse, s.
        ta: f64,
        /// Duration of the cruise, s.
        tc: f64,
        /// Profile time reached, s (advances at the override's rate).
        t: f64,
    },
    /// Decelerating to rest along the same path after a stop.
    Stopping {
        /// Path fraction where the stop began.
        s0: f64,
        /// Normalized speed where the stop began, 1/s.
        v0: f64,
        /// Duration of the deceleration, s.
        td: f64,
        /// Time since the stop began, s.
        t: f64,
    },
}

/// Plans and runs joint moves.
#[derive(Debug)]
pub struct Planner {
    /// Limits per joint, from the assembly.
    axes: Vec<Axis>,
    /// Where the arm is held when nothing moves (and where a move starts).
    hold: [f64; MAX_JOINTS],
    /// Start of the running move.
    start: [f64; MAX_JOINTS],
    /// Target minus start of the running move.
    delta: [f64; MAX_JOINTS],
    /// Normalized acceleration limit of the running move, 1/s².
    accel: f64,
    /// The running move, if any.
    motion: Option<Motion>,
    /// The override in effect now (slews towards `override_target`).
    speed_override: f64,
    /// The override the operator asked for.
    override_target: f64,
}

impl Planner {
    /// A planner for the joints of `assembly`, holding at zero.
    pub fn new(assembly: &Assembly) -> Self {
        let axes = assembly
            .joints()
            .iter()
            .map(|j| Axis {
                name: j.name.clone(),
                lower: j.lower,
                upper: j.upper,
                max_speed: j.max_speed,
                max_accel: j.max_speed / ACCEL_TIME_S,
                prismatic: j.kind == JointKind::Prismatic,
            })
            .collect();
        Self::with_axes(axes)
    }

    /// A planner for the given axes (at most [`MAX_JOINTS`]).
    pub fn with_axes(mut axes: Vec<Axis>) -> Self {
        axes.truncate(MAX_JOINTS);
        Self {
            axes,
            hold: [0.0; MAX_JOINTS],
            start: [0.0; MAX_JOINTS],
            delta: [0.0; MAX_JOINTS],
            accel: 0.0,
            motion: None,
            speed_override: 1.0,
            override_target: 1.0,
        }
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.axes.len()
    }

    /// Whether a move is running.
    pub fn is_moving(&self) -> bool {
        self.motion.is_some()
    }

    /// The speed override asked for.
    pub fn requested_override(&self) -> f64 {
        self.override_target
    }

    /// Holds at `q` and drops any motion: used while the drives do not follow
    /// setpoints, so that the first cyclic setpoint is where the arm is.
    pub fn hold_at(&mut self, q: &[f64]) {
        let n = self.dof();
        self.hold[..n].copy_from_slice(&q[..n]);
        self.motion = None;
    }

    /// The position held now.
    pub fn hold(&self) -> &[f64] {
        &self.hold[..self.dof()]
    }

    /// Sets the speed override, a fraction in (0, 1]; it takes effect at a bounded rate.
    pub fn set_override(&mut self, value: f64) -> Result<(), ErrorBody> {
        self.set_override_during(value, false)
    }

    /// [`Planner::set_override`] while another motion than a joint move may
    /// run (`other_motion`): then the override slews as for a joint move.
    pub fn set_override_during(&mut self, value: f64, other_motion: bool) -> Result<(), ErrorBody> {
        if !(value.is_finite() && value > 0.0 && value <= 1.0) {
            return Err(ErrorBody::new(
                ErrorCode::BadRequest,
                format!("speed override {value} is outside (0, 1]; give a fraction such as 0.5"),
            ));
        }
        self.override_target = value;
        if self.motion.is_none() && !other_motion {
            // Nothing moves, so the new override cannot step a velocity.
            self.speed_override = value;
        }
        Ok(())
    }

    /// Checks a target without planning it.
    pub fn check_target(&self, target: &[f64]) -> Result<(), PlanError> {
        let n = self.dof();
        if target.len() != n {
            return Err(PlanError::JointCount {
                expected: n,
                got: target.len(),
            });
        }
        if target.iter().any(|v| !v.is_finite()) {
            return Err(PlanError::NotFinite { what: "targets" });
        }
        for (j, (a, &v)) in self.axes.iter().zip(target).enumerate() {
            if v < a.lower || v > a.upper {
                return Err(PlanError::Limit {
                    joint: j,
                    message: format!(
                        "joint {} ({}) target {} is outside its limits [{}, {}]; choose a target within them",
                        j + 1,
                        a.name,
                        a.show(v),
                        a.show(a.lower),
                        a.show(a.upper)
                    ),
                });
            }
        }
        Ok(())
    }

    /// The home configuration: every joint at zero, or at its nearest limit
    /// where zero is outside it.
    pub fn home(&self) -> [f64; MAX_JOINTS] {
        let mut q = [0.0; MAX_JOINTS];
        for (v, a) in q.iter_mut().zip(&self.axes) {
            *v = 0.0f64.clamp(a.lower, a.upper);
        }
        q
    }

    /// Plans a synchronized move from the held position to `target` at
    /// `speed` (fraction of each joint's limit); returns its duration in
    /// seconds at the current override. A move of zero length returns 0 and
    /// starts nothing.
    pub fn move_j(&mut self, target: &[f64], speed: Option<f64>) -> Result<f64, PlanError> {
        let speed = speed.unwrap_or(DEFAULT_SPEED);
        if !speed.is_finite() {
            return Err(PlanError::NotFinite { what: "speed" });
        }
        if !(speed > 0.0 && speed <= 1.0) {
            return Err(PlanError::Speed(speed));
        }
        self.check_target(target)?;
        let n = self.dof();
        // Normalized limits: the path fraction's speed and acceleration that
        // keep every joint within its own limits.
        let mut v = f64::INFINITY;
        let mut a = f64::INFINITY;
        let mut delta = [0.0; MAX_JOINTS];
        for j in 0..n {
            delta[j] = target[j] - self.hold[j];
            let d = delta[j].abs();
            if d > MIN_DISTANCE {
                v = v.min(speed * self.axes[j].max_speed / d);
                a = a.min(speed * self.axes[j].max_accel / d);
            }
        }
        if !v.is_finite() {
            return Ok(0.0);
        }
        // The sin² pulse peaks at twice its mean acceleration v/ta.
        let mut ta = 2.0 * v / a;
        if v * ta > 1.0 {
            v = (a / 2.0).sqrt();
            ta = 2.0 * v / a;
        }
        let tc = ((1.0 - v * ta) / v).max(0.0);
        self.start = self.hold;
        self.delta = delta;
        self.accel = a;
        self.motion = Some(Motion::Profile { v, ta, tc, t: 0.0 });
        Ok((2.0 * ta + tc) / self.override_target)
    }

    /// Decelerates the running move to rest along its path; the arm then holds there.
    pub fn stop(&mut self) {
        if let Some(Motion::Profile { v, ta, tc, t }) = self.motion {
            if t >= ta + tc {
                // Already in the final deceleration, which brings the arm
                // to rest at the target; a stop ramp from the speed there
                // would run past the target.
                return;
            }
            let (s0, sd) = profile(v, ta, tc, t);
            let v0 = sd * self.speed_override;
            if v0 <= 0.0 {
                self.finish_at(s0);
                self.motion = None;
                return;
            }
            self.motion = Some(Motion::Stopping {
                s0,
                v0,
                td: 2.0 * v0 / self.accel,
                t: 0.0,
            });
        }
    }

    fn finish_at(&mut self, s: f64) {
        for j in 0..self.dof() {
            self.hold[j] = self.start[j] + self.delta[j] * s;
        }
    }

    /// Moves the override in effect `dt` seconds towards the one asked for,
    /// at a bounded rate, and returns it; motions other than joint moves
    /// call it every cycle so the override scales them too.
    pub fn slew_override(&mut self, dt: f64) -> f64 {
        let max_change = OVERRIDE_SLEW_PER_S * dt;
        self.speed_override +=
            (self.override_target - self.speed_override).clamp(-max_change, max_change);
        self.speed_override
    }

    /// The joint limits the planner enforces.
    pub fn axes(&self) -> &[Axis] {
        &self.axes
    }

    /// Advances by `dt` seconds; writes the setpoint into `out` and reports a
    /// motion that ended in this step. No allocation.
    pub fn step(&mut self, dt: f64, out: &mut Setpoint) -> Option<Finish> {
        self.slew_override(dt);
        let n = self.dof();
        let (s, sd, finish) = match &mut self.motion {
            None => (None, 0.0, None),
            Some(Motion::Profile { v, ta, tc, t }) => {
                *t += dt * self.speed_override;
                let total = 2.0 * *ta + *tc;
                if *t >= total {
                    (Some(1.0), 0.0, Some(Finish::Reached))
                } else {
                    let (s, sd) = profile(*v, *ta, *tc, *t);
                    (Some(s), sd * self.speed_override, None)
                }
            }
            Some(Motion::Stopping { s0, v0, td, t }) => {
                *t += dt;
                if *t >= *td {
                    (Some(*s0 + *v0 * *td / 2.0), 0.0, Some(Finish::Stopped))
                } else {
                    let (p, vel) = ramp(*t / *td);
                    (Some(*s0 + *v0 * (*t - *td * p)), *v0 * (1.0 - vel), None)
                }
            }
        };
        match s {
            None => {
                out.q[..n].copy_from_slice(&self.hold[..n]);
                out.dq[..n].fill(0.0);
            }
            Some(s) => {
                for j in 0..n {
                    out.q[j] = self.start[j] + self.delta[j] * s;
                    out.dq[j] = self.delta[j] * sd;
                }
                if finish.is_some() {
                    self.hold[..n].copy_from_slice(&out.q[..n]);
                    self.motion = None;
                }
            }
        }
        finish
    }
}

/// The normalized profile at time `t`: path fraction and its rate.
pub(crate) fn profile(v: f64, ta: f64, tc: f64, t: f64) -> (f64, f64) {
    let total = 2.0 * ta + tc;
    if t <= 0.0 {
        (0.0, 0.0)
    } else if t < ta {
        let (p, vel) = ramp(t / ta);
        (v * ta * p, v * vel)
    } else if t < ta + tc {
        (v * ta / 2.0 + v * (t - ta), v)
    } else if t < total {
        let (p, vel) = ramp((total - t) / ta);
        (1.0 - v * ta * p, v * vel)
    } else {
        (1.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.002;

    fn axes() -> Vec<Axis> {
        (0..3)
            .map(|j| Axis {
                name: format!("j{}", j + 1),
                lower: -3.0,
                upper: 3.0,
                max_speed: 1.0 + j as f64,
                max_accel: (1.0 + j as f64) / ACCEL_TIME_S,
                prismatic: false,
            })
            .collect()
    }

    /// Runs the planner to rest; returns positions per cycle.
    fn run(p: &mut Planner, limit: usize) -> (Vec<[f64; MAX_JOINTS]>, Option<Finish>) {
        let mut out = Setpoint {
            q: [0.0; MAX_JOINTS],
            dq: [0.0; MAX_JOINTS],
        };
        let mut trace = Vec::new();
        for _ in 0..limit {
            let f = p.step(DT, &mut out);
            trace.push(out.q);
            if f.is_some() {
                return (trace, f);
            }
        }
        (trace, None)
    }

    #[test]
    fn all_joints_arrive_together_within_their_limits() {
        let mut p = Planner::with_axes(axes());
        let target = [1.0, -2.0, 0.5];
        let dur = p.move_j(&target, Some(0.5)).unwrap();
        assert!(dur > 0.0);
        let (trace, f) = run(&mut p, 100_000);
        assert_eq!(f, Some(Finish::Reached));
        let steps = trace.len() as f64 * DT;
        assert!((steps - dur).abs() <= 2.0 * DT, "{steps} vs {dur}");
        assert_eq!(&trace.last().unwrap()[..3], &target);
        assert_eq!(p.hold(), &target);
        // Every joint covers the same fraction of its distance at every cycle.
        for q in &trace {
            let f0 = q[0] / target[0];
            for j in 1..3 {
                assert!((q[j] / target[j] - f0).abs() < 1e-9);
            }
        }
        // Speed and acceleration limits hold (finite differences, with slack
        // for the discretisation).
        let ax = axes();
        for w in trace.windows(3) {
            for j in 0..3 {
                let v1 = (w[1][j] - w[0][j]) / DT;
                let v2 = (w[2][j] - w[1][j]) / DT;
                assert!(v1.abs() <= 0.5 * ax[j].max_speed * 1.001, "speed j{j} {v1}");
                assert!(
                    ((v2 - v1) / DT).abs() <= 0.5 * ax[j].max_accel * 1.01,
                    "accel j{j}"
                );
            }
        }
        // The slowest joint relative to its distance runs at its speed limit
        // during the cruise: the move is as fast as the limits allow.
        let vmax = trace
            .windows(2)
            .map(|w| ((w[1][1] - w[0][1]) / DT).abs())
            .fold(0.0, f64::max);
        assert!((vmax - 0.5 * 2.0).abs() < 0.01, "{vmax}");
    }

    #[test]
    fn short_moves_have_no_cruise_and_still_arrive() {
        let mut p = Planner::with_axes(axes());
        p.move_j(&[0.001, 0.0, 0.0], Some(1.0)).unwrap();
        let (trace, f) = run(&mut p, 10_000);
        assert_eq!(f, Some(Finish::Reached));
        assert!((trace.last().unwrap()[0] - 0.001).abs() < 1e-15);
    }

    #[test]
    fn targets_outside_the_limits_are_refused_in_degrees() {
        let mut p = Planner::with_axes(axes());
        let e = p.move_j(&[0.0, 3.5, 0.0], None).unwrap_err();
        let body = e.to_body();
        assert_eq!(body.code, ErrorCode::Limit);
        assert!(body.message.contains("j2"), "{}", body.message);
        assert!(body.message.contains("200.54°"), "{}", body.message);
        assert!(body.message.contains("171.89°"), "{}", body.message);
        assert!(!p.is_moving());
    }

    #[test]
    fn bad_requests_are_named() {
        let mut p = Planner::with_axes(axes());
        let e = p.move_j(&[0.0, 0.0], None).unwrap_err().to_body();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(e.message.contains("2 joints") && e.message.contains("has 3"));
        assert_eq!(
            p.move_j(&[0.0, 0.0, 0.0], Some(1.5)).unwrap_err(),
            PlanError::Speed(1.5)
        );
        assert_eq!(
            p.move_j(&[0.0, f64::NAN, 0.0], None).unwrap_err(),
            PlanError::NotFinite { what: "targets" }
        );
        assert!(p.set_override(0.0).is_err());
    }

    #[test]
    fn a_zero_move_starts_nothing() {
        let mut p = Planner::with_axes(axes());
        assert_eq!(p.move_j(&[0.0, 0.0, 0.0], None), Ok(0.0));
        assert!(!p.is_moving());
    }

    #[test]
    fn stop_decelerates_along_the_path_and_holds() {
        let mut p = Planner::with_axes(axes());
        let target = [2.0, 2.0, 2.0];
        p.move_j(&target, Some(1.0)).unwrap();
        let (_, f) = run(&mut p, 400);
        assert_eq!(f, None);
        p.stop();
        let (trace, f) = run(&mut p, 10_000);
        assert_eq!(f, Some(Finish::Stopped));
        let last = trace.last().unwrap();
        assert!(last[0] < 2.0 && last[0] > 0.5, "{}", last[0]);
        assert!((last[1] - last[0]).abs() < 1e-12);
        // Monotonic: a stop never reverses.
        for w in trace.windows(2) {
            assert!(w[1][0] >= w[0][0] - 1e-12);
        }
        let (trace, f) = run(&mut p, 10);
        assert_eq!(f, None);
        assert_eq!(trace[9][0], last[0]);
    }

    #[test]
    fn a_stop_in_the_final_deceleration_ends_at_the_target_not_past_it() {
        let target = [1.0, 0.5, -1.0];
        let mut p = Planner::with_axes(axes());
        p.move_j(&target, Some(1.0)).unwrap();
        let (whole, _) = run(&mut p, 100_000);
        // Stop halfway through the last deceleration (0.3 s at full speed).
        let mut p = Planner::with_axes(axes());
        p.move_j(&target, Some(1.0)).unwrap();
        run(&mut p, whole.len() - 75);
        p.stop();
        let (trace, f) = run(&mut p, 10_000);
        assert_eq!(f, Some(Finish::Reached));
        for q in &trace {
            assert!(q[0] <= target[0] + 1e-12, "{} past {}", q[0], target[0]);
        }
        assert_eq!(p.hold(), &target);
    }

    #[test]
    fn the_override_slows_the_move() {
        let mut fast = Planner::with_axes(axes());
        fast.move_j(&[1.0, 0.0, 0.0], Some(1.0)).unwrap();
        let (fast_trace, _) = run(&mut fast, 100_000);
        let mut slow = Planner::with_axes(axes());
        slow.set_override(0.5).unwrap();
        let dur = slow.move_j(&[1.0, 0.0, 0.0], Some(1.0)).unwrap();
        let (slow_trace, f) = run(&mut slow, 100_000);
        assert_eq!(f, Some(Finish::Reached));
        let ratio = slow_trace.len() as f64 / fast_trace.len() as f64;
        assert!(ratio > 1.9 && ratio < 2.1, "{ratio}");
        assert!((dur - slow_trace.len() as f64 * DT).abs() < 0.05);
    }

    #[test]
    fn home_is_zero_clamped_into_the_limits() {
        let mut ax = axes();
        ax[1].lower = 0.5;
        let p = Planner::with_axes(ax);
        assert_eq!(&p.home()[..3], &[0.0, 0.5, 0.0]);
    }
}
