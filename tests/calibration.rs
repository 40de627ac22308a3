//! Calibration against the built-in rig's hidden truth (config/sim.toml's `[sim.truth]`), on
//! corners the simulator's own ray model puts on the sensor (`SimTruth::rig`, the rig the
//! simulated camera renders through), with Gaussian noise: the fit must find the truth it was
//! never told, to within its own standard deviations and the figures.

use nalgebra::{Matrix3, Vector3};
use scheimd::calibration::{
    calibrate, solve::rotation_angle_deg, Board, BoardPose, CameraModel, Fit, Nominal, Param, View,
    RIG_PARAMS,
};
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::{Lens, Pose, SensorGrid};

#[path = "common/rng.rs"]
mod rng;
use rng::Rng;
#[path = "common/focus_truth.rs"]
mod focus_truth;

fn rot_xy(a: f64, b: f64) -> Matrix3<f64> {
    scheim_sim::raytrace::intrinsic_xy(a, b)
}

fn rz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Where the simulator truly puts board point `x` ({C}, mm) for reported axes, in pixels.
fn true_pixel(
    truth: &SimTruth,
    lens: &Lens,
    sensor: &SensorGrid,
    axes: &Pose,
    x: &Vector3<f64>,
) -> Option<[f64; 2]> {
    let rig = truth.rig(lens, axes);
    let p = rig.chief_ray_image(x)?;
    let [u0, v0] = truth
        .pivot_px
        .unwrap_or([sensor.width_px as f64 / 2.0, sensor.height_px as f64 / 2.0]);
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let (u, v) = (u0 + p.x / pitch, v0 + p.y / pitch);
    (u >= 0.0 && v >= 0.0 && u <= sensor.width_px as f64 && v <= sensor.height_px as f64)
        .then_some([u, v])
}

/// A rig to calibrate: its config (lens, sensor), its hidden truth, and the views' ranges.
struct TestRig {
    lens: Lens,
    sensor: SensorGrid,
    sim_truth: SimTruth,
    /// Board distances (mm).
    distance_mm: (f64, f64),
    /// How far the stage steps the lens between views of one placement (deg).
    lens_step_deg: f64,
    /// And the sensor distance (mm).
    distance_step_mm: f64,
    /// The sensor distance axis's soft limits (mm).
    focus_range_mm: (f64, f64),
}

impl TestRig {
    fn builtin() -> TestRig {
        let config = Config::builtin().unwrap();
        TestRig {
            lens: config.lens,
            sensor: config.sensor,
            sim_truth: config.sim_truth,
            distance_mm: (1500.0, 2500.0),
            lens_step_deg: 0.3,
            distance_step_mm: 3.0,
            focus_range_mm: (149.0, 191.0),
        }
    }

    /// Seed 001's rig: the Cinegon 1.4/8.2 mm on a 656 x 494 sensor of 9.9 um pixels, with a
    /// truth like theirs (the sensor 3 deg off square, their eps).
    fn cinegon() -> TestRig {
        let datasheet: scheimd::optics::LensDatasheet =
            serde_json::from_str(include_str!("../config/lenses/cinegon-1.4-8.2.json")).unwrap();
        let lens = Lens::from_datasheet(&datasheet).unwrap();
        let truth: SimTruth = serde_json::from_value(serde_json::json!({
            "axis_zero": { "lens_tilt_deg": 0.3, "lens_swing_deg": -0.2, "sensor_tilt_deg": 0.25,
                           "sensor_swing_deg": -0.15, "sensor_distance_mm": 0.05 },
            "sensor_tilt_error_deg": [-0.451, 3.051],
            "sensor_roll_error_deg": 0.1,
            "pivot_px": [335.0, 240.0],
            "entrance_pupil_mm": 0.5,
            "entrance_pupil_motion": { "eps1_mm": -5.304, "eps2_mm": 6.474 }
        }))
        .unwrap();
        TestRig {
            lens,
            sensor: SensorGrid {
                pixel_pitch_um: 9.9,
                width_px: 656,
                height_px: 494,
                pivot_px: None,
            },
            sim_truth: truth,
            distance_mm: (250.0, 600.0),
            lens_step_deg: 1.0,
            distance_step_mm: 0.2,
            focus_range_mm: (5.0, 20.0),
        }
    }

    /// The sensor distance that focuses an object `d` in front of the front principal plane
    /// (Newton's lens equation on the nominal principal planes).
    fn focus(&self, d: f64) -> f64 {
        let f = self.lens.focal_length_mm;
        let z = self.lens.rear_principal_mm() + 1.0 / (1.0 / f - 1.0 / d);
        z.clamp(self.focus_range_mm.0, self.focus_range_mm.1)
    }
}

/// `placements` placements of `board`, each seen from `per_placement` stage poses: a base pose
/// with the axes spread over +-8 deg and the focus range, the board 1.5-2.5 m away on the
/// sensor centre's chief ray, turned up to 35 deg off facing the camera; then the stage steps
/// the lens by up to 0.3 deg (the image moves by up to about 250 px), the sensor by up to 5 deg
/// and its distance by up to 3 mm while the board stands still.
fn views(
    truth: &SimTruth,
    config: &TestRig,
    board: &Board,
    shape: (usize, usize),
    noise_px: f64,
    seed: u64,
) -> Vec<(View, BoardPose)> {
    views_with_focus(truth, config, board, shape, noise_px, seed, false)
}

/// [`views`], and with `in_focus` one more view per placement: at its base pose with the sensor
/// distance where the truth's sharp image of the board's centre lies on the sensor (its Newton
/// conjugate's depth on its distorted chief ray, what the renderer blurs by:
/// `focus_truth::sharpest_sensor_distance`), give or take 0.01 mm, as a focal sweep's sharpest
/// frame would place it (the daemon's focal search finds it to 0.004 mm:
/// tests/calibration_session.rs).
fn views_with_focus(
    truth: &SimTruth,
    config: &TestRig,
    board: &Board,
    (placements, per_placement): (usize, usize),
    noise_px: f64,
    seed: u64,
    in_focus: bool,
) -> Vec<(View, BoardPose)> {
    let mut rng = Rng(seed);
    let mut out = vec![];
    for placement in 0..placements {
        let d = rng.range(config.distance_mm.0, config.distance_mm.1);
        let base = Pose {
            lens_tilt: rng.range(-8.0, 8.0).to_radians(),
            lens_swing: rng.range(-8.0, 8.0).to_radians(),
            sensor_tilt: rng.range(-8.0, 8.0).to_radians(),
            sensor_swing: rng.range(-8.0, 8.0).to_radians(),
            sensor_distance_mm: config.focus(d),
        };
        let rig = truth.rig(&config.lens, &base);
        // On the chief ray of the sensor's pivot.
        let pose = placed_board(&rig, &rig.sensor_point(0.0, 0.0), d, &mut rng);
        let center = pose.translation;
        let sharp = in_focus.then(|| {
            let mut axes = base;
            axes.sensor_distance_mm =
                focus_truth::sharpest_sensor_distance(truth, &config.lens, &base, &center)
                    + scheimd::calibration::solve::FOCUS_SD_MM * rng.gauss();
            axes
        });
        for k in 0..per_placement + usize::from(sharp.is_some()) {
            let mut axes = base;
            if k == per_placement {
                axes = sharp.expect("the sharp view comes last");
            } else if k > 0 {
                let l = config.lens_step_deg;
                axes.lens_tilt += rng.range(-l, l).to_radians();
                axes.lens_swing += rng.range(-l, l).to_radians();
                axes.sensor_tilt += rng.range(-5.0, 5.0).to_radians();
                axes.sensor_swing += rng.range(-5.0, 5.0).to_radians();
                axes.sensor_distance_mm += rng.range(-1.0, 1.0) * config.distance_step_mm;
            }
            let corners_px = seen_corners(truth, config, board, &axes, &pose, noise_px, &mut rng);
            out.push((
                View {
                    axes,
                    corners_px,
                    placement,
                    in_focus: k == per_placement,
                },
                pose,
            ));
        }
    }
    out
}

/// A board `d` from the lens on the true chief ray of the sensor point `at` ({C}), facing the
/// camera (its normal toward +z) turned up to 35 deg about a random axis and rolled at random.
fn placed_board(
    rig: &scheim_sim::raytrace::OpticalRig,
    at: &Vector3<f64>,
    d: f64,
    rng: &mut Rng,
) -> BoardPose {
    let ray = rig
        .aberrated_object_ray(at)
        .or_else(|| rig.back_project(&rig.exit_pupil()?.0, at))
        .expect("the sensor point sees the scene");
    let turn = rot_xy(
        rng.range(-35.0, 35.0).to_radians(),
        rng.range(-35.0, 35.0).to_radians(),
    ) * rz(rng.range(-180.0, 180.0).to_radians());
    BoardPose {
        rotation: turn,
        translation: ray.origin + ray.dir * (d / ray.dir.z.abs()),
    }
}

/// Where the truth images each corner of `board` at `pose` for the reported `axes`, with
/// Gaussian noise of `noise_px` per coordinate (`None` off the sensor).
fn seen_corners(
    truth: &SimTruth,
    config: &TestRig,
    board: &Board,
    axes: &Pose,
    pose: &BoardPose,
    noise_px: f64,
    rng: &mut Rng,
) -> Vec<Option<[f64; 2]>> {
    (0..board.corners())
        .map(|id| {
            let p = board.corner(id);
            let x = pose.translation + pose.rotation * Vector3::new(p[0], p[1], p[2]);
            true_pixel(truth, &config.lens, &config.sensor, axes, &x)
                .map(|[u, v]| [u + noise_px * rng.gauss(), v + noise_px * rng.gauss()])
        })
        .collect()
}

/// The truth in the fit's parameters: the sensor's orientation at axis zero is the axes' zero
/// turns, then the mount's.
fn truth_parameters(truth: &SimTruth, config: &TestRig) -> ([f64; RIG_PARAMS], Matrix3<f64>) {
    let z = &truth.axis_zero;
    let r0 = rot_xy(
        z.sensor_tilt_deg.to_radians(),
        z.sensor_swing_deg.to_radians(),
    ) * rot_xy(
        truth.sensor_tilt_error_deg[0].to_radians(),
        truth.sensor_tilt_error_deg[1].to_radians(),
    ) * rz(truth.sensor_roll_error_deg.to_radians());
    // R_0 = Rx(t) Ry(s) Rz(r).
    let s = r0[(0, 2)].asin();
    let t = (-r0[(1, 2)]).atan2(r0[(2, 2)]);
    let r = (-r0[(0, 1)]).atan2(r0[(0, 0)]);
    let mut p = [0.0; RIG_PARAMS];
    p[Param::LensTiltZero.index()] = z.lens_tilt_deg.to_radians();
    p[Param::LensSwingZero.index()] = z.lens_swing_deg.to_radians();
    p[Param::SensorTiltZero.index()] = z.sensor_tilt_deg.to_radians();
    p[Param::SensorTilt.index()] = t;
    p[Param::SensorSwing.index()] = s;
    p[Param::SensorRoll.index()] = r;
    p[Param::SensorDistanceZero.index()] = z.sensor_distance_mm;
    let pivot = truth.pivot_px.unwrap_or([
        config.sensor.width_px as f64 / 2.0,
        config.sensor.height_px as f64 / 2.0,
    ]);
    p[Param::PivotU.index()] = pivot[0];
    p[Param::PivotV.index()] = pivot[1];
    p[Param::EntrancePupil.index()] = truth.true_lens(&config.lens).entrance_pupil_mm;
    if let Some(m) = truth.entrance_pupil_motion {
        p[Param::Eps1.index()] = m.eps1_mm;
        p[Param::Eps2.index()] = m.eps2_mm;
    }
    (p, r0)
}

/// What a calibration must reach on a rig: the sensor's orientation at axis zero (deg), the
/// pivot pixel (px), the axis zeros (deg).
struct Figures {
    orientation_deg: f64,
    pivot_px: f64,
    zeros_deg: f64,
}

/// Calibrates `rig` from synthetic corners with `noise` px per coordinate and checks the fit
/// against the truth: residuals at the noise floor, every parameter within 3 sigma, `figures`.
fn check_calibration(
    rig: &TestRig,
    board: &Board,
    shape: (usize, usize),
    noise: f64,
    figures: &Figures,
) {
    let truth = rig.sim_truth;
    let views: Vec<View> = views(&truth, rig, board, shape, noise, 7)
        .into_iter()
        .map(|v| v.0)
        .collect();
    let seen: usize = views
        .iter()
        .map(|v| v.corners_px.iter().flatten().count())
        .sum();
    assert!(
        seen > views.len() * board.corners() / 2,
        "the views see their boards ({seen} corners)"
    );
    let nominal = Nominal {
        lens: rig.lens,
        sensor: rig.sensor,
    };
    let fit = calibrate(&nominal, board, &views, CameraModel::MovingPupil, None).unwrap();
    let (want, r0_true) = truth_parameters(&truth, rig);
    eprintln!(
        "rms {:.4} px, sigma {:.4} px, {} iterations, warnings {:?}",
        fit.rms_px, fit.sigma_px, fit.iterations, fit.warnings
    );
    for p in Param::ALL {
        let k = p.index();
        eprintln!(
            "{:32} fit {:>12.6} truth {:>12.6} std {:>10.6}",
            p.name(),
            p.external(fit.rig[k]),
            p.external(want[k]),
            fit.std[k].map(|s| p.external(s)).unwrap_or(f64::NAN)
        );
    }
    // At the noise floor: the RMS of a corner's error (both coordinates) is sqrt 2 times the
    // noise per coordinate, less the share the fit's unknowns absorb; the noise the residuals
    // imply (per coordinate, over the degrees of freedom) is the noise.
    let floor = noise * std::f64::consts::SQRT_2;
    assert!(
        fit.rms_px < 1.02 * floor && fit.rms_px > 0.9 * floor,
        "rms {} against the noise floor {floor}",
        fit.rms_px
    );
    assert!(
        (fit.sigma_px / noise - 1.0).abs() < 0.05,
        "sigma {}",
        fit.sigma_px
    );
    // Every parameter of the model within 3 sigma of the truth.
    for p in Param::ALL.into_iter().filter(|p| fit.model.has(*p)) {
        let k = p.index();
        let std = fit.std[k].expect("every parameter is fitted");
        assert!(
            (fit.rig[k] - want[k]).abs() <= 3.0 * std,
            "{}: {} vs truth {} (std {})",
            p.name(),
            p.external(fit.rig[k]),
            p.external(want[k]),
            p.external(std)
        );
    }
    let r0_fit = rot_xy(
        fit.rig[Param::SensorTilt.index()],
        fit.rig[Param::SensorSwing.index()],
    ) * rz(fit.rig[Param::SensorRoll.index()]);
    let turn = rotation_angle_deg(&r0_fit, &r0_true);
    eprintln!("sensor orientation off by {turn:.4} deg");
    assert!(
        turn < figures.orientation_deg,
        "sensor orientation off by {turn} deg"
    );
    for p in [Param::PivotU, Param::PivotV] {
        let e = (fit.rig[p.index()] - want[p.index()]).abs();
        assert!(e < figures.pivot_px, "{} off by {e} px", p.name());
    }
    for p in [
        Param::LensTiltZero,
        Param::LensSwingZero,
        Param::SensorTiltZero,
    ] {
        let e = (fit.rig[p.index()] - want[p.index()]).abs().to_degrees();
        assert!(e < figures.zeros_deg, "{} off by {e} deg", p.name());
    }
}

/// The built-in rig (150 mm lens, a 1.7 deg field): 5 placements of a 9 x 7 board, 4 stage
/// poses each. So narrow a field is nearly an affine camera, in which a sensor tilt of 0.01 deg
/// changes the image scale across the field by a few thousandths of a pixel: the sensor's
/// orientation is known to about 0.015 deg (1 sigma) from 20 views at 0.05 px, the lens axes'
/// zeros to under 0.001 deg (they move the image by hundreds of pixels).
#[test]
fn synthetic_corners_give_back_the_built_in_rigs_hidden_truth() {
    let rig = TestRig::builtin();
    assert!(
        rig.sim_truth.entrance_pupil_motion.is_some(),
        "the built-in rig has a truth to find"
    );
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    check_calibration(
        &rig,
        &board,
        (5, 4),
        0.05,
        &Figures {
            orientation_deg: 0.06,
            pivot_px: 1.0,
            zeros_deg: 0.06,
        },
    );
}

/// Seed 001's own setting: the Cinegon 1.4/8.2 mm on a 656 x 494 sensor of 9.9 um pixels, its
/// moving pupil (eps = -5.304, 6.474 mm), the sensor 3 deg off square as theirs was, the lens
/// 0.5 mm off its data sheet, every axis zero off. From 20 views at 0.05 px the sensor's
/// orientation is known to 0.017-0.025 deg (1 sigma; the issue hoped for 0.01 deg, which these
/// views do not hold: ten placements of two views or four of five give the same), the centre of
/// distortion to 0.2-0.3 px, the lens zeros to 0.01-0.013 deg; seed 001 reports 0.03-0.08 deg
/// for its real rig's tilt. The check is the truth within 3 sigma, and these figures.
#[test]
fn synthetic_corners_give_back_a_wide_field_rigs_truth() {
    let rig = TestRig::cinegon();
    let board = Board {
        inner_corners: [8, 6],
        square_mm: 25.0,
    };
    check_calibration(
        &rig,
        &board,
        (5, 4),
        0.05,
        &Figures {
            orientation_deg: 0.075,
            pivot_px: 0.5,
            zeros_deg: 0.05,
        },
    );
}

/// The daemon's model (its own code for seed 001) with the truth's parameters puts every corner
/// where the simulator's ray model does.
#[test]
fn the_model_with_the_truths_parameters_is_the_simulators_rig() {
    let config = TestRig::builtin();
    let truth = config.sim_truth;
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    let nominal = Nominal {
        lens: config.lens,
        sensor: config.sensor,
    };
    let (want, _) = truth_parameters(&truth, &config);
    let mut worst: f64 = 0.0;
    let mut n = 0;
    for (view, pose) in views(&truth, &config, &board, (5, 4), 0.0, 3) {
        let rot = scheimd::calibration::model::to_m3::<f64>(&pose.rotation);
        let t = [pose.translation.x, pose.translation.y, pose.translation.z];
        for (id, c) in view.corners_px.iter().enumerate() {
            let Some(c) = c else { continue };
            let q = scheimd::calibration::model::project(
                &nominal,
                &want,
                &view.axes,
                CameraModel::MovingPupil,
                &rot,
                &t,
                &board.corner(id),
            )
            .unwrap();
            worst = worst.max((q[0] - c[0]).hypot(q[1] - c[1]));
            n += 1;
        }
    }
    eprintln!("{n} corners, worst {worst:e} px");
    assert!(n > 500);
    assert!(worst < 1e-6, "model and simulator differ by {worst} px");
}

/// The request `scheimd calibrate` takes, for views of the built-in rig's truth: what
/// config/examples/calibration.json holds (`UPDATE_EXAMPLES=1` rewrites it).
fn example_request() -> serde_json::Value {
    let rig = TestRig::builtin();
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    let views: Vec<serde_json::Value> =
        views_with_focus(&rig.sim_truth, &rig, &board, (5, 4), 0.05, 11, true)
        .into_iter()
        .map(|(v, _)| {
            let round = |x: f64| (x * 1e4).round() / 1e4;
            serde_json::json!({
                "pose": {
                    "lens_tilt_deg": round(v.axes.lens_tilt.to_degrees()),
                    "lens_swing_deg": round(v.axes.lens_swing.to_degrees()),
                    "sensor_tilt_deg": round(v.axes.sensor_tilt.to_degrees()),
                    "sensor_swing_deg": round(v.axes.sensor_swing.to_degrees()),
                    "sensor_distance_mm": round(v.axes.sensor_distance_mm),
                },
                "placement": v.placement,
                "in_focus": v.in_focus,
                "corners_px": v.corners_px.iter().map(|c| c.map(|[u, w]| [round(u), round(w)])).collect::<Vec<_>>(),
            })
        })
        .collect();
    serde_json::json!({
        "target": { "inner_corners": [9, 7], "square_mm": 3.0 },
        "lens": rig.lens,
        "sensor": { "pixel_pitch_um": rig.sensor.pixel_pitch_um, "width_px": rig.sensor.width_px, "height_px": rig.sensor.height_px },
        "views": views,
    })
}

fn run_calibrate(request: &str, out: Option<&std::path::Path>) -> (i32, serde_json::Value, String) {
    let dir = std::env::temp_dir().join(format!("scheimd-calibrate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let input = dir.join(format!("request-{}.json", request.len()));
    std::fs::write(&input, request).unwrap();
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_scheimd"));
    cmd.arg("calibrate").arg("--input").arg(&input);
    if let Some(out) = out {
        cmd.arg("--out").arg(out);
    }
    let o = cmd.output().unwrap();
    let stdout = serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null);
    (
        o.status.code().unwrap_or(-1),
        stdout,
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// The README's example: `scheimd calibrate --input config/examples/calibration.json` finds the
/// built-in rig's hidden truth, prints seed 001's comparison (the fixed pupil cannot reach the
/// noise floor on a lens whose pupil moves) and writes the profile.
#[test]
fn calibrate_cli_finds_the_truth_in_the_example_and_writes_the_profile() {
    let request = example_request();
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/examples/calibration.json"
    );
    let text = serde_json::to_string_pretty(&request).unwrap() + "\n";
    if std::env::var_os("UPDATE_EXAMPLES").is_some() {
        std::fs::write(path, &text).unwrap();
    }
    assert_eq!(
        std::fs::read_to_string(path).unwrap(),
        text,
        "config/examples/calibration.json is stale: UPDATE_EXAMPLES=1 cargo test --test calibration"
    );
    let out = std::env::temp_dir().join(format!("scheimd-profile-{}.json", std::process::id()));
    let _ = std::fs::remove_file(&out);
    let (code, result, stderr) = run_calibrate(&text, Some(&out));
    assert_eq!(code, 0, "{stderr}");
    let profile: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(profile["parameters"], result["parameters"]);
    assert_eq!(result["model"], "moving_pupil");
    let rms = result["rms_px"].as_f64().unwrap();
    assert!(rms < 0.075, "rms {rms}");
    let truth = TestRig::builtin().sim_truth;
    let p = &result["parameters"];
    let s = &result["std"];
    let close = |key: &str, value: f64| {
        let path: Vec<&str> = key.split('.').collect();
        let (fit, std) = match path.as_slice() {
            [a] => (&p[a], &s[a]),
            [a, b] => (&p[a][b], &s[a][b]),
            _ => unreachable!(),
        };
        let (fit, std) = (fit.as_f64().unwrap(), std.as_f64().unwrap());
        assert!(
            (fit - value).abs() <= 3.0 * std,
            "{key}: {fit} vs truth {value} (std {std})"
        );
    };
    close("axis_zero.lens_tilt_deg", truth.axis_zero.lens_tilt_deg);
    close("axis_zero.lens_swing_deg", truth.axis_zero.lens_swing_deg);
    close("axis_zero.sensor_tilt_deg", truth.axis_zero.sensor_tilt_deg);
    close(
        "axis_zero.sensor_distance_mm",
        truth.axis_zero.sensor_distance_mm,
    );
    close("entrance_pupil_mm", truth.entrance_pupil_mm.unwrap());
    close("eps1_mm", truth.entrance_pupil_motion.unwrap().eps1_mm);
    let pivot = truth.pivot_px.unwrap();
    for k in 0..2 {
        let (fit, std) = (
            p["pivot_px"][k].as_f64().unwrap(),
            s["pivot_px"][k].as_f64().unwrap(),
        );
        assert!(
            (fit - pivot[k]).abs() <= 3.0 * std,
            "pivot_px[{k}] {fit} vs {}",
            pivot[k]
        );
    }
    // Seed 001's Table 1 on these corners: the fixed pupil leaves the distortion unexplained.
    let cmp = result["comparison"].as_array().unwrap();
    let rms_of = |m: &str| {
        cmp.iter().find(|c| c["model"] == m).unwrap()["rms_px"]
            .as_f64()
            .unwrap()
    };
    assert!(
        rms_of("fixed_pupil") > 2.0 * rms_of("moving_pupil"),
        "{cmp:?}"
    );
    // And the classical model (a thin lens) cannot follow how a thick lens's image moves as
    // it turns about a pivot 4 mm behind its entrance pupil and 25 mm from its exit pupil.
    assert!(
        rms_of("classical") > 2.0 * rms_of("moving_pupil"),
        "{cmp:?}"
    );
    assert!(result["provenance"]["date"]
        .as_str()
        .unwrap()
        .ends_with('Z'));
    let _ = std::fs::remove_file(&out);
}

/// Bad input: a clear error naming what, exit status 2, and no profile written.
#[test]
fn calibrate_cli_refuses_bad_input_naming_it_and_writes_nothing() {
    let good = example_request();
    let out = std::env::temp_dir().join(format!("scheimd-bad-profile-{}.json", std::process::id()));
    let mut cases: Vec<(serde_json::Value, &str)> = vec![];
    let mut few = good.clone();
    few["views"].as_array_mut().unwrap().truncate(2);
    cases.push((few, "\"views\""));
    let mut far = good.clone();
    far["views"][3]["corners_px"][5] = serde_json::json!([2e7, 10.0]);
    cases.push((far, "views[3].corners_px[5]"));
    let mut short = good.clone();
    short["views"][1]["corners_px"]
        .as_array_mut()
        .unwrap()
        .pop();
    cases.push((short, "views[1].corners_px"));
    let mut image = good.clone();
    image["views"][0] =
        serde_json::json!({ "image": "board.png", "pose": good["views"][0]["pose"] });
    cases.push((image, "views[0].image"));
    // All views at one pose of the stage, seeing one placement: nothing separates the rig's
    // unknowns from the board's pose.
    let mut degenerate = good.clone();
    let first = good["views"][0].clone();
    degenerate["views"] = serde_json::json!([first.clone(), first.clone(), first]);
    cases.push((degenerate, "\"views\""));
    for (request, field) in cases {
        let _ = std::fs::remove_file(&out);
        let (code, _, stderr) = run_calibrate(&request.to_string(), Some(&out));
        assert_eq!(code, 2, "{field}: {stderr}");
        assert!(stderr.contains(field), "{field} not named in {stderr}");
        assert!(!out.exists(), "{field}: a profile was written");
    }
}

/// `rig`'s hidden truth seen in 20 synthetic views (5 placements x 4 stage poses, 0.05 px
/// noise, views seeded by `seed`), and what the fit is told of the rig.
fn synthetic(rig: &TestRig, board: &Board, seed: u64) -> (Vec<View>, Nominal) {
    let views = views(&rig.sim_truth, rig, board, (5, 4), 0.05, seed)
        .into_iter()
        .map(|v| v.0)
        .collect();
    let nominal = Nominal {
        lens: rig.lens,
        sensor: rig.sensor,
    };
    (views, nominal)
}

/// On a lens whose pupil does not move (the built-in truth without its eps), the fixed-pupil
/// model reaches the noise floor too, and finds the same rig.
#[test]
fn the_fixed_pupil_reaches_the_noise_floor_on_a_lens_whose_pupil_does_not_move() {
    let mut rig = TestRig::builtin();
    rig.sim_truth.entrance_pupil_motion = None;
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    let (views, nominal) = synthetic(&rig, &board, 5);
    let fit = calibrate(&nominal, &board, &views, CameraModel::FixedPupil, None).unwrap();
    eprintln!(
        "fixed: rms {} in {} iterations, rig {:?}",
        fit.rms_px, fit.iterations, fit.rig
    );
    assert!(
        fit.rms_px < 0.05 * std::f64::consts::SQRT_2 * 1.02,
        "rms {}",
        fit.rms_px
    );
}

/// Seed 001's thesis, on its own lens: a lens whose chief rays carry Brown-Conrady radial
/// distortion instead of a moving pupil is still fitted to the noise floor by the moving pupil
/// (sigma ~ theta^2 eps1 / 6 scales the chief ray's slope as k1 r^2 does, k1 ~ eps1 / 6 a_n),
/// and not by the fixed one. (Not so on the built-in rig with k1 = 3: 0.39 px against the fixed
/// pupil's 5.2. A tilted 150 mm lens sees its boards at field angles of 8 deg and 2 m, where the
/// crossing's shift, about 2 mm, changes the image scale by sigma / z_l, which depends on the
/// board's distance; a radial distortion does not, so there the two are told apart.)
#[test]
fn the_moving_pupil_explains_radial_distortion_and_the_fixed_pupil_does_not() {
    let mut rig = TestRig::cinegon();
    rig.sim_truth.entrance_pupil_motion = None;
    rig.sim_truth.radial_distortion =
        Some(scheim_sim::aberration::RadialDistortion { k1: -0.1, k2: 0.0 });
    let board = Board {
        inner_corners: [8, 6],
        square_mm: 25.0,
    };
    let (views, nominal) = synthetic(&rig, &board, 9);
    let moving = calibrate(&nominal, &board, &views, CameraModel::MovingPupil, None).unwrap();
    let fixed = calibrate(
        &nominal,
        &board,
        &views,
        CameraModel::FixedPupil,
        Some(&moving),
    )
    .unwrap();
    eprintln!(
        "radial k1 = -0.1: moving pupil rms {:.4} px (eps1 {:.1} mm), fixed pupil rms {:.4} px",
        moving.rms_px,
        moving.rig[Param::Eps1.index()],
        fixed.rms_px
    );
    fits_and_misfits(("moving pupil", &moving), ("fixed pupil", &fixed), 1.05);
}

/// `fits` reaches the noise floor of corners with 0.05 px of noise (within `slack`), and
/// `misfits` stays over three times it.
fn fits_and_misfits(fits: (&str, &Fit), misfits: (&str, &Fit), slack: f64) {
    let floor = 0.05 * std::f64::consts::SQRT_2;
    assert!(
        fits.1.rms_px < slack * floor,
        "{} rms {}",
        fits.0,
        fits.1.rms_px
    );
    assert!(
        misfits.1.rms_px > 3.0 * floor,
        "{} rms {}",
        misfits.0,
        misfits.1.rms_px
    );
}

/// Corners alone know a long lens's lens-to-sensor distance only to about 0.1 mm (it trades
/// against the boards' distances through the image scale), which a 150 mm lens at 2 m magnifies
/// into 20 mm of focus. One view per placement taken at the board centre's best focus adds the
/// lens equation itself: the distance comes out some ten times better.
#[test]
fn views_at_best_focus_pin_the_lens_to_sensor_distance() {
    let rig = TestRig::builtin();
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    let nominal = Nominal {
        lens: rig.lens,
        sensor: rig.sensor,
    };
    let (want, _) = truth_parameters(&rig.sim_truth, &rig);
    let gap = |p: &[f64; RIG_PARAMS]| {
        p[Param::SensorDistanceZero.index()] - p[Param::EntrancePupil.index()]
    };
    let fits: Vec<(f64, f64, f64)> = [false, true]
        .iter()
        .map(|&in_focus| {
            let views: Vec<View> =
                views_with_focus(&rig.sim_truth, &rig, &board, (5, 4), 0.05, 7, in_focus)
                    .into_iter()
                    .map(|v| v.0)
                    .collect();
            let fit = calibrate(&nominal, &board, &views, CameraModel::MovingPupil, None).unwrap();
            let k = Param::SensorDistanceZero.index();
            (gap(&fit.rig) - gap(&want), fit.std[k].unwrap(), fit.rms_px)
        })
        .collect();
    eprintln!(
        "lens-to-sensor distance off by {:+.4} mm (sensor zero sd {:.4}) from corners alone, \
         {:+.4} mm (sd {:.4}) with a view at best focus per placement; rms {:.4} / {:.4} px",
        fits[0].0, fits[0].1, fits[1].0, fits[1].1, fits[0].2, fits[1].2
    );
    assert!(fits[1].1 < 0.25 * fits[0].1, "{fits:?}");
    assert!(fits[1].0.abs() < 0.02, "{fits:?}");
    assert!(fits[1].0.abs() <= 3.0 * fits[1].1, "{fits:?}");
    // The corners still fit at their noise floor.
    assert!(
        fits[1].2 < 1.02 * 0.05 * std::f64::consts::SQRT_2,
        "{fits:?}"
    );
}

/// `placements` views of `board` from one stage pose (every axis at zero, the sensor at the
/// middle distance's focus), as a fixed camera is calibrated: each placement's board centred
/// anywhere in the middle 70 % of the field, `config.distance_mm` away, turned up to 35 deg off
/// facing the camera and rolled at random.
fn one_pose_views(
    truth: &SimTruth,
    config: &TestRig,
    board: &Board,
    placements: usize,
    noise_px: f64,
    seed: u64,
) -> Vec<View> {
    let mut rng = Rng(seed);
    let (near, far) = config.distance_mm;
    let axes = Pose {
        lens_tilt: 0.0,
        lens_swing: 0.0,
        sensor_tilt: 0.0,
        sensor_swing: 0.0,
        sensor_distance_mm: config.focus(0.5 * (near + far)),
    };
    let rig = truth.rig(&config.lens, &axes);
    let pitch = config.sensor.pixel_pitch_um * 1e-3;
    let (w, h) = (
        config.sensor.width_px as f64 * pitch,
        config.sensor.height_px as f64 * pitch,
    );
    (0..placements)
        .map(|placement| {
            let d = rng.range(near, far);
            let at = rig.sensor_point(rng.range(-0.35, 0.35) * w, rng.range(-0.35, 0.35) * h);
            let pose = placed_board(&rig, &at, d, &mut rng);
            let corners_px = seen_corners(truth, config, board, &axes, &pose, noise_px, &mut rng);
            View {
                axes,
                corners_px,
                placement,
                in_focus: false,
            }
        })
        .collect()
}

/// Seed 001's Category 1 on its home ground: a fixed camera (one stage pose), a thin lens
/// (m_p = 1), its sensor square to it, Brown-Conrady radial distortion. The classical model
/// fits it to the noise floor and finds its k1. The pupil-centric fixed pupil has no
/// distortion to fit and, from one pose, cannot even be solved: a pinhole's tilted sensor and
/// its pivot pixel are then one thing (a tilted sensor images through a homography, which a
/// shifted principal point and a turned camera also give), and the fit says so. (The moving
/// pupil needs m_p != 1.)
#[test]
fn the_classical_model_fits_a_thin_lens_that_distorts_and_the_fixed_pupil_does_not() {
    let mut rig = TestRig::cinegon();
    rig.lens.pupil_magnification = 1.0;
    rig.lens.exit_pupil_mm = rig.lens.entrance_pupil_mm;
    let truth = &mut rig.sim_truth;
    truth.entrance_pupil_motion = None;
    truth.radial_distortion = Some(scheim_sim::aberration::RadialDistortion { k1: -0.1, k2: 0.0 });
    truth.sensor_tilt_error_deg = [0.0, 0.0];
    truth.axis_zero = Default::default();
    truth.axis_zero.sensor_distance_mm = 0.05;
    let board = Board {
        inner_corners: [8, 6],
        square_mm: 25.0,
    };
    let views = one_pose_views(&rig.sim_truth, &rig, &board, 20, 0.05, 21);
    let nominal = Nominal {
        lens: rig.lens,
        sensor: rig.sensor,
    };
    let classical = calibrate(&nominal, &board, &views, CameraModel::Classical, None).unwrap();
    let refused = calibrate(&nominal, &board, &views, CameraModel::FixedPupil, None)
        .expect_err("a tilted pinhole's pivot is not seen from one pose");
    assert!(refused.message.contains("pivot_px"), "{refused:?}");
    let k1 = classical.rig[Param::K1.index()];
    eprintln!(
        "thin lens, k1 = -0.1, one pose: classical rms {:.4} px (k1 {k1:.5} +- {:.5}); \
         warnings {:?}; fixed pupil: {}",
        classical.rms_px,
        classical.std[Param::K1.index()].unwrap_or(f64::NAN),
        classical.warnings,
        refused.message
    );
    let floor = 0.05 * std::f64::consts::SQRT_2;
    assert!(
        classical.rms_px < 1.02 * floor,
        "classical rms {}",
        classical.rms_px
    );
    // The simulator's k1 scales the slope from the exit pupil, the model's the sensor point
    // over the pupil-to-sensor distance: the same on a thin lens with a square sensor, up to
    // the sensor distance's zero (0.05 mm of 8.4: 1 %).
    let std = classical.std[Param::K1.index()].expect("k1 is fitted");
    assert!(
        (k1 + 0.1).abs() < 3.0 * std + 0.002,
        "k1 {k1} against the truth's -0.1 (std {std})"
    );
}

/// The reverse, on seed 001's own kind of rig (the Cinegon's moving pupil, its sensor 3 deg
/// off square, every axis zero off, views at 4 stage poses of 5 placements): the moving pupil
/// reaches the noise floor, the classical model does not.
#[test]
fn the_classical_model_cannot_fit_a_turning_rig_whose_pupil_moves() {
    let rig = TestRig::cinegon();
    let board = Board {
        inner_corners: [8, 6],
        square_mm: 25.0,
    };
    let (views, nominal) = synthetic(&rig, &board, 9);
    let moving = calibrate(&nominal, &board, &views, CameraModel::MovingPupil, None).unwrap();
    let classical = calibrate(&nominal, &board, &views, CameraModel::Classical, None).unwrap();
    eprintln!(
        "cinegon truth: moving pupil rms {:.4} px, classical rms {:.4} px (k1 {:.4}, k2 {:.4}, \
         p1 {:.2e}, p2 {:.2e})",
        moving.rms_px,
        classical.rms_px,
        classical.rig[Param::K1.index()],
        classical.rig[Param::K2.index()],
        classical.rig[Param::P1.index()],
        classical.rig[Param::P2.index()],
    );
    fits_and_misfits(("moving pupil", &moving), ("classical", &classical), 1.02);
}

/// The corners of scripts/opencv_calibration/ (`UPDATE_EXAMPLES=1` rewrites them): 20 views of
/// seed 001's kind of rig (the Cinegon's moving pupil, m_p != 1, its sensor 3 deg off square in
/// tilt and swing) from one stage pose, the only kind of data OpenCV's `calibrateCamera` takes,
/// and the sensor's true tilt off the lens axis beside them. On them the moving pupil reaches
/// the noise floor and finds that tilt; `scripts/opencv_calibration/compare.sh` fits OpenCV's
/// models (`CALIB_TILTED_MODEL` among them) to the same corners.
#[test]
fn one_pose_views_of_an_oblique_sensor_fit_to_the_noise_floor() {
    let rig = TestRig::cinegon();
    let board = Board {
        inner_corners: [8, 6],
        square_mm: 25.0,
    };
    let noise = 0.05;
    let views = one_pose_views(&rig.sim_truth, &rig, &board, 20, noise, 33);
    let axes = views[0].axes;
    let true_rig = rig.sim_truth.rig(&rig.lens, &axes);
    let tilt_deg = true_rig
        .lens_axis()
        .dot(&true_rig.sensor_normal())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    let round = |x: f64| (x * 1e4).round() / 1e4;
    let request = serde_json::json!({
        "target": { "inner_corners": board.inner_corners, "square_mm": board.square_mm },
        "lens": rig.lens,
        "sensor": { "pixel_pitch_um": rig.sensor.pixel_pitch_um, "width_px": rig.sensor.width_px, "height_px": rig.sensor.height_px },
        "views": views.iter().map(|v| serde_json::json!({
            "pose": {
                "lens_tilt_deg": 0.0, "lens_swing_deg": 0.0, "sensor_tilt_deg": 0.0,
                "sensor_swing_deg": 0.0, "sensor_distance_mm": round(v.axes.sensor_distance_mm),
            },
            "corners_px": v.corners_px.iter().map(|c| c.map(|[u, w]| [round(u), round(w)])).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    });
    let truth = serde_json::json!({
        "sensor_tilt_off_lens_axis_deg": round(tilt_deg),
        "noise_px": noise,
        "pupil_magnification": rig.lens.pupil_magnification,
        "eps_mm": rig.sim_truth.entrance_pupil_motion.map(|m| [m.eps1_mm, m.eps2_mm]),
    });
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/opencv_calibration");
    for (name, value) in [("views.json", &request), ("truth.json", &truth)] {
        let path = format!("{dir}/{name}");
        let text = serde_json::to_string_pretty(value).unwrap() + "\n";
        if std::env::var_os("UPDATE_EXAMPLES").is_some() {
            std::fs::write(&path, &text).unwrap();
        }
        assert!(
            std::fs::read_to_string(&path).unwrap_or_default() == text,
            "{path} is stale: UPDATE_EXAMPLES=1 cargo test --test calibration"
        );
    }
    let req: scheimd::api::calibration::CalibrationRequest =
        serde_json::from_value(request).unwrap();
    let result = scheimd::api::calibration::calibrate(&req, std::path::Path::new(".")).unwrap();
    let table = scheimd::api::calibration::comparison_table(&result.comparison);
    eprint!("{table}");
    // Seed 001's Table 1: a row per parameter, a column per model fitted. The fixed pupil is
    // not among them: from one pose a pinhole's sensor tilt and pivot are one (see the thin
    // lens's test), and the result says why.
    assert_eq!(table.lines().count(), 2 + 17, "{table}");
    assert!(table
        .lines()
        .next()
        .unwrap()
        .contains("| classical | moving_pupil |"));
    assert!(
        result
            .warnings
            .iter()
            .any(|w| w.contains("fixed-pupil model could not be fitted")),
        "{:?}",
        result.warnings
    );
    let p = &result.parameters;
    let (t, s) = (
        p["sensor_tilt_deg"].as_f64().unwrap().to_radians(),
        p["sensor_swing_deg"].as_f64().unwrap().to_radians(),
    );
    let fitted = (t.cos() * s.cos()).acos().to_degrees();
    // The tilt off the axis moves at most degree for degree with either angle.
    let std = result.std["sensor_tilt_deg"]
        .as_f64()
        .unwrap()
        .hypot(result.std["sensor_swing_deg"].as_f64().unwrap());
    eprintln!(
        "sensor tilt off the lens axis: fitted {fitted:.4} +- {std:.4} deg, truth {tilt_deg:.4} \
         deg"
    );
    let floor = noise * std::f64::consts::SQRT_2;
    assert!(result.rms_px < 1.02 * floor, "rms {}", result.rms_px);
    assert!(
        (fitted - tilt_deg).abs() < 3.0 * std,
        "tilt {fitted} vs {tilt_deg} (std {std})"
    );
}
