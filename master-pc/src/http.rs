//! HTTP health and Prometheus metrics of master-pc.

use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use proto::health::Health;
use proto::hmi::OperatorState;
use tokio::sync::watch;

use crate::controller::Snapshot;
use crate::metrics::Metrics;
use crate::supervisor::state_name;

/// What the HTTP handlers read.
#[derive(Debug, Clone)]
pub struct HttpState {
    /// Counters.
    pub metrics: Arc<Metrics>,
    /// The cycle's latest snapshot.
    pub snapshot: watch::Receiver<Snapshot>,
    /// The NDJSON address clients use, for the health detail.
    pub listen: String,
}

/// `/healthz` and `/metrics`.
pub fn router(state: HttpState) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .with_state(state)
}

fn state_code(s: OperatorState) -> u8 {
    match s {
        OperatorState::Disconnected => 0,
        OperatorState::Disabled => 1,
        OperatorState::Enabled => 2,
        OperatorState::Moving => 3,
        OperatorState::HandGuiding => 4,
        OperatorState::ForceControl => 5,
        OperatorState::ProtectiveStop => 6,
        OperatorState::EmergencyStop => 7,
        OperatorState::Fault => 8,
    }
}

/// Healthy once listening: the service works without motion-ctrl (it
/// reports `disconnected` and reconnects), so the link is detail, not health.
async fn healthz(State(st): State<HttpState>) -> impl IntoResponse {
    let s = *st.snapshot.borrow();
    let h = Health {
        service: "master-pc".into(),
        status: "ok".into(),
        detail: format!(
            "listening on {}; motion-ctrl link {}; state {}; {} cycles, {} deadline misses",
            st.listen,
            if s.link_up { "up" } else { "down" },
            state_name(s.state),
            s.cycles,
            s.misses
        ),
    };
    let code = if h.is_ok() {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(h))
}

async fn metrics(State(st): State<HttpState>) -> impl IntoResponse {
    let s = *st.snapshot.borrow();
    (
        [(header::CONTENT_TYPE, proto::metrics::CONTENT_TYPE)],
        st.metrics.render(s.link_up, state_code(s.state)),
    )
}
