//! Jogging: one joint or one Cartesian axis (base or tool frame) at a signed speed, with a time-to-live.
//!
//! Pure: no tokio, no allocation in [`JogMotion::step`]. A jog runs while it
//! is renewed within its time-to-live; when a renewal does not come (the
//! client was lost) it decelerates to rest by itself. A Cartesian jog maps
//! the twist to joint steps with damped least squares every cycle, looks
//! ahead by its braking distance, and stops before a joint limit or a
//! singularity instead of running into it.

use kinematics::Assembly;
use nalgebra::{Vector3, Vector6};
use proto::hmi::{ErrorBody, ErrorCode, Jog, JogFrame};
use proto::modbus::MAX_JOINTS;

use crate::cartesian::{dls_step, jacobian_into, smallest_singular_value, Pose, StackJacobian};
use crate::planner::{Setpoint, ACCEL_TIME_S};

/// TCP speed of a Cartesian jog at speed fraction 1, m/s.
pub const JOG_TCP_SPEED: f64 = 0.1;
/// Tool rotation speed of a Cartesian jog at speed fraction 1, rad/s.
pub const JOG_TCP_ROTATION_SPEED: f64 = 0.5;
/// Smallest singular value of the Jacobian a Cartesian jog may approach.
pub const JOG_SINGULAR_SIGMA: f64 = 0.02;
/// Damping of the jog's least squares (m): keeps steps bounded near singularities.
const JOG_DAMPING: f64 = 0.02;
/// Longest time-to-live, ms.
pub const MAX_TTL_MS: u64 = 1000;

/// Why a jog came to rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JogEnd {
    /// Its time-to-live ran out without a renewal.
    Expired,
    /// A `stop` or a jog at speed 0 ended it.
    Stopped,
    /// It would have crossed this joint's limit (index from 0).
    Limit(u8),
    /// It would have come too close to a singularity.
    Singularity,
    /// The joint steps for the twist exceeded what the cycle allows.
    SpeedLimit(u8),
}

impl std::fmt::Display for JogEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            JogEnd::Expired => write!(f, "the jog was not renewed within its ttl and stopped"),
            JogEnd::Stopped => write!(f, "the jog was stopped"),
            JogEnd::Limit(j) => write!(
                f,
                "the jog stopped at the limit of joint {}; jog the other way",
                j + 1
            ),
            JogEnd::Singularity => write!(
                f,
                "the jog stopped before a singularity; jog another axis or move_j away"
            ),
            JogEnd::SpeedLimit(j) => write!(
                f,
                "the jog stopped: joint {} would exceed its speed limit; jog slower",
                j + 1
            ),
        }
    }
}

/// Checks a jog's arguments for an arm of `dof` joints.
pub fn check(jog: &Jog, dof: usize) -> Result<(), ErrorBody> {
    let bad = |m: String| Err(ErrorBody::new(ErrorCode::BadRequest, m));
    if !(jog.speed.is_finite() && (-1.0..=1.0).contains(&jog.speed)) {
        return bad(format!(
            "jog speed {} is outside [-1, 1]; give a signed fraction of the jog speed",
            jog.speed
        ));
    }
    if !(1..=MAX_TTL_MS).contains(&jog.ttl_ms) {
        return bad(format!(
            "jog ttl_ms {} is outside 1–{MAX_TTL_MS}; renew the jog within a ttl instead",
            jog.ttl_ms
        ));
    }
    let axes = match jog.frame {
        JogFrame::Joint => dof,
        JogFrame::Base | JogFrame::Tool => 6,
    };
    if jog.axis >= axes {
        return bad(match jog.frame {
            JogFrame::Joint => format!(
                "jog axis {} is not a joint; give a joint index from 0 to {}",
                jog.axis,
                dof - 1
            ),
            _ => format!(
                "jog axis {} is not a Cartesian axis; give 0–5 for x, y, z, rx, ry, rz",
                jog.axis
            ),
        });
    }
    Ok(())
}

/// A running jog.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JogMotion {
    /// Joint, base or tool.
    frame: JogFrame,
    /// Joint index or Cartesian axis.
    axis: usize,
    /// Signed speed fraction asked for (0 once it expires or stops).
    target: f64,
    /// Signed speed fraction now; ramps towards `target`.
    v: f64,
    /// Seconds left before the jog expires.
    ttl_left: f64,
    /// Why the jog is coming to rest, once it is.
    ending: Option<JogEnd>,
}

impl JogMotion {
    /// A jog starting from rest; `jog` must have passed [`check`].
    pub fn new(jog: &Jog) -> JogMotion {
        let mut m = JogMotion {
            frame: jog.frame,
            axis: jog.axis,
            target: 0.0,
            v: 0.0,
            ttl_left: 0.0,
            ending: None,
        };
        m.renew(jog);
        m
    }

    /// Whether `jog` continues this one (same frame and axis).
    pub fn same_axis(&self, jog: &Jog) -> bool {
        self.frame == jog.frame && self.axis == jog.axis
    }

    /// Renews the jog with a new speed and time-to-live. A jog stopping at a
    /// limit or singularity renews only away from it (the other sign).
    pub fn renew(&mut self, jog: &Jog) {
        if let Some(JogEnd::Limit(_) | JogEnd::Singularity | JogEnd::SpeedLimit(_)) = self.ending {
            if jog.speed * self.v > 0.0 || self.v == 0.0 {
                return;
            }
        }
        self.target = jog.speed;
        self.ttl_left = jog.ttl_ms as f64 * 1e-3;
        self.ending = if jog.speed == 0.0 {
            Some(JogEnd::Stopped)
        } else {
            None
        };
    }

    /// Decelerates to rest.
    pub fn stop(&mut self) {
        self.target = 0.0;
        self.ending.get_or_insert(JogEnd::Stopped);
    }

    fn brake(&mut self, why: JogEnd) {
        self.target = 0.0;
        self.ending.get_or_insert(why);
    }

    /// Advances by `dt` at override `ov` from the previous setpoint in `out`,
    /// writing the new one; returns why the jog ended in the cycle it comes to
    /// rest. No allocation.
    pub fn step(&mut self, a: &Assembly, dt: f64, ov: f64, out: &mut Setpoint) -> Option<JogEnd> {
        self.ttl_left -= dt;
        if self.ttl_left <= 0.0 && self.target != 0.0 {
            self.brake(JogEnd::Expired);
        }
        let rate = dt / ACCEL_TIME_S;
        self.v += (self.target - self.v).clamp(-rate, rate);
        let n = a.dof();
        let joints = a.joints();
        let mut dq = [0.0; MAX_JOINTS];
        // Braking time from the current speed, s.
        let brake_t = self.v.abs() * ACCEL_TIME_S;
        match self.frame {
            JogFrame::Joint => {
                let j = self.axis;
                let vel = self.v * joints[j].max_speed * ov;
                let ahead = out.q[j] + vel * (dt + brake_t / 2.0);
                if ahead > joints[j].upper || ahead < joints[j].lower {
                    self.brake(JogEnd::Limit(j as u8));
                }
                dq[j] = vel * dt;
            }
            JogFrame::Base | JogFrame::Tool => {
                let now = Pose::at(a, &out.q[..n]);
                let mut dir = Vector3::zeros();
                dir[self.axis % 3] = 1.0;
                if self.frame == JogFrame::Tool {
                    dir = now.r * dir;
                }
                let speed = if self.axis < 3 {
                    JOG_TCP_SPEED
                } else {
                    JOG_TCP_ROTATION_SPEED
                };
                let d = dir * (self.v * speed * ov * dt);
                let e = if self.axis < 3 {
                    Vector6::new(d.x, d.y, d.z, 0.0, 0.0, 0.0)
                } else {
                    Vector6::new(0.0, 0.0, 0.0, d.x, d.y, d.z)
                };
                let mut jac = StackJacobian::zeros();
                jacobian_into(a, &out.q[..n], &now, &mut jac);
                let sigma = smallest_singular_value(&jac, n);
                dls_step(&jac, &e, JOG_DAMPING, &mut dq);
                for j in 0..n {
                    if dq[j].abs() > joints[j].max_speed * dt {
                        self.v = 0.0;
                        self.target = 0.0;
                        self.ending = Some(JogEnd::SpeedLimit(j as u8));
                        dq = [0.0; MAX_JOINTS];
                        break;
                    }
                }
                // Look ahead by the braking distance: a limit or a
                // singularity there starts the deceleration now.
                let steps_ahead = 1.0 + brake_t / (2.0 * dt);
                let mut ahead = [0.0; MAX_JOINTS];
                for j in 0..n {
                    ahead[j] = out.q[j] + dq[j] * steps_ahead;
                    if ahead[j] > joints[j].upper || ahead[j] < joints[j].lower {
                        self.brake(JogEnd::Limit(j as u8));
                    }
                }
                if self.ending.is_none() && self.v != 0.0 {
                    let far = Pose::at(a, &ahead[..n]);
                    jacobian_into(a, &ahead[..n], &far, &mut jac);
                    let s_ahead = smallest_singular_value(&jac, n);
                    if s_ahead < JOG_SINGULAR_SIGMA && s_ahead < sigma {
                        self.brake(JogEnd::Singularity);
                    }
                }
            }
        }
        for j in 0..n {
            let next = out.q[j] + dq[j];
            // Never past a limit, even when the braking fell short.
            let clamped = next.clamp(joints[j].lower, joints[j].upper);
            if clamped != next {
                self.v = 0.0;
                self.target = 0.0;
                self.ending.get_or_insert(JogEnd::Limit(j as u8));
            }
            out.dq[j] = (clamped - out.q[j]) / dt;
            out.q[j] = clamped;
        }
        if self.target == 0.0 && self.v == 0.0 {
            out.dq[..n].fill(0.0);
            return Some(self.ending.unwrap_or(JogEnd::Stopped));
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.002;
    const Q: [f64; 6] = [0.3, 0.8, 0.9, 0.2, -0.9, 0.4];

    fn arm() -> Assembly {
        Assembly::builtin("paper-6dof").unwrap()
    }

    fn at(q: &[f64]) -> Setpoint {
        let mut s = Setpoint {
            q: [0.0; MAX_JOINTS],
            dq: [0.0; MAX_JOINTS],
        };
        s.q[..q.len()].copy_from_slice(q);
        s
    }

    fn jog(frame: JogFrame, axis: usize, speed: f64, ttl_ms: u64) -> Jog {
        Jog {
            frame,
            axis,
            speed,
            ttl_ms,
        }
    }

    #[test]
    fn bad_jogs_are_refused() {
        assert!(check(&jog(JogFrame::Joint, 6, 0.5, 100), 6).is_err());
        assert!(check(&jog(JogFrame::Base, 6, 0.5, 100), 6).is_err());
        assert!(check(&jog(JogFrame::Tool, 0, 1.5, 100), 6).is_err());
        assert!(check(&jog(JogFrame::Tool, 0, 0.5, 0), 6).is_err());
        assert!(check(&jog(JogFrame::Tool, 0, 0.5, 1001), 6).is_err());
        assert!(check(&jog(JogFrame::Tool, 5, -1.0, 1000), 6).is_ok());
    }

    #[test]
    fn an_unrenewed_jog_expires_and_decelerates_by_itself() {
        let a = arm();
        let mut out = at(&Q);
        let mut m = JogMotion::new(&jog(JogFrame::Joint, 0, 0.5, 200));
        let mut end = None;
        let mut cycles = 0;
        let mut vmax: f64 = 0.0;
        while end.is_none() && cycles < 10_000 {
            end = m.step(&a, DT, 1.0, &mut out);
            vmax = vmax.max(out.dq[0]);
            cycles += 1;
        }
        assert_eq!(end, Some(JogEnd::Expired));
        // 200 ms of ramp-up, then the ramp down.
        assert!(cycles > 100 && cycles < 250, "{cycles}");
        assert!(vmax <= 0.5 * a.joints()[0].max_speed + 1e-9);
        assert!(out.q[0] > Q[0]);
        assert_eq!(out.dq[0], 0.0);
    }

    #[test]
    fn a_renewed_jog_keeps_going() {
        let a = arm();
        let mut out = at(&Q);
        let j = jog(JogFrame::Joint, 2, -0.3, 100);
        let mut m = JogMotion::new(&j);
        for _ in 0..500 {
            m.renew(&j);
            assert_eq!(m.step(&a, DT, 1.0, &mut out), None);
        }
        assert!(out.dq[2] < 0.0);
    }

    #[test]
    fn a_joint_jog_stops_at_the_limit_not_past_it() {
        let a = arm();
        let upper = a.joints()[5].upper;
        let mut q = Q;
        q[5] = upper - 0.05;
        let mut out = at(&q);
        let j = jog(JogFrame::Joint, 5, 1.0, 1000);
        let mut m = JogMotion::new(&j);
        let mut end = None;
        for _ in 0..5000 {
            m.renew(&j);
            end = m.step(&a, DT, 1.0, &mut out);
            assert!(out.q[5] <= upper);
            if end.is_some() {
                break;
            }
        }
        assert_eq!(end, Some(JogEnd::Limit(5)));
        // Jogging back out is allowed.
        let back = jog(JogFrame::Joint, 5, -0.5, 100);
        let mut m = JogMotion::new(&back);
        assert_eq!(m.step(&a, DT, 1.0, &mut out), None);
    }

    #[test]
    fn a_base_jog_moves_the_flange_along_the_axis() {
        let a = arm();
        let mut out = at(&Q);
        let start = Pose::at(&a, &Q).p;
        let j = jog(JogFrame::Base, 2, 0.5, 100);
        let mut m = JogMotion::new(&j);
        for _ in 0..300 {
            m.renew(&j);
            assert_eq!(m.step(&a, DT, 1.0, &mut out), None);
        }
        let p = Pose::at(&a, &out.q[..6]).p;
        let d = p - start;
        assert!(d.z > 0.02, "{d:?}");
        // Damped least squares trades a little accuracy for bounded steps.
        assert!(d.x.abs() < 0.02 * d.z && d.y.abs() < 0.02 * d.z, "{d:?}");
    }

    #[test]
    fn a_jog_up_stops_before_the_stretched_arm() {
        let a = arm();
        let mut out = at(&Q);
        // Straight up towards the fully stretched arm, a singularity.
        let j = jog(JogFrame::Base, 2, 1.0, 1000);
        let mut m = JogMotion::new(&j);
        let mut end = None;
        for _ in 0..20_000 {
            m.renew(&j);
            end = m.step(&a, DT, 1.0, &mut out);
            if end.is_some() {
                break;
            }
        }
        assert!(
            matches!(
                end,
                Some(JogEnd::Singularity | JogEnd::Limit(_) | JogEnd::SpeedLimit(_))
            ),
            "{end:?}"
        );
    }
}
