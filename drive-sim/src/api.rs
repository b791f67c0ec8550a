//! The HTTP side of drive-sim: `/healthz`, `/metrics` and the control API of DESIGN.md §2.4.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use proto::health::Health;
use proto::metrics::{Exposition, CONTENT_TYPE};
use proto::sim::{
    ApiError, FaultRequest, ForceRequest, ObstacleEntry, ObstacleRequest, PayloadRequest,
};
use serde::de::DeserializeOwned;

use crate::service::Shared;

/// The routes, over the shared service state.
pub(crate) fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/api/state", get(state))
        .route("/api/faults", post(add_fault).delete(clear_faults))
        .route("/api/force", post(add_force))
        .route("/api/obstacles", post(add_obstacle))
        .route("/api/obstacles/{id}", delete(remove_obstacle))
        .route("/api/payload", post(set_payload))
        .with_state(shared)
}

/// A 4xx answer with an [`ApiError`] body, logged.
fn refuse(status: StatusCode, error: String) -> Response {
    tracing::warn!(%status, %error, "control api request refused");
    (status, Json(ApiError { error })).into_response()
}

/// Parses a JSON body; a bad one is a 400 that says what was wrong.
fn parse<T: DeserializeOwned>(body: &Bytes) -> Result<T, Response> {
    serde_json::from_slice(body).map_err(|e| {
        refuse(
            StatusCode::BAD_REQUEST,
            format!("bad json body: {e}; see DESIGN.md §2.4 for the fields"),
        )
    })
}

async fn healthz(State(s): State<Arc<Shared>>) -> Response {
    let booted = s.booted.load(Ordering::Acquire);
    let (drives, steps) = {
        let sim = s.sim();
        (sim.drives().len(), sim.steps())
    };
    let health = Health {
        service: "drive-sim".into(),
        status: if booted { "ok" } else { "booting" }.into(),
        detail: if booted {
            format!(
                "{drives} drives booted on {}; {steps} plant steps",
                s.bus.spec()
            )
        } else {
            format!("opening {} and booting {drives} drives", s.bus.spec())
        },
    };
    let code = if health.is_ok() {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(health)).into_response()
}

async fn metrics(State(s): State<Arc<Shared>>) -> Response {
    let c = &s.counters;
    let mut e = Exposition::new();
    let (frames_in, steps, (dropped, corrupted), drive_malformed, drives) = {
        let sim = s.sim();
        let drives: Vec<_> = sim
            .drives()
            .iter()
            .enumerate()
            .map(|(i, d)| {
                (
                    d.node(),
                    d.statusword().0,
                    d.state() as u8,
                    sim.plant().brake_engaged(i),
                )
            })
            .collect();
        (
            sim.frames_in(),
            sim.steps(),
            sim.injected(),
            sim.drives().iter().map(|d| d.malformed()).sum::<u64>(),
            drives,
        )
    };
    e.counter(
        "modarm_drive_sim_frames_in_total",
        "Frames received from the bus, own frames included.",
        frames_in,
    )
    .counter(
        "modarm_drive_sim_frames_out_total",
        "Frames put on the bus.",
        c.frames_out.load(Ordering::Relaxed),
    )
    .counter(
        "modarm_drive_sim_malformed_frames_total",
        "Datagrams that were no frame, and RPDOs of the wrong length, ignored.",
        s.bus.malformed() + drive_malformed,
    )
    .counter(
        "modarm_drive_sim_send_errors_total",
        "Frames the bus refused.",
        c.send_errors.load(Ordering::Relaxed),
    )
    .counter(
        "modarm_drive_sim_plant_steps_total",
        "Fixed plant steps run (the cycle count).",
        steps,
    )
    .counter(
        "modarm_drive_sim_step_overruns_total",
        "Plant steps that started more than one step late (deadline misses).",
        c.step_overruns.load(Ordering::Relaxed),
    )
    .gauge(
        "modarm_drive_sim_step_worst_lateness_seconds",
        "Worst lateness of a plant step so far.",
        c.worst_lateness_us.load(Ordering::Relaxed) as f64 * 1e-6,
    )
    .counter(
        "modarm_drive_sim_injected_drops_total",
        "Frames dropped by an injected can_drop or silent fault.",
        dropped,
    )
    .counter(
        "modarm_drive_sim_injected_corruptions_total",
        "Frames corrupted by an injected can_corrupt fault.",
        corrupted,
    );
    // The exposition builder has no labels yet, so each node gets its own names.
    for (node, statusword, state, brake) in drives {
        e.gauge(
            &format!("modarm_drive_sim_node{node}_statusword"),
            "CiA 402 statusword of the drive.",
            f64::from(statusword),
        )
        .gauge(
            &format!("modarm_drive_sim_node{node}_cia402_state"),
            "CiA 402 state: 0 not ready, 1 switch on disabled, 2 ready, 3 switched on, 4 enabled, 5 quick stop, 6 fault reaction, 7 fault.",
            f64::from(state),
        )
        .gauge(
            &format!("modarm_drive_sim_node{node}_brake_engaged"),
            "1 while the joint's brake is closed.",
            f64::from(u8::from(brake)),
        );
    }
    ([(header::CONTENT_TYPE, CONTENT_TYPE)], e.finish()).into_response()
}

async fn state(State(s): State<Arc<Shared>>) -> Response {
    let state = s.sim().state();
    Json(state).into_response()
}

async fn add_fault(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    let request: FaultRequest = match parse(&body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    let mut out = Vec::new();
    let result = {
        let mut sim = s.sim();
        sim.inject(request.clone(), &mut out)
            .map(|()| sim.state().faults)
    };
    s.send(&mut out);
    match result {
        Ok(faults) => {
            tracing::info!(?request, "fault injected");
            Json(faults).into_response()
        }
        Err(e) => refuse(StatusCode::BAD_REQUEST, e),
    }
}

async fn clear_faults(State(s): State<Arc<Shared>>) -> Response {
    let mut out = Vec::new();
    s.sim().clear_faults(&mut out);
    s.send(&mut out);
    tracing::info!("injected faults cleared");
    Json(Vec::<FaultRequest>::new()).into_response()
}

async fn add_force(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    let request: ForceRequest = match parse(&body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    let mut sim = s.sim();
    match sim.add_force(request) {
        Ok(()) => Json(sim.state().forces).into_response(),
        Err(e) => refuse(StatusCode::BAD_REQUEST, e),
    }
}

async fn add_obstacle(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    let request: ObstacleRequest = match parse(&body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    let result = s.sim().add_obstacle(request.clone());
    match result {
        Ok(id) => Json(ObstacleEntry {
            id,
            obstacle: request,
        })
        .into_response(),
        Err(e) => refuse(StatusCode::BAD_REQUEST, e),
    }
}

async fn remove_obstacle(State(s): State<Arc<Shared>>, Path(id): Path<String>) -> Response {
    let Ok(id) = id.parse::<u64>() else {
        return refuse(
            StatusCode::BAD_REQUEST,
            format!("obstacle id {id:?} is not a number; use the id POST /api/obstacles returned"),
        );
    };
    if s.sim().remove_obstacle(id) {
        StatusCode::NO_CONTENT.into_response()
    } else {
        refuse(
            StatusCode::NOT_FOUND,
            format!("no obstacle {id}; GET /api/state lists the obstacles"),
        )
    }
}

async fn set_payload(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    let request: PayloadRequest = match parse(&body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    let result = s.sim().set_payload(&request);
    match result {
        Ok(()) => Json(request).into_response(),
        Err(e) => refuse(StatusCode::BAD_REQUEST, e),
    }
}
