//! Registration of a sweep's frames from the model: the homography that carries a pixel of the
//! reference frame to where the same scene point images in another frame, predicted from the
//! two measured poses and the lens, with no look at the pixels.
//!
//! Why a homography is exact (seed 000, 3.7; Eqs. 3.31, 3.32): every pixel images the scene
//! along its chief ray through the entrance pupil E. While E stands still (the sensor moving
//! or turning behind a fixed lens, as in a focal sweep; the lens turning about E, as in a tilt
//! sweep), a pixel of one frame and the pixel of another that see the same scene point see it
//! along the same object-space ray, whatever its depth; and the map from a ray through one
//! point to a plane is a central projection, so frame-to-frame it is a plane projective map.
//! Where E moves (a lens turning about another point, or seed 001's moving pupil), points at
//! different depths on one reference ray image apart: parallax, which no single map can hold.
//!
//! So the map is fitted to correspondences taken at two distances along each reference ray
//! (a grid of [`GRID`] x [`GRID`] reference pixels), and the fit's residual is reported: the
//! model's own statement of how well one homography registers the frame (0 to rounding for a
//! focal sweep; the parallax across the depth range otherwise).

use crate::optics::{Pose, RigOptics};
use nalgebra::{DMatrix, Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Reference pixels per side of the correspondence grid.
pub const GRID: usize = 9;

/// One frame's registration to the reference frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Registration {
    /// The frame's index in the sweep.
    pub index: usize,
    /// Reference-frame pixel to this frame's pixel, row-major, on homogeneous pixel
    /// coordinates (centres at integer + 0.5), scaled so that the last entry is 1.
    pub homography: [[f64; 3]; 3],
    /// RMS distance (px) between the model's correspondences and the homography's map of them,
    /// at the two distances along each reference ray.
    pub residual_px: f64,
    /// The largest such distance (px).
    pub max_residual_px: f64,
    /// The registration as the pixels measure it (`quality::align`), when they were asked;
    /// where it says `corrected`, `homography` is the model's corrected by the image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<super::align::ImageCheck>,
}

impl Registration {
    /// Checks the registration on the pixels of the reference frame and this one and
    /// corrects it where they say so (`quality::align::check_and_correct`).
    pub fn check_on_pixels(
        &mut self,
        reference: &[f32],
        frame: &[f32],
        width: usize,
        height: usize,
    ) {
        let (h, check) =
            super::align::check_and_correct(reference, frame, width, height, &self.matrix());
        self.homography = [
            [h[(0, 0)], h[(0, 1)], h[(0, 2)]],
            [h[(1, 0)], h[(1, 1)], h[(1, 2)]],
            [h[(2, 0)], h[(2, 1)], h[(2, 2)]],
        ];
        self.image = Some(check);
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        let h = &self.homography;
        Matrix3::new(
            h[0][0], h[0][1], h[0][2], h[1][0], h[1][1], h[1][2], h[2][0], h[2][1], h[2][2],
        )
    }

    /// Where reference pixel `p` lands in this frame; `None` at the line at infinity.
    pub fn map(&self, p: &Vector2<f64>) -> Option<Vector2<f64>> {
        apply(&self.matrix(), p)
    }
}

/// `h` applied to pixel `p`.
pub fn apply(h: &Matrix3<f64>, p: &Vector2<f64>) -> Option<Vector2<f64>> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    (q.z.abs() > 1e-12).then(|| Vector2::new(q.x / q.z, q.y / q.z))
}

/// The homography from pixels of the frame at reported axes `reference` to the frame at
/// `frame`, through `optics`, fitted to correspondences at the distances `distances_mm` along
/// each reference pixel's chief ray (from the entrance pupil; e.g. the near and far ends of
/// the scene). `None` when the model refuses a pose or too few correspondences land (under 8:
/// the frames do not share a view).
pub fn model_registration(
    optics: &RigOptics,
    index: usize,
    reference: &Pose,
    frame: &Pose,
    distances_mm: [f64; 2],
) -> Option<Registration> {
    let (w, h) = (
        optics.sensor.width_px as f64,
        optics.sensor.height_px as f64,
    );
    let mut pairs = Vec::with_capacity(2 * GRID * GRID);
    for j in 0..GRID {
        for i in 0..GRID {
            let p = Vector2::new(
                w * (i as f64 + 0.5) / GRID as f64,
                h * (j as f64 + 0.5) / GRID as f64,
            );
            let Some((origin, direction)) = optics.chief_ray_of_pixel(reference, &p) else {
                continue;
            };
            for t in distances_mm {
                let x = origin + direction * t;
                if let Some(q) = optics.pixel_of(frame, &[x.x, x.y, x.z]) {
                    pairs.push((p, q));
                }
            }
        }
    }
    let m = fit_homography(&pairs)?;
    let (mut sum, mut max) = (0.0f64, 0.0f64);
    for (p, q) in &pairs {
        let e = apply(&m, p).map_or(f64::INFINITY, |r| (r - q).norm());
        sum += e * e;
        max = max.max(e);
    }
    let m = m / m[(2, 2)];
    Some(Registration {
        index,
        homography: [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ],
        residual_px: (sum / pairs.len() as f64).sqrt(),
        max_residual_px: max,
        image: None,
    })
}

/// Hartley's normalisation of points `ps`: the similarity that moves their centroid to the
/// origin and their mean distance from it to sqrt 2.
fn normaliser(ps: impl Iterator<Item = Vector2<f64>> + Clone) -> Matrix3<f64> {
    let n = ps.clone().count().max(1) as f64;
    let c = ps.clone().fold(Vector2::zeros(), |a, p| a + p) / n;
    let d = ps.map(|p| (p - c).norm()).sum::<f64>() / n;
    let s = if d > 0.0 {
        std::f64::consts::SQRT_2 / d
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// The homography `H` with `q ~ H p` over `pairs`, by the normalised direct linear transform
/// (Hartley and Zisserman, Algorithm 4.2): the least singular vector of the 2N x 9 system, on
/// points normalised for conditioning. `None` under 4 pairs or for a degenerate set.
pub fn fit_homography(pairs: &[(Vector2<f64>, Vector2<f64>)]) -> Option<Matrix3<f64>> {
    if pairs.len() < 4 {
        return None;
    }
    let tp = normaliser(pairs.iter().map(|(p, _)| *p));
    let tq = normaliser(pairs.iter().map(|(_, q)| *q));
    let mut a = DMatrix::<f64>::zeros(2 * pairs.len(), 9);
    for (k, (p, q)) in pairs.iter().enumerate() {
        let p = tp * Vector3::new(p.x, p.y, 1.0);
        let q = tq * Vector3::new(q.x, q.y, 1.0);
        let (x, y) = (p.x / p.z, p.y / p.z);
        let (u, v) = (q.x / q.z, q.y / q.z);
        let r = 2 * k;
        for (c, value) in [x, y, 1.0].iter().enumerate() {
            a[(r, 3 + c)] = -value;
            a[(r, 6 + c)] = v * value;
            a[(r + 1, c)] = *value;
            a[(r + 1, 6 + c)] = -u * value;
        }
    }
    let ata = a.transpose() * &a;
    let eigen = ata.symmetric_eigen();
    let (k, _) = eigen
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let hv = eigen.eigenvectors.column(k);
    let hn = Matrix3::new(
        hv[0], hv[1], hv[2], hv[3], hv[4], hv[5], hv[6], hv[7], hv[8],
    );
    let h = tq.try_inverse()? * hn * tp;
    (h.iter().all(|v| v.is_finite()) && h[(2, 2)].abs() > 1e-15).then_some(h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_recovers_a_known_homography() {
        let h = Matrix3::new(1.02, 0.01, -5.0, -0.02, 0.99, 7.0, 1e-5, -2e-5, 1.0);
        let pairs: Vec<_> = (0..25)
            .map(|k| {
                let p = Vector2::new((k % 5) as f64 * 300.0, (k / 5) as f64 * 250.0);
                (p, apply(&h, &p).unwrap())
            })
            .collect();
        let fit = fit_homography(&pairs).unwrap();
        let fit = fit / fit[(2, 2)];
        for (p, q) in &pairs {
            assert!((apply(&fit, p).unwrap() - q).norm() < 1e-8);
        }
        assert!((fit - h).abs().max() < 1e-9, "{fit}");
        assert!(fit_homography(&pairs[..3]).is_none());
    }
}
