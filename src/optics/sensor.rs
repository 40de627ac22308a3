//! The pixel grid on the sensor, and the mapping between {I} (mm) and pixels.
//!
//! {I} has its origin at the sensor pivot and its axes along `R_i e_x`, `R_i e_y` (OPTICS.md).
//! The readout axes are taken to run along {I}'s axes: column u grows with x_I, row v with y_I.
//! The pixel that sits on the pivot defaults to the centre of the array.

use super::error::{InvalidInput, Result};
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SensorGrid {
    /// Pixel pitch (um), square pixels.
    #[schemars(range(min = super::wire::MIN_PIXEL_PITCH_UM, max = super::wire::MAX_PIXEL_PITCH_UM))]
    pub pixel_pitch_um: f64,
    #[serde(deserialize_with = "super::wire::u32")]
    #[schemars(range(min = 1, max = super::wire::MAX_SENSOR_SIDE_PX))]
    pub width_px: u32,
    #[serde(deserialize_with = "super::wire::u32")]
    #[schemars(range(min = 1, max = super::wire::MAX_SENSOR_SIDE_PX))]
    pub height_px: u32,
    /// Pixel coordinates (u, v) of the sensor pivot; `None` = the array's centre.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(inner(range(min = -super::wire::MAX_PIXEL_COORD, max = super::wire::MAX_PIXEL_COORD)))]
    pub pivot_px: Option<[f64; 2]>,
}

impl SensorGrid {
    pub fn validate(&self) -> Result<()> {
        use super::wire::*;
        within(
            "sensor.pixel_pitch_um",
            self.pixel_pitch_um,
            MIN_PIXEL_PITCH_UM,
            MAX_PIXEL_PITCH_UM,
        )?;
        let side = |v: u32| (1..=MAX_SENSOR_SIDE_PX).contains(&v);
        if !side(self.width_px) {
            return Err(InvalidInput::new(
                "sensor.width_px",
                format!("must be 1 to {MAX_SENSOR_SIDE_PX}"),
            ));
        }
        if !side(self.height_px) {
            return Err(InvalidInput::new(
                "sensor.height_px",
                format!("must be 1 to {MAX_SENSOR_SIDE_PX}"),
            ));
        }
        if let Some([u, v]) = self.pivot_px {
            within("sensor.pivot_px[0]", u, -MAX_PIXEL_COORD, MAX_PIXEL_COORD)?;
            within("sensor.pivot_px[1]", v, -MAX_PIXEL_COORD, MAX_PIXEL_COORD)?;
        }
        Ok(())
    }

    pub fn pitch_mm(&self) -> f64 {
        self.pixel_pitch_um * 1e-3
    }

    /// (u, v) of the pivot, in pixels; pixel centres sit at integer + 0.5 edges, so the centre of
    /// a W x H array is (W/2, H/2).
    pub fn pivot(&self) -> Vector2<f64> {
        match self.pivot_px {
            Some([u, v]) => Vector2::new(u, v),
            None => Vector2::new(self.width_px as f64 / 2.0, self.height_px as f64 / 2.0),
        }
    }

    /// {I} (mm) -> pixel coordinates.
    pub fn mm_to_px(&self, p: &Vector2<f64>) -> Vector2<f64> {
        self.pivot() + p / self.pitch_mm()
    }

    /// Pixel coordinates -> {I} (mm).
    pub fn px_to_mm(&self, px: &Vector2<f64>) -> Vector2<f64> {
        (px - self.pivot()) * self.pitch_mm()
    }

    /// Whether a point of {I} falls on the active area.
    pub fn contains_mm(&self, p: &Vector2<f64>) -> bool {
        let q = self.mm_to_px(p);
        q.x >= 0.0 && q.y >= 0.0 && q.x <= self.width_px as f64 && q.y <= self.height_px as f64
    }

    /// The active area as a rectangle of {I} (mm): `(lower corner, upper corner)`, the region
    /// [`SensorGrid::contains_mm`] accepts.
    pub fn active_area_mm(&self) -> ([f64; 2], [f64; 2]) {
        let lo = self.px_to_mm(&Vector2::zeros());
        let hi = self.px_to_mm(&Vector2::new(self.width_px as f64, self.height_px as f64));
        ([lo.x, lo.y], [hi.x, hi.y])
    }

    /// Half-diagonal of the active area (mm).
    pub fn half_diagonal_mm(&self) -> f64 {
        0.5 * self.pitch_mm() * (self.width_px as f64).hypot(self.height_px as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mm_px_round_trip() {
        let s = SensorGrid {
            pixel_pitch_um: 3.45,
            width_px: 2048,
            height_px: 1536,
            pivot_px: None,
        };
        let p = Vector2::new(1.2, -0.7);
        let px = s.mm_to_px(&p);
        assert!((px.x - (1024.0 + 1.2 / 0.00345)).abs() < 1e-9);
        assert!((s.px_to_mm(&px) - p).norm() < 1e-12);
        assert!(s.contains_mm(&Vector2::zeros()));
        assert!(!s.contains_mm(&Vector2::new(4.0, 0.0)));
    }
}
