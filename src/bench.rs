//! `modarm bench [--quick]`: measures the whole stack on this machine, prints a
//! table and writes it into docs/performance.md between its bench markers.
//!
//! Kinematics is timed in this process; the cycles, latencies and resources on
//! a system the bench starts itself (as `modarm up`, free ports, private bus),
//! observed from outside: the services' /metrics, a Modbus client, and a
//! listener on the CAN bus that timestamps the frames.

use std::hint::black_box;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use serde_json::{json, Value};

use crate::scenario::client::{Client, Hello};
use crate::scenario::file::SystemSpec;
use crate::scenario::stack::{Stack, ADMIN_PASSWORD, TOKEN};

/// Arguments of `modarm bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Short runs (seconds instead of a minute): checks that the bench works.
    #[arg(long)]
    quick: bool,
    /// The file whose bench section is replaced (between `<!-- bench:begin -->`
    /// and `<!-- bench:end -->`); `-` prints only.
    #[arg(long, default_value = "docs/performance.md")]
    write: String,
    /// Folder for the services' logs.
    #[arg(long, default_value = "target/bench")]
    logs: PathBuf,
}

/// One figure of the table.
struct Row {
    area: &'static str,
    what: String,
    value: String,
    target: &'static str,
}

fn row(
    rows: &mut Vec<Row>,
    area: &'static str,
    what: impl Into<String>,
    value: String,
    target: &'static str,
) {
    let r = Row {
        area,
        what: what.into(),
        value,
        target,
    };
    eprintln!("bench: {} · {}: {}", r.area, r.what, r.value);
    rows.push(r);
}

/// Percentile of sorted values.
fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

/// Nanoseconds this thread has run on a CPU (Linux schedstat).
fn cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0)
}

/// Per-call CPU time of `f`, ns: the median of 7 batches of at least `batch_s`.
fn per_call_ns(batch_s: f64, mut f: impl FnMut(usize)) -> f64 {
    let mut n = 256;
    loop {
        let t = Instant::now();
        for i in 0..n {
            f(i);
        }
        if t.elapsed().as_secs_f64() > batch_s / 5.0 {
            break;
        }
        n *= 2;
    }
    let n = n * 5;
    let mut cpu: Vec<f64> = (0..7)
        .map(|_| {
            let c0 = cpu_ns();
            for i in 0..n {
                f(i);
            }
            (cpu_ns() - c0) as f64 / n as f64
        })
        .collect();
    cpu.sort_by(f64::total_cmp);
    cpu[3]
}

fn kinematics_rows(quick: bool, rows: &mut Vec<Row>) -> anyhow::Result<()> {
    use kinematics::{AnalyticSolutions, Assembly, IkOptions, GRAVITY};
    let batch = if quick { 0.02 } else { 0.25 };
    let paper = Assembly::builtin("paper-6dof")?;
    let qs: Vec<Vec<f64>> = (0..64)
        .map(|k| {
            (0..6)
                .map(|i| ((k * 7 + i * 13) as f64 * 0.61).sin() * 2.5)
                .collect()
        })
        .collect();
    let targets: Vec<_> = qs.iter().map(|q| paper.fk(q)).collect();
    let opts = IkOptions::default();
    let fk = per_call_ns(batch, |i| {
        black_box(paper.fk(black_box(&qs[i & 63])));
    });
    row(
        rows,
        "kinematics",
        "FK paper-6dof (pose with quaternion), CPU per call",
        format!("{fk:.0} ns"),
        "≤ 100 ns",
    );
    let mut sol = AnalyticSolutions::new();
    let ik = per_call_ns(batch, |i| {
        paper.ik_analytic_into(black_box(&targets[i & 63]), &[0.0; 6], &opts, &mut sol);
        black_box(sol.solutions().len());
    });
    row(
        rows,
        "kinematics",
        "analytic IK paper-6dof, all solutions, CPU per call",
        format!("{:.2} µs", ik / 1000.0),
        "≤ 1 µs (IK-Geo 1.69 µs)",
    );
    let payload = paper.payload();
    let (dq, ddq) = (
        [0.3, -0.2, 0.5, 0.1, -0.4, 0.2],
        [1.0, -0.5, 0.2, 0.8, -0.3, 0.6],
    );
    let mut tau = [0.0; 6];
    let rnea = per_call_ns(batch, |i| {
        paper.rnea_into(
            black_box(&qs[i & 63]),
            &dq,
            &ddq,
            &payload,
            GRAVITY,
            &mut tau,
        );
        black_box(tau);
    });
    row(
        rows,
        "kinematics",
        "RNEA paper-6dof, CPU per call",
        format!("{:.2} µs", rnea / 1000.0),
        "≤ 1 µs",
    );
    for name in ["paper-6dof", "ref-7dof"] {
        let arm = Assembly::builtin(name)?;
        let count = if quick { 200 } else { 10_000 };
        let seed: Vec<f64> = arm
            .joints()
            .iter()
            .map(|j| (j.lower + j.upper) / 2.0)
            .collect();
        let mut x: u64 = 2026;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut times = Vec::with_capacity(count);
        let mut ok = 0;
        for _ in 0..count {
            let q: Vec<f64> = arm
                .joints()
                .iter()
                .map(|j| j.lower + (j.upper - j.lower) * next())
                .collect();
            let target = arm.fk(&q);
            let t = Instant::now();
            let res = arm.ik_numeric(&target, &seed, &opts);
            times.push(t.elapsed().as_secs_f64() * 1e6);
            if let Some(s) = res.solutions.first() {
                let got = arm.fk(&s.q);
                let pe = (got.translation.vector - target.translation.vector).norm();
                if pe <= 1e-6
                    && got.rotation.angle_to(&target.rotation) <= 1e-6
                    && arm.within_limits(&s.q, 0.0)
                {
                    ok += 1;
                }
            }
        }
        let mean = times.iter().sum::<f64>() / count as f64;
        let t = sorted(times);
        row(
            rows,
            "kinematics",
            format!(
                "numerical IK {name}, {count} random reachable poses from mid-range, at 1e-6 m / 1e-6 rad"
            ),
            format!(
                "success {:.2} %, mean {mean:.1} µs, median {:.1} µs, p99 {:.0} µs (wall)",
                100.0 * ok as f64 / count as f64,
                pct(&t, 0.5),
                pct(&t, 0.99)
            ),
            "≥ 99.9 %, mean ≤ 50 µs (TRAC-IK 99.6–99.95 % at 0.26–0.43 ms)",
        );
    }
    Ok(())
}

/// The p50 and p99 bucket bounds (s) of a Prometheus histogram between two
/// scrapes, and the count of observations in between.
fn bucket_quantiles(a: &str, b: &str, name: &str) -> Option<(f64, f64, f64)> {
    let prefix = format!("{name}_bucket{{le=\"");
    let buckets = |text: &str| -> Vec<(f64, f64)> {
        text.lines()
            .filter_map(|l| {
                let rest = l.strip_prefix(&prefix)?;
                let (le, v) = rest.split_once("\"}")?;
                let le = if le == "+Inf" {
                    f64::INFINITY
                } else {
                    le.parse().ok()?
                };
                Some((le, v.trim().parse().ok()?))
            })
            .collect()
    };
    let (a, b) = (buckets(a), buckets(b));
    if a.len() != b.len() || b.is_empty() {
        return None;
    }
    let d: Vec<(f64, f64)> = a
        .iter()
        .zip(&b)
        .map(|((le, x), (_, y))| (*le, y - x))
        .collect();
    let total = d.last()?.1;
    if total <= 0.0 {
        return None;
    }
    let q = |f: f64| d.iter().find(|(_, c)| *c >= f * total).map(|(le, _)| *le);
    Some((q(0.5)?, q(0.99)?, total))
}

/// One value from a Prometheus text exposition.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let (k, v) = l.split_once(' ')?;
        (k == name).then(|| v.trim().parse().ok()).flatten()
    })
}

fn get_text(url: &str) -> anyhow::Result<String> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(5)))
        .build()
        .into();
    Ok(agent
        .get(url)
        .call()
        .with_context(|| format!("GET {url}"))?
        .body_mut()
        .read_to_string()?)
}

/// CPU seconds and peak RSS (MiB) of a process.
fn proc_usage(pid: u32) -> Option<(f64, f64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let hwm_kb: f64 = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some((ticks / 100.0, hwm_kb / 1024.0))
}

/// Frames seen on the bus with the time they arrived.
type Seen = Arc<Mutex<Vec<(Instant, proto::canopen::CanFrame)>>>;

/// The bus listener, on a thread and runtime of its own so that the
/// measuring code, which waits by sleeping, never delays its timestamps.
struct Listener {
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Listener {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn listen(bus: &str) -> anyhow::Result<(Seen, Listener)> {
    let spec: canbus::BusSpec = bus.parse()?;
    let seen: Seen = Arc::default();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (opened_tx, opened_rx) = std::sync::mpsc::channel();
    let (s, halt) = (seen.clone(), stop.clone());
    let thread = std::thread::spawn(move || {
        let rt = match tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            Ok(rt) => rt,
            Err(e) => {
                let _ = opened_tx.send(Err(anyhow::anyhow!("the listener's runtime: {e}")));
                return;
            }
        };
        rt.block_on(async move {
            let b = match canbus::Bus::open(&spec) {
                Ok(b) => {
                    let _ = opened_tx.send(Ok(()));
                    b
                }
                Err(e) => {
                    let _ =
                        opened_tx
                            .send(Err(anyhow::Error::new(e)
                                .context("cannot open the bench's bus listener")));
                    return;
                }
            };
            while !halt.load(std::sync::atomic::Ordering::Acquire) {
                let f = match tokio::time::timeout(Duration::from_millis(100), b.recv()).await {
                    Err(_) => continue,
                    Ok(Err(_)) => break,
                    Ok(Ok(f)) => f,
                };
                let id = f.can_id & 0x7FF;
                // RPDO1 and TPDO1 of every node: what the latencies are read from.
                if (0x181..=0x188).contains(&id) || (0x201..=0x208).contains(&id) {
                    // Stamped before the lock: a search holding it must not date the frame.
                    let at = Instant::now();
                    s.lock().expect("not poisoned").push((at, f));
                }
            }
        });
    });
    opened_rx
        .recv()
        .context("the bench's bus listener ended before it opened the bus")??;
    Ok((
        seen,
        Listener {
            stop,
            thread: Some(thread),
        },
    ))
}

async fn request(c: &Client, op: &str, args: Value) -> anyhow::Result<Value> {
    let id = c.next_id();
    c.send_request(id, op, &args).await?;
    let r = c.response(id, Duration::from_secs(30)).await?;
    if r["ok"] != json!(true) {
        bail!("{op} failed: {}", r["error"]);
    }
    Ok(r)
}

async fn wait_state(c: &Client, state: &str, within: Duration) -> anyhow::Result<()> {
    c.until(within, |s| {
        s.telemetry
            .as_ref()
            .filter(|t| t["state"] == state)
            .map(|_| ())
    })
    .await
    .with_context(|| format!("the arm did not reach {state} within {within:?}"))
}

/// Waits for `enabled`; after a stop (the design's watchdogs on a shared
/// machine) recovers as an operator would, so one stop does not end the
/// bench: up to `RECOVERY_TRIES` tries half a second apart, as a stop can
/// come again during the enable.
async fn ensure_enabled(c: &Client) -> anyhow::Result<()> {
    if wait_state(c, "enabled", Duration::from_secs(10))
        .await
        .is_ok()
    {
        return Ok(());
    }
    let mut last = None;
    for attempt in 0..RECOVERY_TRIES {
        if attempt > 0 {
            // Let the telemetry catch up with the refusal: the tries came
            // 1 ms apart on a stale "disabled" before, all three refused
            // for the same fault.
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        let state = c.with(|s| s.telemetry.as_ref().map(|t| t["state"].clone()));
        eprintln!("bench: recovering from {state:?} to go on");
        let _ = request(c, "estop_release", json!({})).await;
        let _ = request(c, "reset", json!({})).await;
        let tried = async {
            wait_state(c, "disabled", Duration::from_secs(10)).await?;
            request(c, "enable", json!({})).await?;
            wait_state(c, "enabled", Duration::from_secs(15)).await
        };
        match tried.await {
            Ok(()) => return Ok(()),
            Err(e) => last = Some(e),
        }
    }
    Err(last.expect("at least one try").context(format!(
        "the arm could not be enabled again in {RECOVERY_TRIES} tries"
    )))
}

/// Enables the arm; a stop during the enable (see the safety row) is
/// recovered from.
async fn enable(c: &Client) -> anyhow::Result<()> {
    let _ = request(c, "enable", json!({})).await;
    ensure_enabled(c).await
}

/// Tries of reset and enable after a stop before the bench gives up.
const RECOVERY_TRIES: usize = 5;

/// Moves the arm back and forth between two poses for `secs`; the stops seen
/// on the way (each recovered from as an operator would).
async fn shuttle(c: &Client, secs: f64) -> anyhow::Result<Vec<String>> {
    let t0 = Instant::now();
    let poses = [
        json!([0.6, -1.0, 1.1, 0.3, 0.6, 0.2]),
        json!([-0.6, -1.3, 1.2, -0.3, 0.9, -0.2]),
    ];
    let mut k = 0;
    let mut stops = Vec::new();
    while t0.elapsed().as_secs_f64() < secs {
        request(c, "move_j", json!({"target": poses[k % 2], "speed": 0.8})).await?;
        k += 1;
        let _ = wait_state(c, "moving", Duration::from_secs(2)).await;
        let _ = c
            .until(Duration::from_secs(30), |s| {
                s.telemetry
                    .as_ref()
                    .filter(|t| t["state"] != "moving")
                    .map(|_| ())
            })
            .await;
        if c.with(|s| s.telemetry.as_ref().map(|t| t["state"] != "enabled"))
            .unwrap_or(true)
        {
            // A stop is a finding, not the end of the bench: count it, say why,
            // recover as an operator would, and go on.
            let t = c.with(|s| s.telemetry.clone()).unwrap_or_default();
            stops.push(format!(
                "{} after {:.1} s: {}",
                t["state"],
                t0.elapsed().as_secs_f64(),
                t["faults"]
            ));
            ensure_enabled(c).await?;
        }
    }
    Ok(stops)
}

/// A system with the design's watchdogs and collision stop (not the
/// relaxed test settings of tests/relaxed.env) unless the caller's
/// environment says otherwise, plus `extra`.
fn design_spec(extra: &[(&str, &str)]) -> SystemSpec {
    let mut spec = SystemSpec::default();
    for (k, design) in [
        ("MODARM_WATCHDOG_CYCLES", "3"),
        ("MODARM_SIM_RPDO_TIMEOUT_MS", "20"),
        ("MODARM_COLLISION_THRESHOLD_NM", "15"),
    ] {
        spec.env
            .insert(k.into(), std::env::var(k).unwrap_or_else(|_| design.into()));
    }
    for (k, v) in extra {
        spec.env.insert((*k).into(), (*v).into());
    }
    spec
}

async fn system_rows(
    quick: bool,
    logs: &std::path::Path,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let run_s = if quick { 3.0 } else { 60.0 };
    let reps = if quick { 3 } else { 20 };
    std::fs::create_dir_all(logs)?;
    let spec = design_spec(&[]);
    let stack = Stack::start(&spec, &logs.join("bench-2ms.log"), 900).await?;
    let a = stack.addrs.clone();
    let (seen, listener) = listen(&a.can)?;
    let c = match Client::connect(&a.master, TOKEN, "operator", None).await? {
        Hello::Welcome(c) => c,
        Hello::Refused(e) => bail!("master-pc refused the bench: {e}"),
    };
    c.until(Duration::from_secs(20), |s| {
        s.telemetry
            .as_ref()
            .filter(|t| t["state"] == "disabled")
            .map(|_| ())
    })
    .await
    .context("the system did not come up disabled")?;

    // At rest.
    let usage0: Vec<_> = stack
        .pids()
        .into_iter()
        .map(|(n, p)| (n, p, proc_usage(p)))
        .collect();
    let rest = if quick { 2.0 } else { 10.0 };
    tokio::time::sleep(Duration::from_secs_f64(rest)).await;
    let usage1: Vec<_> = stack
        .pids()
        .into_iter()
        .map(|(_, p)| proc_usage(p))
        .collect();
    let cpu = |a: &Option<(f64, f64)>, b: &Option<(f64, f64)>, secs: f64| match (a, b) {
        (Some(a), Some(b)) => format!("{:.1} %", 100.0 * (b.0 - a.0) / secs),
        _ => "n/a".into(),
    };
    let at_rest: Vec<String> = usage0
        .iter()
        .zip(&usage1)
        .map(|((n, _, u0), u1)| format!("{n} {}", cpu(u0, u1, rest)))
        .collect();
    row(
        rows,
        "resources",
        "CPU of a core at rest (disabled)",
        at_rest.join(", "),
        "—",
    );

    // Enabled and moving back and forth for the run.
    enable(&c).await?;
    let m0 = get_text(&format!("{}/metrics", a.motion_http))?;
    let p0 = get_text(&format!("{}/metrics", a.master_http))?;
    let usage0: Vec<_> = stack
        .pids()
        .into_iter()
        .map(|(_, p)| proc_usage(p))
        .collect();
    let t0 = Instant::now();
    let stops = shuttle(&c, run_s).await?;
    let moved = t0.elapsed().as_secs_f64();
    row(
        rows,
        "safety",
        format!(
            "stops during the {moved:.0} s run (watchdog {} cycles, drives' SYNC/RPDO watchdog {} ms, collision threshold (N·m) {})",
            spec.env["MODARM_WATCHDOG_CYCLES"],
            spec.env["MODARM_SIM_RPDO_TIMEOUT_MS"],
            spec.env["MODARM_COLLISION_THRESHOLD_NM"]
        ),
        if stops.is_empty() {
            "none".into()
        } else {
            format!("{}: {}", stops.len(), stops.join("; "))
        },
        "none",
    );
    let usage1: Vec<_> = stack
        .pids()
        .into_iter()
        .map(|(_, p)| proc_usage(p))
        .collect();
    let m1 = get_text(&format!("{}/metrics", a.motion_http))?;
    let p1 = get_text(&format!("{}/metrics", a.master_http))?;
    let moving: Vec<String> = stack
        .pids()
        .iter()
        .zip(usage0.iter().zip(&usage1))
        .map(|((n, _), (u0, u1))| {
            format!(
                "{n} {} (peak RSS {})",
                cpu(u0, u1, moved),
                u1.map_or("n/a".into(), |u| format!("{:.0} MiB", u.1))
            )
        })
        .collect();
    row(
        rows,
        "resources",
        "CPU of a core while moving, peak memory",
        moving.join(", "),
        "—",
    );

    let d = |a: &str, b: &str, name: &str| {
        metric(b, name).unwrap_or(f64::NAN) - metric(a, name).unwrap_or(f64::NAN)
    };
    let cycles = d(&m0, &m1, "modarm_motion_ctrl_cycles_total");
    row(
        rows,
        "bus cycle 2 ms",
        "period jitter p50 / p99 / p99.9 since start",
        jitter_quantiles(&m1, "modarm_motion_ctrl"),
        "p99 ≤ 200 µs",
    );
    row(
        rows,
        "bus cycle 2 ms",
        format!("missed deadlines while moving ({moved:.0} s, {cycles:.0} cycles)"),
        format!(
            "{:.0}",
            d(&m0, &m1, "modarm_motion_ctrl_deadline_misses_total")
        ),
        "0",
    );
    row(
        rows,
        "bus cycle 2 ms",
        "bus load (bit-exact frame model)",
        format!(
            "{:.1} %",
            100.0 * metric(&m1, "modarm_motion_ctrl_bus_load_ratio").unwrap_or(f64::NAN)
        ),
        "≤ 70 %",
    );
    row(
        rows,
        "master cycle 2 ms",
        "period jitter p50 / p99 / p99.9 since start",
        jitter_quantiles(&p1, "modarm_master"),
        "as motion-ctrl's (p99 ≤ 200 µs)",
    );
    row(
        rows,
        "master cycle 2 ms",
        format!(
            "missed deadlines while moving ({:.0} cycles)",
            d(&p0, &p1, "modarm_master_cycles_total")
        ),
        format!("{:.0}", d(&p0, &p1, "modarm_master_deadline_misses_total")),
        "0",
    );

    // The master's own FC23 transactions while moving, from its histogram.
    if let Some((p50, p99, n)) = bucket_quantiles(&p0, &p1, "modarm_master_modbus_latency_seconds")
    {
        row(
            rows,
            "Modbus",
            format!("master-pc's FC23 round trip while moving ({n:.0} transactions, histogram bucket bounds)"),
            format!("p50 ≤ {:.0} µs, p99 ≤ {:.0} µs", p50 * 1e6, p99 * 1e6),
            "≤ 1 ms (fits the 2 ms cycle)",
        );
    }

    // Modbus round trips from an independent client (tokio-modbus), reading
    // the mirrored feedback block as FC23's read half does.
    {
        use tokio_modbus::client::Reader;
        use tokio_modbus::prelude::*;
        let mut ctx = tcp::connect_slave(a.modbus.parse()?, Slave(1)).await?;
        let n = if quick { 200 } else { 5000 };
        let mut rtt = Vec::with_capacity(n);
        for _ in 0..n {
            let t = Instant::now();
            ctx.read_holding_registers(1000, 74).await??;
            rtt.push(t.elapsed().as_secs_f64() * 1e6);
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let r = sorted(rtt);
        row(
            rows,
            "Modbus",
            format!("read of the feedback block (FC03, 74 registers), {n} round trips"),
            format!("p50 {:.0} µs, p99 {:.0} µs", pct(&r, 0.5), pct(&r, 0.99)),
            "≤ 1 ms (fits the 2 ms cycle)",
        );
    }

    // Request → first RPDO1 that carries it. The jerk-limited start moves
    // joint 1 less than a count for tens of milliseconds, so the first RPDO1
    // whose target moved comes that much later whatever the chain does; the
    // second figure takes out the profile's own time to that count (the
    // planner run alone from the master's held target, read by Modbus), which
    // leaves what the tiers add.
    let paper = kinematics::Assembly::builtin("paper-6dof")?;
    let mut modbus = {
        use tokio_modbus::prelude::*;
        tcp::connect_slave(a.modbus.parse()?, Slave(1)).await?
    };
    // A short move each: enough of them for a p99 in the full run.
    let move_reps = if quick { reps } else { 100 };
    let mut lat = Vec::new();
    let mut added = Vec::new();
    for i in 0..move_reps {
        let base = c.with(|s| s.telemetry.clone()).unwrap_or_default();
        let q: Vec<f64> = base["joints"]
            .as_array()
            .map(|j| j.iter().map(|x| x["q"].as_f64().unwrap_or(0.0)).collect())
            .unwrap_or_default();
        let mut target = q.clone();
        target[0] += if i % 2 == 0 { 0.05 } else { -0.05 };
        let before = last_rpdo_target(&seen, 1);
        let held = {
            use proto::modbus::{from_micro, join_i32, setpoint};
            use tokio_modbus::client::Reader;
            let r = modbus
                .read_holding_registers(setpoint::target(0), 2)
                .await??;
            from_micro(join_i32(r[0], r[1]))
        };
        spread_phase(i).await;
        let t = Instant::now();
        if request(&c, "move_j", json!({"target": target, "speed": 0.5}))
            .await
            .is_err()
        {
            // A stop in between (see the safety row): recover, try the next.
            ensure_enabled(&c).await?;
            continue;
        }
        let _ = wait_state(&c, "moving", Duration::from_secs(2)).await;
        let changed = first_after(&seen, t, Duration::from_secs(2), |f| {
            f.can_id & 0x7FF == 0x201
                && proto::canopen::Rpdo1::decode(f).is_ok_and(|r| Some(r.target_position) != before)
        });
        if let Some(at) = changed {
            let ms = at.duration_since(t).as_secs_f64() * 1e3;
            lat.push(ms);
            let mut from = q.clone();
            from[0] = held;
            if let Some(profile) = profile_first_count(&paper, &from, &target, 0.5) {
                // The master's first setpoint of a move is the profile one
                // cycle on (where the arm is to be when it takes effect), so
                // a chain without latency would put the count on the bus a
                // cycle before the profile reaches it.
                added.push(ms - (profile - MASTER_PERIOD_S) * 1e3);
            }
        }
        ensure_enabled(&c).await?;
    }
    latency_row(
        rows,
        "move_j sent → first RPDO1 whose target moved a count, incl. the jerk-limited start",
        lat,
        move_reps,
        "≤ 2 cycles (4 ms) p99 to the first RPDO carrying the motion",
    );
    latency_row(
        rows,
        "the same less the profile's own time to that count (less a cycle of the master's lead): what the tiers add",
        added,
        move_reps,
        "≤ 2 cycles (4 ms) p99 to the first RPDO carrying the motion",
    );

    // A request → the first RPDO1 that carries it, without a motion profile in
    // between: disable, then `enable` changes the controlword at once.
    let mut lat = Vec::new();
    for i in 0..reps {
        request(&c, "disable", json!({})).await?;
        wait_state(&c, "disabled", Duration::from_secs(10)).await?;
        tokio::time::sleep(Duration::from_millis(50)).await;
        let before = last_rpdo(&seen, 1).map(|r| r.controlword);
        spread_phase(i).await;
        let t = Instant::now();
        if request(&c, "enable", json!({})).await.is_err() {
            // A stop during the enable (see the safety row): recover, try the next.
            ensure_enabled(&c).await?;
            continue;
        }
        let changed = first_after(&seen, t, Duration::from_secs(2), |f| {
            f.can_id & 0x7FF == 0x201
                && proto::canopen::Rpdo1::decode(f).is_ok_and(|r| Some(r.controlword) != before)
        });
        if let Some(at) = changed {
            lat.push(at.duration_since(t).as_secs_f64() * 1e3);
        }
        ensure_enabled(&c).await?;
    }
    latency_row(
        rows,
        "enable sent → first RPDO1 with the new controlword",
        lat,
        reps,
        "≤ 2 cycles (4 ms) p99",
    );

    // estop → every drive in quick stop active (statusword xxxx xxxx x00x 0111).
    let dof = c.welcome["assembly"]["joints"]
        .as_array()
        .map_or(6, Vec::len)
        .max(1);
    let mut lat = Vec::new();
    for i in 0..reps {
        spread_phase(i).await;
        let t = Instant::now();
        request(&c, "estop", json!({})).await?;
        let mut last = None;
        for node in 1..=dof as u32 {
            let at = first_after(&seen, t, Duration::from_secs(2), |f| {
                f.can_id & 0x7FF == 0x180 + node
                    && proto::canopen::Tpdo1::decode(f).is_ok_and(|p| p.statusword & 0x6F == 0x07)
            });
            last = match (last, at) {
                (_, None) => None,
                (None, Some(a)) => Some(a),
                (Some(l), Some(a)) => Some(if a > l { a } else { l }),
            };
            if at.is_none() {
                break;
            }
        }
        if let Some(at) = last {
            lat.push(at.duration_since(t).as_secs_f64() * 1e3);
        }
        request(&c, "estop_release", json!({})).await?;
        request(&c, "reset", json!({})).await?;
        wait_state(&c, "disabled", Duration::from_secs(10)).await?;
        enable(&c).await?;
    }
    latency_row(
        rows,
        "estop sent → every drive reports quick stop active",
        lat,
        reps,
        "≤ 2 cycles (4 ms) p99",
    );
    collision_rows(reps, &stack, &c, &seen, rows).await?;
    fan_out_rows(quick, &stack, &c, &seen, rows).await?;
    drop(listener);
    drop(c);
    tokio::task::block_in_place(|| drop(stack));
    Ok(())
}

/// A 150 N push on the flange mid-move (drive-sim's `POST /api/force`, which
/// applies it at its next plant step) → the first RPDO1 that commands quick
/// stop: the collision stop's latency through the whole chain.
async fn collision_rows(
    reps: usize,
    stack: &Stack,
    c: &Client,
    seen: &Seen,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(5)))
        .build()
        .into();
    let url = format!("{}/api/force", stack.addrs.sim.trim_end_matches('/'));
    let push =
        json!({"link": "flange", "force": [0, 150, 0], "torque": [0, 0, 0], "duration_s": 0.5})
            .to_string();
    let mut lat = Vec::new();
    for i in 0..reps {
        ensure_enabled(c).await?;
        let target = if i % 2 == 0 {
            json!([0.8, -1.0, 1.1, 0.3, 0.6, 0.2])
        } else {
            json!([-0.8, -1.3, 1.2, -0.3, 0.9, -0.2])
        };
        request(c, "move_j", json!({"target": target, "speed": 0.5})).await?;
        wait_state(c, "moving", Duration::from_secs(2)).await?;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let t = Instant::now();
        tokio::task::block_in_place(|| {
            agent
                .post(&url)
                .header("content-type", "application/json")
                .send(push.as_str())
        })
        .context("drive-sim refused the push")?;
        // Quick stop: controlword bit 1 set, bit 2 clear (CiA 402).
        let stopped = first_after(seen, t, Duration::from_secs(2), |f| {
            f.can_id & 0x7FF == 0x201
                && proto::canopen::Rpdo1::decode(f).is_ok_and(|r| r.controlword & 0x06 == 0x02)
        });
        if let Some(at) = stopped {
            lat.push(at.duration_since(t).as_secs_f64() * 1e3);
        }
        tokio::time::sleep(Duration::from_millis(600)).await;
        let _ = request(c, "reset", json!({})).await;
        let _ = wait_state(c, "disabled", Duration::from_secs(10)).await;
        let _ = request(c, "enable", json!({})).await;
    }
    ensure_enabled(c).await?;
    latency_row(
        rows,
        "150 N push on the flange mid-move → first RPDO1 commanding quick stop",
        lat,
        reps,
        "≤ 2 master cycles after the threshold crossing",
    );
    Ok(())
}

/// Console WebSocket clients, 1 to 50, each logged in as a browser is, while
/// the arm moves: the latency from a drive's TPDO1 to the console's telemetry
/// message that shows it, the rate every client gets, and the master's cycle
/// health and the console's CPU at each count.
async fn fan_out_rows(
    quick: bool,
    stack: &Stack,
    c: &Client,
    seen: &Seen,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let a = &stack.addrs;
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(10)))
        .http_status_as_error(false)
        .build()
        .into();
    let cookie = tokio::task::block_in_place(|| {
        crate::scenario::client::console_login(&agent, &a.console, "admin", ADMIN_PASSWORD)
    })?;
    let counts: &[usize] = if quick { &[1, 10] } else { &[1, 10, 20, 50] };
    let secs = if quick { 3.0 } else { 15.0 };
    let console_pid = stack
        .pids()
        .into_iter()
        .find(|(n, _)| *n == "upper-hmi")
        .map(|(_, p)| p);
    for &n in counts {
        let mut browsers = Vec::with_capacity(n);
        for i in 0..n {
            match Client::connect_console(&a.console, &cookie).await? {
                Hello::Welcome(b) => browsers.push(b),
                Hello::Refused(e) => bail!("the console refused WebSocket {}: {e}", i + 1),
            }
        }
        ensure_enabled(c).await?;
        for b in &browsers {
            b.with(|s| {
                s.recording = Some(Vec::new());
                s.recording_at.clear();
            });
        }
        let p0 = get_text(&format!("{}/metrics", a.master_http))?;
        let u0 = console_pid.and_then(proc_usage);
        let t0 = Instant::now();
        let stops = shuttle(c, secs).await?;
        let took = t0.elapsed().as_secs_f64();
        let p1 = get_text(&format!("{}/metrics", a.master_http))?;
        let u1 = console_pid.and_then(proc_usage);
        let recorded: Vec<(Vec<Value>, Vec<Instant>)> = browsers
            .iter()
            .map(|b| {
                b.with(|s| {
                    (
                        s.recording.take().unwrap_or_default(),
                        std::mem::take(&mut s.recording_at),
                    )
                })
            })
            .collect();
        drop(browsers);
        let slowest_hz = recorded
            .iter()
            .map(|(m, _)| m.len() as f64 / took)
            .fold(f64::INFINITY, f64::min);
        let (msgs, at) = &recorded[0];
        let lat = sorted(tpdo_to_ws(seen, msgs, at));
        let d = |name: &str| {
            metric(&p1, name).unwrap_or(f64::NAN) - metric(&p0, name).unwrap_or(f64::NAN)
        };
        let cpu = match (u0, u1) {
            (Some(u0), Some(u1)) => format!("{:.1} %", 100.0 * (u1.0 - u0.0) / took),
            _ => "n/a".into(),
        };
        row(
            rows,
            "console",
            format!("{n} WebSocket client(s), moving {took:.0} s: TPDO1 → telemetry on the WebSocket ({} samples)", lat.len()),
            format!(
                "p50 {:.1} ms, p99 {:.1} ms",
                pct(&lat, 0.5),
                pct(&lat, 0.99)
            ),
            "p99 ≤ 50 ms",
        );
        row(
            rows,
            "console",
            format!("{n} WebSocket client(s): slowest client's rate, master misses, console CPU"),
            format!(
                "{slowest_hz:.1} Hz, {:.0} of {:.0} master cycles missed, console {cpu}{}",
                d("modarm_master_deadline_misses_total"),
                d("modarm_master_cycles_total"),
                if stops.is_empty() {
                    String::new()
                } else {
                    format!(", stops: {}", stops.join("; "))
                }
            ),
            "30 Hz each, no master miss",
        );
    }
    Ok(())
}

/// For each telemetry message that shows joint 1 moving, the time since the
/// first TPDO1 of node 1 that carried the position it shows, ms.
///
/// Telemetry gives the position in rad from motion-ctrl's µrad registers; one
/// encoder count is 12 µrad, so the count is recovered exactly. While the joint
/// moves, each count is on the bus once, which makes the match unambiguous.
fn tpdo_to_ws(seen: &Seen, msgs: &[Value], at: &[Instant]) -> Vec<f64> {
    let frames = seen.lock().expect("not poisoned");
    let tpdos: Vec<(Instant, i32)> = frames
        .iter()
        .filter(|(_, f)| f.can_id & 0x7FF == 0x181)
        .filter_map(|(t, f)| {
            proto::canopen::Tpdo1::decode(f)
                .ok()
                .map(|p| (*t, p.position_actual))
        })
        .collect();
    let mut out = Vec::new();
    for (m, t_ws) in msgs.iter().zip(at) {
        let j = &m["joints"][0];
        let (Some(q), Some(dq)) = (j["q"].as_f64(), j["dq"].as_f64()) else {
            continue;
        };
        if dq.abs() < 0.05 {
            continue;
        }
        let counts = proto::canopen::rad_to_counts(q);
        // The latest frame with that count: an earlier pass of the shuttle
        // through the same position is not this one.
        let window = *t_ws - Duration::from_millis(500);
        if let Some((t_bus, _)) = tpdos
            .iter()
            .rev()
            .filter(|(t, _)| *t <= *t_ws)
            .take_while(|(t, _)| *t >= window)
            .find(|(_, c)| (c - counts).abs() <= 1)
        {
            out.push(t_ws.duration_since(*t_bus).as_secs_f64() * 1e3);
        }
    }
    out
}

/// The same cycles at 1 ms (bus and master): a second system, or the reason
/// it refuses to start (a cycle that does not fit on the bus is refused).
async fn one_ms_rows(
    quick: bool,
    logs: &std::path::Path,
    rows: &mut Vec<Row>,
) -> anyhow::Result<()> {
    let spec = design_spec(&[
        ("MODARM_BUS_CYCLE_US", "1000"),
        ("MODARM_MASTER_CYCLE_US", "1000"),
    ]);
    let stack = match Stack::start(&spec, &logs.join("bench-1ms.log"), 901).await {
        Ok(s) => s,
        Err(e) => {
            let why = format!("{e:#}");
            let said = std::fs::read_to_string(logs.join("bench-1ms.log"))
                .unwrap_or_default()
                .lines()
                .find(|l| l.contains("of the 1 Mbit/s bus"))
                .map(|l| l.trim_start_matches("Error: ").to_string());
            row(
                rows,
                "bus cycle 1 ms",
                "start of a system at 1 ms (bus and master)",
                format!("refused: {}", said.unwrap_or(why).replace('|', "/")),
                "runs, or is refused with the computed load",
            );
            return Ok(());
        }
    };
    let a = stack.addrs.clone();
    let c = match Client::connect(&a.master, TOKEN, "operator", None).await? {
        Hello::Welcome(c) => c,
        Hello::Refused(e) => bail!("master-pc refused the bench: {e}"),
    };
    wait_state(&c, "disabled", Duration::from_secs(20)).await?;
    enable(&c).await?;
    let m0 = get_text(&format!("{}/metrics", a.motion_http))?;
    let p0 = get_text(&format!("{}/metrics", a.master_http))?;
    let t0 = Instant::now();
    let stops = shuttle(&c, if quick { 3.0 } else { 30.0 }).await?;
    let moved = t0.elapsed().as_secs_f64();
    let m1 = get_text(&format!("{}/metrics", a.motion_http))?;
    let p1 = get_text(&format!("{}/metrics", a.master_http))?;
    let d = |a: &str, b: &str, name: &str| {
        metric(b, name).unwrap_or(f64::NAN) - metric(a, name).unwrap_or(f64::NAN)
    };
    row(
        rows,
        "bus cycle 1 ms",
        "period jitter p50 / p99 / p99.9 since start",
        jitter_quantiles(&m1, "modarm_motion_ctrl"),
        "p99 ≤ 200 µs",
    );
    row(
        rows,
        "bus cycle 1 ms",
        format!(
            "missed deadlines while moving ({moved:.0} s, {:.0} cycles), bus load",
            d(&m0, &m1, "modarm_motion_ctrl_cycles_total")
        ),
        format!(
            "{:.0}, load {:.1} %",
            d(&m0, &m1, "modarm_motion_ctrl_deadline_misses_total"),
            100.0 * metric(&m1, "modarm_motion_ctrl_bus_load_ratio").unwrap_or(f64::NAN)
        ),
        "0, ≤ 70 %",
    );
    row(
        rows,
        "master cycle 1 ms",
        format!(
            "missed deadlines while moving ({:.0} cycles), stops",
            d(&p0, &p1, "modarm_master_cycles_total")
        ),
        format!(
            "{:.0}, stops: {}",
            d(&p0, &p1, "modarm_master_deadline_misses_total"),
            if stops.is_empty() {
                "none".to_string()
            } else {
                stops.join("; ")
            }
        ),
        "0, none",
    );
    drop(c);
    tokio::task::block_in_place(|| drop(stack));
    Ok(())
}

/// One latency row: median and max of the samples, and how many of the tries gave one.
fn latency_row(rows: &mut Vec<Row>, what: &str, lat: Vec<f64>, reps: usize, target: &'static str) {
    let l = sorted(lat);
    // A p99 from fewer than 100 samples would be the maximum by another name.
    let p99 = if l.len() >= 100 {
        format!(", p99 {:.1} ms", pct(&l, 0.99))
    } else {
        String::new()
    };
    row(
        rows,
        "latency",
        format!("{what} ({} of {reps})", l.len()),
        format!(
            "median {:.1} ms{p99}, max {:.1} ms",
            pct(&l, 0.5),
            l.last().copied().unwrap_or(f64::NAN)
        ),
        target,
    );
}

/// The master's cycle, s: the bench's systems run master-pc's default.
const MASTER_PERIOD_S: f64 = master_pc::DEFAULT_CYCLE_US as f64 * 1e-6;

/// Waits a different share of a master cycle before request `i`'s sending:
/// a request sent right after a telemetry message, as each one would be
/// here, meets the master's cycle always in the same phase. The shares step
/// by the golden ratio, so any run of them covers the cycle evenly. A spin
/// that yields: tokio's timer has a millisecond grain.
async fn spread_phase(i: usize) {
    let share = (i as f64 * 0.618_033_988_749_895).fract();
    let until = Instant::now() + Duration::from_secs_f64(share * MASTER_PERIOD_S);
    while Instant::now() < until {
        tokio::task::yield_now().await;
    }
}

/// When a `move_j` from `from` to `target` at `speed`, run by master-pc's
/// planner alone, first moves joint 1's target to another encoder count, s
/// (0.1 ms steps); `None` if it never does within 2 s.
fn profile_first_count(
    assembly: &kinematics::Assembly,
    from: &[f64],
    target: &[f64],
    speed: f64,
) -> Option<f64> {
    use proto::canopen::rad_to_counts;
    let mut planner = master_pc::planner::Planner::new(assembly);
    planner.hold_at(from);
    planner.move_j(target, Some(speed)).ok()?;
    let start = rad_to_counts(from[0]);
    let mut out = master_pc::planner::Setpoint {
        q: [0.0; proto::modbus::MAX_JOINTS],
        dq: [0.0; proto::modbus::MAX_JOINTS],
    };
    let dt = 1e-4;
    (1..=20_000).find_map(|k| {
        planner.step(dt, &mut out);
        (rad_to_counts(out.q[0]) != start).then_some(f64::from(k) * dt)
    })
}

/// The period jitter's p50 / p99 / p99.9 of the cycle whose metrics start
/// with `prefix`, from a `/metrics` text. The histograms end at 5 ms: a
/// quantile past it reads NaN there.
fn jitter_quantiles(text: &str, prefix: &str) -> String {
    let us = |q: &str| match metric(text, &format!("{prefix}_period_jitter_{q}_seconds")) {
        Some(v) if v.is_finite() => format!("{:.0}", v * 1e6),
        Some(_) => "> 5000".to_string(),
        None => "n/a".to_string(),
    };
    format!("{} / {} / {} µs", us("p50"), us("p99"), us("p999"))
}

fn last_rpdo(seen: &Seen, node: u32) -> Option<proto::canopen::Rpdo1> {
    seen.lock()
        .expect("not poisoned")
        .iter()
        .rev()
        .find(|(_, f)| f.can_id & 0x7FF == 0x200 + node)
        .and_then(|(_, f)| proto::canopen::Rpdo1::decode(f).ok())
}

fn last_rpdo_target(seen: &Seen, node: u32) -> Option<i32> {
    last_rpdo(seen, node).map(|r| r.target_position)
}

/// The arrival time of the first frame after `t` that `pred` accepts, waiting up to `within`.
fn first_after(
    seen: &Seen,
    t: Instant,
    within: Duration,
    pred: impl Fn(&proto::canopen::CanFrame) -> bool,
) -> Option<Instant> {
    let deadline = Instant::now() + within;
    loop {
        let found = {
            let frames = seen.lock().expect("not poisoned");
            // In arrival order: start at the first frame from `t` on, not at
            // the first of a run that has seen hundreds of thousands.
            let from = frames.partition_point(|(at, _)| *at < t);
            frames[from..]
                .iter()
                .find(|(_, f)| pred(f))
                .map(|(at, _)| *at)
        };
        if let Some(at) = found {
            return Some(at);
        }
        if Instant::now() > deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn table(rows: &[Row]) -> String {
    let mut s = String::from("| area | figure | measured | target |\n| --- | --- | --- | --- |\n");
    for r in rows {
        s += &format!("| {} | {} | {} | {} |\n", r.area, r.what, r.value, r.target);
    }
    s
}

/// Runs the bench.
pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut rows = Vec::new();
    kinematics_rows(a.quick, &mut rows)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let system = runtime.block_on(system_rows(a.quick, &a.logs, &mut rows));
    if let Err(e) = &system {
        eprintln!("bench: the system part stopped early: {e:#}");
    }
    let system = system.and_then(|()| runtime.block_on(one_ms_rows(a.quick, &a.logs, &mut rows)));
    if let Err(e) = &system {
        eprintln!("bench: the 1 ms part stopped early: {e:#}");
    }
    let commit = std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default();
    let date = std::process::Command::new("date")
        .args(["-u", "+%Y-%m-%d %H:%M UTC"])
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mode = if a.quick {
        "quick (short runs)"
    } else {
        "full"
    };
    let section = format!(
        "Measured by `modarm bench{}` ({mode}) on {date}, commit {commit}, {cores} cores, load average {} at the end, in {:.0} s. Debug builds measure the debug code: run it from `cargo run --release -- bench`.\n\n{}",
        if a.quick { " --quick" } else { "" },
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" "),
        started.elapsed().as_secs_f64(),
        table(&rows)
    );
    print!("{section}");
    if a.write != "-" {
        let text = std::fs::read_to_string(&a.write)
            .with_context(|| format!("cannot read {}", a.write))?;
        let (begin, end) = ("<!-- bench:begin -->", "<!-- bench:end -->");
        let (Some(i), Some(j)) = (text.find(begin), text.find(end)) else {
            bail!("{} has no {begin} … {end} section to replace", a.write);
        };
        let new = format!("{}{begin}\n{section}{}", &text[..i], &text[j..]);
        std::fs::write(&a.write, new).with_context(|| format!("cannot write {}", a.write))?;
        eprintln!("bench: wrote {}", a.write);
    }
    system
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bucket_quantiles_read_the_difference_of_two_scrapes() {
        let h = |a: u32, b: u32, c: u32| {
            format!(
                "x_bucket{{le=\"0.0001\"}} {a}\nx_bucket{{le=\"0.001\"}} {b}\nx_bucket{{le=\"+Inf\"}} {c}\n"
            )
        };
        // 100 new observations: 60 under 100 µs, 39 under 1 ms, 1 beyond.
        let (p50, p99, n) = bucket_quantiles(&h(5, 10, 10), &h(65, 109, 110), "x").unwrap();
        assert_eq!((p50, p99, n), (0.0001, 0.001, 100.0));
        assert_eq!(bucket_quantiles(&h(5, 10, 10), &h(5, 10, 10), "x"), None);
        assert_eq!(bucket_quantiles("", &h(1, 1, 1), "x"), None);
    }

    #[test]
    fn the_profile_alone_takes_tens_of_milliseconds_to_move_joint_1_a_count() {
        let a = kinematics::Assembly::builtin("paper-6dof").unwrap();
        // Joint 1 on a count's centre: its target moves when it has gone half a count.
        let centre = proto::canopen::counts_to_rad(proto::canopen::rad_to_counts(0.3));
        let from = [centre, -0.6, 1.2, 0.2, 0.7, -0.4];
        let mut to = from;
        to[0] += 0.05;
        let half = profile_first_count(&a, &from, &to, 0.5).unwrap();
        let full = profile_first_count(&a, &from, &to, 1.0).unwrap();
        assert!((0.005..0.05).contains(&half), "{half} s");
        assert!(full < half, "{full} s at full speed, {half} s at half");
        // Starting just short of a count boundary, the first count comes sooner.
        let edge = centre + 0.49 * 1.2e-5;
        let mut from_edge = from;
        from_edge[0] = edge;
        let mut to_edge = from_edge;
        to_edge[0] += 0.05;
        let soon = profile_first_count(&a, &from_edge, &to_edge, 0.5).unwrap();
        assert!(soon < half, "{soon} s from the edge, {half} s from a count");
        assert_eq!(profile_first_count(&a, &from, &from, 0.5), None);
    }
}
