//! The HMI link to master-pc: newline-delimited JSON messages and the typed operations (DESIGN.md §2.1).

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Protocol version spoken in `hello` and `welcome`.
pub const PROTOCOL_VERSION: u32 = 1;
/// Longest accepted line, newline excluded.
pub const MAX_LINE_BYTES: usize = 1 << 20;

/// What a client may send.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    /// The first line of every connection.
    Hello(Hello),
    /// An operation with an id.
    Request(Request),
}

/// The opening line: who is connecting, with which token, in which role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hello {
    /// Must equal [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// Free text naming the client, for logs.
    pub client: String,
    /// The shared token (`MODARM_MASTER_TOKEN`).
    pub token: String,
    /// Role asked for.
    #[serde(default)]
    pub role: Role,
    /// Client-chosen identity that survives reconnects, for at-most-once execution.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_id: Option<String>,
}

/// A client's role on the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// May command motion; one client at a time.
    Operator,
    /// Reads telemetry and state; may not command motion.
    #[default]
    Observer,
}

/// A request: an operation name, its arguments and an id the response echoes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Request {
    /// Chosen by the client; echoed in the one response.
    pub id: u64,
    /// Operation name (see [`Command`]).
    pub op: String,
    /// Operation arguments; `{}` or absent where none.
    #[serde(default)]
    pub args: Value,
}

/// What master-pc sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// Answer to a good `hello`.
    Welcome(Welcome),
    /// The one answer to a request.
    Response(Response),
    /// Periodic state of the arm.
    Telemetry(Telemetry),
    /// Something happened (state change, protective stop, fault).
    Event(Event),
    /// A connection-level error (bad hello); the server closes the connection after it.
    Error(ErrorBody),
}

/// Answer to a good `hello`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    /// [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// Server name and version.
    pub server: String,
    /// Session id, unique per connection.
    pub session: String,
    /// The role granted (an operator request is downgraded to observer while another operator holds it).
    pub role: Role,
    /// The assembly the master runs.
    pub assembly: AssemblyInfo,
}

/// The assembly as the link describes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AssemblyInfo {
    /// Assembly name, e.g. `paper-6dof`.
    pub name: String,
    /// Degrees of freedom.
    pub dof: usize,
    /// One entry per joint, base first.
    pub joints: Vec<JointInfo>,
}

/// One joint of the assembly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointInfo {
    /// Joint name.
    pub name: String,
    /// `rotary`, `swing` or `prismatic`.
    pub kind: String,
    /// Module size, e.g. `J110`.
    pub size: String,
    /// Lower position limit, rad (m for prismatic).
    pub lower: f64,
    /// Upper position limit, rad (m for prismatic).
    pub upper: f64,
    /// Speed limit, rad/s (m/s).
    pub max_speed: f64,
    /// Rated torque, N·m.
    pub rated_torque: f64,
    /// Peak torque, N·m.
    pub peak_torque: f64,
}

/// The one answer to a request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Response {
    /// The request's id; `null` only when the line could not be read far enough to find it.
    pub id: Option<u64>,
    /// Whether the operation was accepted.
    pub ok: bool,
    /// Result where `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Value>,
    /// Error where not `ok`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorBody>,
}

impl Response {
    /// A success.
    pub fn ok(id: u64, result: Value) -> Self {
        Self {
            id: Some(id),
            ok: true,
            result: Some(result),
            error: None,
        }
    }

    /// A failure.
    pub fn err(id: Option<u64>, error: ErrorBody) -> Self {
        Self {
            id,
            ok: false,
            result: None,
            error: Some(error),
        }
    }
}

/// An error: a code from a closed set and a message a person can act on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBody {
    /// The code.
    pub code: ErrorCode,
    /// What was wrong and what to do.
    pub message: String,
}

impl ErrorBody {
    /// An error with `code` and `message`.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }
}

/// The closed set of error codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The line or its arguments are malformed.
    BadRequest,
    /// No such operation.
    UnknownOp,
    /// Wrong token, or an observer asked for motion.
    Unauthorized,
    /// The protocol version in `hello` is not spoken here.
    UnsupportedProtocol,
    /// Motion needs the arm enabled first.
    NotEnabled,
    /// Another motion is running, or the request id is being executed.
    Busy,
    /// The target is outside the workspace or has no IK solution.
    Unreachable,
    /// The path crosses a singularity.
    Singularity,
    /// A joint position, speed or torque limit would be exceeded.
    Limit,
    /// The system is faulted or stopped; reset first.
    Fault,
    /// motion-ctrl is not reachable.
    Unavailable,
    /// A bug: the server could not complete the request.
    Internal,
}

/// Operator-visible system states (DESIGN.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OperatorState {
    /// No link to motion-ctrl, or the bus is not up.
    Disconnected,
    /// Drives not enabled; brakes engaged.
    Disabled,
    /// Drives enabled, holding position.
    Enabled,
    /// A motion is running.
    Moving,
    /// Hand-guiding mode.
    HandGuiding,
    /// Force-control mode.
    ForceControl,
    /// Stopped by the supervisor (collision, limit); needs a reset.
    ProtectiveStop,
    /// Emergency stop; needs `estop_release` and a reset.
    EmergencyStop,
    /// A fault in the field level; needs a reset.
    Fault,
}

/// Periodic state of the arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// Increases by one per telemetry message of this connection.
    pub seq: u64,
    /// Seconds since the UNIX epoch at the master cycle this was sampled in.
    pub time: f64,
    /// Operator state.
    pub state: OperatorState,
    /// Per joint, base first.
    pub joints: Vec<JointTelemetry>,
    /// Flange pose from the measured joints.
    pub tcp: TcpPose,
    /// Active faults, as `code: message` lines a person can read.
    pub faults: Vec<String>,
    /// Field-level health as motion-ctrl reports it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bus: Option<BusTelemetry>,
    /// The program being run or last run, while the master knows of one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub program: Option<ProgramTelemetry>,
    /// The control mode and the force at the flange.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force: Option<ForceTelemetry>,
}

/// Progress of a program in telemetry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgramTelemetry {
    /// The name given in `run_program`, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The waypoint being moved to (0-based); `count` when done.
    pub index: usize,
    /// Number of waypoints.
    pub count: usize,
    /// Where the program is.
    pub state: ProgramState,
    /// Why it ended, when it ended other than done.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
}

/// State of a program.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgramState {
    /// Moving through its waypoints.
    Running,
    /// Stopped on its path by `pause_program`; `resume_program` goes on.
    Paused,
    /// Reached its last waypoint.
    Done,
    /// Ended by `stop`, a stop or a fault before its last waypoint.
    Stopped,
}

/// The control mode and the flange force in telemetry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ForceTelemetry {
    /// The active control mode.
    pub mode: ControlMode,
    /// Estimated external wrench at the flange, base frame: N and N·m.
    pub wrench: [f64; 6],
    /// The force setpoint along tool z in force mode, N.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub setpoint_n: Option<f64>,
}

/// One joint in telemetry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointTelemetry {
    /// Position, rad.
    pub q: f64,
    /// Velocity, rad/s.
    pub dq: f64,
    /// Measured torque, N·m.
    pub tau: f64,
    /// Estimated external torque, N·m.
    pub tau_ext: f64,
    /// CiA 402 state name of the drive.
    pub drive: String,
}

/// A pose: position in m, orientation as (α, β, γ) rad with R = Rz(α)·Ry(β)·Rx(γ).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TcpPose {
    /// x, y, z in m, base frame.
    pub position: [f64; 3],
    /// α, β, γ in rad.
    pub rpy: [f64; 3],
}

/// Field-level health in telemetry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BusTelemetry {
    /// motion-ctrl's status word.
    pub status: u16,
    /// motion-ctrl's fault code.
    pub fault: u16,
    /// motion-ctrl's cycle counter.
    pub cycle: u16,
    /// Joints found on the bus.
    pub joints_found: u16,
    /// Bus load, fraction 0–1.
    pub load: f64,
    /// Master cycles run since start.
    pub master_cycles: u64,
    /// Master cycles that missed their deadline.
    pub master_misses: u64,
}

/// Something that happened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// What kind, e.g. `state`, `protective_stop`, `fault`.
    pub kind: String,
    /// What happened and why.
    pub message: String,
    /// The state after the event.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<OperatorState>,
}

/// Arguments of `move_j`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MoveJ {
    /// Target joint positions, rad, one per joint.
    pub target: Vec<f64>,
    /// Fraction of each joint's speed limit, (0, 1]; default 0.25.
    #[serde(default)]
    pub speed: Option<f64>,
}

/// Arguments of `move_l` and `move_p`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MovePose {
    /// Target flange pose.
    pub target: TcpPose,
    /// For `move_l` TCP speed in m/s; for `move_p` fraction of joint speed limits.
    #[serde(default)]
    pub speed: Option<f64>,
}

/// Arguments of `jog`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Jog {
    /// Frame: `joint`, `base` or `tool`.
    pub frame: JogFrame,
    /// Joint index (joint frame) or axis 0–5 = x, y, z, rx, ry, rz.
    pub axis: usize,
    /// Signed fraction of the speed limit, [-1, 1].
    pub speed: f64,
    /// Time-to-live in ms: the jog stops unless renewed within it; 1–1000.
    pub ttl_ms: u64,
}

/// Jog frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JogFrame {
    /// One joint.
    Joint,
    /// Cartesian, base frame.
    Base,
    /// Cartesian, tool frame.
    Tool,
}

/// Control mode for `set_mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlMode {
    /// Position control (the default).
    Position,
    /// Hand guiding (admittance).
    HandGuide,
    /// Force regulation along tool z.
    Force,
}

/// Arguments of `set_mode`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetMode {
    /// The mode.
    pub mode: ControlMode,
    /// Mode parameters (force setpoint, virtual mass and damping …).
    #[serde(default)]
    pub params: Value,
}

/// Arguments of `set_speed_override`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeedOverride {
    /// Fraction (0, 1].
    pub value: f64,
}

/// Arguments of `set_payload`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Payload {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Centre of mass in the flange frame, m.
    pub com: [f64; 3],
}

/// Arguments of `fk`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fk {
    /// Joint positions, rad.
    pub joints: Vec<f64>,
}

/// Arguments of `ik`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ik {
    /// Target flange pose.
    pub target: TcpPose,
    /// Seed joint positions, rad; default the measured ones.
    #[serde(default)]
    pub seed: Option<Vec<f64>>,
}

/// Arguments of `run_program`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Program {
    /// Waypoints, in order.
    pub waypoints: Vec<Waypoint>,
    /// A name to show in telemetry (the console's stored program name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
}

/// One waypoint of a program.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "move", rename_all = "snake_case")]
pub enum Waypoint {
    /// Joint move.
    MoveJ(MoveJ),
    /// Linear move.
    MoveL(MovePose),
    /// Pose move through IK.
    MoveP(MovePose),
}

/// Arguments of `subscribe`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Subscribe {
    /// Telemetry rate, Hz, 0 to stop, at most 500.
    pub rate_hz: f64,
}

/// A request's operation with its typed arguments.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Enable the drives.
    Enable,
    /// Disable the drives (brakes engage).
    Disable,
    /// Clear a protective stop or fault.
    Reset,
    /// Stop the current motion, stay enabled.
    Stop,
    /// Emergency stop.
    Estop,
    /// Release the emergency stop (a reset is still needed).
    EstopRelease,
    /// Move to the home configuration.
    Home,
    /// Joint move.
    MoveJ(MoveJ),
    /// Linear move.
    MoveL(MovePose),
    /// Pose move.
    MoveP(MovePose),
    /// Jog.
    Jog(Jog),
    /// Run a program.
    RunProgram(Program),
    /// Pause the running program on its path.
    PauseProgram,
    /// Resume the paused program.
    ResumeProgram,
    /// Set the control mode.
    SetMode(SetMode),
    /// Set the speed override.
    SetSpeedOverride(SpeedOverride),
    /// Set the payload.
    SetPayload(Payload),
    /// The assembly.
    GetAssembly,
    /// Forward kinematics.
    Fk(Fk),
    /// Inverse kinematics.
    Ik(Ik),
    /// Set the telemetry rate.
    Subscribe(Subscribe),
}

impl Command {
    /// Every operation name, for error messages.
    pub const OPS: &'static [&'static str] = &[
        "enable",
        "disable",
        "reset",
        "stop",
        "estop",
        "estop_release",
        "home",
        "move_j",
        "move_l",
        "move_p",
        "jog",
        "run_program",
        "pause_program",
        "resume_program",
        "set_mode",
        "set_speed_override",
        "set_payload",
        "get_assembly",
        "fk",
        "ik",
        "subscribe",
    ];

    /// Parses a request's operation and arguments.
    pub fn parse(req: &Request) -> Result<Command, ErrorBody> {
        fn args<T: serde::de::DeserializeOwned>(op: &str, v: &Value) -> Result<T, ErrorBody> {
            serde_json::from_value(v.clone()).map_err(|e| {
                ErrorBody::new(
                    ErrorCode::BadRequest,
                    format!("arguments of {op} are invalid: {e}; see docs/protocol.md"),
                )
            })
        }
        fn none(op: &str, v: &Value) -> Result<(), ErrorBody> {
            match v {
                Value::Null => Ok(()),
                Value::Object(m) if m.is_empty() => Ok(()),
                _ => Err(ErrorBody::new(
                    ErrorCode::BadRequest,
                    format!("{op} takes no arguments; send \"args\":{{}}"),
                )),
            }
        }
        let a = &req.args;
        let op = req.op.as_str();
        Ok(match op {
            "enable" => none(op, a).map(|_| Command::Enable)?,
            "disable" => none(op, a).map(|_| Command::Disable)?,
            "reset" => none(op, a).map(|_| Command::Reset)?,
            "stop" => none(op, a).map(|_| Command::Stop)?,
            "estop" => none(op, a).map(|_| Command::Estop)?,
            "estop_release" => none(op, a).map(|_| Command::EstopRelease)?,
            "home" => none(op, a).map(|_| Command::Home)?,
            "get_assembly" => none(op, a).map(|_| Command::GetAssembly)?,
            "move_j" => Command::MoveJ(args(op, a)?),
            "move_l" => Command::MoveL(args(op, a)?),
            "move_p" => Command::MoveP(args(op, a)?),
            "jog" => Command::Jog(args(op, a)?),
            "run_program" => Command::RunProgram(args(op, a)?),
            "pause_program" => none(op, a).map(|_| Command::PauseProgram)?,
            "resume_program" => none(op, a).map(|_| Command::ResumeProgram)?,
            "set_mode" => Command::SetMode(args(op, a)?),
            "set_speed_override" => Command::SetSpeedOverride(args(op, a)?),
            "set_payload" => Command::SetPayload(args(op, a)?),
            "fk" => Command::Fk(args(op, a)?),
            "ik" => Command::Ik(args(op, a)?),
            "subscribe" => Command::Subscribe(args(op, a)?),
            other => {
                return Err(ErrorBody::new(
                    ErrorCode::UnknownOp,
                    format!(
                        "unknown operation {other:?}; the operations are {}",
                        Command::OPS.join(", ")
                    ),
                ))
            }
        })
    }

    /// Whether the operation commands motion or changes the arm's state (observers may not).
    pub fn needs_operator(&self) -> bool {
        !matches!(
            self,
            Command::GetAssembly
                | Command::Fk(_)
                | Command::Ik(_)
                | Command::Subscribe(_)
                | Command::Estop
        )
    }
}

/// Reads one line from a client: a message, or the error response to send.
///
/// The id is recovered from a malformed request where the JSON parses, so the
/// client can still match the `bad_request` to what it sent.
pub fn parse_client_line(line: &str) -> Result<ClientMessage, Response> {
    match serde_json::from_str::<ClientMessage>(line) {
        Ok(m) => Ok(m),
        Err(e) => {
            let id = serde_json::from_str::<Value>(line)
                .ok()
                .and_then(|v| v.get("id").and_then(Value::as_u64));
            Err(Response::err(
                id,
                ErrorBody::new(
                    ErrorCode::BadRequest,
                    format!(
                        "malformed line: {e}; send one JSON object per line with \"type\" hello or request"
                    ),
                ),
            ))
        }
    }
}

/// One message as a line, newline included.
pub fn to_line<T: Serialize>(msg: &T) -> String {
    let mut s = serde_json::to_string(msg).expect("wire types serialize");
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn design_examples_parse() {
        let hello =
            r#"{"type":"hello","protocol":1,"client":"upper-hmi","token":"t","role":"operator"}"#;
        match parse_client_line(hello).unwrap() {
            ClientMessage::Hello(h) => {
                assert_eq!(h.role, Role::Operator);
                assert_eq!(h.token, "t");
            }
            other => panic!("{other:?}"),
        }
        let req = r#"{"type":"request","id":7,"op":"move_j","args":{"target":[0,-1.5708,1.5708,0,0,0],"speed":0.5}}"#;
        let ClientMessage::Request(r) = parse_client_line(req).unwrap() else {
            panic!()
        };
        assert_eq!(r.id, 7);
        match Command::parse(&r).unwrap() {
            Command::MoveJ(m) => {
                assert_eq!(m.target.len(), 6);
                assert_eq!(m.speed, Some(0.5));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn responses_serialize_as_in_the_design() {
        let ok = to_line(&ServerMessage::Response(Response::ok(7, json!({}))));
        assert_eq!(
            ok,
            "{\"type\":\"response\",\"id\":7,\"ok\":true,\"result\":{}}\n"
        );
        let err = to_line(&ServerMessage::Response(Response::err(
            Some(8),
            ErrorBody::new(ErrorCode::Unreachable, "x"),
        )));
        assert_eq!(
            err,
            "{\"type\":\"response\",\"id\":8,\"ok\":false,\"error\":{\"code\":\"unreachable\",\"message\":\"x\"}}\n"
        );
    }

    #[test]
    fn malformed_lines_get_bad_request_with_the_id_when_it_can_be_found() {
        let e = parse_client_line("{not json").unwrap_err();
        assert_eq!(e.id, None);
        assert_eq!(e.error.unwrap().code, ErrorCode::BadRequest);
        let e = parse_client_line(r#"{"type":"request","id":3}"#).unwrap_err();
        assert_eq!(e.id, Some(3));
    }

    #[test]
    fn unknown_ops_and_bad_args_are_named() {
        let r = Request {
            id: 1,
            op: "fly".into(),
            args: Value::Null,
        };
        let e = Command::parse(&r).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnknownOp);
        assert!(e.message.contains("move_j"));
        let r = Request {
            id: 1,
            op: "move_j".into(),
            args: json!({"target":"up"}),
        };
        let e = Command::parse(&r).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(e.message.contains("move_j"), "{}", e.message);
        let r = Request {
            id: 1,
            op: "enable".into(),
            args: json!({"now":true}),
        };
        assert_eq!(Command::parse(&r).unwrap_err().code, ErrorCode::BadRequest);
    }

    #[test]
    fn telemetry_round_trips() {
        let t = Telemetry {
            seq: 1,
            time: 2.0,
            state: OperatorState::ProtectiveStop,
            joints: vec![JointTelemetry {
                q: 0.1,
                dq: 0.0,
                tau: 1.0,
                tau_ext: 0.0,
                drive: "operation_enabled".into(),
            }],
            tcp: TcpPose {
                position: [0.0, 0.0, 0.95],
                rpy: [0.0; 3],
            },
            faults: vec![],
            bus: None,
            program: None,
            force: None,
        };
        let line = to_line(&ServerMessage::Telemetry(t.clone()));
        assert!(line.contains("\"state\":\"protective_stop\""));
        assert!(
            !line.contains("program"),
            "absent parts are left out: {line}"
        );
        let back: ServerMessage = serde_json::from_str(&line).unwrap();
        assert_eq!(back, ServerMessage::Telemetry(t.clone()));
        let t = Telemetry {
            program: Some(ProgramTelemetry {
                name: Some("pick".into()),
                index: 1,
                count: 3,
                state: ProgramState::Paused,
                message: None,
            }),
            force: Some(ForceTelemetry {
                mode: ControlMode::Force,
                wrench: [0.0, 0.0, -20.0, 0.0, 0.0, 0.0],
                setpoint_n: Some(20.0),
            }),
            ..t
        };
        let line = to_line(&ServerMessage::Telemetry(t.clone()));
        assert!(line.contains("\"state\":\"paused\""), "{line}");
        assert!(line.contains("\"mode\":\"force\""), "{line}");
        let back: ServerMessage = serde_json::from_str(&line).unwrap();
        assert_eq!(back, ServerMessage::Telemetry(t));
    }

    #[test]
    fn program_ops_parse() {
        let r = Request {
            id: 3,
            op: "pause_program".into(),
            args: json!({}),
        };
        assert_eq!(Command::parse(&r).unwrap(), Command::PauseProgram);
        let r = Request {
            id: 4,
            op: "resume_program".into(),
            args: json!({"at": 2}),
        };
        assert_eq!(Command::parse(&r).unwrap_err().code, ErrorCode::BadRequest);
        let r = Request {
            id: 5,
            op: "run_program".into(),
            args: json!({"name": "pick", "waypoints": [{"move": "move_j", "target": [0.0, 0.0]}]}),
        };
        match Command::parse(&r).unwrap() {
            Command::RunProgram(p) => {
                assert_eq!(p.name.as_deref(), Some("pick"));
                assert_eq!(p.waypoints.len(), 1);
            }
            other => panic!("parsed as {other:?}"),
        }
    }
}
