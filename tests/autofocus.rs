//! Focus by the image (`POST /v1/autofocus`) against the simulator's truth, over HTTP on the
//! built-in simulated rig: on three scenes (a random texture at 2 m, a checkerboard at 1.9 m,
//! a plate turned 60 deg seen through an off-centre window) the sensor lands within a quarter
//! of the depth of focus of where the truth's ray tracing says the window's scene point is
//! sharpest; a lens tilt focuses too; a featureless scene is refused with the sensor back where
//! it stood; bad requests name their field.

mod common;
#[path = "common/focus_truth.rs"]
mod focus_truth;

use common::*;
use nalgebra::Vector3;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::Pose;
use scheimd::rig::{sim_lens, SimRigOptions};
use serde_json::{json, Value};

/// The test rig's pixel pitch (mm) and f-number: the depth of focus (image side) for a blur of
/// two pixels is 2 N (1 + m / m_p) c, about 0.06 mm at 2 m; a quarter of it is the bound.
const PITCH_MM: f64 = 3.45e-3;

fn quarter_depth_of_focus_mm() -> f64 {
    let lens = sim_lens();
    let m = 150.0 / 2000.0;
    0.25 * 2.0 * lens.f_number * (1.0 + m / lens.pupil_magnification) * 2.0 * PITCH_MM
}

fn plate(center: [f64; 3], turn_deg: f64, texture: Texture) -> TexturedPlane {
    let t = turn_deg.to_radians();
    TexturedPlane {
        center_mm: center,
        normal: [0.0, t.sin(), t.cos()],
        width_mm: 60.0,
        height_mm: 60.0,
        texture,
        rotation_deg: 0.0,
    }
}

fn scene(p: TexturedPlane) -> Scene {
    Scene {
        background: 0.2,
        planes: vec![p],
    }
}

fn put_scene(addr: std::net::SocketAddr, scene: &Scene) {
    let r = http(
        addr,
        "PUT",
        "/v1/sim/scene",
        &serde_json::to_string(scene).unwrap(),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
}

fn move_sensor(addr: std::net::SocketAddr, mm: f64) {
    move_stage(addr, json!({ "sensor_distance_mm": mm }));
}

fn sensor_distance(addr: std::net::SocketAddr) -> f64 {
    let s = http(addr, "GET", "/v1/status", "").json();
    s["stage"]["axes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["axis"] == "sensor_distance")
        .unwrap()["measured"]
        .as_f64()
        .unwrap()
}

/// Runs an autofocus and waits: (the operation, the result).
fn autofocus(addr: std::net::SocketAddr, body: Value) -> (Value, Value) {
    let r = http(addr, "POST", "/v1/autofocus", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let a = r.json();
    let op = wait_op(addr, a["url"].as_str().unwrap());
    let result = http(addr, "GET", &format!("/v1/autofocus/{}", a["id"]), "").json();
    (op, result)
}

/// Where the truth's optics focus the scene point that pixel `px` sees on a plane through
/// `center` with normal `normal`, the sensor otherwise at `axes` (fronto-parallel here).
fn truth_focus(center: [f64; 3], normal: Vector3<f64>, px: [f64; 2], near_mm: f64) -> f64 {
    let truth = SimTruth::default();
    let lens = sim_lens();
    let axes = Pose::fronto_parallel(near_mm);
    let rig = truth.rig(&lens, &axes);
    let at = rig.sensor_point((px[0] - 320.0) * PITCH_MM, (px[1] - 256.0) * PITCH_MM);
    let ray = rig
        .back_project(&rig.exit_pupil().unwrap().0, &at)
        .expect("a ray back");
    let c = Vector3::from(center);
    let t = normal.dot(&(c - ray.origin)) / normal.dot(&ray.dir);
    let x = ray.origin + ray.dir * t;
    focus_truth::sharpest_sensor_distance(&truth, &lens, &axes, &x)
}

#[test]
fn autofocus_finds_the_truths_best_focus_on_three_scenes_and_refuses_a_blank_one() {
    let mut options = SimRigOptions::new(temp_storage("autofocus"));
    options.scene = scene(plate(
        [0.0, 0.0, -2000.0],
        0.0,
        Texture::Random {
            feature_mm: 0.3,
            seed: 1,
        },
    ));
    let s = serve_rig(options);
    let addr = s.addr;
    let bound = quarter_depth_of_focus_mm();

    let cases: Vec<(&str, TexturedPlane, Option<[f64; 2]>)> = vec![
        (
            "random texture at 2 m",
            plate(
                [0.0, 0.0, -2000.0],
                0.0,
                Texture::Random {
                    feature_mm: 0.3,
                    seed: 1,
                },
            ),
            None,
        ),
        (
            "checkerboard at 1.9 m",
            plate(
                [0.0, 0.0, -1900.0],
                0.0,
                Texture::Checkerboard { square_mm: 1.0 },
            ),
            None,
        ),
        (
            "plate turned 60 deg, window off centre",
            plate(
                [0.0, 0.0, -2000.0],
                60.0,
                Texture::Random {
                    feature_mm: 0.3,
                    seed: 2,
                },
            ),
            Some([320.0, 400.0]),
        ),
    ];
    for (name, p, window) in cases {
        put_scene(addr, &scene(p.clone()));
        let px = window.unwrap_or([320.0, 256.0]);
        let normal = Vector3::from(p.normal);
        let want = truth_focus(p.center_mm, normal, px, 162.0);
        // Start 0.5 mm off (several depths of focus): the coarse pass must find the peak.
        move_sensor(addr, want + 0.5);
        let mut body = json!({ "range": 1.2, "step": 0.12 });
        if let Some(c) = window {
            body["window"] = json!({ "center_px": c, "half_px": 32 });
        }
        let (op, r) = autofocus(addr, body);
        assert_eq!(op["state"], "succeeded", "{name}: {op} {r}");
        assert_eq!(r["state"], "focused", "{name}: {r}");
        let got = sensor_distance(addr);
        eprintln!(
            "{name}: focused at {got:.4} mm, truth {want:.4} mm (off {:+.4}, bound {bound:.4}); \
             confirming frame {:.5} vs best coarse {:.5}",
            got - want,
            r["confirmed_sharpness"].as_f64().unwrap(),
            r["best_coarse_sharpness"].as_f64().unwrap()
        );
        assert!(
            (got - want).abs() < bound,
            "{name}: {got} mm, truth {want} mm"
        );
        assert!(
            r["confirmed_sharpness"].as_f64().unwrap()
                >= r["best_coarse_sharpness"].as_f64().unwrap(),
            "{name}: the confirming frame is sharper than any coarse one: {r}"
        );
        assert!(
            r["coarse"].as_array().unwrap().len() >= 15
                && r["fine"].as_array().unwrap().len() >= 10
        );
    }

    // A tilt axis focuses too: the sensor held at the turned plate's focus at the frame's
    // centre, a window near the top edge sees a part of the plate 17 mm deeper, which the
    // sensor tilt brings into focus by turning that edge of the sensor back (the pivot, at
    // the centre, stays where it is).
    let p = plate(
        [0.0, 0.0, -2000.0],
        60.0,
        Texture::Random {
            feature_mm: 0.3,
            seed: 2,
        },
    );
    put_scene(addr, &scene(p.clone()));
    let centre = truth_focus(p.center_mm, Vector3::from(p.normal), [320.0, 256.0], 162.0);
    move_sensor(addr, centre);
    let (op, r) = autofocus(
        addr,
        json!({ "axis": "sensor_tilt", "range": 12.0, "step": 1.0, "window": { "center_px": [320.0, 24.0], "half_px": 20 } }),
    );
    eprintln!(
        "sensor tilt: peak {} deg, confirming frame {} vs best coarse {}",
        r["peak"], r["confirmed_sharpness"], r["best_coarse_sharpness"]
    );
    assert_eq!(op["state"], "succeeded", "{op} {r}");
    assert!(
        r["peak"].as_f64().unwrap().abs() > 2.0,
        "it had to turn the sensor: {r}"
    );
    assert!(
        r["confirmed_sharpness"].as_f64().unwrap()
            >= 0.9 * r["best_coarse_sharpness"].as_f64().unwrap()
    );
    move_stage(addr, json!({ "sensor_tilt_deg": 0.0 }));

    // Nothing to focus on: refused, and the sensor back where it stood.
    put_scene(
        addr,
        &scene(plate(
            [0.0, 0.0, -2000.0],
            0.0,
            Texture::Random {
                feature_mm: 5000.0,
                seed: 3,
            },
        )),
    );
    move_sensor(addr, 162.0);
    let (op, r) = autofocus(addr, json!({ "range": 1.0, "step": 0.2 }));
    assert_eq!(
        (op["state"].as_str(), op["error_kind"].as_str()),
        (Some("failed"), Some("no-focus-peak")),
        "{op}"
    );
    assert_eq!(r["state"], "failed");
    assert_eq!(
        r["coarse"].as_array().unwrap().len(),
        11,
        "the flat curve is reported: {r}"
    );
    assert!(
        (sensor_distance(addr) - 162.0).abs() < 1e-3,
        "back where it stood"
    );

    // Bad requests name their field, and nothing moves.
    for (body, field, status) in [
        (json!({ "axis": "focus_ring" }), "axis", 400),
        (json!({ "range": 0.5, "step": 1.0 }), "step", 422),
        (json!({ "range": 1.0, "step": 0.001 }), "step", 422),
        (
            json!({ "window": { "center_px": [5000.0, 10.0], "half_px": 16 } }),
            "window.center_px",
            422,
        ),
        (json!({ "range": -1.0 }), "range", 422),
    ] {
        let r = http(addr, "POST", "/v1/autofocus", &body.to_string());
        assert_eq!(
            (r.status, r.json()["field"].as_str()),
            (status, Some(field)),
            "{body}: {}",
            String::from_utf8_lossy(&r.body)
        );
    }
    assert!((sensor_distance(addr) - 162.0).abs() < 1e-3);
    assert_eq!(http(addr, "GET", "/v1/autofocus/999999", "").status, 404);
}
