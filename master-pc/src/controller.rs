//! The master cycle's update step: feedback and operator commands in, setpoints out.
//!
//! Pure: no tokio, no sockets, no allocation in [`Controller::update`]. The
//! cycle task around it does read → update → write with one Modbus FC23
//! transaction and applies operator commands between cycles.

use std::sync::Arc;

use kinematics::{Assembly, Payload};
use proto::hmi::{ErrorBody, ErrorCode, Jog, MoveJ, OperatorState};
use proto::modbus::{to_micro, CommandWord, Feedback, Setpoints, MAX_JOINTS};
use serde_json::{json, Value};

use crate::cartesian::{LineMotion, LinePlan};
use crate::collision::{CollisionDetector, Unreliable, Verdict};
use crate::force_mode::{ForceSnapshot, ModeRequest, Modes};
use crate::jog::{self, JogMotion};
use crate::planner::{Finish, Planner, Setpoint};
use crate::program::{ProgramPlan, ProgramRun, ProgramStatus, Resume, ResumeLine};
use crate::supervisor::{state_name, Cause, Op, Supervisor, Transition};

/// Bus cycles between two feedback blocks beyond which the observer restarts.
const OBSERVER_GAP_CYCLES: u16 = 20;

/// What the cycle's Modbus transaction brought back.
#[derive(Debug, Clone, Copy)]
pub enum LinkInput<'a> {
    /// motion-ctrl answered with its feedback block.
    Feedback(&'a Feedback),
    /// motion-ctrl refused the transaction with this Modbus exception code.
    Exception(u8),
    /// No link to motion-ctrl (not connected, dropped or timed out).
    Down,
}

/// Heaviest payload `set_payload` accepts, kg.
pub const MAX_PAYLOAD_KG: f64 = 10.0;
/// Farthest centre of mass from the flange `set_payload` accepts, m.
pub const MAX_PAYLOAD_COM_M: f64 = 0.5;

/// A `set_payload` request's load, checked: a mass in 0–10 kg and a centre
/// of mass (flange frame) within 0.5 m of the flange.
pub fn payload_from_wire(p: &proto::hmi::Payload) -> Result<Payload, ErrorBody> {
    if !(p.mass_kg.is_finite() && (0.0..=MAX_PAYLOAD_KG).contains(&p.mass_kg)) {
        return Err(ErrorBody::new(
            ErrorCode::BadRequest,
            format!(
                "mass_kg {} is outside 0–{MAX_PAYLOAD_KG} kg; give the mass of the tool and load in kg",
                p.mass_kg
            ),
        ));
    }
    let com = nalgebra::Vector3::from(p.com);
    if !(p.com.iter().all(|c| c.is_finite()) && com.norm() <= MAX_PAYLOAD_COM_M) {
        return Err(ErrorBody::new(
            ErrorCode::BadRequest,
            format!(
                "com {:?} is not within {MAX_PAYLOAD_COM_M} m of the flange; give the centre of mass in m in the flange frame",
                p.com
            ),
        ));
    }
    Ok(Payload {
        mass: p.mass_kg,
        com,
    })
}

/// The measured joint state, SI, decoded from the feedback.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measured {
    /// Positions, rad (m).
    pub q: [f64; MAX_JOINTS],
    /// Velocities, rad/s (m/s).
    pub dq: [f64; MAX_JOINTS],
    /// Torques, N·m (N).
    pub tau: [f64; MAX_JOINTS],
    /// CiA 402 statuswords.
    pub drive_status: [u16; MAX_JOINTS],
    /// CiA 301 EMCY codes, 0 none.
    pub drive_error: [u16; MAX_JOINTS],
}

impl Measured {
    fn read(&mut self, fb: &Feedback) {
        for (j, jf) in fb.joints.iter().enumerate() {
            self.q[j] = proto::modbus::from_micro(jf.position);
            self.dq[j] = proto::modbus::from_micro(jf.velocity);
            self.tau[j] = f64::from(jf.torque) * 1e-3;
            self.drive_status[j] = jf.drive_status;
            self.drive_error[j] = jf.drive_error;
        }
    }
}

/// An operator command for the controller.
#[derive(Debug, Clone, PartialEq)]
pub enum ControlOp {
    /// Bring the drives to Operation enabled.
    Enable,
    /// Withdraw an `enable` that did not complete in time.
    CancelEnable,
    /// Disable the drives.
    Disable,
    /// Decelerate and hold.
    Stop,
    /// Clear a fault, protective stop or released emergency stop.
    Reset,
    /// Emergency stop.
    Estop,
    /// Release the emergency stop.
    EstopRelease,
    /// Joint move to the home configuration.
    Home,
    /// Joint move.
    MoveJ(MoveJ),
    /// Joint move to an IK solution of a pose (solved off the cycle).
    MoveP(MoveJ),
    /// Straight-line move, planned and checked off the cycle.
    MoveL(Box<LinePlan>),
    /// Start or renew a jog.
    Jog(Jog),
    /// Scale every motion's speed.
    SetSpeedOverride(f64),
    /// The load at the flange the model (the external torque observer) uses.
    SetPayload(Payload),
    /// Run a program, checked from end to end off the cycle.
    RunProgram(Box<ProgramPlan>),
    /// Decelerate the running program on its path and hold.
    PauseProgram,
    /// Go on with the paused program (a line replanned off the cycle).
    ResumeProgram(Box<Resume>),
    /// Hand guiding, force control or back to position control (checked).
    SetMode(ModeRequest),
}

/// How the controller answered a command.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// Done; the response's result.
    Done(Value),
    /// `enable` was accepted; the answer comes when the drives report Operation enabled.
    EnablePending,
}

/// What the rest of the service sees of the controller after a cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Operator state.
    pub state: OperatorState,
    /// Whether the last transaction reached motion-ctrl.
    pub link_up: bool,
    /// The last feedback block (from the last good transaction).
    pub feedback: Option<Feedback>,
    /// Measured joints from it.
    pub measured: Measured,
    /// Why the arm is in fault or protective stop.
    pub fault: Option<Cause>,
    /// An emergency stop is latched.
    pub estop_latched: bool,
    /// An `enable` is in progress.
    pub enable_pending: bool,
    /// The setpoints of the next transaction.
    pub setpoints: Setpoints,
    /// The speed override asked for.
    pub speed_override: f64,
    /// Master cycles run.
    pub cycles: u64,
    /// Cycles that started more than one period late.
    pub misses: u64,
    /// Wall-clock time of the cycle, seconds since the UNIX epoch.
    pub time: f64,
    /// The filtered external torque estimate per joint, N·m.
    pub tau_ext: [f64; MAX_JOINTS],
    /// The position the planner holds (where the next motion starts).
    pub hold: [f64; MAX_JOINTS],
    /// The program running, paused or run last.
    pub program: Option<ProgramStatus>,
    /// The control mode and the estimated flange wrench.
    pub force: ForceSnapshot,
}

/// A running motion other than a joint move.
// Both variants live inline in the controller for its whole life; boxing
// the larger would allocate on every move_l.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy)]
enum Cartesian {
    /// A `move_l`.
    Line(LineMotion),
    /// A jog.
    Jog(JogMotion),
}

/// The master's cycle core.
#[derive(Debug)]
pub struct Controller {
    /// The arm's model, for IK, jogs and the external torque estimate.
    assembly: Arc<Assembly>,
    /// Joints of the assembly.
    dof: usize,
    /// Operator state machine.
    supervisor: Supervisor,
    /// Joint-space motion; also holds the position between motions.
    planner: Planner,
    /// A running line or jog; `None` while joint moves (or nothing) run.
    cartesian: Option<Cartesian>,
    /// The external torque estimator and collision check.
    collision: CollisionDetector,
    /// motion-ctrl's cycle counter in the last feedback, to run the observer on bus cycles.
    bus_cycle: Option<u16>,
    /// Whether the drives followed setpoints at the last feedback: the
    /// observer starts afresh when they begin to, so nothing it learnt
    /// before a stop (a velocity the brakes ended) is carried into the
    /// next enable.
    was_cyclic: bool,
    /// Last measured joint state.
    measured: Measured,
    /// Last good feedback, `None` while the link is down.
    feedback: Option<Feedback>,
    /// Modbus exceptions in a row; a few are tolerated, more are a fault.
    exceptions: u32,
    /// Sequence number written last; changes every cycle for motion-ctrl's watchdog.
    sequence: u16,
    /// The planner's output, reused every cycle.
    setpoint: Setpoint,
    /// The setpoints the next transaction writes.
    setpoints: Setpoints,
    /// The program running or paused, or the last one with how it ended
    /// (kept for telemetry until the next `run_program`).
    program: Option<ProgramRun>,
    /// The flange wrench estimate and hand guiding or force control.
    modes: Modes,
    /// The force modes' external torque estimate ([`Self::update_model_estimate`]), N·m.
    model_tau: [f64; MAX_JOINTS],
}

impl Controller {
    /// A controller in `disconnected` for `assembly` with `planner`'s limits
    /// and per-joint collision thresholds (N·m; infinite ones never stop).
    pub fn new(
        assembly: Arc<Assembly>,
        planner: Planner,
        collision_thresholds: [f64; MAX_JOINTS],
    ) -> Self {
        let dof = planner.dof();
        let collision = CollisionDetector::new(collision_thresholds, assembly.payload());
        Self {
            assembly,
            dof,
            supervisor: Supervisor::new(),
            planner,
            cartesian: None,
            collision,
            bus_cycle: None,
            was_cyclic: false,
            measured: Measured::default(),
            feedback: None,
            exceptions: 0,
            sequence: 0,
            setpoint: Setpoint {
                q: [0.0; MAX_JOINTS],
                dq: [0.0; MAX_JOINTS],
            },
            setpoints: Setpoints {
                joint_count: dof as u16,
                ..Default::default()
            },
            program: None,
            modes: Modes::new(),
            model_tau: [0.0; MAX_JOINTS],
        }
    }

    /// Updates the external torque the model and the torque discs give, for
    /// the force modes: `τ_ext = g(q) + C(q, q̇ₛ)·q̇ₛ − τ_sensor`, the
    /// inverse dynamics (payload included) of the measured positions moving
    /// at the setpoint's velocity with no acceleration, less what the discs
    /// carry, through a first-order low pass of the observer's time
    /// constant ([`crate::collision::FILTER_S`]) at one master period per
    /// fresh feedback block. It has no integral and no
    /// time base, so a stall of the host or a feedback block sampled off its
    /// cycle cannot leave a bias in it, as it can in the momentum observer
    /// the collision stop reads. It leaves out the arm's own acceleration:
    /// in these modes the arm moves slowly (the admittance's damping, the
    /// force loop's speed cap), and the hand feels the arm's inertia on top
    /// of the virtual mass, as it would a passive arm's.
    fn update_model_estimate(&mut self, dt: f64) {
        let n = self.dof;
        let zero = [0.0; MAX_JOINTS];
        let mut id = [0.0; MAX_JOINTS];
        self.assembly.rnea_into(
            &self.measured.q[..n],
            &self.setpoint.dq[..n],
            &zero[..n],
            &self.collision.payload(),
            kinematics::GRAVITY,
            &mut id[..n],
        );
        let share = (dt / crate::collision::FILTER_S).min(1.0);
        for ((m, id), tau) in self
            .model_tau
            .iter_mut()
            .zip(&id)
            .zip(&self.measured.tau)
            .take(n)
        {
            *m += (id - tau - *m) * share;
        }
    }

    /// The operator state.
    pub fn state(&self) -> OperatorState {
        self.supervisor.state()
    }

    /// The setpoints the next transaction writes.
    pub fn setpoints(&self) -> &Setpoints {
        &self.setpoints
    }

    /// Brings the next transaction's command word up to the supervisor's
    /// state after commands (an `estop`, `stop` or `enable` goes out in the
    /// transaction that follows it, not one cycle later); the targets stay
    /// those the last update computed.
    pub fn refresh_command_word(&mut self) {
        self.setpoints.command = self.supervisor.command_word();
    }

    /// Setpoints that disable the drives and hold: written once at shutdown.
    pub fn shutdown_setpoints(&mut self) -> Setpoints {
        self.sequence = self.sequence.wrapping_add(1);
        let mut s = self.setpoints;
        s.command = CommandWord(if self.supervisor.estop_latched() {
            CommandWord::QUICK_STOP
        } else {
            0
        });
        s.mode = 0;
        s.sequence = self.sequence;
        s.velocity_ff = [0; MAX_JOINTS];
        s
    }

    /// State changes since the last drain.
    pub fn drain_transitions(&mut self) -> std::vec::Drain<'_, Transition> {
        self.supervisor.drain_transitions()
    }

    /// One cycle: takes in what the transaction brought back, advances the
    /// supervisor and the planner by `dt` seconds, and computes the next
    /// setpoints ([`Controller::take_in`], then [`Controller::plan`]). No
    /// I/O, no allocation.
    pub fn update(&mut self, input: LinkInput<'_>, dt: f64) -> &Setpoints {
        self.take_in(input, dt);
        self.plan(dt)
    }

    /// The first half of a cycle, as soon as the transaction is back: the
    /// feedback into the supervisor and the observer, which may stop the
    /// arm. No I/O, no allocation.
    pub fn take_in(&mut self, input: LinkInput<'_>, dt: f64) {
        let n = self.dof;
        match input {
            LinkInput::Feedback(fb) => {
                self.measured.read(fb);
                self.feedback = Some(*fb);
                self.exceptions = 0;
                self.supervisor.feedback(fb, n);
            }
            LinkInput::Exception(code) => {
                self.exceptions = self.exceptions.saturating_add(1);
                self.supervisor.exception(code, self.exceptions);
            }
            LinkInput::Down => {
                self.feedback = None;
                self.bus_cycle = None;
                self.collision.reset();
                self.modes.forget();
                self.exceptions = 0;
                self.supervisor.link_down();
            }
        }
        if let LinkInput::Feedback(fb) = input {
            // The observer differentiates positions: it runs on motion-ctrl's
            // bus cycles, not the master's, which drift and jitter against
            // them. A block the master reads twice (no new bus cycle) adds
            // nothing; bus cycles are taken to last one master period.
            let steps = self.bus_cycle.map_or(1, |last| fb.cycle.wrapping_sub(last));
            self.bus_cycle = Some(fb.cycle);
            let cyclic_now = self.supervisor.cyclic();
            if steps > OBSERVER_GAP_CYCLES || (cyclic_now && !self.was_cyclic) {
                self.collision.reset();
            }
            self.was_cyclic = cyclic_now;
            let hit = if steps == 0 {
                None
            } else {
                self.collision.update(
                    &self.assembly,
                    &self.measured.q,
                    &self.measured.tau,
                    dt * f64::from(steps.min(OBSERVER_GAP_CYCLES)),
                )
            };
            // The modes read the model's estimate (`model_estimate`); the
            // wrench shown otherwise is the observer's, which also holds
            // through the arm's own fast motion.
            if steps > 0 {
                // One sample's weight per fresh block, however long the
                // gap before it: a block after a stall counts no more.
                self.update_model_estimate(dt);
            }
            if self.modes.is_active() {
                let tau = self.model_tau;
                self.modes
                    .estimate(&self.assembly, &self.measured.q, &tau, steps > 0, dt);
            } else {
                self.modes.estimate(
                    &self.assembly,
                    &self.measured.q,
                    self.collision.tau_ext(),
                    self.collision.steady(),
                    dt,
                );
            }
            let position_mode = self.supervisor.cyclic();
            // In hand guiding and force control the external torque is the
            // guiding hand or the regulated contact: the modes' force
            // ceilings and speed caps stand in for the collision stop there.
            // Their estimate (`update_model_estimate`) has no time base, so
            // samples displaced in time (a stalled service) do not make it
            // unreliable either; stale feedback (a drive's readings frozen
            // while it moves) still stops the arm.
            let guided = self.modes.is_active();
            let hit = hit.filter(|v| {
                !(guided
                    && matches!(
                        v,
                        Verdict::Collision(_) | Verdict::Unreliable(Unreliable::Displaced)
                    ))
            });
            match hit.filter(|_| position_mode) {
                Some(Verdict::Collision(c)) => {
                    self.supervisor.protective_stop(Cause::Collision {
                        joint: c.joint as u8,
                        torque_mnm: (c.torque * 1e3) as i32,
                        threshold_mnm: (c.threshold * 1e3) as i32,
                    });
                }
                // With the collision stop off nothing in position control
                // depends on the estimate, so it stops nothing by being
                // unknown; lost feedback is motion-ctrl's `drive_lost`.
                Some(Verdict::Unreliable(why)) if guided || self.collision.armed() => {
                    self.supervisor
                        .protective_stop(Cause::EstimateUnreliable(why));
                }
                Some(Verdict::Unreliable(_)) => {}
                None => {}
            }
        }
    }

    /// The second half, just before the next transaction: advances the
    /// motion by `dt` seconds from the feedback last taken in and computes
    /// the setpoints that transaction writes. A command that came in
    /// between is in them. No I/O, no allocation.
    pub fn plan(&mut self, dt: f64) -> &Setpoints {
        let n = self.dof;
        if let Some(p) = &mut self.program {
            p.supervise(self.supervisor.state(), self.supervisor.fault());
        }
        if self.supervisor.cyclic() {
            self.step_motion(dt);
        }
        let cyclic = self.supervisor.cyclic();
        if !cyclic {
            // Until the drives follow setpoints, the target is where the arm
            // is, so that switching to cyclic position mode moves nothing.
            self.cartesian = None;
            self.modes.end();
            self.planner.hold_at(&self.measured.q[..n]);
            self.setpoint.q = self.measured.q;
            self.setpoint.dq = [0.0; MAX_JOINTS];
        }
        self.sequence = self.sequence.wrapping_add(1);
        let s = &mut self.setpoints;
        s.command = self.supervisor.command_word();
        s.mode = u16::from(cyclic);
        s.sequence = self.sequence;
        s.joint_count = n as u16;
        for j in 0..MAX_JOINTS {
            if j < n {
                s.target[j] = to_micro(self.setpoint.q[j]);
                s.velocity_ff[j] = if cyclic {
                    to_micro(self.setpoint.dq[j])
                } else {
                    0
                };
            } else {
                s.target[j] = 0;
                s.velocity_ff[j] = 0;
            }
        }
        &self.setpoints
    }

    /// Advances the running motion by one cycle. No allocation.
    fn step_motion(&mut self, dt: f64) {
        let n = self.dof;
        if self.modes.is_active() {
            if let Err(end) = self.modes.step(&self.assembly, dt, &mut self.setpoint) {
                self.modes.end();
                self.planner.hold_at(&self.setpoint.q[..n]);
                if end.is_stop() {
                    self.supervisor.protective_stop(Cause::ModeEnded(end));
                } else {
                    self.supervisor.mode_ended(Cause::ModeEnded(end));
                }
            }
            return;
        }
        match &mut self.cartesian {
            None => {
                if let Some(f) = self.planner.step(dt, &mut self.setpoint) {
                    self.motion_ended(f);
                }
            }
            Some(Cartesian::Line(m)) => {
                let ov = self.planner.slew_override(dt);
                match m.step(&self.assembly, dt, ov, &mut self.setpoint) {
                    Ok(None) => {}
                    Ok(Some(f)) => {
                        self.planner.hold_at(&self.setpoint.q[..n]);
                        self.cartesian = None;
                        self.motion_ended(f);
                    }
                    Err(lost) => {
                        self.cartesian = None;
                        self.supervisor.protective_stop(Cause::PathLost {
                            at_um: (lost.at_m * 1e6) as u32,
                        });
                    }
                }
            }
            Some(Cartesian::Jog(m)) => {
                let ov = self.planner.slew_override(dt);
                if let Some(end) = m.step(&self.assembly, dt, ov, &mut self.setpoint) {
                    self.planner.hold_at(&self.setpoint.q[..n]);
                    self.cartesian = None;
                    self.supervisor.motion_ended(Cause::JogEnded(end));
                }
            }
        }
    }

    /// A joint move or a line came to rest: a running program goes on with
    /// its next waypoint in the same cycle, anything else ends the motion.
    fn motion_ended(&mut self, f: Finish) {
        if let Some(p) = &mut self.program {
            p.advance(f);
        }
        if self.program_go().is_none() {
            self.supervisor.motion_ended(match f {
                Finish::Reached => Cause::MotionFinished,
                Finish::Stopped => Cause::MotionStopped,
            });
        }
    }

    /// Starts the running program's current segment from where the arm is
    /// held, passing over segments that are already there; the duration of
    /// the motion started (at the override asked for), if one started. No
    /// allocation.
    fn program_go(&mut self) -> Option<f64> {
        while let Some(seg) = self.program.as_ref().and_then(ProgramRun::next_segment) {
            match seg {
                crate::program::Segment::Joint { target, speed, .. } => {
                    match self.planner.move_j(&target[..self.dof], speed) {
                        Ok(d) if self.planner.is_moving() => return Some(d),
                        Ok(_) => {}
                        Err(_) => {
                            if let Some(p) = &mut self.program {
                                p.finish(crate::program::ProgramEnd::SegmentRefused);
                            }
                            return None;
                        }
                    }
                }
                crate::program::Segment::Line {
                    plan: Some(plan), ..
                } => {
                    self.cartesian = Some(Cartesian::Line(LineMotion::new(plan)));
                    return Some(plan.duration() / self.planner.requested_override());
                }
                crate::program::Segment::Line { plan: None, .. } => {}
            }
            if let Some(p) = &mut self.program {
                p.advance(Finish::Reached);
            }
        }
        None
    }

    /// `busy` unless the arm is still held at `start`, where a plan made off
    /// the cycle begins; `while_` says what was happening meanwhile.
    fn still_at(&self, start: &[f64], while_: &str) -> Result<(), ErrorBody> {
        let hold = self.planner.hold();
        if (0..self.dof).any(|j| (start[j] - hold[j]).abs() > 1e-9) {
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                format!("the arm moved while {while_}"),
            ));
        }
        Ok(())
    }

    fn run_program(&mut self, plan: Box<ProgramPlan>) -> Result<Reply, ErrorBody> {
        self.supervisor.may_move()?;
        self.still_at(
            &plan.start,
            "the program was being checked; send run_program again",
        )?;
        let duration = plan.duration() / self.planner.requested_override();
        let run = self.program.as_ref().map_or(1, |p| p.run() + 1);
        let p = ProgramRun::new(plan, run);
        let count = p.count();
        self.program = Some(p);
        let _ = self.begin_program_motion(Op::RunProgram);
        Ok(Reply::Done(
            json!({ "waypoints": count, "duration_s": duration }),
        ))
    }

    /// Starts the program's current segment and tells the supervisor the
    /// arm moves because of `op`; the duration of that segment, if one started.
    fn begin_program_motion(&mut self, op: Op) -> Option<f64> {
        let d = self.program_go()?;
        self.supervisor.begin_motion(op);
        Some(d)
    }

    fn pause_program(&mut self) -> Result<Reply, ErrorBody> {
        let p = self
            .program
            .as_mut()
            .ok_or_else(crate::program::no_program_running)?;
        p.pause()?;
        let (index, count) = (p.index(), p.count());
        match &mut self.cartesian {
            Some(Cartesian::Line(m)) => m.stop(),
            Some(Cartesian::Jog(m)) => m.stop(),
            None => self.planner.stop(),
        }
        if !self.planner.is_moving() && self.cartesian.is_none() {
            self.motion_ended(Finish::Stopped);
        }
        Ok(Reply::Done(
            json!({ "state": "paused", "waypoint": index + 1, "waypoints": count }),
        ))
    }

    fn resume_program(&mut self, r: Resume) -> Result<Reply, ErrorBody> {
        let p = self
            .program
            .as_ref()
            .ok_or_else(crate::program::no_program_paused)?;
        p.check_resume(&r)?;
        self.supervisor.may_move()?;
        if let ResumeLine::Line(plan) = &r.line {
            self.still_at(
                &plan.start,
                "the resume was being planned; send resume_program again",
            )?;
        }
        let (index, count, rest) = (p.index(), p.count(), p.rest_duration());
        if let Some(p) = &mut self.program {
            p.resume();
        }
        let ov = self.planner.requested_override();
        let now = match r.line {
            ResumeLine::Line(plan) => {
                self.cartesian = Some(Cartesian::Line(LineMotion::new(plan)));
                self.supervisor.begin_motion(Op::ResumeProgram);
                plan.duration() / ov
            }
            ResumeLine::AtTarget => {
                if let Some(p) = &mut self.program {
                    p.advance(Finish::Reached);
                }
                self.begin_program_motion(Op::ResumeProgram).unwrap_or(0.0)
            }
            ResumeLine::Joint => self.begin_program_motion(Op::ResumeProgram).unwrap_or(0.0),
        };
        Ok(Reply::Done(json!({
            "state": "running",
            "waypoint": index + 1,
            "waypoints": count,
            "duration_s": now + rest / ov,
        })))
    }

    /// Applies an operator command between cycles.
    pub fn command(&mut self, op: ControlOp) -> Result<Reply, ErrorBody> {
        let done = |s: &Self| Ok(Reply::Done(json!({ "state": state_name(s.state()) })));
        match op {
            ControlOp::Enable => {
                if self.supervisor.command(Op::Enable)? {
                    done(self)
                } else {
                    Ok(Reply::EnablePending)
                }
            }
            ControlOp::CancelEnable => {
                self.supervisor.cancel_enable();
                done(self)
            }
            ControlOp::Disable => {
                self.supervisor.command(Op::Disable)?;
                done(self)
            }
            ControlOp::Estop => {
                self.supervisor.command(Op::Estop)?;
                done(self)
            }
            ControlOp::EstopRelease => {
                self.supervisor.command(Op::EstopRelease)?;
                done(self)
            }
            ControlOp::Reset => {
                self.supervisor.command(Op::Reset)?;
                done(self)
            }
            ControlOp::Stop => {
                if let Some(p) = &mut self.program {
                    p.finish(crate::program::ProgramEnd::Stop);
                }
                if self.modes.is_active() {
                    self.end_mode(Cause::Command(Op::Stop));
                    return done(self);
                }
                match &mut self.cartesian {
                    Some(Cartesian::Line(m)) => m.stop(),
                    Some(Cartesian::Jog(m)) => m.stop(),
                    None => self.planner.stop(),
                }
                if !self.planner.is_moving() && self.cartesian.is_none() {
                    self.supervisor.motion_ended(Cause::MotionStopped);
                }
                done(self)
            }
            ControlOp::SetPayload(p) => {
                if self.planner.is_moving() || self.cartesian.is_some() || self.modes.is_active() {
                    return Err(ErrorBody::new(
                        ErrorCode::Busy,
                        "a motion or mode is running; set the payload while the arm stands in position mode (wait or send stop)",
                    ));
                }
                self.collision.set_payload(p);
                Ok(Reply::Done(json!({
                    "mass_kg": p.mass,
                    "com": [p.com.x, p.com.y, p.com.z],
                })))
            }
            ControlOp::SetSpeedOverride(v) => {
                self.planner
                    .set_override_during(v, self.cartesian.is_some())?;
                Ok(Reply::Done(json!({ "speed_override": v })))
            }
            ControlOp::Home => {
                let home = self.planner.home();
                self.start_move(Op::Home, &home[..self.dof], None)
            }
            ControlOp::MoveJ(m) => self.start_move(Op::MoveJ, &m.target, m.speed),
            ControlOp::MoveP(m) => self.start_move(Op::MoveP, &m.target, m.speed),
            ControlOp::MoveL(plan) => self.start_line(*plan),
            ControlOp::Jog(j) => self.jog(&j),
            ControlOp::RunProgram(plan) => self.run_program(plan),
            ControlOp::PauseProgram => self.pause_program(),
            ControlOp::ResumeProgram(r) => self.resume_program(*r),
            ControlOp::SetMode(m) => self.set_mode(m),
        }
    }

    /// Ends hand guiding or force control where the setpoint is; the arm holds, enabled.
    fn end_mode(&mut self, cause: Cause) {
        self.modes.end();
        self.setpoint.dq = [0.0; MAX_JOINTS];
        self.planner.hold_at(&self.setpoint.q[..self.dof]);
        self.supervisor.mode_ended(cause);
    }

    fn set_mode(&mut self, m: ModeRequest) -> Result<Reply, ErrorBody> {
        let reply = |s: &Self| {
            Ok(Reply::Done(json!({
                "mode": m.mode(),
                "state": state_name(s.state()),
                "params": m.params_json(),
            })))
        };
        if m == ModeRequest::Position {
            if self.modes.is_active() {
                self.end_mode(Cause::Command(Op::SetMode));
            } else {
                // Position control is what runs outside the modes: nothing to
                // change, but say so where it cannot hold.
                match self.state() {
                    OperatorState::Enabled | OperatorState::Moving => {}
                    _ => self.supervisor.may_move()?,
                }
            }
            return reply(self);
        }
        if self.modes.is_active() {
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                format!(
                    "the arm is in {}; send set_mode {{\"mode\":\"position\"}} first, then the new mode",
                    state_name(self.state())
                ),
            ));
        }
        self.supervisor.may_move()?;
        if self.planner.is_moving() || self.cartesian.is_some() {
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                "a motion is running; wait for it to finish or send stop",
            ));
        }
        // The mode starts where the arm is held, at rest.
        let n = self.dof;
        self.setpoint.q[..n].copy_from_slice(self.planner.hold());
        self.setpoint.dq = [0.0; MAX_JOINTS];
        self.modes.begin(&self.assembly, &m, &self.setpoint);
        self.supervisor.begin_mode(match m {
            ModeRequest::HandGuide(_) => OperatorState::HandGuiding,
            _ => OperatorState::ForceControl,
        });
        reply(self)
    }

    fn start_line(&mut self, plan: LinePlan) -> Result<Reply, ErrorBody> {
        self.supervisor.may_move()?;
        self.still_at(&plan.start, "the line was being checked; send move_l again")?;
        self.cartesian = Some(Cartesian::Line(LineMotion::new(plan)));
        self.supervisor.begin_motion(Op::MoveL);
        Ok(Reply::Done(json!({
            "duration_s": plan.duration() / self.planner.requested_override(),
            "length_m": plan.path.length(),
            "speed": plan.tcp_speed,
            "samples_checked": plan.samples,
        })))
    }

    fn jog(&mut self, j: &Jog) -> Result<Reply, ErrorBody> {
        jog::check(j, self.dof)?;
        if let Some(Cartesian::Jog(m)) = &mut self.cartesian {
            if m.same_axis(j) {
                m.renew(j);
                return Ok(Reply::Done(json!({ "state": state_name(self.state()) })));
            }
        }
        self.supervisor.may_move()?;
        if j.speed == 0.0 {
            return Ok(Reply::Done(json!({ "state": state_name(self.state()) })));
        }
        self.cartesian = Some(Cartesian::Jog(JogMotion::new(j)));
        self.supervisor.begin_motion(Op::Jog);
        Ok(Reply::Done(json!({ "state": state_name(self.state()) })))
    }

    fn start_move(
        &mut self,
        op: Op,
        target: &[f64],
        speed: Option<f64>,
    ) -> Result<Reply, ErrorBody> {
        // Malformed and out-of-limit targets are refused whatever the state,
        // so the operator learns about them first.
        self.planner.check_target(target).map_err(|e| e.to_body())?;
        self.supervisor.may_move()?;
        let duration = self
            .planner
            .move_j(target, speed)
            .map_err(|e| e.to_body())?;
        if self.planner.is_moving() {
            self.supervisor.begin_motion(op);
        }
        Ok(Reply::Done(json!({ "duration_s": duration })))
    }

    /// The controller as the rest of the service sees it; `cycles`, `misses`
    /// and `time` are the cycle task's to fill in.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            state: self.supervisor.state(),
            link_up: self.feedback.is_some(),
            feedback: self.feedback,
            measured: self.measured,
            fault: self.supervisor.fault(),
            estop_latched: self.supervisor.estop_latched(),
            enable_pending: self.supervisor.enable_requested(),
            setpoints: self.setpoints,
            speed_override: self.planner.requested_override(),
            cycles: 0,
            misses: 0,
            time: 0.0,
            tau_ext: *self.collision.tau_ext(),
            hold: {
                let mut h = [0.0; MAX_JOINTS];
                h[..self.dof].copy_from_slice(self.planner.hold());
                h
            },
            program: self.program.as_ref().map(ProgramRun::status),
            force: self.modes.snapshot(),
        }
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::collision::thresholds;
    use proto::canopen::Cia402State;
    use proto::hmi::ErrorCode;
    use proto::modbus::{JointFeedback, StatusWord};

    const DT: f64 = 0.002;

    fn controller() -> Controller {
        let a = kinematics::Assembly::builtin("paper-6dof").unwrap();
        controller_with(thresholds(&a, 15.0))
    }

    fn controller_with(collision_thresholds: [f64; MAX_JOINTS]) -> Controller {
        let a = kinematics::Assembly::builtin("paper-6dof").unwrap();
        Controller::new(Arc::new(a.clone()), Planner::new(&a), collision_thresholds)
    }

    /// A field level that follows the written setpoints at once.
    fn feedback(sp: &Setpoints, drive: Cia402State, q: &[f64; 6]) -> Feedback {
        let mut f = Feedback {
            status: StatusWord(StatusWord::BUS_OK),
            joints_found: 6,
            last_sequence: sp.sequence,
            cycle: sp.sequence,
            ..Default::default()
        };
        // The torque sensors read what holds the arm still: the model's gravity.
        let a = kinematics::Assembly::builtin("paper-6dof").unwrap();
        let mut g = [0.0; 6];
        a.gravity_torques_into(q, &a.payload(), &mut g);
        for j in 0..6 {
            f.joints[j] = JointFeedback {
                position: to_micro(q[j]),
                torque: (g[j] * 1e3).round() as i32,
                drive_status: drive.status_bits(),
                ..Default::default()
            };
        }
        if drive == Cia402State::OperationEnabled {
            f.status.0 |= StatusWord::ALL_ENABLED;
        }
        f
    }

    fn enabled_at(q: &[f64; 6]) -> Controller {
        enable(controller(), q)
    }

    /// `c` enabled with the arm at `q`.
    fn enable(mut c: Controller, q: &[f64; 6]) -> Controller {
        let sp = *c.setpoints();
        c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::SwitchOnDisabled, q)),
            DT,
        );
        assert_eq!(c.command(ControlOp::Enable), Ok(Reply::EnablePending));
        let sp = *c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::SwitchOnDisabled, q)),
            DT,
        );
        assert!(sp.command.has(CommandWord::ENABLE));
        assert_eq!(sp.mode, 0);
        c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::OperationEnabled, q)),
            DT,
        );
        assert_eq!(c.state(), OperatorState::Enabled);
        c
    }

    #[test]
    fn targets_start_at_the_measured_positions_so_nothing_jumps() {
        let q = [0.1, -0.2, 0.3, 0.0, 0.5, -0.6];
        let c = enabled_at(&q);
        let sp = c.setpoints();
        assert_eq!(sp.mode, 1);
        assert_eq!(sp.joint_count, 6);
        for j in 0..6 {
            assert_eq!(sp.target[j], to_micro(q[j]));
            assert_eq!(sp.velocity_ff[j], 0);
        }
        assert_eq!(sp.target[6], 0);
    }

    #[test]
    fn the_sequence_changes_every_cycle_even_while_down() {
        let mut c = controller();
        let a = c.update(LinkInput::Down, DT).sequence;
        let b = c.update(LinkInput::Down, DT).sequence;
        assert_eq!(b, a.wrapping_add(1));
        assert_eq!(c.state(), OperatorState::Disconnected);
    }

    #[test]
    fn a_move_commanded_between_cycles_is_in_the_next_setpoints_planned() {
        // The cycle takes the feedback in when the transaction is back and
        // plans just before the next one: a move that came in between moves
        // the setpoints that next transaction writes (planning right after
        // the feedback, as the cycle once did, put it a transaction later).
        let q = [0.1, -0.2, 0.3, 0.0, 0.5, -0.6];
        let mut c = enabled_at(&q);
        let fb = feedback(c.setpoints(), Cia402State::OperationEnabled, &q);
        c.take_in(LinkInput::Feedback(&fb), DT);
        let before = *c.setpoints();
        let mut target = q;
        target[0] += 0.1;
        c.command(ControlOp::MoveJ(MoveJ {
            target: target.to_vec(),
            speed: Some(0.5),
        }))
        .unwrap();
        assert_eq!(*c.setpoints(), before, "nothing planned until plan()");
        let sp = *c.plan(DT);
        assert_eq!(sp.sequence, before.sequence.wrapping_add(1));
        assert!(sp.velocity_ff[0] > 0, "{sp:?}");
        assert!((1..6).all(|j| sp.velocity_ff[j] == 0), "{sp:?}");
    }

    #[test]
    fn move_j_runs_to_the_target_and_ends_enabled() {
        let mut c = enabled_at(&[0.0; 6]);
        let target = [0.2, -0.3, 0.4, 0.0, 0.1, 0.0];
        let r = c
            .command(ControlOp::MoveJ(MoveJ {
                target: target.to_vec(),
                speed: Some(1.0),
            }))
            .unwrap();
        let Reply::Done(v) = r else { panic!() };
        let d = v["duration_s"].as_f64().unwrap();
        assert!(d > 0.0);
        assert_eq!(c.state(), OperatorState::Moving);
        let busy = c.command(ControlOp::Home).unwrap_err();
        assert_eq!(busy.code, ErrorCode::Busy);
        let mut q = [0.0; 6];
        for _ in 0..((d / DT) as usize + 10) {
            let sp = *c.setpoints();
            for j in 0..6 {
                q[j] = proto::modbus::from_micro(sp.target[j]);
            }
            c.update(
                LinkInput::Feedback(&feedback(&sp, Cia402State::OperationEnabled, &q)),
                DT,
            );
        }
        assert_eq!(c.state(), OperatorState::Enabled);
        for j in 0..6 {
            assert_eq!(c.setpoints().target[j], to_micro(target[j]));
        }
        let t: Vec<_> = c.drain_transitions().map(|t| (t.to, t.cause)).collect();
        assert!(t.contains(&(OperatorState::Moving, Cause::Command(Op::MoveJ))));
        assert!(t.contains(&(OperatorState::Enabled, Cause::MotionFinished)));
    }

    #[test]
    fn motion_is_refused_when_not_enabled_and_limits_first() {
        let mut c = controller();
        let sp = *c.setpoints();
        c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::SwitchOnDisabled, &[0.0; 6])),
            DT,
        );
        let e = c
            .command(ControlOp::MoveJ(MoveJ {
                target: vec![0.0; 6],
                speed: None,
            }))
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::NotEnabled);
        let e = c
            .command(ControlOp::MoveJ(MoveJ {
                target: vec![0.0; 5],
                speed: None,
            }))
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        let e = c
            .command(ControlOp::MoveJ(MoveJ {
                target: vec![0.0, 0.0, 10.0, 0.0, 0.0, 0.0],
                speed: None,
            }))
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::Limit);
        assert!(e.message.contains("joint 3"), "{}", e.message);
    }

    #[test]
    fn estop_quick_stops_and_drops_cyclic_mode() {
        let mut c = enabled_at(&[0.0; 6]);
        c.command(ControlOp::MoveJ(MoveJ {
            target: vec![0.5; 6],
            speed: None,
        }))
        .unwrap();
        for _ in 0..50 {
            let sp = *c.setpoints();
            c.update(
                LinkInput::Feedback(&feedback(&sp, Cia402State::OperationEnabled, &[0.01; 6])),
                DT,
            );
        }
        c.command(ControlOp::Estop).unwrap();
        let sp = *c.update(
            LinkInput::Feedback(&feedback(
                c.setpoints(),
                Cia402State::QuickStopActive,
                &[0.01; 6],
            )),
            DT,
        );
        assert_eq!(c.state(), OperatorState::EmergencyStop);
        assert!(sp.command.has(CommandWord::QUICK_STOP));
        assert!(!sp.command.has(CommandWord::ENABLE));
        assert_eq!(sp.mode, 0);
        assert_eq!(sp.target[0], to_micro(0.01));
        let shut = c.shutdown_setpoints();
        assert_eq!(shut.command, CommandWord(CommandWord::QUICK_STOP));
    }

    #[test]
    fn set_payload_changes_the_observer_s_model_and_is_refused_while_moving() {
        // The arm carries 4 kg more than the catalog says: its sensors read
        // that load, which is an external torque to a model without it.
        let q = [0.0, -0.4, 0.9, 0.0, 0.5, 0.0];
        let a = kinematics::Assembly::builtin("paper-6dof").unwrap();
        let heavy = Payload::at_flange(a.payload().mass + 4.0);
        let mut g = [0.0; 6];
        a.gravity_torques_into(&q, &heavy, &mut g);
        let mut c = Controller::new(
            Arc::new(a.clone()),
            Planner::new(&a),
            [f64::INFINITY; MAX_JOINTS],
        );
        let fb = |sp: &Setpoints, drive: Cia402State| {
            let mut f = feedback(sp, drive, &q);
            for j in 0..6 {
                f.joints[j].torque = (g[j] * 1e3).round() as i32;
            }
            f
        };
        let run = |c: &mut Controller, cycles: usize| {
            for _ in 0..cycles {
                let sp = *c.setpoints();
                c.update(
                    LinkInput::Feedback(&fb(&sp, Cia402State::OperationEnabled)),
                    DT,
                );
            }
        };
        run(&mut c, 100);
        let before = c.snapshot().tau_ext[1];
        assert!(before.abs() > 5.0, "{before}");
        let bad = payload_from_wire(&proto::hmi::Payload {
            mass_kg: 12.0,
            com: [0.0; 3],
        })
        .unwrap_err();
        assert_eq!(bad.code, ErrorCode::BadRequest);
        assert!(bad.message.contains("mass_kg 12"), "{}", bad.message);
        assert!(payload_from_wire(&proto::hmi::Payload {
            mass_kg: 1.0,
            com: [0.0, 0.0, 0.8],
        })
        .is_err());
        let p = payload_from_wire(&proto::hmi::Payload {
            mass_kg: heavy.mass,
            com: [0.0; 3],
        })
        .unwrap();
        let Reply::Done(v) = c.command(ControlOp::SetPayload(p)).unwrap() else {
            panic!()
        };
        assert_eq!(v["mass_kg"], heavy.mass);
        run(&mut c, 100);
        let after = c.snapshot().tau_ext[1];
        assert!(after.abs() < 0.2, "{after}");
        // Not while a motion runs.
        let sp = *c.setpoints();
        c.update(
            LinkInput::Feedback(&fb(&sp, Cia402State::SwitchOnDisabled)),
            DT,
        );
        c.command(ControlOp::Enable).unwrap();
        run(&mut c, 3);
        assert_eq!(c.state(), OperatorState::Enabled);
        c.command(ControlOp::MoveJ(MoveJ {
            target: vec![0.3, -0.4, 0.9, 0.0, 0.5, 0.0],
            speed: None,
        }))
        .unwrap();
        let e = c.command(ControlOp::SetPayload(p)).unwrap_err();
        assert_eq!(e.code, ErrorCode::Busy);
    }

    #[test]
    fn stop_while_enabled_is_harmless() {
        let mut c = enabled_at(&[0.0; 6]);
        assert!(c.command(ControlOp::Stop).is_ok());
        assert_eq!(c.state(), OperatorState::Enabled);
    }

    #[test]
    fn a_lost_link_holds_and_needs_a_new_enable() {
        let mut c = enabled_at(&[0.0; 6]);
        c.command(ControlOp::MoveJ(MoveJ {
            target: vec![0.5; 6],
            speed: None,
        }))
        .unwrap();
        c.update(LinkInput::Down, DT);
        assert_eq!(c.state(), OperatorState::Disconnected);
        let sp = *c.setpoints();
        let sp = *c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::OperationEnabled, &[0.0; 6])),
            DT,
        );
        assert_eq!(c.state(), OperatorState::Disabled);
        assert_eq!(sp.mode, 0);
        assert!(!sp.command.has(CommandWord::ENABLE));
        assert!(c.snapshot().link_up);
    }

    #[test]
    fn samples_displaced_in_time_stop_position_control_but_not_a_mode() {
        use crate::force_mode::parse;
        use proto::hmi::{ControlMode, SetMode};
        let q = [0.0, -0.305_67, 0.632_32, 0.0, 2.814_95, 0.0];
        // Every block sampled half a millisecond off its cycle, one way and
        // the other: the observer cannot use them, the modes' estimate can.
        let run = |c: &mut Controller| {
            for k in 0..200 {
                let mut p = q;
                for v in &mut p {
                    *v += if k % 2 == 0 { 5e-4 } else { -5e-4 };
                }
                let sp = *c.setpoints();
                c.update(
                    LinkInput::Feedback(&feedback(&sp, Cia402State::OperationEnabled, &p)),
                    DT,
                );
            }
        };
        let mut c = enabled_at(&q);
        run(&mut c);
        assert_eq!(c.state(), OperatorState::ProtectiveStop, "position control");
        // With the collision stop off the estimate is only reported: its
        // being unknown stops nothing.
        let mut c = enable(controller_with([f64::INFINITY; MAX_JOINTS]), &q);
        assert_eq!(c.state(), OperatorState::Enabled);
        run(&mut c);
        assert_eq!(c.state(), OperatorState::Enabled, "collision stop off");
        let mut c = enabled_at(&q);
        c.command(ControlOp::SetMode(
            parse(&SetMode {
                mode: ControlMode::HandGuide,
                params: Value::Null,
            })
            .unwrap(),
        ))
        .unwrap();
        run(&mut c);
        assert_eq!(c.state(), OperatorState::HandGuiding);
    }

    #[test]
    fn set_mode_runs_from_enabled_only_and_stop_ends_it_holding() {
        use crate::force_mode::parse;
        use proto::hmi::{ControlMode, SetMode};
        let q = [0.0, -0.305_67, 0.632_32, 0.0, 2.814_95, 0.0];
        let mode = |m: ControlMode| {
            ControlOp::SetMode(
                parse(&SetMode {
                    mode: m,
                    params: Value::Null,
                })
                .unwrap(),
            )
        };
        // Disabled: not_enabled, nothing changes.
        let mut c = controller();
        let sp = *c.setpoints();
        c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::SwitchOnDisabled, &q)),
            DT,
        );
        let e = c.command(mode(ControlMode::HandGuide)).unwrap_err();
        assert_eq!(e.code, ErrorCode::NotEnabled);
        let mut c = enabled_at(&q);
        let Reply::Done(v) = c.command(mode(ControlMode::HandGuide)).unwrap() else {
            panic!()
        };
        assert_eq!(v["mode"], "hand_guide");
        assert_eq!(v["params"]["virtual_mass_kg"], 10.0);
        assert_eq!(c.state(), OperatorState::HandGuiding);
        assert_eq!(c.snapshot().force.mode, ControlMode::HandGuide);
        // Busy for another mode and for motion; the arm stands unpushed.
        assert_eq!(
            c.command(mode(ControlMode::Force)).unwrap_err().code,
            ErrorCode::Busy
        );
        assert_eq!(
            c.command(ControlOp::Home).unwrap_err().code,
            ErrorCode::Busy
        );
        for _ in 0..50 {
            let sp = *c.setpoints();
            c.update(
                LinkInput::Feedback(&feedback(&sp, Cia402State::OperationEnabled, &q)),
                DT,
            );
        }
        assert_eq!(c.state(), OperatorState::HandGuiding);
        for j in 0..6 {
            assert!((proto::modbus::from_micro(c.setpoints().target[j]) - q[j]).abs() < 1e-5);
        }
        c.command(ControlOp::Stop).unwrap();
        assert_eq!(c.state(), OperatorState::Enabled);
        assert_eq!(c.snapshot().force.mode, ControlMode::Position);
        // Force mode, ended by set_mode position.
        c.command(mode(ControlMode::Force)).unwrap();
        assert_eq!(c.state(), OperatorState::ForceControl);
        assert_eq!(c.snapshot().force.setpoint_n, Some(20.0));
        let Reply::Done(v) = c.command(mode(ControlMode::Position)).unwrap() else {
            panic!()
        };
        assert_eq!(v["state"], "enabled");
        // A mode does not outlive an emergency stop.
        c.command(mode(ControlMode::HandGuide)).unwrap();
        c.command(ControlOp::Estop).unwrap();
        let sp = *c.setpoints();
        c.update(
            LinkInput::Feedback(&feedback(&sp, Cia402State::QuickStopActive, &q)),
            DT,
        );
        assert_eq!(c.state(), OperatorState::EmergencyStop);
        assert_eq!(c.snapshot().force.mode, ControlMode::Position);
        // While moving: busy.
        let mut c = enabled_at(&q);
        c.command(ControlOp::MoveJ(MoveJ {
            target: vec![0.2, -0.3, 0.6, 0.0, 2.8, 0.0],
            speed: None,
        }))
        .unwrap();
        assert_eq!(
            c.command(mode(ControlMode::HandGuide)).unwrap_err().code,
            ErrorCode::Busy
        );
    }
}
