//! master-pc: the command server, planner and safety supervisor of modarm, and its Modbus client cycle.

pub mod controller;
pub mod planner;
pub mod supervisor;
