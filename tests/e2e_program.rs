//! Programs against the real `modarm up`: run_program through move_j, move_l and move_p waypoints, pause on the path, resume, stop, and refusal before motion.
//!
//! `cargo test --test e2e_program -- --nocapture` prints what the tests
//! measure (the pause's travel, the stillness while paused).

mod support;

use std::time::{Duration, Instant};

use serde_json::{json, Value};
use support::{enabled_operator, joints, Link, System};

/// A regular arm pose the IK seeds from (the scenarios' first move_j).
const SEED: [f64; 6] = [0.1, -1.2, 1.0, 0.2, 0.5, -0.1];
const PI: f64 = std::f64::consts::PI;

fn down(x: f64, y: f64, z: f64) -> Value {
    json!({ "position": [x, y, z], "rpy": [0.0, PI, 0.0] })
}

/// The joints of the flange pointing down at (0.4, 0.1, 0.3), nearest [`SEED`], from master-pc's `ik`.
fn joints_at_a(link: &mut Link) -> Vec<f64> {
    let r = link.request(
        3,
        "ik",
        json!({ "target": down(0.4, 0.1, 0.3), "seed": SEED }),
    );
    assert_eq!(r["ok"], true, "{r}");
    let s = r["result"]["solutions"]
        .as_array()
        .expect("solutions")
        .iter()
        .find(|s| s["within_limits"] == true)
        .expect("a solution inside the limits");
    s["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

/// move_j to A, move_l 100 mm along −y to B, move_p to C.
fn three(q_a: &[f64]) -> Value {
    json!({
        "name": "pick",
        "waypoints": [
            { "move": "move_j", "target": q_a, "speed": 0.5 },
            { "move": "move_l", "target": down(0.4, 0.0, 0.3), "speed": 0.1 },
            { "move": "move_p", "target": down(0.35, -0.1, 0.25), "speed": 0.5 },
        ]
    })
}

fn tcp(t: &Value) -> [f64; 3] {
    let p = &t["tcp"]["position"];
    [0, 1, 2].map(|k| p[k].as_f64().expect("tcp position"))
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn program(t: &Value) -> &Value {
    &t["program"]
}

/// Telemetry until `done` holds (included); events kept on the link.
fn record_until(link: &mut Link, timeout: Duration, done: impl Fn(&Value) -> bool) -> Vec<Value> {
    let deadline = Instant::now() + timeout;
    let mut seen = Vec::new();
    loop {
        let m = link.next().expect("connection open");
        match m["type"].as_str() {
            Some("telemetry") => {
                let end = done(&m);
                seen.push(m);
                if end {
                    return seen;
                }
            }
            Some("event") => link.events.push(m),
            _ => {}
        }
        assert!(
            Instant::now() < deadline,
            "not done within {timeout:?}; last telemetry: {}; events: {:?}",
            seen.last().cloned().unwrap_or_default(),
            link.events
        );
    }
}

/// Largest change of any joint over the telemetry, degrees.
fn travel_deg(seen: &[Value]) -> f64 {
    let first = joints(&seen[0]);
    seen.iter()
        .flat_map(|t| {
            joints(t)
                .into_iter()
                .zip(first.clone())
                .map(|(a, b)| (a - b).abs().to_degrees())
        })
        .fold(0.0, f64::max)
}

/// Telemetry for `secs` seconds.
fn watch(link: &mut Link, secs: f64) -> Vec<Value> {
    let until = Instant::now() + Duration::from_secs_f64(secs);
    record_until(link, Duration::from_secs_f64(secs + 10.0), |_| {
        Instant::now() >= until
    })
}

#[test]
fn a_program_reaches_its_waypoints_in_order_pauses_on_its_path_and_resumes() {
    let sys = System::start(30);
    let (mut link, _) = enabled_operator(&sys, 100.0);
    let q_a = joints_at_a(&mut link);
    let (a, b, c) = ([0.4, 0.1, 0.3], [0.4, 0.0, 0.3], [0.35, -0.1, 0.25]);

    let asked = Instant::now();
    let r = link.request(10, "run_program", three(&q_a));
    println!(
        "figure: run_program of 3 waypoints answered (checked and started) in {:.1} ms",
        asked.elapsed().as_secs_f64() * 1e3
    );
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["waypoints"], 3, "{r}");
    assert!(r["result"]["duration_s"].as_f64().unwrap() > 0.0, "{r}");
    let seen = record_until(&mut link, Duration::from_secs(90), |t| {
        program(t)["state"] == "done" && t["state"] == "enabled"
    });
    // In order: the index only ever goes up by one, and where it changes
    // the arm stands at the waypoint it just reached.
    let mut last = 0;
    let mut reached = Vec::new();
    for t in seen.iter().filter(|t| t["program"].is_object()) {
        let p = program(t);
        assert_eq!(p["name"], "pick", "{t}");
        assert_eq!(p["count"], 3, "{t}");
        let i = p["index"].as_u64().unwrap();
        assert!(i == last || i == last + 1, "index {last} → {i}: {t}");
        if i == last + 1 {
            reached.push(tcp(t));
        }
        last = i;
        if p["state"] == "running" {
            assert_eq!(t["state"], "moving", "moving for the whole program: {t}");
        }
        // The move_l segment stays on its line (x = 0.4, z = 0.3).
        if i == 1 && p["state"] == "running" {
            let q = tcp(t);
            let off = ((q[0] - 0.4).powi(2) + (q[2] - 0.3).powi(2)).sqrt();
            assert!(off < 0.001, "{:.2} mm off the line: {t}", off * 1e3);
        }
    }
    assert_eq!(reached.len(), 3, "every waypoint reached once: {reached:?}");
    for (k, (got, want)) in reached.iter().zip([a, b, c]).enumerate() {
        let d = dist(*got, want);
        println!(
            "figure: waypoint {} reached {:.2} mm from its pose (telemetry at the index change)",
            k + 1,
            d * 1e3
        );
        assert!(d < 0.002, "waypoint {} reached at {got:?}", k + 1);
    }
    let end = link.wait_telemetry(Duration::from_secs(10), |t| dist(tcp(t), c) < 0.0002);
    assert_eq!(program(&end)["index"], 3);
    assert!(program(&end)["message"].is_null(), "{end}");

    // Again from C: paused during the joint move back to A.
    let start = joints(&end);
    // The joint that moves furthest says how far along the move is.
    let far = (0..6)
        .max_by(|&i, &j| {
            (q_a[i] - start[i])
                .abs()
                .total_cmp(&(q_a[j] - start[j]).abs())
        })
        .unwrap();
    let r = link.request(11, "run_program", three(&q_a));
    assert_eq!(r["ok"], true, "{r}");
    record_until(&mut link, Duration::from_secs(20), |t| {
        t["state"] == "moving" && (joints(t)[far] - start[far]) / (q_a[far] - start[far]) >= 0.3
    });
    let r = link.request(12, "pause_program", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["waypoint"], 1, "{r}");
    let decel = record_until(&mut link, Duration::from_secs(10), |t| {
        t["state"] == "enabled"
    });
    let last = decel.last().unwrap();
    assert_eq!(program(last)["state"], "paused", "{last}");
    assert_eq!(program(last)["index"], 0, "{last}");
    // On the joint-space line from C's joints towards A's, short of A.
    let mut worst: f64 = 0.0;
    for t in &decel {
        let q = joints(t);
        let s = (q[far] - start[far]) / (q_a[far] - start[far]);
        assert!(s < 1.0, "ran to A instead of pausing: {t}");
        for j in 0..6 {
            worst = worst.max((q[j] - (start[j] + s * (q_a[j] - start[j]))).abs());
        }
    }
    println!(
        "figure: pause deceleration: {} telemetry samples, largest distance from the joint path {:.3}°",
        decel.len(),
        worst.to_degrees()
    );
    assert!(
        worst.to_degrees() < 1.0,
        "{:.3}° off the path",
        worst.to_degrees()
    );
    assert!(decel.len() > 3, "a deceleration, not a jump");
    let still = watch(&mut link, 1.5);
    let moved = travel_deg(&still);
    println!("figure: joint travel over 1.5 s while paused {moved:.4}°");
    assert!(moved < 0.02, "moved {moved}° while paused");
    assert!(still
        .iter()
        .all(|t| t["state"] == "enabled" && program(t)["state"] == "paused"));

    let r = link.request(13, "resume_program", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["waypoint"], 1, "{r}");
    let rest = record_until(&mut link, Duration::from_secs(90), |t| {
        program(t)["state"] == "done" && t["state"] == "enabled"
    });
    assert!(rest.iter().any(|t| program(t)["index"] == 1));
    link.wait_telemetry(Duration::from_secs(10), |t| dist(tcp(t), c) < 0.0002);
    let r = link.request(14, "resume_program", json!({}));
    assert_eq!(r["error"]["code"], "bad_request", "{r}");

    // Refused before anything moves: waypoint 2 is out of reach.
    let refused = json!({
        "waypoints": [
            { "move": "move_j", "target": q_a, "speed": 0.5 },
            { "move": "move_p", "target": down(1.2, 0.0, 0.25), "speed": 0.5 },
            { "move": "move_l", "target": down(0.4, 0.0, 0.3) },
        ]
    });
    let r = link.request(15, "run_program", refused);
    assert_eq!(r["ok"], false, "{r}");
    assert_eq!(r["error"]["code"], "unreachable", "{r}");
    let msg = r["error"]["message"].as_str().unwrap();
    assert!(msg.starts_with("waypoint 2 of 3 (move_p)"), "{msg}");
    println!("refusal: {msg}");
    let after = watch(&mut link, 1.0);
    assert!(travel_deg(&after) < 0.02, "moved after a refused program");
    assert!(after.iter().all(|t| t["state"] == "enabled"));
    // The last program that ran stays in telemetry.
    assert_eq!(program(after.last().unwrap())["state"], "done");
    drop(link);
    sys.stop();
}

#[test]
fn stop_ends_a_program_for_good_and_observers_and_repeats_do_not_run_one() {
    let sys = System::start(31);
    let (mut link, _) = enabled_operator(&sys, 100.0);
    let q_a = joints_at_a(&mut link);

    let r = link.request(20, "run_program", three(&q_a));
    assert_eq!(r["ok"], true, "{r}");
    // Into the line (waypoint 2), then stop.
    record_until(&mut link, Duration::from_secs(60), |t| {
        program(t)["index"] == 1 && tcp(t)[1] < 0.07
    });
    let r = link.request(21, "stop", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    let t = link.wait_telemetry(Duration::from_secs(10), |t| t["state"] == "enabled");
    let p = program(&t);
    assert_eq!(p["state"], "stopped", "{t}");
    assert_eq!(p["index"], 1, "{t}");
    let msg = p["message"].as_str().expect("a message says why");
    assert!(
        msg.contains("waypoint 2 of 3") && msg.contains("stop"),
        "{msg}"
    );
    // Nothing moves afterwards, nothing resumes.
    let still = watch(&mut link, 2.0);
    let moved = travel_deg(&still);
    println!("figure: joint travel over 2 s after stop {moved:.4}°");
    assert!(moved < 0.02, "moved {moved}° after stop");
    let r = link.request(22, "resume_program", json!({}));
    assert_eq!(r["error"]["code"], "bad_request", "{r}");
    let r = link.request(23, "pause_program", json!({}));
    assert_eq!(r["error"]["code"], "bad_request", "{r}");
    let still = watch(&mut link, 1.0);
    assert!(travel_deg(&still) < 0.02);
    assert!(still.iter().all(|t| program(t)["state"] == "stopped"));

    // An observer may not run, pause or resume.
    let mut obs = Link::connect(&sys.addr("master"));
    obs.send_json(&json!({"type":"hello","protocol":1,"client":"e2e-observer","token":support::TOKEN,"role":"observer"}));
    let w = obs.next().expect("welcome");
    assert_eq!(w["role"], "observer", "{w}");
    for (id, op, args) in [
        (1, "run_program", three(&q_a)),
        (2, "pause_program", json!({})),
        (3, "resume_program", json!({})),
    ] {
        let r = obs.request(id, op, args);
        assert_eq!(r["error"]["code"], "unauthorized", "{op}: {r}");
    }
    drop(obs);

    // A repeated request id is answered from the record, not run again:
    // run again while its program runs, it would be refused as busy.
    let r = link.request(24, "run_program", three(&q_a));
    assert_eq!(r["ok"], true, "{r}");
    let again = link.request(24, "run_program", three(&q_a));
    assert_eq!(again, r, "the repeat gets the recorded response");
    let other = link.request(25, "run_program", three(&q_a));
    assert_eq!(
        other["error"]["code"], "busy",
        "a new id would run: {other}"
    );
    let end = link.wait_telemetry(Duration::from_secs(90), |t| t["state"] != "moving");
    // Done, unless this loaded machine lost the link meanwhile (then the
    // program is stopped and says so); either way it ran once.
    let p = program(&end);
    assert!(
        p["state"] == "done"
            || (p["state"] == "stopped"
                && p["message"].as_str().unwrap_or("").contains("disconnected")),
        "{end}"
    );
    let after = watch(&mut link, 1.5);
    assert!(travel_deg(&after) < 0.02, "moved after the program ended");
    drop(link);
    sys.stop();
}
