//! `GET /v1/events`: server-sent events, resumable with `Last-Event-ID` (or
//! `?last_event_id=`): the retained events after it are replayed first. A client that fell
//! too far behind gets a `gap` event and should re-read `/v1/status`.

use super::server::AppState;
use axum::extract::{Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use serde::Deserialize;
use std::convert::Infallible;
use std::time::Duration;
use tokio::sync::broadcast::error::RecvError;

#[derive(Deserialize)]
pub struct EventsQuery {
    last_event_id: Option<u64>,
}

fn sse(e: &crate::acquisition::events::Event) -> SseEvent {
    SseEvent::default()
        .id(e.id.to_string())
        .event(e.kind.clone())
        .data(serde_json::to_string(e).unwrap_or_default())
}

pub async fn events(
    State(st): State<AppState>,
    headers: HeaderMap,
    Query(q): Query<EventsQuery>,
) -> Sse<impl futures_util::Stream<Item = Result<SseEvent, Infallible>>> {
    let last = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse().ok())
        .or(q.last_event_id);
    let sub = st.acq.events.subscribe(last);
    let mut first: Vec<SseEvent> = Vec::new();
    if sub.gap {
        first.push(SseEvent::default().event("gap").data("{\"gap\":true}"));
    }
    first.extend(sub.replay.iter().map(sse));
    first.reverse();
    let stream =
        futures_util::stream::unfold((first, sub.live), |(mut queued, mut live)| async move {
            if let Some(e) = queued.pop() {
                return Some((Ok(e), (queued, live)));
            }
            match live.recv().await {
                Ok(e) => Some((Ok(sse(&e)), (queued, live))),
                // Fell behind the live channel: say so and end; the client resumes by id.
                Err(RecvError::Lagged(_)) => Some((
                    Ok(SseEvent::default().event("gap").data("{\"gap\":true}")),
                    (queued, live),
                )),
                Err(RecvError::Closed) => None,
            }
        });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}
