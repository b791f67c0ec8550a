//! One NDJSON client connection: the hello handshake, requests with at-most-once execution, telemetry and events.

use std::sync::atomic::Ordering::Relaxed;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::StreamExt;
use kinematics::Assembly;
use proto::hmi::{
    parse_client_line, to_line, AssemblyInfo, ClientMessage, Command, ErrorBody, ErrorCode, Event,
    Hello, MoveJ, OperatorState, ProgramState, Request, Response, Role, ServerMessage, Welcome,
    MAX_LINE_BYTES, PROTOCOL_VERSION,
};
use serde_json::{json, Value};
use tokio::io::AsyncWriteExt;
use tokio::net::tcp::OwnedWriteHalf;
use tokio::net::TcpStream;
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio::time::timeout;
use tokio_util::codec::FramedRead;
use tokio_util::sync::CancellationToken;

use crate::cartesian::{ik_answer, plan_line, pose_target, Pose};
use crate::controller::{ControlOp, Reply, Snapshot};
use crate::cycle::ControlRequest;
use crate::framing::{Frame, LineCodec};
use crate::ledger::{Claim, RequestLedger};
use crate::metrics::Metrics;
use crate::program;
use crate::supervisor::state_name;
use crate::telemetry::{pose, telemetry};

/// Longest wait for the first line.
pub const HELLO_TIMEOUT: Duration = Duration::from_secs(10);
/// Highest telemetry rate a client may ask for, Hz.
pub const MAX_TELEMETRY_HZ: f64 = 500.0;
/// Lines queued for one client before telemetry is dropped for it.
const OUT_QUEUE: usize = 256;

/// What every connection shares.
#[derive(Debug)]
pub struct Shared {
    /// The arm.
    pub assembly: Arc<Assembly>,
    /// The arm as the link describes it.
    pub info: AssemblyInfo,
    /// The token a client must show in hello.
    pub token: String,
    /// Counters.
    pub metrics: Arc<Metrics>,
    /// The cycle's latest snapshot.
    pub snapshot: watch::Receiver<Snapshot>,
    /// Commands to the cycle.
    pub commands: mpsc::Sender<ControlRequest>,
    /// State changes from the cycle.
    pub events: broadcast::Sender<Event>,
    /// Request ids already executed, per client identity.
    pub ledger: Mutex<RequestLedger>,
    /// Session holding the operator role, if any.
    pub operator: Mutex<Option<String>>,
    /// How long `enable` waits for the drives.
    pub enable_timeout: Duration,
    /// Telemetry rate until a client subscribes, Hz.
    pub default_rate_hz: f64,
    /// Whether `set_mode hand_guide` is offered.
    pub hand_guide: bool,
}

/// Whether two tokens are equal, in time independent of where they differ.
pub fn tokens_match(given: &str, expected: &str) -> bool {
    let (a, b) = (given.as_bytes(), expected.as_bytes());
    let mut diff = u8::from(a.len() != b.len());
    for i in 0..a.len().max(b.len()) {
        diff |= a.get(i).copied().unwrap_or(0) ^ b.get(i).copied().unwrap_or(0);
    }
    diff == 0
}

/// A connection's identity for at-most-once execution.
fn identity(hello: &Hello, session: &str) -> String {
    match &hello.client_id {
        Some(id) => format!("client:{id}"),
        None => format!("session:{session}"),
    }
}

async fn write_loop(mut wr: OwnedWriteHalf, mut rx: mpsc::Receiver<String>) {
    while let Some(line) = rx.recv().await {
        if let Err(e) = wr.write_all(line.as_bytes()).await {
            tracing::debug!("client write failed: {e}");
            return;
        }
    }
    let _ = wr.shutdown().await;
}

/// Serves one client until it hangs up or `shutdown` fires.
pub async fn serve_connection(stream: TcpStream, shared: Arc<Shared>, shutdown: CancellationToken) {
    let peer = stream
        .peer_addr()
        .map_or_else(|_| "unknown".into(), |a| a.to_string());
    let _ = stream.set_nodelay(true);
    let (rd, wr) = stream.into_split();
    let mut lines = FramedRead::new(rd, LineCodec::new(MAX_LINE_BYTES));
    let (out, out_rx) = mpsc::channel::<String>(OUT_QUEUE);
    let writer = tokio::spawn(write_loop(wr, out_rx));

    let first = tokio::select! {
        _ = shutdown.cancelled() => None,
        r = timeout(HELLO_TIMEOUT, lines.next()) => Some(r),
    };
    let hello = match first {
        None => None,
        Some(Err(_)) => {
            refuse(
                &out,
                &shared,
                &peer,
                ErrorCode::BadRequest,
                format!("no hello within {HELLO_TIMEOUT:?}; send hello as the first line"),
            )
            .await;
            None
        }
        Some(Ok(None)) | Some(Ok(Some(Err(_)))) => None,
        Some(Ok(Some(Ok(frame)))) => check_hello(frame, &out, &shared, &peer).await,
    };
    let Some(hello) = hello else {
        drop(out);
        let _ = writer.await;
        return;
    };

    let session = format!("{:016x}", rand::random::<u64>());
    let role = grant_role(&shared, &hello, &session);
    let ident = identity(&hello, &session);
    tracing::info!(%peer, client = %hello.client, %session, role = ?role, "client connected");
    let welcome = ServerMessage::Welcome(Welcome {
        protocol: PROTOCOL_VERSION,
        server: format!("master-pc {}", env!("CARGO_PKG_VERSION")),
        session: session.clone(),
        role,
        assembly: shared.info.clone(),
    });
    let _ = out.send(to_line(&welcome)).await;
    if hello.role == Role::Operator && role == Role::Observer {
        let ev = ServerMessage::Event(Event {
            kind: "role".into(),
            message: "another client holds the operator role; this session observes and may not command motion".into(),
            state: None,
        });
        let _ = out.send(to_line(&ev)).await;
    }

    let conn = shutdown.child_token();
    let (rate_tx, rate_rx) = watch::channel(shared.default_rate_hz);
    let forwarder = tokio::spawn(forward(
        shared.clone(),
        out.clone(),
        rate_rx,
        shared.events.subscribe(),
        conn.clone(),
    ));
    let ctx = Ctx {
        shared: shared.clone(),
        out: out.clone(),
        role,
        ident,
        rate: rate_tx,
        conn: conn.clone(),
    };
    loop {
        let frame = tokio::select! {
            _ = conn.cancelled() => break,
            f = lines.next() => f,
        };
        match frame {
            None => break,
            Some(Err(e)) => {
                tracing::debug!(%peer, "client read failed: {e}");
                break;
            }
            Some(Ok(frame)) => ctx.on_frame(frame).await,
        }
    }
    conn.cancel();
    let _ = forwarder.await;
    {
        let mut seat = shared.operator.lock().expect("operator seat lock");
        if seat.as_deref() == Some(session.as_str()) {
            *seat = None;
        }
    }
    drop(ctx);
    drop(out);
    let _ = writer.await;
    tracing::info!(%peer, %session, "client disconnected");
}

async fn refuse(
    out: &mpsc::Sender<String>,
    shared: &Shared,
    peer: &str,
    code: ErrorCode,
    message: String,
) {
    tracing::warn!(%peer, ?code, "refusing client: {message}");
    shared.metrics.hello_refused.fetch_add(1, Relaxed);
    let _ = out
        .send(to_line(&ServerMessage::Error(ErrorBody::new(
            code, message,
        ))))
        .await;
}

async fn check_hello(
    frame: Frame,
    out: &mpsc::Sender<String>,
    shared: &Shared,
    peer: &str,
) -> Option<Hello> {
    let line = match frame {
        Frame::Line(l) => l,
        Frame::TooLong | Frame::NotUtf8 => {
            refuse(out, shared, peer, ErrorCode::BadRequest, "the first line is not a readable hello; send {\"type\":\"hello\",...} as one JSON line".into()).await;
            return None;
        }
    };
    match parse_client_line(&line) {
        Ok(ClientMessage::Hello(h)) => {
            if h.protocol != PROTOCOL_VERSION {
                refuse(
                    out,
                    shared,
                    peer,
                    ErrorCode::UnsupportedProtocol,
                    format!(
                        "protocol {} is not spoken here; this server speaks protocol {PROTOCOL_VERSION}",
                        h.protocol
                    ),
                )
                .await;
                return None;
            }
            if !tokens_match(&h.token, &shared.token) {
                refuse(
                    out,
                    shared,
                    peer,
                    ErrorCode::Unauthorized,
                    "wrong token; use the value of MODARM_MASTER_TOKEN".into(),
                )
                .await;
                return None;
            }
            Some(h)
        }
        Ok(ClientMessage::Request(_)) => {
            refuse(
                out,
                shared,
                peer,
                ErrorCode::Unauthorized,
                "a request came before hello; send hello with the token first".into(),
            )
            .await;
            None
        }
        Err(r) => {
            let msg = r
                .error
                .map(|e| e.message)
                .unwrap_or_else(|| "malformed hello".into());
            refuse(out, shared, peer, ErrorCode::BadRequest, msg).await;
            None
        }
    }
}

fn grant_role(shared: &Shared, hello: &Hello, session: &str) -> Role {
    if hello.role != Role::Operator {
        return Role::Observer;
    }
    let mut seat = shared.operator.lock().expect("operator seat lock");
    if seat.is_none() {
        *seat = Some(session.to_owned());
        Role::Operator
    } else {
        Role::Observer
    }
}

/// Sends telemetry at the subscribed rate and every event to one client.
async fn forward(
    shared: Arc<Shared>,
    out: mpsc::Sender<String>,
    mut rate: watch::Receiver<f64>,
    mut events: broadcast::Receiver<Event>,
    conn: CancellationToken,
) {
    let mut seq = 0u64;
    loop {
        let hz = *rate.borrow_and_update();
        let mut tick = (hz > 0.0).then(|| {
            let mut i = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
            i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            i
        });
        loop {
            tokio::select! {
                _ = conn.cancelled() => return,
                r = rate.changed() => {
                    if r.is_err() { return; }
                    break;
                }
                ev = events.recv() => match ev {
                    Ok(ev) => {
                        if out.send(to_line(&ServerMessage::Event(ev))).await.is_err() { return; }
                    }
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        tracing::warn!(missed = n, "a client missed events");
                    }
                    Err(broadcast::error::RecvError::Closed) => return,
                },
                _ = async { match tick.as_mut() { Some(t) => { t.tick().await; } None => std::future::pending().await } } => {
                    seq += 1;
                    let snap = *shared.snapshot.borrow();
                    let line = to_line(&ServerMessage::Telemetry(telemetry(seq, &snap, &shared.assembly)));
                    if out.try_send(line).is_err() {
                        shared.metrics.telemetry_dropped.fetch_add(1, Relaxed);
                    }
                }
            }
        }
    }
}

/// Per-connection request handling.
struct Ctx {
    /// What every connection shares.
    shared: Arc<Shared>,
    /// Lines to this client.
    out: mpsc::Sender<String>,
    /// Granted role.
    role: Role,
    /// Identity for at-most-once execution.
    ident: String,
    /// This client's telemetry rate.
    rate: watch::Sender<f64>,
    /// Cancelled when the connection ends.
    conn: CancellationToken,
}

impl Ctx {
    async fn send(&self, r: &Response) {
        let _ = self
            .out
            .send(to_line(&ServerMessage::Response(r.clone())))
            .await;
    }

    async fn on_frame(&self, frame: Frame) {
        let m = &self.shared.metrics;
        let line = match frame {
            Frame::Line(l) if l.trim().is_empty() => return,
            Frame::Line(l) => l,
            Frame::TooLong => {
                m.bad_lines.fetch_add(1, Relaxed);
                self.send(&Response::err(None, ErrorBody::new(ErrorCode::BadRequest, format!("line longer than {MAX_LINE_BYTES} bytes was discarded; send one JSON object per line")))).await;
                return;
            }
            Frame::NotUtf8 => {
                m.bad_lines.fetch_add(1, Relaxed);
                self.send(&Response::err(
                    None,
                    ErrorBody::new(ErrorCode::BadRequest, "line is not UTF-8; send UTF-8 JSON"),
                ))
                .await;
                return;
            }
        };
        match parse_client_line(&line) {
            Err(resp) => {
                m.bad_lines.fetch_add(1, Relaxed);
                tracing::debug!("malformed line from a client");
                self.send(&resp).await;
            }
            Ok(ClientMessage::Hello(_)) => {
                m.bad_lines.fetch_add(1, Relaxed);
                self.send(&Response::err(
                    None,
                    ErrorBody::new(
                        ErrorCode::BadRequest,
                        "hello was already received; send requests",
                    ),
                ))
                .await;
            }
            Ok(ClientMessage::Request(req)) => self.on_request(req).await,
        }
    }

    async fn on_request(&self, req: Request) {
        let claim = self
            .shared
            .ledger
            .lock()
            .expect("ledger lock")
            .claim(&self.ident, req.id);
        match claim {
            Claim::Replay(r) => {
                self.shared.metrics.requests_replayed.fetch_add(1, Relaxed);
                tracing::info!(id = req.id, op = %req.op, "repeated request id answered from the record, not executed again");
                self.send(&r).await;
            }
            Claim::InProgress => {
                let r = Response::err(
                    Some(req.id),
                    ErrorBody::new(
                        ErrorCode::Busy,
                        format!(
                            "request {} is still being executed; wait for its response",
                            req.id
                        ),
                    ),
                );
                self.shared.metrics.requests_error.fetch_add(1, Relaxed);
                self.send(&r).await;
            }
            Claim::New => {
                if let Some(result) = self.execute(&req).await {
                    finish(&self.shared, &self.out, &self.ident, req.id, result).await;
                }
            }
        }
    }

    /// Executes a request; `None` when a spawned task answers it later.
    async fn execute(&self, req: &Request) -> Option<Result<Value, ErrorBody>> {
        let cmd = match Command::parse(req) {
            Ok(c) => c,
            Err(e) => return Some(Err(e)),
        };
        if cmd.needs_operator() && self.role != Role::Operator {
            return Some(Err(ErrorBody::new(
                ErrorCode::Unauthorized,
                format!(
                    "this session observes; only the operator session may {}",
                    req.op
                ),
            )));
        }
        let op = match cmd {
            Command::GetAssembly => {
                return Some(Ok(
                    serde_json::to_value(&self.shared.info).expect("serializes")
                ))
            }
            Command::Fk(fk) => {
                let n = self.shared.assembly.dof();
                if fk.joints.len() != n || fk.joints.iter().any(|v| !v.is_finite()) {
                    return Some(Err(ErrorBody::new(
                        ErrorCode::BadRequest,
                        format!("fk needs {n} finite joint values, got {}", fk.joints.len()),
                    )));
                }
                let p = pose(&self.shared.assembly, &fk.joints);
                return Some(Ok(serde_json::to_value(p).expect("serializes")));
            }
            Command::Subscribe(s) => {
                if !(s.rate_hz.is_finite() && (0.0..=MAX_TELEMETRY_HZ).contains(&s.rate_hz)) {
                    return Some(Err(ErrorBody::new(
                        ErrorCode::BadRequest,
                        format!(
                            "rate_hz {} is outside 0–{MAX_TELEMETRY_HZ}; 0 stops telemetry",
                            s.rate_hz
                        ),
                    )));
                }
                self.rate.send_replace(s.rate_hz);
                return Some(Ok(json!({ "rate_hz": s.rate_hz })));
            }
            Command::Enable => ControlOp::Enable,
            Command::Disable => ControlOp::Disable,
            Command::Reset => ControlOp::Reset,
            Command::Stop => ControlOp::Stop,
            Command::Estop => ControlOp::Estop,
            Command::EstopRelease => ControlOp::EstopRelease,
            Command::Home => ControlOp::Home,
            Command::MoveJ(m) => ControlOp::MoveJ(m),
            Command::SetSpeedOverride(s) => ControlOp::SetSpeedOverride(s.value),
            Command::Jog(j) => ControlOp::Jog(j),
            Command::Ik(ik) => {
                let snap = *self.shared.snapshot.borrow();
                let a = self.shared.assembly.clone();
                let n = a.dof();
                let seed = ik.seed.unwrap_or_else(|| snap.measured.q[..n].to_vec());
                let target = match Pose::from_wire(&ik.target) {
                    Ok(t) => t,
                    Err(e) => return Some(Err(e)),
                };
                return Some(
                    tokio::task::spawn_blocking(move || ik_answer(&a, &target, &seed))
                        .await
                        .unwrap_or_else(|_| Err(internal())),
                );
            }
            Command::MoveP(m) => {
                let snap = *self.shared.snapshot.borrow();
                let a = self.shared.assembly.clone();
                let n = a.dof();
                let seed = snap.hold[..n].to_vec();
                let target = match Pose::from_wire(&m.target) {
                    Ok(t) => t,
                    Err(e) => return Some(Err(e)),
                };
                let q = tokio::task::spawn_blocking(move || pose_target(&a, &target, &seed))
                    .await
                    .unwrap_or_else(|_| Err(internal()));
                match q {
                    Ok(q) => ControlOp::MoveP(MoveJ {
                        target: q,
                        speed: m.speed,
                    }),
                    Err(e) => return Some(Err(e)),
                }
            }
            Command::MoveL(m) => {
                let target = match Pose::from_wire(&m.target) {
                    Ok(t) => t,
                    Err(e) => return Some(Err(e)),
                };
                // The path check takes many IK solves: it runs off the
                // connection's task so that an estop on this link is read
                // meanwhile.
                let shared = self.shared.clone();
                let out = self.out.clone();
                let ident = self.ident.clone();
                let id = req.id;
                tokio::spawn(async move {
                    let r = move_l(&shared, target, m.speed).await;
                    finish(&shared, &out, &ident, id, r).await;
                });
                return None;
            }
            Command::SetPayload(p) => match crate::controller::payload_from_wire(&p) {
                Ok(payload) => ControlOp::SetPayload(payload),
                Err(e) => return Some(Err(e)),
            },
            Command::PauseProgram => ControlOp::PauseProgram,
            Command::RunProgram(_) | Command::ResumeProgram => {
                // Checking a program (or replanning the line a resume goes
                // on with) takes many IK solves: off the connection's task,
                // as for move_l.
                let shared = self.shared.clone();
                let out = self.out.clone();
                let ident = self.ident.clone();
                let id = req.id;
                tokio::spawn(async move {
                    let r = match cmd {
                        Command::RunProgram(p) => run_program(&shared, p).await,
                        _ => resume_program(&shared).await,
                    };
                    finish(&shared, &out, &ident, id, r).await;
                });
                return None;
            }
            Command::SetMode(m)
                if m.mode == proto::hmi::ControlMode::HandGuide && !self.shared.hand_guide =>
            {
                return Some(Err(ErrorBody::new(
                    ErrorCode::Unavailable,
                    "hand guiding is turned off in this master-pc (--hand-guide false or MODARM_HAND_GUIDE=false); ask the cell's integrator, or use force or position control",
                )))
            }
            Command::SetMode(m) => match crate::force_mode::parse(&m) {
                Ok(m) => ControlOp::SetMode(m),
                Err(e) => return Some(Err(e)),
            },
        };
        match control(&self.shared, op).await {
            Ok(Reply::Done(v)) => Some(Ok(v)),
            Err(e) => Some(Err(e)),
            Ok(Reply::EnablePending) => {
                let shared = self.shared.clone();
                let out = self.out.clone();
                let ident = self.ident.clone();
                let id = req.id;
                let conn = self.conn.clone();
                tokio::spawn(async move {
                    let r = tokio::select! {
                        r = wait_enabled(&shared) => r,
                        _ = conn.cancelled() => {
                            // The client left: an enable nobody waits for is withdrawn.
                            let _ = control(&shared, ControlOp::CancelEnable).await;
                            Err(ErrorBody::new(ErrorCode::Unavailable, "the connection closed before the drives were enabled"))
                        }
                    };
                    finish(&shared, &out, &ident, id, r).await;
                });
                None
            }
        }
    }
}

fn internal() -> ErrorBody {
    ErrorBody::new(
        ErrorCode::Internal,
        "the IK computation failed; report this with the request",
    )
}

/// Plans and checks a `move_l` from the held position off the cycle, then
/// hands the checked plan to the cycle.
async fn move_l(shared: &Shared, target: Pose, speed: Option<f64>) -> Result<Value, ErrorBody> {
    let snap = *shared.snapshot.borrow();
    // Refuse early what the cycle would refuse anyway, before the long check.
    match snap.state {
        OperatorState::Enabled => {}
        OperatorState::Moving => {
            return Err(ErrorBody::new(
                ErrorCode::Busy,
                "a motion is running; wait for it to finish or send stop",
            ))
        }
        OperatorState::Disabled => {
            return Err(ErrorBody::new(
                ErrorCode::NotEnabled,
                "the drives are not enabled; send enable first",
            ))
        }
        _ => {}
    }
    let a = shared.assembly.clone();
    let n = a.dof();
    let start = snap.hold[..n].to_vec();
    let plan = tokio::task::spawn_blocking(move || plan_line(&a, &start, &target, speed))
        .await
        .map_err(|_| internal())?
        .map_err(|e| e.to_body())?;
    match plan {
        None => Ok(json!({ "duration_s": 0.0, "length_m": 0.0 })),
        Some(plan) => match control(shared, ControlOp::MoveL(Box::new(plan))).await? {
            Reply::Done(v) => Ok(v),
            Reply::EnablePending => Err(internal()),
        },
    }
}

/// Checks a program from the held position off the cycle, then hands the
/// checked program to the cycle.
async fn run_program(shared: &Shared, p: proto::hmi::Program) -> Result<Value, ErrorBody> {
    program::check_shape(&p)?;
    let snap = *shared.snapshot.borrow();
    program::refuse_early(snap.state)?;
    let a = shared.assembly.clone();
    let start = snap.hold[..a.dof()].to_vec();
    let plan = tokio::task::spawn_blocking(move || program::plan(&a, &start, &p))
        .await
        .map_err(|_| internal())??;
    match control(shared, ControlOp::RunProgram(Box::new(plan))).await? {
        Reply::Done(v) => Ok(v),
        Reply::EnablePending => Err(internal()),
    }
}

/// Replans the line a paused program was heading along from where the arm
/// holds (off the cycle), then has the cycle go on.
async fn resume_program(shared: &Shared) -> Result<Value, ErrorBody> {
    let snap = *shared.snapshot.borrow();
    let mut resume = program::Resume {
        run: None,
        index: 0,
        line: program::ResumeLine::Joint,
    };
    if let Some(st) = snap
        .program
        .filter(|st| st.state == ProgramState::Paused && !st.pausing)
    {
        resume.run = Some(st.run);
        resume.index = st.index;
        if let Some(goal) = st.resume_line {
            program::refuse_early(snap.state)?;
            let a = shared.assembly.clone();
            let start = snap.hold[..a.dof()].to_vec();
            let line = tokio::task::spawn_blocking(move || {
                plan_line(&a, &start, &goal.target, goal.speed)
            })
            .await
            .map_err(|_| internal())?
            .map_err(|e| {
                ErrorBody::new(
                    e.code,
                    format!(
                        "waypoint {} of {} (move_l) cannot be resumed from here and nothing moved: {}",
                        st.index + 1,
                        st.count,
                        e.message
                    ),
                )
            })?;
            resume.line = line.map_or(program::ResumeLine::AtTarget, program::ResumeLine::Line);
        }
    }
    match control(shared, ControlOp::ResumeProgram(Box::new(resume))).await? {
        Reply::Done(v) => Ok(v),
        Reply::EnablePending => Err(internal()),
    }
}

/// Records and sends the one response to request `id`.
async fn finish(
    shared: &Shared,
    out: &mpsc::Sender<String>,
    ident: &str,
    id: u64,
    result: Result<Value, ErrorBody>,
) {
    let r = match result {
        Ok(v) => {
            shared.metrics.requests_ok.fetch_add(1, Relaxed);
            Response::ok(id, v)
        }
        Err(e) => {
            shared.metrics.requests_error.fetch_add(1, Relaxed);
            tracing::info!(id, code = ?e.code, "request refused: {}", e.message);
            Response::err(Some(id), e)
        }
    };
    shared
        .ledger
        .lock()
        .expect("ledger lock")
        .record(ident, id, &r);
    let _ = out.send(to_line(&ServerMessage::Response(r))).await;
}

/// Sends a command to the cycle and waits for its answer.
async fn control(shared: &Shared, op: ControlOp) -> Result<Reply, ErrorBody> {
    let (tx, rx) = oneshot::channel();
    let gone = || {
        ErrorBody::new(
            ErrorCode::Internal,
            "the master cycle is not running; restart master-pc",
        )
    };
    shared
        .commands
        .send(ControlRequest { op, reply: tx })
        .await
        .map_err(|_| gone())?;
    rx.await.map_err(|_| gone())?
}

/// Waits until the drives are enabled, or the attempt fails or times out.
async fn wait_enabled(shared: &Shared) -> Result<Value, ErrorBody> {
    let mut snap = shared.snapshot.clone();
    let deadline = tokio::time::Instant::now() + shared.enable_timeout;
    loop {
        let s = *snap.borrow_and_update();
        match s.state {
            OperatorState::Enabled | OperatorState::Moving => {
                return Ok(json!({ "state": state_name(s.state) }))
            }
            OperatorState::Fault | OperatorState::ProtectiveStop | OperatorState::EmergencyStop => {
                return Err(ErrorBody::new(
                    ErrorCode::Fault,
                    format!(
                        "enable failed: the arm went to {}{}; send reset and enable again",
                        state_name(s.state),
                        s.fault.map(|c| format!(" ({c})")).unwrap_or_default()
                    ),
                ))
            }
            OperatorState::Disconnected => {
                return Err(ErrorBody::new(
                    ErrorCode::Unavailable,
                    "enable failed: the link to motion-ctrl is down; start motion-ctrl and enable again",
                ))
            }
            _ => {}
        }
        match tokio::time::timeout_at(deadline, snap.changed()).await {
            Ok(Ok(())) => {}
            Ok(Err(_)) => {
                return Err(ErrorBody::new(
                    ErrorCode::Internal,
                    "the master cycle stopped; restart master-pc",
                ))
            }
            Err(_) => {
                let _ = control(shared, ControlOp::CancelEnable).await;
                let s = *snap.borrow();
                let lagging: Vec<String> = (0..shared.assembly.dof())
                    .filter_map(|j| {
                        let st = proto::canopen::Statusword(s.measured.drive_status[j]).state();
                        (st != proto::canopen::Cia402State::OperationEnabled)
                            .then(|| format!("joint {} {}", j + 1, st.name()))
                    })
                    .collect();
                return Err(ErrorBody::new(
                    ErrorCode::Fault,
                    format!(
                        "the drives did not reach operation_enabled within {:?} ({}); check motion-ctrl and the drives, then enable again",
                        shared.enable_timeout,
                        if lagging.is_empty() { "all report enabled but motion-ctrl does not".into() } else { lagging.join(", ") }
                    ),
                ));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_whole() {
        assert!(tokens_match("secret", "secret"));
        assert!(!tokens_match("secreT", "secret"));
        assert!(!tokens_match("secret1", "secret"));
        assert!(!tokens_match("", "secret"));
        assert!(!tokens_match("secret", ""));
    }
}
