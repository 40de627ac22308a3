//! Calibration through the pixels: the built-in rig's simulated camera renders views of a
//! chessboard (the fast renderer, area-sampled, with the sensor's noise), the detector finds
//! and numbers the corners, and the fit finds the hidden truth from them. The detector's own
//! error is measured against where the simulator's rig puts each corner.

use nalgebra::Vector3;
use scheim_sim::camera::photometry::{to_digital, Photometry};
use scheim_sim::camera::render::{FastOptions, FastRenderer, SensorSpec};
use scheim_sim::camera::scene::{PreparedPlane, Scene, Texture, TexturedPlane};
use scheimd::calibration::detect::{align_to, detect_board};
use scheimd::calibration::{calibrate, Board, CameraModel, Nominal, Param, View};
use scheimd::config::Config;
use scheimd::optics::{Imaging, Pose};

#[path = "common/rng.rs"]
mod rng;
use rng::Rng;

#[test]
fn rendered_views_through_the_detector_give_back_the_hidden_truth() {
    let config = Config::builtin().unwrap();
    let truth = config.sim_truth;
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    let sensor = SensorSpec {
        pixel_pitch_um: config.sensor.pixel_pitch_um,
        width_px: config.sensor.width_px,
        height_px: config.sensor.height_px,
        pivot_px: truth.pivot_px,
    };
    let pivot = truth.pivot_px.unwrap();
    let pitch = config.sensor.pitch_mm();
    let mut rng = Rng(21);
    let mut renderer = FastRenderer::default();
    let mut views = vec![];
    let (mut sq, mut n, mut worst) = (0.0, 0usize, 0.0f64);
    let mut frame = 0;
    let mut placement_turned = std::collections::HashMap::new();
    // The frames as files, for `scheimd calibrate` to read.
    let dir =
        std::env::temp_dir().join(format!("scheimd-calibration-images-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut request_views = vec![];
    for placement in 0..5 {
        let d = rng.range(1800.0, 2500.0);
        let base = Pose {
            lens_tilt: rng.range(-8.0, 8.0).to_radians(),
            lens_swing: rng.range(-8.0, 8.0).to_radians(),
            sensor_tilt: rng.range(-8.0, 8.0).to_radians(),
            sensor_swing: rng.range(-8.0, 8.0).to_radians(),
            sensor_distance_mm: 0.0,
        };
        // The board on the chief ray of the sensor's pivot, turned up to 35 deg off facing
        // the camera and up to 180 deg about its normal.
        let rig = truth.rig(
            &config.lens,
            &Pose {
                sensor_distance_mm: 160.0,
                ..base
            },
        );
        let ray = rig
            .aberrated_object_ray(&rig.sensor_point(0.0, 0.0))
            .expect("the truth's lens distorts");
        let center = ray.origin + ray.dir * (d / ray.dir.z.abs());
        let normal = Vector3::new(rng.range(-0.6, 0.6), rng.range(-0.6, 0.6), 1.0);
        let plane = TexturedPlane {
            center_mm: [center.x, center.y, center.z],
            normal: [normal.x, normal.y, normal.z],
            width_mm: 40.0,
            height_mm: 32.0,
            texture: Texture::Chessboard {
                inner_corners: board.inner_corners,
                square_mm: board.square_mm,
            },
            rotation_deg: rng.range(-180.0, 180.0),
        };
        let frame_of = PreparedPlane::new(&plane);
        let scene = Scene {
            background: 0.1,
            planes: vec![plane],
        };
        for k in 0..4 {
            let mut axes = base;
            if k > 0 {
                axes.lens_tilt += rng.range(-0.15, 0.15).to_radians();
                axes.lens_swing += rng.range(-0.15, 0.15).to_radians();
                axes.sensor_tilt += rng.range(-5.0, 5.0).to_radians();
                axes.sensor_swing += rng.range(-5.0, 5.0).to_radians();
            }
            // Focused on the board's centre, as the config's optics say (the sensor plane
            // through the nominal conjugate of the centre); then stepped up to 0.5 mm off.
            let im = Imaging::new(
                &config.lens,
                &Pose {
                    sensor_distance_mm: 160.0,
                    ..axes
                },
            )
            .unwrap();
            let sharp = im.conjugate(&center).unwrap();
            let normal = scheimd::optics::frames::rotation(axes.sensor_tilt, axes.sensor_swing)
                * Vector3::z();
            axes.sensor_distance_mm = normal.dot(&sharp) / normal.z;
            if k > 0 {
                axes.sensor_distance_mm += rng.range(-0.5, 0.5);
            }
            let rig = truth.rig(&config.lens, &axes);
            let rendered =
                renderer.render_with(&rig, &sensor, &scene, FastOptions::supersampled(4));
            frame += 1;
            let dn = to_digital(
                &rendered.radiance,
                &Photometry {
                    exposure_us: 10_000.0,
                    bit_depth: 8,
                    noise: true,
                    seed: frame,
                    ..Photometry::default()
                },
            );
            let image = image::GrayImage::from_raw(
                sensor.width_px,
                sensor.height_px,
                dn.iter().map(|&v| v as u8).collect(),
            )
            .unwrap();
            let file = format!("view-{frame:02}.png");
            image.save(dir.join(&file)).unwrap();
            request_views.push(serde_json::json!({
                "image": file,
                "placement": placement,
                "pose": {
                    "lens_tilt_deg": axes.lens_tilt.to_degrees(),
                    "lens_swing_deg": axes.lens_swing.to_degrees(),
                    "sensor_tilt_deg": axes.sensor_tilt.to_degrees(),
                    "sensor_swing_deg": axes.sensor_swing.to_degrees(),
                    "sensor_distance_mm": axes.sensor_distance_mm,
                },
            }));
            let corners = detect_board(&image, &board).unwrap_or_else(|e| {
                let keep = std::env::temp_dir().join("calibration-view.png");
                let _ = image.save(&keep);
                panic!(
                    "placement {placement} view {k}: {e} (the frame: {})",
                    keep.display()
                )
            });
            // The views of a placement numbered alike (the first's way).
            let corners = match views.iter().find(|v: &&View| v.placement == placement) {
                Some(first) => align_to(&first.corners_px, corners),
                None => corners,
            };
            // The detector against where the simulator's rig puts each corner: numbered from
            // either end (a half turn of the board is as good a pose), but the same end in
            // every view of a placement.
            let truth_px: Vec<[f64; 2]> = (0..board.corners())
                .map(|id| {
                    let p = board.corner(id);
                    let x = frame_of.center + frame_of.u * p[0] + frame_of.v * p[1];
                    let q = rig.chief_ray_image(&x).unwrap();
                    [pivot[0] + q.x / pitch, pivot[1] + q.y / pitch]
                })
                .collect();
            let errors = |turned: bool| -> Vec<f64> {
                (0..board.corners())
                    .map(|id| {
                        let c = corners[id].expect("a whole board");
                        let t = truth_px[if turned { board.corners() - 1 - id } else { id }];
                        (c[0] - t[0]).hypot(c[1] - t[1])
                    })
                    .collect()
            };
            let (straight, turned) = (errors(false), errors(true));
            let this_turned = turned.iter().sum::<f64>() < straight.iter().sum::<f64>();
            let e = if this_turned { turned } else { straight };
            match placement_turned.get(&placement) {
                Some(&t) => assert_eq!(
                    t, this_turned,
                    "placement {placement}: views numbered differently"
                ),
                None => {
                    placement_turned.insert(placement, this_turned);
                }
            }
            for e in e {
                sq += e * e;
                n += 1;
                worst = worst.max(e);
            }
            views.push(View {
                axes,
                corners_px: corners,
                placement,
                in_focus: false,
            });
        }
    }
    let detector_rms = (sq / n as f64).sqrt();
    eprintln!("detector: {n} corners, RMS {detector_rms:.4} px, worst {worst:.4} px");
    assert!(
        detector_rms < 0.2,
        "the detector's corners sit {detector_rms} px RMS from the truth"
    );

    let nominal = Nominal {
        lens: config.lens,
        sensor: config.sensor,
    };
    let fit = calibrate(&nominal, &board, &views, CameraModel::MovingPupil, None).unwrap();
    eprintln!(
        "fit: rms {:.4} px, sigma {:.4} px, per view {:?}",
        fit.rms_px,
        fit.sigma_px,
        fit.views
            .iter()
            .map(|v| (v.0 * 1e3).round() / 1e3)
            .collect::<Vec<_>>()
    );
    // At or below the detector's own error (its systematic part is absorbed).
    assert!(
        fit.rms_px < 1.2 * detector_rms,
        "rms {} against the detector's {detector_rms}",
        fit.rms_px
    );
    let z = &truth.axis_zero;
    let want = [
        (Param::LensTiltZero, z.lens_tilt_deg.to_radians()),
        (Param::LensSwingZero, z.lens_swing_deg.to_radians()),
        (Param::SensorTiltZero, z.sensor_tilt_deg.to_radians()),
        (Param::SensorDistanceZero, z.sensor_distance_mm),
        (Param::PivotU, pivot[0]),
        (Param::PivotV, pivot[1]),
        (
            Param::EntrancePupil,
            truth.true_lens(&config.lens).entrance_pupil_mm,
        ),
        (Param::Eps1, truth.entrance_pupil_motion.unwrap().eps1_mm),
    ];
    let mut errors = vec![];
    for (p, value) in want {
        let (got, std) = (fit.rig[p.index()], fit.std[p.index()].unwrap());
        eprintln!(
            "{:32} fit {:>12.6} truth {:>12.6} std {:>10.6}",
            p.name(),
            p.external(got),
            p.external(value),
            p.external(std)
        );
        errors.push((p, (got - value).abs(), std));
    }
    // What the detector's own error (0.15 px RMS against the truth, part of it systematic:
    // the fit's residuals are half that) leaves: the axis zeros within 0.02 deg or three of
    // their own standard deviations, whichever is more (those under 0.015 deg: the sensor
    // tilt's is about 0.012 deg, and one noise realisation of the views put it 2.5 of them
    // off), the pupil within 0.05 mm and its motion within 1 %; the pivot pixel, the least
    // determined parameter of so narrow a field, moves by up to 6 px (on exact corners it is
    // within 0.2 px: tests/calibration.rs).
    for (p, e, std) in errors {
        let bound = match p {
            Param::LensTiltZero | Param::LensSwingZero | Param::SensorTiltZero => {
                assert!(
                    std < 0.015f64.to_radians(),
                    "{}: std {} deg",
                    p.name(),
                    p.external(std)
                );
                0.02f64.to_radians().max(3.0 * std)
            }
            Param::SensorDistanceZero => 0.5,
            Param::PivotU | Param::PivotV => 8.0,
            Param::EntrancePupil => 0.05,
            Param::Eps1 => 7.0,
            _ => unreachable!(),
        };
        assert!(
            e <= bound,
            "{}: off by {} (bound {})",
            p.name(),
            p.external(e),
            p.external(bound)
        );
    }

    // The same views through `scheimd calibrate`, as files: the CLI detects, numbers, fits.
    let request = serde_json::json!({
        "target": { "inner_corners": board.inner_corners, "square_mm": board.square_mm },
        "lens": config.lens,
        "sensor": { "pixel_pitch_um": config.sensor.pixel_pitch_um,
                    "width_px": config.sensor.width_px, "height_px": config.sensor.height_px },
        "views": request_views,
    });
    let run = |request: &serde_json::Value| {
        let path = dir.join("request.json");
        std::fs::write(&path, request.to_string()).unwrap();
        std::process::Command::new(env!("CARGO_BIN_EXE_scheimd"))
            .args(["calibrate", "--input"])
            .arg(&path)
            .output()
            .unwrap()
    };
    let out = run(&request);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rms = result["rms_px"].as_f64().unwrap();
    assert!(
        (rms - fit.rms_px).abs() < 1e-6,
        "the CLI's fit {rms} is the library's {}",
        fit.rms_px
    );
    let tilt_zero = result["parameters"]["axis_zero"]["lens_tilt_deg"]
        .as_f64()
        .unwrap();
    assert!(
        (tilt_zero - z.lens_tilt_deg).abs() < 0.02,
        "lens tilt zero {tilt_zero}"
    );

    // An unreadable image and a frame with no board: errors naming the view's image.
    let mut bad = request.clone();
    bad["views"][2]["image"] = serde_json::json!("no-such-view.png");
    let out = run(&bad);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("views[2].image") && stderr.contains("cannot read"),
        "{stderr}"
    );
    image::GrayImage::from_pixel(320, 256, image::Luma([90u8]))
        .save(dir.join("blank.png"))
        .unwrap();
    let mut bad = request.clone();
    bad["views"][5]["image"] = serde_json::json!("blank.png");
    let out = run(&bad);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("views[5].image") && stderr.contains("no chessboard"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
