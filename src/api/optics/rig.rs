//! A focus or volume request about the daemon's own rig (REST, `lens` left out): the rig's lens
//! and sensor as calibrated fill in, the request's `pose` and `limits` are the stage's axis
//! positions and soft limits, and the optics run in the optical pose they give
//! ([`crate::optics::RigGeometry`]). The answer's poses go back to axis positions, so that
//! `apply` and a sweep move the stage to where the model put the plane of sharp focus.

use crate::calibration::profile::CalibrationInfo;
use crate::optics::{Axis, AxisLimits, InvalidInput, Pose, RigOptics};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What the daemon knows of its rig when a request leaves the rig to it.
#[derive(Debug, Clone)]
pub struct RigContext {
    pub optics: RigOptics,
    /// Where the axes stand now (all measured), if known.
    pub axes_now: Option<Pose>,
    /// The stage's soft limits (degrees and mm, axis positions).
    pub soft_limits: BTreeMap<Axis, AxisLimits>,
    pub calibration: Option<CalibrationInfo>,
}

/// Added to an answer computed for the daemon's rig: its `pose` fields are axis positions,
/// and this is the model's side of them.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RigAnswer {
    /// The optical pose (OPTICS.md's angles and sensor distance) of the answer's `pose`.
    pub optical_pose: Pose,
    /// The calibration that maps the two; null: the config's rig as written (they are equal).
    pub calibration: Option<CalibrationInfo>,
}

impl RigContext {
    /// The optical pose at the axis positions `axes`.
    pub fn optical(&self, axes: &Pose) -> Pose {
        self.optics.geometry.optical(axes)
    }

    /// The request's axis pose: as sent, else where the axes stand now.
    pub fn axes_pose(&self, sent: Option<Pose>) -> Result<Pose, InvalidInput> {
        sent.or(self.axes_now).ok_or_else(|| {
            InvalidInput::new(
                "pose",
                "the rig's axes are not all known (home them, or send pose)",
            )
        })
    }

    /// Axis limits (as sent, else the soft limits) moved into the optical pose at `axes`:
    /// each by the difference of the optical and the axis value there. Exact for the lens and
    /// the sensor distance (their zeros are offsets); for the sensor's angles, to first order
    /// in the mount's tilt (a tenth of a millidegree over a real mount's range). The targets
    /// an answer moves to are checked against the stage's own limits again before any move.
    pub fn optical_limits(
        &self,
        sent: &BTreeMap<Axis, AxisLimits>,
        axes: &Pose,
    ) -> BTreeMap<Axis, AxisLimits> {
        let limits = if sent.is_empty() {
            &self.soft_limits
        } else {
            sent
        };
        let optical = self.optical(axes);
        limits
            .iter()
            .map(|(a, l)| {
                let shift = a.to_external(optical.get(*a)) - a.to_external(axes.get(*a));
                (
                    *a,
                    AxisLimits {
                        min: l.min + shift,
                        max: l.max + shift,
                    },
                )
            })
            .collect()
    }

    /// Where a solve starts, in the optical pose, and the limits it keeps: those of the axes it
    /// may move (`moving`; the others stay where they stand, within their limits or not), and
    /// each moving axis's start brought within its limits (after homing, an axis may rest
    /// outside them: the answer is a target inside).
    pub fn start(
        &self,
        moving: &[Axis],
        sent: &BTreeMap<Axis, AxisLimits>,
        axes: &Pose,
    ) -> (Pose, BTreeMap<Axis, AxisLimits>) {
        let mut limits = self.optical_limits(sent, axes);
        limits.retain(|a, _| moving.contains(a));
        let mut optical = self.optical(axes);
        for (a, l) in &limits {
            let v = a.to_external(optical.get(*a)).clamp(l.min, l.max);
            optical.set(*a, a.to_internal(v));
        }
        (optical, limits)
    }

    /// The axis positions for an optical pose of an answer (`field` names it in the error).
    pub fn axes_for(&self, optical: &Pose, field: &str) -> Result<Pose, InvalidInput> {
        self.optics.geometry.axes_for(optical).ok_or_else(|| {
            InvalidInput::new(
                field,
                "the sensor's mount cannot turn its normal there (no axis positions give it)",
            )
        })
    }

    pub fn answer(&self, optical_pose: Pose) -> RigAnswer {
        RigAnswer {
            optical_pose,
            calibration: self.calibration.clone(),
        }
    }
}
