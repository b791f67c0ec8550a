//! The body of every service's `GET /healthz`.

use serde::{Deserialize, Serialize};

/// Health of one service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Health {
    /// Service name, e.g. `motion-ctrl`.
    pub service: String,
    /// `ok` when serving; anything else is not healthy.
    pub status: String,
    /// One line a person can read about the state (bus booted, link up, …).
    pub detail: String,
}

impl Health {
    /// Whether the service reports itself healthy.
    pub fn is_ok(&self) -> bool {
        self.status == "ok"
    }
}
