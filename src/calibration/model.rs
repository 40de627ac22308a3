//! Seed 001's pupil-centric, non-frontal camera model (Kumar & Ahuja, Eq. 4-11) in OPTICS.md's
//! frames, with the rig's motor axes inside it: where a point of a calibration board lands on
//! the sensor, in pixels, for a stage pose the stage reports.
//!
//! The unknowns ([`Param`]) are what a real rig gets wrong against its config:
//!
//! * each axis's zero: the true lens tilt is the reported one plus `axis_zero.lens_tilt`, and so
//!   for the lens swing, the sensor tilt and the sensor distance;
//! * the sensor's orientation at axis zero, `R_0 = R(tilt, swing) Rz(roll)` (OPTICS.md's
//!   `R(beta_x, beta_y)`, and a roll about the sensor's normal), so that at reported axes
//!   `(b_x, b_y)` the sensor turns as `R_i = Rx(b_x + z_x) Ry(b_y) Rx(-z_x) R_0`: the swing axis is
//!   carried by the tilt axis, whose zero `z_x` is the sensor tilt's zero. The sensor swing's own
//!   zero is not separable from the mount (`Ry(z_y)` sits between the swing axis and the mount's
//!   own rotation, and any three rotations there are one): it is part of `R_0`;
//! * the pixel on the sensor pivot (`pivot_px`, the centre of distortion of seed 001) and the
//!   column pitch's ratio to the row pitch minus one (`s_x` free, `s_y` known, as in the seed);
//! * where the entrance pupil truly is along the lens axis (`entrance_pupil_mm`, d_e; the exit
//!   pupil and the principal planes move with it: the lens sits on its mount a little off);
//! * the moving entrance pupil's `eps1`, `eps2` (seed 001 Eq. 5).
//!
//! The chief ray of a point `x` ({C}, mm), in the lens frame {L} (`X = R_l^T x`): its field
//! angle theta solves `z_l sin theta - rho cos theta - (theta - sin theta)(eps1 + eps2 theta^2) = 0`
//! (`z_l = d_e - X_z`, the point's distance in front of E; `rho` its distance from the axis);
//! it crosses the axis `sigma(theta) = (theta / sin theta - 1)(eps1 + eps2 theta^2)` in front of
//! E (Eq. 5), meets the front principal plane H at height `q = rho (a_n + sigma) / (z_l - sigma)`
//! (Eq. 6, `a_n = z_H - d_e`), leaves H' at the same height (q2 = q1) and goes on from the exit
//! pupil E' through it (Eq. 7-8): image-side slope `-q / (z_H' - d'_e)` in the direction away
//! from the axis. With eps = 0 this is Eq. 3.27's chief ray. The ray meets the sensor plane
//! (`n_i . x = n_i . (0, 0, z'_o)`), and {I} (mm) becomes pixels by the pitch and `pivot_px`.
//!
//! Everything is generic over [`Real`], so the same code gives the Jacobian on jets. The field
//! angle is found by Newton on the values, then one Newton step on the jets carries the
//! derivatives (the implicit function theorem: `d theta = -dF / F_theta` at the root).

use super::jet::Real;
use crate::optics::{Lens, Pose, SensorGrid};
use nalgebra::{Matrix3, Vector3};

/// The rig's unknowns, in the order of the parameter vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Param {
    LensTiltZero = 0,
    LensSwingZero,
    SensorTiltZero,
    SensorTilt,
    SensorSwing,
    SensorRoll,
    SensorDistanceZero,
    PixelAspect,
    PivotU,
    PivotV,
    EntrancePupil,
    Eps1,
    Eps2,
    /// The classical model's (Brown-Conrady, as OpenCV's) radial and decentering distortion on
    /// the sensor, in normalised coordinates about the pivot pixel: held at 0 by the
    /// pupil-centric models, which explain distortion by the pupil instead.
    K1,
    K2,
    P1,
    P2,
}

/// How many rig parameters there are.
pub const RIG_PARAMS: usize = 17;

impl Param {
    pub const ALL: [Param; RIG_PARAMS] = [
        Param::LensTiltZero,
        Param::LensSwingZero,
        Param::SensorTiltZero,
        Param::SensorTilt,
        Param::SensorSwing,
        Param::SensorRoll,
        Param::SensorDistanceZero,
        Param::PixelAspect,
        Param::PivotU,
        Param::PivotV,
        Param::EntrancePupil,
        Param::Eps1,
        Param::Eps2,
        Param::K1,
        Param::K2,
        Param::P1,
        Param::P2,
    ];

    pub fn index(self) -> usize {
        self as usize
    }

    /// The name in a calibration's `parameters` and `std` (the simulator's truth fields).
    pub fn name(self) -> &'static str {
        match self {
            Param::LensTiltZero => "axis_zero.lens_tilt_deg",
            Param::LensSwingZero => "axis_zero.lens_swing_deg",
            Param::SensorTiltZero => "axis_zero.sensor_tilt_deg",
            Param::SensorTilt => "sensor_tilt_deg",
            Param::SensorSwing => "sensor_swing_deg",
            Param::SensorRoll => "sensor_roll_deg",
            Param::SensorDistanceZero => "axis_zero.sensor_distance_mm",
            Param::PixelAspect => "pixel_aspect",
            Param::PivotU => "pivot_px[0]",
            Param::PivotV => "pivot_px[1]",
            Param::EntrancePupil => "entrance_pupil_mm",
            Param::Eps1 => "eps1_mm",
            Param::Eps2 => "eps2_mm",
            Param::K1 => "k1",
            Param::K2 => "k2",
            Param::P1 => "p1",
            Param::P2 => "p2",
        }
    }

    /// Whether the parameter is an angle (radians inside, degrees outside).
    pub fn is_angle(self) -> bool {
        matches!(
            self,
            Param::LensTiltZero
                | Param::LensSwingZero
                | Param::SensorTiltZero
                | Param::SensorTilt
                | Param::SensorSwing
                | Param::SensorRoll
        )
    }

    /// The value as reported (degrees for angles).
    pub fn external(self, internal: f64) -> f64 {
        if self.is_angle() {
            internal.to_degrees()
        } else {
            internal
        }
    }
}

/// Which camera a fit models: the rows of seed 001's Table 1 that differ in what they hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraModel {
    /// Category 1 (Heikkila, Zhang: OpenCV's `calibrateCamera`): a thin lens, one centre of
    /// projection on the lens axis (where `entrance_pupil_mm` puts it), the sensor square to the
    /// lens at axis zero, and Brown-Conrady radial (k1, k2) and decentering (p1, p2) distortion
    /// on the sensor, about the pivot pixel, in coordinates normalised by the pupil-to-sensor
    /// distance. For comparison only: the daemon's optics are pupil-centric.
    Classical,
    /// Pupil-centric imaging with a point entrance pupil (eps1 = eps2 = 0), non-frontal sensor.
    FixedPupil,
    /// Seed 001's model: the entrance pupil moves with the field angle (Eq. 5), non-frontal
    /// sensor, no distortion terms.
    MovingPupil,
}

impl CameraModel {
    /// Whether the model has the parameter `p` (the others it holds at 0).
    pub fn has(self, p: Param) -> bool {
        match p {
            Param::Eps1 | Param::Eps2 => self == CameraModel::MovingPupil,
            Param::K1 | Param::K2 | Param::P1 | Param::P2 => self == CameraModel::Classical,
            Param::SensorTilt | Param::SensorSwing => self != CameraModel::Classical,
            _ => true,
        }
    }
}

/// What calibration takes as known: the nominal lens (f, m_p, the pupils' spacing) and the
/// sensor's pixel grid (the row pitch sets the scale).
#[derive(Debug, Clone, Copy)]
pub struct Nominal {
    pub lens: Lens,
    pub sensor: SensorGrid,
}

impl Nominal {
    /// The rig parameters a config describes: every zero at zero, the sensor square, the pivot
    /// where the grid says, the lens's pupil where its profile says, no pupil motion.
    pub fn initial(&self) -> [f64; RIG_PARAMS] {
        let mut p = [0.0; RIG_PARAMS];
        let pivot = self.sensor.pivot();
        p[Param::PivotU.index()] = pivot.x;
        p[Param::PivotV.index()] = pivot.y;
        p[Param::EntrancePupil.index()] = self.lens.entrance_pupil_mm;
        p
    }

    /// `z_H' - z_E'`: a ray from E' with slope s crosses H' at `c s` (OPTICS.md `f(m_p - 1)`).
    fn rear_gap(&self) -> f64 {
        self.lens.focal_length_mm * (self.lens.pupil_magnification - 1.0)
    }

    /// `a_n = z_H - z_E = f(1 - 1/m_p)`.
    fn front_gap(&self) -> f64 {
        self.lens.focal_length_mm * (1.0 - 1.0 / self.lens.pupil_magnification)
    }

    /// Whether the lens can carry a moving pupil: seed 001's construction needs the pupils off
    /// the principal planes (m_p != 1), or every chief ray crosses them on the axis.
    pub fn supports_pupil_motion(&self) -> bool {
        self.rear_gap().abs() > 1e-6 * self.lens.focal_length_mm
    }
}

pub type V3<T> = [T; 3];
pub type M3<T> = [[T; 3]; 3];

// Written out, not with `array::map`: on jets (a few hundred bytes each) the closures' copies
// were most of the solver's time.
fn mv<T: Real>(m: &M3<T>, v: &V3<T>) -> V3<T> {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

fn mtv<T: Real>(m: &M3<T>, v: &V3<T>) -> V3<T> {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

pub(crate) fn mm<T: Real>(a: &M3<T>, b: &M3<T>) -> M3<T> {
    let mut r = [[T::cst(0.0); 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    r
}

fn dot<T: Real>(a: &V3<T>, b: &V3<T>) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn rx<T: Real>(a: T) -> M3<T> {
    let (s, c) = (a.sin(), a.cos());
    let (o, z) = (T::cst(1.0), T::cst(0.0));
    [[o, z, z], [z, c, -s], [z, s, c]]
}

fn ry<T: Real>(a: T) -> M3<T> {
    let (s, c) = (a.sin(), a.cos());
    let (o, z) = (T::cst(1.0), T::cst(0.0));
    [[c, z, s], [z, o, z], [-s, z, c]]
}

fn rz<T: Real>(a: T) -> M3<T> {
    let (s, c) = (a.sin(), a.cos());
    let (o, z) = (T::cst(1.0), T::cst(0.0));
    [[c, -s, z], [s, c, z], [z, z, o]]
}

/// `Exp([w]x)`, the rotation by `|w|` about `w`; by its series near 0, where the jets are
/// evaluated (a pose's update is 0 there) and Rodrigues' form divides by zero.
pub fn exp_so3<T: Real>(w: &V3<T>) -> M3<T> {
    let t2 = dot(w, w);
    let k = [
        [T::cst(0.0), -w[2], w[1]],
        [w[2], T::cst(0.0), -w[0]],
        [-w[1], w[0], T::cst(0.0)],
    ];
    let k2 = mm(&k, &k);
    let (a, b) = if t2.re() < 1e-12 {
        (T::cst(1.0) - t2 / 6.0, T::cst(0.5) - t2 / 24.0)
    } else {
        let t = t2.sqrt();
        (t.sin() / t, (T::cst(1.0) - t.cos()) / t2)
    };
    let mut r = [[T::cst(0.0); 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let id = if i == j { 1.0 } else { 0.0 };
            r[i][j] = k[i][j] * a + k2[i][j] * b + id;
        }
    }
    r
}

pub fn to_m3<T: Real>(m: &Matrix3<f64>) -> M3<T> {
    [0, 1, 2].map(|r| [0, 1, 2].map(|c| T::cst(m[(r, c)])))
}

pub fn from_m3(m: &M3<f64>) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| m[r][c])
}

/// `theta - sin theta`, by its series below 0.1 rad (where the difference loses its digits).
fn versine_gap<T: Real>(t: T) -> T {
    if t.re().abs() < 0.1 {
        let t2 = t * t;
        // t^3/6 - t^5/120 + t^7/5040 - t^9/362880 + t^11/39916800
        t * t2
            * (T::cst(1.0 / 6.0)
                - t2 * (T::cst(1.0 / 120.0)
                    - t2 * (T::cst(1.0 / 5040.0)
                        - t2 * (T::cst(1.0 / 362880.0) - t2 / 39916800.0))))
    } else {
        t - t.sin()
    }
}

/// `1 - cos theta`, by its series below 0.1 rad.
fn one_minus_cos(t: f64) -> f64 {
    if t.abs() < 0.1 {
        let t2 = t * t;
        t2 * (0.5 - t2 * (1.0 / 24.0 - t2 * (1.0 / 720.0 - t2 / 40320.0)))
    } else {
        1.0 - t.cos()
    }
}

/// Seed 001 Eq. 5: `sigma(theta) = (theta / sin theta - 1)(eps1 + eps2 theta^2)` (mm), how far
/// in front of the entrance pupil the chief ray at field angle `theta` crosses the axis.
pub fn sigma<T: Real>(theta: T, eps1: T, eps2: T) -> T {
    let t2 = theta * theta;
    let g = if theta.re().abs() < 0.05 {
        // theta / sin theta - 1 = t^2/6 + 7 t^4/360 + 31 t^6/15120 + 127 t^8/604800
        t2 * (T::cst(1.0 / 6.0)
            + t2 * (T::cst(7.0 / 360.0) + t2 * (T::cst(31.0 / 15120.0) + t2 * (127.0 / 604800.0))))
    } else {
        versine_gap(theta) / theta.sin()
    };
    g * (eps1 + eps2 * t2)
}

/// The field equation's residual `F(theta) = z_l sin theta - rho cos theta - (theta - sin
/// theta)(eps1 + eps2 theta^2)`.
fn field_residual<T: Real>(theta: T, z_l: T, rho: T, eps1: T, eps2: T) -> T {
    z_l * theta.sin() - rho * theta.cos() - versine_gap(theta) * (eps1 + eps2 * theta * theta)
}

/// The field angle of the chief ray of a point `z_l` in front of the entrance pupil and `rho`
/// from the axis (Newton from `atan(rho / z_l)`), or `None` if it does not converge.
pub fn field_angle(z_l: f64, rho: f64, eps1: f64, eps2: f64) -> Option<f64> {
    let mut t = (rho / z_l).atan();
    for _ in 0..60 {
        let f = field_residual(t, z_l, rho, eps1, eps2);
        let df = field_slope(t, z_l, rho, eps1, eps2);
        if !(df.abs() > 0.0) || !df.is_finite() {
            return None;
        }
        let step = f / df;
        t -= step;
        if step.abs() <= 1e-15 * (1.0 + t.abs()) {
            break;
        }
    }
    let f = field_residual(t, z_l, rho, eps1, eps2);
    (t.abs() < std::f64::consts::FRAC_PI_2 && f.abs() <= 1e-9 * (z_l.abs() + rho)).then_some(t)
}

/// dF/dtheta.
fn field_slope(t: f64, z_l: f64, rho: f64, eps1: f64, eps2: f64) -> f64 {
    z_l * t.cos() + rho * t.sin()
        - one_minus_cos(t) * (eps1 + eps2 * t * t)
        - versine_gap(t) * 2.0 * eps2 * t
}

/// A board's pose in {C}: `x = R p + t` for a point `p` of the board's plane (z = 0), mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardPose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

/// What the projection of every point of one view shares: the rig at that view's axes (the
/// lens and sensor rotations, pupils, sensor distance, pixel grid). Computed once per view:
/// on jets the rotations' products were most of the solver's time.
#[derive(Debug, Clone, Copy)]
pub struct ViewRig<T> {
    rl: M3<T>,
    ri: M3<T>,
    d_e: T,
    d_e2: T,
    z_o: T,
    eps: [T; 2],
    pivot: [T; 2],
    pitch_u: T,
    pitch_v: f64,
    /// The classical model's (k1, k2, p1, p2) and its normalising distance (mm); `None` for the
    /// pupil-centric ones.
    brown: Option<([T; 4], T)>,
    a_n: f64,
    c: f64,
    m_p: f64,
    f: f64,
}

/// The rig `rig` (indexed by [`Param`]) at the reported axes `axes`, as `model` images.
pub fn view_rig<T: Real>(
    nominal: &Nominal,
    rig: &[T; RIG_PARAMS],
    axes: &Pose,
    model: CameraModel,
) -> ViewRig<T> {
    let at = |k: Param| rig[k.index()];
    // The lens: R_l = Rx(alpha_x) Ry(alpha_y) at the true angles.
    let rl = mm(
        &rx(at(Param::LensTiltZero) + axes.lens_tilt),
        &ry(at(Param::LensSwingZero) + axes.lens_swing),
    );
    let d_e = at(Param::EntrancePupil);
    // The sensor: R_i = Rx(b_x + z_x) Ry(b_y) Rx(-z_x) R_0, pivot at (0, 0, z'_o).
    let zx = at(Param::SensorTiltZero);
    let r0 = mm(
        &mm(&rx(at(Param::SensorTilt)), &ry(at(Param::SensorSwing))),
        &rz(at(Param::SensorRoll)),
    );
    let ri = mm(
        &mm(&rx(zx + axes.sensor_tilt), &ry(T::cst(axes.sensor_swing))),
        &mm(&rx(-zx), &r0),
    );
    let pitch = nominal.sensor.pitch_mm();
    let z_o = at(Param::SensorDistanceZero) + axes.sensor_distance_mm;
    let view = ViewRig {
        rl,
        ri,
        d_e,
        d_e2: d_e + (nominal.lens.exit_pupil_mm - nominal.lens.entrance_pupil_mm),
        z_o,
        eps: [at(Param::Eps1), at(Param::Eps2)],
        pivot: [at(Param::PivotU), at(Param::PivotV)],
        pitch_u: (at(Param::PixelAspect) + 1.0) * pitch,
        pitch_v: pitch,
        brown: None,
        a_n: nominal.front_gap(),
        c: nominal.rear_gap(),
        m_p: nominal.lens.pupil_magnification,
        f: nominal.lens.focal_length_mm,
    };
    match model {
        // A thin lens: both pupils and principal planes at one point, m_p = 1.
        CameraModel::Classical => ViewRig {
            d_e2: d_e,
            brown: Some((
                [at(Param::K1), at(Param::K2), at(Param::P1), at(Param::P2)],
                z_o - d_e,
            )),
            a_n: 0.0,
            c: 0.0,
            m_p: 1.0,
            ..view
        },
        CameraModel::FixedPupil | CameraModel::MovingPupil => view,
    }
}

/// Brown-Conrady distortion of the sensor point `(x, y)` (mm from the pivot) normalised by `d`:
/// `x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)` and its twin in y, OpenCV's
/// convention.
fn brown_conrady<T: Real>(x: T, y: T, k: &[T; 4], d: T) -> [T; 2] {
    let (xn, yn) = (x / d, y / d);
    let r2 = xn * xn + yn * yn;
    let radial = T::cst(1.0) + r2 * (k[0] + k[1] * r2);
    let two = T::cst(2.0);
    [
        (xn * radial + two * k[2] * xn * yn + k[3] * (r2 + two * xn * xn)) * d,
        (yn * radial + k[2] * (r2 + two * yn * yn) + two * k[3] * xn * yn) * d,
    ]
}

/// The image-side chief ray of the point `x` ({C}, mm): from E' (on the lens axis) toward where
/// the point images, its direction `R_l (k X_x, k X_y, 1)` (lens-frame z component 1, so the
/// ray's parameter is depth along the axis from E'). Seed 001 Eq. 5-8: the object-side chief ray
/// crosses the axis `sigma(theta)` in front of the entrance pupil. `None` behind the lens or
/// beside it beyond the field equation's root.
fn exit_chief_ray<T: Real>(view: &ViewRig<T>, x: &V3<T>) -> Option<(V3<T>, V3<T>)> {
    let rl = &view.rl;
    let xl = mtv(rl, x);
    let z_l = view.d_e - xl[2];
    if !(z_l.re() > 0.0) {
        return None;
    }

    // The chief ray's crossing of the axis (Eq. 5), in front of E by sigma.
    let [eps1, eps2] = view.eps;
    let rho2 = xl[0] * xl[0] + xl[1] * xl[1];
    // (Evaluated at eps = 0 too: sigma is then 0 but its slope in eps is not.)
    let sig = if rho2.re().sqrt() < 1e-9 {
        T::cst(0.0)
    } else {
        let rho = rho2.sqrt();
        let t0 = field_angle(z_l.re(), rho.re(), eps1.re(), eps2.re())?;
        let slope = field_slope(t0, z_l.re(), rho.re(), eps1.re(), eps2.re());
        let theta = T::cst(t0) - field_residual(T::cst(t0), z_l, rho, eps1, eps2) / slope;
        sigma(theta, eps1, eps2)
    };
    // Height on H over the point's offset, then the image-side slope from E' (Eq. 6-8).
    let k = if view.c.abs() > 1e-9 {
        -(sig + view.a_n) / ((z_l - sig) * view.c)
    } else {
        -(T::cst(1.0) / (z_l * view.m_p))
    };
    let dir = mv(rl, &[k * xl[0], k * xl[1], T::cst(1.0)]);
    let origin = [
        rl[0][2] * view.d_e2,
        rl[1][2] * view.d_e2,
        rl[2][2] * view.d_e2,
    ];
    Some((origin, dir))
}

/// How far behind the sensor plane (mm, along its normal; negative: in front of it) the sharp
/// image of the point `x` ({C}, mm) lies. The sharp image is on the point's image-side chief
/// ray (where its image forms, distortion included: the simulator's renderer and a real lens
/// agree) at the depth of the pupil-centric conjugate (OPTICS.md Forward model 2: `X = R_l^T
/// (x - E)`, `k = f m_p / (m_p X_z + f)`, depth `k m_p X_z` along the axis from E'). On a
/// tilted sensor the lateral place matters: the paraxial conjugate of a point 8 deg off the
/// axis of a lens that distorts puts its focus up to 0.08 mm of sensor travel off. Zero where
/// `x` is in focus: what a view taken at a focal sweep's sharpest frame says of the
/// lens-to-sensor distance.
pub fn defocus_in<T: Real>(view: &ViewRig<T>, x: &V3<T>) -> Option<T> {
    let rl = &view.rl;
    let axis = [rl[0][2], rl[1][2], rl[2][2]];
    let xl = mtv(
        rl,
        &[
            x[0] - axis[0] * view.d_e,
            x[1] - axis[1] * view.d_e,
            x[2] - axis[2] * view.d_e,
        ],
    );
    let den = xl[2] * view.m_p + view.f;
    if !(den.re().abs() > 1e-9 * view.f) {
        return None;
    }
    let depth = T::cst(view.f * view.m_p) / den * xl[2] * view.m_p;
    let (origin, dir) = exit_chief_ray(view, x)?;
    let ri = &view.ri;
    let n = [ri[0][2], ri[1][2], ri[2][2]];
    let image = [
        origin[0] + dir[0] * depth,
        origin[1] + dir[1] * depth,
        origin[2] + dir[2] * depth - view.z_o,
    ];
    Some(dot(&n, &image))
}

/// Where the board point `p` (board frame, mm) of a board at `R_b p + t_b` ({C}) lands on the
/// sensor, in pixels (u along the rows, v down the columns, OPTICS.md's pixel convention), for
/// the rig `rig` (indexed by [`Param`]) at the reported axes `axes` as `model` images. `None`
/// where the point is behind the lens, beside it beyond the field equation's root, or its ray
/// misses the sensor.
pub fn project<T: Real>(
    nominal: &Nominal,
    rig: &[T; RIG_PARAMS],
    axes: &Pose,
    model: CameraModel,
    board_rotation: &M3<T>,
    board_translation: &V3<T>,
    p: &[f64; 3],
) -> Option<[T; 2]> {
    project_in(
        &view_rig(nominal, rig, axes, model),
        board_rotation,
        board_translation,
        p,
    )
}

/// [`project`] with the view's rig computed once.
pub fn project_in<T: Real>(
    view: &ViewRig<T>,
    board_rotation: &M3<T>,
    board_translation: &V3<T>,
    p: &[f64; 3],
) -> Option<[T; 2]> {
    let pb = [T::cst(p[0]), T::cst(p[1]), T::cst(p[2])];
    let rp = mv(board_rotation, &pb);
    let x = [
        rp[0] + board_translation[0],
        rp[1] + board_translation[1],
        rp[2] + board_translation[2],
    ];
    let (origin, dir) = exit_chief_ray(view, &x)?;

    // The sensor plane through (0, 0, z'_o), normal R_i e_z.
    let ri = &view.ri;
    let n = [ri[0][2], ri[1][2], ri[2][2]];
    let den = dot(&n, &dir);
    if !(den.re().abs() > 1e-12) {
        return None;
    }
    let to_pivot = [-origin[0], -origin[1], view.z_o - origin[2]];
    let t = dot(&n, &to_pivot) / den;
    if !(t.re() > 0.0) {
        return None;
    }
    let hit = [
        origin[0] + dir[0] * t,
        origin[1] + dir[1] * t,
        origin[2] + dir[2] * t - view.z_o,
    ];
    let mut local = mtv(ri, &hit);
    if let Some((k, d)) = &view.brown {
        [local[0], local[1]] = brown_conrady(local[0], local[1], k, *d);
    }
    Some([
        view.pivot[0] + local[0] / view.pitch_u,
        view.pivot[1] + local[1] / view.pitch_v,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::jet::Jet;

    fn nominal() -> Nominal {
        Nominal {
            lens: Lens {
                focal_length_mm: 150.0,
                pupil_magnification: 0.85,
                entrance_pupil_mm: -5.0,
                exit_pupil_mm: 20.0,
                f_number: 4.0,
            },
            sensor: SensorGrid {
                pixel_pitch_um: 3.45,
                width_px: 1280,
                height_px: 1024,
                pivot_px: None,
            },
        }
    }

    /// The jets' Jacobian of a pixel against central differences, in every rig parameter and
    /// the board's pose, at a rig with every parameter away from zero, for every model.
    #[test]
    fn the_jacobian_is_the_derivative() {
        for model in [
            CameraModel::Classical,
            CameraModel::FixedPupil,
            CameraModel::MovingPupil,
        ] {
            jacobian_is_the_derivative(model);
        }
    }

    fn jacobian_is_the_derivative(model: CameraModel) {
        const N: usize = RIG_PARAMS + 6;
        let nom = nominal();
        let mut rig = nom.initial();
        let values = [
            0.004, -0.003, 0.005, 0.01, -0.008, 0.003, 0.3, 1e-3, 3.0, -2.0, 0.8, -700.0, 300.0,
            -0.3, 0.2, 2e-3, -1e-3,
        ];
        for (k, v) in values.iter().enumerate() {
            rig[k] += v;
        }
        let axes = Pose {
            lens_tilt: 0.05,
            lens_swing: -0.04,
            sensor_tilt: 0.1,
            sensor_swing: -0.07,
            sensor_distance_mm: 162.0,
        };
        let rb = crate::optics::frames::rotation(0.3, -0.2);
        let tb = Vector3::new(-120.0, 90.0, -2000.0);
        let p = [4.5, -6.0, 0.0];
        let b = RIG_PARAMS;
        let eval = |x: &[f64; N]| -> [f64; 2] {
            let r: [f64; RIG_PARAMS] = std::array::from_fn(|k| x[k]);
            let w = [x[b], x[b + 1], x[b + 2]];
            let rot = mm(&to_m3(&rb), &exp_so3(&w));
            let t = [tb.x + x[b + 3], tb.y + x[b + 4], tb.z + x[b + 5]];
            project(&nom, &r, &axes, model, &rot, &t, &p).unwrap()
        };
        let mut x0 = [0.0; N];
        x0[..RIG_PARAMS].copy_from_slice(&rig);
        let jets: [Jet<N>; N] = std::array::from_fn(|k| Jet::var(x0[k], k));
        let r: [Jet<N>; RIG_PARAMS] = std::array::from_fn(|k| jets[k]);
        let w = [jets[b], jets[b + 1], jets[b + 2]];
        let rot = mm(&to_m3(&rb), &exp_so3(&w));
        let t = [jets[b + 3] + tb.x, jets[b + 4] + tb.y, jets[b + 5] + tb.z];
        let q = project(&nom, &r, &axes, model, &rot, &t, &p).unwrap();
        let base = eval(&x0);
        assert!((q[0].v - base[0]).abs() < 1e-9 && (q[1].v - base[1]).abs() < 1e-9);
        for k in 0..N {
            // Steps large enough that the field angle's Newton tolerance is not the difference.
            let h = 1e-4 * (1.0 + x0[k].abs());
            let (mut a, mut b) = (x0, x0);
            a[k] += h;
            b[k] -= h;
            let (fa, fb) = (eval(&a), eval(&b));
            for c in 0..2 {
                let fd = (fa[c] - fb[c]) / (2.0 * h);
                let scale = fd.abs().max(q[c].d[k].abs()).max(1e-3);
                assert!(
                    (q[c].d[k] - fd).abs() < 1e-5 * scale,
                    "{model:?}: d pixel[{c}] / d x[{k}]: jet {} vs differences {fd}",
                    q[c].d[k]
                );
            }
        }
    }

    /// Seed 001's eps (-5.304, 6.474 mm): sigma is negative at small field angles and turns
    /// positive near 0.9 rad (their Fig. 6), and the field angle's Newton solve puts the ray
    /// through the point it was solved for across the field.
    #[test]
    fn sigma_has_seed_001s_shape_and_the_field_angle_converges() {
        let (e1, e2) = (-5.304, 6.474);
        assert!(sigma(0.3, e1, e2) < 0.0 && sigma(0.85, e1, e2) < 0.0);
        assert!(sigma(0.95, e1, e2) > 0.0);
        // At the crossing of the axis the ray from the point at (rho, -z_l) meets it.
        for k in 1..=40 {
            let (z_l, rho) = (50.0, 50.0 * (0.03 * k as f64).tan());
            let t = field_angle(z_l, rho, e1, e2).expect("converges");
            let s = sigma(t, e1, e2);
            // The ray through the crossing at z = -s (in front of E) with slope tan t.
            assert!(
                ((z_l - s) * t.tan() - rho).abs() < 1e-9 * rho.max(1.0),
                "k {k}"
            );
        }
    }
}
