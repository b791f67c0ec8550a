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
<pre>apt-get install nodejs npm          # or bash .ci/setup
touch upper-hmi/web/package.json    # so that cargo runs upper-hmi/build.rs again
cargo build --release               # build.rs runs npm ci and npm run build</pre>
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

    /// GET `path` from [`serve`]: status, content type and body.
    fn get(path: &str) -> (StatusCode, String, Vec<u8>) {
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime");
        rt.block_on(async {
            let r = serve(path.parse().expect("uri")).await;
            let status = r.status();
            let ct = r
                .headers()
                .get(header::CONTENT_TYPE)
                .map(|v| v.to_str().unwrap_or("").to_string())
                .unwrap_or_default();
            let body = axum::body::to_bytes(r.into_body(), usize::MAX)
                .await
                .expect("body");
            (status, ct, body.to_vec())
        })
    }

    #[test]
    fn the_root_is_never_an_empty_page() {
        let (status, ct, body) = get("/");
        assert_eq!(status, StatusCode::OK);
        assert!(ct.starts_with("text/html"), "{ct}");
        let text = String::from_utf8(body).expect("utf-8");
        if BUILT_WITH_NODE {
            assert!(text.contains("/app.js"), "index.html loads the app");
            assert!(text.contains("id=\"btn-estop\""));
        } else {
            assert!(text.contains("built without Node.js"), "{text}");
            assert!(text.contains("apt-get install nodejs npm"));
        }
    }

    #[test]
    fn the_app_files_are_served_with_their_types() {
        if !BUILT_WITH_NODE {
            // Built without Node.js: only the page that says so exists.
            assert_eq!(get("/app.js").0, StatusCode::NOT_FOUND);
            return;
        }
        let (status, ct, body) = get("/app.js");
        assert_eq!(status, StatusCode::OK);
        assert!(ct.starts_with("text/javascript"), "{ct}");
        assert!(
            body.len() > 100_000,
            "the bundle holds three.js: {} bytes",
            body.len()
        );
        let (status, ct, _) = get("/app.css");
        assert_eq!(status, StatusCode::OK);
        assert!(ct.starts_with("text/css"), "{ct}");
    }

    #[test]
    fn unknown_paths_are_404_with_a_hint() {
        let (status, _, body) = get("/no-such-file.js");
        assert_eq!(status, StatusCode::NOT_FOUND);
        assert!(String::from_utf8_lossy(&body).contains("the console is at /"));
    }
}
