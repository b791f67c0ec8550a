//! Shared by upper-hmi's integration tests: a small NDJSON master-pc of the tests' own, a running
//! console, browsers that log in and speak `/ws`, and an HTTP client with a cookie.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use proto::hmi::{
    self, AssemblyInfo, ClientMessage, ControlMode, ErrorBody, ErrorCode, ForceTelemetry,
    JointInfo, JointTelemetry, OperatorState, ProgramState, ProgramTelemetry, Request, Response,
    Role, ServerMessage, TcpPose, Telemetry, Welcome,
};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, oneshot, Notify};
use tokio::task::JoinHandle;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};
use upper_hmi::{Config, Server};

pub const TOKEN: &str = "test-token";
pub const WAIT: Duration = Duration::from_secs(5);
/// The fake master holds requests with this op unanswered, so a test can drop the link under them.
pub const HELD_OP: &str = "home";

/// What the fake master saw.
#[derive(Debug)]
pub enum Seen {
    Hello {
        conn: usize,
        client_id: Option<String>,
        role: Role,
    },
    Request {
        conn: usize,
        request: Request,
    },
}

/// A minimal master-pc: checks the token, welcomes, streams telemetry, answers requests.
///
/// Its telemetry follows the program and mode requests it accepted, the way the real
/// master's does (DESIGN.md §2.1): after `run_program` a `program` part (running, waypoint
/// 0 of the count sent), paused and running again on `pause_program` / `resume_program`,
/// stopped on `stop`; after `set_mode` a `force` part with the mode (and a force mode's
/// `setpoint_n`). It moves nothing, so a program never gets past its first waypoint.
pub struct FakeMaster {
    pub addr: SocketAddr,
    pub seen: mpsc::UnboundedReceiver<Seen>,
    /// Makes the current connection close, as a crashed or restarted master would.
    pub drop_link: Arc<Notify>,
}

impl FakeMaster {
    pub async fn start() -> FakeMaster {
        FakeMaster::start_with(assembly()).await
    }

    /// A fake master whose welcome names `assembly`.
    pub async fn start_with(assembly: AssemblyInfo) -> FakeMaster {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, seen) = mpsc::unbounded_channel();
        let drop_link = Arc::new(Notify::new());
        let drop2 = drop_link.clone();
        tokio::spawn(async move {
            let mut conn = 0;
            while let Ok((stream, _)) = listener.accept().await {
                conn += 1;
                tokio::spawn(fake_connection(
                    conn,
                    stream,
                    tx.clone(),
                    drop2.clone(),
                    assembly.clone(),
                ));
            }
        });
        FakeMaster {
            addr,
            seen,
            drop_link,
        }
    }

    pub async fn next_seen(&mut self) -> Seen {
        tokio::time::timeout(WAIT, self.seen.recv())
            .await
            .expect("the fake master saw nothing in time")
            .expect("the fake master stopped")
    }

    pub async fn next_request(&mut self) -> (usize, Request) {
        loop {
            if let Seen::Request { conn, request } = self.next_seen().await {
                return (conn, request);
            }
        }
    }
}

pub fn assembly() -> AssemblyInfo {
    AssemblyInfo {
        name: "test-2dof".into(),
        dof: 2,
        joints: (0..2)
            .map(|i| JointInfo {
                name: format!("j{}", i + 1),
                kind: "rotary".into(),
                size: "J110".into(),
                lower: -3.0,
                upper: 3.0,
                max_speed: 1.0,
                rated_torque: 50.0,
                peak_torque: 100.0,
            })
            .collect(),
    }
}

pub fn telemetry(seq: u64) -> Telemetry {
    Telemetry {
        seq,
        time: seq as f64 * 0.02,
        state: OperatorState::Disabled,
        joints: (0..2)
            .map(|i| JointTelemetry {
                q: 0.1 * i as f64,
                dq: 0.0,
                tau: 0.0,
                tau_ext: 0.0,
                drive: "switch_on_disabled".into(),
            })
            .collect(),
        tcp: TcpPose {
            position: [0.3, 0.0, 0.5],
            rpy: [0.0, 0.0, 0.0],
        },
        faults: vec![],
        bus: None,
        program: None,
        force: None,
    }
}

/// What the fake master's telemetry says of programs and modes, changed by the requests it accepts.
#[derive(Debug, Default)]
struct Modes {
    program: Option<ProgramTelemetry>,
    force: Option<ForceTelemetry>,
}

impl Modes {
    /// Follows an accepted request.
    fn follow(&mut self, request: &Request) {
        let set = |p: &mut Option<ProgramTelemetry>, state| {
            if let Some(p) = p {
                p.state = state;
            }
        };
        match request.op.as_str() {
            "run_program" => {
                self.program = Some(ProgramTelemetry {
                    name: request.args["name"].as_str().map(str::to_string),
                    index: 0,
                    count: request.args["waypoints"].as_array().map_or(0, Vec::len),
                    state: ProgramState::Running,
                    message: None,
                })
            }
            "pause_program" => set(&mut self.program, ProgramState::Paused),
            "resume_program" => set(&mut self.program, ProgramState::Running),
            "stop" => {
                if let Some(p) = &mut self.program {
                    if matches!(p.state, ProgramState::Running | ProgramState::Paused) {
                        p.state = ProgramState::Stopped;
                        p.message = Some("stopped by the operator".into());
                    }
                }
            }
            "set_mode" => {
                let mode = serde_json::from_value(request.args["mode"].clone())
                    .unwrap_or(ControlMode::Position);
                self.force = Some(ForceTelemetry {
                    mode,
                    wrench: [0.0, 0.0, -1.5, 0.0, 0.0, 0.0],
                    setpoint_n: (mode == ControlMode::Force)
                        .then(|| request.args["params"]["setpoint_n"].as_f64())
                        .flatten(),
                });
            }
            _ => {}
        }
    }

    fn telemetry(&self, seq: u64) -> Telemetry {
        let mut t = telemetry(seq);
        t.program = self.program.clone();
        t.force = self.force.clone();
        t
    }
}

pub async fn fake_connection(
    conn: usize,
    stream: TcpStream,
    seen: mpsc::UnboundedSender<Seen>,
    drop_link: Arc<Notify>,
    assembly: AssemblyInfo,
) {
    let (read, mut write) = stream.into_split();
    let mut lines = BufReader::new(read).lines();
    let Ok(Some(first)) = lines.next_line().await else {
        return;
    };
    let hello = match hmi::parse_client_line(&first) {
        Ok(ClientMessage::Hello(h)) => h,
        _ => return,
    };
    let _ = seen.send(Seen::Hello {
        conn,
        client_id: hello.client_id.clone(),
        role: hello.role,
    });
    if hello.token != TOKEN || hello.protocol != hmi::PROTOCOL_VERSION {
        let refusal = ServerMessage::Error(ErrorBody::new(
            ErrorCode::Unauthorized,
            "wrong token; start the client with the master's MODARM_MASTER_TOKEN",
        ));
        let _ = write.write_all(hmi::to_line(&refusal).as_bytes()).await;
        return;
    }
    let welcome = ServerMessage::Welcome(Welcome {
        protocol: hmi::PROTOCOL_VERSION,
        server: "fake-master 0.0.0".into(),
        session: format!("s{conn}"),
        role: Role::Operator,
        assembly,
    });
    if write
        .write_all(hmi::to_line(&welcome).as_bytes())
        .await
        .is_err()
    {
        return;
    }
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    let mut seq = 0;
    let mut modes = Modes::default();
    loop {
        let out = tokio::select! {
            _ = tick.tick() => {
                seq += 1;
                ServerMessage::Telemetry(modes.telemetry(seq))
            }
            line = lines.next_line() => {
                let Ok(Some(line)) = line else { return };
                match hmi::parse_client_line(&line) {
                    Ok(ClientMessage::Request(request)) => {
                        let op = request.op.clone();
                        let id = request.id;
                        modes.follow(&request);
                        let _ = seen.send(Seen::Request { conn, request });
                        if op == HELD_OP {
                            continue;
                        }
                        ServerMessage::Response(Response::ok(id, json!({"op": op})))
                    }
                    Ok(ClientMessage::Hello(_)) => continue,
                    Err(bad) => ServerMessage::Response(bad),
                }
            }
            _ = drop_link.notified() => return,
        };
        if write
            .write_all(hmi::to_line(&out).as_bytes())
            .await
            .is_err()
        {
            return;
        }
    }
}

/// An HTTP answer: status, `Set-Cookie` (if any), `Retry-After` (if any) and body.
#[derive(Debug, Clone)]
pub struct Answer {
    pub status: u16,
    pub set_cookie: Option<String>,
    pub retry_after: Option<String>,
    pub content_type: Option<String>,
    pub body: String,
}

impl Answer {
    /// Asserts the status (saying the body when it differs) and returns the answer.
    #[track_caller]
    pub fn expect(self, status: u16) -> Answer {
        assert_eq!(self.status, status, "{}", self.body);
        self
    }

    /// Asserts an error answer's status and code and returns it.
    #[track_caller]
    pub fn expect_error(self, status: u16, code: &str) -> Answer {
        assert_eq!(
            (self.status, self.code().as_str()),
            (status, code),
            "{}",
            self.body
        );
        self
    }

    /// Asserts that the body says `says` and returns the answer.
    #[track_caller]
    pub fn saying(self, says: &str) -> Answer {
        assert!(
            self.body.contains(says),
            "not saying {says:?}: {}",
            self.body
        );
        self
    }

    /// The body as JSON.
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.body))
    }

    /// The error code of an error body.
    pub fn code(&self) -> String {
        self.json()["error"]["code"]
            .as_str()
            .unwrap_or("")
            .to_string()
    }
}

/// Polls `probe` every 50 ms until it gives a value, for at most [`WAIT`]; `what` names it in the panic.
pub async fn eventually<T, F, Fut>(what: &str, mut probe: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, String>>,
{
    let deadline = tokio::time::Instant::now() + WAIT;
    loop {
        match probe().await {
            Ok(v) => return v,
            Err(last) => assert!(
                tokio::time::Instant::now() < deadline,
                "{what} did not happen in time; last seen: {last}"
            ),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A fake master and a console linked to it with the right token: how most tests begin.
pub async fn master_and_console() -> (FakeMaster, Console) {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    (master, console)
}

/// A running console.
pub struct Console {
    pub addr: SocketAddr,
    /// The console's data directory, removed when the console stops.
    data_dir: Option<std::path::PathBuf>,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), upper_hmi::Error>>,
}

/// The first administrator's name and password in every test console.
pub const ADMIN: (&str, &str) = ("admin", Config::TEST_ADMIN_PASSWORD);

impl Console {
    pub async fn start(master: SocketAddr, token: &str) -> Console {
        Console::start_with(Config::for_test(master.to_string(), token)).await
    }

    pub async fn start_with(config: Config) -> Console {
        let data_dir = config.data_dir.clone();
        let server = Server::bind(config).await.unwrap();
        let addr = server.local_addr();
        let (stop, stopped) = oneshot::channel();
        let task = tokio::spawn(server.serve(async {
            let _ = stopped.await;
        }));
        Console {
            addr,
            data_dir,
            stop: Some(stop),
            task,
        }
    }

    /// One HTTP request with an optional cookie and JSON body.
    pub async fn http(
        &self,
        method: &str,
        path: &str,
        cookie: Option<&str>,
        body: Option<Value>,
    ) -> Answer {
        let url = format!("http://{}{path}", self.addr);
        let method = method.to_string();
        let cookie = cookie.map(str::to_string);
        tokio::task::spawn_blocking(move || {
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .max_redirects(0)
                .build()
                .into();
            let mut req = ureq::http::Request::builder()
                .method(method.as_str())
                .uri(&url);
            if let Some(c) = &cookie {
                req = req.header("Cookie", c);
            }
            let resp = match body {
                Some(b) => agent.run(
                    req.header("Content-Type", "application/json")
                        .body(b.to_string())
                        .unwrap(),
                ),
                None => agent.run(req.body(()).unwrap()),
            };
            let mut resp = resp.unwrap();
            let header = |name: &str| {
                resp.headers()
                    .get(name)
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string)
            };
            let set_cookie = header("set-cookie");
            let retry_after = header("retry-after");
            let content_type = header("content-type");
            Answer {
                status: resp.status().as_u16(),
                set_cookie,
                retry_after,
                content_type,
                body: resp.body_mut().read_to_string().unwrap_or_default(),
            }
        })
        .await
        .unwrap()
    }

    /// `GET path` with a cookie.
    pub async fn get_as(&self, path: &str, cookie: &str) -> Answer {
        self.http("GET", path, Some(cookie), None).await
    }

    /// `PUT path` with a cookie and a JSON body.
    pub async fn put_as(&self, path: &str, cookie: &str, body: Value) -> Answer {
        self.http("PUT", path, Some(cookie), Some(body)).await
    }

    /// `POST path` with a cookie and a JSON body.
    pub async fn post_as(&self, path: &str, cookie: &str, body: Value) -> Answer {
        self.http("POST", path, Some(cookie), Some(body)).await
    }

    /// `DELETE path` with a cookie.
    pub async fn delete_as(&self, path: &str, cookie: &str) -> Answer {
        self.http("DELETE", path, Some(cookie), None).await
    }

    /// The audit log's newest entries, up to 200, as `cookie` reads them.
    pub async fn audit(&self, cookie: &str) -> Vec<Value> {
        let a = self
            .get_as("/api/audit?limit=200", cookie)
            .await
            .expect(200);
        a.json()["entries"].as_array().unwrap().clone()
    }

    /// Polls the audit log until an entry satisfies `pred` (the log is written off the relay's thread).
    pub async fn audit_until(&self, cookie: &str, pred: impl Fn(&Value) -> bool) -> Value {
        eventually("the audit entry", || async {
            let entries = self.audit(cookie).await;
            entries
                .iter()
                .find(|e| pred(e))
                .cloned()
                .ok_or_else(|| format!("{entries:#?}"))
        })
        .await
    }

    pub async fn get(&self, path: &str) -> (u16, String) {
        let a = self.http("GET", path, None, None).await;
        (a.status, a.body)
    }

    /// `POST /api/login` with a user name and password, whatever the answer.
    pub async fn try_login(&self, user: &str, password: &str) -> Answer {
        self.http(
            "POST",
            "/api/login",
            None,
            Some(json!({"user": user, "password": password})),
        )
        .await
    }

    /// Logs in and returns the `Cookie` header value to send.
    pub async fn login(&self, user: &str, password: &str) -> String {
        let a = self.try_login(user, password).await;
        assert_eq!(a.status, 200, "login as {user}: {}", a.body);
        let c = a.set_cookie.expect("login sets a cookie");
        c.split(';').next().unwrap().trim().to_string()
    }

    /// Creates a user as the administrator and returns a cookie of theirs.
    pub async fn user(&self, user: &str, role: &str) -> String {
        let admin = self.login(ADMIN.0, ADMIN.1).await;
        let password = format!("{user}-password");
        let a = self
            .http(
                "POST",
                "/api/users",
                Some(&admin),
                Some(json!({"user": user, "password": password, "role": role})),
            )
            .await;
        assert_eq!(a.status, 201, "create {user}: {}", a.body);
        self.login(user, &password).await
    }

    /// A browser logged in as the administrator.
    pub async fn browser(&self) -> Browser {
        let cookie = self.login(ADMIN.0, ADMIN.1).await;
        self.browser_with(&cookie).await
    }

    /// The administrator's cookie and a browser of theirs whose master link is up.
    pub async fn linked_browser(&self) -> (String, Browser) {
        let cookie = self.login(ADMIN.0, ADMIN.1).await;
        let b = self.linked_browser_with(&cookie).await;
        (cookie, b)
    }

    /// A browser with `cookie` whose master link is up.
    pub async fn linked_browser_with(&self, cookie: &str) -> Browser {
        let mut b = self.browser_with(cookie).await;
        b.wait_link_up().await;
        b
    }

    /// A browser with `cookie`, from this console's own origin.
    pub async fn browser_with(&self, cookie: &str) -> Browser {
        let origin = format!("http://{}", self.addr);
        Browser {
            ws: self
                .ws(Some(cookie), Some(&origin))
                .await
                .expect("websocket opens"),
        }
    }

    /// Opens `/ws` with the given cookie and Origin; `Err` is the HTTP status of a refusal.
    pub async fn ws(
        &self,
        cookie: Option<&str>,
        origin: Option<&str>,
    ) -> Result<WebSocketStream<MaybeTlsStream<TcpStream>>, u16> {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://{}/ws", self.addr)
            .into_client_request()
            .unwrap();
        if let Some(c) = cookie {
            req.headers_mut().insert("Cookie", c.parse().unwrap());
        }
        if let Some(o) = origin {
            req.headers_mut().insert("Origin", o.parse().unwrap());
        }
        match tokio_tungstenite::connect_async(req).await {
            Ok((ws, _)) => Ok(ws),
            Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => Err(resp.status().as_u16()),
            Err(e) => panic!("websocket failed otherwise: {e}"),
        }
    }

    /// Stops the console but keeps its data directory, for a restart on the same database.
    pub async fn stop_keeping_data(mut self) {
        self.data_dir = None;
        self.stop().await;
    }

    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(WAIT, self.task)
            .await
            .expect("the console did not stop in time")
            .unwrap()
            .unwrap();
        if let Some(d) = self.data_dir.take() {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// One browser's WebSocket.
pub struct Browser {
    pub ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl Browser {
    /// The next JSON message, or None when the socket closed.
    pub async fn next(&mut self) -> Option<Value> {
        loop {
            let msg = tokio::time::timeout(WAIT, self.ws.next())
                .await
                .expect("no message from the console in time");
            match msg {
                Some(Ok(Message::Text(t))) => {
                    return Some(serde_json::from_str(t.as_str()).unwrap())
                }
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return None,
                Some(Ok(_)) => continue,
            }
        }
    }

    pub async fn next_of(&mut self, kind: &str) -> Value {
        loop {
            let m = self.next().await.expect("the console closed the socket");
            if m["type"] == kind {
                return m;
            }
        }
    }

    /// Reads until the link is up, from the welcome or a later `link` message.
    pub async fn wait_link_up(&mut self) {
        loop {
            let m = self.next().await.expect("the console closed the socket");
            let up = match m["type"].as_str() {
                Some("welcome") => m["link"]["connected"] == true,
                Some("link") => m["connected"] == true,
                _ => false,
            };
            if up {
                return;
            }
        }
    }

    pub async fn send(&mut self, text: impl Into<String>) {
        self.ws.send(Message::text(text.into())).await.unwrap();
    }

    pub async fn request(&mut self, id: u64, op: &str, args: Value) {
        self.send(json!({"type":"request","id":id,"op":op,"args":args}).to_string())
            .await;
    }

    /// Sends a request and returns its response.
    pub async fn call(&mut self, id: u64, op: &str, args: Value) -> Value {
        self.request(id, op, args).await;
        let r = self.next_of("response").await;
        assert_eq!(r["id"], id, "{r}");
        r
    }

    /// Reads telemetry until a sample satisfies `pred`, and returns it.
    pub async fn telemetry_until(&mut self, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = tokio::time::Instant::now() + WAIT;
        loop {
            let t = self.next_of("telemetry").await;
            if pred(&t) {
                return t;
            }
            assert!(
                tokio::time::Instant::now() < deadline,
                "no such telemetry in time; the last: {t}"
            );
        }
    }

    /// Every response that arrives within `window`.
    pub async fn responses_within(&mut self, window: Duration) -> Vec<Value> {
        let mut out = Vec::new();
        let deadline = tokio::time::Instant::now() + window;
        while let Ok(Some(Ok(msg))) = tokio::time::timeout_at(deadline, self.ws.next()).await {
            if let Message::Text(t) = msg {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["type"] == "response" {
                    out.push(v);
                }
            }
        }
        out
    }
}
