//! Kinematics and dynamics of modular arms, from the paper's unified module transform.
//!
//! An [`Assembly`] is a chain of catalog modules read from a file (the
//! builtin ones are embedded). It gives forward kinematics, the Jacobian,
//! inverse kinematics (analytic by configuration planes where the chain
//! allows it, numerical otherwise), rigid-body dynamics and a URDF. Pure:
//! no I/O beyond reading an assembly file on request, no threads.

mod assembly;
mod catalog;
mod dynamics;
mod error;
mod ik;
mod jacobian;
mod planes;
mod rpy;
mod subproblems;
mod trig;
mod urdf;

pub use assembly::{
    Assembly, AssemblyDescription, Joint, JointDescription, JointKind, Payload, MAX_JOINTS,
};
pub use catalog::{Catalog, JointSize};
pub use dynamics::GRAVITY;
pub use error::Error;
pub use ik::{
    AnalyticSolution, AnalyticSolutions, IkOptions, IkResult, IkSolution, Solver, Task, Unreachable,
};
pub use jacobian::{Singularity, SingularityKind};
pub use rpy::{rotation_from_rpy, rpy_from_rotation};
