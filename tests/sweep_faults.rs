//! Sweeps when the hardware fails, through the simulator's fault injection: dropped frames are
//! retried and never stored as good; an unplugged camera or a stage reset ends the sweep as
//! failed with every frame so far kept; the rig recovers for the next sweep.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use serde_json::json;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

fn start(addr: std::net::SocketAddr, frames: usize) -> String {
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 150.0 + frames as f64 - 1.0, "step": 1.0 }, "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    r.json()["id"].as_str().unwrap().to_string()
}

/// In software trigger, a frame is retried at once (tests/triggered_sweep.rs has a triggered
/// run's dropped frames taken again after the run).
#[test]
fn dropped_frames_are_retried_and_the_sweep_completes() {
    let s = serve_rig(SimRigOptions::new(temp_storage("faults-drop")));
    *s.rig.camera_faults.drop_rate.lock().unwrap() = 0.3;
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 161.0, "step": 1.0 }, "format": "png", "trigger": "software" });
    let r = http(s.addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(s.addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["frames"].as_array().unwrap().len(), 12);
    let seqs = frames_are_whole(s.addr, &id, &m);
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    // Frames were lost on the way, and none of them was stored: sequence numbers skip.
    let metrics = String::from_utf8(http(s.addr, "GET", "/metrics", "").body).unwrap();
    let retried: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("scheimd_frames_retried_total "))
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(retried >= 1.0, "{metrics}");
    let last = m["frames"][11]["camera_sequence"].as_u64().unwrap();
    assert_eq!(
        last,
        12 + retried as u64,
        "every retry used one camera frame"
    );
}

/// A frame that never comes (a missed trigger, a frame lost whole) is taken again once; a
/// camera that stays silent fails the sweep naming the timeout, and the next sweep runs.
#[test]
fn a_frame_that_never_comes_is_taken_again_and_a_silent_camera_fails_the_sweep() {
    let s = serve_rig(SimRigOptions::new(temp_storage("faults-vanish")));
    let vanish = |n: u32| s.rig.camera_faults.vanish.store(n, Ordering::SeqCst);
    // Software-triggered: a triggered run's frames are judged by its own rules
    // (tests/triggered_sweep.rs).
    let start = |addr, frames: usize| {
        let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 150.0 + frames as f64 - 1.0, "step": 1.0 }, "format": "png", "trigger": "software" });
        let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
        assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
        r.json()["id"].as_str().unwrap().to_string()
    };
    vanish(1);
    let id = start(s.addr, 3);
    let m = wait_sweep(s.addr, &id, Duration::from_secs(30));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["frames"].as_array().unwrap().len(), 3);
    frames_are_whole(s.addr, &id, &m);
    assert_eq!(s.rig.camera_faults.vanish.load(Ordering::SeqCst), 0);

    vanish(u32::MAX);
    let started = Instant::now();
    let id = start(s.addr, 3);
    let m = wait_sweep(s.addr, &id, Duration::from_secs(30));
    assert_eq!(m["state"], "failed", "{m}");
    assert!(
        m["error"].as_str().unwrap().contains("no frame within"),
        "{m}"
    );
    assert_eq!(m["frames"].as_array().unwrap().len(), 0);
    // Two tries of some two seconds each, not five.
    assert!(
        started.elapsed() < Duration::from_secs(8),
        "{:?}",
        started.elapsed()
    );

    vanish(0);
    let again = start(s.addr, 3);
    assert_eq!(
        wait_sweep(s.addr, &again, Duration::from_secs(30))["state"],
        "completed"
    );
}

#[test]
fn an_unplugged_camera_fails_the_sweep_keeps_its_frames_and_recovers() {
    let s = serve_rig(SimRigOptions::new(temp_storage("faults-camera")));
    let id = start(s.addr, 30);
    wait_frames(s.addr, &id, 2);
    s.rig
        .camera_faults
        .disconnected
        .store(true, Ordering::SeqCst);
    let m = wait_sweep(s.addr, &id, Duration::from_secs(30));
    assert_eq!(m["state"], "failed", "{m}");
    assert!(m["error"].as_str().unwrap().contains("camera"), "{m}");
    let kept = m["frames"].as_array().unwrap().len();
    assert!((2..30).contains(&kept), "{kept}");
    let seqs = frames_are_whole(s.addr, &id, &m);
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    // Plugged back in, the camera takes a frame in software (the run could not put its
    // settings back while it was gone: it must not be left waiting for a trigger edge), and
    // the next sweep runs.
    s.rig
        .camera_faults
        .disconnected
        .store(false, Ordering::SeqCst);
    let r = http(s.addr, "GET", "/v1/camera/frame", "");
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let again = start(s.addr, 3);
    let m = wait_sweep(s.addr, &again, Duration::from_secs(30));
    assert_eq!(m["state"], "completed", "{m}");
}

#[test]
fn a_stage_reset_mid_sweep_fails_it_and_the_axes_need_homing() {
    let s = serve_rig(SimRigOptions::new(temp_storage("faults-reset")));
    let id = start(s.addr, 30);
    wait_frames(s.addr, &id, 2);
    s.rig.stage_sim.control("reset");
    let m = wait_sweep(s.addr, &id, Duration::from_secs(30));
    assert_eq!(m["state"], "failed", "{m}");
    assert!(m["frames"].as_array().unwrap().len() >= 2);
    let seqs = frames_are_whole(s.addr, &id, &m);
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let st = http(s.addr, "GET", "/v1/status", "").json();
        if st["stage"]["axes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|a| a["needs_home"] == true)
        {
            break;
        }
        assert!(Instant::now() < deadline, "{st}");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Until homed, a sweep is refused before it exists.
    let body = json!({ "poses": [{ "sensor_distance_mm": 160.0 }] });
    let r = http(s.addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.body));
    assert!(r.json()["type"].as_str().unwrap().ends_with("needs-home"));
    let r = http(s.addr, "POST", "/v1/stage/home", "");
    assert_eq!(
        wait_op(s.addr, r.json()["url"].as_str().unwrap())["state"],
        "succeeded"
    );
    let again = start(s.addr, 3);
    assert_eq!(
        wait_sweep(s.addr, &again, Duration::from_secs(30))["state"],
        "completed"
    );
}
