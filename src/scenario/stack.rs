//! The system a scenario runs against: the four services started as `modarm up`
//! starts them, on free ports and a private bus, with fault proxies where the
//! scenario asks, and the means to kill and restart any tier.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::Parser;

use super::file::{Port, ProxyLink, ProxyMode, SystemSpec, Tier};
use super::netns::Netns;
use super::proxy::Proxy;
use crate::up::{self, Launcher, Running, Service, UpArgs};

/// The token every scenario system uses on the master link.
pub const TOKEN: &str = "scenario-token-5c1e";
/// The console's first administrator's password in scenario systems.
pub const ADMIN_PASSWORD: &str = "scenario-admin";

#[derive(Parser)]
struct Wrap {
    #[command(flatten)]
    up: UpArgs,
}

/// Where everything listens.
#[derive(Debug, Clone)]
pub struct Addrs {
    /// The console's base URL.
    pub console: String,
    /// master-pc's NDJSON link, host:port.
    pub master: String,
    /// master-pc's health and metrics base URL.
    pub master_http: String,
    /// motion-ctrl's Modbus server, host:port.
    pub modbus: String,
    /// motion-ctrl's health and metrics base URL.
    pub motion_http: String,
    /// drive-sim's control API base URL.
    pub sim: String,
    /// The CAN bus.
    pub can: String,
}

impl Addrs {
    /// host:port of `port`.
    pub fn socket(&self, port: Port) -> String {
        let strip = |u: &str| {
            u.trim_start_matches("http://")
                .trim_end_matches('/')
                .to_string()
        };
        match port {
            Port::Console => strip(&self.console),
            Port::Master => self.master.clone(),
            Port::MasterHttp => strip(&self.master_http),
            Port::Modbus => self.modbus.clone(),
            Port::MotionHttp => strip(&self.motion_http),
            Port::Sim => strip(&self.sim),
        }
    }
}

/// A running system; dropping it stops every service and proxy.
pub struct Stack {
    /// The addresses.
    pub addrs: Addrs,
    launcher: Launcher,
    services: Vec<Service>,
    running: Vec<Option<Running>>,
    env: Vec<(String, String)>,
    proxies: HashMap<ProxyLink, Proxy>,
    log: PathBuf,
    /// master-pc's namespace, when the scenario asks for one; dropped after
    /// the services are stopped.
    netns: Option<Netns>,
}

/// The system cannot be made on this machine: the scenario is skipped, not failed.
#[derive(Debug)]
pub struct Unavailable(pub String);

impl std::fmt::Display for Unavailable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Unavailable {}

impl Drop for Stack {
    fn drop(&mut self) {
        let mut all: Vec<Running> = self.running.iter_mut().filter_map(Option::take).collect();
        up::stop_all(&mut all);
    }
}

impl Stack {
    /// Starts the system `spec` describes; the services' output goes to `log`.
    pub async fn start(spec: &SystemSpec, log: &Path, bus_tag: u16) -> anyhow::Result<Stack> {
        let host = "127.0.0.1";
        // Six distinct free ports, below the ephemeral range (crate::ports).
        let mut free = crate::ports::free_ports(host, 6)
            .context("cannot find free ports on 127.0.0.1")?
            .into_iter()
            .map(|p| p.to_string());
        let mut port = |_: ()| -> anyhow::Result<String> { Ok(free.next().expect("six ports")) };
        let modbus_port = port(())?;
        let master_port = port(())?;
        let netns = if spec.netns {
            Some(Netns::create(bus_tag).map_err(|why| {
                anyhow::Error::new(Unavailable(format!(
                    "the scenario puts master-pc in a network namespace, which this machine cannot make ({why}); run it as root where `ip netns` and iptables work"
                )))
            })?)
        } else {
            None
        };
        // With master-pc in its namespace, motion-ctrl's Modbus server and the
        // proxies listen on the host end of the veth pair, and master-pc on
        // its end; everything else stays on loopback.
        let (mhost, mip) = match &netns {
            Some(n) => (n.host_ip.clone(), n.ns_ip.clone()),
            None => (host.to_string(), host.to_string()),
        };
        let pid = std::process::id();
        let can = format!(
            "udp://239.255.{}.{}:{}",
            100 + pid % 100,
            1 + bus_tag % 250,
            41000 + (pid % 2000) as u16 + bus_tag % 1000
        );
        let assembly = spec.assembly.clone().unwrap_or_else(|| "paper-6dof".into());
        let mut argv: Vec<String> = vec![
            "up".into(),
            "--host".into(),
            host.into(),
            "--hmi-port".into(),
            port(())?,
            "--master-port".into(),
            master_port.clone(),
            "--master-http-port".into(),
            port(())?,
            "--modbus-port".into(),
            modbus_port.clone(),
            "--motion-http-port".into(),
            port(())?,
            "--sim-port".into(),
            port(())?,
            "--can".into(),
            can.clone(),
            "--assembly".into(),
            assembly,
            // A fresh console database per scenario, beside its log.
            "--hmi-data".into(),
            log.with_extension("hmi-data").display().to_string(),
        ];
        let _ = std::fs::remove_dir_all(log.with_extension("hmi-data"));
        let mut proxies = HashMap::new();
        for link in &spec.proxies {
            let (upstream, listen) = match link {
                ProxyLink::MasterModbus => (format!("{mhost}:{modbus_port}"), &mhost),
                ProxyLink::HmiMaster => (format!("{mip}:{master_port}"), &mhost),
            };
            let upstream: SocketAddr = upstream.parse().expect("a socket address");
            let p = Proxy::start(format!("{listen}:0").parse().expect("valid"), upstream)
                .await
                .with_context(|| format!("cannot start the {} fault proxy", link.name()))?;
            argv.push(match link {
                ProxyLink::MasterModbus => "--master-modbus".into(),
                ProxyLink::HmiMaster => "--hmi-master".into(),
            });
            argv.push(p.listen.to_string());
            proxies.insert(*link, p);
        }
        let args = Wrap::try_parse_from(argv)
            .context("the scenario's system flags")?
            .up;
        let addrs = Addrs {
            console: format!("http://{host}:{}/", args.hmi_port),
            master: format!("{mip}:{}", args.master_port),
            master_http: format!("http://{mip}:{}", args.master_http_port),
            modbus: format!("{mhost}:{}", args.modbus_port),
            motion_http: format!("http://{host}:{}", args.motion_http_port),
            sim: format!("http://{host}:{}", args.sim_port),
            can,
        };
        let launcher = Launcher::new(&args, TOKEN.into(), ADMIN_PASSWORD.into())?;
        let mut services = up::plan(&args);
        if netns.is_some() {
            // The plan puts every listener on `host`; move the three that
            // cross the veth pair.
            let moves = [
                (
                    format!("{host}:{}", args.modbus_port),
                    format!("{mhost}:{}", args.modbus_port),
                ),
                (
                    format!("{host}:{}", args.master_port),
                    format!("{mip}:{}", args.master_port),
                ),
                (
                    format!("{host}:{}", args.master_http_port),
                    format!("{mip}:{}", args.master_http_port),
                ),
            ];
            for s in &mut services {
                for a in s.args.iter_mut() {
                    if let Some((_, to)) = moves.iter().find(|(from, _)| from == a) {
                        *a = to.clone();
                    }
                }
                if s.name == "master-pc" {
                    s.health = format!("http://{mip}:{}/healthz", args.master_http_port);
                }
            }
        }
        // The settings the end-to-end tests run with (tests/relaxed.env says
        // which and why) unless the scenario or the caller's environment
        // says otherwise. `modarm bench` runs with the design's values.
        let mut env = crate::relaxed::relaxed_env();
        env.extend(spec.env.iter().map(|(k, v)| (k.clone(), v.clone())));
        let mut stack = Stack {
            addrs,
            launcher,
            running: services.iter().map(|_| None).collect(),
            services,
            env,
            proxies,
            log: log.to_path_buf(),
            netns,
        };
        for i in 0..stack.services.len() {
            stack.start_one(i, args.start_timeout).await?;
        }
        Ok(stack)
    }

    fn index(&self, tier: Tier) -> usize {
        self.services
            .iter()
            .position(|s| s.name == tier.name())
            .expect("every tier is planned")
    }

    async fn start_one(&mut self, i: usize, timeout_s: f64) -> anyhow::Result<()> {
        let prefix = match &self.netns {
            Some(n) if self.services[i].name == "master-pc" => n.exec_prefix(),
            _ => Vec::new(),
        };
        let mut r =
            self.launcher
                .spawn_in(&self.services[i], &self.env, Some(&self.log), &prefix)?;
        let service = &self.services[i];
        let result =
            tokio::task::block_in_place(|| up::wait_healthy(service, &mut r.child, timeout_s));
        self.running[i] = Some(r);
        result.with_context(|| format!("see the services' log {}", self.log.display()))
    }

    /// Kills a tier (`KILL` or `TERM`) and reaps it.
    pub async fn kill(&mut self, tier: Tier, signal: &str) -> anyhow::Result<()> {
        let i = self.index(tier);
        let Some(mut r) = self.running[i].take() else {
            bail!(
                "{} is not running (killed earlier and not restarted)",
                tier.name()
            );
        };
        if signal == "TERM" {
            Command::new("kill")
                .args(["-TERM", &r.child.id().to_string()])
                .status()
                .context("cannot run kill")?;
        } else {
            r.child.kill().context("cannot kill")?;
        }
        tokio::task::block_in_place(|| r.child.wait()).context("cannot reap")?;
        Ok(())
    }

    /// Stops a tier with SIGSTOP for `ms` milliseconds, then continues it.
    pub async fn freeze(&mut self, tier: Tier, ms: u64) -> anyhow::Result<()> {
        let i = self.index(tier);
        let Some(r) = self.running[i].as_ref() else {
            bail!(
                "{} is not running (killed earlier and not restarted)",
                tier.name()
            );
        };
        let pid = r.child.id().to_string();
        let signal = |sig: &str| -> anyhow::Result<()> {
            let status = Command::new("kill")
                .args([sig, &pid])
                .status()
                .context("cannot run kill")?;
            anyhow::ensure!(status.success(), "kill {sig} {pid} failed: {status}");
            Ok(())
        };
        signal("-STOP")?;
        tokio::time::sleep(std::time::Duration::from_millis(ms)).await;
        signal("-CONT")
    }

    /// Starts a killed tier again, as it was started, and waits for its health.
    pub async fn restart(&mut self, tier: Tier) -> anyhow::Result<()> {
        let i = self.index(tier);
        if self.running[i].is_some() {
            bail!("{} is running; kill it first", tier.name());
        }
        self.start_one(i, 60.0).await
    }

    /// Process ids of the tiers that are running, in start order.
    pub fn pids(&self) -> Vec<(&'static str, u32)> {
        self.services
            .iter()
            .zip(&self.running)
            .filter_map(|(s, r)| r.as_ref().map(|r| (s.name, r.child.id())))
            .collect()
    }

    /// Health URLs of the tiers that are running.
    pub fn health_urls(&self) -> Vec<(&'static str, String)> {
        self.services
            .iter()
            .zip(&self.running)
            .filter(|(_, r)| r.is_some())
            .map(|(s, _)| (s.name, s.health.clone()))
            .collect()
    }

    /// Sets a proxy's mode.
    pub fn proxy(&self, link: ProxyLink, mode: ProxyMode, delay: Duration) -> anyhow::Result<()> {
        let p = self.proxies.get(&link).with_context(|| {
            format!(
                "the scenario has no {} proxy: add it to [system] proxies",
                link.name()
            )
        })?;
        p.set(mode, delay);
        Ok(())
    }

    /// Partitions (`cut = true`) or heals the master ↔ motion-ctrl link at the IP level.
    pub fn partition(&self, cut: bool) -> anyhow::Result<()> {
        let n = self.netns.as_ref().context(
            "the scenario's master-pc has no network namespace: add netns = true to [system]",
        )?;
        if cut {
            let port: u16 = self
                .addrs
                .modbus
                .rsplit(':')
                .next()
                .and_then(|p| p.parse().ok())
                .context("motion-ctrl's Modbus port")?;
            n.partition(port)
        } else {
            n.heal()
        }
    }
}
