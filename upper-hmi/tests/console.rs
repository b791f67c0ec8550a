//! The console end to end: browsers over WebSocket, upper-hmi, and a small NDJSON master-pc of the test's own.

mod common;

use std::time::Duration;

use common::*;
use futures::SinkExt;
use proto::hmi::Role;
use serde_json::{json, Value};
use tokio::net::TcpListener;
use tokio_tungstenite::tungstenite::Message;
use upper_hmi::{Config, Server};

#[tokio::test]
async fn a_browser_gets_the_welcome_then_telemetry() {
    let (_master, console) = master_and_console().await;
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
    let (mut master, console) = master_and_console().await;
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
    let (mut master, console) = master_and_console().await;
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
    let (mut master, console) = master_and_console().await;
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
    let (mut master, console) = master_and_console().await;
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
    let (_master, console) = master_and_console().await;
    let mut b = console.browser().await;
    b.wait_link_up().await;

    // Without a session the page sends the browser to the login page.
    let a = console.http("GET", "/", None, None).await;
    assert_eq!(a.status, 303, "{a:?}");
    let (status, login) = console.get("/login").await;
    assert_eq!(status, 200);
    for id in ["login-user", "login-password", "btn-login", "login-error"] {
        assert!(
            login.contains(&format!("id=\"{id}\"")),
            "the login page lacks #{id}"
        );
    }
    // With one, the browser app is served (its content is the web app's own).
    let cookie = console.login(ADMIN.0, ADMIN.1).await;
    let a = console.get_as("/", &cookie).await;
    assert_eq!(a.status, 200, "{a:?}");
    assert!(a.content_type.unwrap_or_default().starts_with("text/html"));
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
    let (_master, console) = master_and_console().await;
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
    let (mut master, console) = master_and_console().await;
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

#[tokio::test]
async fn browsers_get_telemetry_at_the_configured_rate_not_the_masters() {
    let master = FakeMaster::start().await;
    let mut config = Config::for_test(master.addr.to_string(), TOKEN);
    // The fake master streams at 50 Hz; at 2 Hz most samples must be skipped.
    config.telemetry_hz = 2.0;
    let console = Console::start_with(config).await;
    let mut b = console.browser().await;
    b.wait_link_up().await;
    let first = b.next_of("telemetry").await["seq"].as_u64().unwrap();
    let second = b.next_of("telemetry").await["seq"].as_u64().unwrap();
    let third = b.next_of("telemetry").await["seq"].as_u64().unwrap();
    assert!(
        second >= first + 2 && third >= second + 2,
        "seqs {first} {second} {third}"
    );
    // /api/state always has the newest sample, not the last one sent to browsers.
    let (_, body) = console.get("/api/state").await;
    let state: Value = serde_json::from_str(&body).unwrap();
    assert!(state["seq"].as_u64().unwrap() >= third);
    let (_, metrics) = console.get("/metrics").await;
    let decimated: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("modarm_hmi_telemetry_decimated_total "))
        .expect("the decimation counter")
        .parse()
        .unwrap();
    assert!(decimated >= 2, "{metrics}");

    let mut config = Config::for_test(master.addr.to_string(), TOKEN);
    config.telemetry_hz = 0.0;
    let e = Server::bind(config).await.unwrap_err();
    assert!(e.to_string().contains("--telemetry-hz"), "{e}");
    console.stop().await;
}
