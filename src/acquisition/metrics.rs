//! Counters for `GET /metrics` (Prometheus text format, rendered by `api`).

use std::sync::atomic::{AtomicU64, Ordering};

#[derive(Debug, Default)]
pub struct Metrics {
    pub http_requests: AtomicU64,
    pub frames_stored: AtomicU64,
    pub frames_retried: AtomicU64,
    pub sweeps_started: AtomicU64,
    pub sweeps_completed: AtomicU64,
    pub sweeps_cancelled: AtomicU64,
    pub sweeps_failed: AtomicU64,
    pub sweeps_interrupted: AtomicU64,
    pub live_frames: AtomicU64,
    pub live_viewers: AtomicU64,
    /// Connections closed at once because the connection limit was reached.
    pub connections_refused: AtomicU64,
    /// Connections accepted and not yet closed (a gauge).
    pub connections_open: AtomicU64,
}

impl Metrics {
    pub fn inc(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }
    pub fn dec(gauge: &AtomicU64) {
        gauge.fetch_sub(1, Ordering::Relaxed);
    }
    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Ordering::Relaxed)
    }
}
