//! The drive-sim control API (DESIGN.md §2.4): JSON bodies of its HTTP calls.
//!
//! Joint indices count from 1 here, as the CAN node ids do.

use serde::{Deserialize, Serialize};

/// `GET /api/state`: the true plant state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantState {
    /// Simulated time, s.
    pub time: f64,
    /// Per joint, node 1 first.
    pub joints: Vec<PlantJoint>,
    /// Flange pose, base frame.
    pub flange: crate::hmi::TcpPose,
    /// Active external wrenches.
    pub forces: Vec<ForceRequest>,
    /// Obstacles with their ids.
    pub obstacles: Vec<ObstacleEntry>,
    /// Injected faults.
    pub faults: Vec<FaultRequest>,
    /// Payload at the flange.
    pub payload: PayloadRequest,
}

/// One joint of the plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantJoint {
    /// Node id (joint index + 1).
    pub node: u8,
    /// Position, rad.
    pub q: f64,
    /// Velocity, rad/s.
    pub dq: f64,
    /// Torque sensor reading, N·m.
    pub tau_sensor: f64,
    /// Whether the brake holds the joint.
    pub brake_engaged: bool,
    /// CiA 402 state name.
    pub drive_state: String,
    /// NMT state name.
    pub nmt_state: String,
    /// Active fault, if any.
    pub fault: Option<String>,
}

/// `POST /api/force`: an external wrench for a time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForceRequest {
    /// Where it acts; `flange` for now.
    pub link: String,
    /// Force, N, base frame.
    pub force: [f64; 3],
    /// Torque, N·m, base frame.
    #[serde(default)]
    pub torque: [f64; 3],
    /// How long it acts, s.
    pub duration_s: f64,
}

/// `POST /api/obstacles`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObstacleRequest {
    /// A half-space: the side the normal points to is free.
    Plane {
        /// A point on the plane, m.
        point: [f64; 3],
        /// Outward normal.
        normal: [f64; 3],
        /// Contact stiffness, N/m.
        stiffness: f64,
        /// Contact damping, N·s/m.
        damping: f64,
    },
    /// An axis-aligned box.
    Box {
        /// Centre, m.
        center: [f64; 3],
        /// Half extents, m.
        half_extents: [f64; 3],
        /// Contact stiffness, N/m.
        stiffness: f64,
        /// Contact damping, N·s/m.
        damping: f64,
    },
}

/// An obstacle with its id.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObstacleEntry {
    /// Id to delete it by.
    pub id: u64,
    /// The obstacle.
    pub obstacle: ObstacleRequest,
}

/// `POST /api/faults`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultRequest {
    /// Node id 1..=n; absent for bus-wide faults.
    #[serde(default)]
    pub joint: Option<u8>,
    /// The fault.
    pub kind: FaultKind,
    /// Probability per frame for `can_drop` and `can_corrupt`.
    #[serde(default)]
    pub rate: Option<f64>,
}

/// Fault kinds the simulator can inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// Encoder fault.
    Encoder,
    /// Motor overtemperature.
    Overtemperature,
    /// Loss of drive power.
    PowerLoss,
    /// The brake does not hold.
    BrakeFailure,
    /// The drive stops talking.
    Silent,
    /// Frames are dropped with a probability.
    CanDrop,
    /// Frames are corrupted with a probability.
    CanCorrupt,
}

/// `POST /api/payload`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadRequest {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Centre of mass in the flange frame, m.
    pub com: [f64; 3],
}

/// An API error body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ApiError {
    /// What was wrong and what to do.
    pub error: String,
}
