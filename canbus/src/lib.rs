//! canbus
