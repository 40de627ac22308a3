//! The simulated rig as a real one is: not its config. With a hidden zero offset of the
//! sensor-distance axis (`SimTruth`, which the daemon is never told), the pixels are sharpest
//! away from where the daemon's model focuses, by the offset; with an ideal rig, where the
//! model focuses. And a sensor rolled in its mount turns the image by the roll.

mod common;

use common::*;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::{Imaging, Pose};
use scheimd::rig::SimRigOptions;
use serde_json::json;

/// The sensor distance at which the model focuses the built-in scene's iris (z = -2000).
fn model_focus() -> f64 {
    let im = Imaging::new(&scheimd::rig::sim_lens(), &Pose::fronto_parallel(160.0)).unwrap();
    im.conjugate(&nalgebra::Vector3::new(0.0, 0.0, -2000.0))
        .unwrap()
        .z
}

/// The rig's frame at a sensor distance, as the daemon serves it (16 bit).
fn frame_at(addr: std::net::SocketAddr, z: f64) -> image::ImageBuffer<image::Luma<u16>, Vec<u16>> {
    move_stage(addr, json!({ "sensor_distance_mm": z }));
    let r = http(addr, "GET", "/v1/camera/frame?format=tiff", "");
    assert_eq!(r.status, 200);
    image::load_from_memory(&r.body).unwrap().to_luma16()
}

/// Where the iris's pixels are sharpest, over sensor distances around the
/// model's focus (0.1 mm apart; a parabola through the best three).
fn sharpest_distance(truth: SimTruth) -> f64 {
    let mut options = SimRigOptions::new(temp_storage("sim-truth"));
    options.truth = truth;
    let s = serve_rig(options);
    let addr = s.addr;
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["pixel_format"] = json!("Mono16");
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        200
    );
    let z0 = model_focus();
    let zs: Vec<f64> = (-12..=12).map(|k| z0 + 0.1 * k as f64).collect();
    let scores: Vec<f64> = zs
        .iter()
        .map(|&z| {
            let img = frame_at(addr, z);
            let (w, h) = img.dimensions();
            // In the iris's fibres, beside the (uniform) pupil: 60 to 110 px from the centre.
            laplacian_variance(&img, w as f64 / 2.0 + 85.0, h as f64 / 2.0, 20)
        })
        .collect();
    // The daemon reports the positions it commanded, whatever the truth.
    let status = http(addr, "GET", "/v1/status", "").json();
    let reported = status["stage"]["axes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["axis"] == "sensor_distance")
        .unwrap()["measured"]
        .as_f64()
        .unwrap();
    assert!((reported - zs[zs.len() - 1]).abs() < 1e-2, "{reported}");
    let k = (1..scores.len() - 1)
        .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
        .unwrap();
    let (a, b, c) = (scores[k - 1], scores[k], scores[k + 1]);
    let shift = 0.5 * (a - c) / (a - 2.0 * b + c);
    zs[k] + 0.1 * shift
}

#[test]
fn a_hidden_axis_zero_offset_moves_the_sharpest_frame_and_only_the_pixels_show_it() {
    let z0 = model_focus();
    let ideal = sharpest_distance(SimTruth::default());
    let mut truth = SimTruth::default();
    truth.axis_zero.sensor_distance_mm = 0.6;
    let offset = sharpest_distance(truth);
    eprintln!("model focus {z0:.3} mm; sharpest: ideal rig {ideal:.3}, offset rig {offset:.3}");
    assert!(
        (ideal - z0).abs() < 0.08,
        "ideal rig sharpest at {ideal}, model {z0}"
    );
    assert!(
        (offset - (z0 - 0.6)).abs() < 0.08,
        "a sensor 0.6 mm further than reported is sharpest at {offset}, expected {}",
        z0 - 0.6
    );
}
