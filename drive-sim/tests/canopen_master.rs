//! drive-sim against a minimal CANopen master on a private virtual bus, and its control API over HTTP.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use canbus::Bus;
use proto::canopen::{
    counts_to_rad, emcy_code, rad_to_counts, sdo_abort, sync_frame, CanFrame, Cia402State, Cob,
    Emcy, NmtCommand, NmtState, Rpdo1, SdoRequest, SdoResponse, Statusword, Tpdo1,
};
use proto::sim::{ApiError, PlantState};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::time::{timeout, Instant};

/// Waits for the first frame `pick` accepts.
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

/// One SDO exchange with `node`.
async fn sdo(bus: &Bus, node: u8, request: SdoRequest) -> SdoResponse {
    bus.send(&request.frame(node).unwrap()).await.unwrap();
    expect(bus, Duration::from_secs(2), |f| {
        (Cob::of(f) == Cob::SdoTx(node)).then(|| SdoResponse::decode(f).unwrap())
    })
    .await
}

/// A segmented (or expedited) upload of a whole value.
async fn upload(bus: &Bus, node: u8, index: u16, sub: u8) -> Result<Vec<u8>, u32> {
    match sdo(bus, node, SdoRequest::Upload { index, sub }).await {
        SdoResponse::Upload { data, .. } => Ok(data),
        SdoResponse::Abort { code, .. } => Err(code),
        SdoResponse::UploadInitiate { size, .. } => {
            let mut data = Vec::new();
            let mut toggle = false;
            loop {
                match sdo(bus, node, SdoRequest::UploadSegment { toggle }).await {
                    SdoResponse::UploadSegment {
                        toggle: t,
                        data: d,
                        last,
                    } => {
                        assert_eq!(t, toggle);
                        data.extend(d);
                        toggle = !toggle;
                        if last {
                            break;
                        }
                    }
                    other => panic!("unexpected {other:?}"),
                }
            }
            assert_eq!(data.len(), size as usize);
            Ok(data)
        }
        other => panic!("unexpected {other:?}"),
    }
}

/// What the cyclic master sends and what it has seen.
#[derive(Default)]
struct Cyclic {
    /// Controlword for every node.
    controlword: u16,
    /// Target per node, counts.
    targets: Vec<i32>,
    /// Whether SYNC and RPDO1 go out (heartbeats always do).
    pdos: bool,
    /// Last TPDO1 per node.
    tpdo: HashMap<u8, Tpdo1>,
    /// EMCYs seen: (node, code).
    emcy: Vec<(u8, u16)>,
}

fn http(agent: &ureq::Agent, method: &str, url: &str, body: Option<&str>) -> (u16, String) {
    let result = match (method, body) {
        ("GET", _) => agent.get(url).call(),
        ("DELETE", _) => agent.delete(url).call(),
        (_, b) => agent
            .post(url)
            .header("content-type", "application/json")
            .send(b.unwrap_or("")),
    };
    let mut r = result.expect("http request");
    let status = r.status().as_u16();
    (status, r.body_mut().read_to_string().unwrap_or_default())
}

async fn http_async(
    method: &'static str,
    url: String,
    body: Option<&'static str>,
) -> (u16, String) {
    tokio::task::spawn_blocking(move || {
        let agent = ureq::Agent::new_with_config(
            ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build(),
        );
        http(&agent, method, &url, body)
    })
    .await
    .unwrap()
}

async fn plant_state(base: &str) -> PlantState {
    let (status, body) = http_async("GET", format!("{base}/api/state"), None).await;
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_canopen_master_boots_enables_moves_and_trips_the_drives() {
    let spec = "udp://239.255.74.21:47121";
    let master = Bus::open(&spec.parse().unwrap()).unwrap();
    let mut config = drive_sim::Config::for_test(spec).unwrap();
    // The machine running the tests is shared and loaded: this test master
    // can stall for longer than a real one, so its drives get a longer
    // watchdog. What is tested is that the watchdog trips, not its 20 ms.
    config.rpdo_timeout_ms = 200;
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let (stop, stopped) = oneshot::channel::<()>();
    let service = tokio::spawn(drive_sim::run_with_listener(config, listener, async {
        let _ = stopped.await;
    }));

    // Boot-ups of all six nodes.
    let mut booted = [false; 6];
    while !booted.iter().all(|b| *b) {
        let node = expect(&master, Duration::from_secs(5), |f| match Cob::of(f) {
            Cob::Heartbeat(n) if (1..=6).contains(&n) && f.payload() == [0] => Some(n),
            _ => None,
        })
        .await;
        booted[usize::from(node) - 1] = true;
    }

    // Identity by SDO, a segmented read of the device name, a bad object.
    let le32 = |d: Vec<u8>| u32::from_le_bytes(d.try_into().unwrap());
    assert_eq!(
        le32(upload(&master, 1, 0x1000, 0).await.unwrap()),
        0x0002_0192
    );
    assert_eq!(
        le32(upload(&master, 1, 0x1018, 1).await.unwrap()),
        0x004D_4152
    );
    assert_eq!(le32(upload(&master, 1, 0x1018, 2).await.unwrap()), 110);
    assert_eq!(le32(upload(&master, 6, 0x1018, 2).await.unwrap()), 70);
    assert_eq!(
        upload(&master, 3, 0x2000, 2).await.unwrap(),
        90u16.to_le_bytes()
    );
    let name = String::from_utf8(upload(&master, 2, 0x1008, 0).await.unwrap()).unwrap();
    assert!(name.starts_with("modarm J110 "), "{name:?}");
    assert!(name.len() > 4, "a segmented transfer");
    assert_eq!(
        upload(&master, 1, 0x1234, 0).await,
        Err(sdo_abort::NO_OBJECT)
    );

    // A longer heartbeat consumer time, written by SDO, for the same reason.
    for node in 1..=6 {
        let consumer = (127u32 << 16) | 1000;
        let r = sdo(
            &master,
            node,
            SdoRequest::Download {
                index: 0x1016,
                sub: 1,
                data: consumer.to_le_bytes().to_vec(),
            },
        )
        .await;
        assert_eq!(
            r,
            SdoResponse::Download {
                index: 0x1016,
                sub: 1
            }
        );
    }

    // Operational, and the cycle: SYNC every 2 ms with RPDO1s, heartbeat every 100 ms.
    master.send(&NmtCommand::Start.frame(0)).await.unwrap();
    let start: Vec<i32> = {
        let s = plant_state(&base).await;
        s.joints.iter().map(|j| rad_to_counts(j.q)).collect()
    };
    let cyclic = Arc::new(Mutex::new(Cyclic {
        controlword: 0x06,
        targets: start.clone(),
        pdos: true,
        ..Cyclic::default()
    }));
    let sender = {
        let (bus, cyclic) = (master.clone(), Arc::clone(&cyclic));
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(2));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
            for n in 0u64.. {
                tick.tick().await;
                if n % 50 == 0 {
                    bus.send(&NmtState::Operational.heartbeat(127))
                        .await
                        .unwrap();
                }
                let (pdos, cw, targets) = {
                    let c = cyclic.lock().unwrap();
                    (c.pdos, c.controlword, c.targets.clone())
                };
                if !pdos {
                    continue;
                }
                for (i, t) in targets.iter().enumerate() {
                    let rpdo = Rpdo1 {
                        controlword: cw,
                        target_position: *t,
                    };
                    bus.send(&rpdo.frame(i as u8 + 1)).await.unwrap();
                }
                bus.send(&sync_frame()).await.unwrap();
            }
        })
    };
    let listener_task = {
        let (bus, cyclic) = (master.clone(), Arc::clone(&cyclic));
        tokio::spawn(async move {
            while let Ok(f) = bus.recv().await {
                let mut c = cyclic.lock().unwrap();
                match Cob::of(&f) {
                    Cob::Tpdo1(n) => {
                        c.tpdo.insert(n, Tpdo1::decode(&f).unwrap());
                    }
                    Cob::Emcy(n) => c.emcy.push((n, Emcy::decode(&f).unwrap().error_code)),
                    _ => {}
                }
            }
        })
    };
    let wait_for = |what: &'static str, pred: Box<dyn Fn(&Cyclic) -> bool + Send>| {
        let cyclic = Arc::clone(&cyclic);
        async move {
            let deadline = Instant::now() + Duration::from_secs(5);
            while !pred(&cyclic.lock().unwrap()) {
                assert!(
                    Instant::now() < deadline,
                    "timed out waiting for {what}: emcy {:?}",
                    cyclic.lock().unwrap().emcy
                );
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        }
    };
    let all_in = |state: Cia402State| {
        Box::new(move |c: &Cyclic| {
            c.tpdo.len() == 6
                && c.tpdo
                    .values()
                    .all(|t| Statusword(t.statusword).state() == state)
        }) as Box<dyn Fn(&Cyclic) -> bool + Send>
    };
    wait_for("ready to switch on", all_in(Cia402State::ReadyToSwitchOn)).await;
    cyclic.lock().unwrap().controlword = 0x07;
    wait_for("switched on", all_in(Cia402State::SwitchedOn)).await;
    cyclic.lock().unwrap().controlword = 0x0F;
    wait_for("operation enabled", all_in(Cia402State::OperationEnabled)).await;

    // A target 0.1 rad away on joint 2, reached and held.
    let goal = start[1] + rad_to_counts(0.1);
    for k in 1..=100 {
        cyclic.lock().unwrap().targets[1] = start[1] + (goal - start[1]) * k / 100;
        tokio::time::sleep(Duration::from_millis(4)).await;
    }
    wait_for(
        "joint 2 at its target",
        Box::new(move |c: &Cyclic| {
            c.tpdo
                .get(&2)
                .is_some_and(|t| (t.position_actual - goal).abs() <= 8)
        }),
    )
    .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let s = plant_state(&base).await;
    assert!(
        (s.joints[1].q - counts_to_rad(goal)).abs() < 1e-4,
        "joint 2 at {} for {}",
        s.joints[1].q,
        counts_to_rad(goal)
    );
    assert!(s
        .joints
        .iter()
        .all(|j| j.drive_state == "operation_enabled" && !j.brake_engaged));
    assert_eq!(s.joints[0].nmt_state, "operational");

    // A bad fault request is a 400 that says why, and changes nothing.
    let (status, body) = http_async(
        "POST",
        format!("{base}/api/faults"),
        Some(r#"{"joint":9,"kind":"encoder"}"#),
    )
    .await;
    assert_eq!(status, 400);
    let e: ApiError = serde_json::from_str(&body).unwrap();
    assert!(e.error.contains("joint 9"), "{}", e.error);
    let (status, _) = http_async(
        "POST",
        format!("{base}/api/faults"),
        Some(r#"{"kind":"can_drop","rate":2}"#),
    )
    .await;
    assert_eq!(status, 400);
    let (status, _) = http_async("POST", format!("{base}/api/faults"), Some("{not json")).await;
    assert_eq!(status, 400);
    let s = plant_state(&base).await;
    assert!(s.faults.is_empty());
    assert!(s
        .joints
        .iter()
        .all(|j| j.drive_state == "operation_enabled"));

    // Health and metrics.
    let (status, body) = http_async("GET", format!("{base}/healthz"), None).await;
    assert_eq!(status, 200, "{body}");
    assert!(body.contains("\"ok\""));
    let (_, metrics) = http_async("GET", format!("{base}/metrics"), None).await;
    let steps: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("modarm_drive_sim_plant_steps_total "))
        .expect("plant steps metric")
        .parse()
        .unwrap();
    assert!(steps > 1000, "{steps} steps");

    // The watchdog: SYNC and RPDO1 stop; every drive quick stops, sends EMCY 0x8250 and brakes.
    cyclic.lock().unwrap().pdos = false;
    let emcy_all =
        Box::new(|c: &Cyclic| (1..=6).all(|n| c.emcy.contains(&(n, emcy_code::RPDO_TIMEOUT))));
    wait_for("rpdo timeout emcy from every node", emcy_all).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let s = plant_state(&base).await;
    for j in &s.joints {
        assert_eq!(j.drive_state, "quick_stop_active", "node {}", j.node);
        assert!(j.brake_engaged, "node {} brake", j.node);
        assert_eq!(j.fault.as_deref(), Some("rpdo_timeout"));
    }
    // SYNCs come back with enable still asked for: nothing resumes by itself.
    cyclic.lock().unwrap().pdos = true;
    tokio::time::sleep(Duration::from_millis(100)).await;
    let s = plant_state(&base).await;
    assert!(s
        .joints
        .iter()
        .all(|j| j.drive_state == "quick_stop_active"));

    sender.abort();
    listener_task.abort();
    stop.send(()).unwrap();
    timeout(Duration::from_secs(5), service)
        .await
        .expect("drive-sim stops promptly")
        .unwrap()
        .expect("drive-sim ran cleanly");
}

#[tokio::test]
async fn a_taken_port_is_a_clear_error() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut config = drive_sim::Config::for_test("udp://239.255.74.21:47122").unwrap();
    config.http = taken.local_addr().unwrap();
    let e = drive_sim::run(config, std::future::pending())
        .await
        .unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("drive-sim cannot listen on"), "{msg}");
    assert!(msg.contains("MODARM_DRIVE_SIM_HTTP"), "{msg}");
}
