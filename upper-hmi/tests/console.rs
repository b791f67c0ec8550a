//! The console end to end: browsers over WebSocket, upper-hmi, and a small NDJSON master-pc of the test's own.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use proto::hmi::{
    self, AssemblyInfo, ClientMessage, ErrorBody, ErrorCode, JointInfo, JointTelemetry,
    OperatorState, Request, Response, Role, ServerMessage, TcpPose, Telemetry, Welcome,
};
use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, oneshot, Notify};
use tokio::task::JoinHandle;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};
use upper_hmi::{Config, Server};

const TOKEN: &str = "test-token";
const WAIT: Duration = Duration::from_secs(5);
/// The fake master holds requests with this op unanswered, so a test can drop the link under them.
const HELD_OP: &str = "home";

/// What the fake master saw.
#[derive(Debug)]
enum Seen {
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
struct FakeMaster {
    addr: SocketAddr,
    seen: mpsc::UnboundedReceiver<Seen>,
    /// Makes the current connection close, as a crashed or restarted master would.
    drop_link: Arc<Notify>,
}

impl FakeMaster {
    async fn start() -> FakeMaster {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, seen) = mpsc::unbounded_channel();
        let drop_link = Arc::new(Notify::new());
        let drop2 = drop_link.clone();
        tokio::spawn(async move {
            let mut conn = 0;
            while let Ok((stream, _)) = listener.accept().await {
                conn += 1;
                tokio::spawn(fake_connection(conn, stream, tx.clone(), drop2.clone()));
            }
        });
        FakeMaster {
            addr,
            seen,
            drop_link,
        }
    }

    async fn next_seen(&mut self) -> Seen {
        tokio::time::timeout(WAIT, self.seen.recv())
            .await
            .expect("the fake master saw nothing in time")
            .expect("the fake master stopped")
    }

    async fn next_request(&mut self) -> (usize, Request) {
        loop {
            if let Seen::Request { conn, request } = self.next_seen().await {
                return (conn, request);
            }
        }
    }
}

fn assembly() -> AssemblyInfo {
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

fn telemetry(seq: u64) -> Telemetry {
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
    }
}

async fn fake_connection(
    conn: usize,
    stream: TcpStream,
    seen: mpsc::UnboundedSender<Seen>,
    drop_link: Arc<Notify>,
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
        assembly: assembly(),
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
    loop {
        let out = tokio::select! {
            _ = tick.tick() => {
                seq += 1;
                ServerMessage::Telemetry(telemetry(seq))
            }
            line = lines.next_line() => {
                let Ok(Some(line)) = line else { return };
                match hmi::parse_client_line(&line) {
                    Ok(ClientMessage::Request(request)) => {
                        let op = request.op.clone();
                        let id = request.id;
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

/// A running console.
struct Console {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), upper_hmi::Error>>,
}

impl Console {
    async fn start(master: SocketAddr, token: &str) -> Console {
        let server = Server::bind(Config::for_test(master.to_string(), token))
            .await
            .unwrap();
        let addr = server.local_addr();
        let (stop, stopped) = oneshot::channel();
        let task = tokio::spawn(server.serve(async {
            let _ = stopped.await;
        }));
        Console {
            addr,
            stop: Some(stop),
            task,
        }
    }

    async fn browser(&self) -> Browser {
        let (ws, _) = tokio_tungstenite::connect_async(format!("ws://{}/ws", self.addr))
            .await
            .unwrap();
        Browser { ws }
    }

    async fn get(&self, path: &str) -> (u16, String) {
        let url = format!("http://{}{path}", self.addr);
        tokio::task::spawn_blocking(move || {
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build()
                .into();
            let mut resp = agent.get(&url).call().unwrap();
            let status = resp.status().as_u16();
            (status, resp.body_mut().read_to_string().unwrap())
        })
        .await
        .unwrap()
    }

    async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(WAIT, self.task)
            .await
            .expect("the console did not stop in time")
            .unwrap()
            .unwrap();
    }
}

/// One browser's WebSocket.
struct Browser {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl Browser {
    /// The next JSON message, or None when the socket closed.
    async fn next(&mut self) -> Option<Value> {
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

    async fn next_of(&mut self, kind: &str) -> Value {
        loop {
            let m = self.next().await.expect("the console closed the socket");
            if m["type"] == kind {
                return m;
            }
        }
    }

    /// Reads until the link is up, from the welcome or a later `link` message.
    async fn wait_link_up(&mut self) {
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

    async fn send(&mut self, text: impl Into<String>) {
        self.ws.send(Message::text(text.into())).await.unwrap();
    }

    async fn request(&mut self, id: u64, op: &str, args: Value) {
        self.send(json!({"type":"request","id":id,"op":op,"args":args}).to_string())
            .await;
    }

    /// Every response that arrives within `window`.
    async fn responses_within(&mut self, window: Duration) -> Vec<Value> {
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

#[tokio::test]
async fn a_browser_gets_the_welcome_then_telemetry() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut b = console.browser().await;
    let welcome = b.next().await.unwrap();
    assert_eq!(welcome["type"], "welcome", "{welcome}");
    assert!(welcome["server"].as_str().unwrap().starts_with("upper-hmi"));
    b.wait_link_up().await;
    let t = b.next_of("telemetry").await;
    assert_eq!(t["joints"].as_array().unwrap().len(), 2);
    assert_eq!(t["state"], "disabled");
    assert_eq!(t["tcp"]["position"], json!([0.3, 0.0, 0.5]));

    // The latest telemetry is also there for scripts.
    let (status, body) = console.get("/api/state").await;
    assert_eq!(status, 200);
    let state: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(state["type"], "telemetry");
    assert!(state["seq"].as_u64().unwrap() >= 1);

    // A browser that connects later learns the assembly in its welcome.
    let mut late = console.browser().await;
    let w = late.next().await.unwrap();
    assert_eq!(w["type"], "welcome");
    assert_eq!(w["assembly"]["name"], "test-2dof");
    assert_eq!(w["link"]["connected"], true);
    console.stop().await;
}

#[tokio::test]
async fn a_request_is_relayed_with_a_new_id_and_answered_once_with_the_browsers_id() {
    let mut master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut b = console.browser().await;
    b.wait_link_up().await;
    b.request(424_242, "enable", json!({})).await;
    let (_, upstream) = master.next_request().await;
    assert_eq!(upstream.op, "enable");
    assert_ne!(upstream.id, 424_242, "the id must be rewritten upstream");
    let r = b.next_of("response").await;
    assert_eq!(r["id"], 424_242);
    assert_eq!(r["ok"], true);
    assert_eq!(r["result"]["op"], "enable");
    assert!(
        b.responses_within(Duration::from_millis(300))
            .await
            .is_empty(),
        "exactly one response per request"
    );
    console.stop().await;
}

#[tokio::test]
async fn two_browsers_using_the_same_id_each_get_their_own_response() {
    let mut master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut a = console.browser().await;
    let mut b = console.browser().await;
    a.wait_link_up().await;
    b.wait_link_up().await;
    a.request(7, "enable", json!({})).await;
    b.request(7, "disable", json!({})).await;
    let (_, first) = master.next_request().await;
    let (_, second) = master.next_request().await;
    assert_ne!(first.id, second.id);

    let ra = a.next_of("response").await;
    let rb = b.next_of("response").await;
    assert_eq!(
        (ra["id"].clone(), ra["result"]["op"].clone()),
        (json!(7), json!("enable"))
    );
    assert_eq!(
        (rb["id"].clone(), rb["result"]["op"].clone()),
        (json!(7), json!("disable"))
    );
    assert!(a
        .responses_within(Duration::from_millis(300))
        .await
        .is_empty());
    assert!(b
        .responses_within(Duration::from_millis(100))
        .await
        .is_empty());
    console.stop().await;
}

#[tokio::test]
async fn a_dropped_link_answers_requests_in_flight_and_reconnects_with_the_same_client_id() {
    let mut master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut b = console.browser().await;
    b.wait_link_up().await;
    let Seen::Hello {
        conn: 1,
        client_id: Some(first_id),
        ..
    } = master.next_seen().await
    else {
        panic!("the first thing the master sees is a hello with a client id")
    };

    b.request(9, HELD_OP, json!({})).await;
    let (_, held) = master.next_request().await;
    assert_eq!(held.op, HELD_OP);
    master.drop_link.notify_one();

    let mut got_response = None;
    let mut got_link_down = false;
    while got_response.is_none() || !got_link_down {
        let m = b.next().await.expect("the console closed the socket");
        match m["type"].as_str().unwrap() {
            "response" => {
                assert!(got_response.is_none(), "a second response: {m}");
                got_response = Some(m);
            }
            "link" if m["connected"] == false => got_link_down = true,
            _ => {}
        }
    }
    let r = got_response.unwrap();
    assert_eq!(r["id"], 9);
    assert_eq!(r["ok"], false);
    assert_eq!(r["error"]["code"], "unavailable");
    assert!(r["error"]["message"]
        .as_str()
        .unwrap()
        .contains("may or may not have run"));

    // The console reconnects by itself, as the same client.
    b.wait_link_up().await;
    let Seen::Hello {
        client_id: Some(second_id),
        role: Role::Operator,
        ..
    } = master.next_seen().await
    else {
        panic!("the master sees a second hello")
    };
    assert_eq!(first_id, second_id);

    // Nothing is replayed: the held request is not sent again.
    b.request(10, "stop", json!({})).await;
    let (conn, next) = master.next_request().await;
    // Connection 1 was the observer's seat before the browser came, 2 the
    // operator's that dropped, 3 the one after the reconnect.
    assert_eq!((conn, next.op.as_str()), (3, "stop"));
    assert_eq!(b.next_of("response").await["id"], 10);
    let (_, body) = console.get("/metrics").await;
    assert!(
        body.contains("modarm_hmi_link_reconnects_total 2"),
        "{body}"
    );
    console.stop().await;
}

#[tokio::test]
async fn malformed_browser_messages_get_bad_request_and_the_socket_stays() {
    let mut master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut b = console.browser().await;
    b.wait_link_up().await;

    b.send("{this is not json").await;
    let r = b.next_of("response").await;
    assert_eq!(r["ok"], false);
    assert_eq!(r["error"]["code"], "bad_request");
    assert_eq!(r["id"], Value::Null);

    b.send(r#"{"type":"request","id":5,"op":"move_j","args":{"target":"up"}}"#)
        .await;
    let r = b.next_of("response").await;
    assert_eq!(
        (r["id"].clone(), r["error"]["code"].clone()),
        (json!(5), json!("bad_request"))
    );

    b.ws.send(Message::binary(vec![1u8, 2, 3])).await.unwrap();
    assert_eq!(b.next_of("response").await["error"]["code"], "bad_request");

    // Nothing malformed reached the master, and the socket still works.
    b.request(6, "stop", json!({})).await;
    let (_, first_seen) = master.next_request().await;
    assert_eq!(first_seen.op, "stop");
    let r = b.next_of("response").await;
    assert_eq!((r["id"].clone(), r["ok"].clone()), (json!(6), json!(true)));
    console.stop().await;
}

#[tokio::test]
async fn requests_while_the_link_is_down_are_refused_as_not_sent() {
    // A port with nothing listening: bind, note it, close.
    let dead = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = dead.local_addr().unwrap();
    drop(dead);
    let console = Console::start(addr, TOKEN).await;
    let mut b = console.browser().await;
    let w = b.next().await.unwrap();
    assert_eq!(w["link"]["connected"], false);
    b.request(1, "enable", json!({})).await;
    let r = b.next_of("response").await;
    assert_eq!(r["id"], 1);
    assert_eq!(r["error"]["code"], "unavailable");
    assert!(r["error"]["message"].as_str().unwrap().contains("not sent"));
    let (status, body) = console.get("/healthz").await;
    assert_eq!(status, 200);
    let h: proto::health::Health = serde_json::from_str(&body).unwrap();
    assert!(h.is_ok());
    assert!(h.detail.contains("master link down"), "{}", h.detail);
    console.stop().await;
}

#[tokio::test]
async fn a_wrong_token_is_shown_as_the_link_detail() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, "not-the-token").await;
    let mut b = console.browser().await;
    let detail = loop {
        let m = b.next().await.unwrap();
        if m["type"] == "link" {
            assert_eq!(m["connected"], false);
            break m["detail"].as_str().unwrap().to_string();
        }
    };
    assert!(detail.contains("refused hello"), "{detail}");
    assert!(detail.contains("MODARM_MASTER_TOKEN"), "{detail}");
    console.stop().await;
}

#[tokio::test]
async fn the_page_health_and_metrics_are_served() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut b = console.browser().await;
    b.wait_link_up().await;

    let (status, html) = console.get("/").await;
    assert_eq!(status, 200);
    let mut ids: Vec<String> = [
        "state",
        "link",
        "tcp-x",
        "tcp-y",
        "tcp-z",
        "tcp-a",
        "tcp-b",
        "tcp-g",
        "btn-enable",
        "btn-disable",
        "btn-stop",
        "btn-estop",
        "movej-speed",
        "btn-movej",
        "log",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    ids.extend((0..6).map(|i| format!("joint-{i}")));
    ids.extend((0..6).map(|i| format!("movej-{i}")));
    for id in ids {
        assert!(
            html.contains(&format!("id=\"{id}\"")),
            "the page lacks #{id}"
        );
    }
    let (status, js) = console.get("/app.js").await;
    assert_eq!(status, 200);
    assert!(js.contains("\"Escape\""));
    assert_eq!(console.get("/style.css").await.0, 200);
    assert_eq!(console.get("/nope").await.0, 404);

    let (status, body) = console.get("/healthz").await;
    assert_eq!(status, 200);
    let h: proto::health::Health = serde_json::from_str(&body).unwrap();
    assert_eq!((h.service.as_str(), h.status.as_str()), ("upper-hmi", "ok"));
    assert!(h.detail.contains("master link up"), "{}", h.detail);

    let (status, metrics) = console.get("/metrics").await;
    assert_eq!(status, 200);
    assert!(metrics.contains("modarm_hmi_browsers 1\n"), "{metrics}");
    assert!(metrics.contains("modarm_hmi_link_up 1\n"), "{metrics}");
    assert!(metrics.contains("# TYPE modarm_hmi_messages_to_browsers_total counter"));
    console.stop().await;
}

#[tokio::test]
async fn shutdown_closes_browsers_and_returns() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let mut b = console.browser().await;
    b.wait_link_up().await;
    console.stop().await;
    // After shutdown the browser sees its socket close.
    while b.next().await.is_some() {}
}

#[tokio::test]
async fn a_busy_port_and_an_empty_token_are_clear_errors() {
    let taken = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut config = Config::for_test("127.0.0.1:7100", TOKEN);
    config.listen = taken.local_addr().unwrap();
    let e = Server::bind(config).await.unwrap_err().to_string();
    assert!(e.contains(&taken.local_addr().unwrap().to_string()), "{e}");
    assert!(
        e.contains("--listen") && e.contains("MODARM_HMI_LISTEN"),
        "{e}"
    );

    let e = Server::bind(Config::for_test("127.0.0.1:7100", "  "))
        .await
        .unwrap_err();
    assert!(matches!(e, upper_hmi::Error::EmptyToken), "{e}");
    assert!(e.to_string().contains("MODARM_MASTER_TOKEN"));

    let e = Server::bind(Config::for_test("master-pc", TOKEN))
        .await
        .unwrap_err();
    assert!(e.to_string().contains("MODARM_MASTER_ADDR"), "{e}");
}

#[tokio::test]
async fn the_console_holds_the_operator_role_only_while_a_browser_is_connected() {
    let mut master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let hello = |s: Seen| match s {
        Seen::Hello { role, .. } => role,
        other => panic!("expected a hello, got {other:?}"),
    };
    assert_eq!(
        hello(master.next_seen().await),
        Role::Observer,
        "nobody at the console"
    );
    let mut b = console.browser().await;
    assert_eq!(
        hello(master.next_seen().await),
        Role::Operator,
        "a browser connected"
    );
    b.wait_link_up().await;
    b.request(1, "enable", json!({})).await;
    let (conn, _) = master.next_request().await;
    assert_eq!(conn, 2, "the request goes on the operator's connection");
    assert_eq!(b.next_of("response").await["id"], 1);
    drop(b);
    assert_eq!(
        hello(master.next_seen().await),
        Role::Observer,
        "the browser left"
    );
    console.stop().await;
}
