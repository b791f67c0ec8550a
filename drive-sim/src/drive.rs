//! One simulated CiA 402 joint drive: NMT slave, power state machine, object dictionary, watchdogs and the CSP position loop.
//!
//! A [`Drive`] is pure: it consumes CAN frames ([`Drive::on_frame`]) and time
//! steps with the plant's sensor readings ([`Drive::step`]) and produces the
//! frames to send and the torque and brake command for its joint. It never
//! touches a socket or a clock, so it is tested at byte level.

use proto::canopen::{
    counts_to_rad, emcy_code, od, rad_to_counts, sdo_abort, CanFrame, Cia402State, Cob,
    Controlword, DeviceCommand, Emcy, NmtCommand, NmtState, Rpdo1, Statusword, Tpdo1, Tpdo2,
    COUNTS_PER_REV, MODE_CSP, MODE_CST,
};

use crate::sdo::{ObjectDictionary, SdoServer};

/// Simulated time, µs since the simulator started.
pub type Micros = u64;

/// Node id of the NMT master's heartbeat (motion-ctrl).
pub const MASTER_NODE: u8 = 127;
/// CiA 301 device type of a CiA 402 servo drive.
pub const DEVICE_TYPE: u32 = 0x0002_0192;
/// Vendor id in 0x1018 sub 1 ("MAR").
pub const VENDOR_ID: u32 = 0x004D_4152;
/// TPDO2 goes out on every this many SYNCs until a master writes its
/// transmission type (0x1801 sub 2); motion-ctrl makes it 100 ms.
pub const TPDO2_EVERY: u8 = 10;
/// Plant steps the torque filter can average over.
const TORQUE_RING: usize = 16;
/// Without a SYNC for this long, µs, the torque filter's output follows every step.
const TORQUE_FREE_RUN_US: Micros = 100_000;
/// Time the power-off brake takes to engage or release, µs.
pub const BRAKE_DELAY_US: Micros = 10_000;
/// Default heartbeat producer time (0x1017), ms.
pub const DEFAULT_HEARTBEAT_MS: u16 = 100;
/// Default heartbeat consumer entry (0x1016 sub 1): node 127, 300 ms.
pub const DEFAULT_CONSUMER: u32 = (127 << 16) | 300;
/// Default following error window (0x6065), counts (10°).
pub const DEFAULT_FOLLOWING_WINDOW: u32 = (COUNTS_PER_REV as u32) / 36;

/// What kind of module a drive sits in (0x2000 sub 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModuleKind {
    /// Turns about its long axis.
    Rotary = 0,
    /// Turns across its long axis.
    Swing = 1,
    /// Slides along its long axis.
    Prismatic = 2,
}

impl ModuleKind {
    /// Lower-case name, as in the device name.
    pub fn name(self) -> &'static str {
        match self {
            ModuleKind::Rotary => "rotary",
            ModuleKind::Swing => "swing",
            ModuleKind::Prismatic => "prismatic",
        }
    }
}

impl From<kinematics::JointKind> for ModuleKind {
    fn from(k: kinematics::JointKind) -> Self {
        match k {
            kinematics::JointKind::Rotary => ModuleKind::Rotary,
            kinematics::JointKind::Swing => ModuleKind::Swing,
            kinematics::JointKind::Prismatic => ModuleKind::Prismatic,
        }
    }
}

/// The fixed facts of one drive: who it is and what its module can do.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSpec {
    /// CAN node id, joint index + 1.
    pub node: u8,
    /// Module kind.
    pub kind: ModuleKind,
    /// Module size code (110, 90, 70).
    pub size: u16,
    /// Module serial number.
    pub serial: u32,
    /// Total gear ratio, motor turns per output turn.
    pub gear_ratio: f64,
    /// Continuous torque, N·m (0x6076 in mN·m; the unit of torque actual).
    pub rated_torque: f64,
    /// Short-time torque, N·m: the motor torque limit.
    pub peak_torque: f64,
    /// Output speed limit, rad/s.
    pub max_speed: f64,
    /// Lower position limit, rad.
    pub lower: f64,
    /// Upper position limit, rad.
    pub upper: f64,
    /// Inertia the position loop is tuned for, kg·m² at the output.
    pub inertia: f64,
    /// RPDO1/SYNC watchdog time in Operation enabled, µs.
    pub rpdo_timeout_us: Micros,
}

impl DriveSpec {
    /// The spec of joint `index` of `assembly`, tuned for `inertia`.
    pub fn from_joint(
        index: usize,
        joint: &kinematics::Joint,
        inertia: f64,
        rpdo_timeout_us: Micros,
    ) -> DriveSpec {
        let size = joint
            .size
            .trim_start_matches(|c: char| !c.is_ascii_digit())
            .parse()
            .unwrap_or(0);
        DriveSpec {
            node: index as u8 + 1,
            kind: joint.kind.into(),
            size,
            serial: 0x4D00_0000 + u32::from(size) * 1000 + index as u32 + 1,
            gear_ratio: joint.gear_ratio,
            rated_torque: joint.rated_torque,
            peak_torque: joint.peak_torque,
            max_speed: joint.max_speed,
            lower: joint.lower,
            upper: joint.upper,
            inertia,
            rpdo_timeout_us,
        }
    }

    /// The manufacturer device name (0x1008), e.g. `modarm J110 swing`.
    pub fn device_name(&self) -> String {
        format!("modarm J{} {}", self.size, self.kind.name())
    }
}

/// A condition of the drive's hardware that the fault injector can set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Condition {
    /// The power stage lost its supply.
    PowerLoss,
    /// The position encoder reports an error.
    Encoder,
    /// The motor is too hot.
    Overtemperature,
    /// The brake does not hold.
    BrakeFailure,
}

impl Condition {
    /// The EMCY code the drive reports for it.
    pub fn emcy_code(self) -> u16 {
        match self {
            Condition::PowerLoss => emcy_code::UNDERVOLTAGE,
            Condition::Encoder => emcy_code::ENCODER,
            Condition::Overtemperature => emcy_code::OVERTEMPERATURE,
            Condition::BrakeFailure => emcy_code::BRAKE,
        }
    }

    /// Error register bits (0x1001) besides the generic bit.
    fn error_register(self) -> u8 {
        match self {
            Condition::PowerLoss => 0x04,
            Condition::Overtemperature => 0x08,
            Condition::Encoder | Condition::BrakeFailure => 0x80,
        }
    }

    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

/// Why the drive is faulted or quick-stopped, as the API reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trip {
    /// A hardware condition.
    Condition(Condition),
    /// SYNC or RPDO1 stopped arriving in Operation enabled.
    RpdoTimeout,
    /// The master's heartbeat stopped.
    HeartbeatLost,
    /// The position lagged the demand by more than 0x6065.
    FollowingError,
    /// In cyclic synchronous torque the joint left its software position limits (0x607D).
    PositionLimit,
}

impl Trip {
    /// The EMCY code of this trip.
    pub fn emcy_code(self) -> u16 {
        match self {
            Trip::Condition(c) => c.emcy_code(),
            Trip::RpdoTimeout => emcy_code::RPDO_TIMEOUT,
            Trip::HeartbeatLost => emcy_code::HEARTBEAT,
            Trip::FollowingError => emcy_code::FOLLOWING_ERROR,
            Trip::PositionLimit => emcy_code::POSITION_LIMIT,
        }
    }

    /// snake_case name for the API.
    pub fn name(self) -> &'static str {
        match self {
            Trip::Condition(Condition::PowerLoss) => "power_loss",
            Trip::Condition(Condition::Encoder) => "encoder",
            Trip::Condition(Condition::Overtemperature) => "overtemperature",
            Trip::Condition(Condition::BrakeFailure) => "brake_failure",
            Trip::RpdoTimeout => "rpdo_timeout",
            Trip::HeartbeatLost => "heartbeat_lost",
            Trip::FollowingError => "following_error",
            Trip::PositionLimit => "position_limit",
        }
    }
}

/// What the plant's sensors tell the drive at one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sense {
    /// Output encoder reading, counts (19 bits per turn).
    pub counts: i32,
    /// Motor-side position at the output, rad, at the motor encoder's finer resolution.
    pub motor_position: f64,
    /// Torque sensor reading, N·m.
    pub torque: f64,
    /// Whether the brake is mechanically engaged.
    pub brake_engaged: bool,
}

/// What the drive commands its joint's hardware to do for one step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Actuation {
    /// Motor torque at the output, N·m, within ±peak.
    pub torque: f64,
    /// Whether the brake should be engaged.
    pub brake: bool,
}

/// The position loop of cyclic synchronous position mode.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct PositionLoop {
    /// Position demand, rad: the target, rate-limited to the speed limit.
    demand: f64,
    /// Velocity of the demand, rad/s, the loop's feed-forward.
    demand_velocity: f64,
    /// Acceleration of the demand, rad/s², fed forward through the tuned inertia.
    demand_acceleration: f64,
    /// Integral of the position error, N·m; it carries gravity at rest.
    integral: f64,
    /// Filtered velocity estimate, rad/s.
    velocity: f64,
    /// Motor-side position at the previous step, to differentiate.
    last_motor_position: Option<f64>,
}

/// One CiA 402 drive on the bus.
#[derive(Debug, Clone)]
pub struct Drive {
    /// Who the drive is and what its module can do.
    spec: DriveSpec,
    /// NMT state; PDOs flow only in Operational.
    nmt: NmtState,
    /// CiA 402 power state.
    state: Cia402State,
    /// Controlword last applied (bit 7 edge detection needs it).
    controlword: u16,
    /// RPDO1 received since the last SYNC; applied at the next SYNC (CSP).
    pending: Option<Rpdo1>,
    /// Target position (0x607A), counts, clamped to the software limits.
    target: i32,
    /// The interpolation segment CSP runs towards `target`.
    segment: Segment,
    /// Time of the last SYNC, for the watchdog.
    last_sync: Option<Micros>,
    /// The drive's clock locked to the SYNCs; its period is the
    /// interpolation time and the torque filter's window ([`Drive::sync_period`]).
    sync_lock: SyncLock,
    /// RPDO1s received since the last SYNC: the master sends one after each
    /// SYNC, so one means the SYNC that comes is the next, however late.
    rpdos_since_sync: u8,
    /// Time of the last RPDO1, for the watchdog.
    last_rpdo: Option<Micros>,
    /// Time of the last master heartbeat, for the consumer.
    last_master_heartbeat: Option<Micros>,
    /// When Operation enabled was entered; the brake opens after it.
    enabled_at: Micros,
    /// SYNCs counted in Operational, to send TPDO2 every Nth.
    syncs: u32,
    /// TPDO2's transmission type (0x1801 sub 2): every this many SYNCs, 1–240.
    tpdo2_every: u8,
    /// Heartbeat producer time (0x1017), ms; 0 disables it.
    heartbeat_ms: u16,
    /// When the last heartbeat was sent.
    last_heartbeat: Micros,
    /// Heartbeat consumer entry (0x1016 sub 1): node << 16 | time ms.
    consumer: u32,
    /// Modes of operation (0x6060): cyclic synchronous position (8) or torque (10).
    mode: i8,
    /// Target torque (0x6071), ‰ of rated, as written; taken at the next SYNC.
    torque_written: i16,
    /// Target torque in force (CST), ‰ of rated: the value written, from the SYNC after it.
    target_torque: i16,
    /// Following error window (0x6065), counts.
    following_window: u32,
    /// Software position limits (0x607D), counts.
    limits: (i32, i32),
    /// Error code (0x603F): the last EMCY code or 0.
    error_code: u16,
    /// Error register (0x1001).
    error_register: u8,
    /// Hardware conditions present now, one bit per [`Condition`].
    conditions: u8,
    /// What tripped the drive into quick stop or fault, for the API.
    trip: Option<Trip>,
    /// When the fault reaction started, to bound it.
    reaction_started: Micros,
    /// The position loop.
    servo: PositionLoop,
    /// Whether the position is at the target (statusword bit 10).
    target_reached: bool,
    /// Whether the following error exceeds the window (statusword bit 13).
    following_error: bool,
    /// Whether the target was clamped by the software limits (bit 11).
    limit_active: bool,
    /// Last sensor readings, reported in PDOs and SDO reads.
    sense: Sense,
    /// The disc's readings of the last plant steps, a ring: the torque
    /// channel's anti-aliasing filter averages the disc over the SYNC period
    /// before each sample (a moving average of one period, as a
    /// sigma-delta converter decimates), so a TPDO's torque and the travel
    /// between two TPDO positions cover the same interval, and a ripple at
    /// the plant's rate averages out whatever the SYNC's phase.
    torque_ring: [f64; TORQUE_RING],
    /// Readings in the ring, up to its size.
    torque_filled: usize,
    /// Where the next reading goes.
    torque_next: usize,
    /// Plant step, µs, from the last step.
    step_us: f64,
    torque_mean: f64,
    /// The SDO server channel.
    sdo: SdoServer,
    /// RPDO1 frames of the wrong length, ignored and counted.
    malformed: u64,
    /// Whether the drive has booted (sent its boot-up) at least once.
    booted: bool,
    /// Whether the motor was energised at the last step, so a stop holds until the brake does.
    torque_on: bool,
}

impl Drive {
    /// A drive that has not booted yet; call [`Drive::boot`].
    pub fn new(spec: DriveSpec) -> Drive {
        let limits = (rad_to_counts(spec.lower), rad_to_counts(spec.upper));
        Drive {
            spec,
            nmt: NmtState::PreOperational,
            state: Cia402State::NotReadyToSwitchOn,
            controlword: 0,
            pending: None,
            target: 0,
            segment: Segment::hold(0.0),
            last_sync: None,
            sync_lock: SyncLock::default(),
            rpdos_since_sync: 0,
            last_rpdo: None,
            last_master_heartbeat: None,
            enabled_at: 0,
            syncs: 0,
            heartbeat_ms: DEFAULT_HEARTBEAT_MS,
            last_heartbeat: 0,
            consumer: DEFAULT_CONSUMER,
            tpdo2_every: TPDO2_EVERY,
            mode: MODE_CSP,
            torque_written: 0,
            target_torque: 0,
            following_window: DEFAULT_FOLLOWING_WINDOW,
            limits,
            error_code: 0,
            error_register: 0,
            conditions: 0,
            trip: None,
            reaction_started: 0,
            servo: PositionLoop::default(),
            target_reached: false,
            following_error: false,
            limit_active: false,
            sense: Sense::default(),
            torque_ring: [0.0; TORQUE_RING],
            torque_filled: 0,
            torque_next: 0,
            step_us: 500.0,
            torque_mean: 0.0,
            sdo: SdoServer::new(),
            malformed: 0,
            booted: false,
            torque_on: false,
        }
    }

    /// Initialises the drive as at power-on or NMT reset and sends the boot-up.
    pub fn boot(&mut self, now: Micros, out: &mut Vec<CanFrame>) {
        let fresh = Drive::new(self.spec.clone());
        let (sense, conditions, malformed, torque_on) =
            (self.sense, self.conditions, self.malformed, self.torque_on);
        *self = fresh;
        self.sense = sense;
        self.torque_mean = sense.torque;
        self.malformed = malformed;
        self.conditions = conditions;
        // A reset while the motor holds the joint keeps holding until the brake does.
        self.torque_on = torque_on;
        self.state = Cia402State::SwitchOnDisabled;
        self.latch_target();
        self.last_heartbeat = now;
        self.booted = true;
        out.push(NmtState::BootUp.heartbeat(self.spec.node));
        // A hardware condition survives a reset: the drive comes up faulted.
        if let Some(c) = self.first_condition() {
            self.enter_fault(Trip::Condition(c), now, out);
        }
    }

    /// The drive's fixed facts.
    pub fn spec(&self) -> &DriveSpec {
        &self.spec
    }

    /// CAN node id.
    pub fn node(&self) -> u8 {
        self.spec.node
    }

    /// NMT state.
    pub fn nmt(&self) -> NmtState {
        self.nmt
    }

    /// CiA 402 power state.
    pub fn state(&self) -> Cia402State {
        self.state
    }

    /// What tripped the drive, while it is in quick stop or fault because of it.
    pub fn trip(&self) -> Option<Trip> {
        self.trip
    }

    /// Error code (0x603F).
    pub fn error_code(&self) -> u16 {
        self.error_code
    }

    /// Whether the drive has sent its boot-up.
    pub fn booted(&self) -> bool {
        self.booted
    }

    /// RPDO1 frames ignored for their length.
    pub fn malformed(&self) -> u64 {
        self.malformed
    }

    /// The statusword (0x6041) as the drive reports it now.
    pub fn statusword(&self) -> Statusword {
        let mut w = self.state.status_bits() | Statusword::REMOTE;
        let powered = self.conditions & Condition::PowerLoss.bit() == 0;
        if powered
            && matches!(
                self.state,
                Cia402State::ReadyToSwitchOn
                    | Cia402State::SwitchedOn
                    | Cia402State::OperationEnabled
                    | Cia402State::QuickStopActive
                    | Cia402State::FaultReactionActive
            )
        {
            w |= Statusword::VOLTAGE_ENABLED;
        }
        if self.target_reached {
            w |= Statusword::TARGET_REACHED;
        }
        if self.limit_active {
            w |= Statusword::INTERNAL_LIMIT;
        }
        if self.state == Cia402State::OperationEnabled {
            w |= Statusword::FOLLOWING_TARGET;
        }
        if self.following_error {
            w |= Statusword::FOLLOWING_ERROR;
        }
        if self.trip.is_some() && self.state == Cia402State::QuickStopActive {
            w |= Statusword::WARNING;
        }
        Statusword(w)
    }

    /// Position actual, rad, as the encoder reads it.
    pub fn position(&self) -> f64 {
        counts_to_rad(self.sense.counts)
    }

    /// Sets or clears a hardware condition; setting one faults the drive.
    pub fn set_condition(
        &mut self,
        condition: Condition,
        present: bool,
        now: Micros,
        out: &mut Vec<CanFrame>,
    ) {
        let was = self.conditions & condition.bit() != 0;
        if present == was {
            return;
        }
        if present {
            self.conditions |= condition.bit();
            if self.booted {
                self.enter_fault(Trip::Condition(condition), now, out);
            }
        } else {
            // The cause is gone, but the fault stays until the master resets it.
            self.conditions &= !condition.bit();
        }
    }

    fn first_condition(&self) -> Option<Condition> {
        [
            Condition::PowerLoss,
            Condition::Encoder,
            Condition::Overtemperature,
            Condition::BrakeFailure,
        ]
        .into_iter()
        .find(|c| self.conditions & c.bit() != 0)
    }

    /// Handles one frame seen on the bus, its own included; answers go to `out`.
    pub fn on_frame(&mut self, frame: &CanFrame, now: Micros, out: &mut Vec<CanFrame>) {
        self.on_frame_at(frame, now, now as f64, None, out);
    }

    /// Handles one frame like [`Drive::on_frame`] that arrived at
    /// `arrival_us` µs, after the step that ended at `now`. At a SYNC the
    /// drive latches its sensors at the instant its clock puts that SYNC at
    /// (real drives latch their encoders at the SYNC), read through
    /// `sense_at`, which gives the readings that many seconds from `now`;
    /// without it the readings stay those of the last step.
    pub fn on_frame_at(
        &mut self,
        frame: &CanFrame,
        now: Micros,
        arrival_us: f64,
        sense_at: Option<&dyn Fn(f64) -> Sense>,
        out: &mut Vec<CanFrame>,
    ) {
        if !self.booted {
            return;
        }
        let node = self.spec.node;
        match Cob::of(frame) {
            Cob::Nmt => {
                if let Ok((command, target)) = NmtCommand::decode(frame) {
                    if target == 0 || target == node {
                        self.on_nmt(command, now, out);
                    }
                }
            }
            Cob::Sync if self.nmt == NmtState::Operational => {
                self.on_sync(now, arrival_us, sense_at, out)
            }
            Cob::Rpdo1(n) if n == node && self.nmt == NmtState::Operational => {
                match Rpdo1::decode(frame) {
                    Ok(r) => {
                        self.pending = Some(r);
                        self.rpdos_since_sync = self.rpdos_since_sync.saturating_add(1);
                        self.last_rpdo = Some(now);
                    }
                    Err(_) => self.malformed += 1,
                }
            }
            Cob::SdoRx(n) if n == node && self.nmt != NmtState::Stopped => {
                let mut sdo = std::mem::take(&mut self.sdo);
                let mut od = Dictionary {
                    drive: self,
                    now,
                    out: Vec::new(),
                };
                let response = sdo.handle(frame, &mut od);
                let side = std::mem::take(&mut od.out);
                self.sdo = sdo;
                if let Some(r) = response {
                    if let Ok(f) = r.frame(node) {
                        out.push(f);
                    }
                }
                out.extend(side);
            }
            Cob::Heartbeat(n) if n == self.consumer_node() => {
                self.last_master_heartbeat = Some(now);
            }
            _ => {}
        }
    }

    fn consumer_node(&self) -> u8 {
        ((self.consumer >> 16) & 0x7F) as u8
    }

    fn on_nmt(&mut self, command: NmtCommand, now: Micros, out: &mut Vec<CanFrame>) {
        match command {
            NmtCommand::Start => self.nmt = NmtState::Operational,
            NmtCommand::Stop => self.nmt = NmtState::Stopped,
            NmtCommand::PreOperational => self.nmt = NmtState::PreOperational,
            NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                // Reset is only safe standing still: bring the joint to rest
                // under the brake by re-initialising, which engages it.
                self.boot(now, out);
            }
        }
    }

    fn on_sync(
        &mut self,
        now: Micros,
        arrival_us: f64,
        sense_at: Option<&dyn Fn(f64) -> Sense>,
        out: &mut Vec<CanFrame>,
    ) {
        self.torque_mean = self.torque_window_mean();
        self.last_sync = Some(now);
        // One clock for both: the instant the positions of this SYNC's TPDO1
        // are sampled at is the one its interpolation segment starts at.
        let grid = self
            .sync_lock
            .on_sync(arrival_us, std::mem::take(&mut self.rpdos_since_sync));
        if let Some(sense_at) = sense_at {
            let offset =
                ((grid - now as f64) * 1e-6).clamp(-MAX_SENSE_OFFSET_S, MAX_SENSE_OFFSET_S);
            self.sense = sense_at(offset);
        }
        // CST: a target torque takes effect at the SYNC, as an RPDO's would.
        self.target_torque = self.torque_written;
        if let Some(r) = self.pending.take() {
            self.apply_controlword(r.controlword, now, out);
            if self.state == Cia402State::OperationEnabled && self.enabled_at != now {
                self.set_target(r.target_position);
                // On the drive's grid: from where the goal stood at this
                // SYNC's instant there to the new target one period on,
                // whenever the SYNC itself arrived.
                let period = self.sync_period();
                self.segment = Segment {
                    from: self.segment.at(grid, period),
                    to: counts_to_rad(self.target),
                    start: grid,
                    end: grid + period,
                };
            }
        }
        let node = self.spec.node;
        out.push(
            Tpdo1 {
                statusword: self.statusword().0,
                position_actual: self.sense.counts,
                torque_actual: self.torque_per_mille(),
            }
            .frame(node),
        );
        self.syncs = self.syncs.wrapping_add(1);
        // Every Nth SYNC, in the phase of the node id: drives started by one
        // NMT command then send their TPDO2s in different cycles, not all in
        // one (what CiA 301's SYNC start value does with a SYNC counter,
        // which this bus's SYNC does not carry).
        if (self.syncs + u32::from(node)).is_multiple_of(u32::from(self.tpdo2_every)) {
            out.push(
                Tpdo2 {
                    velocity_actual: self.velocity_counts(),
                    error_code: self.error_code,
                }
                .frame(node),
            );
        }
    }

    /// The SYNC period the drive is locked to, µs; 2 ms until it has one.
    fn sync_period(&self) -> f64 {
        if self.sync_lock.period > 0.0 {
            self.sync_lock.period
        } else {
            2_000.0
        }
    }

    /// The mean of the disc's readings over the last SYNC period.
    fn torque_window_mean(&self) -> f64 {
        let steps = (self.sync_period() / self.step_us.max(1.0)).round() as usize;
        let n = steps.clamp(1, TORQUE_RING).min(self.torque_filled);
        if n == 0 {
            return self.sense.torque;
        }
        let sum: f64 = (1..=n)
            .map(|k| self.torque_ring[(self.torque_next + TORQUE_RING - k) % TORQUE_RING])
            .sum();
        sum / n as f64
    }

    fn torque_per_mille(&self) -> i16 {
        let pm = (self.torque_mean / self.spec.rated_torque * 1000.0).round();
        pm.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
    }

    fn velocity_counts(&self) -> i32 {
        rad_to_counts(self.servo.velocity)
    }

    fn set_target(&mut self, counts: i32) {
        let clamped = counts.clamp(self.limits.0, self.limits.1);
        self.limit_active = clamped != counts;
        self.target = clamped;
    }

    /// Latches the target and the demand to the actual position, so a stale target can never cause a jump.
    fn latch_target(&mut self) {
        self.target = self.sense.counts;
        self.segment = Segment::hold(counts_to_rad(self.sense.counts));
        self.servo.demand = counts_to_rad(self.sense.counts);
        self.servo.demand_velocity = 0.0;
        self.servo.integral = 0.0;
    }

    /// Runs the power state machine for one controlword.
    fn apply_controlword(&mut self, word: u16, now: Micros, out: &mut Vec<CanFrame>) {
        let rising_reset = word & Controlword::FAULT_RESET != 0
            && self.controlword & Controlword::FAULT_RESET == 0;
        self.controlword = word;
        use Cia402State as S;
        use DeviceCommand as C;
        if self.state == S::Fault {
            if rising_reset {
                if let Some(c) = self.first_condition() {
                    // The cause persists: stay faulted and say so again.
                    self.emcy(c.emcy_code(), out);
                } else {
                    self.state = S::SwitchOnDisabled;
                    self.clear_error(out);
                }
            }
            return;
        }
        let command = Controlword(word & !Controlword::FAULT_RESET).command();
        let powered = self.conditions & Condition::PowerLoss.bit() == 0;
        let next = match (self.state, command) {
            (S::SwitchOnDisabled, C::Shutdown) if powered => S::ReadyToSwitchOn,
            (S::ReadyToSwitchOn, C::SwitchOn) if powered => S::SwitchedOn,
            (S::ReadyToSwitchOn, C::DisableVoltage | C::QuickStop) => S::SwitchOnDisabled,
            (S::SwitchedOn, C::EnableOperation) if matches!(self.mode, MODE_CSP | MODE_CST) => {
                S::OperationEnabled
            }
            (S::SwitchedOn, C::Shutdown) => S::ReadyToSwitchOn,
            (S::SwitchedOn, C::DisableVoltage | C::QuickStop) => S::SwitchOnDisabled,
            (S::OperationEnabled, C::SwitchOn) => S::SwitchedOn,
            (S::OperationEnabled, C::Shutdown) => S::ReadyToSwitchOn,
            (S::OperationEnabled, C::DisableVoltage) => S::SwitchOnDisabled,
            (S::OperationEnabled, C::QuickStop) => S::QuickStopActive,
            // Transition 16 (quick stop → enabled) is not offered: after a
            // quick stop nothing resumes without a fresh enable sequence.
            // Transition 12: only Disable voltage leaves quick stop active.
            (S::QuickStopActive, C::DisableVoltage) => S::SwitchOnDisabled,
            (s, _) => s,
        };
        if next == self.state {
            return;
        }
        if next == S::OperationEnabled {
            self.latch_target();
            // Bumpless brake release: the torque sensor reads what the brake
            // holds, so the loop starts out carrying that load.
            self.servo.integral = self
                .sense
                .torque
                .clamp(-self.spec.peak_torque, self.spec.peak_torque);
            self.enabled_at = now;
            // The watchdogs start counting from the enable, not from old frames.
            self.last_sync = Some(now);
            self.last_rpdo = Some(now);
            if self.last_master_heartbeat.is_none_or(|t| t < now) {
                self.last_master_heartbeat = Some(now);
            }
        }
        if self.state == S::QuickStopActive && next == S::SwitchOnDisabled && self.trip.is_some() {
            self.clear_error(out);
        }
        if self.state == S::OperationEnabled {
            // A torque target never outlives the enable it was meant for.
            self.forget_torque();
        }
        self.state = next;
    }

    fn forget_torque(&mut self) {
        self.torque_written = 0;
        self.target_torque = 0;
    }

    fn clear_error(&mut self, out: &mut Vec<CanFrame>) {
        self.trip = None;
        self.error_code = 0;
        self.error_register = 0;
        self.emcy(emcy_code::NO_ERROR, out);
    }

    fn emcy(&mut self, code: u16, out: &mut Vec<CanFrame>) {
        out.push(
            Emcy {
                error_code: code,
                error_register: self.error_register,
                vendor: [0; 5],
            }
            .frame(self.spec.node),
        );
    }

    fn set_error(&mut self, trip: Trip, out: &mut Vec<CanFrame>) {
        let bits = match trip {
            Trip::Condition(c) => c.error_register(),
            Trip::RpdoTimeout | Trip::HeartbeatLost => 0x10,
            Trip::FollowingError | Trip::PositionLimit => 0x80,
        };
        self.trip = Some(trip);
        self.error_code = trip.emcy_code();
        self.error_register |= 0x01 | bits;
        self.emcy(self.error_code, out);
    }

    /// A fault: fault reaction (a controlled stop where the hardware allows) and then Fault.
    fn enter_fault(&mut self, trip: Trip, now: Micros, out: &mut Vec<CanFrame>) {
        self.set_error(trip, out);
        self.forget_torque();
        let moving = matches!(
            self.state,
            Cia402State::OperationEnabled | Cia402State::QuickStopActive
        );
        self.state = if moving {
            self.reaction_started = now;
            Cia402State::FaultReactionActive
        } else {
            Cia402State::Fault
        };
    }

    /// A watchdog: quick stop, EMCY, and wait for the master.
    fn trip_quick_stop(&mut self, trip: Trip, out: &mut Vec<CanFrame>) {
        self.set_error(trip, out);
        self.forget_torque();
        self.state = Cia402State::QuickStopActive;
    }

    /// Advances the drive by one plant step of `dt` seconds ending at `now`.
    pub fn step(
        &mut self,
        now: Micros,
        dt: f64,
        sense: Sense,
        out: &mut Vec<CanFrame>,
    ) -> Actuation {
        self.sense = sense;
        self.torque_ring[self.torque_next] = sense.torque;
        self.torque_next = (self.torque_next + 1) % TORQUE_RING;
        self.torque_filled = (self.torque_filled + 1).min(TORQUE_RING);
        self.step_us = dt * 1e6;
        if self
            .last_sync
            .is_none_or(|t| now.saturating_sub(t) > TORQUE_FREE_RUN_US)
        {
            // No SYNCs: the filter's output follows the steps.
            self.torque_mean = self.torque_window_mean();
        }
        if !self.booted {
            return Actuation {
                torque: 0.0,
                brake: true,
            };
        }
        self.heartbeat(now, out);
        self.watchdogs(now, out);
        self.estimate_velocity(dt);
        let actuation = self.control(now, dt);
        if self.state == Cia402State::FaultReactionActive
            && (sense.brake_engaged
                || now.saturating_sub(self.reaction_started) > 2 * BRAKE_DELAY_US)
        {
            self.state = Cia402State::Fault;
        }
        actuation
    }

    fn heartbeat(&mut self, now: Micros, out: &mut Vec<CanFrame>) {
        if self.heartbeat_ms == 0 {
            return;
        }
        let period = Micros::from(self.heartbeat_ms) * 1000;
        if now.saturating_sub(self.last_heartbeat) >= period {
            self.last_heartbeat = now;
            out.push(self.nmt.heartbeat(self.spec.node));
        }
    }

    fn watchdogs(&mut self, now: Micros, out: &mut Vec<CanFrame>) {
        if self.state != Cia402State::OperationEnabled {
            return;
        }
        let late =
            |t: Option<Micros>, limit: Micros| t.is_none_or(|t| now.saturating_sub(t) > limit);
        if late(self.last_sync, self.spec.rpdo_timeout_us)
            || late(self.last_rpdo, self.spec.rpdo_timeout_us)
        {
            self.trip_quick_stop(Trip::RpdoTimeout, out);
            return;
        }
        let consumer_ms = Micros::from((self.consumer & 0xFFFF) as u16);
        if consumer_ms != 0 && late(self.last_master_heartbeat, consumer_ms * 1000) {
            self.trip_quick_stop(Trip::HeartbeatLost, out);
            return;
        }
        if self.mode == MODE_CST {
            // No position demand to follow; the software limits still hold.
            let c = self.sense.counts;
            if c < self.limits.0 || c > self.limits.1 {
                self.limit_active = true;
                self.trip_quick_stop(Trip::PositionLimit, out);
            }
            return;
        }
        let error = (counts_to_rad(self.sense.counts) - self.servo.demand).abs();
        self.following_error = error > counts_to_rad(self.following_window as i32);
        if self.following_error {
            self.enter_fault(Trip::FollowingError, now, out);
        }
    }

    fn estimate_velocity(&mut self, dt: f64) {
        let p = self.sense.motor_position;
        if let Some(last) = self.servo.last_motor_position {
            if dt > 0.0 {
                // First-order low-pass at about 300 Hz against quantization noise.
                let raw = (p - last) / dt;
                let alpha = (dt * 2.0 * std::f64::consts::PI * 300.0).min(1.0);
                self.servo.velocity += alpha * (raw - self.servo.velocity);
            }
        }
        self.servo.last_motor_position = Some(p);
    }

    /// The CSP position loop and the stopping ramps.
    fn control(&mut self, now: Micros, dt: f64) -> Actuation {
        use Cia402State as S;
        // Without power or a position reading the motor cannot be driven;
        // only the power-off brake can stop the joint.
        let drivable =
            self.conditions & (Condition::PowerLoss.bit() | Condition::Encoder.bit()) == 0;
        let q = counts_to_rad(self.sense.counts);
        let vmax = self.spec.max_speed;
        let actuation = match self.state {
            S::OperationEnabled if drivable && self.mode == MODE_CST => {
                // CST: the target torque, within the motor's peak torque, and
                // none that would drive the joint past its speed limit. The
                // demand tracks the joint so that a quick stop ramps down from
                // where it moves.
                self.servo.demand = q;
                self.servo.demand_velocity = self.servo.velocity.clamp(-vmax, vmax);
                self.servo.integral = 0.0;
                let peak = self.spec.peak_torque;
                let mut torque = if now.saturating_sub(self.enabled_at) >= BRAKE_DELAY_US {
                    (f64::from(self.target_torque) / 1000.0 * self.spec.rated_torque)
                        .clamp(-peak, peak)
                } else {
                    0.0
                };
                if self.servo.velocity.abs() >= vmax && torque * self.servo.velocity > 0.0 {
                    torque = 0.0;
                }
                self.target_reached = true;
                Actuation {
                    torque,
                    brake: false,
                }
            }
            S::OperationEnabled if drivable => {
                if now.saturating_sub(self.enabled_at) >= BRAKE_DELAY_US {
                    // CSP: interpolate along the segment to the target on
                    // the drive's cycle grid, limited to the module's speed.
                    // While the brake is still opening the demand stays
                    // where it was.
                    let goal = self.segment.at(now as f64, self.sync_period());
                    let before = self.servo.demand_velocity;
                    self.servo.demand_velocity = limited_velocity(
                        goal - self.servo.demand,
                        self.servo.demand_velocity,
                        vmax,
                        DEMAND_ACCELERATION_PER_SPEED * vmax,
                        dt,
                    );
                    self.servo.demand += self.servo.demand_velocity * dt;
                    self.servo.demand_acceleration = (self.servo.demand_velocity - before) / dt;
                }
                self.target_reached = (counts_to_rad(self.target) - q).abs() < 1e-3
                    && self.servo.velocity.abs() < 0.01;
                Actuation {
                    torque: self.servo_torque(q, dt),
                    brake: false,
                }
            }
            S::QuickStopActive | S::FaultReactionActive
                if drivable && self.torque_on && !self.sense.brake_engaged =>
            {
                // Decelerate on the quick-stop ramp while the brake closes;
                // once it holds, the motor lets go.
                let decel = 10.0 * vmax * dt;
                let v = self.servo.demand_velocity;
                self.servo.demand_velocity = if v.abs() <= decel {
                    0.0
                } else {
                    v - decel * v.signum()
                };
                self.servo.demand += self.servo.demand_velocity * dt;
                self.target_reached = false;
                Actuation {
                    torque: self.servo_torque(q, dt),
                    brake: true,
                }
            }
            S::SwitchedOn | S::ReadyToSwitchOn | S::SwitchOnDisabled
                if drivable && self.torque_on && !self.sense.brake_engaged =>
            {
                // Just left Operation enabled: hold still until the brake holds.
                self.servo.demand_velocity = 0.0;
                Actuation {
                    torque: self.servo_torque(q, dt),
                    brake: true,
                }
            }
            _ => {
                self.target_reached = self.state == S::QuickStopActive;
                self.servo.integral = 0.0;
                self.servo.demand = q;
                self.servo.demand_velocity = 0.0;
                Actuation {
                    torque: 0.0,
                    brake: true,
                }
            }
        };
        self.torque_on = actuation.torque != 0.0 || !actuation.brake;
        actuation
    }

    /// PID with velocity feed-forward, poles placed at the loop bandwidth for the tuned inertia.
    fn servo_torque(&mut self, q: f64, dt: f64) -> f64 {
        let j = self.spec.inertia.max(1e-3);
        let w = 2.0 * std::f64::consts::PI * SERVO_BANDWIDTH_HZ;
        let (kp, kd, ki) = (3.0 * j * w * w, 3.0 * j * w, j * w * w * w);
        let peak = self.spec.peak_torque;
        let e = self.servo.demand - q;
        self.servo.integral = (self.servo.integral + ki * e * dt).clamp(-peak, peak);
        let u = kp * e
            + kd * (self.servo.demand_velocity - self.servo.velocity)
            + j * self.servo.demand_acceleration
            + self.servo.integral;
        self.servo.demand_acceleration = 0.0;
        u.clamp(-peak, peak)
    }
}

/// The demand's acceleration limit, as a multiple of the speed limit per
/// second: full speed in 50 ms. A master that interpolates well never meets
/// it; a target that jumps is followed smoothly instead of with a kick.
pub const DEMAND_ACCELERATION_PER_SPEED: f64 = 20.0;

/// The velocity that brings a demand `remaining` away from its goal there
/// within the speed limit `vmax` and acceleration limit `amax`, stopping on it
/// without overshoot, one step of `dt` after moving at `v`.
fn limited_velocity(remaining: f64, v: f64, vmax: f64, amax: f64, dt: f64) -> f64 {
    let step = amax * dt;
    // The fastest speed from which the rest of the way still suffices to stop.
    let stopping = (2.0 * amax * remaining.abs()).sqrt().max(step);
    let limit = vmax.min(stopping);
    let wanted = (remaining / dt).clamp(-limit, limit);
    v + (wanted - v).clamp(-step, step)
}

/// How far from the last plant step a SYNC's sensors are read at most, s:
/// the plant's state is carried that far along its velocity, no further.
const MAX_SENSE_OFFSET_S: f64 = 0.01;

/// A drive's clock locked to the SYNCs, a phase-locked loop: it predicts
/// each SYNC's instant from the last and the period, and corrects the phase
/// by a small share of the arrival's error, clamped to a quarter period so
/// that one SYNC however late moves the clock little, and the period by a
/// smaller share of the errors within that quarter. The producer's
/// SYNCs leave on their deadlines or after them, so an arrival up to 0.8 of
/// a period after the prediction is that SYNC, late.
#[derive(Debug, Clone, Copy, Default)]
struct SyncLock {
    /// The instant, µs, the clock put the last SYNC at.
    grid: Option<f64>,
    /// When the last SYNC arrived, µs.
    arrived: Option<f64>,
    /// The period, µs; 0 until two SYNCs came.
    period: f64,
    /// SYNCs in a row over a quarter period off the prediction.
    off: u8,
    /// The last intervals between SYNC arrivals, µs, a ring.
    intervals: [f64; 8],
    /// Where the next interval goes in `intervals`.
    next: usize,
}

impl SyncLock {
    /// Share of the clamped error the phase follows.
    const PHASE_GAIN: f64 = 1.0 / 16.0;
    /// Share of it the period follows.
    const PERIOD_GAIN: f64 = 1.0 / 256.0;
    /// SYNCs in a row far off that restart the clock (the cycle changed).
    const RELOCK: u8 = 4;
    /// Periods without a SYNC after which the clock restarts.
    const LOST_PERIODS: f64 = 20.0;
    /// Periods a drive takes for one, µs.
    const PLAUSIBLE_US: std::ops::RangeInclusive<f64> = 100.0..=100_000.0;

    /// The instant, µs, of the SYNC that arrived at `t` µs on the clock,
    /// after `rpdos` RPDO1s since the one before. The master sends one RPDO1
    /// after each SYNC: with exactly one this SYNC is the next on the grid
    /// however late; with two or more, or none, the time since the last
    /// says how many periods passed (a SYNC was lost on the bus).
    fn on_sync(&mut self, t: f64, rpdos: u8) -> f64 {
        let Some(last) = self.grid else {
            self.grid = Some(t);
            self.arrived = Some(t);
            return t;
        };
        if let Some(before) = self.arrived.replace(t) {
            self.intervals[self.next] = t - before;
            self.next = (self.next + 1) % self.intervals.len();
        }
        if !Self::PLAUSIBLE_US.contains(&self.period) {
            // The second SYNC gives the period.
            if Self::PLAUSIBLE_US.contains(&(t - last)) {
                self.period = t - last;
            }
            self.grid = Some(t);
            return t;
        }
        let periods = if rpdos == 1 {
            1.0
        } else {
            ((t - last) / self.period + 0.2).floor().max(1.0)
        };
        if periods > Self::LOST_PERIODS {
            self.grid = Some(t);
            return t;
        }
        let expected = last + periods * self.period;
        let err = t - expected;
        let quarter = 0.25 * self.period;
        if err.abs() > quarter {
            self.off += 1;
            if self.off >= Self::RELOCK {
                // The median of the last intervals, not the last one: after
                // a stall several SYNCs come in one plant step, 0 µs apart.
                let mut v = self.intervals;
                v.sort_by(f64::total_cmp);
                let median = v[v.len() / 2];
                if Self::PLAUSIBLE_US.contains(&median) {
                    self.period = median;
                }
                self.off = 0;
                self.grid = Some(t);
                return t;
            }
        } else {
            self.off = 0;
            // Only SYNCs near the prediction tell the period; a stall's
            // late and bunched ones would pull it off.
            self.period += Self::PERIOD_GAIN * err / periods;
        }
        let e = err.clamp(-quarter, quarter);
        let grid = expected + Self::PHASE_GAIN * e;
        self.grid = Some(grid);
        grid
    }
}

/// One stretch of CSP interpolation on the drive's cycle grid: from where
/// the goal stood at a SYNC's instant on the grid to the target that SYNC
/// brought, one period later. A SYNC that arrives late joins the segment
/// where the grid says it is, so the goal runs on at the same speed. Past
/// its end the goal goes on at the segment's speed for at most one SYNC
/// period more (a SYNC that comes late, or a lost RPDO1), then stands.
///
/// Interpolating from the target before over the time since the SYNC
/// arrived, as the drive did, stood the goal still while a SYNC was late and
/// then ran the next segment in what was left: a kick of the motor at the
/// demand's acceleration limit, which the torque disc read (a 60 N·m spike
/// on joint 2 in a capture of the bus). Starting each segment at the
/// arrival left a smaller kick for every SYNC the simulator's steps took in
/// half a millisecond late.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    /// Goal at the start, rad.
    from: f64,
    /// Goal at the end: the target, rad.
    to: f64,
    /// Start, µs.
    start: f64,
    /// End, µs (after the start).
    end: f64,
}

impl Segment {
    /// Standing at `at` rad.
    fn hold(at: f64) -> Segment {
        Segment {
            from: at,
            to: at,
            start: 0.0,
            end: 1.0,
        }
    }

    /// The goal at `t` µs, rad, with SYNC period `period` µs.
    fn at(&self, t: f64, period: f64) -> f64 {
        let span = (self.end - self.start).max(1.0);
        let frac = ((t - self.start) / span).clamp(0.0, 1.0 + period / span);
        self.from + (self.to - self.from) * frac
    }
}

/// Bandwidth of the position loop, Hz (a triple pole there).
pub const SERVO_BANDWIDTH_HZ: f64 = 15.0;

/// The object dictionary of one drive, seen through the SDO server.
struct Dictionary<'a> {
    /// The drive whose objects these are.
    drive: &'a mut Drive,
    /// When the request arrived, for state changes it causes.
    now: Micros,
    /// Frames a write causes (EMCY), sent after the SDO answer.
    out: Vec<CanFrame>,
}

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 {
        a.max(1)
    } else {
        gcd(b, a % b)
    }
}

impl ObjectDictionary for Dictionary<'_> {
    fn read(&self, index: u16, sub: u8) -> Result<Vec<u8>, u32> {
        let d = &*self.drive;
        let s = &d.spec;
        let u8v = |v: u8| vec![v];
        let u16v = |v: u16| v.to_le_bytes().to_vec();
        let u32v = |v: u32| v.to_le_bytes().to_vec();
        let i32v = |v: i32| v.to_le_bytes().to_vec();
        let gear_motor = (s.gear_ratio * 1000.0).round() as u32;
        let g = gcd(gear_motor, 1000);
        let value = match (index, sub) {
            (od::DEVICE_TYPE, 0) => u32v(DEVICE_TYPE),
            (od::ERROR_REGISTER, 0) => u8v(d.error_register),
            (od::DEVICE_NAME, 0) => s.device_name().into_bytes(),
            (od::CONSUMER_HEARTBEAT, 0) => u8v(1),
            (od::CONSUMER_HEARTBEAT, 1) => u32v(d.consumer),
            (od::PRODUCER_HEARTBEAT, 0) => u16v(d.heartbeat_ms),
            (od::IDENTITY, 0) => u8v(4),
            (od::IDENTITY, 1) => u32v(VENDOR_ID),
            (od::IDENTITY, 2) => u32v(u32::from(s.size)),
            (od::IDENTITY, 3) => u32v(1),
            (od::IDENTITY, 4) => u32v(s.serial),
            (od::RPDO1_MAPPING, 0) => u8v(2),
            (od::RPDO1_MAPPING, 1) => u32v(0x6040_0010),
            (od::RPDO1_MAPPING, 2) => u32v(0x607A_0020),
            (od::TPDO1_MAPPING, 0) => u8v(3),
            (od::TPDO1_MAPPING, 1) => u32v(0x6041_0010),
            (od::TPDO1_MAPPING, 2) => u32v(0x6064_0020),
            (od::TPDO1_MAPPING, 3) => u32v(0x6077_0010),
            (TPDO1_COMMUNICATION, 0) => u8v(2),
            (TPDO1_COMMUNICATION, 1) => u32v(u32::from(proto::canopen::cob::tpdo1(s.node))),
            (TPDO1_COMMUNICATION, 2) => u8v(1),
            (TPDO2_COMMUNICATION, 0) => u8v(2),
            (TPDO2_COMMUNICATION, 1) => u32v(u32::from(proto::canopen::cob::tpdo2(s.node))),
            (TPDO2_COMMUNICATION, 2) => u8v(d.tpdo2_every),
            (TPDO2_MAPPING, 0) => u8v(2),
            (TPDO2_MAPPING, 1) => u32v(0x606C_0020),
            (TPDO2_MAPPING, 2) => u32v(0x603F_0010),
            (od::MODULE, 0) => u8v(4),
            (od::MODULE, 1) => u8v(s.kind as u8),
            (od::MODULE, 2) => u16v(s.size),
            (od::MODULE, 3) => u32v(s.serial),
            (od::MODULE, 4) => u32v(gear_motor),
            (od::ERROR_CODE, 0) => u16v(d.error_code),
            (od::CONTROLWORD, 0) => u16v(d.controlword),
            (od::STATUSWORD, 0) => u16v(d.statusword().0),
            (od::MODES_OF_OPERATION, 0) => vec![d.mode as u8],
            (od::MODES_OF_OPERATION_DISPLAY, 0) => vec![d.mode as u8],
            (TARGET_TORQUE, 0) => d.torque_written.to_le_bytes().to_vec(),
            (od::POSITION_ACTUAL, 0) => i32v(d.sense.counts),
            (od::FOLLOWING_ERROR_WINDOW, 0) => u32v(d.following_window),
            (od::VELOCITY_ACTUAL, 0) => i32v(d.velocity_counts()),
            (od::RATED_TORQUE, 0) => u32v((s.rated_torque * 1000.0).round() as u32),
            (od::TORQUE_ACTUAL, 0) => d.torque_per_mille().to_le_bytes().to_vec(),
            (od::TARGET_POSITION, 0) => i32v(d.target),
            (od::SOFTWARE_POSITION_LIMIT, 0) => u8v(2),
            (od::SOFTWARE_POSITION_LIMIT, 1) => i32v(d.limits.0),
            (od::SOFTWARE_POSITION_LIMIT, 2) => i32v(d.limits.1),
            (od::ENCODER_RESOLUTION, 0) => u8v(2),
            (od::ENCODER_RESOLUTION, 1) => u32v(COUNTS_PER_REV as u32),
            (od::ENCODER_RESOLUTION, 2) => u32v(1),
            (od::GEAR_RATIO, 0) => u8v(2),
            (od::GEAR_RATIO, 1) => u32v(gear_motor / g),
            (od::GEAR_RATIO, 2) => u32v(1000 / g),
            (i, _) if OBJECTS.contains(&i) => return Err(sdo_abort::NO_SUB_INDEX),
            _ => return Err(sdo_abort::NO_OBJECT),
        };
        Ok(value)
    }

    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), u32> {
        let current = self.read(index, sub)?;
        let writable = matches!(
            (index, sub),
            (od::CONSUMER_HEARTBEAT, 1)
                | (od::PRODUCER_HEARTBEAT, 0)
                | (od::CONTROLWORD, 0)
                | (od::MODES_OF_OPERATION, 0)
                | (od::FOLLOWING_ERROR_WINDOW, 0)
                | (od::TARGET_POSITION, 0)
                | (od::SOFTWARE_POSITION_LIMIT, 1)
                | (od::SOFTWARE_POSITION_LIMIT, 2)
                | (TPDO2_COMMUNICATION, 2)
                | (TARGET_TORQUE, 0)
        );
        if !writable {
            return Err(sdo_abort::READ_ONLY);
        }
        if data.len() != current.len() {
            return Err(sdo_abort::LENGTH_MISMATCH);
        }
        let u16v = || u16::from_le_bytes([data[0], data[1]]);
        let u32v = || u32::from_le_bytes([data[0], data[1], data[2], data[3]]);
        let i32v = || i32::from_le_bytes([data[0], data[1], data[2], data[3]]);
        let d = &mut *self.drive;
        match (index, sub) {
            (od::CONSUMER_HEARTBEAT, 1) => d.consumer = u32v(),
            (od::PRODUCER_HEARTBEAT, 0) => d.heartbeat_ms = u16v(),
            (TPDO2_COMMUNICATION, 2) => {
                // Synchronous every Nth SYNC (CiA 301 types 1–240) only.
                if !(1..=240).contains(&data[0]) {
                    return Err(sdo_abort::VALUE_RANGE);
                }
                d.tpdo2_every = data[0];
            }
            (od::CONTROLWORD, 0) => {
                let now = self.now;
                d.apply_controlword(u16v(), now, &mut self.out);
            }
            (od::MODES_OF_OPERATION, 0) => {
                let mode = data[0] as i8;
                if !matches!(mode, MODE_CSP | MODE_CST) {
                    return Err(sdo_abort::VALUE_RANGE);
                }
                // No change of mode while the motor is driven.
                if mode != d.mode
                    && matches!(
                        d.state,
                        Cia402State::OperationEnabled
                            | Cia402State::QuickStopActive
                            | Cia402State::FaultReactionActive
                    )
                {
                    return Err(ABORT_DEVICE_STATE);
                }
                d.mode = mode;
            }
            (TARGET_TORQUE, 0) => {
                let v = i16::from_le_bytes([data[0], data[1]]);
                let max = d.spec.peak_torque / d.spec.rated_torque * 1000.0;
                if f64::from(v).abs() > max {
                    return Err(sdo_abort::VALUE_RANGE);
                }
                d.torque_written = v;
            }
            (od::FOLLOWING_ERROR_WINDOW, 0) => {
                let v = u32v();
                if v == 0 || v > COUNTS_PER_REV as u32 {
                    return Err(sdo_abort::VALUE_RANGE);
                }
                d.following_window = v;
            }
            (od::TARGET_POSITION, 0) => {
                let v = i32v();
                if v < d.limits.0 || v > d.limits.1 {
                    return Err(sdo_abort::VALUE_RANGE);
                }
                if d.state == Cia402State::OperationEnabled {
                    d.set_target(v);
                }
            }
            (od::SOFTWARE_POSITION_LIMIT, s) => {
                let v = i32v();
                let (lo, hi) = (rad_to_counts(d.spec.lower), rad_to_counts(d.spec.upper));
                // Limits may be narrowed, never widened past the module's travel.
                if v < lo || v > hi || (s == 1 && v > d.limits.1) || (s == 2 && v < d.limits.0) {
                    return Err(sdo_abort::VALUE_RANGE);
                }
                if s == 1 {
                    d.limits.0 = v;
                } else {
                    d.limits.1 = v;
                }
            }
            _ => return Err(sdo_abort::READ_ONLY),
        }
        Ok(())
    }
}

/// TPDO2 mapping record (0x1A01).
const TPDO2_MAPPING: u16 = 0x1A01;
/// Target torque (0x6071), i16 in ‰ of the rated torque (0x6076), for CST.
const TARGET_TORQUE: u16 = 0x6071;
/// SDO abort: the data cannot be stored because of the device's present state (CiA 301).
const ABORT_DEVICE_STATE: u32 = 0x0800_0022;
/// TPDO1 communication parameters (0x1800): COB-ID and transmission type (1, every SYNC).
const TPDO1_COMMUNICATION: u16 = 0x1800;
/// TPDO2 communication parameters (0x1801): COB-ID and transmission type (writable).
const TPDO2_COMMUNICATION: u16 = 0x1801;

/// Every object index the dictionary holds, to tell "no sub-index" from "no object".
const OBJECTS: &[u16] = &[
    od::DEVICE_TYPE,
    od::ERROR_REGISTER,
    od::DEVICE_NAME,
    od::CONSUMER_HEARTBEAT,
    od::PRODUCER_HEARTBEAT,
    od::IDENTITY,
    od::RPDO1_MAPPING,
    od::TPDO1_MAPPING,
    TPDO2_MAPPING,
    TPDO1_COMMUNICATION,
    TPDO2_COMMUNICATION,
    TARGET_TORQUE,
    od::MODULE,
    od::ERROR_CODE,
    od::CONTROLWORD,
    od::STATUSWORD,
    od::MODES_OF_OPERATION,
    od::MODES_OF_OPERATION_DISPLAY,
    od::POSITION_ACTUAL,
    od::FOLLOWING_ERROR_WINDOW,
    od::VELOCITY_ACTUAL,
    od::RATED_TORQUE,
    od::TORQUE_ACTUAL,
    od::TARGET_POSITION,
    od::SOFTWARE_POSITION_LIMIT,
    od::ENCODER_RESOLUTION,
    od::GEAR_RATIO,
];

#[cfg(test)]
mod tests {
    use super::*;
    use proto::canopen::{SdoRequest, SdoResponse};

    fn spec() -> DriveSpec {
        DriveSpec {
            node: 2,
            kind: ModuleKind::Swing,
            size: 110,
            serial: 42,
            gear_ratio: 160.0,
            rated_torque: 90.0,
            peak_torque: 160.0,
            max_speed: 1.57,
            lower: -3.0,
            upper: 3.0,
            inertia: 1.0,
            rpdo_timeout_us: 20_000,
        }
    }

    /// A drive on a bench: frames in, frames out, time in µs.
    struct Bench {
        drive: Drive,
        now: Micros,
        out: Vec<CanFrame>,
        sense: Sense,
    }

    impl Bench {
        fn new() -> Bench {
            let mut b = Bench {
                drive: Drive::new(spec()),
                now: 0,
                out: Vec::new(),
                sense: Sense {
                    counts: 1000,
                    brake_engaged: true,
                    ..Sense::default()
                },
            };
            b.drive.step(0, 0.0, b.sense, &mut Vec::new());
            b.drive.boot(0, &mut b.out);
            b
        }

        fn frame(&mut self, f: CanFrame) -> Vec<CanFrame> {
            self.out.clear();
            self.drive.on_frame(&f, self.now, &mut self.out);
            self.out.clone()
        }

        fn cycle(&mut self, cw: u16, target: i32) -> Vec<CanFrame> {
            let node = self.drive.node();
            self.frame(
                Rpdo1 {
                    controlword: cw,
                    target_position: target,
                }
                .frame(node),
            );
            let mut out = self.advance(2_000);
            out.extend(self.frame(proto::canopen::sync_frame()));
            out
        }

        fn advance(&mut self, us: Micros) -> Vec<CanFrame> {
            let mut out = Vec::new();
            let end = self.now + us;
            while self.now < end {
                self.now += 500;
                self.drive.step(self.now, 0.0005, self.sense, &mut out);
            }
            out
        }

        fn enable(&mut self) {
            self.frame(NmtCommand::Start.frame(0));
            for cw in [0x06, 0x07, 0x0F] {
                self.cycle(cw, 0);
            }
            assert_eq!(self.drive.state(), Cia402State::OperationEnabled);
        }

        fn sdo(&mut self, r: SdoRequest) -> SdoResponse {
            let f = r.frame(self.drive.node()).unwrap();
            let out = self.frame(f);
            SdoResponse::decode(&out[0]).unwrap()
        }
    }

    fn emcy_codes(frames: &[CanFrame]) -> Vec<u16> {
        frames
            .iter()
            .filter(|f| matches!(Cob::of(f), Cob::Emcy(_)))
            .map(|f| Emcy::decode(f).unwrap().error_code)
            .collect()
    }

    #[test]
    fn boots_pre_operational_and_sends_boot_up() {
        let b = Bench::new();
        assert_eq!(b.out.len(), 1);
        assert_eq!(b.out[0].can_id, 0x702);
        assert_eq!(b.out[0].payload(), &[0x00]);
        assert_eq!(b.drive.nmt(), NmtState::PreOperational);
        assert_eq!(b.drive.state(), Cia402State::SwitchOnDisabled);
    }

    #[test]
    fn nmt_addresses_this_node_or_all_and_pdos_need_operational() {
        let mut b = Bench::new();
        assert!(
            b.frame(proto::canopen::sync_frame()).is_empty(),
            "no TPDO in pre-operational"
        );
        b.frame(NmtCommand::Start.frame(3));
        assert_eq!(b.drive.nmt(), NmtState::PreOperational);
        b.frame(NmtCommand::Start.frame(2));
        assert_eq!(b.drive.nmt(), NmtState::Operational);
        let tpdo = b.frame(proto::canopen::sync_frame());
        assert_eq!(tpdo[0].can_id, 0x182);
        // Switch on disabled (0x40) and remote (0x200); position 1000; torque 0.
        assert_eq!(tpdo[0].payload(), &[0x40, 0x02, 0xE8, 0x03, 0, 0, 0, 0]);
        b.frame(NmtCommand::Stop.frame(0));
        assert_eq!(b.drive.nmt(), NmtState::Stopped);
        let hb = b.advance(100_000);
        assert_eq!(
            hb.last().unwrap().payload(),
            &[0x04],
            "heartbeat says stopped"
        );
    }

    #[test]
    fn heartbeat_follows_0x1017() {
        let mut b = Bench::new();
        let hb = b.advance(1_000_000);
        assert_eq!(hb.len(), 10);
        assert!(hb
            .iter()
            .all(|f| f.can_id == 0x702 && f.payload() == [0x7F]));
        let r = b.sdo(SdoRequest::Download {
            index: 0x1017,
            sub: 0,
            data: 50u16.to_le_bytes().to_vec(),
        });
        assert_eq!(
            r,
            SdoResponse::Download {
                index: 0x1017,
                sub: 0
            }
        );
        assert_eq!(b.advance(1_000_000).len(), 20);
    }

    #[test]
    fn enable_sequence_walks_the_state_machine_and_latches_target() {
        let mut b = Bench::new();
        b.frame(NmtCommand::Start.frame(0));
        let sw = |f: &[CanFrame]| {
            let tpdo = f.iter().find(|f| f.can_id == 0x182).unwrap();
            Tpdo1::decode(tpdo).unwrap().statusword
        };
        assert_eq!(sw(&b.cycle(0x06, 0)), 0x0231);
        assert_eq!(sw(&b.cycle(0x07, 0)), 0x0233);
        let enabled = sw(&b.cycle(0x0F, -50_000));
        assert_eq!(enabled & 0x6F, 0x27);
        assert_ne!(enabled & Statusword::FOLLOWING_TARGET, 0);
        // The stale target of the enabling RPDO was not taken: the target is the actual position.
        let r = b.sdo(SdoRequest::Upload {
            index: 0x607A,
            sub: 0,
        });
        assert_eq!(
            r,
            SdoResponse::Upload {
                index: 0x607A,
                sub: 0,
                data: 1000i32.to_le_bytes().to_vec()
            }
        );
        let a = b.drive.step(b.now + 500, 0.0005, b.sense, &mut Vec::new());
        assert!(!a.brake, "the brake opens in operation enabled");
    }

    /// What is done to a drive in one row of the transition table.
    #[derive(Debug, Clone, Copy)]
    enum Stimulus {
        /// Power on: the drive object is created and initialises.
        PowerOn,
        /// Initialisation completes: the boot.
        Boot,
        /// Controlwords, one per SYNC (RPDO1), the last one the row's command.
        Controlwords(&'static [u16]),
        /// A fault (overtemperature) appears.
        Fault,
        /// The fault reaction completes: the brake holds and a plant step runs.
        ReactionDone,
        /// Fault reset (0x80) in Fault, its bit 7 already high in the
        /// controlword before the fault (enabled with 0x8F): no rising edge.
        ResetHeldHigh,
    }

    /// A bench whose drive is in `state`, reached the way a master reaches it.
    fn bench_in(state: Cia402State) -> Bench {
        use Cia402State as S;
        let mut b = Bench::new();
        b.frame(NmtCommand::Start.frame(0));
        let walk: &[u16] = match state {
            S::SwitchOnDisabled => &[],
            S::ReadyToSwitchOn => &[0x06],
            S::SwitchedOn => &[0x06, 0x07],
            S::OperationEnabled | S::FaultReactionActive | S::Fault => &[0x06, 0x07, 0x0F],
            S::QuickStopActive => &[0x06, 0x07, 0x0F, 0x02],
            S::NotReadyToSwitchOn => unreachable!("before the boot: see PowerOn"),
        };
        for cw in walk {
            b.cycle(*cw, 1000);
        }
        if matches!(state, S::FaultReactionActive | S::Fault) {
            b.sense.brake_engaged = false;
            b.drive
                .set_condition(Condition::Overtemperature, true, b.now, &mut Vec::new());
            b.drive
                .set_condition(Condition::Overtemperature, false, b.now, &mut Vec::new());
        }
        if state == S::Fault {
            b.sense.brake_engaged = true;
            b.advance(500);
        }
        assert_eq!(b.drive.state(), state, "bench_in({state:?})");
        b
    }

    /// The statusword pattern of each state, as CiA 402 tabulates it: (mask, value) of bits 0–6.
    fn statusword_pattern(state: Cia402State) -> (u16, u16) {
        use Cia402State as S;
        match state {
            S::NotReadyToSwitchOn => (0x4F, 0x00),
            S::SwitchOnDisabled => (0x4F, 0x40),
            S::ReadyToSwitchOn => (0x6F, 0x21),
            S::SwitchedOn => (0x6F, 0x23),
            S::OperationEnabled => (0x6F, 0x27),
            S::QuickStopActive => (0x6F, 0x07),
            S::FaultReactionActive => (0x4F, 0x0F),
            S::Fault => (0x4F, 0x08),
        }
    }

    #[test]
    fn transitions_follow_the_cia402_table() {
        use Cia402State as S;
        use Stimulus::*;
        // CiA 402's power state machine, one row per transition (its number
        // from the profile, None for a command that must change nothing),
        // from state, stimulus, to state. Controlwords: 0x06 shutdown, 0x07
        // switch on / disable operation, 0x0F enable operation, 0x00 disable
        // voltage, 0x02 quick stop, 0x80 fault reset (rising edge of bit 7).
        #[rustfmt::skip]
        let table: &[(Option<u8>, S, Stimulus, S)] = &[
            (Some(0),  S::NotReadyToSwitchOn,  PowerOn,                       S::NotReadyToSwitchOn),
            (Some(1),  S::NotReadyToSwitchOn,  Boot,                          S::SwitchOnDisabled),
            (Some(2),  S::SwitchOnDisabled,    Controlwords(&[0x06]),         S::ReadyToSwitchOn),
            (Some(3),  S::ReadyToSwitchOn,     Controlwords(&[0x07]),         S::SwitchedOn),
            (Some(4),  S::SwitchedOn,          Controlwords(&[0x0F]),         S::OperationEnabled),
            (Some(5),  S::OperationEnabled,    Controlwords(&[0x07]),         S::SwitchedOn),
            (Some(6),  S::SwitchedOn,          Controlwords(&[0x06]),         S::ReadyToSwitchOn),
            (Some(7),  S::ReadyToSwitchOn,     Controlwords(&[0x00]),         S::SwitchOnDisabled),
            (Some(7),  S::ReadyToSwitchOn,     Controlwords(&[0x02]),         S::SwitchOnDisabled),
            (Some(8),  S::OperationEnabled,    Controlwords(&[0x06]),         S::ReadyToSwitchOn),
            (Some(9),  S::OperationEnabled,    Controlwords(&[0x00]),         S::SwitchOnDisabled),
            (Some(10), S::SwitchedOn,          Controlwords(&[0x00]),         S::SwitchOnDisabled),
            (Some(10), S::SwitchedOn,          Controlwords(&[0x02]),         S::SwitchOnDisabled),
            (Some(11), S::OperationEnabled,    Controlwords(&[0x02]),         S::QuickStopActive),
            (Some(12), S::QuickStopActive,     Controlwords(&[0x00]),         S::SwitchOnDisabled),
            // With nothing to stop (power stage off) the reaction is over at
            // once: 13 and 14 in one step.
            (Some(13), S::SwitchOnDisabled,    Fault,                         S::Fault),
            (Some(13), S::SwitchedOn,          Fault,                         S::Fault),
            (Some(13), S::OperationEnabled,    Fault,                         S::FaultReactionActive),
            (Some(13), S::QuickStopActive,     Fault,                         S::FaultReactionActive),
            (Some(14), S::FaultReactionActive, ReactionDone,                  S::Fault),
            (Some(15), S::Fault,               Controlwords(&[0x00, 0x80]),   S::SwitchOnDisabled),
            (Some(15), S::Fault,               Controlwords(&[0x80]),         S::SwitchOnDisabled),
            // Commands that do not apply in the state change nothing.
            (None,     S::SwitchOnDisabled,    Controlwords(&[0x07]),         S::SwitchOnDisabled),
            (None,     S::SwitchOnDisabled,    Controlwords(&[0x0F]),         S::SwitchOnDisabled),
            (None,     S::SwitchOnDisabled,    Controlwords(&[0x02]),         S::SwitchOnDisabled),
            (None,     S::ReadyToSwitchOn,     Controlwords(&[0x0F]),         S::ReadyToSwitchOn),
            (None,     S::ReadyToSwitchOn,     Controlwords(&[0x06]),         S::ReadyToSwitchOn),
            (None,     S::SwitchedOn,          Controlwords(&[0x07]),         S::SwitchedOn),
            (None,     S::OperationEnabled,    Controlwords(&[0x0F]),         S::OperationEnabled),
            // 16 (quick stop active → operation enabled) is not offered: after a
            // quick stop nothing resumes without the whole enable sequence.
            (None,     S::QuickStopActive,     Controlwords(&[0x0F]),         S::QuickStopActive),
            (None,     S::QuickStopActive,     Controlwords(&[0x06]),         S::QuickStopActive),
            (None,     S::QuickStopActive,     Controlwords(&[0x07]),         S::QuickStopActive),
            (None,     S::QuickStopActive,     Controlwords(&[0x02]),         S::QuickStopActive),
            (None,     S::Fault,               Controlwords(&[0x06, 0x07, 0x0F, 0x00]), S::Fault),
            // Fault reset acts on the rising edge only, and not while the cause lasts.
            (None,     S::Fault,               ResetHeldHigh,                 S::Fault),
            (None,     S::FaultReactionActive, Controlwords(&[0x80]),         S::FaultReactionActive),
        ];
        for &(number, from, stimulus, to) in table {
            let what = format!("transition {number:?}: {from:?} + {stimulus:?}");
            let (drive, frames) = match stimulus {
                PowerOn => {
                    let d = Drive::new(spec());
                    assert!(!d.booted(), "{what}: no boot-up before initialisation");
                    (d, Vec::new())
                }
                Boot => {
                    let mut d = Drive::new(spec());
                    let mut out = Vec::new();
                    d.boot(0, &mut out);
                    assert_eq!(out[0].payload(), &[0x00], "{what}: boot-up message");
                    (d, out)
                }
                Controlwords(words) => {
                    let mut b = bench_in(from);
                    let mut frames = Vec::new();
                    for w in words {
                        frames = b.cycle(*w, 1000);
                    }
                    // The TPDO1 of the SYNC that applied the command carries the new state.
                    let tpdo = frames
                        .iter()
                        .find(|f| f.can_id == 0x182)
                        .unwrap_or_else(|| panic!("{what}: a TPDO1 at the SYNC"));
                    let sw = Tpdo1::decode(tpdo).unwrap().statusword;
                    assert_eq!(sw, b.drive.statusword().0, "{what}: TPDO1 statusword");
                    (b.drive, frames)
                }
                Fault => {
                    let mut b = bench_in(from);
                    b.sense.brake_engaged =
                        from != S::OperationEnabled && from != S::QuickStopActive;
                    let mut out = Vec::new();
                    b.drive
                        .set_condition(Condition::Overtemperature, true, b.now, &mut out);
                    assert_eq!(
                        emcy_codes(&out),
                        vec![emcy_code::OVERTEMPERATURE],
                        "{what}: EMCY with the fault's code"
                    );
                    (b.drive, out)
                }
                ReactionDone => {
                    let mut b = bench_in(from);
                    b.sense.brake_engaged = true;
                    let out = b.advance(500);
                    (b.drive, out)
                }
                ResetHeldHigh => {
                    let mut b = Bench::new();
                    b.frame(NmtCommand::Start.frame(0));
                    for cw in [0x06, 0x07, 0x8F] {
                        b.cycle(cw, 1000);
                    }
                    assert_eq!(b.drive.state(), S::OperationEnabled, "{what}: 0x8F enables");
                    b.drive
                        .set_condition(Condition::Overtemperature, true, b.now, &mut Vec::new());
                    b.drive.set_condition(
                        Condition::Overtemperature,
                        false,
                        b.now,
                        &mut Vec::new(),
                    );
                    b.advance(500);
                    assert_eq!(b.drive.state(), from, "{what}");
                    let out = b.cycle(0x80, 1000);
                    (b.drive, out)
                }
            };
            assert_eq!(drive.state(), to, "{what}");
            let sw = drive.statusword().0;
            let (mask, value) = statusword_pattern(to);
            assert_eq!(sw & mask, value, "{what}: statusword {sw:#06x}");
            assert_ne!(sw & Statusword::REMOTE, 0, "{what}: remote (bit 9)");
            let voltage = matches!(
                to,
                S::ReadyToSwitchOn
                    | S::SwitchedOn
                    | S::OperationEnabled
                    | S::QuickStopActive
                    | S::FaultReactionActive
            );
            assert_eq!(
                sw & Statusword::VOLTAGE_ENABLED != 0,
                voltage,
                "{what}: voltage enabled (bit 4) in {sw:#06x}"
            );
            if to == S::SwitchOnDisabled && from == S::Fault {
                assert_eq!(
                    emcy_codes(&frames),
                    vec![emcy_code::NO_ERROR],
                    "{what}: the reset clears the error with an EMCY 0000"
                );
                assert_eq!(drive.error_code(), 0, "{what}: 0x603F cleared");
            }
        }
    }

    #[test]
    fn rpdo_timeout_quick_stops_brakes_and_never_resumes_by_itself() {
        let mut b = Bench::new();
        b.enable();
        b.sense.brake_engaged = false;
        let out = b.advance(25_000);
        assert_eq!(b.drive.state(), Cia402State::QuickStopActive);
        assert_eq!(emcy_codes(&out), vec![emcy_code::RPDO_TIMEOUT]);
        let emcy = out.iter().find(|f| f.can_id == 0x82).unwrap();
        assert_eq!(emcy.payload()[..3], [0x50, 0x82, 0x11]);
        let a = b.drive.step(b.now + 500, 0.0005, b.sense, &mut Vec::new());
        assert!(a.brake);
        // The master comes back still asking for enable: nothing moves.
        b.cycle(0x0F, 1000);
        b.cycle(0x0F, 1000);
        assert_eq!(b.drive.state(), Cia402State::QuickStopActive);
        let out = b.cycle(0x00, 1000);
        assert_eq!(b.drive.state(), Cia402State::SwitchOnDisabled);
        assert_eq!(emcy_codes(&out), vec![emcy_code::NO_ERROR]);
        for cw in [0x06, 0x07, 0x0F] {
            b.cycle(cw, 1000);
        }
        assert_eq!(b.drive.state(), Cia402State::OperationEnabled);
    }

    #[test]
    fn master_heartbeat_loss_quick_stops() {
        let mut b = Bench::new();
        b.enable();
        // One heartbeat, then SYNC and RPDO1 keep coming but the heartbeat does not.
        b.frame(NmtState::Operational.heartbeat(MASTER_NODE));
        let mut emcys = Vec::new();
        for _ in 0..140 {
            emcys.extend(emcy_codes(&b.cycle(0x0F, 1000)));
        }
        assert_eq!(
            b.drive.state(),
            Cia402State::OperationEnabled,
            "280 ms is within 300 ms"
        );
        for _ in 0..20 {
            emcys.extend(emcy_codes(&b.cycle(0x0F, 1000)));
        }
        assert_eq!(b.drive.state(), Cia402State::QuickStopActive);
        assert_eq!(b.drive.error_code(), emcy_code::HEARTBEAT);
        assert_eq!(emcys, vec![emcy_code::HEARTBEAT]);
    }

    #[test]
    fn a_fault_reacts_then_faults_and_resets_only_on_a_rising_edge_without_cause() {
        let mut b = Bench::new();
        b.enable();
        b.sense.brake_engaged = false;
        let mut out = Vec::new();
        b.drive
            .set_condition(Condition::Overtemperature, true, b.now, &mut out);
        assert_eq!(emcy_codes(&out), vec![emcy_code::OVERTEMPERATURE]);
        assert_eq!(b.drive.state(), Cia402State::FaultReactionActive);
        b.sense.brake_engaged = true;
        b.cycle(0x0F, 1000);
        assert_eq!(b.drive.state(), Cia402State::Fault);
        let out = b.cycle(0x80, 1000);
        assert_eq!(
            b.drive.state(),
            Cia402State::Fault,
            "the cause is still there"
        );
        assert_eq!(emcy_codes(&out), vec![emcy_code::OVERTEMPERATURE]);
        b.drive
            .set_condition(Condition::Overtemperature, false, b.now, &mut Vec::new());
        b.cycle(0x80, 1000);
        assert_eq!(
            b.drive.state(),
            Cia402State::Fault,
            "bit 7 held high is no edge"
        );
        b.cycle(0x00, 1000);
        let out = b.cycle(0x80, 1000);
        assert_eq!(b.drive.state(), Cia402State::SwitchOnDisabled);
        assert_eq!(emcy_codes(&out), vec![emcy_code::NO_ERROR]);
    }

    #[test]
    fn power_loss_cuts_torque_at_once() {
        let mut b = Bench::new();
        b.enable();
        b.sense.brake_engaged = false;
        let mut out = Vec::new();
        b.drive
            .set_condition(Condition::PowerLoss, true, b.now, &mut out);
        assert_eq!(emcy_codes(&out), vec![emcy_code::UNDERVOLTAGE]);
        let a = b.drive.step(b.now + 500, 0.0005, b.sense, &mut Vec::new());
        assert_eq!(
            a,
            Actuation {
                torque: 0.0,
                brake: true
            }
        );
        assert_eq!(b.drive.statusword().0 & Statusword::VOLTAGE_ENABLED, 0);
    }

    #[test]
    fn object_dictionary_answers_and_aborts_at_byte_level() {
        let mut b = Bench::new();
        let up = |b: &mut Bench, index, sub| b.sdo(SdoRequest::Upload { index, sub });
        assert_eq!(
            up(&mut b, 0x1000, 0),
            SdoResponse::Upload {
                index: 0x1000,
                sub: 0,
                data: vec![0x92, 0x01, 0x02, 0x00]
            }
        );
        assert_eq!(
            up(&mut b, 0x1018, 2),
            SdoResponse::Upload {
                index: 0x1018,
                sub: 2,
                data: 110u32.to_le_bytes().to_vec()
            }
        );
        assert_eq!(
            up(&mut b, 0x2000, 1),
            SdoResponse::Upload {
                index: 0x2000,
                sub: 1,
                data: vec![1]
            }
        );
        assert_eq!(
            up(&mut b, 0x1008, 0),
            SdoResponse::UploadInitiate {
                index: 0x1008,
                sub: 0,
                size: 17
            }
        );
        let abort = |index, sub, code| SdoResponse::Abort { index, sub, code };
        assert_eq!(
            up(&mut b, 0x1234, 0),
            abort(0x1234, 0, sdo_abort::NO_OBJECT)
        );
        assert_eq!(
            up(&mut b, 0x1018, 9),
            abort(0x1018, 9, sdo_abort::NO_SUB_INDEX)
        );
        let write = |b: &mut Bench, index, sub, data: Vec<u8>| {
            b.sdo(SdoRequest::Download { index, sub, data })
        };
        assert_eq!(
            write(&mut b, 0x6041, 0, vec![0, 0]),
            abort(0x6041, 0, sdo_abort::READ_ONLY)
        );
        assert_eq!(
            write(&mut b, 0x6060, 0, vec![1]),
            abort(0x6060, 0, sdo_abort::VALUE_RANGE)
        );
        assert_eq!(
            write(&mut b, 0x6060, 0, vec![8]),
            SdoResponse::Download {
                index: 0x6060,
                sub: 0
            }
        );
        assert_eq!(
            write(&mut b, 0x1017, 0, vec![1]),
            abort(0x1017, 0, sdo_abort::LENGTH_MISMATCH)
        );
        let beyond = rad_to_counts(3.5).to_le_bytes().to_vec();
        assert_eq!(
            write(&mut b, 0x607D, 2, beyond),
            abort(0x607D, 2, sdo_abort::VALUE_RANGE)
        );
        // A controlword written by SDO acts at once.
        assert_eq!(
            write(&mut b, 0x6040, 0, vec![0x06, 0]),
            SdoResponse::Download {
                index: 0x6040,
                sub: 0
            }
        );
        assert_eq!(b.drive.state(), Cia402State::ReadyToSwitchOn);
        assert_eq!(
            up(&mut b, 0x6091, 1),
            SdoResponse::Upload {
                index: 0x6091,
                sub: 1,
                data: 160u32.to_le_bytes().to_vec()
            }
        );
    }

    #[test]
    fn wrong_length_rpdo_is_ignored_and_counted() {
        let mut b = Bench::new();
        b.enable();
        let bad = CanFrame::new(0x202, &[0x00, 0x00, 0x01]).unwrap();
        b.frame(bad);
        b.advance(2_000);
        b.frame(proto::canopen::sync_frame());
        assert_eq!(b.drive.malformed(), 1);
        assert_eq!(b.drive.state(), Cia402State::OperationEnabled);
    }

    #[test]
    fn a_joint_that_does_not_follow_faults_with_following_error() {
        let mut b = Bench::new();
        b.enable();
        b.sense.brake_engaged = false;
        // The encoder never moves while the demand runs to a target 1 rad away.
        let target = 1000 + rad_to_counts(1.0);
        let mut emcys = Vec::new();
        for _ in 0..150 {
            emcys.extend(emcy_codes(&b.cycle(0x0F, target)));
        }
        assert_eq!(b.drive.trip(), Some(Trip::FollowingError));
        assert!(matches!(
            b.drive.state(),
            Cia402State::FaultReactionActive | Cia402State::Fault
        ));
        assert_eq!(emcys, vec![emcy_code::FOLLOWING_ERROR]);
        b.sense.brake_engaged = true;
        b.advance(1_000);
        assert_eq!(b.drive.state(), Cia402State::Fault);
        assert!(b.drive.statusword().0 & Statusword::FAULT != 0);
    }

    #[test]
    fn tpdo2_goes_out_on_every_nth_sync_in_the_phase_of_the_node() {
        let mut b = Bench::new();
        b.frame(NmtCommand::Start.frame(0));
        let tpdo2_syncs = |b: &mut Bench, n: u32| -> Vec<u32> {
            let mut at = Vec::new();
            for k in 1..=n {
                let out = b.frame(proto::canopen::sync_frame());
                for f in &out {
                    if let Cob::Tpdo2(2) = Cob::of(f) {
                        at.push(k);
                        assert_eq!(Tpdo2::decode(f).unwrap().error_code, 0);
                    }
                }
            }
            at
        };
        // Node 2, every 10th: SYNCs 8, 18, 28 (count + node id a multiple of 10).
        assert_eq!(tpdo2_syncs(&mut b, 30), vec![8, 18, 28]);
        // The master sets every 50th (0x1801 sub 2).
        let r = b.sdo(SdoRequest::Download {
            index: 0x1801,
            sub: 2,
            data: vec![50],
        });
        assert_eq!(
            r,
            SdoResponse::Download {
                index: 0x1801,
                sub: 2
            }
        );
        assert_eq!(tpdo2_syncs(&mut b, 100), vec![18, 68]);
        for bad in [0u8, 241, 255] {
            let r = b.sdo(SdoRequest::Download {
                index: 0x1801,
                sub: 2,
                data: vec![bad],
            });
            assert_eq!(
                r,
                SdoResponse::Abort {
                    index: 0x1801,
                    sub: 2,
                    code: sdo_abort::VALUE_RANGE
                },
                "transmission type {bad}"
            );
        }
        let r = b.sdo(SdoRequest::Upload {
            index: 0x1801,
            sub: 1,
        });
        assert_eq!(
            r,
            SdoResponse::Upload {
                index: 0x1801,
                sub: 1,
                data: 0x282u32.to_le_bytes().to_vec()
            }
        );
    }

    /// How cycle `k` of [`ramp_under`] goes: µs until its SYNC, whether its
    /// RPDO1 and its SYNC reach the drive.
    type CycleFate = fn(u32) -> (Micros, bool, bool);

    /// The largest acceleration of the demand, rad/s², on a steady ramp
    /// (0.24 rad/s) with the bus's timing disturbed as `fate` says: its share
    /// of the motor's torque is inertia × acceleration, which the torque disc
    /// reads.
    fn ramp_under(fate: CycleFate) -> f64 {
        let mut b = Bench::new();
        b.enable();
        b.advance(super::BRAKE_DELAY_US);
        let step = 40; // counts per 2 ms cycle
        let mut target = 1000;
        let (mut worst, mut before): (f64, f64) = (0.0, 0.0);
        // 260 ms: within the master heartbeat's timeout, which this bench does not feed.
        for k in 0..130 {
            target += step;
            let (wait, rpdo, sync) = fate(k);
            if rpdo {
                let node = b.drive.node();
                b.frame(
                    Rpdo1 {
                        controlword: 0x0F,
                        target_position: target,
                    }
                    .frame(node),
                );
            }
            let end = b.now + wait;
            while b.now < end {
                b.now += 500;
                b.drive.step(b.now, 0.0005, b.sense, &mut Vec::new());
                // A joint that follows its demand exactly.
                b.sense.counts = rad_to_counts(b.drive.servo.demand);
                let v = b.drive.servo.demand_velocity;
                if k > 50 {
                    worst = worst.max(((v - before) / 0.0005).abs());
                }
                before = v;
            }
            if sync {
                b.frame(proto::canopen::sync_frame());
            }
        }
        worst
    }

    #[test]
    fn a_late_or_lost_sync_or_rpdo_does_not_kick_the_interpolation() {
        // The drive interpolates on its own cycle grid, locked to the SYNCs,
        // and goes on at the segment's speed for a period when a SYNC or an
        // RPDO1 does not come in time. Interpolating from the SYNC's arrival
        // over the last interval ran the segment after a late SYNC in the
        // 0.5 ms left: the demand accelerated at its limit (31.4 rad/s²
        // here), a kick of the motor the disc read. So did a period
        // estimate that took in late intervals and left out early ones
        // (SYNCs a plant step late now and then). Now: 2.1 rad/s² after the
        // late SYNC, 0.9 for the steps, 0 for the rest.
        let fates: [(&str, CycleFate); 5] = [
            ("steady", |_| (2_000, true, true)),
            ("SYNC 1.5 ms late", |k| match k {
                100 => (3_500, true, true),
                101 => (500, true, true),
                _ => (2_000, true, true),
            }),
            ("SYNC lost", |k| (2_000, true, k != 100)),
            ("RPDO1 lost", |k| (2_000, k != 100, true)),
            ("SYNCs a step late now and then", |k| match k % 7 {
                3 => (2_500, true, true),
                4 => (1_500, true, true),
                _ => (2_000, true, true),
            }),
        ];
        for (name, fate) in fates {
            let a = ramp_under(fate);
            assert!(a < 3.0, "{name}: the demand accelerates at {a:.2} rad/s²");
        }
    }

    #[test]
    fn a_sync_is_sampled_at_its_instant_on_the_drive_clock_however_late_it_comes() {
        // The joint turns at a steady 0.5 rad/s; each TPDO1 must read where
        // it was at its SYNC's instant on the grid, 2 ms apart. drive-sim's
        // service once kept a second clock for the sampling that rounded the
        // time since the last SYNC to whole periods: a SYNC over half a
        // period late was taken for the next and sampled a period on, 83
        // counts here, which master-pc's observer read as a torque spike.
        let mut b = Bench::new();
        b.enable();
        let node = b.drive.node();
        let start = b.now as f64;
        let speed = 0.5;
        let at = move |t: f64| rad_to_counts(speed * (t - start) * 1e-6) + 1000;
        let base = b.sense;
        let mut worst = 0;
        // 240 ms: within the master heartbeat's timeout, which this bench does not feed.
        for k in 1..=120u32 {
            let grid = start + f64::from(k) * 2_000.0;
            let late = match k {
                90 => 1_300.0,
                100 => 1_900.0,
                110 => 700.0,
                _ => 0.0,
            };
            b.frame(
                Rpdo1 {
                    controlword: 0x0F,
                    target_position: at(grid + 2_000.0),
                }
                .frame(node),
            );
            let arrival = grid + late;
            while (b.now as f64) + 500.0 <= arrival {
                b.now += 500;
                b.sense.counts = at(b.now as f64);
                b.drive.step(b.now, 0.0005, b.sense, &mut Vec::new());
            }
            let now = b.now;
            let sense_at = |offset: f64| Sense {
                counts: at(now as f64 + offset * 1e6),
                ..base
            };
            let mut out = Vec::new();
            b.drive.on_frame_at(
                &proto::canopen::sync_frame(),
                now,
                arrival,
                Some(&sense_at),
                &mut out,
            );
            let tpdo = out
                .iter()
                .find(|f| matches!(Cob::of(f), Cob::Tpdo1(_)))
                .map(|f| Tpdo1::decode(f).unwrap())
                .expect("a TPDO1 for every SYNC");
            if k > 20 {
                let off = (tpdo.position_actual - at(grid)).abs();
                assert!(
                    off <= 3,
                    "SYNC {k}, {late} µs late: sampled {off} counts off"
                );
                worst = worst.max(off);
            }
        }
        assert!(
            worst >= 1,
            "the late SYNCs were sampled on the grid to the count"
        );
    }

    #[test]
    fn the_sync_clock_keeps_its_period_through_a_burst_and_follows_a_new_cycle() {
        let mut lock = SyncLock::default();
        for k in 0..100 {
            lock.on_sync(f64::from(k) * 2_000.0, 1);
        }
        assert!((lock.period - 2_000.0).abs() < 1.0, "{}", lock.period);
        // The plant stalled 30 ms: fifteen SYNCs come in one step, one in the
        // next, then on time. (Taking the period from the first interval
        // after a restart took 500 µs here.)
        for _ in 0..15 {
            lock.on_sync(230_000.0, 1);
            assert!((lock.period - 2_000.0).abs() < 20.0, "{}", lock.period);
        }
        lock.on_sync(230_500.0, 1);
        let mut grid = 0.0;
        for k in 116..200 {
            grid = lock.on_sync(f64::from(k) * 2_000.0, 1);
            assert!(
                (lock.period - 2_000.0).abs() < 20.0,
                "SYNC {k}: {}",
                lock.period
            );
        }
        assert!((grid - 398_000.0).abs() < 100.0, "{grid}");
        // The master starts a 1 ms cycle.
        for k in 0..40 {
            lock.on_sync(500_000.0 + f64::from(k) * 1_000.0, 1);
        }
        assert!((lock.period - 1_000.0).abs() < 10.0, "{}", lock.period);
    }

    #[test]
    fn cyclic_synchronous_torque_applies_0x6071_within_the_limits() {
        let mut b = Bench::new();
        b.frame(NmtCommand::Start.frame(0));
        b.cycle(0x06, 1000);
        b.cycle(0x07, 1000);
        let write = |b: &mut Bench, index: u16, data: Vec<u8>| {
            b.sdo(SdoRequest::Download {
                index,
                sub: 0,
                data,
            })
        };
        let abort = |index, code| SdoResponse::Abort {
            index,
            sub: 0,
            code,
        };
        assert_eq!(
            write(&mut b, 0x6060, vec![MODE_CST as u8]),
            SdoResponse::Download {
                index: 0x6060,
                sub: 0
            }
        );
        assert_eq!(
            b.sdo(SdoRequest::Upload {
                index: 0x6061,
                sub: 0
            }),
            SdoResponse::Upload {
                index: 0x6061,
                sub: 0,
                data: vec![10]
            }
        );
        // Over the peak torque (160 of 90 N·m rated: 1777 ‰): value range.
        assert_eq!(
            write(&mut b, 0x6071, 1800i16.to_le_bytes().to_vec()),
            abort(0x6071, sdo_abort::VALUE_RANGE)
        );
        // Half the rated torque, 45 N·m, taken at the next SYNC.
        write(&mut b, 0x6071, 500i16.to_le_bytes().to_vec());
        b.sense.brake_engaged = false;
        b.cycle(0x0F, 1000);
        assert_eq!(b.drive.state(), Cia402State::OperationEnabled);
        assert_eq!(
            write(&mut b, 0x6060, vec![MODE_CSP as u8]),
            abort(0x6060, ABORT_DEVICE_STATE),
            "no change of mode while enabled"
        );
        b.cycle(0x0F, 1000);
        let a = b.drive.step(b.now, 0.0005, b.sense, &mut Vec::new());
        assert_eq!(a.torque, 0.0, "no torque while the brake opens");
        b.advance(10_000);
        let a = b.drive.step(b.now + 500, 0.0005, b.sense, &mut Vec::new());
        assert!(!a.brake);
        assert!((a.torque - 45.0).abs() < 1e-9, "torque {}", a.torque);
        assert_ne!(b.drive.statusword().0 & Statusword::FOLLOWING_TARGET, 0);
        // Leaving the software limits is a quick stop with EMCY 0x8612, and the torque target is forgotten.
        b.sense.counts = b.drive.limits.1 + 10;
        let mut out = Vec::new();
        b.drive.step(b.now + 1000, 0.0005, b.sense, &mut out);
        assert_eq!(b.drive.state(), Cia402State::QuickStopActive);
        assert_eq!(emcy_codes(&out), vec![emcy_code::POSITION_LIMIT]);
        assert_eq!(b.drive.trip(), Some(Trip::PositionLimit));
        assert_eq!(
            b.sdo(SdoRequest::Upload {
                index: 0x6071,
                sub: 0
            }),
            SdoResponse::Upload {
                index: 0x6071,
                sub: 0,
                data: vec![0, 0]
            }
        );
        assert_eq!(
            write(&mut b, 0x6060, vec![3]),
            abort(0x6060, sdo_abort::VALUE_RANGE)
        );
    }

    #[test]
    fn targets_are_clamped_to_the_software_limits() {
        let mut b = Bench::new();
        b.enable();
        b.cycle(0x0F, i32::MAX);
        b.cycle(0x0F, i32::MAX);
        let r = b.sdo(SdoRequest::Upload {
            index: 0x607A,
            sub: 0,
        });
        assert_eq!(
            r,
            SdoResponse::Upload {
                index: 0x607A,
                sub: 0,
                data: rad_to_counts(3.0).to_le_bytes().to_vec()
            }
        );
        assert_ne!(b.drive.statusword().0 & Statusword::INTERNAL_LIMIT, 0);
    }
}
