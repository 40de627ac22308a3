//! The layers every request passes, outermost first:
//!
//! 1. [`problems`]: any error answered without a problem document (axum's own 404, 405, 413,
//!    a bad query string) gets one, so every 4xx and 5xx is `application/problem+json`.
//! 2. [`site`]: the request must name this daemon (`Host`, against DNS rebinding) and, when it
//!    changes anything, come from no other site (`Origin`, `Sec-Fetch-Site`): a web page the
//!    operator happens to visit can never move the motors (SYSTEM.md "Security by default").
//! 3. [`auth`] (per route): the bearer token on mutating calls when one is configured, except
//!    the stop routes, which anyone may call.
//! 4. [`lease`] (per route): motion while another client holds the lease is refused.
//! 5. [`timeout`] (per route, not for streams): a request that does not finish in time is
//!    answered 503 and dropped.
//!
//! Which routes get 3 to 5 is decided by the route table's flags ([`super::routes::Route`]),
//! which also write the OpenAPI document.

use super::error::{ApiError, PROBLEM_JSON};
use super::state::AppState;
use crate::acquisition::metrics::Metrics;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::time::Duration;

/// The header that carries the motion lease's id.
pub const LEASE_HEADER: &str = "motion-lease";

/// How long a request that is not a stream may take.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

fn is_read(m: &Method) -> bool {
    matches!(*m, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// Layer 1: errors without a body of their own get a problem document.
pub async fn problems(req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    let status = resp.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return resp;
    }
    let is_problem = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(PROBLEM_JSON.as_bytes()));
    if is_problem {
        return resp;
    }
    let (parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 4096).await.unwrap_or_default();
    let detail = String::from_utf8_lossy(&text).trim().to_string();
    let (kind, title, default) = match status {
        StatusCode::NOT_FOUND => ("not-found", "No such resource", "no route has this path"),
        StatusCode::METHOD_NOT_ALLOWED => (
            "method-not-allowed",
            "The method is not allowed here",
            "see GET /v1/openapi.json for this path's methods",
        ),
        StatusCode::PAYLOAD_TOO_LARGE => (
            "body-too-large",
            "The request body is too large",
            "the body is over the limit",
        ),
        s if s.is_server_error() => ("internal", "The daemon failed", "see the daemon's log"),
        _ => (
            "bad-request",
            "The request is not valid",
            "the request is not valid",
        ),
    };
    let detail = if detail.is_empty() || status.is_server_error() {
        default.to_string()
    } else {
        detail
    };
    let mut p = ApiError::problem(status.as_u16(), kind, title, detail).into_response();
    // Keep what the original answer said about the method (Allow) and the like.
    for (name, value) in parts.headers.iter() {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            p.headers_mut().insert(name.clone(), value.clone());
        }
    }
    p
}

fn forbidden(field: &str, detail: impl Into<String>) -> Response {
    ApiError::problem(
        403,
        "forbidden-origin",
        "Refused from where it came",
        detail,
    )
    .with_field(field)
    .into_response()
}

/// Layer 2: counts the request, then checks that it names this daemon and, for anything that
/// changes state, that no other site sent it.
pub async fn site(State(st): State<AppState>, req: Request, next: Next) -> Response {
    Metrics::inc(&st.acq.metrics().http_requests);
    let hosts = &st.security.hosts;
    let h = req.headers();
    let host = h.get(header::HOST).and_then(|v| v.to_str().ok());
    match host {
        Some(host) if hosts.allows(host) => {}
        Some(host) => {
            return forbidden(
                "Host",
                format!("{host:?} does not name this daemon (add it to http.allowed_hosts)"),
            )
        }
        None => return forbidden("Host", "the request names no host"),
    }
    if !is_read(req.method()) {
        if let Some(origin) = h.get(header::ORIGIN) {
            let authority = origin
                .to_str()
                .ok()
                .and_then(|o| o.strip_prefix("http://").or(o.strip_prefix("https://")));
            if !authority.is_some_and(|a| hosts.allows(a)) {
                return forbidden(
                    "Origin",
                    format!("a page of {origin:?} may not change anything here"),
                );
            }
        }
        if h.get("sec-fetch-site").is_some_and(|v| v == "cross-site") {
            return forbidden(
                "Sec-Fetch-Site",
                "a page of another site may not change anything here",
            );
        }
    }
    next.run(req).await
}

/// Equal in time whatever the bytes (a comparison that stops at the first difference tells a
/// timing attacker how much of a guess was right); only the length, which is not the secret,
/// decides early.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// The token an `Authorization` header presents, the scheme matched case-insensitively
/// (RFC 9110 11.1).
fn bearer(h: &HeaderMap) -> Option<&[u8]> {
    let v = h.get(header::AUTHORIZATION)?.as_bytes();
    let (scheme, rest) = v.split_at(v.iter().position(|b| *b == b' ')?);
    scheme
        .eq_ignore_ascii_case(b"bearer")
        .then(|| rest.trim_ascii())
}

/// Layer 3: mutating calls present the configured bearer token.
pub async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Response {
    if let (Some(token), false) = (&st.security.token, is_read(req.method())) {
        let ok = bearer(req.headers()).is_some_and(|t| same(t, token.as_bytes()));
        if !ok {
            let mut r = ApiError::problem(
                401,
                "unauthorized",
                "A bearer token is needed",
                "mutating calls need `Authorization: Bearer <http.token>`",
            )
            .with_field("Authorization")
            .into_response();
            r.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            return r;
        }
    }
    next.run(req).await
}

/// Whether the caller may move the rig now: no lease is held, or it presents the lease's id.
pub fn lease_allows(st: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let presented = headers.get(LEASE_HEADER).and_then(|v| v.to_str().ok());
    st.acq.lease().check(presented).map_err(|c| {
        ApiError::problem(
            409,
            "lease-held",
            "Another client holds the motion lease",
            format!(
                "{:?} holds the motion lease for {:.0} s more; present its id in the \
                 Motion-Lease header, or wait",
                c.holder, c.expires_in_s
            ),
        )
    })
}

/// Layer 4: the route always moves the rig, so the lease is checked before its handler runs.
pub async fn lease(State(st): State<AppState>, req: Request, next: Next) -> Response {
    if let Err(e) = lease_allows(&st, req.headers()) {
        return e.into_response();
    }
    next.run(req).await
}

/// Layer 5: the request is answered within [`REQUEST_TIMEOUT`] or refused.
pub async fn timeout(req: Request, next: Next) -> Response {
    match tokio::time::timeout(REQUEST_TIMEOUT, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ApiError::problem(
            503,
            "timeout",
            "The request took too long",
            format!("no answer within {} s", REQUEST_TIMEOUT.as_secs()),
        )
        .into_response(),
    }
}

/// Times the route's answer (to its head: a stream's body is not waited for) into its
/// latency histogram, by operation id.
pub async fn timed(
    State((metrics, operation)): State<(std::sync::Arc<Metrics>, &'static str)>,
    req: Request,
    next: Next,
) -> Response {
    let started = std::time::Instant::now();
    let response = next.run(req).await;
    metrics.observe_request(operation, started.elapsed().as_secs_f64());
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_whole_and_schemes_ignore_case() {
        assert!(same(b"abcdef", b"abcdef"));
        for other in [&b"abcdeg"[..], b"abcde", b"abcdefg", b"", b"ABCDEF"] {
            assert!(!same(other, b"abcdef"), "{other:?}");
        }
        let mut h = HeaderMap::new();
        for (v, want) in [
            ("Bearer tok", Some(&b"tok"[..])),
            ("bearer tok", Some(b"tok")),
            ("BEARER  tok ", Some(b"tok")),
            ("Basic tok", None),
            ("Bearertok", None),
        ] {
            h.insert(header::AUTHORIZATION, HeaderValue::from_static(v));
            assert_eq!(bearer(&h), want, "{v}");
        }
    }
}
