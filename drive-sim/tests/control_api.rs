//! The control API of DESIGN.md §2.4 over HTTP, with its effects seen on a private CAN bus.

use std::time::Duration;

use canbus::Bus;
use proto::canopen::{emcy_code, CanFrame, Cob, Emcy, SdoRequest, SdoResponse};
use proto::sim::{ApiError, ObstacleEntry, PlantState};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::time::{timeout, Instant};

async fn expect<T>(bus: &Bus, within: Duration, mut pick: impl FnMut(&CanFrame) -> Option<T>) -> T {
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let frame = timeout(left, bus.recv())
            .await
            .expect("frame did not arrive in time")
            .expect("bus receive");
        if let Some(t) = pick(&frame) {
            return t;
        }
    }
}

async fn http(method: &'static str, url: String, body: Option<&'static str>) -> (u16, String) {
    tokio::task::spawn_blocking(move || {
        let agent = ureq::Agent::new_with_config(
            ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build(),
        );
        let result = match method {
            "GET" => agent.get(&url).call(),
            "DELETE" => agent.delete(&url).call(),
            _ => agent
                .post(&url)
                .header("content-type", "application/json")
                .send(body.unwrap_or("")),
        };
        let mut r = result.expect("http request");
        let status = r.status().as_u16();
        (status, r.body_mut().read_to_string().unwrap_or_default())
    })
    .await
    .unwrap()
}

async fn state(base: &str) -> PlantState {
    let (status, body) = http("GET", format!("{base}/api/state"), None).await;
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

fn error_of(body: &str) -> String {
    serde_json::from_str::<ApiError>(body).unwrap().error
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn faults_forces_obstacles_and_payload_through_the_api() {
    let spec = "udp://239.255.74.21:47123";
    let bus = Bus::open(&spec.parse().unwrap()).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let (stop, stopped) = oneshot::channel::<()>();
    let service = tokio::spawn(drive_sim::run_with_listener(
        drive_sim::Config::for_test(spec).unwrap(),
        listener,
        async {
            let _ = stopped.await;
        },
    ));
    expect(&bus, Duration::from_secs(5), |f| {
        (Cob::of(f) == Cob::Heartbeat(6) && f.payload() == [0]).then_some(())
    })
    .await;

    // Power loss on joint 3: EMCY 0x3220, the drive faults, the brake holds.
    let (status, body) = http(
        "POST",
        format!("{base}/api/faults"),
        Some(r#"{"joint":3,"kind":"power_loss"}"#),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let code = expect(&bus, Duration::from_secs(2), |f| {
        (Cob::of(f) == Cob::Emcy(3)).then(|| Emcy::decode(f).unwrap().error_code)
    })
    .await;
    assert_eq!(code, emcy_code::UNDERVOLTAGE);
    let s = state(&base).await;
    assert_eq!(s.joints[2].drive_state, "fault");
    assert_eq!(s.joints[2].fault.as_deref(), Some("power_loss"));
    assert!(s.joints[2].brake_engaged);
    assert_eq!(s.joints[1].drive_state, "switch_on_disabled");
    assert_eq!(s.faults.len(), 1);

    // A rate fault, and bad ones refused without a change.
    let (status, _) = http(
        "POST",
        format!("{base}/api/faults"),
        Some(r#"{"kind":"can_corrupt","rate":0.0}"#),
    )
    .await;
    assert_eq!(status, 200);
    for bad in [
        r#"{"joint":0,"kind":"encoder"}"#,
        r#"{"joint":2,"kind":"can_drop","rate":-0.1}"#,
        r#"{"joint":2,"kind":"melted"}"#,
        r#"{"kind":"overtemperature"}"#,
    ] {
        let (status, body) = http("POST", format!("{base}/api/faults"), Some(bad)).await;
        assert_eq!(status, 400, "{bad}");
        assert!(!error_of(&body).is_empty());
    }
    assert_eq!(state(&base).await.faults.len(), 2);

    // Clearing the faults leaves the drive faulted until the master resets it.
    let (status, _) = http("DELETE", format!("{base}/api/faults"), None).await;
    assert_eq!(status, 200);
    let s = state(&base).await;
    assert!(s.faults.is_empty());
    assert_eq!(s.joints[2].drive_state, "fault");
    let reset = SdoRequest::Download {
        index: 0x6040,
        sub: 0,
        data: vec![0x80, 0x00],
    };
    bus.send(&reset.frame(3).unwrap()).await.unwrap();
    let r = expect(&bus, Duration::from_secs(2), |f| {
        (Cob::of(f) == Cob::SdoTx(3)).then(|| SdoResponse::decode(f).unwrap())
    })
    .await;
    assert_eq!(
        r,
        SdoResponse::Download {
            index: 0x6040,
            sub: 0
        }
    );
    let s = state(&base).await;
    assert_eq!(s.joints[2].drive_state, "switch_on_disabled");
    assert_eq!(s.joints[2].fault, None);

    // A silent drive stops talking; the others go on.
    let (status, _) = http(
        "POST",
        format!("{base}/api/faults"),
        Some(r#"{"joint":4,"kind":"silent"}"#),
    )
    .await;
    assert_eq!(status, 200);
    let mut heard = std::collections::HashSet::new();
    let until = Instant::now() + Duration::from_millis(1000);
    while let Ok(Ok(f)) = timeout(until.saturating_duration_since(Instant::now()), bus.recv()).await
    {
        if let Cob::Heartbeat(n) = Cob::of(&f) {
            heard.insert(n);
        }
    }
    assert!(heard.contains(&5), "{heard:?}");
    assert!(!heard.contains(&4), "{heard:?}");
    assert_eq!(
        http("DELETE", format!("{base}/api/faults"), None).await.0,
        200
    );
    expect(&bus, Duration::from_secs(1), |f| {
        (Cob::of(f) == Cob::Heartbeat(4)).then_some(())
    })
    .await;

    // Payload.
    let (status, _) = http(
        "POST",
        format!("{base}/api/payload"),
        Some(r#"{"mass_kg":2.0,"com":[0,0,0.05]}"#),
    )
    .await;
    assert_eq!(status, 200);
    let (status, body) = http(
        "POST",
        format!("{base}/api/payload"),
        Some(r#"{"mass_kg":-1,"com":[0,0,0]}"#),
    )
    .await;
    assert_eq!(status, 400);
    assert!(error_of(&body).contains("mass_kg"));
    assert_eq!(state(&base).await.payload.mass_kg, 2.0);

    // Obstacles.
    let (status, body) = http(
        "POST",
        format!("{base}/api/obstacles"),
        Some(
            r#"{"kind":"plane","point":[0,0,-1],"normal":[0,0,1],"stiffness":20000,"damping":200}"#,
        ),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let entry: ObstacleEntry = serde_json::from_str(&body).unwrap();
    assert_eq!(state(&base).await.obstacles, vec![entry.clone()]);
    let (status, _) = http(
        "POST",
        format!("{base}/api/obstacles"),
        Some(r#"{"kind":"box","center":[0,0,0],"half_extents":[0,1,1],"stiffness":1,"damping":0}"#),
    )
    .await;
    assert_eq!(status, 400);
    let url = format!("{base}/api/obstacles/{}", entry.id);
    assert_eq!(http("DELETE", url.clone(), None).await.0, 204);
    assert_eq!(http("DELETE", url, None).await.0, 404);

    // Forces act for their duration and then expire.
    let (status, _) = http(
        "POST",
        format!("{base}/api/force"),
        Some(r#"{"link":"flange","force":[0,0,-5],"torque":[0,0,0],"duration_s":0.2}"#),
    )
    .await;
    assert_eq!(status, 200);
    assert_eq!(state(&base).await.forces.len(), 1);
    let (status, body) = http(
        "POST",
        format!("{base}/api/force"),
        Some(r#"{"link":"flange","force":[0,0,-5],"duration_s":-1}"#),
    )
    .await;
    assert_eq!(status, 400);
    assert!(error_of(&body).contains("duration_s"));
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert!(state(&base).await.forces.is_empty());

    stop.send(()).unwrap();
    timeout(Duration::from_secs(5), service)
        .await
        .expect("drive-sim stops promptly")
        .unwrap()
        .unwrap();
}
