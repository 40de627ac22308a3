//! The closed loop on the built-in rig (config/sim.toml, whose `[sim.truth]` the daemon is never
//! told): calibrate from config/examples/calibration.json (20 views of that rig), run the
//! daemon's focus solve on a tilted plane target with and without the calibration, and hold
//! each answer against where the simulator's truth puts the plane of sharp focus at those axes
//! (found by the simulator's own ray tracing: rays from a sensor point back through its exit
//! pupil meet at the object point that is sharp there). Then the daemon as a process, with a
//! config that names the profile: `GET /v1/status` says which calibration is active, and a
//! focus request that leaves the lens to the rig answers in axis positions through it.

mod common;
#[path = "common/focus_truth.rs"]
mod focus_truth;
use focus_truth::{target, truth_error};

use nalgebra::Vector3;
use scheimd::api::calibration::{calibrate, CalibrationRequest};
use scheimd::api::optics::rig::RigContext;
use scheimd::api::optics::{focus_on, FocusRequest};
use scheimd::calibration::profile::{ActiveCalibration, Profile};
use scheimd::config::Config;
use scheimd::optics::{Axis, AxisLimits, PlaneSpec, Pose, RigGeometry, RigOptics};
use std::collections::BTreeMap;
use std::path::Path;

fn example() -> CalibrationRequest {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/examples/calibration.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).expect("example")).expect("parses")
}

/// The profile `scheimd calibrate --out` writes for the example, as JSON text.
fn profile_text() -> String {
    let result = calibrate(&example(), Path::new(".")).expect("calibrates");
    serde_json::to_string_pretty(&result).expect("encodes")
}

/// A calibration as the daemon holds it (the path is only a name here).
fn active(profile: Profile, rig: RigOptics) -> std::sync::Arc<ActiveCalibration> {
    std::sync::Arc::new(ActiveCalibration {
        path: "rig.json".into(),
        profile,
        rig,
    })
}

fn soft_limits(config: &Config) -> BTreeMap<Axis, AxisLimits> {
    config
        .axes
        .iter()
        .map(|a| {
            (
                a.axis,
                AxisLimits {
                    min: a.soft_min,
                    max: a.soft_max,
                },
            )
        })
        .collect()
}

/// The daemon's answer: axis positions that focus `target` with the sensor's three axes.
fn focus_axes(rig: &RigContext) -> Pose {
    focus_answer(rig).pose
}

fn focus_answer(rig: &RigContext) -> scheimd::api::optics::FocusResponse {
    let (c, n) = target();
    let req = FocusRequest {
        lens: None,
        pose: None,
        plane: PlaneSpec {
            point_mm: c.into(),
            normal: n.into(),
        },
        axes: vec![Axis::SensorTilt, Axis::SensorSwing, Axis::SensorDistance],
        limits: BTreeMap::new(),
        sensor: None,
        framing_px: None,
        apply: false,
        best_effort: false,
    };
    let resp = focus_on(&req, Some(rig)).expect("solves");
    assert!(resp.reachable, "{resp:?}");
    resp
}

#[test]
fn calibration_puts_the_plane_of_sharp_focus_where_it_was_asked() {
    let config = Config::builtin().expect("the built-in rig");
    let profile = Profile::parse(&profile_text()).expect("the profile reads back");
    let calibrated = profile
        .rig_optics(&config.lens, &config.sensor)
        .expect("for this lens and sensor");
    let now = Pose::fronto_parallel(170.0);
    let context = |optics: RigOptics, profile: Option<Profile>| RigContext {
        optics,
        axes_now: Some(now),
        soft_limits: soft_limits(&config),
        calibration: profile.map(|profile| active(profile, optics)),
    };
    let nominal = context(
        RigOptics {
            lens: config.lens,
            sensor: config.sensor,
            geometry: RigGeometry::nominal(),
        },
        None,
    );
    let before = truth_error(&config, &focus_axes(&nominal));
    let answer = focus_answer(&context(calibrated, Some(profile)));
    let after = truth_error(&config, &answer.pose);
    let sd = answer
        .rig
        .and_then(|r| r.uncertainty)
        .expect("a calibration with a covariance gives an uncertainty");
    eprintln!(
        "the calibration's own uncertainty there: {:.2} mm along z, {:.3} / {:.3} deg of tilt",
        sd.offset_mm, sd.tilt_deg[0], sd.tilt_deg[1]
    );
    eprintln!(
        "plane of sharp focus vs the target (truth): uncalibrated {:+.2} mm at the centre, \
         {:.3} deg, worst blur {:.1} um; calibrated {:+.2} mm, {:.3} deg, worst blur {:.1} um",
        before.0, before.1, before.2, after.0, after.1, after.2
    );
    // Uncalibrated, the lens sits 0.8 mm nearer the sensor than its profile says and the
    // sensor 0.3 mm further: the plane of focus lands a hundred mm off, past the depth of field.
    assert!(before.0.abs() > 50.0, "{before:?}");
    // Calibrated, within what the calibration's own uncertainty allows: the sensor distance
    // and pupil are known to about 0.1 mm, which a 150 mm lens at 2 m magnifies some 180 times.
    assert!(
        after.0.abs() < 0.25 * before.0.abs(),
        "{after:?} vs {before:?}"
    );
    assert!(after.0.abs() < 30.0, "{after:?}");
    assert!(after.1 < before.1.max(0.5), "{after:?} vs {before:?}");
    assert!(after.2 < 0.2 * before.2, "{after:?} vs {before:?}");
    // And the error is what the calibration's covariance says it may be: within three of its
    // standard deviations, where the uncalibrated error is far outside them.
    assert!(after.0.abs() <= 3.0 * sd.offset_mm, "{after:?} vs {sd:?}");
    assert!(before.0.abs() > 3.0 * sd.offset_mm, "{before:?} vs {sd:?}");
    let tilt_sd = sd.tilt_deg[0].hypot(sd.tilt_deg[1]);
    assert!(after.1 <= 3.0 * tilt_sd, "{after:?} vs {sd:?}");
}

/// config/sim.toml in `dir`, its lens profile by absolute path, naming `calibration`.
fn config_naming(dir: &Path, calibration: &str) -> std::path::PathBuf {
    let root = env!("CARGO_MANIFEST_DIR");
    let text = std::fs::read_to_string(format!("{root}/config/sim.toml")).expect("sim.toml");
    let lens_line = "lens = { profile = \"lenses/iris-150mm.json\" }";
    assert!(
        text.contains(lens_line),
        "config/sim.toml names its lens so"
    );
    let text = text.replace(
        lens_line,
        &format!(
            "lens = {{ profile = \"{root}/config/lenses/iris-150mm.json\" }}\ncalibration = \"{calibration}\""
        ),
    );
    let path = dir.join("sim.toml");
    std::fs::write(&path, text).expect("write config");
    path
}

fn check_config(path: &Path) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_scheimd"))
        .arg("check-config")
        .arg(path)
        .output()
        .expect("runs")
}

#[test]
fn a_config_that_names_a_profile_runs_the_daemon_through_it() {
    let dir = common::temp_storage("calibration-loop");
    std::fs::create_dir_all(&dir).expect("dir");
    let text = profile_text();
    std::fs::write(dir.join("rig.json"), &text).expect("profile");
    let profile = Profile::parse(&text).expect("reads back");

    // check-config explains it; a profile of another lens is refused, naming `calibration`.
    let config = config_naming(&dir, "rig.json");
    let out = check_config(&config);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{said} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        said.contains("calibration: ") && said.contains("rig.json"),
        "{said}"
    );
    let mut other: serde_json::Value = serde_json::from_str(&text).expect("json");
    other["lens"]["focal_length_mm"] = 151.0.into();
    std::fs::write(dir.join("other.json"), other.to_string()).expect("other profile");
    let out = check_config(&config_naming(&dir, "other.json"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("calibration") && err.contains("another lens"),
        "{err}"
    );
    let out = check_config(&config_naming(&dir, "missing.json"));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("calibration"));

    // The daemon on that config.
    let config = config_naming(&dir, "rig.json");
    let storage = dir.join("sweeps");
    let args: Vec<&std::ffi::OsStr> = vec![
        "serve".as_ref(),
        "--config".as_ref(),
        config.as_os_str(),
        "--bind".as_ref(),
        "127.0.0.1:0".as_ref(),
        "--storage".as_ref(),
        storage.as_os_str(),
    ];
    let (mut daemon, addr) = common::spawn_scheimd(&args, &[]);
    common::home(addr);
    let status = common::http(addr, "GET", "/v1/status", "").json();
    let cal = &status["calibration"];
    assert!(
        cal["path"]
            .as_str()
            .is_some_and(|p| p.ends_with("rig.json")),
        "{cal}"
    );
    assert_eq!(cal["provenance"]["views"], 25);
    assert_eq!(cal["provenance"]["date"], profile.provenance.date.as_str());

    // Focus on the target, the lens left to the rig: axis positions back, and the optical
    // pose they give, the calibration's zeros between them.
    let (c, n) = target();
    let body = serde_json::json!({
        "plane": {"point_mm": [c.x, c.y, c.z], "normal": [n.x, n.y, n.z]},
        "axes": ["lens_tilt", "sensor_distance"],
    });
    let r = common::http(addr, "POST", "/v1/optics/focus", &body.to_string());
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    let zero = &profile.parameters.axis_zero;
    let optical = &v["rig"]["optical_pose"];
    let pose = &v["pose"];
    let diff = |k: &str| optical[k].as_f64().unwrap() - pose[k].as_f64().unwrap();
    assert!(
        (diff("lens_tilt_deg") - zero.lens_tilt_deg).abs() < 1e-9,
        "{v}"
    );
    assert!(
        (diff("sensor_distance_mm") - zero.sensor_distance_mm).abs() < 1e-9,
        "{v}"
    );
    assert!(v["rig"]["calibration"]["path"].is_string(), "{v}");
    let sd = v["rig"]["uncertainty"]["offset_mm"]
        .as_f64()
        .expect("an uncertainty");
    assert!(sd > 0.0 && sd.is_finite(), "{v}");
    // Limits the wrong way round are a problem naming them, not a failure (schemathesis found
    // the solve's start clamping into them panic).
    let mut reversed = body.clone();
    reversed["limits"] = serde_json::json!({"lens_tilt": {"min": 5.0, "max": -5.0}});
    let r = common::http(addr, "POST", "/v1/optics/focus", &reversed.to_string());
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "limits.lens_tilt", "{}", r.text());
    let r = common::http(
        addr,
        "POST",
        "/v1/optics/volume",
        &serde_json::json!({
            "volume": {"center_mm": [0.0, 0.0, -2000.0], "size_mm": [40.0, 30.0, 100.0]},
            "coc_um": 10.0,
            "axes": ["lens_tilt", "sensor_distance"],
            "limits": {"sensor_distance": {"min": 190.0, "max": 150.0}},
        })
        .to_string(),
    );
    assert_eq!(r.status, 422, "{}", r.text());
    // With a lens, the request is the calculator it was: no rig in the answer.
    let mut with_lens = body.clone();
    with_lens["lens"] = serde_json::to_value(profile.lens).expect("lens");
    with_lens["pose"] = pose.clone();
    let r = common::http(addr, "POST", "/v1/optics/focus", &with_lens.to_string());
    assert_eq!(r.status, 200, "{}", r.text());
    assert!(r.json().get("rig").is_none());
    // A lens without a pose is a problem naming pose.
    let mut no_pose = body.clone();
    no_pose["lens"] = with_lens["lens"].clone();
    let r = common::http(addr, "POST", "/v1/optics/focus", &no_pose.to_string());
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "pose", "{}", r.text());
    let _ = daemon.kill();
    let _ = daemon.wait();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn without_a_rig_the_lens_is_required() {
    let (c, n) = target();
    let req = FocusRequest {
        lens: None,
        pose: Some(Pose::fronto_parallel(170.0)),
        plane: PlaneSpec {
            point_mm: c.into(),
            normal: n.into(),
        },
        axes: vec![Axis::SensorDistance],
        limits: BTreeMap::new(),
        sensor: None,
        framing_px: None,
        apply: false,
        best_effort: false,
    };
    let e = scheimd::api::optics::focus(&req).expect_err("no lens, no rig");
    assert_eq!(e.field.as_deref(), Some("lens"));
}

/// Where the plane of sharp focus of `optics` at `axes` crosses the line along z through `at`.
fn focus_z(optics: &RigOptics, axes: &Pose, at: &Vector3<f64>) -> f64 {
    let im = scheimd::optics::Imaging::new(&optics.lens, &optics.geometry.optical(axes))
        .expect("a pose the model takes");
    let p = im.plane_of_sharp_focus().expect("a plane of sharp focus");
    (p.offset_mm - p.normal.x * at.x - p.normal.y * at.y) / p.normal.z
}

/// Issue 13's cross-validation: two calibrations from disjoint halves of the views (alternate
/// stage poses of each placement) predict the plane of
/// sharp focus at the same axes; their difference must be what their uncertainties allow.
#[test]
fn two_halves_of_the_views_agree_within_their_uncertainty() {
    let config = Config::builtin().expect("the built-in rig");
    let full = example();
    let mut seen = BTreeMap::new();
    let mut halves = [full.clone(), full.clone()];
    for h in &mut halves {
        h.views.clear();
    }
    for v in &full.views {
        let k = seen.entry(v.placement).or_insert(0usize);
        // Alternate within a placement, starting on the other half every other placement, so
        // that both halves have views at best focus (each placement's last).
        let p = v.placement.unwrap_or(0) as usize;
        halves[(*k + p) % 2].views.push(v.clone());
        *k += 1;
    }
    let (c, _) = target();
    let now = Pose::fronto_parallel(170.0);
    let fits: Vec<(f64, f64)> = halves
        .iter()
        .map(|req| {
            let text = serde_json::to_string(&calibrate(req, Path::new(".")).expect("a half fits"))
                .expect("encodes");
            let profile = Profile::parse(&text).expect("reads back");
            let optics = profile
                .rig_optics(&config.lens, &config.sensor)
                .expect("for this rig");
            let rig = RigContext {
                optics,
                axes_now: Some(now),
                soft_limits: soft_limits(&config),
                calibration: Some(active(profile, optics)),
            };
            // Axes that focus near the target's distance (2 m), the sensor turned a little.
            let axes = Pose {
                sensor_tilt: 2f64.to_radians(),
                sensor_swing: (-1f64).to_radians(),
                sensor_distance_mm: 161.5,
                ..now
            };
            let sd = rig.uncertainty(&axes, &c).expect("an uncertainty");
            (focus_z(&rig.optics, &axes, &c), sd.offset_mm)
        })
        .collect();
    let diff = fits[0].0 - fits[1].0;
    let sd = fits[0].1.hypot(fits[1].1);
    eprintln!(
        "halves: plane of sharp focus at z {:.2} (sd {:.2}) and {:.2} (sd {:.2}) mm; difference \
         {diff:+.2} mm, {:.2} of its sd",
        fits[0].0,
        fits[0].1,
        fits[1].0,
        fits[1].1,
        diff.abs() / sd
    );
    assert!(diff.abs() <= 3.0 * sd, "{fits:?}");
    // Each half knows the plane less well than all the views do (sd 0.7 mm at the target),
    // but within the depth of field (some 15 mm here).
    assert!(fits.iter().all(|f| f.1 > 0.0 && f.1 < 5.0), "{fits:?}");
}
