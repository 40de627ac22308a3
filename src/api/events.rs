//! `GET /v1/events`: server-sent events, resumable with `Last-Event-ID` (or
//! `?last_event_id=`): the retained events after it are replayed first, a chunk at a time. A
//! client that missed too much gets a `gap` event and should re-read `/v1/status`; one whose id
//! this daemon never issued gets a `reset` event and should resynchronise.

use super::error::ApiError;
use super::json::QueryParams;
use super::state::AppState;
use crate::acquisition::events::{Event, Resume, Subscription};
use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use serde::Deserialize;
use std::collections::VecDeque;
use std::convert::Infallible;
use std::time::Duration;
use tokio::sync::broadcast::error::RecvError;

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EventsQuery {
    /// Resume after this event id (the `Last-Event-ID` header wins when both are given).
    last_event_id: Option<u64>,
}

fn sse(e: &Event) -> SseEvent {
    SseEvent::default()
        .id(e.id.to_string())
        .event(e.body.kind())
        .data(serde_json::to_string(e).unwrap_or_default())
}

fn marker(kind: &str) -> SseEvent {
    SseEvent::default()
        .event(kind)
        .data(format!("{{\"{kind}\":true}}"))
}

struct Stream {
    sub: Subscription,
    queued: VecDeque<SseEvent>,
    replaying: bool,
}

pub async fn events(
    State(st): State<AppState>,
    headers: HeaderMap,
    QueryParams(q): QueryParams<EventsQuery>,
) -> Result<Sse<impl futures_util::Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    let header = match headers.get("last-event-id") {
        None => None,
        Some(v) => Some(
            v.to_str()
                .ok()
                .and_then(|v| v.trim().parse::<u64>().ok())
                .ok_or_else(|| {
                    ApiError::malformed(
                        "an event id is a whole number",
                        Some("Last-Event-ID".into()),
                    )
                })?,
        ),
    };
    let sub = st.acq.events().subscribe(header.or(q.last_event_id));
    let mut queued = VecDeque::new();
    match sub.resume {
        Resume::Whole => {}
        Resume::Gap => queued.push_back(marker("gap")),
        Resume::Reset => queued.push_back(marker("reset")),
    }
    let state = Stream {
        sub,
        queued,
        replaying: true,
    };
    let stream = futures_util::stream::unfold(state, |mut s| async move {
        loop {
            if let Some(e) = s.queued.pop_front() {
                return Some((Ok(e), s));
            }
            if s.replaying {
                match s.sub.next_replay() {
                    Ok(chunk) if chunk.is_empty() => s.replaying = false,
                    Ok(chunk) => s.queued.extend(chunk.iter().map(sse)),
                    Err(_) => s.queued.push_back(marker("gap")),
                }
                continue;
            }
            return match s.sub.live.recv().await {
                Ok(e) => Some((Ok(sse(&e)), s)),
                // Fell behind the live channel: say so; the client resumes by id.
                Err(RecvError::Lagged(_)) => Some((Ok(marker("gap")), s)),
                Err(RecvError::Closed) => None,
            };
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}
