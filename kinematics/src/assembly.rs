//! Assemblies: a chain of catalog modules, read from a file and compiled for fast kinematics.

use std::collections::BTreeSet;
use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::catalog::{toml_error, Catalog};
use crate::error::Error;

/// The most joints an assembly may have: the motion controller's register
/// map and bus schedule hold eight.
pub const MAX_JOINTS: usize = 8;

/// The assemblies shipped with the crate, embedded so binaries work anywhere.
const BUILTIN_ASSEMBLIES: [(&str, &str); 4] = [
    (
        "paper-6dof",
        include_str!("../data/assemblies/paper-6dof.toml"),
    ),
    ("ref-4dof", include_str!("../data/assemblies/ref-4dof.toml")),
    ("ref-5dof", include_str!("../data/assemblies/ref-5dof.toml")),
    ("ref-7dof", include_str!("../data/assemblies/ref-7dof.toml")),
];

/// What a joint module does (KINEMATICS.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JointKind {
    /// Turns about the module's own long axis (angle θ).
    Rotary,
    /// Turns about an axis across the module's long axis (angle β).
    Swing,
    /// Slides along the long axis (stroke w).
    Prismatic,
}

impl JointKind {
    /// True for the two kinds that turn (rotary and swing).
    pub fn is_revolute(self) -> bool {
        !matches!(self, JointKind::Prismatic)
    }
}

/// One active joint of an assembly with its catalog figures, in SI units
/// (rad, rad/s, N·m, kg; m and m/s for a prismatic joint).
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Name from the assembly file (`j1`, …).
    pub name: String,
    /// Rotary, swing or prismatic.
    pub kind: JointKind,
    /// Catalog size, e.g. `J110`.
    pub size: String,
    /// Lower position limit.
    pub lower: f64,
    /// Upper position limit.
    pub upper: f64,
    /// Speed limit.
    pub max_speed: f64,
    /// Continuous torque.
    pub rated_torque: f64,
    /// Short-time torque.
    pub peak_torque: f64,
    /// Total reduction (harmonic × spur).
    pub gear_ratio: f64,
    /// Torque the power-off brake holds.
    pub brake_holding_torque: f64,
    /// Module mass.
    pub mass: f64,
    /// Output encoder resolution, bits per turn.
    pub encoder_bits: u32,
    /// Standard deviation of the torque sensor.
    pub torque_noise: f64,
    /// Rotor inertia reflected to the output, kg·m² (kg for prismatic).
    pub armature: f64,
    /// True when the joint angle counts against the paper's θ or β.
    pub reversed: bool,
}

/// What clients need to know about one joint (sent in the HMI's welcome).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointDescription {
    /// Joint name.
    pub name: String,
    /// Rotary, swing or prismatic.
    pub kind: JointKind,
    /// Catalog size.
    pub size: String,
    /// Lower limit, rad (m for prismatic).
    pub lower: f64,
    /// Upper limit, rad (m for prismatic).
    pub upper: f64,
    /// Speed limit, rad/s (m/s for prismatic).
    pub max_speed: f64,
    /// Continuous torque, N·m.
    pub rated_torque: f64,
    /// Short-time torque, N·m.
    pub peak_torque: f64,
}

/// The serialisable summary of an assembly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AssemblyDescription {
    /// Assembly name.
    pub name: String,
    /// Number of joints.
    pub dof: usize,
    /// One entry per joint in chain order.
    pub joints: Vec<JointDescription>,
}

/// A load carried at the flange.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Payload {
    /// Mass, kg.
    pub mass: f64,
    /// Centre of mass in the flange frame, m.
    pub com: Vector3<f64>,
}

impl Payload {
    /// A point mass at the flange origin.
    pub fn at_flange(mass: f64) -> Payload {
        Payload {
            mass,
            com: Vector3::zeros(),
        }
    }
}

/// One module of the chain as the file gives it, in SI units.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Module {
    /// The joint this module drives, if it is a joint module.
    pub(crate) joint: Option<usize>,
    /// The link type, if it is a link module.
    pub(crate) link: Option<String>,
    /// Fixed θ, rad (link modules).
    pub(crate) theta: f64,
    /// Fixed β, rad (link modules).
    pub(crate) beta: f64,
    /// Connection length after the turn, m.
    pub(crate) h: f64,
    /// Connection length before the turn, m.
    pub(crate) l: f64,
}

/// A joint as the fast kinematics sees it: a fixed transform from the
/// previous body's frame, then a turn about (or slide along) local z.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ChainJoint {
    pub(crate) pre_r: Matrix3<f64>,
    pub(crate) pre_t: Vector3<f64>,
    pub(crate) prismatic: bool,
    /// When `pre_r` only permutes and flips axes (connectors at multiples
    /// of 90°, the usual case): column j of `pre_r` is `sign · e_index`.
    pub(crate) perm: Option<[(usize, f64); 3]>,
    /// When `pre_t` lies along z (a plain connection length), its length.
    pub(crate) along_z: Option<f64>,
    /// `perm` as the order in which the new columns take the old ones,
    /// and their signs: what the frame-as-columns steps below use.
    pub(crate) order: Option<(Order, [f64; 3])>,
}

/// A frame's rotation held as its three columns, so that the fast chain
/// steps keep them in registers (a `Matrix3` indexed by a column number
/// known only at run time lives in memory, and every step waits on a
/// store and a reload).
pub(crate) type Cols = [Vector3<f64>; 3];

/// Which old columns a signed permutation's new columns are, in order:
/// `Zxy` means the new x, y, z columns are the old z, x, y. A `match` on
/// it moves registers instead of indexing memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Order {
    Xyz,
    Xzy,
    Yxz,
    Yzx,
    Zxy,
    Zyx,
}

impl Order {
    fn of(idx: [usize; 3]) -> Option<Order> {
        Some(match idx {
            [0, 1, 2] => Order::Xyz,
            [0, 2, 1] => Order::Xzy,
            [1, 0, 2] => Order::Yxz,
            [1, 2, 0] => Order::Yzx,
            [2, 0, 1] => Order::Zxy,
            [2, 1, 0] => Order::Zyx,
            _ => return None,
        })
    }

    /// The old columns in the new order (signs not applied).
    #[inline(always)]
    pub(crate) fn pick(self, c: &Cols) -> Cols {
        let [x, y, z] = *c;
        match self {
            Order::Xyz => [x, y, z],
            Order::Xzy => [x, z, y],
            Order::Yxz => [y, x, z],
            Order::Yzx => [y, z, x],
            Order::Zxy => [z, x, y],
            Order::Zyx => [z, y, x],
        }
    }
}

impl ChainJoint {
    pub(crate) fn new(pre_r: Matrix3<f64>, pre_t: Vector3<f64>, prismatic: bool) -> ChainJoint {
        let mut perm = [(0, 0.0); 3];
        let mut exact = true;
        for (j, slot) in perm.iter_mut().enumerate() {
            let col = pre_r.column(j);
            let (i, v) = col.iamax_full();
            let v = col[(i, v)];
            if (v.abs() - 1.0).abs() > 1e-12 || col.iter().filter(|x| x.abs() > 1e-12).count() != 1
            {
                exact = false;
            }
            *slot = (i, v.signum());
        }
        // Snap the matrix to its exact signed permutation, so both paths agree.
        let pre_r = if exact {
            Matrix3::from_fn(|r, c| if perm[c].0 == r { perm[c].1 } else { 0.0 })
        } else {
            pre_r
        };
        let pre_t = pre_t.map(|x| if x.abs() < 1e-15 { 0.0 } else { x });
        let order = Order::of(perm.map(|(i, _)| i))
            .filter(|_| exact)
            .map(|o| (o, perm.map(|(_, sign)| sign)));
        ChainJoint {
            pre_r,
            pre_t,
            prismatic,
            perm: exact.then_some(perm),
            along_z: (pre_t.x == 0.0 && pre_t.y == 0.0).then_some(pre_t.z),
            order,
        }
    }

    /// `p ← p + r·pre_t` on a frame held as columns.
    #[inline(always)]
    pub(crate) fn offset_cols(&self, r: &Cols, p: &mut Vector3<f64>) {
        match self.along_z {
            Some(0.0) => {}
            Some(h) => *p += r[2] * h,
            None => *p += r[0] * self.pre_t.x + r[1] * self.pre_t.y + r[2] * self.pre_t.z,
        }
    }

    /// `r·pre_r` on a frame held as columns: the new columns, and the
    /// signs still to apply to them (all 1 for a general `pre_r`, whose
    /// product is taken here).
    #[inline(always)]
    fn pre_cols(&self, r: &Cols) -> (Cols, [f64; 3]) {
        match self.order {
            Some((order, signs)) => (order.pick(r), signs),
            None => {
                let m = &self.pre_r;
                let col = |j: usize| r[0] * m[(0, j)] + r[1] * m[(1, j)] + r[2] * m[(2, j)];
                ([col(0), col(1), col(2)], [1.0; 3])
            }
        }
    }

    /// The whole joint on a frame held as columns: its fixed transform,
    /// then its motion (`q` for a prismatic joint, `sin q` and `cos q`
    /// for a turning one). The permutation's signs go into the turn's
    /// coefficients, which do not wait on the frame, so a turning joint
    /// costs the frame one multiply and one add.
    #[inline(always)]
    pub(crate) fn step_cols(&self, r: &mut Cols, p: &mut Vector3<f64>, q: f64, s: f64, c: f64) {
        self.offset_cols(r, p);
        let ([x, y, z], [sx, sy, sz]) = self.pre_cols(r);
        if self.prismatic {
            *r = [x * sx, y * sy, z * sz];
            *p += r[2] * q;
        } else {
            // [x', y'] = [x, y]·Rz(q), with x, y the signed picks.
            r[0] = x * (c * sx) + y * (s * sy);
            r[1] = y * (c * sy) - x * (s * sx);
            r[2] = z * sz;
        }
    }

    /// The fixed transform alone (the tool): `p ← p + r·pre_t`, `r ← r·pre_r`.
    #[inline(always)]
    pub(crate) fn fixed_cols(&self, r: &mut Cols, p: &mut Vector3<f64>) {
        self.offset_cols(r, p);
        let ([x, y, z], [sx, sy, sz]) = self.pre_cols(r);
        *r = [x * sx, y * sy, z * sz];
    }

    /// `r ← r·pre_r`.
    #[inline(always)]
    pub(crate) fn apply_pre(&self, r: &mut Matrix3<f64>) {
        match self.perm {
            Some(perm) => {
                let old = *r;
                for (j, (i, sign)) in perm.iter().enumerate() {
                    for k in 0..3 {
                        r[(k, j)] = old[(k, *i)] * sign;
                    }
                }
            }
            None => *r *= self.pre_r,
        }
    }
}

/// The rigid body carried by one joint, in that joint's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Body {
    pub(crate) mass: f64,
    pub(crate) com: Vector3<f64>,
    /// Inertia about the centre of mass.
    pub(crate) inertia: Matrix3<f64>,
}

impl Body {
    pub(crate) const EMPTY: Body = Body {
        mass: 0.0,
        com: Vector3::new(0.0, 0.0, 0.0),
        inertia: Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    };

    /// Adds a part of mass `m` centred at `c` with inertia `i` about `c`.
    pub(crate) fn add(&mut self, m: f64, c: Vector3<f64>, i: Matrix3<f64>) {
        if m <= 0.0 {
            return;
        }
        let total = self.mass + m;
        let com = (self.com * self.mass + c * m) / total;
        let shift = |mass: f64, d: Vector3<f64>| {
            (Matrix3::identity() * d.dot(&d) - d * d.transpose()) * mass
        };
        self.inertia = self.inertia + shift(self.mass, self.com - com) + i + shift(m, c - com);
        self.mass = total;
        self.com = com;
    }
}

/// An assembly of modules: its joints, compiled chain and mass model.
#[derive(Debug, Clone)]
pub struct Assembly {
    name: String,
    joints: Vec<Joint>,
    pub(crate) modules: Vec<Module>,
    pub(crate) chain: Vec<ChainJoint>,
    /// Flange frame in the last joint's frame.
    pub(crate) tool_r: Matrix3<f64>,
    pub(crate) tool_t: Vector3<f64>,
    /// The same as a fixed step (`tool_r` snapped like a joint's `pre_r`).
    pub(crate) tool: ChainJoint,
    /// One body per joint (the parts that move with it).
    pub(crate) bodies: Vec<Body>,
    payload: Payload,
    /// The configuration-plane decomposition, when the chain has one.
    pub(crate) planes: Option<crate::planes::Decomposition>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AssemblyFile {
    name: String,
    #[serde(default = "default_payload")]
    payload_kg: f64,
    module: Vec<ModuleFile>,
}

fn default_payload() -> f64 {
    1.0
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModuleFile {
    joint: Option<String>,
    link: Option<String>,
    name: Option<String>,
    size: Option<String>,
    #[serde(default)]
    reversed: bool,
    lower: Option<f64>,
    upper: Option<f64>,
    #[serde(default)]
    theta_deg: f64,
    #[serde(default)]
    beta_deg: f64,
    #[serde(default)]
    h_mm: f64,
    #[serde(default)]
    l_mm: f64,
}

fn rot_x(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::x_axis(), a).matrix()
}
fn rot_y(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::y_axis(), a).matrix()
}
fn rot_z(a: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::z_axis(), a).matrix()
}

/// The paper's unified module transform (eq. 1), chain along local y.
pub(crate) fn unified_transform(theta: f64, beta: f64, h: f64, l: f64, w: f64) -> Matrix4<f64> {
    let (st, ct) = theta.sin_cos();
    let (sb, cb) = beta.sin_cos();
    Matrix4::new(
        ct,
        -st * sb,
        -st * cb,
        -h * st * sb,
        0.0,
        cb,
        -sb,
        h * cb + l + w,
        st,
        ct * sb,
        ct * cb,
        h * ct * sb,
        0.0,
        0.0,
        0.0,
        1.0,
    )
}

/// Outer radius of the connection tubes, m.
const TUBE_RADIUS: f64 = 0.03;

/// A thin-walled tube of mass `m` and length `len` along z.
fn rod_inertia(m: f64, len: f64) -> Matrix3<f64> {
    let r2 = TUBE_RADIUS * TUBE_RADIUS;
    let t = m * (6.0 * r2 + len * len) / 12.0;
    Matrix3::from_diagonal(&Vector3::new(t, t, m * r2))
}

/// A solid cylinder along z.
fn cylinder_inertia(m: f64, radius: f64, len: f64) -> Matrix3<f64> {
    let t = m * (3.0 * radius * radius + len * len) / 12.0;
    Matrix3::from_diagonal(&Vector3::new(t, t, m * radius * radius / 2.0))
}

impl Assembly {
    /// One of the assemblies shipped with the crate: `paper-6dof`,
    /// `ref-4dof`, `ref-5dof`, `ref-7dof`.
    pub fn builtin(name: &str) -> Result<Assembly, Error> {
        let text = BUILTIN_ASSEMBLIES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, t)| *t)
            .ok_or_else(|| Error::Invalid {
                file: format!("builtin:{name}"),
                place: "name".into(),
                what: format!(
                    "no builtin assembly {name:?}; use one of {} or give a path to an assembly file",
                    Self::builtin_names().join(", ")
                ),
            })?;
        Assembly::from_toml_str(text, &format!("builtin:{name}"), &Catalog::builtin())
    }

    /// Names of the builtin assemblies.
    pub fn builtin_names() -> Vec<&'static str> {
        BUILTIN_ASSEMBLIES.iter().map(|(n, _)| *n).collect()
    }

    /// A builtin assembly by name, else the assembly file at that path
    /// (built from the builtin catalog).
    pub fn load(name_or_path: &str) -> Result<Assembly, Error> {
        if BUILTIN_ASSEMBLIES.iter().any(|(n, _)| *n == name_or_path) {
            return Assembly::builtin(name_or_path);
        }
        let text = std::fs::read_to_string(name_or_path).map_err(|e| Error::Read {
            file: name_or_path.to_string(),
            what: format!(
                "{e}; give a builtin name ({}) or the path to an assembly file",
                Self::builtin_names().join(", ")
            ),
        })?;
        Assembly::from_toml_str(&text, name_or_path, &Catalog::builtin())
    }

    /// Parses an assembly file against a catalog; `file` names it in errors.
    pub fn from_toml_str(text: &str, file: &str, catalog: &Catalog) -> Result<Assembly, Error> {
        let raw: AssemblyFile = toml::from_str(text).map_err(|e| toml_error(file, text, &e))?;
        let invalid = |place: String, what: String| Error::Invalid {
            file: file.to_string(),
            place,
            what,
        };
        if !(raw.payload_kg.is_finite() && raw.payload_kg >= 0.0) {
            return Err(invalid(
                "payload_kg".into(),
                "payload must be a finite mass in kg, zero or more".into(),
            ));
        }
        let mut joints = Vec::new();
        let mut modules = Vec::new();
        let mut names = BTreeSet::new();
        for (k, m) in raw.module.iter().enumerate() {
            let place = format!("module {}", k + 1);
            for (field, v) in [
                ("theta_deg", m.theta_deg),
                ("beta_deg", m.beta_deg),
                ("h_mm", m.h_mm),
                ("l_mm", m.l_mm),
            ] {
                if !v.is_finite() {
                    return Err(invalid(place, format!("{field} must be a finite number")));
                }
            }
            if m.h_mm < 0.0 || m.l_mm < 0.0 {
                return Err(invalid(
                    place,
                    "connection lengths h_mm and l_mm cannot be negative; flip the module with a connector instead".into(),
                ));
            }
            let module = match (&m.joint, &m.link) {
                (Some(_), Some(_)) | (None, None) => {
                    return Err(invalid(
                        place,
                        "a module is either `joint = \"rotary\"|\"swing\"|\"prismatic\"` or `link = \"...\"`; give exactly one".into(),
                    ))
                }
                (Some(kind), None) => {
                    let kind = match kind.as_str() {
                        "rotary" => JointKind::Rotary,
                        "swing" => JointKind::Swing,
                        "prismatic" => JointKind::Prismatic,
                        other => {
                            return Err(invalid(
                                place,
                                format!("unknown joint module {other:?}; use rotary, swing or prismatic"),
                            ))
                        }
                    };
                    if m.theta_deg != 0.0 || m.beta_deg != 0.0 {
                        return Err(invalid(
                            place,
                            "a joint module takes no fixed theta_deg or beta_deg; put a link module before it".into(),
                        ));
                    }
                    let name = m.name.clone().unwrap_or_else(|| format!("j{}", joints.len() + 1));
                    if !names.insert(name.clone()) {
                        return Err(invalid(place, format!("joint name {name:?} is used twice; give each joint its own name")));
                    }
                    let size_name = m.size.clone().ok_or_else(|| {
                        invalid(place.clone(), format!("joint {name:?} has no size; add size = \"J110\", \"J90\" or \"J70\""))
                    })?;
                    let size = catalog.joints.get(&size_name).ok_or_else(|| {
                        invalid(
                            place.clone(),
                            format!(
                                "unknown joint size {size_name:?}; use one of {}",
                                catalog.joints.keys().cloned().collect::<Vec<_>>().join(", ")
                            ),
                        )
                    })?;
                    let (lower, upper) = match (m.lower, m.upper) {
                        (Some(lo), Some(up)) => (lo, up),
                        _ => {
                            return Err(invalid(
                                place,
                                format!("joint {name:?} needs both lower and upper limits (degrees, or mm for prismatic)"),
                            ))
                        }
                    };
                    if !(lower.is_finite() && upper.is_finite() && lower < upper) {
                        return Err(invalid(place, format!("joint {name:?} limits must be finite with lower < upper")));
                    }
                    let (lower, upper, max_speed) = if kind.is_revolute() {
                        if lower < -360.0 || upper > 360.0 {
                            return Err(invalid(place, format!("joint {name:?} limits reach past ±360°; a joint turns at most one turn each way")));
                        }
                        (lower.to_radians(), upper.to_radians(), size.max_speed)
                    } else {
                        // A prismatic module's speed limit is its drive's
                        // output speed over one turn of a 10 mm lead screw.
                        (lower / 1000.0, upper / 1000.0, size.max_speed / (2.0 * PI) * 0.01)
                    };
                    joints.push(Joint {
                        name,
                        kind,
                        size: size_name,
                        lower,
                        upper,
                        max_speed,
                        rated_torque: size.rated_torque,
                        peak_torque: size.peak_torque,
                        gear_ratio: size.gear_ratio,
                        brake_holding_torque: size.brake_holding_torque,
                        mass: size.mass,
                        encoder_bits: size.encoder_bits,
                        torque_noise: size.torque_noise,
                        armature: size.armature,
                        reversed: m.reversed,
                    });
                    Module {
                        joint: Some(joints.len() - 1),
                        link: None,
                        theta: 0.0,
                        beta: 0.0,
                        h: m.h_mm / 1000.0,
                        l: m.l_mm / 1000.0,
                    }
                }
                (None, Some(link)) => {
                    if !catalog.links.contains_key(link) {
                        return Err(invalid(
                            place,
                            format!(
                                "unknown link module {link:?}; use one of {}",
                                catalog.links.keys().cloned().collect::<Vec<_>>().join(", ")
                            ),
                        ));
                    }
                    if m.name.is_some() || m.size.is_some() || m.lower.is_some() || m.upper.is_some() || m.reversed {
                        return Err(invalid(
                            place,
                            "a link module takes only theta_deg, beta_deg, h_mm and l_mm; name, size, limits and reversed belong to joints".into(),
                        ));
                    }
                    Module {
                        joint: None,
                        link: Some(link.clone()),
                        theta: m.theta_deg.to_radians(),
                        beta: m.beta_deg.to_radians(),
                        h: m.h_mm / 1000.0,
                        l: m.l_mm / 1000.0,
                    }
                }
            };
            modules.push(module);
        }
        if joints.is_empty() {
            return Err(invalid(
                "module".into(),
                "the chain has no joint module; add at least one [[module]] with joint = ..."
                    .into(),
            ));
        }
        if joints.len() > MAX_JOINTS {
            return Err(invalid(
                "module".into(),
                format!("the chain has {} joints but the bus carries at most {MAX_JOINTS}; remove joints", joints.len()),
            ));
        }
        let mut asm = Assembly {
            name: raw.name,
            joints,
            modules,
            chain: Vec::new(),
            tool_r: Matrix3::identity(),
            tool_t: Vector3::zeros(),
            tool: ChainJoint::new(Matrix3::identity(), Vector3::zeros(), false),
            bodies: Vec::new(),
            payload: Payload::at_flange(raw.payload_kg),
            planes: None,
        };
        asm.compile(catalog);
        asm.check_axes()
            .map_err(|what| invalid("module".into(), what))?;
        asm.planes = crate::planes::Decomposition::find(&asm);
        Ok(asm)
    }

    /// Walks the modules once and stores each joint's fixed transform and
    /// each body's mass, so that kinematics is a short loop of products.
    fn compile(&mut self, catalog: &Catalog) {
        // The walk runs in frames whose z is the module's long axis (the
        // paper's local y turned onto z by the base transform Rx(90°)), so
        // the modules read Tz(l + w)·Rz(−θ)·Rx(β)·Tz(h).
        let mut acc_r = Matrix3::identity();
        let mut acc_t = Vector3::zeros();
        let mut body = Body::EMPTY;
        let mut chain = Vec::new();
        let mut bodies = Vec::new();
        let tube = catalog.tube_kg_per_m;
        // A straight tube of length `len` along the current z.
        let add_tube = |body: &mut Body, r: &Matrix3<f64>, t: &Vector3<f64>, len: f64| {
            if len > 0.0 {
                let m = tube * len;
                let c = t + r * Vector3::new(0.0, 0.0, len / 2.0);
                body.add(m, c, r * rod_inertia(m, len) * r.transpose());
            }
        };
        for module in &self.modules {
            add_tube(&mut body, &acc_r, &acc_t, module.l);
            acc_t += acc_r * Vector3::new(0.0, 0.0, module.l);
            match module.joint {
                None => {
                    let link = module.link.as_deref().unwrap_or("tube");
                    let m = catalog.links.get(link).copied().unwrap_or(0.0);
                    body.add(m, acc_t, Matrix3::zeros());
                    acc_r = acc_r * rot_z(-module.theta) * rot_x(module.beta);
                }
                Some(j) => {
                    let joint = &self.joints[j];
                    let size = &catalog.joints[&joint.size];
                    // The housing sits on the body before the joint.
                    let radius = size.diameter / 2.0;
                    let inertia = acc_r
                        * cylinder_inertia(size.mass, radius, size.length)
                        * acc_r.transpose();
                    body.add(size.mass, acc_t, inertia);
                    // Align the joint's motion with local +z.
                    let mut align = match joint.kind {
                        JointKind::Swing => rot_y(FRAC_PI_2),
                        JointKind::Rotary | JointKind::Prismatic => Matrix3::identity(),
                    };
                    // The paper's rotary module turns by −θ about its axis.
                    let flip = match joint.kind {
                        JointKind::Rotary => !joint.reversed,
                        _ => joint.reversed,
                    };
                    if flip {
                        align *= rot_x(PI);
                    }
                    chain.push(ChainJoint::new(
                        acc_r * align,
                        acc_t,
                        joint.kind == JointKind::Prismatic,
                    ));
                    // Whatever sits before the first joint is the base's.
                    if j > 0 {
                        bodies.push(body);
                    }
                    body = Body::EMPTY;
                    acc_r = align.transpose();
                    acc_t = Vector3::zeros();
                }
            }
            add_tube(&mut body, &acc_r, &acc_t, module.h);
            acc_t += acc_r * Vector3::new(0.0, 0.0, module.h);
        }
        bodies.push(body);
        self.chain = chain;
        self.bodies = bodies;
        // The flange's fixed transform, snapped to a signed permutation
        // where it is one (cos 90° is 6e-17 in floating point, not 0), as
        // the joints' are; every user of `tool_r` sees the snapped one.
        self.tool = ChainJoint::new(acc_r, acc_t, false);
        self.tool_r = self.tool.pre_r;
        self.tool_t = self.tool.pre_t;
    }

    /// Refuses chains where two neighbouring joints turn about one line:
    /// one of them would add nothing and the arm could not be solved.
    fn check_axes(&self) -> Result<(), String> {
        let q = vec![0.0; self.dof()];
        let frames = self.joint_frames(&q);
        for i in 1..frames.len() {
            let (a, b) = (&frames[i - 1], &frames[i]);
            if !(self.joints[i - 1].kind.is_revolute() && self.joints[i].kind.is_revolute()) {
                continue;
            }
            let za = a.0.column(2).into_owned();
            let zb = b.0.column(2).into_owned();
            let d = b.1 - a.1;
            if za.cross(&zb).norm() < 1e-9 && za.cross(&d).norm() < 1e-9 {
                return Err(format!(
                    "joints {:?} and {:?} turn about the same line, so one adds nothing; put a swing module or a perpendicular connector between them",
                    self.joints[i - 1].name, self.joints[i].name
                ));
            }
        }
        Ok(())
    }

    /// The assembly's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// The joints in chain order.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// The payload the assembly file declares (1 kg at the flange by default).
    pub fn payload(&self) -> Payload {
        self.payload
    }

    /// True when every joint of `q` is inside its limits (with `tol`).
    pub fn within_limits(&self, q: &[f64], tol: f64) -> bool {
        self.joints
            .iter()
            .zip(q)
            .all(|(j, &v)| v >= j.lower - tol && v <= j.upper + tol)
    }

    /// The summary clients get.
    pub fn description(&self) -> AssemblyDescription {
        AssemblyDescription {
            name: self.name.clone(),
            dof: self.dof(),
            joints: self
                .joints
                .iter()
                .map(|j| JointDescription {
                    name: j.name.clone(),
                    kind: j.kind,
                    size: j.size.clone(),
                    lower: j.lower,
                    upper: j.upper,
                    max_speed: j.max_speed,
                    rated_torque: j.rated_torque,
                    peak_torque: j.peak_torque,
                })
                .collect(),
        }
    }

    /// Flange pose and orientation matrix in the world frame, without
    /// allocating. `q` must have `dof()` entries.
    #[inline]
    pub fn fk_parts(&self, q: &[f64]) -> (Matrix3<f64>, Vector3<f64>) {
        assert_eq!(q.len(), self.chain.len(), "fk needs one value per joint");
        // The sines and cosines first: independent of each other, so the
        // processor overlaps them instead of waiting on the chain product.
        let mut sc = [(0.0, 1.0); MAX_JOINTS];
        for (slot, &qi) in sc.iter_mut().zip(q) {
            *slot = crate::trig::sin_cos(qi);
        }
        // The frame as three columns, kept in registers (see `Cols`).
        let mut r: Cols = [Vector3::x(), Vector3::y(), Vector3::z()];
        let mut p = Vector3::zeros();
        for ((link, &qi), &(s, c)) in self.chain.iter().zip(q).zip(&sc) {
            link.step_cols(&mut r, &mut p, qi, s, c);
        }
        self.tool.fixed_cols(&mut r, &mut p);
        (Matrix3::from_columns(&r), p)
    }

    /// Flange pose in the world frame (z up), metres and radians.
    pub fn fk(&self, q: &[f64]) -> Isometry3<f64> {
        let (r, p) = self.fk_parts(q);
        Isometry3::from_parts(Translation3::from(p), quaternion_from_matrix(&r))
    }

    /// Each joint's frame (after its motion) in the world: rotation, origin.
    /// The joint's axis is the rotation's z column.
    pub fn joint_frames(&self, q: &[f64]) -> Vec<(Matrix3<f64>, Vector3<f64>)> {
        let mut out = Vec::with_capacity(self.dof());
        let mut r = Matrix3::identity();
        let mut p = Vector3::zeros();
        for (link, &qi) in self.chain.iter().zip(q) {
            p += r * link.pre_t;
            link.apply_pre(&mut r);
            if link.prismatic {
                p += r.column(2) * qi;
            } else {
                turn_z(&mut r, qi);
            }
            out.push((r, p));
        }
        out
    }

    /// Forward kinematics the paper's way: the product of every module's
    /// unified transform (eq. 1, eq. 2) between the base transform and its
    /// inverse. Slower than [`Assembly::fk`]; kept as the reference the
    /// compiled chain is tested against.
    pub fn fk_unified(&self, q: &[f64]) -> Matrix4<f64> {
        let base = Rotation3::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2).to_homogeneous();
        let mut t = base;
        for module in &self.modules {
            let (mut theta, mut beta, mut w) = (module.theta, module.beta, 0.0);
            if let Some(j) = module.joint {
                let joint = &self.joints[j];
                let v = if joint.reversed { -q[j] } else { q[j] };
                match joint.kind {
                    JointKind::Rotary => theta = v,
                    JointKind::Swing => beta = v,
                    JointKind::Prismatic => w = v,
                }
            }
            t *= unified_transform(theta, beta, module.h, module.l, w);
        }
        t * base.transpose()
    }
}

/// The unit quaternion of a rotation matrix (Shepperd's method) without
/// branches: the matrix gives `K = 4·q·qᵀ` directly (its diagonal from the
/// trace and the diagonal, the rest from the off-diagonal sums and
/// differences), and `q` is the row of the chosen diagonal entry `t = 4·qᵢ²`
/// divided by `2·√t`. The row is chosen as the branching form chooses it
/// (the real part while the trace is positive, else the largest axis
/// part), so `qᵢ > 0` and the result is the same; a comparison turned into
/// an index instead of a jump is not mispredicted on random poses. The
/// square root and the division `0.5 / t` do not wait on each other.
#[inline]
pub(crate) fn quaternion_from_matrix(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    let (m00, m11, m22) = (m[(0, 0)], m[(1, 1)], m[(2, 2)]);
    let (a, b, c) = (
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    );
    let (d, e, f) = (
        m[(0, 1)] + m[(1, 0)],
        m[(0, 2)] + m[(2, 0)],
        m[(1, 2)] + m[(2, 1)],
    );
    let tr = m00 + m11 + m22;
    // Rows of K in (w, x, y, z) order.
    let k = [
        [1.0 + tr, a, b, c],
        [a, 1.0 + m00 - m11 - m22, d, e],
        [b, d, 1.0 - m00 + m11 - m22, f],
        [c, e, f, 1.0 - m00 - m11 + m22],
    ];
    // 1 if m00 is the largest diagonal entry, else 2 if m11 beats m22, else 3.
    let x_wins = usize::from(m00 > m11 && m00 > m22);
    let y_wins = usize::from(m11 > m22);
    let axis = 3 - y_wins - x_wins * (2 - y_wins);
    let i = usize::from(tr <= 0.0) * axis;
    let row = k[i];
    let t = row[i];
    // t ≥ 1 whichever row is chosen (the diagonal of K sums to 4 and the
    // chosen entry is more than 1 or the largest).
    let scale = t.sqrt() * (0.5 / t);
    UnitQuaternion::new_unchecked(Quaternion::new(
        row[0] * scale,
        row[1] * scale,
        row[2] * scale,
        row[3] * scale,
    ))
}

/// `r ← r·Rz(q)`, touching only the two columns that change.
#[inline(always)]
pub(crate) fn turn_z(r: &mut Matrix3<f64>, q: f64) {
    let (s, c) = crate::trig::sin_cos(q);
    turn_z_sc(r, s, c);
}

/// `r ← r·Rz(q)` given `sin q` and `cos q`.
#[inline(always)]
pub(crate) fn turn_z_sc(r: &mut Matrix3<f64>, s: f64, c: f64) {
    for k in 0..3 {
        let x = r[(k, 0)];
        let y = r[(k, 1)];
        r[(k, 0)] = c * x + s * y;
        r[(k, 1)] = c * y - s * x;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bad(text: &str) -> String {
        Assembly::from_toml_str(text, "a.toml", &Catalog::builtin())
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn quaternion_matches_nalgebra() {
        for k in 0..2000 {
            let axis = Vector3::new(
                (k as f64 * 0.7).sin(),
                (k as f64 * 1.3).cos(),
                (k as f64 * 0.3).sin() + 0.1,
            );
            let angle = (k as f64 * 0.917).sin() * PI;
            let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle);
            let ours = quaternion_from_matrix(r.matrix());
            let theirs = UnitQuaternion::from_rotation_matrix(&r);
            assert!(ours.angle_to(&theirs) < 1e-7, "{k}");
            assert!((ours.to_rotation_matrix().matrix() - r.matrix()).norm() < 1e-14);
        }
    }

    #[test]
    fn every_builtin_loads() {
        for name in Assembly::builtin_names() {
            let a = Assembly::builtin(name).unwrap();
            assert_eq!(a.name(), name);
        }
        assert_eq!(Assembly::builtin("paper-6dof").unwrap().dof(), 6);
        assert_eq!(Assembly::builtin("ref-7dof").unwrap().dof(), 7);
    }

    #[test]
    fn unknown_module_names_file_and_module() {
        let msg = bad(
            "name = \"x\"\n[[module]]\njoint = \"twist\"\nsize = \"J70\"\nlower = -1\nupper = 1\n",
        );
        assert!(
            msg.starts_with("a.toml: module 1: unknown joint module \"twist\""),
            "{msg}"
        );
        let msg = bad(
            "name = \"x\"\n[[module]]\njoint = \"rotary\"\nsize = \"J75\"\nlower = -1\nupper = 1\n",
        );
        assert!(msg.contains("unknown joint size \"J75\""), "{msg}");
    }

    #[test]
    fn missing_field_names_the_line() {
        let msg = bad("[[module]]\njoint = \"rotary\"\n");
        assert!(msg.contains("name"), "{msg}");
        assert!(msg.starts_with("a.toml: line 1"), "{msg}");
        let msg = bad("name = \"x\"\n[[module]]\njoint = \"rotary\"\nsize = \"J70\"\nlower = -1\n");
        assert!(
            msg.contains("module 1: joint \"j1\" needs both lower and upper"),
            "{msg}"
        );
    }

    #[test]
    fn impossible_chains_are_refused() {
        let msg = bad("name = \"x\"\n[[module]]\nlink = \"tube\"\nh_mm = 10\n");
        assert!(msg.contains("no joint module"), "{msg}");
        let two = "[[module]]\njoint = \"rotary\"\nname = \"a\"\nsize = \"J70\"\nlower = -90\nupper = 90\n";
        let msg = bad(&format!("name = \"x\"\n{two}{two}"));
        assert!(msg.contains("used twice"), "{msg}");
        let coaxial = "name = \"x\"\n[[module]]\njoint = \"rotary\"\nsize = \"J70\"\nlower = -90\nupper = 90\nh_mm = 100\n[[module]]\njoint = \"rotary\"\nname = \"b\"\nsize = \"J70\"\nlower = -90\nupper = 90\n";
        assert!(bad(coaxial).contains("turn about the same line"));
    }

    #[test]
    fn description_round_trips_through_json() {
        let d = Assembly::builtin("paper-6dof").unwrap().description();
        let text = serde_json::to_string(&d).unwrap();
        assert!(text.contains("\"kind\":\"rotary\""));
        let back: AssemblyDescription = serde_json::from_str(&text).unwrap();
        assert_eq!(back, d);
        assert_eq!(d.joints[0].size, "J110");
    }
}
