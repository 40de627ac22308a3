//! The focus measure (`quality::focus`) against the simulator's true blur: frames rendered by
//! the simulator's renderer of the built-in lens (its ideal truth: the renderer and the ray
//! tracer agree exactly there), the true blur of a scene point the traced spot of its rays
//! through the pupil (`OpticalRig::spot`), code that is not the measure's.

use nalgebra::Vector3;
use scheim_sim::camera::photometry::{to_digital, Photometry};
use scheim_sim::camera::render::{FastOptions, FastRenderer, SensorSpec};
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::raytrace::{spot_diameter, OpticalRig};
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::Pose;
use scheimd::quality::focus::{measure, FocusMeasure, TILE_COLUMNS, TILE_ROWS};

/// A quarter-size sensor of the built-in rig's (same field: 4 x the pitch).
fn sensor() -> SensorSpec {
    SensorSpec {
        pixel_pitch_um: 13.8,
        width_px: 320,
        height_px: 256,
        pivot_px: None,
    }
}

/// The frame of `scene` at `axes`, 8 bit with noise, and its measure.
fn frame(rig: &OpticalRig, scene: &Scene, seed: u64) -> FocusMeasure {
    let s = sensor();
    let mut renderer = FastRenderer::default();
    let rendered = renderer.render_with(rig, &s, scene, FastOptions::supersampled(2));
    let dn = to_digital(
        &rendered.radiance,
        &Photometry {
            exposure_us: 10_000.0,
            bit_depth: 8,
            noise: true,
            seed,
            ..Photometry::default()
        },
    );
    let px: Vec<u8> = dn.iter().map(|&v| v as u8).collect();
    measure(&px, s.width_px, s.height_px)
}

/// The true blur diameter (px) of scene point `x` ({C}, mm) on `rig`'s sensor.
fn true_blur_px(rig: &OpticalRig, x: &Vector3<f64>) -> f64 {
    spot_diameter(&rig.spot(x, 6, 24)) / (sensor().pixel_pitch_um * 1e-3)
}

/// The sensor distance at which the simulator's lens focuses `x` on a sensor facing it: its
/// conjugate's depth (the sensor pivot sits at (0, 0, d)).
fn in_focus_mm(truth: &SimTruth, lens: &scheimd::optics::Lens, x: &Vector3<f64>) -> f64 {
    truth
        .rig(lens, &Pose::fronto_parallel(160.0))
        .conjugate(x)
        .expect("an image")
        .z
}

/// A plate 2 m away facing the camera, or turned `turn_deg` about x, a checkerboard of
/// `square_mm` squares.
fn plate(turn_deg: f64, square_mm: f64) -> Scene {
    let t = turn_deg.to_radians();
    Scene {
        background: 0.1,
        planes: vec![TexturedPlane {
            center_mm: [0.0, 0.0, -2000.0],
            normal: [0.0, t.sin(), t.cos()],
            width_mm: 400.0,
            height_mm: 400.0,
            texture: Texture::Checkerboard { square_mm },
            rotation_deg: 10.0,
        }],
    }
}

/// A focal sweep over a plate facing the camera: wherever the true blurs of two frames differ
/// by a fifth, the sharper frame measures more (from 1.7 px to 51 px of blur: the plate's 4 mm
/// squares image 26 px wide, and their pattern is not blurred away), and the sharpest frame by
/// the measure is the truly sharpest one.
#[test]
fn the_measure_falls_as_the_true_blur_grows() {
    let config = Config::builtin().expect("the built-in rig");
    let truth = SimTruth::default();
    let scene = plate(0.0, 4.0);
    let center = Vector3::new(0.0, 0.0, -2000.0);
    let d0 = in_focus_mm(&truth, &config.lens, &center);
    let mut frames = vec![];
    for k in 0..13 {
        let axes = Pose {
            sensor_distance_mm: d0 + 0.5 * (k as f64 - 6.2),
            ..Pose::fronto_parallel(0.0)
        };
        let rig = truth.rig(&config.lens, &axes);
        let blur = true_blur_px(&rig, &center);
        let m = frame(&rig, &scene, k);
        eprintln!(
            "d {:.2} mm: true blur {blur:6.2} px, focus {:.5}",
            axes.sensor_distance_mm, m.focus
        );
        frames.push((blur, m.focus));
    }
    let sharpest_true = frames
        .iter()
        .enumerate()
        .min_by(|a, b| a.1 .0.total_cmp(&b.1 .0))
        .unwrap()
        .0;
    let sharpest_measured = frames
        .iter()
        .enumerate()
        .max_by(|a, b| a.1 .1.total_cmp(&b.1 .1))
        .unwrap()
        .0;
    assert_eq!(sharpest_measured, sharpest_true, "{frames:?}");
    let (lo, hi) = frames
        .iter()
        .fold((f64::MAX, 0.0f64), |(l, h), f| (l.min(f.0), h.max(f.0)));
    assert!(
        lo < 2.0 && hi > 20.0,
        "the sweep spans sharp to blurred: {lo} .. {hi} px"
    );
    for a in &frames {
        for b in &frames {
            if b.0 > 1.2 * a.0 {
                assert!(
                    a.1 > b.1,
                    "blur {} px measures {} <= blur {} px's {}",
                    a.0,
                    a.1,
                    b.0,
                    b.1
                );
            }
        }
    }
}

/// A plate turned 75 deg, swept in focus: each tile's sharpest frame by the measure is within
/// one frame of the frame truly sharpest at the scene point the tile's centre sees.
#[test]
fn each_tile_peaks_where_its_part_of_a_tilted_plate_is_sharpest() {
    let config = Config::builtin().expect("the built-in rig");
    let truth = SimTruth::default();
    let turn = 75f64;
    let scene = plate(turn, 1.5);
    let normal = Vector3::new(0.0, turn.to_radians().sin(), turn.to_radians().cos());
    let center = Vector3::new(0.0, 0.0, -2000.0);
    let s = sensor();
    let pitch = s.pixel_pitch_um * 1e-3;
    let d0 = in_focus_mm(&truth, &config.lens, &center);
    let distances: Vec<f64> = (0..21).map(|k| d0 + 0.1 * (k as f64 - 10.0)).collect();
    let mut measured: Vec<FocusMeasure> = vec![];
    let mut blur: Vec<Vec<f64>> = vec![]; // [frame][tile]
    for (k, d) in distances.iter().enumerate() {
        let axes = Pose {
            sensor_distance_mm: *d,
            ..Pose::fronto_parallel(0.0)
        };
        let rig = truth.rig(&config.lens, &axes);
        measured.push(frame(&rig, &scene, 100 + k as u64));
        let mut per_tile = vec![];
        for r in 0..TILE_ROWS {
            for c in 0..TILE_COLUMNS {
                // The tile centre's pixel, back through the lens onto the plate.
                let u = (c as f64 + 0.5) * s.width_px as f64 / TILE_COLUMNS as f64;
                let v = (r as f64 + 0.5) * s.height_px as f64 / TILE_ROWS as f64;
                let at = rig.sensor_point(
                    (u - s.width_px as f64 / 2.0) * pitch,
                    (v - s.height_px as f64 / 2.0) * pitch,
                );
                let ray = rig
                    .back_project(&rig.exit_pupil().expect("a pupil").0, &at)
                    .expect("a ray back");
                let t = normal.dot(&(center - ray.origin)) / normal.dot(&ray.dir);
                per_tile.push(true_blur_px(&rig, &(ray.origin + ray.dir * t)));
            }
        }
        blur.push(per_tile);
    }
    let mut peaks_differ = false;
    let mut worst = 0usize;
    for t in 0..(TILE_COLUMNS * TILE_ROWS) as usize {
        let by_measure = (0..distances.len())
            .max_by(|&a, &b| measured[a].tile_focus[t].total_cmp(&measured[b].tile_focus[t]))
            .unwrap();
        let by_truth = (0..distances.len())
            .min_by(|&a, &b| blur[a][t].total_cmp(&blur[b][t]))
            .unwrap();
        worst = worst.max(by_measure.abs_diff(by_truth));
        if t >= TILE_COLUMNS as usize && by_truth != blur_argmin(&blur, t - TILE_COLUMNS as usize) {
            peaks_differ = true;
        }
        assert!(
            by_measure.abs_diff(by_truth) <= 1,
            "tile {t}: sharpest by the measure frame {by_measure}, truly frame {by_truth}"
        );
    }
    eprintln!("worst tile off by {worst} frames");
    assert!(
        peaks_differ,
        "the tilted plate puts its rows' foci at different frames"
    );
}

fn blur_argmin(blur: &[Vec<f64>], t: usize) -> usize {
    (0..blur.len())
        .min_by(|&a, &b| blur[a][t].total_cmp(&blur[b][t]))
        .unwrap()
}
