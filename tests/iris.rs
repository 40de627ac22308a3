//! The iris detector (`quality::iris`) against the simulator: frames of the built-in rig as it
//! truly is (its hidden truth: axis zeros, sensor mount, pivot, a lens that distorts), the
//! simulator's iris texture at several distances and places in the field, in focus and out;
//! the truth is where the simulator's own chief rays image the iris's centre and its limbus,
//! code that is not the detector's. Then through the API: the iris in every sweep frame's
//! record, the sweep's sharpest iris, and the live frame's.

mod common;
#[path = "common/focus_stack.rs"]
mod focus_stack;

use common::{http, serve_rig, temp_storage, wait_sweep};

use focus_stack::{photometry, truth_pixel};
use nalgebra::Vector3;
use scheim_sim::camera::photometry::to_digital;
use scheim_sim::camera::render::{FastOptions, FastRenderer, SensorSpec};
use scheim_sim::camera::scene::{Scene, Texture};
use scheim_sim::raytrace::OpticalRig;
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::Pose;
use scheimd::quality::iris::{detect, IrisMeasure, IsoGrade};
use scheimd::rig::SimRigOptions;
use serde_json::json;
use std::time::Duration;

const IRIS_MM: f64 = 11.0;
const PUPIL_MM: f64 = 4.0;

/// The built-in rig's scene (an iris on a 30 mm plate before a checkerboard 100 mm behind),
/// the iris's centre moved to `center` ({C}, mm).
fn eye_at(center: [f64; 3]) -> Scene {
    let mut scene = scheimd::rig::sim::sim_scene();
    scene.planes[0].center_mm = center;
    scene.planes[0].texture = Texture::Iris {
        iris_diameter_mm: IRIS_MM,
        pupil_diameter_mm: PUPIL_MM,
        seed: 7,
    };
    scene.planes[1].center_mm = [0.0, 0.0, center[2] - 100.0];
    scene
}

/// The truth's image of a circle of `diameter_mm` about `center` on the plane z = center.z:
/// its centre (the image of the circle's centre) and its mean diameter (px).
fn truth_circle(
    rig: &OpticalRig,
    spec: &SensorSpec,
    center: [f64; 3],
    diameter_mm: f64,
) -> ([f64; 2], f64) {
    let c = Vector3::from(center);
    let cp = truth_pixel(rig, spec, &c).expect("the centre images");
    let n = 180;
    let mean_radius = (0..n)
        .map(|k| {
            let t = std::f64::consts::TAU * k as f64 / n as f64;
            let x = c + 0.5 * diameter_mm * Vector3::new(t.cos(), t.sin(), 0.0);
            let p = truth_pixel(rig, spec, &x).expect("the limbus images");
            (p[0] - cp[0]).hypot(p[1] - cp[1])
        })
        .sum::<f64>()
        / n as f64;
    (cp, 2.0 * mean_radius)
}

struct Shot {
    measure: Option<IrisMeasure>,
    rig: OpticalRig,
    spec: SensorSpec,
}

/// An 8-bit noisy frame of `scene` at the stage's reported `axes`, rendered through the
/// truth's rig, and what the detector finds in it.
fn shoot(config: &Config, scene: &Scene, axes: &Pose, seed: u64) -> Shot {
    let truth = config.sim_truth;
    let spec = SensorSpec {
        pixel_pitch_um: config.sensor.pixel_pitch_um,
        width_px: config.sensor.width_px,
        height_px: config.sensor.height_px,
        pivot_px: truth.pivot_px,
    };
    let rig = truth.rig(&config.lens, axes);
    let rendered = FastRenderer::default()
        .render_with(&rig, &spec, scene, FastOptions::supersampled(2))
        .clone();
    let mut p = photometry(seed, true);
    p.bit_depth = 8;
    let px: Vec<u8> = to_digital(&rendered.radiance, &p)
        .iter()
        .map(|&v| v as u8)
        .collect();
    let measure = detect(&px, spec.width_px, spec.height_px);
    Shot { measure, rig, spec }
}

/// The reported sensor distance at which the truth's rig at `axes` (its sensor distance
/// aside) images `x` sharp at the sensor's pivot: a bisection on the truth's conjugate.
fn focused(config: &Config, axes: Pose, x: [f64; 3]) -> Pose {
    let truth = config.sim_truth;
    let x = Vector3::from(x);
    let miss = |d: f64| {
        let rig = truth.rig(
            &config.lens,
            &Pose {
                sensor_distance_mm: d,
                ..axes
            },
        );
        let image = rig.conjugate(&x).expect("an image");
        // The sensor's plane through its pivot, signed distance of the image from it.
        rig.sensor_normal().dot(&(image - rig.sensor_pivot()))
    };
    let (mut lo, mut hi) = (140.0, 200.0);
    assert!(miss(lo).signum() != miss(hi).signum());
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if miss(mid).signum() == miss(lo).signum() {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Pose {
        sensor_distance_mm: 0.5 * (lo + hi),
        ..axes
    }
}

/// In focus at 1.4 to 3.9 m, at the centre of the field and off it, square and with the lens
/// and sensor tilted: the iris's centre within 2 px of the truth's and its diameter within 2 %
/// (the bounds; the figures printed are what it does), the pupil's likewise, and the
/// ISO grade the grade of the true diameter. Out of focus by a blur of several pixels it still
/// finds them to the same bounds.
#[test]
fn the_detector_finds_the_simulators_iris() {
    let config = Config::builtin().expect("the built-in rig");
    let square = Pose::fronto_parallel(0.0);
    let tilted = Pose {
        lens_tilt: 3f64.to_radians(),
        lens_swing: -2f64.to_radians(),
        sensor_tilt: 4f64.to_radians(),
        ..square
    };
    let cases: [(&str, [f64; 3], Pose, f64); 7] = [
        ("1.4 m, centre", [0.0, 0.0, -1400.0], square, 0.0),
        ("2 m, centre", [0.0, 0.0, -2000.0], square, 0.0),
        ("2 m, corner", [-18.0, 12.0, -2000.0], square, 0.0),
        ("2 m, tilted", [6.0, -5.0, -2000.0], tilted, 0.0),
        ("2.9 m, centre", [0.0, 0.0, -2900.0], square, 0.0),
        ("3.9 m, off centre", [20.0, -15.0, -3900.0], square, 0.0),
        ("2 m, 0.3 mm out", [0.0, 0.0, -2000.0], square, 0.3),
    ];
    let mut grades = vec![];
    for (k, (name, center, axes, defocus)) in cases.into_iter().enumerate() {
        let mut pose = focused(&config, axes, center);
        pose.sensor_distance_mm += defocus;
        let shot = shoot(&config, &eye_at(center), &pose, 11 + k as u64);
        let (ic, id) = truth_circle(&shot.rig, &shot.spec, center, IRIS_MM);
        let (pc, pd) = truth_circle(&shot.rig, &shot.spec, center, PUPIL_MM);
        let m = shot
            .measure
            .unwrap_or_else(|| panic!("{name}: no iris found (truth {ic:?}, {id:.1} px)"));
        let err = |got: [f64; 2], want: [f64; 2]| (got[0] - want[0]).hypot(got[1] - want[1]);
        let (ie, pe) = (err(m.iris.center_px, ic), err(m.pupil.center_px, pc));
        let (ir, pr) = (
            m.iris.diameter_px / id - 1.0,
            m.pupil.diameter_px / pd - 1.0,
        );
        eprintln!(
            "{name}: iris {id:.1} px, centre off {ie:.2} px, diameter {:+.2} %; pupil {pd:.1} px, \
             off {pe:.2} px, {:+.2} %; {:?}, ring focus {:.4}, limbus residual {:.2} px",
            100.0 * ir,
            100.0 * pr,
            m.grade,
            m.focus,
            m.limbus_residual_px
        );
        assert!(ie < 2.0 && ir.abs() < 0.02, "{name}: iris {m:?}");
        assert!(pe < 2.0 && pr.abs() < 0.02, "{name}: pupil {m:?}");
        assert_eq!(m.grade, IsoGrade::of_diameter(id), "{name}");
        grades.push(m.grade);
    }
    // The distances were chosen to span the grades.
    for g in [IsoGrade::Pass, IsoGrade::Marginal, IsoGrade::Fail] {
        assert!(grades.contains(&g), "{g:?} in {grades:?}");
    }
}

/// The ring's focus measure peaks where the iris is in focus, and no iris is found where
/// there is none: the built-in scene with the iris plate's texture replaced by a random one,
/// a checkerboard, or a blank.
#[test]
fn the_ring_is_sharpest_in_focus_and_no_eye_gives_no_iris() {
    let config = Config::builtin().expect("the built-in rig");
    let center = [4.0, 3.0, -2000.0];
    let at_focus = focused(&config, Pose::fronto_parallel(0.0), center);
    let focus: Vec<f64> = [-0.2, -0.1, 0.0, 0.1, 0.2]
        .iter()
        .enumerate()
        .map(|(k, dz)| {
            let pose = Pose {
                sensor_distance_mm: at_focus.sensor_distance_mm + dz,
                ..at_focus
            };
            shoot(&config, &eye_at(center), &pose, 40 + k as u64)
                .measure
                .expect("an iris")
                .focus
        })
        .collect();
    eprintln!("ring focus over -0.2..0.2 mm: {focus:?}");
    assert!(focus[0] < focus[1] && focus[1] < focus[2], "{focus:?}");
    assert!(focus[4] < focus[3] && focus[3] < focus[2], "{focus:?}");

    for (name, texture) in [
        (
            "random",
            Texture::Random {
                feature_mm: 0.5,
                seed: 3,
            },
        ),
        ("checkerboard", Texture::Checkerboard { square_mm: 1.5 }),
        ("blank", Texture::Uniform { radiance: 0.5 }),
    ] {
        let mut scene = eye_at(center);
        scene.planes[0].texture = texture;
        let found = shoot(&config, &scene, &at_focus, 60).measure;
        assert!(found.is_none(), "{name}: {found:?}");
    }
}

/// Through the API on the built-in rig (its iris 2 m away, an ideal truth): a focal sweep
/// across the iris's focus records the iris in every frame, where the simulator's chief rays
/// put it; `best?iris=1` is the frame truly focused nearest the iris; a live frame's
/// `Frame-Iris` header is the detector's answer on the pixels sent with it; a sweep asked not
/// to measure records neither focus nor iris and has no best frame; bad queries are named.
#[test]
fn sweep_records_carry_the_iris_and_the_sharpest_iris_frame_is_the_focused_one() {
    let storage = temp_storage("iris-api");
    let options = SimRigOptions::new(&storage);
    let spec = options.sensor;
    let s = serve_rig(options);
    let addr = s.addr;
    let truth = SimTruth::default();
    let lens = scheimd::rig::sim::sim_lens();
    let iris = [0.0, 0.0, -2000.0];
    let focus_at = focused_on(&truth, &lens, iris);
    // Nine frames 0.08 mm apart across the focus, its sharpest not on the grid.
    let start = focus_at - 0.33;
    let sweep = json!({
        "scan": { "axis": "sensor_distance", "start": start, "stop": start + 0.65, "step": 0.08 },
        "format": "png",
    });
    let r = http(addr, "POST", "/v1/sweeps", &sweep.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "completed", "{m}");
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 9);
    let mut nearest = (f64::INFINITY, usize::MAX);
    for rec in frames {
        let k = rec["index"].as_u64().unwrap() as usize;
        let d = rec["measured"]["sensor_distance"].as_f64().unwrap();
        if (d - focus_at).abs() < nearest.0 {
            nearest = ((d - focus_at).abs(), k);
        }
        let found: IrisMeasure = serde_json::from_value(rec["iris"].clone())
            .unwrap_or_else(|e| panic!("frame {k}: {e}: {}", rec["iris"]));
        let rig = truth.rig(&lens, &Pose::fronto_parallel(d));
        let (c, dia) = truth_circle(&rig, &spec, iris, IRIS_MM);
        let off = (found.iris.center_px[0] - c[0]).hypot(found.iris.center_px[1] - c[1]);
        assert!(off < 2.0, "frame {k}: {found:?} vs {c:?}");
        assert!(
            (found.iris.diameter_px / dia - 1.0).abs() < 0.02,
            "frame {k}: {found:?} vs {dia}"
        );
        assert_eq!(found.grade, IsoGrade::Pass, "frame {k}: 263 px");
    }
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best?iris=1"), "").json();
    assert_eq!(r["by"], "iris", "{r}");
    assert_eq!(r["index"].as_u64(), Some(nearest.1 as u64), "{r}");
    // Chosen by the ring's measure, not the frame's.
    for (point, rec) in r["curve"].as_array().unwrap().iter().zip(frames) {
        assert_eq!(point["focus"], rec["iris"]["focus"], "{r}");
    }
    for (query, field) in [
        ("iris=2", "iris"),
        ("iris=1&tile=1,1", "iris"),
        ("iris=1&target=0", "iris"),
        ("iris=yes", "iris"),
    ] {
        let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best?{query}"), "");
        assert!(r.status == 400 || r.status == 422, "{query}: {}", r.status);
        assert_eq!(r.json()["field"], field, "{query}");
    }

    // The live frame's iris is the detector's on those very pixels.
    let r = http(addr, "GET", "/v1/camera/frame?quality=1", "");
    assert_eq!(r.status, 200);
    let said: Option<IrisMeasure> =
        serde_json::from_str(r.header("frame-iris").expect("a Frame-Iris header")).unwrap();
    let img = image::load_from_memory(&r.body).unwrap().to_luma8();
    assert!(said.is_some());
    assert_eq!(said, detect(img.as_raw(), img.width(), img.height()));

    // Not measured: no focus, no iris, nothing to choose by.
    let quick = json!({
        "scan": { "axis": "sensor_distance", "start": start, "stop": start + 0.2, "step": 0.1 },
        "quality": false,
    });
    let r = http(addr, "POST", "/v1/sweeps", &quick.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "completed", "{m}");
    for rec in m["frames"].as_array().unwrap() {
        assert!(rec["focus"].is_null() && rec["iris"].is_null(), "{rec}");
    }
    let r = http(addr, "GET", &format!("/v1/sweeps/{id}/best"), "");
    assert_eq!(r.status, 409);
    let _ = std::fs::remove_dir_all(&storage);
}

/// The sensor distance at which `truth`'s rig, square, images `x` sharp (its conjugate's depth:
/// the pivot sits at (0, 0, d)).
fn focused_on(truth: &SimTruth, lens: &scheimd::optics::Lens, x: [f64; 3]) -> f64 {
    truth
        .rig(lens, &Pose::fronto_parallel(160.0))
        .conjugate(&Vector3::from(x))
        .expect("an image")
        .z
}
