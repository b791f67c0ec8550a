//! The simulator panel's proxy: only drive-sim's §2.4 calls, under `/api/sim`, for logged-in browsers.
//!
//! The browser never reaches drive-sim itself (under compose it cannot: the
//! `sim` network is internal). Reading the plant is open to every role;
//! pushing the arm, placing obstacles, injecting faults and setting the
//! payload need an operator and go into the audit log. drive-sim's own answer
//! (status and body, errors included) is passed through unchanged.

use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};

use crate::api::{self, ApiError};
use crate::http::AppState;

/// How long drive-sim may take to answer one call.
const SIM_TIMEOUT: Duration = Duration::from_secs(3);

/// `GET /api/sim`: whether a simulator is configured (any role).
pub async fn info(State(app): State<AppState>, headers: HeaderMap) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    Ok(Json(json!({
        "configured": app.console.sim_url.is_some(),
        "url": app.console.sim_url,
    }))
    .into_response())
}

/// `GET /api/sim/state` (any role).
pub async fn state(State(app): State<AppState>, headers: HeaderMap) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    forward(&app, "GET", "/api/state".into(), None).await
}

/// `POST /api/sim/force` (operator).
pub async fn force(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    changing(&app, &headers, "POST", "/api/force".into(), Some(bytes)).await
}

/// `POST /api/sim/obstacles` (operator).
pub async fn add_obstacle(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    changing(&app, &headers, "POST", "/api/obstacles".into(), Some(bytes)).await
}

/// `DELETE /api/sim/obstacles/{id}` (operator).
pub async fn remove_obstacle(
    State(app): State<AppState>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    if id.is_empty()
        || id.len() > 64
        || !id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-'))
    {
        // Checked before the session so nothing odd is ever put into drive-sim's path.
        return Err(ApiError::bad_request(format!(
            "obstacle id {id:?} is not valid; use the id POST /api/sim/obstacles returned"
        )));
    }
    changing(
        &app,
        &headers,
        "DELETE",
        format!("/api/obstacles/{id}"),
        None,
    )
    .await
}

/// `POST /api/sim/faults` (operator).
pub async fn add_fault(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    changing(&app, &headers, "POST", "/api/faults".into(), Some(bytes)).await
}

/// `DELETE /api/sim/faults` (operator).
pub async fn clear_faults(
    State(app): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    changing(&app, &headers, "DELETE", "/api/faults".into(), None).await
}

/// `POST /api/sim/payload` (operator).
pub async fn payload(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    changing(&app, &headers, "POST", "/api/payload".into(), Some(bytes)).await
}

/// A state-changing call: operator only, recorded in the audit log with drive-sim's answer.
async fn changing(
    app: &AppState,
    headers: &HeaderMap,
    method: &'static str,
    path: String,
    body: Option<Bytes>,
) -> Result<Response, ApiError> {
    let who = api::operator(app, headers)?;
    let args = body.as_ref().map(|b| {
        serde_json::from_slice::<Value>(b)
            .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(b).into_owned()))
    });
    let op = format!("{method} {path}");
    let result = forward(app, method, path, body).await;
    let outcome = match &result {
        Ok(r) if r.status().is_success() => Ok(()),
        Ok(r) => Err(format!("drive-sim answered {}", r.status())),
        Err(e) => Err(format!("{}: {}", e.code, e.message)),
    };
    let ok = outcome.is_ok();
    app.console.audit.record(crate::store::AuditEntry {
        id: None,
        time: api::now_s(),
        user: Some(who.user),
        kind: "sim".into(),
        op: Some(op),
        args,
        outcome: outcome.err().unwrap_or_else(|| "ok".into()),
        ok,
    });
    result
}

/// Sends one call to drive-sim and passes its answer through.
async fn forward(
    app: &AppState,
    method: &'static str,
    path: String,
    body: Option<Bytes>,
) -> Result<Response, ApiError> {
    let Some(base) = app.console.sim_url.clone() else {
        return Err(ApiError::not_found(
            "no simulator is configured: this console drives a real bus, or was started without --sim-url / MODARM_SIM_URL",
        ));
    };
    let url = format!("{base}{path}");
    let shown = url.clone();
    let answer =
        tokio::task::spawn_blocking(move || -> Result<(u16, Option<String>, Vec<u8>), String> {
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .timeout_global(Some(SIM_TIMEOUT))
                .max_redirects(0)
                .build()
                .into();
            let req = ureq::http::Request::builder().method(method).uri(&url);
            let resp = match body {
                Some(b) => agent.run(
                    req.header("Content-Type", "application/json")
                        .body(b.to_vec())
                        .map_err(|e| e.to_string())?,
                ),
                None => agent.run(req.body(()).map_err(|e| e.to_string())?),
            };
            let mut resp = resp.map_err(|e| e.to_string())?;
            let ct = resp
                .headers()
                .get("content-type")
                .and_then(|v| v.to_str().ok())
                .map(str::to_string);
            let bytes = resp.body_mut().read_to_vec().map_err(|e| e.to_string())?;
            Ok((resp.status().as_u16(), ct, bytes))
        })
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                format!("the simulator call failed: {e}; try again"),
            )
        })?;
    match answer {
        Ok((status, ct, bytes)) => Ok((
            StatusCode::from_u16(status).unwrap_or(StatusCode::BAD_GATEWAY),
            [(
                header::CONTENT_TYPE,
                ct.unwrap_or_else(|| "application/json".into()),
            )],
            bytes,
        )
            .into_response()),
        Err(e) => Err(ApiError::new(
            StatusCode::BAD_GATEWAY,
            "unavailable",
            format!("drive-sim did not answer {method} {shown}: {e}; is drive-sim running?"),
        )),
    }
}
