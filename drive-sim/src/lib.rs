//! drive-sim
