//! CANopen on classic CAN: frames, COB-IDs, NMT, PDOs, SDO, EMCY, heartbeat and CiA 402 words.
//!
//! These are codecs only: the state machines that use them live in
//! `drive-sim` (the drives) and `motion-ctrl` (the master).

use crate::Error;

/// SocketCAN flag: the identifier is a 29-bit extended one.
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
/// SocketCAN flag: remote transmission request.
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
/// SocketCAN flag: error frame.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// Mask of a standard 11-bit identifier.
pub const CAN_SFF_MASK: u32 = 0x0000_07FF;
/// Mask of an extended 29-bit identifier.
pub const CAN_EFF_MASK: u32 = 0x1FFF_FFFF;

/// One classic CAN frame, with the identifier and flags laid out as SocketCAN's `can_id`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    /// Identifier plus the EFF/RTR/ERR flag bits, as in SocketCAN.
    pub can_id: u32,
    /// Data length code, 0 to 8.
    pub len: u8,
    /// Payload; bytes past `len` are zero.
    pub data: [u8; 8],
}

impl CanFrame {
    /// A standard data frame with an 11-bit identifier.
    pub fn new(id: u16, payload: &[u8]) -> Result<Self, Error> {
        if u32::from(id) > CAN_SFF_MASK {
            return Err(Error::Invalid {
                what: "can frame",
                detail: format!("identifier {id:#x} does not fit in 11 bits"),
            });
        }
        Self::from_raw(u32::from(id), payload)
    }

    /// A frame from a raw SocketCAN `can_id` (flags included) and a payload.
    pub fn from_raw(can_id: u32, payload: &[u8]) -> Result<Self, Error> {
        if payload.len() > 8 {
            return Err(Error::Invalid {
                what: "can frame",
                detail: format!(
                    "{} data bytes, a classic frame carries at most 8",
                    payload.len()
                ),
            });
        }
        let mut data = [0; 8];
        data[..payload.len()].copy_from_slice(payload);
        Ok(Self {
            can_id,
            len: payload.len() as u8,
            data,
        })
    }

    /// The identifier without flag bits.
    pub fn id(&self) -> u32 {
        if self.is_extended() {
            self.can_id & CAN_EFF_MASK
        } else {
            self.can_id & CAN_SFF_MASK
        }
    }

    /// Whether the identifier is 29 bits.
    pub fn is_extended(&self) -> bool {
        self.can_id & CAN_EFF_FLAG != 0
    }

    /// Whether this is a remote request.
    pub fn is_remote(&self) -> bool {
        self.can_id & CAN_RTR_FLAG != 0
    }

    /// Whether this is an error frame.
    pub fn is_error(&self) -> bool {
        self.can_id & CAN_ERR_FLAG != 0
    }

    /// The data bytes actually carried.
    pub fn payload(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }

    /// Bits this frame occupies on the wire, stuff bits and inter-frame space included.
    ///
    /// Bus load is computed from this. Stuffing is counted exactly: the bit
    /// stream from start of frame to the end of the CRC is built, with its
    /// CRC-15, and a stuff bit is inserted after every five equal bits.
    pub fn wire_bits(&self) -> u32 {
        let mut s = BitStream::default();
        let rtr = u32::from(self.is_remote());
        s.push(0, 1); // start of frame
        if self.is_extended() {
            let id = self.can_id & CAN_EFF_MASK;
            s.push(id >> 18, 11);
            s.push(1, 1); // SRR
            s.push(1, 1); // IDE
            s.push(id & 0x3_FFFF, 18);
            s.push(rtr, 1);
            s.push(0, 2); // r1, r0
        } else {
            s.push(self.can_id & CAN_SFF_MASK, 11);
            s.push(rtr, 1);
            s.push(0, 2); // IDE, r0
        }
        s.push(u32::from(self.len), 4);
        if !self.is_remote() {
            for byte in self.payload() {
                s.push(u32::from(*byte), 8);
            }
        }
        let crc = crc15(s.bits());
        s.push(u32::from(crc), 15);
        let stuffed = s.len as u32 + stuff_bits(s.bits());
        // CRC delimiter, ACK slot, ACK delimiter, end of frame, intermission.
        stuffed + 1 + 1 + 1 + 7 + 3
    }
}

/// The bits of a frame from start of frame to the end of the CRC.
struct BitStream {
    bits: [bool; 160],
    len: usize,
}

impl Default for BitStream {
    fn default() -> Self {
        Self {
            bits: [false; 160],
            len: 0,
        }
    }
}

impl BitStream {
    fn push(&mut self, value: u32, width: u32) {
        for i in (0..width).rev() {
            self.bits[self.len] = (value >> i) & 1 == 1;
            self.len += 1;
        }
    }

    fn bits(&self) -> &[bool] {
        &self.bits[..self.len]
    }
}

fn crc15(bits: &[bool]) -> u16 {
    let mut crc: u16 = 0;
    for &bit in bits {
        let next = bit ^ ((crc >> 14) & 1 == 1);
        crc = (crc << 1) & 0x7FFF;
        if next {
            crc ^= 0x4599;
        }
    }
    crc
}

fn stuff_bits(bits: &[bool]) -> u32 {
    // A stuff bit is inserted after five equal bits and itself starts the next run.
    let mut count = 0;
    let mut run = 0;
    let mut last = None;
    for &bit in bits {
        if Some(bit) == last {
            run += 1;
        } else {
            run = 1;
            last = Some(bit);
        }
        if run == 5 {
            count += 1;
            last = Some(!bit);
            run = 1;
        }
    }
    count
}

/// COB-IDs of the predefined connection set (CiA 301).
pub mod cob {
    /// NMT commands from the master.
    pub const NMT: u16 = 0x000;
    /// SYNC from the master, once per bus cycle.
    pub const SYNC: u16 = 0x080;
    /// Emergency message of a node.
    pub const fn emcy(node: u8) -> u16 {
        0x080 + node as u16
    }
    /// TPDO1 of a node: statusword, position actual, torque actual.
    pub const fn tpdo1(node: u8) -> u16 {
        0x180 + node as u16
    }
    /// TPDO2 of a node: velocity actual, error code.
    pub const fn tpdo2(node: u8) -> u16 {
        0x280 + node as u16
    }
    /// RPDO1 of a node: controlword, target position.
    pub const fn rpdo1(node: u8) -> u16 {
        0x200 + node as u16
    }
    /// SDO request, client to server.
    pub const fn sdo_rx(node: u8) -> u16 {
        0x600 + node as u16
    }
    /// SDO response, server to client.
    pub const fn sdo_tx(node: u8) -> u16 {
        0x580 + node as u16
    }
    /// Heartbeat (and boot-up) of a node.
    pub const fn heartbeat(node: u8) -> u16 {
        0x700 + node as u16
    }
}

/// What a standard identifier means in the predefined connection set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cob {
    /// NMT command.
    Nmt,
    /// SYNC.
    Sync,
    /// EMCY of a node.
    Emcy(u8),
    /// TPDO1 of a node.
    Tpdo1(u8),
    /// TPDO2 of a node.
    Tpdo2(u8),
    /// RPDO1 of a node.
    Rpdo1(u8),
    /// SDO request to a node.
    SdoRx(u8),
    /// SDO response from a node.
    SdoTx(u8),
    /// Heartbeat of a node.
    Heartbeat(u8),
    /// Anything else.
    Other(u32),
}

impl Cob {
    /// Classifies a frame by its identifier.
    pub fn of(frame: &CanFrame) -> Cob {
        if frame.is_extended() || frame.is_error() {
            return Cob::Other(frame.can_id);
        }
        let id = frame.id();
        let node = (id & 0x7F) as u8;
        match (id & 0x780, node) {
            (0x000, 0) => Cob::Nmt,
            (0x080, 0) => Cob::Sync,
            (_, 0) => Cob::Other(id),
            (0x080, n) => Cob::Emcy(n),
            (0x180, n) => Cob::Tpdo1(n),
            (0x280, n) => Cob::Tpdo2(n),
            (0x200, n) => Cob::Rpdo1(n),
            (0x600, n) => Cob::SdoRx(n),
            (0x580, n) => Cob::SdoTx(n),
            (0x700, n) => Cob::Heartbeat(n),
            _ => Cob::Other(id),
        }
    }
}

/// NMT commands (CiA 301).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtCommand {
    /// Enter Operational.
    Start = 0x01,
    /// Enter Stopped.
    Stop = 0x02,
    /// Enter Pre-operational.
    PreOperational = 0x80,
    /// Reset the application and communication.
    ResetNode = 0x81,
    /// Reset communication only.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// The NMT frame addressed to `node` (0 addresses every node).
    pub fn frame(self, node: u8) -> CanFrame {
        CanFrame {
            can_id: u32::from(cob::NMT),
            len: 2,
            data: [self as u8, node, 0, 0, 0, 0, 0, 0],
        }
    }

    /// Decodes an NMT frame into its command and target node.
    pub fn decode(frame: &CanFrame) -> Result<(NmtCommand, u8), Error> {
        let p = need(frame, "nmt", 2)?;
        let cmd = match p[0] {
            0x01 => NmtCommand::Start,
            0x02 => NmtCommand::Stop,
            0x80 => NmtCommand::PreOperational,
            0x81 => NmtCommand::ResetNode,
            0x82 => NmtCommand::ResetCommunication,
            other => {
                return Err(Error::Invalid {
                    what: "nmt",
                    detail: format!("unknown command specifier {other:#04x}"),
                })
            }
        };
        Ok((cmd, p[1]))
    }
}

/// NMT states as a heartbeat reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtState {
    /// Boot-up message (sent once after initialisation).
    BootUp = 0x00,
    /// Stopped.
    Stopped = 0x04,
    /// Operational: PDOs are exchanged.
    Operational = 0x05,
    /// Pre-operational: SDO only.
    PreOperational = 0x7F,
}

impl NmtState {
    /// The heartbeat frame of `node` in this state.
    pub fn heartbeat(self, node: u8) -> CanFrame {
        CanFrame {
            can_id: u32::from(cob::heartbeat(node)),
            len: 1,
            data: [self as u8, 0, 0, 0, 0, 0, 0, 0],
        }
    }

    /// Decodes a heartbeat payload.
    pub fn decode(frame: &CanFrame) -> Result<NmtState, Error> {
        let p = need(frame, "heartbeat", 1)?;
        match p[0] & 0x7F {
            0x00 => Ok(NmtState::BootUp),
            0x04 => Ok(NmtState::Stopped),
            0x05 => Ok(NmtState::Operational),
            0x7F => Ok(NmtState::PreOperational),
            other => Err(Error::Invalid {
                what: "heartbeat",
                detail: format!("unknown nmt state {other:#04x}"),
            }),
        }
    }

    /// Lower-case name, for logs and telemetry.
    pub fn name(self) -> &'static str {
        match self {
            NmtState::BootUp => "boot_up",
            NmtState::Stopped => "stopped",
            NmtState::Operational => "operational",
            NmtState::PreOperational => "pre_operational",
        }
    }
}

fn need<'a>(frame: &'a CanFrame, what: &'static str, n: usize) -> Result<&'a [u8], Error> {
    let p = frame.payload();
    if p.len() < n {
        return Err(Error::TooShort {
            what,
            got: p.len(),
            need: n,
        });
    }
    Ok(p)
}

/// The SYNC frame (no data; no counter).
pub fn sync_frame() -> CanFrame {
    CanFrame {
        can_id: u32::from(cob::SYNC),
        len: 0,
        data: [0; 8],
    }
}

/// RPDO1: what the master sends each drive every cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rpdo1 {
    /// CiA 402 controlword (0x6040).
    pub controlword: u16,
    /// Target position (0x607A), encoder counts at the joint output.
    pub target_position: i32,
}

impl Rpdo1 {
    /// Encodes for `node`, little-endian as CANopen requires.
    pub fn frame(&self, node: u8) -> CanFrame {
        let mut data = [0; 8];
        data[0..2].copy_from_slice(&self.controlword.to_le_bytes());
        data[2..6].copy_from_slice(&self.target_position.to_le_bytes());
        CanFrame {
            can_id: u32::from(cob::rpdo1(node)),
            len: 6,
            data,
        }
    }

    /// Decodes an RPDO1 payload; its length must be exactly 6.
    pub fn decode(frame: &CanFrame) -> Result<Self, Error> {
        let p = exact(frame, "rpdo1", 6)?;
        Ok(Self {
            controlword: u16::from_le_bytes([p[0], p[1]]),
            target_position: i32::from_le_bytes([p[2], p[3], p[4], p[5]]),
        })
    }
}

fn exact<'a>(frame: &'a CanFrame, what: &'static str, n: usize) -> Result<&'a [u8], Error> {
    let p = frame.payload();
    if p.len() != n {
        return Err(Error::Invalid {
            what,
            detail: format!("{} data bytes, the mapping has {n}", p.len()),
        });
    }
    Ok(p)
}

/// TPDO1: what each drive sends after every SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Tpdo1 {
    /// CiA 402 statusword (0x6041).
    pub statusword: u16,
    /// Position actual (0x6064), encoder counts at the joint output.
    pub position_actual: i32,
    /// Torque actual (0x6077), per mille of rated torque.
    pub torque_actual: i16,
}

impl Tpdo1 {
    /// Encodes for `node`.
    pub fn frame(&self, node: u8) -> CanFrame {
        let mut data = [0; 8];
        data[0..2].copy_from_slice(&self.statusword.to_le_bytes());
        data[2..6].copy_from_slice(&self.position_actual.to_le_bytes());
        data[6..8].copy_from_slice(&self.torque_actual.to_le_bytes());
        CanFrame {
            can_id: u32::from(cob::tpdo1(node)),
            len: 8,
            data,
        }
    }

    /// Decodes a TPDO1 payload; its length must be exactly 8.
    pub fn decode(frame: &CanFrame) -> Result<Self, Error> {
        let p = exact(frame, "tpdo1", 8)?;
        Ok(Self {
            statusword: u16::from_le_bytes([p[0], p[1]]),
            position_actual: i32::from_le_bytes([p[2], p[3], p[4], p[5]]),
            torque_actual: i16::from_le_bytes([p[6], p[7]]),
        })
    }
}

/// TPDO2: velocity and error code, sent every Nth SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Tpdo2 {
    /// Velocity actual (0x606C), encoder counts per second.
    pub velocity_actual: i32,
    /// Error code (0x603F), the last EMCY code or 0.
    pub error_code: u16,
}

impl Tpdo2 {
    /// Encodes for `node`.
    pub fn frame(&self, node: u8) -> CanFrame {
        let mut data = [0; 8];
        data[0..4].copy_from_slice(&self.velocity_actual.to_le_bytes());
        data[4..6].copy_from_slice(&self.error_code.to_le_bytes());
        CanFrame {
            can_id: u32::from(cob::tpdo2(node)),
            len: 6,
            data,
        }
    }

    /// Decodes a TPDO2 payload; its length must be exactly 6.
    pub fn decode(frame: &CanFrame) -> Result<Self, Error> {
        let p = exact(frame, "tpdo2", 6)?;
        Ok(Self {
            velocity_actual: i32::from_le_bytes([p[0], p[1], p[2], p[3]]),
            error_code: u16::from_le_bytes([p[4], p[5]]),
        })
    }
}

/// An emergency message (CiA 301 EMCY).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Emcy {
    /// Error code (CiA 301 / CiA 402 table); 0 means "error reset".
    pub error_code: u16,
    /// Error register (0x1001).
    pub error_register: u8,
    /// Manufacturer-specific bytes.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// Encodes for `node`.
    pub fn frame(&self, node: u8) -> CanFrame {
        let mut data = [0; 8];
        data[0..2].copy_from_slice(&self.error_code.to_le_bytes());
        data[2] = self.error_register;
        data[3..8].copy_from_slice(&self.vendor);
        CanFrame {
            can_id: u32::from(cob::emcy(node)),
            len: 8,
            data,
        }
    }

    /// Decodes an EMCY payload.
    pub fn decode(frame: &CanFrame) -> Result<Self, Error> {
        let p = exact(frame, "emcy", 8)?;
        let mut vendor = [0; 5];
        vendor.copy_from_slice(&p[3..8]);
        Ok(Self {
            error_code: u16::from_le_bytes([p[0], p[1]]),
            error_register: p[2],
            vendor,
        })
    }
}

/// EMCY error codes used by the drives (CiA 301 and CiA 402 tables).
pub mod emcy_code {
    /// Error reset or no error.
    pub const NO_ERROR: u16 = 0x0000;
    /// Generic error.
    pub const GENERIC: u16 = 0x1000;
    /// Mains (DC link) undervoltage: power loss.
    pub const UNDERVOLTAGE: u16 = 0x3220;
    /// Device overtemperature.
    pub const OVERTEMPERATURE: u16 = 0x4210;
    /// Position sensor (encoder) fault.
    pub const ENCODER: u16 = 0x7305;
    /// Brake fault (sub-system error, manufacturer use of the 0x7xxx range).
    pub const BRAKE: u16 = 0x7121;
    /// CAN bus: heartbeat or life guard error of the master.
    pub const HEARTBEAT: u16 = 0x8130;
    /// CAN bus: RPDO timeout (SYNC or setpoints stopped arriving).
    pub const RPDO_TIMEOUT: u16 = 0x8250;
    /// Following error too large.
    pub const FOLLOWING_ERROR: u16 = 0x8611;
    /// Software position limit reached.
    pub const POSITION_LIMIT: u16 = 0x8612;
}

/// Object dictionary indices named in DESIGN.md §2.3.
pub mod od {
    /// Device type.
    pub const DEVICE_TYPE: u16 = 0x1000;
    /// Error register.
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// Manufacturer device name (visible string, segmented upload).
    pub const DEVICE_NAME: u16 = 0x1008;
    /// Consumer heartbeat time (sub 1: node id << 16 | time ms).
    pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
    /// Producer heartbeat time, ms.
    pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
    /// Identity object (vendor, product, revision, serial).
    pub const IDENTITY: u16 = 0x1018;
    /// RPDO1 mapping.
    pub const RPDO1_MAPPING: u16 = 0x1600;
    /// TPDO1 mapping.
    pub const TPDO1_MAPPING: u16 = 0x1A00;
    /// Module description (manufacturer area): sub 1 kind, 2 size, 3 serial, 4 gear ratio ×1000.
    pub const MODULE: u16 = 0x2000;
    /// Error code.
    pub const ERROR_CODE: u16 = 0x603F;
    /// Controlword.
    pub const CONTROLWORD: u16 = 0x6040;
    /// Statusword.
    pub const STATUSWORD: u16 = 0x6041;
    /// Modes of operation.
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    /// Modes of operation display.
    pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
    /// Position actual value.
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// Following error window.
    pub const FOLLOWING_ERROR_WINDOW: u16 = 0x6065;
    /// Velocity actual value.
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    /// Motor rated torque, mN·m.
    pub const RATED_TORQUE: u16 = 0x6076;
    /// Torque actual value, per mille of rated torque.
    pub const TORQUE_ACTUAL: u16 = 0x6077;
    /// Target position.
    pub const TARGET_POSITION: u16 = 0x607A;
    /// Software position limit (sub 1 min, sub 2 max).
    pub const SOFTWARE_POSITION_LIMIT: u16 = 0x607D;
    /// Position encoder resolution (sub 1 increments, sub 2 revolutions).
    pub const ENCODER_RESOLUTION: u16 = 0x608F;
    /// Gear ratio (sub 1 motor revolutions, sub 2 shaft revolutions).
    pub const GEAR_RATIO: u16 = 0x6091;
}

/// CiA 402 mode of operation: cyclic synchronous position.
pub const MODE_CSP: i8 = 8;
/// CiA 402 mode of operation: cyclic synchronous torque.
pub const MODE_CST: i8 = 10;

/// Encoder counts per revolution of the joint output (19-bit absolute encoder).
pub const COUNTS_PER_REV: i64 = 1 << 19;

/// Radians to encoder counts, rounded and saturated to i32.
pub fn rad_to_counts(rad: f64) -> i32 {
    let c = (rad * COUNTS_PER_REV as f64 / std::f64::consts::TAU).round();
    c.clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

/// Encoder counts to radians.
pub fn counts_to_rad(counts: i32) -> f64 {
    f64::from(counts) * std::f64::consts::TAU / COUNTS_PER_REV as f64
}

/// CiA 402 controlword (0x6040).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Controlword(pub u16);

impl Controlword {
    /// Bit 0: switch on.
    pub const SWITCH_ON: u16 = 1 << 0;
    /// Bit 1: enable voltage.
    pub const ENABLE_VOLTAGE: u16 = 1 << 1;
    /// Bit 2: quick stop (active low: 0 requests quick stop).
    pub const QUICK_STOP: u16 = 1 << 2;
    /// Bit 3: enable operation.
    pub const ENABLE_OPERATION: u16 = 1 << 3;
    /// Bit 7: fault reset, acted on at the rising edge.
    pub const FAULT_RESET: u16 = 1 << 7;
    /// Bit 8: halt.
    pub const HALT: u16 = 1 << 8;

    /// "Shutdown": to Ready to switch on.
    pub const SHUTDOWN: Controlword = Controlword(0x0006);
    /// "Switch on": to Switched on.
    pub const SWITCH_ON_CMD: Controlword = Controlword(0x0007);
    /// "Enable operation": to Operation enabled.
    pub const ENABLE_OPERATION_CMD: Controlword = Controlword(0x000F);
    /// "Disable voltage": to Switch on disabled.
    pub const DISABLE_VOLTAGE: Controlword = Controlword(0x0000);
    /// "Quick stop": to Quick stop active.
    pub const QUICK_STOP_CMD: Controlword = Controlword(0x0002);
    /// "Disable operation": back to Switched on.
    pub const DISABLE_OPERATION: Controlword = Controlword(0x0007);
    /// "Fault reset" (the rising edge of bit 7 is what counts).
    pub const FAULT_RESET_CMD: Controlword = Controlword(0x0080);

    /// The device-control command this word encodes (CiA 402 table of commands).
    pub fn command(self) -> DeviceCommand {
        let w = self.0;
        if w & Self::FAULT_RESET != 0 {
            return DeviceCommand::FaultReset;
        }
        if w & Self::ENABLE_VOLTAGE == 0 {
            return DeviceCommand::DisableVoltage;
        }
        if w & Self::QUICK_STOP == 0 {
            return DeviceCommand::QuickStop;
        }
        match w & 0x0F {
            0x06 | 0x0E => DeviceCommand::Shutdown,
            0x07 => DeviceCommand::SwitchOn,
            0x0F => DeviceCommand::EnableOperation,
            _ => DeviceCommand::DisableVoltage,
        }
    }
}

/// The device-control commands of CiA 402.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceCommand {
    /// Shutdown (transitions 2, 6, 8).
    Shutdown,
    /// Switch on (3), also disable operation (5).
    SwitchOn,
    /// Enable operation (4, 16).
    EnableOperation,
    /// Disable voltage (7, 9, 10, 12).
    DisableVoltage,
    /// Quick stop (7, 10, 11).
    QuickStop,
    /// Fault reset (15), on the rising edge of bit 7.
    FaultReset,
}

/// CiA 402 statusword (0x6041).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Statusword(pub u16);

impl Statusword {
    /// Bit 0: ready to switch on.
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    /// Bit 1: switched on.
    pub const SWITCHED_ON: u16 = 1 << 1;
    /// Bit 2: operation enabled.
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    /// Bit 3: fault.
    pub const FAULT: u16 = 1 << 3;
    /// Bit 4: voltage enabled.
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Bit 5: quick stop (active low: 0 while quick stop is active).
    pub const QUICK_STOP: u16 = 1 << 5;
    /// Bit 6: switch on disabled.
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    /// Bit 7: warning.
    pub const WARNING: u16 = 1 << 7;
    /// Bit 9: remote (the controlword is obeyed).
    pub const REMOTE: u16 = 1 << 9;
    /// Bit 10: target reached.
    pub const TARGET_REACHED: u16 = 1 << 10;
    /// Bit 11: internal limit active.
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
    /// Bit 12 in CSP: the drive follows the target.
    pub const FOLLOWING_TARGET: u16 = 1 << 12;
    /// Bit 13 in CSP: following error.
    pub const FOLLOWING_ERROR: u16 = 1 << 13;

    /// The power state this word reports.
    pub fn state(self) -> Cia402State {
        let w = self.0;
        if w & 0x4F == 0x00 {
            Cia402State::NotReadyToSwitchOn
        } else if w & 0x4F == 0x40 {
            Cia402State::SwitchOnDisabled
        } else if w & 0x6F == 0x21 {
            Cia402State::ReadyToSwitchOn
        } else if w & 0x6F == 0x23 {
            Cia402State::SwitchedOn
        } else if w & 0x6F == 0x27 {
            Cia402State::OperationEnabled
        } else if w & 0x6F == 0x07 {
            Cia402State::QuickStopActive
        } else if w & 0x4F == 0x0F {
            Cia402State::FaultReactionActive
        } else if w & 0x4F == 0x08 {
            Cia402State::Fault
        } else {
            Cia402State::NotReadyToSwitchOn
        }
    }
}

/// The states of the CiA 402 power state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cia402State {
    /// Initialising.
    NotReadyToSwitchOn,
    /// Initialised; power stage off.
    SwitchOnDisabled,
    /// After "shutdown".
    ReadyToSwitchOn,
    /// After "switch on": power stage on, no torque.
    SwitchedOn,
    /// Following setpoints.
    OperationEnabled,
    /// Stopping on the quick-stop ramp, or stopped after it.
    QuickStopActive,
    /// Reacting to a fault.
    FaultReactionActive,
    /// Faulted; needs a fault reset.
    Fault,
}

impl Cia402State {
    /// The statusword bits 0–6 that report this state (bit 5 set where quick stop is not active).
    pub fn status_bits(self) -> u16 {
        match self {
            Cia402State::NotReadyToSwitchOn => 0x0000,
            Cia402State::SwitchOnDisabled => 0x0040,
            Cia402State::ReadyToSwitchOn => 0x0021,
            Cia402State::SwitchedOn => 0x0023,
            Cia402State::OperationEnabled => 0x0027,
            Cia402State::QuickStopActive => 0x0007,
            Cia402State::FaultReactionActive => 0x000F,
            Cia402State::Fault => 0x0008,
        }
    }

    /// snake_case name used in telemetry and the simulator API.
    pub fn name(self) -> &'static str {
        match self {
            Cia402State::NotReadyToSwitchOn => "not_ready_to_switch_on",
            Cia402State::SwitchOnDisabled => "switch_on_disabled",
            Cia402State::ReadyToSwitchOn => "ready_to_switch_on",
            Cia402State::SwitchedOn => "switched_on",
            Cia402State::OperationEnabled => "operation_enabled",
            Cia402State::QuickStopActive => "quick_stop_active",
            Cia402State::FaultReactionActive => "fault_reaction_active",
            Cia402State::Fault => "fault",
        }
    }
}

/// SDO abort codes (CiA 301).
pub mod sdo_abort {
    /// Toggle bit not alternated.
    pub const TOGGLE_BIT: u32 = 0x0503_0000;
    /// SDO protocol timed out.
    pub const TIMEOUT: u32 = 0x0504_0000;
    /// Client/server command specifier not valid or unknown.
    pub const INVALID_COMMAND: u32 = 0x0504_0001;
    /// Attempt to read a write-only object.
    pub const WRITE_ONLY: u32 = 0x0601_0001;
    /// Attempt to write a read-only object.
    pub const READ_ONLY: u32 = 0x0601_0002;
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: u32 = 0x0602_0000;
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH_MISMATCH: u32 = 0x0607_0010;
    /// Sub-index does not exist.
    pub const NO_SUB_INDEX: u32 = 0x0609_0011;
    /// Value range of parameter exceeded.
    pub const VALUE_RANGE: u32 = 0x0609_0030;
    /// General error.
    pub const GENERAL: u32 = 0x0800_0000;
}

/// An SDO request, client (master) to server (drive).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SdoRequest {
    /// Initiate upload (read) of index/sub-index.
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Request the next upload segment.
    UploadSegment {
        /// Toggle bit, alternating from 0.
        toggle: bool,
    },
    /// Expedited download (write) of 1 to 4 bytes.
    Download {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// The value, 1 to 4 bytes, little-endian.
        data: Vec<u8>,
    },
    /// Initiate a segmented download of `size` bytes.
    DownloadInitiate {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Total bytes that will follow in segments.
        size: u32,
    },
    /// One download segment of up to 7 bytes.
    DownloadSegment {
        /// Toggle bit, alternating from 0.
        toggle: bool,
        /// The bytes of this segment.
        data: Vec<u8>,
        /// Whether this is the last segment.
        last: bool,
    },
    /// Abort the transfer.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code.
        code: u32,
    },
}

/// An SDO response, server (drive) to client (master).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SdoResponse {
    /// Expedited upload: the value itself (1 to 4 bytes).
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// The value, little-endian.
        data: Vec<u8>,
    },
    /// Segmented upload initiated; `size` bytes follow in segments.
    UploadInitiate {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Total bytes.
        size: u32,
    },
    /// One upload segment of up to 7 bytes.
    UploadSegment {
        /// Toggle bit.
        toggle: bool,
        /// The bytes of this segment.
        data: Vec<u8>,
        /// Whether this is the last segment.
        last: bool,
    },
    /// Download (expedited or initiate) acknowledged.
    Download {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Download segment acknowledged.
    DownloadSegment {
        /// Toggle bit of the acknowledged segment.
        toggle: bool,
    },
    /// The transfer was aborted.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code (see [`sdo_abort`]).
        code: u32,
    },
}

fn mux(p: &[u8]) -> (u16, u8) {
    (u16::from_le_bytes([p[1], p[2]]), p[3])
}

fn put_mux(data: &mut [u8; 8], index: u16, sub: u8) {
    data[1..3].copy_from_slice(&index.to_le_bytes());
    data[3] = sub;
}

fn segment(cs: u8, toggle: bool, bytes: &[u8], last: bool) -> Result<[u8; 8], Error> {
    if bytes.len() > 7 {
        return Err(Error::Invalid {
            what: "sdo segment",
            detail: format!("{} bytes, a segment carries at most 7", bytes.len()),
        });
    }
    let mut data = [0; 8];
    let unused = (7 - bytes.len()) as u8;
    data[0] = cs << 5 | u8::from(toggle) << 4 | unused << 1 | u8::from(last);
    data[1..1 + bytes.len()].copy_from_slice(bytes);
    Ok(data)
}

fn parse_segment(p: &[u8]) -> (bool, Vec<u8>, bool) {
    let toggle = p[0] & 0x10 != 0;
    let unused = usize::from((p[0] >> 1) & 0x07);
    let last = p[0] & 0x01 != 0;
    (toggle, p[1..8 - unused].to_vec(), last)
}

fn sdo_frame(id: u16, data: [u8; 8]) -> CanFrame {
    CanFrame {
        can_id: u32::from(id),
        len: 8,
        data,
    }
}

fn expedited_bytes(what: &'static str, bytes: &[u8]) -> Result<u8, Error> {
    if bytes.is_empty() || bytes.len() > 4 {
        return Err(Error::Invalid {
            what,
            detail: format!(
                "{} bytes, an expedited transfer carries 1 to 4",
                bytes.len()
            ),
        });
    }
    Ok((4 - bytes.len()) as u8)
}

impl SdoRequest {
    /// Encodes for the server `node`.
    pub fn frame(&self, node: u8) -> Result<CanFrame, Error> {
        let mut data = [0u8; 8];
        match self {
            SdoRequest::Upload { index, sub } => {
                data[0] = 0x40;
                put_mux(&mut data, *index, *sub);
            }
            SdoRequest::UploadSegment { toggle } => {
                data[0] = 0x60 | u8::from(*toggle) << 4;
            }
            SdoRequest::Download {
                index,
                sub,
                data: v,
            } => {
                let n = expedited_bytes("sdo download", v)?;
                data[0] = 0x23 | n << 2;
                put_mux(&mut data, *index, *sub);
                data[4..4 + v.len()].copy_from_slice(v);
            }
            SdoRequest::DownloadInitiate { index, sub, size } => {
                data[0] = 0x21;
                put_mux(&mut data, *index, *sub);
                data[4..8].copy_from_slice(&size.to_le_bytes());
            }
            SdoRequest::DownloadSegment {
                toggle,
                data: v,
                last,
            } => data = segment(0, *toggle, v, *last)?,
            SdoRequest::Abort { index, sub, code } => {
                data[0] = 0x80;
                put_mux(&mut data, *index, *sub);
                data[4..8].copy_from_slice(&code.to_le_bytes());
            }
        }
        Ok(sdo_frame(cob::sdo_rx(node), data))
    }

    /// Decodes a request; a command specifier of 0 is a download segment.
    pub fn decode(frame: &CanFrame) -> Result<Self, Error> {
        let p = exact(frame, "sdo request", 8)?;
        let ccs = p[0] >> 5;
        let (index, sub) = mux(p);
        match ccs {
            0 => {
                let (toggle, data, last) = parse_segment(p);
                Ok(SdoRequest::DownloadSegment { toggle, data, last })
            }
            1 => {
                let e = p[0] & 0x02 != 0;
                let s = p[0] & 0x01 != 0;
                if e {
                    let n = if s {
                        usize::from((p[0] >> 2) & 0x03)
                    } else {
                        0
                    };
                    Ok(SdoRequest::Download {
                        index,
                        sub,
                        data: p[4..8 - n].to_vec(),
                    })
                } else {
                    let size = if s {
                        u32::from_le_bytes([p[4], p[5], p[6], p[7]])
                    } else {
                        0
                    };
                    Ok(SdoRequest::DownloadInitiate { index, sub, size })
                }
            }
            2 => Ok(SdoRequest::Upload { index, sub }),
            3 => Ok(SdoRequest::UploadSegment {
                toggle: p[0] & 0x10 != 0,
            }),
            4 => Ok(SdoRequest::Abort {
                index,
                sub,
                code: u32::from_le_bytes([p[4], p[5], p[6], p[7]]),
            }),
            other => Err(Error::Invalid {
                what: "sdo request",
                detail: format!("unknown client command specifier {other}"),
            }),
        }
    }
}

impl SdoResponse {
    /// Encodes as sent by the server `node`.
    pub fn frame(&self, node: u8) -> Result<CanFrame, Error> {
        let mut data = [0u8; 8];
        match self {
            SdoResponse::Upload {
                index,
                sub,
                data: v,
            } => {
                let n = expedited_bytes("sdo upload", v)?;
                data[0] = 0x43 | n << 2;
                put_mux(&mut data, *index, *sub);
                data[4..4 + v.len()].copy_from_slice(v);
            }
            SdoResponse::UploadInitiate { index, sub, size } => {
                data[0] = 0x41;
                put_mux(&mut data, *index, *sub);
                data[4..8].copy_from_slice(&size.to_le_bytes());
            }
            SdoResponse::UploadSegment {
                toggle,
                data: v,
                last,
            } => data = segment(0, *toggle, v, *last)?,
            SdoResponse::Download { index, sub } => {
                data[0] = 0x60;
                put_mux(&mut data, *index, *sub);
            }
            SdoResponse::DownloadSegment { toggle } => {
                data[0] = 0x20 | u8::from(*toggle) << 4;
            }
            SdoResponse::Abort { index, sub, code } => {
                data[0] = 0x80;
                put_mux(&mut data, *index, *sub);
                data[4..8].copy_from_slice(&code.to_le_bytes());
            }
        }
        Ok(sdo_frame(cob::sdo_tx(node), data))
    }

    /// Decodes a response.
    pub fn decode(frame: &CanFrame) -> Result<Self, Error> {
        let p = exact(frame, "sdo response", 8)?;
        let scs = p[0] >> 5;
        let (index, sub) = mux(p);
        match scs {
            0 => {
                let (toggle, data, last) = parse_segment(p);
                Ok(SdoResponse::UploadSegment { toggle, data, last })
            }
            1 => Ok(SdoResponse::DownloadSegment {
                toggle: p[0] & 0x10 != 0,
            }),
            2 => {
                let e = p[0] & 0x02 != 0;
                let s = p[0] & 0x01 != 0;
                if e {
                    let n = if s {
                        usize::from((p[0] >> 2) & 0x03)
                    } else {
                        0
                    };
                    Ok(SdoResponse::Upload {
                        index,
                        sub,
                        data: p[4..8 - n].to_vec(),
                    })
                } else {
                    Ok(SdoResponse::UploadInitiate {
                        index,
                        sub,
                        size: u32::from_le_bytes([p[4], p[5], p[6], p[7]]),
                    })
                }
            }
            3 => Ok(SdoResponse::Download { index, sub }),
            4 => Ok(SdoResponse::Abort {
                index,
                sub,
                code: u32::from_le_bytes([p[4], p[5], p[6], p[7]]),
            }),
            other => Err(Error::Invalid {
                what: "sdo response",
                detail: format!("unknown server command specifier {other}"),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpdo1_bytes_are_little_endian() {
        let f = Rpdo1 {
            controlword: 0x000F,
            target_position: 0x0102_0304,
        }
        .frame(3);
        assert_eq!(f.can_id, 0x203);
        assert_eq!(f.payload(), &[0x0F, 0x00, 0x04, 0x03, 0x02, 0x01]);
        assert_eq!(Rpdo1::decode(&f).unwrap().target_position, 0x0102_0304);
    }

    #[test]
    fn tpdo1_round_trips_and_rejects_wrong_length() {
        let t = Tpdo1 {
            statusword: 0x1637,
            position_actual: -5,
            torque_actual: -300,
        };
        let f = t.frame(6);
        assert_eq!(f.can_id, 0x186);
        assert_eq!(Tpdo1::decode(&f).unwrap(), t);
        let short = CanFrame::new(0x186, &[1, 2, 3]).unwrap();
        assert!(Tpdo1::decode(&short).is_err());
    }

    #[test]
    fn cob_classifies_the_predefined_set() {
        let f = |id| CanFrame::new(id, &[]).unwrap();
        assert_eq!(Cob::of(&f(0x000)), Cob::Nmt);
        assert_eq!(Cob::of(&f(0x080)), Cob::Sync);
        assert_eq!(Cob::of(&f(0x081)), Cob::Emcy(1));
        assert_eq!(Cob::of(&f(0x185)), Cob::Tpdo1(5));
        assert_eq!(Cob::of(&f(0x206)), Cob::Rpdo1(6));
        assert_eq!(Cob::of(&f(0x702)), Cob::Heartbeat(2));
        assert_eq!(Cob::of(&f(0x602)), Cob::SdoRx(2));
        assert_eq!(Cob::of(&f(0x582)), Cob::SdoTx(2));
    }

    #[test]
    fn statusword_states_match_cia402_table() {
        for s in [
            Cia402State::SwitchOnDisabled,
            Cia402State::ReadyToSwitchOn,
            Cia402State::SwitchedOn,
            Cia402State::OperationEnabled,
            Cia402State::QuickStopActive,
            Cia402State::FaultReactionActive,
            Cia402State::Fault,
        ] {
            // Voltage-enabled and remote bits must not change the decoded state.
            assert_eq!(Statusword(s.status_bits() | 0x0210).state(), s, "{s:?}");
        }
        assert_eq!(Statusword(0x0637).state(), Cia402State::OperationEnabled);
    }

    #[test]
    fn controlword_commands_match_cia402_table() {
        assert_eq!(Controlword(0x06).command(), DeviceCommand::Shutdown);
        assert_eq!(Controlword(0x07).command(), DeviceCommand::SwitchOn);
        assert_eq!(Controlword(0x0F).command(), DeviceCommand::EnableOperation);
        assert_eq!(Controlword(0x00).command(), DeviceCommand::DisableVoltage);
        assert_eq!(Controlword(0x02).command(), DeviceCommand::QuickStop);
        assert_eq!(Controlword(0x80).command(), DeviceCommand::FaultReset);
    }

    #[test]
    fn sdo_expedited_bytes() {
        let r = SdoRequest::Upload {
            index: 0x1018,
            sub: 4,
        }
        .frame(2)
        .unwrap();
        assert_eq!(r.can_id, 0x602);
        assert_eq!(r.payload(), &[0x40, 0x18, 0x10, 0x04, 0, 0, 0, 0]);
        let w = SdoRequest::Download {
            index: 0x1017,
            sub: 0,
            data: vec![0x64, 0x00],
        }
        .frame(1)
        .unwrap();
        assert_eq!(w.payload(), &[0x2B, 0x17, 0x10, 0x00, 0x64, 0x00, 0, 0]);
        assert_eq!(
            SdoRequest::decode(&w).unwrap(),
            SdoRequest::Download {
                index: 0x1017,
                sub: 0,
                data: vec![0x64, 0x00]
            }
        );
        let up = SdoResponse::Upload {
            index: 0x1000,
            sub: 0,
            data: 0x0002_0192u32.to_le_bytes().to_vec(),
        }
        .frame(1)
        .unwrap();
        assert_eq!(up.payload()[0], 0x43);
        let abort = SdoResponse::Abort {
            index: 0x1234,
            sub: 0,
            code: sdo_abort::NO_OBJECT,
        }
        .frame(1)
        .unwrap();
        assert_eq!(abort.payload(), &[0x80, 0x34, 0x12, 0, 0, 0, 0x02, 0x06]);
    }

    #[test]
    fn sdo_segments_round_trip() {
        let seg = SdoResponse::UploadSegment {
            toggle: true,
            data: b"J110".to_vec(),
            last: true,
        };
        let f = seg.frame(1).unwrap();
        assert_eq!(f.payload()[0], 0x10 | (3 << 1) | 1);
        assert_eq!(SdoResponse::decode(&f).unwrap(), seg);
        let init = SdoResponse::UploadInitiate {
            index: 0x1008,
            sub: 0,
            size: 20,
        };
        assert_eq!(SdoResponse::decode(&init.frame(1).unwrap()).unwrap(), init);
    }

    #[test]
    fn wire_bits_of_known_frames() {
        let sync = sync_frame();
        let bits = sync.wire_bits();
        // 47 bits without stuffing for a 0-byte frame plus 3 intermission, plus a few stuff bits.
        assert!((50..=60).contains(&bits), "sync is {bits} bits");
        let full = CanFrame::new(0x185, &[0xFF; 8]).unwrap();
        let b = full.wire_bits();
        // 111 bits unstuffed (intermission included); 64 ones add 12 stuff bits; the
        // worst case of a standard 8-byte frame is 135 bits.
        assert!((111 + 12..=135).contains(&b), "full frame is {b} bits");
    }

    #[test]
    fn counts_and_radians() {
        assert_eq!(rad_to_counts(std::f64::consts::TAU), 1 << 19);
        assert!((counts_to_rad(rad_to_counts(1.234_567)) - 1.234_567).abs() < 1.3e-5);
    }
}
