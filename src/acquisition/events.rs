//! The event log behind `GET /v1/events`: every state change, progress step and fault gets a
//! sequence number; the last [`RETAINED`] are kept so that a client that reconnects with
//! `Last-Event-ID` is replayed what it missed, and told when it missed too much.
//!
//! Ordering: an event is recorded and sent to the live subscribers under one lock, and a
//! subscription takes its live receiver and its replay bound (`upto`) under the same lock, so
//! the replay (ids up to `upto`) and the live stream (ids after it) never overlap or skip. The
//! replay is read from the log a chunk at a time as the client consumes it: a client costs a
//! chunk of memory, not a copy of the log.

use super::event_body::EventBody;
use serde::Serialize;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use tokio::sync::broadcast;

/// Events kept for replay.
pub const RETAINED: usize = 4096;

/// Most events one client is replayed; one that missed more is told (`gap`) and replayed only
/// the newest this many.
pub const REPLAY_CAP: u64 = 1024;

/// Events read from the log at a time for a replay.
pub const REPLAY_CHUNK: usize = 64;

/// Ids a boot may issue before they could meet the next boot's, per millisecond between the
/// two boots' starts.
pub const IDS_PER_MS: u64 = 2048;

/// The base of the ids (events, operations) a daemon started at `host_ms` (ms since the Unix
/// epoch) issues: its ids are the base plus a count from 1, so they never repeat across
/// restarts (a later boot's ids are all larger, unless a boot issues 2048 of them per
/// millisecond it ran) and a client can tell another boot's id from this one's. Under 2^53 (a
/// JSON number a JavaScript client reads exactly) until the year 2109.
pub fn id_base(host_ms: u64) -> u64 {
    host_ms.saturating_mul(IDS_PER_MS)
}

/// One event: its id and time, its kind and its data (`EventBody`).
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct Event {
    /// Strictly increasing, and never repeated across restarts: the boot's start (ms since the
    /// Unix epoch) times 2048, plus a count from 1.
    pub id: u64,
    pub host_time_ms: u64,
    #[serde(flatten)]
    pub body: EventBody,
}

struct Log {
    /// This boot's ids are over it.
    base: u64,
    next_id: u64,
    events: VecDeque<Event>,
}

/// A cheap handle to the daemon's event log.
#[derive(Clone)]
pub struct EventBus {
    log: Arc<Mutex<Log>>,
    tx: broadcast::Sender<Event>,
}

/// How a subscription begins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resume {
    /// Everything after the id given (or the whole log) is retained: replayed as it is.
    Whole,
    /// Events after the id given are no longer all retained, or more than [`REPLAY_CAP`] were
    /// missed: the client should re-read `/v1/status`; the replay starts later.
    Gap,
    /// The id given is not this boot's: an earlier boot's (the retained events are replayed,
    /// from this boot's first), or one from the future (garbage: nothing is replayed). Either
    /// way the client must resynchronise.
    Reset,
}

/// Events a replay was to deliver were dropped from the log before it got to them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Overrun;

/// What a subscriber gets: the retained events after the one it last saw, then the live ones.
pub struct Subscription {
    bus: EventBus,
    /// The next id to replay, and the last.
    next: u64,
    upto: u64,
    pub resume: Resume,
    pub live: broadcast::Receiver<Event>,
}

impl Default for EventBus {
    fn default() -> Self {
        EventBus::new()
    }
}

impl EventBus {
    /// The bus of a daemon starting now.
    pub fn new() -> EventBus {
        EventBus::with_base(id_base(crate::hardware::host_time_ms()))
    }

    /// A bus whose first event is `base + 1`.
    pub fn with_base(base: u64) -> EventBus {
        let (tx, _) = broadcast::channel(1024);
        EventBus {
            log: Arc::new(Mutex::new(Log {
                base,
                next_id: base + 1,
                events: VecDeque::with_capacity(RETAINED),
            })),
            tx,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Log> {
        self.log.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records an event and sends it to the live subscribers; returns its id.
    pub fn publish(&self, body: EventBody) -> u64 {
        let mut log = self.lock();
        let event = Event {
            id: log.next_id,
            host_time_ms: crate::hardware::host_time_ms(),
            body,
        };
        log.next_id += 1;
        if log.events.len() == RETAINED {
            log.events.pop_front();
        }
        log.events.push_back(event.clone());
        // Sent under the lock, so a subscriber's replay and live stream never overlap or skip.
        let _ = self.tx.send(event.clone());
        event.id
    }

    /// Subscribes, to replay what came after `last_seen` (everything retained when `None`).
    pub fn subscribe(&self, last_seen: Option<u64>) -> Subscription {
        let log = self.lock();
        let live = self.tx.subscribe();
        let upto = log.next_id - 1;
        let oldest = log.events.front().map(|e| e.id).unwrap_or(log.next_id);
        let from_start = oldest.max(upto.saturating_sub(REPLAY_CAP) + 1);
        let (next, resume) = match last_seen {
            Some(id) if id > upto => (upto + 1, Resume::Reset),
            Some(id) if id < log.base => (from_start, Resume::Reset),
            Some(id) if id + 1 < oldest || upto - id > REPLAY_CAP => {
                (oldest.max(upto.saturating_sub(REPLAY_CAP) + 1), Resume::Gap)
            }
            Some(id) => (id + 1, Resume::Whole),
            None => (from_start, Resume::Whole),
        };
        drop(log);
        Subscription {
            bus: self.clone(),
            next,
            upto,
            resume,
            live,
        }
    }

    /// Id of the newest event (this boot's base before the first).
    pub fn last_id(&self) -> u64 {
        self.lock().next_id - 1
    }

    /// This boot's base: its ids are over it.
    pub fn base(&self) -> u64 {
        self.lock().base
    }
}

impl Subscription {
    /// The next chunk of the replay (empty when it is over), or [`Overrun`] when events it was
    /// to replay were dropped from the log meanwhile (a client that reads too slowly).
    pub fn next_replay(&mut self) -> Result<Vec<Event>, Overrun> {
        if self.next > self.upto {
            return Ok(Vec::new());
        }
        let log = self.bus.lock();
        let oldest = log.events.front().map(|e| e.id).unwrap_or(log.next_id);
        if self.next < oldest {
            self.next = self.upto + 1;
            return Err(Overrun);
        }
        let start = (self.next - oldest) as usize;
        let chunk: Vec<Event> = log
            .events
            .iter()
            .skip(start)
            .take_while(|e| e.id <= self.upto)
            .take(REPLAY_CHUNK)
            .cloned()
            .collect();
        self.next = chunk.last().map_or(self.upto + 1, |e| e.id + 1);
        Ok(chunk)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn news() -> EventBody {
        EventBody::Lease(crate::acquisition::event_body::LeaseNews {
            holder: None,
            state: crate::acquisition::event_body::LeaseState::Free,
        })
    }

    fn replay_all(sub: &mut Subscription) -> Vec<u64> {
        let mut out = Vec::new();
        loop {
            let chunk = sub.next_replay().expect("no loss");
            if chunk.is_empty() {
                return out;
            }
            assert!(chunk.len() <= REPLAY_CHUNK);
            out.extend(chunk.iter().map(|e| e.id));
        }
    }

    #[tokio::test]
    async fn replay_then_live_without_gaps_or_repeats() {
        let bus = EventBus::with_base(0);
        for _ in 0..5 {
            bus.publish(news());
        }
        let mut sub = bus.subscribe(Some(2));
        assert_eq!(sub.resume, Resume::Whole);
        bus.publish(news());
        assert_eq!(replay_all(&mut sub), vec![3, 4, 5]);
        assert_eq!(sub.live.recv().await.map(|e| e.id).ok(), Some(6));
    }

    #[test]
    fn a_client_that_missed_too_much_is_told_and_replayed_at_most_the_cap() {
        let bus = EventBus::with_base(0);
        for _ in 0..RETAINED + 10 {
            bus.publish(news());
        }
        let mut sub = bus.subscribe(Some(3));
        assert_eq!(sub.resume, Resume::Gap);
        let ids = replay_all(&mut sub);
        assert_eq!(ids.len() as u64, REPLAY_CAP);
        assert_eq!(*ids.last().unwrap(), bus.last_id());
        let last = bus.last_id();
        assert_eq!(bus.subscribe(Some(last)).resume, Resume::Whole);
        // Missed fewer than the log holds but more than the cap: a gap too.
        assert_eq!(
            bus.subscribe(Some(last - REPLAY_CAP - 1)).resume,
            Resume::Gap
        );
        // An id from the future (another boot's) asks for a reset, and replays nothing.
        let mut future = bus.subscribe(Some(last + 100));
        assert_eq!(future.resume, Resume::Reset);
        assert!(replay_all(&mut future).is_empty());
    }

    /// Ids never repeat across restarts: a later boot's are all larger, and an earlier boot's
    /// id resets the client and replays this boot's events from its first.
    #[test]
    fn another_boots_id_resets_and_replays_this_boots_events() {
        let before = EventBus::with_base(id_base(1_000_000));
        for _ in 0..300 {
            before.publish(news());
        }
        let last_before = before.last_id();
        let after = EventBus::with_base(id_base(1_000_001));
        for _ in 0..200 {
            after.publish(news());
        }
        assert!(
            after.base() >= last_before,
            "{} {last_before}",
            after.base()
        );
        let mut sub = after.subscribe(Some(last_before));
        assert_eq!(sub.resume, Resume::Reset);
        let ids = replay_all(&mut sub);
        assert_eq!(ids.first(), Some(&(after.base() + 1)));
        assert_eq!(ids.len(), 200);
        // This boot's own ids resume as before.
        assert_eq!(
            after.subscribe(Some(after.base() + 5)).resume,
            Resume::Whole
        );
    }

    #[test]
    fn a_slow_reader_whose_replay_was_overwritten_is_told() {
        let bus = EventBus::with_base(0);
        for _ in 0..10 {
            bus.publish(news());
        }
        let mut sub = bus.subscribe(Some(0));
        let first = sub.next_replay().unwrap();
        assert_eq!(first.len(), 10);
        let mut sub = bus.subscribe(Some(0));
        for _ in 0..RETAINED {
            bus.publish(news());
        }
        assert!(sub.next_replay().is_err());
    }
}
