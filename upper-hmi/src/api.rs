//! The console's JSON HTTP API under `/api`: login, sessions, and the role checks every endpoint shares.
//!
//! Every error is `{"error":{"code":…,"message":…}}` with a message that says
//! what to do; docs/console.md lists every endpoint.

use std::net::SocketAddr;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{ConnectInfo, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::de::DeserializeOwned;
use serde::Deserialize;
use serde_json::{json, Value};

use crate::auth::{self, ConsoleRole, SessionInfo};
use crate::http::AppState;
use crate::store::{now_ms, AuditEntry, StoreError};

/// An API error: the HTTP status, a code from a closed set and a message a person can act on.
#[derive(Debug)]
pub struct ApiError {
    /// The HTTP status.
    pub status: StatusCode,
    /// `bad_request`, `unauthorized`, `forbidden`, `not_found`, `conflict`, `rate_limited`,
    /// `unavailable`, `internal`, or a simulator's own code.
    pub code: &'static str,
    /// What went wrong and what to do.
    pub message: String,
    /// Seconds to wait, for a 429.
    pub retry_after: Option<u64>,
}

impl ApiError {
    /// An error with `status`, `code` and `message`.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            retry_after: None,
        }
    }

    /// A 400 `bad_request`.
    pub fn bad_request(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }

    /// A 404 `not_found`.
    pub fn not_found(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    /// A 401: no valid session.
    pub fn unauthorized() -> ApiError {
        ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "not logged in or the session has expired; log in with POST /api/login or at /login",
        )
    }

    /// A 403: logged in, but the role does not allow it.
    pub fn forbidden(who: &SessionInfo, needs: &str) -> ApiError {
        ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            format!(
                "{} is logged in as {}; this needs {needs}: ask an administrator",
                who.user,
                who.role.as_str()
            ),
        )
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> ApiError {
        let (status, code) = match &e {
            StoreError::NoUser(_) | StoreError::NoProgram(_) => {
                (StatusCode::NOT_FOUND, "not_found")
            }
            StoreError::UserExists(_) | StoreError::LastAdmin(_) => {
                (StatusCode::CONFLICT, "conflict")
            }
            StoreError::Open { .. } | StoreError::Sql(_) => {
                tracing::error!("{e}");
                (StatusCode::INTERNAL_SERVER_ERROR, "internal")
            }
        };
        ApiError::new(status, code, e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (
            self.status,
            Json(json!({"error": {"code": self.code, "message": self.message}})),
        )
            .into_response();
        if let Some(s) = self.retry_after {
            r.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        r
    }
}

/// Reads a JSON body into `T`, or says what is wrong with it.
pub fn body<T: DeserializeOwned>(bytes: &Bytes, shape: &str) -> Result<T, ApiError> {
    serde_json::from_slice(bytes)
        .map_err(|e| ApiError::bad_request(format!("the body is not valid: {e}; send {shape}")))
}

/// The session token in the request's cookies.
pub fn token(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find_map(auth::token_from_cookies)
}

/// The logged-in user, or 401.
pub fn session(app: &AppState, headers: &HeaderMap) -> Result<SessionInfo, ApiError> {
    token(headers)
        .and_then(|t| app.console.sessions.get(t, Instant::now()))
        .ok_or_else(ApiError::unauthorized)
}

/// The logged-in user if an operator or administrator, else 401/403.
pub fn operator(app: &AppState, headers: &HeaderMap) -> Result<SessionInfo, ApiError> {
    let who = session(app, headers)?;
    if who.role.can_operate() {
        Ok(who)
    } else {
        Err(ApiError::forbidden(&who, "the operator or admin role"))
    }
}

/// The logged-in user if an administrator, else 401/403.
pub fn admin(app: &AppState, headers: &HeaderMap) -> Result<SessionInfo, ApiError> {
    let who = session(app, headers)?;
    if who.role == ConsoleRole::Admin {
        Ok(who)
    } else {
        Err(ApiError::forbidden(&who, "the admin role"))
    }
}

/// Now as Unix seconds, for audit entries.
pub fn now_s() -> f64 {
    now_ms() as f64 / 1000.0
}

/// Writes an audit entry that is not a command.
pub fn audit(
    app: &AppState,
    user: Option<&str>,
    kind: &str,
    args: Option<Value>,
    outcome: Result<(), String>,
) {
    let ok = outcome.is_ok();
    app.console.audit.record(AuditEntry {
        id: None,
        time: now_s(),
        user: user.map(str::to_string),
        kind: kind.to_string(),
        op: None,
        args,
        outcome: outcome.err().unwrap_or_else(|| "ok".to_string()),
        ok,
    });
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LoginBody {
    user: String,
    password: String,
}

/// The one message for a wrong user and a wrong password, so that neither is revealed.
const WRONG_LOGIN: &str = "wrong user name or password; check both and try again";

/// `POST /api/login`.
pub async fn login(
    State(app): State<AppState>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    let ip = peer.ip();
    if let Err(wait) = app.console.limiter.check(ip, Instant::now()) {
        let secs = wait.as_secs().max(1);
        let mut e = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "rate_limited",
            format!(
                "too many failed logins from {ip}: {} within {} s; wait {secs} s and try again",
                auth::RATE_LIMIT,
                auth::RATE_WINDOW.as_secs()
            ),
        );
        e.retry_after = Some(secs);
        return Err(e);
    }
    let LoginBody { user, password } = body(&bytes, r#"{"user":"…","password":"…"}"#)?;
    let store = app.console.store.clone();
    let name = user.clone();
    let found = tokio::task::spawn_blocking(move || -> Result<Option<ConsoleRole>, StoreError> {
        let creds = store.credentials(&name)?;
        // A wrong user name costs the same argon2 work as a wrong password.
        let hash = creds
            .as_ref()
            .map(|c| c.password_hash.clone())
            .unwrap_or_else(|| auth::decoy_hash().to_string());
        let matches =
            password.len() <= auth::MAX_PASSWORD && auth::verify_password(&password, &hash);
        Ok(creds.filter(|_| matches).map(|c| c.role))
    })
    .await
    .map_err(|e| {
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            format!("login failed: {e}; try again"),
        )
    })??;
    let Some(role) = found else {
        app.console.limiter.fail(ip, Instant::now());
        tracing::info!(%ip, user = %user, "login refused");
        audit(
            &app,
            None,
            "login_failed",
            Some(json!({"user": user, "from": ip.to_string()})),
            Err(WRONG_LOGIN.to_string()),
        );
        return Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            WRONG_LOGIN,
        ));
    };
    app.console.limiter.succeed(ip);
    let token = app.console.sessions.open(
        SessionInfo {
            user: user.clone(),
            role,
        },
        Instant::now(),
    );
    tracing::info!(%ip, user = %user, role = role.as_str(), "logged in");
    audit(
        &app,
        Some(&user),
        "login",
        Some(json!({"from": ip.to_string()})),
        Ok(()),
    );
    let mut r = Json(json!({"user": user, "role": role})).into_response();
    r.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&auth::set_cookie(&token)).expect("a hex token is a valid header"),
    );
    Ok(r)
}

/// `POST /api/logout`: ends the session (if any) and deletes the cookie.
pub async fn logout(State(app): State<AppState>, headers: HeaderMap) -> Response {
    if let Some(who) = token(&headers).and_then(|t| app.console.sessions.close(t)) {
        tracing::info!(user = %who.user, "logged out");
        audit(&app, Some(&who.user), "logout", None, Ok(()));
    }
    let mut r = Json(json!({"logged_out": true})).into_response();
    r.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&auth::clear_cookie()).expect("a valid header"),
    );
    r
}

/// `GET /api/me`.
pub async fn me(State(app): State<AppState>, headers: HeaderMap) -> Result<Response, ApiError> {
    let who = session(&app, &headers)?;
    Ok(Json(json!({"user": who.user, "role": who.role})).into_response())
}

/// The query of `GET /api/audit`.
#[derive(Debug, Deserialize)]
pub struct AuditQuery {
    /// How many entries, newest first (default 100).
    pub limit: Option<usize>,
}

/// Most audit entries one `GET /api/audit` returns.
pub const AUDIT_MAX: usize = 1000;

/// `GET /api/audit?limit=N` (any logged-in role): the newest entries first.
pub async fn audit_log(
    State(app): State<AppState>,
    headers: HeaderMap,
    query: Result<axum::extract::Query<AuditQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    session(&app, &headers)?;
    let axum::extract::Query(q) = query.map_err(|e| {
        ApiError::bad_request(format!(
            "{e}; use /api/audit?limit=N with N from 1 to {AUDIT_MAX}"
        ))
    })?;
    let limit = q.limit.unwrap_or(100);
    if !(1..=AUDIT_MAX).contains(&limit) {
        return Err(ApiError::bad_request(format!(
            "limit {limit} is out of range; use 1 to {AUDIT_MAX}"
        )));
    }
    let entries = app.console.store.audit(limit)?;
    Ok(Json(json!({"entries": entries})).into_response())
}

/// `GET /api/users` (admin).
pub async fn users(State(app): State<AppState>, headers: HeaderMap) -> Result<Response, ApiError> {
    admin(&app, &headers)?;
    Ok(Json(json!({"users": app.console.store.users()?})).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NewUser {
    user: String,
    password: String,
    role: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct UserChange {
    role: Option<String>,
    password: Option<String>,
}

fn role_arg(role: &str) -> Result<ConsoleRole, ApiError> {
    ConsoleRole::parse(role).ok_or_else(|| {
        ApiError::bad_request(format!(
            "role {role:?} is not a console role; use admin, operator or viewer"
        ))
    })
}

fn checked(r: Result<(), String>) -> Result<(), ApiError> {
    r.map_err(ApiError::bad_request)
}

async fn hash_off_thread(password: String) -> Result<String, ApiError> {
    tokio::task::spawn_blocking(move || auth::hash_password(&password))
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                format!("hashing the password failed: {e}; try again"),
            )
        })
}

/// `POST /api/users {"user","password","role"}` (admin) → 201.
pub async fn create_user(
    State(app): State<AppState>,
    headers: HeaderMap,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    let who = admin(&app, &headers)?;
    let NewUser {
        user,
        password,
        role,
    } = body(
        &bytes,
        r#"{"user":"…","password":"…","role":"admin|operator|viewer"}"#,
    )?;
    checked(auth::check_user_name(&user))?;
    checked(auth::check_password(&password))?;
    let role = role_arg(&role)?;
    let hash = hash_off_thread(password).await?;
    let result = app.console.store.create_user(&user, role, &hash);
    audit(
        &app,
        Some(&who.user),
        "user_created",
        Some(json!({"user": user, "role": role})),
        result.as_ref().map(|_| ()).map_err(|e| e.to_string()),
    );
    let info = result?;
    tracing::info!(by = %who.user, user = %user, role = role.as_str(), "user created");
    Ok((StatusCode::CREATED, Json(info)).into_response())
}

/// `PUT /api/users/{name} {"role"?, "password"?}` (admin).
pub async fn update_user(
    State(app): State<AppState>,
    headers: HeaderMap,
    axum::extract::Path(name): axum::extract::Path<String>,
    bytes: Bytes,
) -> Result<Response, ApiError> {
    let who = admin(&app, &headers)?;
    let UserChange { role, password } = body(
        &bytes,
        r#"{"role":"admin|operator|viewer"} and/or {"password":"…"}"#,
    )?;
    if role.is_none() && password.is_none() {
        return Err(ApiError::bad_request(
            r#"nothing to change; send {"role":"…"} and/or {"password":"…"}"#,
        ));
    }
    let role = role.as_deref().map(role_arg).transpose()?;
    if let Some(p) = &password {
        checked(auth::check_password(p))?;
    }
    let changed_password = password.is_some();
    let hash = match password {
        Some(p) => Some(hash_off_thread(p).await?),
        None => None,
    };
    let result = app.console.store.update_user(&name, role, hash.as_deref());
    audit(
        &app,
        Some(&who.user),
        "user_changed",
        Some(json!({"user": name, "role": role, "password_changed": changed_password})),
        result.as_ref().map(|_| ()).map_err(|e| e.to_string()),
    );
    let info = result?;
    app.console.sessions.set_role(&name, info.role);
    if changed_password && name != who.user {
        // A new password ends the user's other sessions (not the admin's own).
        app.console.sessions.close_user(&name);
    }
    Ok(Json(info).into_response())
}

/// `DELETE /api/users/{name}` (admin); never the last administrator.
pub async fn delete_user(
    State(app): State<AppState>,
    headers: HeaderMap,
    axum::extract::Path(name): axum::extract::Path<String>,
) -> Result<Response, ApiError> {
    let who = admin(&app, &headers)?;
    let result = app.console.store.delete_user(&name);
    audit(
        &app,
        Some(&who.user),
        "user_deleted",
        Some(json!({"user": name})),
        result.as_ref().map(|_| ()).map_err(|e| e.to_string()),
    );
    result?;
    app.console.sessions.close_user(&name);
    Ok(Json(json!({"deleted": name})).into_response())
}
