//! SDO client of the master: expedited and segmented uploads, expedited downloads, one transfer at a time.

use std::time::Duration;

use canbus::Bus;
use proto::canopen::{CanFrame, SdoRequest, SdoResponse};
use tokio::sync::mpsc;

/// How long a server may take to answer one SDO frame.
pub const SDO_TIMEOUT: Duration = Duration::from_millis(200);
/// Longest segmented upload accepted (a device name, not a file).
pub const MAX_UPLOAD: usize = 256;

/// Why an SDO transfer failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// The server did not answer in time.
    #[error("node {node} did not answer the sdo request for {index:#06x} sub {sub} within {timeout_ms} ms; check that the drive is powered and on the bus")]
    Timeout {
        /// Server node.
        node: u8,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// The server aborted the transfer.
    #[error(
        "node {node} aborted the sdo transfer of {index:#06x} sub {sub} with code {code:#010x}"
    )]
    Abort {
        /// Server node.
        node: u8,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// CiA 301 abort code.
        code: u32,
    },
    /// The server answered something the protocol does not allow here.
    #[error(
        "node {node} answered the sdo transfer of {index:#06x} sub {sub} out of protocol: {what}"
    )]
    Protocol {
        /// Server node.
        node: u8,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// What was wrong.
        what: String,
    },
    /// The bus failed or the receiver stopped.
    #[error("sdo transfer with node {node}: {what}")]
    Bus {
        /// Server node.
        node: u8,
        /// What failed.
        what: String,
    },
}

/// The master's SDO client. SDO responses (COB 0x580 + node) reach it through
/// `responses`, fed by the bus receiver.
pub struct SdoClient {
    /// The bus the requests go out on.
    bus: Bus,
    /// Responses from every node, as (node, frame).
    responses: mpsc::Receiver<(u8, CanFrame)>,
}

impl SdoClient {
    /// A client sending on `bus` and reading `responses`.
    pub fn new(bus: Bus, responses: mpsc::Receiver<(u8, CanFrame)>) -> Self {
        Self { bus, responses }
    }

    async fn exchange(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        req: SdoRequest,
    ) -> Result<SdoResponse, SdoError> {
        let bus_err = |what: String| SdoError::Bus { node, what };
        // Drop answers left over from an earlier, timed-out transfer.
        while self.responses.try_recv().is_ok() {}
        let frame = req.frame(node).map_err(|e| bus_err(e.to_string()))?;
        self.bus
            .send(&frame)
            .await
            .map_err(|e| bus_err(e.to_string()))?;
        let deadline = tokio::time::Instant::now() + SDO_TIMEOUT;
        loop {
            let got = tokio::time::timeout_at(deadline, self.responses.recv()).await;
            let (from, frame) = match got {
                Err(_) => {
                    return Err(SdoError::Timeout {
                        node,
                        index,
                        sub,
                        timeout_ms: SDO_TIMEOUT.as_millis() as u64,
                    })
                }
                Ok(None) => return Err(bus_err("the bus receiver stopped".into())),
                Ok(Some(r)) => r,
            };
            if from != node {
                continue;
            }
            let resp = SdoResponse::decode(&frame).map_err(|e| SdoError::Protocol {
                node,
                index,
                sub,
                what: e.to_string(),
            })?;
            if let SdoResponse::Abort { code, .. } = resp {
                return Err(SdoError::Abort {
                    node,
                    index,
                    sub,
                    code,
                });
            }
            return Ok(resp);
        }
    }

    /// Reads an object, expedited or segmented.
    pub async fn upload(&mut self, node: u8, index: u16, sub: u8) -> Result<Vec<u8>, SdoError> {
        let proto_err = |what: &str| SdoError::Protocol {
            node,
            index,
            sub,
            what: what.to_string(),
        };
        match self
            .exchange(node, index, sub, SdoRequest::Upload { index, sub })
            .await?
        {
            SdoResponse::Upload {
                index: i,
                sub: s,
                data,
            } if i == index && s == sub => Ok(data),
            SdoResponse::UploadInitiate {
                index: i,
                sub: s,
                size,
            } if i == index && s == sub => {
                if size as usize > MAX_UPLOAD {
                    return Err(proto_err("segmented upload longer than 256 bytes"));
                }
                let mut out = Vec::with_capacity(size as usize);
                let mut toggle = false;
                loop {
                    match self
                        .exchange(node, index, sub, SdoRequest::UploadSegment { toggle })
                        .await?
                    {
                        SdoResponse::UploadSegment {
                            toggle: t,
                            data,
                            last,
                        } if t == toggle => {
                            out.extend_from_slice(&data);
                            if out.len() > MAX_UPLOAD {
                                return Err(proto_err("segmented upload longer than 256 bytes"));
                            }
                            if last {
                                return Ok(out);
                            }
                            toggle = !toggle;
                        }
                        _ => return Err(proto_err("expected the next upload segment")),
                    }
                }
            }
            _ => Err(proto_err("expected an upload response for this object")),
        }
    }

    /// Reads an unsigned object of up to 4 bytes.
    pub async fn upload_u32(&mut self, node: u8, index: u16, sub: u8) -> Result<u32, SdoError> {
        let data = self.upload(node, index, sub).await?;
        if data.is_empty() || data.len() > 4 {
            return Err(SdoError::Protocol {
                node,
                index,
                sub,
                what: format!("{} bytes for a value of at most 4", data.len()),
            });
        }
        let mut b = [0u8; 4];
        b[..data.len()].copy_from_slice(&data);
        Ok(u32::from_le_bytes(b))
    }

    /// Writes an object of 1 to 4 bytes (expedited download).
    pub async fn download(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        data: &[u8],
    ) -> Result<(), SdoError> {
        let req = SdoRequest::Download {
            index,
            sub,
            data: data.to_vec(),
        };
        match self.exchange(node, index, sub, req).await? {
            SdoResponse::Download { index: i, sub: s } if i == index && s == sub => Ok(()),
            _ => Err(SdoError::Protocol {
                node,
                index,
                sub,
                what: "expected a download acknowledgement for this object".into(),
            }),
        }
    }
}
