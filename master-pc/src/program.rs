//! Programs: waypoints checked end to end before anything moves, then run segment by segment through the joint planner and the line executor.
//!
//! Pure: no tokio. [`plan`] runs off the cycle: it walks the waypoints from
//! the held position, each segment from the previous one's end, with the
//! same checks the single moves make (the joint planner's limits for
//! `move_j`, IK to the solution nearest the previous end for `move_p`, the
//! whole sampled path of [`plan_line`] for `move_l`), and refuses the program
//! naming the first waypoint that fails. The cycle then keeps a
//! [`ProgramRun`]: a cursor over the checked segments that the controller
//! asks for the next one when a motion ends. Nothing here allocates once
//! the plan is made.

use kinematics::Assembly;
use proto::hmi::{ErrorBody, ErrorCode, OperatorState, ProgramState, ProgramTelemetry, Waypoint};
use proto::modbus::MAX_JOINTS;

use crate::cartesian::{plan_line, pose_target, LinePlan, Pose};
use crate::planner::{Finish, Planner};
use crate::supervisor::{state_name, Cause, Op};

/// Most waypoints one program may have (as many as the console stores).
pub const MAX_WAYPOINTS: usize = 10_000;
/// Longest program name, bytes of UTF-8 (the console's names are at most 64 characters).
pub const MAX_NAME_BYTES: usize = 64;
/// How far a resumed line may end from the joint positions the program was
/// checked for, rad (m) on any joint: further, the rest of the program
/// would start in a configuration nobody checked.
pub const RESUME_END_TOLERANCE: f64 = 1e-3;

/// A program's name, held inline so that the cycle's snapshot can carry it
/// without allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProgramName {
    /// The UTF-8 bytes; only the first `len` count.
    bytes: [u8; MAX_NAME_BYTES],
    /// Bytes in use; 0 when the program has no name.
    len: u8,
}

impl ProgramName {
    /// The name `run_program` gave, checked: 1–64 bytes, no control characters.
    pub fn from_wire(name: Option<&str>) -> Result<ProgramName, ErrorBody> {
        let mut out = ProgramName {
            bytes: [0; MAX_NAME_BYTES],
            len: 0,
        };
        let Some(name) = name else { return Ok(out) };
        if name.is_empty() || name.len() > MAX_NAME_BYTES || name.chars().any(char::is_control) {
            return Err(ErrorBody::new(
                ErrorCode::BadRequest,
                format!(
                    "program name {name:?} is not valid; give 1 to {MAX_NAME_BYTES} bytes without control characters, or leave name out"
                ),
            ));
        }
        out.bytes[..name.len()].copy_from_slice(name.as_bytes());
        out.len = name.len() as u8;
        Ok(out)
    }

    /// The name, if the program has one.
    pub fn get(&self) -> Option<&str> {
        (self.len > 0).then(|| {
            std::str::from_utf8(&self.bytes[..usize::from(self.len)]).expect("checked UTF-8")
        })
    }
}

/// One checked segment of a program: how to get from the previous waypoint to this one.
// Plain values, so that the cycle copies the next one out of the plan
// without touching the heap; the plan's vector is allocated once, off the
// cycle.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Segment {
    /// A synchronized joint move (`move_j`, or `move_p` through its IK solution).
    Joint {
        /// `move_j` or `move_p`.
        op: Op,
        /// Joint target, rad (m).
        target: [f64; MAX_JOINTS],
        /// Fraction of the joint speed limits as the request gave it.
        speed: Option<f64>,
        /// Duration at full override from the previous waypoint, s.
        duration: f64,
    },
    /// A straight line (`move_l`).
    Line {
        /// The checked path from the previous waypoint; `None` when the
        /// previous waypoint is already this pose.
        plan: Option<LinePlan>,
        /// The target pose, for a resume that replans from where the arm stands.
        target: Pose,
        /// TCP speed as the request gave it, m/s.
        speed: Option<f64>,
        /// The joint positions at the end, as checked.
        end: [f64; MAX_JOINTS],
    },
}

impl Segment {
    /// The single move this segment is.
    pub fn op(&self) -> Op {
        match self {
            Segment::Joint { op, .. } => *op,
            Segment::Line { .. } => Op::MoveL,
        }
    }

    /// Duration at full override, s.
    pub fn duration(&self) -> f64 {
        match self {
            Segment::Joint { duration, .. } => *duration,
            Segment::Line { plan, .. } => plan.as_ref().map_or(0.0, LinePlan::duration),
        }
    }

    /// The joint positions it ends at.
    pub fn end(&self) -> &[f64; MAX_JOINTS] {
        match self {
            Segment::Joint { target, .. } => target,
            Segment::Line { end, .. } => end,
        }
    }
}

/// A program checked from end to end, ready for the cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct ProgramPlan {
    /// The name to show in telemetry.
    pub name: ProgramName,
    /// The joint positions it was checked from (the held position then).
    pub start: [f64; MAX_JOINTS],
    /// One per waypoint, in order.
    pub segments: Vec<Segment>,
}

impl ProgramPlan {
    /// Duration of the whole program at full override, s.
    pub fn duration(&self) -> f64 {
        self.segments.iter().map(Segment::duration).sum()
    }
}

fn move_name(w: &Waypoint) -> &'static str {
    match w {
        Waypoint::MoveJ(_) => "move_j",
        Waypoint::MoveL(_) => "move_l",
        Waypoint::MoveP(_) => "move_p",
    }
}

/// Checks what can be checked without the arm: the name and the number of waypoints.
pub fn check_shape(p: &proto::hmi::Program) -> Result<ProgramName, ErrorBody> {
    let name = ProgramName::from_wire(p.name.as_deref())?;
    if p.waypoints.is_empty() {
        return Err(ErrorBody::new(
            ErrorCode::BadRequest,
            "the program has no waypoints; send at least one {\"move\":\"move_j\"|\"move_l\"|\"move_p\",…}",
        ));
    }
    if p.waypoints.len() > MAX_WAYPOINTS {
        return Err(ErrorBody::new(
            ErrorCode::BadRequest,
            format!(
                "the program has {} waypoints; at most {MAX_WAYPOINTS} are allowed, split it",
                p.waypoints.len()
            ),
        ));
    }
    Ok(name)
}

/// Checks every segment of `p` from joint position `start`, each from the
/// previous waypoint's end, and plans it. The first failure refuses the
/// whole program with the single move's error code and a message naming the
/// waypoint (counted from 1).
pub fn plan(
    a: &Assembly,
    start: &[f64],
    p: &proto::hmi::Program,
) -> Result<ProgramPlan, ErrorBody> {
    let name = check_shape(p)?;
    let n = a.dof();
    if start.len() != n {
        return Err(ErrorBody::new(
            ErrorCode::Internal,
            "the held position does not fit the assembly; report this with the request",
        ));
    }
    let count = p.waypoints.len();
    // The joint planner does the joint moves' checks and duration, exactly
    // as for a single move_j, from each segment's start.
    let mut joints = Planner::new(a);
    let mut prev = [0.0; MAX_JOINTS];
    prev[..n].copy_from_slice(start);
    let mut segments = Vec::with_capacity(count);
    for (i, w) in p.waypoints.iter().enumerate() {
        let at = |e: ErrorBody| {
            ErrorBody::new(
                e.code,
                format!(
                    "waypoint {} of {count} ({}) is refused and nothing moved: {}",
                    i + 1,
                    move_name(w),
                    e.message
                ),
            )
        };
        let seg = match w {
            Waypoint::MoveJ(m) => {
                joint_segment(&mut joints, Op::MoveJ, &prev[..n], &m.target, m.speed).map_err(at)?
            }
            Waypoint::MoveP(m) => {
                let pose = Pose::from_wire(&m.target).map_err(at)?;
                let q = pose_target(a, &pose, &prev[..n]).map_err(at)?;
                joint_segment(&mut joints, Op::MoveP, &prev[..n], &q, m.speed).map_err(at)?
            }
            Waypoint::MoveL(m) => {
                let pose = Pose::from_wire(&m.target).map_err(at)?;
                let line = plan_line(a, &prev[..n], &pose, m.speed).map_err(|e| at(e.to_body()))?;
                Segment::Line {
                    plan: line,
                    target: pose,
                    speed: m.speed,
                    end: line.map_or(prev, |l| l.end),
                }
            }
        };
        prev = *seg.end();
        segments.push(seg);
    }
    let mut from = [0.0; MAX_JOINTS];
    from[..n].copy_from_slice(start);
    Ok(ProgramPlan {
        name,
        start: from,
        segments,
    })
}

fn joint_segment(
    joints: &mut Planner,
    op: Op,
    from: &[f64],
    target: &[f64],
    speed: Option<f64>,
) -> Result<Segment, ErrorBody> {
    joints.hold_at(from);
    let duration = joints.move_j(target, speed).map_err(|e| e.to_body())?;
    let mut t = [0.0; MAX_JOINTS];
    t[..target.len()].copy_from_slice(target);
    Ok(Segment::Joint {
        op,
        target: t,
        speed,
        duration,
    })
}

/// Why a program ended before its last waypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ProgramEnd {
    /// The operator sent `stop`.
    Stop,
    /// The arm left `enabled` and `moving`: a stop, a fault, a lost link,
    /// `disable`, or another control mode.
    Left {
        /// The state it went to.
        state: OperatorState,
        /// The supervisor's reason, where it keeps one.
        cause: Option<Cause>,
    },
    /// A segment's motion came to rest short of its waypoint without a pause.
    Interrupted,
    /// A checked segment could not start (a bug: it was checked before).
    SegmentRefused,
}

/// Where a program is, as the controller keeps it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RunState {
    /// Moving through its waypoints.
    Running,
    /// `pause_program` was accepted; the motion decelerates on its path.
    Pausing,
    /// At rest on its path; `resume_program` goes on.
    Paused,
    /// Reached its last waypoint.
    Done,
    /// Ended before its last waypoint.
    Stopped,
}

/// The line to replan for a resume: the waypoint's pose and the TCP speed asked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineGoal {
    /// Target pose of the waypoint.
    pub target: Pose,
    /// TCP speed as the request gave it, m/s.
    pub speed: Option<f64>,
}

/// A program as the snapshot carries it: everything telemetry shows, and
/// what a resume needs to plan off the cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProgramStatus {
    /// Counts the programs accepted since start; a resume names the run it is for.
    pub run: u64,
    /// The name given.
    pub name: ProgramName,
    /// The waypoint being moved to, from 0; `count` when done.
    pub index: usize,
    /// Number of waypoints.
    pub count: usize,
    /// Where it is (decelerating to a pause shows as paused).
    pub state: ProgramState,
    /// Whether it still decelerates to its pause.
    pub pausing: bool,
    /// Why it ended, when it ended before its last waypoint.
    pub end: Option<ProgramEnd>,
    /// While paused before a `move_l` waypoint: the line to replan.
    pub resume_line: Option<LineGoal>,
}

impl ProgramStatus {
    /// The telemetry part.
    pub fn to_wire(&self) -> ProgramTelemetry {
        ProgramTelemetry {
            name: self.name.get().map(str::to_owned),
            index: self.index,
            count: self.count,
            state: self.state,
            message: self.end.map(|e| self.end_message(e)),
        }
    }

    fn end_message(&self, e: ProgramEnd) -> String {
        let at = format!(
            "the program ended before waypoint {} of {}",
            self.index + 1,
            self.count
        );
        match e {
            ProgramEnd::Stop => {
                format!("{at}: operator command stop; send run_program to run a program again")
            }
            ProgramEnd::Left { state, cause } => {
                let why = match (state, cause) {
                    (_, Some(c)) => format!(": {c}"),
                    (OperatorState::Disconnected, None) => {
                        ": the link to motion-ctrl was lost".to_owned()
                    }
                    (OperatorState::Disabled, None) => ": the drives were disabled".to_owned(),
                    (OperatorState::EmergencyStop, None) => {
                        ": emergency stop; send estop_release and reset".to_owned()
                    }
                    (_, None) => String::new(),
                };
                format!(
                    "{at}: the arm went to {}{why}; nothing resumes by itself, send run_program to run a program again",
                    state_name(state)
                )
            }
            ProgramEnd::Interrupted => format!(
                "{at}: its motion came to rest short of the waypoint; send run_program to run a program again"
            ),
            ProgramEnd::SegmentRefused => format!(
                "{at}: the segment could not start although it was checked; report this with the program"
            ),
        }
    }
}

/// How a resume goes on with the waypoint it was heading to.
// It travels boxed (in `Resume`) and is taken apart in the command step.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ResumeLine {
    /// A joint waypoint: the controller replans it in the cycle's command step.
    Joint,
    /// A `move_l` waypoint, replanned off the cycle from where the arm stands.
    Line(LinePlan),
    /// A `move_l` waypoint the arm already stands at.
    AtTarget,
}

/// A `resume_program` as the cycle gets it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resume {
    /// The run it was planned for (`ProgramStatus::run`); `None` when no
    /// program was paused as the request was read.
    pub run: Option<u64>,
    /// The waypoint it was planned for, from 0.
    pub index: usize,
    /// How to go on.
    pub line: ResumeLine,
}

/// A program in the cycle: its checked segments and where it is.
#[derive(Debug, Clone, PartialEq)]
pub struct ProgramRun {
    /// The checked program.
    plan: Box<ProgramPlan>,
    /// Which program since start this is.
    run: u64,
    /// The segment being run (or paused in), from 0; the count when done.
    index: usize,
    /// Where it is.
    state: RunState,
    /// Why it ended early.
    end: Option<ProgramEnd>,
}

impl ProgramRun {
    /// A program about to start at its first waypoint.
    pub fn new(plan: Box<ProgramPlan>, run: u64) -> ProgramRun {
        ProgramRun {
            plan,
            run,
            index: 0,
            state: RunState::Running,
            end: None,
        }
    }

    /// Which program since start this is.
    pub fn run(&self) -> u64 {
        self.run
    }

    /// Number of waypoints.
    pub fn count(&self) -> usize {
        self.plan.segments.len()
    }

    /// The waypoint being moved to, from 0.
    pub fn index(&self) -> usize {
        self.index
    }

    /// Whether it moves through its waypoints (not pausing, paused or ended).
    pub fn is_running(&self) -> bool {
        self.state == RunState::Running
    }

    /// The segment to start now: the current one while running.
    pub fn next_segment(&self) -> Option<Segment> {
        match self.state {
            RunState::Running => self.plan.segments.get(self.index).copied(),
            _ => None,
        }
    }

    /// The segment being run or paused in.
    pub fn current(&self) -> Option<&Segment> {
        self.plan.segments.get(self.index)
    }

    /// Duration from the waypoint after the current one to the end, at full override, s.
    pub fn rest_duration(&self) -> f64 {
        self.plan
            .segments
            .iter()
            .skip(self.index + 1)
            .map(Segment::duration)
            .sum()
    }

    /// A motion of the program came to rest: on to the next waypoint after
    /// reaching one, or paused where a pause stopped it.
    pub fn advance(&mut self, f: Finish) {
        match (self.state, f) {
            (RunState::Running | RunState::Pausing, Finish::Reached) => {
                self.index += 1;
                if self.index >= self.count() {
                    self.index = self.count();
                    self.state = RunState::Done;
                } else if self.state == RunState::Pausing {
                    self.state = RunState::Paused;
                }
            }
            (RunState::Pausing, Finish::Stopped) => self.state = RunState::Paused,
            (RunState::Running, Finish::Stopped) => self.finish(ProgramEnd::Interrupted),
            // A motion of its own while paused (a jog), or after the end.
            _ => {}
        }
    }

    /// Ends a program that has not ended yet.
    pub fn finish(&mut self, why: ProgramEnd) {
        if matches!(
            self.state,
            RunState::Running | RunState::Pausing | RunState::Paused
        ) {
            self.state = RunState::Stopped;
            self.end = Some(why);
        }
    }

    /// Ends the program when the arm left the states it can run in.
    pub fn supervise(&mut self, state: OperatorState, cause: Option<Cause>) {
        if !matches!(state, OperatorState::Enabled | OperatorState::Moving) {
            self.finish(ProgramEnd::Left { state, cause });
        }
    }

    /// Accepts `pause_program`; the caller decelerates the motion.
    pub fn pause(&mut self) -> Result<(), ErrorBody> {
        match self.state {
            RunState::Running => {
                self.state = RunState::Pausing;
                Ok(())
            }
            RunState::Pausing | RunState::Paused => Err(ErrorBody::new(
                ErrorCode::BadRequest,
                format!(
                    "the program is already paused before waypoint {} of {}; send resume_program to go on or stop to end it",
                    self.index + 1,
                    self.count()
                ),
            )),
            RunState::Done | RunState::Stopped => Err(no_program_running()),
        }
    }

    /// Checks that `r` may resume this program now; the caller then checks
    /// that the arm may move and calls [`ProgramRun::resume`].
    pub fn check_resume(&self, r: &Resume) -> Result<(), ErrorBody> {
        match self.state {
            RunState::Paused => {}
            RunState::Running => {
                return Err(ErrorBody::new(
                    ErrorCode::Busy,
                    "the program is running, not paused; send pause_program first",
                ))
            }
            RunState::Pausing => {
                return Err(ErrorBody::new(
                    ErrorCode::Busy,
                    "the program is still decelerating to its pause; send resume_program again once the state is enabled",
                ))
            }
            RunState::Done | RunState::Stopped => return Err(no_program_paused()),
        }
        let line = matches!(self.current(), Some(Segment::Line { .. }));
        let fits = match r.line {
            ResumeLine::Joint => !line,
            ResumeLine::Line(_) | ResumeLine::AtTarget => line,
        };
        if r.run != Some(self.run) || r.index != self.index || !fits {
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                "the program changed while resume_program was being planned; send resume_program again",
            ));
        }
        if let (ResumeLine::Line(plan), Some(seg)) = (&r.line, self.current()) {
            let checked = seg.end();
            if let Some(j) =
                (0..MAX_JOINTS).find(|&j| (plan.end[j] - checked[j]).abs() > RESUME_END_TOLERANCE)
            {
                return Err(ErrorBody::new(
                    ErrorCode::Unreachable,
                    format!(
                        "from where the arm stands the line to waypoint {} ends in another arm configuration than the program was checked for (joint {} off by {:.2}°); move the arm back towards the path, or send run_program again",
                        self.index + 1,
                        j + 1,
                        (plan.end[j] - checked[j]).abs().to_degrees()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The program goes on (after [`ProgramRun::check_resume`]).
    pub fn resume(&mut self) {
        if self.state == RunState::Paused {
            self.state = RunState::Running;
        }
    }

    /// The program as the snapshot carries it.
    pub fn status(&self) -> ProgramStatus {
        let state = match self.state {
            RunState::Running => ProgramState::Running,
            RunState::Pausing | RunState::Paused => ProgramState::Paused,
            RunState::Done => ProgramState::Done,
            RunState::Stopped => ProgramState::Stopped,
        };
        let resume_line = match (self.state, self.current()) {
            (RunState::Paused, Some(Segment::Line { target, speed, .. })) => Some(LineGoal {
                target: *target,
                speed: *speed,
            }),
            _ => None,
        };
        ProgramStatus {
            run: self.run,
            name: self.plan.name,
            index: self.index,
            count: self.count(),
            state,
            pausing: self.state == RunState::Pausing,
            end: self.end,
            resume_line,
        }
    }
}

/// `pause_program` without a running program.
pub fn no_program_running() -> ErrorBody {
    ErrorBody::new(
        ErrorCode::BadRequest,
        "no program is running, so there is nothing to pause; start one with run_program",
    )
}

/// `resume_program` without a paused program.
pub fn no_program_paused() -> ErrorBody {
    ErrorBody::new(
        ErrorCode::BadRequest,
        "no program is paused; resume_program goes on with a program paused by pause_program (a stopped or finished one does not resume: send run_program)",
    )
}

/// The refusals of a motion that are known before planning: a long check
/// is not worth making while the arm cannot move anyway. The cycle refuses
/// the other states when the plan arrives.
pub fn refuse_early(state: OperatorState) -> Result<(), ErrorBody> {
    match state {
        OperatorState::Moving => Err(ErrorBody::new(
            ErrorCode::Busy,
            "a motion is running; wait for it to finish or send stop",
        )),
        OperatorState::Disabled => Err(ErrorBody::new(
            ErrorCode::NotEnabled,
            "the drives are not enabled; send enable first",
        )),
        _ => Ok(()),
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use std::f64::consts::PI;
    use std::sync::Arc;

    use proto::canopen::Cia402State;
    use proto::hmi::{MoveJ, MovePose, Program, TcpPose};
    use proto::modbus::{from_micro, to_micro, Feedback, JointFeedback, StatusWord};

    use super::*;
    use crate::controller::{ControlOp, Controller, LinkInput, Reply};

    const DT: f64 = 0.002;
    /// A regular pose the scenarios start from.
    const Q0: [f64; 6] = [0.1, -1.2, 1.0, 0.2, 0.5, -0.1];

    fn arm() -> Assembly {
        Assembly::builtin("paper-6dof").unwrap()
    }

    fn down(x: f64, y: f64, z: f64) -> TcpPose {
        TcpPose {
            position: [x, y, z],
            rpy: [0.0, PI, 0.0],
        }
    }

    /// The joints of the flange pointing down at (0.4, 0.1, 0.3), nearest Q0.
    fn q_a(a: &Assembly) -> Vec<f64> {
        pose_target(a, &Pose::from_wire(&down(0.4, 0.1, 0.3)).unwrap(), &Q0[..]).unwrap()
    }

    /// move_j to A, move_l to B (100 mm along −y), move_p to C.
    fn three(a: &Assembly, name: Option<&str>) -> Program {
        Program {
            name: name.map(str::to_owned),
            waypoints: vec![
                Waypoint::MoveJ(MoveJ {
                    target: q_a(a),
                    speed: Some(0.8),
                }),
                Waypoint::MoveL(MovePose {
                    target: down(0.4, 0.0, 0.3),
                    speed: Some(0.2),
                }),
                Waypoint::MoveP(MovePose {
                    target: down(0.35, -0.1, 0.25),
                    speed: Some(0.8),
                }),
            ],
        }
    }

    /// A controller driving an arm that follows its setpoints at once.
    struct Bench {
        c: Controller,
        a: Assembly,
        q: [f64; 6],
        drive: Cia402State,
    }

    impl Bench {
        fn enabled_at(q: [f64; 6]) -> Bench {
            let a = arm();
            let c = Controller::new(
                Arc::new(a.clone()),
                Planner::new(&a),
                [f64::INFINITY; MAX_JOINTS],
            );
            let mut b = Bench {
                c,
                a,
                q,
                drive: Cia402State::SwitchOnDisabled,
            };
            b.step();
            assert_eq!(b.c.command(ControlOp::Enable), Ok(Reply::EnablePending));
            b.step();
            b.drive = Cia402State::OperationEnabled;
            b.step();
            assert_eq!(b.c.state(), OperatorState::Enabled);
            b
        }

        fn feedback(&self) -> Feedback {
            let sp = self.c.setpoints();
            let mut f = Feedback {
                status: StatusWord(StatusWord::BUS_OK),
                joints_found: 6,
                last_sequence: sp.sequence,
                cycle: sp.sequence,
                ..Default::default()
            };
            let mut g = [0.0; 6];
            self.a
                .gravity_torques_into(&self.q, &self.a.payload(), &mut g);
            for j in 0..6 {
                f.joints[j] = JointFeedback {
                    position: to_micro(self.q[j]),
                    torque: (g[j] * 1e3).round() as i32,
                    drive_status: self.drive.status_bits(),
                    ..Default::default()
                };
            }
            if self.drive == Cia402State::OperationEnabled {
                f.status.0 |= StatusWord::ALL_ENABLED;
            }
            f
        }

        /// One cycle: the arm takes the last setpoints, the controller the feedback.
        fn step(&mut self) {
            let sp = *self.c.setpoints();
            if sp.mode == 1 && self.drive == Cia402State::OperationEnabled {
                for j in 0..6 {
                    self.q[j] = from_micro(sp.target[j]);
                }
            }
            let fb = self.feedback();
            self.c.update(LinkInput::Feedback(&fb), DT);
        }

        fn status(&self) -> ProgramStatus {
            self.c.snapshot().program.expect("a program")
        }

        /// Steps until `done` holds; the joints of every cycle.
        fn run_until(&mut self, limit: usize, done: impl Fn(&Bench) -> bool) -> Vec<[f64; 6]> {
            let mut trace = Vec::new();
            for _ in 0..limit {
                self.step();
                trace.push(self.q);
                if done(self) {
                    return trace;
                }
            }
            panic!(
                "not done within {limit} cycles: {:?}",
                self.c.snapshot().program
            );
        }

        fn run(&mut self, p: &Program) -> Result<Reply, ErrorBody> {
            let plan = plan(&self.a, &self.c.snapshot().hold[..6], p)?;
            self.c.command(ControlOp::RunProgram(Box::new(plan)))
        }

        /// What the session does for resume_program: a line replanned from the hold.
        fn resume(&mut self) -> Result<Reply, ErrorBody> {
            let snap = self.c.snapshot();
            let st = snap.program.unwrap();
            let line = match st.resume_line {
                None => ResumeLine::Joint,
                Some(g) => match plan_line(&self.a, &snap.hold[..6], &g.target, g.speed).unwrap() {
                    Some(p) => ResumeLine::Line(p),
                    None => ResumeLine::AtTarget,
                },
            };
            self.c.command(ControlOp::ResumeProgram(Box::new(Resume {
                run: Some(st.run),
                index: st.index,
                line,
            })))
        }

        fn tcp(&self) -> nalgebra::Vector3<f64> {
            Pose::at(&self.a, &self.q).p
        }
    }

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    #[test]
    fn a_program_is_checked_from_each_waypoint_s_predecessor() {
        let a = arm();
        let p = plan(&a, &Q0, &three(&a, Some("pick"))).unwrap();
        assert_eq!(p.name.get(), Some("pick"));
        assert_eq!(p.segments.len(), 3);
        assert_eq!(p.segments[0].op(), Op::MoveJ);
        assert_eq!(p.segments[1].op(), Op::MoveL);
        assert_eq!(p.segments[2].op(), Op::MoveP);
        // The line starts where the joint move ends, and ends on its pose.
        let Segment::Line {
            plan: Some(line),
            end,
            ..
        } = p.segments[1]
        else {
            panic!("{:?}", p.segments[1])
        };
        assert!(close(&line.start[..6], &q_a(&a), 1e-12));
        let b = Pose::at(&a, &end[..6]);
        assert!((b.p - nalgebra::Vector3::new(0.4, 0.0, 0.3)).norm() < 1e-6);
        // move_p's solution is the one nearest the line's end.
        let c = Pose::from_wire(&down(0.35, -0.1, 0.25)).unwrap();
        let want = pose_target(&a, &c, &end[..6]).unwrap();
        assert!(close(&p.segments[2].end()[..6], &want, 1e-12));
        assert!(p.duration() > 0.5, "{}", p.duration());
        assert!(
            (p.duration() - p.segments.iter().map(Segment::duration).sum::<f64>()).abs() < 1e-12
        );
    }

    #[test]
    fn a_refusal_names_the_waypoint_and_keeps_the_single_move_s_code() {
        let a = arm();
        let mut p = three(&a, None);
        p.waypoints[1] = Waypoint::MoveP(MovePose {
            target: down(1.2, 0.0, 0.25),
            speed: None,
        });
        let e = plan(&a, &Q0, &p).unwrap_err();
        assert_eq!(e.code, ErrorCode::Unreachable);
        assert!(
            e.message.starts_with("waypoint 2 of 3 (move_p)"),
            "{}",
            e.message
        );

        let mut p = three(&a, None);
        p.waypoints[0] = Waypoint::MoveJ(MoveJ {
            target: vec![0.0, 0.0, 10.0, 0.0, 0.0, 0.0],
            speed: None,
        });
        let e = plan(&a, &Q0, &p).unwrap_err();
        assert_eq!(e.code, ErrorCode::Limit);
        assert!(
            e.message.contains("waypoint 1 of 3 (move_j)"),
            "{}",
            e.message
        );
        assert!(e.message.contains("joint 3"), "{}", e.message);

        // A line out of the workspace from the previous waypoint's end.
        let mut p = three(&a, None);
        p.waypoints[2] = Waypoint::MoveL(MovePose {
            target: down(1.2, 0.0, 0.25),
            speed: None,
        });
        let e = plan(&a, &Q0, &p).unwrap_err();
        assert!(
            matches!(
                e.code,
                ErrorCode::Singularity | ErrorCode::Unreachable | ErrorCode::Limit
            ),
            "{e:?}"
        );
        assert!(
            e.message.contains("waypoint 3 of 3 (move_l)"),
            "{}",
            e.message
        );
        assert!(e.message.contains("mm from the start"), "{}", e.message);

        let mut p = three(&a, None);
        p.waypoints[0] = Waypoint::MoveJ(MoveJ {
            target: q_a(&a),
            speed: Some(1.5),
        });
        let e = plan(&a, &Q0, &p).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(e.message.contains("waypoint 1") && e.message.contains("speed 1.5"));

        let e = plan(
            &a,
            &Q0,
            &Program {
                name: None,
                waypoints: vec![],
            },
        )
        .unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        let long = "x".repeat(65);
        let e = plan(&a, &Q0, &three(&a, Some(&long))).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(e.message.contains("name"), "{}", e.message);
    }

    #[test]
    fn a_program_runs_every_waypoint_in_order_as_one_motion() {
        let mut b = Bench::enabled_at(Q0);
        b.c.drain_transitions().count();
        let a = arm();
        let program = three(&a, Some("pick"));
        let plan_ = plan(&a, &Q0, &program).unwrap();
        let Reply::Done(v) = b.run(&program).unwrap() else {
            panic!()
        };
        assert_eq!(v["waypoints"], 3);
        let estimate = v["duration_s"].as_f64().unwrap();
        assert_eq!(b.c.state(), OperatorState::Moving);
        let st = b.status();
        assert_eq!(
            (st.index, st.count, st.state),
            (0, 3, ProgramState::Running)
        );
        assert_eq!(st.name.get(), Some("pick"));
        // Another motion is refused while it runs.
        let e = b.c.command(ControlOp::Home).unwrap_err();
        assert_eq!(e.code, ErrorCode::Busy);

        let mut reached = Vec::new();
        let mut last = 0;
        let trace = b.run_until(20_000, |b| b.c.state() == OperatorState::Enabled);
        // Replay: at each index change the arm stands at the segment's end.
        let mut bench = Bench::enabled_at(Q0);
        bench.run(&program).unwrap();
        for _ in 0..trace.len() {
            bench.step();
            let i = bench.status().index;
            if i != last {
                reached.push((last, bench.q));
                last = i;
            }
        }
        assert_eq!(reached.len(), 3, "{reached:?}");
        for (i, q) in &reached {
            assert!(
                close(&q[..], &plan_.segments[*i].end()[..6], 1e-5),
                "waypoint {} reached at {q:?}",
                i + 1
            );
        }
        let st = b.status();
        assert_eq!((st.index, st.state, st.end), (3, ProgramState::Done, None));
        let t = (trace.len() as f64) * DT;
        assert!(
            (t - estimate).abs() < 0.05 * estimate + 0.05,
            "{t} vs {estimate}"
        );
        // One motion: moving once, enabled once at the end.
        let tr: Vec<_> = b.c.drain_transitions().map(|t| (t.to, t.cause)).collect();
        assert_eq!(
            tr,
            vec![
                (OperatorState::Moving, Cause::Command(Op::RunProgram)),
                (OperatorState::Enabled, Cause::MotionFinished)
            ]
        );
        // The last program stays in the snapshot (and telemetry).
        let w = b.status().to_wire();
        assert_eq!(w.name.as_deref(), Some("pick"));
        assert_eq!((w.index, w.count, w.state), (3, 3, ProgramState::Done));
    }

    #[test]
    fn pause_decelerates_on_the_path_holds_and_resume_finishes() {
        let a = arm();
        let mut b = Bench::enabled_at(Q0);
        let program = three(&a, None);
        b.run(&program).unwrap();
        let target = q_a(&a);
        b.run_until(10_000, |b| {
            (0..6).all(|j| (b.q[j] - Q0[j]).abs() >= 0.3 * (target[j] - Q0[j]).abs())
        });
        let Reply::Done(v) = b.c.command(ControlOp::PauseProgram).unwrap() else {
            panic!()
        };
        assert_eq!(v["waypoint"], 1);
        assert_eq!(b.status().state, ProgramState::Paused);
        assert!(b.status().pausing);
        // Twice is refused, and a resume while it decelerates waits.
        let e = b.c.command(ControlOp::PauseProgram).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(e.message.contains("already paused"), "{}", e.message);
        assert_eq!(b.resume().unwrap_err().code, ErrorCode::Busy);
        let trace = b.run_until(5_000, |b| b.c.state() == OperatorState::Enabled);
        assert!(
            trace.len() > 5,
            "a deceleration, not a jump: {}",
            trace.len()
        );
        // On the joint-space line from Q0 to A, short of A.
        // (Setpoints and feedback are in µrad.)
        let far = (0..6)
            .max_by(|&i, &j| {
                (target[i] - Q0[i])
                    .abs()
                    .total_cmp(&(target[j] - Q0[j]).abs())
            })
            .unwrap();
        for q in &trace {
            let s = (q[far] - Q0[far]) / (target[far] - Q0[far]);
            for j in 0..6 {
                let on = Q0[j] + s * (target[j] - Q0[j]);
                assert!((q[j] - on).abs() < 3e-6, "off the path: {q:?}");
            }
            assert!(s < 1.0, "{s}");
        }
        let st = b.status();
        assert_eq!(
            (st.state, st.pausing, st.index),
            (ProgramState::Paused, false, 0)
        );
        let still = b.q;
        for _ in 0..200 {
            b.step();
        }
        assert_eq!(b.q, still, "a paused program holds");
        assert_eq!(b.c.state(), OperatorState::Enabled);
        let Reply::Done(v) = b.resume().unwrap() else {
            panic!()
        };
        assert_eq!(v["waypoint"], 1);
        assert_eq!(b.c.state(), OperatorState::Moving);
        b.run_until(20_000, |b| b.c.state() == OperatorState::Enabled);
        let st = b.status();
        assert_eq!((st.state, st.index), (ProgramState::Done, 3));
        let c = Pose::from_wire(&down(0.35, -0.1, 0.25)).unwrap();
        assert!((b.tcp() - c.p).norm() < 1e-5);
        // Nothing left to resume or pause.
        assert_eq!(b.resume().unwrap_err().code, ErrorCode::BadRequest);
        assert_eq!(
            b.c.command(ControlOp::PauseProgram).unwrap_err().code,
            ErrorCode::BadRequest
        );
    }

    #[test]
    fn a_line_paused_midway_resumes_on_the_same_line() {
        let a = arm();
        let mut b = Bench::enabled_at(Q0);
        let program = three(&a, None);
        b.run(&program).unwrap();
        b.run_until(20_000, |b| b.status().index == 1);
        // 40 mm into the 100 mm line along −y.
        b.run_until(20_000, |b| b.tcp().y < 0.06);
        b.c.command(ControlOp::PauseProgram).unwrap();
        let mut trace = b.run_until(5_000, |b| b.c.state() == OperatorState::Enabled);
        let st = b.status();
        assert_eq!((st.state, st.index), (ProgramState::Paused, 1));
        let goal = st.resume_line.expect("a line to replan");
        assert!((goal.target.p - nalgebra::Vector3::new(0.4, 0.0, 0.3)).norm() < 1e-12);
        // A resume planned for another waypoint, or without the line, is refused.
        for (index, line) in [(0, ResumeLine::AtTarget), (1, ResumeLine::Joint)] {
            let e =
                b.c.command(ControlOp::ResumeProgram(Box::new(Resume {
                    run: Some(st.run),
                    index,
                    line,
                })))
                .unwrap_err();
            assert_eq!(e.code, ErrorCode::Busy, "{e:?}");
        }
        assert_eq!(b.status().state, ProgramState::Paused);
        b.resume().unwrap();
        trace.extend(b.run_until(20_000, |b| b.status().index == 2));
        for q in &trace {
            let p = Pose::at(&a, q).p;
            assert!(
                (p.x - 0.4).abs() < 1e-5 && (p.z - 0.3).abs() < 1e-5,
                "{p:?}"
            );
        }
        b.run_until(20_000, |b| b.c.state() == OperatorState::Enabled);
        assert_eq!(b.status().state, ProgramState::Done);
    }

    #[test]
    fn stop_ends_the_program_and_nothing_moves_afterwards() {
        let a = arm();
        let mut b = Bench::enabled_at(Q0);
        b.run(&three(&a, None)).unwrap();
        b.run_until(20_000, |b| b.status().index == 1);
        b.steps(200);
        b.c.command(ControlOp::Stop).unwrap();
        let st = b.status();
        assert_eq!(st.state, ProgramState::Stopped);
        let msg = st.to_wire().message.unwrap();
        assert!(
            msg.contains("waypoint 2 of 3") && msg.contains("stop"),
            "{msg}"
        );
        b.run_until(5_000, |b| b.c.state() == OperatorState::Enabled);
        let still = b.q;
        for _ in 0..300 {
            b.step();
        }
        assert_eq!(b.q, still);
        assert_eq!(b.c.state(), OperatorState::Enabled);
        let e = b.resume().unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(e.message.contains("no program is paused"), "{}", e.message);
    }

    #[test]
    fn an_estop_or_a_lost_link_ends_the_program_even_while_paused() {
        let a = arm();
        let mut b = Bench::enabled_at(Q0);
        b.run(&three(&a, None)).unwrap();
        b.steps(100);
        b.c.command(ControlOp::Estop).unwrap();
        b.drive = Cia402State::QuickStopActive;
        b.step();
        let st = b.status();
        assert_eq!(st.state, ProgramState::Stopped);
        let msg = st.to_wire().message.unwrap();
        assert!(msg.contains("emergency_stop"), "{msg}");

        let mut b = Bench::enabled_at(Q0);
        b.run(&three(&a, None)).unwrap();
        b.steps(100);
        b.c.command(ControlOp::PauseProgram).unwrap();
        b.run_until(5_000, |b| b.c.state() == OperatorState::Enabled);
        b.c.update(LinkInput::Down, DT);
        let st = b.status();
        assert_eq!(st.state, ProgramState::Stopped);
        assert!(st.to_wire().message.unwrap().contains("disconnected"));
        // Back up, it lands disabled and stays there.
        b.step();
        assert_eq!(b.c.state(), OperatorState::Disabled);
        assert_eq!(b.resume().unwrap_err().code, ErrorCode::BadRequest);
    }

    #[test]
    fn the_speed_override_scales_a_program_live() {
        let a = arm();
        let program = three(&a, None);
        let mut full = Bench::enabled_at(Q0);
        full.run(&program).unwrap();
        let n_full = full
            .run_until(40_000, |b| b.c.state() == OperatorState::Enabled)
            .len();
        let mut half = Bench::enabled_at(Q0);
        half.run(&program).unwrap();
        half.steps(10);
        half.c.command(ControlOp::SetSpeedOverride(0.5)).unwrap();
        let n_half = half
            .run_until(40_000, |b| b.c.state() == OperatorState::Enabled)
            .len();
        let ratio = n_half as f64 / n_full as f64;
        assert!(ratio > 1.8 && ratio < 2.1, "{ratio}");
        assert_eq!(half.status().state, ProgramState::Done);
    }

    #[test]
    fn a_program_that_moved_meanwhile_is_refused_and_an_idle_arm_has_nothing_to_pause() {
        let a = arm();
        let mut b = Bench::enabled_at(Q0);
        let e = b.c.command(ControlOp::PauseProgram).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        let e = b.resume_none().unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        let stale = plan(&a, &[0.0, -1.0, 1.0, 0.0, 0.5, 0.0], &three(&a, None)).unwrap();
        let e =
            b.c.command(ControlOp::RunProgram(Box::new(stale)))
                .unwrap_err();
        assert_eq!(e.code, ErrorCode::Busy);
        assert!(b.c.snapshot().program.is_none());
    }

    #[test]
    fn a_paused_program_resumes_from_wherever_the_arm_was_moved_and_disable_ends_it() {
        let a = arm();
        let mut b = Bench::enabled_at(Q0);
        let program = three(&a, None);
        let checked = plan(&a, &Q0, &program).unwrap();
        b.run(&program).unwrap();
        b.steps(150);
        b.c.command(ControlOp::PauseProgram).unwrap();
        b.run_until(5_000, |b| b.c.state() == OperatorState::Enabled);
        // Moved elsewhere while paused: the program stays paused.
        let away = [0.0, -1.0, 1.2, 0.0, 0.6, 0.0];
        b.c.command(ControlOp::MoveJ(MoveJ {
            target: away.to_vec(),
            speed: Some(1.0),
        }))
        .unwrap();
        b.run_until(10_000, |b| b.c.state() == OperatorState::Enabled);
        assert!(close(&b.q, &away, 1e-5));
        assert_eq!(b.status().state, ProgramState::Paused);
        b.resume().unwrap();
        b.run_until(20_000, |b| b.status().index == 1);
        assert!(close(&b.q, &checked.segments[0].end()[..6], 1e-5));
        b.run_until(20_000, |b| b.c.state() == OperatorState::Enabled);
        assert_eq!(b.status().state, ProgramState::Done);

        // A new run_program replaces a paused one; disable ends it.
        b.run(&three(&a, Some("again"))).unwrap();
        b.steps(100);
        b.c.command(ControlOp::PauseProgram).unwrap();
        b.run_until(5_000, |b| b.c.state() == OperatorState::Enabled);
        b.run(&three(&a, Some("third"))).unwrap();
        assert_eq!(b.status().name.get(), Some("third"));
        assert_eq!(b.status().state, ProgramState::Running);
        b.steps(100);
        b.c.command(ControlOp::Disable).unwrap();
        b.step();
        let st = b.status();
        assert_eq!(st.state, ProgramState::Stopped);
        let msg = st.to_wire().message.unwrap();
        assert!(msg.contains("disabled"), "{msg}");
    }

    impl Bench {
        fn steps(&mut self, n: usize) {
            for _ in 0..n {
                self.step();
            }
        }

        fn resume_none(&mut self) -> Result<Reply, ErrorBody> {
            self.c.command(ControlOp::ResumeProgram(Box::new(Resume {
                run: None,
                index: 0,
                line: ResumeLine::Joint,
            })))
        }
    }
}
