//! The HTTP side: the console page and its assets, `/ws` browser sessions, `/healthz`, `/metrics`, `/api/state`.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use futures::{SinkExt, StreamExt};
use proto::health::Health;
use proto::metrics::{Exposition, CONTENT_TYPE};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::console::{self, ConsoleMessage};
use crate::hub::{Counters, Hub};
use crate::link::Forward;
use crate::requests::BrowserId;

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
}

/// The console's routes.
pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/ws", get(ws))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/api/state", get(api_state))
        .fallback(crate::assets::serve)
        .with_state(state)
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
        None => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(serde_json::json!({
                "error": format!(
                    "no telemetry from master-pc yet ({}); try again when the link is up",
                    app.hub.link().detail
                )
            })),
        )
            .into_response(),
    }
}

async fn ws(State(app): State<AppState>, upgrade: WebSocketUpgrade) -> Response {
    upgrade
        .max_message_size(proto::hmi::MAX_LINE_BYTES)
        .on_upgrade(move |socket| browser_session(app, socket))
}

/// One browser: writes its outbox, reads its requests, until either side ends or shutdown.
async fn browser_session(app: AppState, socket: WebSocket) {
    let _done = app.done.clone();
    let (id, slot) = app.hub.attach();
    tracing::info!(browser = id, "browser connected");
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
                Ok(Message::Text(text)) => on_text(&app, id, text.as_str()).await,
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

/// Handles one text message from a browser.
async fn on_text(app: &AppState, browser: BrowserId, text: &str) {
    match console::parse_browser_text(text) {
        Ok(request) => {
            if let Err(mpsc::error::SendError(f)) =
                app.forward.send(Forward { browser, request }).await
            {
                // The link task stops only on shutdown; the request was never sent.
                app.hub.send_to(
                    browser,
                    &ConsoleMessage::Response(proto::hmi::Response::err(
                        Some(f.request.id),
                        proto::hmi::ErrorBody::new(
                            proto::hmi::ErrorCode::Unavailable,
                            "the request was not sent: upper-hmi is shutting down",
                        ),
                    )),
                );
            }
        }
        Err(response) => refuse(app, browser, response),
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
