//! Scenario files: what a controls engineer writes in `tests/scenarios/*.toml`.
//!
//! A scenario is a name, an optional system description and a list of steps,
//! each a table with `do = "…"` naming the action. docs/scenarios.md is the
//! reference with an example of every step.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context};
use serde::Deserialize;
use serde_json::Value;

/// One scenario file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Shown in the results table.
    pub name: String,
    /// What it proves, for people.
    #[serde(default)]
    pub description: String,
    /// The whole scenario must end within this many seconds.
    #[serde(default = "default_scenario_timeout")]
    pub timeout_s: f64,
    /// How to start the system (ignored with `--target`).
    #[serde(default)]
    pub system: SystemSpec,
    /// Whether an operator link named `op` is opened before the first step.
    #[serde(default = "yes")]
    pub connect_operator: bool,
    /// The steps, in order.
    #[serde(rename = "step", default)]
    pub steps: Vec<Step>,
    /// Set by [`load`]: the file it came from.
    #[serde(skip)]
    pub path: String,
}

fn default_scenario_timeout() -> f64 {
    120.0
}

fn yes() -> bool {
    true
}

/// The system a scenario needs.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SystemSpec {
    /// The assembly (default `paper-6dof`).
    #[serde(default)]
    pub assembly: Option<String>,
    /// Links that get a fault proxy between their two tiers.
    #[serde(default)]
    pub proxies: Vec<ProxyLink>,
    /// Extra environment for every service (e.g. `MODARM_WATCHDOG_CYCLES`).
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    /// Run master-pc in a network namespace of its own, so that `partition`
    /// steps can cut its Modbus link at the IP level (needs root; skipped
    /// with the reason where the machine cannot).
    #[serde(default)]
    pub netns: bool,
}

/// A link between two tiers that a fault proxy can sit on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProxyLink {
    /// master-pc → motion-ctrl, Modbus TCP.
    MasterModbus,
    /// upper-hmi → master-pc, the NDJSON link.
    HmiMaster,
}

impl ProxyLink {
    /// The name used in files and reports.
    pub fn name(self) -> &'static str {
        match self {
            ProxyLink::MasterModbus => "master-modbus",
            ProxyLink::HmiMaster => "hmi-master",
        }
    }
}

/// What a fault proxy does to the bytes of its link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProxyMode {
    /// Forward everything.
    Pass,
    /// Close every connection (FIN) and close new ones at once.
    Cut,
    /// Forward each chunk `delay_ms` later.
    Delay,
    /// Keep the connections, read and discard everything.
    Drop,
    /// Keep the connections, forward nothing and read nothing: a peer that vanished.
    HalfOpen,
    /// Abort every connection (RST); new ones pass.
    Reset,
}

/// A tier of the system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Tier {
    /// The console.
    UpperHmi,
    /// The master computer.
    MasterPc,
    /// The motion controller.
    MotionCtrl,
    /// The simulated drives.
    DriveSim,
}

impl Tier {
    /// The service name, as `modarm up` names it.
    pub fn name(self) -> &'static str {
        match self {
            Tier::UpperHmi => "upper-hmi",
            Tier::MasterPc => "master-pc",
            Tier::MotionCtrl => "motion-ctrl",
            Tier::DriveSim => "drive-sim",
        }
    }
}

/// A port of the running system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Port {
    /// upper-hmi's HTTP port.
    Console,
    /// master-pc's NDJSON port.
    Master,
    /// master-pc's health and metrics.
    MasterHttp,
    /// motion-ctrl's Modbus TCP port.
    Modbus,
    /// motion-ctrl's health and metrics.
    MotionHttp,
    /// drive-sim's control API.
    Sim,
}

/// What a `partition` step does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PartitionAction {
    /// Drop every packet of the link.
    Cut,
    /// Let them through again.
    Heal,
}

/// Which door a link comes in by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Via {
    /// master-pc's NDJSON link.
    #[default]
    Master,
    /// The console's WebSocket, as a logged-in browser.
    Console,
}

/// The role a link asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AskRole {
    /// May command motion.
    #[default]
    Operator,
    /// Reads only.
    Observer,
}

/// A check of one value inside a JSON document, addressed by a JSON pointer;
/// `*` as a pointer segment means "every element of this array".
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValueCheck {
    /// Where, e.g. `/joints/*/brake_engaged`.
    pub pointer: String,
    /// Equal to this JSON value.
    #[serde(default)]
    pub equals: Option<Value>,
    /// A number at least this.
    #[serde(default)]
    pub min: Option<f64>,
    /// A number at most this.
    #[serde(default)]
    pub max: Option<f64>,
    /// An array with at least this many elements.
    #[serde(default)]
    pub min_len: Option<usize>,
    /// A string containing this.
    #[serde(default)]
    pub contains: Option<String>,
}

/// A condition on telemetry and the plant; every field given must hold.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    /// The operator state, e.g. `enabled`.
    #[serde(default)]
    pub state: Option<String>,
    /// Joint angles in degrees, base first.
    #[serde(default)]
    pub joints_deg: Option<Vec<f64>>,
    /// Tolerance of `joints_deg`, degrees (default 0.01).
    #[serde(default)]
    pub tol_deg: Option<f64>,
    /// Flange position in mm, base frame.
    #[serde(default)]
    pub tcp_mm: Option<[f64; 3]>,
    /// Tolerance of `tcp_mm` (default 0.1 mm).
    #[serde(default)]
    pub tol_mm: Option<f64>,
    /// Flange orientation (α, β, γ) in degrees, R = Rz(α)·Ry(β)·Rx(γ);
    /// compared as rotations, within `tol_deg`.
    #[serde(default)]
    pub rpy_deg: Option<[f64; 3]>,
    /// Every drive in this CiA 402 state (telemetry's drive names).
    #[serde(default)]
    pub drives: Option<String>,
    /// Some active fault's text contains this.
    #[serde(default)]
    pub fault: Option<String>,
    /// An event of this kind arrived since the last request of this client.
    #[serde(default)]
    pub event: Option<String>,
    /// Checks of drive-sim's `GET /api/state`.
    #[serde(default)]
    pub plant: Vec<ValueCheck>,
    /// Checks of the latest telemetry message.
    #[serde(default)]
    pub telemetry: Vec<ValueCheck>,
}

impl Condition {
    /// Whether only drive-sim's state is asked about (no link needed).
    pub fn plant_only(&self) -> bool {
        !self.plant.is_empty()
            && self.state.is_none()
            && self.joints_deg.is_none()
            && self.tcp_mm.is_none()
            && self.rpy_deg.is_none()
            && self.drives.is_none()
            && self.fault.is_none()
            && self.event.is_none()
            && self.telemetry.is_empty()
    }
}

/// What a step of a figure is measured from the recorded telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MeasureKind {
    /// Largest distance of the flange from the straight line `from_mm` → `to_mm`, mm.
    LineDeviation,
    /// Largest |tau_ext| of any joint, N·m.
    MaxTauExt,
    /// Largest change of any joint angle from the first recorded sample, degrees.
    MaxJointTravel,
    /// Number of telemetry messages recorded.
    Samples,
}

/// What a request must answer.
pub const EXPECT_OK: &str = "ok";

/// One step.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "do", rename_all = "snake_case", deny_unknown_fields)]
pub enum Step {
    /// Send one §2.1 request and check its response.
    Request {
        /// The link (default `op`).
        #[serde(default = "op")]
        client: String,
        /// The operation.
        op: String,
        /// Its arguments.
        #[serde(default)]
        args: Option<Value>,
        /// The request id (default: the client's next).
        #[serde(default)]
        id: Option<u64>,
        /// `ok`, or the error code expected.
        #[serde(default = "ok")]
        expect: String,
        /// Checks of the response's `result` (or `error`).
        #[serde(default)]
        check: Vec<ValueCheck>,
        /// Seconds to wait for the response (default 30).
        #[serde(default)]
        timeout_s: Option<f64>,
        /// Send it and go on; the response is checked by a later `response` step.
        #[serde(default)]
        no_wait: bool,
    },
    /// Wait for the response of an earlier `no_wait` request.
    Response {
        /// The link (default `op`).
        #[serde(default = "op")]
        client: String,
        /// The request id.
        id: u64,
        /// `ok`, or the error code expected.
        #[serde(default = "ok")]
        expect: String,
        /// Seconds to wait (default 30).
        #[serde(default)]
        timeout_s: Option<f64>,
    },
    /// Send a raw line on a link (bad input), then expect a response or the close.
    Line {
        /// The link (default `op`).
        #[serde(default = "op")]
        client: String,
        /// The text (a newline is added), or
        #[serde(default)]
        text: Option<String>,
        /// this many bytes of JSON-ish garbage (at most 2 MiB).
        #[serde(default)]
        oversized_bytes: Option<usize>,
        /// `closed`, or the error code of the response expected.
        expect: String,
    },
    /// Wait until a condition holds.
    Wait {
        /// The link whose telemetry is read (default `op`).
        #[serde(default = "op")]
        client: String,
        /// The condition.
        until: Condition,
        /// Give up after this many seconds.
        timeout_s: f64,
        /// Record the time from the last step that acted (a request, a sim call, a kill,
        /// a proxy change …) until the condition holds, s, as this figure.
        #[serde(default)]
        measure: Option<String>,
        /// Fail when that figure is above this, s.
        #[serde(default)]
        max_s: Option<f64>,
    },
    /// A condition must hold for a while, and the arm must not move more than `still_deg`.
    Hold {
        /// The link whose telemetry is read (default `op`).
        #[serde(default = "op")]
        client: String,
        /// The condition (may be empty).
        #[serde(default)]
        condition: Condition,
        /// For this many seconds.
        duration_s: f64,
        /// No joint moves more than this, degrees (default: not checked).
        #[serde(default)]
        still_deg: Option<f64>,
    },
    /// Call drive-sim's control API (DESIGN.md §2.4).
    Sim {
        /// GET, POST or DELETE.
        method: String,
        /// E.g. `/api/faults`.
        path: String,
        /// The JSON body.
        #[serde(default)]
        body: Option<Value>,
        /// The HTTP status expected (default 200).
        #[serde(default = "http_ok")]
        expect_status: u16,
    },
    /// Kill a tier's process.
    Kill {
        /// Which.
        tier: Tier,
        /// `KILL` (default) or `TERM`.
        #[serde(default = "kill")]
        signal: String,
    },
    /// Stop a tier's process (SIGSTOP) for `ms` milliseconds, then let it go
    /// on (SIGCONT): the stall a loaded host gives a service, on purpose.
    Freeze {
        /// Which.
        tier: Tier,
        /// How long, 1–10 000 ms.
        ms: u64,
    },
    /// Start a killed tier again with the same configuration and wait until it is healthy.
    Restart {
        /// Which.
        tier: Tier,
    },
    /// Partition the master ↔ motion-ctrl link at the IP level (every packet
    /// dropped both ways), or heal it; needs `netns = true` in `[system]`.
    Partition {
        /// `cut` or `heal`.
        action: PartitionAction,
    },
    /// Change what a fault proxy does.
    Proxy {
        /// Which link.
        link: ProxyLink,
        /// What to do.
        mode: ProxyMode,
        /// For `delay`.
        #[serde(default)]
        delay_ms: Option<u64>,
    },
    /// Open a link to master-pc.
    Connect {
        /// Its name in later steps.
        client: String,
        /// The role asked for.
        #[serde(default)]
        role: AskRole,
        /// The identity that survives reconnects (for at-most-once).
        #[serde(default)]
        client_id: Option<String>,
        /// The token (default the system's).
        #[serde(default)]
        token: Option<String>,
        /// `ok` (welcomed) or the error code expected.
        #[serde(default = "ok")]
        expect: String,
        /// The role the welcome must grant (`operator` or `observer`).
        #[serde(default)]
        granted: Option<String>,
        /// `master` (master-pc's own link, the default) or `console`: a
        /// browser's WebSocket on the console, logged in as its administrator.
        #[serde(default)]
        via: Via,
    },
    /// Close a link.
    Disconnect {
        /// Which.
        client: String,
    },
    /// Send bytes to a port and check that the service stays up.
    Bytes {
        /// Which port.
        port: Port,
        /// Text to send, or
        #[serde(default)]
        text: Option<String>,
        /// this many random bytes,
        #[serde(default)]
        random: Option<usize>,
        /// from this seed.
        #[serde(default)]
        seed: Option<u64>,
    },
    /// One Modbus request to motion-ctrl, by a client this project did not write
    /// where possible (tokio-modbus here), with the exception expected.
    Modbus {
        /// Function code: 3, 4, 6, 16, 23, or any other to test exception 01.
        function: u8,
        /// Start address.
        address: u16,
        /// Registers to read.
        #[serde(default)]
        count: u16,
        /// Values to write.
        #[serde(default)]
        values: Vec<u16>,
        /// The Modbus exception code expected (none: success).
        #[serde(default)]
        expect_exception: Option<u8>,
    },
    /// Send random CAN frames on the system's bus.
    CanFrames {
        /// How many.
        count: usize,
        /// From this seed.
        #[serde(default)]
        seed: u64,
    },
    /// Every service answers its health endpoint (the killed ones excepted).
    Healthy {},
    /// Start recording this client's telemetry for `measure` steps.
    Record {
        /// The link (default `op`).
        #[serde(default = "op")]
        client: String,
    },
    /// A figure from the recorded telemetry, with thresholds.
    Measure {
        /// The link (default `op`).
        #[serde(default = "op")]
        client: String,
        /// Its name in the results.
        name: String,
        /// What is measured.
        kind: MeasureKind,
        /// For `line_deviation`: the line's start, mm.
        #[serde(default)]
        from_mm: Option<[f64; 3]>,
        /// For `line_deviation`: the line's end, mm.
        #[serde(default)]
        to_mm: Option<[f64; 3]>,
        /// Fail above this.
        #[serde(default)]
        max: Option<f64>,
        /// Fail below this.
        #[serde(default)]
        min: Option<f64>,
    },
    /// Do nothing for a while.
    Sleep {
        /// Seconds.
        seconds: f64,
    },
}

fn op() -> String {
    "op".into()
}

fn ok() -> String {
    EXPECT_OK.into()
}

fn http_ok() -> u16 {
    200
}

fn kill() -> String {
    "KILL".into()
}

/// Reads one scenario file; errors name the file and the place in it.
pub fn load(path: &Path) -> anyhow::Result<Scenario> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read scenario {}", path.display()))?;
    let mut s: Scenario =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    s.path = path.display().to_string();
    if s.steps.is_empty() {
        bail!("{}: the scenario has no [[step]]", path.display());
    }
    for (i, step) in s.steps.iter().enumerate() {
        check_step(step).map_err(|e| anyhow::anyhow!("{}: step {}: {e}", path.display(), i + 1))?;
    }
    Ok(s)
}

fn check_step(step: &Step) -> anyhow::Result<()> {
    match step {
        Step::Line {
            text,
            oversized_bytes,
            ..
        } if text.is_some() == oversized_bytes.is_some() => {
            bail!("a line step needs exactly one of `text` and `oversized_bytes`")
        }
        Step::Line {
            oversized_bytes: Some(n),
            ..
        } if *n > 2 << 20 => bail!("oversized_bytes is at most 2 MiB"),
        Step::Bytes { text, random, .. } if text.is_some() == random.is_some() => {
            bail!("a bytes step needs exactly one of `text` and `random`")
        }
        Step::Proxy {
            mode: ProxyMode::Delay,
            delay_ms: None,
            ..
        } => bail!("mode = \"delay\" needs delay_ms"),
        Step::Measure {
            kind: MeasureKind::LineDeviation,
            from_mm,
            to_mm,
            ..
        } if from_mm.is_none() || to_mm.is_none() => {
            bail!("kind = \"line_deviation\" needs from_mm and to_mm")
        }
        Step::Measure {
            max: None,
            min: None,
            ..
        } => {
            bail!("a measure step needs a threshold: max, min or both")
        }
        Step::Sim { method, .. } if !matches!(method.as_str(), "GET" | "POST" | "DELETE") => {
            bail!("method must be GET, POST or DELETE, not {method:?}")
        }
        Step::Kill { signal, .. } if !matches!(signal.as_str(), "KILL" | "TERM") => {
            bail!("signal must be KILL or TERM, not {signal:?}")
        }
        Step::Freeze { ms, .. } if !(1..=10_000).contains(ms) => {
            bail!("ms must be from 1 to 10000 (a freeze longer than 10 s is a kill), not {ms}")
        }
        Step::Wait {
            measure: None,
            max_s: Some(_),
            ..
        } => bail!("max_s needs measure (the figure's name)"),
        _ => Ok(()),
    }
}

/// The scenario files at `path`: the file itself, or every `*.toml` in the folder, sorted.
pub fn collect(path: &Path) -> anyhow::Result<Vec<std::path::PathBuf>> {
    if path.is_dir() {
        let mut files: Vec<_> = std::fs::read_dir(path)
            .with_context(|| format!("cannot list {}", path.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        if files.is_empty() {
            bail!("{} holds no *.toml scenario", path.display());
        }
        Ok(files)
    } else if path.exists() {
        Ok(vec![path.to_path_buf()])
    } else {
        bail!("{} does not exist", path.display())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> anyhow::Result<Scenario> {
        let dir = std::env::temp_dir().join(format!("modarm-scn-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(format!(
            "{:x}.toml",
            text.len() * 31 + text.as_bytes()[0] as usize
        ));
        std::fs::write(&p, text).unwrap();
        let r = load(&p);
        let _ = std::fs::remove_file(&p);
        r
    }

    #[test]
    fn a_scenario_parses_with_every_default() {
        let s = parse(
            r#"
name = "enable"
[[step]]
do = "request"
op = "enable"
[[step]]
do = "wait"
until = { state = "enabled" }
timeout_s = 10
"#,
        )
        .unwrap();
        assert_eq!(s.steps.len(), 2);
        assert!(s.connect_operator);
        match &s.steps[0] {
            Step::Request { client, expect, .. } => {
                assert_eq!((client.as_str(), expect.as_str()), ("op", "ok"))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_unknown_step_or_field_names_the_place() {
        let e = parse("name = \"x\"\n[[step]]\ndo = \"teleport\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("teleport") && e.contains(".toml"), "{e}");
        let e = parse("name = \"x\"\n[[step]]\ndo = \"sleep\"\nsecond = 1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("second"), "{e}");
    }

    #[test]
    fn inconsistent_steps_are_refused_with_the_step_number() {
        let e = parse("name = \"x\"\n[[step]]\ndo = \"sleep\"\nseconds = 1\n[[step]]\ndo = \"proxy\"\nlink = \"master-modbus\"\nmode = \"delay\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("step 2") && e.contains("delay_ms"), "{e}");
        let e = parse("name = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("no [[step]]"), "{e}");
    }
}
