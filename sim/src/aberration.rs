//! How a true lens departs from the ideal thick lens in its chief rays: the moving entrance
//! pupil of seed 001 (Kumar & Ahuja, Eq. 5-8) and Brown-Conrady radial distortion.
//!
//! Both are written in the lens frame {L} (origin at the pivot, +z along the lens axis, toward
//! the sensor), mm. A chief ray is described on the image side by its slope `s' = (Dx, Dy) / Dz`,
//! the direction from the exit pupil's centre E' to the pixel, and on the object side by the
//! point where it crosses the front principal plane H and its slope there.
//!
//! * **Moving entrance pupil** (seed 001 Eq. 5): a chief ray at field angle theta crosses the
//!   axis not at the entrance pupil E but `sigma(theta) = (theta / sin theta - 1)(eps1 + eps2
//!   theta^2)` closer to the object, meets H at q1 (Eq. 6), leaves H' at the same height
//!   (q2 = q1) and goes on as if from E' through q2 (Eq. 7-8). An object point at distance z_l
//!   in front of E and rho from the axis has the theta that solves
//!   `z_l sin theta - rho cos theta - (theta - sin theta)(eps1 + eps2 theta^2) = 0`.
//! * **Radial distortion**: the image-side slope of the chief ray is the ideal one times
//!   `1 + k1 r^2 + k2 r^4`, with `r = m_p |s'_ideal|` the tangent of the ideal chief ray's field
//!   angle in object space (a pinhole camera's normalised image radius, as OpenCV's k1, k2 use).
//!
//! With both, the moving pupil acts first (object to ideal image slope), then the distortion.
//! With neither, every chief ray passes E and E' and this is the ideal lens exactly.

use crate::raytrace::ThickLens;
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Seed 001's moving entrance pupil: the crossing's shift coefficients (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PupilMotion {
    pub eps1_mm: f64,
    pub eps2_mm: f64,
}

impl PupilMotion {
    /// `sigma(theta) sin(theta) = (theta - sin theta)(eps1 + eps2 theta^2)`, with the
    /// difference taken by its series near 0 (where it loses every digit).
    fn sigma_sin(&self, theta: f64) -> f64 {
        let t2 = theta * theta;
        let diff = if theta.abs() < 1e-3 {
            theta * t2 / 6.0 * (1.0 - t2 / 20.0)
        } else {
            theta - theta.sin()
        };
        diff * (self.eps1_mm + self.eps2_mm * t2)
    }

    /// d/dtheta of [`PupilMotion::sigma_sin`].
    fn sigma_sin_prime(&self, theta: f64) -> f64 {
        let t2 = theta * theta;
        let (diff, ddiff) = if theta.abs() < 1e-3 {
            (
                theta * t2 / 6.0 * (1.0 - t2 / 20.0),
                t2 / 2.0 * (1.0 - t2 / 12.0),
            )
        } else {
            (theta - theta.sin(), 1.0 - theta.cos())
        };
        ddiff * (self.eps1_mm + self.eps2_mm * t2) + diff * 2.0 * self.eps2_mm * theta
    }

    /// Seed 001 Eq. 5: how far toward the object the chief ray at field angle `theta` (rad)
    /// crosses the axis, measured from the entrance pupil (mm).
    pub fn sigma(&self, theta: f64) -> f64 {
        if theta.abs() < 1e-3 {
            let t2 = theta * theta;
            t2 / 6.0 * (1.0 + 7.0 * t2 / 60.0) * (self.eps1_mm + self.eps2_mm * t2)
        } else {
            self.sigma_sin(theta) / theta.sin()
        }
    }

    /// The root of `a sin theta - k (theta - sin theta)(eps1 + eps2 theta^2) - b cos theta`
    /// nearest `atan(b / a)`. With `k = 1` it is Eq. 5's companion: the field angle of the
    /// chief ray of a point `b` from the axis and `a` in front of the entrance pupil (the ray
    /// crosses the axis `sigma` nearer the point). With `k = -1` and `a` the distance from E to
    /// H, the angle of the chief ray through height `b` on H (which lies `sigma` further).
    fn solve(&self, a: f64, b: f64, k: f64) -> Option<f64> {
        let mut theta = (b / a).atan();
        for _ in 0..50 {
            let (s, c) = theta.sin_cos();
            let f = a * s - k * self.sigma_sin(theta) - b * c;
            let df = a * c - k * self.sigma_sin_prime(theta) + b * s;
            if df == 0.0 || !df.is_finite() {
                return None;
            }
            let step = f / df;
            theta -= step;
            if step.abs() < 1e-15 * (1.0 + theta.abs()) {
                break;
            }
        }
        let (s, c) = theta.sin_cos();
        let residual = a * s - k * self.sigma_sin(theta) - b * c;
        (theta.abs() < std::f64::consts::FRAC_PI_2 && residual.abs() <= 1e-9 * (a.abs() + b.abs()))
            .then_some(theta)
    }
}

/// Brown-Conrady radial distortion of the chief ray's image-side slope.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadialDistortion {
    pub k1: f64,
    pub k2: f64,
}

impl RadialDistortion {
    /// The factor `1 + k1 r^2 + k2 r^4` at normalised radius `r`.
    fn factor(&self, r: f64) -> f64 {
        let r2 = r * r;
        1.0 + r2 * (self.k1 + self.k2 * r2)
    }

    /// The undistorted radius whose distorted one is `rd` (Newton from `rd`), while the
    /// distortion is monotonic there.
    fn undistort(&self, rd: f64) -> Option<f64> {
        let mut r = rd;
        for _ in 0..50 {
            let r2 = r * r;
            let f = r * self.factor(r) - rd;
            let df = 1.0 + r2 * (3.0 * self.k1 + 5.0 * self.k2 * r2);
            if df <= 0.0 {
                return None;
            }
            let step = f / df;
            r -= step;
            if step.abs() < 1e-16 * (1.0 + r.abs()) {
                break;
            }
        }
        ((r * self.factor(r) - rd).abs() <= 1e-12 * (1.0 + rd)).then_some(r)
    }
}

/// A lens's departures from the ideal thick lens; none by default.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Aberrations {
    pub entrance_pupil_motion: Option<PupilMotion>,
    pub radial_distortion: Option<RadialDistortion>,
}

impl Aberrations {
    pub fn is_ideal(&self) -> bool {
        self.entrance_pupil_motion.is_none() && self.radial_distortion.is_none()
    }
}

/// The chief rays of a lens with its aberrations, in {L}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChiefRays {
    aberrations: Aberrations,
    /// Front principal plane, entrance and exit pupils along the axis (mm from the pivot).
    z_h: f64,
    z_e: f64,
    z_e2: f64,
    /// `z_H' - z_E'`: where a ray from E' with slope s' crosses H' is `c s'` from the axis.
    c: f64,
    /// `z_H - z_E`.
    a_n: f64,
    m_p: f64,
}

impl ChiefRays {
    /// The chief rays of `lens` with `aberrations`. The exit pupil is found as the entrance
    /// pupil's image by Newton's equation (the lens's own terms, as the ray tracer images).
    pub fn new(lens: &ThickLens, aberrations: Aberrations) -> Result<ChiefRays, String> {
        let f = lens.focal_length;
        let front_focal = lens.front_principal - f;
        let xn = lens.entrance_pupil - front_focal;
        if xn.abs() < 1e-12 {
            return Err("the entrance pupil sits on the front focal point".into());
        }
        let m_p = f / xn;
        let z_e2 = lens.rear_principal + f - f * f / xn;
        let rays = ChiefRays {
            aberrations,
            z_h: lens.front_principal,
            z_e: lens.entrance_pupil,
            z_e2,
            c: lens.rear_principal - z_e2,
            a_n: lens.front_principal - lens.entrance_pupil,
            m_p,
        };
        if let Some(m) = aberrations.entrance_pupil_motion {
            if !(m.eps1_mm.is_finite() && m.eps2_mm.is_finite()) {
                return Err("entrance_pupil_motion: eps1_mm and eps2_mm must be finite".into());
            }
            if rays.a_n.abs() < 1e-6 * f {
                return Err(
                    "entrance_pupil_motion needs the entrance pupil off the front \
                     principal plane (a pupil magnification other than 1): with both pupils on \
                     the principal planes every chief ray crosses them on the axis (seed 001 \
                     Eq. 6-8)"
                        .into(),
                );
            }
        }
        if let Some(d) = aberrations.radial_distortion {
            if !(d.k1.is_finite() && d.k2.is_finite()) {
                return Err("radial_distortion: k1 and k2 must be finite".into());
            }
        }
        Ok(rays)
    }

    /// Whether the pupils sit on the principal planes (m_p = 1), where Eq. 6-8's construction
    /// through H and H' divides zero by zero and the chief ray is the line through E.
    fn pupils_on_principal_planes(&self) -> bool {
        self.a_n.abs() < 1e-9 * (1.0 + self.z_h.abs() + self.c.abs())
    }

    pub fn aberrations(&self) -> &Aberrations {
        &self.aberrations
    }

    /// Exit pupil centre along the axis (mm from the pivot).
    pub fn exit_pupil_z(&self) -> f64 {
        self.z_e2
    }

    /// The image-side slope of the chief ray of object point `x` ({L}, mm), or `None` where the
    /// field angle equation has no root (a point beside or behind the lens).
    pub fn image_slope(&self, x: &Vector3<f64>) -> Option<Vector2<f64>> {
        let rho = Vector2::new(x.x, x.y);
        let z_l = self.z_e - x.z;
        if z_l <= 0.0 {
            return None;
        }
        // Where the chief ray crosses the axis (Eq. 5), then its height on H (Eq. 6).
        let z_a = match self.aberrations.entrance_pupil_motion {
            Some(m) => self.z_e - m.sigma(m.solve(z_l, rho.norm(), 1.0)?),
            None => self.z_e,
        };
        let ideal = if self.pupils_on_principal_planes() {
            // E on H and E' on H' (m_p = 1, a thin lens's case; no pupil motion then, see
            // `new`): the chief ray leaves E' at the slope it reached E with, over m_p.
            -rho / (self.m_p * z_l)
        } else {
            let q = rho * ((z_a - self.z_h) / (z_a - x.z));
            // From E' through q2 = q1 on H' (Eq. 7-8).
            q / self.c
        };
        Some(match self.aberrations.radial_distortion {
            Some(d) => ideal * d.factor(self.m_p * ideal.norm()),
            None => ideal,
        })
    }

    /// For an image-side chief ray of slope magnitude `r`, the scales `(alpha, beta)` that give
    /// its object-space ray: it crosses H at `(alpha s', z_H)` with slope `beta s'` ({L}).
    /// Both depend on `|s'|` only, so a renderer can tabulate them.
    pub fn object_scales(&self, r: f64) -> Option<(f64, f64)> {
        let g = match self.aberrations.radial_distortion {
            Some(d) if r > 0.0 => d.undistort(self.m_p * r)? / (self.m_p * r),
            _ => 1.0,
        };
        if self.pupils_on_principal_planes() {
            // Through E on the axis, at m_p times the image-side slope (`c / a_n -> m_p`).
            return Some((0.0, self.m_p * g));
        }
        let alpha = self.c * g;
        let beta = match self.aberrations.entrance_pupil_motion {
            None => alpha / self.a_n,
            Some(m) => {
                // The height on H, and the field angle of the ray through it (Eq. 5 and 6).
                let h = alpha * r;
                if h.abs() < 1e-12 {
                    alpha / (self.a_n + m.sigma(0.0))
                } else {
                    let theta = m.solve(self.a_n, h, -1.0)?;
                    alpha * theta.tan() / h
                }
            }
        };
        Some((alpha, beta))
    }

    /// The object-space chief ray of image slope `s` ({L}): a point on H and the unit direction
    /// back into the scene.
    pub fn object_ray(&self, s: &Vector2<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let (alpha, beta) = self.object_scales(s.norm())?;
        let origin = Vector3::new(alpha * s.x, alpha * s.y, self.z_h);
        let dir = -Vector3::new(beta * s.x, beta * s.y, 1.0).normalize();
        Some((origin, dir))
    }
}

/// A table of [`ChiefRays::object_scales`] over `|s'|^2` in `[0, r_max^2]`, linear in between:
/// what the fast renderer reads per pixel instead of a Newton solve.
#[derive(Debug, Clone, PartialEq)]
pub struct ScaleTable {
    step: f64,
    alpha: Vec<f64>,
    beta: Vec<f64>,
}

impl ScaleTable {
    const ENTRIES: usize = 2048;

    /// The table up to slope `r_max`. Where a slope has no chief ray (a distortion that folds
    /// over) its entry is NaN, and a pixel that reads it sees nothing.
    pub fn new(rays: &ChiefRays, r_max: f64) -> ScaleTable {
        let step = (r_max * r_max).max(1e-18) / (Self::ENTRIES - 1) as f64;
        let mut alpha = Vec::with_capacity(Self::ENTRIES + 1);
        let mut beta = Vec::with_capacity(Self::ENTRIES + 1);
        for k in 0..=Self::ENTRIES {
            let (a, b) = rays
                .object_scales((k as f64 * step).sqrt())
                .unwrap_or((f64::NAN, f64::NAN));
            alpha.push(a);
            beta.push(b);
        }
        ScaleTable { step, alpha, beta }
    }

    /// `(alpha, beta)` at `|s'|^2 = r2` (held at the last entry beyond the table).
    #[inline]
    pub fn at(&self, r2: f64) -> (f64, f64) {
        let x = (r2 / self.step).max(0.0);
        let k = (x as usize).min(Self::ENTRIES - 1);
        let t = (x - k as f64).min(1.0);
        (
            self.alpha[k] + t * (self.alpha[k + 1] - self.alpha[k]),
            self.beta[k] + t * (self.beta[k + 1] - self.beta[k]),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cinegon() -> ThickLens {
        // The seed's Cinegon 1.4/8.2 mm: m_p = 4.83 (a_n = 6.5 mm), pupil at the pivot.
        // H' 3 mm before H, E' 31.4 mm before H'.
        ThickLens::from_pupils(8.2, 4.83, 0.0, 6.5 - 3.0 - 31.4, 1.4)
    }

    const SEED_EPS: PupilMotion = PupilMotion {
        eps1_mm: -5.304,
        eps2_mm: 6.474,
    };

    #[test]
    fn sigma_follows_eq_5_and_changes_sign_near_0_9_rad() {
        let m = SEED_EPS;
        for theta in [0.05f64, 0.3, 0.6, 1.0] {
            let direct = (theta / theta.sin() - 1.0) * (m.eps1_mm + m.eps2_mm * theta * theta);
            assert!((m.sigma(theta) - direct).abs() < 1e-12, "{theta}");
        }
        // eps1 + eps2 theta^2 = 0 at theta = sqrt(5.304 / 6.474) = 0.905 rad.
        assert!(m.sigma(0.89) < 0.0 && m.sigma(0.92) > 0.0);
        // The series branch agrees with the direct formula where both hold.
        let t: f64 = 0.999e-3;
        let direct = (t / t.sin() - 1.0) * (m.eps1_mm + m.eps2_mm * t * t);
        assert!((m.sigma(t) / direct - 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_forward_and_backward_chief_rays_are_one_ray() {
        for ab in [
            Aberrations::default(),
            Aberrations {
                entrance_pupil_motion: Some(SEED_EPS),
                radial_distortion: None,
            },
            Aberrations {
                entrance_pupil_motion: None,
                radial_distortion: Some(RadialDistortion { k1: -0.2, k2: 0.05 }),
            },
            Aberrations {
                entrance_pupil_motion: Some(SEED_EPS),
                radial_distortion: Some(RadialDistortion { k1: 0.1, k2: 0.0 }),
            },
        ] {
            let rays = ChiefRays::new(&cinegon(), ab).expect("a valid lens");
            for x in [
                Vector3::new(0.0, 0.0, -300.0),
                Vector3::new(120.0, -40.0, -300.0),
                Vector3::new(-200.0, 150.0, -250.0),
            ] {
                let s = rays.image_slope(&x).expect("a chief ray");
                let (o, d) = rays.object_ray(&s).expect("its object ray");
                // x lies on the object ray.
                let w = x - o;
                let miss = (w - d * w.dot(&d)).norm();
                assert!(miss < 1e-9, "{ab:?} {x}: {miss}");
                assert!(w.dot(&d) > 0.0);
            }
        }
    }

    #[test]
    fn the_moving_pupil_crosses_the_axis_sigma_before_the_entrance_pupil() {
        // Independently of the solver: the object ray found for a far-field point, extended to
        // the axis, crosses it at z_E - sigma(theta), theta its angle with the axis.
        let lens = cinegon();
        let rays = ChiefRays::new(
            &lens,
            Aberrations {
                entrance_pupil_motion: Some(SEED_EPS),
                radial_distortion: None,
            },
        )
        .expect("a valid lens");
        for x in [
            Vector3::new(400.0, 0.0, -500.0),
            Vector3::new(0.0, -90.0, -700.0),
        ] {
            let (o, d) = rays
                .object_ray(&rays.image_slope(&x).expect("ray"))
                .expect("ray");
            let theta = (d.x.hypot(d.y) / -d.z).atan();
            // The point of the line nearest the axis, in the meridional plane: where the height
            // is zero.
            let h = o.x.hypot(o.y);
            let z_cross = o.z - h / theta.tan();
            let want = lens.entrance_pupil - SEED_EPS.sigma(theta);
            assert!((z_cross - want).abs() < 1e-9, "{z_cross} vs {want}");
            assert!(SEED_EPS.sigma(theta).abs() > 1e-3, "a visible shift");
        }
    }

    #[test]
    fn radial_distortion_scales_the_image_slope_by_the_brown_conrady_factor() {
        let lens = ThickLens::from_pupils(150.0, 0.85, -5.0, 20.0, 4.0);
        let d = RadialDistortion { k1: -0.3, k2: 0.1 };
        let ideal = ChiefRays::new(&lens, Aberrations::default()).expect("lens");
        let rays = ChiefRays::new(
            &lens,
            Aberrations {
                entrance_pupil_motion: None,
                radial_distortion: Some(d),
            },
        )
        .expect("lens");
        let x = Vector3::new(300.0, -200.0, -2000.0);
        let (si, sd) = (
            ideal.image_slope(&x).unwrap(),
            rays.image_slope(&x).unwrap(),
        );
        // r: the tangent of the chief ray's field angle through the fixed entrance pupil.
        let r = x.xy().norm() / (lens.entrance_pupil - x.z);
        let factor = 1.0 + d.k1 * r * r + d.k2 * r.powi(4);
        assert!((sd - si * factor).norm() < 1e-15, "{sd} vs {}", si * factor);
        assert!((factor - 1.0).abs() > 1e-3);
    }

    /// A thin lens (both pupils on both principal planes, m_p = 1) that distorts: the chief
    /// ray is the line through its centre, its image-side slope that line's times the factor,
    /// and the object ray of that slope is the line back through the centre to the point.
    #[test]
    fn a_thin_lens_that_distorts_images_along_the_line_through_its_centre() {
        let lens = ThickLens::from_pupils(8.2, 1.0, 0.5, 0.5, 1.4);
        let d = RadialDistortion { k1: -0.1, k2: 0.02 };
        let rays = ChiefRays::new(
            &lens,
            Aberrations {
                entrance_pupil_motion: None,
                radial_distortion: Some(d),
            },
        )
        .expect("lens");
        for x in [
            Vector3::new(120.0, -80.0, -400.0),
            Vector3::new(0.0, 30.0, -250.0),
        ] {
            let z_l = lens.entrance_pupil - x.z;
            let r = x.xy().norm() / z_l;
            let want = -x.xy() / z_l * (1.0 + d.k1 * r * r + d.k2 * r.powi(4));
            let s = rays.image_slope(&x).expect("a slope");
            assert!((s - want).norm() < 1e-15, "{s} vs {want}");
            let (o, dir) = rays.object_ray(&s).expect("a ray");
            let to_x = (x - o).normalize();
            assert!(o.xy().norm() < 1e-12 && (o.z - lens.entrance_pupil).abs() < 1e-12);
            assert!((to_x - dir).norm() < 1e-12, "{dir} vs {to_x}");
        }
    }

    #[test]
    fn the_table_reads_the_scales_within_a_part_in_a_hundred_million() {
        let rays = ChiefRays::new(
            &cinegon(),
            Aberrations {
                entrance_pupil_motion: Some(SEED_EPS),
                radial_distortion: Some(RadialDistortion { k1: 0.05, k2: 0.0 }),
            },
        )
        .expect("lens");
        let table = ScaleTable::new(&rays, 0.15);
        for r in [0.0, 0.013, 0.07, 0.1499] {
            let (a, b) = rays.object_scales(r).expect("scales");
            let (ta, tb) = table.at(r * r);
            let err = ((ta - a) / a).abs().max(((tb - b) / b).abs());
            assert!(err < 1e-8, "{r}: {err}");
        }
    }

    #[test]
    fn a_moving_pupil_on_a_lens_with_its_pupils_on_the_principal_planes_is_refused() {
        let lens = ThickLens::from_pupils(50.0, 1.0, 0.0, 0.0, 2.0);
        let e = ChiefRays::new(
            &lens,
            Aberrations {
                entrance_pupil_motion: Some(SEED_EPS),
                radial_distortion: None,
            },
        )
        .unwrap_err();
        assert!(e.contains("pupil magnification"), "{e}");
    }
}
