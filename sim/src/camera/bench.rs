//! `scheim-sim bench-render`: the renderers' speed, each option's cost, and the fast renderer's
//! error against the exact one and against the tracer, as JSON.

use super::cli::{rig_from, LensFile, PoseFile};
use super::render::{
    render_exact_region, Diffraction, FastOptions, FastRenderer, Occlusion, SensorSpec,
};
use super::scene::{Scene, Texture, TexturedPlane};
use crate::aberration::PupilMotion;
use crate::raytrace::OpticalRig;
use std::time::Instant;

/// Render speed at three sizes for a tilted textured plane, and the fast renderer's error
/// against the exact one on a window, printed as JSON.
pub fn bench_command() -> Result<(), String> {
    let lens = LensFile::pupil_form(150.0, 0.85, -5.0, 20.0, 4.0);
    let mut pose = PoseFile {
        lens_tilt_deg: 3.0,
        lens_swing_deg: 0.0,
        sensor_tilt_deg: 0.0,
        sensor_swing_deg: 0.0,
        sensor_distance_mm: 160.0,
    };
    // Put the plane's centre in focus with the tracer's own conjugate (an untilted sensor
    // through it), so the frame shows both sharp and blurred parts of the tilted plane.
    let probe = rig_from(&lens, &pose)?;
    let c = probe
        .conjugate(&nalgebra::Vector3::new(0.0, 0.0, -2000.0))
        .ok_or("no conjugate")?;
    pose.sensor_distance_mm = c.z;
    let rig = rig_from(&lens, &pose)?;
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane {
            rotation_deg: 0.0,
            center_mm: [0.0, 0.0, -2000.0],
            normal: [0.0, -0.5, 1.0],
            width_mm: 400.0,
            height_mm: 400.0,
            texture: Texture::Random {
                feature_mm: 0.4,
                seed: 5,
            },
        }],
    };
    let mut rows = Vec::new();
    for (w, h) in [(640u32, 512u32), (1280, 1024), (2048, 1536)] {
        let sensor = SensorSpec {
            pixel_pitch_um: 3.45 * 1280.0 / w as f64,
            width_px: w,
            height_px: h,
            pivot_px: None,
        };
        // Median of several frames: this machine's other tenants make single timings noisy.
        let reps = 9;
        let mut times = Vec::with_capacity(reps);
        // Steady state, as a camera streams: the renderer keeps its buffers between frames
        // (the first frame, which faults them in, is the slowest and stays in the sample).
        let mut renderer = FastRenderer::default();
        for _ in 0..reps {
            let t0 = Instant::now();
            renderer.render(&rig, &sensor, &scene);
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let first_ms = times[0];
        times.sort_by(f64::total_cmp);
        let fast_ms = times[reps / 2];
        let fast_min_ms = times[0];
        let frame = renderer.frame();
        // The exact render on a 96 x 96 window near the top edge, where the tilted plane is
        // out of focus, 64 pupil samples a pixel.
        let win = 96usize;
        let (x0, y0) = ((w as usize - win) / 2, h as usize / 16);
        let t1 = Instant::now();
        let exact = render_exact_region(&rig, &sensor, &scene, 64, (x0, y0, win, win));
        let exact_per_px = t1.elapsed().as_secs_f64() / (win * win) as f64;
        let mut abs = 0.0;
        let mut max: f64 = 0.0;
        for y in 0..win {
            for x in 0..win {
                let d = (frame.radiance[(y0 + y) * w as usize + x0 + x] - exact[y * win + x]).abs()
                    as f64;
                abs += d;
                max = max.max(d);
            }
        }
        let blur = frame.blur_px[(y0 + win / 2) * w as usize + w as usize / 2];
        rows.push(serde_json::json!({
            "width": w, "height": h,
            "fast_ms": fast_ms,
            "fast_min_ms": fast_min_ms,
            "fast_first_frame_ms": first_ms,
            "exact_ms_estimated": exact_per_px * (w * h) as f64 * 1e3,
            "exact_over_fast": exact_per_px * (w * h) as f64 * 1e3 / fast_ms,
            "fast_vs_exact_mean_abs_8bit_dn": 255.0 * abs / (win * win) as f64,
            "fast_vs_exact_max_abs_8bit_dn": 255.0 * max,
            "blur_px_in_window": blur,
        }));
    }
    // The optional area sampling's cost at 1280 x 1024 (median of three frames each).
    let sensor = SensorSpec::default();
    let mut supersampled = Vec::new();
    let mut renderer = FastRenderer::default();
    for k in [1u32, 2, 4, 6] {
        let mut times: Vec<f64> = (0..3)
            .map(|_| {
                let t0 = Instant::now();
                renderer.render_with(
                    &rig,
                    &sensor,
                    &scene,
                    FastOptions {
                        supersample: k,
                        ..FastOptions::default()
                    },
                );
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        supersampled.push(serde_json::json!({ "rays_per_pixel": k * k, "ms": times[1] }));
    }
    // A lens that distorts (seed 001's moving pupil) takes the per-pixel path: its cost at
    // 1280 x 1024 against the ideal lens's, same scene, median of five frames each.
    let moving = LensFile {
        entrance_pupil_motion: Some(PupilMotion {
            eps1_mm: -700.0,
            eps2_mm: 0.0,
        }),
        ..lens
    };
    let distorting = rig_from(&moving, &pose)?;
    let median_ms = |rig: &OpticalRig, renderer: &mut FastRenderer| {
        let mut times: Vec<f64> = (0..5)
            .map(|_| {
                let t0 = Instant::now();
                renderer.render(rig, &sensor, &scene);
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        times[2]
    };
    let ideal_ms = median_ms(&rig, &mut renderer);
    let moving_ms = median_ms(&distorting, &mut renderer);
    // Each optional effect's cost at 1280 x 1024, and the occlusion model's error against the
    // exact renderer: a near plate 200 mm in front of the focused one, covering half the view.
    let occluded = Scene {
        background: 0.1,
        planes: vec![
            scene.planes[0].clone(),
            TexturedPlane {
                rotation_deg: 0.0,
                center_mm: [-100.0, 0.0, -1800.0],
                normal: [0.0, 0.0, 1.0],
                width_mm: 200.0,
                height_mm: 400.0,
                texture: Texture::Random {
                    feature_mm: 1.0,
                    seed: 9,
                },
            },
        ],
    };
    let timed = |scene: &Scene, options: FastOptions, renderer: &mut FastRenderer| {
        let mut times: Vec<f64> = (0..5)
            .map(|_| {
                let t0 = Instant::now();
                renderer.render_with(&rig, &sensor, scene, options);
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        times[2]
    };
    let gather = FastOptions {
        occlusion: Occlusion::Gather,
        ..FastOptions::default()
    };
    let diffraction = FastOptions {
        diffraction: Some(Diffraction::default()),
        ..FastOptions::default()
    };
    let one_plane_gather_ms = timed(&scene, gather, &mut renderer);
    let one_plane_layered_ms = timed(&scene, FastOptions::default(), &mut renderer);
    let two_planes_gather_ms = timed(&occluded, gather, &mut renderer);
    let two_planes_layered_ms = timed(&occluded, FastOptions::default(), &mut renderer);
    let diffraction_ms = timed(&scene, diffraction, &mut renderer);
    // The edge of the near plate's image: where the depth map changes along the middle row.
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let mut edge_error = serde_json::Map::new();
    for (name, options) in [("layered", FastOptions::default()), ("gather", gather)] {
        let frame = renderer.render_with(&rig, &sensor, &occluded, options);
        let row = &frame.depth_mm[(h / 2) * w..(h / 2 + 1) * w];
        let edge = (1..w)
            .find(|&i| (row[i] - row[i - 1]).abs() > 100.0)
            .ok_or("the near plate's edge is not in view")?;
        let x0 = edge.saturating_sub(48).min(w - 96);
        let window = (x0, h / 2 - 4, 96, 8);
        let exact = render_exact_region(&rig, &sensor, &occluded, 256, window);
        let worst = exact
            .iter()
            .enumerate()
            .map(|(q, e)| {
                let (x, y) = (x0 + q % 96, h / 2 - 4 + q / 96);
                (frame.radiance[y * w + x] - e).abs() as f64
            })
            .fold(0.0, f64::max);
        edge_error.insert(format!("{name}_max_abs_8bit_dn"), (255.0 * worst).into());
    }
    let blur_ratio = blur_against_exact(&lens, &pose)?;
    let corners = corners_against_tracer(&lens, &pose)?;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "single_thread": true,
            "blur_width_fast_over_exact": blur_ratio,
            "sharp_corner_rms_px": corners,
            "effects_1280x1024_ms": {
                "one_plane": { "gather": one_plane_gather_ms, "layered": one_plane_layered_ms },
                "two_planes_occluding": { "gather": two_planes_gather_ms, "layered": two_planes_layered_ms },
                "diffraction_850nm": diffraction_ms,
                "diffraction_over_default": diffraction_ms / one_plane_layered_ms,
                "rolling_shutter": "one render per band whose pose differs (16 bands in the daemon's camera): 1x at rest, up to 16x while the stage moves",
            },
            "occlusion_edge_vs_exact": edge_error,
            "frames": rows,
            "supersampling_1280x1024": supersampled,
            "moving_pupil_1280x1024": {
                "ideal_lens_ms": ideal_ms,
                "moving_pupil_ms": moving_ms,
                "ratio": moving_ms / ideal_ms,
            },
        }))
        .map_err(|e| e.to_string())?
    );
    Ok(())
}

/// The fast renderer's blur against the exact renderer's, for blur diameters of 2 to 20 px: a
/// vertical edge on a plate at 2 m, the sensor moved off focus until the plate's blur (the
/// renderer's map) is the target; along each row of a window across the edge, the line
/// spread's standard deviation (the derivative of the edge's profile), fast over exact (the
/// box keeps the disc's second moment, so 1 is right), averaged over the rows.
fn blur_against_exact(lens: &LensFile, pose: &PoseFile) -> Result<serde_json::Value, String> {
    let sensor = SensorSpec {
        pixel_pitch_um: 3.45,
        width_px: 160,
        height_px: 64,
        pivot_px: None,
    };
    let z = -2000.0;
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane::facing(
            [0.0, 0.0, z],
            [1000.0, 1000.0],
            0.0,
            Texture::SlantedEdge { angle_deg: 90.0 },
        )],
    };
    let mut renderer = FastRenderer::default();
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let blur_at = |renderer: &mut FastRenderer, offset: f64| -> Result<(OpticalRig, f64), String> {
        let rig = focused_flat(lens, pose, z, offset)?;
        let d = renderer.render(&rig, &sensor, &scene).blur_px[(h / 2) * w + w / 2] as f64;
        Ok((rig, d))
    };
    // The blur grows linearly with the sensor's distance from focus.
    let per_mm = blur_at(&mut renderer, 0.1)?.1 / 0.1;
    let spread = |row: &[f32]| {
        let lsf: Vec<f64> = row.windows(2).map(|p| (p[1] - p[0]).abs() as f64).collect();
        let total: f64 = lsf.iter().sum();
        let mean = lsf
            .iter()
            .enumerate()
            .map(|(i, v)| i as f64 * v)
            .sum::<f64>()
            / total;
        (lsf.iter()
            .enumerate()
            .map(|(i, v)| (i as f64 - mean).powi(2) * v)
            .sum::<f64>()
            / total)
            .sqrt()
    };
    let mut out = Vec::new();
    for target in [2.0, 5.0, 10.0, 20.0] {
        let (rig, d) = blur_at(&mut renderer, target / per_mm)?;
        let half = (d as usize + 8).min(w / 2 - 1);
        let window = (w / 2 - half, h / 2 - 4, 2 * half, 8);
        let fast = renderer.render(&rig, &sensor, &scene);
        let exact = render_exact_region(&rig, &sensor, &scene, 400, window);
        let mut ratio = 0.0;
        for y in 0..8 {
            let f_row = &fast.radiance[(h / 2 - 4 + y) * w + w / 2 - half..][..2 * half];
            let e_row = &exact[y * 2 * half..(y + 1) * 2 * half];
            ratio += spread(f_row) / spread(e_row) / 8.0;
        }
        out.push(serde_json::json!({ "blur_px": d, "ratio": ratio }));
    }
    Ok(serde_json::Value::Array(out))
}

/// Corners of a sharp chessboard (9 x 6 inner corners of 2 mm, 2 m away, turned 7 deg in its
/// plane, in focus) found in the fast render against where the tracer's chief rays image
/// them: RMS over the corners, per supersampling K (1, the default, snaps edges to the pixel
/// grid).
fn corners_against_tracer(lens: &LensFile, pose: &PoseFile) -> Result<serde_json::Value, String> {
    let sensor = SensorSpec {
        pixel_pitch_um: 3.45,
        width_px: 640,
        height_px: 512,
        pivot_px: None,
    };
    let z = -2000.0;
    let (cols, rows, square) = (9u32, 6u32, 2.0);
    let rotation = 7f64;
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane::facing(
            [0.0, 0.0, z],
            [30.0, 24.0],
            rotation,
            Texture::Chessboard {
                inner_corners: [cols, rows],
                square_mm: square,
            },
        )],
    };
    let rig = focused_flat(lens, pose, z, 0.0)?;
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    // The board's axes: u along x turned by the rotation about the normal (+z), v = n x u.
    let (sin, cos) = rotation.to_radians().sin_cos();
    let (u, v) = ((cos, sin), (-sin, cos));
    let mut out = serde_json::Map::new();
    let mut renderer = FastRenderer::default();
    for k in [1u32, 2, 4, 6] {
        let frame = renderer.render_with(&rig, &sensor, &scene, FastOptions::supersampled(k));
        let (mut sq, mut n) = (0.0, 0);
        for r in 0..rows {
            for c in 0..cols {
                let a = (c as f64 - (cols - 1) as f64 / 2.0) * square;
                let b = (r as f64 - (rows - 1) as f64 / 2.0) * square;
                let x = nalgebra::Vector3::new(a * u.0 + b * v.0, a * u.1 + b * v.1, z);
                let p = rig.chief_ray_image(&x).ok_or("a corner does not image")?;
                let truth = (p.x / pitch + w as f64 / 2.0, p.y / pitch + h as f64 / 2.0);
                let found = super::measure::refine_corner(
                    &frame.radiance,
                    w,
                    (truth.0 + 0.6, truth.1 - 0.4),
                    4,
                );
                sq += (found.0 - truth.0).powi(2) + (found.1 - truth.1).powi(2);
                n += 1;
            }
        }
        out.insert(format!("supersample_{k}"), (sq / n as f64).sqrt().into());
    }
    Ok(serde_json::Value::Object(out))
}

/// `pose` with the lens untilted and the sensor `offset` mm past where the tracer's conjugate of
/// the axis point at `z` puts focus.
fn focused_flat(
    lens: &LensFile,
    pose: &PoseFile,
    z: f64,
    offset: f64,
) -> Result<OpticalRig, String> {
    let flat = PoseFile {
        lens_tilt_deg: 0.0,
        ..*pose
    };
    let focus = rig_from(lens, &flat)?
        .conjugate(&nalgebra::Vector3::new(0.0, 0.0, z))
        .ok_or("no conjugate")?
        .z;
    rig_from(
        lens,
        &PoseFile {
            sensor_distance_mm: focus + offset,
            ..flat
        },
    )
}
