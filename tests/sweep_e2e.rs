//! Sweeps end to end over HTTP against the built-in simulated rig: an iris volume planned,
//! applied and swept with the planned tilt sweep, every frame downloaded and judged from the
//! pixels alone; cancelling mid-sweep; bad input refused with the rig unmoved; two clients
//! competing for the motion lease; an idempotent retry. (The event stream is in events_e2e.rs,
//! stored frames' self-description in frame_files.rs.)

// Targets are indices into several parallel tables here.
#![allow(clippy::needless_range_loop)]

mod common;

use common::*;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheimd::rig::SimRigOptions;
use serde_json::{json, Value};
use std::time::Duration;

const LENS: &str = r#"{"focal_length_mm":150.0,"pupil_magnification":0.85,"entrance_pupil_mm":-5.0,"exit_pupil_mm":20.0,"f_number":4.0}"#;

/// Small textured plates spread through the volume, none hiding another.
fn targets() -> Vec<[f64; 3]> {
    vec![
        [-6.0, -3.5, -1925.0],
        [0.0, 3.5, -1955.0],
        [6.0, -3.5, -1990.0],
        [-6.0, 3.5, -2030.0],
        [0.0, -3.5, -2060.0],
        [6.0, 3.5, -2090.0],
    ]
}

/// Fronto-parallel plates of random texture, 3.6 mm square, centred on `centers`; textures
/// seeded from `seed` on.
fn plates(centers: &[[f64; 3]], seed: u64) -> Scene {
    Scene {
        background: 0.2,
        planes: centers
            .iter()
            .enumerate()
            .map(|(i, t)| TexturedPlane {
                rotation_deg: 0.0,
                center_mm: *t,
                normal: [0.0, 0.0, 1.0],
                width_mm: 3.6,
                height_mm: 3.6,
                texture: Texture::Random {
                    feature_mm: 0.12,
                    seed: seed + i as u64,
                },
            })
            .collect(),
    }
}

fn scene() -> Scene {
    plates(&targets(), 1)
}

fn volume() -> Value {
    json!({ "center_mm": [0.0, 0.0, -2005.0], "size_mm": [16.0, 10.0, 200.0] })
}

#[test]
fn an_iris_volume_is_swept_and_every_target_is_sharpest_where_the_plan_says() {
    let mut options = SimRigOptions::new(temp_storage("sweep-volume"));
    options.scene = scene();
    let s = serve_rig(options);
    let addr = s.addr;

    // 16-bit frames.
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["pixel_format"] = json!("Mono16");
    let r = http(addr, "PUT", "/v1/camera/settings", &settings.to_string());
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));

    // Plan the volume and apply its best single pose.
    let sensor = json!({ "pixel_pitch_um": 3.45, "width_px": 640, "height_px": 512 });
    let body = json!({
        "lens": serde_json::from_str::<Value>(LENS).unwrap(), "sensor": sensor,
        "pose": { "sensor_distance_mm": 160.0 }, "volume": volume(), "coc_um": 10.0,
        "axes": ["lens_tilt", "sensor_distance"],
        "limits": { "lens_tilt": { "min": -15, "max": 15 }, "sensor_distance": { "min": 145, "max": 195 } },
        "apply": true,
    });
    let r = http(addr, "POST", "/v1/optics/volume", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let plan = r.json();
    assert_eq!(
        wait_op(addr, plan["applied"]["url"].as_str().unwrap())["state"],
        "succeeded"
    );
    let status = http(addr, "GET", "/v1/status", "").json();
    let tilt = status["stage"]["axes"][0]["measured"].as_f64().unwrap();
    assert!(
        (tilt - plan["pose"]["lens_tilt_deg"].as_f64().unwrap()).abs() < 0.01,
        "{status}"
    );

    // The planned tilt sweep, with the targets' coverage recorded per frame.
    let sweep = json!({
        "volume": { "volume": volume(), "coc_um": 10.0, "sweep": "tilt" },
        "targets_mm": targets(), "format": "tiff",
    });
    let r = http(addr, "POST", "/v1/sweeps", &sweep.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(120));
    assert_eq!(m["state"], "completed", "{m}");
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), m["planned_frames"].as_u64().unwrap() as usize);
    assert!(
        frames.len() >= 3,
        "a tilt sweep of one frame proves nothing"
    );
    eprintln!("tilt sweep of {} frames", frames.len());

    // Judge every frame from its pixels: where is each target sharpest?
    let n = targets().len();
    let mut sharpness = vec![vec![0.0; frames.len()]; n];
    for (k, f) in frames.iter().enumerate() {
        let r = http(addr, "GET", &format!("/v1/sweeps/{id}/frames/{k}"), "");
        assert_eq!((r.status, r.content_type.as_str()), (200, "image/tiff"));
        let img = image::load_from_memory(&r.body).unwrap().to_luma16();
        assert_eq!(f["bit_depth"], 16);
        // Where the targets image at this frame's measured pose (the model places the window;
        // the pixels judge the focus).
        let m = &f["measured"];
        let project = json!({
            "lens": serde_json::from_str::<Value>(LENS).unwrap(), "sensor": sensor,
            "pose": {
                "lens_tilt_deg": m["lens_tilt"], "lens_swing_deg": m["lens_swing"],
                "sensor_tilt_deg": m["sensor_tilt"], "sensor_swing_deg": m["sensor_swing"],
                "sensor_distance_mm": m["sensor_distance"],
            },
            "points_mm": targets(),
        });
        let p = http(addr, "POST", "/v1/optics/project", &project.to_string()).json();
        for t in 0..n {
            let px = &p["image_px"][t];
            let (u, v) = (px[0].as_f64().unwrap(), px[1].as_f64().unwrap());
            sharpness[t][k] = laplacian_variance(&img, u, v, 20);
        }
    }
    for t in 0..n {
        let best = (0..frames.len())
            .max_by(|&a, &b| sharpness[t][a].total_cmp(&sharpness[t][b]))
            .unwrap();
        let covering: Vec<usize> = (0..frames.len())
            .filter(|&k| {
                frames[k]["covers_targets"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|c| c == t)
            })
            .collect();
        assert!(!covering.is_empty(), "the plan covers target {t} nowhere");
        // Where two frames' depths of field meet, a target at the seam is nearly as sharp in
        // both; the renderer's blur and the noise can order such a pair either way. So: the
        // frames the model says hold it sharp are, from the pixels, where it is sharpest, to
        // within 5 %.
        let best_covering = covering
            .iter()
            .map(|&k| sharpness[t][k])
            .fold(0.0, f64::max);
        assert!(
            best_covering >= 0.95 * sharpness[t][best],
            "target {t} is sharpest in frame {best}, the plan says {covering:?}; sharpness {:?}",
            sharpness[t]
        );
        eprintln!("target {t}: best {best}, covered by {covering:?}");
        // And the focus really varies: the best frame is clearly sharper than the worst.
        let worst = sharpness[t].iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(sharpness[t][best] > 1.5 * worst, "{:?}", sharpness[t]);
        // The daemon's own choice by its stored focus measure (the tile the target images in)
        // is, by this test's own measure of the pixels, as sharp as the sharpest to 10 %.
        let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best?target={t}"), "");
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let chosen = r.json();
        assert_eq!(chosen["by"], "target");
        assert_eq!(chosen["curve"].as_array().unwrap().len(), frames.len());
        let k = chosen["index"].as_u64().unwrap() as usize;
        assert!(
            sharpness[t][k] >= 0.9 * sharpness[t][best],
            "target {t}: the daemon chose frame {k}, the pixels say {best}: {chosen}"
        );
    }

    // The whole frame's sharpest is the record with the largest measure; bad queries name
    // their parameter.
    let best_record = (0..frames.len())
        .max_by(|&a, &b| {
            let f = |k: usize| frames[k]["focus"]["focus"].as_f64().unwrap();
            f(a).total_cmp(&f(b))
        })
        .unwrap();
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best"), "").json();
    assert_eq!(
        (r["by"].as_str(), r["index"].as_u64()),
        (Some("frame"), Some(best_record as u64))
    );
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best?tile=3,7"), "").json();
    assert_eq!(r["by"], "tile");
    for (query, field) in [
        ("tile=8,0", "tile"),
        ("tile=three", "tile"),
        ("target=99", "target"),
        ("tile=1,1&target=0", "target"),
    ] {
        let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best?{query}"), "");
        assert_eq!(
            r.status,
            422,
            "{query}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(r.json()["field"], field, "{query}");
    }
    let r = http(addr, "GET", "/v1/sweeps/sweep-0-0/best", "");
    assert_eq!(r.status, 404);

    // A live frame's measure in its header is the measure of the pixels delivered with it.
    let r = http(addr, "GET", "/v1/camera/frame?quality=1", "");
    assert_eq!(r.status, 200);
    let header = r.header("frame-focus").expect("a Frame-Focus header");
    let said: scheimd::quality::focus::FocusMeasure = serde_json::from_str(header).unwrap();
    let img = image::load_from_memory(&r.body).unwrap().to_luma16();
    let own = scheimd::quality::focus::measure(img.as_raw(), img.width(), img.height());
    assert_eq!(said, own);
    let r = http(addr, "GET", "/v1/camera/frame?quality=2", "");
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (422, Some("quality"))
    );
}

/// Where the grid-stabbing planner of before left its focal sweep's gaps for this request (the
/// built-in rig from a sensor distance of 160 mm, the volume below, c = 20 um): on every line
/// through the box, 7.5 to 11.75 mm of depth between consecutive frames' depths of field, centred
/// at these z ({C}, mm); a plate there was about 1.45 c out of focus in its nearest frame.
const OLD_GAP_DEPTHS_MM: [f64; 5] = [-1968.6, -2005.6, -2042.6, -2079.5, -2116.5];

/// One plate per old gap, spread across the field of view so that none hides another.
fn gap_plates() -> Vec<[f64; 3]> {
    let lateral = [
        [-7.0, -4.5],
        [0.0, 4.5],
        [7.0, -4.5],
        [-7.0, 4.5],
        [7.0, 4.5],
    ];
    OLD_GAP_DEPTHS_MM
        .iter()
        .zip(lateral)
        .map(|(z, [x, y])| [x, y, *z])
        .collect()
}

/// The sensor distance at which the rig's untilted lens blurs the on-axis point at depth `z` by
/// `blur_mm`, the sensor behind its focus (the blur grows linearly with that distance).
fn sensor_distance_for_blur(p: &[f64; 3], blur_mm: f64) -> f64 {
    use scheimd::optics::{blur_spot, Imaging, Pose};
    let lens = scheimd::rig::sim_lens();
    let x = nalgebra::Vector3::from(*p);
    let im = Imaging::new(&lens, &Pose::fronto_parallel(160.0)).unwrap();
    let z0 = im.conjugate(&x).unwrap().z;
    let kappa = blur_spot(&im.with_sensor_distance(z0 + 1.0), &x)
        .unwrap()
        .diameter_mm();
    z0 + blur_mm / kappa
}

#[test]
fn plates_where_the_grid_planner_left_gaps_are_sharp_in_some_frame_from_the_pixels() {
    let centers = gap_plates();
    let mut options = SimRigOptions::new(temp_storage("sweep-gaps"));
    options.scene = plates(&centers, 40);
    let s = serve_rig(options);
    let addr = s.addr;
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["pixel_format"] = json!("Mono16");
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        200
    );
    home(addr);
    let sensor = scheimd::optics::SensorGrid {
        pixel_pitch_um: 3.45,
        width_px: 640,
        height_px: 512,
        pivot_px: None,
    };
    let coc_mm = 0.020;
    // Where a plate images with the untilted lens (the model places the window; the pixels
    // judge the focus), and how sharp its window is in a frame.
    let window = |p: &[f64; 3], pose: &scheimd::optics::Pose| {
        let im = scheimd::optics::Imaging::new(&scheimd::rig::sim_lens(), pose).unwrap();
        let q = im.chief_ray_image(&nalgebra::Vector3::from(*p)).unwrap();
        sensor.mm_to_px(&q)
    };
    let sharpness = |img: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>,
                     p: &[f64; 3],
                     pose: &scheimd::optics::Pose| {
        let c = window(p, pose);
        local_contrast(img, c.x, c.y, 20)
    };
    let frame_at = |z: f64| {
        let r = http(
            addr,
            "POST",
            "/v1/stage/move",
            &json!({ "lens_tilt_deg": 0.0, "sensor_distance_mm": z }).to_string(),
        );
        assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
        assert_eq!(
            wait_op(addr, r.json()["url"].as_str().unwrap())["state"],
            "succeeded"
        );
        let r = http(addr, "GET", "/v1/camera/frame?format=tiff", "");
        assert_eq!(r.status, 200);
        image::load_from_memory(&r.body).unwrap().to_luma16()
    };
    // The judge: each plate's sharpness with the rig set to blur it by exactly c, and by 1.5 c.
    // A plate is sharp in the sweep when some frame is at least as sharp as at c; the judge must
    // tell c from 1.5 c, or it proves nothing.
    let mut at_c = Vec::new();
    for p in &centers {
        let z_c = sensor_distance_for_blur(p, coc_mm);
        let z_worse = sensor_distance_for_blur(p, 1.5 * coc_mm);
        let pose = |z| scheimd::optics::Pose::fronto_parallel(z);
        let s_c = sharpness(&frame_at(z_c), p, &pose(z_c));
        let s_worse = sharpness(&frame_at(z_worse), p, &pose(z_worse));
        assert!(
            s_worse < 0.85 * s_c,
            "the judge cannot tell a blur of c from 1.5 c at {p:?}: {s_c} vs {s_worse}"
        );
        at_c.push(s_c);
    }

    // The planned focal sweep from a known pose.
    let r = http(
        addr,
        "POST",
        "/v1/stage/move",
        &json!({ "lens_tilt_deg": 0.0, "sensor_distance_mm": 160.0 }).to_string(),
    );
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().unwrap())["state"],
        "succeeded"
    );
    let body = json!({
        "volume": {
            "volume": { "center_mm": [0.0, 0.0, -2000.0], "size_mm": [20.0, 16.0, 300.0] },
            "coc_um": 20.0, "sweep": "focal",
        },
        "targets_mm": centers, "format": "tiff",
    });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(120));
    assert_eq!(m["state"], "completed", "{m}");
    let frames = m["frames"].as_array().unwrap();
    eprintln!("focal sweep of {} frames", frames.len());
    let mut best = vec![(0.0f64, usize::MAX); centers.len()];
    for (k, f) in frames.iter().enumerate() {
        let r = http(addr, "GET", &format!("/v1/sweeps/{id}/frames/{k}"), "");
        let img = image::load_from_memory(&r.body).unwrap().to_luma16();
        let pose = scheimd::optics::Pose::fronto_parallel(
            f["measured"]["sensor_distance"].as_f64().unwrap(),
        );
        for (t, p) in centers.iter().enumerate() {
            let v = sharpness(&img, p, &pose);
            if v > best[t].0 {
                best[t] = (v, k);
            }
        }
    }
    for (t, p) in centers.iter().enumerate() {
        let (v, k) = best[t];
        eprintln!(
            "plate {t} at z = {}: sharpest in frame {k}, {:.2} x its sharpness at c",
            p[2],
            v / at_c[t]
        );
        assert!(
            v >= 0.97 * at_c[t],
            "plate {t} at z = {} (an old gap) is sharp in no frame: best {v} in frame {k}, \
             {} at a blur of c",
            p[2],
            at_c[t]
        );
        // ... and the model agrees about which frame that is.
        let covers = frames[k]["covers_targets"].as_array().unwrap();
        assert!(covers.iter().any(|c| c == t), "frame {k}: {covers:?}");
    }
}

#[test]
fn a_cancelled_sweep_stops_the_rig_and_keeps_its_frames() {
    let s = serve_rig(SimRigOptions::new(temp_storage("sweep-cancel")));
    let addr = s.addr;
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 190.0, "step": 1.0 }, "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json()["frames"]
        .as_array()
        .map_or(0, |f| f.len())
        < 3
    {
        assert!(std::time::Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(20));
    }
    // A second sweep meanwhile is refused.
    assert_eq!(
        http(addr, "POST", "/v1/sweeps", &body.to_string()).status,
        409
    );
    // A running sweep is not deleted: it is cancelled first.
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/sweeps/{id}"), "").status,
        409
    );
    let r = http(addr, "POST", &format!("/v1/sweeps/{id}/cancel"), "");
    assert_eq!(r.status, 202);
    assert_eq!(
        r.json()["state"],
        "running",
        "the cancel is under way: {}",
        r.json()
    );
    let m = wait_sweep(addr, &id, Duration::from_secs(20));
    assert_eq!(m["state"], "cancelled", "{m}");
    let kept = m["frames"].as_array().unwrap();
    assert!(kept.len() >= 3 && kept.len() < 41, "{} frames", kept.len());
    frames_are_whole(addr, &id, &m);
    // The rig is at rest, short of the sweep's end.
    std::thread::sleep(Duration::from_millis(300));
    let before = s.rig.stage_sim.physical_steps();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(s.rig.stage_sim.physical_steps(), before);
    let sd = http(addr, "GET", "/v1/status", "").json()["stage"]["axes"][4]["measured"]
        .as_f64()
        .unwrap();
    assert!(sd < 189.0, "{sd}");
    // Listed, and the frame past the end is a 404.
    let list = http(addr, "GET", "/v1/sweeps", "").json();
    assert!(list
        .as_array()
        .unwrap()
        .iter()
        .any(|s| s["id"] == id.as_str()));
    assert_eq!(
        http(addr, "GET", &format!("/v1/sweeps/{id}/frames/999"), "").status,
        404
    );
    // Cancelling again answers with the summary; deleting the ended sweep removes it whole.
    let again = http(addr, "POST", &format!("/v1/sweeps/{id}/cancel"), "");
    assert_eq!(
        (again.status, again.json()["state"].as_str()),
        (200, Some("cancelled"))
    );
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/sweeps/{id}"), "").status,
        204
    );
    assert_eq!(
        http(addr, "GET", &format!("/v1/sweeps/{id}"), "").status,
        404
    );
    assert_eq!(
        http(addr, "GET", &format!("/v1/sweeps/{id}/frames/0"), "").status,
        404
    );
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/sweeps/{id}"), "").status,
        404
    );
    assert!(!std::path::Path::new(&s.rig.state.acq.store().root().join(&id)).exists());
}

#[test]
fn bad_sweeps_get_a_problem_naming_the_field_and_nothing_moves() {
    let s = serve_rig(SimRigOptions::new(temp_storage("sweep-bad")));
    let addr = s.addr;
    let before = s.rig.stage_sim.physical_steps();
    let cases: &[(&str, u16, Option<&str>)] = &[
        (r#"{"poses": [{"lens_tilt_deg": NaN}]}"#, 400, None),
        (
            r#"{"poses": [{"lens_tilt_deg": 1.0}, {"lens_tilt_deg": 40.0}]}"#,
            422,
            Some("poses[1].lens_tilt_deg"),
        ),
        (
            r#"{"poses": [{"lens_roll_deg": 1.0}]}"#,
            400,
            Some("poses[0].lens_roll_deg"),
        ),
        (
            r#"{"scan": {"axis": "sensor_distance", "start": 150, "stop": 190, "step": 0.00001}}"#,
            422,
            Some("scan.step"),
        ),
        (
            r#"{"scan": {"axis": "sensor_distance", "start": 150, "stop": 190, "step": -1}}"#,
            422,
            Some("scan.step"),
        ),
        (
            r#"{"scan": {"axis": "focus_ring", "start": 1, "stop": 2, "step": 1}}"#,
            400,
            Some("scan.axis"),
        ),
        (r#"{"poses": []}"#, 422, Some("poses")),
        (
            r#"{"poses": [{"sensor_distance_mm": 160}], "format": "bmp"}"#,
            400,
            Some("format"),
        ),
        (
            r#"{"poses": [{"sensor_distance_mm": 160}], "scan": {"axis": "lens_tilt", "start": 0, "stop": 1, "step": 1}}"#,
            422,
            None,
        ),
        (r#"{"poses": [{"sensor_distance_mm": 160}"#, 400, None),
        (
            r#"{"volume": {"volume": {"center_mm": [0, 0, -2000], "size_mm": [10, 10, -5]}, "coc_um": 10}}"#,
            422,
            None,
        ),
    ];
    for (body, status, field) in cases {
        let r = http(addr, "POST", "/v1/sweeps", body);
        assert_eq!(
            r.status,
            *status,
            "{body}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(r.content_type, "application/problem+json", "{body}");
        let p = r.json();
        assert!(p["type"]
            .as_str()
            .unwrap()
            .starts_with("https://scheimd.dev/problems/"));
        if let Some(f) = field {
            assert_eq!(p["field"], *f, "{body}: {p}");
        }
    }
    // A body over the limit.
    let huge = format!(
        r#"{{"poses": [{}]}}"#,
        vec![r#"{"sensor_distance_mm": 160}"#; 60_000].join(",")
    );
    assert_eq!(http(addr, "POST", "/v1/sweeps", &huge).status, 413);
    assert_eq!(
        http(addr, "GET", "/v1/sweeps", "")
            .json()
            .as_array()
            .unwrap()
            .len(),
        0
    );
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(s.rig.stage_sim.physical_steps(), before);
}

#[test]
fn two_clients_compete_for_the_motion_lease() {
    let s = serve_rig(SimRigOptions::new(temp_storage("sweep-lease")));
    let addr = s.addr;
    let a = http(
        addr,
        "POST",
        "/v1/lease",
        r#"{"holder": "station-a", "ttl_s": 30}"#,
    );
    assert_eq!(a.status, 201);
    let lease = a.json()["id"].as_str().unwrap().to_string();
    let b = http(addr, "POST", "/v1/lease", r#"{"holder": "station-b"}"#);
    assert_eq!(b.status, 409);
    assert!(b.json()["detail"].as_str().unwrap().contains("station-a"));
    let mv = r#"{"sensor_distance_mm": 162}"#;
    let before = s.rig.stage_sim.physical_steps();
    assert_eq!(http(addr, "POST", "/v1/stage/move", mv).status, 409);
    assert_eq!(
        request(
            addr,
            "POST",
            "/v1/stage/move",
            &[("Motion-Lease", "lease-forged")],
            mv
        )
        .status,
        409
    );
    assert_eq!(
        http(
            addr,
            "POST",
            "/v1/sweeps",
            r#"{"poses": [{"sensor_distance_mm": 161}]}"#
        )
        .status,
        409
    );
    assert_eq!(s.rig.stage_sim.physical_steps(), before);
    // The holder moves; the other may still stop.
    let r = request(
        addr,
        "POST",
        "/v1/stage/move",
        &[("Motion-Lease", &lease)],
        mv,
    );
    assert_eq!(r.status, 202);
    assert_eq!(http(addr, "POST", "/v1/stage/stop", "").status, 200);
    wait_op(addr, r.json()["url"].as_str().unwrap());
    // Released, the other client gets it.
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/lease/{lease}"), "").status,
        204
    );
    assert_eq!(
        http(addr, "POST", "/v1/lease", r#"{"holder": "station-b"}"#).status,
        201
    );
    assert_eq!(
        http(
            addr,
            "POST",
            "/v1/lease",
            r#"{"holder": "station-c", "ttl_s": -1}"#
        )
        .status,
        422
    );
}

#[test]
fn a_retried_post_with_the_same_idempotency_key_starts_one_operation() {
    let s = serve_rig(SimRigOptions::new(temp_storage("sweep-idem")));
    let addr = s.addr;
    let key = [("Idempotency-Key", "move-1-3f0c9a7e2b")];
    let mv = r#"{"sensor_distance_mm": 163}"#;
    let first = request(addr, "POST", "/v1/stage/move", &key, mv);
    let again = request(addr, "POST", "/v1/stage/move", &key, mv);
    assert_eq!((first.status, again.status), (202, 202));
    assert_eq!(first.json()["id"], again.json()["id"]);
    // The replay is the whole first answer, Location included, and says it is a replay.
    let raw = |extra: &str| {
        use std::io::{Read, Write};
        let mut sock = std::net::TcpStream::connect(addr).unwrap();
        write!(
            sock,
            "POST /v1/stage/move HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\n{extra}Content-Length: {}\r\n\r\n{mv}",
            mv.len()
        )
        .unwrap();
        let mut text = String::new();
        sock.read_to_string(&mut text).unwrap();
        text.to_ascii_lowercase()
    };
    let replay = raw("Idempotency-Key: move-1-3f0c9a7e2b\r\n");
    assert!(replay.contains("location: /v1/operations/"), "{replay}");
    assert!(replay.contains("idempotent-replayed: true"), "{replay}");
    let other = request(
        addr,
        "POST",
        "/v1/stage/move",
        &key,
        r#"{"sensor_distance_mm": 150}"#,
    );
    assert_eq!(other.status, 422);
    wait_op(addr, first.json()["url"].as_str().unwrap());
    // Keys too short to be unique are refused, naming the header.
    let short = request(
        addr,
        "POST",
        "/v1/stage/move",
        &[("Idempotency-Key", "k1")],
        mv,
    );
    assert_eq!(
        (short.status, short.json()["field"].as_str()),
        (422, Some("Idempotency-Key"))
    );
    // Every route the table marks idempotent honours the key: the lease, camera settings.
    let lk = [("Idempotency-Key", "lease-take-77aa01")];
    let take = r#"{"holder": "station-1", "ttl_s": 30}"#;
    let l1 = request(addr, "POST", "/v1/lease", &lk, take);
    let l2 = request(addr, "POST", "/v1/lease", &lk, take);
    assert_eq!(
        (l1.status, l2.status),
        (201, 201),
        "{}",
        String::from_utf8_lossy(&l2.body)
    );
    assert_eq!(l1.json()["id"], l2.json()["id"]);
    let settings = http(addr, "GET", "/v1/camera/settings", "").body;
    let ck = [("Idempotency-Key", "settings-0001-aa")];
    let body = String::from_utf8(settings).unwrap();
    let c1 = request(addr, "PUT", "/v1/camera/settings", &ck, &body);
    assert_eq!(c1.status, 200);
    let mut changed: Value = serde_json::from_str(&body).unwrap();
    changed["gain_db"] = json!(6.0);
    let c2 = request(
        addr,
        "PUT",
        "/v1/camera/settings",
        &ck,
        &changed.to_string(),
    );
    assert_eq!(c2.status, 422, "a key reused for other settings");
}
