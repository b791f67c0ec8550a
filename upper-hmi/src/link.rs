//! The one upstream NDJSON link to master-pc: hello, request forwarding, routing of responses, reconnects.
//!
//! The console asks master-pc for the operator role only while at least one
//! browser is connected; with nobody at the console it holds an observer's
//! seat, so that a scripted client or another console can take the operator
//! role. The role changes by reconnecting with a new `hello`.
//!
//! Safety: the link never repeats a request by itself. When the connection
//! drops, every request in flight is answered `unavailable` (it may or may not
//! have run) and the operator decides what to send next.

use std::time::Duration;

use futures::StreamExt;
use proto::hmi::{
    self, ClientMessage, ErrorBody, ErrorCode, Hello, Request, Response, Role, ServerMessage,
    Welcome,
};
use tokio::io::AsyncWriteExt;
use tokio::net::tcp::OwnedWriteHalf;
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tokio_util::codec::{FramedRead, LinesCodec, LinesCodecError};
use tokio_util::sync::CancellationToken;

use crate::console::{ConsoleMessage, LinkState};
use crate::hub::{Counters, Hub};
use crate::requests::{BrowserId, CommandAudit, Refusal, RequestTable};
use crate::MasterToken;

/// Requests from browsers waiting for the link task.
pub const FORWARD_QUEUE: usize = 256;
/// Requests one browser may have in flight.
pub const PER_BROWSER_IN_FLIGHT: usize = 32;
/// How long a TCP connect to master-pc may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);
/// How long master-pc may take to answer `hello`.
const WELCOME_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a line may take to write before the link counts as stuck.
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);

/// The message a request in flight gets when the link drops (the brief's wording, kept verbatim).
pub const LOST_IN_FLIGHT: &str =
    "link to master-pc lost; the request may or may not have run — check the state before retrying";

/// A browser request on its way to the link task.
#[derive(Debug)]
pub struct Forward {
    /// Who asked.
    pub browser: BrowserId,
    /// The request with the browser's id.
    pub request: Request,
    /// The audit record to complete with the outcome.
    pub audit: Option<CommandAudit>,
}

/// Where and as whom to connect.
#[derive(Debug, Clone)]
pub struct LinkSettings {
    /// master-pc's host:port.
    pub addr: String,
    /// The token for `hello`.
    pub token: MasterToken,
    /// Our identity across reconnects, for master-pc's at-most-once check.
    pub client_id: String,
}

/// Reconnect delays: doubling from `min` to `max`, back to `min` after a good session.
#[derive(Debug, Clone)]
pub struct Backoff {
    /// First delay after a good session.
    min: Duration,
    /// Longest delay, so the console notices a master that came back.
    max: Duration,
    /// Delay to use next.
    next: Duration,
}

impl Backoff {
    /// A backoff from `min` doubling up to `max`.
    pub fn new(min: Duration, max: Duration) -> Self {
        Self {
            min,
            max,
            next: min,
        }
    }

    /// The delay before the next attempt; each call doubles the following one.
    pub fn next_delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }

    /// Starts over from `min` (a connection succeeded).
    pub fn reset(&mut self) {
        self.next = self.min;
    }
}

/// Why a session with master-pc ended.
enum Ended {
    /// The connection failed or closed; reconnect.
    Lost(String),
    /// The role the console should hold changed; reconnect at once with the other one.
    Role(Role),
    /// upper-hmi is shutting down.
    Shutdown,
}

/// One open, welcomed connection.
struct Session {
    /// Lines from master-pc.
    lines: FramedRead<tokio::net::tcp::OwnedReadHalf, LinesCodec>,
    /// Where our lines go.
    writer: OwnedWriteHalf,
    /// master-pc's welcome.
    welcome: Welcome,
}

/// The task that owns the connection to master-pc.
pub struct MasterLink {
    /// Where and as whom to connect.
    settings: LinkSettings,
    /// Where browsers are and what they see.
    hub: std::sync::Arc<Hub>,
    /// Requests from browsers.
    requests: mpsc::Receiver<Forward>,
    /// Requests in flight on the current connection.
    table: RequestTable,
    /// Fires on shutdown.
    cancel: CancellationToken,
    /// Whether the link has ever been up (a later connect counts as a reconnect).
    was_up: bool,
    /// The role the next hello asks for.
    role: Role,
}

impl MasterLink {
    /// A link that will connect with `settings` once [`MasterLink::run`] is called.
    pub fn new(
        settings: LinkSettings,
        hub: std::sync::Arc<Hub>,
        requests: mpsc::Receiver<Forward>,
        cancel: CancellationToken,
    ) -> Self {
        Self {
            settings,
            hub,
            requests,
            table: RequestTable::new(PER_BROWSER_IN_FLIGHT),
            cancel,
            was_up: false,
            role: Role::Observer,
        }
    }

    /// The role the console should ask for with `browsers` connected.
    pub fn wanted_role(browsers: usize) -> Role {
        if browsers > 0 {
            Role::Operator
        } else {
            Role::Observer
        }
    }

    /// Connects, serves, and reconnects with backoff until shutdown.
    pub async fn run(mut self) {
        let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
        // During a reconnect that only changes the role, browsers' requests wait
        // in the queue for the new connection instead of being refused.
        let mut switching_role = false;
        loop {
            Counters::bump(&self.hub.counters.link_attempts);
            self.role = Self::wanted_role(self.hub.browser_count());
            let opened = {
                let open = open(&self.settings, self.role);
                tokio::pin!(open);
                loop {
                    tokio::select! {
                        r = &mut open => break Some(r),
                        Some(f) = self.requests.recv(), if !switching_role => self.refuse_while_down(f),
                        _ = self.cancel.cancelled() => break None,
                    }
                }
            };
            switching_role = false;
            let detail = match opened {
                None => return,
                Some(Ok(session)) => {
                    backoff.reset();
                    match self.serve(session).await {
                        Ended::Shutdown => {
                            self.fail_in_flight("upper-hmi is shutting down; the request may or may not have run — check the state before retrying");
                            return;
                        }
                        Ended::Role(role) => {
                            // Nothing is lost: a role change waits for the requests in flight.
                            tracing::info!(
                                ?role,
                                "reconnecting to master-pc to change the console's role"
                            );
                            switching_role = true;
                            continue;
                        }
                        Ended::Lost(why) => {
                            Counters::bump(&self.hub.counters.link_losses);
                            self.fail_in_flight(LOST_IN_FLIGHT);
                            format!(
                                "link to master-pc at {} lost: {why}; reconnecting",
                                self.settings.addr
                            )
                        }
                    }
                }
                Some(Err(why)) => why,
            };
            let delay = backoff.next_delay();
            tracing::warn!("{detail} (next attempt in {} ms)", delay.as_millis());
            self.set_down(detail);
            let sleep = tokio::time::sleep(delay);
            tokio::pin!(sleep);
            loop {
                tokio::select! {
                    _ = &mut sleep => break,
                    Some(f) = self.requests.recv() => self.refuse_while_down(f),
                    _ = self.cancel.cancelled() => return,
                }
            }
        }
    }

    /// Runs one welcomed connection until it ends.
    async fn serve(&mut self, session: Session) -> Ended {
        let Session {
            mut lines,
            mut writer,
            welcome,
        } = session;
        if self.was_up {
            Counters::bump(&self.hub.counters.link_reconnects);
        }
        self.was_up = true;
        let role_note = match (welcome.role, self.role) {
            (Role::Operator, _) => "as operator".to_string(),
            (Role::Observer, Role::Observer) => {
                "as observer: no browser is connected, so the operator role is left free".to_string()
            }
            (Role::Observer, Role::Operator) => {
                "as observer: another client holds the operator role, so motion commands will be refused".to_string()
            }
        };
        let detail = format!(
            "connected to {} at {} {role_note} (assembly {}, session {})",
            welcome.server, self.settings.addr, welcome.assembly.name, welcome.session
        );
        tracing::info!("{detail}");
        self.hub.set_link(LinkState {
            connected: true,
            detail,
            role: Some(welcome.role),
            assembly: Some(welcome.assembly),
        });
        let mut occupancy = self.hub.watch_occupancy();
        loop {
            // Change role by reconnecting only with nothing in flight, so that no
            // response can be lost to the reconnect.
            let wanted = Self::wanted_role(self.hub.browser_count());
            if wanted != self.role && self.table.is_empty() {
                let _ = writer.shutdown().await;
                return Ended::Role(wanted);
            }
            tokio::select! {
                Ok(()) = occupancy.changed() => {}
                line = lines.next() => match line {
                    Some(Ok(line)) => self.on_line(&line),
                    Some(Err(LinesCodecError::MaxLineLengthExceeded)) => {
                        Counters::bump(&self.hub.counters.master_bad_lines);
                        tracing::warn!("master-pc sent a line over {} bytes; it was skipped", hmi::MAX_LINE_BYTES);
                    }
                    Some(Err(LinesCodecError::Io(e))) => return Ended::Lost(format!("read failed: {e}")),
                    None => return Ended::Lost("master-pc closed the connection".to_string()),
                },
                Some(f) = self.requests.recv() => {
                    if let Err(why) = self.forward(&mut writer, f).await {
                        return Ended::Lost(why);
                    }
                }
                _ = self.cancel.cancelled() => {
                    let _ = writer.shutdown().await;
                    return Ended::Shutdown;
                }
            }
        }
    }

    /// Sends one browser request upstream with a fresh id; an `Err` means the link is gone.
    async fn forward(&mut self, writer: &mut OwnedWriteHalf, f: Forward) -> Result<(), String> {
        let Forward {
            browser,
            request,
            audit,
        } = f;
        let upstream = match self
            .table
            .insert(browser, request.id, &request.op, audit.clone())
        {
            Ok(up) => up,
            Err(refusal) => {
                let message = match refusal {
                    Refusal::DuplicateId => format!(
                        "request id {} is still in flight from this console; use a new id for each request",
                        request.id
                    ),
                    Refusal::TooMany { limit } => format!(
                        "{limit} requests are already in flight from this console; wait for their responses"
                    ),
                };
                self.answer(
                    browser,
                    audit,
                    Response::err(Some(request.id), ErrorBody::new(ErrorCode::Busy, message)),
                );
                return Ok(());
            }
        };
        tracing::debug!(
            browser,
            id = request.id,
            upstream,
            op = %request.op,
            "forwarding request"
        );
        let line = hmi::to_line(&ClientMessage::Request(Request {
            id: upstream,
            op: request.op,
            args: request.args,
        }));
        match tokio::time::timeout(WRITE_TIMEOUT, writer.write_all(line.as_bytes())).await {
            Ok(Ok(())) => {
                Counters::bump(&self.hub.counters.requests_forwarded);
                Ok(())
            }
            Ok(Err(e)) => Err(format!("write failed: {e}")),
            Err(_) => Err(format!(
                "master-pc did not take a line within {} ms",
                WRITE_TIMEOUT.as_millis()
            )),
        }
    }

    /// Handles one line from master-pc.
    fn on_line(&mut self, line: &str) {
        let msg = match serde_json::from_str::<ServerMessage>(line) {
            Ok(m) => m,
            Err(e) => {
                Counters::bump(&self.hub.counters.master_bad_lines);
                tracing::warn!("master-pc sent a line upper-hmi cannot read ({e}); it was skipped");
                return;
            }
        };
        match msg {
            ServerMessage::Telemetry(t) => {
                self.hub.publish_telemetry(&ConsoleMessage::Telemetry(t))
            }
            ServerMessage::Event(e) => {
                tracing::info!(kind = %e.kind, "master-pc event: {}", e.message);
                self.hub.broadcast(&ConsoleMessage::Event(e));
            }
            ServerMessage::Response(mut r) => {
                let Some(upstream) = r.id else {
                    Counters::bump(&self.hub.counters.master_bad_lines);
                    tracing::warn!(
                        "master-pc could not read a line upper-hmi sent: {:?}",
                        r.error
                    );
                    return;
                };
                match self.table.complete(upstream) {
                    Some(p) => {
                        r.id = Some(p.id);
                        Counters::bump(&self.hub.counters.responses_relayed);
                        self.hub.settle(p.audit, &r);
                        if !self.hub.send_to(p.browser, &ConsoleMessage::Response(r)) {
                            tracing::info!(
                                browser = p.browser,
                                op = %p.op,
                                "the browser that sent {} left before its response arrived",
                                p.op
                            );
                        }
                    }
                    None => {
                        Counters::bump(&self.hub.counters.master_bad_lines);
                        tracing::warn!(
                            upstream,
                            "master-pc answered a request that is not in flight; ignored"
                        );
                    }
                }
            }
            ServerMessage::Welcome(_) => {
                Counters::bump(&self.hub.counters.master_bad_lines);
                tracing::warn!("master-pc sent a second welcome; ignored");
            }
            ServerMessage::Error(e) => {
                tracing::warn!(
                    "master-pc reported a connection error: {:?}: {}",
                    e.code,
                    e.message
                );
            }
        }
    }

    /// Answers a request that arrived while the link is down: it was not sent.
    fn refuse_while_down(&self, f: Forward) {
        let detail = self.hub.link().detail;
        Counters::bump(&self.hub.counters.requests_unavailable);
        self.answer(
            f.browser,
            f.audit,
            Response::err(
                Some(f.request.id),
                ErrorBody::new(
                    ErrorCode::Unavailable,
                    format!("the request was not sent: the link to master-pc is down ({detail}); retry when the console shows the link up"),
                ),
            ),
        );
    }

    /// Answers every request in flight with `unavailable`.
    fn fail_in_flight(&mut self, message: &str) {
        for p in self.table.drain() {
            Counters::bump(&self.hub.counters.requests_unavailable);
            tracing::warn!(browser = p.browser, id = p.id, op = %p.op, "{message}");
            self.answer(
                p.browser,
                p.audit,
                Response::err(Some(p.id), ErrorBody::new(ErrorCode::Unavailable, message)),
            );
        }
    }

    /// Answers a browser's request here (it was not sent, or it was lost) and completes its audit record.
    fn answer(&self, browser: BrowserId, audit: Option<CommandAudit>, r: Response) {
        self.hub.settle(audit, &r);
        self.hub.send_to(browser, &ConsoleMessage::Response(r));
    }

    fn set_down(&self, detail: String) {
        self.hub.set_link(LinkState {
            connected: false,
            detail,
            role: None,
            assembly: None,
        });
    }
}

/// Connects, says hello and waits for the welcome; `Err` is the link detail to show.
async fn open(s: &LinkSettings, role: Role) -> Result<Session, String> {
    let addr = &s.addr;
    let stream = match tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(addr)).await {
        Ok(Ok(stream)) => stream,
        Ok(Err(e)) => {
            return Err(format!(
                "cannot connect to master-pc at {addr}: {e}; is master-pc running? (--master / MODARM_MASTER_ADDR)"
            ))
        }
        Err(_) => {
            return Err(format!(
                "cannot connect to master-pc at {addr}: no answer within {} ms",
                CONNECT_TIMEOUT.as_millis()
            ))
        }
    };
    let _ = stream.set_nodelay(true);
    let (read, mut writer) = stream.into_split();
    let mut lines = FramedRead::new(read, LinesCodec::new_with_max_length(hmi::MAX_LINE_BYTES));
    let hello = hmi::to_line(&ClientMessage::Hello(Hello {
        protocol: hmi::PROTOCOL_VERSION,
        client: format!("upper-hmi {}", env!("CARGO_PKG_VERSION")),
        token: s.token.expose().to_string(),
        role,
        client_id: Some(s.client_id.clone()),
    }));
    writer
        .write_all(hello.as_bytes())
        .await
        .map_err(|e| format!("cannot send hello to master-pc at {addr}: {e}"))?;
    let first = match tokio::time::timeout(WELCOME_TIMEOUT, lines.next()).await {
        Err(_) => {
            return Err(format!(
                "master-pc at {addr} did not answer hello within {} ms",
                WELCOME_TIMEOUT.as_millis()
            ))
        }
        Ok(None) => {
            return Err(format!(
                "master-pc at {addr} closed the connection after hello"
            ))
        }
        Ok(Some(Err(e))) => return Err(format!("cannot read master-pc's welcome: {e}")),
        Ok(Some(Ok(line))) => line,
    };
    match serde_json::from_str::<ServerMessage>(&first) {
        Ok(ServerMessage::Welcome(welcome)) if welcome.protocol == hmi::PROTOCOL_VERSION => {
            Ok(Session {
                lines,
                writer,
                welcome,
            })
        }
        Ok(ServerMessage::Welcome(w)) => Err(format!(
            "master-pc at {addr} speaks protocol {}, upper-hmi speaks {}; run matching versions",
            w.protocol,
            hmi::PROTOCOL_VERSION
        )),
        Ok(ServerMessage::Error(e)) if e.code == ErrorCode::Unauthorized => Err(format!(
            "master-pc at {addr} refused hello: {}; set --token / MODARM_MASTER_TOKEN to master-pc's token",
            e.message
        )),
        Ok(ServerMessage::Error(e)) => Err(format!(
            "master-pc at {addr} refused hello: {:?}: {}",
            e.code, e.message
        )),
        Ok(_) => Err(format!(
            "master-pc at {addr} answered hello with something other than a welcome"
        )),
        Err(e) => Err(format!("cannot read master-pc's welcome: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_up_to_its_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(350));
        assert_eq!(b.next_delay(), Duration::from_millis(100));
        assert_eq!(b.next_delay(), Duration::from_millis(200));
        assert_eq!(b.next_delay(), Duration::from_millis(350));
        assert_eq!(b.next_delay(), Duration::from_millis(350));
        b.reset();
        assert_eq!(b.next_delay(), Duration::from_millis(100));
    }
}
