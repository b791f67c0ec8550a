//! Every wire format of modarm, and nothing that opens a socket.
//!
//! Architecture invariant: a byte or a JSON field that crosses a process
//! boundary is defined here and only here. The services convert between these
//! wire types and their own domain types at their edges.

pub mod canopen;
pub mod health;
pub mod hmi;
pub mod metrics;
pub mod modbus;
pub mod sim;
pub mod timing;
pub mod vcan;

/// Default TCP/UDP ports of the services (DESIGN.md §1).
pub mod ports {
    /// upper-hmi: the web console (HTTP and WebSocket).
    pub const UPPER_HMI: u16 = 8080;
    /// master-pc: the NDJSON command link.
    pub const MASTER_PC: u16 = 7100;
    /// master-pc: health and Prometheus metrics over HTTP.
    pub const MASTER_PC_HTTP: u16 = 7101;
    /// motion-ctrl: Modbus TCP on loopback (502 inside containers).
    pub const MOTION_CTRL_MODBUS: u16 = 1502;
    /// motion-ctrl: health and Prometheus metrics over HTTP.
    pub const MOTION_CTRL_HTTP: u16 = 7201;
    /// drive-sim: the control API, health and metrics over HTTP.
    pub const DRIVE_SIM_HTTP: u16 = 7300;
    /// The virtual CAN bus: UDP port of the multicast group.
    pub const VCAN: u16 = 47000;
}

/// Error of a codec in this crate: what was wrong with the bytes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Error {
    /// A datagram or frame is shorter than its format requires.
    #[error("{what} is {got} bytes, at least {need} are required")]
    TooShort {
        /// Which message was being decoded.
        what: &'static str,
        /// Bytes present.
        got: usize,
        /// Bytes required.
        need: usize,
    },
    /// A field holds a value the format does not allow.
    #[error("{what}: {detail}")]
    Invalid {
        /// Which message or field.
        what: &'static str,
        /// What was wrong with it.
        detail: String,
    },
}
