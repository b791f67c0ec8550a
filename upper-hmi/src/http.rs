//! The HTTP side: routes, the login page, `/ws` browser sessions, `/healthz`, `/metrics`, `/api/state`.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode, Uri};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures::{SinkExt, StreamExt};
use proto::health::Health;
use proto::metrics::{Exposition, CONTENT_TYPE};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::api::{self, ApiError};
use crate::auth::{self, LoginLimiter, SessionInfo, Sessions};
use crate::console::{self, ConsoleMessage};
use crate::hub::{Counters, Hub};
use crate::link::Forward;
use crate::requests::{BrowserId, CommandAudit};
use crate::store::{AuditLog, Store};

/// The built-in login page (served by upper-hmi itself, not by the browser app).
const LOGIN_HTML: &str = include_str!("login.html");

/// WebSocket close code for "policy violation", used when a browser reads too slowly.
const CLOSE_TOO_SLOW: u16 = 1008;
/// WebSocket close code for "going away", used on shutdown.
const CLOSE_GOING_AWAY: u16 = 1001;

/// What every handler shares.
#[derive(Debug, Clone)]
pub struct AppState {
    /// Browsers, link state, telemetry, counters.
    pub hub: Arc<Hub>,
    /// Requests to the master link.
    pub forward: mpsc::Sender<Forward>,
    /// Fires on shutdown; browser sessions close on it.
    pub cancel: CancellationToken,
    /// Held by every browser session so shutdown waits for them.
    pub done: mpsc::Sender<()>,
    /// The address served, for `/healthz`.
    pub listen: SocketAddr,
    /// Users, sessions, records and the simulator.
    pub console: Arc<ConsoleState>,
}

/// What the console keeps besides the relay: who is logged in, what is stored, where the simulator is.
#[derive(Debug)]
pub struct ConsoleState {
    /// Users, audit log and programs.
    pub store: Store,
    /// The audit log's writer.
    pub audit: AuditLog,
    /// Logged-in browsers.
    pub sessions: Sessions,
    /// Failed logins per address.
    pub limiter: LoginLimiter,
    /// drive-sim's control API, when the bus is simulated.
    pub sim_url: Option<String>,
}

/// The console's routes.
pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/index.html", get(index))
        .route("/login", get(login_page))
        .route("/api/login", post(api::login))
        .route("/api/logout", post(api::logout))
        .route("/api/me", get(api::me))
        .route("/api/audit", get(api::audit_log))
        .route("/api/users", get(api::users).post(api::create_user))
        .route(
            "/api/users/{name}",
            axum::routing::put(api::update_user).delete(api::delete_user),
        )
        .route("/api/programs", get(crate::programs::list))
        .route(
            "/api/programs/{name}",
            get(crate::programs::get)
                .put(crate::programs::put)
                .delete(crate::programs::delete),
        )
        .route("/api/sim", get(crate::sim::info))
        .route("/api/sim/state", get(crate::sim::state))
        .route("/api/sim/force", post(crate::sim::force))
        .route("/api/sim/obstacles", post(crate::sim::add_obstacle))
        .route(
            "/api/sim/obstacles/{id}",
            axum::routing::delete(crate::sim::remove_obstacle),
        )
        .route(
            "/api/sim/faults",
            post(crate::sim::add_fault).delete(crate::sim::clear_faults),
        )
        .route("/api/sim/payload", post(crate::sim::payload))
        .route("/api/urdf", get(crate::builder::urdf))
        .route("/api/catalog", get(crate::builder::catalog))
        .route("/api/assemblies", get(crate::builder::assemblies))
        .route("/api/builder/check", post(crate::builder::check))
        .route("/api/builder/fk", post(crate::builder::fk))
        .route("/api/builder/ik", post(crate::builder::ik))
        .route("/api/builder/urdf", post(crate::builder::builder_urdf))
        .route("/api/builder/export", post(crate::builder::export))
        .route("/ws", get(ws))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/api/state", get(api_state))
        .fallback(crate::assets::serve)
        .with_state(state)
}

/// The console page for a logged-in browser; anyone else is sent to `/login`.
async fn index(State(app): State<AppState>, headers: HeaderMap, uri: Uri) -> Response {
    match api::session(&app, &headers) {
        Ok(_) => crate::assets::serve(uri).await,
        Err(_) => Redirect::to("/login").into_response(),
    }
}

async fn login_page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        LOGIN_HTML,
    )
        .into_response()
}

/// Whether the request's `Origin` names the host it was sent to (a page of this console).
fn same_origin(headers: &HeaderMap) -> Result<(), String> {
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .ok_or("the request has no Host header")?;
    let origin = headers
        .get(header::ORIGIN)
        .and_then(|h| h.to_str().ok())
        .ok_or("the WebSocket request has no Origin header; a browser sends one, a script must send Origin: http://<the console's host:port>")?;
    let origin_host = origin
        .strip_prefix("http://")
        .or_else(|| origin.strip_prefix("https://"))
        .unwrap_or("");
    if origin_host.eq_ignore_ascii_case(host) {
        Ok(())
    } else {
        Err(format!(
            "Origin {origin} is not this console (Host {host}); open the console's own page to connect"
        ))
    }
}

async fn healthz(State(app): State<AppState>) -> Response {
    let link = app.hub.link();
    let health = Health {
        service: "upper-hmi".to_string(),
        status: "ok".to_string(),
        detail: format!(
            "listening on {}; {} browser(s); master link {}: {}",
            app.listen,
            app.hub.browser_count(),
            if link.connected { "up" } else { "down" },
            link.detail
        ),
    };
    (StatusCode::OK, Json(health)).into_response()
}

async fn metrics(State(app): State<AppState>) -> Response {
    let c = &app.hub.counters;
    let link = app.hub.link();
    let mut e = Exposition::new();
    e.gauge(
        "modarm_hmi_browsers",
        "Browser WebSocket sessions connected now.",
        app.hub.browser_count() as f64,
    )
    .counter(
        "modarm_hmi_browsers_opened_total",
        "Browser WebSocket sessions opened.",
        Counters::get(&c.browsers_opened),
    )
    .counter(
        "modarm_hmi_browsers_too_slow_total",
        "Browser sessions closed because they fell too far behind.",
        Counters::get(&c.browsers_too_slow),
    )
    .counter(
        "modarm_hmi_messages_to_browsers_total",
        "Messages relayed to browsers (all kinds, all browsers).",
        Counters::get(&c.messages_to_browsers),
    )
    .counter(
        "modarm_hmi_telemetry_stale_dropped_total",
        "Telemetry samples a slow browser skipped because a newer one replaced them.",
        Counters::get(&c.telemetry_stale_dropped),
    )
    .counter(
        "modarm_hmi_telemetry_decimated_total",
        "Telemetry samples not sent to browsers to keep to --telemetry-hz.",
        Counters::get(&c.telemetry_decimated),
    )
    .counter(
        "modarm_hmi_requests_forwarded_total",
        "Browser requests forwarded to master-pc.",
        Counters::get(&c.requests_forwarded),
    )
    .counter(
        "modarm_hmi_responses_relayed_total",
        "master-pc responses routed back to their browser.",
        Counters::get(&c.responses_relayed),
    )
    .counter(
        "modarm_hmi_requests_unavailable_total",
        "Requests answered unavailable because the master link was down or dropped.",
        Counters::get(&c.requests_unavailable),
    )
    .counter(
        "modarm_hmi_browser_bad_requests_total",
        "Browser messages refused as malformed.",
        Counters::get(&c.browser_bad_requests),
    )
    .counter(
        "modarm_hmi_master_bad_lines_total",
        "Lines from master-pc that could not be read or routed.",
        Counters::get(&c.master_bad_lines),
    )
    .gauge(
        "modarm_hmi_link_up",
        "1 while the link to master-pc is welcomed and up.",
        if link.connected { 1.0 } else { 0.0 },
    )
    .counter(
        "modarm_hmi_link_attempts_total",
        "Connection attempts to master-pc.",
        Counters::get(&c.link_attempts),
    )
    .counter(
        "modarm_hmi_link_reconnects_total",
        "Times the link to master-pc came back after being up.",
        Counters::get(&c.link_reconnects),
    )
    .counter(
        "modarm_hmi_link_losses_total",
        "Times the link to master-pc dropped.",
        Counters::get(&c.link_losses),
    );
    ([(header::CONTENT_TYPE, CONTENT_TYPE)], e.finish()).into_response()
}

async fn api_state(State(app): State<AppState>) -> Response {
    match app.hub.latest_telemetry() {
        Some(t) => (
            [(header::CONTENT_TYPE, "application/json")],
            t.as_str().to_string(),
        )
            .into_response(),
        None => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "unavailable",
            format!(
                "no telemetry from master-pc yet ({}); try again when the link is up",
                app.hub.link().detail
            ),
        )
        .into_response(),
    }
}

async fn ws(
    State(app): State<AppState>,
    headers: HeaderMap,
    upgrade: WebSocketUpgrade,
) -> Response {
    let Some(token) = api::token(&headers).map(str::to_string) else {
        return ApiError::unauthorized().into_response();
    };
    let Ok(who) = api::session(&app, &headers) else {
        return ApiError::unauthorized().into_response();
    };
    if let Err(why) = same_origin(&headers) {
        tracing::warn!(user = %who.user, "WebSocket refused: {why}");
        return ApiError::new(StatusCode::FORBIDDEN, "forbidden", why).into_response();
    }
    upgrade
        .max_message_size(proto::hmi::MAX_LINE_BYTES)
        .on_upgrade(move |socket| browser_session(app, socket, token, who))
}

/// One browser: writes its outbox, reads its requests, until either side ends or shutdown.
async fn browser_session(app: AppState, socket: WebSocket, token: String, who: SessionInfo) {
    let _done = app.done.clone();
    let (id, slot) = app.hub.attach(Some(&who));
    tracing::info!(browser = id, user = %who.user, role = who.role.as_str(), "browser connected");
    let (mut sink, mut stream) = socket.split();

    let writer = async {
        loop {
            while let Some(text) = slot.pop() {
                if sink.send(Message::Text(text)).await.is_err() {
                    return "the browser went away";
                }
            }
            if slot.is_overflowed() {
                Counters::bump(&app.hub.counters.browsers_too_slow);
                let _ = sink
                    .send(Message::Close(Some(CloseFrame {
                        code: CLOSE_TOO_SLOW,
                        reason: "browser too slow: messages were lost; reconnect".into(),
                    })))
                    .await;
                return "the browser was too slow";
            }
            tokio::select! {
                _ = slot.ready() => {}
                _ = app.cancel.cancelled() => {
                    let _ = sink
                        .send(Message::Close(Some(CloseFrame {
                            code: CLOSE_GOING_AWAY,
                            reason: "upper-hmi is shutting down".into(),
                        })))
                        .await;
                    return "upper-hmi is shutting down";
                }
            }
        }
    };

    let reader = async {
        while let Some(msg) = stream.next().await {
            match msg {
                Ok(Message::Text(text)) => on_text(&app, id, &token, text.as_str()).await,
                Ok(Message::Binary(_)) => {
                    refuse(&app, id, console::binary_refused());
                }
                Ok(Message::Close(_)) => return "the browser closed the session",
                Ok(Message::Ping(_) | Message::Pong(_)) => {}
                Err(_) => return "the browser's connection failed",
            }
        }
        "the browser closed the connection"
    };

    let why = tokio::select! {
        w = writer => w,
        r = reader => r,
    };
    app.hub.detach(id);
    tracing::info!(browser = id, "browser session ended: {why}");
}

/// Handles one text message from a browser logged in with `token`.
async fn on_text(app: &AppState, browser: BrowserId, token: &str, text: &str) {
    // The session is looked up for every request, so that a logout, a deleted
    // user or a changed role takes effect on sockets already open.
    let who = app.console.sessions.get(token, std::time::Instant::now());
    match console::parse_browser_text(text) {
        Ok(request) => {
            let ticket = CommandAudit {
                user: who
                    .as_ref()
                    .map(|w| w.user.clone())
                    .unwrap_or_else(|| "(session ended)".to_string()),
                time: api::now_s(),
                op: request.op.clone(),
                args: request.args.clone(),
            };
            let refusal = match &who {
                None => Some(
                    "your session has ended (logged out, expired or the user was removed); log in again at /login".to_string(),
                ),
                Some(w) if !w.role.can_operate() && !auth::viewer_may_send(&request.op) => Some(format!(
                    "{} is a viewer: {} changes the arm's state and needs an operator; only {} and estop are open to viewers",
                    w.user,
                    request.op,
                    auth::READ_ONLY_OPS.join(", ")
                )),
                Some(_) => None,
            };
            if let Some(message) = refusal {
                let r = proto::hmi::Response::err(
                    Some(request.id),
                    proto::hmi::ErrorBody::new(proto::hmi::ErrorCode::Unauthorized, message),
                );
                app.hub.settle(Some(ticket), &r);
                refuse(app, browser, r);
                return;
            }
            if let Err(mpsc::error::SendError(f)) = app
                .forward
                .send(Forward {
                    browser,
                    request,
                    audit: Some(ticket),
                })
                .await
            {
                // The link task stops only on shutdown; the request was never sent.
                let r = proto::hmi::Response::err(
                    Some(f.request.id),
                    proto::hmi::ErrorBody::new(
                        proto::hmi::ErrorCode::Unavailable,
                        "the request was not sent: upper-hmi is shutting down",
                    ),
                );
                app.hub.settle(f.audit, &r);
                app.hub.send_to(browser, &ConsoleMessage::Response(r));
            }
        }
        Err(response) => {
            if let Some(w) = &who {
                app.hub.settle(
                    Some(CommandAudit {
                        user: w.user.clone(),
                        time: api::now_s(),
                        op: "(malformed)".into(),
                        args: serde_json::Value::String(text.chars().take(512).collect()),
                    }),
                    &response,
                );
            }
            refuse(app, browser, response)
        }
    }
}

fn refuse(app: &AppState, browser: BrowserId, response: proto::hmi::Response) {
    Counters::bump(&app.hub.counters.browser_bad_requests);
    if let Some(e) = &response.error {
        tracing::info!(browser, id = ?response.id, code = ?e.code, "browser message refused: {}", e.message);
    }
    app.hub
        .send_to(browser, &ConsoleMessage::Response(response));
}
