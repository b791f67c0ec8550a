//! The safety supervisor: the operator state machine of DESIGN.md §3, with the cause of every transition.
//!
//! Pure: no tokio, no sockets. The cycle feeds it what motion-ctrl reports and
//! the operator's commands; it decides the operator state and the command word
//! bits that follow from it. Nothing here ever starts motion by itself: a
//! reconnect lands in `disabled` (or `emergency_stop` while one is latched).

use std::fmt;

use proto::canopen::{Cia402State, Statusword};
use proto::hmi::{ErrorBody, ErrorCode, OperatorState};
use proto::modbus::{CommandWord, FaultCode, Feedback, StatusWord};

use crate::jog::JogEnd;

/// Cycles the fault-reset bit stays set after a `reset` (a clean rising edge, then held briefly).
pub const RESET_PULSE_CYCLES: u16 = 5;
/// Cycles after a `reset` during which a fault still reported by motion-ctrl is not yet held against it.
pub const RESET_SETTLE_CYCLES: u16 = 100;
/// Consecutive Modbus exceptions that count as a fault of motion-ctrl.
pub const EXCEPTION_LIMIT: u32 = 3;

/// An operator command as the supervisor sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// `enable`.
    Enable,
    /// `disable`.
    Disable,
    /// `stop`.
    Stop,
    /// `reset`.
    Reset,
    /// `estop`.
    Estop,
    /// `estop_release`.
    EstopRelease,
    /// `home`.
    Home,
    /// `move_j`.
    MoveJ,
    /// `move_l`.
    MoveL,
    /// `move_p`.
    MoveP,
    /// `jog`.
    Jog,
    /// `set_mode`.
    SetMode,
    /// `run_program`.
    RunProgram,
    /// `resume_program`.
    ResumeProgram,
}

impl Op {
    /// The operation name on the wire.
    pub fn name(self) -> &'static str {
        match self {
            Op::Enable => "enable",
            Op::Disable => "disable",
            Op::Stop => "stop",
            Op::Reset => "reset",
            Op::Estop => "estop",
            Op::EstopRelease => "estop_release",
            Op::Home => "home",
            Op::MoveJ => "move_j",
            Op::MoveL => "move_l",
            Op::MoveP => "move_p",
            Op::Jog => "jog",
            Op::SetMode => "set_mode",
            Op::RunProgram => "run_program",
            Op::ResumeProgram => "resume_program",
        }
    }
}

/// Why a transition happened; shown to the operator in events and telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cause {
    /// The Modbus link to motion-ctrl dropped or timed out.
    LinkLost,
    /// motion-ctrl answers but reports the CAN bus is not up.
    BusDown,
    /// The link is up again (or for the first time) and the bus is ok.
    LinkRestored,
    /// Every drive reports Operation enabled after an `enable`.
    DrivesEnabled,
    /// An operator command.
    Command(Op),
    /// The planned motion reached its target.
    MotionFinished,
    /// A `stop` brought the motion to rest.
    MotionStopped,
    /// motion-ctrl reports a fault code.
    MotionCtrlFault(u16),
    /// A drive reports a fault, with its EMCY code (0 where it gave none).
    DriveFault {
        /// Joint index, from 0.
        joint: u8,
        /// CiA 301 EMCY code.
        code: u16,
    },
    /// A drive left Operation enabled while the arm was enabled.
    DriveDropped {
        /// Joint index, from 0.
        joint: u8,
        /// The state it is in now.
        state: Cia402State,
    },
    /// The bus holds a different number of joints than the assembly.
    JointCountMismatch {
        /// Joints of the assembly.
        expected: u8,
        /// Joints motion-ctrl found.
        found: u16,
    },
    /// motion-ctrl refused the cycle's transaction repeatedly.
    ModbusException(u8),
    /// The external torque estimate of a joint crossed its threshold.
    Collision {
        /// Joint index, from 0.
        joint: u8,
        /// The filtered external torque, mN·m.
        torque_mnm: i32,
        /// The joint's threshold, mN·m.
        threshold_mnm: i32,
    },
    /// The external torque estimate could not be kept up (stale or
    /// displaced feedback) for longer than the collision stop allows.
    EstimateUnreliable(crate::collision::Unreliable),
    /// A running `move_l` lost its IK solution (it was checked before it started).
    PathLost {
        /// Distance along the line where it happened, µm.
        at_um: u32,
    },
    /// A jog came to rest, and why.
    JogEnded(JogEnd),
    /// Hand guiding or force control ended by itself (a limit, a
    /// singularity, its travel) or stopped the arm (a force ceiling).
    ModeEnded(crate::force_mode::ModeEnd),
}

/// A readable name for a CiA 301 EMCY code used by the drives.
pub fn emcy_name(code: u16) -> &'static str {
    use proto::canopen::emcy_code as e;
    match code {
        e::NO_ERROR => "no error",
        e::GENERIC => "generic error",
        e::UNDERVOLTAGE => "undervoltage (power loss)",
        e::OVERTEMPERATURE => "overtemperature",
        e::ENCODER => "encoder fault",
        e::BRAKE => "brake fault",
        e::HEARTBEAT => "master heartbeat lost",
        e::RPDO_TIMEOUT => "setpoints stopped arriving",
        e::FOLLOWING_ERROR => "following error too large",
        e::POSITION_LIMIT => "software position limit reached",
        _ => "unlisted error code",
    }
}

/// A readable name for a motion-ctrl fault code.
pub fn fault_code_name(code: u16) -> &'static str {
    FaultCode::from_u16(code).map_or("unknown_fault_code", FaultCode::name)
}

impl fmt::Display for Cause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Cause::LinkLost => write!(f, "the Modbus link to motion-ctrl was lost; reconnecting"),
            Cause::BusDown => write!(f, "motion-ctrl reports the CAN bus is not up"),
            Cause::LinkRestored => write!(
                f,
                "the link to motion-ctrl is up; motion does not resume by itself"
            ),
            Cause::DrivesEnabled => write!(f, "every drive is in operation enabled"),
            Cause::Command(op) => write!(f, "operator command {}", op.name()),
            Cause::MotionFinished => write!(f, "the motion reached its target"),
            Cause::MotionStopped => write!(f, "the motion was stopped and holds"),
            Cause::MotionCtrlFault(code) => write!(
                f,
                "motion-ctrl reports fault {code} ({}); clear the cause and send reset",
                fault_code_name(code)
            ),
            Cause::DriveFault { joint, code } => write!(
                f,
                "drive of joint {} reports fault 0x{code:04X} ({}); clear the cause and send reset",
                joint + 1,
                emcy_name(code)
            ),
            Cause::DriveDropped { joint, state } => write!(
                f,
                "drive of joint {} left operation enabled (now {}); send reset and enable again",
                joint + 1,
                state.name()
            ),
            Cause::JointCountMismatch { expected, found } => write!(
                f,
                "the assembly has {expected} joints but motion-ctrl found {found} on the bus; check the assembly and the bus"
            ),
            Cause::Collision {
                joint,
                torque_mnm,
                threshold_mnm,
            } => write!(
                f,
                "collision: external torque {:.1} N·m on joint {} exceeds its threshold {:.1} N·m; clear the obstacle and send reset",
                f64::from(torque_mnm) * 1e-3,
                joint + 1,
                f64::from(threshold_mnm) * 1e-3
            ),
            Cause::EstimateUnreliable(crate::collision::Unreliable::Stale(joint)) => write!(
                f,
                "collision stop unavailable: joint {}'s feedback stayed stale for over {:.0} ms (lost TPDOs) while it moved, so its external torque is unknown; check the CAN bus and send reset",
                joint + 1,
                crate::collision::UNRELIABLE_S * 1e3
            ),
            Cause::EstimateUnreliable(crate::collision::Unreliable::Displaced) => write!(
                f,
                "collision stop unavailable: for over {:.0} ms the feedback's samples did not match their bus cycles (a stalled service), so the external torque is unknown; send reset",
                crate::collision::UNRELIABLE_S * 1e3
            ),
            Cause::PathLost { at_um } => write!(
                f,
                "the line lost its IK solution {:.1} mm from its start; send reset and plan another path",
                f64::from(at_um) * 1e-3
            ),
            Cause::JogEnded(end) => write!(f, "{end}"),
            Cause::ModeEnded(end) => write!(f, "{end}"),
            Cause::ModbusException(code) => write!(
                f,
                "motion-ctrl refused the cycle's setpoints with Modbus exception {code:02}; check the register map and send reset"
            ),
        }
    }
}

/// One state change and its cause.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    /// State before.
    pub from: OperatorState,
    /// State after.
    pub to: OperatorState,
    /// Why.
    pub cause: Cause,
}

/// The operator state machine.
#[derive(Debug)]
pub struct Supervisor {
    /// The state the operator sees.
    state: OperatorState,
    /// An emergency stop was commanded and not yet released; keeps quick stop
    /// asserted and refuses `reset` until `estop_release`.
    estop_latched: bool,
    /// `enable` was accepted and the drives are being brought up; cleared on
    /// success, on any stop or fault, and when the request times out.
    enable_requested: bool,
    /// Cycles left with the fault-reset bit set.
    reset_pulse_left: u16,
    /// Cycles left during which a reported fault is still being cleared.
    reset_settle_left: u16,
    /// Why the arm is in fault or protective stop, for telemetry.
    fault: Option<Cause>,
    /// Transitions since the cycle last drained them; capacity is reserved up
    /// front so recording one in the cycle does not allocate.
    transitions: Vec<Transition>,
}

impl Default for Supervisor {
    fn default() -> Self {
        Self::new()
    }
}

impl Supervisor {
    /// A supervisor in `disconnected`: nothing is known about the field level yet.
    pub fn new() -> Self {
        Self {
            state: OperatorState::Disconnected,
            estop_latched: false,
            enable_requested: false,
            reset_pulse_left: 0,
            reset_settle_left: 0,
            fault: None,
            transitions: Vec::with_capacity(32),
        }
    }

    /// The operator state.
    pub fn state(&self) -> OperatorState {
        self.state
    }

    /// Whether an emergency stop is latched (not yet released).
    pub fn estop_latched(&self) -> bool {
        self.estop_latched
    }

    /// Whether an `enable` is in progress.
    pub fn enable_requested(&self) -> bool {
        self.enable_requested
    }

    /// Why the arm is in fault or protective stop.
    pub fn fault(&self) -> Option<Cause> {
        self.fault
    }

    /// Whether setpoints are streamed in cyclic position mode.
    pub fn cyclic(&self) -> bool {
        matches!(
            self.state,
            OperatorState::Enabled
                | OperatorState::Moving
                | OperatorState::HandGuiding
                | OperatorState::ForceControl
        )
    }

    /// The transitions recorded since the last drain, oldest first.
    pub fn drain_transitions(&mut self) -> std::vec::Drain<'_, Transition> {
        self.transitions.drain(..)
    }

    fn go(&mut self, to: OperatorState, cause: Cause) {
        if self.state == to {
            return;
        }
        let from = self.state;
        self.state = to;
        if matches!(to, OperatorState::Fault | OperatorState::ProtectiveStop) {
            self.fault = Some(cause);
        } else if !matches!(to, OperatorState::EmergencyStop) {
            self.fault = None;
        }
        // Any transition ends a pending enable: it either succeeded or was overtaken.
        self.enable_requested = false;
        if self.transitions.len() < self.transitions.capacity() {
            self.transitions.push(Transition { from, to, cause });
        }
    }

    /// The link to motion-ctrl is down this cycle.
    pub fn link_down(&mut self) {
        self.enable_requested = false;
        self.go(OperatorState::Disconnected, Cause::LinkLost);
    }

    /// motion-ctrl refused the cycle's transaction `consecutive` times in a row.
    pub fn exception(&mut self, code: u8, consecutive: u32) {
        if consecutive >= EXCEPTION_LIMIT && !self.stopped_hard() {
            self.go(OperatorState::Fault, Cause::ModbusException(code));
        }
    }

    /// Emergency stop, protective stop and fault hold until an operator acts.
    fn stopped_hard(&self) -> bool {
        matches!(
            self.state,
            OperatorState::EmergencyStop | OperatorState::Fault | OperatorState::ProtectiveStop
        )
    }

    /// One good feedback block from motion-ctrl for an assembly of `dof` joints.
    pub fn feedback(&mut self, fb: &Feedback, dof: usize) {
        if !fb.status.has(StatusWord::BUS_OK) {
            self.enable_requested = false;
            self.go(OperatorState::Disconnected, Cause::BusDown);
            return;
        }
        if self.state == OperatorState::Disconnected {
            let to = if self.estop_latched {
                OperatorState::EmergencyStop
            } else {
                OperatorState::Disabled
            };
            self.go(to, Cause::LinkRestored);
        }
        self.reset_pulse_left = self.reset_pulse_left.saturating_sub(1);
        let settling = self.reset_settle_left > 0;
        self.reset_settle_left = self.reset_settle_left.saturating_sub(1);

        // An emergency stop from another tier: motion-ctrl holds quick stop
        // and reports it as its fault code. In a protective stop the master
        // itself commands that quick stop, so the code is its own stop's
        // echo, not an emergency stop (DESIGN §3); an emergency stop from
        // elsewhere still holds after the reset and is taken then.
        if fb.fault == FaultCode::EmergencyStop as u16
            && !settling
            && self.state != OperatorState::EmergencyStop
            && self.state != OperatorState::ProtectiveStop
        {
            self.go(
                OperatorState::EmergencyStop,
                Cause::MotionCtrlFault(fb.fault),
            );
            return;
        }
        if !self.stopped_hard() && !settling {
            if let Some(cause) = fault_in(fb, dof) {
                self.go(OperatorState::Fault, cause);
                return;
            }
        }
        match self.state {
            OperatorState::Enabled
            | OperatorState::Moving
            | OperatorState::HandGuiding
            | OperatorState::ForceControl => {
                if let Some((joint, state)) = first_not_enabled(fb, dof) {
                    self.go(
                        OperatorState::Fault,
                        Cause::DriveDropped {
                            joint: joint as u8,
                            state,
                        },
                    );
                }
            }
            OperatorState::Disabled
                if self.enable_requested
                    && !settling
                    && fb.status.has(StatusWord::ALL_ENABLED)
                    && first_not_enabled(fb, dof).is_none() =>
            {
                self.go(OperatorState::Enabled, Cause::DrivesEnabled);
            }
            _ => {}
        }
    }

    /// A planned motion starts (the planner accepted it).
    pub fn begin_motion(&mut self, op: Op) {
        if self.state == OperatorState::Enabled {
            self.go(OperatorState::Moving, Cause::Command(op));
        }
    }

    /// A protective stop (collision, lost path): quick stop, held until `reset`.
    pub fn protective_stop(&mut self, cause: Cause) {
        if !self.stopped_hard() {
            self.go(OperatorState::ProtectiveStop, cause);
        }
    }

    /// Hand guiding or force control starts (`to` is its state) from `enabled`.
    pub fn begin_mode(&mut self, to: OperatorState) {
        if self.state == OperatorState::Enabled {
            self.go(to, Cause::Command(Op::SetMode));
        }
    }

    /// Hand guiding or force control ended; the arm holds, enabled.
    pub fn mode_ended(&mut self, cause: Cause) {
        if matches!(
            self.state,
            OperatorState::HandGuiding | OperatorState::ForceControl
        ) {
            self.go(OperatorState::Enabled, cause);
        }
    }

    /// The running motion came to rest.
    pub fn motion_ended(&mut self, cause: Cause) {
        if self.state == OperatorState::Moving {
            self.go(OperatorState::Enabled, cause);
        }
    }

    /// Checks that a motion command may start now.
    pub fn may_move(&self) -> Result<(), ErrorBody> {
        match self.state {
            OperatorState::Enabled => Ok(()),
            OperatorState::Moving => Err(ErrorBody::new(
                ErrorCode::Busy,
                "a motion is running; wait for it to finish or send stop",
            )),
            OperatorState::HandGuiding | OperatorState::ForceControl => Err(ErrorBody::new(
                ErrorCode::Busy,
                format!(
                    "the arm is in {}; send set_mode {{\"mode\":\"position\"}} or stop first",
                    state_name(self.state)
                ),
            )),
            OperatorState::Disabled => Err(ErrorBody::new(
                ErrorCode::NotEnabled,
                "the drives are not enabled; send enable first",
            )),
            OperatorState::Disconnected => Err(unavailable()),
            _ => Err(self.refused_while_stopped()),
        }
    }

    fn refused_while_stopped(&self) -> ErrorBody {
        match self.state {
            OperatorState::EmergencyStop if self.estop_latched => ErrorBody::new(
                ErrorCode::Fault,
                "emergency stop is active; send estop_release, then reset",
            ),
            OperatorState::EmergencyStop => ErrorBody::new(
                ErrorCode::Fault,
                "emergency stop was released but not reset; send reset",
            ),
            _ => ErrorBody::new(
                ErrorCode::Fault,
                format!(
                    "the arm is in {}: {}; send reset first",
                    state_name(self.state),
                    self.fault
                        .map(|c| c.to_string())
                        .unwrap_or_else(|| "no cause recorded".into())
                ),
            ),
        }
    }

    /// Applies a command that changes the supervisor's state (not the motion
    /// commands, see [`Supervisor::may_move`]). `Ok(true)` means the command
    /// is complete; `Ok(false)` (only for `enable`) that it was accepted and
    /// completes when the drives report Operation enabled.
    pub fn command(&mut self, op: Op) -> Result<bool, ErrorBody> {
        let cause = Cause::Command(op);
        match op {
            Op::Enable => match self.state {
                OperatorState::Disabled => {
                    self.enable_requested = true;
                    Ok(false)
                }
                OperatorState::Enabled
                | OperatorState::Moving
                | OperatorState::HandGuiding
                | OperatorState::ForceControl => Ok(true),
                OperatorState::Disconnected => Err(unavailable()),
                _ => Err(self.refused_while_stopped()),
            },
            Op::Disable => {
                self.enable_requested = false;
                if self.cyclic() {
                    self.go(OperatorState::Disabled, cause);
                }
                Ok(true)
            }
            Op::Estop => {
                self.estop_latched = true;
                self.enable_requested = false;
                self.go(OperatorState::EmergencyStop, cause);
                Ok(true)
            }
            Op::EstopRelease => {
                self.estop_latched = false;
                Ok(true)
            }
            Op::Reset => match self.state {
                OperatorState::EmergencyStop if self.estop_latched => Err(ErrorBody::new(
                    ErrorCode::Fault,
                    "the emergency stop is still latched; send estop_release first, then reset",
                )),
                OperatorState::EmergencyStop
                | OperatorState::Fault
                | OperatorState::ProtectiveStop => {
                    self.reset_pulse_left = RESET_PULSE_CYCLES;
                    self.reset_settle_left = RESET_SETTLE_CYCLES;
                    self.go(OperatorState::Disabled, cause);
                    Ok(true)
                }
                OperatorState::Disconnected => Err(unavailable()),
                _ => Ok(true),
            },
            Op::Stop
            | Op::Home
            | Op::MoveJ
            | Op::MoveL
            | Op::MoveP
            | Op::Jog
            | Op::SetMode
            | Op::RunProgram
            | Op::ResumeProgram => Ok(true),
        }
    }

    /// Withdraws an `enable` that did not complete in time, so the arm does
    /// not enable later by itself.
    pub fn cancel_enable(&mut self) {
        self.enable_requested = false;
    }

    /// The command word to write this cycle.
    pub fn command_word(&self) -> CommandWord {
        let mut w = match self.state {
            OperatorState::EmergencyStop | OperatorState::ProtectiveStop => CommandWord::QUICK_STOP,
            OperatorState::Enabled
            | OperatorState::Moving
            | OperatorState::HandGuiding
            | OperatorState::ForceControl => CommandWord::ENABLE,
            OperatorState::Disabled if self.enable_requested => CommandWord::ENABLE,
            _ => 0,
        };
        if self.reset_pulse_left > 0 {
            w |= CommandWord::FAULT_RESET;
        }
        CommandWord(w)
    }
}

fn unavailable() -> ErrorBody {
    ErrorBody::new(
        ErrorCode::Unavailable,
        "motion-ctrl is not reachable or its bus is not up; start motion-ctrl or check --modbus",
    )
}

/// The snake_case name of an operator state, as on the wire.
pub fn state_name(s: OperatorState) -> &'static str {
    match s {
        OperatorState::Disconnected => "disconnected",
        OperatorState::Disabled => "disabled",
        OperatorState::Enabled => "enabled",
        OperatorState::Moving => "moving",
        OperatorState::HandGuiding => "hand_guiding",
        OperatorState::ForceControl => "force_control",
        OperatorState::ProtectiveStop => "protective_stop",
        OperatorState::EmergencyStop => "emergency_stop",
        OperatorState::Fault => "fault",
    }
}

/// The first fault the feedback reports, if any.
fn fault_in(fb: &Feedback, dof: usize) -> Option<Cause> {
    if usize::from(fb.joints_found) != dof {
        return Some(Cause::JointCountMismatch {
            expected: dof as u8,
            found: fb.joints_found,
        });
    }
    let joints = &fb.joints[..dof.min(fb.joints.len())];
    let drive = joints.iter().enumerate().find(|(_, j)| {
        j.drive_error != 0
            || matches!(
                Statusword(j.drive_status).state(),
                Cia402State::Fault | Cia402State::FaultReactionActive
            )
    });
    // motion-ctrl reports an emergency stop as a fault code while it holds
    // quick stop; that is the estop itself, not a new fault.
    let code = fb.fault;
    if fb.status.has(StatusWord::FAULT) || code != 0 {
        if code == FaultCode::EmergencyStop as u16 {
            return None;
        }
        if let Some((j, jf)) = drive {
            return Some(Cause::DriveFault {
                joint: j as u8,
                code: jf.drive_error,
            });
        }
        return Some(Cause::MotionCtrlFault(code));
    }
    drive.map(|(j, jf)| Cause::DriveFault {
        joint: j as u8,
        code: jf.drive_error,
    })
}

/// The first drive not in Operation enabled.
fn first_not_enabled(fb: &Feedback, dof: usize) -> Option<(usize, Cia402State)> {
    fb.joints[..dof.min(fb.joints.len())]
        .iter()
        .map(|j| Statusword(j.drive_status).state())
        .enumerate()
        .find(|(_, s)| *s != Cia402State::OperationEnabled)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::modbus::JointFeedback;

    const DOF: usize = 6;

    fn fb(drive: Cia402State) -> Feedback {
        let mut f = Feedback {
            status: StatusWord(StatusWord::BUS_OK),
            joints_found: DOF as u16,
            ..Default::default()
        };
        for j in f.joints.iter_mut().take(DOF) {
            *j = JointFeedback {
                drive_status: drive.status_bits(),
                ..Default::default()
            };
        }
        if drive == Cia402State::OperationEnabled {
            f.status.0 |= StatusWord::ALL_ENABLED;
        }
        f
    }

    fn enabled() -> Supervisor {
        let mut s = Supervisor::new();
        s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        assert_eq!(s.command(Op::Enable), Ok(false));
        s.feedback(&fb(Cia402State::OperationEnabled), DOF);
        assert_eq!(s.state(), OperatorState::Enabled);
        s.drain_transitions();
        s
    }

    #[test]
    fn starts_disconnected_and_lands_disabled_on_link_up() {
        let mut s = Supervisor::new();
        assert_eq!(s.state(), OperatorState::Disconnected);
        assert_eq!(s.command_word(), CommandWord(0));
        s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        assert_eq!(s.state(), OperatorState::Disabled);
        let t: Vec<_> = s.drain_transitions().collect();
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].cause, Cause::LinkRestored);
        assert!(!s.cyclic());
    }

    #[test]
    fn bus_not_up_is_disconnected() {
        let mut s = Supervisor::new();
        let mut f = fb(Cia402State::SwitchOnDisabled);
        f.status = StatusWord(0);
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::Disconnected);
    }

    #[test]
    fn enable_waits_for_every_drive() {
        let mut s = Supervisor::new();
        s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        assert_eq!(s.command(Op::Enable), Ok(false));
        assert_eq!(s.command_word(), CommandWord(CommandWord::ENABLE));
        let mut partly = fb(Cia402State::OperationEnabled);
        partly.joints[3].drive_status = Cia402State::SwitchedOn.status_bits();
        partly.status.0 &= !StatusWord::ALL_ENABLED;
        s.feedback(&partly, DOF);
        assert_eq!(s.state(), OperatorState::Disabled);
        s.feedback(&fb(Cia402State::OperationEnabled), DOF);
        assert_eq!(s.state(), OperatorState::Enabled);
        assert!(s.cyclic());
        assert_eq!(s.command(Op::Enable), Ok(true));
    }

    #[test]
    fn enable_is_refused_where_it_cannot_work() {
        let mut s = Supervisor::new();
        assert_eq!(
            s.command(Op::Enable).unwrap_err().code,
            ErrorCode::Unavailable
        );
        s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        s.command(Op::Estop).unwrap();
        assert_eq!(s.command(Op::Enable).unwrap_err().code, ErrorCode::Fault);
    }

    #[test]
    fn a_cancelled_enable_never_enables_later() {
        let mut s = Supervisor::new();
        s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        s.command(Op::Enable).unwrap();
        s.cancel_enable();
        s.feedback(&fb(Cia402State::OperationEnabled), DOF);
        assert_eq!(s.state(), OperatorState::Disabled);
        assert_eq!(s.command_word(), CommandWord(0));
    }

    #[test]
    fn estop_from_any_state_needs_release_then_reset() {
        for start in 0..3 {
            let mut s = enabled();
            if start == 1 {
                s.begin_motion(Op::MoveJ);
            }
            if start == 2 {
                s.command(Op::Disable).unwrap();
            }
            s.command(Op::Estop).unwrap();
            assert_eq!(s.state(), OperatorState::EmergencyStop);
            assert!(s.command_word().has(CommandWord::QUICK_STOP));
            assert!(!s.command_word().has(CommandWord::ENABLE));
            let e = s.command(Op::Reset).unwrap_err();
            assert_eq!(e.code, ErrorCode::Fault);
            assert!(e.message.contains("estop_release"), "{}", e.message);
            assert_eq!(s.may_move().unwrap_err().code, ErrorCode::Fault);
            s.command(Op::EstopRelease).unwrap();
            assert_eq!(s.state(), OperatorState::EmergencyStop);
            assert!(s.command_word().has(CommandWord::QUICK_STOP));
            s.command(Op::Reset).unwrap();
            assert_eq!(s.state(), OperatorState::Disabled);
            assert!(s.command_word().has(CommandWord::FAULT_RESET));
            assert!(!s.command_word().has(CommandWord::ENABLE));
        }
    }

    #[test]
    fn estop_while_disconnected_survives_the_reconnect() {
        let mut s = Supervisor::new();
        s.command(Op::Estop).unwrap();
        s.link_down();
        s.feedback(&fb(Cia402State::QuickStopActive), DOF);
        assert_eq!(s.state(), OperatorState::EmergencyStop);
    }

    #[test]
    fn a_drive_fault_is_a_fault_that_needs_reset() {
        let mut s = enabled();
        let mut f = fb(Cia402State::OperationEnabled);
        f.joints[2].drive_status = Cia402State::Fault.status_bits();
        f.joints[2].drive_error = proto::canopen::emcy_code::OVERTEMPERATURE;
        f.status = StatusWord(StatusWord::BUS_OK | StatusWord::FAULT);
        f.fault = FaultCode::DriveFault as u16;
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::Fault);
        let cause = s.fault().unwrap();
        assert_eq!(
            cause,
            Cause::DriveFault {
                joint: 2,
                code: 0x4210
            }
        );
        assert!(cause.to_string().contains("overtemperature"));
        assert_eq!(s.command_word(), CommandWord(0));
        assert_eq!(s.command(Op::Enable).unwrap_err().code, ErrorCode::Fault);
        s.command(Op::Reset).unwrap();
        assert_eq!(s.state(), OperatorState::Disabled);
        // The fault is still reported while the reset is being acted on.
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::Disabled);
        // A fault that outlives the reset is a fault again.
        for _ in 0..RESET_SETTLE_CYCLES {
            s.feedback(&f, DOF);
        }
        assert_eq!(s.state(), OperatorState::Fault);
    }

    #[test]
    fn the_reset_pulse_ends() {
        let mut s = enabled();
        s.command(Op::Estop).unwrap();
        s.command(Op::EstopRelease).unwrap();
        s.command(Op::Reset).unwrap();
        for _ in 0..RESET_PULSE_CYCLES {
            assert!(s.command_word().has(CommandWord::FAULT_RESET));
            s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        }
        assert!(!s.command_word().has(CommandWord::FAULT_RESET));
    }

    #[test]
    fn a_motion_ctrl_fault_is_named() {
        let mut s = enabled();
        let mut f = fb(Cia402State::OperationEnabled);
        f.status.0 |= StatusWord::FAULT | StatusWord::WATCHDOG;
        f.fault = FaultCode::MasterWatchdog as u16;
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::Fault);
        assert!(s.fault().unwrap().to_string().contains("master_watchdog"));
    }

    #[test]
    fn the_estop_fault_code_clears_after_the_reset() {
        let mut s = enabled();
        s.command(Op::Estop).unwrap();
        s.command(Op::EstopRelease).unwrap();
        s.command(Op::Reset).unwrap();
        let mut f = fb(Cia402State::SwitchOnDisabled);
        f.fault = FaultCode::EmergencyStop as u16;
        // motion-ctrl still reports the estop while it acts on the reset.
        for _ in 0..10 {
            s.feedback(&f, DOF);
        }
        assert_eq!(s.state(), OperatorState::Disabled);
        f.fault = 0;
        for _ in 0..=RESET_SETTLE_CYCLES {
            s.feedback(&f, DOF);
        }
        assert_eq!(s.state(), OperatorState::Disabled);
    }

    #[test]
    fn an_estop_from_another_tier_is_an_emergency_stop() {
        let mut s = enabled();
        let mut f = fb(Cia402State::QuickStopActive);
        f.status.0 |= StatusWord::FAULT | StatusWord::QUICK_STOP;
        f.fault = FaultCode::EmergencyStop as u16;
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::EmergencyStop);
        assert!(!s.estop_latched());
        assert!(s.command_word().has(CommandWord::QUICK_STOP));
        // Not latched here: a reset is enough once the other tier released it.
        s.command(Op::Reset).unwrap();
        assert_eq!(s.state(), OperatorState::Disabled);
    }

    #[test]
    fn a_drive_dropping_out_while_enabled_is_a_fault() {
        let mut s = enabled();
        let mut f = fb(Cia402State::OperationEnabled);
        f.joints[5].drive_status = Cia402State::SwitchOnDisabled.status_bits();
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::Fault);
        assert!(matches!(
            s.fault(),
            Some(Cause::DriveDropped { joint: 5, .. })
        ));
    }

    #[test]
    fn the_wrong_joint_count_is_a_fault() {
        let mut s = Supervisor::new();
        let mut f = fb(Cia402State::SwitchOnDisabled);
        f.joints_found = 5;
        s.feedback(&f, DOF);
        assert_eq!(s.state(), OperatorState::Fault);
        assert!(s.fault().unwrap().to_string().contains("found 5"));
    }

    #[test]
    fn a_lost_link_never_resumes_motion() {
        let mut s = enabled();
        s.begin_motion(Op::MoveJ);
        s.link_down();
        assert_eq!(s.state(), OperatorState::Disconnected);
        assert_eq!(s.command_word(), CommandWord(0));
        s.feedback(&fb(Cia402State::OperationEnabled), DOF);
        assert_eq!(s.state(), OperatorState::Disabled);
        assert_eq!(s.command_word(), CommandWord(0));
        let causes: Vec<_> = s.drain_transitions().map(|t| t.cause).collect();
        assert_eq!(
            causes,
            vec![
                Cause::Command(Op::MoveJ),
                Cause::LinkLost,
                Cause::LinkRestored
            ]
        );
    }

    #[test]
    fn motion_needs_enabled_and_is_exclusive() {
        let mut s = Supervisor::new();
        assert_eq!(s.may_move().unwrap_err().code, ErrorCode::Unavailable);
        s.feedback(&fb(Cia402State::SwitchOnDisabled), DOF);
        assert_eq!(s.may_move().unwrap_err().code, ErrorCode::NotEnabled);
        let mut s = enabled();
        assert!(s.may_move().is_ok());
        s.begin_motion(Op::MoveJ);
        assert_eq!(s.state(), OperatorState::Moving);
        assert_eq!(s.may_move().unwrap_err().code, ErrorCode::Busy);
        s.motion_ended(Cause::MotionFinished);
        assert_eq!(s.state(), OperatorState::Enabled);
        s.command(Op::Disable).unwrap();
        assert_eq!(s.state(), OperatorState::Disabled);
        assert_eq!(s.command_word(), CommandWord(0));
    }

    #[test]
    fn repeated_exceptions_are_a_fault() {
        let mut s = enabled();
        s.exception(2, 1);
        assert_eq!(s.state(), OperatorState::Enabled);
        s.exception(2, EXCEPTION_LIMIT);
        assert_eq!(s.state(), OperatorState::Fault);
        assert!(s.fault().unwrap().to_string().contains("exception 02"));
    }

    #[test]
    fn a_protective_stop_s_own_quick_stop_is_no_emergency_stop_and_reset_clears_it() {
        let mut s = enabled();
        let collision = Cause::Collision {
            joint: 1,
            torque_mnm: 30_000,
            threshold_mnm: 15_000,
        };
        s.protective_stop(collision);
        assert!(s.command_word().has(CommandWord::QUICK_STOP));
        // motion-ctrl answers the quick stop with its fault code 7.
        let mut f = fb(Cia402State::QuickStopActive);
        f.fault = FaultCode::EmergencyStop as u16;
        f.status.0 |= StatusWord::FAULT | StatusWord::QUICK_STOP;
        for _ in 0..5 {
            s.feedback(&f, DOF);
        }
        assert_eq!(s.state(), OperatorState::ProtectiveStop);
        assert_eq!(s.fault(), Some(collision));
        assert!(s.fault().unwrap().to_string().contains("collision"));
        s.command(Op::Reset).unwrap();
        assert_eq!(s.state(), OperatorState::Disabled);
        assert!(!s.command_word().has(CommandWord::QUICK_STOP));
        // A real emergency stop elsewhere still holds once the reset settled.
        for _ in 0..=RESET_SETTLE_CYCLES {
            s.feedback(&f, DOF);
        }
        assert_eq!(s.state(), OperatorState::EmergencyStop);
    }
}
