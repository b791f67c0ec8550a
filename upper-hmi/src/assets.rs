//! The browser app's files, built into the binary so the console runs from anywhere.
//!
//! `build.rs` builds `web/` with npm into `web/dist` and lists its files in
//! `OUT_DIR/assets.rs`; [`serve`] answers every GET that no other route took
//! with one of them, or 404. A binary built without Node.js serves, at `/`, a
//! page that says so and how to fix it.

use axum::http::{header, StatusCode, Uri};
use axum::response::{IntoResponse, Response};

mod built {
    include!(concat!(env!("OUT_DIR"), "/assets.rs"));
}

/// Whether the browser app was built (Node.js was there) and is embedded.
pub const BUILT_WITH_NODE: bool = built::BUILT_WITH_NODE;

/// The page served at `/` by a binary built without Node.js.
const NO_NODE_PAGE: &str = r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>modarm console: not built</title>
<style>body{font-family:system-ui,sans-serif;max-width:44rem;margin:3rem auto;padding:0 1rem;color:#1e1e1e;background:#e6e6e6}
code,pre{background:#f4f4f4;border:1px solid #b8b8b8;padding:0.1rem 0.3rem}pre{padding:0.6rem}</style></head>
<body><h1 id="no-node">The console was built without Node.js</h1>
<p>This modarm binary has no browser app: when it was compiled, <code>npm</code> was not found,
so <code>upper-hmi/web</code> (the console's JavaScript, built with npm) could not be built.
The arm is not affected: master-pc, motion-ctrl and the drives run as usual, and the
WebSocket at <code>/ws</code> works.</p>
<p>To get the console, install Node.js and npm and build again:</p>
<pre>apt-get install nodejs npm     # or bash .ci/setup
cargo build --release          # upper-hmi/build.rs runs npm ci and npm run build</pre>
<p>Or build the app by hand with <code>npm ci &amp;&amp; npm run build</code> in <code>upper-hmi/web</code>;
a later <code>cargo build</code> embeds <code>upper-hmi/web/dist</code> even where npm is missing.</p>
</body></html>
"#;

/// The embedded file for a URL path, with its content type.
pub fn lookup(path: &str) -> Option<(&'static str, &'static [u8])> {
    let path = if path == "/" { "/index.html" } else { path };
    built::FILES
        .iter()
        .find(|(p, _, _)| *p == path)
        .map(|(_, ct, body)| (*ct, *body))
}

/// The asset at `uri`'s path, or a 404 that says where the console is.
pub async fn serve(uri: Uri) -> Response {
    let path = uri.path();
    if let Some((content_type, body)) = lookup(path) {
        return (
            [
                (header::CONTENT_TYPE, content_type),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            body,
        )
            .into_response();
    }
    if !BUILT_WITH_NODE && (path == "/" || path == "/index.html") {
        return (
            [
                (header::CONTENT_TYPE, "text/html; charset=utf-8"),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            NO_NODE_PAGE,
        )
            .into_response();
    }
    (
        StatusCode::NOT_FOUND,
        "no such page; the console is at /, its WebSocket at /ws\n",
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_root_is_never_empty() {
        if BUILT_WITH_NODE {
            let (ct, body) = lookup("/").expect("index.html is embedded");
            assert!(ct.starts_with("text/html"));
            let text = std::str::from_utf8(body).expect("utf-8");
            assert!(text.contains("/app.js"), "index.html loads the app");
            assert!(lookup("/app.js").is_some_and(|(_, b)| !b.is_empty()));
            assert!(lookup("/app.css").is_some());
        } else {
            assert!(NO_NODE_PAGE.contains("built without Node.js"));
        }
        assert!(lookup("/no-such-file.js").is_none());
    }
}
