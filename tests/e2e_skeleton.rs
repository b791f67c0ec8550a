//! End to end: the four real processes on loopback, a move commanded over the NDJSON link,
//! checked in telemetry, over Modbus with an independent client, and over the console's WebSocket.

mod support;

use std::time::Duration;

use serde_json::{json, Value};
use support::{joints, mbpoll_input, Link, System};

const TARGET: [f64; 6] = [0.3, -1.2, 1.0, 0.4, 0.5, -0.6];

#[test]
fn move_j_reaches_the_target_through_every_tier() {
    let sys = System::start(1);
    let (mut link, welcome) = Link::operator(&sys.addr("master"));
    assert_eq!(welcome["assembly"]["name"], "paper-6dof");
    assert_eq!(welcome["assembly"]["dof"], 6);
    assert_eq!(welcome["role"], "operator");

    // The drives are booted but not enabled.
    link.wait_telemetry(Duration::from_secs(20), |t| t["state"] == "disabled");

    let r = link.request(1, "enable", json!({}));
    assert_eq!(r["ok"], true, "enable: {r}");
    link.wait_telemetry(Duration::from_secs(10), |t| {
        t["state"] == "enabled"
            && t["joints"]
                .as_array()
                .unwrap()
                .iter()
                .all(|j| j["drive"] == "operation_enabled")
    });

    let r = link.request(2, "move_j", json!({"target": TARGET, "speed": 0.5}));
    assert_eq!(r["ok"], true, "move_j: {r}");
    let t = link.wait_telemetry(Duration::from_secs(30), |t| {
        t["state"] == "enabled"
            && joints(t)
                .iter()
                .zip(TARGET)
                .all(|(q, target)| (q - target).abs() < 1e-4)
    });
    let q = joints(&t);

    // The flange pose in telemetry is the forward kinematics of the measured joints.
    let pos = &t["tcp"]["position"];
    let fk = link.request(3, "fk", json!({"joints": q}));
    assert_eq!(fk["ok"], true, "fk: {fk}");
    for k in 0..3 {
        let a = pos[k].as_f64().unwrap();
        let b = fk["result"]["position"][k].as_f64().unwrap();
        assert!((a - b).abs() < 1e-6, "tcp {k}: telemetry {a} vs fk {b}");
    }

    // motion-ctrl's feedback registers, read by mbpoll, agree with the telemetry
    // sampled right after them. The servo holds the joint within a few encoder
    // counts (12 µrad each), so the two samples agree to the target tolerance.
    let regs = mbpoll_input(&sys.addr("modbus"), 0, 74).expect("mbpoll reads the feedback block");
    let q = joints(&link.wait_telemetry(Duration::from_secs(2), |_| true));
    assert_eq!(regs[4], 6, "joints found on the bus");
    assert!(
        regs[0] & 0b1001 == 0b1001,
        "status: all enabled and bus ok, got {:#06x}",
        regs[0]
    );
    for (j, qj) in q.iter().enumerate() {
        let hi = regs[10 + 8 * j];
        let lo = regs[11 + 8 * j];
        let urad = ((u32::from(hi) << 16) | u32::from(lo)) as i32;
        let modbus_q = f64::from(urad) * 1e-6;
        assert!(
            (modbus_q - qj).abs() < 1e-4,
            "joint {j}: modbus {modbus_q} rad vs telemetry {qj} rad"
        );
        assert_eq!(
            regs[16 + 8 * j] & 0x6F,
            0x27,
            "joint {j} drive statusword says operation enabled"
        );
    }

    // The console relays the same telemetry to a logged-in browser over its WebSocket.
    let cookie = support::console_login(&sys.addr("console"), "admin", support::ADMIN_PASSWORD);
    let mut ws = support::console_ws(&sys.addr("console"), &cookie);
    let mut seen = None;
    for _ in 0..200 {
        let msg = ws.read().expect("websocket message");
        if let Ok(text) = msg.to_text() {
            let v: Value = serde_json::from_str(text).expect("json over websocket");
            if v["type"] == "telemetry" {
                seen = Some(v);
                break;
            }
        }
    }
    let seen = seen.expect("telemetry over the websocket");
    for (a, b) in joints(&seen).iter().zip(&q) {
        assert!((a - b).abs() < 1e-4, "websocket joint {a} vs {b}");
    }
    drop(ws);

    let r = link.request(4, "disable", json!({}));
    assert_eq!(r["ok"], true, "disable: {r}");
    // Every service reports health and Prometheus metrics; the cyclic ones count
    // their cycles and deadline misses.
    for (base, metrics) in [
        (
            sys.addr("motion_http"),
            &[
                "modarm_motion_ctrl_cycles_total",
                "modarm_motion_ctrl_deadline_misses_total",
            ][..],
        ),
        (
            sys.addr("master_http"),
            &[
                "modarm_master_cycles_total",
                "modarm_master_deadline_misses_total",
            ][..],
        ),
        (
            sys.addr("drive_sim"),
            &[
                "modarm_drive_sim_plant_steps_total",
                "modarm_drive_sim_step_overruns_total",
            ][..],
        ),
        (
            sys.addr("console").trim_end_matches('/').to_string(),
            &["modarm_hmi_"][..],
        ),
    ] {
        let health = http_get(&format!("{base}/healthz"));
        let h: Value = serde_json::from_str(&health).expect("health is json");
        assert_eq!(h["status"], "ok", "{base}: {health}");
        let body = http_get(&format!("{base}/metrics"));
        for m in metrics {
            let line = body
                .lines()
                .find(|l| l.starts_with(m))
                .unwrap_or_else(|| panic!("{base}/metrics has no {m}"));
            if m.ends_with("cycles_total") || m.ends_with("steps_total") {
                let n: f64 = line.rsplit(' ').next().unwrap().parse().unwrap();
                assert!(n > 100.0, "{line}");
            }
        }
    }

    drop(link);
    sys.stop();
}

fn http_get(url: &str) -> String {
    ureq::get(url)
        .call()
        .unwrap_or_else(|e| panic!("GET {url}: {e}"))
        .body_mut()
        .read_to_string()
        .expect("a text body")
}

#[test]
fn a_port_in_use_is_refused_naming_the_port_and_the_service() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_modarm"))
        .args(["up", "--free-ports", "--master-port", &port.to_string()])
        .env("MODARM_MASTER_TOKEN", support::TOKEN)
        .output()
        .expect("modarm runs");
    assert!(!out.status.success(), "modarm up must refuse to start");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&port.to_string()), "{err}");
    assert!(err.contains("master-pc"), "{err}");
    assert!(err.contains("--master-port"), "{err}");
}

#[test]
fn bad_input_is_answered_and_changes_nothing() {
    let sys = System::start(2);
    let master = sys.addr("master");

    // A wrong token is refused and the connection closed.
    let mut intruder = Link::connect(&master);
    intruder.send_json(
        &json!({"type":"hello","protocol":1,"client":"x","token":"wrong","role":"operator"}),
    );
    let e = intruder.next().expect("an error before the close");
    assert_eq!(e["type"], "error", "{e}");
    assert_eq!(e["code"], "unauthorized", "{e}");
    assert!(
        intruder.next().is_none(),
        "connection closed after a bad hello"
    );

    // A malformed line gets bad_request and the connection stays usable.
    let (mut link, _) = Link::operator(&master);
    link.send_raw("{this is not json");
    let r = link.response();
    assert_eq!(r["ok"], false);
    assert_eq!(r["error"]["code"], "bad_request", "{r}");
    let r = link.request(10, "get_assembly", json!({}));
    assert_eq!(r["ok"], true, "the link still works: {r}");

    // An unknown operation names the ones that exist.
    let r = link.request(11, "fly", json!({}));
    assert_eq!(r["error"]["code"], "unknown_op", "{r}");

    // A move before enable is refused.
    let r = link.request(12, "move_j", json!({"target": TARGET}));
    assert_eq!(r["error"]["code"], "not_enabled", "{r}");

    // A Modbus read outside the map is exception 02, as an independent client sees it.
    let err = mbpoll_input(&sys.addr("modbus"), 200, 4).expect_err("read outside the map fails");
    assert!(
        err.to_lowercase().contains("illegal data address"),
        "mbpoll reports exception 02: {err}"
    );
    // And the map itself still reads.
    let regs = mbpoll_input(&sys.addr("modbus"), 0, 6).expect("the map reads");
    assert_eq!(regs[4], 6);

    drop(link);
    sys.stop();
}
