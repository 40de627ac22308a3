//! Criterion benches of calibration (issue 13's figures): the solve of
//! config/examples/calibration.json (25 views of the built-in rig, both pupil models, as
//! `scheimd calibrate` runs them), and the chessboard detector on one rendered 1280 x 1024 view
//! of the built-in rig (8 bit, noisy, focused on the board's centre).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use scheim_sim::camera::photometry::{to_digital, Photometry};
use scheim_sim::camera::render::{FastOptions, FastRenderer, SensorSpec};
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheimd::api::calibration::{calibrate, CalibrationRequest};
use scheimd::calibration::detect::detect_board;
use scheimd::calibration::{Board, CameraModel, Nominal, View};
use scheimd::config::Config;
use scheimd::optics::{Imaging, Pose};
use std::path::Path;

fn solve(c: &mut Criterion) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/examples/calibration.json"
    );
    let text = std::fs::read_to_string(path).expect("the example");
    let request: CalibrationRequest = serde_json::from_str(&text).expect("parses");
    let mut g = c.benchmark_group("calibration");
    g.sample_size(10);
    g.bench_function("example_25_views_both_models", |b| {
        b.iter(|| black_box(calibrate(black_box(&request), Path::new(".")).expect("fits")))
    });
    // Each model alone on the same views (what the sum above is made of).
    let (nominal, board, views) = solver_input(&request);
    for (name, model) in [
        ("example_25_views_moving_pupil", CameraModel::MovingPupil),
        ("example_25_views_fixed_pupil", CameraModel::FixedPupil),
        ("example_25_views_classical", CameraModel::Classical),
    ] {
        g.bench_function(name, |b| {
            b.iter(|| {
                black_box(
                    scheimd::calibration::calibrate(&nominal, &board, &views, model, None)
                        .expect("fits"),
                )
            })
        });
    }
    // The corners scripts/opencv_calibration/compare.sh gives OpenCV too: 20 views from one
    // stage pose (OpenCV's calibrateCamera takes 0.05-0.1 s on them).
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scripts/opencv_calibration/views.json"
    );
    let text = std::fs::read_to_string(path).expect("the one-pose views");
    let one_pose: CalibrationRequest = serde_json::from_str(&text).expect("parses");
    let (nominal, board, views) = solver_input(&one_pose);
    g.bench_function("one_pose_20_views_moving_pupil", |b| {
        b.iter(|| {
            black_box(
                scheimd::calibration::calibrate(
                    &nominal,
                    &board,
                    &views,
                    CameraModel::MovingPupil,
                    None,
                )
                .expect("fits"),
            )
        })
    });
    g.finish();
}

/// A request's corners as the solver takes them (each view its own placement unless numbered).
fn solver_input(request: &CalibrationRequest) -> (Nominal, Board, Vec<View>) {
    let board = Board {
        inner_corners: request.target.inner_corners,
        square_mm: request.target.square_mm,
    };
    let nominal = Nominal {
        lens: request.lens,
        sensor: request.sensor,
    };
    let views = request
        .views
        .iter()
        .enumerate()
        .map(|(k, v)| View {
            axes: v.pose,
            corners_px: v.corners_px.clone().expect("the request gives corners"),
            placement: v.placement.map_or(k, |p| p as usize),
            in_focus: v.in_focus,
        })
        .collect();
    (nominal, board, views)
}

/// One view of a 9 x 7 board 2 m away on the sensor pivot's chief ray, turned 20 deg, the lens
/// and sensor tilted a few degrees, the sensor where the config's optics focus the board's
/// centre.
fn rendered_view(board: &Board) -> image::GrayImage {
    let config = Config::builtin().expect("the built-in rig");
    let truth = config.sim_truth;
    let mut axes = Pose {
        lens_tilt: 3f64.to_radians(),
        lens_swing: (-2f64).to_radians(),
        sensor_tilt: 2f64.to_radians(),
        sensor_swing: 1f64.to_radians(),
        sensor_distance_mm: 160.0,
    };
    let rig = truth.rig(&config.lens, &axes);
    let ray = rig
        .aberrated_object_ray(&rig.sensor_point(0.0, 0.0))
        .expect("the truth's lens distorts");
    let center = ray.origin + ray.dir * (2000.0 / ray.dir.z.abs());
    let im = Imaging::new(&config.lens, &axes).expect("a pose the model takes");
    let sharp = im.conjugate(&center).expect("an image");
    let normal =
        scheimd::optics::frames::rotation(axes.sensor_tilt, axes.sensor_swing) * Vector3::z();
    axes.sensor_distance_mm = normal.dot(&sharp) / normal.z;
    let rig = truth.rig(&config.lens, &axes);
    let turn = 20f64.to_radians();
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane {
            center_mm: [center.x, center.y, center.z],
            normal: [0.0, turn.sin(), turn.cos()],
            width_mm: 40.0,
            height_mm: 32.0,
            texture: Texture::Chessboard {
                inner_corners: board.inner_corners,
                square_mm: board.square_mm,
            },
            rotation_deg: 15.0,
        }],
    };
    let sensor = SensorSpec {
        pixel_pitch_um: config.sensor.pixel_pitch_um,
        width_px: config.sensor.width_px,
        height_px: config.sensor.height_px,
        pivot_px: truth.pivot_px,
    };
    let mut renderer = FastRenderer::default();
    let rendered = renderer.render_with(&rig, &sensor, &scene, FastOptions::supersampled(4));
    let dn = to_digital(
        &rendered.radiance,
        &Photometry {
            exposure_us: 10_000.0,
            bit_depth: 8,
            noise: true,
            seed: 1,
            ..Photometry::default()
        },
    );
    image::GrayImage::from_raw(
        sensor.width_px,
        sensor.height_px,
        dn.iter().map(|&v| v as u8).collect(),
    )
    .expect("a whole frame")
}

fn detection(c: &mut Criterion) {
    let board = Board {
        inner_corners: [9, 7],
        square_mm: 3.0,
    };
    let image = rendered_view(&board);
    detect_board(&image, &board).expect("the board is found");
    let mut g = c.benchmark_group("calibration");
    g.sample_size(10);
    g.bench_function("detect_board_1280x1024", |b| {
        b.iter(|| black_box(detect_board(black_box(&image), &board).expect("found")))
    });
    g.finish();
}

criterion_group!(benches, solve, detection);
criterion_main!(benches);
