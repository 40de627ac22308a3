//! The operator's page (`GET /`): one HTML file, one style sheet and six small ES modules,
//! embedded in the binary as they are in `src/api/web/` (no CDN, no build step, no dependency). The page uses
//! only the public API and its event stream, so it is one more client of the daemon, with no
//! route of its own beyond these files.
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

/// The page's files: path, media type, body. The script is six ES modules, one per panel
/// (`main.js` imports the rest); a browser loads them as they are, with no bundler.
pub const FILES: [(&str, &str, &str); 8] = [
    (
        "/",
        "text/html; charset=utf-8",
        include_str!("web/index.html"),
    ),
    (
        "/ui/style.css",
        "text/css; charset=utf-8",
        include_str!("web/style.css"),
    ),
    ("/ui/main.js", JS, include_str!("web/main.js")),
    ("/ui/api.js", JS, include_str!("web/api.js")),
    ("/ui/stage.js", JS, include_str!("web/stage.js")),
    ("/ui/live.js", JS, include_str!("web/live.js")),
    ("/ui/optics.js", JS, include_str!("web/optics.js")),
    ("/ui/sweeps.js", JS, include_str!("web/sweeps.js")),
];

const JS: &str = "text/javascript; charset=utf-8";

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

/// The page's files, each at its path.
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    FILES
        .iter()
        .fold(Router::new(), |router, &(path, mime, body)| {
            router.route(path, get(move || async move { asset(mime, body) }))
        })
}

/// The page's weight (bytes, uncompressed): all its files.
pub const PAGE_BYTES: usize = {
    let mut total = 0;
    let mut i = 0;
    while i < FILES.len() {
        total += FILES[i].2.len();
        i += 1;
    }
    total
};
