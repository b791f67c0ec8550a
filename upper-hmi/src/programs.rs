//! Stored programs: `/api/programs`, their names and their waypoints checked against proto's `Waypoint`.
//!
//! A program is only stored here; running one is the browser sending the
//! §2.1 op `run_program` with the waypoints over `/ws`, so it goes through
//! the same role check and audit as every other command.

use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use proto::hmi::{Program, Waypoint};
use serde_json::json;

use crate::api::{self, ApiError};
use crate::http::AppState;

/// Most waypoints one program may have.
pub const MAX_WAYPOINTS: usize = 10_000;

/// Checks a program's name; `Err` says what is wrong with it.
pub fn check_name(name: &str) -> Result<(), String> {
    let ok = (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | ' '))
        && !name.starts_with(' ')
        && !name.ends_with(' ');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "program name {name:?} is not valid; use 1 to 64 letters, digits, spaces, '_', '-' or '.'"
        ))
    }
}

/// Checks the waypoints beyond their JSON shape: finite numbers, speeds in range, one
/// target per joint of an arm with `dof` joints (when the assembly is known).
pub fn check_waypoints(waypoints: &[Waypoint], dof: Option<usize>) -> Result<(), String> {
    if waypoints.is_empty() {
        return Err("the program has no waypoints; teach at least one".into());
    }
    if waypoints.len() > MAX_WAYPOINTS {
        return Err(format!(
            "the program has {} waypoints; at most {MAX_WAYPOINTS} are allowed",
            waypoints.len()
        ));
    }
    for (i, w) in waypoints.iter().enumerate() {
        let n = i + 1;
        let (numbers, speed, speed_max): (Vec<f64>, Option<f64>, f64) = match w {
            Waypoint::MoveJ(m) => {
                if let Some(dof) = dof {
                    if m.target.len() != dof {
                        return Err(format!(
                            "waypoint {n} (move_j) has {} joint targets; the arm has {dof} joints",
                            m.target.len()
                        ));
                    }
                }
                (m.target.clone(), m.speed, 1.0)
            }
            Waypoint::MoveL(m) => (
                m.target
                    .position
                    .iter()
                    .chain(&m.target.rpy)
                    .copied()
                    .collect(),
                m.speed,
                f64::INFINITY,
            ),
            Waypoint::MoveP(m) => (
                m.target
                    .position
                    .iter()
                    .chain(&m.target.rpy)
                    .copied()
                    .collect(),
                m.speed,
                1.0,
            ),
        };
        if numbers.iter().any(|x| !x.is_finite()) {
            return Err(format!(
                "waypoint {n} has a target that is not a finite number"
            ));
        }
        if let Some(s) = speed {
            if !(s.is_finite() && s > 0.0 && s <= speed_max) {
                return Err(format!(
                    "waypoint {n} has speed {s}; use a value above 0{}",
                    if speed_max.is_finite() {
                        " and at most 1"
                    } else {
                        " (m/s)"
                    }
                ));
            }
        }
    }
    Ok(())
}

const SHAPE: &str = r#"{"waypoints":[{"move":"move_j","target":[…],"speed":0.5}, {"move":"move_l","target":{"position":[x,y,z],"rpy":[a,b,g]}}, …]}"#;

/// `GET /api/programs` (any role).
pub async fn list(State(app): State<AppState>, headers: HeaderMap) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    Ok(Json(json!({"programs": app.console.store.programs()?})).into_response())
}

/// `GET /api/programs/{name}` (any role).
pub async fn get(
    State(app): State<AppState>,
    headers: HeaderMap,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    api::session(&app, &headers)?;
    let (summary, waypoints) = app.console.store.program(&name)?;
    Ok(Json(json!({
        "name": summary.name,
        "updated": summary.updated,
        "updated_by": summary.updated_by,
        "waypoint_count": summary.waypoint_count,
        "waypoints": waypoints,
    }))
    .into_response())
}

/// `PUT /api/programs/{name} {"waypoints":[…]}` (operator): 201 when new, 200 when replaced.
pub async fn put(
    State(app): State<AppState>,
    headers: HeaderMap,
    Path(name): Path<String>,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    let who = api::operator(&app, &headers)?;
    check_name(&name).map_err(ApiError::bad_request)?;
    let program: Program = api::body(&bytes, SHAPE)?;
    let dof = app.hub.assembly().map(|a| a.dof);
    check_waypoints(&program.waypoints, dof).map_err(ApiError::bad_request)?;
    let value = serde_json::to_value(&program.waypoints).expect("waypoints serialize");
    let result = app
        .console
        .store
        .put_program(&name, &value, program.waypoints.len(), &who.user);
    api::audit(
        &app,
        Some(&who.user),
        "program_saved",
        Some(json!({"name": name, "waypoint_count": program.waypoints.len()})),
        result.as_ref().map(|_| ()).map_err(|e| e.to_string()),
    );
    let (summary, existed) = result?;
    let status = if existed {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((status, Json(summary)).into_response())
}

/// `DELETE /api/programs/{name}` (operator).
pub async fn delete(
    State(app): State<AppState>,
    headers: HeaderMap,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    let who = api::operator(&app, &headers)?;
    let result = app.console.store.delete_program(&name);
    api::audit(
        &app,
        Some(&who.user),
        "program_deleted",
        Some(json!({"name": name})),
        result.as_ref().map(|_| ()).map_err(|e| e.to_string()),
    );
    result?;
    Ok(Json(json!({"deleted": name})).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wps(v: serde_json::Value) -> Vec<Waypoint> {
        serde_json::from_value(v).unwrap()
    }

    #[test]
    fn names_are_checked() {
        assert!(check_name("pick and place-2.v1").is_ok());
        for bad in ["", " lead", "a/b", &"x".repeat(65)] {
            assert!(check_name(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn waypoints_are_checked_against_the_arm() {
        let ok = wps(json!([
            {"move":"move_j","target":[0.0,0.1],"speed":0.5},
            {"move":"move_l","target":{"position":[0.3,0.0,0.4],"rpy":[0.0,0.0,0.0]},"speed":0.1},
            {"move":"move_p","target":{"position":[0.3,0.0,0.4],"rpy":[0.0,0.0,0.0]}}
        ]));
        assert!(check_waypoints(&ok, Some(2)).is_ok());
        assert!(check_waypoints(&ok, None).is_ok());
        let e = check_waypoints(&ok, Some(6)).unwrap_err();
        assert!(e.contains("waypoint 1") && e.contains("6 joints"), "{e}");
        assert!(check_waypoints(&[], Some(2))
            .unwrap_err()
            .contains("no waypoints"));
        let fast = wps(json!([{"move":"move_j","target":[0.0,0.0],"speed":1.5}]));
        assert!(check_waypoints(&fast, Some(2))
            .unwrap_err()
            .contains("speed 1.5"));
    }
}
