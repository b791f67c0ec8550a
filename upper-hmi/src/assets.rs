//! The browser app's files, built into the binary so the console runs from anywhere.
//!
//! [`serve`] answers every GET that no other route took: a known asset, or 404.

use axum::http::{header, StatusCode, Uri};
use axum::response::{IntoResponse, Response};

const INDEX_HTML: &str = include_str!("../web/index.html");
const APP_JS: &str = include_str!("../web/app.js");
const STYLE_CSS: &str = include_str!("../web/style.css");

/// The asset at `uri`'s path, or a 404 that says where the console is.
pub async fn serve(uri: Uri) -> Response {
    let (content_type, body) = match uri.path() {
        "/" | "/index.html" => ("text/html; charset=utf-8", INDEX_HTML),
        "/app.js" => ("text/javascript; charset=utf-8", APP_JS),
        "/style.css" => ("text/css; charset=utf-8", STYLE_CSS),
        _ => {
            return (
                StatusCode::NOT_FOUND,
                "no such page; the console is at /, its WebSocket at /ws\n",
            )
                .into_response()
        }
    };
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}
