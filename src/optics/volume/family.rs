//! One-parameter families of poses that a sweep steps through, and for a point of the volume the
//! exact interval of the parameter over which it is sharp.
//!
//! * [`FocalFamily`]: the sensor distance z'_o, everything else fixed. A parallel shift of the
//!   sensor cuts the blur cone of a point (apex at its conjugate x', base the exit pupil) in
//!   sections similar to each other about the apex, so the blur diameter is exactly
//!   `kappa |t - t0|`, `t0 = n_i . x' / n_i(3)`, and the sharp interval `t0 +- c / kappa` is
//!   closed-form.
//! * [`TiltFan`]: the lens tilt, the sensor distance following so that every plane of focus
//!   passes through a pivot line parallel to x outside the volume. Each point lies on one plane of
//!   the fan; its interval ends are roots of `blur(t) - c`, found by bracketed regula falsi.

use super::lines::bracketed_root;
use super::SweepKind;
use crate::optics::blur::{blur_diameter_mm, blur_of_image_point};
use crate::optics::imaging::{DefocusMap, Imaging};
use crate::optics::lens::Lens;
use crate::optics::pose::Pose;
use nalgebra::Vector3;

/// A family of frames indexed by one parameter t (mm of sensor distance, or rad of lens tilt).
pub trait SweepFamily {
    fn kind(&self) -> SweepKind;
    /// The parameter's soft limits.
    fn range(&self) -> (f64, f64);
    /// The frame at t; `None` where the family has no valid frame.
    fn imaging(&self, t: f64) -> Option<Imaging>;
    /// The t at which `x` is in exact focus (its conjugate on the sensor); it may lie outside
    /// [`SweepFamily::range`].
    fn focus_of(&self, x: &Vector3<f64>) -> Option<f64>;
    /// The end of `x`'s sharp interval (blur <= `coc_mm`) on the side `dir` (+1 upper, -1 lower)
    /// of its focus `t0`.
    fn sharp_end(&self, x: &Vector3<f64>, t0: f64, coc_mm: f64, dir: f64) -> Option<f64>;

    /// The whole sharp interval, unclamped.
    fn sharp_interval(&self, x: &Vector3<f64>, t0: f64, coc_mm: f64) -> Option<(f64, f64)> {
        Some((
            self.sharp_end(x, t0, coc_mm, -1.0)?,
            self.sharp_end(x, t0, coc_mm, 1.0)?,
        ))
    }
}

pub struct FocalFamily {
    base: Imaging,
    range: (f64, f64),
}

impl FocalFamily {
    pub fn new(lens: &Lens, base: &Pose, range: (f64, f64)) -> FocalFamily {
        FocalFamily {
            base: Imaging::new_unchecked(lens, base),
            range,
        }
    }
}

impl SweepFamily for FocalFamily {
    fn kind(&self) -> SweepKind {
        SweepKind::Focal
    }

    fn range(&self) -> (f64, f64) {
        self.range
    }

    fn imaging(&self, t: f64) -> Option<Imaging> {
        Some(self.base.with_sensor_distance(t))
    }

    fn focus_of(&self, x: &Vector3<f64>) -> Option<f64> {
        let n = self.base.sensor_normal();
        let xi = self.base.conjugate(x)?;
        Some(n.dot(&xi) / n.z)
    }

    fn sharp_end(&self, x: &Vector3<f64>, t0: f64, coc_mm: f64, dir: f64) -> Option<f64> {
        let xi = self.base.conjugate(x)?;
        // The diameter 1 mm of sensor travel away from focus is kappa (exactly linear).
        let kappa =
            blur_of_image_point(&self.base.with_sensor_distance(t0 + 1.0), &xi)?.diameter_mm();
        (kappa > 0.0 && kappa.is_finite()).then(|| t0 + dir * coc_mm / kappa)
    }
}

/// Number of lens tilts at which the fan's defocus is sampled to bracket a point's focus.
const FAN_SAMPLES: usize = 31;

pub struct TiltFan {
    lens: Lens,
    base: Pose,
    pub pivot: Vector3<f64>,
    range: (f64, f64),
    samples: Vec<(f64, Option<DefocusMap>)>,
}

impl TiltFan {
    pub fn new(lens: &Lens, base: &Pose, pivot: Vector3<f64>, range: (f64, f64)) -> TiltFan {
        let mut fan = TiltFan {
            lens: *lens,
            base: *base,
            pivot,
            range,
            samples: Vec::new(),
        };
        let (a, b) = range;
        fan.samples = (0..FAN_SAMPLES)
            .map(|k| {
                let t = a + (b - a) * k as f64 / (FAN_SAMPLES - 1) as f64;
                (t, fan.imaging(t).map(|im| im.defocus_map()))
            })
            .collect();
        fan
    }

    fn defocus(&self, t: f64, x: &Vector3<f64>) -> f64 {
        self.imaging(t)
            .and_then(|im| Some(im.sensor_plane().signed_distance(&im.conjugate(x)?)))
            .unwrap_or(f64::NAN)
    }

    fn blur(&self, t: f64, x: &Vector3<f64>) -> f64 {
        self.imaging(t)
            .map_or(f64::INFINITY, |im| blur_diameter_mm(&im, x))
    }
}

impl SweepFamily for TiltFan {
    fn kind(&self) -> SweepKind {
        SweepKind::Tilt
    }

    fn range(&self) -> (f64, f64) {
        self.range
    }

    /// The lens at tilt t, the sensor distance putting the pivot's conjugate on the sensor.
    fn imaging(&self, t: f64) -> Option<Imaging> {
        let mut pose = self.base;
        pose.lens_tilt = t;
        let im = Imaging::new_unchecked(&self.lens, &pose);
        let xc = im.conjugate(&self.pivot)?;
        let n = im.sensor_normal();
        let z = n.dot(&xc) / n.z;
        (z > 0.0 && z <= crate::optics::wire::MAX_SENSOR_DISTANCE_MM)
            .then(|| im.with_sensor_distance(z))
    }

    /// Bracketed on the sampled tilts, then regula falsi on the exact defocus; past the range's
    /// ends, a secant step from the two end samples.
    fn focus_of(&self, x: &Vector3<f64>) -> Option<f64> {
        let g: Vec<f64> = self
            .samples
            .iter()
            .map(|(_, m)| m.as_ref().map_or(f64::NAN, |m| m.eval(x)))
            .collect();
        let t = |k: usize| self.samples[k].0;
        if let Some(k) = (0..g.len() - 1).find(|&k| {
            g[k].is_finite() && g[k + 1].is_finite() && (g[k] <= 0.0) != (g[k + 1] <= 0.0)
        }) {
            // Orient so that the `inside` end has the defocus <= 0.
            let f = |a: f64| self.defocus(a, x);
            let (i, o) = if g[k] <= 0.0 { (k, k + 1) } else { (k + 1, k) };
            return Some(bracketed_root(f, t(i), t(o), g[i], g[o]));
        }
        let n = g.len();
        let (a, b) = if g[0].abs() < g[n - 1].abs() {
            (0, 1)
        } else {
            (n - 1, n - 2)
        };
        let (ga, gb) = (g[a], g[b]);
        (ga.is_finite() && gb.is_finite() && ga != gb)
            .then(|| t(a) - ga * (t(b) - t(a)) / (gb - ga))
    }

    fn sharp_end(&self, x: &Vector3<f64>, t0: f64, coc_mm: f64, dir: f64) -> Option<f64> {
        let f = |t: f64| self.blur(t, x) - coc_mm;
        let f0 = f(t0);
        if !(f0 <= 0.0) {
            return None;
        }
        // The blur grows about linearly away from focus: a first guess from its slope, then
        // widen until the circle is exceeded, then close the bracket.
        let h = 1e-5;
        let slope = (f(t0 + dir * h) - f0) / h;
        let mut step = if slope > 0.0 {
            (-f0 / slope).max(1e-9)
        } else {
            1e-3
        };
        let mut inside = t0;
        let mut f_in = f0;
        for _ in 0..60 {
            let t = t0 + dir * step;
            let ft = f(t);
            if ft > 0.0 {
                return Some(bracketed_root(f, inside, t, f_in, ft));
            }
            inside = t;
            f_in = ft;
            step *= 1.5;
            if step > 1.5 {
                // Sharp across more than 85 degrees of tilt: the end is past any soft limit.
                return Some(t0 + dir * step);
            }
        }
        Some(t0 + dir * step)
    }
}
