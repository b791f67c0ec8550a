//! The simulator proxy against a real drive-sim on its own private virtual bus.

mod common;

use common::*;
use serde_json::json;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use upper_hmi::Config;

/// A drive-sim on loopback; stops when dropped.
struct DriveSim {
    base: String,
    _stop: oneshot::Sender<()>,
}

async fn drive_sim() -> DriveSim {
    let pid = std::process::id();
    let spec = format!(
        "udp://239.255.{}.{}:{}",
        100 + pid % 50,
        1 + pid % 200,
        45000 + pid % 4000
    );
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let (stop, stopped) = oneshot::channel::<()>();
    tokio::spawn(drive_sim::run_with_listener(
        drive_sim::Config::for_test(&spec).unwrap(),
        listener,
        async {
            let _ = stopped.await;
        },
    ));
    DriveSim { base, _stop: stop }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_panel_reaches_drive_sim_only_through_the_console_and_as_an_operator() {
    let sim = drive_sim().await;
    let master = FakeMaster::start().await;
    let mut config = Config::for_test(master.addr.to_string(), TOKEN);
    config.sim_url = Some(format!("{}/", sim.base));
    let console = Console::start_with(config).await;
    let op = console.login(ADMIN.0, ADMIN.1).await;
    let viewer = console.user("vi", "viewer").await;

    let a = console.get_as("/api/sim", &viewer).await;
    assert_eq!(a.json()["configured"], true);
    // drive-sim needs a moment to come up; the viewer may read its state.
    let state = eventually("drive-sim's state through the console", || async {
        let a = console.get_as("/api/sim/state", &viewer).await;
        if a.status == 200 {
            Ok(a.json())
        } else {
            Err(format!("{a:?}"))
        }
    })
    .await;
    assert_eq!(state["joints"].as_array().unwrap().len(), 6, "{state}");

    let force =
        json!({"link":"flange","force":[0.0,0.0,-5.0],"torque":[0.0,0.0,0.0],"duration_s":0.5});
    let a = console
        .post_as("/api/sim/force", &viewer, force.clone())
        .await;
    a.expect_error(403, "forbidden");
    assert_eq!(
        console
            .http("POST", "/api/sim/force", None, Some(force.clone()))
            .await
            .status,
        401
    );
    console
        .post_as("/api/sim/force", &op, force)
        .await
        .expect(200);

    let table = json!({"kind":"plane","point":[0.0,0.0,0.05],"normal":[0.0,0.0,1.0],"stiffness":20000.0,"damping":200.0});
    let a = console
        .post_as("/api/sim/obstacles", &op, table)
        .await
        .expect(200);
    let id = a.json()["id"].as_u64().expect("an obstacle id");
    let a = console
        .delete_as(&format!("/api/sim/obstacles/{id}"), &op)
        .await;
    assert!(a.status == 200 || a.status == 204, "{a:?}");
    // drive-sim's own refusal is passed through as it is.
    let a = console
        .delete_as(&format!("/api/sim/obstacles/{id}"), &op)
        .await
        .expect(404);
    assert!(a.body.contains("no obstacle"), "{}", a.body);
    console
        .delete_as("/api/sim/obstacles/..%2Fstate", &op)
        .await
        .expect(400);

    let a = console
        .post_as("/api/sim/faults", &op, json!({"joint":2,"kind":"melted"}))
        .await
        .expect(400);
    assert!(a.body.contains("error"), "{}", a.body);
    console
        .post_as("/api/sim/faults", &op, json!({"joint":2,"kind":"encoder"}))
        .await
        .expect(200);
    console.delete_as("/api/sim/faults", &op).await.expect(200);
    console
        .post_as(
            "/api/sim/payload",
            &op,
            json!({"mass_kg":1.0,"com":[0.0,0.0,0.05]}),
        )
        .await
        .expect(200);

    // Every state-changing call is in the audit log with its outcome.
    let log = console.get_as("/api/audit?limit=50", &op).await.json();
    let sims: Vec<_> = log["entries"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["kind"] == "sim")
        .collect();
    assert!(
        sims.iter()
            .any(|e| e["op"] == "POST /api/force" && e["ok"] == true),
        "{log}"
    );
    assert!(
        sims.iter()
            .any(|e| e["op"] == "POST /api/faults" && e["ok"] == false),
        "{log}"
    );
    console.stop().await;
}

#[tokio::test]
async fn without_a_simulator_the_panel_says_so_and_a_dead_one_is_a_502() {
    let (master, console) = master_and_console().await;
    let op = console.login(ADMIN.0, ADMIN.1).await;
    assert_eq!(
        console.get_as("/api/sim", &op).await.json()["configured"],
        false
    );
    for (method, path) in [("GET", "/api/sim/state"), ("DELETE", "/api/sim/faults")] {
        let a = console.http(method, path, Some(&op), None).await;
        assert_eq!((a.status, a.code()), (404, "not_found".into()), "{path}");
        assert!(a.body.contains("no simulator is configured"), "{}", a.body);
    }
    console.stop().await;

    let dead = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", dead.local_addr().unwrap());
    drop(dead);
    let mut config = Config::for_test(master.addr.to_string(), TOKEN);
    config.sim_url = Some(url);
    let console = Console::start_with(config).await;
    let op = console.login(ADMIN.0, ADMIN.1).await;
    let a = console.get_as("/api/sim/state", &op).await;
    let a = a.expect_error(502, "unavailable");
    assert!(a.body.contains("is drive-sim running"), "{}", a.body);
    console.stop().await;

    let mut config = Config::for_test(master.addr.to_string(), TOKEN);
    config.sim_url = Some("drive-sim:7300".into());
    let e = upper_hmi::Server::bind(config).await.unwrap_err();
    assert!(e.to_string().contains("MODARM_SIM_URL"), "{e}");
}
