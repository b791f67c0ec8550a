//! drive-sim: simulated CiA 402 joint drives and the arm they move, on a CAN bus, with a control API for tests.
//!
//! Architecture invariant: everything that decides anything is pure and
//! runs without tokio: [`drive::Drive`] (NMT, CiA 402, object dictionary,
//! SDO server, watchdogs, position loop), [`plant::Plant`] (rigid-body
//! dynamics from `kinematics`, motors, brakes, sensors), the
//! [`environment::Environment`] and the [`injection::FaultInjector`], held
//! together by [`simulator::Simulator`]. The service ([`run`]) only moves
//! frames between the bus and the simulator, paces the fixed step in real
//! time and serves HTTP.

mod api;
pub mod drive;
pub mod environment;
pub mod injection;
pub mod plant;
pub mod sdo;
mod service;
pub mod simulator;

pub use service::{run, run_with_listener, Config, Error};
