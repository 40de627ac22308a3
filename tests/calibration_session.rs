//! Calibrating the built-in rig over the API, as an operator would: the daemon as a process on
//! config/sim.toml (whose `[sim.truth]` it is never told), a chessboard staged in the simulated
//! camera's scene (`PUT /v1/sim/scene`) at five placements, each seen at four stage poses
//! (`POST /v1/stage/move`), each view captured into a calibration session (the daemon's frame,
//! its detector, the axes it reports), solved as an operation and applied. The test plays the
//! operator who looks at the screen: it places the board where the camera sees it, with the
//! simulator's rig, and holds what the daemon found against the truth it never saw. Then the
//! closed loop: the daemon's focus on a tilted plane target before and after the apply, each
//! held against where the truth puts the plane of sharp focus at the answered axes.

mod common;
#[path = "common/focus_truth.rs"]
mod focus_truth;
#[path = "common/rng.rs"]
mod rng;

use common::{http, wait_op, Reply};
use focus_truth::{sharpest_sensor_distance, target, truth_error};
use nalgebra::Vector3;
use rng::Rng;
use scheim_sim::camera::scene::{PreparedPlane, Scene, Texture, TexturedPlane};
use scheimd::calibration::profile::Profile;
use scheimd::calibration::Board;
use scheimd::config::Config;
use scheimd::optics::{frames::rotation, Imaging, Pose};
use serde_json::{json, Value};
use std::net::SocketAddr;

fn pose_json(p: &Pose) -> Value {
    serde_json::to_value(p).expect("a pose encodes")
}

/// Polls an operation until it ends, for up to `seconds`.
fn wait_op_for(addr: SocketAddr, url: &str, seconds: u64) -> Value {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(seconds);
    loop {
        let v = http(addr, "GET", url, "").json();
        if v["state"] != "running" {
            return v;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "operation {url} never finished"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

fn move_to(addr: SocketAddr, p: &Pose) {
    let r = http(addr, "POST", "/v1/stage/move", &pose_json(p).to_string());
    assert_eq!(r.status, 202, "{}", r.text());
    let op = wait_op(addr, r.json()["url"].as_str().expect("url"));
    assert_eq!(op["state"], "succeeded", "{op}");
}

fn stage(addr: SocketAddr, planes: Vec<TexturedPlane>) {
    let scene = Scene {
        background: 0.1,
        planes,
    };
    let r = http(
        addr,
        "PUT",
        "/v1/sim/scene",
        &serde_json::to_string(&scene).expect("a scene encodes"),
    );
    assert_eq!(r.status, 200, "{}", r.text());
}

fn problem(r: &Reply, status: u16, kind: &str) {
    assert_eq!(r.status, status, "{}", r.text());
    let v = r.json();
    assert!(
        v["type"].as_str().is_some_and(|t| t.ends_with(kind)),
        "{kind}: {v}"
    );
}

/// The daemon's focus on the target with the sensor's three axes, as axis positions.
fn focus(addr: SocketAddr) -> (Pose, Value) {
    let (c, n) = target();
    let body = json!({
        "plane": {"point_mm": [c.x, c.y, c.z], "normal": [n.x, n.y, n.z]},
        "axes": ["sensor_tilt", "sensor_swing", "sensor_distance"],
    });
    let r = http(addr, "POST", "/v1/optics/focus", &body.to_string());
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    assert_eq!(v["reachable"], true, "{v}");
    (
        serde_json::from_value(v["pose"].clone()).expect("a pose"),
        v,
    )
}

#[test]
fn an_operator_calibrates_the_rig_over_the_api_and_its_focus_lands() {
    let config = Config::builtin().expect("the built-in config");
    let truth = config.sim_truth;
    let storage = common::temp_storage("calibration-session");
    let args: Vec<&std::ffi::OsStr> = vec![
        "serve".as_ref(),
        "--bind".as_ref(),
        "127.0.0.1:0".as_ref(),
        "--storage".as_ref(),
        storage.as_os_str(),
    ];
    let (mut daemon, addr) = common::spawn_scheimd(&args, &[]);
    common::home(addr);

    move_to(addr, &Pose::fronto_parallel(160.0));
    let (uncalibrated, _) = focus(addr);
    let before = truth_error(&config, &uncalibrated);

    let r = http(
        addr,
        "POST",
        "/v1/calibration/sessions",
        &json!({"target": {"inner_corners": [9, 7], "square_mm": 3.0}}).to_string(),
    );
    assert_eq!(r.status, 201, "{}", r.text());
    let session = r.json();
    let id = session["id"].as_str().expect("an id").to_string();
    let at = |tail: &str| format!("/v1/calibration/sessions/{id}{tail}");
    assert_eq!(session["coverage"]["views"], 0);

    // Refusals, each naming what, nothing kept.
    problem(
        &http(addr, "POST", "/v1/calibration/sessions/cal-0-999/views", ""),
        404,
        "not-found",
    );
    let r = http(addr, "POST", &at("/views"), r#"{"placement": 3}"#);
    problem(&r, 422, "invalid-field");
    assert_eq!(r.json()["field"], "placement");
    problem(&http(addr, "POST", &at("/solve"), ""), 409, "too-few-views");
    problem(&http(addr, "POST", &at("/apply"), ""), 409, "not-solved");
    let bad = http(
        addr,
        "POST",
        "/v1/calibration/sessions",
        &json!({"target": {"inner_corners": [9, 7], "square_mm": -3.0}}).to_string(),
    );
    problem(&bad, 422, "invalid-field");
    assert_eq!(bad.json()["field"], "target.square_mm");
    stage(addr, vec![]);
    problem(
        &http(addr, "POST", &at("/views"), ""),
        422,
        "board-not-found",
    );
    assert_eq!(http(addr, "GET", &at(""), "").json()["views"], json!([]));

    // Five placements of a 9 x 7 board of 3 mm squares, four stage poses each.
    let board_inner = [9u32, 7];
    let board = Board {
        inner_corners: board_inner,
        square_mm: 3.0,
    };
    let mut rng = Rng(5);
    let mut captured = 0;
    let mut detector: Vec<f64> = vec![];
    let mut focus_errors: Vec<f64> = vec![];
    let pivot = truth.pivot_px.expect("the truth's pivot");
    let pitch = config.sensor.pitch_mm();
    for placement in 0..5u32 {
        let d = rng.range(1800.0, 2500.0);
        let base = Pose {
            lens_tilt: rng.range(-8.0, 8.0).to_radians(),
            lens_swing: rng.range(-8.0, 8.0).to_radians(),
            sensor_tilt: rng.range(-8.0, 8.0).to_radians(),
            sensor_swing: rng.range(-8.0, 8.0).to_radians(),
            sensor_distance_mm: 160.0,
        };
        // The operator puts the board where the camera looks (here: on the true chief ray of
        // the sensor's pivot, which the simulator knows), turned off facing the camera.
        let rig = truth.rig(&config.lens, &base);
        let ray = rig
            .aberrated_object_ray(&rig.sensor_point(0.0, 0.0))
            .expect("the pivot sees the scene");
        let center = ray.origin + ray.dir * (d / ray.dir.z.abs());
        let normal = Vector3::new(rng.range(-0.6, 0.6), rng.range(-0.6, 0.6), 1.0);
        let plane = TexturedPlane {
            center_mm: [center.x, center.y, center.z],
            normal: [normal.x, normal.y, normal.z],
            width_mm: 40.0,
            height_mm: 32.0,
            texture: Texture::Chessboard {
                inner_corners: board_inner,
                square_mm: 3.0,
            },
            rotation_deg: rng.range(-180.0, 180.0),
        };
        let frame_of = PreparedPlane::new(&plane);
        stage(addr, vec![plane]);
        let mut number = None;
        let mut first = None;
        for k in 0..4 {
            let mut axes = base;
            if k > 0 {
                axes.lens_tilt += rng.range(-0.15, 0.15).to_radians();
                axes.lens_swing += rng.range(-0.15, 0.15).to_radians();
                axes.sensor_tilt += rng.range(-5.0, 5.0).to_radians();
                axes.sensor_swing += rng.range(-5.0, 5.0).to_radians();
            }
            // Focused on the board's centre as the config's optics say, then stepped off.
            let im = Imaging::new(&config.lens, &axes).expect("a pose the model takes");
            let sharp = im.conjugate(&center).expect("the centre has an image");
            let n = rotation(axes.sensor_tilt, axes.sensor_swing) * Vector3::z();
            axes.sensor_distance_mm = n.dot(&sharp) / n.z;
            if k > 0 {
                axes.sensor_distance_mm += rng.range(-0.5, 0.5);
            }
            move_to(addr, &axes);
            let body = match number {
                Some(p) => json!({ "placement": p }).to_string(),
                None => String::new(),
            };
            let r = http(addr, "POST", &at("/views"), &body);
            assert_eq!(
                r.status,
                201,
                "placement {placement} view {k}: {}",
                r.text()
            );
            let v = r.json();
            assert_eq!(v["view"]["corners_found"], 63, "{}", v["view"]);
            assert_eq!(v["view"]["index"], captured);
            number = number.or(v["view"]["placement"].as_u64());
            assert_eq!(v["view"]["placement"].as_u64(), number);
            captured += 1;
            assert_eq!(v["coverage"]["views"], captured);
            if k == 0 {
                first = Some(axes);
            }
            // The detector against where the truth's rig images each corner (numbered from
            // either end of the board: a half turn is as good a pose).
            let reported: Pose = serde_json::from_value(v["view"]["pose"].clone()).expect("pose");
            let rig = truth.rig(&config.lens, &reported);
            let found: Vec<[f64; 2]> =
                serde_json::from_value(v["view"]["corners_px"].clone()).expect("corners");
            let true_px: Vec<[f64; 2]> = (0..63)
                .map(|id| {
                    let [a, b, _] = board.corner(id);
                    let x = frame_of.center + frame_of.u * a + frame_of.v * b;
                    let q = rig.chief_ray_image(&x).expect("images");
                    [pivot[0] + q.x / pitch, pivot[1] + q.y / pitch]
                })
                .collect();
            let sq = |turned: bool| -> Vec<f64> {
                (0..63)
                    .map(|id| {
                        let t = true_px[if turned { 62 - id } else { id }];
                        (found[id][0] - t[0]).powi(2) + (found[id][1] - t[1]).powi(2)
                    })
                    .collect()
            };
            let (a, b) = (sq(false), sq(true));
            let e = if a.iter().sum::<f64>() < b.iter().sum::<f64>() {
                a
            } else {
                b
            };
            detector.extend(e);
        }
        // Back where the config's optics put the board's centre in focus, and a focal search
        // from there: the view at the sharpest, marked in_focus.
        move_to(addr, &first.expect("a first view"));
        if placement == 0 {
            // An emergency stop ends a focal search: the operation is stopped, nothing is kept,
            // and after clearing the fault and homing the session goes on.
            let body = json!({"placement": number}).to_string();
            let r = http(addr, "POST", &at("/focus"), &body);
            assert_eq!(r.status, 202, "{}", r.text());
            // A second search, or a capture, while it runs is refused.
            problem(
                &http(addr, "POST", &at("/focus"), &body),
                409,
                "operation-running",
            );
            problem(
                &http(addr, "POST", &at("/views"), &body),
                409,
                "operation-running",
            );
            assert_eq!(
                http(addr, "POST", "/v1/stage/emergency-stop", "").status,
                200
            );
            let op = wait_op_for(addr, r.json()["url"].as_str().expect("url"), 60);
            assert_eq!(op["state"], "stopped", "{op}");
            assert_eq!(op["stopped_by"], "emergency_stop", "{op}");
            assert_eq!(
                http(addr, "GET", &at(""), "").json()["coverage"]["views"],
                captured
            );
            let r = http(addr, "POST", "/v1/stage/clear-faults", "");
            assert_eq!(r.status, 200, "{}", r.text());
            common::home(addr);
            move_to(addr, &first.expect("a first view"));
        }
        let body = json!({"placement": number, "range_mm": 2.0, "step_mm": 0.2});
        let r = http(addr, "POST", &at("/focus"), &body.to_string());
        assert_eq!(r.status, 202, "{}", r.text());
        let op = wait_op_for(addr, r.json()["url"].as_str().expect("url"), 120);
        assert_eq!(op["state"], "succeeded", "{op}");
        assert_eq!(op["kind"], "focus");
        captured += 1;
        let s = http(addr, "GET", &at(""), "").json();
        let view = s["views"]
            .as_array()
            .and_then(|v| v.last())
            .expect("the view")
            .clone();
        assert_eq!(view["in_focus"], true);
        assert_eq!(view["placement"].as_u64(), number);
        // The truth: the sensor distance at which the centre is sharp, for the reported pose.
        let reported: Pose = serde_json::from_value(view["pose"].clone()).expect("pose");
        let true_mm = sharpest_sensor_distance(&truth, &config.lens, &reported, &center);
        let found = view["focus"]["peak_mm"].as_f64().expect("peak");
        assert_eq!(reported.sensor_distance_mm, found);
        eprintln!(
            "placement {placement}: sharpest at {found:.4} mm, the truth's {true_mm:.4} mm \
             ({:+.4}); the config's optics said {:.4}",
            found - true_mm,
            first.expect("first").sensor_distance_mm
        );
        focus_errors.push(found - true_mm);
    }
    eprintln!("focal searches against the truth's best focus (mm): {focus_errors:.4?}");
    // The stage's step is 0.001 mm and the fine pass's 0.04 mm; the fitted peak lands within a
    // few microns, the sd the calibration assumes of such a view (FOCUS_SD_MM).
    assert!(
        focus_errors
            .iter()
            .all(|e| e.abs() < scheimd::calibration::solve::FOCUS_SD_MM),
        "{focus_errors:?}"
    );
    let detector_rms = (detector.iter().sum::<f64>() / detector.len() as f64).sqrt();
    let worst = detector.iter().cloned().fold(0.0, f64::max).sqrt();
    eprintln!("the daemon's detector: {} corners, {detector_rms:.3} px RMS from the truth, worst {worst:.3} px", detector.len());
    let s = http(addr, "GET", &at(""), "").json();
    let coverage = &s["coverage"];
    eprintln!("coverage: {coverage:#}");
    assert_eq!(coverage["placements"], 5);
    for axis in ["lens_tilt", "lens_swing", "sensor_tilt", "sensor_distance"] {
        assert_eq!(coverage["axes"][axis]["placements_moved"], 5, "{axis}");
    }
    let hints: Vec<&str> = coverage["hints"]
        .as_array()
        .expect("hints")
        .iter()
        .filter_map(Value::as_str)
        .collect();
    // Every board stood on the pivot's chief ray, near the frame's centre: the pictures say so.
    assert!(
        hints
            .iter()
            .all(|h| !h.contains("never moved") && !h.contains("best focus"))
            && hints.iter().any(|h| h.starts_with("x: ")),
        "{hints:?}"
    );
    assert_eq!(coverage["placements_in_focus"], 5);

    // A dropped view leaves the session; indices are not reused.
    let r = http(addr, "DELETE", &at("/views/18"), "");
    assert_eq!(r.status, 204, "{}", r.text());
    problem(
        &http(addr, "DELETE", &at("/views/18"), ""),
        404,
        "not-found",
    );
    assert_eq!(
        http(addr, "GET", &at(""), "").json()["coverage"]["views"],
        24
    );

    // Solve: an operation; the result is the session's solution.
    let r = http(addr, "POST", &at("/solve"), "");
    assert_eq!(r.status, 202, "{}", r.text());
    let op = wait_op(addr, r.json()["url"].as_str().expect("url"));
    assert_eq!(op["state"], "succeeded", "{op}");
    assert_eq!(op["kind"], "calibrate");
    let s = http(addr, "GET", &at(""), "").json();
    let solution = &s["solution"];
    assert_eq!(solution["state"], "solved", "{solution}");
    let result = &solution["result"];
    let p = &result["parameters"];
    eprintln!(
        "rms {} px; parameters {p:#}; std {:#}",
        result["rms_px"], result["std"]
    );
    assert!(
        result["rms_px"].as_f64().expect("rms") < 0.2,
        "{}",
        result["rms_px"]
    );
    let z = &truth.axis_zero;
    let zero = &p["axis_zero"];
    let off = |k: &str, truth: f64| (zero[k].as_f64().expect(k) - truth).abs();
    // The corners' systematic error bounds what they tell (the detector's is printed above;
    // tests/calibration_images.rs measures it on the same geometry, rendered area-sampled):
    // the zeros' standard deviations are 0.002-0.012 deg, yet over seeds the zeros move by up
    // to 0.03 deg, and the sensor distance's zero (no view at best focus here) by 0.6 mm.
    for (k, t) in [
        ("lens_tilt_deg", z.lens_tilt_deg),
        ("lens_swing_deg", z.lens_swing_deg),
        ("sensor_tilt_deg", z.sensor_tilt_deg),
    ] {
        assert!(off(k, t) < 0.04, "{k}: {} against {t}", zero[k]);
    }
    assert!(
        off("sensor_distance_mm", z.sensor_distance_mm) < 1.0,
        "{zero}"
    );
    let pupil = truth.true_lens(&config.lens).entrance_pupil_mm;
    assert!(
        (p["entrance_pupil_mm"].as_f64().expect("pupil") - pupil).abs() < 0.2,
        "{} against {pupil}",
        p["entrance_pupil_mm"]
    );

    // Apply: written under the storage directory, active at once; the status names it.
    let r = http(addr, "POST", &at("/apply"), "");
    assert_eq!(r.status, 200, "{}", r.text());
    let applied = r.json();
    let path = applied["path"].as_str().expect("a path").to_string();
    assert!(path.ends_with(&format!("calibrations/{id}.json")), "{path}");
    let text = std::fs::read_to_string(&path).expect("the profile is written");
    Profile::parse(&text).expect("the profile reads back");
    let status = http(addr, "GET", "/v1/status", "").json();
    assert_eq!(status["calibration"]["path"], path.as_str());
    assert_eq!(status["calibration"]["provenance"]["views"], 24);
    // The storage's sweep listing is not confused by the profiles' directory.
    assert_eq!(http(addr, "GET", "/v1/sweeps", "").json(), json!([]));

    // From the pose the uncalibrated answer started from (lens square, sensor home): only the
    // calibration differs between the two answers.
    move_to(addr, &Pose::fronto_parallel(160.0));
    let (calibrated, answer) = focus(addr);
    assert_eq!(
        answer["rig"]["calibration"]["path"],
        path.as_str(),
        "{answer}"
    );
    let after = truth_error(&config, &calibrated);
    eprintln!(
        "plane of sharp focus vs the target (truth): before {:+.2} mm, {:.3} deg, blur {:.1} um; \
         after the session's calibration {:+.2} mm, {:.3} deg, blur {:.1} um",
        before.0, before.1, before.2, after.0, after.1, after.2
    );
    assert!(before.0.abs() > 50.0, "{before:?}");
    // The calibrated focus lands well within the depth of field: under a twenty-fifth of the
    // uncalibrated error along z (3 mm, a tenth of the depth of field of about 30 mm), the
    // plane's tilt within a tenth of its error, and the blur over the target under a tenth.
    // The figure moves with the sensor noise's realisation (1.27 mm, and 1.59 mm once the
    // simulator drew its noise in blocks), as the solve's zeros do (their spread over seeds
    // is larger than their standard deviations: the detector's systematic error).
    assert!(
        after.0.abs() < before.0.abs() / 25.0,
        "{after:?} against {before:?}"
    );
    assert!(after.1 < before.1 / 10.0, "{after:?} against {before:?}");
    assert!(after.2 < before.2 / 10.0, "{after:?} against {before:?}");

    // The plan for what to take next, from where the stage stands (the calibrated rig now):
    // boards for the sensor regions no corner has been seen in, the stage poses for each. The
    // first planned board, staged where the plan says, images where the plan says, and is
    // found at the first two planned poses.
    let plan = http(addr, "GET", &at("/plan"), "").json();
    let placements = plan["placements"].as_array().expect("placements");
    assert!(!placements.is_empty(), "{plan}");
    assert_eq!(plan["poses"].as_array().map(Vec::len), Some(6), "{plan}");
    let next = &placements[0];
    let want: [f64; 2] = serde_json::from_value(next["image_px"].clone()).expect("image_px");
    let c: [f64; 3] = serde_json::from_value(next["center_mm"].clone()).expect("center");
    let n: [f64; 3] = serde_json::from_value(next["normal"].clone()).expect("normal");
    stage(
        addr,
        vec![TexturedPlane {
            center_mm: c,
            normal: n,
            width_mm: 40.0,
            height_mm: 32.0,
            texture: Texture::Chessboard {
                inner_corners: board_inner,
                square_mm: 3.0,
            },
            rotation_deg: 10.0,
        }],
    );
    let mut number: Option<u64> = None;
    for planned in &plan["poses"].as_array().expect("poses")[..2] {
        assert_eq!(planned["step"], "capture");
        let p: Pose = serde_json::from_value(planned["pose"].clone()).expect("a pose");
        move_to(addr, &p);
        let body = number.map_or(String::new(), |k| json!({ "placement": k }).to_string());
        let r = http(addr, "POST", &at("/views"), &body);
        assert_eq!(r.status, 201, "planned pose {p:?}: {}", r.text());
        let v = r.json();
        number = v["view"]["placement"].as_u64();
        let corners: Vec<[f64; 2]> =
            serde_json::from_value(v["view"]["corners_px"].clone()).expect("corners");
        if planned == &plan["poses"][0] {
            // The board's centre corner (id 31 of a 9 x 7 board) where the plan put it.
            let got = corners[31];
            let off = (got[0] - want[0]).hypot(got[1] - want[1]);
            eprintln!("the plan's board images its centre {off:.1} px from where it planned");
            assert!(off < 20.0, "{got:?} against {want:?}");
        }
    }

    // A changed session is stale until solved again.
    problem(
        &http(addr, "POST", &at("/apply"), ""),
        409,
        "solution-stale",
    );
    let r = http(addr, "DELETE", &at(""), "");
    assert_eq!(r.status, 204);
    problem(&http(addr, "GET", &at(""), ""), 404, "not-found");
    // The applied profile outlives its session.
    assert!(std::path::Path::new(&path).exists());

    let _ = daemon.kill();
    let _ = daemon.wait();
    let _ = std::fs::remove_dir_all(&storage);
}
