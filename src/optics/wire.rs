//! The physical bounds of every input, and integers as JSON gives them.
//!
//! A model of an iris camera has no use for a focal length of 1e308 mm or an f-number of
//! 5e-324: past these bounds the arithmetic overflows into infinities (a solver that then loops,
//! an answer full of `null`s) long before any rig could be described. The bounds are generous
//! for any lens, sensor or scene a camera on a bench could have; each is in the OpenAPI schema
//! of its field and checked by the field's validation ([`within`]), so a request the schema
//! allows is one the optics can compute.
//!
//! JSON Schema counts `368.0` as an integer; [`u32`] and [`grid`] read such a number as one.

use super::error::{InvalidInput, Result};
use serde::de::{self, Deserializer, Visitor};

/// Coordinates of points in {C} (mm): 10 km either way.
pub const MAX_COORD_MM: f64 = 1e7;
/// Focal length (mm).
pub const MIN_FOCAL_MM: f64 = 0.1;
pub const MAX_FOCAL_MM: f64 = 1e4;
/// Pupil magnification.
pub const MIN_PUPIL_MAGNIFICATION: f64 = 0.01;
pub const MAX_PUPIL_MAGNIFICATION: f64 = 100.0;
/// Pupil positions from the pivot (mm).
pub const MAX_PUPIL_OFFSET_MM: f64 = 1e4;
/// F-number.
pub const MIN_F_NUMBER: f64 = 0.1;
pub const MAX_F_NUMBER: f64 = 1000.0;
/// Sensor distance z'_o (mm).
pub const MIN_SENSOR_DISTANCE_MM: f64 = 0.01;
pub const MAX_SENSOR_DISTANCE_MM: f64 = 1e5;
/// Pixel pitch (um), and the largest sensor side (pixels).
pub const MIN_PIXEL_PITCH_UM: f64 = 0.1;
pub const MAX_PIXEL_PITCH_UM: f64 = 1000.0;
pub const MAX_SENSOR_SIDE_PX: u32 = 1 << 16;
/// Pixel coordinates (a pivot, a framing point).
pub const MAX_PIXEL_COORD: f64 = 1e6;
/// Circle of confusion (um).
pub const MIN_COC_UM: f64 = 0.1;
pub const MAX_COC_UM: f64 = 1e4;

/// `Ok` when `v` lies in `[min, max]`; an error naming `field` otherwise (NaN included).
pub fn within(field: &str, v: f64, min: f64, max: f64) -> Result<f64> {
    if v >= min && v <= max {
        Ok(v)
    } else {
        Err(InvalidInput::new(
            field,
            format!("must be within [{min}, {max}], got {v}"),
        ))
    }
}

/// Every coordinate of `p` within [`MAX_COORD_MM`].
pub fn point(field: &str, p: &[f64; 3]) -> Result<()> {
    for (i, v) in p.iter().enumerate() {
        within(&format!("{field}[{i}]"), *v, -MAX_COORD_MM, MAX_COORD_MM)?;
    }
    Ok(())
}

struct Integral(u64);

impl<'de> Visitor<'de> for Integral {
    type Value = u64;

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "a whole number from 0 to {}", self.0)
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> std::result::Result<u64, E> {
        if v <= self.0 {
            Ok(v)
        } else {
            Err(E::invalid_value(de::Unexpected::Unsigned(v), &self))
        }
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> std::result::Result<u64, E> {
        u64::try_from(v)
            .map_err(|_| E::invalid_value(de::Unexpected::Signed(v), &self))
            .and_then(|v| self.visit_u64(v))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> std::result::Result<u64, E> {
        if v.fract() == 0.0 && v >= 0.0 && v <= self.0 as f64 {
            Ok(v as u64)
        } else {
            Err(E::invalid_value(de::Unexpected::Float(v), &self))
        }
    }
}

/// A `u32` from a JSON integer, or a number with no fractional part.
pub fn u32<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<u32, D::Error> {
    d.deserialize_any(Integral(u32::MAX as u64))
        .map(|v| v as u32)
}

/// A `[u32; 2]`, each a whole number (as [`u32`] reads one).
pub fn u32_pair<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<[u32; 2], D::Error> {
    #[derive(serde::Deserialize)]
    struct Side(#[serde(deserialize_with = "u32")] u32);
    let [a, b]: [Side; 2] = serde::Deserialize::deserialize(d)?;
    Ok([a.0, b.0])
}

/// An optional `u32` (as [`u32`] reads one); `null` is none.
pub fn option_u32<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Option<u32>, D::Error> {
    #[derive(serde::Deserialize)]
    struct Whole(#[serde(deserialize_with = "u32")] u32);
    let v: Option<Whole> = serde::Deserialize::deserialize(d)?;
    Ok(v.map(|w| w.0))
}

/// An optional `[usize; 3]` grid, each side a whole number (as [`u32`] reads one).
pub fn grid<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Option<[usize; 3]>, D::Error> {
    #[derive(serde::Deserialize)]
    struct Side(#[serde(deserialize_with = "u32")] u32);
    let sides: Option<[Side; 3]> = serde::Deserialize::deserialize(d)?;
    Ok(sides.map(|[a, b, c]| [a.0 as usize, b.0 as usize, c.0 as usize]))
}

#[cfg(test)]
mod tests {
    #[derive(serde::Deserialize)]
    struct W {
        #[serde(deserialize_with = "super::u32")]
        n: u32,
        #[serde(default, deserialize_with = "super::grid")]
        g: Option<[usize; 3]>,
        #[serde(default, deserialize_with = "super::u32_pair")]
        p: [u32; 2],
        #[serde(default, deserialize_with = "super::option_u32")]
        o: Option<u32>,
    }

    #[test]
    fn integral_numbers_read_as_integers_and_others_do_not() {
        let w: W =
            serde_json::from_str(r#"{"n": 368.0, "g": [1, 2.0, 40], "p": [9.0, 7], "o": 3.0}"#)
                .unwrap();
        assert_eq!(
            (w.n, w.g, w.p, w.o),
            (368, Some([1, 2, 40]), [9, 7], Some(3))
        );
        let w: W = serde_json::from_str(r#"{"n": 1, "o": null}"#).unwrap();
        assert_eq!(w.o, None);
        for bad in [
            r#"{"n": 368.5}"#,
            r#"{"n": -1}"#,
            r#"{"n": 4294967296}"#,
            r#"{"n": 32582830128.0}"#,
            r#"{"n": 1, "g": [1, 2]}"#,
            r#"{"n": 1, "p": [1.5, 2]}"#,
            r#"{"n": 1, "o": -2}"#,
        ] {
            assert!(serde_json::from_str::<W>(bad).is_err(), "{bad}");
        }
    }
}
