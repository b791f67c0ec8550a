//! master-pc: the command server, planner and safety supervisor of modarm, and its Modbus client cycle.
//!
//! Code map: [`supervisor`] (operator states), [`planner`] (joint moves) and
//! [`controller`] (the cycle's update step) are pure cores; [`cycle`] is the
//! thin task that runs the update every period with one Modbus FC23
//! transaction; [`server`] and [`session`] serve the NDJSON link;
//! [`http`] serves health and metrics.
//!
//! Architecture invariant: master-pc reaches motion-ctrl only through the
//! Modbus map of `proto::modbus`, and clients only through `proto::hmi`.

pub mod cartesian;
pub mod collision;
pub mod controller;
pub mod cycle;
pub mod force_mode;
pub mod framing;
pub mod http;
pub mod jog;
pub mod ledger;
pub mod metrics;
pub mod planner;
pub mod program;
pub mod server;
pub mod session;
pub mod supervisor;
pub mod telemetry;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kinematics::Assembly;
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::collision::ThresholdSetting;
use crate::controller::Controller;
use crate::cycle::CycleTask;
use crate::ledger::RequestLedger;
use crate::metrics::Metrics;
use crate::planner::Planner;
use crate::session::Shared;

/// The master cycle's period unless configured, µs (DESIGN.md's 2 ms).
pub const DEFAULT_CYCLE_US: u64 = 2000;

/// Configuration of master-pc; every field is a flag with an environment variable.
#[derive(Debug, Clone, clap::Args)]
pub struct Config {
    /// Address of the NDJSON command link.
    #[arg(long, env = "MODARM_MASTER_LISTEN", default_value = "127.0.0.1:7100")]
    pub listen: String,
    /// Address of the HTTP health and metrics endpoint.
    #[arg(long, env = "MODARM_MASTER_HTTP", default_value = "127.0.0.1:7101")]
    pub http: String,
    /// motion-ctrl's Modbus TCP address.
    #[arg(long, env = "MODARM_MODBUS_ADDR", default_value = "127.0.0.1:1502")]
    pub modbus: String,
    /// The token clients must show in hello (required).
    #[arg(long, env = "MODARM_MASTER_TOKEN", hide_env_values = true)]
    pub token: String,
    /// Assembly: a builtin name or the path of an assembly file.
    #[arg(long, env = "MODARM_ASSEMBLY", default_value = "paper-6dof")]
    pub assembly: String,
    /// Master cycle period, µs.
    #[arg(long, env = "MODARM_MASTER_CYCLE_US", default_value_t = DEFAULT_CYCLE_US)]
    pub cycle_us: u64,
    /// Telemetry rate to each client until it subscribes, Hz (0–500).
    #[arg(long, env = "MODARM_MASTER_TELEMETRY_HZ", default_value_t = 50.0)]
    pub telemetry_hz: f64,
    /// How long `enable` waits for every drive to reach Operation enabled, ms.
    #[arg(long, env = "MODARM_MASTER_ENABLE_TIMEOUT_MS", default_value_t = 5000)]
    pub enable_timeout_ms: u64,
    /// Collision stop: the threshold of the largest joint module in N·m
    /// (the others get it scaled by the square root of their rated torque's
    /// share, at least 2 N·m), or one threshold per joint separated by
    /// commas, or `off` to report the external torque estimate without
    /// stopping on it. A filtered estimate over its joint's threshold in
    /// position mode is a protective stop.
    #[arg(long, env = "MODARM_COLLISION_THRESHOLD_NM", default_value = "15")]
    pub collision_threshold_nm: ThresholdSetting,
    /// Offer `set_mode hand_guide` (`true`, the default, or `false`): a cell
    /// where nobody may guide the arm by hand turns it off.
    #[arg(long, env = "MODARM_HAND_GUIDE", default_value_t = true, action = clap::ArgAction::Set)]
    pub hand_guide: bool,
    /// motion-ctrl's master watchdog in cycles (the same variable motion-ctrl
    /// reads). master-pc waits for a Modbus answer for twice that window, at
    /// least 20 ms and 10 cycles, before it takes the link for lost and
    /// reconnects: by then motion-ctrl has quick-stopped the arm, and giving
    /// up sooner would drop a link motion-ctrl still holds.
    #[arg(long, env = "MODARM_WATCHDOG_CYCLES", default_value_t = 3)]
    pub watchdog_cycles: u32,
}

impl Config {
    /// Defaults with both listeners on free loopback ports, for tests.
    pub fn for_test(modbus: SocketAddr, token: &str) -> Config {
        Config {
            listen: "127.0.0.1:0".into(),
            http: "127.0.0.1:0".into(),
            modbus: modbus.to_string(),
            token: token.into(),
            assembly: "paper-6dof".into(),
            cycle_us: DEFAULT_CYCLE_US,
            telemetry_hz: 50.0,
            enable_timeout_ms: 5000,
            collision_threshold_nm: ThresholdSetting::Largest(
                crate::collision::DEFAULT_THRESHOLD_NM,
            ),
            hand_guide: true,
            watchdog_cycles: 3,
        }
    }
}

/// Why master-pc could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A listener could not be bound.
    #[error(
        "master-pc cannot listen on {addr}: {source}; choose another port with {flag} or {env}"
    )]
    Bind {
        /// The address asked for.
        addr: String,
        /// The operating system's reason.
        source: std::io::Error,
        /// The flag that sets it.
        flag: &'static str,
        /// The environment variable that sets it.
        env: &'static str,
    },
    /// No token was configured.
    #[error("master-pc needs a token; set --token or MODARM_MASTER_TOKEN to the secret clients show in hello")]
    NoToken,
    /// The assembly could not be loaded.
    #[error(
        "master-pc cannot load assembly {name:?}: {source}; set --assembly or MODARM_ASSEMBLY"
    )]
    Assembly {
        /// Name or path given.
        name: String,
        /// What was wrong.
        source: kinematics::Error,
    },
    /// A setting is out of range.
    #[error("master-pc: {flag} {value} is invalid: {why}")]
    Invalid {
        /// The flag.
        flag: &'static str,
        /// The value given.
        value: String,
        /// The range and what to do.
        why: &'static str,
    },
    /// The collision thresholds do not fit the assembly.
    #[error("master-pc: --collision-threshold-nm {value} does not fit: {why}")]
    Threshold {
        /// The setting given.
        value: String,
        /// What was wrong and what to do.
        why: String,
    },
    /// The HTTP server failed while serving.
    #[error("master-pc HTTP server on {addr} failed: {source}")]
    Http {
        /// Its address.
        addr: SocketAddr,
        /// The reason.
        source: std::io::Error,
    },
}

/// master-pc with its listeners bound, ready to serve.
#[derive(Debug)]
pub struct MasterPc {
    /// The settings.
    config: Config,
    /// The arm.
    assembly: Arc<Assembly>,
    /// Per-joint collision thresholds, N·m.
    collision_thresholds: [f64; proto::modbus::MAX_JOINTS],
    /// NDJSON listener.
    listener: TcpListener,
    /// HTTP listener.
    http: TcpListener,
}

impl MasterPc {
    /// Checks the configuration, loads the assembly and binds both listeners.
    pub async fn bind(config: Config) -> Result<MasterPc, Error> {
        if config.token.is_empty() {
            return Err(Error::NoToken);
        }
        if !(100..=1_000_000).contains(&config.cycle_us) {
            return Err(Error::Invalid {
                flag: "--cycle-us",
                value: config.cycle_us.to_string(),
                why: "give a period from 100 to 1000000 µs (default 2000)",
            });
        }
        if !(config.telemetry_hz.is_finite() && (0.0..=500.0).contains(&config.telemetry_hz)) {
            return Err(Error::Invalid {
                flag: "--telemetry-hz",
                value: config.telemetry_hz.to_string(),
                why: "give a rate from 0 to 500 Hz (default 50)",
            });
        }
        let assembly = Assembly::load(&config.assembly).map_err(|source| Error::Assembly {
            name: config.assembly.clone(),
            source,
        })?;
        let collision_thresholds =
            config
                .collision_threshold_nm
                .resolve(&assembly)
                .map_err(|why| Error::Threshold {
                    value: format!("{:?}", config.collision_threshold_nm),
                    why,
                })?;
        let listener = TcpListener::bind(&config.listen)
            .await
            .map_err(|source| Error::Bind {
                addr: config.listen.clone(),
                source,
                flag: "--listen",
                env: "MODARM_MASTER_LISTEN",
            })?;
        let http = TcpListener::bind(&config.http)
            .await
            .map_err(|source| Error::Bind {
                addr: config.http.clone(),
                source,
                flag: "--http",
                env: "MODARM_MASTER_HTTP",
            })?;
        Ok(MasterPc {
            config,
            assembly: Arc::new(assembly),
            collision_thresholds,
            listener,
            http,
        })
    }

    /// The NDJSON address actually bound.
    pub fn listen_addr(&self) -> SocketAddr {
        self.listener.local_addr().expect("bound listener")
    }

    /// The HTTP address actually bound.
    pub fn http_addr(&self) -> SocketAddr {
        self.http.local_addr().expect("bound listener")
    }

    /// Serves until `shutdown` resolves, then stops every task and waits for them.
    pub async fn serve(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), Error> {
        let listen = self.listen_addr();
        let http_addr = self.http_addr();
        tracing::info!(
            %listen,
            http = %http_addr,
            modbus = %self.config.modbus,
            assembly = self.assembly.name(),
            dof = self.assembly.dof(),
            "master-pc serving"
        );
        if self.config.collision_threshold_nm == ThresholdSetting::Off {
            tracing::warn!("collision detection does not stop the arm (--collision-threshold-nm off); tau_ext is reported in telemetry only");
        } else {
            tracing::info!(
                thresholds_nm = ?&self.collision_thresholds[..self.assembly.dof()],
                "collision stop on"
            );
        }
        let metrics = Arc::new(Metrics::new(Duration::from_micros(self.config.cycle_us)));
        let controller = Controller::new(
            self.assembly.clone(),
            Planner::new(&self.assembly),
            self.collision_thresholds,
        );
        let (snap_tx, snap_rx) = watch::channel(controller.snapshot());
        let (cmd_tx, cmd_rx) = mpsc::channel(64);
        let (ev_tx, _) = broadcast::channel(256);
        let stop = CancellationToken::new();

        let cycle = tokio::spawn(
            CycleTask {
                controller,
                period: Duration::from_micros(self.config.cycle_us),
                reply_timeout: cycle::reply_timeout(
                    Duration::from_micros(self.config.cycle_us),
                    self.config.watchdog_cycles,
                ),
                modbus: self.config.modbus.clone(),
                metrics: metrics.clone(),
                commands: cmd_rx,
                snapshot: snap_tx,
                events: ev_tx.clone(),
            }
            .run(stop.clone()),
        );

        let shared = Arc::new(Shared {
            info: telemetry::assembly_info(&self.assembly),
            assembly: self.assembly.clone(),
            token: self.config.token.clone(),
            metrics: metrics.clone(),
            snapshot: snap_rx.clone(),
            commands: cmd_tx,
            events: ev_tx,
            ledger: Mutex::new(RequestLedger::new()),
            operator: Mutex::new(None),
            enable_timeout: Duration::from_millis(self.config.enable_timeout_ms),
            default_rate_hz: self.config.telemetry_hz,
            hand_guide: self.config.hand_guide,
        });
        let (done_tx, mut done_rx) = mpsc::channel::<()>(1);
        let accept = tokio::spawn(server::accept_loop(
            self.listener,
            shared,
            stop.clone(),
            done_tx,
        ));

        let router = http::router(http::HttpState {
            metrics,
            snapshot: snap_rx,
            listen: listen.to_string(),
        });
        let http_stop = stop.clone();
        let mut http = tokio::spawn(async move {
            axum::serve(self.http, router)
                .with_graceful_shutdown(async move { http_stop.cancelled().await })
                .await
        });

        let mut result = Ok(());
        tokio::select! {
            _ = shutdown => tracing::info!("master-pc shutting down"),
            r = &mut http => {
                result = Err(Error::Http {
                    addr: http_addr,
                    source: match r {
                        Ok(Err(e)) => e,
                        Ok(Ok(())) => std::io::Error::other("the HTTP server stopped"),
                        Err(e) => std::io::Error::other(e.to_string()),
                    },
                });
            }
        }
        stop.cancel();
        let _ = accept.await;
        // Every connection task holds a sender; recv returns None once all are gone.
        let _ = done_rx.recv().await;
        let _ = cycle.await;
        if !http.is_finished() {
            let _ = http.await;
        }
        tracing::info!("master-pc stopped");
        result
    }
}

/// Runs master-pc until `shutdown` resolves.
pub async fn run(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    MasterPc::bind(config).await?.serve(shutdown).await
}
