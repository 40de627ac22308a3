//! Where the five focus axes of the rig stand, and which of them a solver may move.
//!
//! Inside the optics a pose is radians and mm; on the wire (serde) it is degrees and mm, with the
//! unit in every field name. The conversion happens here, once.

use super::error::{finite, InvalidInput, Result};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The rig's focus axes, in the order of [`Pose::to_vector`].
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// alpha_x: lens rotation about the x axis of {C}.
    LensTilt,
    /// alpha_y: lens rotation about the new y axis.
    LensSwing,
    /// beta_x: sensor rotation about the x axis of {C}.
    SensorTilt,
    /// beta_y: sensor rotation about the new y axis.
    SensorSwing,
    /// z'_o: sensor pivot position along the z axis of {C}.
    SensorDistance,
}

impl Axis {
    pub const ALL: [Axis; 5] = [
        Axis::LensTilt,
        Axis::LensSwing,
        Axis::SensorTilt,
        Axis::SensorSwing,
        Axis::SensorDistance,
    ];

    /// Position in [`Pose::to_vector`].
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            Axis::LensTilt => "lens_tilt",
            Axis::LensSwing => "lens_swing",
            Axis::SensorTilt => "sensor_tilt",
            Axis::SensorSwing => "sensor_swing",
            Axis::SensorDistance => "sensor_distance",
        }
    }

    /// Angular axes are degrees outside and radians inside; the distance is mm everywhere.
    pub fn is_angular(self) -> bool {
        !matches!(self, Axis::SensorDistance)
    }

    /// External unit (degrees or mm) -> internal unit (radians or mm).
    pub fn to_internal(self, external: f64) -> f64 {
        if self.is_angular() {
            external.to_radians()
        } else {
            external
        }
    }

    /// Internal unit -> external unit.
    pub fn to_external(self, internal: f64) -> f64 {
        if self.is_angular() {
            internal.to_degrees()
        } else {
            internal
        }
    }

    pub fn external_unit(self) -> &'static str {
        if self.is_angular() {
            "deg"
        } else {
            "mm"
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Positions of the five focus axes. Radians and mm (inside); on the wire [`PoseDeg`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(from = "PoseDeg", into = "PoseDeg")]
#[schemars(description = "Positions of the five focus axes: degrees and mm.")]
pub struct Pose {
    /// alpha_x (rad).
    pub lens_tilt: f64,
    /// alpha_y (rad).
    pub lens_swing: f64,
    /// beta_x (rad).
    pub sensor_tilt: f64,
    /// beta_y (rad).
    pub sensor_swing: f64,
    /// z'_o (mm), > 0.
    pub sensor_distance_mm: f64,
}

/// The wire form of [`Pose`]: degrees and mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseDeg {
    #[serde(default, deserialize_with = "rotation_deg")]
    #[schemars(range(min = -80.0, max = 80.0))]
    pub lens_tilt_deg: f64,
    #[serde(default, deserialize_with = "rotation_deg")]
    #[schemars(range(min = -80.0, max = 80.0))]
    pub lens_swing_deg: f64,
    #[serde(default, deserialize_with = "rotation_deg")]
    #[schemars(range(min = -80.0, max = 80.0))]
    pub sensor_tilt_deg: f64,
    #[serde(default, deserialize_with = "rotation_deg")]
    #[schemars(range(min = -80.0, max = 80.0))]
    pub sensor_swing_deg: f64,
    /// z'_o (mm): the sensor lies behind the lens pivot.
    #[schemars(range(
        min = super::wire::MIN_SENSOR_DISTANCE_MM,
        max = super::wire::MAX_SENSOR_DISTANCE_MM
    ))]
    pub sensor_distance_mm: f64,
}

/// A rotation in degrees within the model's +-80 (checked in degrees, as sent: 80.00000000000003
/// is past the documented maximum, though in radians it rounds onto the limit).
fn rotation_deg<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v.abs() > 80.0 {
        return Err(serde::de::Error::custom(format!(
            "{v} deg is beyond the model's +-80 deg"
        )));
    }
    Ok(v)
}

impl From<PoseDeg> for Pose {
    fn from(p: PoseDeg) -> Self {
        Pose {
            lens_tilt: p.lens_tilt_deg.to_radians(),
            lens_swing: p.lens_swing_deg.to_radians(),
            sensor_tilt: p.sensor_tilt_deg.to_radians(),
            sensor_swing: p.sensor_swing_deg.to_radians(),
            sensor_distance_mm: p.sensor_distance_mm,
        }
    }
}

impl From<Pose> for PoseDeg {
    fn from(p: Pose) -> Self {
        PoseDeg {
            lens_tilt_deg: p.lens_tilt.to_degrees(),
            lens_swing_deg: p.lens_swing.to_degrees(),
            sensor_tilt_deg: p.sensor_tilt.to_degrees(),
            sensor_swing_deg: p.sensor_swing.to_degrees(),
            sensor_distance_mm: p.sensor_distance_mm,
        }
    }
}

/// The largest rotation of the lens or the sensor that the model accepts: past 80 degrees the
/// image plane is nearly parallel to the rays and no real rig goes there.
pub const MAX_ROTATION_RAD: f64 = 80.0 * std::f64::consts::PI / 180.0;

impl Pose {
    pub fn fronto_parallel(sensor_distance_mm: f64) -> Pose {
        Pose {
            lens_tilt: 0.0,
            lens_swing: 0.0,
            sensor_tilt: 0.0,
            sensor_swing: 0.0,
            sensor_distance_mm,
        }
    }

    /// `[lens_tilt, lens_swing, sensor_tilt, sensor_swing, sensor_distance]` in rad, rad, rad,
    /// rad, mm.
    pub fn to_vector(&self) -> [f64; 5] {
        [
            self.lens_tilt,
            self.lens_swing,
            self.sensor_tilt,
            self.sensor_swing,
            self.sensor_distance_mm,
        ]
    }

    pub fn from_vector(q: &[f64; 5]) -> Pose {
        Pose {
            lens_tilt: q[0],
            lens_swing: q[1],
            sensor_tilt: q[2],
            sensor_swing: q[3],
            sensor_distance_mm: q[4],
        }
    }

    pub fn get(&self, axis: Axis) -> f64 {
        self.to_vector()[axis.index()]
    }

    pub fn set(&mut self, axis: Axis, value: f64) {
        let mut q = self.to_vector();
        q[axis.index()] = value;
        *self = Pose::from_vector(&q);
    }

    /// Finite values, rotations within +-80 degrees, a positive sensor distance.
    pub fn validate(&self) -> Result<()> {
        for axis in Axis::ALL {
            let v = self.get(axis);
            let field = format!("pose.{}_{}", axis.name(), axis.external_unit());
            finite(&field, v)?;
            // The hair of slack: 80 degrees as a request gives it converts to radians a bit off
            // the constant's own rounding.
            if axis.is_angular() && v.abs() > MAX_ROTATION_RAD * (1.0 + 1e-12) {
                return Err(InvalidInput::new(
                    field,
                    format!("{:.3} deg is beyond the model's +-80 deg", v.to_degrees()),
                ));
            }
        }
        use super::wire::{MAX_SENSOR_DISTANCE_MM, MIN_SENSOR_DISTANCE_MM};
        if !(self.sensor_distance_mm >= MIN_SENSOR_DISTANCE_MM
            && self.sensor_distance_mm <= MAX_SENSOR_DISTANCE_MM)
        {
            return Err(InvalidInput::new(
                "pose.sensor_distance_mm",
                format!(
                    "must be within [{MIN_SENSOR_DISTANCE_MM}, {MAX_SENSOR_DISTANCE_MM}] mm (the \
                     sensor lies behind the lens pivot, at +z), got {}",
                    self.sensor_distance_mm
                ),
            ));
        }
        Ok(())
    }
}

/// Soft limits of one axis in external units (degrees or mm), as config and requests give them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AxisLimits {
    pub min: f64,
    pub max: f64,
}

/// Per-axis soft limits in internal units; `None` means unlimited.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Limits {
    bounds: [Option<(f64, f64)>; 5],
}

impl Limits {
    pub fn none() -> Limits {
        Limits::default()
    }

    /// From external-unit limits, validated: finite and `min <= max`.
    pub fn from_external<'a>(
        limits: impl IntoIterator<Item = (Axis, &'a AxisLimits)>,
        field_prefix: &str,
    ) -> Result<Limits> {
        let mut out = Limits::default();
        for (axis, l) in limits {
            let field = format!("{field_prefix}.{}", axis.name());
            let m = super::wire::MAX_COORD_MM;
            super::wire::within(&format!("{field}.min"), l.min, -m, m)?;
            super::wire::within(&format!("{field}.max"), l.max, -m, m)?;
            if l.min > l.max {
                return Err(InvalidInput::new(
                    field,
                    format!("min {} is greater than max {}", l.min, l.max),
                ));
            }
            out.bounds[axis.index()] = Some((axis.to_internal(l.min), axis.to_internal(l.max)));
        }
        Ok(out)
    }

    pub fn set(&mut self, axis: Axis, min: f64, max: f64) {
        self.bounds[axis.index()] = Some((min, max));
    }

    pub fn get(&self, axis: Axis) -> Option<(f64, f64)> {
        self.bounds[axis.index()]
    }

    /// `v` clamped into the axis's limits.
    pub fn clamp(&self, axis: Axis, v: f64) -> f64 {
        match self.get(axis) {
            Some((lo, hi)) => v.clamp(lo, hi),
            None => v,
        }
    }

    pub fn contains(&self, axis: Axis, v: f64) -> bool {
        self.get(axis).is_none_or(|(lo, hi)| v >= lo && v <= hi)
    }
}

/// The set of axes a solver may move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AxisSet(u8);

impl AxisSet {
    pub fn empty() -> AxisSet {
        AxisSet(0)
    }

    pub fn all() -> AxisSet {
        AxisSet(0b11111)
    }

    pub fn of(axes: &[Axis]) -> AxisSet {
        let mut s = AxisSet::empty();
        for &a in axes {
            s.insert(a);
        }
        s
    }

    pub fn insert(&mut self, a: Axis) {
        self.0 |= 1 << a.index();
    }

    pub fn contains(&self, a: Axis) -> bool {
        self.0 & (1 << a.index()) != 0
    }

    pub fn is_empty(&self) -> bool {
        self.0 == 0
    }

    pub fn len(&self) -> usize {
        self.0.count_ones() as usize
    }

    pub fn iter(&self) -> impl Iterator<Item = Axis> + '_ {
        Axis::ALL.into_iter().filter(|a| self.contains(*a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_serializes_in_degrees() {
        let p = Pose {
            lens_tilt: 0.1,
            lens_swing: 0.0,
            sensor_tilt: -0.2,
            sensor_swing: 0.0,
            sensor_distance_mm: 160.0,
        };
        let v = serde_json::to_value(p).unwrap();
        assert!((v["lens_tilt_deg"].as_f64().unwrap() - 0.1f64.to_degrees()).abs() < 1e-12);
        let back: Pose = serde_json::from_value(v).unwrap();
        assert!((back.lens_tilt - 0.1).abs() < 1e-15);
        assert!((back.sensor_tilt + 0.2).abs() < 1e-15);
    }

    #[test]
    fn unknown_pose_field_is_rejected() {
        let r: std::result::Result<Pose, _> =
            serde_json::from_str(r#"{"sensor_distance_mm": 10, "lens_tilt": 3}"#);
        assert!(r.unwrap_err().to_string().contains("lens_tilt"));
    }

    #[test]
    fn validation_names_the_field() {
        let mut p = Pose::fronto_parallel(100.0);
        p.sensor_swing = 90f64.to_radians();
        assert_eq!(p.validate().unwrap_err().field, "pose.sensor_swing_deg");
        let p = Pose::fronto_parallel(-1.0);
        assert_eq!(p.validate().unwrap_err().field, "pose.sensor_distance_mm");
    }

    #[test]
    fn limits_convert_degrees() {
        let l = AxisLimits {
            min: -10.0,
            max: 5.0,
        };
        let lim = Limits::from_external([(Axis::LensTilt, &l)], "limits").unwrap();
        let (lo, hi) = lim.get(Axis::LensTilt).unwrap();
        assert!((lo + 10f64.to_radians()).abs() < 1e-15 && (hi - 5f64.to_radians()).abs() < 1e-15);
        let bad = AxisLimits { min: 1.0, max: 0.0 };
        let e = Limits::from_external([(Axis::SensorDistance, &bad)], "limits").unwrap_err();
        assert_eq!(e.field, "limits.sensor_distance");
    }
}
