//! The bus cycle's update step: from the master's setpoints and the drives' last PDOs to RPDO1s and the feedback block.
//!
//! This is a pure state machine: no I/O, no clock, no allocation. The async
//! wrapper in `master` reads the inputs, calls [`Cycle::update`] once per bus
//! cycle and writes the outputs.
//!
//! Safety rules it enforces: a trip (master watchdog, lost drive, drive fault,
//! emergency stop, joint-count mismatch) quick-stops every drive and latches
//! its fault code until a fault-reset rising edge; motion needs a fresh
//! rising edge of the enable bit after any trip and after any drive restart.

use proto::canopen::{counts_to_rad, rad_to_counts, Cia402State, Controlword, Rpdo1, Statusword};
use proto::canopen::{Tpdo1, Tpdo2};
use proto::modbus::{
    from_micro, to_micro, CommandWord, FaultCode, Feedback, JointFeedback, Setpoints, StatusWord,
    MAX_JOINTS,
};

use crate::bus_load::BusLoad;
use crate::interpolator::{Interpolator, JointLimits};

/// Cycles without a TPDO1 after which a drive counts as lost, by default.
///
/// 50 ms at 2 ms: on a real-time kernel 3–5 cycles would do, but these services
/// run on a shared, non-real-time host where a process can be descheduled for
/// tens of ms; the heartbeat (300 ms) is the backstop either way.
pub const SILENT_CYCLES: u32 = 25;
/// Heartbeat age after which a drive counts as lost, ms.
pub const HEARTBEAT_TIMEOUT_MS: u32 = 300;

/// Where the boot of the bus stands, as the cycle sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BootPhase {
    /// Resetting, waiting for boot-ups, reading identities or configuring.
    #[default]
    Booting,
    /// Every expected drive was configured and started.
    Running,
    /// Boot found something that will not go away by retrying (e.g. the wrong module).
    Failed(FaultCode),
}

/// What the cycle knows of one node at the start of a cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NodeInput {
    /// The node was configured and started by the boot; only started nodes are supervised.
    pub started: bool,
    /// Boot-ups seen from the node; a change means the drive restarted.
    pub boot_count: u32,
    /// TPDO1 received since the previous cycle (the latest, if several).
    pub tpdo1: Option<Tpdo1>,
    /// TPDO2 received since the previous cycle.
    pub tpdo2: Option<Tpdo2>,
    /// EMCY error code received since the previous cycle (0 is an error reset).
    pub emcy: Option<u16>,
    /// Age of the node's last heartbeat in ms; `None` if none was seen since it started.
    pub heartbeat_age_ms: Option<u32>,
    /// Rated torque read from 0x6076 at boot, mN·m.
    pub rated_torque_mnm: u32,
}

/// Everything the update step reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CycleInput {
    /// The master's setpoints as last written over Modbus.
    pub setpoints: Setpoints,
    /// How long ago the master wrote them, µs, from the master's sample clock
    /// (negative: this read comes before the instant the clock puts them at,
    /// an early arrival); `None` if it never did.
    pub setpoint_age_us: Option<i32>,
    /// Where the boot stands.
    pub boot: BootPhase,
    /// Nodes that answered the boot.
    pub joints_found: u16,
    /// Per node, index = joint.
    pub nodes: [NodeInput; MAX_JOINTS],
    /// Bits of every frame seen on the bus since the previous cycle.
    pub bus_bits: u64,
    /// Bus periods since the previous cycle: 1, or more when the cycle
    /// thread was late and skipped periods. The feedback's cycle counter
    /// advances by it, so that it counts bus periods, the time base the
    /// master differentiates positions on (0 counts as 1).
    pub periods: u16,
}

/// Everything the update step writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CycleOutput {
    /// RPDO1 per node, valid for the first `dof` joints.
    pub rpdo: [Rpdo1; MAX_JOINTS],
    /// Whether to send each RPDO1 (only to started nodes).
    pub send: [bool; MAX_JOINTS],
    /// The feedback block for the master.
    pub feedback: Feedback,
}

/// The cycle's memory of one drive.
#[derive(Debug, Clone, Copy, Default)]
struct NodeState {
    /// Last TPDO1 received; `None` until the first one after a (re)start.
    tpdo1: Option<Tpdo1>,
    /// Power state of the previous cycle, to act on transitions only.
    prev_state: Option<Cia402State>,
    /// Cycles since the last TPDO1, for the lost-drive check.
    silent: u32,
    /// Position of the previous cycle, to difference the velocity: the
    /// drives sample at SYNC instants one period apart, and TPDO2 (which
    /// carries the drive's own velocity) comes only every 100 ms.
    prev_position: Option<i32>,
    /// Bus periods since `prev_position` was sampled, this cycle's included.
    periods_since_sample: u32,
    /// The last velocity differenced, counts/s, kept through a cycle whose TPDO1 was lost.
    velocity_counts: f64,
    /// Last EMCY code (0 none), shown in the joint's drive error register.
    error_code: u16,
    /// Target of mode 0 (hold): the position latched when the drive became enabled, then the last commanded.
    hold_target: i32,
    /// Boot count seen last cycle, to notice a restart.
    boot_count: u32,
    /// Whether the drive is currently lost (silent or heartbeat too old).
    lost: bool,
    /// Send a fault reset (controlword bit 7) this cycle.
    reset_pulse: bool,
    /// The drive is in Operation enabled and `hold_target` was latched on entering it.
    following: bool,
}

/// The update step of the bus cycle and its supervision state.
#[derive(Debug, Clone)]
pub struct Cycle {
    /// Joints of the expected assembly, and so nodes on the bus.
    dof: usize,
    /// Bus cycle, µs, for differenced velocities and the bus load.
    period_us: u32,
    /// Cycles the master's sequence may stay unchanged while a drive is enabled.
    watchdog_cycles: u32,
    /// Cycles without a TPDO1 after which a drive counts as lost.
    silent_cycles: u32,
    /// Command word of the previous cycle, for edges. Starts with enable set so
    /// that an enable bit already high when motion-ctrl starts is not an edge.
    prev_command: CommandWord,
    /// Sequence of the previous cycle.
    last_sequence: u16,
    /// Consecutive cycles the sequence has not changed.
    frozen: u32,
    /// The latched fault (first cause wins), cleared by a fault-reset rising edge.
    fault: FaultCode,
    /// Joint that caused the latched fault, where one did.
    fault_joint: Option<usize>,
    /// A trip is latched: every drive is commanded to quick stop.
    tripped: bool,
    /// Quick stop was commanded in the previous cycle, so a drive entering
    /// Quick stop active now is obeying us, not stopping on its own.
    quick_stop_sent: bool,
    /// The master watchdog caused the latched trip (status bit 4).
    watchdog_tripped: bool,
    /// The master enabled after the last trip or restart: drives may be walked to Operation enabled.
    enable_latch: bool,
    /// The master's enable edge came while the bus was not up (a drive not
    /// yet started, or silent): it is granted once the bus is up, as long as
    /// the master holds enable and nothing trips meanwhile.
    enable_pending: bool,
    /// Cycles run (wraps), shown in feedback register 3.
    counter: u16,
    /// Per node.
    nodes: [NodeState; MAX_JOINTS],
    /// Bus load window.
    load: BusLoad,
    /// Turns the master's setpoints into one limited target per bus cycle.
    interpolator: Interpolator,
    /// Joint the interpolator's limit last started to act on.
    limited_joint: Option<usize>,
}

impl Cycle {
    /// A cycle for `dof` drives at `period_us`, tripping after `watchdog_cycles` frozen sequences.
    pub fn new(dof: usize, period_us: u32, watchdog_cycles: u32) -> Self {
        Self {
            dof: dof.min(MAX_JOINTS),
            period_us: period_us.max(1),
            watchdog_cycles: watchdog_cycles.max(1),
            silent_cycles: SILENT_CYCLES,
            prev_command: CommandWord(CommandWord::ENABLE),
            last_sequence: 0,
            frozen: 0,
            fault: FaultCode::None,
            fault_joint: None,
            tripped: false,
            quick_stop_sent: false,
            watchdog_tripped: false,
            enable_latch: false,
            enable_pending: false,
            counter: 0,
            nodes: [NodeState::default(); MAX_JOINTS],
            load: BusLoad::new(period_us),
            interpolator: Interpolator::new(
                f64::from(period_us.max(1)) * 1e-6,
                f64::from(period_us.max(1)) * 1e-6,
                [JointLimits::default(); MAX_JOINTS],
            ),
            limited_joint: None,
        }
    }

    /// The same cycle, limiting each joint to `limits` and extrapolating the
    /// master's setpoints by at most two master periods of `master_period_us`.
    pub fn with_limits(mut self, limits: [JointLimits; MAX_JOINTS], master_period_us: u32) -> Self {
        self.interpolator = Interpolator::new(
            f64::from(self.period_us) * 1e-6,
            f64::from(master_period_us) * 1e-6,
            limits,
        );
        self
    }

    /// Times the speed or acceleration limit started to act on a joint's setpoint.
    pub fn limited_events(&self) -> u64 {
        self.interpolator.limited_events()
    }

    /// The joint the limit last started to act on.
    pub fn limited_joint(&self) -> Option<usize> {
        self.limited_joint
    }

    /// The same cycle, counting a drive as lost after `cycles` cycles without a TPDO1.
    pub fn with_drive_lost_cycles(mut self, cycles: u32) -> Self {
        self.silent_cycles = cycles.max(1);
        self
    }

    /// The latched fault.
    pub fn fault(&self) -> FaultCode {
        self.fault
    }

    /// The joint the latched fault names, if any.
    pub fn fault_joint(&self) -> Option<usize> {
        self.fault_joint
    }

    /// Whether the master's enable is in force (drives may be walked to Operation enabled).
    pub fn enabled(&self) -> bool {
        self.enable_latch
    }

    /// Whether a drive is lost.
    pub fn lost(&self, joint: usize) -> bool {
        self.nodes.get(joint).is_some_and(|n| n.lost)
    }

    /// Bus load over the window, as a fraction of capacity.
    pub fn bus_load(&self) -> f64 {
        self.load.fraction()
    }

    /// Voids the master's enable, granted or pending: only a new edge enables again.
    fn void_enable(&mut self) {
        self.enable_latch = false;
        self.enable_pending = false;
    }

    /// Latches a trip: the first cause's code is kept; every drive quick stops.
    fn trip(&mut self, code: FaultCode, joint: Option<usize>) {
        if self.fault == FaultCode::None {
            self.fault = code;
            self.fault_joint = joint;
        }
        self.tripped = true;
        self.void_enable();
        if code == FaultCode::MasterWatchdog {
            self.watchdog_tripped = true;
        }
    }

    /// One bus cycle: reads `input`, writes `out`.
    pub fn update(&mut self, input: &CycleInput, out: &mut CycleOutput) {
        self.counter = self.counter.wrapping_add(input.periods.max(1));
        self.load.push(input.bus_bits);
        let sp = &input.setpoints;
        let cmd = sp.command;
        let enable_rise =
            cmd.has(CommandWord::ENABLE) && !self.prev_command.has(CommandWord::ENABLE);
        let reset_rise =
            cmd.has(CommandWord::FAULT_RESET) && !self.prev_command.has(CommandWord::FAULT_RESET);
        self.prev_command = cmd;

        // A fault reset clears the latch; conditions that still hold latch again below.
        if reset_rise {
            self.fault = FaultCode::None;
            self.fault_joint = None;
            self.tripped = false;
            self.watchdog_tripped = false;
            for n in self.nodes.iter_mut().take(self.dof) {
                let in_fault = n.tpdo1.is_some_and(|t| {
                    matches!(
                        Statusword(t.statusword).state(),
                        Cia402State::Fault | Cia402State::FaultReactionActive
                    )
                });
                n.reset_pulse = in_fault;
            }
        }

        if let BootPhase::Failed(code) = input.boot {
            self.trip(code, None);
        }

        if cmd.has(CommandWord::QUICK_STOP) {
            self.trip(FaultCode::EmergencyStop, None);
        }

        self.ingest_nodes(input);

        if !cmd.has(CommandWord::ENABLE) {
            self.void_enable();
        }

        let bus_ok = self.bus_ok(input);
        let count_matches = usize::from(sp.joint_count) == self.dof;
        if enable_rise && !cmd.has(CommandWord::QUICK_STOP) {
            if !count_matches {
                self.trip(FaultCode::JointCountMismatch, None);
            } else if self.fault == FaultCode::None {
                // Granted now if the bus is up, else once it is: an edge
                // that came while a drive was silent for a moment was lost
                // before, and the drives stayed in Ready to switch on while
                // the master waited for them with enable held.
                self.enable_pending = true;
            }
        }
        if self.enable_pending && self.fault == FaultCode::None && bus_ok {
            self.enable_latch = true;
            self.enable_pending = false;
        }
        if self.enable_latch && !count_matches {
            self.trip(FaultCode::JointCountMismatch, None);
        }

        // Master watchdog: the sequence must change every cycle while a drive is enabled.
        if sp.sequence != self.last_sequence {
            self.last_sequence = sp.sequence;
            self.frozen = 0;
        } else {
            self.frozen = self.frozen.saturating_add(1);
        }
        if self.frozen >= self.watchdog_cycles && (self.enable_latch || self.any_enabled()) {
            self.trip(FaultCode::MasterWatchdog, None);
        }

        let age_s = f64::from(input.setpoint_age_us.unwrap_or(0)) * 1e-6;
        self.command_drives(sp, age_s, out);
        self.quick_stop_sent = self.tripped;
        self.publish(input, bus_ok, out);
    }

    /// Takes in each node's PDOs, EMCYs and heartbeat age; trips on loss, faults and restarts.
    fn ingest_nodes(&mut self, input: &CycleInput) {
        for j in 0..self.dof {
            let inp = &input.nodes[j];
            let n = &mut self.nodes[j];
            if inp.boot_count != n.boot_count {
                // The drive restarted: it forgot its state, so forget ours; it is
                // only enabled again after the master's next enable edge.
                let was_moving = n.tpdo1.is_some_and(|t| {
                    Statusword(t.statusword).state() == Cia402State::OperationEnabled
                });
                *n = NodeState {
                    boot_count: inp.boot_count,
                    ..NodeState::default()
                };
                self.void_enable();
                if was_moving {
                    self.trip(FaultCode::DriveLost, Some(j));
                }
                continue;
            }
            if !inp.started {
                n.silent = 0;
                n.lost = false;
                continue;
            }
            match inp.tpdo1 {
                Some(t) => {
                    n.tpdo1 = Some(t);
                    n.silent = 0;
                }
                None => n.silent = n.silent.saturating_add(1),
            }
            // TPDO2 is the drives' diagnostic channel: its error code
            // (0x603F) repeats a fault's code should its EMCY have been lost.
            if let Some(t) = inp.tpdo2 {
                if t.error_code != 0 {
                    n.error_code = t.error_code;
                }
            }
            if let Some(code) = inp.emcy {
                n.error_code = code;
            }
            let hb_old = inp
                .heartbeat_age_ms
                .is_some_and(|a| a > HEARTBEAT_TIMEOUT_MS);
            n.lost = n.silent >= self.silent_cycles || hb_old;
            let state = n.tpdo1.map(|t| Statusword(t.statusword).state());
            let prev = n.prev_state;
            n.prev_state = state;
            let lost = n.lost;
            if lost {
                self.trip(FaultCode::DriveLost, Some(j));
                continue;
            }
            let entered = |s: Cia402State| state == Some(s) && prev != Some(s);
            if entered(Cia402State::Fault) || entered(Cia402State::FaultReactionActive) {
                self.trip(FaultCode::DriveFault, Some(j));
            } else if entered(Cia402State::QuickStopActive) && !self.quick_stop_sent {
                // The drive stopped by itself (its own watchdog, a limit): treat as its fault.
                self.trip(FaultCode::DriveFault, Some(j));
            }
        }
    }

    fn any_enabled(&self) -> bool {
        self.nodes[..self.dof].iter().any(|n| {
            n.tpdo1
                .is_some_and(|t| Statusword(t.statusword).state() == Cia402State::OperationEnabled)
        })
    }

    fn bus_ok(&self, input: &CycleInput) -> bool {
        self.dof > 0
            && input.boot == BootPhase::Running
            && input.nodes[..self.dof].iter().all(|n| n.started)
            && self.nodes[..self.dof]
                .iter()
                .all(|n| !n.lost && n.tpdo1.is_some())
    }

    /// Chooses each drive's controlword and target.
    fn command_drives(&mut self, sp: &Setpoints, age_s: f64, out: &mut CycleOutput) {
        let follow = sp.mode == 1 && !sp.command.has(CommandWord::HALT);
        for j in 0..MAX_JOINTS {
            out.send[j] = false;
        }
        for j in 0..self.dof {
            let n = &mut self.nodes[j];
            let Some(t) = n.tpdo1 else {
                continue;
            };
            let state = Statusword(t.statusword).state();
            let actual = t.position_actual;
            let controlword = if self.tripped {
                Controlword::QUICK_STOP_CMD
            } else if n.reset_pulse {
                n.reset_pulse = false;
                Controlword::FAULT_RESET_CMD
            } else if !self.enable_latch {
                match state {
                    // Leaving quick stop active takes Disable voltage (CiA 402 transition 12).
                    Cia402State::QuickStopActive | Cia402State::Fault => {
                        Controlword::DISABLE_VOLTAGE
                    }
                    _ => Controlword::SHUTDOWN,
                }
            } else {
                match state {
                    Cia402State::SwitchOnDisabled | Cia402State::NotReadyToSwitchOn => {
                        Controlword::SHUTDOWN
                    }
                    Cia402State::ReadyToSwitchOn => Controlword::SWITCH_ON_CMD,
                    Cia402State::SwitchedOn | Cia402State::OperationEnabled => {
                        Controlword::ENABLE_OPERATION_CMD
                    }
                    Cia402State::QuickStopActive
                    | Cia402State::FaultReactionActive
                    | Cia402State::Fault => Controlword::DISABLE_VOLTAGE,
                }
            };
            let target = if state == Cia402State::OperationEnabled {
                if !n.following {
                    // Entering Operation enabled: hold where the drive is, as the drive itself does.
                    n.hold_target = actual;
                    n.following = true;
                    self.interpolator.reset(j, counts_to_rad(actual));
                }
                if self.tripped {
                    // The drive quick-stops by itself; keep the last target.
                } else if follow && self.enable_latch {
                    let before = self.interpolator.limiting(j);
                    let q = self.interpolator.step(
                        j,
                        from_micro(sp.target[j]),
                        from_micro(sp.velocity_ff[j]),
                        age_s,
                    );
                    if self.interpolator.limiting(j) && !before {
                        self.limited_joint = Some(j);
                    }
                    n.hold_target = rad_to_counts(q);
                } else {
                    // Hold (mode 0, halt, enable cleared): come to rest from the
                    // commanded speed at the acceleration limit, then stay.
                    n.hold_target = rad_to_counts(self.interpolator.hold(j));
                }
                n.hold_target
            } else {
                // Not following: the target tracks the actual position so that
                // nothing stale can cause a jump when the drive is enabled.
                n.following = false;
                n.hold_target = actual;
                actual
            };
            out.rpdo[j] = Rpdo1 {
                controlword: controlword.0,
                target_position: target,
            };
            out.send[j] = true;
        }
    }

    /// Builds the feedback block.
    fn publish(&mut self, input: &CycleInput, bus_ok: bool, out: &mut CycleOutput) {
        let period_s = f64::from(self.period_us) * 1e-6;
        let mut all_enabled = self.dof > 0;
        let mut any_enabled = false;
        let mut all_reached = self.dof > 0;
        let mut any_quick_stop = false;
        let mut joints = [JointFeedback::default(); MAX_JOINTS];
        for (j, jf) in joints.iter_mut().enumerate().take(self.dof) {
            let n = &mut self.nodes[j];
            let Some(t) = n.tpdo1 else {
                all_enabled = false;
                all_reached = false;
                n.prev_position = None;
                n.velocity_counts = 0.0;
                continue;
            };
            let sw = Statusword(t.statusword);
            let state = sw.state();
            all_enabled &= state == Cia402State::OperationEnabled;
            any_enabled |= state == Cia402State::OperationEnabled;
            any_quick_stop |= state == Cia402State::QuickStopActive;
            all_reached &= t.statusword & Statusword::TARGET_REACHED != 0;
            // A new sample this cycle: the travel since the last one over the
            // bus periods between them (a lost TPDO1 or a skipped period makes
            // more than one); without one the last velocity holds.
            n.periods_since_sample = n
                .periods_since_sample
                .saturating_add(u32::from(input.periods.max(1)));
            if input.nodes[j].tpdo1.is_some() {
                n.velocity_counts = n.prev_position.map_or(0.0, |p| {
                    f64::from(t.position_actual.wrapping_sub(p))
                        / (period_s * f64::from(n.periods_since_sample))
                });
                n.prev_position = Some(t.position_actual);
                n.periods_since_sample = 0;
            }
            let velocity_counts = n.velocity_counts;
            let torque =
                i64::from(t.torque_actual) * i64::from(input.nodes[j].rated_torque_mnm) / 1000;
            *jf = JointFeedback {
                position: to_micro(counts_to_rad(t.position_actual)),
                velocity: to_micro(
                    velocity_counts * std::f64::consts::TAU / proto::canopen::COUNTS_PER_REV as f64,
                ),
                torque: torque.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32,
                drive_status: t.statusword,
                drive_error: n.error_code,
            };
        }
        let mut status = 0;
        let mut set = |bit: u16, on: bool| {
            if on {
                status |= bit;
            }
        };
        set(StatusWord::ALL_ENABLED, all_enabled);
        set(StatusWord::FAULT, self.fault != FaultCode::None);
        set(
            StatusWord::QUICK_STOP,
            self.tripped || input.setpoints.command.has(CommandWord::QUICK_STOP) || any_quick_stop,
        );
        set(StatusWord::BUS_OK, bus_ok);
        set(StatusWord::WATCHDOG, self.watchdog_tripped);
        set(StatusWord::TARGET_REACHED, all_reached);
        set(StatusWord::BRAKES_ENGAGED, !any_enabled);
        out.feedback = Feedback {
            status: StatusWord(status),
            fault: self.fault as u16,
            last_sequence: self.last_sequence,
            cycle: self.counter,
            joints_found: input.joints_found,
            bus_load: self.load.per_mille(),
            joints,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A drive reduced to its CiA 402 power state, stepping on each controlword as the profile says.
    #[derive(Clone, Copy)]
    struct TestDrive {
        state: Cia402State,
        position: i32,
    }

    impl TestDrive {
        fn apply(&mut self, rpdo: Rpdo1) {
            use proto::canopen::DeviceCommand as C;
            use Cia402State as S;
            let cmd = Controlword(rpdo.controlword).command();
            self.state = match (self.state, cmd) {
                (S::Fault, C::FaultReset) => S::SwitchOnDisabled,
                (S::Fault, _) => S::Fault,
                (_, C::DisableVoltage) => S::SwitchOnDisabled,
                (S::OperationEnabled, C::QuickStop) => S::QuickStopActive,
                (S::QuickStopActive, _) => S::QuickStopActive,
                (_, C::QuickStop) => S::SwitchOnDisabled,
                (S::SwitchOnDisabled | S::SwitchedOn | S::OperationEnabled, C::Shutdown) => {
                    S::ReadyToSwitchOn
                }
                (S::ReadyToSwitchOn, C::SwitchOn) => S::SwitchedOn,
                (S::OperationEnabled, C::SwitchOn) => S::SwitchedOn,
                (S::SwitchedOn, C::EnableOperation) => S::OperationEnabled,
                (s, _) => s,
            };
            if self.state == S::OperationEnabled {
                self.position = rpdo.target_position;
            }
        }

        fn tpdo1(&self) -> Tpdo1 {
            Tpdo1 {
                statusword: self.state.status_bits() | Statusword::REMOTE,
                position_actual: self.position,
                torque_actual: 100,
            }
        }
    }

    struct Rig {
        cycle: Cycle,
        drives: Vec<TestDrive>,
        input: CycleInput,
        out: CycleOutput,
        silent: Vec<bool>,
    }

    impl Rig {
        fn new(dof: usize) -> Self {
            let mut input = CycleInput {
                boot: BootPhase::Running,
                joints_found: dof as u16,
                ..Default::default()
            };
            input.setpoints.joint_count = dof as u16;
            for n in input.nodes.iter_mut().take(dof) {
                n.started = true;
                n.rated_torque_mnm = 40_000;
                n.heartbeat_age_ms = Some(10);
            }
            Self {
                cycle: Cycle::new(dof, 2000, 3),
                drives: vec![
                    TestDrive {
                        state: Cia402State::SwitchOnDisabled,
                        position: 1000,
                    };
                    dof
                ],
                input,
                out: CycleOutput::default(),
                silent: vec![false; dof],
            }
        }

        /// One cycle: TPDOs from the drives' current state, update, RPDOs applied at the next SYNC.
        fn step(&mut self) {
            self.input.setpoints.sequence = self.input.setpoints.sequence.wrapping_add(1);
            self.step_frozen();
        }

        /// A cycle in which the master's sequence does not change.
        fn step_frozen(&mut self) {
            for (j, d) in self.drives.iter().enumerate() {
                self.input.nodes[j].tpdo1 = (!self.silent[j]).then(|| d.tpdo1());
            }
            self.cycle.update(&self.input, &mut self.out);
            for (j, d) in self.drives.iter_mut().enumerate() {
                if self.out.send[j] && !self.silent[j] {
                    d.apply(self.out.rpdo[j]);
                }
            }
        }

        fn command(&mut self, bits: u16) {
            self.input.setpoints.command = CommandWord(bits);
        }

        fn status(&self) -> StatusWord {
            self.out.feedback.status
        }

        fn enable(&mut self) {
            self.command(0);
            self.step();
            self.command(CommandWord::ENABLE);
            for _ in 0..5 {
                self.step();
            }
        }
    }

    #[test]
    fn the_cycle_counter_counts_bus_periods_including_skipped_ones() {
        let mut r = Rig::new(1);
        r.step();
        let c0 = r.out.feedback.cycle;
        r.input.periods = 1;
        r.step();
        assert_eq!(r.out.feedback.cycle, c0.wrapping_add(1));
        // The cycle thread was late and skipped two periods.
        r.input.periods = 3;
        r.step();
        assert_eq!(r.out.feedback.cycle, c0.wrapping_add(4));
        r.input.periods = 0;
        r.step();
        assert_eq!(r.out.feedback.cycle, c0.wrapping_add(5));
    }

    #[test]
    fn enable_walks_the_power_state_machine() {
        let mut r = Rig::new(2);
        r.step();
        assert!(r.status().has(StatusWord::BUS_OK));
        assert!(r.status().has(StatusWord::BRAKES_ENGAGED));
        assert_eq!(r.out.rpdo[0].controlword, 0x06, "idle drives get Shutdown");
        r.command(CommandWord::ENABLE);
        let mut words = Vec::new();
        for _ in 0..4 {
            r.step();
            words.push(r.out.rpdo[0].controlword);
        }
        assert_eq!(words, vec![0x07, 0x0F, 0x0F, 0x0F]);
        assert!(r
            .drives
            .iter()
            .all(|d| d.state == Cia402State::OperationEnabled));
        assert!(r.status().has(StatusWord::ALL_ENABLED));
        assert!(!r.status().has(StatusWord::BRAKES_ENGAGED));
        assert_eq!(r.out.feedback.fault, 0);
        // Clearing enable is Shutdown: power stage off, brakes engage.
        r.command(0);
        r.step();
        assert_eq!(r.out.rpdo[1].controlword, 0x06);
        r.step();
        assert!(r.status().has(StatusWord::BRAKES_ENGAGED));
    }

    #[test]
    fn an_enable_bit_high_at_start_is_not_an_edge() {
        let mut r = Rig::new(1);
        r.command(CommandWord::ENABLE);
        for _ in 0..5 {
            r.step();
        }
        assert_eq!(r.drives[0].state, Cia402State::ReadyToSwitchOn);
        assert!(!r.cycle.enabled());
    }

    #[test]
    fn mode_1_follows_the_master_and_mode_0_holds() {
        let mut r = Rig::new(1);
        r.cycle = r.cycle.clone().with_limits(
            [JointLimits {
                max_speed: 1.0,
                max_accel: 20.0,
            }; MAX_JOINTS],
            2000,
        );
        r.enable();
        assert_eq!(
            r.drives[0].position, 1000,
            "enabling holds the actual position"
        );
        r.input.setpoints.mode = 1;
        r.input.setpoints.target[0] = 100_000; // 0.1 rad
                                               // The jump becomes a ramp within 1 rad/s: at most 2 mrad a cycle.
        let max_step = rad_to_counts(1.0 * 0.002) + 1;
        let mut prev = 1000;
        let mut cycles = 0;
        while r.out.rpdo[0].target_position != rad_to_counts(0.1) {
            r.step();
            let t = r.out.rpdo[0].target_position;
            assert!(
                (t - prev).abs() <= max_step,
                "a step of {} counts",
                t - prev
            );
            assert!(t <= rad_to_counts(0.1), "overshoot to {t}");
            prev = t;
            cycles += 1;
            assert!(cycles < 500, "the ramp does not arrive");
        }
        assert!(
            cycles > 50,
            "0.1 rad at 1 rad/s takes over 0.1 s, not {cycles} cycles"
        );
        assert_eq!(r.cycle.limited_events(), 1);
        assert_eq!(r.cycle.limited_joint(), Some(0));
        r.step();
        let fb = r.out.feedback.joints[0];
        assert!((fb.position - 100_000).abs() <= 12, "{}", fb.position);
        assert_eq!(fb.torque, 4_000, "100 per mille of 40 N·m");
        r.input.setpoints.mode = 0;
        r.input.setpoints.target[0] = -500_000;
        r.step();
        assert_eq!(
            r.out.rpdo[0].target_position,
            rad_to_counts(0.1),
            "hold keeps the last commanded"
        );
    }

    #[test]
    fn a_setpoint_is_extrapolated_by_its_feed_forward_and_age() {
        let mut r = Rig::new(1);
        r.enable();
        r.input.setpoints.mode = 1;
        r.input.setpoints.target[0] = to_micro(counts_to_rad(1000));
        r.input.setpoints.velocity_ff[0] = 100_000; // 0.1 rad/s
        r.input.setpoint_age_us = Some(500);
        r.step();
        let want = rad_to_counts(counts_to_rad(1000) + 0.1 * 0.0005);
        assert!((r.out.rpdo[0].target_position - want).abs() <= 1);
        // A setpoint that stopped coming is not extrapolated further: the
        // joint comes to rest where it is.
        r.input.setpoint_age_us = Some(10_000);
        r.step();
        r.step();
        let held = rad_to_counts(counts_to_rad(1000) + 0.1 * 0.0005);
        assert!((r.out.rpdo[0].target_position - held).abs() <= 1);
        assert_eq!(r.cycle.limited_events(), 0);
    }

    #[test]
    fn frozen_sequence_trips_the_watchdog_and_latches() {
        let mut r = Rig::new(2);
        r.enable();
        r.step_frozen();
        r.step_frozen();
        assert_eq!(r.out.feedback.fault, 0, "two frozen cycles are tolerated");
        r.step_frozen();
        assert_eq!(r.out.feedback.fault, FaultCode::MasterWatchdog as u16);
        assert!(r.status().has(StatusWord::WATCHDOG));
        assert!(r.status().has(StatusWord::QUICK_STOP));
        assert_eq!(r.out.rpdo[0].controlword, 0x02);
        assert_eq!(r.out.rpdo[1].controlword, 0x02);
        // The master comes back: the trip stays latched.
        for _ in 0..5 {
            r.step();
        }
        assert!(r.status().has(StatusWord::WATCHDOG));
        assert!(r
            .drives
            .iter()
            .all(|d| d.state == Cia402State::QuickStopActive));
        // A fault reset clears it; the drives leave quick stop but do not re-enable by themselves.
        r.command(CommandWord::ENABLE | CommandWord::FAULT_RESET);
        r.step();
        r.command(CommandWord::ENABLE);
        for _ in 0..5 {
            r.step();
        }
        assert_eq!(r.out.feedback.fault, 0);
        assert!(!r.status().has(StatusWord::WATCHDOG));
        assert!(r
            .drives
            .iter()
            .all(|d| d.state == Cia402State::ReadyToSwitchOn));
        // A fresh enable edge moves again.
        r.enable();
        assert!(r.status().has(StatusWord::ALL_ENABLED));
    }

    #[test]
    fn an_enable_edge_while_a_drive_is_silent_is_granted_once_the_bus_is_up() {
        let mut r = Rig::new(2);
        r.silent[1] = true;
        r.step();
        // The master enables while drive 2 has not answered yet.
        r.command(CommandWord::ENABLE);
        for _ in 0..5 {
            r.step();
        }
        assert!(!r.cycle.enabled(), "granted with the bus down");
        assert_eq!(r.drives[0].state, Cia402State::ReadyToSwitchOn);
        // It answers; the master still holds enable: the drives are walked up.
        r.silent[1] = false;
        for _ in 0..6 {
            r.step();
        }
        assert!(r.cycle.enabled());
        assert!(r
            .drives
            .iter()
            .all(|d| d.state == Cia402State::OperationEnabled));
    }

    #[test]
    fn a_pending_enable_is_void_after_a_drive_restarts() {
        let mut r = Rig::new(2);
        r.silent[1] = true;
        r.step();
        r.command(CommandWord::ENABLE);
        r.step();
        // Drive 1 boots again meanwhile: only a new edge enables.
        r.input.nodes[0].boot_count += 1;
        r.step();
        r.silent[1] = false;
        for _ in 0..6 {
            r.step();
        }
        assert!(!r.cycle.enabled(), "enabled without a new edge");
        assert!(r
            .drives
            .iter()
            .all(|d| d.state != Cia402State::OperationEnabled));
        // The master's next edge does.
        r.command(0);
        r.step();
        r.command(CommandWord::ENABLE);
        for _ in 0..6 {
            r.step();
        }
        assert!(r.cycle.enabled());
    }

    #[test]
    fn frozen_sequence_without_enabled_drives_is_no_trip() {
        let mut r = Rig::new(1);
        for _ in 0..10 {
            r.step_frozen();
        }
        assert_eq!(r.out.feedback.fault, 0);
    }

    #[test]
    fn a_silent_drive_is_lost_and_stops_the_rest() {
        let mut r = Rig::new(3);
        r.enable();
        r.silent[1] = true;
        for _ in 0..SILENT_CYCLES - 1 {
            r.step();
        }
        assert_eq!(r.out.feedback.fault, 0);
        r.step();
        assert_eq!(r.out.feedback.fault, FaultCode::DriveLost as u16);
        assert_eq!(r.cycle.fault_joint(), Some(1));
        assert!(!r.status().has(StatusWord::BUS_OK));
        r.step();
        assert_eq!(r.drives[0].state, Cia402State::QuickStopActive);
        assert_eq!(r.drives[2].state, Cia402State::QuickStopActive);
        // A reset while it is still silent does not clear the fault.
        r.command(CommandWord::FAULT_RESET);
        r.step();
        assert_eq!(r.out.feedback.fault, FaultCode::DriveLost as u16);
    }

    #[test]
    fn an_old_heartbeat_is_a_lost_drive() {
        let mut r = Rig::new(2);
        r.step();
        r.input.nodes[0].heartbeat_age_ms = Some(HEARTBEAT_TIMEOUT_MS + 1);
        r.step();
        assert_eq!(r.out.feedback.fault, FaultCode::DriveLost as u16);
        assert_eq!(r.cycle.fault_joint(), Some(0));
    }

    #[test]
    fn joint_count_must_match_to_enable() {
        let mut r = Rig::new(2);
        r.input.setpoints.joint_count = 3;
        r.enable();
        assert_eq!(r.out.feedback.fault, FaultCode::JointCountMismatch as u16);
        assert!(r
            .drives
            .iter()
            .all(|d| d.state != Cia402State::OperationEnabled));
    }

    #[test]
    fn a_drive_fault_trips_and_a_reset_pulses_bit_7() {
        let mut r = Rig::new(2);
        r.enable();
        r.drives[0].state = Cia402State::Fault;
        r.input.nodes[0].emcy = Some(proto::canopen::emcy_code::OVERTEMPERATURE);
        r.step();
        r.input.nodes[0].emcy = None;
        assert_eq!(r.out.feedback.fault, FaultCode::DriveFault as u16);
        assert_eq!(r.out.feedback.joints[0].drive_error, 0x4210);
        r.step();
        assert_eq!(r.drives[1].state, Cia402State::QuickStopActive);
        r.command(CommandWord::FAULT_RESET);
        r.step();
        assert_eq!(r.out.rpdo[0].controlword, 0x80);
        r.command(0);
        r.step();
        assert_eq!(r.out.feedback.fault, 0);
        assert_eq!(r.drives[0].state, Cia402State::ReadyToSwitchOn);
        assert_eq!(r.drives[1].state, Cia402State::ReadyToSwitchOn);
    }

    #[test]
    fn emergency_stop_holds_quick_stop_until_released_and_reset() {
        let mut r = Rig::new(1);
        r.enable();
        r.command(CommandWord::ENABLE | CommandWord::QUICK_STOP);
        r.step();
        assert_eq!(r.out.rpdo[0].controlword, 0x02);
        assert_eq!(r.out.feedback.fault, FaultCode::EmergencyStop as u16);
        r.command(CommandWord::QUICK_STOP | CommandWord::FAULT_RESET);
        r.step();
        assert_eq!(
            r.out.feedback.fault,
            FaultCode::EmergencyStop as u16,
            "held while the bit is set"
        );
        r.command(CommandWord::FAULT_RESET);
        r.step();
        assert_eq!(
            r.out.feedback.fault,
            FaultCode::EmergencyStop as u16,
            "the reset edge came before release"
        );
        r.command(0);
        r.step();
        r.command(CommandWord::FAULT_RESET);
        r.step();
        assert_eq!(r.out.feedback.fault, 0);
    }

    #[test]
    fn a_restarted_drive_needs_a_new_enable() {
        let mut r = Rig::new(1);
        r.enable();
        r.input.nodes[0].boot_count += 1;
        r.drives[0].state = Cia402State::SwitchOnDisabled;
        r.step();
        assert_eq!(r.out.feedback.fault, FaultCode::DriveLost as u16);
        for _ in 0..5 {
            r.step();
        }
        assert_ne!(r.drives[0].state, Cia402State::OperationEnabled);
    }

    #[test]
    fn boot_failure_is_reported_and_blocks_enable() {
        let mut r = Rig::new(1);
        r.input.boot = BootPhase::Failed(FaultCode::AssemblyMismatch);
        r.enable();
        assert_eq!(r.out.feedback.fault, FaultCode::AssemblyMismatch as u16);
        assert!(!r.status().has(StatusWord::BUS_OK));
        assert_ne!(r.drives[0].state, Cia402State::OperationEnabled);
    }

    #[test]
    fn velocity_is_differenced_and_tpdo2_repeats_the_error_code() {
        let mut r = Rig::new(1);
        r.step();
        r.drives[0].position += 100;
        r.step();
        let expected = to_micro(counts_to_rad(100) / 0.002);
        assert!((r.out.feedback.joints[0].velocity - expected).abs() <= 1);
        // A TPDO2's velocity does not replace the SYNC samples' difference;
        // its error code shows when the EMCY was missed.
        r.drives[0].position += 100;
        r.input.nodes[0].tpdo2 = Some(Tpdo2 {
            velocity_actual: proto::canopen::COUNTS_PER_REV as i32,
            error_code: 0x4210,
        });
        r.step();
        assert!((r.out.feedback.joints[0].velocity - expected).abs() <= 1);
        assert_eq!(r.out.feedback.joints[0].drive_error, 0x4210);
        r.input.nodes[0].tpdo2 = None;
        // A lost TPDO1 holds the velocity; the next sample spans two periods.
        r.silent[0] = true;
        r.drives[0].position += 200;
        r.step();
        assert!((r.out.feedback.joints[0].velocity - expected).abs() <= 1);
        r.silent[0] = false;
        r.step();
        assert!((r.out.feedback.joints[0].velocity - expected).abs() <= 1);
    }
}
