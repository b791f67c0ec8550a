//! Login, sessions, the rate limit and the role checks, over real sockets.

mod common;

use common::*;
use serde_json::json;
use upper_hmi::{AdminPassword, Config, Server};

#[tokio::test]
async fn login_sets_a_safe_cookie_and_me_and_logout_follow_it() {
    let (_master, console) = master_and_console().await;
    assert_eq!(console.http("GET", "/api/me", None, None).await.status, 401);

    let a = console.try_login(ADMIN.0, ADMIN.1).await.expect(200);
    assert_eq!(a.json(), json!({"user": "admin", "role": "admin"}));
    let set = a.set_cookie.clone().unwrap();
    for part in [
        "modarm_session=",
        "HttpOnly",
        "SameSite=Strict",
        "Path=/",
        "Max-Age=",
    ] {
        assert!(set.contains(part), "{set}");
    }
    let cookie = set.split(';').next().unwrap().to_string();

    let me = console.get_as("/api/me", &cookie).await;
    assert_eq!(me.status, 200);
    assert_eq!(me.json(), json!({"user": "admin", "role": "admin"}));

    let out = console
        .http("POST", "/api/logout", Some(&cookie), None)
        .await;
    assert_eq!(out.status, 200);
    assert!(out.set_cookie.unwrap().contains("Max-Age=0"));
    let me = console.get_as("/api/me", &cookie).await;
    assert_eq!(me.status, 401);
    assert_eq!(me.code(), "unauthorized");
    // A made-up token is no session either.
    let me = console.get_as("/api/me", "modarm_session=00ff").await;
    assert_eq!(me.status, 401);
    console.stop().await;
}

#[tokio::test]
async fn a_wrong_user_and_a_wrong_password_get_the_same_401() {
    let (_master, console) = master_and_console().await;
    let wrong_pw = console.try_login("admin", "not-it-at-all").await;
    let wrong_user = console.try_login("nobody", ADMIN.1).await;
    for a in [&wrong_pw, &wrong_user] {
        assert_eq!(a.status, 401, "{}", a.body);
        assert_eq!(a.code(), "unauthorized");
        assert!(a.set_cookie.is_none());
    }
    assert_eq!(
        wrong_pw.json()["error"]["message"],
        wrong_user.json()["error"]["message"]
    );
    // A body that is not the login shape says what to send.
    let bad = console
        .http("POST", "/api/login", None, Some(json!({"name": "admin"})))
        .await;
    assert_eq!(bad.status, 400);
    assert_eq!(bad.code(), "bad_request");
    assert!(bad.body.contains("password"), "{}", bad.body);
    console.stop().await;
}

#[tokio::test]
async fn five_failures_a_minute_lock_the_address_out_with_retry_after() {
    let (_master, console) = master_and_console().await;
    let wrong = json!({"user": "admin", "password": "wrong-password"});
    for i in 0..5 {
        let a = console
            .http("POST", "/api/login", None, Some(wrong.clone()))
            .await;
        assert_eq!(a.status, 401, "failure {i}: {}", a.body);
    }
    // The sixth try is refused before the password is looked at, even the right one.
    let a = console.try_login(ADMIN.0, ADMIN.1).await.expect(429);
    assert_eq!(a.code(), "rate_limited");
    let secs: u64 = a.retry_after.clone().expect("Retry-After").parse().unwrap();
    assert!((1..=60).contains(&secs), "Retry-After {secs}");
    assert!(a.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("wait"));
    console.stop().await;
}

#[tokio::test]
async fn the_websocket_needs_a_session_and_the_consoles_origin() {
    let (_master, console) = master_and_console().await;
    let origin = format!("http://{}", console.addr);
    assert_eq!(console.ws(None, Some(&origin)).await.err(), Some(401));
    assert_eq!(
        console
            .ws(Some("modarm_session=forged"), Some(&origin))
            .await
            .err(),
        Some(401)
    );
    let cookie = console.login(ADMIN.0, ADMIN.1).await;
    assert_eq!(
        console
            .ws(Some(&cookie), Some("http://evil.example"))
            .await
            .err(),
        Some(403)
    );
    assert_eq!(console.ws(Some(&cookie), None).await.err(), Some(403));

    let mut b = console.browser_with(&cookie).await;
    let w = b.next().await.unwrap();
    assert_eq!(w["type"], "welcome");
    assert_eq!(
        (w["user"].clone(), w["role"].clone()),
        (json!("admin"), json!("admin"))
    );
    console.stop().await;
}

#[tokio::test]
async fn a_viewer_reads_and_may_stop_but_its_other_commands_never_reach_the_master() {
    let (mut master, console) = master_and_console().await;
    let viewer = console.user("vera", "viewer").await;
    let mut b = console.browser_with(&viewer).await;
    let w = b.next().await.unwrap();
    assert_eq!(
        (w["user"].clone(), w["role"].clone()),
        (json!("vera"), json!("viewer"))
    );
    b.wait_link_up().await;

    for (id, op, args) in [
        (1, "move_j", json!({"target": [0.0, 0.0]})),
        (2, "enable", json!({})),
        (3, "estop_release", json!({})),
    ] {
        b.request(id, op, args).await;
        let r = b.next_of("response").await;
        assert_eq!(r["id"], id);
        assert_eq!(r["ok"], false);
        assert_eq!(r["error"]["code"], "unauthorized", "{r}");
        assert!(
            r["error"]["message"].as_str().unwrap().contains("viewer"),
            "{r}"
        );
    }
    // A read-only request goes through; it is the first request the master sees.
    b.request(4, "fk", json!({"joints": [0.0, 0.0]})).await;
    let (_, seen) = master.next_request().await;
    assert_eq!(seen.op, "fk");
    assert_eq!(b.next_of("response").await["ok"], true);
    // The emergency stop works from every station, a viewer's included.
    b.request(5, "estop", json!({})).await;
    let (_, seen) = master.next_request().await;
    assert_eq!(seen.op, "estop");
    assert_eq!(b.next_of("response").await["ok"], true);
    console.stop().await;
}

#[tokio::test]
async fn a_logout_stops_commands_on_an_open_socket() {
    let (_master, console) = master_and_console().await;
    let cookie = console.login(ADMIN.0, ADMIN.1).await;
    let mut b = console.browser_with(&cookie).await;
    b.wait_link_up().await;
    console
        .http("POST", "/api/logout", Some(&cookie), None)
        .await;
    b.request(1, "enable", json!({})).await;
    let r = b.next_of("response").await;
    assert_eq!(r["error"]["code"], "unauthorized", "{r}");
    assert!(r["error"]["message"]
        .as_str()
        .unwrap()
        .contains("log in again"));
    console.stop().await;
}

#[tokio::test]
async fn a_console_without_an_administrator_needs_the_admin_password() {
    let mut config = Config::for_test("127.0.0.1:7100", TOKEN);
    config.admin_password = None;
    let e = Server::bind(config.clone()).await.unwrap_err();
    assert!(e.to_string().contains("MODARM_ADMIN_PASSWORD"), "{e}");

    // Once the administrator exists, a restart needs no password, and a new
    // password in the environment does not replace the stored one.
    config.admin_password = Some(AdminPassword("first-password".into()));
    let master = FakeMaster::start().await;
    config.master = master.addr.to_string();
    let console = Console::start_with(config.clone()).await;
    console.login("admin", "first-password").await;
    console.stop_keeping_data().await;
    config.admin_password = Some(AdminPassword("second-password".into()));
    let console = Console::start_with(config).await;
    console.login("admin", "first-password").await;
    let a = console.try_login("admin", "second-password").await;
    assert_eq!(a.status, 401);
    console.stop().await;
}
