//! The linear start (seed 001 starts the same way, from a fixed pupil): each board's pose from
//! the homography between the board and the nominal rig's back-projected rays (Zhang's
//! decomposition), with the rig as its config says.

use super::model::{BoardPose, Nominal};
use crate::optics::Pose;
use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector2, Vector3};

/// Normalised pinhole coordinates of a pixel's chief ray through the nominal rig at `axes`
/// (a camera at the entrance pupil looking along -z of {L}, turned half a turn about y so that
/// it is right-handed with +z toward the object).
fn normalised_ray(nominal: &Nominal, axes: &Pose, px: &[f64; 2]) -> Option<Vector2<f64>> {
    let lens = &nominal.lens;
    let rl = crate::optics::frames::rotation(axes.lens_tilt, axes.lens_swing);
    let ri = crate::optics::frames::rotation(axes.sensor_tilt, axes.sensor_swing);
    let mm = nominal.sensor.px_to_mm(&Vector2::new(px[0], px[1]));
    let p = Vector3::new(0.0, 0.0, axes.sensor_distance_mm) + ri * Vector3::new(mm.x, mm.y, 0.0);
    let w = rl.transpose() * (p - rl * Vector3::new(0.0, 0.0, lens.exit_pupil_mm));
    if !(w.z > 0.0) {
        return None;
    }
    // Image slope s = -X_xy / (m_p z_l) (Eq. 3.27 with eps = 0), so X_xy / z_l = -m_p s; the
    // turned camera's x is -X_x.
    let m_p = lens.pupil_magnification;
    Some(Vector2::new(m_p * w.x / w.z, -m_p * w.y / w.z))
}

/// Hartley's normalisation: centroid to 0, mean distance sqrt 2.
fn normaliser(points: &[Vector2<f64>]) -> Matrix3<f64> {
    let n = points.len() as f64;
    let c = points.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let d = points.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    let s = if d > 0.0 {
        std::f64::consts::SQRT_2 / d
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// The homography `H` with `b ~ H a` (DLT on normalised points).
fn homography(a: &[Vector2<f64>], b: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    let (ta, tb) = (normaliser(a), normaliser(b));
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (p, q) in a.iter().zip(b) {
        let p = ta * Vector3::new(p.x, p.y, 1.0);
        let q = tb * Vector3::new(q.x, q.y, 1.0);
        let rows = [
            [
                0.0,
                0.0,
                0.0,
                -p.x,
                -p.y,
                -p.z,
                q.y * p.x,
                q.y * p.y,
                q.y * p.z,
            ],
            [
                p.x,
                p.y,
                p.z,
                0.0,
                0.0,
                0.0,
                -q.x * p.x,
                -q.x * p.y,
                -q.x * p.z,
            ],
        ];
        for r in rows {
            let r = SMatrix::<f64, 9, 1>::from_row_slice(&r);
            ata += r * r.transpose();
        }
    }
    let eig = SymmetricEigen::new(ata);
    let k = eig.eigenvalues.imin();
    let h = eig.eigenvectors.column(k);
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    let h = tb.try_inverse()? * hn * ta;
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// The board's pose in {C} from its corners (board frame, mm) and their pixels, through the
/// nominal rig at the reported axes; `None` when the corners do not fix a pose.
pub fn board_pose(
    nominal: &Nominal,
    axes: &Pose,
    board: &[[f64; 3]],
    pixels: &[[f64; 2]],
) -> Option<BoardPose> {
    if board.len() < 4 {
        return None;
    }
    let rays: Vec<Vector2<f64>> = pixels
        .iter()
        .map(|p| normalised_ray(nominal, axes, p))
        .collect::<Option<_>>()?;
    let plane: Vec<Vector2<f64>> = board.iter().map(|p| Vector2::new(p[0], p[1])).collect();
    let h = homography(&plane, &rays)?;
    let (h1, h2, h3) = (h.column(0), h.column(1), h.column(2));
    let mut scale = 2.0 / (h1.norm() + h2.norm());
    if h3.z * scale < 0.0 {
        scale = -scale;
    }
    let r1: Vector3<f64> = h1 * scale;
    let r2: Vector3<f64> = h2 * scale;
    let t: Vector3<f64> = h3 * scale;
    let approx = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    let svd = approx.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut rc = u * v_t;
    if rc.determinant() < 0.0 {
        return None;
    }
    rc = rc.map(|x| if x.abs() < 1e-300 { 0.0 } else { x });
    // Back to {C}: the camera is turned half a turn about y, sits at E, and turns with the lens.
    let turn = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0);
    let rl = crate::optics::frames::rotation(axes.lens_tilt, axes.lens_swing);
    let e = Vector3::new(0.0, 0.0, nominal.lens.entrance_pupil_mm);
    Some(BoardPose {
        rotation: rl * turn * rc,
        translation: rl * (e + turn * t),
    })
}
