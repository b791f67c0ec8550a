//! The bus receiver: sorts every frame on the bus into the process image, the SDO client and the boot task.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use canbus::Bus;
use proto::canopen::{CanFrame, Cob, Emcy, NmtState, Tpdo1, Tpdo2};
use tokio::sync::{broadcast, mpsc};

use crate::process_image::{lock, Counters, ProcessImage};

/// Where the receiver hands frames that are not PDOs.
pub struct Routes {
    /// SDO responses, for the SDO client.
    pub sdo: mpsc::Sender<(u8, CanFrame)>,
    /// Node ids of boot-up messages, for the boot task.
    pub boot_ups: mpsc::Sender<u8>,
}

/// Runs until shutdown: every frame counts towards the bus load; PDOs, EMCYs
/// and heartbeats of the expected nodes go to the process image.
pub async fn run(
    bus: Bus,
    image: Arc<ProcessImage>,
    routes: Routes,
    mut shutdown: broadcast::Receiver<()>,
) {
    let dof = image.dof;
    let node_index = |n: u8| (n >= 1 && usize::from(n) <= dof).then(|| usize::from(n) - 1);
    loop {
        let frame = tokio::select! {
            _ = shutdown.recv() => return,
            r = bus.recv() => match r {
                Ok(f) => f,
                Err(e) => {
                    tracing::error!("motion-ctrl lost the can bus: {e}; restart it once the bus is back");
                    return;
                }
            },
        };
        image
            .bus_bits
            .fetch_add(u64::from(frame.wire_bits()), Ordering::Relaxed);
        match Cob::of(&frame) {
            Cob::Tpdo1(n) => {
                let Some(j) = node_index(n) else { continue };
                match Tpdo1::decode(&frame) {
                    Ok(t) => {
                        let now = Instant::now();
                        let mut nodes = lock(&image.nodes);
                        let node = &mut nodes[j];
                        if plausible(node.accepted, t.position_actual, now) {
                            node.accepted = Some((t.position_actual, now));
                            node.implausible_run = 0;
                            node.tpdo1 = Some(t);
                        } else {
                            // Left out, as a lost frame would be: a joint whose
                            // feedback stays implausible goes silent and trips
                            // the drive-lost supervision.
                            node.implausible_run += 1;
                            let run = node.implausible_run;
                            drop(nodes);
                            implausible(&image, n, run);
                        }
                    }
                    Err(e) => bad_pdo(&image, n, &e),
                }
            }
            Cob::Tpdo2(n) => {
                let Some(j) = node_index(n) else { continue };
                match Tpdo2::decode(&frame) {
                    Ok(t) => lock(&image.nodes)[j].tpdo2 = Some(t),
                    Err(e) => bad_pdo(&image, n, &e),
                }
            }
            Cob::Emcy(n) => {
                Counters::bump(&image.counters.emcy);
                match Emcy::decode(&frame) {
                    Ok(e) => {
                        if e.error_code == 0 {
                            tracing::info!(node = n, "drive reset its error");
                        } else {
                            tracing::warn!(
                                node = n,
                                code = format_args!("{:#06x}", e.error_code),
                                register = e.error_register,
                                "drive reported an emergency"
                            );
                        }
                        if let Some(j) = node_index(n) {
                            lock(&image.nodes)[j].emcy = Some(e.error_code);
                        }
                    }
                    Err(e) => bad_pdo(&image, n, &e),
                }
            }
            Cob::Heartbeat(n) => match NmtState::decode(&frame) {
                Ok(NmtState::BootUp) => {
                    Counters::bump(&image.counters.boot_ups);
                    if let Some(j) = node_index(n) {
                        // A restarted drive may report any position: start over.
                        let mut nodes = lock(&image.nodes);
                        nodes[j].accepted = None;
                        nodes[j].implausible_run = 0;
                    }
                    if routes.boot_ups.try_send(n).is_err() {
                        tracing::warn!(node = n, "boot-up dropped: the boot task is behind");
                    }
                }
                Ok(state) => {
                    if let Some(j) = node_index(n) {
                        let mut nodes = lock(&image.nodes);
                        nodes[j].last_heartbeat = Some(Instant::now());
                        nodes[j].nmt = Some(state);
                    }
                }
                Err(e) => tracing::debug!(node = n, "ignored a heartbeat: {e}"),
            },
            Cob::SdoTx(n) => {
                // Only the boot's transfers wait on these; a full queue means nobody is.
                let _ = routes.sdo.try_send((n, frame));
            }
            _ => {}
        }
    }
}

/// Fastest a joint module's output can turn, rad/s, with margin: the paper's
/// modules reach about 3 rad/s at the output.
pub const PLAUSIBLE_SPEED: f64 = 8.0;
/// Position noise and quantisation allowed on top, encoder counts (≈ 1.4 mrad).
pub const PLAUSIBLE_MARGIN_COUNTS: f64 = 120.0;

/// Whether a TPDO1 position `counts` at `now` can follow the last accepted one:
/// no joint moves further between two frames than its speed allows. The
/// virtual bus has no CRC, and a real one can pass a damaged frame rarely;
/// a flipped high bit of the position must not reach the master as motion.
pub fn plausible(last: Option<(i32, Instant)>, counts: i32, now: Instant) -> bool {
    let Some((p0, t0)) = last else {
        return true;
    };
    let dt = now.saturating_duration_since(t0).as_secs_f64();
    let per_rad = proto::canopen::COUNTS_PER_REV as f64 / std::f64::consts::TAU;
    let bound = PLAUSIBLE_SPEED * dt * per_rad + PLAUSIBLE_MARGIN_COUNTS;
    (f64::from(counts) - f64::from(p0)).abs() <= bound
}

fn implausible(image: &ProcessImage, node: u8, run: u32) {
    Counters::bump(&image.counters.implausible_pdos);
    let count = image.counters.implausible_pdos.load(Ordering::Relaxed);
    if count == 1 || count.is_multiple_of(100) || run == 10 {
        tracing::warn!(
            node,
            count,
            in_a_row = run,
            "dropped a TPDO1 whose position jumped further than the joint can move"
        );
    }
}

fn bad_pdo(image: &ProcessImage, node: u8, e: &proto::Error) {
    Counters::bump(&image.counters.bad_pdos);
    let count = image.counters.bad_pdos.load(Ordering::Relaxed);
    // The first and then every hundredth, so a babbling node cannot flood the log.
    if count == 1 || count.is_multiple_of(100) {
        tracing::warn!(node, count, "dropped a malformed frame from a drive: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_position_jump_beyond_the_joints_speed_is_implausible() {
        let t0 = Instant::now();
        let per_rad = proto::canopen::COUNTS_PER_REV as f64 / std::f64::consts::TAU;
        let cycle = t0 + Duration::from_millis(2);
        // 3 rad/s for 2 ms: a real move.
        let step = (3.0 * 0.002 * per_rad) as i32;
        assert!(plausible(Some((1000, t0)), 1000 + step, cycle));
        assert!(plausible(Some((1000, t0)), 1000 - step, cycle));
        // A flipped bit 20 of the position: 2 turns in 2 ms.
        assert!(!plausible(Some((1000, t0)), 1000 ^ (1 << 20), cycle));
        // After a long gap more travel is possible.
        assert!(plausible(
            Some((0, t0)),
            (1.0 * per_rad) as i32,
            t0 + Duration::from_millis(200)
        ));
        // The first frame has nothing to compare with.
        assert!(plausible(None, i32::MIN, cycle));
    }
}
