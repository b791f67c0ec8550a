//! HTTP health and Prometheus metrics of motion-ctrl.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::routing::get;
use axum::{Json, Router};
use proto::health::Health;
use proto::metrics::{Exposition, CONTENT_TYPE};

use crate::cycle::BootPhase;
use crate::process_image::{lock, ProcessImage};

/// Service name in health bodies.
pub const SERVICE: &str = "motion-ctrl";

/// What the handlers read.
#[derive(Clone)]
pub struct HttpState {
    /// Shared state of the service.
    pub image: Arc<ProcessImage>,
    /// The bus, for its frame counters.
    pub bus: canbus::Bus,
}

/// The router for /healthz and /metrics.
pub fn router(state: HttpState) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .with_state(state)
}

/// Health: `ok` once the bus is booted and every expected drive is alive,
/// `booting` while the boot runs, `degraded` when a drive is lost or the bus
/// does not hold the expected assembly.
pub fn health(image: &ProcessImage) -> Health {
    let (phase, detail) = {
        let b = lock(&image.boot);
        (b.phase, b.detail.clone())
    };
    let summary = *lock(&image.summary);
    let (status, detail) = match phase {
        BootPhase::Booting => ("booting", detail),
        BootPhase::Failed(code) => ("degraded", format!("{}: {detail}", code.name())),
        BootPhase::Running if !summary.bus_ok => {
            let lost = match summary.fault_joint {
                Some(j) => format!("node {} is not answering", j + 1),
                None => "a drive is not answering".into(),
            };
            ("degraded", format!("{lost}; {detail}"))
        }
        BootPhase::Running => {
            let fault = summary
                .fault
                .map(|f| format!("; fault {}", f.name()))
                .unwrap_or_default();
            let enabled = if summary.enabled {
                "enabled"
            } else {
                "disabled"
            };
            ("ok", format!("{detail}; drives {enabled}{fault}"))
        }
    };
    Health {
        service: SERVICE.into(),
        status: status.into(),
        detail,
    }
}

async fn healthz(State(state): State<HttpState>) -> impl IntoResponse {
    let h = health(&state.image);
    let code = if h.is_ok() {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(h))
}

async fn metrics(State(state): State<HttpState>) -> impl IntoResponse {
    let image = &state.image;
    let mut e = Exposition::new();
    let t = &image.timing;
    let s = *lock(&image.summary);
    let c = &image.counters;
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
    t.render(&mut e, "modarm_motion_ctrl", "bus cycle");
    e.counter(
        "modarm_motion_ctrl_setpoint_limited_total",
        "Times a joint's setpoint jumped beyond its speed or acceleration limit and was ramped instead.",
        s.limited_events,
    )
    .counter(
        "modarm_motion_ctrl_cycle_contended_total",
        "Times the cycle thread found a lock held and went on with the previous cycle's values.",
        get(&c.cycle_contended),
    )
    .counter(
        "modarm_motion_ctrl_urgent_quick_stops_total",
        "Quick stops sent to the drives at once, between two SYNCs, when the master raised the quick stop bit.",
        get(&c.urgent_quick_stops),
    )
    .gauge(
        "modarm_motion_ctrl_bus_load_ratio",
        "CAN bus load over the last 50 cycles, fraction of 1 Mbit/s.",
        s.bus_load,
    )
    .gauge(
        "modarm_motion_ctrl_bus_ok",
        "1 when every expected drive is booted and answering.",
        f64::from(u8::from(s.bus_ok)),
    )
    .gauge(
        "modarm_motion_ctrl_fault_code",
        "The latched fault code of the Modbus feedback block (0 none).",
        f64::from(s.fault.map_or(0, |f| f as u16)),
    )
    .counter(
        "modarm_motion_ctrl_modbus_requests_total",
        "Modbus requests answered.",
        get(&c.modbus_requests),
    )
    .counter(
        "modarm_motion_ctrl_modbus_exceptions_total",
        "Modbus requests answered with an exception.",
        get(&c.modbus_exceptions),
    )
    .counter(
        "modarm_motion_ctrl_modbus_connections_total",
        "Modbus connections accepted.",
        get(&c.modbus_connections),
    )
    .counter(
        "modarm_motion_ctrl_modbus_busy_total",
        "Modbus writes refused with exception 06: another connection holds the setpoint block.",
        get(&c.modbus_busy),
    )
    .counter(
        "modarm_motion_ctrl_emcy_total",
        "EMCY messages received.",
        get(&c.emcy),
    )
    .counter(
        "modarm_motion_ctrl_bad_frames_total",
        "Frames from drives of the wrong length, dropped.",
        get(&c.bad_pdos),
    )
    .counter(
        "modarm_motion_ctrl_implausible_pdos_total",
        "TPDO1s whose position jumped further than the joint can move, dropped.",
        get(&c.implausible_pdos),
    )
    .counter(
        "modarm_motion_ctrl_send_errors_total",
        "Frames that could not be sent.",
        get(&c.send_errors),
    )
    .counter(
        "modarm_motion_ctrl_boot_ups_total",
        "Boot-up messages seen.",
        get(&c.boot_ups),
    )
    .counter(
        "modarm_motion_ctrl_can_frames_sent_total",
        "CAN frames sent.",
        state.bus.sent(),
    )
    .counter(
        "modarm_motion_ctrl_can_frames_received_total",
        "CAN frames received, own frames included.",
        state.bus.received(),
    )
    .counter(
        "modarm_motion_ctrl_can_malformed_total",
        "Datagrams on the virtual bus that were not a frame.",
        state.bus.malformed(),
    );
    ([(header::CONTENT_TYPE, CONTENT_TYPE)], e.finish())
}
