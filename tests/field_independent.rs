//! Clients this project did not write check the field-level contracts: pymodbus against motion-ctrl's register map, the canopen library's SDO client against drive-sim's object dictionaries.
//!
//! The scripts are in tests/python/; they need a Python with `pymodbus`,
//! `canopen` and `python-can`. The interpreter is `MODARM_PYTHON`, else
//! `.venv/bin/python` in the workspace. A missing interpreter or package fails
//! this test with the command that installs it (CI runs that command); it
//! never skips.

mod support;

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// How CI (and a developer) installs what the scripts need.
const INSTALL: &str = "python3 -m venv .venv && .venv/bin/pip install pymodbus==3.16.1 canopen==2.4.1 python-can==4.6.1 (in the workspace root; or point MODARM_PYTHON at a python that has them)";

fn python() -> PathBuf {
    let py = std::env::var_os("MODARM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let probe = Command::new(&py)
        .args(["-c", "import pymodbus, canopen, can"])
        .output();
    match probe {
        Ok(o) if o.status.success() => py,
        Ok(o) => panic!(
            "{} lacks a package the independent clients need ({}); install them: {INSTALL}",
            py.display(),
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => panic!(
            "cannot run {} ({e}); the independent-client test needs it: {INSTALL}",
            py.display()
        ),
    }
}

/// One service process, stopped with SIGTERM when dropped.
struct Service {
    name: &'static str,
    child: Child,
    log: PathBuf,
}

impl Service {
    fn start(name: &'static str, args: &[String], env: &[(String, String)]) -> Service {
        let log = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("field-{name}.log"));
        let file = std::fs::File::create(&log).expect("log file");
        // As `modarm up` starts them: the cyclic services at real-time
        // priority where the machine allows it (else niced, else as they
        // are), so that a busy machine stalls the test's Python, not the bus.
        let allowed = sched::allowed::<&str>;
        let mut command = if allowed("chrt", &["-f", "20"]) {
            let mut c = Command::new("chrt");
            c.args(["-f", "20"]).arg(env!("CARGO_BIN_EXE_modarm"));
            c
        } else if allowed("nice", &["-n", "-10"]) {
            let mut c = Command::new("nice");
            c.args(["-n", "-10"]).arg(env!("CARGO_BIN_EXE_modarm"));
            c
        } else {
            Command::new(env!("CARGO_BIN_EXE_modarm"))
        };
        let child = command
            .args(args)
            .envs(env.iter().map(|(k, v)| (k, v)))
            .env("RUST_LOG", "info")
            .stdout(file.try_clone().expect("log file"))
            .stderr(file)
            .stdin(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Service { name, child, log }
    }

    fn wait_healthy(&mut self, url: &str) {
        let deadline = Instant::now() + Duration::from_secs(90);
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                panic!(
                    "{} exited with {status}; see {}",
                    self.name,
                    self.log.display()
                );
            }
            if ureq::get(url).call().is_ok() {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{} not healthy within 90 s at {url}; see {}",
                self.name,
                self.log.display()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = Command::new("kill")
                .args(["-TERM", &self.child.id().to_string()])
                .status();
            let deadline = Instant::now() + Duration::from_secs(10);
            while matches!(self.child.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[path = "../src/ports.rs"]
mod ports;
#[path = "../src/sched.rs"]
mod sched;

/// Runs a script of tests/python with `args`; panics with its output unless it succeeds.
fn run_script(py: &PathBuf, script: &str, args: &[&str]) -> String {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python");
    let mut child = Command::new(py)
        .arg(dir.join(script))
        .args(args)
        .current_dir(&dir)
        .env("PYTHONUNBUFFERED", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {script}: {e}"));
    let deadline = Instant::now() + Duration::from_secs(240);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break Some(s);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut out = String::new();
    let mut err = String::new();
    child
        .stdout
        .take()
        .expect("piped")
        .read_to_string(&mut out)
        .ok();
    child
        .stderr
        .take()
        .expect("piped")
        .read_to_string(&mut err)
        .ok();
    let text = format!("{out}{err}");
    match status {
        Some(s) if s.success() => text,
        Some(s) => panic!("{script} failed ({s}):\n{text}"),
        None => panic!("{script} did not finish within 240 s:\n{text}"),
    }
}

#[test]
fn pymodbus_and_canopen_check_the_field_contracts() {
    let py = python();
    let pid = std::process::id();
    let can = format!(
        "udp://239.255.{}.{}:{}",
        75 + (pid % 50) as u8,
        200 + (pid % 50) as u8,
        45000 + (pid % 4000) as u16
    );
    let free = ports::free_ports("127.0.0.1", 3).expect("free ports");
    let (sim_port, modbus_port, mc_http) = (free[0], free[1], free[2]);
    // The drives' relaxed watchdog of the end-to-end tests (this shared VM
    // stalls). The master here is a CPython script, not a 2 ms real-time
    // loop: motion-ctrl's sequence watchdog gets 250 cycles (0.5 s); its
    // design value of 3 is proven by motion-ctrl's own tests.
    let mut env = support::relaxed_watchdogs();
    env.retain(|(k, _)| k != "MODARM_WATCHDOG_CYCLES");
    env.push(("MODARM_WATCHDOG_CYCLES".into(), "250".into()));
    let mut sim = Service::start(
        "drive-sim",
        &[
            "drive-sim".into(),
            "--can".into(),
            can.clone(),
            "--http".into(),
            format!("127.0.0.1:{sim_port}"),
            "--assembly".into(),
            "paper-6dof".into(),
        ],
        &env,
    );
    sim.wait_healthy(&format!("http://127.0.0.1:{sim_port}/healthz"));
    let mut mc = Service::start(
        "motion-ctrl",
        &[
            "motion-ctrl".into(),
            "--can".into(),
            can.clone(),
            "--modbus".into(),
            format!("127.0.0.1:{modbus_port}"),
            "--http".into(),
            format!("127.0.0.1:{mc_http}"),
            "--assembly".into(),
            "paper-6dof".into(),
        ],
        &env,
    );
    mc.wait_healthy(&format!("http://127.0.0.1:{mc_http}/healthz"));

    let arm = kinematics::Assembly::load("paper-6dof").expect("paper-6dof");
    let expect: Vec<String> = arm
        .joints()
        .iter()
        .map(|j| {
            let size: String = j.size.chars().filter(char::is_ascii_digit).collect();
            format!("{}:{size}", format!("{:?}", j.kind).to_lowercase())
        })
        .collect();
    let modbus = run_script(
        &py,
        "modbus_contract.py",
        &[
            "--modbus",
            &format!("127.0.0.1:{modbus_port}"),
            "--joints",
            &arm.dof().to_string(),
        ],
    );
    println!("{modbus}");
    // The Modbus script moved the last joint 0.2 rad and left it braked
    // there, so the SDO script's 0x6064 has a position to agree on.
    let text = ureq::get(&format!("http://127.0.0.1:{sim_port}/api/state"))
        .call()
        .expect("drive-sim's state")
        .body_mut()
        .read_to_string()
        .expect("a body");
    let state: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let q_last = state["joints"][arm.dof() - 1]["q"].as_f64().expect("q");
    assert!(
        (q_last - 0.2).abs() < 0.01,
        "the last joint is at {q_last} rad after the Modbus script's move to 0.2"
    );
    // motion-ctrl stops (it shuts the drives down and puts the bus
    // pre-operational), so the SDO client reads a quiet bus as a service tool
    // on a stopped machine would: a CPython process on this shared VM cannot
    // keep up with the 7000 frames a second of a running cycle.
    drop(mc);
    let sdo = run_script(
        &py,
        "sdo_contract.py",
        &[
            "--can",
            &can,
            "--sim",
            &format!("http://127.0.0.1:{sim_port}"),
            "--expect",
            &expect.join(","),
        ],
    );
    println!("{sdo}");
    drop(sim);
}
