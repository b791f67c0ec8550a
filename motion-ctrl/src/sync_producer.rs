//! The bus cycle task: an absolute-deadline SYNC producer that runs read → update → write each period, and the master's heartbeat producer.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use canbus::Bus;
use proto::canopen::{sync_frame, CanFrame, Controlword, NmtCommand, NmtState, Rpdo1};
use proto::modbus::FaultCode;
use tokio::sync::broadcast;
use tokio::time::Instant;

use crate::boot::MASTER_NODE;
use crate::cycle::{Cycle, CycleInput, CycleOutput};
use crate::process_image::{lock, CycleSummary, ProcessImage};

/// Period of the master's heartbeat (node 127).
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(100);
/// Cycles of Shutdown controlwords sent when motion-ctrl stops, before NMT Pre-operational.
const SHUTDOWN_CYCLES: u32 = 5;

/// Sends a frame; failures are counted and logged, the first and every thousandth.
async fn send(bus: &Bus, image: &ProcessImage, frame: &CanFrame) {
    if let Err(e) = bus.send(frame).await {
        let n = image.counters.send_errors.fetch_add(1, Ordering::Relaxed) + 1;
        if n == 1 || n.is_multiple_of(1000) {
            tracing::warn!(count = n, "a frame could not be sent: {e}");
        }
    }
}

/// Runs the bus cycle until shutdown, then leaves the drives with brakes engaged.
pub async fn run(
    bus: Bus,
    image: Arc<ProcessImage>,
    mut cycle: Cycle,
    period: Duration,
    mut shutdown: broadcast::Receiver<()>,
) {
    let dof = image.dof;
    let origin = Instant::now();
    let mut deadline = origin + period;
    let mut input = CycleInput::default();
    let mut out = CycleOutput::default();
    let mut last_fault = FaultCode::None;
    loop {
        tokio::select! {
            biased;
            _ = shutdown.recv() => break,
            _ = tokio::time::sleep_until(deadline) => {}
        }
        let start = Instant::now();
        let behind = lock(&image.timing).record(deadline - origin, start - origin);
        // Skip the periods already lost rather than bursting SYNCs to catch up.
        deadline += period * (1 + behind);

        // SYNC first, at the deadline: the drives sample on it and answer with TPDO1.
        send(&bus, &image, &sync_frame()).await;
        image.take_input(start.into_std(), &mut input);
        cycle.update(&input, &mut out);
        for j in 0..dof {
            if out.send[j] {
                send(&bus, &image, &out.rpdo[j].frame((j + 1) as u8)).await;
            }
        }
        lock(&image.registers).set_feedback(&out.feedback);
        let fault = cycle.fault();
        *lock(&image.summary) = CycleSummary {
            fault: (fault != FaultCode::None).then_some(fault),
            fault_joint: cycle.fault_joint(),
            bus_ok: out.feedback.status.has(proto::modbus::StatusWord::BUS_OK),
            enabled: cycle.enabled(),
            bus_load: cycle.bus_load(),
        };
        if fault != last_fault {
            match (fault, cycle.fault_joint()) {
                (FaultCode::None, _) => tracing::info!("fault cleared by the master's reset"),
                (f, Some(j)) => tracing::warn!(
                    fault = f.name(),
                    joint = j,
                    node = j + 1,
                    "drives quick-stopped: {} at joint {j}; clear the cause, then fault reset and enable",
                    f.name()
                ),
                (f, None) => tracing::warn!(
                    fault = f.name(),
                    "drives quick-stopped: {}; clear the cause, then fault reset and enable",
                    f.name()
                ),
            }
            last_fault = fault;
        }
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
            send(&bus, &image, &rpdo.frame((j + 1) as u8)).await;
        }
        send(&bus, &image, &sync_frame()).await;
        tokio::time::sleep(period.max(Duration::from_millis(2))).await;
    }
    send(&bus, &image, &NmtCommand::PreOperational.frame(0)).await;
}

/// Produces the master's heartbeat (node 127, Operational) until shutdown.
pub async fn heartbeat(bus: Bus, image: Arc<ProcessImage>, mut shutdown: broadcast::Receiver<()>) {
    let mut tick = tokio::time::interval(HEARTBEAT_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.recv() => return,
            _ = tick.tick() => {
                send(&bus, &image, &NmtState::Operational.heartbeat(MASTER_NODE)).await;
            }
        }
    }
}
