//! `GET /metrics`: the controller's counters and gauges in the Prometheus text format.

use super::state::AppState;
use crate::acquisition::metrics::Metrics;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

pub async fn metrics(State(st): State<AppState>) -> Response {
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
            format!("# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}\n")
        })
        .collect();
    out.push_str(&format!(
        "# HELP scheimd_build_info The daemon's version.\n# TYPE scheimd_build_info gauge\n\
         scheimd_build_info{{version=\"{}\"}} 1\n",
        env!("CARGO_PKG_VERSION")
    ));
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}
