//! motion-ctrl: the Modbus TCP server for the master and the CANopen master of the bus.
//!
//! Bird's-eye view: the Modbus server writes the master's setpoints into the
//! [`register_map::RegisterMap`]; the bus receiver collects the drives' PDOs,
//! EMCYs and heartbeats into the [`process_image::ProcessImage`]; every bus
//! cycle the [`sync_producer`] thread sends SYNC, runs the pure [`cycle::Cycle`]
//! update (which interpolates the setpoints with [`interpolator`]), sends the
//! RPDO1s and publishes the feedback block. The
//! [`boot::NetworkBoot`] task resets, identifies, configures and starts the
//! drives, and restarts any that boot again.
//!
//! Architecture invariant: all decisions about what the drives are told live
//! in `cycle` (pure, no I/O); the tasks around it only move data.

pub mod boot;
pub mod bus_load;
pub mod command_block;
pub mod cycle;
pub mod http;
pub mod identity;
pub mod interpolator;
pub mod modbus_server;
pub mod process_image;
pub mod receiver;
pub mod register_map;
pub mod sdo_client;
pub mod sync_producer;
pub use proto::timing;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use canbus::{Bus, BusSpec};
use kinematics::Assembly;
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc};

use crate::process_image::ProcessImage;
use crate::timing::CycleTiming;

/// Shortest bus cycle accepted, µs.
pub const MIN_CYCLE_US: u32 = 500;
/// Longest bus cycle accepted, µs (the drives' RPDO watchdog is 20 ms).
pub const MAX_CYCLE_US: u32 = 10_000;

/// Configuration of motion-ctrl.
#[derive(clap::Args, Debug, Clone)]
pub struct Config {
    /// Modbus TCP listen address (the master connects here).
    #[arg(
        long = "modbus",
        env = "MODARM_MODBUS_LISTEN",
        default_value = "127.0.0.1:1502"
    )]
    pub modbus: SocketAddr,
    /// HTTP listen address for /healthz and /metrics.
    #[arg(
        long = "http",
        env = "MODARM_MOTION_CTRL_HTTP",
        default_value = "127.0.0.1:7201"
    )]
    pub http: SocketAddr,
    /// The CAN bus: udp://GROUP:PORT, udp-broadcast://ADDR:PORT or socketcan://IFACE.
    #[arg(
        long = "can",
        env = "MODARM_CAN",
        default_value = "udp://239.255.74.1:47000"
    )]
    pub can: BusSpec,
    /// The assembly the bus must hold: a builtin name or an assembly file.
    #[arg(
        long = "assembly",
        env = "MODARM_ASSEMBLY",
        default_value = "paper-6dof"
    )]
    pub assembly: String,
    /// Bus cycle (SYNC period), µs.
    #[arg(long = "cycle-us", env = "MODARM_BUS_CYCLE_US", default_value_t = 2000)]
    pub cycle_us: u32,
    /// Bus cycles the master's sequence may stay unchanged while a drive is enabled.
    #[arg(
        long = "watchdog-cycles",
        env = "MODARM_WATCHDOG_CYCLES",
        default_value_t = 3
    )]
    pub watchdog_cycles: u32,
    /// Bus cycles without a drive's TPDO1 after which the drive counts as lost.
    #[arg(
        long = "drive-lost-cycles",
        env = "MODARM_DRIVE_LOST_CYCLES",
        default_value_t = cycle::SILENT_CYCLES
    )]
    pub drive_lost_cycles: u32,
    /// How long the boot waits for every drive's boot-up before resetting the bus again, ms.
    #[arg(
        long = "boot-timeout-ms",
        env = "MODARM_BOOT_TIMEOUT_MS",
        default_value_t = 2000
    )]
    pub boot_timeout_ms: u64,
    /// The master's cycle, µs: setpoints are extrapolated by at most this much.
    #[arg(
        long = "master-cycle-us",
        env = "MODARM_MASTER_CYCLE_US",
        default_value_t = 2000
    )]
    pub master_cycle_us: u32,
    /// Acceleration limit of each joint's setpoint, as a multiple of its speed
    /// limit (1/s): 20 reaches full speed in 50 ms.
    #[arg(
        long = "accel-per-speed",
        env = "MODARM_ACCEL_PER_SPEED",
        default_value_t = 20.0
    )]
    pub accel_per_speed: f64,
    /// How long before each bus deadline the cycle thread stops sleeping and spins, µs.
    #[arg(long = "spin-us", env = "MODARM_CYCLE_SPIN_US", default_value_t = 200)]
    pub spin_us: u32,
    /// SCHED_FIFO priority (1–99) for the bus cycle thread, through `chrt`; 0 keeps the normal policy.
    #[arg(
        long = "rt-priority",
        env = "MODARM_CYCLE_RT_PRIORITY",
        default_value_t = 0,
        value_parser = clap::value_parser!(u8).range(0..=99)
    )]
    pub rt_priority: u8,
}

impl Config {
    /// A configuration for tests: both servers on 127.0.0.1:0, the given bus and assembly.
    pub fn for_test(can: &str, assembly: &str) -> Config {
        Config {
            modbus: "127.0.0.1:0".parse().expect("literal address"),
            http: "127.0.0.1:0".parse().expect("literal address"),
            can: can.parse().expect("tests pass a valid bus address"),
            assembly: assembly.to_string(),
            cycle_us: 2000,
            watchdog_cycles: 3,
            drive_lost_cycles: cycle::SILENT_CYCLES,
            boot_timeout_ms: 1000,
            master_cycle_us: 2000,
            accel_per_speed: 20.0,
            spin_us: 200,
            rt_priority: 0,
        }
    }
}

/// Errors of motion-ctrl.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A listening socket could not be bound.
    #[error("motion-ctrl cannot listen on {addr}: {source}; choose another port with {flag}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// The flag and environment variable that set it.
        flag: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// The CAN bus could not be opened.
    #[error(
        "motion-ctrl cannot open the can bus: {source}; choose another with --can or MODARM_CAN"
    )]
    Can {
        /// The transport error.
        source: canbus::Error,
    },
    /// The expected assembly could not be loaded.
    #[error("motion-ctrl cannot load the assembly {name:?}: {source}; choose another with --assembly or MODARM_ASSEMBLY")]
    Assembly {
        /// What was asked for.
        name: String,
        /// Why it failed.
        source: kinematics::Error,
    },
    /// The assembly has more joints than the Modbus map holds.
    #[error("motion-ctrl: the assembly {name} has {dof} joints, the modbus map holds at most {max}; choose a smaller assembly with --assembly")]
    TooManyJoints {
        /// Assembly name.
        name: String,
        /// Its joints.
        dof: usize,
        /// The map's room.
        max: usize,
    },
    /// The bus cycle is out of range or does not fit on the bus.
    #[error("motion-ctrl: a bus cycle of {cycle_us} µs {why}; choose another with --cycle-us or MODARM_BUS_CYCLE_US")]
    Cycle {
        /// The cycle asked for.
        cycle_us: u32,
        /// What is wrong with it.
        why: String,
    },
    /// Another setting is out of range.
    #[error("motion-ctrl: {what}")]
    Config {
        /// What is wrong and the flag that changes it.
        what: String,
    },
    /// The bus cycle thread could not be started.
    #[error("motion-ctrl cannot start the bus cycle thread: {source}; the host is out of threads or memory")]
    Thread {
        /// The OS error.
        source: std::io::Error,
    },
    /// A server stopped with an I/O error.
    #[error("motion-ctrl {what} stopped: {source}")]
    Serve {
        /// Which server.
        what: &'static str,
        /// The error.
        source: std::io::Error,
    },
}

/// motion-ctrl with its sockets bound, ready to serve.
pub struct MotionCtrl {
    /// The configuration it was bound with.
    config: Config,
    /// The expected assembly.
    assembly: Assembly,
    /// Modbus listener.
    modbus: TcpListener,
    /// HTTP listener.
    http: TcpListener,
    /// The CAN bus.
    bus: Bus,
}

impl MotionCtrl {
    /// Checks the configuration, loads the assembly, binds both ports and opens the bus.
    pub async fn bind(config: Config) -> Result<MotionCtrl, Error> {
        let assembly = Assembly::load(&config.assembly).map_err(|source| Error::Assembly {
            name: config.assembly.clone(),
            source,
        })?;
        if assembly.dof() > proto::modbus::MAX_JOINTS {
            return Err(Error::TooManyJoints {
                name: assembly.name().to_string(),
                dof: assembly.dof(),
                max: proto::modbus::MAX_JOINTS,
            });
        }
        if !(MIN_CYCLE_US..=MAX_CYCLE_US).contains(&config.cycle_us) {
            return Err(Error::Cycle {
                cycle_us: config.cycle_us,
                why: format!("is outside {MIN_CYCLE_US} to {MAX_CYCLE_US} µs"),
            });
        }
        if !(MIN_CYCLE_US..=MAX_CYCLE_US).contains(&config.master_cycle_us) {
            return Err(Error::Config {
                what: format!(
                    "a master cycle of {} µs is outside {MIN_CYCLE_US} to {MAX_CYCLE_US} µs; choose another with --master-cycle-us or MODARM_MASTER_CYCLE_US",
                    config.master_cycle_us
                ),
            });
        }
        if !(config.accel_per_speed.is_finite() && config.accel_per_speed > 0.0) {
            return Err(Error::Config {
                what: format!(
                    "an acceleration limit of {} × the speed limit is not a positive number; choose another with --accel-per-speed or MODARM_ACCEL_PER_SPEED",
                    config.accel_per_speed
                ),
            });
        }
        if config.spin_us >= config.cycle_us {
            return Err(Error::Config {
                what: format!(
                    "a spin of {} µs does not fit in the bus cycle of {} µs; choose a shorter one with --spin-us or MODARM_CYCLE_SPIN_US",
                    config.spin_us, config.cycle_us
                ),
            });
        }
        let budget = bus_load::CycleBudget::new(assembly.dof(), config.cycle_us);
        let load = budget.load();
        if load > 1.0 {
            return Err(Error::Cycle {
                cycle_us: config.cycle_us,
                why: format!(
                    "needs {:.1} % of the 1 Mbit/s bus for {} drives ({} bits of SYNC, RPDO1 and TPDO1 every cycle, {:.0} on average with TPDO2 and heartbeats, in {} µs)",
                    load * 100.0,
                    assembly.dof(),
                    budget.cyclic_bits(),
                    budget.mean_bits(),
                    config.cycle_us
                ),
            });
        }
        if load > 0.7 {
            tracing::warn!(
                load_percent = format_args!("{:.1}", load * 100.0),
                worst_cycle_percent = format_args!("{:.1}", budget.worst_load() * 100.0),
                "the bus cycle leaves little room on the bus (over 70 %); consider a longer --cycle-us"
            );
        } else {
            tracing::info!(
                load_percent = format_args!("{:.1}", load * 100.0),
                worst_cycle_percent = format_args!("{:.1}", budget.worst_load() * 100.0),
                tpdo2_every = budget.tpdo2_every,
                "bus budget"
            );
        }
        let modbus = TcpListener::bind(config.modbus)
            .await
            .map_err(|source| Error::Bind {
                addr: config.modbus,
                flag: "--modbus or MODARM_MODBUS_LISTEN",
                source,
            })?;
        let http = TcpListener::bind(config.http)
            .await
            .map_err(|source| Error::Bind {
                addr: config.http,
                flag: "--http or MODARM_MOTION_CTRL_HTTP",
                source,
            })?;
        let bus = Bus::open(&config.can).map_err(|source| Error::Can { source })?;
        Ok(MotionCtrl {
            config,
            assembly,
            modbus,
            http,
            bus,
        })
    }

    /// Where the Modbus server listens.
    pub fn modbus_addr(&self) -> SocketAddr {
        self.modbus.local_addr().unwrap_or(self.config.modbus)
    }

    /// Where the HTTP server listens.
    pub fn http_addr(&self) -> SocketAddr {
        self.http.local_addr().unwrap_or(self.config.http)
    }

    /// Serves until `shutdown` resolves, then stops every task: the cycle
    /// leaves the drives in Shutdown with brakes engaged and the bus
    /// Pre-operational.
    pub async fn serve(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), Error> {
        let MotionCtrl {
            config,
            assembly,
            modbus,
            http,
            bus,
        } = self;
        let dof = assembly.dof();
        let period = Duration::from_micros(u64::from(config.cycle_us));
        let image = Arc::new(
            ProcessImage::new(dof, CycleTiming::new(period))
                .with_master_period(Duration::from_micros(u64::from(config.master_cycle_us))),
        );
        tracing::info!(
            modbus = %modbus.local_addr().map_err(|source| Error::Serve { what: "modbus server", source })?,
            http = %http.local_addr().map_err(|source| Error::Serve { what: "http server", source })?,
            can = %config.can,
            assembly = assembly.name(),
            drives = dof,
            cycle_us = config.cycle_us,
            "motion-ctrl serving"
        );

        let (stop_tx, _) = broadcast::channel::<()>(1);
        let (sdo_tx, sdo_rx) = mpsc::channel(64);
        let (boot_tx, boot_rx) = mpsc::channel(64);
        let mut tasks = tokio::task::JoinSet::new();
        tasks.spawn(receiver::run(
            bus.clone(),
            image.clone(),
            receiver::Routes {
                sdo: sdo_tx,
                boot_ups: boot_tx,
            },
            stop_tx.subscribe(),
        ));
        tasks.spawn(sync_producer::heartbeat(
            bus.clone(),
            image.clone(),
            stop_tx.subscribe(),
        ));
        let mut limits = [interpolator::JointLimits::default(); proto::modbus::MAX_JOINTS];
        for (l, j) in limits.iter_mut().zip(assembly.joints()) {
            *l = interpolator::JointLimits {
                max_speed: j.max_speed,
                max_accel: j.max_speed * config.accel_per_speed,
            };
        }
        let cycle = cycle::Cycle::new(dof, config.cycle_us, config.watchdog_cycles)
            .with_drive_lost_cycles(config.drive_lost_cycles)
            .with_limits(limits, config.master_cycle_us);
        let cycle_stop = Arc::new(AtomicBool::new(false));
        let cycle_done = sync_producer::SyncProducer {
            bus: bus.clone(),
            image: image.clone(),
            cycle,
            period,
            spin: Duration::from_micros(u64::from(config.spin_us)),
            rt_priority: config.rt_priority,
        }
        .spawn(cycle_stop.clone())
        .map_err(|source| Error::Thread { source })?;
        tasks.spawn(sync_producer::report(image.clone(), stop_tx.subscribe()));
        let boot = boot::NetworkBoot {
            bus: bus.clone(),
            image: image.clone(),
            assembly,
            sdo: sdo_client::SdoClient::new(bus.clone(), sdo_rx),
            boot_ups: boot_rx,
            boot_timeout: Duration::from_millis(config.boot_timeout_ms.max(10)),
            tpdo2_every: bus_load::tpdo2_every(config.cycle_us),
        };
        tasks.spawn(boot.run(stop_tx.subscribe()));

        let modbus_task = tokio::spawn(modbus_server::run(
            modbus,
            image.clone(),
            stop_tx.subscribe(),
        ));
        let mut http_stop = stop_tx.subscribe();
        let http_task = tokio::spawn(async move {
            axum::serve(http, http::router(http::HttpState { image, bus }))
                .with_graceful_shutdown(async move {
                    let _ = http_stop.recv().await;
                })
                .await
        });

        shutdown.await;
        tracing::info!("motion-ctrl shutting down");
        let _ = stop_tx.send(());
        cycle_stop.store(true, std::sync::atomic::Ordering::Relaxed);
        // The cycle thread sends its last frames through the runtime's sockets: wait for it first.
        let _ = cycle_done.await;
        while tasks.join_next().await.is_some() {}
        let modbus_result = modbus_task.await;
        let http_result = http_task.await;
        if let Ok(Err(source)) = modbus_result {
            return Err(Error::Serve {
                what: "modbus server",
                source,
            });
        }
        if let Ok(Err(source)) = http_result {
            return Err(Error::Serve {
                what: "http server",
                source,
            });
        }
        tracing::info!("motion-ctrl stopped");
        Ok(())
    }
}

/// Runs motion-ctrl until `shutdown` resolves.
pub async fn run(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    MotionCtrl::bind(config).await?.serve(shutdown).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        config: Config,
    }

    #[test]
    fn defaults_follow_the_design() {
        let c = Cli::try_parse_from(["motion-ctrl"]).unwrap().config;
        assert_eq!(c.modbus.to_string(), "127.0.0.1:1502");
        assert_eq!(c.http.to_string(), "127.0.0.1:7201");
        assert_eq!(c.can, BusSpec::default());
        assert_eq!(c.assembly, "paper-6dof");
        assert_eq!((c.cycle_us, c.watchdog_cycles), (2000, 3));
        let c = Cli::try_parse_from([
            "motion-ctrl",
            "--can",
            "udp://239.255.74.9:47009",
            "--cycle-us",
            "1000",
        ])
        .unwrap()
        .config;
        assert_eq!(c.can.to_string(), "udp://239.255.74.9:47009");
        assert_eq!(c.cycle_us, 1000);
        assert!(Cli::try_parse_from(["motion-ctrl", "--can", "tcp://x"]).is_err());
    }

    #[test]
    fn the_default_cycle_fits_on_the_bus_and_a_short_one_does_not() {
        let load = bus_load::CycleBudget::new(6, 2000).load();
        assert!(load > 0.5 && load < 0.8, "{load}");
        assert!(bus_load::CycleBudget::new(8, 500).load() > 1.0);
    }

    #[tokio::test]
    async fn a_one_millisecond_cycle_for_six_drives_is_refused_with_its_load() {
        let mut c = Config::for_test("udp://239.255.74.38:47138", "paper-6dof");
        c.cycle_us = 1000;
        let e = MotionCtrl::bind(c).await.err().unwrap().to_string();
        assert!(e.contains("156.6 %"), "{e}");
        assert!(e.contains("--cycle-us"), "{e}");
    }

    #[tokio::test]
    async fn bad_configurations_are_refused_with_the_flag_to_change() {
        let mut c = Config::for_test("udp://239.255.74.37:47137", "paper-6dof");
        c.cycle_us = 100;
        let e = MotionCtrl::bind(c).await.err().unwrap().to_string();
        assert!(e.contains("--cycle-us"), "{e}");
        let mut c = Config::for_test("udp://239.255.74.37:47137", "paper-6dof");
        c.spin_us = 2000;
        let e = MotionCtrl::bind(c).await.err().unwrap().to_string();
        assert!(e.contains("--spin-us"), "{e}");
        let mut c = Config::for_test("udp://239.255.74.37:47137", "paper-6dof");
        c.accel_per_speed = f64::NAN;
        let e = MotionCtrl::bind(c).await.err().unwrap().to_string();
        assert!(e.contains("--accel-per-speed"), "{e}");
        let mut c = Config::for_test("udp://239.255.74.37:47137", "paper-6dof");
        c.master_cycle_us = 0;
        let e = MotionCtrl::bind(c).await.err().unwrap().to_string();
        assert!(e.contains("--master-cycle-us"), "{e}");
        let c = Config::for_test("udp://239.255.74.37:47137", "no-such-arm");
        let e = MotionCtrl::bind(c).await.err().unwrap().to_string();
        assert!(e.contains("--assembly"), "{e}");
    }
}
