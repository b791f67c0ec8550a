//! Boot of the bus: reset, wait for boot-ups, read and check each module's identity, configure by SDO, start; then restart nodes that boot again.

use std::sync::Arc;
use std::time::Duration;

use canbus::Bus;
use kinematics::Assembly;
use proto::canopen::{od, NmtCommand, MODE_CSP};
use proto::modbus::FaultCode;
use tokio::sync::{broadcast, mpsc};

use crate::cycle::BootPhase;
use crate::identity::ModuleIdentity;
use crate::process_image::{lock, ProcessImage};
use crate::sdo_client::{SdoClient, SdoError};

/// Node id of motion-ctrl's own heartbeat.
pub const MASTER_NODE: u8 = 127;
/// Heartbeat period written to each drive's 0x1017, ms.
pub const DRIVE_HEARTBEAT_MS: u16 = 100;
/// Consumer time for the master's heartbeat written to each drive's 0x1016 sub 1, ms.
pub const MASTER_HEARTBEAT_TIMEOUT_MS: u32 = 300;
/// Pause between boot attempts.
const RETRY_PAUSE: Duration = Duration::from_millis(500);

/// Why configuring one node did not work.
enum NodeError {
    /// The module is not the one the assembly expects: retrying cannot help.
    Mismatch(String),
    /// The node did not answer properly: retrying may help.
    Sdo(SdoError),
}

impl From<SdoError> for NodeError {
    fn from(e: SdoError) -> Self {
        NodeError::Sdo(e)
    }
}

/// The boot task and what it needs.
pub struct NetworkBoot {
    /// The bus.
    pub bus: Bus,
    /// Shared state; the boot image is written here.
    pub image: Arc<ProcessImage>,
    /// The assembly the bus must hold.
    pub assembly: Assembly,
    /// The SDO client (the boot is its only user).
    pub sdo: SdoClient,
    /// Boot-ups seen by the receiver.
    pub boot_ups: mpsc::Receiver<u8>,
    /// How long to wait for every boot-up before resetting again.
    pub boot_timeout: Duration,
    /// TPDO2's transmission type written to each drive (every Nth SYNC).
    pub tpdo2_every: u8,
}

/// TPDO2's communication parameter record (CiA 301); sub 2 is its transmission type.
pub const TPDO2_COMMUNICATION: u16 = 0x1801;

impl NetworkBoot {
    fn dof(&self) -> usize {
        self.assembly.dof()
    }

    fn set_detail(&self, phase: BootPhase, detail: String) {
        let mut b = lock(&self.image.boot);
        b.phase = phase;
        b.detail = detail;
    }

    fn fail(&self, node: u8, why: &str) {
        let detail = format!("node {node}: {why}");
        tracing::error!(
            node,
            "assembly mismatch on the bus: {why}; fit the module the assembly {} expects, or start with the matching --assembly",
            self.assembly.name()
        );
        self.set_detail(BootPhase::Failed(FaultCode::AssemblyMismatch), detail);
    }

    /// Boots the bus, then serves restarts until shutdown.
    pub async fn run(mut self, mut shutdown: broadcast::Receiver<()>) {
        tokio::select! {
            _ = shutdown.recv() => {}
            _ = self.serve() => {}
        }
    }

    async fn serve(&mut self) {
        if !self.boot_all().await {
            // A mismatch stays until someone changes the hardware or the configuration.
            std::future::pending::<()>().await;
        }
        while let Some(node) = self.boot_ups.recv().await {
            if usize::from(node) > self.dof() || node == 0 {
                self.fail(
                    node,
                    &format!(
                        "answered, but the assembly has {} joints (nodes 1 to {})",
                        self.dof(),
                        self.dof()
                    ),
                );
                std::future::pending::<()>().await;
            }
            let j = usize::from(node) - 1;
            tracing::warn!(node, "drive restarted; reconfiguring it, it stays disabled until the master enables again");
            {
                let mut b = lock(&self.image.boot);
                b.started[j] = false;
                b.boot_count[j] = b.boot_count[j].wrapping_add(1);
            }
            let mut attempts = 0;
            loop {
                match self.configure(node).await {
                    Ok(id) => {
                        self.send_nmt(NmtCommand::Start, node).await;
                        let mut b = lock(&self.image.boot);
                        b.rated_torque_mnm[j] = id.rated_torque_mnm;
                        b.started[j] = true;
                        tracing::info!(node, "drive reconfigured and started");
                        break;
                    }
                    Err(NodeError::Mismatch(why)) => {
                        self.fail(node, &why);
                        std::future::pending::<()>().await;
                    }
                    Err(NodeError::Sdo(e)) => {
                        attempts += 1;
                        tracing::warn!(
                            node,
                            attempts,
                            "reconfiguring a restarted drive failed: {e}"
                        );
                        tokio::time::sleep(RETRY_PAUSE).await;
                    }
                }
            }
        }
    }

    async fn send_nmt(&self, cmd: NmtCommand, node: u8) {
        if let Err(e) = self.bus.send(&cmd.frame(node)).await {
            tracing::warn!("nmt {cmd:?} to node {node} not sent: {e}");
        }
    }

    /// Boots every node; false if the bus does not hold the expected assembly.
    async fn boot_all(&mut self) -> bool {
        let dof = self.dof();
        let mut attempt = 0u32;
        loop {
            attempt += 1;
            while self.boot_ups.try_recv().is_ok() {}
            {
                let mut b = lock(&self.image.boot);
                b.started = [false; proto::modbus::MAX_JOINTS];
                b.joints_found = 0;
                b.phase = BootPhase::Booting;
                b.detail = format!("resetting the bus (attempt {attempt})");
            }
            tracing::info!(attempt, expected = dof, "resetting the can bus");
            self.send_nmt(NmtCommand::ResetNode, 0).await;
            let mut seen = [false; proto::modbus::MAX_JOINTS];
            let deadline = tokio::time::Instant::now() + self.boot_timeout;
            while seen[..dof].iter().any(|s| !s) {
                match tokio::time::timeout_at(deadline, self.boot_ups.recv()).await {
                    Ok(Some(n)) if n >= 1 && usize::from(n) <= dof => {
                        seen[usize::from(n) - 1] = true;
                        lock(&self.image.boot).joints_found =
                            seen.iter().filter(|s| **s).count() as u16;
                    }
                    Ok(Some(n)) => {
                        self.fail(
                            n,
                            &format!(
                                "answered, but the assembly {} has {dof} joints (nodes 1 to {dof})",
                                self.assembly.name()
                            ),
                        );
                        return false;
                    }
                    Ok(None) => return false,
                    Err(_) => break,
                }
            }
            let missing: Vec<String> = (0..dof)
                .filter(|j| !seen[*j])
                .map(|j| (j + 1).to_string())
                .collect();
            if !missing.is_empty() {
                let detail = format!(
                    "waiting for boot-up of node(s) {} of {dof}; check that drive-sim runs on the same --can bus",
                    missing.join(", ")
                );
                tracing::warn!("{detail}");
                self.set_detail(BootPhase::Booting, detail);
                tokio::time::sleep(RETRY_PAUSE).await;
                continue;
            }
            let mut torques = [0u32; proto::modbus::MAX_JOINTS];
            let mut retry = false;
            for (j, torque) in torques.iter_mut().enumerate().take(dof) {
                let node = (j + 1) as u8;
                self.set_detail(
                    BootPhase::Booting,
                    format!("configuring node {node} of {dof}"),
                );
                match self.configure(node).await {
                    Ok(id) => *torque = id.rated_torque_mnm,
                    Err(NodeError::Mismatch(why)) => {
                        self.fail(node, &why);
                        return false;
                    }
                    Err(NodeError::Sdo(e)) => {
                        let detail = format!("configuring node {node} failed: {e}");
                        tracing::warn!("{detail}; resetting the bus again");
                        self.set_detail(BootPhase::Booting, detail);
                        retry = true;
                        break;
                    }
                }
            }
            if retry {
                tokio::time::sleep(RETRY_PAUSE).await;
                continue;
            }
            self.send_nmt(NmtCommand::Start, 0).await;
            let mut b = lock(&self.image.boot);
            b.rated_torque_mnm = torques;
            for s in b.started.iter_mut().take(dof) {
                *s = true;
            }
            b.phase = BootPhase::Running;
            b.detail = format!(
                "bus booted: {dof} drives of {} started",
                self.assembly.name()
            );
            tracing::info!(
                drives = dof,
                assembly = self.assembly.name(),
                "can bus booted"
            );
            return true;
        }
    }

    /// Reads a node's identity, checks it against the assembly and writes its configuration.
    async fn configure(&mut self, node: u8) -> Result<ModuleIdentity, NodeError> {
        let j = usize::from(node) - 1;
        let id = ModuleIdentity {
            device_type: self.sdo.upload_u32(node, od::DEVICE_TYPE, 0).await?,
            product_code: self.sdo.upload_u32(node, od::IDENTITY, 2).await?,
            kind: self.sdo.upload_u32(node, od::MODULE, 1).await? as u8,
            size: self.sdo.upload_u32(node, od::MODULE, 2).await? as u16,
            serial: self.sdo.upload_u32(node, od::MODULE, 3).await?,
            rated_torque_mnm: self.sdo.upload_u32(node, od::RATED_TORQUE, 0).await?,
        };
        id.check(&self.assembly.joints()[j])
            .map_err(NodeError::Mismatch)?;
        tracing::info!(
            node,
            size = id.size,
            kind = id.kind,
            serial = id.serial,
            "module identified"
        );
        self.sdo
            .download(
                node,
                od::PRODUCER_HEARTBEAT,
                0,
                &DRIVE_HEARTBEAT_MS.to_le_bytes(),
            )
            .await?;
        let consumer = (u32::from(MASTER_NODE) << 16) | MASTER_HEARTBEAT_TIMEOUT_MS;
        self.sdo
            .download(node, od::CONSUMER_HEARTBEAT, 1, &consumer.to_le_bytes())
            .await?;
        self.sdo
            .download(node, od::MODES_OF_OPERATION, 0, &MODE_CSP.to_le_bytes())
            .await?;
        self.sdo
            .download(node, TPDO2_COMMUNICATION, 2, &[self.tpdo2_every])
            .await?;
        Ok(id)
    }
}
