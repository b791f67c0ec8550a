//! A client of master-pc's NDJSON link (DESIGN.md §2.1) for scenarios: requests
//! by id, the latest telemetry, events, and a telemetry recording.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, bail, Context};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::tcp::OwnedWriteHalf;
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio::time::Instant;

/// Logs in to the console (`POST /api/login`); the `modarm_session=…` cookie.
/// Blocking: call it outside the runtime's workers (`block_in_place`).
pub fn console_login(
    agent: &ureq::Agent,
    base: &str,
    user: &str,
    password: &str,
) -> anyhow::Result<String> {
    let url = format!("{}/api/login", base.trim_end_matches('/'));
    let body = json!({"user": user, "password": password}).to_string();
    let r = agent
        .post(&url)
        .header("content-type", "application/json")
        .send(body)
        .with_context(|| format!("POST {url} failed"))?;
    if r.status() != 200 {
        bail!(
            "the console refused the login of {user} ({}): give the right --user and --password (or MODARM_ADMIN_PASSWORD)",
            r.status()
        );
    }
    Ok(r.headers()
        .get_all("set-cookie")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find(|v| v.starts_with("modarm_session="))
        .and_then(|v| v.split(';').next())
        .ok_or_else(|| anyhow!("the console's login set no modarm_session cookie"))?
        .to_string())
}

/// What the reader task has seen.
#[derive(Debug, Default)]
pub struct Seen {
    /// Responses by id, not yet taken.
    pub responses: HashMap<u64, Value>,
    /// The latest telemetry message.
    pub telemetry: Option<Value>,
    /// Events since the last request.
    pub events: Vec<Value>,
    /// Telemetry since `record`, when recording.
    pub recording: Option<Vec<Value>>,
    /// When each recorded message arrived, in step with `recording`.
    pub recording_at: Vec<std::time::Instant>,
    /// Lines that were not JSON or not a known message.
    pub garbage: Vec<String>,
    /// Why the connection ended, once it has.
    pub closed: Option<String>,
}

/// One open link.
pub struct Client {
    writer: tokio::sync::Mutex<Writer>,
    seen: Arc<Mutex<Seen>>,
    /// Bumped on every message, so waiters wake.
    changes: watch::Receiver<u64>,
    next_id: std::sync::atomic::AtomicU64,
    /// The welcome.
    pub welcome: Value,
    /// When this client's last request was sent.
    pub last_request: Mutex<Option<Instant>>,
    reader: tokio::task::JoinHandle<()>,
}

impl Drop for Client {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// How a hello ended.
pub enum Hello {
    /// Welcomed.
    Welcome(Client),
    /// Refused with this error body; the connection is closed.
    Refused(Value),
}

/// Where a client writes: master-pc's TCP link, or the console's WebSocket.
enum Writer {
    Tcp(OwnedWriteHalf),
    Ws(futures::stream::SplitSink<WsStream, tokio_tungstenite::tungstenite::Message>),
}

type WsStream = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

/// One message as text, or why the link ended.
type Line = Result<String, String>;

impl Client {
    /// Connects to master-pc's NDJSON link and says hello.
    pub async fn connect(
        addr: &str,
        token: &str,
        role: &str,
        client_id: Option<&str>,
    ) -> anyhow::Result<Hello> {
        let stream = tokio::time::timeout(Duration::from_secs(5), TcpStream::connect(addr))
            .await
            .map_err(|_| anyhow!("connecting to master-pc at {addr} took over 5 s"))?
            .with_context(|| format!("cannot connect to master-pc at {addr}"))?;
        stream.set_nodelay(true)?;
        let (rd, mut wr) = stream.into_split();
        let mut hello = json!({"type":"hello","protocol":1,"client":"modarm-scenario","token":token,"role":role});
        if let Some(id) = client_id {
            hello["client_id"] = json!(id);
        }
        wr.write_all(format!("{hello}\n").as_bytes()).await?;
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel::<Line>();
        tokio::spawn(async move {
            let mut lines = BufReader::new(rd).lines();
            loop {
                let l = match lines.next_line().await {
                    Ok(Some(l)) => Ok(l),
                    Ok(None) => Err("master-pc closed the link".to_string()),
                    Err(e) => Err(format!("the link failed: {e}")),
                };
                let end = l.is_err();
                if tx.send(l).is_err() || end {
                    return;
                }
            }
        });
        Self::start(Writer::Tcp(wr), rx, &format!("master-pc at {addr}")).await
    }

    /// Connects to the console's WebSocket with a session cookie (from
    /// `POST /api/login`), as a browser of that console would.
    pub async fn connect_console(base: &str, cookie: &str) -> anyhow::Result<Hello> {
        use futures::StreamExt;
        use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};
        let base = base.trim_end_matches('/');
        let ws_url = format!("{}/ws", base.replacen("http://", "ws://", 1));
        let mut req = ws_url.as_str().into_client_request()?;
        req.headers_mut().insert("cookie", cookie.parse()?);
        req.headers_mut().insert("origin", base.parse()?);
        let (ws, _) = tokio::time::timeout(
            Duration::from_secs(5),
            tokio_tungstenite::connect_async(req),
        )
        .await
        .map_err(|_| anyhow!("the console's WebSocket at {ws_url} took over 5 s"))?
        .with_context(|| format!("cannot open the console's WebSocket at {ws_url}"))?;
        let (sink, mut stream) = ws.split();
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel::<Line>();
        tokio::spawn(async move {
            loop {
                let l = match stream.next().await {
                    Some(Ok(Message::Text(t))) => Ok(t.to_string()),
                    Some(Ok(Message::Close(_))) | None => {
                        Err("the console closed the WebSocket".to_string())
                    }
                    Some(Ok(_)) => continue,
                    Some(Err(e)) => Err(format!("the WebSocket failed: {e}")),
                };
                let end = l.is_err();
                if tx.send(l).is_err() || end {
                    return;
                }
            }
        });
        Self::start(Writer::Ws(sink), rx, &format!("the console at {base}")).await
    }

    async fn start(
        writer: Writer,
        mut rx: tokio::sync::mpsc::UnboundedReceiver<Line>,
        peer: &str,
    ) -> anyhow::Result<Hello> {
        let first = tokio::time::timeout(Duration::from_secs(10), rx.recv())
            .await
            .map_err(|_| anyhow!("{peer} sent nothing within 10 s"))?
            .ok_or_else(|| anyhow!("{peer} closed the link at once"))?
            .map_err(|why| anyhow!("{peer}: {why}"))?;
        let first: Value = serde_json::from_str(&first)
            .with_context(|| format!("{peer}'s first message is not JSON: {first:.200}"))?;
        if first["type"] != "welcome" {
            return Ok(Hello::Refused(first));
        }
        let seen = Arc::new(Mutex::new(Seen::default()));
        let (tx, changes) = watch::channel(0u64);
        let reader = {
            let seen = seen.clone();
            tokio::spawn(async move {
                let why = loop {
                    match rx.recv().await {
                        Some(Ok(line)) => {
                            let mut s = seen.lock().expect("not poisoned");
                            match serde_json::from_str::<Value>(&line) {
                                Ok(m) => match m["type"].as_str() {
                                    Some("response") => {
                                        if let Some(id) = m["id"].as_u64() {
                                            s.responses.insert(id, m);
                                        } else {
                                            s.garbage.push(line);
                                        }
                                    }
                                    Some("telemetry") => {
                                        if let Some(r) = s.recording.as_mut() {
                                            r.push(m.clone());
                                            s.recording_at.push(std::time::Instant::now());
                                        }
                                        s.telemetry = Some(m);
                                    }
                                    Some("event") => s.events.push(m),
                                    _ => s.garbage.push(line),
                                },
                                Err(_) => s.garbage.push(line),
                            }
                        }
                        Some(Err(why)) => break why,
                        None => break "the link ended".to_string(),
                    }
                    tx.send_modify(|n| *n += 1);
                };
                seen.lock().expect("not poisoned").closed = Some(why);
                tx.send_modify(|n| *n += 1);
            })
        };
        Ok(Hello::Welcome(Client {
            writer: tokio::sync::Mutex::new(writer),
            seen,
            changes,
            next_id: std::sync::atomic::AtomicU64::new(1),
            welcome: first,
            last_request: Mutex::new(None),
            reader,
        }))
    }

    /// A fresh request id.
    pub fn next_id(&self) -> u64 {
        self.next_id
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    }

    /// Sends one line as it is (a newline is added).
    pub async fn send_line(&self, line: &str) -> anyhow::Result<()> {
        use futures::SinkExt;
        match &mut *self.writer.lock().await {
            Writer::Tcp(w) => {
                w.write_all(line.as_bytes()).await?;
                w.write_all(b"\n").await?;
            }
            Writer::Ws(w) => {
                w.send(tokio_tungstenite::tungstenite::Message::Text(line.into()))
                    .await?;
            }
        }
        Ok(())
    }

    /// Sends a request; events seen so far are forgotten.
    pub async fn send_request(&self, id: u64, op: &str, args: &Value) -> anyhow::Result<()> {
        {
            let mut s = self.seen.lock().expect("not poisoned");
            s.events.clear();
            s.responses.remove(&id);
        }
        *self.last_request.lock().expect("not poisoned") = Some(Instant::now());
        let msg = json!({"type":"request","id":id,"op":op,"args":args});
        self.send_line(&msg.to_string())
            .await
            .with_context(|| format!("cannot send {op} to master-pc"))
    }

    /// Waits for the response with `id`.
    pub async fn response(&self, id: u64, timeout: Duration) -> anyhow::Result<Value> {
        self.until(timeout, |s| {
            if let Some(r) = s.responses.remove(&id) {
                return Some(Ok(r));
            }
            s.closed
                .as_ref()
                .map(|why| Err(anyhow!("no response to request {id}: {why}")))
        })
        .await
        .unwrap_or_else(|| bail!("no response to request {id} within {timeout:?}"))
    }

    /// Calls `f` on what has been seen, after every message, until it returns
    /// `Some` or `timeout` passes (then `None`).
    pub async fn until<T>(
        &self,
        timeout: Duration,
        mut f: impl FnMut(&mut Seen) -> Option<T>,
    ) -> Option<T> {
        let deadline = Instant::now() + timeout;
        let mut changes = self.changes.clone();
        loop {
            changes.borrow_and_update();
            if let Some(v) = f(&mut self.seen.lock().expect("not poisoned")) {
                return Some(v);
            }
            match tokio::time::timeout_at(deadline, changes.changed()).await {
                Err(_) => return None,
                // The link is gone: nothing more will arrive.
                Ok(Err(_)) => return f(&mut self.seen.lock().expect("not poisoned")),
                Ok(Ok(())) => {}
            }
        }
    }

    /// Runs `f` on what has been seen.
    pub fn with<T>(&self, f: impl FnOnce(&mut Seen) -> T) -> T {
        f(&mut self.seen.lock().expect("not poisoned"))
    }
}
