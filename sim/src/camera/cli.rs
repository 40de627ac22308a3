//! `scheim-sim render` and `scheim-sim bench-render`.

use super::render::{
    render_exact, render_exact_region, to_digital, FastOptions, FastRenderer, Photometry,
    SensorSpec,
};
use super::scene::{Scene, Texture, TexturedPlane};
use crate::raytrace::{OpticalRig, ThickLens};
use serde::Deserialize;
use std::path::Path;
use std::time::Instant;

/// The lens as scheimd's optics CLI spells it (pupil form), parsed here on its own.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensFile {
    pub focal_length_mm: f64,
    pub pupil_magnification: f64,
    pub entrance_pupil_mm: f64,
    pub exit_pupil_mm: f64,
    pub f_number: f64,
}

/// A pose in degrees and mm, as scheimd's optics CLI spells it.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseFile {
    #[serde(default)]
    pub lens_tilt_deg: f64,
    #[serde(default)]
    pub lens_swing_deg: f64,
    #[serde(default)]
    pub sensor_tilt_deg: f64,
    #[serde(default)]
    pub sensor_swing_deg: f64,
    pub sensor_distance_mm: f64,
}

pub fn rig_from(lens: &LensFile, pose: &PoseFile) -> Result<OpticalRig, String> {
    let ok = |name: &str, v: f64, positive: bool| {
        if !v.is_finite() || (positive && v <= 0.0) {
            Err(format!(
                "{name}: must be a finite{} number, got {v}",
                if positive { " positive" } else { "" }
            ))
        } else {
            Ok(())
        }
    };
    ok("lens.focal_length_mm", lens.focal_length_mm, true)?;
    ok("lens.pupil_magnification", lens.pupil_magnification, true)?;
    ok("lens.entrance_pupil_mm", lens.entrance_pupil_mm, false)?;
    ok("lens.exit_pupil_mm", lens.exit_pupil_mm, false)?;
    ok("lens.f_number", lens.f_number, true)?;
    for (n, v) in [
        ("pose.lens_tilt_deg", pose.lens_tilt_deg),
        ("pose.lens_swing_deg", pose.lens_swing_deg),
        ("pose.sensor_tilt_deg", pose.sensor_tilt_deg),
        ("pose.sensor_swing_deg", pose.sensor_swing_deg),
    ] {
        ok(n, v, false)?;
        if v.abs() > 80.0 {
            return Err(format!("{n}: {v} deg is beyond +-80 deg"));
        }
    }
    ok("pose.sensor_distance_mm", pose.sensor_distance_mm, true)?;
    Ok(OpticalRig::new(
        ThickLens::from_pupils(
            lens.focal_length_mm,
            lens.pupil_magnification,
            lens.entrance_pupil_mm,
            lens.exit_pupil_mm,
            lens.f_number,
        ),
        pose.lens_tilt_deg.to_radians(),
        pose.lens_swing_deg.to_radians(),
        pose.sensor_tilt_deg.to_radians(),
        pose.sensor_swing_deg.to_radians(),
        pose.sensor_distance_mm,
    ))
}

fn read_json<T: serde::de::DeserializeOwned>(what: &str, text: &str) -> Result<T, String> {
    serde_json::from_str(text).map_err(|e| format!("{what}: {e}"))
}

/// Reads a JSON argument given inline or as a file path.
pub fn json_arg<T: serde::de::DeserializeOwned>(what: &str, arg: &str) -> Result<T, String> {
    let text = if arg.trim_start().starts_with('{') {
        arg.to_string()
    } else {
        std::fs::read_to_string(arg).map_err(|e| format!("{what}: cannot read {arg}: {e}"))?
    };
    read_json(what, &text)
}

fn save_gray(path: &Path, w: usize, h: usize, pixels: &[u16], bit_depth: u8) -> Result<(), String> {
    let result = if bit_depth > 8 {
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, pixels.to_vec())
            .ok_or("bad buffer")?
            .save(path)
    } else {
        let bytes: Vec<u8> = pixels.iter().map(|&v| v.min(255) as u8).collect();
        image::GrayImage::from_raw(w as u32, h as u32, bytes)
            .ok_or("bad buffer")?
            .save(path)
    };
    result.map_err(|e| format!("cannot write {}: {e}", path.display()))
}

fn save_f32(path: &Path, values: &[f32]) -> Result<(), String> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

pub struct RenderArgs<'a> {
    pub scene: &'a str,
    pub lens: &'a str,
    pub pose: &'a str,
    pub sensor: Option<&'a str>,
    pub photometry: Option<&'a str>,
    pub out: &'a Path,
    pub truth: Option<&'a Path>,
    pub exact_samples: Option<usize>,
    /// The fast renderer's K (K x K chief rays per pixel).
    pub supersample: u32,
}

/// Renders one frame; writes the frame and, with `truth`, the ground truth: `sharp.png`
/// (16-bit, radiance x 65535), `depth_mm.f32` and `blur_px.f32` (little-endian f32, row-major)
/// and `truth.json` describing them.
pub fn render_command(a: &RenderArgs) -> Result<(), String> {
    let scene: Scene = json_arg("scene", a.scene)?;
    let lens: LensFile = json_arg("lens", a.lens)?;
    let pose: PoseFile = json_arg("pose", a.pose)?;
    let sensor: SensorSpec = a
        .sensor
        .map_or(Ok(SensorSpec::default()), |s| json_arg("sensor", s))?;
    if sensor.width_px == 0
        || sensor.height_px == 0
        || sensor.width_px > 8192
        || sensor.height_px > 8192
    {
        return Err("sensor: width_px and height_px must be within 1..=8192".into());
    }
    if !(sensor.pixel_pitch_um.is_finite() && sensor.pixel_pitch_um > 0.0) {
        return Err("sensor.pixel_pitch_um: must be > 0".into());
    }
    let photometry: Photometry = a
        .photometry
        .map_or(Ok(Photometry::default()), |s| json_arg("photometry", s))?;
    if photometry.bit_depth != 8 && photometry.bit_depth != 16 {
        return Err("photometry.bit_depth: must be 8 or 16".into());
    }
    let rig = rig_from(&lens, &pose)?;
    let t0 = Instant::now();
    let k = a.supersample;
    if !(1..=16).contains(&k) {
        return Err("supersample: 1 to 16 (K x K rays a pixel)".into());
    }
    let mut renderer = FastRenderer::default();
    let frame = renderer
        .render_with(&rig, &sensor, &scene, FastOptions { supersample: k })
        .clone();
    let radiance = match a.exact_samples {
        Some(n) => render_exact(&rig, &sensor, &scene, n),
        None => frame.radiance.clone(),
    };
    let elapsed = t0.elapsed();
    let dn = to_digital(&radiance, &photometry);
    save_gray(a.out, frame.width, frame.height, &dn, photometry.bit_depth)?;
    if let Some(dir) = a.truth {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        let sharp: Vec<u16> = frame
            .sharp
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 65535.0).round() as u16)
            .collect();
        save_gray(
            &dir.join("sharp.png"),
            frame.width,
            frame.height,
            &sharp,
            16,
        )?;
        save_f32(&dir.join("depth_mm.f32"), &frame.depth_mm)?;
        save_f32(&dir.join("blur_px.f32"), &frame.blur_px)?;
        let meta = serde_json::json!({
            "width": frame.width, "height": frame.height,
            "sharp": "sharp.png: 16-bit, radiance x 65535",
            "depth_mm": "depth_mm.f32: little-endian f32 row-major, z of the scene point in the camera frame (mm), NaN on background",
            "blur_px": "blur_px.f32: little-endian f32 row-major, blur spot diameter in pixels",
        });
        std::fs::write(dir.join("truth.json"), meta.to_string()).map_err(|e| e.to_string())?;
    }
    eprintln!(
        "rendered {}x{} in {:.1} ms",
        frame.width,
        frame.height,
        elapsed.as_secs_f64() * 1e3
    );
    Ok(())
}

/// Render speed at three sizes for a tilted textured plane, and the fast renderer's error
/// against the exact one on a window, printed as JSON.
pub fn bench_command() -> Result<(), String> {
    let lens = LensFile {
        focal_length_mm: 150.0,
        pupil_magnification: 0.85,
        entrance_pupil_mm: -5.0,
        exit_pupil_mm: 20.0,
        f_number: 4.0,
    };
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
                renderer.render_with(&rig, &sensor, &scene, FastOptions { supersample: k });
                t0.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        supersampled.push(serde_json::json!({ "rays_per_pixel": k * k, "ms": times[1] }));
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "single_thread": true,
            "frames": rows,
            "supersampling_1280x1024": supersampled,
        }))
        .map_err(|e| e.to_string())?
    );
    Ok(())
}
