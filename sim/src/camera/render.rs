//! Rendering what the simulated sensor sees, from the exact ray tracer: every pixel is traced
//! back through the ideal thick lens into the scene; nothing here uses scheimd's closed forms.
//!
//! * [`render_exact`]: each pixel averages the scene radiance over rays from a sampling of the
//!   whole exit pupil through the pixel centre: geometric optics with occlusion and defocus, the
//!   reference.
//! * [`render_fast`]: one chief ray per pixel gives the sharp radiance, the depth and the blur
//!   diameter (the exit-pupil cone through the point's conjugate, cut by the sensor); the blur is
//!   then applied as a box of the same area as that disc, through a summed-area table. Its error
//!   against the exact render is measured by `scheim-sim bench-render` and the tests.

use super::scene::{PreparedPlane, Scene, TextureCache};
use crate::raytrace::OpticalRig;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    pub pixel_pitch_um: f64,
    pub width_px: u32,
    pub height_px: u32,
}

impl Default for SensorSpec {
    fn default() -> Self {
        SensorSpec {
            pixel_pitch_um: 3.45,
            width_px: 1280,
            height_px: 1024,
        }
    }
}

/// Exposure and the sensor's electronics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Photometry {
    pub exposure_us: f64,
    /// Analog gain (1 = unity: full well maps to full scale).
    pub gain: f64,
    /// Electrons per second at radiance 1.
    pub electrons_per_second: f64,
    pub full_well_e: f64,
    pub read_noise_e: f64,
    pub bit_depth: u8,
    pub seed: u64,
}

impl Default for Photometry {
    fn default() -> Self {
        Photometry {
            exposure_us: 10_000.0,
            gain: 1.0,
            electrons_per_second: 800_000.0,
            full_well_e: 10_000.0,
            read_noise_e: 2.0,
            bit_depth: 8,
            seed: 1,
        }
    }
}

/// A rendered radiance image (before photometry) and its ground truth.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub width: usize,
    pub height: usize,
    /// Radiance seen by each pixel (blurred), 0..1.
    pub radiance: Vec<f32>,
    /// All-in-focus radiance (the chief ray's scene point).
    pub sharp: Vec<f32>,
    /// Depth of the chief ray's scene point: its z in {C} (mm, negative); NaN on background.
    pub depth_mm: Vec<f32>,
    /// Blur spot diameter (pixels).
    pub blur_px: Vec<f32>,
}

/// What the renderer precomputes for a rig.
struct Setup {
    planes: Vec<PreparedPlane>,
    background: f64,
    exit_z: f64,
    exit_radius: f64,
    exit_center: Vector3<f64>,
}

fn setup(rig: &OpticalRig, scene: &Scene) -> Setup {
    let (exit_center, exit_radius) = rig
        .exit_pupil()
        .unwrap_or((rig.lens_axis() * rig.lens.rear_principal, 0.0));
    Setup {
        planes: scene.planes.iter().map(PreparedPlane::new).collect(),
        background: scene.background,
        exit_z: exit_center.dot(&rig.lens_axis()),
        exit_radius,
        exit_center,
    }
}

/// Nearest plane hit by a ray: radiance and the point.
#[inline]
fn cast(s: &Setup, origin: &Vector3<f64>, dir: &Vector3<f64>) -> (f64, Option<Vector3<f64>>) {
    let mut best: Option<(f64, f64, f64, usize)> = None;
    for (i, p) in s.planes.iter().enumerate() {
        if let Some((t, a, b)) = p.hit(origin, dir) {
            if best.is_none_or(|(bt, ..)| t < bt) {
                best = Some((t, a, b, i));
            }
        }
    }
    match best {
        Some((t, a, b, i)) => (s.planes[i].texture.radiance(a, b), Some(origin + dir * t)),
        None => (s.background, None),
    }
}

fn pixel_center(rig: &OpticalRig, sensor: &SensorSpec, i: usize, j: usize) -> Vector3<f64> {
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let x = (i as f64 + 0.5 - sensor.width_px as f64 / 2.0) * pitch;
    let y = (j as f64 + 0.5 - sensor.height_px as f64 / 2.0) * pitch;
    rig.sensor_point(x, y)
}

/// One chief ray per pixel: sharp radiance, depth, and blur diameter, then the box blur.
///
/// The hot loop works in the lens frame: the pixel centre there is affine in (i, j), the
/// image-space chief ray runs from it to the exit pupil's centre, the ideal-lens rule taken
/// backwards gives the object-space ray, and the planes were moved into the lens frame once.
/// [`render_fast_reference`] is the same computation through the rig's general methods, which
/// the tests compare it to.
pub fn render_fast(rig: &OpticalRig, sensor: &SensorSpec, scene: &Scene) -> Rendered {
    let s = setup(rig, scene);
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let rl = *rig.lens_rotation();
    let rlt = rl.transpose();
    let to_lens = |v: &Vector3<f64>| rlt * v;
    let s00 = to_lens(&pixel_center(rig, sensor, 0, 0));
    let du = rlt * (rig.sensor_rotation() * Vector3::x()) * pitch;
    let dv = rlt * (rig.sensor_rotation() * Vector3::y()) * pitch;
    let ez = s.exit_z;
    let f = rig.lens.focal_length;
    let zh = rig.lens.front_principal;
    let zh2 = rig.lens.rear_principal;
    let z_row: Vector3<f64> = rl.row(2).transpose();
    let planes: Vec<PreparedPlane> = s
        .planes
        .iter()
        .map(|p| PreparedPlane {
            center: to_lens(&p.center),
            normal: to_lens(&p.normal),
            u: to_lens(&p.u),
            v: to_lens(&p.v),
            ..p.clone()
        })
        .collect();
    let mut sharp = vec![0f32; w * h];
    let mut depth = vec![f32::NAN; w * h];
    let mut blur = vec![0f32; w * h];
    let blur_scale = 2.0 * s.exit_radius / pitch;
    let mut caches = vec![TextureCache::default(); planes.len()];
    for j in 0..h {
        let row = s00 + dv * j as f64;
        for i in 0..w {
            let px = row + du * i as f64;
            // Image-space chief ray: from the exit pupil centre (0, 0, ez) to the pixel.
            let d = Vector3::new(px.x, px.y, px.z - ez);
            if d.z.abs() < 1e-300 {
                continue;
            }
            let inv_dz = 1.0 / d.z;
            let (gx, gy) = (d.x * inv_dz, d.y * inv_dz);
            let (hx, hy) = (gx * (zh2 - ez), gy * (zh2 - ez));
            let origin = Vector3::new(hx, hy, zh);
            let dir = -Vector3::new(gx + hx / f, gy + hy / f, 1.0);
            let mut best: Option<(f64, f64, f64, usize)> = None;
            for (k, p) in planes.iter().enumerate() {
                if let Some((tt, a, b)) = p.hit(&origin, &dir) {
                    if best.is_none_or(|(bt, ..)| tt < bt) {
                        best = Some((tt, a, b, k));
                    }
                }
            }
            let idx = j * w + i;
            match best {
                Some((tt, a, b, k)) => {
                    sharp[idx] = planes[k].texture.radiance_cached(a, b, &mut caches[k]) as f32;
                    let x = origin + dir * tt;
                    depth[idx] = z_row.dot(&x) as f32;
                    // Newton's conjugate in the lens frame, then the pupil cone at the pixel.
                    let xn = x.z - (zh - f);
                    if xn.abs() > 1e-300 {
                        let inv_xn = 1.0 / xn;
                        let m = f * inv_xn;
                        let xi = Vector3::new(m * x.x, m * x.y, zh2 + f - f * f * inv_xn);
                        let to_pupil2 = xi.x * xi.x + xi.y * xi.y + (xi.z - ez) * (xi.z - ez);
                        blur[idx] =
                            (blur_scale * ((px - xi).norm_squared() / to_pupil2).sqrt()) as f32;
                    }
                }
                None => sharp[idx] = s.background as f32,
            }
        }
    }
    finish(sharp, depth, blur, w, h)
}

/// [`render_fast`] through the rig's general methods ({C} throughout), kept as its check.
pub fn render_fast_reference(rig: &OpticalRig, sensor: &SensorSpec, scene: &Scene) -> Rendered {
    let s = setup(rig, scene);
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let mut sharp = vec![0f32; w * h];
    let mut depth = vec![f32::NAN; w * h];
    let mut blur = vec![0f32; w * h];
    let e = s.exit_center;
    for j in 0..h {
        for i in 0..w {
            let px = pixel_center(rig, sensor, i, j);
            let Some(ray) = rig.back_project(&e, &px) else {
                continue;
            };
            let (radiance, point) = cast(&s, &ray.origin, &ray.dir);
            let k = j * w + i;
            sharp[k] = radiance as f32;
            if let Some(x) = point {
                depth[k] = x.z as f32;
                if let Some(xi) = rig.newton_conjugate(&x) {
                    let d = 2.0 * s.exit_radius * (px - xi).norm() / (xi - e).norm();
                    blur[k] = (d / pitch) as f32;
                }
            }
        }
    }
    finish(sharp, depth, blur, w, h)
}

/// Applies the blur to the sharp image and packs the ground truth with it.
fn finish(
    sharp: Vec<f32>,
    depth_mm: Vec<f32>,
    blur_px: Vec<f32>,
    width: usize,
    height: usize,
) -> Rendered {
    let radiance = box_blur(&sharp, &blur_px, width, height);
    Rendered {
        width,
        height,
        radiance,
        sharp,
        depth_mm,
        blur_px,
    }
}

/// Per-pixel box filter whose area equals the blur disc's (side `d sqrt(pi) / 2`), by a
/// summed-area table.
fn box_blur(img: &[f32], diameter_px: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut sat = vec![0f64; (w + 1) * (h + 1)];
    for j in 0..h {
        let mut row = 0f64;
        for i in 0..w {
            row += img[j * w + i] as f64;
            sat[(j + 1) * (w + 1) + i + 1] = sat[j * (w + 1) + i + 1] + row;
        }
    }
    let half_side = (std::f64::consts::PI.sqrt() / 4.0) as f32;
    let mut out = vec![0f32; w * h];
    for j in 0..h {
        for i in 0..w {
            let r = (diameter_px[j * w + i] * half_side).max(0.0);
            if r < 0.5 {
                out[j * w + i] = img[j * w + i];
                continue;
            }
            let r = (r + 0.5) as isize;
            let x0 = (i as isize - r).max(0) as usize;
            let x1 = (i as isize + r + 1).min(w as isize) as usize;
            let y0 = (j as isize - r).max(0) as usize;
            let y1 = (j as isize + r + 1).min(h as isize) as usize;
            let s = sat[y1 * (w + 1) + x1] - sat[y0 * (w + 1) + x1] - sat[y1 * (w + 1) + x0]
                + sat[y0 * (w + 1) + x0];
            out[j * w + i] = (s / ((x1 - x0) * (y1 - y0)) as f64) as f32;
        }
    }
    out
}

/// Points of a disc of radius 1 in concentric rings (equal area per sample).
fn pupil_samples(n: usize) -> Vec<(f64, f64)> {
    let rings = ((n as f64 / std::f64::consts::PI).sqrt().ceil() as usize).max(1);
    let mut out = Vec::new();
    for r in 0..rings {
        let r0 = r as f64 / rings as f64;
        let r1 = (r + 1) as f64 / rings as f64;
        let rho = ((r0 * r0 + r1 * r1) / 2.0).sqrt();
        let count = ((2 * r + 1) as f64 * n as f64 / (rings * rings) as f64)
            .round()
            .max(1.0) as usize;
        for k in 0..count {
            let t = std::f64::consts::TAU * (k as f64 + 0.5 * (r % 2) as f64) / count as f64;
            out.push((rho * t.cos(), rho * t.sin()));
        }
    }
    out
}

/// The reference render: each pixel averages `samples` rays over the exit pupil.
pub fn render_exact(
    rig: &OpticalRig,
    sensor: &SensorSpec,
    scene: &Scene,
    samples: usize,
) -> Vec<f32> {
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    render_exact_region(rig, sensor, scene, samples, (0, 0, w, h))
}

/// [`render_exact`] for the pixels `x0..x0+w`, `y0..y0+h` only (row-major, `w * h` values).
pub fn render_exact_region(
    rig: &OpticalRig,
    sensor: &SensorSpec,
    scene: &Scene,
    samples: usize,
    (x0, y0, w, h): (usize, usize, usize, usize),
) -> Vec<f32> {
    let s = setup(rig, scene);
    let disc = pupil_samples(samples.max(1));
    let pupil: Vec<Vector3<f64>> = disc
        .iter()
        .map(|&(a, b)| rig.exit_pupil_point(s.exit_z, a * s.exit_radius, b * s.exit_radius))
        .collect();
    let mut out = vec![0f32; w * h];
    for j in 0..h {
        for i in 0..w {
            let px = pixel_center(rig, sensor, x0 + i, y0 + j);
            let mut sum = 0.0;
            for p in &pupil {
                if let Some(ray) = rig.back_project(p, &px) {
                    sum += cast(&s, &ray.origin, &ray.dir).0;
                }
            }
            out[j * w + i] = (sum / pupil.len() as f64) as f32;
        }
    }
    out
}

/// Radiance to digital numbers: shot noise, read noise, gain, saturation, quantisation.
pub fn to_digital(radiance: &[f32], ph: &Photometry) -> Vec<u16> {
    let mut rng = crate::stage::serve::Rng::new(ph.seed);
    let mut gauss = move || {
        // Box-Muller.
        let u1 = ((rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64).max(1e-300);
        let u2 = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    let max_dn = ((1u32 << ph.bit_depth.clamp(1, 16)) - 1) as f64;
    let dn_per_e = max_dn / ph.full_well_e * ph.gain;
    radiance
        .iter()
        .map(|&r| {
            let e = (r as f64).max(0.0) * ph.electrons_per_second * ph.exposure_us * 1e-6;
            let e = (e + e.sqrt() * gauss() + ph.read_noise_e * gauss()).clamp(0.0, ph.full_well_e);
            (e * dn_per_e).round().clamp(0.0, max_dn) as u16
        })
        .collect()
}
