//! The forward model of a lens in a pose: chief-ray image points (seed 000 Eq. 3.27), sharp
//! conjugates, magnification, and the plane maps through the lens (OPTICS.md "Forward model",
//! "Focus").

use super::error::{InvalidInput, Result};
use super::frames::rotation;
use super::lens::Lens;
use super::plane::{Line, Plane};
use super::pose::Pose;
use nalgebra::{Matrix3, Vector2, Vector3};

/// A lens in a pose, with everything the equations need precomputed. Vectors are in {C} unless
/// their name says otherwise.
#[derive(Debug, Clone, Copy)]
pub struct Imaging {
    pub lens: Lens,
    pub pose: Pose,
    /// R_l.
    lens_rotation: Matrix3<f64>,
    /// r = R_l e_z, the lens axis.
    axis: Vector3<f64>,
    /// R_i.
    sensor_rotation: Matrix3<f64>,
    /// n_i = R_i e_z.
    sensor_normal: Vector3<f64>,
    /// R_l M_p R_l^T.
    pupil_map: Matrix3<f64>,
    /// E = d_e r.
    entrance_pupil: Vector3<f64>,
    /// E' = d'_e r.
    exit_pupil: Vector3<f64>,
    /// n_i(3) z'_o: the sensor plane is `n_i . xi = sensor_offset`.
    sensor_offset: f64,
}

impl Imaging {
    /// Validates lens and pose; refuses a sensor plane that does not lie behind the exit pupil.
    pub fn new(lens: &Lens, pose: &Pose) -> Result<Imaging> {
        lens.validate()?;
        pose.validate()?;
        let im = Imaging::new_unchecked(lens, pose);
        if im.sensor_plane().signed_distance(&im.exit_pupil) >= 0.0 {
            return Err(InvalidInput::new(
                "pose.sensor_distance_mm",
                format!(
                    "the sensor plane at {} mm does not lie behind the exit pupil (at {:.3} mm \
                     along the lens axis)",
                    pose.sensor_distance_mm, lens.exit_pupil_mm
                ),
            ));
        }
        Ok(im)
    }

    /// Without validation: for solvers that evaluate many trial poses of an already validated
    /// lens.
    pub fn new_unchecked(lens: &Lens, pose: &Pose) -> Imaging {
        let lens_rotation = rotation(pose.lens_tilt, pose.lens_swing);
        let sensor_rotation = rotation(pose.sensor_tilt, pose.sensor_swing);
        let axis: Vector3<f64> = lens_rotation.column(2).into();
        let sensor_normal: Vector3<f64> = sensor_rotation.column(2).into();
        let m_p = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, lens.pupil_magnification));
        Imaging {
            lens: *lens,
            pose: *pose,
            lens_rotation,
            axis,
            sensor_rotation,
            sensor_normal,
            pupil_map: lens_rotation * m_p * lens_rotation.transpose(),
            entrance_pupil: axis * lens.entrance_pupil_mm,
            exit_pupil: axis * lens.exit_pupil_mm,
            sensor_offset: sensor_normal.z * pose.sensor_distance_mm,
        }
    }

    /// The same lens and orientations with the sensor pivot moved to `z` (mm): no trigonometry,
    /// for sweeps that step the sensor distance.
    pub fn with_sensor_distance(&self, z: f64) -> Imaging {
        let mut out = *self;
        out.pose.sensor_distance_mm = z;
        out.sensor_offset = self.sensor_normal.z * z;
        out
    }

    pub fn lens_axis(&self) -> Vector3<f64> {
        self.axis
    }
    pub fn lens_rotation(&self) -> &Matrix3<f64> {
        &self.lens_rotation
    }
    pub fn sensor_rotation(&self) -> &Matrix3<f64> {
        &self.sensor_rotation
    }
    pub fn sensor_normal(&self) -> Vector3<f64> {
        self.sensor_normal
    }
    pub fn entrance_pupil(&self) -> Vector3<f64> {
        self.entrance_pupil
    }
    pub fn exit_pupil(&self) -> Vector3<f64> {
        self.exit_pupil
    }
    /// H, the front principal point ({C}).
    pub fn front_principal_point(&self) -> Vector3<f64> {
        self.axis * self.lens.front_principal_mm()
    }
    /// H', the rear principal point ({C}).
    pub fn rear_principal_point(&self) -> Vector3<f64> {
        self.axis * self.lens.rear_principal_mm()
    }
    /// t_i = (0, 0, z'_o): the sensor pivot ({C}).
    pub fn sensor_pivot(&self) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, self.pose.sensor_distance_mm)
    }

    /// The sensor plane `n_i . xi = n_i(3) z'_o` (Eq. 3.15, 3.19).
    pub fn sensor_plane(&self) -> Plane {
        Plane {
            normal: self.sensor_normal,
            offset_mm: self.sensor_offset,
        }
    }

    /// A point of {I} (mm) in {C} (Eq. 3.25).
    pub fn sensor_to_camera(&self, p_i: &Vector2<f64>) -> Vector3<f64> {
        self.sensor_pivot() + self.sensor_rotation * Vector3::new(p_i.x, p_i.y, 0.0)
    }

    /// A point of {C} that lies on the sensor, in {I} (Eq. 3.26).
    pub fn camera_to_sensor(&self, x: &Vector3<f64>) -> Vector2<f64> {
        let p = self.sensor_rotation.transpose() * (x - self.sensor_pivot());
        Vector2::new(p.x, p.y)
    }

    /// Seed 000 Eq. 3.27: where the chief ray from world point `x` ({C}) meets the sensor, in
    /// {I} (mm). `None` if the chief ray never reaches the sensor plane.
    pub fn chief_ray_image(&self, x: &Vector3<f64>) -> Option<Vector2<f64>> {
        let v = self.pupil_map * (x - self.entrance_pupil);
        // v points from the exit pupil back towards the object side; the real chief ray runs
        // along -v, so it reaches the sensor (behind E') only when s < 0, i.e. n_i . v < 0.
        let den = self.sensor_normal.dot(&v);
        if !(den < 0.0) {
            return None;
        }
        let s = (self.sensor_offset - self.sensor_normal.dot(&self.exit_pupil)) / den;
        Some(self.camera_to_sensor(&(self.exit_pupil + v * s)))
    }

    /// The chief ray that images onto the sensor point `p_i` ({I}, mm), traced back into object
    /// space: it leaves the entrance pupil E along the returned unit direction ({C}), towards the
    /// object. Inverse of Eq. 3.27: `S - E' = s v` with `v = A (x - E)`, `A = R_l M_p R_l^T`, and
    /// `s < 0` for a real image, so `x = E - mu A^-1 (S - E')`, `mu > 0`.
    pub fn chief_ray_from_sensor(&self, p_i: &Vector2<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let s = self.sensor_to_camera(p_i);
        let m_inv =
            Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 1.0 / self.lens.pupil_magnification));
        let a_inv = self.lens_rotation * m_inv * self.lens_rotation.transpose();
        let d = -(a_inv * (s - self.exit_pupil));
        (self.entrance_pupil, d.normalize())
    }

    /// The sharp (conjugate) image point of `x` ({C}), OPTICS.md Forward model 2. `None` for a
    /// point on the front focal plane (its image is at infinity).
    pub fn conjugate(&self, x: &Vector3<f64>) -> Option<Vector3<f64>> {
        let f = self.lens.focal_length_mm;
        let m_p = self.lens.pupil_magnification;
        let xl = self.lens_rotation.transpose() * (x - self.entrance_pupil);
        let den = m_p * xl.z + f;
        if den.abs() < 1e-300 {
            return None;
        }
        let k = f * m_p / den;
        let y = Vector3::new(k * xl.x, k * xl.y, k * m_p * xl.z);
        Some(self.exit_pupil + self.lens_rotation * y)
    }

    /// Inverse of [`Imaging::conjugate`]: the object point whose sharp image is `x_img` ({C}).
    pub fn inverse_conjugate(&self, x_img: &Vector3<f64>) -> Option<Vector3<f64>> {
        let f = self.lens.focal_length_mm;
        let m_p = self.lens.pupil_magnification;
        let y = self.lens_rotation.transpose() * (x_img - self.exit_pupil);
        let den = m_p - y.z / f;
        if den.abs() < 1e-300 {
            return None;
        }
        let xl = Vector3::new(y.x / den, y.y / den, y.z / (m_p * den));
        Some(self.entrance_pupil + self.lens_rotation * xl)
    }

    /// Transverse magnification `m_t = f m_p / (m_p X_z + f)` for an object point `x` ({C}),
    /// X_z its axial coordinate from the entrance pupil. Negative for a real image.
    pub fn transverse_magnification(&self, x: &Vector3<f64>) -> f64 {
        let f = self.lens.focal_length_mm;
        let m_p = self.lens.pupil_magnification;
        let xz = self.axis.dot(&(x - self.entrance_pupil));
        f * m_p / (m_p * xz + f)
    }

    /// Effective (working) F-number `N_w = N (1 - m_t / m_p)` for an object point `x`.
    pub fn effective_f_number(&self, x: &Vector3<f64>) -> f64 {
        let m_t = self.transverse_magnification(x);
        self.lens.f_number * (1.0 - m_t / self.lens.pupil_magnification)
    }

    /// The image of an object plane (OPTICS.md "Focus"): `c_H = c_o - z_H (n_o . r)`,
    /// `N = n_o + (c_H / f) r`, image plane `N . x' = c_H + z_H' (N . r)`. `None` for the front
    /// focal plane, whose image is at infinity.
    pub fn image_of_plane(&self, object: &Plane) -> Option<Plane> {
        let f = self.lens.focal_length_mm;
        let r = self.axis;
        let c_h = object.offset_mm - self.lens.front_principal_mm() * object.normal.dot(&r);
        let n = object.normal + r * (c_h / f);
        let offset = c_h + self.lens.rear_principal_mm() * n.dot(&r);
        Plane::new(n, offset)
    }

    /// The object plane whose image is `image` (the inverse of [`Imaging::image_of_plane`]).
    /// With the image plane `m . x' = d`: `g = (d - z_H' (m . r)) / f`, `n_o ~ m - g r`,
    /// `c_H = lambda g f`, `c_o = c_H + z_H (n_o . r)`. `None` for the rear focal plane.
    pub fn object_of_plane(&self, image: &Plane) -> Option<Plane> {
        let f = self.lens.focal_length_mm;
        let r = self.axis;
        let m = image.normal;
        let g = (image.offset_mm - self.lens.rear_principal_mm() * m.dot(&r)) / f;
        let u = m - r * g;
        let len = u.norm();
        if len < 1e-15 {
            return None;
        }
        let lambda = if u.z < 0.0 { -1.0 / len } else { 1.0 / len };
        let n_o = u * lambda;
        let c_h = lambda * g * f;
        let c_o = c_h + self.lens.front_principal_mm() * n_o.dot(&r);
        Some(Plane {
            normal: n_o,
            offset_mm: c_o,
        })
    }

    /// The plane of sharp focus: the sensor plane mapped back into object space.
    pub fn plane_of_sharp_focus(&self) -> Option<Plane> {
        self.object_of_plane(&self.sensor_plane())
    }

    /// The front focal plane, perpendicular to r through `(z_H - f) r`.
    pub fn front_focal_plane(&self) -> Plane {
        Plane {
            normal: self.axis,
            offset_mm: self.lens.front_principal_mm() - self.lens.focal_length_mm,
        }
    }

    /// Angle phi between the lens axis and the sensor normal (rad).
    pub fn lens_sensor_angle(&self) -> f64 {
        self.axis.dot(&self.sensor_normal).clamp(-1.0, 1.0).acos()
    }

    /// The hinge line (OPTICS.md "Depth of field"): where the PoSF, the front focal plane and the
    /// plane through H parallel to the sensor meet, at `J = f / sin(phi)` from H. `None` when the
    /// lens and the sensor are parallel (the hinge is at infinity).
    pub fn hinge_line(&self) -> Option<Line> {
        let through_h = Plane::through(&self.front_principal_point(), &self.sensor_normal)?;
        through_h.intersection(&self.front_focal_plane())
    }

    /// J = f / sin(phi), the hinge line's distance from H (mm); infinite when untilted.
    pub fn hinge_distance_mm(&self) -> f64 {
        self.lens.focal_length_mm / self.lens_sensor_angle().sin()
    }

    /// The signed defocus of object points for this pose, as a compact rational map
    /// ([`DefocusMap`]).
    pub fn defocus_map(&self) -> DefocusMap {
        let f = self.lens.focal_length_mm;
        let m_p = self.lens.pupil_magnification;
        let u = self.pupil_map * self.sensor_normal;
        let e = self.entrance_pupil;
        DefocusMap {
            c0: self.sensor_normal.dot(&self.exit_pupil) - self.sensor_offset,
            num: [
                f * m_p * u.x,
                f * m_p * u.y,
                f * m_p * u.z,
                -f * m_p * u.dot(&e),
            ],
            den: [
                m_p * self.axis.x,
                m_p * self.axis.y,
                m_p * self.axis.z,
                f - m_p * self.axis.dot(&e),
            ],
        }
    }

    /// A batched projector for this pose ([`Projector`]).
    pub fn projector(&self) -> Projector {
        Projector::new(self)
    }
}

/// Eq. 3.27 folded into one projective map for a fixed pose, the hot path of previews and
/// coverage. With `v = A (x - E)`, `A = R_l M_p R_l^T`:
/// `I = c + s0 (B x - B E) / (w . x - w . E)`, `B = R_i^T A`, `w = A^T n_i`,
/// `c = R_i^T (E' - t_i)`, `s0 = n_i(3) z'_o - d'_e n_i . r`, which is
/// `I_j = (P_j . [x, 1]) / (q . [x, 1])` for j = x, y: 12 multiply-adds and a division a point.
#[derive(Debug, Clone, Copy)]
pub struct Projector {
    rows: [[f64; 4]; 2],
    den: [f64; 4],
}

impl Projector {
    pub fn new(im: &Imaging) -> Projector {
        let a = im.pupil_map;
        let rt = im.sensor_rotation.transpose();
        let b = rt * a;
        let w = a.transpose() * im.sensor_normal;
        let e = im.entrance_pupil;
        let w0 = -w.dot(&e);
        let be = b * e;
        let c = rt * (im.exit_pupil - im.sensor_pivot());
        let s0 = im.sensor_offset - im.sensor_normal.dot(&im.exit_pupil);
        let mut rows = [[0.0; 4]; 2];
        for (j, row) in rows.iter_mut().enumerate() {
            for k in 0..3 {
                row[k] = c[j] * w[k] + s0 * b[(j, k)];
            }
            row[3] = c[j] * w0 - s0 * be[j];
        }
        Projector {
            rows,
            den: [w.x, w.y, w.z, w0],
        }
    }

    /// Projects one point ({C}, mm) to {I} (mm); NaN where the chief ray misses the sensor
    /// (the denominator is `n_i . A (x - E)`, negative for a ray that reaches it).
    #[inline]
    pub fn project(&self, x: &[f64; 3]) -> [f64; 2] {
        let [p, q] = &self.rows;
        let d = &self.den;
        let den = d[0] * x[0] + d[1] * x[1] + d[2] * x[2] + d[3];
        let inv = if den < 0.0 { 1.0 / den } else { f64::NAN };
        [
            (p[0] * x[0] + p[1] * x[1] + p[2] * x[2] + p[3]) * inv,
            (q[0] * x[0] + q[1] * x[1] + q[2] * x[2] + q[3]) * inv,
        ]
    }

    /// Projects `points` into `out` (same length).
    pub fn project_into(&self, points: &[[f64; 3]], out: &mut [[f64; 2]]) {
        assert_eq!(points.len(), out.len(), "points and out differ in length");
        for (x, o) in points.iter().zip(out.iter_mut()) {
            *o = self.project(x);
        }
    }

    pub fn project_all(&self, points: &[[f64; 3]]) -> Vec<[f64; 2]> {
        points.iter().map(|x| self.project(x)).collect()
    }

    /// The image of the line `p + s d` ({C}) as three affine forms in s: the chief ray of the
    /// point at s meets the sensor at `I_j = num[j](s) / den(s)` ({I}, mm), and reaches it only
    /// where `den(s) < 0`. Each form is `[value at s = 0, slope]`. Because the map is projective,
    /// a region of {I} bounded by lines pulls back to linear conditions on s (see
    /// [`LineImage::within`]).
    pub fn along_line(&self, p: &Vector3<f64>, d: &Vector3<f64>) -> LineImage {
        let form = |row: &[f64; 4]| {
            [
                row[0] * p.x + row[1] * p.y + row[2] * p.z + row[3],
                row[0] * d.x + row[1] * d.y + row[2] * d.z,
            ]
        };
        LineImage {
            num: [form(&self.rows[0]), form(&self.rows[1])],
            den: form(&self.den),
        }
    }
}

/// A line's chief-ray image, from [`Projector::along_line`].
#[derive(Debug, Clone, Copy)]
pub struct LineImage {
    pub num: [[f64; 2]; 2],
    pub den: [f64; 2],
}

impl LineImage {
    /// The interval of s within `[a, b]` whose chief rays reach the sensor inside the rectangle
    /// `lo <= I <= hi` ({I}, mm). With `den(s) < 0`, `lo_j <= num_j / den` is
    /// `num_j - lo_j den <= 0`, and `num_j / den <= hi_j` is `hi_j den - num_j <= 0`: five
    /// half-lines of s (with `den < 0` itself), whose intersection is one interval.
    pub fn within(&self, lo: [f64; 2], hi: [f64; 2], a: f64, b: f64) -> Option<(f64, f64)> {
        let (mut s0, mut s1) = (a, b);
        // `c0 + c1 s <= 0` (strictly `< 0` for the denominator, which only matters at a point).
        let mut keep = |c0: f64, c1: f64| {
            if c1 > 0.0 {
                s1 = s1.min(-c0 / c1);
            } else if c1 < 0.0 {
                s0 = s0.max(-c0 / c1);
            } else if c0 > 0.0 {
                s1 = f64::NEG_INFINITY;
            }
        };
        keep(self.den[0], self.den[1]);
        for j in 0..2 {
            let [n0, n1] = self.num[j];
            let [d0, d1] = self.den;
            keep(n0 - lo[j] * d0, n1 - lo[j] * d1);
            keep(hi[j] * d0 - n0, hi[j] * d1 - n1);
        }
        (s0 <= s1).then_some((s0, s1))
    }
}

/// Signed distance of the conjugate of `x` from the sensor plane (mm, image side, along n_i):
/// with `x' = E' + k A (x - E)` and `k = f m_p / (m_p r.(x - E) + f)`,
/// `n_i . x' - n_i(3) z'_o = c0 + f m_p (A n_i).(x - E) / (m_p r.(x - E) + f)`. Zero where `x` is
/// sharp; the sign says on which side of the sensor its image lies. Used to bracket in-focus
/// settings of sweeps for many points at once.
#[derive(Debug, Clone, Copy)]
pub struct DefocusMap {
    c0: f64,
    num: [f64; 4],
    den: [f64; 4],
}

impl DefocusMap {
    #[inline]
    pub fn eval(&self, x: &Vector3<f64>) -> f64 {
        let n = &self.num;
        let d = &self.den;
        let den = d[0] * x.x + d[1] * x.y + d[2] * x.z + d[3];
        self.c0 + (n[0] * x.x + n[1] * x.y + n[2] * x.z + n[3]) / den
    }
}

/// The textbook form of Eq. 3.27, evaluated from the lens and the pose for every point: rotation
/// matrices built, multiplied and applied per point. It is the baseline that the batched
/// [`Projector`] is benchmarked against, and a second implementation the tests compare it to.
pub fn chief_ray_image_naive(lens: &Lens, pose: &Pose, x: &[f64; 3]) -> Option<[f64; 2]> {
    let r_l = rotation(pose.lens_tilt, pose.lens_swing);
    let r_i = rotation(pose.sensor_tilt, pose.sensor_swing);
    let r3: Vector3<f64> = r_l.column(2).into();
    let n_i: Vector3<f64> = r_i.column(2).into();
    let m_p = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, lens.pupil_magnification));
    let t_i = Vector3::new(0.0, 0.0, pose.sensor_distance_mm);
    let d = Vector3::from(*x) - r3 * lens.entrance_pupil_mm;
    let a = r_l * m_p * r_l.transpose();
    let den = n_i.dot(&(a * d));
    if !(den < 0.0) {
        return None;
    }
    let num = n_i.z * pose.sensor_distance_mm - lens.exit_pupil_mm * n_i.dot(&r3);
    let p =
        r_i.transpose() * (r3 * lens.exit_pupil_mm - t_i) + r_i.transpose() * a * d * (num / den);
    Some([p.x, p.y])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> Lens {
        Lens {
            focal_length_mm: 50.0,
            pupil_magnification: 1.7,
            entrance_pupil_mm: -8.0,
            exit_pupil_mm: 12.0,
            f_number: 2.8,
        }
    }

    fn pose() -> Pose {
        Pose {
            lens_tilt: 0.12,
            lens_swing: -0.07,
            sensor_tilt: -0.2,
            sensor_swing: 0.15,
            sensor_distance_mm: 80.0,
        }
    }

    #[test]
    fn conjugate_round_trips() {
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let x = Vector3::new(30.0, -20.0, -700.0);
        let xi = im.conjugate(&x).unwrap();
        let back = im.inverse_conjugate(&xi).unwrap();
        assert!((back - x).norm() < 1e-9, "{back} vs {x}");
    }

    #[test]
    fn chief_ray_passes_through_the_conjugate() {
        // The conjugate lies on the chief ray, so a sensor through the conjugate sees the chief
        // ray image point exactly there.
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let x = Vector3::new(30.0, -20.0, -700.0);
        let xi = im.conjugate(&x).unwrap();
        let v = im.pupil_map * (x - im.entrance_pupil);
        let dir = (xi - im.exit_pupil).normalize();
        assert!(dir.cross(&v.normalize()).norm() < 1e-12);
        // ... and on its forward part: the real image lies behind the exit pupil.
        assert!(dir.dot(&im.lens_axis()) > 0.0);
    }

    #[test]
    fn batched_projection_matches_naive_and_eq_3_27() {
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let pr = im.projector();
        for x in [
            [0.0, 0.0, -500.0],
            [40.0, -25.0, -900.0],
            [-100.0, 80.0, -300.0],
        ] {
            let a = pr.project(&x);
            let b = chief_ray_image_naive(&im.lens, &im.pose, &x).unwrap();
            let c = im.chief_ray_image(&Vector3::from(x)).unwrap();
            assert!((a[0] - b[0]).abs() < 1e-10 && (a[1] - b[1]).abs() < 1e-10);
            assert!((a[0] - c.x).abs() < 1e-10 && (a[1] - c.y).abs() < 1e-10);
        }
    }

    #[test]
    fn plane_maps_agree_with_point_maps() {
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let obj = Plane::new(Vector3::new(0.1, -0.3, 1.0), -650.0).unwrap();
        let img = im.image_of_plane(&obj).unwrap();
        let (u, v) = obj.basis();
        let c = obj.project(&Vector3::zeros());
        for (a, b) in [(0.0, 0.0), (100.0, 0.0), (0.0, -80.0), (60.0, 50.0)] {
            let x = c + u * a + v * b;
            let xi = im.conjugate(&x).unwrap();
            assert!(img.signed_distance(&xi).abs() < 1e-9);
        }
        let back = im.object_of_plane(&img).unwrap();
        assert!((back.normal - obj.normal).norm() < 1e-12);
        assert!((back.offset_mm - obj.offset_mm).abs() < 1e-9);
    }

    #[test]
    fn posf_points_image_onto_the_sensor() {
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let posf = im.plane_of_sharp_focus().unwrap();
        let (u, v) = posf.basis();
        let c = posf.project(&Vector3::new(0.0, 0.0, -600.0));
        for (a, b) in [(0.0, 0.0), (50.0, 10.0), (-30.0, 70.0)] {
            let xi = im.conjugate(&(c + u * a + v * b)).unwrap();
            assert!(im.sensor_plane().signed_distance(&xi).abs() < 1e-9);
        }
    }

    #[test]
    fn hinge_line_is_on_the_posf_at_distance_j() {
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let hinge = im.hinge_line().unwrap();
        let posf = im.plane_of_sharp_focus().unwrap();
        let p = Vector3::from(hinge.point_mm);
        let d = Vector3::from(hinge.direction);
        for t in [-200.0, 0.0, 300.0] {
            assert!(posf.signed_distance(&(p + d * t)).abs() < 1e-8);
        }
        // Distance from H to the line equals f / sin(phi).
        let h = im.front_principal_point();
        let w = h - p;
        let dist = (w - d * w.dot(&d)).norm();
        assert!((dist - im.hinge_distance_mm()).abs() < 1e-8, "{dist}");
    }

    #[test]
    fn defocus_map_is_the_conjugate_distance_from_the_sensor() {
        let im = Imaging::new(&lens(), &pose()).unwrap();
        let map = im.defocus_map();
        for x in [
            Vector3::new(30.0, -20.0, -700.0),
            Vector3::new(-90.0, 40.0, -300.0),
        ] {
            let expected = im
                .sensor_plane()
                .signed_distance(&im.conjugate(&x).unwrap());
            assert!(
                (map.eval(&x) - expected).abs() < 1e-9,
                "{} vs {expected}",
                map.eval(&x)
            );
        }
    }

    #[test]
    fn sensor_in_front_of_exit_pupil_is_rejected() {
        let e = Imaging::new(&lens(), &Pose::fronto_parallel(5.0)).unwrap_err();
        assert_eq!(e.field, "pose.sensor_distance_mm");
    }
}
