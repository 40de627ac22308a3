//! Lines of constant (x, y) through a capture volume, and what one frame holds sharp on each.
//!
//! Coverage of a box is decided line by line: along a line parallel to z, one frame's sharp
//! points form one interval (the blur is zero where the line crosses the plane of sharp focus and
//! grows monotonically away from it), and so do the points whose chief ray lands on the active
//! area (the line images to a line, and the active area is convex). Both intervals are found
//! exactly: the first by bracketed root finding on the exact blur ([`super::super::blur`]), the
//! second in closed form ([`crate::optics::LineImage::within`]).

use super::CaptureVolume;
use crate::optics::blur::blur_diameter_mm;
use crate::optics::imaging::Imaging;
use crate::optics::sensor::SensorGrid;
use nalgebra::Vector3;

/// Relative tolerance on the line parameter of a zone's end: 1e-10 of a line of 500 mm is
/// 0.05 nm.
const ZONE_TOLERANCE: f64 = 1e-10;

/// A segment of the line of constant (x, y) ({C}, mm) from `z_start` to `z_end`; points on it are
/// `at(s)`, s in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthLine {
    pub x: f64,
    pub y: f64,
    pub z_start: f64,
    pub z_end: f64,
}

impl DepthLine {
    pub fn at(&self, s: f64) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z_at(s))
    }

    pub fn z_at(&self, s: f64) -> f64 {
        self.z_start + s * (self.z_end - self.z_start)
    }

    pub fn start(&self) -> Vector3<f64> {
        self.at(0.0)
    }

    /// `at(1) - at(0)`.
    pub fn direction(&self) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, self.z_end - self.z_start)
    }

    pub fn length_mm(&self) -> f64 {
        (self.z_end - self.z_start).abs()
    }

    pub fn reversed(&self) -> DepthLine {
        DepthLine {
            z_start: self.z_end,
            z_end: self.z_start,
            ..*self
        }
    }

    /// Lines shorter than this are treated as points (a flat box).
    pub fn is_point(&self) -> bool {
        self.length_mm() < 1e-9
    }
}

impl CaptureVolume {
    /// The line through the box at (x, y), near face (z_start) to far face (z_end).
    pub fn line_at(&self, x: f64, y: f64) -> DepthLine {
        DepthLine {
            x,
            y,
            z_start: self.center.z + 0.5 * self.size.z,
            z_end: self.center.z - 0.5 * self.size.z,
        }
    }

    /// `n x n` lines evenly over the cross-section, its edges included (n >= 2; a side of zero
    /// size collapses to one position), each with its trapezoid-rule weight; the weights sum
    /// to 1.
    pub fn line_grid(&self, n: usize) -> Vec<(DepthLine, f64)> {
        let side = |axis: usize| -> Vec<(f64, f64)> {
            if self.size[axis] <= 0.0 || n < 2 {
                return vec![(self.center[axis], 1.0)];
            }
            (0..n)
                .map(|i| {
                    let f = i as f64 / (n - 1) as f64;
                    let w = if i == 0 || i == n - 1 { 0.5 } else { 1.0 } / (n - 1) as f64;
                    (self.center[axis] + self.size[axis] * (f - 0.5), w)
                })
                .collect()
        };
        let (xs, ys) = (side(0), side(1));
        let mut out = Vec::with_capacity(xs.len() * ys.len());
        for &(y, wy) in &ys {
            for &(x, wx) in &xs {
                out.push((self.line_at(x, y), wx * wy));
            }
        }
        out
    }
}

/// The interval of s in `[a, b]` where `im` holds the points of `line` sharp (exact blur
/// diameter <= `coc_mm`), or `None` if it holds none there. The blur is zero where the line
/// crosses the plane of sharp focus and grows away from it on both sides, so each end is one
/// bracketed root of `blur - c`.
pub fn sharp_zone(
    im: &Imaging,
    line: &DepthLine,
    coc_mm: f64,
    a: f64,
    b: f64,
) -> Option<(f64, f64)> {
    zone(im, line, coc_mm, a, b, true)
}

/// As [`sharp_zone`], without finding its lower end: `(a, upper)` when the zone starts after
/// `a`, which is all a planner stepping towards growing s needs.
pub fn sharp_zone_end(
    im: &Imaging,
    line: &DepthLine,
    coc_mm: f64,
    a: f64,
    b: f64,
) -> Option<(f64, f64)> {
    zone(im, line, coc_mm, a, b, false)
}

fn zone(
    im: &Imaging,
    line: &DepthLine,
    coc_mm: f64,
    a: f64,
    b: f64,
    lower_end: bool,
) -> Option<(f64, f64)> {
    let f = |s: f64| blur_diameter_mm(im, &line.at(s)) - coc_mm;
    if line.is_point() {
        return (f(a) <= 0.0).then_some((a, b));
    }
    let crossing = im.plane_of_sharp_focus().and_then(|posf| {
        let den = posf.normal.dot(&line.direction());
        (den.abs() > 1e-12).then(|| -posf.signed_distance(&line.start()) / den)
    });
    let mid = match crossing {
        Some(s) if s.is_finite() => s.clamp(a, b),
        // A plane of focus containing the line's direction: the blur barely varies along it.
        _ => 0.5 * (a + b),
    };
    let fm = f(mid);
    if !(fm <= 0.0) {
        return None;
    }
    let lower = if !lower_end {
        a
    } else {
        let fa = f(a);
        if fa <= 0.0 {
            a
        } else {
            bracketed_root(f, mid, a, fm, fa)
        }
    };
    let fb = f(b);
    let upper = if fb <= 0.0 {
        b
    } else {
        bracketed_root(f, mid, b, fm, fb)
    };
    Some((lower, upper))
}

/// The interval of s in `[a, b]` whose chief rays land on the active area of `sensor` with `im`.
pub fn in_view(
    im: &Imaging,
    sensor: &SensorGrid,
    line: &DepthLine,
    a: f64,
    b: f64,
) -> Option<(f64, f64)> {
    let (lo, hi) = sensor.active_area_mm();
    im.projector()
        .along_line(&line.start(), &line.direction())
        .within(lo, hi, a, b)
}

/// The root of `f` between `inside` (where `f <= 0`) and `outside` (where `f > 0`): the Illinois
/// variant of regula falsi, which keeps the bracket and converges superlinearly; a bisection step
/// wherever a value is not finite. Returns the end of the bracket on the `inside` side, so the
/// answer always satisfies `f <= 0`.
pub fn bracketed_root(
    f: impl Fn(f64) -> f64,
    mut inside: f64,
    mut outside: f64,
    mut f_in: f64,
    mut f_out: f64,
) -> f64 {
    let scale = inside.abs().max(outside.abs()).max(1.0);
    let mut side = 0i8;
    for _ in 0..100 {
        if (outside - inside).abs() <= ZONE_TOLERANCE * scale {
            break;
        }
        let s = if f_in.is_finite() && f_out.is_finite() && f_out != f_in {
            let s = inside - f_in * (outside - inside) / (f_out - f_in);
            // Stay strictly inside the bracket.
            let (lo, hi) = (inside.min(outside), inside.max(outside));
            if s > lo && s < hi {
                s
            } else {
                0.5 * (inside + outside)
            }
        } else {
            0.5 * (inside + outside)
        };
        let fs = f(s);
        if fs <= 0.0 {
            inside = s;
            f_in = fs;
            if side == -1 {
                f_out *= 0.5;
            }
            side = -1;
        } else {
            outside = s;
            f_out = fs;
            if side == 1 {
                f_in *= 0.5;
            }
            side = 1;
        }
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::{Lens, Pose};

    fn lens() -> Lens {
        crate::bench::iris_lens()
    }

    #[test]
    fn a_frames_zone_ends_where_the_blur_reaches_the_circle() {
        let im = Imaging::new(&lens(), &Pose::fronto_parallel(162.0)).unwrap();
        let v = CaptureVolume {
            center: Vector3::new(0.0, 0.0, -2000.0),
            size: Vector3::new(40.0, 40.0, 2000.0),
        };
        let line = v.line_at(20.0, -20.0);
        let (lo, hi) = sharp_zone(&im, &line, 0.02, 0.0, 1.0).expect("a zone");
        assert!(lo > 0.0 && hi < 1.0 && lo < hi, "{lo} {hi}");
        for s in [lo, hi] {
            let b = blur_diameter_mm(&im, &line.at(s));
            assert!((b - 0.02).abs() < 1e-9, "{b}");
        }
        let mid = blur_diameter_mm(&im, &line.at(0.5 * (lo + hi)));
        assert!(mid < 0.02);
        // Outside the zone on both sides the point is unsharp.
        assert!(blur_diameter_mm(&im, &line.at(lo - 1e-4)) > 0.02);
        assert!(blur_diameter_mm(&im, &line.at(hi + 1e-4)) > 0.02);
    }

    #[test]
    fn in_view_is_where_the_chief_ray_lands_on_the_sensor() {
        let mut pose = Pose::fronto_parallel(162.0);
        pose.lens_tilt = 3f64.to_radians();
        let im = Imaging::new(&lens(), &pose).unwrap();
        let sensor = crate::bench::iris_sensor();
        // A line that leaves the field of view part of the way along.
        let line = DepthLine {
            x: 60.0,
            y: 10.0,
            z_start: -1500.0,
            z_end: -3500.0,
        };
        let (a, b) = in_view(&im, &sensor, &line, 0.0, 1.0).expect("partly in view");
        assert!(a > 0.0 || b < 1.0, "{a} {b}");
        for k in 0..=200 {
            let s = k as f64 / 200.0;
            let on = im
                .chief_ray_image(&line.at(s))
                .is_some_and(|p| sensor.contains_mm(&p));
            let inside = s >= a - 1e-12 && s <= b + 1e-12;
            assert_eq!(on, inside, "s = {s}: on sensor {on}, in [{a}, {b}]");
        }
    }

    #[test]
    fn grid_weights_integrate_the_cross_section() {
        let v = CaptureVolume {
            center: Vector3::new(1.0, 2.0, -2000.0),
            size: Vector3::new(60.0, 40.0, 300.0),
        };
        let g = v.line_grid(9);
        assert_eq!(g.len(), 81);
        let total: f64 = g.iter().map(|(_, w)| w).sum();
        assert!((total - 1.0).abs() < 1e-12);
        // The weighted mean of a linear function is its value at the centre.
        let mean_x: f64 = g.iter().map(|(l, w)| l.x * w).sum();
        assert!((mean_x - 1.0).abs() < 1e-12);
        let flat = CaptureVolume {
            size: Vector3::new(0.0, 40.0, 300.0),
            ..v
        };
        assert_eq!(flat.line_grid(9).len(), 9);
    }
}
