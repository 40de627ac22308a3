//! Restaging the simulated rig over the API (`/v1/sim/scene`): frames exposed after a PUT see
//! the new scene; a bad scene is refused naming the field and the old scene stays.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use serde_json::json;

/// Mean pixel value of a fresh 8-bit frame.
fn frame_mean(addr: std::net::SocketAddr) -> f64 {
    let r = http(addr, "GET", "/v1/camera/frame?format=png", "");
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let img = image::load_from_memory(&r.body).expect("a PNG").to_luma8();
    img.pixels().map(|p| p.0[0] as f64).sum::<f64>() / (img.width() * img.height()) as f64
}

/// A scene of one uniform plane that fills the view at 2 m.
fn uniform(radiance: f64) -> serde_json::Value {
    json!({
        "background": 0.0,
        "planes": [{
            "center_mm": [0.0, 0.0, -2000.0], "width_mm": 2000.0, "height_mm": 2000.0,
            "texture": { "kind": "uniform", "radiance": radiance }
        }]
    })
}

#[test]
fn a_new_scene_is_what_the_next_frames_see_and_a_bad_one_changes_nothing() {
    let s = serve_rig(SimRigOptions::new(temp_storage("sim-scene")));
    let addr = s.addr;
    let first = http(addr, "GET", "/v1/sim/scene", "").json();
    assert_eq!(
        first["planes"].as_array().map(|p| p.len()),
        Some(2),
        "{first}"
    );

    // Dark, then bright: over the sensor's black level, the frames' means go as the scenes'
    // radiances (whatever the lens's vignetting, the same in both).
    let black = scheim_sim::camera::photometry::Photometry::default().black_dn();
    let mut means = Vec::new();
    for radiance in [0.05, 0.9] {
        let r = http(addr, "PUT", "/v1/sim/scene", &uniform(radiance).to_string());
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        assert_eq!(r.json()["planes"][0]["texture"]["radiance"], radiance);
        means.push(frame_mean(addr) - black);
    }
    let ratio = means[1] / means[0];
    assert!(
        (ratio / 18.0 - 1.0).abs() < 0.05,
        "{means:?}: ratio {ratio}, want 18"
    );
    let bright = means[1] + black;
    let staged = http(addr, "GET", "/v1/sim/scene", "").json();
    assert_eq!(
        staged,
        uniform(0.9)
            .as_object()
            .map(|o| {
                // The document comes back with its defaults filled in.
                let mut v = serde_json::Value::Object(o.clone());
                v["planes"][0]["normal"] = json!([0.0, 0.0, 1.0]);
                v["planes"][0]["rotation_deg"] = json!(0.0);
                v
            })
            .unwrap()
    );

    // Bad scenes: each a 4xx naming the field, and the scene as it was.
    let mut negative = uniform(0.5);
    negative["planes"][0]["width_mm"] = json!(-1.0);
    let mut flat = uniform(0.5);
    flat["planes"][0]["normal"] = json!([0.0, 0.0, 0.0]);
    let mut board = uniform(0.5);
    board["planes"][0]["texture"] =
        json!({ "kind": "chessboard", "inner_corners": [0, 6], "square_mm": 2.0 });
    let mut crowded = uniform(0.5);
    crowded["planes"] = json!(vec![uniform(0.5)["planes"][0].clone(); 17]);
    let mut unknown = uniform(0.5);
    unknown["planes"][0]["colour"] = json!("red");
    for (body, status, field) in [
        (negative, 422, "planes[0].width_mm"),
        (flat, 422, "planes[0].normal"),
        (board, 422, "planes[0].texture.inner_corners"),
        (crowded, 422, "planes"),
        (unknown, 400, "planes[0]"),
    ] {
        let r = http(addr, "PUT", "/v1/sim/scene", &body.to_string());
        assert_eq!(r.status, status, "{}", String::from_utf8_lossy(&r.body));
        let problem = r.json();
        assert!(
            problem["field"]
                .as_str()
                .is_some_and(|f| f.starts_with(field)),
            "{field}: {problem}"
        );
        assert_eq!(http(addr, "GET", "/v1/sim/scene", "").json(), staged);
    }
    let mean = frame_mean(addr);
    assert!(
        (mean - bright).abs() < 1.0,
        "the bright scene stays: {mean} vs {bright}"
    );
}
