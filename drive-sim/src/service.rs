//! The drive-sim service: bus receive and transmit tasks, the real-time step loop and the HTTP server around the simulator.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use canbus::{Bus, BusSpec};
use proto::canopen::CanFrame;
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};

use crate::simulator::Simulator;

/// Configuration of drive-sim; every field is a flag with an environment variable.
#[derive(Debug, Clone, clap::Args)]
pub struct Config {
    /// The CAN bus: udp://GROUP:PORT, udp-broadcast://ADDR:PORT or socketcan://IFACE.
    #[arg(
        long = "can",
        env = "MODARM_CAN",
        default_value = "udp://239.255.74.1:47000"
    )]
    pub can: BusSpec,
    /// Address of the control API, /healthz and /metrics.
    #[arg(
        long = "http",
        env = "MODARM_DRIVE_SIM_HTTP",
        default_value = "127.0.0.1:7300"
    )]
    pub http: SocketAddr,
    /// Assembly to simulate (builtin name or path to a file); one drive per joint.
    #[arg(
        long = "assembly",
        env = "MODARM_ASSEMBLY",
        default_value = "paper-6dof"
    )]
    pub assembly: String,
    /// Seed of the sensor noise and of the injected frame faults.
    #[arg(long = "seed", env = "MODARM_SIM_SEED", default_value = "1")]
    pub seed: u64,
    /// Plant integration step, µs (50 to 500: at least 2 kHz).
    #[arg(long = "step-us", env = "MODARM_SIM_STEP_US", default_value = "500")]
    pub step_us: u64,
    /// Drive watchdog: quick stop when SYNC or RPDO1 is missing this long in Operation enabled, ms.
    #[arg(
        long = "rpdo-timeout-ms",
        env = "MODARM_SIM_RPDO_TIMEOUT_MS",
        default_value = "20"
    )]
    pub rpdo_timeout_ms: u64,
}

impl Config {
    /// The defaults on a private bus `can` and HTTP on 127.0.0.1:0, for tests.
    pub fn for_test(can: &str) -> Result<Config, Error> {
        Ok(Config {
            can: can.parse().map_err(|source| Error::Bus {
                spec: can.to_string(),
                source,
            })?,
            http: SocketAddr::from(([127, 0, 0, 1], 0)),
            assembly: "paper-6dof".into(),
            seed: 1,
            step_us: 500,
            rpdo_timeout_ms: 20,
        })
    }
}

/// Why drive-sim could not start or keep running.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The assembly could not be loaded.
    #[error("drive-sim cannot load assembly {name:?}: {source}; choose another with --assembly or MODARM_ASSEMBLY")]
    Assembly {
        /// What was asked for.
        name: String,
        /// Why it failed.
        source: kinematics::Error,
    },
    /// A setting is out of its range.
    #[error("drive-sim: {what}")]
    Config {
        /// Which setting and what to do.
        what: String,
    },
    /// The CAN bus could not be opened or used.
    #[error(
        "drive-sim cannot use can bus {spec}: {source}; choose another with --can or MODARM_CAN"
    )]
    Bus {
        /// Which bus.
        spec: String,
        /// The transport's error.
        source: canbus::Error,
    },
    /// The HTTP port could not be bound.
    #[error("drive-sim cannot listen on {addr}: {source}; choose another port with --http or MODARM_DRIVE_SIM_HTTP")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The HTTP server failed while serving.
    #[error("drive-sim http server failed: {source}")]
    Serve {
        /// The OS error.
        source: std::io::Error,
    },
}

/// Counters of the service, read by `/metrics`.
#[derive(Debug, Default)]
pub(crate) struct Counters {
    /// Frames put on the bus.
    pub frames_out: AtomicU64,
    /// Frames that could not be sent.
    pub send_errors: AtomicU64,
    /// Receive errors of the bus.
    pub recv_errors: AtomicU64,
    /// Plant steps that started more than one step late.
    pub step_overruns: AtomicU64,
    /// Worst lateness of a step so far, µs.
    pub worst_lateness_us: AtomicU64,
}

/// What the tasks and the HTTP handlers share.
pub(crate) struct Shared {
    /// The simulator; locked briefly by each frame, step and request.
    sim: Mutex<Simulator>,
    /// Frames to put on the bus, in order.
    outgoing: mpsc::UnboundedSender<CanFrame>,
    /// The bus, for its own counters.
    pub bus: Bus,
    /// Service counters.
    pub counters: Counters,
    /// Whether every drive's boot-up went out on the bus.
    pub booted: AtomicBool,
}

impl Shared {
    /// The simulator, locked. A panic elsewhere while it was held leaves it usable.
    pub fn sim(&self) -> MutexGuard<'_, Simulator> {
        self.sim.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues frames for the bus.
    pub fn send(&self, frames: &mut Vec<CanFrame>) {
        for f in frames.drain(..) {
            // The receiver lives as long as the service; after shutdown a
            // lost frame does not matter.
            let _ = self.outgoing.send(f);
        }
    }
}

/// Binds `config.http` and serves until `shutdown` resolves.
pub async fn run(
    config: Config,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    let listener = TcpListener::bind(config.http)
        .await
        .map_err(|source| Error::Bind {
            addr: config.http,
            source,
        })?;
    run_with_listener(config, listener, shutdown).await
}

/// Serves on an already bound `listener` (tests bind 127.0.0.1:0 and read its address) until `shutdown` resolves.
pub async fn run_with_listener(
    config: Config,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    if !(50..=500).contains(&config.step_us) {
        return Err(Error::Config {
            what: format!(
                "--step-us {} is outside 50 to 500 µs; the plant must step at 2 kHz or faster",
                config.step_us
            ),
        });
    }
    if !(2..=1000).contains(&config.rpdo_timeout_ms) {
        return Err(Error::Config {
            what: format!(
                "--rpdo-timeout-ms {} is outside 2 to 1000 ms",
                config.rpdo_timeout_ms
            ),
        });
    }
    let assembly =
        kinematics::Assembly::load(&config.assembly).map_err(|source| Error::Assembly {
            name: config.assembly.clone(),
            source,
        })?;
    let bus_error = |source| Error::Bus {
        spec: config.can.to_string(),
        source,
    };
    let bus = Bus::open(&config.can).map_err(bus_error)?;
    let http_addr = listener.local_addr().map_err(|source| Error::Bind {
        addr: config.http,
        source,
    })?;
    let sim = Simulator::new(
        assembly,
        config.seed,
        config.step_us,
        config.rpdo_timeout_ms * 1000,
    );
    let (outgoing, frames) = mpsc::unbounded_channel();
    let shared = Arc::new(Shared {
        sim: Mutex::new(sim),
        outgoing,
        bus: bus.clone(),
        counters: Counters::default(),
        booted: AtomicBool::new(false),
    });

    // Boot: every drive sends its boot-up before anything else happens.
    let mut boot = Vec::new();
    shared.sim().boot(&mut boot);
    for f in &boot {
        bus.send(f).await.map_err(bus_error)?;
        shared.counters.frames_out.fetch_add(1, Ordering::Relaxed);
    }
    shared.booted.store(true, Ordering::Release);
    let dof = shared.sim().drives().len();
    tracing::info!(
        http = %http_addr,
        can = %config.can,
        assembly = %config.assembly,
        drives = dof,
        step_us = config.step_us,
        "drive-sim serving"
    );

    let (stop_tx, stop_rx) = watch::channel(false);
    let transmit = tokio::spawn(transmit(bus.clone(), frames, Arc::clone(&shared)));
    let (incoming_tx, incoming) = mpsc::unbounded_channel();
    let receive = tokio::spawn(receive(
        bus,
        Arc::clone(&shared),
        incoming_tx,
        stop_rx.clone(),
    ));
    let stop_steps = Arc::new(AtomicBool::new(false));
    let stepper = {
        let shared = Arc::clone(&shared);
        let stop = Arc::clone(&stop_steps);
        let period = Duration::from_micros(config.step_us);
        std::thread::Builder::new()
            .name("drive-sim-plant".into())
            .spawn(move || step_loop(&shared, incoming, period, &stop))
            .map_err(|source| Error::Serve { source })?
    };
    let app = crate::api::router(Arc::clone(&shared));
    let mut http_stop = stop_rx.clone();
    let server = axum::serve(listener, app).with_graceful_shutdown(async move {
        let _ = http_stop.wait_for(|s| *s).await;
    });
    let mut server = tokio::spawn(async move { server.await });

    let result = tokio::select! {
        _ = shutdown => Ok(()),
        r = &mut server => match r {
            Ok(Ok(())) => Ok(()),
            Ok(Err(source)) => Err(Error::Serve { source }),
            Err(e) => Err(Error::Serve { source: std::io::Error::other(e) }),
        },
    };
    tracing::info!("drive-sim stopping");
    let _ = stop_tx.send(true);
    stop_steps.store(true, Ordering::Release);
    let _ = tokio::task::spawn_blocking(move || stepper.join()).await;
    let _ = receive.await;
    if !server.is_finished() {
        let _ = server.await;
    }
    // Every sender is gone once the tasks above ended; the transmitter
    // drains what is queued and stops.
    drop(shared);
    let _ = transmit.await;
    tracing::info!("drive-sim stopped");
    result
}

/// Puts queued frames on the bus until every sender is gone.
async fn transmit(bus: Bus, mut frames: mpsc::UnboundedReceiver<CanFrame>, shared: Arc<Shared>) {
    // Only a weak interest in the counters: holding `shared` would keep the
    // channel's sender alive forever.
    let counters = Arc::downgrade(&shared);
    drop(shared);
    while let Some(frame) = frames.recv().await {
        let ok = bus.send(&frame).await;
        if let Some(s) = counters.upgrade() {
            match ok {
                Ok(()) => s.counters.frames_out.fetch_add(1, Ordering::Relaxed),
                Err(e) => {
                    tracing::warn!(error = %e, "cannot send a frame");
                    s.counters.send_errors.fetch_add(1, Ordering::Relaxed)
                }
            };
        }
    }
}

/// Hands every frame from the bus to the step loop until told to stop.
///
/// The step loop, not this task, feeds them to the simulator: the
/// simulator is then touched by one thread only (HTTP requests aside), a
/// slow step can never starve the bus, and every frame takes effect at a
/// step boundary of simulated time.
async fn receive(
    bus: Bus,
    shared: Arc<Shared>,
    incoming: mpsc::UnboundedSender<(Instant, CanFrame)>,
    mut stop: watch::Receiver<bool>,
) {
    loop {
        tokio::select! {
            _ = async { stop.wait_for(|s| *s).await.is_ok() } => return,
            r = bus.recv() => match r {
                Ok(frame) => {
                    if incoming.send((Instant::now(), frame)).is_err() {
                        return;
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "cannot receive from the can bus");
                    shared.counters.recv_errors.fetch_add(1, Ordering::Relaxed);
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            },
        }
    }
}

/// Advances the plant one fixed step per period against absolute deadlines
/// on the monotonic clock, on its own thread: tokio's timer has a
/// millisecond grain, too coarse for a 0.5 ms step.
fn step_loop(
    shared: &Shared,
    mut incoming: mpsc::UnboundedReceiver<(Instant, CanFrame)>,
    period: Duration,
    stop: &AtomicBool,
) {
    let mut out = Vec::with_capacity(64);
    let mut next = Instant::now() + period;
    // A frame that arrived after the step being run: it waits for its own.
    let mut early: Option<(Instant, CanFrame)> = None;
    while !stop.load(Ordering::Acquire) {
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        let late = Instant::now().saturating_duration_since(next);
        if late > period {
            shared
                .counters
                .step_overruns
                .fetch_add(1, Ordering::Relaxed);
        }
        shared
            .counters
            .worst_lateness_us
            .fetch_max(late.as_micros() as u64, Ordering::Relaxed);
        {
            let mut sim = shared.sim();
            // Each frame takes effect at the first step scheduled at or after
            // its arrival, not at whichever step happens to run next: after a
            // stall the catch-up steps then see the SYNCs at the simulated
            // times they arrived at, so the drives sample the plant one SYNC
            // period apart as real drives latch their inputs at the SYNC.
            while let Some((at, frame)) = early.take().or_else(|| incoming.try_recv().ok()) {
                if at > next {
                    early = Some((at, frame));
                    break;
                }
                // The plant is at the end of the step scheduled one period
                // before `next`; each drive's clock puts a SYNC on its grid
                // from this arrival (see `Drive::on_frame_at`).
                let plant_at = next.checked_sub(period).unwrap_or(next);
                let offset = signed_seconds(at, plant_at).clamp(-0.01, 0.01);
                sim.on_frame_at(&frame, offset, &mut out);
            }
            sim.step(&mut out);
        }
        shared.send(&mut out);
        next += period;
        // Far behind (the machine stalled): start afresh rather than run a
        // long burst of catch-up steps; the misses are already counted.
        if Instant::now().saturating_duration_since(next) > Duration::from_millis(50) {
            next = Instant::now() + period;
        }
    }
}

/// `a − b` in seconds, either sign.
fn signed_seconds(a: Instant, b: Instant) -> f64 {
    if a >= b {
        (a - b).as_secs_f64()
    } else {
        -(b - a).as_secs_f64()
    }
}
