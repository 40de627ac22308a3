//! The reference renderers: [`render_exact`] averages each pixel's light over rays from a
//! sampling of the whole exit pupil (geometric optics with occlusion and defocus: the truth the
//! fast renderer is held to), and [`render_fast_reference`] is the fast renderer's computation
//! through the rig's general methods, its check.

use super::box_blur::SummedArea;
use super::{pixel_center, setup, vignette, Rendered, SensorSpec, Setup};
use crate::camera::scene::Scene;
use crate::raytrace::OpticalRig;
use nalgebra::Vector3;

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
            let ray = match rig.aberrated_chief_rays() {
                Some(_) => rig.aberrated_object_ray(&px),
                None => rig.back_project(&e, &px),
            };
            let Some(ray) = ray else {
                continue;
            };
            let (radiance, point) = cast(&s, &ray.origin, &ray.dir);
            let k = j * w + i;
            sharp[k] = radiance as f32;
            if let Some(x) = point {
                depth[k] = x.z as f32;
                if let Some(xi) = rig.newton_conjugate(&x) {
                    // The exit-pupil cone through the conjugate, cut where the pixel lies along
                    // the axis (on the ideal lens the pixel, the conjugate and E' are on one line).
                    let axis = rig.lens_axis();
                    let d = 2.0
                        * s.exit_radius
                        * ((px - e).dot(&axis) / (xi - e).dot(&axis) - 1.0).abs();
                    blur[k] = (d / pitch) as f32;
                }
            }
        }
    }
    let mut out = finish(sharp, depth, blur, w, h);
    vignette(rig, sensor, &s, (0, 0, w, h), &mut out.radiance);
    out
}

/// Applies the blur to the sharp image and packs the ground truth with it.
fn finish(
    sharp: Vec<f32>,
    depth_mm: Vec<f32>,
    blur_px: Vec<f32>,
    width: usize,
    height: usize,
) -> Rendered {
    let mut sat = SummedArea::reuse(width, height, Vec::new());
    for row in sharp.chunks_exact(width) {
        sat.push_row(row);
    }
    let mut radiance = Vec::new();
    sat.box_blur_into(&sharp, &blur_px, &mut radiance);
    Rendered {
        width,
        height,
        radiance,
        sharp,
        depth_mm,
        blur_px,
    }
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
            // An aberrated lens moves the pixel's ideal bundle onto its chief ray.
            let bundle = rig
                .aberrated_chief_rays()
                .and_then(|_| rig.pixel_bundle(&s.exit_center, &px));
            let mut sum = 0.0;
            for p in &pupil {
                if let Some(ray) = rig.back_project(p, &px) {
                    let ray = bundle.map_or(ray, |b| b.apply(&ray));
                    // A ray the lens's front rim stops carries no light (the lens's own
                    // vignetting, traced ray by ray here, a closed form in the fast path).
                    if rig.passes_front_rim(&ray) {
                        sum += cast(&s, &ray.origin, &ray.dir).0;
                    }
                }
            }
            out[j * w + i] = (sum / pupil.len() as f64) as f32;
        }
    }
    vignette(rig, sensor, &s, (x0, y0, w, h), &mut out);
    out
}
