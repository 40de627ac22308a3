//! `scheim-sim render` and `scheim-sim bench-render`.

use super::photometry::{to_digital, Photometry};
use super::render::{
    render_exact, render_exact_region, Diffraction, FastOptions, FastRenderer, Occlusion,
    SensorSpec,
};
use super::scene::{Scene, Texture, TexturedPlane};
use crate::aberration::{Aberrations, PupilMotion, RadialDistortion};
use crate::raytrace::{FrontRim, OpticalRig, ThickLens};
use serde::Deserialize;
use std::path::Path;
use std::time::Instant;

/// The lens as scheimd's optics CLI spells it, parsed here on its own: the pupil form
/// (`pupil_magnification`, `exit_pupil_mm`) or the data-sheet form (the pupils' distances to
/// the principal planes and the planes' separation), and, for a lens that is not ideal, its
/// chief-ray aberrations.
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LensFile {
    pub focal_length_mm: f64,
    pub f_number: f64,
    pub entrance_pupil_mm: f64,
    pub pupil_magnification: Option<f64>,
    pub exit_pupil_mm: Option<f64>,
    pub entrance_pupil_to_front_principal_mm: Option<f64>,
    pub exit_pupil_to_rear_principal_mm: Option<f64>,
    pub principal_plane_separation_mm: Option<f64>,
    /// Seed 001's moving entrance pupil (Eq. 5).
    pub entrance_pupil_motion: Option<PupilMotion>,
    /// Brown-Conrady radial distortion of the chief ray's image-side slope.
    pub radial_distortion: Option<RadialDistortion>,
    /// The front rim that vignettes off-axis bundles (the lens's own vignetting).
    pub front_rim: Option<FrontRim>,
}

impl LensFile {
    /// The pupil form's lens.
    pub fn pupil_form(
        focal_length_mm: f64,
        pupil_magnification: f64,
        entrance_pupil_mm: f64,
        exit_pupil_mm: f64,
        f_number: f64,
    ) -> LensFile {
        LensFile {
            focal_length_mm,
            f_number,
            entrance_pupil_mm,
            pupil_magnification: Some(pupil_magnification),
            exit_pupil_mm: Some(exit_pupil_mm),
            ..LensFile::default()
        }
    }

    /// The ideal thick lens it describes. The data-sheet form is read literally: H at
    /// `entrance_pupil + a_n`, H' the separation after it; the exit pupil is then the entrance
    /// pupil's image, wherever the tracer finds it (a_x is checked against it, as data sheets
    /// round to 0.1 mm, within 0.1 mm).
    pub fn thick_lens(&self) -> Result<ThickLens, String> {
        let f = self.focal_length_mm;
        let pupil = (self.pupil_magnification, self.exit_pupil_mm);
        let sheet = (
            self.entrance_pupil_to_front_principal_mm,
            self.exit_pupil_to_rear_principal_mm,
            self.principal_plane_separation_mm,
        );
        match (pupil, sheet) {
            ((Some(m_p), Some(exit)), (None, None, None)) => {
                check("lens.pupil_magnification", m_p, true)?;
                check("lens.exit_pupil_mm", exit, false)?;
                Ok(ThickLens::from_pupils(
                    f,
                    m_p,
                    self.entrance_pupil_mm,
                    exit,
                    self.f_number,
                ))
            }
            ((None, None), (Some(a_n), Some(a_x), Some(hh))) => {
                check("lens.entrance_pupil_to_front_principal_mm", a_n, false)?;
                check("lens.exit_pupil_to_rear_principal_mm", a_x, false)?;
                check("lens.principal_plane_separation_mm", hh, false)?;
                let front = self.entrance_pupil_mm + a_n;
                let lens = ThickLens {
                    focal_length: f,
                    front_principal: front,
                    rear_principal: front + hh,
                    entrance_pupil: self.entrance_pupil_mm,
                    entrance_pupil_radius: 0.5 * f / self.f_number,
                };
                let exit = crate::aberration::ChiefRays::new(&lens, Default::default())
                    .map_err(|e| format!("lens: {e}"))?
                    .exit_pupil_z();
                let traced_a_x = front + hh - exit;
                if (traced_a_x - a_x).abs() > 0.1 {
                    return Err(format!(
                        "lens.exit_pupil_to_rear_principal_mm: {a_x} mm disagrees with the \
                         entrance pupil's image through these principal planes ({traced_a_x:.3} mm)"
                    ));
                }
                Ok(lens)
            }
            _ => Err(
                "lens: give either pupil_magnification and exit_pupil_mm (the pupil form) \
                 or entrance_pupil_to_front_principal_mm, exit_pupil_to_rear_principal_mm and \
                 principal_plane_separation_mm (the data-sheet form)"
                    .into(),
            ),
        }
    }

    pub fn aberrations(&self) -> Aberrations {
        Aberrations {
            entrance_pupil_motion: self.entrance_pupil_motion,
            radial_distortion: self.radial_distortion,
        }
    }
}

/// The sensor as `render --sensor` takes it: the pixel grid, and how its mount truly sits.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorFile {
    pub pixel_pitch_um: f64,
    pub width_px: u32,
    pub height_px: u32,
    /// The pixel on the sensor's pivot (default the centre).
    pub pivot_px: Option<[f64; 2]>,
    /// The sensor off square in its mount: [tilt, swing] degrees, at every axis position.
    pub tilt_error_deg: [f64; 2],
    /// The sensor rolled about its normal (degrees).
    pub roll_error_deg: f64,
}

impl Default for SensorFile {
    fn default() -> Self {
        let s = SensorSpec::default();
        SensorFile {
            pixel_pitch_um: s.pixel_pitch_um,
            width_px: s.width_px,
            height_px: s.height_px,
            pivot_px: None,
            tilt_error_deg: [0.0; 2],
            roll_error_deg: 0.0,
        }
    }
}

impl SensorFile {
    pub fn spec(&self) -> SensorSpec {
        SensorSpec {
            pixel_pitch_um: self.pixel_pitch_um,
            width_px: self.width_px,
            height_px: self.height_px,
            pivot_px: self.pivot_px,
        }
    }
}

fn check(name: &str, v: f64, positive: bool) -> Result<(), String> {
    if !v.is_finite() || (positive && v <= 0.0) {
        Err(format!(
            "{name}: must be a finite{} number, got {v}",
            if positive { " positive" } else { "" }
        ))
    } else {
        Ok(())
    }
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

/// The rig a lens, a pose and (optionally) a sensor mount describe; errors name the field.
pub fn rig_from(lens: &LensFile, pose: &PoseFile) -> Result<OpticalRig, String> {
    rig_with_sensor(lens, pose, &SensorFile::default())
}

/// [`rig_from`] with the sensor's mount errors.
pub fn rig_with_sensor(
    lens: &LensFile,
    pose: &PoseFile,
    sensor: &SensorFile,
) -> Result<OpticalRig, String> {
    check("lens.focal_length_mm", lens.focal_length_mm, true)?;
    check("lens.entrance_pupil_mm", lens.entrance_pupil_mm, false)?;
    check("lens.f_number", lens.f_number, true)?;
    let thick = lens.thick_lens()?;
    for (n, v) in [
        ("pose.lens_tilt_deg", pose.lens_tilt_deg),
        ("pose.lens_swing_deg", pose.lens_swing_deg),
        ("pose.sensor_tilt_deg", pose.sensor_tilt_deg),
        ("pose.sensor_swing_deg", pose.sensor_swing_deg),
        ("sensor.tilt_error_deg[0]", sensor.tilt_error_deg[0]),
        ("sensor.tilt_error_deg[1]", sensor.tilt_error_deg[1]),
        ("sensor.roll_error_deg", sensor.roll_error_deg),
    ] {
        check(n, v, false)?;
        if v.abs() > 80.0 {
            return Err(format!("{n}: {v} deg is beyond +-80 deg"));
        }
    }
    check("pose.sensor_distance_mm", pose.sensor_distance_mm, true)?;
    if let Some(rim) = &lens.front_rim {
        check("lens.front_rim.radius_mm", rim.radius_mm, true)?;
        check("lens.front_rim.distance_mm", rim.distance_mm, true)?;
    }
    if let Some([u, v]) = sensor.pivot_px {
        check("sensor.pivot_px[0]", u, false)?;
        check("sensor.pivot_px[1]", v, false)?;
    }
    OpticalRig::new(
        thick,
        pose.lens_tilt_deg.to_radians(),
        pose.lens_swing_deg.to_radians(),
        pose.sensor_tilt_deg.to_radians(),
        pose.sensor_swing_deg.to_radians(),
        pose.sensor_distance_mm,
    )
    .with_sensor_mount(
        sensor.tilt_error_deg[0].to_radians(),
        sensor.tilt_error_deg[1].to_radians(),
        sensor.roll_error_deg.to_radians(),
    )
    .with_aberrations(lens.aberrations())
    .map(|rig| match lens.front_rim {
        Some(rim) => rig.with_front_rim(rim),
        None => rig,
    })
    .map_err(|e| format!("lens: {e}"))
}

/// Parses `text`; an error names the field by its path (`lens.radial_distortion.k1`).
fn read_json<T: serde::de::DeserializeOwned>(what: &str, text: &str) -> Result<T, String> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        if path == "." {
            format!("{what}: {}", e.inner())
        } else {
            format!("{what}.{path}: {}", e.inner())
        }
    })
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
    pub occlusion: super::render::Occlusion,
    /// Diffraction at this wavelength (nm), if given.
    pub diffraction_nm: Option<f64>,
}

/// Renders one frame; writes the frame and, with `truth`, the ground truth: `sharp.png`
/// (16-bit, radiance x 65535), `depth_mm.f32` and `blur_px.f32` (little-endian f32, row-major)
/// and `truth.json` describing them.
pub fn render_command(a: &RenderArgs) -> Result<(), String> {
    let scene: Scene = json_arg("scene", a.scene)?;
    let lens: LensFile = json_arg("lens", a.lens)?;
    let pose: PoseFile = json_arg("pose", a.pose)?;
    let sensor_file: SensorFile = a
        .sensor
        .map_or(Ok(SensorFile::default()), |s| json_arg("sensor", s))?;
    let sensor = sensor_file.spec();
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
    let rig = rig_with_sensor(&lens, &pose, &sensor_file)?;
    let t0 = Instant::now();
    let k = a.supersample;
    if !(1..=16).contains(&k) {
        return Err("supersample: 1 to 16 (K x K rays a pixel)".into());
    }
    if let Some(nm) = a.diffraction_nm {
        if !(200.0..=2000.0).contains(&nm) {
            return Err("diffraction-nm: a wavelength from 200 to 2000 nm".into());
        }
    }
    let mut renderer = FastRenderer::default();
    let frame = renderer
        .render_with(
            &rig,
            &sensor,
            &scene,
            FastOptions {
                supersample: k,
                occlusion: a.occlusion,
                diffraction: a
                    .diffraction_nm
                    .map(|wavelength_nm| Diffraction { wavelength_nm }),
            },
        )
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
        planes: vec![TexturedPlane {
            rotation_deg: 0.0,
            center_mm: [0.0, 0.0, z],
            normal: [0.0, 0.0, 1.0],
            width_mm: 1000.0,
            height_mm: 1000.0,
            texture: Texture::SlantedEdge { angle_deg: 90.0 },
        }],
    };
    let flat = PoseFile {
        lens_tilt_deg: 0.0,
        ..*pose
    };
    let focus = rig_from(lens, &flat)?
        .conjugate(&nalgebra::Vector3::new(0.0, 0.0, z))
        .ok_or("no conjugate")?
        .z;
    let mut renderer = FastRenderer::default();
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let blur_at = |renderer: &mut FastRenderer, offset: f64| -> Result<(OpticalRig, f64), String> {
        let rig = rig_from(
            lens,
            &PoseFile {
                sensor_distance_mm: focus + offset,
                ..flat
            },
        )?;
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
        planes: vec![TexturedPlane {
            rotation_deg: rotation,
            center_mm: [0.0, 0.0, z],
            normal: [0.0, 0.0, 1.0],
            width_mm: 30.0,
            height_mm: 24.0,
            texture: Texture::Chessboard {
                inner_corners: [cols, rows],
                square_mm: square,
            },
        }],
    };
    let flat = PoseFile {
        lens_tilt_deg: 0.0,
        ..*pose
    };
    let focus = rig_from(lens, &flat)?
        .conjugate(&nalgebra::Vector3::new(0.0, 0.0, z))
        .ok_or("no conjugate")?
        .z;
    let rig = rig_from(
        lens,
        &PoseFile {
            sensor_distance_mm: focus,
            ..flat
        },
    )?;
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
