//! A focus or volume request about the daemon's own rig (REST, `lens` left out): the rig's lens
//! and sensor as calibrated fill in, the request's `pose` and `limits` are the stage's axis
//! positions and soft limits, and the optics run in the optical pose they give
//! ([`crate::optics::RigGeometry`]). The answer's poses go back to axis positions, so that
//! `apply` and a sweep move the stage to where the model put the plane of sharp focus.

use crate::calibration::profile::{ActiveCalibration, CalibrationInfo};
use crate::optics::{Axis, AxisLimits, Imaging, InvalidInput, Pose, RigOptics};
use nalgebra::Vector3;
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
    /// The active calibration (its profile's parameters and covariance give the uncertainty).
    pub calibration: Option<std::sync::Arc<ActiveCalibration>>,
}

/// One standard deviation of where the plane of sharp focus lies at an answer's axes,
/// propagated to first order from the calibration's covariance (`J C J^T`, the Jacobian by
/// central differences of one standard deviation through the rig the profile makes and the
/// model's plane of sharp focus at those axes).
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FocusUncertainty {
    /// Where it is measured: the requested plane's point (focus) or the volume's centre ({C}).
    pub at_mm: [f64; 3],
    /// The plane's position along z of {C} through `at_mm` (mm).
    pub offset_mm: f64,
    /// Its tilt about the x and the y axis of {C} (deg).
    pub tilt_deg: [f64; 2],
}

/// The plane of sharp focus of `optics` at `axes`: where it crosses the line along z through
/// `at` (mm), and its normal's angles about x and y (rad).
fn plane_measure(optics: &RigOptics, axes: &Pose, at: &Vector3<f64>) -> Option<[f64; 3]> {
    let im = Imaging::new(&optics.lens, &optics.geometry.optical(axes)).ok()?;
    let p = im.plane_of_sharp_focus()?;
    let n = if p.normal.z < 0.0 {
        -p.normal
    } else {
        p.normal
    };
    let d = if p.normal.z < 0.0 {
        -p.offset_mm
    } else {
        p.offset_mm
    };
    if n.z.abs() < 1e-9 {
        return None;
    }
    let z = (d - n.x * at.x - n.y * at.y) / n.z;
    Some([z, (-n.y).atan2(n.z), n.x.atan2(n.z)])
}

/// Added to an answer computed for the daemon's rig: its `pose` fields are axis positions,
/// and this is the model's side of them.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct RigAnswer {
    /// The optical pose (OPTICS.md's angles and sensor distance) of the answer's `pose`.
    pub optical_pose: Pose,
    /// The calibration that maps the two; null: the config's rig as written (they are equal).
    pub calibration: Option<CalibrationInfo>,
    /// How well the calibration knows where the plane of sharp focus of `pose` lies; null
    /// without a calibration (or one without a covariance).
    pub uncertainty: Option<FocusUncertainty>,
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
    /// in the mount's tilt (the map is the identity plus the mount's few tenths of a degree).
    /// The targets an answer moves to are checked against the stage's own limits again before
    /// any move, so an answer at an optical limit can be refused, never driven past it.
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
            // Not `clamp`: it panics on a reversed pair, which the solve refuses by name later.
            let v = a.to_external(optical.get(*a)).max(l.min).min(l.max);
            if v.is_finite() {
                optical.set(*a, a.to_internal(v));
            }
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

    /// The rig's side of an answer whose axis positions are `axes` (optical pose
    /// `optical_pose`), its uncertainty measured at `at` ({C}).
    pub fn answer(&self, optical_pose: Pose, axes: &Pose, at: &Vector3<f64>) -> RigAnswer {
        RigAnswer {
            optical_pose,
            calibration: self.calibration.as_ref().map(|c| c.info()),
            uncertainty: self.uncertainty(axes, at),
        }
    }

    /// [`FocusUncertainty`] at the axis positions `axes`.
    pub fn uncertainty(&self, axes: &Pose, at: &Vector3<f64>) -> Option<FocusUncertainty> {
        let profile = &self.calibration.as_ref()?.profile;
        let cov = profile.covariance.as_ref()?;
        let at_rig = |q| {
            let optics = profile
                .rig_optics_with(&q, &profile.lens, &profile.sensor)
                .ok()?;
            plane_measure(&optics, axes, at)
        };
        // Per parameter, the measure's change per unit of it.
        let mut jac = Vec::with_capacity(cov.parameters.len());
        for (k, name) in cov.parameters.iter().enumerate() {
            let h = cov.matrix[k][k].sqrt();
            if !(h > 0.0) {
                jac.push([0.0; 3]);
                continue;
            }
            let up = at_rig(profile.parameters.moved(name, h)?)?;
            let down = at_rig(profile.parameters.moved(name, -h)?)?;
            jac.push([0, 1, 2].map(|i| (up[i] - down[i]) / (2.0 * h)));
        }
        let var = |i: usize| {
            let mut v = 0.0;
            for (a, ja) in jac.iter().enumerate() {
                for (b, jb) in jac.iter().enumerate() {
                    v += ja[i] * cov.matrix[a][b] * jb[i];
                }
            }
            v.max(0.0).sqrt()
        };
        Some(FocusUncertainty {
            at_mm: (*at).into(),
            offset_mm: var(0),
            tilt_deg: [var(1).to_degrees(), var(2).to_degrees()],
        })
    }
}
