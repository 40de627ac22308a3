//! Triggered sweeps on the built-in rig, checked against the simulator's truth of every
//! exposure (where the axes truly were from its start to its end, which the daemon never
//! sees): every frame exposed at rest, at the pose its record gives; through a lossy link; a
//! trigger the camera misses, or a frame it drops, fails that frame, which is taken again in
//! software after the run, and no other frame takes its pose; a camera with no trigger input
//! falls back to the software trigger, or refuses when one was required.

mod common;

use common::{http, serve_rig, temp_storage, wait_sweep, Served};
use scheimd::optics::Axis;
use scheimd::rig::sim::SimRigOptions;
use serde_json::{json, Value};
use std::time::Duration;

/// A focal scan of 21 frames, 0.5 mm apart.
fn scan(trigger: &str) -> String {
    json!({
        "scan": {"axis": "sensor_distance", "start": 150.0, "stop": 160.0, "step": 0.5},
        "quality": false,
        "format": "png",
        "trigger": trigger,
    })
    .to_string()
}

fn run_sweep(s: &Served, body: &str) -> Value {
    let r = http(s.addr, "POST", "/v1/sweeps", body);
    assert_eq!(r.status, 202, "{}", r.text());
    let id = r.json()["id"].as_str().expect("id").to_string();
    wait_sweep(s.addr, &id, Duration::from_secs(60))
}

/// Every stored frame was exposed with no axis moving, at the pose its record measured and
/// asked for (the truth's, to a step); returns the frames' indices.
fn check_frames_against_truth(s: &Served, manifest: &Value) -> Vec<u64> {
    let frames = manifest["frames"].as_array().expect("frames");
    let mut indices = Vec::new();
    for f in frames {
        let seq = f["camera_sequence"].as_u64().expect("sequence");
        let truth = s
            .rig
            .exposures
            .truth(seq)
            .expect("the simulator saw the exposure");
        assert!(
            truth.motion < 1e-9,
            "frame {}: the stage moved {} during the exposure",
            f["index"],
            truth.motion
        );
        let d = truth.middle.get(Axis::SensorDistance);
        let measured = f["measured"]["sensor_distance"].as_f64().expect("measured");
        let asked = f["setpoints"]["sensor_distance"]
            .as_f64()
            .expect("setpoint");
        assert!(
            (measured - d).abs() <= 1.5e-3,
            "frame {}: recorded {measured}, truly {d}",
            f["index"]
        );
        assert!(
            (asked - d).abs() <= 1.5e-3,
            "frame {}: asked {asked}, truly {d}",
            f["index"]
        );
        indices.push(f["index"].as_u64().expect("index"));
    }
    indices
}

#[test]
fn a_triggered_sweep_exposes_every_frame_at_rest_at_its_recorded_pose() {
    let s = serve_rig(SimRigOptions::new(temp_storage("triggered")));
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["triggered_by"], "hardware");
    let indices = check_frames_against_truth(&s, &m);
    assert_eq!(indices, (0..21).collect::<Vec<_>>());
    // The same through the default (auto): hardware, since both ends have it.
    let m = run_sweep(&s, &scan("auto"));
    assert_eq!(
        (m["state"].as_str(), m["triggered_by"].as_str()),
        (Some("completed"), Some("hardware"))
    );
    let triggered = bound_parts(&m);
    // And in software, for the record: at rest too, one round trip a frame.
    let m = run_sweep(&s, &scan("software"));
    assert_eq!(m["triggered_by"], "software");
    assert_eq!(check_frames_against_truth(&s, &m).len(), 21);
    // The manifests' bounds: the same moves and exposures either way (each sweep began where
    // the one before ended, at 160 mm, so its first move is the 10 mm back to 150); every
    // readout shows in software, only the last one when triggered on this global shutter.
    let software = bound_parts(&m);
    let readout_s = m["frames"][0]["readout_us"].as_f64().expect("readout") * 1e-6;
    for (t, s) in triggered.iter().zip(&software).take(3) {
        assert!((t - s).abs() < 1e-9, "{triggered:?} against {software:?}");
    }
    assert!((triggered[3] - readout_s).abs() < 1e-9, "{triggered:?}");
    assert!(
        (software[3] - 21.0 * readout_s).abs() < 1e-9,
        "{software:?}"
    );
}

/// A completed sweep's bound from its manifest: moves, settles, exposures, readouts (s),
/// checked to add up and to lie under what the sweep took, for a sweep that began where the
/// one before it ended (160 mm).
fn bound_parts(m: &Value) -> [f64; 4] {
    let b = &m["bound"];
    let part = |k: &str| b[k].as_f64().unwrap_or_else(|| panic!("bound.{k}: {m}"));
    let parts = [
        part("moves_s"),
        part("settles_s"),
        part("exposures_s"),
        part("readouts_s"),
    ];
    assert!(
        (parts.iter().sum::<f64>() - part("bound_s")).abs() < 1e-9,
        "{b}"
    );
    assert!(parts.iter().all(|p| *p > 0.0), "{b}");
    // No sweep beats physics.
    assert!(part("took_s") >= part("bound_s"), "{b}");
    let began = m["start_pose"]["sensor_distance"].as_f64().expect("start");
    assert!((began - 160.0).abs() < 1e-3, "{m}");
    parts
}

#[test]
fn a_triggered_sweep_through_a_lossy_link_loses_and_mislabels_nothing() {
    let s = serve_rig(SimRigOptions::new(temp_storage("triggered-lossy")));
    s.rig.stage_sim.control("drop-rate 0.01");
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(
        check_frames_against_truth(&s, &m),
        (0..21).collect::<Vec<_>>()
    );
    let stats: Value =
        serde_json::from_str(&s.rig.stage_sim.query("stats").expect("stats")).expect("json");
    assert!(stats["bytes_dropped"].as_u64().unwrap_or(0) > 0, "{stats}");
}

#[test]
fn a_missed_trigger_fails_its_frame_and_no_other_frame_takes_its_pose() {
    let s = serve_rig(SimRigOptions::new(temp_storage("triggered-missed")));
    // Pulse 1 is the run's clock step's (a pulse where the stage stands), pulses 2.. frames
    // 0..: the fifth from now is frame 3's.
    s.rig.stage_sim.control("miss-trigger 5");
    let m = run_sweep(&s, &scan("hardware"));
    // Frame 3 had no exposure in the run: it was taken again, in software, after frame 20.
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["retaken_frames"], json!([3]), "{m}");
    let indices = check_frames_against_truth(&s, &m);
    assert_eq!(indices, (0..21).collect::<Vec<_>>());
    let seq = |i: usize| {
        m["frames"][i]["camera_sequence"]
            .as_u64()
            .expect("sequence")
    };
    assert!(
        seq(3) > seq(20),
        "frame 3 was exposed after the run: {} vs {}",
        seq(3),
        seq(20)
    );
    assert!((0..20)
        .filter(|i| *i != 2 && *i != 3)
        .all(|i| seq(i) < seq(i + 1)));
    // The next sweep is whole at once.
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert!(m.get("retaken_frames").is_none(), "{m}");
}

/// A run none of whose frames was labelled: every one taken again in software, each at its
/// own pose.
fn every_frame_taken_again(s: &Served, m: &Value) {
    assert_eq!(
        m["retaken_frames"],
        json!((0..21).collect::<Vec<_>>()),
        "{m}"
    );
    assert_eq!(
        check_frames_against_truth(s, m),
        (0..21).collect::<Vec<_>>()
    );
}

/// The run's first pulse is its clock step's, where the stage stands: a camera that misses it
/// makes the sweep's first frame the first to come, and taken for the clock's, every frame
/// after would be labelled one pulse late (at the pose of the frame before). None is: the
/// run's frames are not labelled, every frame is taken again in software, at its own pose.
#[test]
fn a_missed_clock_pulse_mislabels_no_frame() {
    let s = serve_rig(SimRigOptions::new(temp_storage("triggered-clock-missed")));
    s.rig.stage_sim.control("miss-trigger 1");
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["triggered_by"], "hardware");
    every_frame_taken_again(&s, &m);
    // The next sweep is whole at once.
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert!(m.get("retaken_frames").is_none(), "{m}");
    assert_eq!(check_frames_against_truth(&s, &m).len(), 21);
}

/// A run soon after a whole one takes the clocks' offset that one ended with, and has no clock
/// step: a camera that misses the run's first pulse misses frame 0's, and frame 0 alone is
/// taken again. A run with a missed pulse keeps no clock; a camera that failed since the last
/// whole run may have a new clock: the next run has its clock step again (whose missed pulse
/// leaves no frame labelled: all taken again).
#[test]
fn a_run_soon_after_another_keeps_its_clock_until_the_camera_fails() {
    use std::sync::atomic::Ordering;
    let s = serve_rig(SimRigOptions::new(temp_storage("triggered-clock-kept")));
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    s.rig.stage_sim.control("miss-trigger 1");
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["retaken_frames"], json!([0]), "{m}");
    assert_eq!(
        check_frames_against_truth(&s, &m),
        (0..21).collect::<Vec<_>>()
    );
    // A whole run keeps its clock again (the one with a missed pulse did not) ...
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert!(m.get("retaken_frames").is_none(), "{m}");
    // ... but unplugged, the camera fails a frame; plugged back in, its clock is not trusted.
    s.rig
        .camera_faults
        .disconnected
        .store(true, Ordering::SeqCst);
    let r = http(s.addr, "GET", "/v1/camera/frame", "");
    assert_ne!(r.status, 200, "a frame from an unplugged camera");
    s.rig
        .camera_faults
        .disconnected
        .store(false, Ordering::SeqCst);
    s.rig.stage_sim.control("miss-trigger 1");
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    every_frame_taken_again(&s, &m);
}

#[test]
fn dropped_frames_of_a_triggered_run_are_taken_again() {
    let s = serve_rig(SimRigOptions::new(temp_storage("triggered-dropped")));
    *s.rig.camera_faults.drop_rate.lock().unwrap() = 0.2;
    let m = run_sweep(&s, &scan("hardware"));
    *s.rig.camera_faults.drop_rate.lock().unwrap() = 0.0;
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(
        check_frames_against_truth(&s, &m),
        (0..21).collect::<Vec<_>>()
    );
    let retaken = m["retaken_frames"].as_array().map_or(0, |r| r.len());
    assert!(
        retaken > 0,
        "20 % of the frames dropped and none retaken: {m}"
    );
}

#[test]
fn without_a_trigger_cable_a_sweep_triggers_in_software_or_says_why_it_cannot() {
    let s = serve_rig(SimRigOptions {
        trigger_wired: false,
        ..SimRigOptions::new(temp_storage("triggered-none"))
    });
    let m = run_sweep(&s, &scan("auto"));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(m["triggered_by"], "software");
    assert_eq!(check_frames_against_truth(&s, &m).len(), 21);
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "failed", "{m}");
    assert!(
        m["error"]
            .as_str()
            .is_some_and(|e| e.contains("no trigger input")),
        "{m}"
    );
    assert_eq!(m["frames"].as_array().map(|f| f.len()), Some(0));
    // The camera is left as it was: a frame for a viewer still comes.
    assert_eq!(http(s.addr, "GET", "/v1/camera/frame", "").status, 200);
    // And the API refuses the mode a sweep keeps for itself.
    let settings = http(s.addr, "GET", "/v1/camera/settings", "").json();
    let mut hw = settings.clone();
    hw["trigger"] = json!("hardware");
    let r = http(s.addr, "PUT", "/v1/camera/settings", &hw.to_string());
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "trigger");
}

/// A rolling shutter reads its rows out one line time apart, each exposing after the one
/// before: the controller holds the pose through the readout too, so every row band of every
/// frame sees the stage at rest (the truth samples each band at its mid-exposure).
#[test]
fn a_rolling_shutter_holds_the_pose_through_its_readout() {
    use scheimd::hardware::sim_camera::{Shutter, SimCameraOptions};
    let s = serve_rig(SimRigOptions {
        camera: SimCameraOptions {
            shutter: Shutter::Rolling,
            ..SimCameraOptions::default()
        },
        ..SimRigOptions::new(temp_storage("triggered-rolling"))
    });
    let m = run_sweep(&s, &scan("hardware"));
    assert_eq!(m["state"], "completed", "{m}");
    assert_eq!(
        check_frames_against_truth(&s, &m),
        (0..21).collect::<Vec<_>>()
    );
}
