//! Counters for `GET /metrics` (Prometheus text format, rendered by `api`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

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
    /// Wall time of ended sweeps, start to end (s).
    pub sweep_seconds: Mutex<Histogram>,
    /// Time to each answer's head, by route (its operation id; s).
    pub request_seconds: Mutex<BTreeMap<&'static str, Histogram>>,
}

/// Upper bounds of the sweep-duration buckets (s).
pub const SWEEP_BUCKETS_S: [f64; 10] =
    [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0];
/// Upper bounds of the request-latency buckets (s).
pub const REQUEST_BUCKETS_S: [f64; 12] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
];

/// A Prometheus histogram: counts at or under each bound, their sum, their count.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    pub bounds: &'static [f64],
    /// Observations at or under each bound (not cumulative; rendering sums them).
    pub counts: Vec<u64>,
    pub sum: f64,
    pub count: u64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }

    pub fn observe(&mut self, value: f64) {
        if let Some(k) = self.bounds.iter().position(|b| value <= *b) {
            self.counts[k] += 1;
        }
        self.sum += value;
        self.count += 1;
    }

    /// The samples in the text format: `name_bucket{labels,le=...}` cumulative, `+Inf`,
    /// `_sum`, `_count`; `labels` as `key="value",` or empty.
    pub fn render(&self, name: &str, labels: &str) -> String {
        let mut out = String::new();
        let mut below = 0;
        for (b, c) in self.bounds.iter().zip(&self.counts) {
            below += c;
            out.push_str(&format!("{name}_bucket{{{labels}le=\"{b}\"}} {below}\n"));
        }
        out.push_str(&format!(
            "{name}_bucket{{{labels}le=\"+Inf\"}} {}\n",
            self.count
        ));
        let braces = |l: &str| {
            if l.is_empty() {
                String::new()
            } else {
                format!("{{{}}}", l.trim_end_matches(','))
            }
        };
        out.push_str(&format!("{name}_sum{} {}\n", braces(labels), self.sum));
        out.push_str(&format!("{name}_count{} {}\n", braces(labels), self.count));
        out
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram::new(&SWEEP_BUCKETS_S)
    }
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

    pub fn observe_sweep(&self, seconds: f64) {
        self.sweep_seconds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .observe(seconds);
    }

    pub fn observe_request(&self, operation: &'static str, seconds: f64) {
        self.request_seconds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(operation)
            .or_insert_with(|| Histogram::new(&REQUEST_BUCKETS_S))
            .observe(seconds);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_histogram_renders_cumulative_buckets() {
        let mut h = Histogram::new(&[1.0, 2.0]);
        for v in [0.5, 1.5, 1.7, 9.0] {
            h.observe(v);
        }
        let text = h.render("x", "op=\"a\",");
        assert!(text.contains("x_bucket{op=\"a\",le=\"1\"} 1\n"), "{text}");
        assert!(text.contains("x_bucket{op=\"a\",le=\"2\"} 3\n"), "{text}");
        assert!(
            text.contains("x_bucket{op=\"a\",le=\"+Inf\"} 4\n"),
            "{text}"
        );
        assert!(text.contains("x_sum{op=\"a\"} 12.7\n"), "{text}");
        assert!(text.contains("x_count{op=\"a\"} 4\n"), "{text}");
        assert!(h.render("y", "").contains("y_count 4\n"));
    }
}
