//! The state shared by motion-ctrl's tasks: the register map, the latest PDOs from the bus, the boot's view and the counters.
//!
//! Each part has one writer: the Modbus server writes the setpoints, the bus
//! receiver the node images, the boot task the boot image, the cycle the
//! feedback, the timing and the summary. Locks are held for copies only.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use proto::canopen::{NmtState, Tpdo1, Tpdo2};
use proto::modbus::{FaultCode, MAX_JOINTS};

use crate::cycle::{BootPhase, CycleInput};
use crate::register_map::RegisterMap;
use crate::timing::CycleTiming;

/// What the bus receiver last saw from one node.
#[derive(Debug, Clone, Copy, Default)]
pub struct NodeImage {
    /// Latest TPDO1 not yet taken by the cycle.
    pub tpdo1: Option<Tpdo1>,
    /// Latest TPDO2 not yet taken by the cycle.
    pub tpdo2: Option<Tpdo2>,
    /// Latest EMCY code not yet taken by the cycle.
    pub emcy: Option<u16>,
    /// When the node's last heartbeat arrived.
    pub last_heartbeat: Option<Instant>,
    /// The NMT state that heartbeat reported.
    pub nmt: Option<NmtState>,
}

/// What the boot task has established about the bus.
#[derive(Debug, Clone)]
pub struct BootImage {
    /// Where the boot stands.
    pub phase: BootPhase,
    /// Nodes that sent a boot-up in the current boot.
    pub joints_found: u16,
    /// Nodes configured and started.
    pub started: [bool; MAX_JOINTS],
    /// Restarts seen per node after the first boot.
    pub boot_count: [u32; MAX_JOINTS],
    /// Rated torque per node from 0x6076, mN·m.
    pub rated_torque_mnm: [u32; MAX_JOINTS],
    /// One line for the health endpoint.
    pub detail: String,
}

impl Default for BootImage {
    fn default() -> Self {
        Self {
            phase: BootPhase::Booting,
            joints_found: 0,
            started: [false; MAX_JOINTS],
            boot_count: [0; MAX_JOINTS],
            rated_torque_mnm: [0; MAX_JOINTS],
            detail: "starting".into(),
        }
    }
}

/// What the cycle last concluded, for the health endpoint and the metrics.
#[derive(Debug, Clone, Copy, Default)]
pub struct CycleSummary {
    /// The latched fault.
    pub fault: Option<FaultCode>,
    /// The joint it names.
    pub fault_joint: Option<usize>,
    /// Whether every expected drive is alive and started.
    pub bus_ok: bool,
    /// Whether the master's enable is in force.
    pub enabled: bool,
    /// Bus load over the window, fraction of capacity.
    pub bus_load: f64,
}

/// Counters exposed at /metrics.
#[derive(Debug, Default)]
pub struct Counters {
    /// Modbus requests answered, exceptions included.
    pub modbus_requests: AtomicU64,
    /// Modbus requests answered with an exception.
    pub modbus_exceptions: AtomicU64,
    /// Modbus connections accepted.
    pub modbus_connections: AtomicU64,
    /// EMCY messages received.
    pub emcy: AtomicU64,
    /// PDOs of the wrong length, dropped.
    pub bad_pdos: AtomicU64,
    /// Sends that failed on the bus.
    pub send_errors: AtomicU64,
    /// Boot-ups seen.
    pub boot_ups: AtomicU64,
}

impl Counters {
    /// Adds one to `c`.
    pub fn bump(c: &AtomicU64) {
        c.fetch_add(1, Ordering::Relaxed);
    }
}

/// Everything the tasks share.
#[derive(Debug)]
pub struct ProcessImage {
    /// Joints of the expected assembly.
    pub dof: usize,
    /// The Modbus register map.
    pub registers: Mutex<RegisterMap>,
    /// Per node, from the bus receiver.
    pub nodes: Mutex<[NodeImage; MAX_JOINTS]>,
    /// From the boot task.
    pub boot: Mutex<BootImage>,
    /// Bits of the frames seen since the cycle last took them.
    pub bus_bits: AtomicU64,
    /// Cycle timing statistics.
    pub timing: Mutex<CycleTiming>,
    /// The cycle's last conclusions.
    pub summary: Mutex<CycleSummary>,
    /// Counters.
    pub counters: Counters,
}

impl ProcessImage {
    /// A fresh image for `dof` joints and a cycle of `timing`'s period.
    pub fn new(dof: usize, timing: CycleTiming) -> Self {
        Self {
            dof,
            registers: Mutex::new(RegisterMap::new()),
            nodes: Mutex::new([NodeImage::default(); MAX_JOINTS]),
            boot: Mutex::new(BootImage::default()),
            bus_bits: AtomicU64::new(0),
            timing: Mutex::new(timing),
            summary: Mutex::new(CycleSummary::default()),
            counters: Counters::default(),
        }
    }

    /// Takes the cycle's inputs: the setpoints and what arrived since the last cycle.
    pub fn take_input(&self, now: Instant, input: &mut CycleInput) {
        input.setpoints = lock(&self.registers).setpoints();
        {
            let boot = lock(&self.boot);
            input.boot = boot.phase;
            input.joints_found = boot.joints_found;
            for j in 0..MAX_JOINTS {
                input.nodes[j].started = boot.started[j];
                input.nodes[j].boot_count = boot.boot_count[j];
                input.nodes[j].rated_torque_mnm = boot.rated_torque_mnm[j];
            }
        }
        {
            let mut nodes = lock(&self.nodes);
            for (n, i) in nodes.iter_mut().zip(input.nodes.iter_mut()) {
                i.tpdo1 = n.tpdo1.take();
                i.tpdo2 = n.tpdo2.take();
                i.emcy = n.emcy.take();
                i.heartbeat_age_ms = n.last_heartbeat.map(|t| {
                    now.saturating_duration_since(t)
                        .as_millis()
                        .min(u128::from(u32::MAX)) as u32
                });
            }
        }
        input.bus_bits = self.bus_bits.swap(0, Ordering::Relaxed);
    }
}

/// Locks a mutex, going on with the data if a panicking task poisoned it:
/// every value here is a plain copy that stays consistent.
pub fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
