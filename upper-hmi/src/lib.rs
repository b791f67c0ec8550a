//! upper-hmi
