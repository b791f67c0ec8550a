//! CAN transports behind one type: the virtual bus over UDP and a real SocketCAN interface.
//!
//! Architecture invariant: this crate moves frames and nothing else. It knows
//! the datagram layout (from `proto::vcan`) but no CANopen semantics.
//!
//! Every node on a bus receives every frame, its own included, as on a real
//! bus; callers that must ignore their own frames do so by COB-ID.

use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4};
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use proto::canopen::CanFrame;
use proto::vcan;
use socket2::{Domain, Protocol, Socket, Type};
use tokio::net::UdpSocket;

/// Errors of a CAN transport.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The bus address could not be understood.
    #[error("bad can bus address {spec:?}: {why}; use udp://239.255.74.1:47000, udp-broadcast://HOST:PORT or socketcan://can0")]
    BadSpec {
        /// What was given.
        spec: String,
        /// What was wrong.
        why: String,
    },
    /// The socket could not be opened or configured.
    #[error("cannot open can bus {spec}: {source}")]
    Open {
        /// Which bus.
        spec: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Sending or receiving failed.
    #[error("can bus {spec}: {source}")]
    Io {
        /// Which bus.
        spec: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Where a bus is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BusSpec {
    /// Virtual bus: UDP multicast on loopback (`udp://GROUP:PORT`).
    Multicast(SocketAddrV4),
    /// Virtual bus: UDP to a subnet broadcast address (`udp-broadcast://ADDR:PORT`), for containers.
    Broadcast(SocketAddrV4),
    /// A Linux CAN interface (`socketcan://can0`).
    SocketCan(String),
}

impl Default for BusSpec {
    fn default() -> Self {
        BusSpec::Multicast(SocketAddrV4::new(
            Ipv4Addr::from(vcan::DEFAULT_GROUP),
            proto::ports::VCAN,
        ))
    }
}

impl std::fmt::Display for BusSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BusSpec::Multicast(a) => write!(f, "udp://{a}"),
            BusSpec::Broadcast(a) => write!(f, "udp-broadcast://{a}"),
            BusSpec::SocketCan(i) => write!(f, "socketcan://{i}"),
        }
    }
}

impl FromStr for BusSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self, Error> {
        let bad = |why: &str| Error::BadSpec {
            spec: s.to_string(),
            why: why.to_string(),
        };
        let (scheme, rest) = s.split_once("://").ok_or_else(|| bad("no scheme"))?;
        match scheme {
            "udp" => {
                let a: SocketAddrV4 = rest.parse().map_err(|_| bad("expected GROUP:PORT"))?;
                if !a.ip().is_multicast() {
                    return Err(bad("udp:// needs a multicast group (224.0.0.0/4)"));
                }
                Ok(BusSpec::Multicast(a))
            }
            "udp-broadcast" => {
                let a: SocketAddrV4 = rest.parse().map_err(|_| bad("expected ADDR:PORT"))?;
                Ok(BusSpec::Broadcast(a))
            }
            "socketcan" if !rest.is_empty() => Ok(BusSpec::SocketCan(rest.to_string())),
            _ => Err(bad("unknown scheme")),
        }
    }
}

/// An open CAN bus. Cheap to clone: clones share the socket.
#[derive(Clone)]
pub struct Bus {
    inner: Arc<Inner>,
}

struct Inner {
    /// Where the bus is, for messages.
    spec: BusSpec,
    /// The transport.
    transport: Transport,
    /// Datagrams that were not a valid frame, dropped and counted.
    malformed: AtomicU64,
    /// Frames sent by this node.
    sent: AtomicU64,
    /// Frames received by this node, its own included.
    received: AtomicU64,
}

enum Transport {
    Udp { socket: UdpSocket, dest: SocketAddr },
    SocketCan(socketcan::tokio::CanSocket),
}

impl Bus {
    /// Opens the bus `spec`.
    pub fn open(spec: &BusSpec) -> Result<Bus, Error> {
        let open_err = |source| Error::Open {
            spec: spec.to_string(),
            source,
        };
        let transport = match spec {
            BusSpec::Multicast(group) => {
                let socket = udp_socket(*group).map_err(open_err)?;
                let s = &socket;
                s.join_multicast_v4(group.ip(), &Ipv4Addr::LOCALHOST)
                    .map_err(open_err)?;
                s.set_multicast_if_v4(&Ipv4Addr::LOCALHOST)
                    .map_err(open_err)?;
                s.set_multicast_loop_v4(true).map_err(open_err)?;
                s.set_multicast_ttl_v4(0).map_err(open_err)?;
                Transport::Udp {
                    socket: into_tokio(socket).map_err(open_err)?,
                    dest: SocketAddr::V4(*group),
                }
            }
            BusSpec::Broadcast(addr) => {
                let socket = udp_socket(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, addr.port()))
                    .map_err(open_err)?;
                socket.set_broadcast(true).map_err(open_err)?;
                Transport::Udp {
                    socket: into_tokio(socket).map_err(open_err)?,
                    dest: SocketAddr::V4(*addr),
                }
            }
            BusSpec::SocketCan(ifname) => {
                Transport::SocketCan(socketcan::tokio::CanSocket::open(ifname).map_err(open_err)?)
            }
        };
        Ok(Bus {
            inner: Arc::new(Inner {
                spec: spec.clone(),
                transport,
                malformed: AtomicU64::new(0),
                sent: AtomicU64::new(0),
                received: AtomicU64::new(0),
            }),
        })
    }

    /// Where this bus is.
    pub fn spec(&self) -> &BusSpec {
        &self.inner.spec
    }

    /// Puts one frame on the bus.
    pub async fn send(&self, frame: &CanFrame) -> Result<(), Error> {
        let io = |source| Error::Io {
            spec: self.inner.spec.to_string(),
            source,
        };
        match &self.inner.transport {
            Transport::Udp { socket, dest } => {
                let mut buf = [0u8; vcan::MAX_DATAGRAM];
                let n = vcan::encode(frame, &mut buf);
                socket.send_to(&buf[..n], dest).await.map_err(io)?;
            }
            Transport::SocketCan(sock) => {
                sock.write_frame(to_socketcan(frame)).await.map_err(io)?;
            }
        }
        self.inner.sent.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Waits for the next valid frame. Malformed datagrams are dropped, counted and logged.
    pub async fn recv(&self) -> Result<CanFrame, Error> {
        let io = |source| Error::Io {
            spec: self.inner.spec.to_string(),
            source,
        };
        loop {
            let frame = match &self.inner.transport {
                Transport::Udp { socket, .. } => {
                    let mut buf = [0u8; 64];
                    let (n, from) = socket.recv_from(&mut buf).await.map_err(io)?;
                    match vcan::decode(&buf[..n]) {
                        Ok(f) => f,
                        Err(e) => {
                            let count = self.inner.malformed.fetch_add(1, Ordering::Relaxed) + 1;
                            // Log the first and then every thousandth, so a flood cannot drown the log.
                            if count == 1 || count.is_multiple_of(1000) {
                                tracing::warn!(%from, count, "dropped a malformed can datagram: {e}");
                            }
                            continue;
                        }
                    }
                }
                Transport::SocketCan(sock) => from_socketcan(&sock.read_frame().await.map_err(io)?),
            };
            self.inner.received.fetch_add(1, Ordering::Relaxed);
            return Ok(frame);
        }
    }

    /// Malformed datagrams dropped so far.
    pub fn malformed(&self) -> u64 {
        self.inner.malformed.load(Ordering::Relaxed)
    }

    /// Frames sent so far.
    pub fn sent(&self) -> u64 {
        self.inner.sent.load(Ordering::Relaxed)
    }

    /// Frames received so far (own frames included).
    pub fn received(&self) -> u64 {
        self.inner.received.load(Ordering::Relaxed)
    }
}

fn udp_socket(bind: SocketAddrV4) -> std::io::Result<Socket> {
    let socket = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))?;
    // Every node of the bus binds the same port, so the port must be shared.
    socket.set_reuse_address(true)?;
    socket.set_reuse_port(true)?;
    socket.set_nonblocking(true)?;
    // A burst of a whole cycle's frames must not overflow the receive buffer.
    socket.set_recv_buffer_size(1 << 20)?;
    socket.bind(&SocketAddr::V4(bind).into())?;
    Ok(socket)
}

fn into_tokio(socket: Socket) -> std::io::Result<UdpSocket> {
    UdpSocket::from_std(std::net::UdpSocket::from(socket))
}

fn to_socketcan(frame: &CanFrame) -> socketcan::CanFrame {
    use socketcan::{EmbeddedFrame, ExtendedId, Id, StandardId};
    let id: Id = if frame.is_extended() {
        ExtendedId::new(frame.id())
            .expect("masked to 29 bits")
            .into()
    } else {
        StandardId::new(frame.id() as u16)
            .expect("masked to 11 bits")
            .into()
    };
    if frame.is_remote() {
        socketcan::CanFrame::new_remote(id, usize::from(frame.len)).expect("dlc at most 8")
    } else {
        socketcan::CanFrame::new(id, frame.payload()).expect("at most 8 bytes")
    }
}

fn from_socketcan(frame: &socketcan::CanFrame) -> CanFrame {
    use socketcan::{EmbeddedFrame, Frame};
    let mut f = CanFrame::from_raw(frame.id_word(), frame.data()).expect("classic frame");
    if frame.is_remote_frame() {
        f.len = frame.dlc() as u8;
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_print() {
        let m: BusSpec = "udp://239.255.74.1:47000".parse().unwrap();
        assert_eq!(m, BusSpec::default());
        assert_eq!(m.to_string(), "udp://239.255.74.1:47000");
        let b: BusSpec = "udp-broadcast://172.30.0.255:47000".parse().unwrap();
        assert!(matches!(b, BusSpec::Broadcast(_)));
        assert_eq!(
            "socketcan://can0".parse::<BusSpec>().unwrap(),
            BusSpec::SocketCan("can0".into())
        );
        let e = "udp://127.0.0.1:1".parse::<BusSpec>().unwrap_err();
        assert!(e.to_string().contains("multicast"), "{e}");
        assert!("tcp://x".parse::<BusSpec>().is_err());
    }
}
