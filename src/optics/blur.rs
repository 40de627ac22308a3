//! The exact geometric blur spot of an object point (OPTICS.md "Depth of field"): the cone from
//! the exit-pupil disc (diameter `m_p f / N`, centred at E', perpendicular to r) through the
//! conjugate point x', cut by the sensor plane. The cut is a conic; for a real blur it is an
//! ellipse.

use super::imaging::Imaging;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use serde::Serialize;

/// Below this defocus (relative to the size of the image point's coordinates) the blur is
/// computed at a parallel plane this far from the conjugate and scaled ([`blur_of_image_point`]).
const NEAR_FOCUS: f64 = 1e-4;

/// A blur ellipse on the sensor, in {I} (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
pub struct BlurEllipse {
    pub center_mm: [f64; 2],
    pub semi_major_mm: f64,
    pub semi_minor_mm: f64,
    /// Angle of the major axis from the x axis of {I} (rad).
    pub angle_rad: f64,
}

impl BlurEllipse {
    /// The largest extent of the spot (mm): what a circle-of-confusion criterion compares.
    pub fn diameter_mm(&self) -> f64 {
        2.0 * self.semi_major_mm
    }
}

/// Sensor-plane-to-pupil-plane central projection through `x_img`, as a homography acting on
/// `(u, v, 1)` of {I} and giving homogeneous pupil-disc coordinates `(a, b, 1)` in the frame
/// `E' + a R_l e_x + b R_l e_y`. A sensor point S maps to the point where the line S -> x' meets
/// the pupil plane `r . (P - E') = 0`:
/// `P w = S (r.x' - r.E') + x' (r.E' - r.S)`, `w = r.x' - r.S`, affine in S.
fn sensor_to_pupil(im: &Imaging, x_img: &Vector3<f64>) -> Matrix3<f64> {
    let r = im.lens_axis();
    let e = im.exit_pupil();
    let p1: Vector3<f64> = im.lens_rotation().column(0).into();
    let p2: Vector3<f64> = im.lens_rotation().column(1).into();
    let o = im.sensor_pivot();
    let e1: Vector3<f64> = im.sensor_rotation().column(0).into();
    let e2: Vector3<f64> = im.sensor_rotation().column(1).into();
    let gamma = r.dot(x_img) - r.dot(&e);
    let re = r.dot(&e);
    // Homogeneous pupil points (3-vector P w) and weights for the basis (1, u, v).
    let cols = [
        (
            o * gamma + x_img * (re - r.dot(&o)),
            r.dot(x_img) - r.dot(&o),
        ),
        (e1 * gamma - x_img * r.dot(&e1), -r.dot(&e1)),
        (e2 * gamma - x_img * r.dot(&e2), -r.dot(&e2)),
    ];
    let mut h = Matrix3::zeros();
    // Columns ordered (u, v, 1) to act on (u, v, 1).
    for (j, idx) in [1usize, 2, 0].into_iter().enumerate() {
        let (ph, w) = cols[idx];
        let rel = ph - e * w;
        h[(0, j)] = p1.dot(&rel);
        h[(1, j)] = p2.dot(&rel);
        h[(2, j)] = w;
    }
    h
}

/// The exact blur ellipse of object point `x` ({C}) on the sensor. `None` when the point has no
/// finite image (on the front focal plane) or the cone does not cut the sensor in an ellipse.
pub fn blur_spot(im: &Imaging, x: &Vector3<f64>) -> Option<BlurEllipse> {
    let x_img = im.conjugate(x)?;
    blur_of_image_point(im, &x_img)
}

/// As [`blur_spot`], from the conjugate image point directly.
pub fn blur_of_image_point(im: &Imaging, x_img: &Vector3<f64>) -> Option<BlurEllipse> {
    let defocus = im.sensor_plane().signed_distance(x_img);
    let scale = x_img.norm().max(1.0);
    if defocus == 0.0 {
        let c = im.camera_to_sensor(x_img);
        return Some(BlurEllipse {
            center_mm: [c.x, c.y],
            semi_major_mm: 0.0,
            semi_minor_mm: 0.0,
            angle_rad: 0.0,
        });
    }
    // Close to focus the conic's coefficients cancel (at 1e-10 mm of defocus the ellipse fit
    // fails outright). Sections of the cone by planes parallel to the sensor are similar about
    // its apex x', so the blur there is the blur at a plane further off, scaled about x' by the
    // ratio of the two defocus distances: exact, and well conditioned.
    let reference = NEAR_FOCUS * scale;
    if defocus.abs() < reference {
        let shifted = reference.copysign(defocus);
        let n_z = im.sensor_normal().z;
        let far = im.with_sensor_distance(im.pose.sensor_distance_mm + (defocus - shifted) / n_z);
        let b = conic_blur(&far, x_img)?;
        let k = defocus / shifted;
        let c_far = far.sensor_to_camera(&Vector2::from(b.center_mm));
        let c = im.camera_to_sensor(&(x_img + (c_far - x_img) * k));
        return Some(BlurEllipse {
            center_mm: [c.x, c.y],
            semi_major_mm: b.semi_major_mm * k,
            semi_minor_mm: b.semi_minor_mm * k,
            angle_rad: b.angle_rad,
        });
    }
    conic_blur(im, x_img)
}

/// The pupil disc pulled back to the sensor through `x_img`, for a defocus far enough from zero
/// that the conic is well conditioned.
fn conic_blur(im: &Imaging, x_img: &Vector3<f64>) -> Option<BlurEllipse> {
    let rho = 0.5 * im.lens.exit_pupil_diameter_mm();
    let h = sensor_to_pupil(im, x_img);
    // Pupil disc a^2 + b^2 - rho^2 = 0, pulled back to the sensor: Q = H^T C H.
    let c = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -rho * rho));
    let q = h.transpose() * c * h;
    ellipse_from_conic(&q)
}

/// Centre, semi-axes and orientation of the ellipse `[u v 1] Q [u v 1]^T = 0` (the 2 x 2
/// eigenproblem in closed form: this runs for every grid point of a volume plan).
fn ellipse_from_conic(q: &Matrix3<f64>) -> Option<BlurEllipse> {
    let a = q[(0, 0)];
    let b = 0.5 * (q[(0, 1)] + q[(1, 0)]);
    let c = q[(1, 1)];
    let q2 = Matrix2::new(a, b, b, c);
    let lin = Vector2::new(0.5 * (q[(0, 2)] + q[(2, 0)]), 0.5 * (q[(1, 2)] + q[(2, 1)]));
    let center = -(q2.try_inverse()? * lin);
    let k = -(q[(2, 2)] + lin.dot(&center));
    let mean = 0.5 * (a + c);
    let half_diff = 0.5 * (a - c);
    let root = half_diff.hypot(b);
    // Eigenvalues mean +- root; the axis of eigenvalue `mean + root` is at 0.5 atan2(2b, a - c).
    let (l_plus, l_minus) = (mean + root, mean - root);
    let (s_plus, s_minus) = (k / l_plus, k / l_minus);
    if !(s_plus > 0.0 && s_minus > 0.0) {
        return None;
    }
    let theta_plus = 0.5 * (2.0 * b).atan2(a - c);
    // The larger semi-axis belongs to the eigenvalue of smaller magnitude.
    let (major, minor, angle) = if s_plus >= s_minus {
        (s_plus.sqrt(), s_minus.sqrt(), theta_plus)
    } else {
        (
            s_minus.sqrt(),
            s_plus.sqrt(),
            theta_plus + std::f64::consts::FRAC_PI_2,
        )
    };
    let mut angle = angle;
    if angle > std::f64::consts::FRAC_PI_2 {
        angle -= std::f64::consts::PI;
    } else if angle <= -std::f64::consts::FRAC_PI_2 {
        angle += std::f64::consts::PI;
    }
    Some(BlurEllipse {
        center_mm: [center.x, center.y],
        semi_major_mm: major,
        semi_minor_mm: minor,
        angle_rad: angle,
    })
}

/// The blur diameter of `x` (mm on the sensor), `f64::INFINITY` where there is no ellipse.
pub fn blur_diameter_mm(im: &Imaging, x: &Vector3<f64>) -> f64 {
    blur_spot(im, x).map_or(f64::INFINITY, |b| b.diameter_mm())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::{Lens, Pose};

    #[test]
    fn untilted_blur_is_a_circle_of_the_textbook_size() {
        // Fronto-parallel, sensor at the image of 1 m; a point at 1.2 m blurs into a circle of
        // diameter D' |z'_s - z'| / (z' - z'_E') from similar triangles.
        let lens = Lens {
            focal_length_mm: 50.0,
            pupil_magnification: 1.0,
            entrance_pupil_mm: 0.0,
            exit_pupil_mm: 0.0,
            f_number: 2.0,
        };
        let z_img = 1.0 / (1.0 / 50.0 - 1.0 / 1000.0);
        let im = Imaging::new(&lens, &Pose::fronto_parallel(z_img)).unwrap();
        let x = Vector3::new(0.0, 0.0, -1200.0);
        let zp = im.conjugate(&x).unwrap().z;
        let b = blur_spot(&im, &x).unwrap();
        let expected = 25.0 * (z_img - zp).abs() / zp;
        assert!((b.diameter_mm() - expected).abs() < 1e-12);
        assert!((b.semi_major_mm - b.semi_minor_mm).abs() < 1e-12);
        assert!(b.center_mm[0].abs() < 1e-12 && b.center_mm[1].abs() < 1e-12);
        // A point on the plane of sharp focus has no blur.
        let sharp = blur_spot(&im, &Vector3::new(10.0, 5.0, -1000.0)).unwrap();
        assert!(sharp.diameter_mm() < 1e-9);
    }

    #[test]
    fn the_blur_shrinks_continuously_to_zero_at_focus() {
        // A tilted, swung pose: the ellipse is elongated and off centre. Moving the sensor by d
        // scales the blur by d exactly (the sections are similar about the conjugate), from
        // millimetres of defocus down to 1e-13 mm, where the conic on its own has no precision.
        let lens = crate::bench::iris_lens();
        let pose = crate::bench::tilted_pose();
        let x = Vector3::new(40.0, -30.0, -1900.0);
        let im0 = Imaging::new(&lens, &pose).unwrap();
        let xi = im0.conjugate(&x).unwrap();
        let n = im0.sensor_normal();
        // The blur with the sensor placed about d mm from the conjugate, and the defocus that
        // placement really has (the sensor distance itself rounds at 1e-14 mm).
        let at = |d: f64| {
            let im = im0.with_sensor_distance((n.dot(&xi) - d) / n.z);
            let b = blur_of_image_point(&im, &xi).unwrap();
            (b, im.sensor_plane().signed_distance(&xi))
        };
        let (reference, d_ref) = at(1.0);
        for d in [0.3, 1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12, -1e-10, -1e-4] {
            let (b, d) = at(d);
            let ratio = b.diameter_mm() * d_ref.abs() / (reference.diameter_mm() * d.abs());
            assert!((ratio - 1.0).abs() < 1e-6, "defocus {d}: ratio {ratio}");
            assert!(
                (b.semi_minor_mm / b.semi_major_mm
                    - reference.semi_minor_mm / reference.semi_major_mm)
                    .abs()
                    < 1e-6
            );
        }
        // Its centre tends to where the conjugate's chief ray meets the sensor.
        let c = at(1e-12).0.center_mm;
        let chief = im0
            .with_sensor_distance(n.dot(&xi) / n.z)
            .camera_to_sensor(&xi);
        assert!((c[0] - chief.x).abs() < 1e-6 && (c[1] - chief.y).abs() < 1e-6);
    }
}
