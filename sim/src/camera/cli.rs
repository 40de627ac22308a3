//! `scheim-sim render` and `scheim-sim bench-render`.

use super::photometry::{to_digital, Photometry};
use super::render::{render_exact, Diffraction, FastOptions, FastRenderer, SensorSpec};
use super::scene::Scene;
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
