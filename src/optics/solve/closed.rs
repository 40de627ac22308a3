//! The closed forms (OPTICS.md "Focus"): Solve A, the sensor takes the image plane's
//! orientation and distance; Solve B, the lens turns about its pivot so that the image of the
//! plane lands on the fixed sensor orientation.

use crate::optics::frames::{angles_of_direction, axis_direction};
use crate::optics::imaging::Imaging;
use crate::optics::lens::Lens;
use crate::optics::plane::Plane;
use crate::optics::pose::{Pose, MAX_ROTATION_RAD};
use nalgebra::Vector3;

/// Solve A: lens fixed, the sensor takes the orientation and distance of the image plane.
pub fn solve_sensor(lens: &Lens, current: &Pose, plane: &Plane) -> Option<Pose> {
    let im = Imaging::new_unchecked(lens, current);
    let img = im.image_of_plane(plane)?;
    // n_i oriented with n_i(3) > 0 (Plane::new does this); z'_o = offset / n_i(3).
    if img.normal.z <= 1e-12 {
        return None;
    }
    let (bx, by) = angles_of_direction(&img.normal);
    let mut pose = *current;
    pose.sensor_tilt = bx;
    pose.sensor_swing = by;
    pose.sensor_distance_mm = img.offset_mm / img.normal.z;
    Some(pose)
}

/// Solve B: sensor orientation fixed; the lens axis turns in the plane of n_i and n_o by phi,
/// `g(phi) = f sin(theta) + c_o sin(phi) - z_H sin(phi) cos(theta - phi) = 0`, then the sensor
/// distance from Solve A's formula. With z_H = 0 the root is the hinge rule
/// `sin(phi) = -f sin(theta) / c_o`. With the pivot far from H (|z_H| comparable to the object
/// distance) g can have several roots, each a lens pose that focuses the same plane: all are
/// found (bracketed on a 1 degree grid, refined by safeguarded Newton) and the one nearest the
/// current lens angles is taken.
pub fn solve_lens(lens: &Lens, current: &Pose, plane: &Plane) -> Option<Pose> {
    let n_i = axis_direction(current.sensor_tilt, current.sensor_swing);
    let n_o = plane.normal;
    let c_o = plane.offset_mm;
    let f = lens.focal_length_mm;
    let z_h = lens.front_principal_mm();
    let cos_t = n_o.dot(&n_i).clamp(-1.0, 1.0);
    let perp = n_o - n_i * cos_t;
    let sin_t = perp.norm();
    let axes: Vec<Vector3<f64>> = if sin_t < 1e-15 {
        vec![n_i]
    } else {
        let t = perp / sin_t;
        let theta = sin_t.atan2(cos_t);
        let g = |phi: f64| f * sin_t + c_o * phi.sin() - z_h * phi.sin() * (theta - phi).cos();
        let dg = |phi: f64| c_o * phi.cos() - z_h * (theta - 2.0 * phi).cos();
        lens_angle_roots(g, dg, MAX_ROTATION_RAD)
            .into_iter()
            .map(|phi| n_i * phi.cos() + t * phi.sin())
            .collect()
    };
    let mut best: Option<(f64, Pose)> = None;
    for r in axes {
        if r.z <= 0.0 {
            continue;
        }
        let (ax, ay) = angles_of_direction(&r);
        let mut pose = *current;
        pose.lens_tilt = ax;
        pose.lens_swing = ay;
        let im = Imaging::new_unchecked(lens, &pose);
        let Some(img) = im.image_of_plane(plane) else {
            continue;
        };
        if img.normal.z <= 1e-12 {
            continue;
        }
        pose.sensor_distance_mm = img.offset_mm / img.normal.z;
        let motion = (ax - current.lens_tilt).abs() + (ay - current.lens_swing).abs();
        if best.as_ref().is_none_or(|(m, _)| motion < *m) {
            best = Some((motion, pose));
        }
    }
    best.map(|(_, p)| p)
}

/// Every root of `g` in `(-max, max)`: sign changes on a 1 degree grid, each refined by Newton
/// steps kept inside its bracket (bisection when a step would leave it).
fn lens_angle_roots(g: impl Fn(f64) -> f64, dg: impl Fn(f64) -> f64, max: f64) -> Vec<f64> {
    let n = (2.0 * max.to_degrees()).ceil() as usize;
    let step = 2.0 * max / n as f64;
    let mut roots = Vec::new();
    let mut a = -max;
    let mut ga = g(a);
    for k in 1..=n {
        let b = -max + step * k as f64;
        let gb = g(b);
        if ga == 0.0 {
            roots.push(a);
        } else if ga.signum() != gb.signum() {
            let (mut lo, mut hi, mut glo) = (a, b, ga);
            let mut x = 0.5 * (lo + hi);
            for _ in 0..100 {
                let gx = g(x);
                if gx == 0.0 {
                    break;
                }
                if gx.signum() == glo.signum() {
                    lo = x;
                    glo = gx;
                } else {
                    hi = x;
                }
                let d = dg(x);
                let newton = x - gx / d;
                let next = if d != 0.0 && newton > lo && newton < hi {
                    newton
                } else {
                    0.5 * (lo + hi)
                };
                if (next - x).abs() < 1e-16 {
                    x = next;
                    break;
                }
                x = next;
            }
            roots.push(x);
        }
        a = b;
        ga = gb;
    }
    roots
}
