//! The `modarm` binary: starts any one service, the whole system on loopback, or a kinematics tool.

mod bench;
mod health;
mod kin_cli;
mod ports;
mod relaxed;
mod scenario;
mod sched;
mod up;

use std::future::Future;

use anyhow::Context;
use clap::{Parser, Subcommand};

/// modarm: the control system of a reconfigurable modular robot arm.
#[derive(Parser, Debug)]
#[command(name = "modarm", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Start all four services as separate processes on loopback (the default).
    Up(up::UpArgs),
    /// Run the operator console (web server and WebSocket relay).
    UpperHmi(upper_hmi::Config),
    /// Run the master computer (command server, planner, supervisor, Modbus client).
    MasterPc(master_pc::Config),
    /// Run the motion controller (Modbus server, CANopen master).
    MotionCtrl(motion_ctrl::Config),
    /// Run the simulated joint drives and the arm's physics.
    DriveSim(drive_sim::Config),
    /// Check a service's health endpoint; exits 0 when healthy (for container healthchecks).
    Health(health::HealthArgs),
    /// Forward kinematics of an assembly (mm and degrees).
    Fk(kin_cli::FkArgs),
    /// Inverse kinematics of an assembly: every solution (mm and degrees).
    Ik(kin_cli::IkArgs),
    /// Print an assembly as URDF.
    Urdf(kin_cli::UrdfArgs),
    /// Scripted end-to-end scenarios: `modarm scenario run tests/scenarios`.
    Scenario(scenario::ScenarioArgs),
    /// Measure the whole stack and write docs/performance.md's bench section.
    Bench(bench::BenchArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let command = match cli.command {
        Some(c) => c,
        // No subcommand (as `cargo run --release` has it) means `modarm up` with its defaults.
        None => Cli::parse_from(["modarm", "up"])
            .command
            .expect("up parses"),
    };
    match command {
        Command::Up(args) => {
            init_tracing();
            up::run(args)
        }
        Command::UpperHmi(c) => serve("upper-hmi", |s| upper_hmi::run(c, s)),
        Command::MasterPc(c) => serve("master-pc", |s| master_pc::run(c, s)),
        Command::MotionCtrl(c) => serve("motion-ctrl", |s| motion_ctrl::run(c, s)),
        Command::DriveSim(c) => serve("drive-sim", |s| drive_sim::run(c, s)),
        Command::Health(args) => health::run(args),
        Command::Fk(args) => kin_cli::fk(args),
        Command::Ik(args) => kin_cli::ik(args),
        Command::Urdf(args) => kin_cli::urdf(args),
        Command::Scenario(args) => scenario::main(args),
        Command::Bench(args) => bench::run(args),
    }
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

/// Runs one service until Ctrl-C, SIGTERM, or (under `modarm up`) the end of standard input.
fn serve<F, Fut, E>(name: &str, start: F) -> anyhow::Result<()>
where
    F: FnOnce(std::pin::Pin<Box<dyn Future<Output = ()> + Send>>) -> Fut,
    Fut: Future<Output = Result<(), E>>,
    E: std::error::Error + Send + Sync + 'static,
{
    init_tracing();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name(name)
        .build()
        .context("cannot start the tokio runtime")?;
    let supervised = std::env::var_os(up::SUPERVISED_ENV).is_some();
    runtime.block_on(async move {
        let shutdown = Box::pin(shutdown_signal(supervised));
        start(shutdown).await.map_err(anyhow::Error::from)
    })?;
    tracing::info!(service = name, "stopped");
    Ok(())
}

async fn shutdown_signal(supervised: bool) {
    use tokio::io::AsyncReadExt;
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = match signal(SignalKind::terminate()) {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("cannot install the SIGTERM handler: {e}");
            return;
        }
    };
    // Under `modarm up` the parent holds our standard input open; when the parent
    // goes away for any reason, even SIGKILL, the pipe closes and we stop too.
    let parent_gone = async {
        if !supervised {
            return std::future::pending::<()>().await;
        }
        let mut stdin = tokio::io::stdin();
        let mut buf = [0u8; 64];
        while let Ok(n) = stdin.read(&mut buf).await {
            if n == 0 {
                break;
            }
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("ctrl-c: shutting down"),
        _ = term.recv() => tracing::info!("sigterm: shutting down"),
        _ = parent_gone => tracing::info!("parent process gone: shutting down"),
    }
}
