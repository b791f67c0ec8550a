//! What the console keeps in SQLite, over real sockets: the audit log, users and programs,
//! and the program and mode commands that act on what is stored.

mod common;

use common::*;
use serde_json::{json, Value};

#[tokio::test]
async fn every_command_login_and_user_change_is_in_the_audit_log() {
    let (_master, console) = master_and_console().await;
    let admin = console.login(ADMIN.0, ADMIN.1).await;
    console.try_login("admin", "not-the-password").await;
    let viewer = console.user("vic", "viewer").await;

    let mut b = console.linked_browser_with(&admin).await;
    let r = b
        .call(1, "move_j", json!({"target": [0.5, -0.5], "speed": 0.3}))
        .await;
    assert_eq!(r["ok"], true);
    let mut v = console.linked_browser_with(&viewer).await;
    assert_eq!(v.call(1, "enable", json!({})).await["ok"], false);
    console
        .http("POST", "/api/logout", Some(&viewer), None)
        .await;

    let moved = console
        .audit_until(&admin, |e| e["kind"] == "command" && e["op"] == "move_j")
        .await;
    assert_eq!(moved["user"], "admin");
    assert_eq!(moved["outcome"], "ok");
    assert_eq!(moved["ok"], true);
    assert_eq!(moved["args"]["target"], json!([0.5, -0.5]));
    assert!(moved["time"].as_f64().unwrap() > 1.7e9);

    let refused = console
        .audit_until(&admin, |e| e["kind"] == "command" && e["op"] == "enable")
        .await;
    assert_eq!(refused["user"], "vic");
    assert_eq!(refused["ok"], false);
    assert!(refused["outcome"]
        .as_str()
        .unwrap()
        .starts_with("unauthorized"));

    let failed = console
        .audit_until(&admin, |e| e["kind"] == "login_failed")
        .await;
    assert_eq!(failed["args"]["user"], "admin");
    for (kind, user) in [
        ("user_created", "admin"),
        ("login", "vic"),
        ("logout", "vic"),
    ] {
        console
            .audit_until(&admin, |e| {
                e["kind"] == kind
                    && e["user"] == user
                    && (kind != "user_created" || e["args"]["user"] == "vic")
            })
            .await;
    }

    // Newest first, and the limit is honoured and checked.
    let a = console.get_as("/api/audit?limit=2", &admin).await;
    let entries = a.json()["entries"].as_array().unwrap().clone();
    assert_eq!(entries.len(), 2);
    assert!(entries[0]["id"].as_i64() > entries[1]["id"].as_i64());
    for bad in [
        "/api/audit?limit=0",
        "/api/audit?limit=100000",
        "/api/audit?limit=x",
    ] {
        console
            .get_as(bad, &admin)
            .await
            .expect_error(400, "bad_request");
    }
    console
        .http("GET", "/api/audit", None, None)
        .await
        .expect(401);
    console.stop().await;
}

#[tokio::test]
async fn an_administrator_manages_users_and_nobody_else_can() {
    let (_master, console) = master_and_console().await;
    let admin = console.login(ADMIN.0, ADMIN.1).await;
    let op = console.user("otto", "operator").await;

    // Only an administrator lists, creates, changes and deletes users.
    for (method, path, body) in [
        ("GET", "/api/users", None),
        (
            "POST",
            "/api/users",
            Some(json!({"user":"x1","password":"password-x","role":"viewer"})),
        ),
        ("PUT", "/api/users/admin", Some(json!({"role":"viewer"}))),
        ("DELETE", "/api/users/admin", None),
    ] {
        let a = console.http(method, path, Some(&op), body.clone()).await;
        assert_eq!(a.code(), "forbidden", "{method} {path}");
        a.expect_error(403, "forbidden");
        let a = console.http(method, path, None, body).await;
        assert_eq!(a.status, 401, "{method} {path}");
    }

    let list = console.get_as("/api/users", &admin).await;
    let users = list.json()["users"].as_array().unwrap().clone();
    let names: Vec<&str> = users.iter().map(|u| u["user"].as_str().unwrap()).collect();
    assert_eq!(names, vec!["admin", "otto"]);
    assert!(!list.body.contains("argon2"), "hashes are never listed");

    // Clear validation errors.
    for (body, says) in [
        (
            json!({"user":"a b","password":"long-enough","role":"viewer"}),
            "user name",
        ),
        (
            json!({"user":"ok","password":"short","role":"viewer"}),
            "at least 8",
        ),
        (
            json!({"user":"ok","password":"long-enough","role":"root"}),
            "admin, operator or viewer",
        ),
        (json!({"user":"ok"}), "password"),
        (
            json!({"user":"otto","password":"long-enough","role":"viewer"}),
            "exists",
        ),
    ] {
        let a = console.post_as("/api/users", &admin, body.clone()).await;
        assert!(a.status == 400 || a.status == 409, "{body}: {}", a.body);
        a.saying(says);
    }

    // A role change takes effect on the user's open session.
    let a = console
        .put_as("/api/users/otto", &admin, json!({"role":"viewer"}))
        .await
        .expect(200);
    assert_eq!(a.json()["role"], "viewer");
    let me = console.get_as("/api/me", &op).await;
    assert_eq!(me.json()["role"], "viewer");
    // A password change ends their sessions and the new password works.
    console
        .put_as(
            "/api/users/otto",
            &admin,
            json!({"password":"new-password-1"}),
        )
        .await
        .expect(200);
    console.get_as("/api/me", &op).await.expect(401);
    console.login("otto", "new-password-1").await;
    console
        .put_as("/api/users/otto", &admin, json!({}))
        .await
        .expect(400);
    console
        .put_as("/api/users/nobody", &admin, json!({"role":"viewer"}))
        .await
        .expect_error(404, "not_found");

    // Never the last administrator.
    console
        .delete_as("/api/users/admin", &admin)
        .await
        .expect_error(409, "conflict")
        .saying("last administrator");
    console
        .put_as("/api/users/admin", &admin, json!({"role":"operator"}))
        .await
        .expect(409);
    // With a second administrator the first may go.
    console
        .put_as("/api/users/otto", &admin, json!({"role":"admin"}))
        .await
        .expect(200);
    console
        .delete_as("/api/users/admin", &admin)
        .await
        .expect(200);
    console.get_as("/api/me", &admin).await.expect(401);
    console
        .http("DELETE", "/api/users/admin", None, None)
        .await
        .expect(401);
    console.stop().await;
}

/// A program of two waypoints on the fake master's two-joint arm.
fn two_point_program() -> Value {
    json!({"waypoints": [
        {"move": "move_j", "target": [0.1, 0.2], "speed": 0.5},
        {"move": "move_l", "target": {"position": [0.3, 0.0, 0.4], "rpy": [0.0, 0.0, 0.0]}, "speed": 0.05}
    ]})
}

#[tokio::test]
async fn programs_are_stored_checked_and_only_operators_change_them() {
    let (_master, console) = master_and_console().await;
    // The assembly (2 joints) is known once the link is up.
    let (op, mut b) = console.linked_browser().await;
    let viewer = console.user("vi", "viewer").await;
    let program = two_point_program();

    let a = console
        .put_as("/api/programs/pick%201", &op, program.clone())
        .await
        .expect(201);
    assert_eq!(a.json()["waypoint_count"], 2);
    console
        .put_as("/api/programs/pick%201", &op, program.clone())
        .await
        .expect(200);

    let list = console.get_as("/api/programs", &viewer).await.expect(200);
    let p = &list.json()["programs"][0];
    assert_eq!(
        (p["name"].clone(), p["waypoint_count"].clone()),
        (json!("pick 1"), json!(2))
    );
    assert_eq!(p["updated_by"], "admin");
    let got = console.get_as("/api/programs/pick%201", &viewer).await;
    assert_eq!(got.json()["waypoints"], program["waypoints"]);

    // Bad programs are refused with what is wrong.
    for (body, says) in [
        (json!({"waypoints": []}), "no waypoints"),
        (
            json!({"waypoints": [{"move":"move_j","target":[0.1]}]}),
            "2 joints",
        ),
        (
            json!({"waypoints": [{"move":"fly","target":[0.1,0.2]}]}),
            "unknown variant",
        ),
        (json!({"steps": []}), "waypoints"),
        (
            json!({"waypoints": [{"move":"move_j","target":[0.1,0.2],"speed":3}]}),
            "speed 3",
        ),
    ] {
        let a = console.put_as("/api/programs/bad", &op, body.clone()).await;
        assert_eq!(a.status, 400, "{body}");
        a.saying(says);
    }
    console
        .put_as("/api/programs/a%2Fb", &op, program.clone())
        .await
        .expect(400);

    // A viewer reads but does not change.
    console
        .put_as("/api/programs/v", &viewer, program.clone())
        .await
        .expect(403);
    console
        .delete_as("/api/programs/pick%201", &viewer)
        .await
        .expect(403);
    console
        .http("GET", "/api/programs", None, None)
        .await
        .expect(401);

    console
        .delete_as("/api/programs/pick%201", &op)
        .await
        .expect(200);
    console
        .get_as("/api/programs/pick%201", &op)
        .await
        .expect_error(404, "not_found");
    console
        .delete_as("/api/programs/pick%201", &op)
        .await
        .expect(404);

    // Running it is the run_program op over /ws, relayed like any other command.
    let r = b
        .call(9, "run_program", json!({"waypoints": program["waypoints"]}))
        .await;
    assert_eq!(r["ok"], true, "{r}");
    console.stop().await;
}

#[tokio::test]
async fn program_and_mode_commands_need_an_operator_are_audited_and_show_in_telemetry() {
    let (mut master, console) = master_and_console().await;
    let (op, mut b) = console.linked_browser().await;
    let viewer = console.user("val", "viewer").await;
    let mut v = console.linked_browser_with(&viewer).await;
    let program = two_point_program();
    let run = json!({"name": "pick 1", "waypoints": program["waypoints"]});
    let hand_guide = json!({"mode": "hand_guide", "params": {"virtual_mass_kg": 10.0, "damping_ns_per_m": 100.0, "max_speed_m_s": 0.25}});
    let force = json!({"mode": "force", "params": {"setpoint_n": 20.0, "max_speed_m_s": 0.02}});

    // A viewer's program and mode commands are refused here and never reach the master.
    let ops = [
        ("run_program", run.clone()),
        ("pause_program", json!({})),
        ("resume_program", json!({})),
        ("set_mode", hand_guide.clone()),
    ];
    for (id, (op_name, args)) in (1..).zip(ops.iter()) {
        let r = v.call(id, op_name, args.clone()).await;
        assert_eq!(r["error"]["code"], "unauthorized", "{op_name}: {r}");
        assert!(
            r["error"]["message"]
                .as_str()
                .unwrap()
                .contains("needs an operator"),
            "{r}"
        );
    }
    // Bad arguments are answered by the console without a round trip either.
    let r = b.call(20, "pause_program", json!({"at": 1})).await;
    assert_eq!(r["error"]["code"], "bad_request", "{r}");

    // An operator's are relayed, and the master's telemetry follows them to every browser.
    assert_eq!(b.call(21, "run_program", run.clone()).await["ok"], true);
    let (_, seen) = master.next_request().await;
    assert_eq!((seen.op.as_str(), &seen.args), ("run_program", &run));
    let t = v
        .telemetry_until(|t| t["program"]["state"] == "running")
        .await;
    assert_eq!(
        t["program"],
        json!({"name": "pick 1", "index": 0, "count": 2, "state": "running"})
    );
    assert_eq!(b.call(22, "pause_program", json!({})).await["ok"], true);
    v.telemetry_until(|t| t["program"]["state"] == "paused")
        .await;
    assert_eq!(b.call(23, "resume_program", json!({})).await["ok"], true);
    v.telemetry_until(|t| t["program"]["state"] == "running")
        .await;
    assert_eq!(b.call(24, "stop", json!({})).await["ok"], true);
    let t = v
        .telemetry_until(|t| t["program"]["state"] == "stopped")
        .await;
    assert_eq!(t["program"]["message"], "stopped by the operator");

    assert_eq!(b.call(25, "set_mode", hand_guide.clone()).await["ok"], true);
    let t = v
        .telemetry_until(|t| t["force"]["mode"] == "hand_guide")
        .await;
    assert_eq!(t["force"]["wrench"].as_array().unwrap().len(), 6);
    assert_eq!(b.call(26, "set_mode", force.clone()).await["ok"], true);
    let t = v.telemetry_until(|t| t["force"]["mode"] == "force").await;
    assert_eq!(t["force"]["setpoint_n"], 20.0);

    // Every one of them is in the audit log with its user, arguments and outcome.
    for (user, op_name, ok) in [
        ("val", "run_program", false),
        ("val", "pause_program", false),
        ("val", "resume_program", false),
        ("val", "set_mode", false),
        ("admin", "run_program", true),
        ("admin", "pause_program", true),
        ("admin", "resume_program", true),
        ("admin", "set_mode", true),
    ] {
        console
            .audit_until(&op, |e| {
                e["kind"] == "command" && e["user"] == user && e["op"] == op_name && e["ok"] == ok
            })
            .await;
    }
    let entries = console.audit(&op).await;
    let malformed = entries
        .iter()
        .find(|e| e["op"] == "(malformed)")
        .expect("the refused arguments are audited");
    assert!(
        malformed["args"]
            .as_str()
            .unwrap()
            .contains("pause_program"),
        "{malformed}"
    );
    let ran = entries
        .iter()
        .find(|e| e["op"] == "run_program" && e["ok"] == true)
        .unwrap();
    assert_eq!(ran["args"], run);
    let forced = entries
        .iter()
        .find(|e| e["op"] == "set_mode" && e["args"]["mode"] == "force")
        .unwrap();
    assert_eq!(forced["args"], force);
    console.stop().await;
}
