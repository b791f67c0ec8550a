//! motion-ctrl as a service: boot over a private virtual bus with test drives, the Modbus map and its exceptions, enable, the watchdog, a wrong module.

mod common;

use common::{modules_of, read_feedback, wait_feedback, wait_for, Running, TestDrives, TestMaster};
use proto::canopen::{counts_to_rad, rad_to_counts, Cia402State, Statusword};
use proto::modbus::{feedback, to_micro, CommandWord, FaultCode, StatusWord};
use tokio_modbus::prelude::*;

async fn booted(spec: &str) -> (TestDrives, Running) {
    let drives = TestDrives::start(spec, modules_of("paper-6dof"));
    let mc = Running::start(spec, "paper-6dof").await;
    wait_for(10, "health ok", || async {
        let (code, body) = mc.health().await;
        (code == 200 && body["status"] == "ok").then_some(())
    })
    .await;
    (drives, mc)
}

/// Has `master` enable the drives (hold mode, target 0) and waits until all are enabled.
async fn enable(master: &TestMaster) {
    master.set(CommandWord::ENABLE, 0, 0);
    wait_for(5, "all drives enabled", || async {
        master
            .feedback()
            .filter(|f| f.status.has(StatusWord::ALL_ENABLED))
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn boot_reaches_bus_ok_and_reports_it() {
    let spec = "udp://239.255.74.31:47131";
    let (_drives, mc) = booted(spec).await;
    let (_, body) = mc.health().await;
    assert_eq!(body["service"], "motion-ctrl");
    let mut ctx = mc.modbus().await;
    let fb = wait_feedback(&mut ctx, 5, "bus ok in the feedback", |fb| {
        fb.status.has(StatusWord::BUS_OK)
    })
    .await;
    assert_eq!(fb.joints_found, 6);
    assert_eq!(fb.fault, 0);
    assert!(fb.status.has(StatusWord::BRAKES_ENGAGED));
    // The load window (50 cycles) must have moved past the boot's SDO burst.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let load = read_feedback(&mut ctx).await.bus_load;
    // 6 joints at 2 ms is about 70 % of 1 Mbit/s; a late cycle on a busy machine adds a little.
    assert!((400..1000).contains(&load), "bus load {load} per mille");
    // The test drives start at 1000 × node id counts.
    for j in 0..6 {
        let want = to_micro(counts_to_rad(1000 * (j as i32 + 1)));
        assert_eq!(fb.joints[j].position, want, "joint {j}");
        assert_eq!(
            Statusword(fb.joints[j].drive_status).state(),
            Cia402State::ReadyToSwitchOn
        );
        assert_eq!(fb.joints[j].torque, 50 * 40_000 / 1000);
    }
    let (code, metrics) = mc.get("/metrics").await;
    assert_eq!(code, 200);
    let text = metrics.as_str().unwrap();
    assert!(text.contains("modarm_motion_ctrl_cycles_total"), "{text}");
    assert!(text.contains("modarm_motion_ctrl_deadline_misses_total"));
    assert!(text.contains("modarm_motion_ctrl_period_jitter_seconds_bucket"));
    // The quantiles are there (their values depend on the machine: no timing asserts).
    let value = |name: &str| -> f64 {
        let line = text
            .lines()
            .find(|l| l.starts_with(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name} missing in {text}"));
        line.split(' ').nth(1).unwrap().parse().unwrap()
    };
    for q in ["p50", "p99", "p999"] {
        value(&format!("modarm_motion_ctrl_period_jitter_{q}_seconds"));
        value(&format!("modarm_motion_ctrl_lateness_{q}_seconds"));
    }
    assert!(value("modarm_motion_ctrl_cycles_total") > 10.0);
    assert_eq!(value("modarm_motion_ctrl_setpoint_limited_total"), 0.0);
    mc.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_answers_fc23_and_refuses_bad_requests() {
    let spec = "udp://239.255.74.32:47132";
    let (_drives, mc) = booted(spec).await;
    let mut ctx = mc.modbus().await;
    // One FC23 writes the setpoints and reads the feedback mirror.
    let regs = common::setpoints(0, 0, 77, 6, 0);
    let fb = ctx
        .read_write_multiple_registers(feedback::MIRROR_BASE, feedback::LEN, 0, &regs)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(fb.len(), feedback::LEN as usize);
    assert!(StatusWord(fb[0]).has(StatusWord::BUS_OK));
    assert_eq!(
        ctx.read_holding_registers(2, 1).await.unwrap().unwrap(),
        vec![77]
    );
    wait_feedback(&mut ctx, 2, "sequence accepted", |fb| {
        fb.last_sequence == 77
    })
    .await;
    // Outside the map: exception 02.
    assert_eq!(
        ctx.read_holding_registers(42, 1).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress)
    );
    assert_eq!(
        ctx.read_input_registers(70, 10).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress)
    );
    // The feedback block is read-only: exception 02.
    assert_eq!(
        ctx.write_single_register(1000, 1).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress)
    );
    // Mode 2 does not exist: exception 03, and nothing changed.
    assert_eq!(
        ctx.write_single_register(1, 2).await.unwrap(),
        Err(ExceptionCode::IllegalDataValue)
    );
    assert_eq!(
        ctx.read_holding_registers(1, 1).await.unwrap().unwrap(),
        vec![0]
    );
    // Unsupported function: exception 01; the connection stays up.
    assert_eq!(
        ctx.read_coils(0, 1).await.unwrap(),
        Err(ExceptionCode::IllegalFunction)
    );
    assert_eq!(
        ctx.read_holding_registers(3, 1).await.unwrap().unwrap(),
        vec![6]
    );
    let (_, metrics) = mc.get("/metrics").await;
    assert!(
        metrics
            .as_str()
            .unwrap()
            .contains("modarm_motion_ctrl_modbus_exceptions_total 5"),
        "{metrics}"
    );
    // A second client reads freely, but its writes get exception 06 while
    // the first holds the setpoint block; a bad request still gets its own 02/03.
    let mut other = mc.modbus().await;
    assert_eq!(
        other.read_holding_registers(2, 1).await.unwrap().unwrap(),
        vec![77]
    );
    assert_eq!(
        other.write_single_register(2, 78).await.unwrap(),
        Err(ExceptionCode::ServerDeviceBusy)
    );
    assert_eq!(
        other
            .read_write_multiple_registers(feedback::MIRROR_BASE, feedback::LEN, 0, &regs)
            .await
            .unwrap(),
        Err(ExceptionCode::ServerDeviceBusy)
    );
    assert_eq!(
        other.write_single_register(1, 2).await.unwrap(),
        Err(ExceptionCode::IllegalDataValue)
    );
    assert_eq!(
        ctx.read_holding_registers(2, 1).await.unwrap().unwrap(),
        vec![77],
        "the refused writes changed nothing"
    );
    // The holder disconnects: the block is free at once.
    ctx.disconnect().await.unwrap();
    drop(ctx);
    // Closing is seen by the server a moment later; until then it answers 06.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    loop {
        match other.write_single_register(2, 79).await.unwrap() {
            Ok(()) => break,
            Err(ExceptionCode::ServerDeviceBusy) => {
                assert!(
                    std::time::Instant::now() < deadline,
                    "the holder's disconnect did not free the block within 5 s"
                );
                tokio::time::sleep(std::time::Duration::from_millis(10)).await;
            }
            Err(e) => panic!("unexpected exception {e:?}"),
        }
    }
    assert_eq!(
        other.read_holding_registers(2, 1).await.unwrap().unwrap(),
        vec![79]
    );
    let (_, metrics) = mc.get("/metrics").await;
    let busy: f64 = metrics
        .as_str()
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("modarm_motion_ctrl_modbus_busy_total "))
        .expect("the busy counter is exported")
        .parse()
        .unwrap();
    assert!(busy >= 2.0, "{busy} writes refused as busy");
    mc.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn enable_walks_the_drives_and_a_silent_master_trips_the_watchdog() {
    let spec = "udp://239.255.74.33:47133";
    let (_drives, mc) = booted(spec).await;
    let master = TestMaster::start(mc.modbus().await, 6);
    let start_pos = to_micro(counts_to_rad(1000));
    master.set(0, 0, start_pos);
    wait_for(2, "the master's first exchange", || async {
        master.feedback()
    })
    .await;
    master.set(CommandWord::ENABLE, 0, start_pos);
    let fb = wait_for(5, "all drives enabled", || async {
        master
            .feedback()
            .filter(|f| f.status.has(StatusWord::ALL_ENABLED))
    })
    .await;
    assert!(!fb.status.has(StatusWord::BRAKES_ENGAGED));
    for j in 0..6 {
        assert_eq!(
            Statusword(fb.joints[j].drive_status).state(),
            Cia402State::OperationEnabled
        );
    }
    // Cyclic position: joint 0 follows the master's target.
    master.set(CommandWord::ENABLE, 1, 100_000);
    let fb = wait_for(5, "joint 0 at 0.1 rad", || async {
        master
            .feedback()
            .filter(|f| f.joints[0].position == to_micro(counts_to_rad(rad_to_counts(0.1))))
    })
    .await;
    assert_eq!(fb.fault, 0);

    // The master goes silent: its sequence stops changing while the drives are enabled.
    master.stop();
    let mut ctx = mc.modbus().await;
    let fb = wait_feedback(&mut ctx, 2, "the master watchdog", |fb| {
        fb.status.has(StatusWord::WATCHDOG)
    })
    .await;
    assert_eq!(fb.fault, FaultCode::MasterWatchdog as u16);
    assert!(fb.status.has(StatusWord::QUICK_STOP));
    let fb = wait_feedback(&mut ctx, 2, "every drive in quick stop", |fb| {
        (0..6)
            .all(|j| Statusword(fb.joints[j].drive_status).state() == Cia402State::QuickStopActive)
    })
    .await;
    assert!(fb.status.has(StatusWord::BRAKES_ENGAGED));
    // Latched: still tripped a while later.
    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    assert!(read_feedback(&mut ctx)
        .await
        .status
        .has(StatusWord::WATCHDOG));
    mc.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_module_is_an_assembly_mismatch() {
    let spec = "udp://239.255.74.34:47134";
    let mut modules = modules_of("paper-6dof");
    modules[2].size = 70;
    let _drives = TestDrives::start(spec, modules);
    let mc = Running::start(spec, "paper-6dof").await;
    let (code, body) = wait_for(10, "health degraded", || async {
        let (code, body) = mc.health().await;
        (body["status"] == "degraded").then_some((code, body))
    })
    .await;
    assert_eq!(code, 503);
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains("node 3"), "{detail}");
    assert!(detail.contains("assembly_mismatch"), "{detail}");
    let mut ctx = mc.modbus().await;
    let fb = wait_feedback(&mut ctx, 2, "the fault in the feedback", |fb| fb.fault != 0).await;
    assert_eq!(fb.fault, FaultCode::AssemblyMismatch as u16);
    assert!(!fb.status.has(StatusWord::BUS_OK));
    mc.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_drive_is_lost_and_health_degrades() {
    let spec = "udp://239.255.74.35:47135";
    let (drives, mc) = booted(spec).await;
    drives.silent[4].store(true, std::sync::atomic::Ordering::Relaxed);
    let mut ctx = mc.modbus().await;
    let fb = wait_feedback(&mut ctx, 2, "drive lost", |fb| fb.fault != 0).await;
    assert_eq!(fb.fault, FaultCode::DriveLost as u16);
    assert!(!fb.status.has(StatusWord::BUS_OK));
    let (code, body) = mc.health().await;
    assert_eq!(code, 503);
    assert!(
        body["detail"].as_str().unwrap().contains("node 5"),
        "{body}"
    );
    mc.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_in_use_is_a_clear_error() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut config = motion_ctrl::Config::for_test("udp://239.255.74.36:47136", "paper-6dof");
    config.modbus = taken.local_addr().unwrap();
    let e = motion_ctrl::run(config, async {})
        .await
        .unwrap_err()
        .to_string();
    assert!(e.contains("motion-ctrl cannot listen on 127.0.0.1:"), "{e}");
    assert!(e.contains("MODARM_MODBUS_LISTEN"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stopping_leaves_the_drives_shut_down_and_pre_operational() {
    let spec = "udp://239.255.74.38:47138";
    let (drives, mc) = booted(spec).await;
    let master = TestMaster::start(mc.modbus().await, 6);
    master.set(0, 0, 0);
    wait_for(2, "the master's first exchange", || async {
        master.feedback()
    })
    .await;
    enable(&master).await;
    mc.stop().await;
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    let states = drives.states.lock().unwrap().clone();
    for (j, (nmt, state)) in states.into_iter().enumerate() {
        assert_eq!(nmt, proto::canopen::NmtState::PreOperational, "joint {j}");
        assert_eq!(
            state,
            Cia402State::ReadyToSwitchOn,
            "joint {j}: Shutdown engages the brake"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_quick_stop_from_the_master_reaches_the_drives_before_the_next_sync() {
    use canbus::{Bus, BusSpec};
    use proto::canopen::{Cob, Controlword, Rpdo1};
    let spec = "udp://239.255.74.39:47139";
    let (_drives, mc) = booted(spec).await;
    let master = TestMaster::start(mc.modbus().await, 6);
    enable(&master).await;
    // Listen to the bus from here on: SYNCs and node 1's RPDO1s, in order.
    let bus = Bus::open(&spec.parse::<BusSpec>().unwrap()).unwrap();
    let listener = tokio::spawn(async move {
        let mut seen = Vec::new();
        let end = tokio::time::Instant::now() + std::time::Duration::from_millis(400);
        while let Ok(Ok(f)) = tokio::time::timeout_at(end, bus.recv()).await {
            match Cob::of(&f) {
                Cob::Sync => seen.push(None),
                Cob::Rpdo1(1) => seen.push(Rpdo1::decode(&f).ok().map(|r| r.controlword)),
                _ => {}
            }
        }
        seen
    });
    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    master.set(CommandWord::ENABLE | CommandWord::QUICK_STOP, 0, 0);
    let seen = listener.await.unwrap();
    // The cycle sends node 1 one RPDO1 after each SYNC. The quick stop the
    // master raised goes out at once besides, without waiting for the next
    // SYNC: between the SYNCs around the first quick stop node 1 gets two
    // RPDO1s. (Whether the first of them is the cycle's own depends on where
    // the write fell: one that came while the cycle read the registers goes
    // in the cycle's RPDO1 right after the SYNC and at once again after it,
    // which the test once took for a late quick stop.)
    let quick = Controlword::QUICK_STOP_CMD.0;
    let first = seen
        .iter()
        .position(|c| *c == Some(quick))
        .expect("a quick stop RPDO1 for node 1");
    let before = seen[..first]
        .iter()
        .rev()
        .take_while(|c| c.is_some())
        .count();
    let after = seen[first + 1..].iter().take_while(|c| c.is_some()).count();
    assert!(
        before + 1 + after >= 2,
        "the first quick stop RPDO1 went out only in the cycle's own, not at once: {seen:?}"
    );
    let fb = wait_feedback(
        &mut mc.modbus().await,
        2,
        "every drive in quick stop",
        |fb| {
            (0..6).all(|j| {
                Statusword(fb.joints[j].drive_status).state() == Cia402State::QuickStopActive
            })
        },
    )
    .await;
    assert_eq!(fb.fault, FaultCode::EmergencyStop as u16);
    mc.stop().await;
}
