//! The bus cycle: an absolute-deadline SYNC producer on its own OS thread that runs read → update → write each period, the master's heartbeat producer, and the task that reports the cycle's conclusions.
//!
//! tokio's timer has a granularity of 1 ms, too coarse for a 1–2 ms cycle, so
//! the cycle runs on a dedicated thread: it sleeps to a little before each
//! deadline on the monotonic clock (`Instant`), spins the rest, and then does
//! its work without allocating, logging or waiting for a lock. Frames go out
//! through the bus's non-blocking socket, driven to completion on this thread:
//! a datagram socket takes a frame at once unless the host is out of socket
//! buffers, and only then does the send wait for it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use canbus::Bus;
use proto::canopen::{sync_frame, CanFrame, Controlword, NmtCommand, NmtState, Rpdo1};
use proto::modbus::FaultCode;
use tokio::sync::{broadcast, oneshot};

use crate::boot::MASTER_NODE;
use crate::cycle::{Cycle, CycleInput, CycleOutput};
use crate::process_image::{lock, CycleSummary, ProcessImage};

/// Period of the master's heartbeat (node 127).
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(100);
/// Cycles of Shutdown controlwords sent when motion-ctrl stops, before NMT Pre-operational.
const SHUTDOWN_CYCLES: u32 = 5;
/// How often the reporter looks at the cycle's conclusions.
const REPORT_PERIOD: Duration = Duration::from_millis(10);

/// The SYNC producer and its cycle, ready to run on a thread of its own.
pub struct SyncProducer {
    /// The bus the SYNCs and RPDOs go to.
    pub bus: Bus,
    /// Where the inputs come from and the outputs go.
    pub image: Arc<ProcessImage>,
    /// The pure update step.
    pub cycle: Cycle,
    /// The bus cycle.
    pub period: Duration,
    /// How long before each deadline the thread stops sleeping and spins.
    pub spin: Duration,
    /// SCHED_FIFO priority to ask for (1–99), 0 to stay at the normal policy.
    pub rt_priority: u8,
}

impl SyncProducer {
    /// Starts the cycle thread; it runs until `stop` is set, then leaves the
    /// drives with brakes engaged. The returned receiver resolves when the
    /// thread has finished (also if it panicked).
    pub fn spawn(self, stop: Arc<AtomicBool>) -> std::io::Result<oneshot::Receiver<()>> {
        let (done_tx, done_rx) = oneshot::channel();
        std::thread::Builder::new()
            .name("bus-cycle".into())
            .spawn(move || {
                let _done = done_tx;
                self.run(&stop);
            })?;
        Ok(done_rx)
    }

    /// Sends a frame from the cycle thread: the socket is non-blocking, so
    /// this completes at once unless the host has no buffer for it.
    fn send(&self, frame: &CanFrame) {
        if let Err(e) = futures::executor::block_on(self.bus.send(frame)) {
            let n = self
                .image
                .counters
                .send_errors
                .fetch_add(1, Ordering::Relaxed)
                + 1;
            // Logging is I/O: only the first failure, and then every thousandth.
            if n == 1 || n.is_multiple_of(1000) {
                tracing::warn!(count = n, "a frame could not be sent: {e}");
            }
        }
    }

    fn run(mut self, stop: &AtomicBool) {
        if self.rt_priority > 0 {
            raise_priority(self.rt_priority);
        }
        let dof = self.image.dof;
        let period = self.period;
        let mut input = CycleInput::default();
        let mut out = CycleOutput::default();
        let origin = Instant::now();
        let mut deadline = origin + period;
        let _ = self.image.cycle_thread.set(std::thread::current());
        while !stop.load(Ordering::Relaxed) {
            while wait_until(deadline, self.spin, &self.image.urgent_quick_stop) {
                // The master raised the quick stop between two SYNCs: the
                // quick stop goes to every drive now, holding its last
                // target, so that the drives apply it at the coming SYNC,
                // not the one after. The cycle sends it again after that
                // SYNC, as it does for every trip.
                self.image.urgent_quick_stop.store(false, Ordering::Release);
                for j in 0..dof {
                    let rpdo = Rpdo1 {
                        controlword: Controlword::QUICK_STOP_CMD.0,
                        target_position: out.rpdo[j].target_position,
                    };
                    self.send(&rpdo.frame((j + 1) as u8));
                }
                crate::process_image::Counters::bump(&self.image.counters.urgent_quick_stops);
            }
            let start = Instant::now();
            let behind = self.image.timing.record(deadline - origin, start - origin);
            // Skip the periods already lost rather than bursting SYNCs to catch up.
            deadline += period * (1 + behind);

            // Read: SYNC first, at the deadline (the drives sample on it and
            // answer with TPDO1), then what arrived during the last period.
            self.send(&sync_frame());
            self.image.take_input(start, &mut input);
            input.periods = u16::try_from(1 + behind).unwrap_or(u16::MAX);
            // Update: pure, no I/O.
            self.cycle.update(&input, &mut out);
            // Write: the RPDO1s, applied by the drives at the next SYNC, and the feedback block.
            for j in 0..dof {
                if out.send[j] {
                    self.send(&out.rpdo[j].frame((j + 1) as u8));
                }
            }
            let fault = self.cycle.fault();
            self.image.publish(
                &out.feedback,
                CycleSummary {
                    fault: (fault != FaultCode::None).then_some(fault),
                    fault_joint: self.cycle.fault_joint(),
                    bus_ok: out.feedback.status.has(proto::modbus::StatusWord::BUS_OK),
                    enabled: self.cycle.enabled(),
                    bus_load: self.cycle.bus_load(),
                    limited_events: self.cycle.limited_events(),
                    limited_joint: self.cycle.limited_joint(),
                },
            );
        }

        // Stop: Shutdown (power stage off, brakes engage) to every drive, applied at
        // the next SYNCs, then Pre-operational so no drive acts on stale PDOs.
        tracing::info!("stopping: commanding Shutdown so every brake engages");
        for _ in 0..SHUTDOWN_CYCLES {
            for j in 0..dof {
                let rpdo = Rpdo1 {
                    controlword: Controlword::SHUTDOWN.0,
                    target_position: out.rpdo[j].target_position,
                };
                self.send(&rpdo.frame((j + 1) as u8));
            }
            self.send(&sync_frame());
            std::thread::sleep(period.max(Duration::from_millis(2)));
        }
        self.send(&NmtCommand::PreOperational.frame(0));
    }
}

/// Sleeps until `spin` before `deadline`, then spins until the deadline: the
/// OS wakes a sleeping thread tens of microseconds late, a spinning one is on
/// time. Returns `true` early when `urgent` is set (the thread is unparked
/// for it), `false` at the deadline.
fn wait_until(deadline: Instant, spin: Duration, urgent: &AtomicBool) -> bool {
    loop {
        if urgent.load(Ordering::Acquire) {
            return true;
        }
        let now = Instant::now();
        if now >= deadline {
            return false;
        }
        let left = deadline - now;
        if left > spin {
            std::thread::park_timeout(left - spin);
        } else {
            std::hint::spin_loop();
        }
    }
}

/// Asks for SCHED_FIFO at `priority` for the calling thread with `chrt`, as
/// std has no call for it and this crate has no unsafe code. Logs the outcome.
fn raise_priority(priority: u8) {
    let tid = std::fs::read_link("/proc/thread-self")
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()));
    let Some(tid) = tid else {
        tracing::warn!(
            "cannot find the cycle thread's id in /proc/thread-self; it runs at normal priority"
        );
        return;
    };
    let status = std::process::Command::new("chrt")
        .args(["-f", "-p", &priority.to_string(), &tid])
        .stderr(std::process::Stdio::null())
        .status();
    match status {
        Ok(s) if s.success() => {
            tracing::info!(tid, priority, "the bus cycle thread runs at SCHED_FIFO")
        }
        _ => tracing::warn!(
            tid,
            priority,
            "cannot raise the bus cycle thread to SCHED_FIFO (needs chrt and CAP_SYS_NICE); it runs at normal priority"
        ),
    }
}

/// Logs the cycle's conclusions until shutdown: fault transitions and setpoint
/// jumps that the limits turned into ramps. The cycle thread does no logging.
pub async fn report(image: Arc<ProcessImage>, mut shutdown: broadcast::Receiver<()>) {
    let mut tick = tokio::time::interval(REPORT_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last = CycleSummary::default();
    loop {
        tokio::select! {
            _ = shutdown.recv() => return,
            _ = tick.tick() => {}
        }
        let now = *lock(&image.summary);
        if now.fault != last.fault {
            match (now.fault, now.fault_joint) {
                (None, _) => tracing::info!("fault cleared by the master's reset"),
                (Some(f), Some(j)) => tracing::warn!(
                    fault = f.name(),
                    joint = j,
                    node = j + 1,
                    "drives quick-stopped: {} at joint {j}; clear the cause, then fault reset and enable",
                    f.name()
                ),
                (Some(f), None) => tracing::warn!(
                    fault = f.name(),
                    "drives quick-stopped: {}; clear the cause, then fault reset and enable",
                    f.name()
                ),
            }
        }
        if now.limited_events > last.limited_events {
            tracing::warn!(
                joint = now.limited_joint,
                total = now.limited_events,
                "the master's setpoint jumped beyond the speed or acceleration limit; the joint ramps to it instead (check the master's planner)"
            );
        }
        last = now;
    }
}

/// Produces the master's heartbeat (node 127, Operational) until shutdown.
pub async fn heartbeat(bus: Bus, image: Arc<ProcessImage>, mut shutdown: broadcast::Receiver<()>) {
    let mut tick = tokio::time::interval(HEARTBEAT_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.recv() => return,
            _ = tick.tick() => {
                if let Err(e) = bus.send(&NmtState::Operational.heartbeat(MASTER_NODE)).await {
                    let n = image.counters.send_errors.fetch_add(1, Ordering::Relaxed) + 1;
                    if n == 1 || n.is_multiple_of(1000) {
                        tracing::warn!(count = n, "a frame could not be sent: {e}");
                    }
                }
            }
        }
    }
}
