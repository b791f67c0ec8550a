//! Runs one scenario's steps against a system and collects its figures.

use std::collections::HashMap;
use std::time::Duration;

use anyhow::{anyhow, bail, Context};
use nalgebra::{Rotation3, Vector3};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::time::Instant;

use super::client::{Client, Hello, Seen};
use super::file::{Condition, MeasureKind, Scenario, Step, ValueCheck, Via, EXPECT_OK};
use super::stack::{Stack, ADMIN_PASSWORD, TOKEN};

/// One measured figure.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Figure {
    /// Its name.
    pub name: String,
    /// The value.
    pub value: f64,
    /// Its unit.
    pub unit: &'static str,
    /// The largest value that passes, if any.
    pub max: Option<f64>,
    /// The smallest value that passes, if any.
    pub min: Option<f64>,
}

impl Figure {
    fn passes(&self) -> bool {
        self.max.is_none_or(|m| self.value <= m) && self.min.is_none_or(|m| self.value >= m)
    }
}

/// What a scenario runs against.
pub enum Target<'a> {
    /// A system the runner started: every step is available.
    Local(&'a mut Stack),
    /// A running stack reached only through its console (e.g. under compose):
    /// requests over the console's WebSocket, drive-sim through its proxy.
    Console(Console),
}

/// A console to log in to.
pub struct Console {
    /// Its base URL, e.g. `http://127.0.0.1:8080`.
    pub base: String,
    /// The user (an operator or admin).
    pub user: String,
    /// Its password.
    pub password: String,
    /// The session cookie, once logged in.
    pub cookie: Option<String>,
}

/// The state of one run.
pub struct Runner<'a> {
    target: Target<'a>,
    clients: HashMap<String, Client>,
    /// Figures measured so far.
    pub figures: Vec<Figure>,
    agent: ureq::Agent,
    /// When the last step that acted on the system (a request, a fault, a
    /// kill …) did so: what a `wait` with `measure` counts from.
    last_action: Instant,
    /// The session cookie of the local system's console, once logged in.
    local_cookie: Option<String>,
}

/// States that end a wait for anything else.
const STOPS: [&str; 3] = ["fault", "protective_stop", "emergency_stop"];

const DEFAULT_RESPONSE_TIMEOUT: Duration = Duration::from_secs(30);

impl<'a> Runner<'a> {
    /// A runner on `target`.
    pub fn new(target: Target<'a>) -> Self {
        Runner {
            target,
            clients: HashMap::new(),
            figures: Vec::new(),
            agent: ureq::Agent::config_builder()
                .timeout_global(Some(Duration::from_secs(10)))
                .http_status_as_error(false)
                .build()
                .into(),
            last_action: Instant::now(),
            local_cookie: None,
        }
    }

    /// Runs every step; the error names the step that failed.
    pub async fn run(&mut self, s: &Scenario) -> anyhow::Result<()> {
        if s.connect_operator {
            self.connect("op", "operator", None, None, Via::Master)
                .await?
                .map_err(|e| anyhow!("the operator link was refused: {e}"))?;
            // The system is up when master-pc has its Modbus link (through a
            // proxy that takes a moment longer).
            let c = self.client("op")?;
            let up = c
                .until(Duration::from_secs(20), |s| {
                    s.telemetry
                        .as_ref()
                        .filter(|t| t["state"] != "disconnected")
                        .map(|_| ())
                })
                .await;
            if up.is_none() {
                bail!("master-pc did not reach motion-ctrl within 20 s of the start");
            }
            if matches!(self.target, Target::Console(_)) {
                // A running stack is not fresh: bring the arm to disabled as an
                // operator would (each of these is refused harmlessly when it
                // does not apply), so every scenario starts from the same state.
                let c = self.client("op")?;
                for op in ["stop", "estop_release", "reset", "disable"] {
                    let id = c.next_id();
                    c.send_request(id, op, &json!({})).await?;
                    let _ = c.response(id, Duration::from_secs(10)).await;
                }
                let disabled = c
                    .until(Duration::from_secs(15), |s| {
                        s.telemetry
                            .as_ref()
                            .filter(|t| t["state"] == "disabled")
                            .map(|_| ())
                    })
                    .await;
                if disabled.is_none() {
                    let t = c.with(|s| s.telemetry.clone()).unwrap_or_default();
                    bail!(
                        "the running stack did not come to disabled before the scenario: {} {}",
                        t["state"],
                        t["faults"]
                    );
                }
            }
        }
        for (i, step) in s.steps.iter().enumerate() {
            self.step(step)
                .await
                .with_context(|| format!("step {} ({})", i + 1, describe(step)))?;
        }
        Ok(())
    }

    async fn connect(
        &mut self,
        name: &str,
        role: &str,
        client_id: Option<&str>,
        token: Option<&str>,
        via: Via,
    ) -> anyhow::Result<Result<&Client, Value>> {
        let hello = match &self.target {
            Target::Local(s) if via == Via::Console => {
                if role != "operator" || client_id.is_some() || token.is_some() {
                    bail!("a link via the console is a logged-in browser: role, client_id and token are for master-pc's own link");
                }
                let base = s.addrs.console.clone();
                let cookie = match &self.local_cookie {
                    Some(c) => c.clone(),
                    None => {
                        let c = tokio::task::block_in_place(|| {
                            super::client::console_login(
                                &self.agent,
                                &base,
                                "admin",
                                ADMIN_PASSWORD,
                            )
                        })?;
                        self.local_cookie = Some(c.clone());
                        c
                    }
                };
                Client::connect_console(&base, &cookie).await?
            }
            Target::Local(s) => {
                let addr = s.addrs.master.clone();
                Client::connect(&addr, token.unwrap_or(TOKEN), role, client_id).await?
            }
            Target::Console(_) => {
                if role != "operator" || client_id.is_some() || token.is_some() {
                    bail!("through a console a link is a logged-in browser: role, client_id and token are for master-pc's own link; run without --target");
                }
                let (base, cookie) = self.console_cookie()?;
                Client::connect_console(&base, &cookie).await?
            }
        };
        match hello {
            Hello::Welcome(c) => {
                self.clients.insert(name.to_string(), c);
                Ok(Ok(&self.clients[name]))
            }
            Hello::Refused(e) => Ok(Err(e)),
        }
    }

    fn stack(&mut self) -> anyhow::Result<&mut Stack> {
        match &mut self.target {
            Target::Local(s) => Ok(s),
            Target::Console(c) => bail!(
                "this step needs a system the runner starts itself (processes, proxies, \
                 ports); {} is reached only through its console: run without --target",
                c.base
            ),
        }
    }

    /// drive-sim's URL for `path` (`/api/…`), and the cookie the call needs.
    fn sim_url(&self, path: &str) -> (String, Option<String>) {
        match &self.target {
            Target::Local(s) => (format!("{}{path}", s.addrs.sim), None),
            Target::Console(c) => (
                format!(
                    "{}/api/sim{}",
                    c.base.trim_end_matches('/'),
                    path.strip_prefix("/api").unwrap_or(path)
                ),
                c.cookie.clone(),
            ),
        }
    }

    /// Logs in to the console once; the session cookie.
    fn console_cookie(&mut self) -> anyhow::Result<(String, String)> {
        let Target::Console(c) = &mut self.target else {
            bail!("not a console target");
        };
        if let Some(cookie) = &c.cookie {
            return Ok((c.base.clone(), cookie.clone()));
        }
        let cookie = tokio::task::block_in_place(|| {
            super::client::console_login(&self.agent, &c.base, &c.user, &c.password)
        })?;
        c.cookie = Some(cookie.clone());
        Ok((c.base.clone(), cookie))
    }

    fn client(&self, name: &str) -> anyhow::Result<&Client> {
        self.clients
            .get(name)
            .ok_or_else(|| anyhow!("no link named {name:?}: open it with a connect step first"))
    }

    async fn step(&mut self, step: &Step) -> anyhow::Result<()> {
        let acts = !matches!(
            step,
            Step::Wait { .. }
                | Step::Hold { .. }
                | Step::Response { .. }
                | Step::Record { .. }
                | Step::Measure { .. }
                | Step::Sleep { .. }
                | Step::Healthy {}
        );
        if acts {
            self.last_action = Instant::now();
        }
        match step {
            Step::Request {
                client,
                op,
                args,
                id,
                expect,
                check,
                timeout_s,
                no_wait,
            } => {
                let c = self.client(client)?;
                let id = id.unwrap_or_else(|| c.next_id());
                let args = args.clone().unwrap_or_else(|| json!({}));
                c.send_request(id, op, &args).await?;
                if *no_wait {
                    return Ok(());
                }
                let r = c
                    .response(
                        id,
                        timeout_s.map_or(DEFAULT_RESPONSE_TIMEOUT, Duration::from_secs_f64),
                    )
                    .await?;
                expect_response(&r, expect)?;
                let body = if r["ok"] == json!(true) {
                    &r["result"]
                } else {
                    &r["error"]
                };
                for ch in check {
                    check_value(body, ch).with_context(|| format!("in the response {r}"))?;
                }
                Ok(())
            }
            Step::Response {
                client,
                id,
                expect,
                timeout_s,
            } => {
                let r = self
                    .client(client)?
                    .response(
                        *id,
                        timeout_s.map_or(DEFAULT_RESPONSE_TIMEOUT, Duration::from_secs_f64),
                    )
                    .await?;
                expect_response(&r, expect)
            }
            Step::Line {
                client,
                text,
                oversized_bytes,
                expect,
            } => {
                let c = self.client(client)?;
                let line = match (text, oversized_bytes) {
                    (Some(t), _) => t.clone(),
                    (None, Some(n)) => format!(
                        "{{\"type\":\"request\",\"id\":1,\"op\":\"{}\"}}",
                        "x".repeat(*n)
                    ),
                    _ => unreachable!("checked when the file was read"),
                };
                let before = c.with(|s| s.garbage.len());
                c.send_line(&line).await?;
                // A line without an id gets a response without one (id null),
                // which the reader keeps as an unmatched line: look at both.
                let got = c
                    .until(Duration::from_secs(10), |s: &mut Seen| {
                        if expect == "closed" {
                            return s.closed.clone();
                        }
                        let fresh: Vec<Value> = s.garbage[before..]
                            .iter()
                            .filter_map(|l| serde_json::from_str(l).ok())
                            .chain(s.responses.values().cloned())
                            .collect();
                        fresh
                            .into_iter()
                            .find(|r| r["type"] == "response" && r["ok"] == json!(false))
                            .map(|r| r.to_string())
                    })
                    .await
                    .ok_or_else(|| {
                        anyhow!("no answer to the line within 10 s (expected {expect})")
                    })?;
                if expect != "closed" {
                    let r: Value = serde_json::from_str(&got)?;
                    expect_response(&r, expect)?;
                }
                Ok(())
            }
            Step::Wait {
                client,
                until,
                timeout_s,
                measure,
                max_s,
            } => {
                let started = self.last_action;
                self.wait_for(client, until, Duration::from_secs_f64(*timeout_s))
                    .await?;
                if let Some(name) = measure {
                    self.figures.push(Figure {
                        name: name.clone(),
                        value: started.elapsed().as_secs_f64(),
                        unit: "s",
                        max: *max_s,
                        min: None,
                    });
                    let f = self.figures.last().expect("pushed");
                    if !f.passes() {
                        bail!(
                            "{name} = {:.4} s, above {:.4} s",
                            f.value,
                            max_s.unwrap_or(0.0)
                        );
                    }
                }
                Ok(())
            }
            Step::Hold {
                client,
                condition,
                duration_s,
                still_deg,
            } => {
                let c = self.client(client)?;
                // A link opened just now may not have had its first telemetry yet.
                c.until(Duration::from_secs(2), |s| s.telemetry.as_ref().map(|_| ()))
                    .await;
                let first = joints_deg(&latest(c)?);
                let end = Instant::now() + Duration::from_secs_f64(*duration_s);
                while Instant::now() < end {
                    let t = latest(c)?;
                    if let Some(why) = self.unmet(&t, c, condition).await? {
                        bail!("stopped holding: {why}");
                    }
                    if let Some(limit) = still_deg {
                        let now = joints_deg(&t);
                        let moved = first
                            .iter()
                            .zip(&now)
                            .map(|(a, b)| (a - b).abs())
                            .fold(0.0, f64::max);
                        if moved > *limit {
                            bail!("the arm moved {moved:.4}° (more than {limit}°): {now:?}");
                        }
                    }
                    if c.with(|s| s.closed.clone()).is_some() {
                        bail!("the link closed while holding");
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                Ok(())
            }
            Step::Sim {
                method,
                path,
                body,
                expect_status,
            } => {
                let (url, cookie) = self.sim_url(path);
                let (status, text) = self.http(method, &url, body.as_ref(), cookie.as_deref())?;
                if status != *expect_status {
                    bail!("drive-sim answered {status} (expected {expect_status}): {text:.300}");
                }
                Ok(())
            }
            Step::Kill { tier, signal } => self.stack()?.kill(*tier, signal).await,
            Step::Restart { tier } => self.stack()?.restart(*tier).await,
            Step::Freeze { tier, ms } => self.stack()?.freeze(*tier, *ms).await,
            Step::Proxy {
                link,
                mode,
                delay_ms,
            } => self
                .stack()?
                .proxy(*link, *mode, Duration::from_millis(delay_ms.unwrap_or(0))),
            Step::Connect {
                client,
                role,
                client_id,
                token,
                expect,
                granted,
                via,
            } => {
                let role = match role {
                    super::file::AskRole::Operator => "operator",
                    super::file::AskRole::Observer => "observer",
                };
                match self
                    .connect(client, role, client_id.as_deref(), token.as_deref(), *via)
                    .await?
                {
                    Ok(c) => {
                        if expect != EXPECT_OK {
                            bail!("welcomed, but {expect} was expected: {}", c.welcome);
                        }
                        if let Some(g) = granted {
                            let got = c.welcome["role"].as_str().unwrap_or("(none)");
                            if got != g {
                                bail!("granted {got}, expected {g}: {}", c.welcome);
                            }
                        }
                        Ok(())
                    }
                    Err(refusal) => {
                        let code = refusal["error"]["code"]
                            .as_str()
                            .or(refusal["code"].as_str())
                            .unwrap_or("(no code)");
                        if expect == EXPECT_OK || expect != code {
                            bail!("hello refused ({refusal}), expected {expect}");
                        }
                        Ok(())
                    }
                }
            }
            Step::Partition { action } => {
                let cut = *action == super::file::PartitionAction::Cut;
                self.stack()?.partition(cut)?;
                self.last_action = Instant::now();
                Ok(())
            }
            Step::Disconnect { client } => {
                self.clients
                    .remove(client)
                    .ok_or_else(|| anyhow!("no link named {client:?}"))?;
                Ok(())
            }
            Step::Bytes {
                port,
                text,
                random,
                seed,
            } => {
                let addr = self.stack()?.addrs.socket(*port);
                let bytes = match (text, random) {
                    (Some(t), _) => t.as_bytes().to_vec(),
                    (None, Some(n)) => random_bytes(*n, seed.unwrap_or(1)),
                    _ => unreachable!("checked when the file was read"),
                };
                let mut s = tokio::net::TcpStream::connect(&addr)
                    .await
                    .with_context(|| format!("cannot connect to {addr}"))?;
                // The service may close the connection on the garbage: fine.
                let _ = s.write_all(&bytes).await;
                let mut sink = vec![0u8; 4096];
                let _ = tokio::time::timeout(Duration::from_millis(500), s.read(&mut sink)).await;
                Ok(())
            }
            Step::Modbus {
                function,
                address,
                count,
                values,
                expect_exception,
            } => {
                modbus(
                    &self.stack()?.addrs.modbus.clone(),
                    *function,
                    *address,
                    *count,
                    values,
                    *expect_exception,
                )
                .await
            }
            Step::CanFrames { count, seed } => {
                let bus = self.stack()?.addrs.can.clone();
                can_frames(&bus, *count, *seed).await
            }
            Step::Healthy {} => {
                let urls = match &self.target {
                    Target::Local(s) => s.health_urls(),
                    Target::Console(c) => {
                        vec![(
                            "upper-hmi",
                            format!("{}/healthz", c.base.trim_end_matches('/')),
                        )]
                    }
                };
                for (name, url) in urls {
                    tokio::task::block_in_place(|| {
                        crate::health::probe(&url, Duration::from_secs(3))
                    })
                    .with_context(|| format!("{name} is not healthy"))?;
                }
                Ok(())
            }
            Step::Record { client } => {
                self.client(client)?.with(|s| {
                    s.recording = Some(Vec::new());
                    s.recording_at.clear();
                });
                Ok(())
            }
            Step::Measure {
                client,
                name,
                kind,
                from_mm,
                to_mm,
                max,
                min,
            } => {
                let samples = self
                    .client(client)?
                    .with(|s| s.recording.take())
                    .ok_or_else(|| {
                        anyhow!("nothing recorded: put a record step before this one")
                    })?;
                let (value, unit) = measure(*kind, &samples, *from_mm, *to_mm)?;
                let f = Figure {
                    name: name.clone(),
                    value,
                    unit,
                    max: *max,
                    min: *min,
                };
                let ok = f.passes();
                self.figures.push(f);
                if !ok {
                    bail!(
                        "{name} = {value:.4} {unit}, outside [{}, {}]",
                        fmt_opt(*min),
                        fmt_opt(*max)
                    );
                }
                Ok(())
            }
            Step::Sleep { seconds } => {
                tokio::time::sleep(Duration::from_secs_f64(*seconds)).await;
                Ok(())
            }
        }
    }

    fn http(
        &self,
        method: &str,
        url: &str,
        body: Option<&Value>,
        cookie: Option<&str>,
    ) -> anyhow::Result<(u16, String)> {
        let cookie = cookie.unwrap_or("");
        tokio::task::block_in_place(|| {
            let mut r = match (method, body) {
                ("GET", _) => self.agent.get(url).header("cookie", cookie).call(),
                ("DELETE", _) => self.agent.delete(url).header("cookie", cookie).call(),
                (_, Some(b)) => self
                    .agent
                    .post(url)
                    .header("cookie", cookie)
                    .header("content-type", "application/json")
                    .send(b.to_string()),
                (_, None) => self.agent.post(url).header("cookie", cookie).send_empty(),
            }
            .with_context(|| format!("{method} {url} failed"))?;
            let status = r.status().as_u16();
            let text = r.body_mut().read_to_string().unwrap_or_default();
            Ok((status, text))
        })
    }

    async fn wait_for(
        &self,
        client: &str,
        cond: &Condition,
        timeout: Duration,
    ) -> anyhow::Result<()> {
        let deadline = Instant::now() + timeout;
        if cond.plant_only() {
            // Only the plant is asked about: no link is needed (it may be down).
            loop {
                let why = self.unmet_plant(cond).await?;
                match why {
                    None => return Ok(()),
                    Some(why) if Instant::now() > deadline => {
                        bail!("not within {timeout:?}: {why}")
                    }
                    Some(_) => tokio::time::sleep(Duration::from_millis(20)).await,
                }
            }
        }
        let c = self.client(client)?;
        let initial = c.with(|s| s.telemetry.as_ref().map(|t| t["state"].clone()));
        loop {
            let why = match c.with(|s| s.telemetry.clone()) {
                Some(t) => match self.unmet(&t, c, cond).await? {
                    None => return Ok(()),
                    // A stop entered during the wait that the condition does not
                    // ask for (by state, fault or event) ends it at once.
                    Some(why)
                        if STOPS.contains(&t["state"].as_str().unwrap_or(""))
                            && cond.state.as_deref() != t["state"].as_str()
                            && cond.fault.is_none()
                            && cond.event.is_none()
                            && initial.as_ref() != Some(&t["state"]) =>
                    {
                        bail!("the arm stopped: {why}");
                    }
                    Some(why) => why,
                },
                None => "no telemetry yet".to_string(),
            };
            if let Some(closed) = c.with(|s| s.closed.clone()) {
                bail!("{closed} while waiting ({why})");
            }
            if Instant::now() > deadline {
                bail!("not within {timeout:?}: {why}");
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Why `cond` does not hold on telemetry `t` (and the plant), or None when it holds.
    async fn unmet(
        &self,
        t: &Value,
        c: &Client,
        cond: &Condition,
    ) -> anyhow::Result<Option<String>> {
        if let Some(want) = &cond.state {
            if t["state"].as_str() != Some(want) {
                return Ok(Some(format!(
                    "state is {} (waiting for {want}); faults {}",
                    t["state"], t["faults"]
                )));
            }
        }
        if let Some(want) = &cond.joints_deg {
            let tol = cond.tol_deg.unwrap_or(0.01);
            let got = joints_deg(t);
            if got.len() != want.len() || got.iter().zip(want).any(|(a, b)| (a - b).abs() > tol) {
                return Ok(Some(format!(
                    "joints {} ° (want {want:?} ± {tol})",
                    fmt_list(&got)
                )));
            }
        }
        if let Some(want) = cond.tcp_mm {
            let tol = cond.tol_mm.unwrap_or(0.1);
            let got = tcp_mm(t);
            let d = (Vector3::from(got) - Vector3::from(want)).norm();
            if d > tol {
                return Ok(Some(format!(
                    "flange at {} mm, {d:.4} mm from {want:?} (tol {tol})",
                    fmt_list(&got)
                )));
            }
        }
        if let Some(want) = cond.rpy_deg {
            let tol = cond.tol_deg.unwrap_or(0.01);
            let got = rpy_deg(t);
            let angle = rotation_between(got, want);
            if angle > tol {
                return Ok(Some(format!(
                    "flange rpy {} °, {angle:.4}° from {want:?} (tol {tol})",
                    fmt_list(&got)
                )));
            }
        }
        if let Some(want) = &cond.drives {
            let drives: Vec<&str> = t["joints"]
                .as_array()
                .map(|a| a.iter().filter_map(|j| j["drive"].as_str()).collect())
                .unwrap_or_default();
            if drives.is_empty() || drives.iter().any(|d| d != want) {
                return Ok(Some(format!("drives {drives:?} (want all {want})")));
            }
        }
        if let Some(want) = &cond.fault {
            let any = t["faults"].as_array().is_some_and(|f| {
                f.iter()
                    .any(|x| x.as_str().is_some_and(|s| s.contains(want.as_str())))
            });
            if !any {
                return Ok(Some(format!(
                    "no fault mentions {want:?}; faults {}",
                    t["faults"]
                )));
            }
        }
        if let Some(want) = &cond.event {
            let seen = c.with(|s| s.events.iter().any(|e| e["kind"].as_str() == Some(want)));
            if !seen {
                let kinds = c.with(|s| {
                    s.events
                        .iter()
                        .map(|e| e["kind"].to_string())
                        .collect::<Vec<_>>()
                });
                return Ok(Some(format!("no {want} event yet (events: {kinds:?})")));
            }
        }
        for ch in &cond.telemetry {
            if let Err(e) = check_value(t, ch) {
                return Ok(Some(format!("telemetry: {e:#}")));
            }
        }
        self.unmet_plant(cond).await
    }

    /// Why the plant checks of `cond` do not hold, or None when they do.
    async fn unmet_plant(&self, cond: &Condition) -> anyhow::Result<Option<String>> {
        if !cond.plant.is_empty() {
            let (status, text) = {
                let (url, cookie) = self.sim_url("/api/state");
                self.http("GET", &url, None, cookie.as_deref())?
            };
            if status != 200 {
                return Ok(Some(format!("drive-sim's state answered {status}")));
            }
            let plant: Value =
                serde_json::from_str(&text).context("drive-sim's state is not JSON")?;
            for ch in &cond.plant {
                if let Err(e) = check_value(&plant, ch) {
                    return Ok(Some(format!("plant: {e:#}")));
                }
            }
        }
        Ok(None)
    }
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v}"))
}

fn fmt_list(v: &[f64]) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.4}")).collect();
    format!("[{}]", parts.join(", "))
}

fn latest(c: &Client) -> anyhow::Result<Value> {
    c.with(|s| s.telemetry.clone())
        .ok_or_else(|| anyhow!("no telemetry on this link yet"))
}

fn joints_deg(t: &Value) -> Vec<f64> {
    t["joints"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|j| j["q"].as_f64().unwrap_or(f64::NAN).to_degrees())
                .collect()
        })
        .unwrap_or_default()
}

fn tcp_mm(t: &Value) -> [f64; 3] {
    let p = |i: usize| t["tcp"]["position"][i].as_f64().unwrap_or(f64::NAN) * 1000.0;
    [p(0), p(1), p(2)]
}

fn rpy_deg(t: &Value) -> [f64; 3] {
    let a = |i: usize| t["tcp"]["rpy"][i].as_f64().unwrap_or(f64::NAN).to_degrees();
    [a(0), a(1), a(2)]
}

/// The angle between two orientations given as (α, β, γ) degrees, R = Rz(α)·Ry(β)·Rx(γ), in degrees.
pub fn rotation_between(a: [f64; 3], b: [f64; 3]) -> f64 {
    let r = |v: [f64; 3]| {
        Rotation3::from_euler_angles(v[2].to_radians(), v[1].to_radians(), v[0].to_radians())
    };
    (r(a).inverse() * r(b)).angle().to_degrees()
}

fn expect_response(r: &Value, expect: &str) -> anyhow::Result<()> {
    let ok = r["ok"] == json!(true);
    match (ok, expect == EXPECT_OK) {
        (true, true) => Ok(()),
        (true, false) => bail!("answered ok, expected error {expect}: {r}"),
        (false, true) => bail!("answered an error, expected ok: {}", r["error"]),
        (false, false) => {
            let code = r["error"]["code"].as_str().unwrap_or("");
            let message = r["error"]["message"].as_str().unwrap_or("");
            if code != expect {
                bail!("answered error {code}, expected {expect}: {message}");
            }
            if message.trim().is_empty() {
                bail!("error {code} carries no message a person can act on: {r}");
            }
            Ok(())
        }
    }
}

/// The values at `pointer`, where a `*` segment stands for every element of an array.
fn values_at<'v>(v: &'v Value, pointer: &str) -> Vec<&'v Value> {
    let Some((head, rest)) = pointer.split_once("/*") else {
        return v.pointer(pointer).into_iter().collect();
    };
    match v.pointer(head).and_then(Value::as_array) {
        Some(items) => items.iter().flat_map(|x| values_at(x, rest)).collect(),
        None => Vec::new(),
    }
}

/// Checks one [`ValueCheck`] on `doc`.
pub fn check_value(doc: &Value, ch: &ValueCheck) -> anyhow::Result<()> {
    let found = values_at(doc, &ch.pointer);
    if found.is_empty() {
        bail!("nothing at {}", ch.pointer);
    }
    for v in found {
        if let Some(want) = &ch.equals {
            let same = match (v.as_f64(), want.as_f64()) {
                (Some(a), Some(b)) => a == b,
                _ => v == want,
            };
            if !same {
                bail!("{} is {v}, expected {want}", ch.pointer);
            }
        }
        if ch.min.is_some() || ch.max.is_some() {
            let x = v
                .as_f64()
                .ok_or_else(|| anyhow!("{} is {v}, not a number", ch.pointer))?;
            if ch.min.is_some_and(|m| x < m) || ch.max.is_some_and(|m| x > m) {
                bail!(
                    "{} is {x}, outside [{}, {}]",
                    ch.pointer,
                    fmt_opt(ch.min),
                    fmt_opt(ch.max)
                );
            }
        }
        if let Some(n) = ch.min_len {
            let len = v
                .as_array()
                .map(Vec::len)
                .ok_or_else(|| anyhow!("{} is {v}, not an array", ch.pointer))?;
            if len < n {
                bail!("{} has {len} elements, fewer than {n}", ch.pointer);
            }
        }
        if let Some(sub) = &ch.contains {
            let text = v
                .as_str()
                .map(str::to_string)
                .unwrap_or_else(|| v.to_string());
            if !text.contains(sub.as_str()) {
                bail!("{} is {text:?}, which does not contain {sub:?}", ch.pointer);
            }
        }
    }
    Ok(())
}

fn measure(
    kind: MeasureKind,
    samples: &[Value],
    from: Option<[f64; 3]>,
    to: Option<[f64; 3]>,
) -> anyhow::Result<(f64, &'static str)> {
    if samples.is_empty() && kind != MeasureKind::Samples {
        bail!("no telemetry was recorded");
    }
    Ok(match kind {
        MeasureKind::Samples => (samples.len() as f64, "messages"),
        MeasureKind::LineDeviation => {
            let a = Vector3::from(from.expect("checked when read"));
            let b = Vector3::from(to.expect("checked when read"));
            let dir = (b - a).normalize();
            let dev = samples
                .iter()
                .map(|t| {
                    let p = Vector3::from(tcp_mm(t)) - a;
                    (p - dir * p.dot(&dir)).norm()
                })
                .fold(0.0, f64::max);
            (dev, "mm")
        }
        MeasureKind::MaxTauExt => {
            let m = samples
                .iter()
                .flat_map(|t| t["joints"].as_array().cloned().unwrap_or_default())
                .filter_map(|j| j["tau_ext"].as_f64())
                .fold(0.0, |m: f64, x| m.max(x.abs()));
            (m, "N·m")
        }
        MeasureKind::MaxJointTravel => {
            let first = joints_deg(&samples[0]);
            let m = samples
                .iter()
                .flat_map(|t| {
                    joints_deg(t)
                        .into_iter()
                        .zip(first.clone())
                        .map(|(a, b)| (a - b).abs())
                        .collect::<Vec<_>>()
                })
                .fold(0.0, f64::max);
            (m, "°")
        }
    })
}

fn random_bytes(n: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            // splitmix64
            x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            (z ^ (z >> 31)) as u8
        })
        .collect()
}

async fn modbus(
    addr: &str,
    function: u8,
    address: u16,
    count: u16,
    values: &[u16],
    expect: Option<u8>,
) -> anyhow::Result<()> {
    use tokio_modbus::client::{Reader, Writer};
    use tokio_modbus::prelude::*;
    if ![3, 4, 6, 16, 23].contains(&function) {
        return raw_modbus(addr, function, expect).await;
    }
    let sa: std::net::SocketAddr = addr.parse().context("motion-ctrl's Modbus address")?;
    let mut ctx = tokio::time::timeout(Duration::from_secs(5), tcp::connect_slave(sa, Slave(1)))
        .await
        .map_err(|_| anyhow!("connecting to motion-ctrl's Modbus took over 5 s"))?
        .context("cannot connect to motion-ctrl's Modbus server")?;
    let outcome: Result<(), ExceptionCode> = {
        let call = async {
            match function {
                3 => ctx
                    .read_holding_registers(address, count)
                    .await
                    .map(|r| r.map(drop)),
                4 => ctx
                    .read_input_registers(address, count)
                    .await
                    .map(|r| r.map(drop)),
                6 => {
                    ctx.write_single_register(address, values.first().copied().unwrap_or(0))
                        .await
                }
                16 => ctx.write_multiple_registers(address, values).await,
                23 => ctx
                    .read_write_multiple_registers(address, count, address, values)
                    .await
                    .map(|r| r.map(drop)),
                _ => unreachable!("sent raw above"),
            }
        };
        tokio::time::timeout(Duration::from_secs(5), call)
            .await
            .map_err(|_| anyhow!("motion-ctrl did not answer function {function} within 5 s"))?
            .with_context(|| format!("function {function} at {address} failed on the transport"))?
    };
    match (outcome, expect) {
        (Ok(()), None) => Ok(()),
        (Ok(()), Some(e)) => {
            bail!("function {function} at {address} succeeded, expected exception {e:02}")
        }
        (Err(code), None) => bail!(
            "function {function} at {address}: exception {:02} ({code:?})",
            u8::from(code)
        ),
        (Err(code), Some(e)) if u8::from(code) == e => Ok(()),
        (Err(code), Some(e)) => bail!(
            "function {function} at {address}: exception {:02} ({code:?}), expected {e:02}",
            u8::from(code)
        ),
    }
}

/// A request with a function code tokio-modbus has no call for, as raw
/// Modbus TCP: MBAP header (transaction 1, protocol 0, length, unit 1), the
/// function code and a well-formed body; the answer must be that function's exception.
async fn raw_modbus(addr: &str, function: u8, expect: Option<u8>) -> anyhow::Result<()> {
    let mut s = tokio::net::TcpStream::connect(addr)
        .await
        .with_context(|| format!("cannot connect to motion-ctrl's Modbus server at {addr}"))?;
    // A well-formed body for the function, so that only the function is wrong.
    let body: &[u8] = match function {
        17 => &[],                 // report server id: no data
        43 => &[0x0E, 0x01, 0x00], // read device identification, basic, from object 0
        _ => &[0, 0, 0, 1],        // address 0, quantity 1
    };
    let mut frame = vec![0, 1, 0, 0, 0, 2 + body.len() as u8, 1, function];
    frame.extend_from_slice(body);
    s.write_all(&frame).await?;
    let mut head = [0u8; 9];
    tokio::time::timeout(Duration::from_secs(5), s.read_exact(&mut head))
        .await
        .map_err(|_| anyhow!("motion-ctrl did not answer function {function} within 5 s"))?
        .with_context(|| format!("motion-ctrl closed the connection on function {function}"))?;
    let (fc, code) = (head[7], head[8]);
    match expect {
        Some(e) if fc == function | 0x80 && code == e => Ok(()),
        Some(e) => bail!("function {function}: answered function {fc:#04x} code {code:02}, expected exception {e:02}"),
        None => bail!("function {function} has no call here; expect its exception"),
    }
}

async fn can_frames(bus: &str, count: usize, seed: u64) -> anyhow::Result<()> {
    let spec: canbus::BusSpec = bus.parse().with_context(|| format!("the bus {bus}"))?;
    let b = canbus::Bus::open(&spec).context("cannot open the scenario's bus")?;
    let bytes = random_bytes(count * 11, seed.max(1));
    for chunk in bytes.chunks(11) {
        let id = (u16::from(chunk[0]) << 8 | u16::from(chunk[1])) & 0x7FF;
        let len = usize::from(chunk[2] % 9);
        let frame =
            proto::canopen::CanFrame::new(id, &chunk[3..3 + len]).expect("11 bits, ≤ 8 bytes");
        b.send(&frame).await.context("cannot send on the bus")?;
        tokio::time::sleep(Duration::from_micros(200)).await;
    }
    Ok(())
}

fn describe(step: &Step) -> String {
    match step {
        Step::Request { op, client, .. } => format!("request {op} on {client}"),
        Step::Response { id, .. } => format!("response {id}"),
        Step::Line { .. } => "raw line".into(),
        Step::Wait { .. } => "wait".into(),
        Step::Hold { duration_s, .. } => format!("hold {duration_s} s"),
        Step::Sim { method, path, .. } => format!("sim {method} {path}"),
        Step::Kill { tier, .. } => format!("kill {}", tier.name()),
        Step::Restart { tier } => format!("restart {}", tier.name()),
        Step::Freeze { tier, ms } => format!("freeze {} {ms} ms", tier.name()),
        Step::Proxy { link, mode, .. } => format!("proxy {} {mode:?}", link.name()),
        Step::Connect { client, .. } => format!("connect {client}"),
        Step::Disconnect { client } => format!("disconnect {client}"),
        Step::Partition { action } => format!("partition {action:?}"),
        Step::Bytes { port, .. } => format!("bytes to {port:?}"),
        Step::Modbus {
            function, address, ..
        } => format!("modbus fc{function} at {address}"),
        Step::CanFrames { count, .. } => format!("{count} random CAN frames"),
        Step::Healthy {} => "healthy".into(),
        Step::Record { .. } => "record".into(),
        Step::Measure { name, .. } => format!("measure {name}"),
        Step::Sleep { seconds } => format!("sleep {seconds} s"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pointers_with_a_star_reach_every_element() {
        let doc = json!({"joints":[{"brake":true},{"brake":false}]});
        let ch = ValueCheck {
            pointer: "/joints/*/brake".into(),
            equals: Some(json!(true)),
            min: None,
            max: None,
            min_len: None,
            contains: None,
        };
        let e = check_value(&doc, &ch).unwrap_err().to_string();
        assert!(e.contains("false"), "{e}");
        let doc = json!({"joints":[{"brake":true},{"brake":true}]});
        check_value(&doc, &ch).unwrap();
        let missing = ValueCheck {
            pointer: "/nothing".into(),
            ..ch
        };
        assert!(check_value(&doc, &missing).is_err());
    }

    #[test]
    fn orientations_compare_as_rotations() {
        // γ = −180° and γ = 180° are the same orientation.
        assert!(rotation_between([0.0, -90.0, -180.0], [0.0, -90.0, 180.0]) < 1e-9);
        let d = rotation_between([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        assert!((d - 1.0).abs() < 1e-9, "{d}");
    }

    #[test]
    fn responses_are_checked_against_the_expected_code() {
        let ok = json!({"type":"response","id":1,"ok":true,"result":{}});
        let err = json!({"type":"response","id":1,"ok":false,"error":{"code":"not_enabled","message":"enable first"}});
        expect_response(&ok, "ok").unwrap();
        expect_response(&err, "not_enabled").unwrap();
        assert!(expect_response(&ok, "not_enabled").is_err());
        assert!(expect_response(&err, "ok").is_err());
        assert!(expect_response(&err, "busy").is_err());
        let mute =
            json!({"type":"response","id":1,"ok":false,"error":{"code":"busy","message":""}});
        assert!(
            expect_response(&mute, "busy").is_err(),
            "an error must say what to do"
        );
    }

    #[test]
    fn line_deviation_is_the_distance_from_the_line() {
        let t = |x: f64, y: f64| json!({"tcp":{"position":[x / 1000.0, y / 1000.0, 0.0],"rpy":[0,0,0]}});
        let samples = vec![t(0.0, 0.0), t(5.0, 0.3), t(10.0, -0.2)];
        let (d, unit) = measure(
            MeasureKind::LineDeviation,
            &samples,
            Some([0.0; 3]),
            Some([10.0, 0.0, 0.0]),
        )
        .unwrap();
        assert_eq!(unit, "mm");
        assert!((d - 0.3).abs() < 1e-9, "{d}");
    }
}
