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
                    Ok(t) => lock(&image.nodes)[j].tpdo1 = Some(t),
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

fn bad_pdo(image: &ProcessImage, node: u8, e: &proto::Error) {
    Counters::bump(&image.counters.bad_pdos);
    let count = image.counters.bad_pdos.load(Ordering::Relaxed);
    // The first and then every hundredth, so a babbling node cannot flood the log.
    if count == 1 || count.is_multiple_of(100) {
        tracing::warn!(node, count, "dropped a malformed frame from a drive: {e}");
    }
}
