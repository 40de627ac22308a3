//! Rotations and angle conventions of OPTICS.md ("Conventions").
//!
//! Every orientation in the camera frame {C} is an intrinsic rotation about x first, then about
//! the new y: `R(ax, ay) = Rx(ax) * Ry(ay)`. Angles here are radians; degrees exist only at the
//! external interfaces (`api`, config, CLI).

use nalgebra::{Matrix3, Vector3};

/// `Rx(ax) * Ry(ay)` (OPTICS.md, Conventions).
pub fn rotation(ax: f64, ay: f64) -> Matrix3<f64> {
    let (sx, cx) = ax.sin_cos();
    let (sy, cy) = ay.sin_cos();
    // Rx = [[1,0,0],[0,cx,-sx],[0,sx,cx]], Ry = [[cy,0,sy],[0,1,0],[-sy,0,cy]]
    Matrix3::new(cy, 0.0, sy, sx * sy, cx, -sx * cy, -cx * sy, sx, cx * cy)
}

/// Third column of `R(ax, ay)`: the direction that `e_z` turns into ({C}).
pub fn axis_direction(ax: f64, ay: f64) -> Vector3<f64> {
    let (sx, cx) = ax.sin_cos();
    let (sy, cy) = ay.sin_cos();
    Vector3::new(sy, -sx * cy, cx * cy)
}

/// Inverse of [`axis_direction`] for a unit vector with a positive z component:
/// `ay = asin(v_x)`, `ax = atan2(-v_y, v_z)` (OPTICS.md, Solve A and Solve B).
pub fn angles_of_direction(v: &Vector3<f64>) -> (f64, f64) {
    let ay = v.x.clamp(-1.0, 1.0).asin();
    let ax = (-v.y).atan2(v.z);
    (ax, ay)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rx(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    }
    fn ry(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    }

    #[test]
    fn rotation_is_rx_then_ry() {
        for &(ax, ay) in &[(0.1, -0.4), (-0.5, 0.3), (0.0, 0.7), (0.6, 0.0)] {
            let expected = rx(ax) * ry(ay);
            assert!((rotation(ax, ay) - expected).norm() < 1e-15);
            assert!((axis_direction(ax, ay) - expected.column(2)).norm() < 1e-15);
        }
    }

    #[test]
    fn angles_round_trip() {
        for &(ax, ay) in &[
            (0.1, -0.4),
            (-0.5, 0.3),
            (0.0, 0.7),
            (0.6, 0.0),
            (-1.0, -1.0),
        ] {
            let (bx, by) = angles_of_direction(&axis_direction(ax, ay));
            assert!(
                (bx - ax).abs() < 1e-14 && (by - ay).abs() < 1e-14,
                "{ax} {ay} -> {bx} {by}"
            );
        }
    }
}
