//! The state shared by motion-ctrl's tasks: the register map, the latest PDOs from the bus, the boot's view and the counters.
//!
//! Each part has one writer: the Modbus server writes the setpoints, the bus
//! receiver the node images, the boot task the boot image, the cycle the
//! feedback, the timing and the summary. Locks are held for copies only, and
//! the cycle thread never waits on one: it tries a lock for a few
//! microseconds and, if a task holds it, goes on with the previous cycle's
//! values (counted in `cycle_contended`). Timing and counters are atomics.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, OnceLock, TryLockError};
use std::thread::Thread;
use std::time::{Duration, Instant};

use proto::canopen::{NmtState, Tpdo1, Tpdo2};
use proto::modbus::{FaultCode, MAX_JOINTS};

use crate::command_block::CommandBlock;
use crate::cycle::{BootPhase, CycleInput};
use crate::interpolator::SampleClock;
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
    /// The last TPDO1 position accepted and when it arrived, for the
    /// plausibility check of the next one.
    pub accepted: Option<(i32, Instant)>,
    /// TPDO1s refused as implausible in a row.
    pub implausible_run: u32,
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
    /// Times the interpolator's speed or acceleration limit started to act on a joint.
    pub limited_events: u64,
    /// The joint the limit acted on last.
    pub limited_joint: Option<usize>,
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
    /// Writes refused with exception 06 because another connection holds the setpoint block.
    pub modbus_busy: AtomicU64,
    /// EMCY messages received.
    pub emcy: AtomicU64,
    /// PDOs of the wrong length, dropped.
    pub bad_pdos: AtomicU64,
    /// TPDO1s whose position jumped further than a joint can move: dropped.
    pub implausible_pdos: AtomicU64,
    /// Sends that failed on the bus.
    pub send_errors: AtomicU64,
    /// Boot-ups seen.
    pub boot_ups: AtomicU64,
    /// Cycle-thread accesses that found a lock held and used the previous cycle's values.
    pub cycle_contended: AtomicU64,
    /// Quick stops sent at once between two SYNCs, on the master's raising the quick stop bit.
    pub urgent_quick_stops: AtomicU64,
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
    /// The monotonic origin of `setpoints_at_ns`.
    pub origin: Instant,
    /// The Modbus register map.
    pub registers: Mutex<RegisterMap>,
    /// Which Modbus connection may write the setpoints; taken after `registers`.
    pub command_block: Mutex<CommandBlock>,
    /// The id the next Modbus connection gets, for `command_block`.
    pub next_connection: AtomicU64,
    /// When the master last wrote its sequence register, ns after `origin` plus
    /// one (0: never); stored while `registers` is held, so the pair is consistent.
    pub setpoints_at_ns: AtomicU64,
    /// The master's sample clock, fed by the Modbus server under `registers`.
    pub sample_clock: Mutex<SampleClock>,
    /// The master's cycle, ns, for the sample clock.
    pub master_period_ns: u64,
    /// Per node, from the bus receiver.
    pub nodes: Mutex<[NodeImage; MAX_JOINTS]>,
    /// From the boot task.
    pub boot: Mutex<BootImage>,
    /// Bits of the frames seen since the cycle last took them.
    pub bus_bits: AtomicU64,
    /// Cycle timing statistics, written by the cycle thread only.
    pub timing: CycleTiming,
    /// The cycle's last conclusions.
    pub summary: Mutex<CycleSummary>,
    /// Counters.
    pub counters: Counters,
    /// The master raised the quick stop bit since the cycle thread last
    /// looked: it sends the quick stop to the drives at once, ahead of the
    /// next SYNC ([`ProcessImage::quick_stop_now`]).
    pub urgent_quick_stop: AtomicBool,
    /// The cycle thread, to wake it for an urgent quick stop.
    pub cycle_thread: OnceLock<Thread>,
}

impl ProcessImage {
    /// The same image for a master cycle of `period` (2 ms unless set).
    pub fn with_master_period(mut self, period: Duration) -> Self {
        self.master_period_ns = period.as_nanos().clamp(1, u128::from(u64::MAX)) as u64;
        self
    }

    /// A fresh image for `dof` joints and a cycle of `timing`'s period.
    pub fn new(dof: usize, timing: CycleTiming) -> Self {
        Self {
            dof,
            origin: Instant::now(),
            registers: Mutex::new(RegisterMap::new()),
            command_block: Mutex::new(CommandBlock::default()),
            next_connection: AtomicU64::new(1),
            setpoints_at_ns: AtomicU64::new(0),
            sample_clock: Mutex::new(SampleClock::default()),
            master_period_ns: 2_000_000,
            nodes: Mutex::new([NodeImage::default(); MAX_JOINTS]),
            boot: Mutex::new(BootImage::default()),
            bus_bits: AtomicU64::new(0),
            timing,
            summary: Mutex::new(CycleSummary::default()),
            counters: Counters::default(),
            urgent_quick_stop: AtomicBool::new(false),
            cycle_thread: OnceLock::new(),
        }
    }

    /// Asks the cycle thread to send the quick stop now rather than after
    /// the next SYNC: the drives then apply it at that SYNC, a cycle sooner.
    pub fn quick_stop_now(&self) {
        self.urgent_quick_stop.store(true, Ordering::Release);
        if let Some(t) = self.cycle_thread.get() {
            t.unpark();
        }
    }

    /// Records that the master wrote `sequence` now; call with `registers` held.
    /// The stamp is the master's estimated sample time (see [`SampleClock`]).
    pub fn stamp_setpoints(&self, sequence: u16, now: Instant) {
        let ns = now.saturating_duration_since(self.origin).as_nanos();
        let ns = ns.min(u128::from(u64::MAX - 1)) as u64;
        let est = lock(&self.sample_clock).observe(sequence, ns, self.master_period_ns);
        self.setpoints_at_ns.store(est + 1, Ordering::Relaxed);
    }

    /// Takes the cycle's inputs: the setpoints, their age at `now`, and what
    /// arrived since the last cycle. Never waits for a lock: where one is held,
    /// `input` keeps the previous cycle's values, aged by one period.
    pub fn take_input(&self, now: Instant, input: &mut CycleInput) {
        let period_ms = self.timing.period().as_millis() as u32;
        match try_lock_briefly(&self.registers) {
            Some(r) => {
                input.setpoints = r.setpoints();
                let at = self.setpoints_at_ns.load(Ordering::Relaxed);
                input.setpoint_age_us = (at != 0).then(|| {
                    let at = self.origin + Duration::from_nanos(at - 1);
                    // Signed: the sample clock may put an early arrival after `now`.
                    let us = now.saturating_duration_since(at).as_micros() as i128
                        - at.saturating_duration_since(now).as_micros() as i128;
                    us.clamp(i128::from(i32::MIN), i128::from(i32::MAX)) as i32
                });
            }
            None => {
                self.contended();
                let period_us = i32::try_from(self.timing.period().as_micros()).unwrap_or(i32::MAX);
                input.setpoint_age_us = input.setpoint_age_us.map(|a| a.saturating_add(period_us));
            }
        }
        match try_lock_briefly(&self.boot) {
            Some(boot) => {
                input.boot = boot.phase;
                input.joints_found = boot.joints_found;
                for j in 0..MAX_JOINTS {
                    input.nodes[j].started = boot.started[j];
                    input.nodes[j].boot_count = boot.boot_count[j];
                    input.nodes[j].rated_torque_mnm = boot.rated_torque_mnm[j];
                }
            }
            None => self.contended(),
        }
        match try_lock_briefly(&self.nodes) {
            Some(mut nodes) => {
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
            None => {
                // The PDOs stay in the image for the next cycle; this one sees none.
                self.contended();
                for i in input.nodes.iter_mut() {
                    i.tpdo1 = None;
                    i.tpdo2 = None;
                    i.emcy = None;
                    i.heartbeat_age_ms = i.heartbeat_age_ms.map(|a| a.saturating_add(period_ms));
                }
            }
        }
        input.bus_bits = self.bus_bits.swap(0, Ordering::Relaxed);
    }

    /// Publishes the cycle's feedback block and summary; where a lock is held,
    /// that part waits for the next cycle.
    pub fn publish(&self, feedback: &proto::modbus::Feedback, summary: CycleSummary) {
        match try_lock_briefly(&self.registers) {
            Some(mut r) => r.set_feedback(feedback),
            None => self.contended(),
        }
        match try_lock_briefly(&self.summary) {
            Some(mut s) => *s = summary,
            None => self.contended(),
        }
    }

    fn contended(&self) {
        Counters::bump(&self.counters.cycle_contended);
    }
}

/// Tries a lock for a few microseconds: every holder only copies a few hundred
/// bytes, so a lock still held after that belongs to a preempted task, and the
/// cycle must not wait for it. Goes on with the data if a panic poisoned it.
pub fn try_lock_briefly<T>(m: &Mutex<T>) -> Option<MutexGuard<'_, T>> {
    for _ in 0..200 {
        match m.try_lock() {
            Ok(g) => return Some(g),
            Err(TryLockError::Poisoned(e)) => return Some(e.into_inner()),
            Err(TryLockError::WouldBlock) => std::hint::spin_loop(),
        }
    }
    None
}

/// Locks a mutex, going on with the data if a panicking task poisoned it:
/// every value here is a plain copy that stays consistent.
pub fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
