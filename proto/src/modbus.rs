//! The Modbus register map between master-pc and motion-ctrl (DESIGN.md §2.2).
//!
//! Registers are 16-bit; a 32-bit value takes two registers, high word first.
//! The setpoint block is holding registers 0–41; the feedback block is input
//! registers 0–73, mirrored as holding registers 1000–1073 so that one FC23
//! call per cycle writes setpoints and reads feedback.

/// Modbus unit id of motion-ctrl.
pub const UNIT_ID: u8 = 1;
/// Joints the map has room for.
pub const MAX_JOINTS: usize = 8;

/// Addresses of the setpoint block (holding registers, written by the master).
pub mod setpoint {
    /// Command word (see [`super::CommandWord`]).
    pub const COMMAND: u16 = 0;
    /// Mode: 0 hold, 1 cyclic position.
    pub const MODE: u16 = 1;
    /// Sequence: changed by the master every cycle; the watchdog watches it.
    pub const SEQUENCE: u16 = 2;
    /// Joint count the master expects (must match the bus).
    pub const JOINT_COUNT: u16 = 3;
    /// Number of registers in the block (0–41).
    pub const LEN: u16 = 42;
    /// Target position of joint `j`, i32 µrad (two registers).
    pub const fn target(j: usize) -> u16 {
        10 + 4 * j as u16
    }
    /// Velocity feed-forward of joint `j`, i32 µrad/s (two registers).
    pub const fn velocity_ff(j: usize) -> u16 {
        12 + 4 * j as u16
    }
}

/// Offsets of the feedback block (input registers 0–73, holding 1000–1073).
pub mod feedback {
    /// Status word (see [`super::StatusWord`]).
    pub const STATUS: u16 = 0;
    /// Fault code (see [`super::FaultCode`]).
    pub const FAULT: u16 = 1;
    /// Last sequence accepted.
    pub const LAST_SEQUENCE: u16 = 2;
    /// Cycle counter (wraps).
    pub const CYCLE: u16 = 3;
    /// Joints found on the bus.
    pub const JOINTS_FOUND: u16 = 4;
    /// Bus load, 0.1 %.
    pub const BUS_LOAD: u16 = 5;
    /// Number of registers in the block (0–73).
    pub const LEN: u16 = 74;
    /// Where the block is mirrored in the holding registers.
    pub const MIRROR_BASE: u16 = 1000;
    /// Position actual of joint `j`, i32 µrad.
    pub const fn position(j: usize) -> u16 {
        10 + 8 * j as u16
    }
    /// Velocity actual of joint `j`, i32 µrad/s.
    pub const fn velocity(j: usize) -> u16 {
        12 + 8 * j as u16
    }
    /// Torque actual of joint `j`, i32 mN·m.
    pub const fn torque(j: usize) -> u16 {
        14 + 8 * j as u16
    }
    /// CiA 402 statusword of joint `j`'s drive.
    pub const fn drive_status(j: usize) -> u16 {
        16 + 8 * j as u16
    }
    /// CiA 301 EMCY code of joint `j`'s drive, 0 none.
    pub const fn drive_error(j: usize) -> u16 {
        17 + 8 * j as u16
    }
}

/// Bits of the command word (setpoint register 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CommandWord(pub u16);

impl CommandWord {
    /// Bit 0: enable the drives.
    pub const ENABLE: u16 = 1 << 0;
    /// Bit 1: quick stop.
    pub const QUICK_STOP: u16 = 1 << 1;
    /// Bit 2: fault reset, acted on at the rising edge.
    pub const FAULT_RESET: u16 = 1 << 2;
    /// Bit 3: halt (hold position).
    pub const HALT: u16 = 1 << 3;
    /// Every defined bit; a word with any other bit set is out of range.
    pub const DEFINED: u16 = 0x000F;

    /// Whether `bit` is set.
    pub fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }
}

/// Bits of the feedback status word (feedback register 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StatusWord(pub u16);

impl StatusWord {
    /// Bit 0: every drive is in Operation enabled.
    pub const ALL_ENABLED: u16 = 1 << 0;
    /// Bit 1: a fault is present (see the fault code).
    pub const FAULT: u16 = 1 << 1;
    /// Bit 2: quick stop active.
    pub const QUICK_STOP: u16 = 1 << 2;
    /// Bit 3: the bus is booted and every expected drive is alive.
    pub const BUS_OK: u16 = 1 << 3;
    /// Bit 4: the master's sequence stopped changing; the drives were stopped.
    pub const WATCHDOG: u16 = 1 << 4;
    /// Bit 5: every drive reports target reached.
    pub const TARGET_REACHED: u16 = 1 << 5;
    /// Bit 6: every brake is engaged.
    pub const BRAKES_ENGAGED: u16 = 1 << 6;

    /// Whether `bit` is set.
    pub fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }
}

/// Fault codes of motion-ctrl (feedback register 1). Documented in docs/protocol.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum FaultCode {
    /// No fault.
    None = 0,
    /// The master's sequence stopped changing for 3 cycles.
    MasterWatchdog = 1,
    /// A drive's heartbeat or TPDO stopped arriving.
    DriveLost = 2,
    /// A drive reported a fault (its EMCY code is in the joint's drive error register).
    DriveFault = 3,
    /// The bus does not hold the expected assembly (count, kinds or sizes).
    AssemblyMismatch = 4,
    /// The joint count written by the master does not match the bus.
    JointCountMismatch = 5,
    /// Boot did not complete (a node did not answer boot-up or SDO).
    BootFailed = 6,
    /// Emergency stop commanded (quick stop held).
    EmergencyStop = 7,
}

impl FaultCode {
    /// The code for a register value; unknown values are reported as they are.
    pub fn from_u16(v: u16) -> Option<FaultCode> {
        Some(match v {
            0 => FaultCode::None,
            1 => FaultCode::MasterWatchdog,
            2 => FaultCode::DriveLost,
            3 => FaultCode::DriveFault,
            4 => FaultCode::AssemblyMismatch,
            5 => FaultCode::JointCountMismatch,
            6 => FaultCode::BootFailed,
            7 => FaultCode::EmergencyStop,
            _ => return None,
        })
    }

    /// snake_case name for logs and telemetry.
    pub fn name(self) -> &'static str {
        match self {
            FaultCode::None => "none",
            FaultCode::MasterWatchdog => "master_watchdog",
            FaultCode::DriveLost => "drive_lost",
            FaultCode::DriveFault => "drive_fault",
            FaultCode::AssemblyMismatch => "assembly_mismatch",
            FaultCode::JointCountMismatch => "joint_count_mismatch",
            FaultCode::BootFailed => "boot_failed",
            FaultCode::EmergencyStop => "emergency_stop",
        }
    }
}

/// Splits an i32 into two registers, high word first.
pub fn split_i32(v: i32) -> [u16; 2] {
    let u = v as u32;
    [(u >> 16) as u16, u as u16]
}

/// Joins two registers, high word first, into an i32.
pub fn join_i32(hi: u16, lo: u16) -> i32 {
    ((u32::from(hi) << 16) | u32::from(lo)) as i32
}

/// Radians to µrad, rounded and saturated to i32.
pub fn to_micro(v: f64) -> i32 {
    (v * 1e6).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

/// µrad (or µrad/s) to radians.
pub fn from_micro(v: i32) -> f64 {
    f64::from(v) * 1e-6
}

/// Why a register request is refused, as Modbus exception codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MapError {
    /// Exception 02: an address outside the map, or a write to the feedback block.
    #[error("illegal data address")]
    IllegalAddress,
    /// Exception 03: a value out of range.
    #[error("illegal data value")]
    IllegalValue,
}

/// The master's setpoints, decoded from holding registers 0–41.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Setpoints {
    /// Command word.
    pub command: CommandWord,
    /// Mode: 0 hold, 1 cyclic position.
    pub mode: u16,
    /// Sequence number.
    pub sequence: u16,
    /// Joints the master expects.
    pub joint_count: u16,
    /// Target positions, µrad.
    pub target: [i32; MAX_JOINTS],
    /// Velocity feed-forward, µrad/s.
    pub velocity_ff: [i32; MAX_JOINTS],
}

impl Setpoints {
    /// The block as registers 0–41 (unused addresses are zero).
    pub fn to_registers(&self) -> [u16; setpoint::LEN as usize] {
        let mut r = [0u16; setpoint::LEN as usize];
        r[setpoint::COMMAND as usize] = self.command.0;
        r[setpoint::MODE as usize] = self.mode;
        r[setpoint::SEQUENCE as usize] = self.sequence;
        r[setpoint::JOINT_COUNT as usize] = self.joint_count;
        for j in 0..MAX_JOINTS {
            let t = setpoint::target(j) as usize;
            r[t..t + 2].copy_from_slice(&split_i32(self.target[j]));
            let v = setpoint::velocity_ff(j) as usize;
            r[v..v + 2].copy_from_slice(&split_i32(self.velocity_ff[j]));
        }
        r
    }

    /// Decodes the block from registers 0–41.
    pub fn from_registers(r: &[u16; setpoint::LEN as usize]) -> Self {
        let mut s = Setpoints {
            command: CommandWord(r[setpoint::COMMAND as usize]),
            mode: r[setpoint::MODE as usize],
            sequence: r[setpoint::SEQUENCE as usize],
            joint_count: r[setpoint::JOINT_COUNT as usize],
            ..Default::default()
        };
        for j in 0..MAX_JOINTS {
            let t = setpoint::target(j) as usize;
            s.target[j] = join_i32(r[t], r[t + 1]);
            let v = setpoint::velocity_ff(j) as usize;
            s.velocity_ff[j] = join_i32(r[v], r[v + 1]);
        }
        s
    }

    /// Checks a write of `values` at `start` against the map: addresses must lie
    /// in 0–41 and the scalar registers must hold values in range.
    pub fn check_write(start: u16, values: &[u16]) -> Result<(), MapError> {
        let end = u32::from(start) + values.len() as u32;
        if values.is_empty() || end > u32::from(setpoint::LEN) {
            return Err(MapError::IllegalAddress);
        }
        for (i, v) in values.iter().enumerate() {
            let addr = start + i as u16;
            let ok = match addr {
                setpoint::COMMAND => v & !CommandWord::DEFINED == 0,
                setpoint::MODE => *v <= 1,
                setpoint::JOINT_COUNT => usize::from(*v) <= MAX_JOINTS,
                _ => true,
            };
            if !ok {
                return Err(MapError::IllegalValue);
            }
        }
        Ok(())
    }
}

/// Feedback of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JointFeedback {
    /// Position actual, µrad.
    pub position: i32,
    /// Velocity actual, µrad/s.
    pub velocity: i32,
    /// Torque actual, mN·m.
    pub torque: i32,
    /// CiA 402 statusword.
    pub drive_status: u16,
    /// CiA 301 EMCY code, 0 none.
    pub drive_error: u16,
}

/// The feedback block, decoded from input registers 0–73.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Feedback {
    /// Status word.
    pub status: StatusWord,
    /// Fault code (see [`FaultCode`]).
    pub fault: u16,
    /// Last sequence accepted.
    pub last_sequence: u16,
    /// Cycle counter (wraps).
    pub cycle: u16,
    /// Joints found on the bus.
    pub joints_found: u16,
    /// Bus load, 0.1 %.
    pub bus_load: u16,
    /// Per joint.
    pub joints: [JointFeedback; MAX_JOINTS],
}

impl Feedback {
    /// The block as registers 0–73.
    pub fn to_registers(&self) -> [u16; feedback::LEN as usize] {
        let mut r = [0u16; feedback::LEN as usize];
        r[feedback::STATUS as usize] = self.status.0;
        r[feedback::FAULT as usize] = self.fault;
        r[feedback::LAST_SEQUENCE as usize] = self.last_sequence;
        r[feedback::CYCLE as usize] = self.cycle;
        r[feedback::JOINTS_FOUND as usize] = self.joints_found;
        r[feedback::BUS_LOAD as usize] = self.bus_load;
        for (j, f) in self.joints.iter().enumerate() {
            let p = feedback::position(j) as usize;
            r[p..p + 2].copy_from_slice(&split_i32(f.position));
            let v = feedback::velocity(j) as usize;
            r[v..v + 2].copy_from_slice(&split_i32(f.velocity));
            let t = feedback::torque(j) as usize;
            r[t..t + 2].copy_from_slice(&split_i32(f.torque));
            r[feedback::drive_status(j) as usize] = f.drive_status;
            r[feedback::drive_error(j) as usize] = f.drive_error;
        }
        r
    }

    /// Decodes the block from registers 0–73.
    pub fn from_registers(r: &[u16]) -> Option<Self> {
        if r.len() < feedback::LEN as usize {
            return None;
        }
        let mut f = Feedback {
            status: StatusWord(r[feedback::STATUS as usize]),
            fault: r[feedback::FAULT as usize],
            last_sequence: r[feedback::LAST_SEQUENCE as usize],
            cycle: r[feedback::CYCLE as usize],
            joints_found: r[feedback::JOINTS_FOUND as usize],
            bus_load: r[feedback::BUS_LOAD as usize],
            ..Default::default()
        };
        for (j, jf) in f.joints.iter_mut().enumerate() {
            let p = feedback::position(j) as usize;
            let v = feedback::velocity(j) as usize;
            let t = feedback::torque(j) as usize;
            *jf = JointFeedback {
                position: join_i32(r[p], r[p + 1]),
                velocity: join_i32(r[v], r[v + 1]),
                torque: join_i32(r[t], r[t + 1]),
                drive_status: r[feedback::drive_status(j) as usize],
                drive_error: r[feedback::drive_error(j) as usize],
            };
        }
        Some(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn addresses_follow_the_design_table() {
        assert_eq!(setpoint::target(0), 10);
        assert_eq!(setpoint::velocity_ff(0), 12);
        assert_eq!(setpoint::velocity_ff(7), 40);
        assert_eq!(feedback::position(1), 18);
        assert_eq!(feedback::drive_error(7), 73);
        assert_eq!(feedback::LEN, 74);
    }

    #[test]
    fn i32_is_high_word_first() {
        assert_eq!(split_i32(0x1234_5678), [0x1234, 0x5678]);
        assert_eq!(split_i32(-1), [0xFFFF, 0xFFFF]);
        assert_eq!(join_i32(0xFFFF, 0xFFFE), -2);
    }

    #[test]
    fn writes_are_checked_against_the_map() {
        assert_eq!(Setpoints::check_write(0, &[1, 1, 5, 6]), Ok(()));
        assert_eq!(
            Setpoints::check_write(41, &[0, 0]),
            Err(MapError::IllegalAddress)
        );
        assert_eq!(Setpoints::check_write(1, &[2]), Err(MapError::IllegalValue));
        assert_eq!(Setpoints::check_write(3, &[9]), Err(MapError::IllegalValue));
        assert_eq!(
            Setpoints::check_write(0, &[0x10]),
            Err(MapError::IllegalValue)
        );
        assert_eq!(
            Setpoints::check_write(0, &[]),
            Err(MapError::IllegalAddress)
        );
    }

    proptest! {
        #[test]
        fn setpoints_round_trip(t in proptest::array::uniform8(any::<i32>()), seq in any::<u16>()) {
            let s = Setpoints { command: CommandWord(1), mode: 1, sequence: seq, joint_count: 6, target: t, velocity_ff: t };
            prop_assert_eq!(Setpoints::from_registers(&s.to_registers()), s);
        }

        #[test]
        fn feedback_round_trips(p in proptest::array::uniform8(any::<i32>())) {
            let mut f = Feedback { status: StatusWord(9), fault: 2, last_sequence: 3, cycle: 4, joints_found: 6, bus_load: 650, ..Default::default() };
            for (j, jf) in f.joints.iter_mut().enumerate() {
                *jf = JointFeedback { position: p[j], velocity: -p[j] / 2, torque: p[j] / 3, drive_status: 0x637, drive_error: j as u16 };
            }
            prop_assert_eq!(Feedback::from_registers(&f.to_registers()).unwrap(), f);
        }
    }
}
