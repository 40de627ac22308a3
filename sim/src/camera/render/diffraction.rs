//! Diffraction at the exit pupil: the frame convolved with the Airy pattern of the working
//! f-number at one wavelength.
//!
//! A circular pupil of diameter `D` imaging at distance `L` spreads a point into the Airy
//! pattern (Born and Wolf, 8.5.2): `I(r) = I0 (2 J1(v) / v)^2` with `v = pi r / (lambda N_w)`
//! and `N_w = L / D`, the working f-number; its first dark ring is at `r = 1.22 lambda N_w`.
//! At 850 nm (the iris band) and N_w about 4.4 that ring is 2.6 pixels of 3.45 um across,
//! larger than much of the defocus blur a sweep sees, so an in-focus frame is not as sharp as
//! geometric optics alone makes it.
//!
//! Model and its limits: one kernel for the frame, the Airy pattern of the pupil seen from the
//! sensor's pivot (where the chief ray meets the sensor off the axis, the true pattern is a
//! little wider along the field, by the cosine of the chief ray's angle: under 1 % within
//! 8 degrees); the kernel is the pattern integrated over each pixel's area (9 x 9 points), out
//! to its fifth dark ring (96.2 % of the energy), and the far rings' 3.8 % a smooth halo (a
//! box of six kernel radii); it convolves the blurred irradiance (the defocus and the diffraction
//! spreads convolve). On the pixel grid: measured on an area-sampled slanted edge (supersample
//! 4) against the pattern integrated independently, an edge rises as the Airy pattern's does
//! within 1 % at lambda N = 4.3 px (f/16 at 850 nm on 3.45 um pixels), 10-90 % and 20-80 %;
//! at lambda N = 2.2 px (f/8) the 10-90 % rise is within 1 % but the 20-80 % one 11 % wide: the
//! kernel, applied to pixel samples, adds the pixel's width once more to a core only two
//! pixels wide. At the iris lens's f/4.4 the core (one pixel) is that much wider still. Monochromatic: a broad band would wash out the rings but not the core.
//! The cost grows with the square of the kernel's radius (`scheim-sim bench-render` states it).

use super::box_blur::SummedArea;
use super::{SensorSpec, Setup};
use crate::raytrace::OpticalRig;
use serde::{Deserialize, Serialize};

/// Diffraction as an option of the fast renderer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Diffraction {
    /// The wavelength the sensor sees (nm); 850 nm, the iris-capture band, by default.
    #[serde(default = "iris_band_nm")]
    pub wavelength_nm: f64,
}

fn iris_band_nm() -> f64 {
    850.0
}

impl Default for Diffraction {
    fn default() -> Self {
        Diffraction {
            wavelength_nm: iris_band_nm(),
        }
    }
}

/// The fifth zero of J1: the kernel's extent in `v`.
const FIFTH_DARK_RING_V: f64 = 16.470630050877634;
/// Largest kernel radius (pixels): a pattern wider than this is cut here.
const MAX_RADIUS_PX: usize = 48;

/// Bessel function J0 by its power series, `sum (-1)^k (x/2)^(2k) / (k!)^2` (as [`bessel_j1`]).
pub fn bessel_j0(x: f64) -> f64 {
    let h2 = x * x / 4.0;
    let mut term: f64 = 1.0;
    let mut sum = 1.0;
    let mut k = 0.0;
    while term.abs() > 1e-17 || k < 4.0 {
        k += 1.0;
        term *= -h2 / (k * k);
        sum += term;
        if k > 200.0 {
            break;
        }
    }
    sum
}

/// The fraction of the Airy pattern's energy within `v` (Rayleigh's formula,
/// `1 - J0(v)^2 - J1(v)^2`).
pub fn encircled_energy(v: f64) -> f64 {
    1.0 - bessel_j0(v).powi(2) - bessel_j1(v).powi(2)
}

/// Bessel function J1 by its power series, `sum (-1)^k (x/2)^(2k+1) / (k! (k+1)!)`: within
/// 1e-12 absolute for the arguments the kernel takes (up to the fifth ring, 16.5), where the
/// largest term is about 1e5.
pub fn bessel_j1(x: f64) -> f64 {
    let h = x / 2.0;
    let h2 = h * h;
    let mut term = h;
    let mut sum = h;
    let mut k = 0.0;
    while term.abs() > 1e-17 * sum.abs().max(1e-300) || k < 4.0 {
        k += 1.0;
        term *= -h2 / (k * (k + 1.0));
        sum += term;
        if k > 200.0 {
            break;
        }
    }
    sum
}

/// The Airy pattern's intensity relative to its centre, `(2 J1(v) / v)^2`.
pub fn airy(v: f64) -> f64 {
    if v.abs() < 1e-8 {
        1.0
    } else {
        let a = 2.0 * bessel_j1(v) / v;
        a * a
    }
}

/// The working f-number `N_w = L / D` from the exit pupil to the sensor's pivot.
pub(super) fn working_f_number(rig: &OpticalRig, s: &Setup) -> f64 {
    let l = (rig.sensor_pivot() - s.exit_center).norm();
    l / (2.0 * s.exit_radius)
}

/// The pixel-integrated Airy kernel for `lambda N_w` in pixels: `(2R+1)^2` weights, row-major,
/// summing to the energy within the fifth dark ring (96.2 %), and R. The rest is the halo.
pub fn kernel(lambda_n_px: f64) -> (Vec<f32>, usize) {
    let radius_px = FIFTH_DARK_RING_V * lambda_n_px / std::f64::consts::PI;
    let r = (radius_px.ceil() as usize).clamp(1, MAX_RADIUS_PX);
    let side = 2 * r + 1;
    let sub = 9;
    let mut k = vec![0f64; side * side];
    for (j, row) in k.chunks_exact_mut(side).enumerate() {
        for (i, w) in row.iter_mut().enumerate() {
            let mut sum = 0.0;
            for b in 0..sub {
                for a in 0..sub {
                    let x = i as f64 - r as f64 + (a as f64 + 0.5) / sub as f64 - 0.5;
                    let y = j as f64 - r as f64 + (b as f64 + 0.5) / sub as f64 - 0.5;
                    let rho = (x * x + y * y).sqrt();
                    if rho <= radius_px {
                        sum += airy(std::f64::consts::PI * rho / lambda_n_px);
                    }
                }
            }
            *w = sum;
        }
    }
    let total: f64 = k.iter().sum();
    let inside = encircled_energy(FIFTH_DARK_RING_V);
    (k.iter().map(|w| (w / total * inside) as f32).collect(), r)
}

/// Convolves `img` (w x h) with the Airy pattern of the rig's pupil at `d`'s wavelength;
/// pixels past the frame's edge repeat the edge. `out` is scratch of any size.
pub(super) fn apply(
    d: &Diffraction,
    rig: &OpticalRig,
    sensor: &SensorSpec,
    s: &Setup,
    img: &mut Vec<f32>,
    out: &mut Vec<f32>,
) {
    if s.exit_radius <= 0.0 {
        return;
    }
    let lambda_n_mm = d.wavelength_nm * 1e-6 * working_f_number(rig, s);
    let (k, r) = kernel(lambda_n_mm / (sensor.pixel_pitch_um * 1e-3));
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let side = 2 * r + 1;
    out.clear();
    out.resize(w * h, 0.0);
    // The frame padded by R columns each side (edge pixels repeated), then each output row
    // the sum of its (2R+1)^2 taps, a kernel row at a time over whole rows: straight-line
    // loops, which vectorise. Rows past the top and bottom are the edge rows.
    let pw = w + 2 * r;
    let mut padded = vec![0f32; pw * h];
    for (j, row) in padded.chunks_exact_mut(pw).enumerate() {
        let src = &img[j * w..(j + 1) * w];
        row[r..r + w].copy_from_slice(src);
        let (first, last) = (src[0], src[w - 1]);
        row[..r].fill(first);
        row[r + w..].fill(last);
    }
    for (t, dst) in out.chunks_exact_mut(w).enumerate() {
        for (kj, weights) in k.chunks_exact(side).enumerate() {
            let j = (t + kj).saturating_sub(r).min(h - 1);
            let src = &padded[j * pw..(j + 1) * pw];
            for (di, &wt) in weights.iter().enumerate() {
                for (o, v) in dst.iter_mut().zip(&src[di..di + w]) {
                    *o += wt * v;
                }
            }
        }
    }
    // The far rings: 3.8 % of the energy, spread thinly over a few kernel radii. Dropped, the
    // core would carry it and an edge would rise 4 % too fast; here it is a box with the
    // second moment of a disc of six kernel radii, a smooth halo like theirs.
    let mut sat = SummedArea::reuse(w, h, Vec::new());
    for row in img.chunks_exact(w) {
        sat.push_row(row);
    }
    let halo_d = vec![(6 * r) as f32; w * h];
    let mut halo = Vec::new();
    sat.box_blur_into(img, &halo_d, &mut halo);
    let p = (1.0 - encircled_energy(FIFTH_DARK_RING_V)) as f32;
    for (o, v) in out.iter_mut().zip(&halo) {
        *o += p * v;
    }
    std::mem::swap(img, out);
}
