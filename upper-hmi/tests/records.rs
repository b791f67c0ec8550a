//! What the console keeps in SQLite, over real sockets: the audit log, users and programs.

mod common;

use std::time::Duration;

use common::*;
use serde_json::{json, Value};

/// Polls the audit log until an entry satisfies `pred` (the log is written off the relay's thread).
async fn audit_until(console: &Console, cookie: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = tokio::time::Instant::now() + WAIT;
    loop {
        let a = console
            .http("GET", "/api/audit?limit=200", Some(cookie), None)
            .await;
        assert_eq!(a.status, 200, "{}", a.body);
        let entries = a.json()["entries"].as_array().unwrap().clone();
        if let Some(e) = entries.iter().find(|e| pred(e)) {
            return e.clone();
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "no such audit entry in time; the log: {entries:#?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn every_command_login_and_user_change_is_in_the_audit_log() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let admin = console.login(ADMIN.0, ADMIN.1).await;
    console
        .http(
            "POST",
            "/api/login",
            None,
            Some(json!({"user": "admin", "password": "not-the-password"})),
        )
        .await;
    let viewer = console.user("vic", "viewer").await;

    let mut b = console.browser_with(&admin).await;
    b.wait_link_up().await;
    b.request(1, "move_j", json!({"target": [0.5, -0.5], "speed": 0.3}))
        .await;
    assert_eq!(b.next_of("response").await["ok"], true);
    let mut v = console.browser_with(&viewer).await;
    v.wait_link_up().await;
    v.request(1, "enable", json!({})).await;
    assert_eq!(v.next_of("response").await["ok"], false);
    console
        .http("POST", "/api/logout", Some(&viewer), None)
        .await;

    let moved = audit_until(&console, &admin, |e| {
        e["kind"] == "command" && e["op"] == "move_j"
    })
    .await;
    assert_eq!(moved["user"], "admin");
    assert_eq!(moved["outcome"], "ok");
    assert_eq!(moved["ok"], true);
    assert_eq!(moved["args"]["target"], json!([0.5, -0.5]));
    assert!(moved["time"].as_f64().unwrap() > 1.7e9);

    let refused = audit_until(&console, &admin, |e| {
        e["kind"] == "command" && e["op"] == "enable"
    })
    .await;
    assert_eq!(refused["user"], "vic");
    assert_eq!(refused["ok"], false);
    assert!(refused["outcome"]
        .as_str()
        .unwrap()
        .starts_with("unauthorized"));

    let failed = audit_until(&console, &admin, |e| e["kind"] == "login_failed").await;
    assert_eq!(failed["args"]["user"], "admin");
    audit_until(&console, &admin, |e| {
        e["kind"] == "user_created" && e["args"]["user"] == "vic" && e["user"] == "admin"
    })
    .await;
    audit_until(&console, &admin, |e| {
        e["kind"] == "login" && e["user"] == "vic"
    })
    .await;
    audit_until(&console, &admin, |e| {
        e["kind"] == "logout" && e["user"] == "vic"
    })
    .await;

    // Newest first, and the limit is honoured and checked.
    let a = console
        .http("GET", "/api/audit?limit=2", Some(&admin), None)
        .await;
    let entries = a.json()["entries"].as_array().unwrap().clone();
    assert_eq!(entries.len(), 2);
    assert!(entries[0]["id"].as_i64() > entries[1]["id"].as_i64());
    for bad in [
        "/api/audit?limit=0",
        "/api/audit?limit=100000",
        "/api/audit?limit=x",
    ] {
        let a = console.http("GET", bad, Some(&admin), None).await;
        assert_eq!((a.status, a.code()), (400, "bad_request".into()), "{bad}");
    }
    assert_eq!(
        console.http("GET", "/api/audit", None, None).await.status,
        401
    );
    console.stop().await;
}

#[tokio::test]
async fn an_administrator_manages_users_and_nobody_else_can() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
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
        assert_eq!(
            (a.status, a.code()),
            (403, "forbidden".into()),
            "{method} {path}"
        );
        let a = console.http(method, path, None, body).await;
        assert_eq!(a.status, 401, "{method} {path}");
    }

    let list = console.http("GET", "/api/users", Some(&admin), None).await;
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
        let a = console
            .http("POST", "/api/users", Some(&admin), Some(body.clone()))
            .await;
        assert!(a.status == 400 || a.status == 409, "{body}: {}", a.body);
        assert!(a.body.contains(says), "{body}: {}", a.body);
    }

    // A role change takes effect on the user's open session.
    let a = console
        .http(
            "PUT",
            "/api/users/otto",
            Some(&admin),
            Some(json!({"role":"viewer"})),
        )
        .await;
    assert_eq!(a.status, 200, "{}", a.body);
    assert_eq!(a.json()["role"], "viewer");
    let me = console.http("GET", "/api/me", Some(&op), None).await;
    assert_eq!(me.json()["role"], "viewer");
    // A password change ends their sessions and the new password works.
    let a = console
        .http(
            "PUT",
            "/api/users/otto",
            Some(&admin),
            Some(json!({"password":"new-password-1"})),
        )
        .await;
    assert_eq!(a.status, 200, "{}", a.body);
    assert_eq!(
        console.http("GET", "/api/me", Some(&op), None).await.status,
        401
    );
    console.login("otto", "new-password-1").await;
    let a = console
        .http("PUT", "/api/users/otto", Some(&admin), Some(json!({})))
        .await;
    assert_eq!(a.status, 400);
    let a = console
        .http(
            "PUT",
            "/api/users/nobody",
            Some(&admin),
            Some(json!({"role":"viewer"})),
        )
        .await;
    assert_eq!((a.status, a.code()), (404, "not_found".into()));

    // Never the last administrator.
    let a = console
        .http("DELETE", "/api/users/admin", Some(&admin), None)
        .await;
    assert_eq!((a.status, a.code()), (409, "conflict".into()), "{}", a.body);
    assert!(a.body.contains("last administrator"));
    let a = console
        .http(
            "PUT",
            "/api/users/admin",
            Some(&admin),
            Some(json!({"role":"operator"})),
        )
        .await;
    assert_eq!(a.status, 409);
    // With a second administrator the first may go.
    console
        .http(
            "PUT",
            "/api/users/otto",
            Some(&admin),
            Some(json!({"role":"admin"})),
        )
        .await;
    let a = console
        .http("DELETE", "/api/users/admin", Some(&admin), None)
        .await;
    assert_eq!(a.status, 200, "{}", a.body);
    assert_eq!(
        console
            .http("GET", "/api/me", Some(&admin), None)
            .await
            .status,
        401
    );
    let a = console.http("DELETE", "/api/users/admin", None, None).await;
    assert_eq!(a.status, 401);
    console.stop().await;
}

#[tokio::test]
async fn programs_are_stored_checked_and_only_operators_change_them() {
    let master = FakeMaster::start().await;
    let console = Console::start(master.addr, TOKEN).await;
    let op = console.login(ADMIN.0, ADMIN.1).await;
    // The assembly (2 joints) is known once the link is up.
    let mut b = console.browser_with(&op).await;
    b.wait_link_up().await;
    let viewer = console.user("vi", "viewer").await;
    let program = json!({"waypoints": [
        {"move": "move_j", "target": [0.1, 0.2], "speed": 0.5},
        {"move": "move_l", "target": {"position": [0.3, 0.0, 0.4], "rpy": [0.0, 0.0, 0.0]}, "speed": 0.05}
    ]});

    let a = console
        .http(
            "PUT",
            "/api/programs/pick%201",
            Some(&op),
            Some(program.clone()),
        )
        .await;
    assert_eq!(a.status, 201, "{}", a.body);
    assert_eq!(a.json()["waypoint_count"], 2);
    let a = console
        .http(
            "PUT",
            "/api/programs/pick%201",
            Some(&op),
            Some(program.clone()),
        )
        .await;
    assert_eq!(a.status, 200, "replacing: {}", a.body);

    let list = console
        .http("GET", "/api/programs", Some(&viewer), None)
        .await;
    assert_eq!(list.status, 200);
    let p = &list.json()["programs"][0];
    assert_eq!(
        (p["name"].clone(), p["waypoint_count"].clone()),
        (json!("pick 1"), json!(2))
    );
    assert_eq!(p["updated_by"], "admin");
    let got = console
        .http("GET", "/api/programs/pick%201", Some(&viewer), None)
        .await;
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
        let a = console
            .http("PUT", "/api/programs/bad", Some(&op), Some(body.clone()))
            .await;
        assert_eq!(a.status, 400, "{body}");
        assert!(a.body.contains(says), "{body}: {}", a.body);
    }
    let a = console
        .http(
            "PUT",
            "/api/programs/a%2Fb",
            Some(&op),
            Some(program.clone()),
        )
        .await;
    assert_eq!(a.status, 400, "{}", a.body);

    // A viewer reads but does not change.
    let a = console
        .http(
            "PUT",
            "/api/programs/v",
            Some(&viewer),
            Some(program.clone()),
        )
        .await;
    assert_eq!(a.status, 403);
    let a = console
        .http("DELETE", "/api/programs/pick%201", Some(&viewer), None)
        .await;
    assert_eq!(a.status, 403);
    assert_eq!(
        console
            .http("GET", "/api/programs", None, None)
            .await
            .status,
        401
    );

    let a = console
        .http("DELETE", "/api/programs/pick%201", Some(&op), None)
        .await;
    assert_eq!(a.status, 200);
    let a = console
        .http("GET", "/api/programs/pick%201", Some(&op), None)
        .await;
    assert_eq!((a.status, a.code()), (404, "not_found".into()));
    let a = console
        .http("DELETE", "/api/programs/pick%201", Some(&op), None)
        .await;
    assert_eq!(a.status, 404);

    // Running it is the run_program op over /ws, relayed like any other command.
    b.request(9, "run_program", json!({"waypoints": program["waypoints"]}))
        .await;
    let r = b.next_of("response").await;
    assert_eq!((r["id"].clone(), r["ok"].clone()), (json!(9), json!(true)));
    console.stop().await;
}
