//! The sweeps the soak runs back to back, and their checks against the simulator's truth (every
//! frame's recorded pose against the pose it was truly exposed at).

use crate::hardware::sim_rig::sim_rig_axes;
use crate::loopback::{rss_kib, Conn};
use crate::optics::Axis;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

#[derive(Debug, Default)]
pub(super) struct SweepTally {
    pub(super) by_state: BTreeMap<String, u64>,
    /// Sweeps that had not ended a while after they should have.
    pub(super) stuck: u64,
    pub(super) frames: u64,
    pub(super) mislabelled: u64,
    /// Frames whose exposure had left the simulator's log before they were checked.
    pub(super) unverified: u64,
    pub(super) worst_label_error_steps: f64,
    pub(super) refused: u64,
    /// The first few mislabelled frames, in full, for the report.
    pub(super) mislabelled_frames: Vec<Value>,
}

/// How many mislabelled frames the report describes.
pub(super) const MISLABELLED_REPORTED: usize = 10;

/// The one place the soak's requests could fail: named errors, never a panic.
pub(super) fn io(e: std::io::Error) -> String {
    e.to_string()
}

/// Waits for `url`'s `key` to leave "running", at most `within`.
pub(super) fn wait_done(
    c: &mut Conn,
    url: &str,
    within: Duration,
) -> Result<Option<Value>, String> {
    let deadline = Instant::now() + within;
    loop {
        let v = c.json("GET", url, "").map_err(io)?;
        if v["state"].as_str().is_some_and(|s| s != "running") {
            return Ok(Some(v));
        }
        if Instant::now() > deadline {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Brings the rig back to where a sweep can run: link up, faults cleared, every axis homed.
pub(super) fn recover(c: &mut Conn, until: Instant) -> Result<bool, String> {
    while Instant::now() < until {
        let st = c.json("GET", "/v1/status", "").map_err(io)?;
        let stage = &st["stage"];
        if stage["link_up"] != true {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        if stage["faults"].as_u64().unwrap_or(0) != 0 {
            c.call("POST", "/v1/stage/clear-faults", "").map_err(io)?;
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        let needs_home = stage["axes"]
            .as_array()
            .is_some_and(|a| a.iter().any(|x| x["needs_home"] == true));
        if !needs_home {
            return Ok(true);
        }
        let op = c.json("POST", "/v1/stage/home", "").map_err(io)?;
        if let Some(url) = op["url"].as_str() {
            wait_done(c, url, Duration::from_secs(120))?;
        } else {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    Ok(false)
}

/// Compares a manifest's frames with the simulator's exposure log.
pub(super) fn check_frames(
    manifest: &Value,
    exposures: &crate::hardware::sim_camera::ExposureLog,
    t: &mut SweepTally,
) {
    let steps: BTreeMap<Axis, f64> = sim_rig_axes()
        .iter()
        .map(|a| (a.axis, a.steps_per_unit))
        .collect();
    for f in manifest["frames"].as_array().into_iter().flatten() {
        t.frames += 1;
        let Some(pose) = f["camera_sequence"]
            .as_u64()
            .and_then(|s| exposures.pose(s))
        else {
            t.unverified += 1;
            continue;
        };
        let mut worst = 0.0f64;
        let mut wrong = Vec::new();
        for (&axis, &per_unit) in &steps {
            let Some(labelled) = f["measured"][axis.to_string()].as_f64() else {
                continue;
            };
            let truth = axis.to_external(pose.get(axis));
            let error = (truth - labelled).abs() * per_unit;
            worst = worst.max(error);
            if error > 2.0 {
                wrong.push(
                    json!({ "axis": axis.to_string(), "labelled": labelled, "truth": truth }),
                );
            }
        }
        t.worst_label_error_steps = t.worst_label_error_steps.max(worst);
        if worst > 2.0 {
            t.mislabelled += 1;
            if t.mislabelled_frames.len() < MISLABELLED_REPORTED {
                t.mislabelled_frames.push(json!({
                    "sweep": manifest["id"], "kind": manifest["kind"], "state": manifest["state"],
                    "index": f["index"], "camera_sequence": f["camera_sequence"],
                    "host_time_ms": f["host_time_ms"], "settled_ms": f["settled_ms"],
                    "setpoints": f["setpoints"], "wrong": wrong,
                }));
            }
        }
    }
}

/// The sweeps the soak alternates: a focal scan and a lens-tilt scan, in software trigger.
/// The soak runs the stage faster than life (`time_scale`) while the simulated camera exposes
/// in real time, so a triggered run's pose hold (in the stage's time) would be shorter than
/// the camera's exposure: the triggered runs are proved at real time, by
/// tests/triggered_sweep.rs.
pub(super) fn sweep_bodies() -> [Value; 2] {
    [
        json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 165.0, "step": 1.5 }, "format": "tiff", "trigger": "software" }),
        json!({ "scan": { "axis": "lens_tilt", "start": -2.0, "stop": 2.0, "step": 0.5 }, "format": "tiff", "trigger": "software" }),
    ]
}

/// Sweeps back to back until `until`; each is checked, then deleted (the disk stays small).
pub(super) fn run_sweeps(
    addr: SocketAddr,
    exposures: &crate::hardware::sim_camera::ExposureLog,
    until: Instant,
    warm: &Mutex<Option<u64>>,
) -> Result<SweepTally, String> {
    let mut c = Conn::open(addr).map_err(io)?;
    let mut t = SweepTally::default();
    let bodies = sweep_bodies();
    let mut n = 0usize;
    while Instant::now() < until {
        if !recover(&mut c, until)? {
            break;
        }
        let body = &bodies[n % bodies.len()];
        n += 1;
        let (status, reply) = c
            .call("POST", "/v1/sweeps", &body.to_string())
            .map_err(io)?;
        let reply: Value = serde_json::from_slice(&reply).unwrap_or(Value::Null);
        let Some(id) = reply["id"].as_str().map(str::to_string) else {
            // Refused (a fault between the recovery and the start): counted, tried again.
            if status >= 500 {
                return Err(format!("POST /v1/sweeps answered {status}: {reply}"));
            }
            t.refused += 1;
            continue;
        };
        let url = format!("/v1/sweeps/{id}");
        let manifest = match wait_done(&mut c, &url, Duration::from_secs(120))? {
            Some(m) => m,
            None => {
                t.stuck += 1;
                c.call("POST", &format!("{url}/cancel"), "").map_err(io)?;
                match wait_done(&mut c, &url, Duration::from_secs(30))? {
                    Some(m) => m,
                    None => continue,
                }
            }
        };
        let state = manifest["state"].as_str().unwrap_or("?").to_string();
        *t.by_state.entry(state).or_default() += 1;
        check_frames(&manifest, exposures, &mut t);
        c.call("DELETE", &url, "").map_err(io)?;
        if let Ok(mut w) = warm.lock() {
            w.get_or_insert_with(rss_kib);
        }
    }
    Ok(t)
}
