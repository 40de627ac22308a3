//! `GET /metrics`: the controller's counters, gauges and histograms (sweep duration, each
//! route's latency) in the Prometheus text format, or OpenMetrics when the scraper asks.

use super::state::AppState;
use crate::acquisition::metrics::Metrics;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

pub async fn metrics(State(st): State<AppState>, headers: axum::http::HeaderMap) -> Response {
    // OpenMetrics when the scraper asks for it (Prometheus does, first): the same samples, a
    // counter's family named without its `_total`, and `# EOF` at the end.
    let open_metrics = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|a| a.contains("application/openmetrics-text"));
    let m = &st.acq.metrics();
    let s = st.acq.stage().status();
    let c = |counter: &std::sync::atomic::AtomicU64| Metrics::get(counter) as f64;
    let rows: [(&str, &str, &str, f64); 24] = [
        (
            "scheimd_http_requests_total",
            "counter",
            "HTTP requests received.",
            c(&m.http_requests),
        ),
        (
            "scheimd_frames_stored_total",
            "counter",
            "Sweep frames written to storage.",
            c(&m.frames_stored),
        ),
        (
            "scheimd_frames_retried_total",
            "counter",
            "Captures retried after a dropped or incomplete frame.",
            c(&m.frames_retried),
        ),
        (
            "scheimd_sweeps_started_total",
            "counter",
            "Sweeps started.",
            c(&m.sweeps_started),
        ),
        (
            "scheimd_sweeps_completed_total",
            "counter",
            "Sweeps completed.",
            c(&m.sweeps_completed),
        ),
        (
            "scheimd_sweeps_cancelled_total",
            "counter",
            "Sweeps cancelled.",
            c(&m.sweeps_cancelled),
        ),
        (
            "scheimd_sweeps_failed_total",
            "counter",
            "Sweeps failed.",
            c(&m.sweeps_failed),
        ),
        (
            "scheimd_sweeps_interrupted_total",
            "counter",
            "Sweeps interrupted by a shutdown.",
            c(&m.sweeps_interrupted),
        ),
        (
            "scheimd_live_frames_total",
            "counter",
            "Frames encoded for the live view.",
            c(&m.live_frames),
        ),
        (
            "scheimd_live_viewers",
            "gauge",
            "Clients watching the live view.",
            c(&m.live_viewers),
        ),
        (
            "scheimd_stage_link_up",
            "gauge",
            "1 when the stage link is up.",
            if s.link_up { 1.0 } else { 0.0 },
        ),
        (
            "scheimd_stage_resets_total",
            "counter",
            "Stage device resets seen.",
            s.resets as f64,
        ),
        (
            "scheimd_stage_connections_total",
            "counter",
            "Times the serial port was opened.",
            s.connections as f64,
        ),
        (
            "scheimd_stage_retransmits_total",
            "counter",
            "Protocol frames sent again.",
            s.link.retransmits as f64,
        ),
        (
            "scheimd_stage_bad_frames_total",
            "counter",
            "Protocol frames received damaged.",
            s.link.bad_frames as f64,
        ),
        (
            "scheimd_stage_moves_sent_total",
            "counter",
            "Move requests handed to the stage link.",
            s.link.moves_sent as f64,
        ),
        (
            "scheimd_stage_moves_acknowledged_total",
            "counter",
            "Move requests the device accepted.",
            s.link.moves_acknowledged as f64,
        ),
        (
            "scheimd_stage_bytes_sent_total",
            "counter",
            "Bytes sent on the serial link.",
            s.link.bytes_sent as f64,
        ),
        (
            "scheimd_stage_bytes_received_total",
            "counter",
            "Bytes received on the serial link.",
            s.link.bytes_received as f64,
        ),
        (
            "scheimd_stage_faults",
            "gauge",
            "Latched device fault bits.",
            s.faults as f64,
        ),
        (
            "scheimd_axes_needing_home",
            "gauge",
            "Axes that must be homed before they move.",
            s.axes.iter().filter(|a| a.needs_home).count() as f64,
        ),
        (
            "scheimd_events_last_id",
            "gauge",
            "Id of the newest event (a label, not a count: ids need not start at 1).",
            st.acq.events().last_id() as f64,
        ),
        (
            "scheimd_http_connections_refused_total",
            "counter",
            "Connections refused at the connection limit.",
            c(&m.connections_refused),
        ),
        (
            "scheimd_http_connections_open",
            "gauge",
            "Connections accepted and not yet closed.",
            c(&m.connections_open),
        ),
    ];
    let mut out: String = rows
        .iter()
        .map(|(name, kind, help, value)| {
            let family = match (open_metrics, *kind) {
                (true, "counter") => name.trim_end_matches("_total"),
                _ => name,
            };
            format!("# HELP {family} {help}\n# TYPE {family} {kind}\n{name} {value}\n")
        })
        .collect();
    out.push_str(&format!(
        "# HELP scheimd_build_info The daemon's version.\n# TYPE scheimd_build_info gauge\n\
         scheimd_build_info{{version=\"{}\"}} 1\n",
        env!("CARGO_PKG_VERSION")
    ));
    let sweeps = m
        .sweep_seconds
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .clone();
    out.push_str(
        "# HELP scheimd_sweep_duration_seconds Wall time of ended sweeps, start to end.\n\
         # TYPE scheimd_sweep_duration_seconds histogram\n",
    );
    out.push_str(&sweeps.render("scheimd_sweep_duration_seconds", ""));
    let requests = m
        .request_seconds
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .clone();
    out.push_str(
        "# HELP scheimd_http_request_duration_seconds Time to each answer's head, by \
         operation.\n# TYPE scheimd_http_request_duration_seconds histogram\n",
    );
    for (operation, h) in &requests {
        out.push_str(&h.render(
            "scheimd_http_request_duration_seconds",
            &format!("operation=\"{operation}\","),
        ));
    }
    let content_type = if open_metrics {
        out.push_str("# EOF\n");
        "application/openmetrics-text; version=1.0.0; charset=utf-8"
    } else {
        "text/plain; version=0.0.4"
    };
    ([(header::CONTENT_TYPE, content_type)], out).into_response()
}
