//! master-pc end to end on loopback: NDJSON clients against a small Modbus TCP field level of the test's own.

use std::f64::consts::FRAC_PI_2;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use master_pc::{Config, MasterPc};
use proto::canopen::Cia402State;
use proto::modbus::{
    feedback, CommandWord, Feedback, JointFeedback, Setpoints, StatusWord, MAX_JOINTS,
};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::timeout;
use tokio_modbus::server::tcp::{accept_tcp_connection, Server};
use tokio_modbus::{ExceptionCode, Request, Response};

const TOKEN: &str = "test-token-7f3a";
const DOF: usize = 6;
/// The fake drives move at most this far per transaction (2.5 rad/s at 2 ms).
const STEP_URAD: i32 = 5000;

/// The field level as the fake motion-ctrl simulates it.
#[derive(Debug)]
struct Field {
    /// Joint positions, µrad.
    pos: [i32; MAX_JOINTS],
    /// Drive power states.
    drive: [Cia402State; MAX_JOINTS],
    /// Every command word written, in order.
    commands: Vec<u16>,
    /// Cycle counter.
    cycle: u16,
    /// Whether the next transactions fail with an exception.
    refuse: bool,
    /// Whether transactions go unanswered (a hung motion-ctrl).
    silent: bool,
    /// External torque on each joint, N·m (a collision): it acts on the link
    /// beyond the torque disc, which then reads the model's less it.
    external: [f64; MAX_JOINTS],
    /// The arm, for the torques its sensors read.
    arm: kinematics::Assembly,
}

impl Field {
    fn step(&mut self, sp: &Setpoints) {
        self.commands.push(sp.command.0);
        self.cycle = self.cycle.wrapping_add(1);
        for j in 0..DOF {
            let d = &mut self.drive[j];
            *d = if sp.command.has(CommandWord::QUICK_STOP) {
                match *d {
                    Cia402State::OperationEnabled | Cia402State::QuickStopActive => {
                        Cia402State::QuickStopActive
                    }
                    _ => Cia402State::SwitchOnDisabled,
                }
            } else if sp.command.has(CommandWord::ENABLE) {
                match *d {
                    Cia402State::SwitchOnDisabled | Cia402State::QuickStopActive => {
                        Cia402State::ReadyToSwitchOn
                    }
                    Cia402State::ReadyToSwitchOn => Cia402State::SwitchedOn,
                    _ => Cia402State::OperationEnabled,
                }
            } else {
                Cia402State::SwitchOnDisabled
            };
            if sp.mode == 1 && *d == Cia402State::OperationEnabled {
                let err = sp.target[j] - self.pos[j];
                self.pos[j] += err.clamp(-STEP_URAD, STEP_URAD);
            }
        }
    }

    fn feedback(&self, last_sequence: u16) -> Feedback {
        let mut f = Feedback {
            status: StatusWord(StatusWord::BUS_OK),
            last_sequence,
            cycle: self.cycle,
            joints_found: DOF as u16,
            bus_load: 420,
            ..Default::default()
        };
        // The sensors read what holds the arm where it is, plus any push.
        let q: [f64; DOF] = std::array::from_fn(|j| proto::modbus::from_micro(self.pos[j]));
        let mut g = [0.0; DOF];
        self.arm
            .gravity_torques_into(&q, &self.arm.payload(), &mut g);
        for (j, gj) in g.iter().enumerate() {
            f.joints[j] = JointFeedback {
                position: self.pos[j],
                velocity: 0,
                torque: ((gj - self.external[j]) * 1e3).round() as i32,
                drive_status: self.drive[j].status_bits(),
                drive_error: 0,
            };
        }
        if self.drive[..DOF]
            .iter()
            .all(|d| *d == Cia402State::OperationEnabled)
        {
            f.status.0 |= StatusWord::ALL_ENABLED;
        }
        if self.drive[..DOF].contains(&Cia402State::QuickStopActive) {
            f.status.0 |= StatusWord::QUICK_STOP;
        }
        f
    }
}

/// A minimal motion-ctrl: the §2.2 map over FC23, drives that walk the CiA 402
/// states and follow the targets a few cycles behind.
#[derive(Clone)]
struct FakeMotionCtrl(Arc<Mutex<Field>>);

impl tokio_modbus::server::Service for FakeMotionCtrl {
    type Request = Request<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Response, ExceptionCode>> + Send>,
    >;

    fn call(&self, req: Request<'static>) -> Self::Future {
        let mut field = self.0.lock().unwrap();
        if field.silent {
            return Box::pin(async {
                tokio::time::sleep(Duration::from_secs(3600)).await;
                Err(ExceptionCode::ServerDeviceFailure)
            });
        }
        let r = match req {
            Request::ReadWriteMultipleRegisters(ra, rn, wa, words) => {
                if field.refuse {
                    Err(ExceptionCode::IllegalDataValue)
                } else if ra != feedback::MIRROR_BASE || rn != feedback::LEN || wa != 0 {
                    Err(ExceptionCode::IllegalDataAddress)
                } else if let Err(e) = Setpoints::check_write(wa, &words) {
                    Err(match e {
                        proto::modbus::MapError::IllegalAddress => {
                            ExceptionCode::IllegalDataAddress
                        }
                        proto::modbus::MapError::IllegalValue => ExceptionCode::IllegalDataValue,
                    })
                } else {
                    let regs: [u16; 42] = words[..]
                        .try_into()
                        .map_err(|_| ExceptionCode::IllegalDataAddress)
                        .unwrap();
                    let sp = Setpoints::from_registers(&regs);
                    field.step(&sp);
                    Ok(Response::ReadWriteMultipleRegisters(
                        field.feedback(sp.sequence).to_registers().to_vec(),
                    ))
                }
            }
            _ => Err(ExceptionCode::IllegalFunction),
        };
        Box::pin(std::future::ready(r))
    }
}

async fn start_fake(pos: [i32; MAX_JOINTS]) -> (SocketAddr, Arc<Mutex<Field>>) {
    let field = Arc::new(Mutex::new(Field {
        pos,
        drive: [Cia402State::SwitchOnDisabled; MAX_JOINTS],
        commands: Vec::new(),
        cycle: 0,
        refuse: false,
        silent: false,
        external: [0.0; MAX_JOINTS],
        arm: kinematics::Assembly::builtin("paper-6dof").unwrap(),
    }));
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let svc = FakeMotionCtrl(field.clone());
    tokio::spawn(async move {
        let server = Server::new(listener);
        let on_connected = move |stream, addr| {
            let svc = svc.clone();
            async move { accept_tcp_connection(stream, addr, move |_| Ok(Some(svc.clone()))) }
        };
        let _ = server.serve(&on_connected, |e| panic!("{e}")).await;
    });
    (addr, field)
}

struct Master {
    listen: SocketAddr,
    http: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), master_pc::Error>>,
}

impl Master {
    async fn start(modbus: SocketAddr) -> Master {
        let mut cfg = Config::for_test(modbus, TOKEN);
        cfg.enable_timeout_ms = 3000;
        let m = MasterPc::bind(cfg).await.unwrap();
        let (listen, http) = (m.listen_addr(), m.http_addr());
        let (tx, rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(m.serve(async move {
            let _ = rx.await;
        }));
        Master {
            listen,
            http,
            stop: Some(tx),
            task,
        }
    }

    async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        timeout(Duration::from_secs(5), self.task)
            .await
            .expect("master-pc stops within 5 s")
            .unwrap()
            .unwrap();
    }
}

struct Client {
    rd: BufReader<OwnedReadHalf>,
    wr: OwnedWriteHalf,
}

impl Client {
    async fn connect(addr: SocketAddr) -> Client {
        let (rd, wr) = TcpStream::connect(addr).await.unwrap().into_split();
        Client {
            rd: BufReader::new(rd),
            wr,
        }
    }

    async fn hello(addr: SocketAddr, role: &str, client_id: Option<&str>) -> (Client, Value) {
        let mut c = Client::connect(addr).await;
        let mut h = json!({"type":"hello","protocol":1,"client":"test","token":TOKEN,"role":role});
        if let Some(id) = client_id {
            h["client_id"] = json!(id);
        }
        c.send(&h).await;
        let w = c.next().await.expect("welcome");
        assert_eq!(w["type"], "welcome", "{w}");
        (c, w)
    }

    async fn send_raw(&mut self, line: &[u8]) {
        self.wr.write_all(line).await.unwrap();
    }

    async fn send(&mut self, v: &Value) {
        let mut s = v.to_string();
        s.push('\n');
        self.send_raw(s.as_bytes()).await;
    }

    /// The next message, `None` once the server closed the connection.
    async fn next(&mut self) -> Option<Value> {
        let mut line = String::new();
        let n = timeout(Duration::from_secs(10), self.rd.read_line(&mut line))
            .await
            .expect("a message within 10 s")
            .unwrap_or(0);
        (n > 0).then(|| serde_json::from_str(&line).unwrap())
    }

    async fn request(&mut self, id: u64, op: &str, args: Value) -> Value {
        self.send(&json!({"type":"request","id":id,"op":op,"args":args}))
            .await;
        self.response(id).await
    }

    async fn response(&mut self, id: u64) -> Value {
        loop {
            let m = self.next().await.expect("connection open");
            if m["type"] == "response" && m["id"] == json!(id) {
                return m;
            }
        }
    }

    /// Skips messages until one satisfies `f`.
    async fn until(&mut self, what: &str, mut f: impl FnMut(&Value) -> bool) -> Value {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(15);
        loop {
            assert!(
                tokio::time::Instant::now() < deadline,
                "no message for: {what}"
            );
            let m = self.next().await.expect("connection open");
            if f(&m) {
                return m;
            }
        }
    }

    async fn state(&mut self, state: &str) -> Value {
        self.until(state, |m| m["type"] == "telemetry" && m["state"] == state)
            .await
    }
}

async fn get(url: String) -> (u16, String) {
    tokio::task::spawn_blocking(move || {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .build()
            .into();
        let mut r = agent.get(&url).call().unwrap();
        (r.status().as_u16(), r.body_mut().read_to_string().unwrap())
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hello_with_the_token_gets_the_assembly_and_health_reports() {
    let (modbus, _field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut c, w) = Client::hello(m.listen, "operator", None).await;
    assert_eq!(w["protocol"], 1);
    assert_eq!(w["role"], "operator");
    assert_eq!(w["assembly"]["name"], "paper-6dof");
    assert_eq!(w["assembly"]["dof"], 6);
    assert_eq!(w["assembly"]["joints"].as_array().unwrap().len(), 6);
    assert!(!w["session"].as_str().unwrap().is_empty());

    let r = c.request(1, "get_assembly", json!({})).await;
    assert_eq!(r["ok"], true);
    assert_eq!(r["result"], w["assembly"]);
    let r = c
        .request(
            2,
            "fk",
            json!({"joints":[0.0, -FRAC_PI_2, FRAC_PI_2, 0, 0, 0]}),
        )
        .await;
    assert!(
        (r["result"]["position"][2].as_f64().unwrap() - 0.95).abs() < 1e-3,
        "{r}"
    );
    let r = c.request(3, "run_program", json!({"waypoints":[]})).await;
    assert_eq!(r["error"]["code"], "bad_request");
    assert!(r["error"]["message"]
        .as_str()
        .unwrap()
        .contains("no waypoints"));

    // The link comes up by itself and lands in disabled.
    c.state("disabled").await;
    let (code, body) = get(format!("http://{}/healthz", m.http)).await;
    assert_eq!(code, 200);
    let h: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(h["status"], "ok");
    assert!(h["detail"].as_str().unwrap().contains("link up"), "{h}");
    let (code, body) = get(format!("http://{}/metrics", m.http)).await;
    assert_eq!(code, 200);
    assert!(body.contains("modarm_master_cycles_total "));
    assert!(body.contains("modarm_master_deadline_misses_total "));
    assert!(
        body.contains("modarm_master_requests_ok_total 2\n"),
        "{body}"
    );
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_hello_gets_an_error_and_the_connection_closes() {
    let (modbus, _field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let cases = [
        (
            json!({"type":"hello","protocol":1,"client":"t","token":"wrong","role":"operator"}),
            "unauthorized",
        ),
        (
            json!({"type":"hello","protocol":2,"client":"t","token":TOKEN}),
            "unsupported_protocol",
        ),
        (
            json!({"type":"request","id":1,"op":"enable","args":{}}),
            "unauthorized",
        ),
    ];
    for (hello, code) in cases {
        let mut c = Client::connect(m.listen).await;
        c.send(&hello).await;
        let e = c.next().await.expect("an error line");
        assert_eq!(e["type"], "error", "{e}");
        assert_eq!(e["code"], code, "{e}");
        assert!(!e["message"].as_str().unwrap().is_empty());
        assert_eq!(c.next().await, None, "connection closed after {code}");
    }
    let mut c = Client::connect(m.listen).await;
    c.send_raw(b"not json\n").await;
    assert_eq!(c.next().await.unwrap()["code"], "bad_request");
    assert_eq!(c.next().await, None);
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_lines_get_bad_request_and_the_connection_stays() {
    let (modbus, _field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.send(&json!({"type":"request","id":1,"op":"subscribe","args":{"rate_hz":0}}))
        .await;
    assert_eq!(c.response(1).await["ok"], true);
    c.send_raw(b"{this is not json\n").await;
    let r = c.until("bad_request", |m| m["type"] == "response").await;
    assert_eq!(r["ok"], false);
    assert_eq!(r["error"]["code"], "bad_request");
    assert_eq!(r["id"], Value::Null);
    // A malformed request still gets its id back.
    c.send_raw(b"{\"type\":\"request\",\"id\":9}\n").await;
    let r = c.response(9).await;
    assert_eq!(r["error"]["code"], "bad_request");
    // Bad arguments.
    let r = c.request(10, "move_j", json!({"target":"up"})).await;
    assert_eq!(r["error"]["code"], "bad_request");
    // A line over the limit is refused and its rest discarded.
    let mut long = vec![b'x'; proto::hmi::MAX_LINE_BYTES + 10];
    long.push(b'\n');
    c.send_raw(&long).await;
    let r = c.until("too long", |m| m["type"] == "response").await;
    assert_eq!(r["error"]["code"], "bad_request");
    assert!(r["error"]["message"].as_str().unwrap().contains("longer"));
    // The connection still works.
    let r = c.request(11, "get_assembly", json!({})).await;
    assert_eq!(r["ok"], true);
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn enable_then_move_j_reaches_the_target_in_telemetry() {
    let start = [100_000, -200_000, 300_000, 0, 50_000, 0, 0, 0];
    let (modbus, field) = start_fake(start).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    let r = c
        .request(1, "move_j", json!({"target":[0,0,0,0,0,0]}))
        .await;
    assert_eq!(r["error"]["code"], "not_enabled", "{r}");

    let r = c.request(2, "enable", json!({})).await;
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["state"], "enabled");
    // Nothing jumped: the drives are where they were.
    assert_eq!(field.lock().unwrap().pos, start);

    let r = c
        .request(3, "move_j", json!({"target":[0,-1.2,1.0,0,0,10.0]}))
        .await;
    assert_eq!(r["error"]["code"], "limit", "{r}");
    assert!(r["error"]["message"].as_str().unwrap().contains("°"));
    let r = c.request(4, "move_j", json!({"target":[0,0,0]})).await;
    assert_eq!(r["error"]["code"], "bad_request", "{r}");

    let target = [0.3, -0.4, 0.5, 0.2, -0.3, 0.1];
    let r = c
        .request(5, "move_j", json!({"target": target, "speed": 0.8}))
        .await;
    assert_eq!(r["ok"], true, "{r}");
    let d = r["result"]["duration_s"].as_f64().unwrap();
    assert!(d > 0.1 && d < 5.0, "{d}");
    c.until("moving", |m| {
        m["type"] == "telemetry" && m["state"] == "moving"
    })
    .await;
    let r = c
        .request(
            6,
            "move_j",
            json!({"target": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}),
        )
        .await;
    assert_eq!(r["error"]["code"], "busy", "{r}");

    let t = c
        .until("target reached", |m| {
            m["type"] == "telemetry"
                && m["state"] == "enabled"
                && (0..6).all(|j| (m["joints"][j]["q"].as_f64().unwrap() - target[j]).abs() < 1e-4)
        })
        .await;
    assert_eq!(t["joints"][0]["drive"], "operation_enabled");
    assert_eq!(t["bus"]["joints_found"], 6);
    assert!(t["tcp"]["position"][0].is_number());
    let fk = c.request(7, "fk", json!({"joints": target})).await;
    for k in 0..3 {
        let a = t["tcp"]["position"][k].as_f64().unwrap();
        let b = fk["result"]["position"][k].as_f64().unwrap();
        assert!((a - b).abs() < 1e-3, "tcp {a} vs fk {b}");
    }
    let r = c.request(8, "disable", json!({})).await;
    assert_eq!(r["ok"], true);
    c.state("disabled").await;
    let last = *field.lock().unwrap().commands.last().unwrap();
    assert_eq!(last & CommandWord::ENABLE, 0, "disabled: {last:#x}");
    m.stop().await;
    // The last word master-pc wrote at shutdown disables the drives.
    assert_eq!(*field.lock().unwrap().commands.last().unwrap(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_operator_observes_and_may_not_move() {
    let (modbus, _field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut op, w1) = Client::hello(m.listen, "operator", None).await;
    assert_eq!(w1["role"], "operator");
    let (mut obs, w2) = Client::hello(m.listen, "operator", None).await;
    assert_eq!(w2["role"], "observer");
    let ev = obs.until("role event", |m| m["type"] == "event").await;
    assert_eq!(ev["kind"], "role");
    op.state("disabled").await;
    let r = op.request(1, "enable", json!({})).await;
    assert_eq!(r["ok"], true, "{r}");
    let r = obs
        .request(1, "move_j", json!({"target":[0.1,0,0,0,0,0]}))
        .await;
    assert_eq!(r["error"]["code"], "unauthorized", "{r}");
    let r = obs.request(2, "disable", json!({})).await;
    assert_eq!(r["error"]["code"], "unauthorized", "{r}");
    let r = obs.request(3, "get_assembly", json!({})).await;
    assert_eq!(r["ok"], true);
    // When the operator leaves, the seat is free again.
    drop(op);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (_op2, w3) = Client::hello(m.listen, "operator", None).await;
    assert_eq!(w3["role"], "operator");
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repeated_request_id_is_answered_but_not_executed_again() {
    let (modbus, field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", Some("hmi-1")).await;
    c.state("disabled").await;
    assert_eq!(c.request(1, "enable", json!({})).await["ok"], true);
    let first = c
        .request(2, "move_j", json!({"target":[0.05,0,0,0,0,0],"speed":1.0}))
        .await;
    assert_eq!(first["ok"], true, "{first}");
    // Repeated while the motion runs: executed again it would be `busy`.
    let again = c
        .request(2, "move_j", json!({"target":[0.05,0,0,0,0,0],"speed":1.0}))
        .await;
    assert_eq!(again, first);
    c.until("arrived", |m| {
        m["type"] == "telemetry"
            && m["state"] == "enabled"
            && (m["joints"][0]["q"].as_f64().unwrap() - 0.05).abs() < 1e-4
    })
    .await;
    // Move elsewhere, then repeat id 2 across a reconnect with the same client_id:
    // the arm must not go back to 0.05.
    assert_eq!(
        c.request(3, "move_j", json!({"target":[-0.05,0,0,0,0,0],"speed":1.0}))
            .await["ok"],
        true
    );
    c.until("arrived again", |m| {
        m["type"] == "telemetry"
            && m["state"] == "enabled"
            && (m["joints"][0]["q"].as_f64().unwrap() + 0.05).abs() < 1e-4
    })
    .await;
    drop(c);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let (mut c, _) = Client::hello(m.listen, "operator", Some("hmi-1")).await;
    let replay = c
        .request(2, "move_j", json!({"target":[0.05,0,0,0,0,0],"speed":1.0}))
        .await;
    assert_eq!(replay, first);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let p = field.lock().unwrap().pos[0];
    assert_eq!(p, -50_000, "the replayed move_j must not move the arm");
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_quick_stops_and_needs_release_then_reset() {
    let (modbus, field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut op, _) = Client::hello(m.listen, "operator", None).await;
    let (mut obs, _) = Client::hello(m.listen, "observer", None).await;
    op.state("disabled").await;
    assert_eq!(op.request(1, "enable", json!({})).await["ok"], true);
    assert_eq!(
        op.request(2, "move_j", json!({"target":[0.5,0.5,0,0,0,0]}))
            .await["ok"],
        true
    );
    // An observer may stop the arm.
    let r = obs.request(1, "estop", json!({})).await;
    assert_eq!(r["ok"], true, "{r}");
    let ev = op
        .until("estop event", |m| {
            m["type"] == "event" && m["kind"] == "emergency_stop"
        })
        .await;
    assert_eq!(ev["state"], "emergency_stop");
    assert!(ev["message"].as_str().unwrap().contains("estop"), "{ev}");
    let t = op.state("emergency_stop").await;
    assert!(t["faults"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f.as_str().unwrap().contains("latched")));
    {
        let f = field.lock().unwrap();
        let last = *f.commands.last().unwrap();
        assert!(
            last & CommandWord::QUICK_STOP != 0,
            "quick stop written: {last:#x}"
        );
        assert!(last & CommandWord::ENABLE == 0);
    }
    let r = op.request(3, "enable", json!({})).await;
    assert_eq!(r["error"]["code"], "fault", "{r}");
    let r = op.request(4, "reset", json!({})).await;
    assert_eq!(r["error"]["code"], "fault", "{r}");
    assert!(r["error"]["message"]
        .as_str()
        .unwrap()
        .contains("estop_release"));
    assert_eq!(op.request(5, "estop_release", json!({})).await["ok"], true);
    assert_eq!(op.request(6, "reset", json!({})).await["ok"], true);
    op.state("disabled").await;
    let r = op
        .request(
            7,
            "move_j",
            json!({"target": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}),
        )
        .await;
    assert_eq!(r["error"]["code"], "not_enabled", "{r}");
    let pulsed = field
        .lock()
        .unwrap()
        .commands
        .iter()
        .any(|w| w & CommandWord::FAULT_RESET != 0);
    assert!(pulsed, "a fault-reset pulse was written");
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_transactions_fault_the_arm_and_stop_it() {
    let (modbus, field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    assert_eq!(c.request(1, "enable", json!({})).await["ok"], true);
    field.lock().unwrap().refuse = true;
    let ev = c
        .until("fault event", |m| {
            m["type"] == "event" && m["kind"] == "fault"
        })
        .await;
    assert!(
        ev["message"].as_str().unwrap().contains("exception 03"),
        "{ev}"
    );
    field.lock().unwrap().refuse = false;
    let t = c.state("fault").await;
    assert!(!t["faults"].as_array().unwrap().is_empty());
    let r = c
        .request(2, "move_j", json!({"target":[0.1,0,0,0,0,0]}))
        .await;
    assert_eq!(r["error"]["code"], "fault");
    assert_eq!(c.request(3, "reset", json!({})).await["ok"], true);
    c.state("disabled").await;
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_in_use_is_a_clear_error() {
    let (modbus, _field) = start_fake([0; MAX_JOINTS]).await;
    let taken = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut cfg = Config::for_test(modbus, TOKEN);
    cfg.listen = taken.local_addr().unwrap().to_string();
    let e = MasterPc::bind(cfg).await.unwrap_err().to_string();
    assert!(e.contains("master-pc cannot listen on"), "{e}");
    assert!(
        e.contains("--listen") && e.contains("MODARM_MASTER_LISTEN"),
        "{e}"
    );
    let mut cfg = Config::for_test(modbus, TOKEN);
    cfg.token.clear();
    let e = MasterPc::bind(cfg).await.unwrap_err().to_string();
    assert!(e.contains("MODARM_MASTER_TOKEN"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_link_stops_motion_and_reconnects_disabled() {
    let (modbus, field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    assert_eq!(c.request(1, "enable", json!({})).await["ok"], true);
    assert_eq!(
        c.request(2, "move_j", json!({"target":[1.0,0,0,0,0,0],"speed":0.2}))
            .await["ok"],
        true
    );
    c.state("moving").await;
    field.lock().unwrap().silent = true;
    let ev = c
        .until("link lost", |m| {
            m["type"] == "event" && m["state"] == "disconnected"
        })
        .await;
    assert!(ev["message"].as_str().unwrap().contains("lost"), "{ev}");
    let t = c.state("disconnected").await;
    assert!(t["bus"].is_null());
    let r = c.request(3, "enable", json!({})).await;
    assert_eq!(r["error"]["code"], "unavailable", "{r}");
    let stalled_at = field.lock().unwrap().pos[0];
    field.lock().unwrap().silent = false;
    c.state("disabled").await;
    // Back, but never moving by itself.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (pos, last) = {
        let f = field.lock().unwrap();
        (f.pos[0], *f.commands.last().unwrap())
    };
    assert_eq!(pos, stalled_at);
    assert_eq!(last & CommandWord::ENABLE, 0);
    let (code, body) = get(format!("http://{}/metrics", m.http)).await;
    assert_eq!(code, 200);
    assert!(
        !body.contains("modarm_master_modbus_timeouts_total 0\n"),
        "{body}"
    );
    m.stop().await;
}

/// A regular configuration of the paper's arm, away from every singularity.
const REGULAR: [f64; DOF] = [0.3, 0.8, 0.9, 0.2, -0.9, 0.4];

fn regular_urad() -> [i32; MAX_JOINTS] {
    let mut p = [0; MAX_JOINTS];
    for j in 0..DOF {
        p[j] = proto::modbus::to_micro(REGULAR[j]);
    }
    p
}

fn vec3(v: &Value) -> [f64; 3] {
    [0, 1, 2].map(|k| v[k].as_f64().unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ik_move_l_and_move_p_follow_the_pose_and_refuse_before_moving() {
    let (modbus, field) = start_fake(regular_urad()).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    let pose = c.request(1, "fk", json!({ "joints": REGULAR })).await["result"].clone();

    // Every solution, the one nearest the measured joints first.
    let r = c.request(2, "ik", json!({ "target": pose })).await;
    assert_eq!(r["ok"], true, "{r}");
    let sols = r["result"]["solutions"].as_array().unwrap();
    assert!(sols.len() > 1, "{r}");
    for (j, want) in REGULAR.iter().enumerate() {
        assert!(
            (sols[0]["joints"][j].as_f64().unwrap() - want).abs() < 1e-6,
            "{r}"
        );
    }
    assert_eq!(sols[0]["within_limits"], true);
    let r = c
        .request(
            3,
            "ik",
            json!({"target":{"position":[3.0,0,0],"rpy":[0,0,0]}}),
        )
        .await;
    assert_eq!(r["error"]["code"], "unreachable", "{r}");
    let r = c
        .request(4, "ik", json!({"target": pose, "seed":[0, 0]}))
        .await;
    assert_eq!(r["error"]["code"], "bad_request", "{r}");

    let r = c.request(5, "enable", json!({})).await;
    assert_eq!(r["ok"], true, "{r}");

    // A line out of reach is refused before anything moves, saying where.
    let before = field.lock().unwrap().pos;
    let far = json!({"position":[1.5, 0.5, 0.2], "rpy": pose["rpy"]});
    let r = c.request(6, "move_l", json!({ "target": far })).await;
    // Towards the edge of the workspace the elbow stretches: the joint
    // speeds, the singularity or the reach refuse it, whichever comes first.
    let code = r["error"]["code"].as_str().unwrap();
    assert!(
        ["unreachable", "limit", "singularity"].contains(&code),
        "{r}"
    );
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("mm from the start"),
        "{r}"
    );
    let r = c.request(7, "move_p", json!({ "target": far })).await;
    assert_eq!(r["error"]["code"], "unreachable", "{r}");
    assert_eq!(field.lock().unwrap().pos, before);

    // A 60 mm line: the flange stays on it, sampled from telemetry.
    let p0 = vec3(&pose["position"]);
    let p1 = [p0[0] - 0.05, p0[1] + 0.03, p0[2] - 0.01];
    let r = c
        .request(
            8,
            "move_l",
            json!({"target":{"position": p1, "rpy": pose["rpy"]}, "speed": 0.05}),
        )
        .await;
    assert_eq!(r["ok"], true, "{r}");
    let len = r["result"]["length_m"].as_f64().unwrap();
    assert!((len - 0.0592).abs() < 1e-3, "{r}");
    let dir = [p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]].map(|v| v / len);
    let mut worst: f64 = 0.0;
    let mut samples = 0;
    let mut moved = false;
    loop {
        let t = c.until("telemetry", |m| m["type"] == "telemetry").await;
        let p = vec3(&t["tcp"]["position"]);
        let d = [p[0] - p0[0], p[1] - p0[1], p[2] - p0[2]];
        let along = d[0] * dir[0] + d[1] * dir[1] + d[2] * dir[2];
        let off = [0, 1, 2].map(|k| d[k] - along * dir[k]);
        worst = worst.max((off[0] * off[0] + off[1] * off[1] + off[2] * off[2]).sqrt());
        samples += 1;
        moved |= t["state"] == "moving";
        let there = (0..3).all(|k| (p[k] - p1[k]).abs() < 1e-5);
        if moved && t["state"] == "enabled" && there {
            break;
        }
        assert!(samples < 500, "the line did not finish: {t}");
    }
    assert!(samples > 20, "{samples}");
    assert!(worst < 0.5e-3, "deviation from the line {worst} m");

    // move_p back to the first pose, through IK and a joint move.
    let r = c
        .request(9, "move_p", json!({ "target": pose, "speed": 0.5 }))
        .await;
    assert_eq!(r["ok"], true, "{r}");
    c.until("back at the pose", |m| {
        m["type"] == "telemetry"
            && m["state"] == "enabled"
            && (0..DOF).all(|j| (m["joints"][j]["q"].as_f64().unwrap() - REGULAR[j]).abs() < 1e-5)
    })
    .await;
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_line_through_a_singularity_is_refused() {
    // Straight up (all zeros) the wrist axes line up.
    let (modbus, _field) = start_fake([0; MAX_JOINTS]).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    assert_eq!(c.request(1, "enable", json!({})).await["ok"], true);
    let r = c
        .request(
            2,
            "move_l",
            json!({"target":{"position":[0.05,0,0.9],"rpy":[0,0,0]}}),
        )
        .await;
    assert_eq!(r["error"]["code"], "singularity", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("0.0 mm from the start"),
        "{r}"
    );
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_jog_runs_while_renewed_and_stops_by_itself_when_not() {
    let (modbus, field) = start_fake(regular_urad()).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    assert_eq!(c.request(1, "enable", json!({})).await["ok"], true);
    let r = c
        .request(
            2,
            "jog",
            json!({"frame":"joint","axis":0,"speed":0.5,"ttl_ms":0}),
        )
        .await;
    assert_eq!(r["error"]["code"], "bad_request", "{r}");

    let jog = json!({"frame":"base","axis":2,"speed":0.5,"ttl_ms":200});
    let start = field.lock().unwrap().pos;
    for id in 3..13 {
        let r = c.request(id, "jog", jog.clone()).await;
        assert_eq!(r["ok"], true, "{r}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Still moving after a second: every renewal came within the ttl.
    let r = c.request(13, "jog", jog.clone()).await;
    assert_eq!(r["result"]["state"], "moving", "{r}");
    // No renewal: it decelerates and ends by itself, saying why.
    let ev = c
        .until("the jog's end", |m| {
            m["type"] == "event" && m["message"].as_str().unwrap_or("").contains("ttl")
        })
        .await;
    assert_eq!(ev["state"], "enabled", "{ev}");
    assert_ne!(field.lock().unwrap().pos, start);
    m.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_collision_is_a_protective_stop_that_needs_reset() {
    let (modbus, field) = start_fake(regular_urad()).await;
    let m = Master::start(modbus).await;
    let (mut c, _) = Client::hello(m.listen, "operator", None).await;
    c.state("disabled").await;
    assert_eq!(c.request(1, "enable", json!({})).await["ok"], true);
    // The model explains the measured torques: the estimate is near zero.
    let t = c.state("enabled").await;
    for j in 0..DOF {
        assert!(
            t["joints"][j]["tau_ext"].as_f64().unwrap().abs() < 0.5,
            "{t}"
        );
    }
    let r = c
        .request(
            2,
            "move_j",
            json!({"target":[0.5,0.8,0.9,0.2,-0.9,0.4],"speed":0.2}),
        )
        .await;
    assert_eq!(r["ok"], true, "{r}");
    c.state("moving").await;
    let n_before = field.lock().unwrap().commands.len();
    field.lock().unwrap().external[1] = 40.0;
    let ev = c
        .until("protective stop", |m| {
            m["type"] == "event" && m["kind"] == "protective_stop"
        })
        .await;
    let msg = ev["message"].as_str().unwrap();
    assert!(msg.contains("joint 2") && msg.contains("N·m"), "{ev}");
    // The event leaves after the cycle's update; its setpoints go out with
    // the next transaction.
    tokio::time::sleep(Duration::from_millis(50)).await;
    {
        let f = field.lock().unwrap();
        let after = &f.commands[n_before..];
        let first_qs = after
            .iter()
            .position(|w| w & CommandWord::QUICK_STOP != 0)
            .expect("a quick stop was written");
        // The fake answers each transaction with the torques of the one
        // before: the push is seen in the transaction after it is set, the
        // estimate of a 40 N·m step crosses 15 N·m after 0.47 time
        // constants (6 cycles), the second update over it stops, and the
        // quick stop is in the next transaction written; a block repeated
        // by a stalled cycle holds the crossing back for up to 4 more (the
        // observer's settling after a disturbed sample), and on a loaded
        // two-core machine the cycle task can run a late cycle's
        // transactions back to back. tests/e2e_master.rs measures the
        // latency on the real chain.
        assert!(first_qs <= 20, "quick stop after {first_qs} transactions");
    }
    let t = c.state("protective_stop").await;
    assert!(t["joints"][1]["tau_ext"].as_f64().unwrap() > 15.0, "{t}");
    let r = c
        .request(3, "move_j", json!({"target":[0.3,0.8,0.9,0.2,-0.9,0.4]}))
        .await;
    assert_eq!(r["error"]["code"], "fault", "{r}");
    field.lock().unwrap().external[1] = 0.0;
    assert_eq!(c.request(4, "reset", json!({})).await["ok"], true);
    c.state("disabled").await;
    m.stop().await;
}
