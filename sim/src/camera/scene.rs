//! Scenes for the simulated camera: textured rectangles at arbitrary poses in {C} and a uniform
//! background. Textures are procedural, so a scene file is a few lines of JSON.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Radiance where no plane is hit, 0..1.
    #[serde(default = "default_background")]
    #[cfg_attr(feature = "schema", schemars(range(min = 0.0, max = 1.0)))]
    pub background: f64,
    #[cfg_attr(feature = "schema", schemars(length(max = 16)))]
    pub planes: Vec<TexturedPlane>,
}

fn default_background() -> f64 {
    0.1
}

/// Most planes a scene may have (the fast renderer costs a row pass per plane).
pub const MAX_PLANES: usize = 16;
/// Largest texture seed: the largest whole number JSON carries exactly.
const MAX_SEED: u64 = (1 << 53) - 1;
/// Largest plane side and distance from the camera (mm).
const MAX_MM: f64 = 1e6;

impl Scene {
    /// Checks every number; the error is `(field, what is wrong)`, the field as a path
    /// (`planes[2].texture.square_mm`).
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |field: String, what: &str| Err((field, what.to_string()));
        if !(0.0..=1.0).contains(&self.background) {
            return bad("background".into(), "a radiance from 0 to 1");
        }
        if self.planes.len() > MAX_PLANES {
            return bad("planes".into(), "at most 16 planes");
        }
        for (k, p) in self.planes.iter().enumerate() {
            let at = |name: &str| format!("planes[{k}].{name}");
            if p.center_mm
                .iter()
                .any(|v| !v.is_finite() || v.abs() > MAX_MM)
            {
                return bad(at("center_mm"), "finite, within 1e6 mm");
            }
            let n2: f64 = p.normal.iter().map(|v| v * v).sum();
            if p.normal.iter().any(|v| !v.is_finite() || v.abs() > MAX_MM) || n2 == 0.0 {
                return bad(at("normal"), "a non-zero vector, each part within 1e6");
            }
            for (name, v) in [("width_mm", p.width_mm), ("height_mm", p.height_mm)] {
                if !(1e-3..=MAX_MM).contains(&v) {
                    return bad(at(name), "from 0.001 to 1e6 mm");
                }
            }
            if !(-360.0..=360.0).contains(&p.rotation_deg) {
                return bad(at("rotation_deg"), "an angle from -360 to 360 degrees");
            }
            // Texture sizes (mm, or line pairs per mm): from a micrometre to a kilometre.
            let positive = |name: &str, v: f64| {
                if (1e-3..=MAX_MM).contains(&v) {
                    Ok(())
                } else {
                    bad(at(&format!("texture.{name}")), "from 0.001 to 1e6")
                }
            };
            let seed_ok = |seed: u64| {
                if seed <= MAX_SEED {
                    Ok(())
                } else {
                    bad(at("texture.seed"), "a whole number from 0 to 2^53 - 1")
                }
            };
            match p.texture {
                Texture::Iris {
                    iris_diameter_mm,
                    pupil_diameter_mm,
                    seed,
                } => {
                    seed_ok(seed)?;
                    positive("iris_diameter_mm", iris_diameter_mm)?;
                    positive("pupil_diameter_mm", pupil_diameter_mm)?;
                    if pupil_diameter_mm >= iris_diameter_mm {
                        return bad(at("texture.pupil_diameter_mm"), "smaller than the iris");
                    }
                }
                Texture::Checkerboard { square_mm } => positive("square_mm", square_mm)?,
                Texture::Chessboard {
                    inner_corners,
                    square_mm,
                } => {
                    positive("square_mm", square_mm)?;
                    if inner_corners.iter().any(|&c| c == 0 || c > 1000) {
                        return bad(at("texture.inner_corners"), "1 to 1000 each way");
                    }
                }
                Texture::SlantedEdge { angle_deg } => {
                    if !(-360.0..=360.0).contains(&angle_deg) {
                        return bad(at("texture.angle_deg"), "an angle from -360 to 360 degrees");
                    }
                }
                Texture::Random { feature_mm, seed } => {
                    positive("feature_mm", feature_mm)?;
                    seed_ok(seed)?;
                }
                Texture::Bars { line_pairs_per_mm } => {
                    positive("line_pairs_per_mm", line_pairs_per_mm)?
                }
                Texture::Uniform { radiance } => {
                    if !(0.0..=1.0).contains(&radiance) {
                        return bad(at("texture.radiance"), "a radiance from 0 to 1");
                    }
                }
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct TexturedPlane {
    /// Centre of the rectangle in {C} (mm).
    #[cfg_attr(feature = "schema", schemars(inner(range(min = -1e6, max = 1e6))))]
    pub center_mm: [f64; 3],
    /// Its normal ({C}); the side facing the camera is the textured one.
    #[serde(default = "default_normal")]
    #[cfg_attr(feature = "schema", schemars(inner(range(min = -1e6, max = 1e6)), extend("contains" = {"not": {"const": 0}})))]
    pub normal: [f64; 3],
    #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
    pub width_mm: f64,
    #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
    pub height_mm: f64,
    pub texture: Texture,
    /// The rectangle and its texture turned about the normal by this angle (degrees,
    /// counter-clockwise seen from the camera side), so that a target's edges need not lie
    /// along the pixel rows.
    #[serde(default)]
    #[cfg_attr(feature = "schema", schemars(range(min = -360.0, max = 360.0)))]
    pub rotation_deg: f64,
}

impl TexturedPlane {
    /// A plate square to the camera (normal +z) centred at `center_mm`, `size_mm` wide and
    /// high, turned by `rotation_deg` in its plane.
    pub fn facing(
        center_mm: [f64; 3],
        size_mm: [f64; 2],
        rotation_deg: f64,
        texture: Texture,
    ) -> TexturedPlane {
        TexturedPlane {
            center_mm,
            normal: [0.0, 0.0, 1.0],
            width_mm: size_mm[0],
            height_mm: size_mm[1],
            texture,
            rotation_deg,
        }
    }
}

fn default_normal() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Texture {
    /// An iris: dark pupil, radial fibres, bright sclera outside.
    Iris {
        #[serde(default = "iris_d")]
        #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
        iris_diameter_mm: f64,
        #[serde(default = "pupil_d")]
        #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
        pupil_diameter_mm: f64,
        #[serde(default, deserialize_with = "whole_u64")]
        #[cfg_attr(feature = "schema", schemars(range(max = 9007199254740991u64)))]
        seed: u64,
    },
    /// An endless checkerboard of squares of `square_mm` (a corner at the plane's centre).
    Checkerboard {
        #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
        square_mm: f64,
    },
    /// A calibration chessboard: `inner_corners` [columns, rows] inner corners, so one more
    /// square each way, of `square_mm`, centred on the plane; the rest of the plane is a white
    /// margin. Inner corner (c, r) lies at plane coordinates
    /// `((c - (columns - 1) / 2) square_mm, (r - (rows - 1) / 2) square_mm)`; the square
    /// whose top-left corner (lowest u and v) is the board's is black.
    Chessboard {
        #[serde(deserialize_with = "whole_pair")]
        #[cfg_attr(feature = "schema", schemars(inner(range(min = 1, max = 1000))))]
        inner_corners: [u32; 2],
        #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
        square_mm: f64,
    },
    /// A slanted edge (ISO 12233): dark where `u sin(angle) - v cos(angle) > 0`, white
    /// elsewhere: an edge through the centre at `angle_deg` from the plane's u axis.
    SlantedEdge {
        #[serde(default = "slant_deg")]
        #[cfg_attr(feature = "schema", schemars(range(min = -360.0, max = 360.0)))]
        angle_deg: f64,
    },
    /// Smooth random texture with features of about `feature_mm`.
    Random {
        #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
        feature_mm: f64,
        #[serde(default, deserialize_with = "whole_u64")]
        #[cfg_attr(feature = "schema", schemars(range(max = 9007199254740991u64)))]
        seed: u64,
    },
    /// Bars of one spatial frequency (line pairs per mm) along the plane's u axis.
    Bars {
        #[cfg_attr(feature = "schema", schemars(range(min = 1e-3, max = 1e6)))]
        line_pairs_per_mm: f64,
    },
    Uniform {
        #[cfg_attr(feature = "schema", schemars(range(min = 0.0, max = 1.0)))]
        radiance: f64,
    },
}

/// A whole number, as JSON Schema's `integer` has it: `414` or `414.0`.
fn whole_u64<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    struct Whole;
    impl serde::de::Visitor<'_> for Whole {
        type Value = u64;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number from 0 to 2^64 - 1")
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<u64, E> {
            Ok(v)
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<u64, E> {
            u64::try_from(v).map_err(|_| E::custom(format!("{v} is negative")))
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<u64, E> {
            // 2^64 itself is the first float past u64::MAX.
            if v.fract() == 0.0 && (0.0..18446744073709551616.0).contains(&v) {
                Ok(v as u64)
            } else {
                Err(E::custom(format!(
                    "{v} is not a whole number from 0 to 2^64 - 1"
                )))
            }
        }
    }
    d.deserialize_any(Whole)
}

/// Two whole numbers, as JSON Schema's `integer` has them: `414` or `414.0`.
fn whole_pair<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[u32; 2], D::Error> {
    let [a, b] = <[f64; 2]>::deserialize(d)?;
    let whole = |v: f64| {
        if v.fract() == 0.0 && (0.0..=u32::MAX as f64).contains(&v) {
            Ok(v as u32)
        } else {
            Err(serde::de::Error::custom(format!(
                "{v} is not a whole number of corners"
            )))
        }
    };
    Ok([whole(a)?, whole(b)?])
}

fn slant_deg() -> f64 {
    5.0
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

/// The permutation's entries as radiance-scale values, so a lattice lookup ends in a load.
static LATTICE: [f64; 256] = {
    let mut t = [0f64; 256];
    let mut i = 0;
    while i < 256 {
        t[i] = PERM[i] as f64 / 255.0;
        i += 1;
    }
    t
};

#[inline]
fn hash(ix: i64, iy: i64, seed: u64) -> f64 {
    let (x, y) = (ix as u64, iy as u64);
    let a = PERM[(x.wrapping_add(seed.wrapping_mul(131)) & 255) as usize] as u64;
    let b = PERM[(a.wrapping_add(y) & 255) as usize] as u64;
    LATTICE[(b
        .wrapping_add(seed >> 8)
        .wrapping_add(x >> 8)
        .wrapping_add(y >> 8)
        & 255) as usize]
}

/// Bits of fraction in the fixed-point lattice coordinate: a value-noise lookup converts each
/// coordinate to an integer once, and the cell index and the fraction are its two halves
/// (floor for negative values too, as the shift is arithmetic). The quantum, 2^-20 of a
/// cell, is far below anything a pixel resolves.
const FRAC_BITS: u32 = 20;
const FRAC_MASK: i64 = (1 << FRAC_BITS) - 1;
pub(crate) const FRAC_SCALE: f64 = (1u64 << FRAC_BITS) as f64;

/// A lattice coordinate in fixed point (see [`FRAC_BITS`]).
#[inline]
fn to_fixed(x: f64) -> i64 {
    (x * FRAC_SCALE) as i64
}

/// The cell of the last lookup, as its bilinear coefficients: neighbouring pixels mostly fall
/// in the same cell, so the hashing is done once per cell rather than per pixel.
#[derive(Debug, Clone, Copy)]
pub struct NoiseCell {
    /// Cell indices packed in one word (never a real cell's: see [`cell_key`]).
    key: i64,
    /// `c00 + b sx + c sy + d sx sy` with sx, sy the smoothstepped fractions.
    coef: [f64; 4],
}

impl Default for NoiseCell {
    fn default() -> Self {
        NoiseCell {
            key: i64::MIN,
            coef: [0.0; 4],
        }
    }
}

#[inline]
fn cell_key(i: i64, j: i64) -> i64 {
    (i << 32) ^ (j & 0xFFFF_FFFF)
}

/// Value noise at fixed-point lattice coordinates, smooth at scale 1.
#[inline]
fn noise_fixed(x: i64, y: i64, seed: u64, cell: &mut NoiseCell) -> f64 {
    let (i, j) = (x >> FRAC_BITS, y >> FRAC_BITS);
    let key = cell_key(i, j);
    if cell.key != key {
        cell.key = key;
        let c00 = hash(i, j, seed);
        let c10 = hash(i + 1, j, seed);
        let c01 = hash(i, j + 1, seed);
        let c11 = hash(i + 1, j + 1, seed);
        cell.coef = [c00, c10 - c00, c01 - c00, c00 - c10 - c01 + c11];
    }
    let k = 1.0 / FRAC_SCALE;
    let (fx, fy) = ((x & FRAC_MASK) as f64 * k, (y & FRAC_MASK) as f64 * k);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let [a, b, c, d] = cell.coef;
    a + b * sx + (c + d * sx) * sy
}

/// Per-plane lookup caches for [`Texture::radiance_cached`].
#[derive(Debug, Clone, Copy, Default)]
pub struct TextureCache {
    pub(crate) cells: [NoiseCell; 2],
    /// Fixed-point scale / feature size, so the hot path multiplies instead of dividing.
    inv_feature: Option<f64>,
}

/// The two octaves of [`Texture::Random`] from one fixed-point conversion per coordinate.
#[inline]
pub(crate) fn random_texture(x: i64, y: i64, seed: u64, cells: &mut [NoiseCell; 2]) -> f64 {
    let [c0, c1] = cells;
    let coarse = noise_fixed(x, y, seed, c0);
    let fine = noise_fixed(x << 1, y << 1, seed ^ 7, c1);
    0.15 + 0.7 * (0.65 * coarse + 0.35 * fine)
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

impl Texture {
    /// [`Texture::radiance`], reusing lattice values across neighbouring lookups through
    /// `cache` (one per plane: the renderer's hot path). A fresh cache gives the same value.
    #[inline]
    pub fn radiance_cached(&self, u: f64, v: f64, cache: &mut TextureCache) -> f64 {
        match *self {
            Texture::Checkerboard { square_mm } => {
                let k = fast_floor(u / square_mm) as i64 + fast_floor(v / square_mm) as i64;
                if k.rem_euclid(2) == 0 {
                    0.8
                } else {
                    0.2
                }
            }
            Texture::Chessboard {
                inner_corners: [cols, rows],
                square_mm,
            } => {
                // Squares counted from the board's lowest corner.
                let (nu, nv) = ((cols + 1) as f64, (rows + 1) as f64);
                let x = u / square_mm + 0.5 * nu;
                let y = v / square_mm + 0.5 * nv;
                if x < 0.0 || y < 0.0 || x >= nu || y >= nv {
                    return 0.8;
                }
                if (fast_floor(x) as i64 + fast_floor(y) as i64) % 2 == 0 {
                    0.2
                } else {
                    0.8
                }
            }
            Texture::SlantedEdge { angle_deg } => {
                let (sin, cos) = angle_deg.to_radians().sin_cos();
                if u * sin - v * cos > 0.0 {
                    0.2
                } else {
                    0.8
                }
            }
            Texture::Random { feature_mm, seed } => {
                let k = *cache.inv_feature.get_or_insert(FRAC_SCALE / feature_mm);
                random_texture((u * k) as i64, (v * k) as i64, seed, &mut cache.cells)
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
            } => iris(
                u,
                v,
                iris_diameter_mm,
                pupil_diameter_mm,
                seed,
                &mut cache.cells,
            ),
        }
    }

    /// Radiance (0..1) at plane coordinates (u, v) in mm from the rectangle's centre.
    #[inline]
    pub fn radiance(&self, u: f64, v: f64) -> f64 {
        self.radiance_cached(u, v, &mut TextureCache::default())
    }
}

/// An iris: dark pupil, radial fibres (angular noise stretched along the radius), crypts, the
/// collarette, bright sclera outside; `cells` caches the two noises' lattice cells.
#[inline]
fn iris(
    u: f64,
    v: f64,
    iris_diameter_mm: f64,
    pupil_diameter_mm: f64,
    seed: u64,
    cells: &mut [NoiseCell; 2],
) -> f64 {
    let r = u.hypot(v);
    if r < 0.5 * pupil_diameter_mm {
        0.04
    } else if r < 0.5 * iris_diameter_mm {
        let theta = v.atan2(u);
        let t = (r - 0.5 * pupil_diameter_mm) / (0.5 * (iris_diameter_mm - pupil_diameter_mm));
        let [c0, c1] = cells;
        let fibres = noise_fixed(to_fixed(theta * 40.0), to_fixed(t * 3.0), seed, c0);
        let crypts = noise_fixed(to_fixed(theta * 12.0), to_fixed(t * 8.0), seed ^ 3, c1);
        let z = (t - 0.35) / 0.05;
        let collarette = (-(z * z)).exp();
        (0.25 + 0.35 * fibres + 0.2 * crypts * (1.0 - t) + 0.15 * collarette).min(0.95)
    } else {
        0.8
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
        let u0 = (helper - n * n.dot(&helper)).normalize();
        let v0 = n.cross(&u0);
        // Turned about the normal: u towards v by the rotation.
        let (sin, cos) = p.rotation_deg.to_radians().sin_cos();
        let u = u0 * cos + v0 * sin;
        let v = v0 * cos - u0 * sin;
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

#[cfg(test)]
mod target_tests {
    use super::*;

    #[test]
    fn a_chessboard_is_centred_black_at_its_first_square_and_white_around() {
        let board = Texture::Chessboard {
            inner_corners: [3, 2],
            square_mm: 1.0,
        };
        // 4 x 3 squares: u in [-2, 2), v in [-1.5, 1.5).
        assert_eq!(board.radiance(-1.9, -1.4), 0.2, "first square black");
        assert_eq!(board.radiance(-0.9, -1.4), 0.8);
        assert_eq!(board.radiance(-0.9, -0.4), 0.2);
        assert_eq!(
            board.radiance(1.9, 1.4),
            0.8,
            "last square (3 + 2 odd) white"
        );
        assert_eq!(board.radiance(2.1, 0.0), 0.8, "margin");
        assert_eq!(
            board.radiance(-2.1, -1.4),
            0.8,
            "margin beside the black square"
        );
    }

    #[test]
    fn a_slanted_edge_and_a_turned_plane_put_the_dark_side_where_documented() {
        let edge = Texture::SlantedEdge { angle_deg: 10.0 };
        assert_eq!(edge.radiance(1.0, 0.0), 0.2);
        assert_eq!(edge.radiance(-1.0, 0.0), 0.8);
        // Turned 90 degrees: the plane's u axis is {C}'s y.
        let plane = PreparedPlane::new(&TexturedPlane {
            center_mm: [0.0, 0.0, -100.0],
            normal: [0.0, 0.0, 1.0],
            width_mm: 10.0,
            height_mm: 10.0,
            texture: Texture::Uniform { radiance: 0.5 },
            rotation_deg: 90.0,
        });
        assert!((plane.u - Vector3::y()).norm() < 1e-12, "{}", plane.u);
        assert!((plane.v + Vector3::x()).norm() < 1e-12, "{}", plane.v);
    }
}
