//! Where a rig's axes truly put its lens and sensor: the map between the positions the stage
//! reports (*axes*) and the pose of OPTICS.md's model (*optical pose*), which a calibration
//! measures (seed 001's model with the rig's axes in it, `calibration::model`).
//!
//! An uncalibrated rig is [`RigGeometry::nominal`]: the two are the same. A calibrated one
//! differs by each axis's zero and by the sensor's own orientation in its mount:
//!
//! * the lens: `alpha = a + z_alpha` per angle (the lens turns as `Rx(alpha_x) Ry(alpha_y)` at its
//!   true angles);
//! * the sensor distance: `z'_o = d + z_d`;
//! * the sensor: at reported angles `(b_x, b_y)` it turns as `R_i = Rx(b_x + z_x) Ry(b_y) Rx(-z_x)
//!   R_0` (the swing axis rides on the tilt axis, whose zero is `z_x`; `R_0` is the sensor's
//!   orientation at axis zero, the swing's own zero folded in). Only its normal matters to the
//!   optics (the sensor plane), and any normal in front of the lens is `R(beta_x, beta_y) e_z`
//!   for one pair: that pair is the optical pose's sensor angles. What is left of `R_i`, a turn
//!   about the normal, moves pixels within the plane and not the plane ([`RigGeometry::roll`]).
//!
//! The inverse ([`RigGeometry::axes_for`]) is exact for the lens and the distance and a Newton
//! solve for the sensor's two angles (a few tenths of a degree from the identity: two or three
//! steps to 1e-13 rad).

use super::frames::{angles_of_direction, rotation};
use super::lens::Lens;
use super::pose::Pose;
use super::sensor::SensorGrid;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// A rig as the optics sees it: its lens and its sensor's pixel grid (as calibrated, or as the
/// config says) and the map from its axes to the optical pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigOptics {
    pub lens: Lens,
    pub sensor: SensorGrid,
    pub geometry: RigGeometry,
}

impl RigOptics {
    /// The model at the reported axis positions `axes` (through the zeros and the sensor's
    /// mount), or `None` where the model refuses the pose.
    pub fn imaging_at(&self, axes: &Pose) -> Option<super::Imaging> {
        super::Imaging::new(&self.lens, &self.geometry.optical(axes)).ok()
    }

    /// The pixel (centres at integer + 0.5) where the point `x` ({C}, mm) images at the
    /// reported axes `axes`, along its chief ray: the model's {I} position turned by the
    /// sensor's roll and put on the grid. `None` where the model refuses the pose or the ray
    /// misses the sensor plane.
    pub fn pixel_of(&self, axes: &Pose, x: &[f64; 3]) -> Option<Vector2<f64>> {
        let p = self.imaging_at(axes)?.projector().project(x);
        if !(p[0].is_finite() && p[1].is_finite()) {
            return None;
        }
        // {I} of the optical pose is R(beta) e_x, e_y; the pixel rows are those turned by the
        // roll (`R_i = R(beta) Rz(roll)`), so a point's row coordinates are Rz(-roll) of it.
        let (s, c) = self.geometry.roll(axes).sin_cos();
        let local = Vector2::new(c * p[0] + s * p[1], -s * p[0] + c * p[1]);
        Some(self.sensor.mm_to_px(&local))
    }

    /// The chief ray that images onto pixel `px` (centres at integer + 0.5) at the reported
    /// axes `axes`: the inverse of [`RigOptics::pixel_of`]. It leaves the entrance pupil
    /// (first, {C}, mm) along the unit direction (second, {C}) toward the object. `None` where
    /// the model refuses the pose.
    pub fn chief_ray_of_pixel(
        &self,
        axes: &Pose,
        px: &Vector2<f64>,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        self.pixel_rays(axes)?.ray(px)
    }

    /// [`RigOptics::chief_ray_of_pixel`] for many pixels of one pose: the model set up once.
    pub fn pixel_rays(&self, axes: &Pose) -> Option<PixelRays> {
        Some(PixelRays {
            imaging: self.imaging_at(axes)?,
            sensor: self.sensor,
            roll: self.geometry.roll(axes).sin_cos(),
        })
    }
}

/// The chief rays of one pose's pixels ([`RigOptics::pixel_rays`]).
#[derive(Debug, Clone)]
pub struct PixelRays {
    imaging: super::Imaging,
    sensor: SensorGrid,
    /// sin and cos of the sensor's roll.
    roll: (f64, f64),
}

impl PixelRays {
    /// Pixel `px`'s chief ray: the entrance pupil ({C}, mm) and the unit direction toward the
    /// object ({C}); `None` if not finite.
    pub fn ray(&self, px: &Vector2<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let local = self.sensor.px_to_mm(px);
        let (s, c) = self.roll;
        // pixel_of's Rz(-roll), undone.
        let p = Vector2::new(c * local.x - s * local.y, s * local.x + c * local.y);
        let (origin, direction) = self.imaging.chief_ray_from_sensor(&p);
        (origin.iter().chain(direction.iter()).all(|v| v.is_finite()))
            .then_some((origin, direction))
    }
}

/// Each axis's true zero and the sensor's mount (radians and mm). See the module doc.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigGeometry {
    /// Optical lens tilt, swing and sensor tilt minus the reported ones at zero (rad); the
    /// sensor distance's (mm).
    pub lens_tilt_zero: f64,
    pub lens_swing_zero: f64,
    pub sensor_tilt_zero: f64,
    pub sensor_distance_zero_mm: f64,
    /// `R_0`: the sensor's orientation when its axes report zero ({C}).
    pub sensor_mount: Matrix3<f64>,
}

impl Default for RigGeometry {
    fn default() -> Self {
        RigGeometry::nominal()
    }
}

impl RigGeometry {
    /// The rig as its config describes it: axes and optical pose are one.
    pub fn nominal() -> RigGeometry {
        RigGeometry {
            lens_tilt_zero: 0.0,
            lens_swing_zero: 0.0,
            sensor_tilt_zero: 0.0,
            sensor_distance_zero_mm: 0.0,
            sensor_mount: Matrix3::identity(),
        }
    }

    pub fn is_nominal(&self) -> bool {
        *self == RigGeometry::nominal()
    }

    /// `R_i` at the reported axes ({C}).
    pub fn sensor_rotation(&self, axes: &Pose) -> Matrix3<f64> {
        let zx = self.sensor_tilt_zero;
        rotation(axes.sensor_tilt + zx, axes.sensor_swing) * rotation(-zx, 0.0) * self.sensor_mount
    }

    /// The optical pose the reported `axes` put the rig in.
    pub fn optical(&self, axes: &Pose) -> Pose {
        let n: Vector3<f64> = self.sensor_rotation(axes).column(2).into();
        let (beta_x, beta_y) = angles_of_direction(&n);
        Pose {
            lens_tilt: axes.lens_tilt + self.lens_tilt_zero,
            lens_swing: axes.lens_swing + self.lens_swing_zero,
            sensor_tilt: beta_x,
            sensor_swing: beta_y,
            sensor_distance_mm: axes.sensor_distance_mm + self.sensor_distance_zero_mm,
        }
    }

    /// The turn (rad) of the sensor's pixel rows about its normal at `axes`, against the
    /// optical pose's `R(beta_x, beta_y)`: `R_i = R(beta_x, beta_y) Rz(roll)`.
    pub fn roll(&self, axes: &Pose) -> f64 {
        let o = self.optical(axes);
        let rz = rotation(o.sensor_tilt, o.sensor_swing).transpose() * self.sensor_rotation(axes);
        rz[(1, 0)].atan2(rz[(0, 0)])
    }

    /// The reported axes that give the optical pose `optical`, or `None` if the sensor's mount
    /// cannot turn its normal there (the Newton solve does not converge).
    pub fn axes_for(&self, optical: &Pose) -> Option<Pose> {
        let mut axes = Pose {
            lens_tilt: optical.lens_tilt - self.lens_tilt_zero,
            lens_swing: optical.lens_swing - self.lens_swing_zero,
            sensor_tilt: optical.sensor_tilt,
            sensor_swing: optical.sensor_swing,
            sensor_distance_mm: optical.sensor_distance_mm - self.sensor_distance_zero_mm,
        };
        if self.sensor_mount == Matrix3::identity() && self.sensor_tilt_zero == 0.0 {
            return Some(axes);
        }
        let want = Vector2::new(optical.sensor_tilt, optical.sensor_swing);
        let angles = |b: &Vector2<f64>| {
            let mut p = axes;
            p.sensor_tilt = b.x;
            p.sensor_swing = b.y;
            let o = self.optical(&p);
            Vector2::new(o.sensor_tilt, o.sensor_swing)
        };
        // Start where the mount's offset at zero says, then Newton with a central-difference
        // Jacobian (the map is smooth and within a degree of the identity for a real mount).
        let at_zero = angles(&Vector2::zeros());
        let mut b = want - at_zero;
        const H: f64 = 1e-6;
        for _ in 0..20 {
            let r = angles(&b) - want;
            if r.amax() <= 1e-13 {
                axes.sensor_tilt = b.x;
                axes.sensor_swing = b.y;
                return Some(axes);
            }
            let col = |k: usize| {
                let mut e = Vector2::zeros();
                e[k] = H;
                (angles(&(b + e)) - angles(&(b - e))) / (2.0 * H)
            };
            let j = Matrix2::from_columns(&[col(0), col(1)]);
            b -= j.try_inverse()? * r;
            if !b.iter().all(|v| v.is_finite()) {
                return None;
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn about(axis: &Unit<Vector3<f64>>, a: f64) -> Matrix3<f64> {
        Rotation3::from_axis_angle(axis, a).into_inner()
    }

    fn mounted() -> RigGeometry {
        let d = |v: f64| v.to_radians();
        RigGeometry {
            lens_tilt_zero: d(0.3),
            lens_swing_zero: d(-0.2),
            sensor_tilt_zero: d(0.25),
            sensor_distance_zero_mm: 0.3,
            sensor_mount: rotation(d(0.4), d(-0.45)) * about(&Vector3::z_axis(), d(0.2)),
        }
    }

    fn axes() -> Pose {
        let d = |v: f64| v.to_radians();
        Pose {
            lens_tilt: d(4.0),
            lens_swing: d(-2.0),
            sensor_tilt: d(-7.0),
            sensor_swing: d(3.0),
            sensor_distance_mm: 170.0,
        }
    }

    #[test]
    fn a_nominal_rig_is_its_axes() {
        let g = RigGeometry::nominal();
        assert_eq!(g.optical(&axes()).sensor_distance_mm, 170.0);
        let o = g.optical(&axes());
        for (a, b) in o.to_vector().iter().zip(axes().to_vector().iter()) {
            assert!((a - b).abs() < 1e-15);
        }
        assert_eq!(g.axes_for(&axes()), Some(axes()));
        assert!(g.roll(&axes()).abs() < 1e-15);
    }

    #[test]
    fn the_optical_sensor_plane_is_the_mounted_sensors() {
        let g = mounted();
        let o = g.optical(&axes());
        let n_model: Vector3<f64> = rotation(o.sensor_tilt, o.sensor_swing).column(2).into();
        // The mount written out independently: Rx(bx + zx) Ry(by) Rx(-zx) R_0, R_0 e_z.
        let (bx, by, zx) = (axes().sensor_tilt, axes().sensor_swing, g.sensor_tilt_zero);
        let r = about(&Vector3::x_axis(), bx + zx)
            * about(&Vector3::y_axis(), by)
            * about(&Vector3::x_axis(), -zx)
            * g.sensor_mount;
        let n_true: Vector3<f64> = r.column(2).into();
        assert!((n_model - n_true).norm() < 1e-14, "{n_model} vs {n_true}");
        // And the roll makes the rest of R_i.
        let full =
            rotation(o.sensor_tilt, o.sensor_swing) * about(&Vector3::z_axis(), g.roll(&axes()));
        assert!((full - r).amax() < 1e-14);
        // The mount's roll of 0.2 deg shows (within what the tilts add).
        assert!((g.roll(&Pose::fronto_parallel(170.0)).to_degrees() - 0.2).abs() < 0.01);
    }

    #[test]
    fn axes_for_inverts_optical() {
        let g = mounted();
        for (bx, by) in [(-7.0, 3.0), (0.0, 0.0), (12.0, -14.0), (-15.0, 15.0)] {
            let mut a = axes();
            a.sensor_tilt = f64::to_radians(bx);
            a.sensor_swing = f64::to_radians(by);
            let back = g.axes_for(&g.optical(&a)).expect("converges");
            for (x, y) in back.to_vector().iter().zip(a.to_vector().iter()) {
                assert!((x - y).abs() < 1e-11, "{back:?} vs {a:?}");
            }
        }
    }
}
