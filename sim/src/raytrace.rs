//! Exact ray tracing through an ideal (aberration-free) thick lens that turns about a pivot, onto
//! a tilted sensor.
//!
//! The lens is its two principal planes H and H' and its focal length: a ray that meets H at
//! height h leaves H' at the same height, and its slope changes by `-h / f` in each transverse
//! direction (the paraxial "ideal lens" surface, which images every point perfectly at any
//! angle). The aperture stop is given by its image in object space, the entrance pupil: a disc
//! perpendicular to the axis. Where the exit pupil lies and how large it is are not inputs: they
//! come out of the trace.
//!
//! A lens may also carry chief-ray aberrations ([`crate::aberration`]): then the chief ray, and
//! with it where a point images, follows that model, and a pixel's whole ray bundle is the ideal
//! one moved rigidly onto its aberrated chief ray ([`OpticalRig::pixel_bundle`]).
//!
//! Frames: {C} (the camera frame, origin at the lens pivot, +z along the light) and the lens
//! frame {L} (origin at the pivot, z along the lens axis). mm throughout, angles in radians.

use crate::aberration::{Aberrations, ChiefRays};
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};

/// Intrinsic rotation about x, then about the new y, built from axis-angle rotations.
pub fn intrinsic_xy(ax: f64, ay: f64) -> Matrix3<f64> {
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), ax);
    let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), ay);
    (rx * ry).into_inner()
}

/// An ideal thick lens, positions along its own axis from the pivot (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThickLens {
    pub focal_length: f64,
    /// Front principal plane H.
    pub front_principal: f64,
    /// Rear principal plane H'.
    pub rear_principal: f64,
    /// Entrance pupil centre (the stop as seen from the object).
    pub entrance_pupil: f64,
    pub entrance_pupil_radius: f64,
}

impl ThickLens {
    /// Places the principal planes of a lens specified by its pupils, with Newton's form of the
    /// imaging equation: an axial point at `x` from the front focal point images at
    /// `x' = -f^2 / x` from the rear focal point, with lateral magnification `f / x`. The
    /// entrance and exit pupils are such a conjugate pair with magnification `m_p`, so the front
    /// focal point is `f / m_p` before the entrance pupil and the rear focal point `m_p f` after
    /// the exit pupil.
    pub fn from_pupils(
        f: f64,
        m_p: f64,
        entrance_pupil: f64,
        exit_pupil: f64,
        f_number: f64,
    ) -> ThickLens {
        let front_focal = entrance_pupil - f / m_p;
        let rear_focal = exit_pupil + m_p * f;
        ThickLens {
            focal_length: f,
            front_principal: front_focal + f,
            rear_principal: rear_focal - f,
            entrance_pupil,
            entrance_pupil_radius: 0.5 * f / f_number,
        }
    }
}

/// A ray: a point and a unit direction, in {C}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    pub origin: Vector3<f64>,
    pub dir: Vector3<f64>,
}

impl Ray {
    pub fn at(&self, t: f64) -> Vector3<f64> {
        self.origin + self.dir * t
    }
}

/// The rig's optical state: the lens at its tilt and swing about the pivot, the sensor at its
/// tilt and swing about its own pivot at `(0, 0, sensor_distance)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpticalRig {
    pub lens: ThickLens,
    lens_rotation: Matrix3<f64>,
    sensor_rotation: Matrix3<f64>,
    pub sensor_distance: f64,
    /// The lens's chief-ray aberrations; `None` for the ideal lens.
    chief: Option<ChiefRays>,
    /// The lens's front rim, where it clips off-axis bundles; `None`: nothing but the stop.
    rim: Option<FrontRim>,
}

/// A lens's front rim: a circular aperture coaxial with the lens, `distance_mm` in front of the
/// entrance pupil (towards the scene), `radius_mm` across. On the axis it passes the whole
/// bundle the stop admits; off the axis the bundle's section there slides sideways, by the
/// field angle's tangent times the distance, until the rim cuts it: the lens's own (mechanical,
/// or pupil) vignetting, which adds to the natural cos^4 falloff and is what makes a short lens
/// dark in its corners wide open.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontRim {
    pub radius_mm: f64,
    pub distance_mm: f64,
}

impl FrontRim {
    /// The fraction of a scene point's bundle through the entrance pupil (radius `pupil_mm`)
    /// that the rim passes, for the point at field tangent `tan_field` and at `distance_mm`
    /// from the pupil along the axis (infinite: a distant point). At the rim the bundle's
    /// section is the pupil disc scaled by `1 - a/D` and centred `a tan(field)` off the axis;
    /// the fraction is the two discs' common area over the section's (the lens of two circles).
    pub fn transmission(&self, pupil_mm: f64, tan_field: f64, distance_mm: f64) -> f64 {
        let a = self.distance_mm;
        let scale = if distance_mm.is_finite() && distance_mm > a {
            1.0 - a / distance_mm
        } else {
            1.0
        };
        let r = pupil_mm * scale;
        let big_r = self.radius_mm;
        let d = a * tan_field.abs();
        if r <= 0.0 {
            return 1.0;
        }
        if d >= r + big_r {
            return 0.0;
        }
        if d <= (big_r - r).abs() {
            return (big_r.min(r) / r).powi(2);
        }
        let alpha = ((d * d + r * r - big_r * big_r) / (2.0 * d * r))
            .clamp(-1.0, 1.0)
            .acos();
        let beta = ((d * d + big_r * big_r - r * r) / (2.0 * d * big_r))
            .clamp(-1.0, 1.0)
            .acos();
        let k = ((-d + r + big_r) * (d + r - big_r) * (d - r + big_r) * (d + r + big_r))
            .max(0.0)
            .sqrt();
        let common = r * r * alpha + big_r * big_r * beta - 0.5 * k;
        common / (std::f64::consts::PI * r * r)
    }
}

/// How a pixel's bundle of object-space rays is the ideal one moved onto the aberrated chief
/// ray: a ray `(o, d)` of the ideal bundle becomes `(anchor + Q (o - E), Q d)`.
#[derive(Debug, Clone, Copy)]
pub struct PixelBundle {
    pub entrance_pupil: Vector3<f64>,
    pub anchor: Vector3<f64>,
    pub rotation: Matrix3<f64>,
}

impl PixelBundle {
    pub fn apply(&self, ray: &Ray) -> Ray {
        Ray {
            origin: self.anchor + self.rotation * (ray.origin - self.entrance_pupil),
            dir: self.rotation * ray.dir,
        }
    }
}

impl OpticalRig {
    pub fn new(
        lens: ThickLens,
        lens_tilt: f64,
        lens_swing: f64,
        sensor_tilt: f64,
        sensor_swing: f64,
        sensor_distance: f64,
    ) -> OpticalRig {
        OpticalRig {
            lens,
            lens_rotation: intrinsic_xy(lens_tilt, lens_swing),
            sensor_rotation: intrinsic_xy(sensor_tilt, sensor_swing),
            sensor_distance,
            chief: None,
            rim: None,
        }
    }

    /// The rig with the lens's front rim clipping off-axis bundles ([`FrontRim`]).
    pub fn with_front_rim(mut self, rim: FrontRim) -> OpticalRig {
        self.rim = Some(rim);
        self
    }

    /// The lens's front rim, if it has one.
    pub fn front_rim(&self) -> Option<&FrontRim> {
        self.rim.as_ref()
    }

    /// Whether an object-space ray ({C}) passes inside the front rim (always, without one):
    /// where it crosses the rim's plane, `distance_mm` in front of the entrance pupil.
    pub fn passes_front_rim(&self, ray: &Ray) -> bool {
        let Some(rim) = &self.rim else {
            return true;
        };
        let o = self.camera_to_lens(&ray.origin);
        let d = self.camera_to_lens(&ray.dir);
        if d.z.abs() < 1e-300 {
            return false;
        }
        // The scene lies towards -z in {L}: the rim's plane is nearer it than the pupil.
        let z = self.lens.entrance_pupil - rim.distance_mm;
        let p = o + d * ((z - o.z) / d.z);
        p.x * p.x + p.y * p.y <= rim.radius_mm * rim.radius_mm
    }

    /// The rig with a lens that has `aberrations` (an error names what cannot be modelled).
    pub fn with_aberrations(mut self, aberrations: Aberrations) -> Result<OpticalRig, String> {
        self.chief = if aberrations.is_ideal() {
            None
        } else {
            Some(ChiefRays::new(&self.lens, aberrations)?)
        };
        Ok(self)
    }

    /// The lens's chief rays when it has aberrations.
    pub fn aberrated_chief_rays(&self) -> Option<&ChiefRays> {
        self.chief.as_ref()
    }

    /// The object-space chief ray that reaches the sensor point `pixel` ({C}), on the aberrated
    /// lens (its origin on H, its direction back into the scene); `None` on the ideal lens.
    pub fn aberrated_object_ray(&self, pixel: &Vector3<f64>) -> Option<Ray> {
        let chief = self.chief.as_ref()?;
        let d = self.camera_to_lens(pixel) - Vector3::new(0.0, 0.0, chief.exit_pupil_z());
        if d.z.abs() < 1e-300 {
            return None;
        }
        let (origin, dir) = chief.object_ray(&Vector2::new(d.x / d.z, d.y / d.z))?;
        Some(Ray {
            origin: self.lens_to_camera(&origin),
            dir: self.lens_to_camera(&dir),
        })
    }

    /// On an aberrated lens, how the ideal ray bundle of the sensor point `pixel` moves onto its
    /// aberrated chief ray: rotated about the entrance pupil E so that its chief ray takes the
    /// aberrated direction, then carried to the aberrated ray's point nearest E. The bundle's
    /// focus keeps its distance along the chief ray, so defocus is the ideal lens's.
    pub fn pixel_bundle(
        &self,
        exit_pupil: &Vector3<f64>,
        pixel: &Vector3<f64>,
    ) -> Option<PixelBundle> {
        let aberrated = self.aberrated_object_ray(pixel)?;
        let ideal = self.back_project(exit_pupil, pixel)?;
        let rotation = Rotation3::rotation_between(&ideal.dir, &aberrated.dir)?.into_inner();
        let e = self.entrance_pupil_center();
        let w = e - aberrated.origin;
        let anchor = aberrated.origin + aberrated.dir * w.dot(&aberrated.dir);
        Some(PixelBundle {
            entrance_pupil: e,
            anchor,
            rotation,
        })
    }

    /// The sensor as it truly sits in its mount: off square by `tilt_error` and
    /// `swing_error` (about the mount's x then y axes, radians) and rolled by `roll` about its
    /// own normal, at every position of the tilt and swing axes. An ideal mount is all zero.
    pub fn with_sensor_mount(mut self, tilt_error: f64, swing_error: f64, roll: f64) -> OpticalRig {
        let (s, c) = roll.sin_cos();
        let rz = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        self.sensor_rotation = self.sensor_rotation * intrinsic_xy(tilt_error, swing_error) * rz;
        self
    }

    fn camera_to_lens(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.lens_rotation.transpose() * v
    }

    fn lens_to_camera(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.lens_rotation * v
    }

    /// Lens axis in {C}.
    pub fn lens_axis(&self) -> Vector3<f64> {
        self.lens_to_camera(&Vector3::z())
    }

    /// Centre of the entrance pupil in {C}.
    pub fn entrance_pupil_center(&self) -> Vector3<f64> {
        self.lens_to_camera(&Vector3::new(0.0, 0.0, self.lens.entrance_pupil))
    }

    /// A point of the entrance-pupil disc, `(a, b)` in the lens frame's x and y (mm), in {C}.
    pub fn entrance_pupil_point(&self, a: f64, b: f64) -> Vector3<f64> {
        self.lens_to_camera(&Vector3::new(a, b, self.lens.entrance_pupil))
    }

    /// Refracts an object-space ray ({C}) through the lens; the result starts on H'. `None`
    /// when the ray runs parallel to the principal planes.
    pub fn through_lens(&self, ray: &Ray) -> Option<Ray> {
        let o = self.camera_to_lens(&ray.origin);
        let d = self.camera_to_lens(&ray.dir);
        if d.z.abs() < 1e-300 {
            return None;
        }
        let t = (self.lens.front_principal - o.z) / d.z;
        let h = o + d * t;
        let f = self.lens.focal_length;
        let slope = Vector2::new(d.x / d.z - h.x / f, d.y / d.z - h.y / f);
        let out_origin = Vector3::new(h.x, h.y, self.lens.rear_principal);
        let out_dir = Vector3::new(slope.x, slope.y, 1.0).normalize();
        Some(Ray {
            origin: self.lens_to_camera(&out_origin),
            dir: self.lens_to_camera(&out_dir),
        })
    }

    /// The image-space ray from object point `x` ({C}) through the entrance-pupil point (a, b).
    pub fn trace_through_pupil(&self, x: &Vector3<f64>, a: f64, b: f64) -> Option<Ray> {
        let target = self.entrance_pupil_point(a, b);
        let dir = (target - x).normalize();
        self.through_lens(&Ray { origin: *x, dir })
    }

    /// The chief ray of `x` in image space (through the centre of the stop, or on an aberrated
    /// lens the one its model gives).
    pub fn chief_ray(&self, x: &Vector3<f64>) -> Option<Ray> {
        match &self.chief {
            None => self.trace_through_pupil(x, 0.0, 0.0),
            Some(chief) => {
                let s = chief.image_slope(&self.camera_to_lens(x))?;
                Some(Ray {
                    origin: self.lens_to_camera(&Vector3::new(0.0, 0.0, chief.exit_pupil_z())),
                    dir: self.lens_to_camera(&Vector3::new(s.x, s.y, 1.0).normalize()),
                })
            }
        }
    }

    pub fn sensor_normal(&self) -> Vector3<f64> {
        self.sensor_rotation * Vector3::z()
    }

    pub fn sensor_pivot(&self) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, self.sensor_distance)
    }

    /// Where an image-space ray meets the sensor plane, in the sensor frame {I} (mm), or `None`
    /// when it runs parallel to the sensor.
    pub fn hit_sensor(&self, ray: &Ray) -> Option<Vector2<f64>> {
        let n = self.sensor_normal();
        let den = n.dot(&ray.dir);
        if den.abs() < 1e-300 {
            return None;
        }
        let t = n.dot(&(self.sensor_pivot() - ray.origin)) / den;
        let p = self.sensor_rotation.transpose() * (ray.at(t) - self.sensor_pivot());
        Some(Vector2::new(p.x, p.y))
    }

    /// Where the chief ray of `x` meets the sensor ({I}, mm).
    pub fn chief_ray_image(&self, x: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.hit_sensor(&self.chief_ray(x)?)
    }

    /// The point nearest (least squares) to several image-space rays from `x`: for an ideal lens
    /// they all pass through it, and it is the sharp image of `x`.
    pub fn conjugate(&self, x: &Vector3<f64>) -> Option<Vector3<f64>> {
        let r = self.lens.entrance_pupil_radius;
        let rays = [
            self.trace_through_pupil(x, 0.6 * r, 0.0)?,
            self.trace_through_pupil(x, -0.3 * r, 0.5 * r)?,
            self.trace_through_pupil(x, -0.3 * r, -0.5 * r)?,
        ];
        nearest_point(&rays)
    }

    /// Hits on the sensor ({I}) of rays from `x` through `rings` concentric rings of `per_ring`
    /// points of the entrance pupil, its rim included, plus the chief ray.
    pub fn spot(&self, x: &Vector3<f64>, rings: usize, per_ring: usize) -> Vec<Vector2<f64>> {
        let mut out = Vec::with_capacity(1 + rings * per_ring);
        out.extend(self.chief_ray_image(x));
        let r = self.lens.entrance_pupil_radius;
        for i in 1..=rings {
            let rho = r * i as f64 / rings as f64;
            for k in 0..per_ring {
                let t = std::f64::consts::TAU * k as f64 / per_ring as f64;
                if let Some(hit) = self
                    .trace_through_pupil(x, rho * t.cos(), rho * t.sin())
                    .and_then(|ray| self.hit_sensor(&ray))
                {
                    out.push(hit);
                }
            }
        }
        out
    }

    /// Where the exit pupil lies, found by tracing: the image of the entrance-pupil centre
    /// (in {C}), and the exit pupil's radius, the image of the entrance pupil's rim.
    pub fn exit_pupil(&self) -> Option<(Vector3<f64>, f64)> {
        // Rays from the entrance pupil centre (as object) meet again at its image.
        let e = self.entrance_pupil_center();
        let mk = |a: f64, b: f64| {
            let target = self.lens_to_camera(&Vector3::new(a, b, self.lens.front_principal));
            self.through_lens(&Ray {
                origin: e,
                dir: (target - e).normalize(),
            })
        };
        let rays = [mk(1.0, 0.0)?, mk(0.0, 1.0)?, mk(-0.7, -0.7)?];
        let center = nearest_point(&rays)?;
        // The rim point (radius, 0) of the entrance pupil images onto the exit pupil's rim.
        let r = self.lens.entrance_pupil_radius;
        let rim = self.entrance_pupil_point(r, 0.0);
        let mk_rim = |a: f64, b: f64| {
            let target = self.lens_to_camera(&Vector3::new(a, b, self.lens.front_principal));
            self.through_lens(&Ray {
                origin: rim,
                dir: (target - rim).normalize(),
            })
        };
        let rim_rays = [
            mk_rim(r + 1.0, 0.0)?,
            mk_rim(r, 1.0)?,
            mk_rim(r - 0.7, -0.7)?,
        ];
        let rim_image = nearest_point(&rim_rays)?;
        Some((center, (rim_image - center).norm()))
    }
}

impl OpticalRig {
    /// The object-space ray that leaves the scene and, after the lens, travels through the exit
    /// pupil point `pupil` ({C}) towards the sensor point `sensor` ({C}): the ideal lens rule run
    /// backwards (the ray crosses H' at height h with slope s'; in object space it crossed H at
    /// the same height with slope `s' + h / f`). The returned direction points back into the
    /// scene, away from the lens.
    pub fn back_project(&self, pupil: &Vector3<f64>, sensor: &Vector3<f64>) -> Option<Ray> {
        let p = self.camera_to_lens(pupil);
        let d = self.camera_to_lens(&(sensor - pupil));
        if d.z.abs() < 1e-300 {
            return None;
        }
        let t = (self.lens.rear_principal - p.z) / d.z;
        let h = p + d * t;
        let f = self.lens.focal_length;
        let slope = Vector2::new(d.x / d.z + h.x / f, d.y / d.z + h.y / f);
        let origin = Vector3::new(h.x, h.y, self.lens.front_principal);
        let back = -Vector3::new(slope.x, slope.y, 1.0).normalize();
        Some(Ray {
            origin: self.lens_to_camera(&origin),
            dir: self.lens_to_camera(&back),
        })
    }

    /// R_l (lens frame to {C}).
    pub fn lens_rotation(&self) -> &Matrix3<f64> {
        &self.lens_rotation
    }

    /// R_i (sensor frame to {C}).
    pub fn sensor_rotation(&self) -> &Matrix3<f64> {
        &self.sensor_rotation
    }

    /// A point of {I} (mm) in {C}.
    pub fn sensor_point(&self, x_mm: f64, y_mm: f64) -> Vector3<f64> {
        self.sensor_pivot() + self.sensor_rotation * Vector3::new(x_mm, y_mm, 0.0)
    }

    /// A point of the exit-pupil disc, `(a, b)` in the lens frame's x and y, at the traced exit
    /// pupil position `exit_z` along the axis.
    pub fn exit_pupil_point(&self, exit_z: f64, a: f64, b: f64) -> Vector3<f64> {
        self.lens_to_camera(&Vector3::new(a, b, exit_z))
    }

    /// The sharp image of `x` by Newton's equation, in the simulator's own terms: an object
    /// `xn` from the front focal point images `-f^2 / xn` from the rear focal point, lateral
    /// magnification `f / xn`. (The ray-traced [`OpticalRig::conjugate`] gives the same point;
    /// this one is cheap enough for every pixel.)
    pub fn newton_conjugate(&self, x: &Vector3<f64>) -> Option<Vector3<f64>> {
        let f = self.lens.focal_length;
        let l = self.camera_to_lens(x);
        let xn = l.z - (self.lens.front_principal - f);
        if xn.abs() < 1e-300 {
            return None;
        }
        let m = f / xn;
        let z = self.lens.rear_principal + f - f * f / xn;
        Some(self.lens_to_camera(&Vector3::new(m * l.x, m * l.y, z)))
    }
}

/// Least-squares point nearest to a set of lines: `sum (I - d d^T) p = sum (I - d d^T) o`.
pub fn nearest_point(rays: &[Ray]) -> Option<Vector3<f64>> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for r in rays {
        let m = Matrix3::identity() - r.dir * r.dir.transpose();
        a += m;
        b += m * r.origin;
    }
    a.try_inverse().map(|inv| inv * b)
}

/// Largest distance between any two points: the diameter of a traced blur spot.
pub fn spot_diameter(points: &[Vector2<f64>]) -> f64 {
    let mut d: f64 = 0.0;
    for (i, p) in points.iter().enumerate() {
        for q in &points[i + 1..] {
            d = d.max((p - q).norm());
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_order_is_x_then_new_y() {
        // Rotating e_z about x by 90 deg gives -e_y; a following swing about the new y axis
        // moves it towards the original -y direction's perpendicular.
        let r = intrinsic_xy(std::f64::consts::FRAC_PI_2, 0.0);
        assert!((r * Vector3::z() + Vector3::y()).norm() < 1e-15);
        let r = intrinsic_xy(0.0, std::f64::consts::FRAC_PI_2);
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-15);
    }

    #[test]
    fn ideal_lens_images_a_point_perfectly() {
        let lens = ThickLens::from_pupils(50.0, 1.6, -6.0, 9.0, 2.0);
        let rig = OpticalRig::new(lens, 0.2, -0.1, 0.0, 0.0, 80.0);
        let x = Vector3::new(40.0, -30.0, -800.0);
        let c = rig.conjugate(&x).unwrap();
        // Every ray of the bundle passes through the conjugate.
        for (a, b) in [(0.0, 0.0), (5.0, 5.0), (-10.0, 2.0), (3.0, -12.0)] {
            let ray = rig.trace_through_pupil(&x, a, b).unwrap();
            let w = c - ray.origin;
            let miss = (w - ray.dir * w.dot(&ray.dir)).norm();
            assert!(miss < 1e-9, "{miss}");
        }
    }

    #[test]
    fn traced_exit_pupil_matches_the_pupil_specification() {
        let (m_p, d_x) = (2.3, 14.0);
        let lens = ThickLens::from_pupils(35.0, m_p, -4.0, d_x, 2.8);
        let rig = OpticalRig::new(lens, 0.3, 0.2, 0.0, 0.0, 60.0);
        let (center, radius) = rig.exit_pupil().unwrap();
        assert!((center - rig.lens_axis() * d_x).norm() < 1e-9);
        assert!((radius / lens.entrance_pupil_radius - m_p).abs() < 1e-9);
    }
}

#[cfg(test)]
mod mount_tests {
    use super::*;

    #[test]
    fn a_rolled_and_tilted_mount_turns_the_sensor_frame_after_the_axes() {
        let lens = ThickLens::from_pupils(50.0, 1.0, 0.0, 0.0, 4.0);
        let axes = OpticalRig::new(lens, 0.0, 0.0, 0.1, 0.0, 55.0);
        let rolled = axes.with_sensor_mount(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        // The sensor's x axis turns to where its y axis was; the normal stays.
        let x = rolled.sensor_rotation() * Vector3::x();
        assert!(
            (x - axes.sensor_rotation() * Vector3::y()).norm() < 1e-12,
            "{x}"
        );
        assert!((rolled.sensor_normal() - axes.sensor_normal()).norm() < 1e-12);
        // A tilt error adds to the axis's tilt when there is no swing.
        let off = axes.with_sensor_mount(0.05, 0.0, 0.0);
        let both = OpticalRig::new(lens, 0.0, 0.0, 0.15, 0.0, 55.0);
        assert!((off.sensor_rotation() - both.sensor_rotation()).norm() < 1e-12);
        // The pivot does not move.
        assert!((off.sensor_pivot() - axes.sensor_pivot()).norm() < 1e-12);
    }
}
