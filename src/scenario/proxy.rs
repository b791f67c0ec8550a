//! A TCP fault proxy between two tiers: pass, cut, delay, drop, half-open, reset.
//!
//! It needs no privileges: the runner starts the downstream tier pointed at the
//! proxy's port instead of the upstream's.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

use super::file::ProxyMode;

/// What the proxy does now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Setting {
    /// The mode.
    pub mode: ProxyMode,
    /// For [`ProxyMode::Delay`].
    pub delay: Duration,
    /// Raised by every reset: connections opened before it abort.
    pub epoch: u64,
}

/// A running proxy; it stops when dropped.
pub struct Proxy {
    /// Where the downstream tier connects.
    pub listen: SocketAddr,
    control: watch::Sender<Setting>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Proxy {
    /// Listens on `bind` (port 0 for a free one) and forwards to `upstream`.
    pub async fn start(bind: SocketAddr, upstream: SocketAddr) -> std::io::Result<Proxy> {
        let listener = TcpListener::bind(bind).await?;
        let listen = listener.local_addr()?;
        let (control, rx) = watch::channel(Setting {
            mode: ProxyMode::Pass,
            delay: Duration::ZERO,
            epoch: 0,
        });
        let task = tokio::spawn(accept_loop(listener, upstream, rx));
        Ok(Proxy {
            listen,
            control,
            task,
        })
    }

    /// Changes what the proxy does, for existing and new connections.
    /// A reset aborts the connections there are and lets new ones pass.
    pub fn set(&self, mode: ProxyMode, delay: Duration) {
        self.control.send_modify(|s| {
            if mode == ProxyMode::Reset {
                *s = Setting {
                    mode: ProxyMode::Pass,
                    delay: Duration::ZERO,
                    epoch: s.epoch + 1,
                };
            } else {
                s.mode = mode;
                s.delay = delay;
            }
        });
    }
}

async fn accept_loop(
    listener: TcpListener,
    upstream: SocketAddr,
    control: watch::Receiver<Setting>,
) {
    loop {
        let Ok((down, _)) = listener.accept().await else {
            continue;
        };
        let mode = control.borrow().mode;
        if mode == ProxyMode::Cut {
            // A cut link: the connection closes at once.
            drop(down);
            continue;
        }
        let control = control.clone();
        let epoch = control.borrow().epoch;
        tokio::spawn(async move {
            let Ok(up) = TcpStream::connect(upstream).await else {
                return;
            };
            let _ = down.set_nodelay(true);
            let _ = up.set_nodelay(true);
            let (dr, dw) = down.into_split();
            let (ur, uw) = up.into_split();
            let a = tokio::spawn(pump(dr, uw, control.clone(), epoch));
            let b = tokio::spawn(pump(ur, dw, control, epoch));
            let _ = tokio::join!(a, b);
        });
    }
}

/// One direction of one connection.
async fn pump(
    mut rd: OwnedReadHalf,
    wr: OwnedWriteHalf,
    mut control: watch::Receiver<Setting>,
    epoch: u64,
) {
    // Chunks with the time they may be written: the writer keeps their order
    // and their spacing, so a delayed link keeps its throughput.
    let (tx, rx) = mpsc::unbounded_channel::<(Instant, Vec<u8>)>();
    let writer = tokio::spawn(write_side(wr, rx, control.clone(), epoch));
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let setting = *control.borrow_and_update();
        if setting.epoch != epoch {
            break;
        }
        match setting.mode {
            ProxyMode::Cut | ProxyMode::Reset => break,
            ProxyMode::HalfOpen => {
                // Read nothing, forward nothing, close nothing.
                if control.changed().await.is_err() {
                    break;
                }
                continue;
            }
            _ => {}
        }
        tokio::select! {
            changed = control.changed() => if changed.is_err() { break },
            n = rd.read(&mut buf) => {
                let n = match n { Ok(0) | Err(_) => break, Ok(n) => n };
                match setting.mode {
                    ProxyMode::Drop => {}
                    ProxyMode::Delay => {
                        let _ = tx.send((Instant::now() + setting.delay, buf[..n].to_vec()));
                    }
                    _ => {
                        let _ = tx.send((Instant::now(), buf[..n].to_vec()));
                    }
                }
            }
        }
    }
    drop(tx);
    let _ = writer.await;
}

async fn write_side(
    mut wr: OwnedWriteHalf,
    mut rx: mpsc::UnboundedReceiver<(Instant, Vec<u8>)>,
    control: watch::Receiver<Setting>,
    epoch: u64,
) {
    while let Some((due, bytes)) = rx.recv().await {
        tokio::time::sleep_until(due).await;
        if wr.write_all(&bytes).await.is_err() {
            return;
        }
    }
    // The read side ended: a FIN, or an abort when the link was reset.
    if control.borrow().epoch != epoch {
        let _ = socket2::SockRef::from(wr.as_ref()).set_linger(Some(Duration::ZERO));
        // Dropping a write half would send a FIN first; with it forgotten, the
        // socket closes with the zero linger when its read half goes: an RST.
        wr.forget();
    } else {
        let _ = wr.shutdown().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn echo_server() -> SocketAddr {
        let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap();
        tokio::spawn(async move {
            loop {
                let (mut s, _) = l.accept().await.unwrap();
                tokio::spawn(async move {
                    let mut b = [0u8; 1024];
                    while let Ok(n) = s.read(&mut b).await {
                        if n == 0 || s.write_all(&b[..n]).await.is_err() {
                            break;
                        }
                    }
                });
            }
        });
        addr
    }

    async fn round_trip(c: &mut TcpStream, within: Duration) -> Option<Duration> {
        let t0 = Instant::now();
        c.write_all(b"ping").await.ok()?;
        let mut b = [0u8; 4];
        match tokio::time::timeout(within, c.read_exact(&mut b)).await {
            Ok(Ok(_)) if &b == b"ping" => Some(t0.elapsed()),
            _ => None,
        }
    }

    #[tokio::test]
    async fn pass_delay_drop_and_cut_do_what_they_say() {
        let echo = echo_server().await;
        let p = Proxy::start("127.0.0.1:0".parse().unwrap(), echo)
            .await
            .unwrap();
        let mut c = TcpStream::connect(p.listen).await.unwrap();
        assert!(round_trip(&mut c, Duration::from_secs(2)).await.is_some());

        p.set(ProxyMode::Delay, Duration::from_millis(60));
        tokio::time::sleep(Duration::from_millis(20)).await;
        let rtt = round_trip(&mut c, Duration::from_secs(2))
            .await
            .expect("delayed, not lost");
        // Both directions are delayed: at least two delays.
        assert!(rtt >= Duration::from_millis(120), "{rtt:?}");

        p.set(ProxyMode::Drop, Duration::ZERO);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(round_trip(&mut c, Duration::from_millis(300))
            .await
            .is_none());

        p.set(ProxyMode::Cut, Duration::ZERO);
        let mut b = [0u8; 1];
        let r = tokio::time::timeout(Duration::from_secs(2), c.read(&mut b)).await;
        assert!(
            matches!(r, Ok(Ok(0)) | Ok(Err(_))),
            "a cut link closes: {r:?}"
        );
        let mut c2 = TcpStream::connect(p.listen).await.unwrap();
        let r = tokio::time::timeout(Duration::from_secs(2), c2.read(&mut b)).await;
        assert!(
            matches!(r, Ok(Ok(0)) | Ok(Err(_))),
            "new connections close too: {r:?}"
        );

        p.set(ProxyMode::Pass, Duration::ZERO);
        let mut c3 = TcpStream::connect(p.listen).await.unwrap();
        assert!(round_trip(&mut c3, Duration::from_secs(2)).await.is_some());
    }

    #[tokio::test]
    async fn half_open_keeps_the_connection_but_answers_nothing_and_reset_aborts() {
        let echo = echo_server().await;
        let p = Proxy::start("127.0.0.1:0".parse().unwrap(), echo)
            .await
            .unwrap();
        let mut c = TcpStream::connect(p.listen).await.unwrap();
        assert!(round_trip(&mut c, Duration::from_secs(2)).await.is_some());
        p.set(ProxyMode::HalfOpen, Duration::ZERO);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(round_trip(&mut c, Duration::from_millis(300))
            .await
            .is_none());
        p.set(ProxyMode::Reset, Duration::ZERO);
        let mut b = [0u8; 16];
        let r = tokio::time::timeout(Duration::from_secs(2), async {
            loop {
                match c.read(&mut b).await {
                    Ok(0) => return Ok(0),
                    Ok(_) => continue,
                    Err(e) => return Err(e),
                }
            }
        })
        .await
        .expect("the reset arrives");
        assert!(
            matches!(&r, Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset),
            "an abort, not a FIN: {r:?}"
        );
        let mut c2 = TcpStream::connect(p.listen).await.unwrap();
        assert!(
            round_trip(&mut c2, Duration::from_secs(2)).await.is_some(),
            "after a reset new connections pass"
        );
    }
}
