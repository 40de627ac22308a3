//! The operator's page (`GET /`): one HTML file, one script and one style sheet, embedded in
//! the binary as they are in `src/api/web/` (no CDN, no build step, no dependency). The page uses
//! only the public API and its event stream, so it is one more client of the daemon, with no
//! route of its own beyond these three files.
//!
//! The page can move motors, so it must never be usable from another site: besides the API's own
//! guards (a request from another origin may change nothing, [`super::guard::site`]), it refuses
//! to be framed (`frame-ancestors 'none'`, `X-Frame-Options: DENY`: no clickjacking through an
//! invisible frame of it), and its content security policy lets it load and call nothing but
//! this daemon.

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

const INDEX: &str = include_str!("web/index.html");
const SCRIPT: &str = include_str!("web/app.js");
const STYLE: &str = include_str!("web/style.css");

/// Everything the page may load or call: this daemon, and nothing inline.
const POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
    img-src 'self' blob: data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; \
    form-action 'none'";

fn asset(mime: &'static str, body: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, mime),
            (header::CONTENT_SECURITY_POLICY, POLICY),
            (header::X_FRAME_OPTIONS, "DENY"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::REFERRER_POLICY, "no-referrer"),
            // The page is small and changes with the binary: always asked again.
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
}

/// The page's three files, at `/`, `/ui/app.js` and `/ui/style.css`.
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX) }),
        )
        .route(
            "/ui/app.js",
            get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }),
        )
        .route(
            "/ui/style.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE) }),
        )
}

/// The page's weight (bytes, uncompressed): its three files.
pub const PAGE_BYTES: usize = INDEX.len() + SCRIPT.len() + STYLE.len();
