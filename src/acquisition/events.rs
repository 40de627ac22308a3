//! The event log behind `GET /v1/events`: every state change, progress step and fault gets a
//! sequence number; the last [`RETAINED`] are kept so that a client that reconnects with
//! `Last-Event-ID` is replayed what it missed, and told when it missed too much.

use serde::Serialize;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use tokio::sync::broadcast;

/// Events kept for replay.
pub const RETAINED: usize = 4096;

#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct Event {
    /// Strictly increasing from 1 for the life of the daemon.
    pub id: u64,
    /// "stage", "operation", "sweep", "fault", "lease", "camera".
    pub kind: String,
    pub host_time_ms: u64,
    pub data: serde_json::Value,
}

struct Log {
    next_id: u64,
    events: VecDeque<Event>,
}

/// A cheap handle to the daemon's event log.
#[derive(Clone)]
pub struct EventBus {
    log: Arc<Mutex<Log>>,
    tx: broadcast::Sender<Event>,
}

/// What a subscriber gets: the retained events after the one it last saw, then the live ones.
pub struct Subscription {
    pub replay: Vec<Event>,
    /// True when events after `last_seen` were already dropped from the log.
    pub gap: bool,
    pub live: broadcast::Receiver<Event>,
}

impl Default for EventBus {
    fn default() -> Self {
        EventBus::new()
    }
}

impl EventBus {
    pub fn new() -> EventBus {
        let (tx, _) = broadcast::channel(1024);
        EventBus {
            log: Arc::new(Mutex::new(Log {
                next_id: 1,
                events: VecDeque::with_capacity(RETAINED),
            })),
            tx,
        }
    }

    /// Records an event and sends it to the live subscribers; returns its id.
    pub fn publish(&self, kind: &str, data: serde_json::Value) -> u64 {
        let mut log = self.log.lock().unwrap_or_else(|e| e.into_inner());
        let event = Event {
            id: log.next_id,
            kind: kind.into(),
            host_time_ms: crate::hardware::host_time_ms(),
            data,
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

    /// Subscribes, replaying what came after `last_seen` (everything retained when `None`).
    pub fn subscribe(&self, last_seen: Option<u64>) -> Subscription {
        let log = self.log.lock().unwrap_or_else(|e| e.into_inner());
        let live = self.tx.subscribe();
        let after = last_seen.unwrap_or(0);
        let oldest = log.events.front().map(|e| e.id).unwrap_or(log.next_id);
        Subscription {
            replay: log
                .events
                .iter()
                .filter(|e| e.id > after)
                .cloned()
                .collect(),
            gap: last_seen.is_some() && after + 1 < oldest,
            live,
        }
    }

    /// Id of the newest event (0 before the first).
    pub fn last_id(&self) -> u64 {
        self.log.lock().map(|l| l.next_id - 1).unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn replay_then_live_without_gaps_or_repeats() {
        let bus = EventBus::new();
        for i in 0..5 {
            bus.publish("test", serde_json::json!({ "i": i }));
        }
        let mut sub = bus.subscribe(Some(2));
        assert_eq!(
            sub.replay.iter().map(|e| e.id).collect::<Vec<_>>(),
            vec![3, 4, 5]
        );
        assert!(!sub.gap);
        bus.publish("test", serde_json::json!({}));
        assert_eq!(sub.live.recv().await.map(|e| e.id).ok(), Some(6));
    }

    #[test]
    fn a_client_that_missed_too_much_is_told() {
        let bus = EventBus::new();
        for _ in 0..RETAINED + 10 {
            bus.publish("test", serde_json::Value::Null);
        }
        let sub = bus.subscribe(Some(3));
        assert!(sub.gap);
        assert_eq!(sub.replay.len(), RETAINED);
        assert!(!bus.subscribe(Some(bus.last_id())).gap);
    }
}
