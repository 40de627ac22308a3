//! A sweep's products end to end over HTTP against the built-in simulated rig: a focal sweep
//! of plates at three depths and a plate turned 60 deg, its composite, index map and depth made
//! by the operation `POST /v1/sweeps/{id}/composite` starts, downloaded and judged against the
//! frames' own pixels (sharpness measured by this test's code) and the scene's true depths; the
//! same from the CLI on the stored directory; refusals named.

mod common;

use common::*;
use nalgebra::Vector3;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::Pose;
use scheimd::rig::SimRigOptions;
use serde_json::json;
use std::time::Duration;

/// Plate centres ({C}, mm): three fronto-parallel plates at different depths, apart in the
/// field (about 28 x 22 mm at 2 m).
const PLATES: [[f64; 3]; 3] = [
    [-7.0, -4.5, -1940.0],
    [0.0, 4.5, -2000.0],
    [7.0, -4.5, -2060.0],
];

fn scene() -> Scene {
    let random = |seed| Texture::Random {
        feature_mm: 0.12,
        seed,
    };
    let mut planes: Vec<TexturedPlane> = PLATES
        .iter()
        .enumerate()
        .map(|(i, c)| TexturedPlane {
            rotation_deg: 0.0,
            center_mm: *c,
            normal: [0.0, 0.0, 1.0],
            width_mm: 5.0,
            height_mm: 5.0,
            texture: random(i as u64 + 1),
        })
        .collect();
    // A wall behind them all.
    planes.push(TexturedPlane {
        rotation_deg: 0.0,
        center_mm: [0.0, 0.0, -2100.0],
        normal: [0.0, 0.0, 1.0],
        width_mm: 200.0,
        height_mm: 200.0,
        texture: random(9),
    });
    Scene {
        background: 0.2,
        planes,
    }
}

/// Where the simulator's (ideal) truth focuses `x` on a sensor facing the lens.
fn in_focus_mm(x: [f64; 3]) -> f64 {
    SimTruth::default()
        .rig(
            &scheimd::rig::sim::sim_lens(),
            &Pose::fronto_parallel(160.0),
        )
        .conjugate(&Vector3::from(x))
        .expect("an image")
        .z
}

fn tiff_f32(bytes: &[u8]) -> (u32, u32, Vec<f32>) {
    let mut d = tiff::decoder::Decoder::new(std::io::Cursor::new(bytes)).expect("a TIFF");
    let (w, h) = d.dimensions().unwrap();
    match d.read_image().unwrap() {
        tiff::decoder::DecodingResult::F32(v) => (w, h, v),
        other => panic!("not 32-bit float: {:?}", std::mem::discriminant(&other)),
    }
}

#[test]
fn a_focal_sweep_gives_a_composite_sharp_on_every_plate_and_their_depths() {
    let storage = temp_storage("sweep-products");
    let mut options = SimRigOptions::new(&storage);
    options.scene = scene();
    let s = serve_rig(options);
    let addr = s.addr;
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["pixel_format"] = json!("Mono16");
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        200
    );

    // A focal sweep from the wall's focus to past the nearest plate's.
    let far = in_focus_mm([0.0, 0.0, -2100.0]);
    let near = in_focus_mm([0.0, 0.0, -1925.0]);
    let frames = 15;
    let step = (near - far) / (frames - 1) as f64;
    let sweep = json!({
        "scan": { "axis": "sensor_distance", "start": far, "stop": far + step * (frames as f64 - 0.5), "step": step },
        "format": "tiff",
    });
    let r = http(addr, "POST", "/v1/sweeps", &sweep.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(120));
    assert_eq!(m["state"], "completed", "{m}");
    let records = m["frames"].as_array().unwrap().clone();
    assert_eq!(records.len(), frames);

    // Not made yet: 409 naming why; unknown sweeps 404; a bad map named.
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/composite"), "");
    assert_eq!(
        (
            r.status,
            r.json()["type"]
                .as_str()
                .map(|t| t.ends_with("no-products"))
        ),
        (409, Some(true)),
        "{}",
        String::from_utf8_lossy(&r.body)
    );
    assert_eq!(
        http(addr, "POST", "/v1/sweeps/sweep-0-0/composite", "").status,
        404
    );
    let r = http(
        addr,
        "GET",
        &format!("/v1/sweeps/{id}/depth?map=height"),
        "",
    );
    assert_eq!((r.status, r.json()["field"].as_str()), (400, Some("map")));

    let r = http(addr, "POST", &format!("/v1/sweeps/{id}/composite"), "");
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let op = wait_op(addr, r.json()["url"].as_str().unwrap());
    assert_eq!(op["state"], "succeeded", "{op}");
    let m = http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json();
    let products = &m["products"];
    assert_eq!(products["registration"].as_array().unwrap().len(), frames);
    let residual = products["max_residual_px"].as_f64().unwrap();
    assert!(
        residual < 1e-3,
        "a focal sweep registers exactly: {residual} px"
    );
    // The pixels agree with the model: judged where they can be, corrected nowhere.
    assert_eq!(products["frames_corrected"], 0, "{products:#}");
    let judged = products["registration"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|g| g["image"]["measured_px"].is_f64())
        .count();
    assert!(judged >= 2, "{products:#}");
    assert!(
        products["max_measured_px"].as_f64().unwrap() < 0.25,
        "{products:#}"
    );
    eprintln!("products: {products:#}");

    // The frames, and where each plate images in the reference frame (its pixels are the
    // products').
    let reference = products["reference_frame"].as_u64().unwrap() as usize;
    let images: Vec<_> = (0..frames)
        .map(|k| {
            let r = http(addr, "GET", &format!("/v1/sweeps/{id}/frames/{k}"), "");
            image::load_from_memory(&r.body).unwrap().to_luma16()
        })
        .collect();
    let pose = &records[reference]["measured"];
    let project = json!({
        "lens": serde_json::to_value(scheimd::rig::sim::sim_lens()).unwrap(),
        "sensor": { "pixel_pitch_um": 3.45, "width_px": 640, "height_px": 512 },
        "pose": { "sensor_distance_mm": pose["sensor_distance"] },
        "points_mm": PLATES,
    });
    let p = http(addr, "POST", "/v1/optics/project", &project.to_string()).json();

    let r = http(
        addr,
        "GET",
        &format!("/v1/sweeps/{id}/composite?format=tiff"),
        "",
    );
    assert_eq!((r.status, r.content_type.as_str()), (200, "image/tiff"));
    let composite = image::load_from_memory(&r.body).unwrap();
    assert_eq!(
        composite.color(),
        image::ColorType::L16,
        "16-bit in, 16-bit out"
    );
    let composite = composite.to_luma16();
    let r = request(
        addr,
        "GET",
        &format!("/v1/sweeps/{id}/composite"),
        &[("accept", "image/png")],
        "",
    );
    assert_eq!((r.status, r.content_type.as_str()), (200, "image/png"));
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/composite/index"), "");
    let index = image::load_from_memory(&r.body).unwrap().to_luma16();
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/depth"), "");
    assert_eq!((r.status, r.content_type.as_str()), (200, "image/tiff"));
    let (w, _, depth) = tiff_f32(&r.body);
    let (_, _, confidence) = tiff_f32(
        &http(
            addr,
            "GET",
            &format!("/v1/sweeps/{id}/depth?map=confidence"),
            "",
        )
        .body,
    );

    // A depth map's median over plate t's central 15 x 15 px where the confidence is at least
    // 0.5, and how many those are.
    let plate_depth = |map: &[f32], t: usize| {
        let px = &p["image_px"][t];
        let (u, v) = (
            px[0].as_f64().unwrap() as usize,
            px[1].as_f64().unwrap() as usize,
        );
        let mut ds: Vec<f64> = (v - 7..=v + 7)
            .flat_map(|y| (u - 7..=u + 7).map(move |x| y * w as usize + x))
            .filter(|&i| confidence[i] >= 0.5)
            .map(|i| map[i] as f64)
            .collect();
        ds.sort_by(f64::total_cmp);
        (ds.get(ds.len() / 2).copied().unwrap_or(f64::NAN), ds.len())
    };
    let mut single_frame_fails = vec![false; frames];
    for (t, plate) in PLATES.iter().enumerate() {
        let px = &p["image_px"][t];
        let (u, v) = (px[0].as_f64().unwrap(), px[1].as_f64().unwrap());
        // Frames are registered to the reference by a scale of about 1 %: the plate's centre
        // moves under 3 px over the sweep, well inside the 41 px window.
        // Judged by the contrast of 3 x 3 means (common::local_contrast): texture at the scales
        // defocus removes, with the pixel noise (which any resampling lowers) averaged down.
        let sharpness: Vec<f64> = images.iter().map(|i| local_contrast(i, u, v, 20)).collect();
        let best = (0..frames)
            .max_by(|&a, &b| sharpness[a].total_cmp(&sharpness[b]))
            .unwrap();
        let fused = local_contrast(&composite, u, v, 20);
        eprintln!(
            "plate {t} at {:.0} mm: sharpest frame {best} ({:.0}), composite {fused:.0}, index {}",
            -plate[2],
            sharpness[best],
            index.get_pixel(u as u32, v as u32).0[0]
        );
        assert!(
            fused >= 0.9 * sharpness[best],
            "plate {t}: composite {fused}, frame {best} {}",
            sharpness[best]
        );
        for k in 0..frames {
            if sharpness[k] < 0.85 * sharpness[best] {
                single_frame_fails[k] = true;
            }
        }
        let chosen = index.get_pixel(u as u32, v as u32).0[0] as usize;
        assert!(
            chosen.abs_diff(best) <= 1,
            "plate {t}: index {chosen}, sharpest {best}"
        );
        // Depth over the plate's central 15 x 15 px, against its true depth.
        let (median, confident) = plate_depth(&depth, t);
        assert!(
            confident > 150,
            "plate {t}: {confident} confident pixels of 225"
        );
        let spacing = 175.0 / (frames - 1) as f64;
        eprintln!(
            "plate {t}: depth {median:.1} mm (truth {:.1}; frames {spacing:.1} mm apart)",
            -plate[2]
        );
        assert!(
            (median + plate[2]).abs() < 0.1 * spacing,
            "plate {t}: depth {median} mm, truly {}",
            -plate[2]
        );
    }
    assert!(
        single_frame_fails.iter().all(|f| *f),
        "the plates' depths are far enough apart that no single frame holds them all sharp"
    );

    // Depth refined generatively: asked for by name (an unknown method named), recorded in the
    // manifest, each plate's depth within the same bound.
    let r = http(
        addr,
        "POST",
        &format!("/v1/sweeps/{id}/depth"),
        r#"{"method": "magic"}"#,
    );
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (400, Some("method"))
    );
    let r = http(
        addr,
        "POST",
        &format!("/v1/sweeps/{id}/depth"),
        r#"{"method": "generative"}"#,
    );
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let op = wait_op(addr, r.json()["url"].as_str().unwrap());
    assert_eq!(op["state"], "succeeded", "{op}");
    let m = http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json();
    assert_eq!(m["products"]["depth_method"], "generative");
    assert_eq!(products["depth_method"], "focus_peak");
    let generative_tiff = http(addr, "GET", &format!("/v1/sweeps/{id}/depth"), "").body;
    let (_, _, refined) = tiff_f32(&generative_tiff);
    for (t, plate) in PLATES.iter().enumerate() {
        let (median, _) = plate_depth(&refined, t);
        let spacing = 175.0 / (frames - 1) as f64;
        eprintln!(
            "plate {t}: depth refined generatively {median:.1} mm (truth {:.1})",
            -plate[2]
        );
        assert!(
            (median + plate[2]).abs() < 0.1 * spacing,
            "plate {t}: refined depth {median} mm, truly {}",
            -plate[2]
        );
    }

    // The same offline, from the CLI on the stored directory, with a config of the test rig:
    // config/sim-ideal.toml's lens with the test rig's 640 x 512 sensor.
    let dir = storage.join(&id);
    let root = env!("CARGO_MANIFEST_DIR");
    let config = std::fs::read_to_string(format!("{root}/config/sim-ideal.toml"))
        .unwrap()
        .replace("\"lenses/", &format!("\"{root}/config/lenses/"))
        .replace("width_px = 1280", "width_px = 640")
        .replace("height_px = 1024", "height_px = 512");
    let config_path = storage.join("test-rig.toml");
    std::fs::write(&config_path, config).unwrap();
    std::fs::remove_file(dir.join("composite.tiff")).unwrap();
    // `scheimd sweep composite DIR --config ... ARGS`: what it printed.
    let offline = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_scheimd"))
            .args(["sweep", "composite"])
            .args(args)
            .arg(&dir)
            .arg("--config")
            .arg(&config_path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let made = offline(&[]);
    assert_eq!(made["reference_frame"], products["reference_frame"]);
    assert_eq!(made["depth_method"], "focus_peak");
    let again = image::open(dir.join("composite.tiff")).unwrap().to_luma16();
    assert_eq!(
        again, composite,
        "offline and online make the same composite"
    );
    let made = offline(&["--depth", "generative"]);
    assert_eq!(made["depth_method"], "generative");
    assert_eq!(
        std::fs::read(dir.join("depth.tiff")).unwrap(),
        generative_tiff,
        "offline and online refine depth alike"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_scheimd"))
        .args(["sweep", "composite", "/nonexistent"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("dir"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
