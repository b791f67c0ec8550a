//! `modarm up`: the four services as separate processes on loopback, started in order and stopped together.

use std::io::Read;
use std::net::TcpListener;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

/// Set in each child's environment: the child stops when its standard input closes.
pub const SUPERVISED_ENV: &str = "MODARM_SUPERVISED";

/// Arguments of `modarm up`.
#[derive(clap::Args, Debug, Clone)]
pub struct UpArgs {
    /// Address every service binds to.
    #[arg(long, env = "MODARM_HOST", default_value = "127.0.0.1")]
    pub host: String,
    /// Port of the web console (upper-hmi).
    #[arg(long, env = "MODARM_HMI_PORT", default_value_t = proto::ports::UPPER_HMI)]
    pub hmi_port: u16,
    /// Port of master-pc's NDJSON link.
    #[arg(long, env = "MODARM_MASTER_PORT", default_value_t = proto::ports::MASTER_PC)]
    pub master_port: u16,
    /// Port of master-pc's health and metrics.
    #[arg(long, env = "MODARM_MASTER_HTTP_PORT", default_value_t = proto::ports::MASTER_PC_HTTP)]
    pub master_http_port: u16,
    /// Port of motion-ctrl's Modbus TCP server.
    #[arg(long, env = "MODARM_MODBUS_PORT", default_value_t = proto::ports::MOTION_CTRL_MODBUS)]
    pub modbus_port: u16,
    /// Port of motion-ctrl's health and metrics.
    #[arg(long, env = "MODARM_MOTION_HTTP_PORT", default_value_t = proto::ports::MOTION_CTRL_HTTP)]
    pub motion_http_port: u16,
    /// Port of drive-sim's control API, health and metrics.
    #[arg(long, env = "MODARM_SIM_PORT", default_value_t = proto::ports::DRIVE_SIM_HTTP)]
    pub sim_port: u16,
    /// Pick free ports for every service whose port is not given explicitly (for tests and benchmarks).
    #[arg(long)]
    pub free_ports: bool,
    /// The CAN bus (virtual multicast bus by default).
    #[arg(long, env = "MODARM_CAN", default_value = "udp://239.255.74.1:47000")]
    pub can: String,
    /// The assembly: a built-in name or a path to an assembly file.
    #[arg(long, env = "MODARM_ASSEMBLY", default_value = "paper-6dof")]
    pub assembly: String,
    /// Seconds to wait for each service to become healthy.
    #[arg(long, default_value_t = 60.0)]
    pub start_timeout: f64,
    /// Scheduling niceness of the services (-20 to 19): below 0 they win the CPU
    /// over a browser or a build on the same machine. Needs root or CAP_SYS_NICE;
    /// without it they run at normal priority, with a warning.
    #[arg(long, env = "MODARM_NICE", default_value_t = -10, allow_hyphen_values = true)]
    pub nice: i32,
    /// Real-time priority (SCHED_FIFO, 1–99) of the cyclic services (drive-sim,
    /// motion-ctrl, master-pc), as a controller on a real cell runs its cycles;
    /// 0 leaves them to the normal scheduler. Needs root or CAP_SYS_NICE; without
    /// it they fall back to `--nice`, with a warning. The kernel's real-time
    /// throttling keeps 5 % of each core for everything else.
    #[arg(long, env = "MODARM_RT_PRIORITY", default_value_t = 20)]
    pub rt_priority: u8,
    /// Print one JSON line with every address and process id once all are healthy.
    #[arg(long)]
    pub json: bool,
    /// Where master-pc connects for Modbus, when not straight to motion-ctrl
    /// (a fault proxy of the scenario runner sits there).
    #[arg(long, hide = true)]
    pub master_modbus: Option<String>,
    /// Where upper-hmi connects to master-pc, when not straight to it.
    #[arg(long, hide = true)]
    pub hmi_master: Option<String>,
    /// The console's data directory (its SQLite database of users, programs and
    /// the audit log). Unset: a new directory under the system's temp dir, printed at start.
    #[arg(long, env = "MODARM_HMI_DATA")]
    pub hmi_data: Option<std::path::PathBuf>,
}

/// One service to start: its name, subcommand arguments and health URL.
pub struct Service {
    /// Its name, as in the ready line.
    pub name: &'static str,
    /// The `modarm` subcommand and its flags.
    pub args: Vec<String>,
    /// Its health URL.
    pub health: String,
    /// Which port it owns and the flag that changes it, for the "port in use" error.
    ports: Vec<(u16, &'static str, &'static str)>,
}

/// A started service.
pub struct Running {
    /// Its name.
    pub name: &'static str,
    /// Its process.
    pub child: Child,
    /// Held open for the child's lifetime; closing it tells the child to stop.
    pub stdin: Option<ChildStdin>,
}

/// Starts services as `modarm` subprocesses with the system's secrets, at the
/// scheduling priority the machine allows.
pub struct Launcher {
    exe: std::path::PathBuf,
    token: String,
    admin: String,
    /// `chrt` flags when real-time priority is allowed here.
    realtime: Option<[String; 2]>,
    /// `nice` flags when a niceness change is allowed here.
    niced: Option<[String; 2]>,
}

impl Launcher {
    /// Checks what this machine allows and warns about what it does not.
    pub fn new(args: &UpArgs, token: String, admin: String) -> anyhow::Result<Launcher> {
        let exe = std::env::current_exe().context("cannot find the modarm executable")?;
        // The cycles of the services are soft real-time: give them the CPU before
        // anything else on the machine.
        let allowed = crate::sched::allowed::<String>;
        let rt = ["-f".to_string(), args.rt_priority.to_string()];
        let nice = ["-n".to_string(), args.nice.to_string()];
        let realtime = args.rt_priority > 0 && allowed("chrt", &rt);
        let niced = args.nice != 0 && allowed("nice", &nice);
        if args.rt_priority > 0 && !realtime {
            tracing::warn!(
                rt_priority = args.rt_priority,
                "cannot give the cyclic services real-time priority (needs root or CAP_SYS_NICE)"
            );
        }
        if args.nice != 0 && !niced {
            tracing::warn!(
                nice = args.nice,
                "cannot change the services' niceness (needs root or CAP_SYS_NICE); they run at normal priority"
            );
        }
        Ok(Launcher {
            exe,
            token,
            admin,
            realtime: realtime.then_some(rt),
            niced: niced.then_some(nice),
        })
    }

    /// Starts `s`; it stops when the returned [`Running`]'s stdin is dropped.
    pub fn spawn(&self, s: &Service) -> anyhow::Result<Running> {
        self.spawn_with(s, &[], None)
    }

    /// Starts `s` with extra environment, its output appended to `log` when given.
    pub fn spawn_with(
        &self,
        s: &Service,
        env: &[(String, String)],
        log: Option<&std::path::Path>,
    ) -> anyhow::Result<Running> {
        self.spawn_in(s, env, log, &[])
    }

    /// As [`Launcher::spawn_with`], the command run through `prefix` (e.g.
    /// `ip netns exec NAME`, which execs it in place).
    pub fn spawn_in(
        &self,
        s: &Service,
        env: &[(String, String)],
        log: Option<&std::path::Path>,
        prefix: &[String],
    ) -> anyhow::Result<Running> {
        // `chrt` and `nice` set the policy before exec, so every thread of
        // the service inherits it.
        let mut argv: Vec<std::ffi::OsString> = prefix.iter().map(Into::into).collect();
        match (&self.realtime, &self.niced) {
            (Some(rt), _) if s.name != "upper-hmi" => {
                argv.push("chrt".into());
                argv.extend(rt.iter().map(Into::into));
            }
            (_, Some(nice)) => {
                argv.push("nice".into());
                argv.extend(nice.iter().map(Into::into));
            }
            _ => {}
        }
        argv.push(self.exe.clone().into());
        let mut command = Command::new(&argv[0]);
        command.args(&argv[1..]);
        if let Some(path) = log {
            let open = || {
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)
                    .with_context(|| format!("cannot open the log {}", path.display()))
            };
            command.stdout(open()?).stderr(open()?);
        }
        let mut child = command
            .envs(env.iter().map(|(k, v)| (k, v)))
            .args(&s.args)
            .env(SUPERVISED_ENV, "1")
            .env("MODARM_MASTER_TOKEN", &self.token)
            .env("MODARM_ADMIN_PASSWORD", &self.admin)
            .stdin(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {}", s.name))?;
        let stdin = child.stdin.take();
        Ok(Running {
            name: s.name,
            child,
            stdin,
        })
    }
}

/// `bytes` random bytes from the kernel, as hex.
pub fn random_hex(bytes: usize) -> anyhow::Result<String> {
    let mut buf = vec![0u8; bytes];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut buf))
        .context("cannot read /dev/urandom to generate a secret")?;
    Ok(buf.iter().map(|b| format!("{b:02x}")).collect())
}

/// The four services in start order, with the flags that wire them together.
pub fn plan(a: &UpArgs) -> Vec<Service> {
    let h = &a.host;
    let master_modbus = a
        .master_modbus
        .clone()
        .unwrap_or_else(|| format!("{h}:{}", a.modbus_port));
    let hmi_master = a
        .hmi_master
        .clone()
        .unwrap_or_else(|| format!("{h}:{}", a.master_port));
    vec![
        Service {
            name: "drive-sim",
            args: vec![
                "drive-sim".into(),
                "--can".into(),
                a.can.clone(),
                "--http".into(),
                format!("{h}:{}", a.sim_port),
                "--assembly".into(),
                a.assembly.clone(),
            ],
            health: format!("http://{h}:{}/healthz", a.sim_port),
            ports: vec![(
                a.sim_port,
                "drive-sim control API",
                "--sim-port or MODARM_SIM_PORT",
            )],
        },
        Service {
            name: "motion-ctrl",
            args: vec![
                "motion-ctrl".into(),
                "--can".into(),
                a.can.clone(),
                "--modbus".into(),
                format!("{h}:{}", a.modbus_port),
                "--http".into(),
                format!("{h}:{}", a.motion_http_port),
                "--assembly".into(),
                a.assembly.clone(),
            ],
            health: format!("http://{h}:{}/healthz", a.motion_http_port),
            ports: vec![
                (
                    a.modbus_port,
                    "motion-ctrl Modbus TCP",
                    "--modbus-port or MODARM_MODBUS_PORT",
                ),
                (
                    a.motion_http_port,
                    "motion-ctrl health",
                    "--motion-http-port or MODARM_MOTION_HTTP_PORT",
                ),
            ],
        },
        Service {
            name: "master-pc",
            args: vec![
                "master-pc".into(),
                "--listen".into(),
                format!("{h}:{}", a.master_port),
                "--http".into(),
                format!("{h}:{}", a.master_http_port),
                "--modbus".into(),
                master_modbus,
                "--assembly".into(),
                a.assembly.clone(),
            ],
            health: format!("http://{h}:{}/healthz", a.master_http_port),
            ports: vec![
                (
                    a.master_port,
                    "master-pc NDJSON link",
                    "--master-port or MODARM_MASTER_PORT",
                ),
                (
                    a.master_http_port,
                    "master-pc health",
                    "--master-http-port or MODARM_MASTER_HTTP_PORT",
                ),
            ],
        },
        Service {
            name: "upper-hmi",
            args: vec![
                "upper-hmi".into(),
                "--listen".into(),
                format!("{h}:{}", a.hmi_port),
                "--master".into(),
                hmi_master,
                "--sim-url".into(),
                format!("http://{h}:{}", a.sim_port),
            ]
            .into_iter()
            .chain(
                a.hmi_data
                    .iter()
                    .flat_map(|d| ["--data-dir".to_string(), d.display().to_string()]),
            )
            .collect(),
            health: format!("http://{h}:{}/healthz", a.hmi_port),
            ports: vec![(
                a.hmi_port,
                "upper-hmi web console",
                "--hmi-port or MODARM_HMI_PORT",
            )],
        },
    ]
}

/// Starts the system, waits for a signal, stops it.
pub fn run(mut args: UpArgs) -> anyhow::Result<()> {
    if args.free_ports {
        // Ports given explicitly on the command line or in the environment are kept.
        let given = |name: &str| {
            std::env::args()
                .any(|a| a == format!("--{name}") || a.starts_with(&format!("--{name}=")))
                || std::env::var_os(format!("MODARM_{}", name.to_uppercase().replace('-', "_")))
                    .is_some()
        };
        let host = args.host.clone();
        let mut free = crate::ports::free_ports(&host, 6)
            .with_context(|| format!("cannot find free ports on {host}"))?
            .into_iter();
        for (name, port) in [
            ("hmi-port", &mut args.hmi_port),
            ("master-port", &mut args.master_port),
            ("master-http-port", &mut args.master_http_port),
            ("modbus-port", &mut args.modbus_port),
            ("motion-http-port", &mut args.motion_http_port),
            ("sim-port", &mut args.sim_port),
        ] {
            if !given(name) {
                *port = free.next().expect("six ports");
            }
        }
    }
    if args.hmi_data.is_none() {
        let dir = std::env::temp_dir().join(format!(
            "modarm-up-{}-{}/upper-hmi",
            std::process::id(),
            random_hex(4)?
        ));
        std::fs::create_dir_all(&dir).with_context(|| {
            format!(
                "cannot create the console's data directory {}",
                dir.display()
            )
        })?;
        args.hmi_data = Some(dir);
    }
    let services = plan(&args);
    // Refuse to start anything if a port is taken: a half-started system is worse than none.
    for s in &services {
        for (port, what, flag) in &s.ports {
            if let Err(e) = TcpListener::bind((args.host.as_str(), *port)) {
                bail!(
                    "port {port} on {} for the {what} ({}) is not available: {e}; choose another with {flag}",
                    args.host,
                    s.name
                );
            }
        }
    }

    let mut printed_secrets = Vec::new();
    let token = match std::env::var("MODARM_MASTER_TOKEN") {
        Ok(t) if !t.is_empty() => t,
        _ => {
            let t = random_hex(16)?;
            printed_secrets.push(format!("MODARM_MASTER_TOKEN={t}"));
            t
        }
    };
    let admin = match std::env::var("MODARM_ADMIN_PASSWORD") {
        Ok(p) if !p.is_empty() => p,
        _ => {
            let p = random_hex(8)?;
            printed_secrets.push(format!("MODARM_ADMIN_PASSWORD={p}"));
            p
        }
    };

    let launcher = Launcher::new(&args, token, admin)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let mut running: Vec<Running> = Vec::new();
    let started = (|| -> anyhow::Result<()> {
        for s in &services {
            running.push(launcher.spawn(s)?);
            wait_healthy(
                s,
                &mut running.last_mut().expect("just pushed").child,
                args.start_timeout,
            )?;
            tracing::info!(service = s.name, "healthy");
        }
        Ok(())
    })();
    if let Err(e) = started {
        stop_all(&mut running);
        return Err(e);
    }

    let url = format!("http://{}:{}/", args.host, args.hmi_port);
    if args.json {
        let pids: Vec<_> = running
            .iter()
            .map(|r| serde_json::json!({"service": r.name, "pid": r.child.id()}))
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "ready": true,
                "console": url,
                "master": format!("{}:{}", args.host, args.master_port),
                "master_http": format!("http://{}:{}", args.host, args.master_http_port),
                "modbus": format!("{}:{}", args.host, args.modbus_port),
                "motion_http": format!("http://{}:{}", args.host, args.motion_http_port),
                "drive_sim": format!("http://{}:{}", args.host, args.sim_port),
                "can": args.can,
                "hmi_data": args.hmi_data.as_ref().map(|d| d.display().to_string()),
                "processes": pids,
            })
        );
    } else {
        println!("modarm is up: {} with {}", args.assembly, args.can);
        println!("  console      {url} (log in as admin with MODARM_ADMIN_PASSWORD)");
        if let Some(d) = &args.hmi_data {
            println!(
                "  console data {} (users, programs, audit log)",
                d.display()
            );
        }
        println!("  master-pc    {}:{}", args.host, args.master_port);
        println!("  motion-ctrl  Modbus {}:{}", args.host, args.modbus_port);
        println!(
            "  drive-sim    http://{}:{}/api/state",
            args.host, args.sim_port
        );
        for s in &printed_secrets {
            println!("  generated    {s}");
        }
        println!("Ctrl-C stops all four services.");
    }

    let outcome = runtime.block_on(watch(&mut running));
    stop_all(&mut running);
    outcome
}

/// Waits until `s` answers its health probe; fails when its process `child` exits first.
pub fn wait_healthy(s: &Service, child: &mut Child, timeout_s: f64) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    loop {
        if let Some(status) = child.try_wait()? {
            bail!(
                "{} exited during start-up ({status}); see its log above",
                s.name
            );
        }
        let last = match crate::health::probe(&s.health, Duration::from_secs(1)) {
            Ok(_) => return Ok(()),
            Err(e) => format!("{e:#}"),
        };
        if Instant::now() > deadline {
            bail!(
                "{} did not become healthy within {timeout_s} s (last: {last})",
                s.name
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Waits for Ctrl-C or SIGTERM; reports any service that exits meanwhile.
async fn watch(running: &mut [Running]) -> anyhow::Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate())?;
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    let mut exited = vec![false; running.len()];
    loop {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => return Ok(()),
            _ = term.recv() => return Ok(()),
            _ = tick.tick() => {
                for (i, r) in running.iter_mut().enumerate() {
                    if !exited[i] {
                        if let Some(status) = r.child.try_wait()? {
                            exited[i] = true;
                            // The others keep running: their watchdogs stop the arm, and
                            // an operator decides what happens next.
                            tracing::error!(service = r.name, %status, "service exited; the arm is stopped by the watchdogs of the others");
                        }
                    }
                }
            }
        }
    }
}

/// Stops every service, last started first: closes its stdin, then kills it after 5 s.
pub fn stop_all(running: &mut Vec<Running>) {
    while let Some(mut r) = running.pop() {
        drop(r.stdin.take());
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            match r.child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                _ => {
                    tracing::warn!(service = r.name, "did not stop within 5 s; killing it");
                    let _ = r.child.kill();
                    let _ = r.child.wait();
                    break;
                }
            }
        }
    }
}
