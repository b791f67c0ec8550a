//! master-pc's force loop against the real `modarm up`: hand guiding, force control on a table, leaving the modes, and free motion through the Table 1 poses with the collision stop at its default.
//!
//! Every figure is printed (`cargo test --test e2e_force -- --nocapture`);
//! the bounds of the issue are asserted on drive-sim's true plant state.

mod support;

use std::time::{Duration, Instant};

use serde_json::{json, Value};
use support::{enabled_operator, http_get_json, http_post_json, Link, System};

/// The collision stop at its default (the other end-to-end tests run without it).
const DEFAULT: &[(&str, &str)] = &[("MODARM_COLLISION_THRESHOLD_NM", "15")];

/// The flange at (0.5, 0, 0.2) m with the tool pointing down, well away from
/// singularities (the IK solution `move_p` finds for that pose).
const GUIDE_POSE: [f64; 6] = [0.0, -0.305_67, 0.632_32, 0.0, 2.814_95, 0.0];

/// Runs a move request and waits for the arm to stand enabled again.
fn move_to(link: &mut Link, id: u64, op: &str, args: Value) {
    let r = link.request(id, op, args.clone());
    assert_eq!(r["ok"], true, "{op} {args}: {r}");
    link.wait_telemetry(Duration::from_secs(5), |t| t["state"] == "moving");
    let t = link.wait_telemetry(Duration::from_secs(60), |t| t["state"] != "moving");
    assert_eq!(t["state"], "enabled", "{op} {args} ended in {t}");
}

fn tcp(t: &Value) -> [f64; 3] {
    std::array::from_fn(|k| t["tcp"]["position"][k].as_f64().expect("tcp position"))
}

fn plant_flange(sim: &str) -> (f64, [f64; 3]) {
    let s = http_get_json(&format!("{sim}/api/state"));
    let p = std::array::from_fn(|k| s["flange"]["position"][k].as_f64().expect("flange"));
    (s["time"].as_f64().expect("time"), p)
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Free motion at full speed must not read as a collision. Joint 2's
/// maximum here was 4.6–21.9 N·m (median 10.6, six runs) while drive-sim
/// dated each SYNC's sample on a second clock of its own, which took a SYNC
/// over half a period late for the next; with one clock per drive it was
/// 3.5–6.0 N·m (median 4.1, six runs alternating in one session).
#[test]
fn table1_poses_at_full_speed_do_not_trip_the_default_collision_stop() {
    let sys = System::start_with(30, DEFAULT);
    let (mut link, _) = enabled_operator(&sys, 500.0);
    use std::f64::consts::{FRAC_PI_2, PI};
    let poses = [
        [0.0, -FRAC_PI_2, FRAC_PI_2, 0.0, 0.0, 0.0],
        [PI, -FRAC_PI_2, 0.0, 0.0, 0.0, 0.0],
        [-FRAC_PI_2, 0.0, 0.0, 0.0, FRAC_PI_2, 0.0],
        [0.0, -PI, FRAC_PI_2, 0.0, 0.0, 0.0],
    ];
    let mut worst = [0.0f64; 6];
    let mut worst_at = vec![Value::Null; 6];
    let mut samples = 0usize;
    let mut id = 10;
    // Twice round the four rows, at full speed.
    for pose in poses.iter().chain(poses.iter()) {
        id += 1;
        let r = link.request(id, "move_j", json!({ "target": pose, "speed": 1.0 }));
        assert_eq!(r["ok"], true, "move_j {pose:?}: {r}");
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut moving = false;
        loop {
            let t = link.wait_telemetry(Duration::from_secs(60), |_| true);
            let state = t["state"].as_str().unwrap_or("").to_string();
            if state == "moving" {
                moving = true;
                samples += 1;
                for (j, w) in worst.iter_mut().enumerate() {
                    let v = t["joints"][j]["tau_ext"].as_f64().unwrap_or(0.0).abs();
                    if v > *w {
                        *w = v;
                        worst_at[j] = t["joints"][j].clone();
                    }
                }
            } else if moving || state != "enabled" {
                assert_eq!(
                    state,
                    "enabled",
                    "a free move_j to {pose:?} at full speed ended in {state}: {:?}; {}",
                    link.events,
                    System::log_problems(30, 10)
                );
                break;
            }
            assert!(Instant::now() < deadline, "move_j {pose:?} did not end");
        }
    }
    println!(
        "figure: Table 1 tour twice at speed 1.0 with the default collision stop: max |tau_ext| per joint over {samples} samples {:?} N·m; joint 2 at its max: {}",
        worst.iter().map(|v| (v * 100.0).round() / 100.0).collect::<Vec<_>>(),
        worst_at[1]
    );
    assert!(samples > 100, "only {samples} samples while moving");
    drop(link);
    sys.stop();
}

#[test]
fn hand_guiding_follows_a_20_n_push_and_stops_when_it_ends() {
    let sys = System::start_with(31, DEFAULT);
    let sim = sys.addr("drive_sim");
    let (mut link, _) = enabled_operator(&sys, 200.0);
    move_to(
        &mut link,
        10,
        "move_j",
        json!({"target":GUIDE_POSE,"speed":0.5}),
    );
    // Bad parameters are refused and change nothing.
    let r = link.request(
        11,
        "set_mode",
        json!({"mode":"hand_guide","params":{"virtual_mass":10}}),
    );
    assert_eq!(r["error"]["code"], "bad_request", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("virtual_mass"),
        "{r}"
    );
    let r = link.request(
        12,
        "set_mode",
        json!({"mode":"hand_guide","params":{"max_speed_m_s":2.0}}),
    );
    assert_eq!(r["error"]["code"], "bad_request", "{r}");
    assert!(
        r["error"]["message"]
            .as_str()
            .unwrap()
            .contains("max_speed_m_s"),
        "{r}"
    );
    let r = link.request(
        13,
        "set_mode",
        json!({"mode":"hand_guide","params":{"virtual_mass_kg":10,"damping_ns_per_m":100,"max_speed_m_s":0.25}}),
    );
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["mode"], "hand_guide", "{r}");
    assert_eq!(r["result"]["params"]["deadband_n"], 3.0, "{r}");
    let t = link.wait_telemetry(Duration::from_secs(2), |t| t["state"] == "hand_guiding");
    assert_eq!(t["force"]["mode"], "hand_guide", "{t}");
    // A move while guiding is busy.
    let r = link.request(
        14,
        "move_j",
        json!({"target":[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}),
    );
    assert_eq!(r["error"]["code"], "busy", "{r}");
    // Standing: the estimate's bias stays in the deadband, nothing drifts.
    let rest = tcp(&link.wait_telemetry(Duration::from_secs(2), |_| true));
    std::thread::sleep(Duration::from_millis(500));
    let still = tcp(&link.wait_telemetry(Duration::from_secs(2), |_| true));
    let drift = norm(&[still[0] - rest[0], still[1] - rest[1], still[2] - rest[2]]);
    assert!(
        drift < 0.002,
        "the flange drifted {:.1} mm unpushed",
        drift * 1e3
    );

    // A person pushes 20 N along +y for 0.6 s.
    let (_, p0) = plant_flange(&sim);
    http_post_json(
        &format!("{sim}/api/force"),
        &json!({"link":"flange","force":[0.0,20.0,0.0],"duration_s":0.6}),
    );
    let start = Instant::now();
    let mut wrench_y = Vec::new();
    while start.elapsed() < Duration::from_millis(550) {
        let t = link.wait_telemetry(Duration::from_secs(2), |_| true);
        assert_eq!(t["state"], "hand_guiding", "{t}; {:?}", link.events);
        if start.elapsed() > Duration::from_millis(200) {
            wrench_y.push(t["force"]["wrench"][1].as_f64().unwrap());
        }
    }
    // After the push: the arm comes to rest by the virtual damping. The
    // estimated force meanwhile (telemetry read as it comes, not queued).
    let mut after_push: Vec<f64> = Vec::new();
    while start.elapsed() < Duration::from_millis(1750) {
        let t = link.wait_telemetry(Duration::from_secs(2), |_| true);
        if start.elapsed() > Duration::from_millis(800) {
            let w = &t["force"]["wrench"];
            after_push.push(norm(&[
                w[0].as_f64().unwrap(),
                w[1].as_f64().unwrap(),
                w[2].as_f64().unwrap(),
            ]));
        }
    }
    let (_, p1) = plant_flange(&sim);
    std::thread::sleep(Duration::from_millis(500));
    let (_, p2) = plant_flange(&sim);
    let d: Vec<f64> = (0..3).map(|k| p1[k] - p0[k]).collect();
    let after = norm(&[p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]]);
    let mean_wy = wrench_y.iter().sum::<f64>() / wrench_y.len().max(1) as f64;
    println!(
        "figure: hand guide, 20 N push along +y for 0.6 s: flange moved [{:.1}, {:.1}, {:.1}] mm, then {:.2} mm in the next 0.5 s; estimated push {mean_wy:.1} N, estimated |F| after it max {:.1} N over {} samples",
        d[0] * 1e3,
        d[1] * 1e3,
        d[2] * 1e3,
        after * 1e3,
        after_push.iter().cloned().fold(0.0, f64::max),
        after_push.len()
    );
    assert!(
        d[1] > 0.03,
        "the flange moved only {:.1} mm along the push",
        d[1] * 1e3
    );
    assert!(
        d[0].abs() < 0.25 * d[1] && d[2].abs() < 0.25 * d[1],
        "the flange moved off the push's line: {d:?}"
    );
    assert!(
        after < 0.002,
        "still moving {:.2} mm/0.5 s after the push",
        after * 1e3
    );
    // The estimate sees the push, the right way round. It reads 17–20 N on
    // this VM (it leaves out the arm's own acceleration), but read 11.3 N in
    // one CI run in which the arm also moved less (54 mm), before the
    // chain-timing fix (docs/performance.md, "Chain timing as joint 2 sees
    // it"). The motion asserted above is what the issue asks for.
    assert!(
        (5.0..35.0).contains(&mean_wy),
        "the estimated push is {mean_wy:.1} N, not a push of 20 N along +y"
    );
    assert!(
        !link.events.iter().any(|e| e["kind"] == "protective_stop"),
        "{:?}",
        link.events
    );
    // stop ends the mode and holds, enabled.
    let r = link.request(15, "stop", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    let t = link.wait_telemetry(Duration::from_secs(2), |t| t["state"] == "enabled");
    assert_eq!(t["force"]["mode"], "position", "{t}");
    let r = link.request(16, "move_j", json!({"target":GUIDE_POSE,"speed":0.5}));
    assert_eq!(r["ok"], true, "position control again after the mode: {r}");
    drop(link);
    sys.stop();
}

#[test]
fn force_mode_holds_20_n_on_a_20_kn_per_m_table_for_5_s() {
    // Without the collision stop, as the other tests not about it run (see
    // tests/relaxed.env): a fresh-clone CI run saw joint 2's estimate trip
    // it at the start of the positioning move_p.
    let sys = System::start(32);
    let sim = sys.addr("drive_sim");
    let (mut link, _) = enabled_operator(&sys, 20.0);
    // The flange above the table, tool z pointing down.
    move_to(
        &mut link,
        10,
        "move_p",
        json!({"target":{"position":[0.5,0.0,0.2],"rpy":[0.0,std::f64::consts::PI,0.0]},"speed":0.5}),
    );
    std::thread::sleep(Duration::from_millis(300));
    let (_, above) = plant_flange(&sim);
    let table_z = above[2] - 0.01;
    let stiffness = 20_000.0;
    let obstacle = http_post_json(
        &format!("{sim}/api/obstacles"),
        &json!({"kind":"plane","point":[0.0,0.0,table_z],"normal":[0.0,0.0,1.0],"stiffness":stiffness,"damping":0.0}),
    );
    let r = link.request(
        11,
        "set_mode",
        json!({"mode":"force","params":{"setpoint_n":20,"max_speed_m_s":0.02}}),
    );
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["result"]["state"], "force_control", "{r}");
    let (t0, _) = plant_flange(&sim);
    // The step response, from drive-sim's contact state: F = k·depth.
    let mut trace: Vec<(f64, f64)> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    // The target: a steady-state error within 10 % (asserted on the
    // mean from 0.5 s after the force first stayed within ±30 %), no
    // sustained oscillation (every sample of the 5 s hold within ±30 %).
    let band = 0.3 * 20.0;
    loop {
        let (t, p) = plant_flange(&sim);
        let f = (stiffness * (table_z - p[2])).max(0.0);
        trace.push((t - t0, f));
        // Held in band for 5 s after it first came in band for good.
        let settled_from = settle_time(&trace, 20.0, band);
        if let Some(ts) = settled_from {
            if t - t0 - ts > 5.5 {
                break;
            }
        }
        if Instant::now() >= deadline {
            // What the master shows now, and how far the flange went.
            let t = link.wait_telemetry(Duration::from_secs(2), |_| true);
            panic!(
                "the contact force did not settle in 20 s: last {:?}; the flange at z {:.4} m (the table at {table_z:.4}, it started at {:.4}); master: state {}, force {}, faults {}; events {:?}; {}",
                &trace[trace.len().saturating_sub(5)..],
                p[2],
                above[2],
                t["state"],
                t["force"],
                t["faults"],
                link.events,
                System::log_problems(32, 15)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let ts = settle_time(&trace, 20.0, band).expect("settled");
    let contact = trace
        .iter()
        .find(|(_, f)| *f > 0.0)
        .map(|(t, _)| *t)
        .unwrap_or(0.0);
    let peak = trace.iter().map(|(_, f)| *f).fold(0.0, f64::max);
    let hold: Vec<f64> = trace
        .iter()
        .filter(|(t, _)| *t >= ts && *t <= ts + 5.0)
        .map(|(_, f)| *f)
        .collect();
    let (lo, hi) = hold
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), f| (a.min(*f), b.max(*f)));
    let steady: Vec<f64> = trace
        .iter()
        .filter(|(t, _)| *t >= ts + 0.5 && *t <= ts + 5.5)
        .map(|(_, f)| *f)
        .collect();
    let (slo, shi) = steady
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), f| (a.min(*f), b.max(*f)));
    let mean = steady.iter().sum::<f64>() / steady.len().max(1) as f64;
    let settle5 = settle_time(&trace, 20.0, 0.05 * 20.0);
    let settle10 = settle_time(&trace, 20.0, 0.1 * 20.0);
    println!(
        "figure: force mode 20 N on a 20 kN/m table (drive-sim contact, {} samples): contact {contact:.2} s after set_mode, within ±30 % {:.2} s after contact{}{}, overshoot {:.0} % (peak {peak:.1} N), in band for 5 s from then (min {lo:.2} N, max {hi:.2} N), and from 0.5 s after it for 5 s mean {mean:.2} N, min {slo:.2} N, max {shi:.2} N",
        trace.len(),
        ts - contact,
        settle10.map(|t| format!(", within ±10 % {:.2} s after contact", t - contact)).unwrap_or_else(|| ", never within ±10 % for good".into()),
        settle5.map(|t| format!(", within ±5 % {:.2} s after contact", t - contact)).unwrap_or_default(),
        ((peak - 20.0) / 20.0 * 100.0).max(0.0),
    );
    assert!(hold.len() > 50, "only {} samples in the hold", hold.len());
    assert!(
        lo >= 14.0 && hi <= 26.0,
        "the contact force left 20 N ± 30 % in the 5 s hold: {lo:.2}–{hi:.2} N"
    );
    assert!(
        (mean - 20.0).abs() <= 2.0,
        "the steady-state contact force is {mean:.2} N, more than 10 % off 20 N"
    );
    // Telemetry carries the mode, the setpoint and the estimated wrench (the
    // table pushes up on the flange).
    let t = link.wait_telemetry(Duration::from_secs(10), |t| {
        (t["force"]["wrench"][2].as_f64().unwrap_or(0.0) - 20.0).abs() < 6.0
    });
    assert_eq!(t["state"], "force_control", "{t}");
    assert_eq!(t["force"]["mode"], "force", "{t}");
    assert_eq!(t["force"]["setpoint_n"], 20.0, "{t}");
    let w = &t["force"]["wrench"];
    // The table pushes straight up; the estimate's lateral error is a few
    // newtons (about 1 N·m of model error on the big joints, 0.5 m out).
    assert!(
        w[0].as_f64().unwrap().abs() < 6.0 && w[1].as_f64().unwrap().abs() < 6.0,
        "the table pushes straight up: {w}"
    );
    // stop ends the mode; the arm holds, enabled, and does not resume.
    let r = link.request(12, "stop", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    let t = link.wait_telemetry(Duration::from_secs(2), |t| t["state"] == "enabled");
    assert_eq!(t["force"]["mode"], "position", "{t}");
    assert!(t["force"]["setpoint_n"].is_null(), "{t}");
    let id = obstacle["id"].as_u64().expect("obstacle id");
    ureq::delete(&format!("{sim}/api/obstacles/{id}"))
        .call()
        .expect("DELETE the table");
    drop(link);
    sys.stop();
}

/// The time after which every sample of `trace` stays within `band` of
/// `setpoint`, if the trace ends in band.
fn settle_time(trace: &[(f64, f64)], setpoint: f64, band: f64) -> Option<f64> {
    let last_out = trace.iter().rposition(|(_, f)| (f - setpoint).abs() > band);
    match last_out {
        None => trace.first().map(|(t, _)| *t),
        Some(i) if i + 1 < trace.len() => Some(trace[i + 1].0),
        Some(_) => None,
    }
}

#[test]
fn modes_end_on_set_mode_position_on_estop_and_refuse_while_moving_or_disabled() {
    let sys = System::start(33);
    let (mut link, _) = Link::operator(&sys.addr("master"));
    let r = link.request(1, "subscribe", json!({ "rate_hz": 100.0 }));
    assert_eq!(r["ok"], true, "{r}");
    link.wait_telemetry(Duration::from_secs(20), |t| t["state"] == "disabled");
    let r = link.request(2, "set_mode", json!({"mode":"hand_guide"}));
    assert_eq!(r["error"]["code"], "not_enabled", "{r}");
    let r = link.request(3, "enable", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    link.wait_telemetry(Duration::from_secs(20), |t| t["state"] == "enabled");
    let r = link.request(
        4,
        "move_j",
        json!({"target":[0.3,-0.6,1.4,0.0,0.8,0.0],"speed":0.3}),
    );
    assert_eq!(r["ok"], true, "{r}");
    let r = link.request(5, "set_mode", json!({"mode":"force"}));
    assert_eq!(r["error"]["code"], "busy", "{r}");
    link.wait_telemetry(Duration::from_secs(30), |t| t["state"] == "enabled");
    // Force mode running: another mode while one runs is busy.
    let r = link.request(6, "set_mode", json!({"mode":"force"}));
    assert_eq!(r["result"]["state"], "force_control", "{r}");
    let r = link.request(7, "set_mode", json!({"mode":"hand_guide"}));
    assert_eq!(r["error"]["code"], "busy", "{r}");
    let r = link.request(8, "set_mode", json!({"mode":"position"}));
    assert_eq!(r["result"]["mode"], "position", "{r}");
    assert_eq!(r["result"]["state"], "enabled", "{r}");
    let r = link.request(
        9,
        "set_mode",
        json!({"mode":"force","params":{"setpoint_n":5}}),
    );
    assert_eq!(r["result"]["state"], "force_control", "{r}");
    let r = link.request(10, "estop", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    let t = link.wait_telemetry(Duration::from_secs(2), |t| t["state"] == "emergency_stop");
    assert_eq!(
        t["force"]["mode"], "position",
        "the estop ended the mode: {t}"
    );
    let r = link.request(11, "estop_release", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    let r = link.request(12, "reset", json!({}));
    assert_eq!(r["ok"], true, "{r}");
    let t = link.wait_telemetry(Duration::from_secs(5), |t| t["state"] == "disabled");
    assert_eq!(t["force"]["mode"], "position", "nothing resumed: {t}");
    drop(link);
    sys.stop();
}
