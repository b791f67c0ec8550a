//! upper-hmi: the operator console — an axum web server that relays browsers to master-pc.
//!
//! The service holds one NDJSON link to master-pc (DESIGN.md §2.1, [`link`]),
//! serves the console page and a WebSocket per browser ([`http`]), and fans
//! the master's telemetry and events out to every browser ([`hub`]).
//!
//! Architecture invariant: a browser never reaches master-pc, motion-ctrl or
//! drive-sim directly; everything it does goes through this crate's one
//! upstream link, with its request ids rewritten so browsers cannot collide.
//!
//! Every browser logs in ([`auth`], [`api`]): users, the audit log and
//! programs live in SQLite under `--data-dir` ([`store`], [`programs`]); a
//! viewer sees everything and commands nothing. The simulator panel reaches
//! drive-sim only through [`sim`]'s proxy of the §2.4 calls; the 3D view and
//! the assembly builder get their URDF, FK and IK from the pure `kinematics`
//! crate ([`builder`]), which never touches the arm. docs/console.md is the
//! HTTP API.

pub mod api;
pub mod assets;
pub mod auth;
pub mod builder;
pub mod console;
pub mod http;
pub mod hub;
pub mod link;
pub mod outbox;
pub mod programs;
pub mod requests;
pub mod sim;
pub mod store;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::str::FromStr;
use std::sync::Arc;

use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::hub::Hub;
use crate::link::{LinkSettings, MasterLink};

/// Configuration of the console, from flags or the environment.
#[derive(clap::Args, Debug, Clone)]
pub struct Config {
    /// Address the web console (HTTP and WebSocket) listens on.
    #[arg(long, env = "MODARM_HMI_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// master-pc's NDJSON link, as host:port.
    #[arg(long, env = "MODARM_MASTER_ADDR", default_value = "127.0.0.1:7100")]
    pub master: String,
    /// The token master-pc expects in `hello`.
    #[arg(long, env = "MODARM_MASTER_TOKEN", hide_env_values = true)]
    pub token: MasterToken,
    /// drive-sim's control API (e.g. http://127.0.0.1:7300) for the simulator
    /// panel; unset when the bus is real, and the panel's calls answer 404.
    #[arg(long = "sim-url", visible_alias = "drive-sim", env = "MODARM_SIM_URL")]
    pub sim_url: Option<String>,
    /// Directory of the console's SQLite database (users, audit log, programs).
    /// Unset: a new temporary directory, so nothing outlives the process.
    #[arg(long, env = "MODARM_HMI_DATA")]
    pub data_dir: Option<PathBuf>,
    /// The password of the first administrator, `admin`, created when the
    /// database has no administrator (DESIGN.md §5); ignored otherwise.
    #[arg(long, env = "MODARM_ADMIN_PASSWORD", hide_env_values = true)]
    pub admin_password: Option<AdminPassword>,
    /// Telemetry samples per second sent to each browser (1 to 500), taken
    /// from master-pc's stream; at or above master-pc's rate every sample goes.
    #[arg(long, env = "MODARM_HMI_TELEMETRY_HZ", default_value_t = hub::DEFAULT_TELEMETRY_HZ)]
    pub telemetry_hz: f64,
}

impl Config {
    /// A configuration for tests: an ephemeral port on loopback, the given master and token,
    /// a fresh data directory and the administrator password [`Config::TEST_ADMIN_PASSWORD`].
    pub fn for_test(master: impl Into<String>, token: &str) -> Config {
        let dir = std::env::temp_dir().join(format!(
            "modarm-hmi-test-{}-{}",
            std::process::id(),
            &auth::random_token()[..12]
        ));
        Config {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            master: master.into(),
            token: MasterToken(token.to_string()),
            sim_url: None,
            data_dir: Some(dir),
            admin_password: Some(AdminPassword(Self::TEST_ADMIN_PASSWORD.to_string())),
            telemetry_hz: hub::DEFAULT_TELEMETRY_HZ,
        }
    }

    /// The first administrator's password in [`Config::for_test`].
    pub const TEST_ADMIN_PASSWORD: &'static str = "test-admin-pw";
}

/// The first administrator's password; its `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct AdminPassword(pub String);

impl std::fmt::Debug for AdminPassword {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("AdminPassword(<redacted>)")
    }
}

impl FromStr for AdminPassword {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(AdminPassword(s.to_string()))
    }
}

/// The shared secret for master-pc's `hello`; its `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct MasterToken(pub String);

impl MasterToken {
    /// The token's text, for the `hello` line only.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Debug for MasterToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("MasterToken(<redacted>)")
    }
}

impl FromStr for MasterToken {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(MasterToken(s.to_string()))
    }
}

impl From<&str> for MasterToken {
    fn from(s: &str) -> Self {
        MasterToken(s.to_string())
    }
}

/// Why the console could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The listening socket could not be bound.
    #[error(
        "upper-hmi cannot listen on {addr}: {source}; choose another port with --listen or MODARM_HMI_LISTEN"
    )]
    Listen {
        /// The address asked for.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The token is empty, so master-pc would refuse every hello.
    #[error("the master-pc token is empty; set --token or MODARM_MASTER_TOKEN to the token master-pc was started with")]
    EmptyToken,
    /// `--master` is not `host:port`.
    #[error("master-pc address {addr:?} is not host:port; set --master or MODARM_MASTER_ADDR, e.g. 127.0.0.1:7100")]
    MasterAddr {
        /// The value given.
        addr: String,
    },
    /// The database could not be opened or read.
    #[error(transparent)]
    Store(#[from] store::StoreError),
    /// No administrator exists and none can be created.
    #[error("the console has no administrator yet: set MODARM_ADMIN_PASSWORD (or --admin-password) to the first administrator's password; `modarm up` generates one")]
    NoAdmin,
    /// `--sim-url` is not an http URL.
    #[error("simulator URL {url:?} is not http://host:port; set --sim-url or MODARM_SIM_URL, e.g. http://127.0.0.1:7300")]
    SimUrl {
        /// The value given.
        url: String,
    },
    /// `--telemetry-hz` is out of range.
    #[error("--telemetry-hz {hz} is outside 1 to 500; set --telemetry-hz or MODARM_HMI_TELEMETRY_HZ, e.g. 30")]
    TelemetryHz {
        /// The value given.
        hz: f64,
    },
    /// The HTTP server failed while serving.
    #[error("upper-hmi http server on {addr} failed: {source}; restart the console")]
    Serve {
        /// The address served.
        addr: SocketAddr,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// Runs the console until `shutdown` resolves, then stops gracefully.
pub async fn run(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    Server::bind(config).await?.serve(shutdown).await
}

/// A console that has bound its port but not started serving; tests read the port from it.
#[derive(Debug)]
pub struct Server {
    /// The bound HTTP listener, handed to axum in [`Server::serve`].
    listener: TcpListener,
    /// The address actually bound (the port is chosen by the OS for `:0`).
    local_addr: SocketAddr,
    /// The validated configuration.
    config: Config,
    /// The opened database.
    store: store::Store,
}

impl Server {
    /// Validates the configuration and binds `--listen`.
    pub async fn bind(config: Config) -> Result<Server, Error> {
        if config.token.expose().trim().is_empty() {
            return Err(Error::EmptyToken);
        }
        if !is_host_port(&config.master) {
            return Err(Error::MasterAddr {
                addr: config.master.clone(),
            });
        }
        if !(config.telemetry_hz.is_finite() && (1.0..=500.0).contains(&config.telemetry_hz)) {
            return Err(Error::TelemetryHz {
                hz: config.telemetry_hz,
            });
        }
        if let Some(url) = &config.sim_url {
            let rest = url.strip_prefix("http://").unwrap_or("");
            if !is_host_port(rest.trim_end_matches('/')) {
                return Err(Error::SimUrl { url: url.clone() });
            }
        }
        let data_dir = match &config.data_dir {
            Some(d) => d.clone(),
            None => {
                let d = std::env::temp_dir().join(format!(
                    "modarm-hmi-{}-{}",
                    std::process::id(),
                    &auth::random_token()[..8]
                ));
                tracing::warn!(
                    dir = %d.display(),
                    "no --data-dir / MODARM_HMI_DATA: users, programs and the audit log go to a temporary directory"
                );
                d
            }
        };
        let store = store::Store::open(&data_dir)?;
        ensure_admin(&store, config.admin_password.as_ref())?;
        let listener = TcpListener::bind(config.listen)
            .await
            .map_err(|source| Error::Listen {
                addr: config.listen,
                source,
            })?;
        let local_addr = listener.local_addr().map_err(|source| Error::Listen {
            addr: config.listen,
            source,
        })?;
        Ok(Server {
            listener,
            local_addr,
            config,
            store,
        })
    }

    /// The address the console listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Serves until `shutdown` resolves; then closes every browser and the master link and waits for them.
    pub async fn serve(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), Error> {
        let Server {
            listener,
            local_addr,
            config,
            store,
        } = self;
        let cancel = CancellationToken::new();
        let audit = store::AuditLog::start(store.clone());
        let hub = Arc::new(
            Hub::new(&config.master)
                .with_audit(audit.clone())
                .with_telemetry_hz(config.telemetry_hz),
        );
        // Every task holds a clone of `done`; when the last one is dropped,
        // `all_done.recv()` returns None and shutdown is complete (mini-redis).
        let (done, mut all_done) = mpsc::channel::<()>(1);
        let (forward_tx, forward_rx) = mpsc::channel(link::FORWARD_QUEUE);

        let master_link = MasterLink::new(
            LinkSettings {
                addr: config.master.clone(),
                token: config.token.clone(),
                client_id: client_id(),
            },
            hub.clone(),
            forward_rx,
            cancel.clone(),
        );
        let link_done = done.clone();
        tokio::spawn(async move {
            master_link.run().await;
            drop(link_done);
        });

        let app = http::router(http::AppState {
            hub,
            forward: forward_tx,
            cancel: cancel.clone(),
            done: done.clone(),
            listen: local_addr,
            console: Arc::new(http::ConsoleState {
                store: store.clone(),
                audit,
                sessions: auth::Sessions::default(),
                limiter: auth::LoginLimiter::default(),
                sim_url: config
                    .sim_url
                    .as_ref()
                    .map(|u| u.trim_end_matches('/').to_string()),
            }),
        });
        tracing::info!(
            listen = %local_addr,
            master = %config.master,
            sim = ?config.sim_url,
            data = %store.path().display(),
            "upper-hmi serving the console on http://{local_addr}/ (log in at /login)"
        );

        let stop = cancel.clone();
        tokio::spawn(async move {
            shutdown.await;
            stop.cancel();
        });
        let served = axum::serve(
            listener,
            app.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(cancel.clone().cancelled_owned())
        .await;
        // Whatever ended the server, stop the link and the browser sessions too.
        cancel.cancel();
        drop(done);
        let _ = all_done.recv().await;
        tracing::info!("upper-hmi stopped: browsers closed, master link closed");
        served.map_err(|source| Error::Serve {
            addr: local_addr,
            source,
        })
    }
}

/// Creates the administrator `admin` from `password` when the database has no administrator.
fn ensure_admin(store: &store::Store, password: Option<&AdminPassword>) -> Result<(), Error> {
    if store.admin_count()? > 0 {
        return Ok(());
    }
    let Some(password) = password.filter(|p| !p.0.is_empty()) else {
        return Err(Error::NoAdmin);
    };
    let hash = auth::hash_password(&password.0);
    match store.create_user("admin", auth::ConsoleRole::Admin, &hash) {
        Ok(_) => {}
        // A user called admin exists but lost the role: give it back with the new password.
        Err(store::StoreError::UserExists(_)) => {
            store.update_user("admin", Some(auth::ConsoleRole::Admin), Some(&hash))?;
        }
        Err(e) => return Err(e.into()),
    }
    tracing::info!("created the first administrator, admin, from MODARM_ADMIN_PASSWORD");
    Ok(())
}

/// Whether `addr` looks like `host:port` with a numeric port.
fn is_host_port(addr: &str) -> bool {
    match addr.rsplit_once(':') {
        Some((host, port)) => !host.is_empty() && port.parse::<u16>().is_ok_and(|p| p != 0),
        None => false,
    }
}

/// A client id for master-pc's at-most-once check: fixed for this process, so
/// every reconnect presents the same identity, and unlikely to repeat across restarts.
fn client_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("upper-hmi-{:x}-{:x}", std::process::id(), nanos)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn master_addresses_need_a_host_and_a_port() {
        assert!(is_host_port("127.0.0.1:7100"));
        assert!(is_host_port("master-pc:7100"));
        assert!(is_host_port("[::1]:7100"));
        assert!(!is_host_port("master-pc"));
        assert!(!is_host_port(":7100"));
        assert!(!is_host_port("master-pc:http"));
        assert!(!is_host_port("master-pc:0"));
    }

    #[test]
    fn the_token_is_not_printed() {
        let c = Config::for_test("127.0.0.1:7100", "s3cret");
        assert!(!format!("{c:?}").contains("s3cret"));
    }
}
