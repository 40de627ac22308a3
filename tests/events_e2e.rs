//! The event stream and the ids over HTTP against the built-in simulated rig: replay from
//! `Last-Event-ID`, the metrics a sweep leaves, and event and operation ids across a restart.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use serde_json::json;
use std::time::Duration;

#[test]
fn events_replay_from_last_event_id_and_metrics_count() {
    let s = serve_rig(SimRigOptions::new(temp_storage("sweep-events")));
    let addr = s.addr;
    let body = json!({ "poses": [{ "sensor_distance_mm": 159.0 }, { "sensor_distance_mm": 160.0 }], "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202);
    let id = r.json()["id"].as_str().unwrap().to_string();
    assert_eq!(
        wait_sweep(addr, &id, Duration::from_secs(30))["state"],
        "completed"
    );
    // Read the stream for a moment: every event so far, replayed, ids increasing.
    let read_events = |last: Option<u64>| read_events(addr, last);
    let all = read_events(None);
    assert!(all.windows(2).all(|w| w[0].0 < w[1].0));
    let done = all
        .iter()
        .find(|(_, k, d)| {
            k == "sweep" && d["data"]["state"] == "completed" && d["data"]["id"] == id.as_str()
        })
        .expect("the sweep's completion is an event");
    assert!(all.iter().any(|(_, k, _)| k == "stage"));
    let cut = all[all.len() / 2].0;
    let resumed = read_events(Some(cut));
    assert_eq!(resumed.first().map(|e| e.0), Some(cut + 1));
    assert!(resumed.iter().any(|e| e.0 == done.0));
    let metrics = http(addr, "GET", "/metrics", "");
    let text = String::from_utf8_lossy(&metrics.body);
    assert!(text.contains("scheimd_sweeps_completed_total 1"), "{text}");
    assert!(text.contains("scheimd_frames_stored_total 2"), "{text}");
    // Counters end in _total (scrapers rename those that do not); the build is named.
    for line in text.lines().filter(|l| l.starts_with("# TYPE ")) {
        let mut parts = line.split_whitespace().skip(2);
        let (name, kind) = (parts.next().unwrap(), parts.next().unwrap());
        assert_eq!(kind == "counter", name.ends_with("_total"), "{line}");
    }
    assert!(
        text.contains(&format!(
            "scheimd_build_info{{version=\"{}\"}} 1",
            env!("CARGO_PKG_VERSION")
        )),
        "{text}"
    );
    // Histograms: the sweep's duration, and each operation's latency.
    assert!(
        text.contains("scheimd_sweep_duration_seconds_count 1\n"),
        "{text}"
    );
    assert!(
        text.contains("scheimd_http_request_duration_seconds_bucket{operation=\"start_sweep\",le=\"+Inf\"} 1\n"),
        "{text}"
    );
    assert!(
        text.contains("scheimd_http_request_duration_seconds_count{operation=\"get_sweep\"}"),
        "{text}"
    );
    // OpenMetrics when asked: a counter's family without _total, its sample with, # EOF.
    let r = request(
        addr,
        "GET",
        "/metrics",
        &[("Accept", "application/openmetrics-text; version=1.0.0")],
        "",
    );
    let om = String::from_utf8_lossy(&r.body);
    assert!(
        r.header("content-type")
            .is_some_and(|c| c.starts_with("application/openmetrics-text")),
        "{:?}",
        r.header("content-type")
    );
    assert!(
        om.contains("# TYPE scheimd_http_requests counter\n"),
        "{om}"
    );
    assert!(om.contains("\nscheimd_http_requests_total "), "{om}");
    assert!(om.ends_with("# EOF\n"), "{om}");
}

/// Ids survive a restart: the daemon stopped and started again on the same storage issues
/// event and operation ids all above the first boot's. The first boot's last event id, given
/// as `Last-Event-ID`, is answered with a `reset` marker, then the second boot's events; the
/// first boot's operation id names nothing (404), not one of the second boot's operations.
#[test]
fn event_and_operation_ids_survive_a_restart() {
    let storage = temp_storage("restart-ids");
    let (last_event, first_op) = {
        let s = serve_rig(SimRigOptions::new(&storage));
        let r = http(
            s.addr,
            "POST",
            "/v1/stage/move",
            r#"{"sensor_distance_mm": 158.0}"#,
        );
        assert_eq!(r.status, 202);
        let url = r.json()["url"].as_str().unwrap().to_string();
        assert_eq!(wait_op(s.addr, &url)["state"], "succeeded");
        let events = read_events(s.addr, None);
        // The move's end is a stage event carrying where the axis ended.
        let ended = events
            .iter()
            .rev()
            .find(|(_, kind, _)| kind == "stage")
            .expect("a stage event");
        let axis = ended.2["data"]["axes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["axis"] == "sensor_distance")
            .unwrap()
            .clone();
        assert_eq!(axis["state"], "settled", "{axis}");
        assert!(
            (axis["measured"].as_f64().unwrap() - 158.0).abs() < 0.01,
            "{axis}"
        );
        let op: u64 = url.rsplit('/').next().unwrap().parse().unwrap();
        (events.last().expect("events").0, op)
    };
    std::thread::sleep(Duration::from_millis(5));
    let s = serve_rig(SimRigOptions::new(&storage));
    let text = read_event_text(s.addr, Some(last_event));
    let first_kind = text
        .lines()
        .find_map(|l| l.strip_prefix("event: "))
        .expect("an event");
    assert_eq!(first_kind.trim(), "reset", "{text}");
    let events = read_events(s.addr, Some(last_event));
    assert!(!events.is_empty(), "the new boot's events are replayed");
    assert!(events.iter().all(|e| e.0 > last_event), "{events:?}");
    // This boot's own ids resume as ever.
    let mid = events[events.len() / 2].0;
    assert!(!read_event_text(s.addr, Some(mid)).contains("event: reset"));
    let r = http(
        s.addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 159.0}"#,
    );
    let url = r.json()["url"].as_str().unwrap().to_string();
    let op: u64 = url.rsplit('/').next().unwrap().parse().unwrap();
    assert!(op > first_op, "{op} after {first_op}");
    assert_eq!(
        http(s.addr, "GET", &format!("/v1/operations/{first_op}"), "").status,
        404
    );
    let _ = std::fs::remove_dir_all(&storage);
}
