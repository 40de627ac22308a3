//! Axis targets as requests give them (degrees and mm, any subset of the rig's axes), their
//! validation against this rig's axes and soft limits, and the answer of a request that starts
//! an operation. A leaf module: stage moves, sweep frames and `apply` all use it.

use super::error::ApiError;
use super::present;
use crate::acquisition::Acquisition;
use crate::optics::Axis;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};

/// Axis targets in degrees and mm, as moves and sweep frames give them; absent axes stay where
/// they are.
#[derive(Debug, Clone, Default, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(extend("minProperties" = 1))]
pub struct AxisTargets {
    #[serde(
        default,
        deserialize_with = "present::value",
        skip_serializing_if = "Option::is_none"
    )]
    #[schemars(with = "f64", range(min = -80.0, max = 80.0))]
    pub lens_tilt_deg: Option<f64>,
    #[serde(
        default,
        deserialize_with = "present::value",
        skip_serializing_if = "Option::is_none"
    )]
    #[schemars(with = "f64", range(min = -80.0, max = 80.0))]
    pub lens_swing_deg: Option<f64>,
    #[serde(
        default,
        deserialize_with = "present::value",
        skip_serializing_if = "Option::is_none"
    )]
    #[schemars(with = "f64", range(min = -80.0, max = 80.0))]
    pub sensor_tilt_deg: Option<f64>,
    #[serde(
        default,
        deserialize_with = "present::value",
        skip_serializing_if = "Option::is_none"
    )]
    #[schemars(with = "f64", range(min = -80.0, max = 80.0))]
    pub sensor_swing_deg: Option<f64>,
    #[serde(
        default,
        deserialize_with = "present::value",
        skip_serializing_if = "Option::is_none"
    )]
    #[schemars(with = "f64", extend("exclusiveMinimum" = 0))]
    pub sensor_distance_mm: Option<f64>,
}

/// The rig's axes and their soft limits (degrees or mm), read once for a whole request.
#[derive(Debug, Clone)]
pub struct RigAxes(Vec<(Axis, Option<(f64, f64)>)>);

impl RigAxes {
    pub fn of(acq: &Acquisition) -> RigAxes {
        RigAxes(
            acq.axes()
                .into_iter()
                .map(|a| (a, acq.stage().soft_limits(a)))
                .collect(),
        )
    }
}

pub use crate::acquisition::Validated;

impl AxisTargets {
    pub fn from_pairs(pairs: &[(Axis, f64)]) -> AxisTargets {
        let mut t = AxisTargets::default();
        for &(a, v) in pairs {
            *t.slot(a) = Some(v);
        }
        t
    }

    fn slot(&mut self, a: Axis) -> &mut Option<f64> {
        match a {
            Axis::LensTilt => &mut self.lens_tilt_deg,
            Axis::LensSwing => &mut self.lens_swing_deg,
            Axis::SensorTilt => &mut self.sensor_tilt_deg,
            Axis::SensorSwing => &mut self.sensor_swing_deg,
            Axis::SensorDistance => &mut self.sensor_distance_mm,
        }
    }

    fn get(&self, a: Axis) -> Option<f64> {
        match a {
            Axis::LensTilt => self.lens_tilt_deg,
            Axis::LensSwing => self.lens_swing_deg,
            Axis::SensorTilt => self.sensor_tilt_deg,
            Axis::SensorSwing => self.sensor_swing_deg,
            Axis::SensorDistance => self.sensor_distance_mm,
        }
    }

    fn pairs(&self) -> Vec<(Axis, f64)> {
        Axis::ALL
            .into_iter()
            .filter_map(|a| self.get(a).map(|v| (a, v)))
            .collect()
    }

    /// At least one target, each valid for the rig; `prefix` leads the field names.
    pub fn validate(&self, rig: &RigAxes, prefix: &str) -> Result<Validated, ApiError> {
        let v = self.validate_partial(rig, prefix)?;
        if v.targets().is_empty() {
            let detail = format!(
                "name at least one axis target: {}",
                Axis::ALL
                    .map(|a| format!("{}_{}", a.name(), a.external_unit()))
                    .join(", ")
            );
            // At the top level the body as a whole is at fault: no field to name (an empty
            // `field` would read as a field called "").
            return Err(if prefix.is_empty() {
                ApiError::problem(
                    422,
                    "no-targets",
                    "The request names no axis target",
                    detail,
                )
            } else {
                ApiError::invalid_field(prefix, detail)
            });
        }
        Ok(v)
    }

    /// As [`AxisTargets::validate`], none allowed.
    pub fn validate_partial(&self, rig: &RigAxes, prefix: &str) -> Result<Validated, ApiError> {
        let field = |a: Axis| {
            let name = format!("{}_{}", a.name(), a.external_unit());
            if prefix.is_empty() {
                name
            } else {
                format!("{prefix}.{name}")
            }
        };
        let pairs = self.pairs();
        for &(axis, value) in &pairs {
            if !value.is_finite() {
                return Err(ApiError::invalid_field(
                    field(axis),
                    "must be a finite number",
                ));
            }
            let Some(&(_, limits)) = rig.0.iter().find(|(a, _)| *a == axis) else {
                return Err(ApiError::invalid_field(
                    field(axis),
                    format!("{axis} is not an axis of this rig"),
                ));
            };
            if let Some((min, max)) = limits {
                if !(value >= min && value <= max) {
                    return Err(ApiError::invalid_field(
                        field(axis),
                        format!("{value} is outside the soft limits [{min}, {max}]"),
                    ));
                }
            }
        }
        Ok(Validated::checked(pairs))
    }
}

/// The answer to a request that starts an operation.
#[derive(Serialize, schemars::JsonSchema)]
pub struct Accepted {
    pub id: u64,
    pub url: String,
}

pub fn accepted(id: u64) -> Response {
    let url = format!("/v1/operations/{id}");
    (
        StatusCode::ACCEPTED,
        [(header::LOCATION, url.clone())],
        Json(Accepted { id, url }),
    )
        .into_response()
}
