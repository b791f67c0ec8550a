//! A minimal simulated CANopen slave set for motion-ctrl's tests: boot-up, SDO expedited answers, the CiA 402 state walk and TPDO1 on SYNC.
//!
//! It follows the CAN conventions shared with drive-sim, but no more: the
//! drive follows its target exactly and has no plant.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use canbus::{Bus, BusSpec};
use kinematics::Assembly;
use proto::canopen::{
    od, sdo_abort, CanFrame, Cia402State, Cob, Controlword, DeviceCommand, NmtCommand, NmtState,
    Rpdo1, SdoRequest, SdoResponse, Statusword, Tpdo1, Tpdo2,
};
use proto::modbus::{feedback, setpoint, split_i32, Feedback};
use tokio::task::JoinHandle;
use tokio_modbus::client::Context;
use tokio_modbus::prelude::*;

/// What one test drive says it is.
#[derive(Debug, Clone, Copy)]
pub struct Module {
    /// 0 rotary, 1 swing, 2 prismatic.
    pub kind: u8,
    /// 110, 90, 70.
    pub size: u16,
}

/// The modules of a builtin assembly, as its drives would report them.
pub fn modules_of(assembly: &str) -> Vec<Module> {
    Assembly::builtin(assembly)
        .unwrap()
        .joints()
        .iter()
        .map(|j| Module {
            kind: match j.kind {
                kinematics::JointKind::Rotary => 0,
                kinematics::JointKind::Swing => 1,
                kinematics::JointKind::Prismatic => 2,
            },
            size: j.size.trim_start_matches('J').parse().unwrap(),
        })
        .collect()
}

struct Node {
    id: u8,
    module: Module,
    nmt: NmtState,
    state: Cia402State,
    position: i32,
    target: i32,
    pending: Option<Rpdo1>,
    prev_controlword: u16,
}

impl Node {
    fn new(id: u8, module: Module) -> Self {
        Self {
            id,
            module,
            nmt: NmtState::PreOperational,
            state: Cia402State::SwitchOnDisabled,
            position: 1000 * i32::from(id),
            target: 1000 * i32::from(id),
            pending: None,
            prev_controlword: 0,
        }
    }

    fn reset(&mut self) {
        self.nmt = NmtState::PreOperational;
        self.state = Cia402State::SwitchOnDisabled;
        self.target = self.position;
        self.pending = None;
    }

    /// CiA 402 power state machine on a controlword (applied at SYNC).
    fn apply(&mut self, r: Rpdo1) {
        use Cia402State as S;
        use DeviceCommand as C;
        let cw = Controlword(r.controlword);
        let reset_edge = r.controlword & Controlword::FAULT_RESET != 0
            && self.prev_controlword & Controlword::FAULT_RESET == 0;
        self.prev_controlword = r.controlword;
        let before = self.state;
        self.state = match (self.state, cw.command()) {
            (S::Fault, C::FaultReset) if reset_edge => S::SwitchOnDisabled,
            (S::Fault, _) => S::Fault,
            (_, C::FaultReset) => self.state,
            (_, C::DisableVoltage) => S::SwitchOnDisabled,
            (S::OperationEnabled, C::QuickStop) => S::QuickStopActive,
            (S::QuickStopActive, C::Shutdown) => S::SwitchOnDisabled,
            (S::QuickStopActive, _) => S::QuickStopActive,
            (S::ReadyToSwitchOn | S::SwitchedOn, C::QuickStop) => S::SwitchOnDisabled,
            (S::SwitchOnDisabled | S::SwitchedOn | S::OperationEnabled, C::Shutdown) => {
                S::ReadyToSwitchOn
            }
            (S::ReadyToSwitchOn, C::SwitchOn) => S::SwitchedOn,
            (S::OperationEnabled, C::SwitchOn) => S::SwitchedOn,
            (S::SwitchedOn, C::EnableOperation) => S::OperationEnabled,
            (s, _) => s,
        };
        if self.state == S::OperationEnabled {
            if before != S::OperationEnabled {
                // Entering Operation enabled latches the target to the actual position.
                self.target = self.position;
            } else {
                self.target = r.target_position;
            }
            self.position = self.target;
        }
    }

    fn statusword(&self) -> u16 {
        let mut w = self.state.status_bits() | Statusword::REMOTE;
        if matches!(
            self.state,
            Cia402State::SwitchedOn | Cia402State::OperationEnabled | Cia402State::QuickStopActive
        ) {
            w |= Statusword::VOLTAGE_ENABLED;
        }
        if self.position == self.target {
            w |= Statusword::TARGET_REACHED;
        }
        if self.state == Cia402State::OperationEnabled {
            w |= Statusword::FOLLOWING_TARGET;
        }
        w
    }

    fn sdo(&mut self, req: SdoRequest) -> SdoResponse {
        let up = |index, sub, v: u32, n: usize| SdoResponse::Upload {
            index,
            sub,
            data: v.to_le_bytes()[..n].to_vec(),
        };
        match req {
            SdoRequest::Upload { index, sub } => match (index, sub) {
                (od::DEVICE_TYPE, 0) => up(index, sub, 0x0002_0192, 4),
                (od::IDENTITY, 1) => up(index, sub, 0x004D_4152, 4),
                (od::IDENTITY, 2) => up(index, sub, u32::from(self.module.size), 4),
                (od::MODULE, 1) => up(index, sub, u32::from(self.module.kind), 1),
                (od::MODULE, 2) => up(index, sub, u32::from(self.module.size), 2),
                (od::MODULE, 3) => up(index, sub, 4000 + u32::from(self.id), 4),
                (od::RATED_TORQUE, 0) => up(index, sub, 40_000, 4),
                (od::STATUSWORD, 0) => up(index, sub, u32::from(self.statusword()), 2),
                _ => SdoResponse::Abort {
                    index,
                    sub,
                    code: sdo_abort::NO_OBJECT,
                },
            },
            SdoRequest::Download { index, sub, data } => match (index, sub) {
                (od::PRODUCER_HEARTBEAT, 0) | (od::CONSUMER_HEARTBEAT, 1) => {
                    SdoResponse::Download { index, sub }
                }
                // TPDO2's transmission type.
                (0x1801, 2) if data.len() == 1 && (1..=240).contains(&data[0]) => {
                    SdoResponse::Download { index, sub }
                }
                (od::MODES_OF_OPERATION, 0) if data == [8] => SdoResponse::Download { index, sub },
                (od::MODES_OF_OPERATION, 0) => SdoResponse::Abort {
                    index,
                    sub,
                    code: sdo_abort::VALUE_RANGE,
                },
                _ => SdoResponse::Abort {
                    index,
                    sub,
                    code: sdo_abort::NO_OBJECT,
                },
            },
            _ => SdoResponse::Abort {
                index: 0,
                sub: 0,
                code: sdo_abort::INVALID_COMMAND,
            },
        }
    }
}

/// A set of test drives on one bus, in one task.
pub struct TestDrives {
    task: JoinHandle<()>,
    /// Per node: when set, the node sends nothing (a lost drive).
    pub silent: Arc<Vec<AtomicBool>>,
    /// Per node: NMT and CiA 402 state after the last frame handled.
    pub states: Arc<std::sync::Mutex<Vec<(NmtState, Cia402State)>>>,
}

impl Drop for TestDrives {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl TestDrives {
    /// Starts one drive per module on `spec`, node ids from 1.
    pub fn start(spec: &str, modules: Vec<Module>) -> TestDrives {
        let bus = Bus::open(&spec.parse::<BusSpec>().unwrap()).unwrap();
        let silent: Arc<Vec<AtomicBool>> =
            Arc::new(modules.iter().map(|_| AtomicBool::new(false)).collect());
        let mut nodes: Vec<Node> = modules
            .into_iter()
            .enumerate()
            .map(|(i, m)| Node::new(i as u8 + 1, m))
            .collect();
        let quiet = silent.clone();
        let states = Arc::new(std::sync::Mutex::new(
            nodes.iter().map(|n| (n.nmt, n.state)).collect::<Vec<_>>(),
        ));
        let seen = states.clone();
        let task = tokio::spawn(async move {
            let send = |f: CanFrame| {
                let bus = bus.clone();
                async move {
                    let _ = bus.send(&f).await;
                }
            };
            for n in &nodes {
                send(NmtState::BootUp.heartbeat(n.id)).await;
            }
            let mut heartbeat = tokio::time::interval(Duration::from_millis(100));
            let mut syncs: u64 = 0;
            loop {
                let frame = tokio::select! {
                    _ = heartbeat.tick() => {
                        for n in &nodes {
                            if !quiet[usize::from(n.id) - 1].load(Ordering::Relaxed) {
                                send(n.nmt.heartbeat(n.id)).await;
                            }
                        }
                        continue;
                    }
                    f = bus.recv() => match f { Ok(f) => f, Err(_) => return },
                };
                match Cob::of(&frame) {
                    Cob::Nmt => {
                        let Ok((cmd, target)) = NmtCommand::decode(&frame) else {
                            continue;
                        };
                        for n in nodes.iter_mut().filter(|n| target == 0 || target == n.id) {
                            match cmd {
                                NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                                    n.reset();
                                    send(NmtState::BootUp.heartbeat(n.id)).await;
                                }
                                NmtCommand::Start => n.nmt = NmtState::Operational,
                                NmtCommand::Stop => n.nmt = NmtState::Stopped,
                                NmtCommand::PreOperational => n.nmt = NmtState::PreOperational,
                            }
                        }
                    }
                    Cob::Sync => {
                        syncs += 1;
                        for n in nodes.iter_mut() {
                            if n.nmt != NmtState::Operational
                                || quiet[usize::from(n.id) - 1].load(Ordering::Relaxed)
                            {
                                continue;
                            }
                            if let Some(r) = n.pending.take() {
                                n.apply(r);
                            }
                            let t = Tpdo1 {
                                statusword: n.statusword(),
                                position_actual: n.position,
                                torque_actual: 50,
                            };
                            send(t.frame(n.id)).await;
                            if syncs.is_multiple_of(10) {
                                send(
                                    Tpdo2 {
                                        velocity_actual: 0,
                                        error_code: 0,
                                    }
                                    .frame(n.id),
                                )
                                .await;
                            }
                        }
                    }
                    Cob::Rpdo1(id) => {
                        if let Some(n) = nodes.iter_mut().find(|n| n.id == id) {
                            if let Ok(r) = Rpdo1::decode(&frame) {
                                n.pending = Some(r);
                            }
                        }
                    }
                    Cob::SdoRx(id) => {
                        if let Some(n) = nodes.iter_mut().find(|n| n.id == id) {
                            if quiet[usize::from(id) - 1].load(Ordering::Relaxed) {
                                continue;
                            }
                            if let Ok(req) = SdoRequest::decode(&frame) {
                                let resp = n.sdo(req);
                                send(resp.frame(id).unwrap()).await;
                            }
                        }
                    }
                    _ => {}
                }
                *seen.lock().unwrap() = nodes.iter().map(|n| (n.nmt, n.state)).collect();
            }
        });
        TestDrives {
            task,
            silent,
            states,
        }
    }
}

/// motion-ctrl running in the test, with its addresses and a way to stop it.
pub struct Running {
    /// Modbus address.
    pub modbus: SocketAddr,
    /// HTTP address.
    pub http: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), motion_ctrl::Error>>>,
}

impl Running {
    /// Starts motion-ctrl on `spec` expecting `assembly`.
    pub async fn start(spec: &str, assembly: &str) -> Running {
        let svc = motion_ctrl::MotionCtrl::bind(motion_ctrl::Config::for_test(spec, assembly))
            .await
            .unwrap();
        let (modbus, http) = (svc.modbus_addr(), svc.http_addr());
        let (tx, rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(svc.serve(async move {
            let _ = rx.await;
        }));
        Running {
            modbus,
            http,
            stop: Some(tx),
            task: Some(task),
        }
    }

    /// Stops it and waits for a clean exit.
    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        let r = tokio::time::timeout(Duration::from_secs(5), self.task.take().unwrap())
            .await
            .expect("motion-ctrl stops within 5 s");
        r.unwrap().unwrap();
    }

    /// A Modbus client on unit 1.
    pub async fn modbus(&self) -> Context {
        tcp::connect_slave(self.modbus, Slave(1)).await.unwrap()
    }

    /// GET /healthz: (HTTP status, body).
    pub async fn health(&self) -> (u16, serde_json::Value) {
        self.get("/healthz").await
    }

    /// GET a path: (HTTP status, JSON body or the text as a JSON string).
    pub async fn get(&self, path: &str) -> (u16, serde_json::Value) {
        let url = format!("http://{}{path}", self.http);
        tokio::task::spawn_blocking(move || {
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build()
                .into();
            let mut resp = agent.get(&url).call().unwrap();
            let status = resp.status().as_u16();
            let text = resp.body_mut().read_to_string().unwrap();
            let body = serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text));
            (status, body)
        })
        .await
        .unwrap()
    }
}

/// Reads the feedback block (input registers 0–73).
pub async fn read_feedback(ctx: &mut Context) -> Feedback {
    let r = ctx
        .read_input_registers(0, feedback::LEN)
        .await
        .unwrap()
        .unwrap();
    Feedback::from_registers(&r).unwrap()
}

/// Polls `f` every 10 ms until it returns Some, or panics after `secs`.
pub async fn wait_for<T, F, Fut>(secs: u64, what: &str, mut f: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = f().await {
            return v;
        }
        if tokio::time::Instant::now() > deadline {
            panic!("timed out after {secs} s waiting for {what}");
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// The setpoint registers 0–41 for a command word, mode, sequence, joint count and joint-0 target.
pub fn setpoints(command: u16, mode: u16, sequence: u16, joints: u16, target0: i32) -> Vec<u16> {
    let mut r = vec![0u16; setpoint::LEN as usize];
    r[0] = command;
    r[1] = mode;
    r[2] = sequence;
    r[3] = joints;
    let t = setpoint::target(0) as usize;
    r[t..t + 2].copy_from_slice(&split_i32(target0));
    r
}

/// A test master: one FC23 per 2 ms with a changing sequence, until stopped.
pub struct TestMaster {
    task: JoinHandle<()>,
    /// The command word, mode and joint-0 target it writes.
    pub command: Arc<std::sync::Mutex<(u16, u16, i32)>>,
    /// The last feedback it read.
    pub last: Arc<std::sync::Mutex<Option<Feedback>>>,
}

impl TestMaster {
    /// Starts writing to `ctx` for `joints` joints.
    pub fn start(mut ctx: Context, joints: u16) -> TestMaster {
        let command = Arc::new(std::sync::Mutex::new((0u16, 0u16, 0i32)));
        let last = Arc::new(std::sync::Mutex::new(None));
        let (c, l) = (command.clone(), last.clone());
        let task = tokio::spawn(async move {
            let mut seq: u16 = 0;
            let mut tick = tokio::time::interval(Duration::from_millis(2));
            loop {
                tick.tick().await;
                seq = seq.wrapping_add(1);
                let (cmd, mode, target) = *c.lock().unwrap();
                let regs = setpoints(cmd, mode, seq, joints, target);
                let r = ctx
                    .read_write_multiple_registers(feedback::MIRROR_BASE, feedback::LEN, 0, &regs)
                    .await
                    .unwrap()
                    .unwrap();
                *l.lock().unwrap() = Feedback::from_registers(&r);
            }
        });
        TestMaster {
            task,
            command,
            last,
        }
    }

    /// Sets what the master writes.
    pub fn set(&self, command: u16, mode: u16, target0: i32) {
        *self.command.lock().unwrap() = (command, mode, target0);
    }

    /// The last feedback read, once there is one.
    pub fn feedback(&self) -> Option<Feedback> {
        *self.last.lock().unwrap()
    }

    /// Stops writing (the master goes silent).
    pub fn stop(&self) {
        self.task.abort();
    }
}

impl Drop for TestMaster {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Reads the feedback block every 5 ms until `pred` holds, or panics after `secs`.
pub async fn wait_feedback(
    ctx: &mut Context,
    secs: u64,
    what: &str,
    pred: impl Fn(&Feedback) -> bool,
) -> Feedback {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    loop {
        let fb = read_feedback(ctx).await;
        if pred(&fb) {
            return fb;
        }
        if tokio::time::Instant::now() > deadline {
            panic!("timed out after {secs} s waiting for {what}; last feedback {fb:?}");
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}
