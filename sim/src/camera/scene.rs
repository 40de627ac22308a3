//! Scenes for the simulated camera: textured rectangles at arbitrary poses in {C} and a uniform
//! background. Textures are procedural, so a scene file is a few lines of JSON.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Radiance where no plane is hit, 0..1.
    #[serde(default = "default_background")]
    pub background: f64,
    pub planes: Vec<TexturedPlane>,
}

fn default_background() -> f64 {
    0.1
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TexturedPlane {
    /// Centre of the rectangle in {C} (mm).
    pub center_mm: [f64; 3],
    /// Its normal ({C}); the side facing the camera is the textured one.
    #[serde(default = "default_normal")]
    pub normal: [f64; 3],
    pub width_mm: f64,
    pub height_mm: f64,
    pub texture: Texture,
}

fn default_normal() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Texture {
    /// An iris: dark pupil, radial fibres, bright sclera outside.
    Iris {
        #[serde(default = "iris_d")]
        iris_diameter_mm: f64,
        #[serde(default = "pupil_d")]
        pupil_diameter_mm: f64,
        #[serde(default)]
        seed: u64,
    },
    Checkerboard {
        square_mm: f64,
    },
    /// Smooth random texture with features of about `feature_mm`.
    Random {
        feature_mm: f64,
        #[serde(default)]
        seed: u64,
    },
    /// Bars of one spatial frequency (line pairs per mm) along the plane's u axis.
    Bars {
        line_pairs_per_mm: f64,
    },
    Uniform {
        radiance: f64,
    },
}

fn iris_d() -> f64 {
    11.0
}
fn pupil_d() -> f64 {
    4.0
}

/// A fixed permutation of 0..=255 (xorshift-shuffled once), for lattice hashing as in Perlin's
/// noise: two table lookups per lattice point instead of a chain of multiplications.
static PERM: [u8; 256] = {
    let mut p = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        p[i] = i as u8;
        i += 1;
    }
    let mut s: u64 = 0x2545_F491_4F6C_DD1D;
    let mut k = 255;
    while k > 0 {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let j = (s % (k as u64 + 1)) as usize;
        let t = p[k];
        p[k] = p[j];
        p[j] = t;
        k -= 1;
    }
    p
};

#[inline]
fn hash(ix: i64, iy: i64, seed: u64) -> f64 {
    let (x, y) = (ix as u64, iy as u64);
    let a = PERM[(x.wrapping_add(seed.wrapping_mul(131)) & 255) as usize] as u64;
    let b = PERM[(a.wrapping_add(y) & 255) as usize] as u64;
    let c = PERM[(b
        .wrapping_add(seed >> 8)
        .wrapping_add(x >> 8)
        .wrapping_add(y >> 8)
        & 255) as usize];
    c as f64 / 255.0
}

/// floor() without the libm call (the x86-64 baseline has no rounding instruction).
#[inline]
fn fast_floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// The four lattice values of the last cell a value-noise lookup used: neighbouring pixels
/// mostly fall in the same cell, so the hashing is done once per cell rather than per pixel.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoiseCell {
    key: Option<(i64, i64, u64)>,
    corners: [f64; 4],
}

/// [`value_noise`] with a one-cell cache.
#[inline]
fn value_noise_cached(x: f64, y: f64, seed: u64, cell: &mut NoiseCell) -> f64 {
    let (ix, iy) = (fast_floor(x), fast_floor(y));
    let (i, j) = (ix as i64, iy as i64);
    if cell.key != Some((i, j, seed)) {
        cell.key = Some((i, j, seed));
        cell.corners = [
            hash(i, j, seed),
            hash(i + 1, j, seed),
            hash(i, j + 1, seed),
            hash(i + 1, j + 1, seed),
        ];
    }
    let (fx, fy) = (x - ix, y - iy);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let [c00, c10, c01, c11] = cell.corners;
    let a = c00 + (c10 - c00) * sx;
    let b = c01 + (c11 - c01) * sx;
    a + (b - a) * sy
}

/// Per-plane lookup caches for [`Texture::radiance_cached`].
#[derive(Debug, Clone, Copy, Default)]
pub struct TextureCache {
    cells: [NoiseCell; 2],
    /// 1 / feature size, so the hot path multiplies instead of dividing.
    inv_feature: Option<f64>,
}

/// Value noise in [0, 1], smooth at scale 1.
#[inline]
fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (ix, iy) = (fast_floor(x), fast_floor(y));
    let (fx, fy) = (x - ix, y - iy);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let (i, j) = (ix as i64, iy as i64);
    let a = hash(i, j, seed) * (1.0 - sx) + hash(i + 1, j, seed) * sx;
    let b = hash(i, j + 1, seed) * (1.0 - sx) + hash(i + 1, j + 1, seed) * sx;
    a * (1.0 - sy) + b * sy
}

impl Texture {
    /// [`Texture::radiance`], reusing lattice values across neighbouring lookups (the renderer's
    /// hot path; identical results).
    #[inline]
    pub fn radiance_cached(&self, u: f64, v: f64, cache: &mut TextureCache) -> f64 {
        match *self {
            Texture::Random { feature_mm, seed } => {
                let k = *cache.inv_feature.get_or_insert(1.0 / feature_mm);
                let (x, y) = (u * k, v * k);
                let [c0, c1] = &mut cache.cells;
                let fine = value_noise_cached(2.0 * x, 2.0 * y, seed ^ 7, c1);
                0.15 + 0.7 * (0.65 * value_noise_cached(x, y, seed, c0) + 0.35 * fine)
            }
            _ => self.radiance(u, v),
        }
    }

    /// Radiance (0..1) at plane coordinates (u, v) in mm from the rectangle's centre.
    #[inline]
    pub fn radiance(&self, u: f64, v: f64) -> f64 {
        match *self {
            Texture::Checkerboard { square_mm } => {
                let k = fast_floor(u / square_mm) as i64 + fast_floor(v / square_mm) as i64;
                if k.rem_euclid(2) == 0 {
                    0.8
                } else {
                    0.2
                }
            }
            Texture::Random { feature_mm, seed } => {
                0.15 + 0.7
                    * (0.65 * value_noise(u / feature_mm, v / feature_mm, seed)
                        + 0.35 * value_noise(2.0 * u / feature_mm, 2.0 * v / feature_mm, seed ^ 7))
            }
            Texture::Bars { line_pairs_per_mm } => {
                if (u * line_pairs_per_mm).rem_euclid(1.0) < 0.5 {
                    0.8
                } else {
                    0.2
                }
            }
            Texture::Uniform { radiance } => radiance,
            Texture::Iris {
                iris_diameter_mm,
                pupil_diameter_mm,
                seed,
            } => {
                let r = u.hypot(v);
                if r < 0.5 * pupil_diameter_mm {
                    0.04
                } else if r < 0.5 * iris_diameter_mm {
                    let theta = v.atan2(u);
                    let t = (r - 0.5 * pupil_diameter_mm)
                        / (0.5 * (iris_diameter_mm - pupil_diameter_mm));
                    // Radial fibres (angular noise stretched along the radius) and crypts.
                    let fibres = value_noise(theta * 40.0, t * 3.0, seed);
                    let crypts = value_noise(theta * 12.0, t * 8.0, seed ^ 3);
                    let collarette = (-((t - 0.35) / 0.05).powi(2)).exp();
                    (0.25 + 0.35 * fibres + 0.2 * crypts * (1.0 - t) + 0.15 * collarette).min(0.95)
                } else {
                    0.8
                }
            }
        }
    }
}

/// A plane ready for ray casting: point, unit normal, and in-plane axes.
#[derive(Debug, Clone)]
pub struct PreparedPlane {
    pub center: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub u: Vector3<f64>,
    pub v: Vector3<f64>,
    pub half_w: f64,
    pub half_h: f64,
    pub texture: Texture,
}

impl PreparedPlane {
    pub fn new(p: &TexturedPlane) -> PreparedPlane {
        let n = Vector3::from(p.normal).normalize();
        // u along the projection of {C}'s x axis, v completing a right-handed frame.
        let helper = if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let u = (helper - n * n.dot(&helper)).normalize();
        let v = n.cross(&u);
        PreparedPlane {
            center: Vector3::from(p.center_mm),
            normal: n,
            u,
            v,
            half_w: 0.5 * p.width_mm,
            half_h: 0.5 * p.height_mm,
            texture: p.texture.clone(),
        }
    }

    /// Ray parameter and plane coordinates of the hit, if within the rectangle and ahead.
    #[inline]
    pub fn hit(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, f64, f64)> {
        let den = self.normal.dot(dir);
        if den.abs() < 1e-12 {
            return None;
        }
        let t = self.normal.dot(&(self.center - origin)) / den;
        if t <= 0.0 {
            return None;
        }
        let q = origin + dir * t - self.center;
        let (a, b) = (q.dot(&self.u), q.dot(&self.v));
        (a.abs() <= self.half_w && b.abs() <= self.half_h).then_some((t, a, b))
    }
}
