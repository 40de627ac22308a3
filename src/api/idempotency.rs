//! `Idempotency-Key`: a retried POST gets the first answer again, whole (status, headers such as
//! `Location`, body), marked `Idempotent-Replayed: true`; the same key with another body is
//! refused; a key whose first request is still running answers 409. Refusals (4xx, 5xx) are not
//! remembered, so a client may fix the cause and retry with the same key.
//!
//! Applied as a layer to every route the table marks idempotent ([`super::routes`]), so the
//! behaviour and the OpenAPI document's `Idempotency-Key` parameter come from the same flag.

use super::error::ApiError;
use super::json::MAX_BODY;
use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::collections::{HashMap, VecDeque};
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

/// Keys remembered (the oldest forgotten first).
pub const KEYS_KEPT: usize = 10_000;

/// The longest key accepted.
pub const MAX_KEY_LEN: usize = 200;

/// The shortest: a key names one request among all a client ever makes (a UUID has 36).
pub const MIN_KEY_LEN: usize = 16;

/// The keys accepted, as the OpenAPI document states them: visible ASCII, no spaces.
pub const KEY_PATTERN: &str = "^[!-~]{16,200}$";

/// A response kept for a key: `None` while the first request is in flight.
struct Entry {
    fingerprint: u64,
    /// Which insertion of this key the queue entry belongs to (a key refused and used again is
    /// a new insertion: the old queue entry must not evict it).
    generation: u64,
    response: Option<(StatusCode, HeaderMap, Bytes)>,
}

#[derive(Default)]
struct Inner {
    entries: HashMap<String, Entry>,
    order: VecDeque<(String, u64)>,
    generation: u64,
}

/// The remembered answers, shared by every route.
#[derive(Clone, Default)]
pub struct IdempotencyCache(Arc<Mutex<Inner>>);

enum Seen {
    New(u64),
    Replay(StatusCode, HeaderMap, Bytes),
    InFlight,
    Conflict,
}

impl IdempotencyCache {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn begin(&self, key: &str, fingerprint: u64) -> Seen {
        let mut g = self.lock();
        if let Some(e) = g.entries.get(key) {
            return match (&e.response, e.fingerprint == fingerprint) {
                (_, false) => Seen::Conflict,
                (Some((s, h, b)), true) => Seen::Replay(*s, h.clone(), b.clone()),
                (None, true) => Seen::InFlight,
            };
        }
        g.generation += 1;
        let generation = g.generation;
        g.entries.insert(
            key.to_string(),
            Entry {
                fingerprint,
                generation,
                response: None,
            },
        );
        g.order.push_back((key.to_string(), generation));
        while g.entries.len() > KEYS_KEPT {
            let Some((old, gen)) = g.order.pop_front() else {
                break;
            };
            if g.entries.get(&old).is_some_and(|e| e.generation == gen) {
                g.entries.remove(&old);
            }
        }
        // Queue entries of keys already gone are dropped as they reach the front.
        while g.order.len() > 2 * KEYS_KEPT {
            g.order.pop_front();
        }
        Seen::New(generation)
    }

    fn finish(&self, key: &str, generation: u64, kept: Option<(StatusCode, HeaderMap, Bytes)>) {
        let mut g = self.lock();
        let ours = g
            .entries
            .get(key)
            .is_some_and(|e| e.generation == generation);
        if !ours {
            return;
        }
        match kept {
            Some(r) => {
                if let Some(e) = g.entries.get_mut(key) {
                    e.response = Some(r);
                }
            }
            None => {
                g.entries.remove(key);
            }
        }
    }

    /// Keys remembered now (for tests of the bound).
    pub fn len(&self) -> usize {
        self.lock().entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The layer: `State((cache, route))`, `route` naming the route in the fingerprint.
pub async fn layer(
    State((cache, route)): State<(IdempotencyCache, &'static str)>,
    req: Request,
    next: Next,
) -> Response {
    let Some(key) = req.headers().get("idempotency-key").cloned() else {
        return next.run(req).await;
    };
    let visible = |k: &str| k.bytes().all(|b| b.is_ascii_graphic());
    let key = match key.to_str() {
        Ok(k) if (MIN_KEY_LEN..=MAX_KEY_LEN).contains(&k.len()) && visible(k) => k.to_string(),
        _ => {
            return ApiError::invalid_field(
                "Idempotency-Key",
                format!(
                "{MIN_KEY_LEN} to {MAX_KEY_LEN} visible ASCII characters, no spaces (a UUID, say)"
            ),
            )
            .into_response()
        }
    };
    let (parts, body) = req.into_parts();
    let Ok(bytes) = axum::body::to_bytes(body, MAX_BODY).await else {
        return ApiError::problem(
            413,
            "body-too-large",
            "The request body is too large",
            format!("at most {MAX_BODY} bytes"),
        )
        .into_response();
    };
    let fingerprint = {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        (route, &bytes[..]).hash(&mut h);
        h.finish()
    };
    let generation = match cache.begin(&key, fingerprint) {
        Seen::New(g) => g,
        Seen::Replay(status, headers, body) => {
            let mut r = (status, body).into_response();
            *r.headers_mut() = headers;
            r.headers_mut()
                .insert("idempotent-replayed", HeaderValue::from_static("true"));
            return r;
        }
        Seen::InFlight => {
            return ApiError::problem(
                409,
                "in-progress",
                "The first request with this key is still running",
                "retry shortly",
            )
            .into_response()
        }
        Seen::Conflict => {
            return ApiError::invalid_field(
                "Idempotency-Key",
                "this key was used for a different request",
            )
            .into_response()
        }
    };
    let resp = next
        .run(Request::from_parts(parts, Body::from(bytes)))
        .await;
    let (parts, body) = resp.into_parts();
    // Answers of the routes that take a key are small JSON documents.
    let bytes = axum::body::to_bytes(body, MAX_BODY)
        .await
        .unwrap_or_default();
    let kept = parts
        .status
        .is_success()
        .then(|| (parts.status, parts.headers.clone(), bytes.clone()));
    cache.finish(&key, generation, kept);
    Response::from_parts(parts, Body::from(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refused_key_never_evicts_a_live_one() {
        let c = IdempotencyCache::default();
        let ok = || Some((StatusCode::OK, HeaderMap::new(), Bytes::new()));
        // "k" is refused first: its queue entry stays behind, at the front.
        let Seen::New(g) = c.begin("k", 1) else {
            panic!()
        };
        c.finish("k", g, None);
        for i in 0..KEYS_KEPT - 1 {
            let Seen::New(g) = c.begin(&format!("f{i}"), 1) else {
                panic!()
            };
            c.finish(&format!("f{i}"), g, ok());
        }
        // Then "k" is used again and kept: the newest entry.
        let Seen::New(g) = c.begin("k", 1) else {
            panic!()
        };
        c.finish("k", g, ok());
        assert_eq!(c.len(), KEYS_KEPT);
        // One more key must evict the oldest live entry (f0), not the new "k" through its stale
        // queue entry.
        let _ = c.begin("new", 1);
        assert_eq!(c.len(), KEYS_KEPT);
        assert!(matches!(c.begin("k", 1), Seen::Replay(..)));
        assert!(matches!(c.begin("f1", 1), Seen::Replay(..)));
        assert!(matches!(c.begin("f0", 1), Seen::New(_)));
    }
}
