//! The force loop's modes: hand guiding (Cartesian admittance on the flange) and force control along the tool z axis, and the flange wrench estimate both use.
//!
//! Pure: no tokio, no allocation in [`Modes::estimate`] and [`Modes::step`].
//! The wrench at the flange comes from external joint torques (gravity,
//! payload and the arm's own motion already taken out; while a mode runs
//! the controller's memoryless model estimate, otherwise the collision
//! observer's) through the damped pseudo-inverse of the Jacobian's transpose:
//! `w = (J·Jᵀ + λ²I)⁻¹·J·τ_ext`. Each mode turns it into a flange target
//! pose every cycle, and the per-cycle IK ([`track`]) turns the pose into
//! joint setpoints, with the joint position limits, joint speed limits and
//! the singularity check that a Cartesian jog uses: a limit or a
//! singularity ahead ends the mode and holds, it never flies.
//!
//! What protects a person in these modes, where the collision stop does not
//! act on the external torque (that torque is the guiding hand or the
//! contact being regulated): the flange speed is capped (`max_speed_m_s`,
//! at most 0.25 m/s, ISO 10218's reduced speed), the estimated force and
//! moment have ceilings (`max_force_n`, `max_torque_nm`) over which the
//! arm makes a protective stop, the joint speed and position limits hold,
//! and the feedback's health check (a drive's readings frozen while it moves) still
//! stops the arm. `stop`, `estop`, every stop and fault and a lost link end
//! the mode; nothing resumes by itself.

use kinematics::Assembly;
use nalgebra::{Matrix3, Matrix6, Rotation3, SVector, Vector3, Vector6};
use proto::hmi::{ControlMode, ErrorBody, ErrorCode, SetMode};
use proto::modbus::MAX_JOINTS;
use serde_json::{json, Map, Value};

use crate::cartesian::{jacobian_into, smallest_singular_value, track, Pose, StackJacobian};
use crate::jog::JOG_SINGULAR_SIGMA;
use crate::planner::Setpoint;

/// Damping of the wrench estimate's pseudo-inverse (m): bounds the wrench near a singularity.
pub const WRENCH_DAMPING: f64 = 0.003;
/// How far ahead a mode looks for a joint limit or a singularity, s of its current motion.
pub const LOOKAHEAD_S: f64 = 0.1;
/// Highest flange speed any mode allows, m/s (ISO 10218's reduced speed).
pub const MAX_MODE_SPEED_M_S: f64 = 0.25;
/// Time constant of the low pass hand guiding reads the wrench through, s:
/// a single-update error of the observer (tens of newtons at the flange
/// for a cycle on a loaded machine) moves the virtual mass next to nothing,
/// while a hand's push, rising over a tenth of a second, passes.
pub const GUIDE_FILTER_S: f64 = 0.03;
/// Steps in a row the wrench must be over a mode's force or moment ceiling
/// for its protective stop (6 ms at the 2 ms cycle).
pub const CEILING_STEPS: u8 = 3;
/// Residual of the cycle's IK beyond which the mode's pose counts as lost, m (rad).
const LOST_TOLERANCE: f64 = 1e-5;

/// One parameter of a mode: its wire name, default, range and unit.
#[derive(Debug, Clone, Copy)]
struct Param {
    name: &'static str,
    default: f64,
    min: f64,
    max: f64,
    /// Whether `min` itself is allowed.
    min_inclusive: bool,
    unit: &'static str,
}

const fn p(name: &'static str, default: f64, min: f64, max: f64, unit: &'static str) -> Param {
    Param {
        name,
        default,
        min,
        max,
        min_inclusive: true,
        unit,
    }
}

const fn p_open(name: &'static str, default: f64, min: f64, max: f64, unit: &'static str) -> Param {
    Param {
        name,
        default,
        min,
        max,
        min_inclusive: false,
        unit,
    }
}

/// `hand_guide`'s parameters, in [`HandGuideParams`] order.
const HAND_GUIDE: [Param; 10] = [
    p("virtual_mass_kg", 10.0, 1.0, 100.0, "kg"),
    p("damping_ns_per_m", 100.0, 10.0, 2000.0, "N·s/m"),
    p_open("max_speed_m_s", 0.25, 0.0, MAX_MODE_SPEED_M_S, "m/s"),
    p("deadband_n", 3.0, 0.0, 20.0, "N"),
    p("max_force_n", 150.0, 20.0, 300.0, "N"),
    p("virtual_inertia_kgm2", 0.2, 0.01, 10.0, "kg·m²"),
    p("damping_nms_per_rad", 5.0, 0.5, 200.0, "N·m·s/rad"),
    p("max_rot_speed_rad_s", 0.5, 0.0, 1.0, "rad/s"),
    p("deadband_nm", 0.5, 0.0, 5.0, "N·m"),
    p("max_torque_nm", 20.0, 2.0, 50.0, "N·m"),
];

/// `force`'s parameters, in [`ForceParams`] order; `max_force_n` defaults to
/// twice the setpoint plus 20 N.
const FORCE: [Param; 6] = [
    p_open("setpoint_n", 20.0, 0.0, 100.0, "N"),
    p_open("max_speed_m_s", 0.02, 0.0, 0.05, "m/s"),
    p_open("gain", 2.5e-4, 0.0, 2.0e-3, "(m/s)/N"),
    p_open("max_force_n", f64::NAN, 0.0, 300.0, "N"),
    p_open("max_travel_m", 0.2, 0.0, 0.5, "m"),
    p("max_torque_nm", 20.0, 2.0, 50.0, "N·m"),
];

/// Hand guiding's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandGuideParams {
    /// Virtual mass of the admittance, kg.
    pub virtual_mass_kg: f64,
    /// Virtual damping, N·s/m: a steady push F moves at F/damping.
    pub damping_ns_per_m: f64,
    /// Flange speed cap, m/s.
    pub max_speed_m_s: f64,
    /// Force under which nothing moves (the estimate's error), N.
    pub deadband_n: f64,
    /// Force over which the arm makes a protective stop, N.
    pub max_force_n: f64,
    /// Virtual rotational inertia, kg·m².
    pub virtual_inertia_kgm2: f64,
    /// Virtual rotational damping, N·m·s/rad.
    pub damping_nms_per_rad: f64,
    /// Tool rotation speed cap, rad/s (0 keeps the orientation).
    pub max_rot_speed_rad_s: f64,
    /// Moment under which the tool does not turn, N·m.
    pub deadband_nm: f64,
    /// Moment at the flange over which the arm makes a protective stop, N·m.
    pub max_torque_nm: f64,
}

/// Force control's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceParams {
    /// Contact force to hold along tool +z, N.
    pub setpoint_n: f64,
    /// Speed cap along tool z (the approach speed at most), m/s.
    pub max_speed_m_s: f64,
    /// Integral gain: tool-z speed per newton of force error, (m/s)/N. Times
    /// the surface stiffness it is the loop's bandwidth (rad/s).
    pub gain: f64,
    /// Force over which the arm makes a protective stop, N.
    pub max_force_n: f64,
    /// Farthest the flange may travel along tool z in the mode, m.
    pub max_travel_m: f64,
    /// Moment at the flange over which the arm makes a protective stop, N·m.
    pub max_torque_nm: f64,
}

/// A checked `set_mode` request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ModeRequest {
    /// Back to position control (ends any mode and holds).
    Position,
    /// Hand guiding.
    HandGuide(HandGuideParams),
    /// Force control along tool z.
    Force(ForceParams),
}

fn bad(m: String) -> ErrorBody {
    ErrorBody::new(ErrorCode::BadRequest, m)
}

/// Reads `params` (an object or null) against `table`; every key must be
/// known and every value a number in range.
fn read_params<const N: usize>(
    mode: &str,
    params: &Value,
    table: &[Param; N],
) -> Result<[f64; N], ErrorBody> {
    let empty = Map::new();
    let obj = match params {
        Value::Null => &empty,
        Value::Object(o) => o,
        other => {
            return Err(bad(format!(
                "set_mode params must be a JSON object of named numbers, not {other}; e.g. {{\"params\":{{\"{}\":{}}}}}",
                table[0].name, table[0].default
            )))
        }
    };
    let known = || table.iter().map(|p| p.name).collect::<Vec<_>>().join(", ");
    for key in obj.keys() {
        if !table.iter().any(|p| p.name == key) {
            return Err(bad(format!(
                "unknown parameter {key:?} for mode {mode}; its parameters are {}",
                known()
            )));
        }
    }
    let mut out = [0.0; N];
    for (slot, p) in out.iter_mut().zip(table) {
        *slot = match obj.get(p.name) {
            None => p.default,
            Some(v) => {
                let x = v.as_f64().ok_or_else(|| {
                    bad(format!(
                        "parameter {} of mode {mode} must be a number in {}, not {v}",
                        p.name, p.unit
                    ))
                })?;
                let low_ok = if p.min_inclusive {
                    x >= p.min
                } else {
                    x > p.min
                };
                if !(x.is_finite() && low_ok && x <= p.max) {
                    return Err(bad(format!(
                        "parameter {} = {x} of mode {mode} is out of range; give {} {} to {} {}",
                        p.name,
                        if p.min_inclusive { "from" } else { "more than" },
                        p.min,
                        p.max,
                        p.unit
                    )));
                }
                x
            }
        };
    }
    Ok(out)
}

/// Checks a `set_mode` request: the mode's parameters by name and range.
pub fn parse(req: &SetMode) -> Result<ModeRequest, ErrorBody> {
    match req.mode {
        ControlMode::Position => {
            if !(req.params.is_null() || req.params.as_object().is_some_and(|o| o.is_empty())) {
                return Err(bad(
                    "mode position takes no parameters; send {\"mode\":\"position\"}".into(),
                ));
            }
            Ok(ModeRequest::Position)
        }
        ControlMode::HandGuide => {
            let v = read_params("hand_guide", &req.params, &HAND_GUIDE)?;
            Ok(ModeRequest::HandGuide(HandGuideParams {
                virtual_mass_kg: v[0],
                damping_ns_per_m: v[1],
                max_speed_m_s: v[2],
                deadband_n: v[3],
                max_force_n: v[4],
                virtual_inertia_kgm2: v[5],
                damping_nms_per_rad: v[6],
                max_rot_speed_rad_s: v[7],
                deadband_nm: v[8],
                max_torque_nm: v[9],
            }))
        }
        ControlMode::Force => {
            let mut v = read_params("force", &req.params, &FORCE)?;
            if v[3].is_nan() {
                v[3] = (2.0 * v[0] + 20.0).min(FORCE[3].max);
            } else if v[3] < 1.5 * v[0] {
                return Err(bad(format!(
                    "parameter max_force_n = {} of mode force must be at least 1.5 × setpoint_n ({} N), or the regulation's overshoot would stop the arm",
                    v[3],
                    1.5 * v[0]
                )));
            }
            Ok(ModeRequest::Force(ForceParams {
                setpoint_n: v[0],
                max_speed_m_s: v[1],
                gain: v[2],
                max_force_n: v[3],
                max_travel_m: v[4],
                max_torque_nm: v[5],
            }))
        }
    }
}

impl ModeRequest {
    /// The wire mode.
    pub fn mode(&self) -> ControlMode {
        match self {
            ModeRequest::Position => ControlMode::Position,
            ModeRequest::HandGuide(_) => ControlMode::HandGuide,
            ModeRequest::Force(_) => ControlMode::Force,
        }
    }

    /// The effective parameters, defaults filled in, as the response carries them.
    pub fn params_json(&self) -> Value {
        match self {
            ModeRequest::Position => json!({}),
            ModeRequest::HandGuide(h) => json!({
                "virtual_mass_kg": h.virtual_mass_kg,
                "damping_ns_per_m": h.damping_ns_per_m,
                "max_speed_m_s": h.max_speed_m_s,
                "deadband_n": h.deadband_n,
                "max_force_n": h.max_force_n,
                "virtual_inertia_kgm2": h.virtual_inertia_kgm2,
                "damping_nms_per_rad": h.damping_nms_per_rad,
                "max_rot_speed_rad_s": h.max_rot_speed_rad_s,
                "deadband_nm": h.deadband_nm,
                "max_torque_nm": h.max_torque_nm,
            }),
            ModeRequest::Force(f) => json!({
                "setpoint_n": f.setpoint_n,
                "max_speed_m_s": f.max_speed_m_s,
                "gain": f.gain,
                "max_force_n": f.max_force_n,
                "max_travel_m": f.max_travel_m,
                "max_torque_nm": f.max_torque_nm,
            }),
        }
    }
}

/// Why a mode ended by itself (it holds where it is, enabled), or stopped the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeEnd {
    /// The motion would have crossed this joint's limit (index from 0).
    Limit(u8),
    /// The motion would have come too close to a singularity.
    Singularity,
    /// Force mode travelled `max_travel_m` along tool z without holding its setpoint.
    Travel,
    /// The estimated force at the flange exceeded its ceiling: a protective stop.
    ForceLimit {
        /// The estimated force, mN.
        force_mn: i32,
        /// The ceiling, mN.
        limit_mn: i32,
    },
    /// The estimated moment at the flange exceeded its ceiling: a protective stop.
    TorqueLimit {
        /// The estimated moment, mN·m.
        torque_mnm: i32,
        /// The ceiling, mN·m.
        limit_mnm: i32,
    },
}

impl ModeEnd {
    /// Whether this end is a protective stop (a ceiling), not a hold.
    pub fn is_stop(self) -> bool {
        matches!(
            self,
            ModeEnd::ForceLimit { .. } | ModeEnd::TorqueLimit { .. }
        )
    }
}

impl std::fmt::Display for ModeEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModeEnd::Limit(j) => write!(
                f,
                "the mode ended before the limit of joint {} and holds; move_j away or guide the other way after set_mode",
                j + 1
            ),
            ModeEnd::Singularity => write!(
                f,
                "the mode ended before a singularity and holds; move_j away from it"
            ),
            ModeEnd::Travel => write!(
                f,
                "force mode travelled its max_travel_m along tool z without holding the setpoint (no surface there?) and holds"
            ),
            ModeEnd::ForceLimit { force_mn, limit_mn } => write!(
                f,
                "force at the flange {:.1} N exceeds the mode's ceiling {:.1} N; clear the contact and send reset",
                f64::from(*force_mn) * 1e-3,
                f64::from(*limit_mn) * 1e-3
            ),
            ModeEnd::TorqueLimit {
                torque_mnm,
                limit_mnm,
            } => write!(
                f,
                "moment at the flange {:.1} N·m exceeds the mode's ceiling {:.1} N·m; clear the contact and send reset",
                f64::from(*torque_mnm) * 1e-3,
                f64::from(*limit_mnm) * 1e-3
            ),
        }
    }
}

/// Hand guiding's running state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HandGuide {
    params: HandGuideParams,
    /// The flange's commanded pose.
    target: Pose,
    /// Virtual linear velocity, m/s, base frame.
    v: Vector3<f64>,
    /// Virtual angular velocity, rad/s, base frame.
    w: Vector3<f64>,
}

/// Force control's running state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ForceControl {
    params: ForceParams,
    /// The flange's pose when the mode began (orientation and the other directions held).
    start: Pose,
    /// Tool z at the start, base frame.
    axis: Vector3<f64>,
    /// Travel along `axis` from the start, m.
    travel: f64,
    /// Whether the contact force has reached half the setpoint yet.
    contact: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Active {
    HandGuide(HandGuide),
    Force(ForceControl),
}

/// The mode as telemetry carries it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceSnapshot {
    /// Active mode.
    pub mode: ControlMode,
    /// Estimated external wrench at the flange, base frame: N, N·m.
    pub wrench: [f64; 6],
    /// Force setpoint along tool z in force mode, N.
    pub setpoint_n: Option<f64>,
    /// The contact force along tool +z (pressing), N: −F·z_tool.
    pub tool_z_force_n: f64,
}

impl Default for ForceSnapshot {
    fn default() -> Self {
        ForceSnapshot {
            mode: ControlMode::Position,
            wrench: [0.0; 6],
            setpoint_n: None,
            tool_z_force_n: 0.0,
        }
    }
}

/// The wrench estimate and the active mode, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Modes {
    active: Option<Active>,
    /// Latest wrench estimate, base frame.
    wrench: Vector6<f64>,
    /// Tool z at the measured pose, base frame.
    tool_z: Vector3<f64>,
    /// The wrench low-passed for hand guiding.
    guide_wrench: Vector6<f64>,
    /// Steps in a row the wrench has been over a ceiling.
    over_ceiling: u8,
}

impl Default for Modes {
    fn default() -> Self {
        Self::new()
    }
}

/// The estimated external wrench at the flange for external joint torques
/// `tau_ext` with the Jacobian `jac` (first `n` columns). No allocation.
pub fn wrench_from(jac: &StackJacobian, tau_ext: &[f64; MAX_JOINTS], n: usize) -> Vector6<f64> {
    let mut tau = SVector::<f64, MAX_JOINTS>::zeros();
    for j in 0..n {
        tau[j] = tau_ext[j];
    }
    let jjt: Matrix6<f64> =
        jac * jac.transpose() + Matrix6::identity() * (WRENCH_DAMPING * WRENCH_DAMPING);
    match jjt.cholesky() {
        Some(c) => c.solve(&(jac * tau)),
        None => Vector6::zeros(),
    }
}

/// `v` less `band` along its own direction (zero inside the band).
fn dead_band(v: Vector3<f64>, band: f64) -> Vector3<f64> {
    let m = v.norm();
    if m <= band {
        Vector3::zeros()
    } else {
        v * ((m - band) / m)
    }
}

/// `v` scaled down to at most `max` long.
fn capped(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let m = v.norm();
    if m > max {
        v * (max / m)
    } else {
        v
    }
}

fn mn(x: f64) -> i32 {
    (x * 1e3)
        .round()
        .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

impl Modes {
    /// No mode, no wrench.
    pub fn new() -> Modes {
        Modes {
            active: None,
            wrench: Vector6::zeros(),
            tool_z: Vector3::z(),
            guide_wrench: Vector6::zeros(),
            over_ceiling: 0,
        }
    }

    /// Whether a mode runs.
    pub fn is_active(&self) -> bool {
        self.active.is_some()
    }

    /// The running mode on the wire (position when none).
    pub fn mode(&self) -> ControlMode {
        match self.active {
            None => ControlMode::Position,
            Some(Active::HandGuide(_)) => ControlMode::HandGuide,
            Some(Active::Force(_)) => ControlMode::Force,
        }
    }

    /// Latest wrench estimate, base frame: force N, moment N·m.
    pub fn wrench(&self) -> &Vector6<f64> {
        &self.wrench
    }

    /// Updates the wrench estimate from the external joint torques at the
    /// measured positions `q`, `dt` after the last; `steady` says the
    /// observer took its sample in undisturbed. After a disturbed sample the
    /// estimate carries its error for a few updates (a collision waits for
    /// it to settle, see the collision module): the wrench holds its last
    /// value meanwhile. Hand guiding reads it through a [`GUIDE_FILTER_S`]
    /// low pass on top. No allocation.
    pub fn estimate(
        &mut self,
        a: &Assembly,
        q: &[f64],
        tau_ext: &[f64; MAX_JOINTS],
        steady: bool,
        dt: f64,
    ) {
        let n = a.dof();
        let now = Pose::at(a, &q[..n]);
        self.tool_z = now.r.column(2).into_owned();
        if steady {
            let mut jac = StackJacobian::zeros();
            jacobian_into(a, &q[..n], &now, &mut jac);
            let w = wrench_from(&jac, tau_ext, n);
            if w.iter().all(|v| v.is_finite()) {
                self.wrench = w;
            }
        }
        let share = (dt / GUIDE_FILTER_S).min(1.0);
        self.guide_wrench += (self.wrench - self.guide_wrench) * share;
    }

    /// Forgets the wrench (no feedback).
    pub fn forget(&mut self) {
        self.wrench = Vector6::zeros();
        self.guide_wrench = Vector6::zeros();
    }

    /// Starts `req` (not `Position`) from the setpoint `from`.
    pub fn begin(&mut self, a: &Assembly, req: &ModeRequest, from: &Setpoint) {
        let n = a.dof();
        self.over_ceiling = 0;
        let pose = Pose::at(a, &from.q[..n]);
        self.active = match *req {
            ModeRequest::Position => None,
            ModeRequest::HandGuide(params) => Some(Active::HandGuide(HandGuide {
                params,
                target: pose,
                v: Vector3::zeros(),
                w: Vector3::zeros(),
            })),
            ModeRequest::Force(params) => Some(Active::Force(ForceControl {
                params,
                start: pose,
                axis: pose.r.column(2).into_owned(),
                travel: 0.0,
                contact: false,
            })),
        };
    }

    /// Ends the mode (the caller holds the setpoint).
    pub fn end(&mut self) {
        self.active = None;
    }

    /// What telemetry shows.
    pub fn snapshot(&self) -> ForceSnapshot {
        let mut w = [0.0; 6];
        w.copy_from_slice(self.wrench.as_slice());
        let axis = match &self.active {
            Some(Active::Force(f)) => f.axis,
            _ => self.tool_z,
        };
        ForceSnapshot {
            mode: self.mode(),
            wrench: w,
            setpoint_n: match &self.active {
                Some(Active::Force(f)) => Some(f.params.setpoint_n),
                _ => None,
            },
            tool_z_force_n: -self.wrench.fixed_rows::<3>(0).dot(&axis),
        }
    }

    /// Advances the running mode by `dt` from the setpoint in `out`, writing
    /// the next one. On `Err` the mode has ended and `out` holds where it
    /// was (zero velocity); the caller ends the mode. No allocation.
    pub fn step(&mut self, a: &Assembly, dt: f64, out: &mut Setpoint) -> Result<(), ModeEnd> {
        let force = self.wrench.fixed_rows::<3>(0).into_owned();
        let moment = self.wrench.fixed_rows::<3>(3).into_owned();
        let n = a.dof();
        let limits = match &self.active {
            None => return Ok(()),
            Some(Active::HandGuide(h)) => (h.params.max_force_n, h.params.max_torque_nm),
            Some(Active::Force(c)) => (c.params.max_force_n, c.params.max_torque_nm),
        };
        // Over a ceiling on CEILING_STEPS steps in a row, as the collision
        // stop confirms a crossing: one disturbed sample (a stalled service
        // on a loaded host) is no overload, a real one lasts.
        match ceilings(&force, &moment, limits.0, limits.1) {
            Err(e) => {
                self.over_ceiling = self.over_ceiling.saturating_add(1);
                if self.over_ceiling >= CEILING_STEPS {
                    out.dq[..n].fill(0.0);
                    return Err(e);
                }
            }
            Ok(()) => self.over_ceiling = 0,
        }
        let result = match &mut self.active {
            None => return Ok(()),
            Some(Active::HandGuide(h)) => {
                let p = &h.params;
                let f = dead_band(
                    self.guide_wrench.fixed_rows::<3>(0).into_owned(),
                    p.deadband_n,
                );
                let m = dead_band(
                    self.guide_wrench.fixed_rows::<3>(3).into_owned(),
                    p.deadband_nm,
                );
                h.v += (f - h.v * p.damping_ns_per_m) * (dt / p.virtual_mass_kg);
                h.v = capped(h.v, p.max_speed_m_s);
                h.w += (m - h.w * p.damping_nms_per_rad) * (dt / p.virtual_inertia_kgm2);
                h.w = capped(h.w, p.max_rot_speed_rad_s);
                let before = h.target;
                let mut target = advance(&before, &h.v, &h.w, dt);
                let mut q = [0.0; MAX_JOINTS];
                let (pe, re) = track(a, &target, &out.q, &mut q);
                if pe > LOST_TOLERANCE || re > LOST_TOLERANCE {
                    Err(ModeEnd::Singularity)
                } else {
                    // Over a joint's speed limit the twist is scaled down
                    // (the virtual velocity with it): slower, not stopped.
                    let ratio = speed_ratio(a, &out.q, &q, dt);
                    if ratio > 1.0 {
                        let s = 0.95 / ratio;
                        h.v *= s;
                        h.w *= s;
                        target = advance(&before, &h.v, &h.w, dt);
                        track(a, &target, &out.q, &mut q);
                    }
                    h.target = target;
                    look_ahead(a, &out.q[..n], &q, dt).map(|()| q)
                }
            }
            Some(Active::Force(c)) => {
                let p = &c.params;
                let pressing = -force.dot(&c.axis);
                if pressing > 0.5 * p.setpoint_n {
                    c.contact = true;
                }
                let v =
                    (p.gain * (p.setpoint_n - pressing)).clamp(-p.max_speed_m_s, p.max_speed_m_s);
                c.travel += v * dt;
                if c.travel.abs() > p.max_travel_m {
                    Err(ModeEnd::Travel)
                } else {
                    let target = Pose {
                        r: c.start.r,
                        p: c.start.p + c.axis * c.travel,
                    };
                    let mut q = [0.0; MAX_JOINTS];
                    let (pe, re) = track(a, &target, &out.q, &mut q);
                    if pe > LOST_TOLERANCE || re > LOST_TOLERANCE {
                        Err(ModeEnd::Singularity)
                    } else if speed_ratio(a, &out.q, &q, dt) > 1.0 {
                        // At most 5 cm/s along z: only a singularity makes a joint this fast.
                        Err(ModeEnd::Singularity)
                    } else {
                        look_ahead(a, &out.q[..n], &q, dt).map(|()| q)
                    }
                }
            }
        };
        match result {
            Ok(q) => {
                for ((now, v), next) in out.q.iter_mut().zip(&mut out.dq).zip(&q).take(n) {
                    *v = (next - *now) / dt;
                    *now = *next;
                }
                Ok(())
            }
            Err(e) => {
                out.dq[..n].fill(0.0);
                Err(e)
            }
        }
    }
}

/// The force and moment ceilings.
fn ceilings(
    force: &Vector3<f64>,
    moment: &Vector3<f64>,
    max_force: f64,
    max_torque: f64,
) -> Result<(), ModeEnd> {
    if force.norm() > max_force {
        return Err(ModeEnd::ForceLimit {
            force_mn: mn(force.norm()),
            limit_mn: mn(max_force),
        });
    }
    if moment.norm() > max_torque {
        return Err(ModeEnd::TorqueLimit {
            torque_mnm: mn(moment.norm()),
            limit_mnm: mn(max_torque),
        });
    }
    Ok(())
}

/// `pose` moved by the twist (`v`, `w`) for `dt`.
fn advance(pose: &Pose, v: &Vector3<f64>, w: &Vector3<f64>, dt: f64) -> Pose {
    let turn: Matrix3<f64> = *Rotation3::new(w * dt).matrix();
    Pose {
        r: turn * pose.r,
        p: pose.p + v * dt,
    }
}

/// The largest share of its speed limit a joint uses going from `from` to `to` in `dt`.
fn speed_ratio(a: &Assembly, from: &[f64; MAX_JOINTS], to: &[f64; MAX_JOINTS], dt: f64) -> f64 {
    a.joints()
        .iter()
        .enumerate()
        .map(|(j, joint)| (to[j] - from[j]).abs() / (joint.max_speed * dt))
        .fold(0.0, f64::max)
}

/// Looks [`LOOKAHEAD_S`] ahead along the step from `from` to `to`: a joint
/// limit or a singularity approached there ends the mode now.
fn look_ahead(a: &Assembly, from: &[f64], to: &[f64; MAX_JOINTS], dt: f64) -> Result<(), ModeEnd> {
    let n = a.dof();
    let joints = a.joints();
    let steps = 1.0 + LOOKAHEAD_S / dt;
    let mut ahead = [0.0; MAX_JOINTS];
    let mut moved = false;
    for j in 0..n {
        ahead[j] = from[j] + (to[j] - from[j]) * steps;
        moved |= to[j] != from[j];
        if ahead[j] > joints[j].upper || ahead[j] < joints[j].lower {
            return Err(ModeEnd::Limit(j as u8));
        }
    }
    if !moved {
        return Ok(());
    }
    let mut jac = StackJacobian::zeros();
    let now = Pose::at(a, &to[..n]);
    jacobian_into(a, &to[..n], &now, &mut jac);
    let sigma = smallest_singular_value(&jac, n);
    let far = Pose::at(a, &ahead[..n]);
    jacobian_into(a, &ahead[..n], &far, &mut jac);
    let s_ahead = smallest_singular_value(&jac, n);
    if s_ahead < JOG_SINGULAR_SIGMA && s_ahead < sigma {
        return Err(ModeEnd::Singularity);
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    const DT: f64 = 0.002;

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

    fn req(mode: ControlMode, params: Value) -> SetMode {
        SetMode { mode, params }
    }

    /// A pose with the tool pointing down, away from limits and singularities.
    const DOWN: [f64; 6] = [0.0, -0.305_67, 0.632_32, 0.0, 2.814_95, 0.0];

    #[test]
    fn parameters_are_checked_by_name_and_range_with_defaults_filled_in() {
        let hg = parse(&req(ControlMode::HandGuide, Value::Null)).unwrap();
        let ModeRequest::HandGuide(h) = hg else {
            panic!()
        };
        assert_eq!(h.virtual_mass_kg, 10.0);
        assert_eq!(h.damping_ns_per_m, 100.0);
        assert_eq!(h.max_speed_m_s, 0.25);
        assert_eq!(hg.params_json()["max_force_n"], 150.0);
        let e = parse(&req(ControlMode::HandGuide, json!({"mass": 3}))).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
        assert!(
            e.message.contains("\"mass\"") && e.message.contains("virtual_mass_kg"),
            "{}",
            e.message
        );
        let e = parse(&req(ControlMode::HandGuide, json!({"max_speed_m_s": 0.3}))).unwrap_err();
        assert!(
            e.message.contains("max_speed_m_s") && e.message.contains("0.25"),
            "{}",
            e.message
        );
        let e = parse(&req(
            ControlMode::HandGuide,
            json!({"virtual_mass_kg": "10"}),
        ))
        .unwrap_err();
        assert!(e.message.contains("must be a number"), "{}", e.message);
        assert!(parse(&req(ControlMode::HandGuide, json!([1, 2]))).is_err());
        let ModeRequest::Force(f) =
            parse(&req(ControlMode::Force, json!({"setpoint_n": 30}))).unwrap()
        else {
            panic!()
        };
        assert_eq!(f.setpoint_n, 30.0);
        assert_eq!(f.max_force_n, 80.0);
        assert_eq!(f.max_speed_m_s, 0.02);
        let e = parse(&req(ControlMode::Force, json!({"setpoint_n": 0}))).unwrap_err();
        assert!(e.message.contains("setpoint_n"), "{}", e.message);
        let e = parse(&req(
            ControlMode::Force,
            json!({"setpoint_n": 20, "max_force_n": 25}),
        ))
        .unwrap_err();
        assert!(e.message.contains("max_force_n"), "{}", e.message);
        assert_eq!(
            parse(&req(ControlMode::Position, json!({}))).unwrap(),
            ModeRequest::Position
        );
        assert!(parse(&req(ControlMode::Position, json!({"x": 1}))).is_err());
    }

    #[test]
    fn the_wrench_estimate_inverts_the_jacobian_transpose() {
        let a = arm();
        let q = DOWN;
        let now = Pose::at(&a, &q);
        let mut jac = StackJacobian::zeros();
        jacobian_into(&a, &q, &now, &mut jac);
        let w = Vector6::new(12.0, -5.0, 20.0, 0.5, -0.3, 0.2);
        let t = jac.transpose() * w;
        let mut tau = [0.0; MAX_JOINTS];
        for j in 0..6 {
            tau[j] = t[j];
        }
        let back = wrench_from(&jac, &tau, 6);
        assert!((back - w).norm() < 0.05, "{back} vs {w}");
    }

    /// The Cartesian force at the flange expressed as the external joint torques the observer would report.
    fn tau_of(a: &Assembly, q: &[f64], w: Vector6<f64>) -> [f64; MAX_JOINTS] {
        let now = Pose::at(a, &q[..6]);
        let mut jac = StackJacobian::zeros();
        jacobian_into(a, &q[..6], &now, &mut jac);
        let t = jac.transpose() * w;
        let mut tau = [0.0; MAX_JOINTS];
        for j in 0..6 {
            tau[j] = t[j];
        }
        tau
    }

    #[test]
    fn hand_guiding_moves_along_the_push_and_comes_to_rest_after_it() {
        let a = arm();
        let mut m = Modes::new();
        let mut out = at(&DOWN);
        let req = parse(&req(ControlMode::HandGuide, Value::Null)).unwrap();
        m.begin(&a, &req, &out);
        let p0 = Pose::at(&a, &DOWN).p;
        for k in 0..1500 {
            let push = if k < 500 { 20.0 } else { 0.0 };
            let tau = tau_of(&a, &out.q, Vector6::new(0.0, push, 0.0, 0.0, 0.0, 0.0));
            m.estimate(&a, &out.q, &tau, true, DT);
            if let Err(e) = m.step(&a, DT, &mut out) {
                panic!("cycle {k}: {e:?} at {:?}", out.q);
            }
        }
        let p1 = Pose::at(&a, &out.q[..6]).p;
        let d = p1 - p0;
        // 17 N over the deadband against 100 N·s/m: about 0.17 m/s for 1 s.
        assert!(d.y > 0.12 && d.y < 0.2, "{d}");
        assert!(d.x.abs() < 1e-3 && d.z.abs() < 1e-3, "{d}");
        assert!(out.dq[..6].iter().all(|v| v.abs() < 1e-3), "{:?}", out.dq);
        // One step over the ceiling (a disturbed sample) is no overload;
        // a push that stays over it stops the arm on its third step.
        let over = tau_of(&a, &out.q, Vector6::new(200.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let none = tau_of(&a, &out.q, Vector6::zeros());
        m.estimate(&a, &out.q, &over, true, DT);
        m.step(&a, DT, &mut out).expect("one step over the ceiling");
        m.estimate(&a, &out.q, &none, true, DT);
        m.step(&a, DT, &mut out).expect("back under it");
        for k in 1..=CEILING_STEPS {
            m.estimate(&a, &out.q, &over, true, DT);
            let r = m.step(&a, DT, &mut out);
            if k < CEILING_STEPS {
                r.expect("not yet an overload");
            } else {
                let e = r.unwrap_err();
                assert!(
                    e.is_stop() && matches!(e, ModeEnd::ForceLimit { .. }),
                    "{e:?}"
                );
            }
        }
    }

    #[test]
    fn hand_guiding_stops_before_the_stretched_arm_instead_of_flying() {
        let a = arm();
        let mut m = Modes::new();
        let mut out = at(&DOWN);
        let req = parse(&req(
            ControlMode::HandGuide,
            json!({"max_rot_speed_rad_s": 0}),
        ))
        .unwrap();
        m.begin(&a, &req, &out);
        let mut end = None;
        // Pulled up and out, towards the fully stretched arm.
        for _ in 0..20_000 {
            let tau = tau_of(&a, &out.q, Vector6::new(30.0, 0.0, 30.0, 0.0, 0.0, 0.0));
            m.estimate(&a, &out.q, &tau, true, DT);
            let before = out.q;
            if let Err(e) = m.step(&a, DT, &mut out) {
                end = Some(e);
                assert_eq!(out.q, before);
                break;
            }
            for j in 0..6 {
                assert!((out.q[j] - before[j]).abs() <= a.joints()[j].max_speed * DT + 1e-12);
            }
        }
        assert!(
            matches!(end, Some(ModeEnd::Singularity | ModeEnd::Limit(_))),
            "{end:?}"
        );
    }

    /// Force mode on a spring surface `k` N/m `gap` m below the flange, with
    /// the arm following its setpoints through a 15 Hz triple pole and the
    /// estimate lagging by the observer's 25 ms: the force trace, N, every cycle.
    fn force_run(k: f64, gap: f64, params: Value, cycles: usize) -> Vec<f64> {
        let a = arm();
        let mut m = Modes::new();
        let mut out = at(&DOWN);
        let req = parse(&req(ControlMode::Force, params)).unwrap();
        m.begin(&a, &req, &out);
        let start = Pose::at(&a, &DOWN);
        let axis: Vector3<f64> = start.r.column(2).into_owned();
        let surface = start.p + axis * gap;
        let w = 2.0 * std::f64::consts::PI * 15.0;
        let mut stages = [start.p; 3];
        let mut estimate = 0.0;
        let mut trace = Vec::new();
        for _ in 0..cycles {
            let cmd = Pose::at(&a, &out.q[..6]).p;
            for s in 0..3 {
                let input = if s == 0 { cmd } else { stages[s - 1] };
                stages[s] += (input - stages[s]) * (w * DT).min(1.0);
            }
            let depth = (stages[2] - surface).dot(&axis);
            let f = (k * depth).max(0.0);
            estimate += (f - estimate) * (DT / crate::collision::FILTER_S);
            trace.push(f);
            let tau = tau_of(
                &a,
                &out.q,
                Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) - {
                    let fv = axis * estimate;
                    Vector6::new(fv.x, fv.y, fv.z, 0.0, 0.0, 0.0)
                },
            );
            m.estimate(&a, &out.q, &tau, true, DT);
            m.step(&a, DT, &mut out).unwrap();
        }
        trace
    }

    #[test]
    fn force_mode_settles_on_a_20_kn_per_m_surface_without_oscillating() {
        let trace = force_run(20_000.0, 0.005, json!({"setpoint_n": 20}), 3000);
        let peak = trace.iter().cloned().fold(0.0, f64::max);
        let tail = &trace[2000..];
        let (lo, hi) = tail
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), f| (a.min(*f), b.max(*f)));
        assert!(lo > 19.0 && hi < 21.0, "{lo}..{hi}");
        assert!(peak < 30.0, "overshoot to {peak} N");
    }

    #[test]
    fn force_mode_without_a_surface_ends_after_its_travel() {
        let a = arm();
        let mut m = Modes::new();
        let mut out = at(&DOWN);
        let req = parse(&req(ControlMode::Force, json!({"max_travel_m": 0.01}))).unwrap();
        m.begin(&a, &req, &out);
        let tau = [0.0; MAX_JOINTS];
        let mut end = None;
        for _ in 0..5000 {
            m.estimate(&a, &out.q, &tau, true, DT);
            if let Err(e) = m.step(&a, DT, &mut out) {
                end = Some(e);
                break;
            }
        }
        assert_eq!(end, Some(ModeEnd::Travel));
        let moved = (Pose::at(&a, &out.q[..6]).p - Pose::at(&a, &DOWN).p).norm();
        assert!((moved - 0.01).abs() < 1e-4, "{moved}");
    }
}
