//! A calibration profile: what `scheimd calibrate --out` writes and a config names
//! (`calibration = "path"`), read back into the rig the optics use ([`RigOptics`]).
//!
//! The file is the whole calibration result (`api::calibration::CalibrationResult`); this reads
//! the part the daemon needs: the fitted parameters under the simulator truth's names, the
//! nominal lens and sensor they were fitted against, and the provenance. A profile fitted against
//! another lens or sensor than the config's is refused: its zeros and pupil offset are relative
//! to that lens, and would be wrong for this one.

use crate::optics::frames::rotation;
use crate::optics::{InvalidInput, Lens, RigGeometry, RigOptics, SensorGrid};
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// When and from what a calibration was solved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Provenance {
    /// When the calibration was solved (UTC, RFC 3339).
    pub date: String,
    pub software: String,
    pub views: usize,
    pub corners: usize,
}

/// The axis zeros a profile gives (degrees, mm); absent: held at zero (an axis that never
/// moved in the views).
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProfileAxisZero {
    pub lens_tilt_deg: f64,
    pub lens_swing_deg: f64,
    pub sensor_tilt_deg: f64,
    pub sensor_distance_mm: f64,
}

/// The fitted rig (`parameters` of a result), degrees, mm and pixels.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileParameters {
    #[serde(default)]
    pub axis_zero: ProfileAxisZero,
    /// The sensor's orientation at axis zero, OPTICS.md's beta, and its roll about its normal.
    pub sensor_tilt_deg: f64,
    pub sensor_swing_deg: f64,
    pub sensor_roll_deg: f64,
    pub pivot_px: [f64; 2],
    pub pixel_aspect: f64,
    pub entrance_pupil_mm: f64,
    #[serde(default)]
    pub eps1_mm: f64,
    #[serde(default)]
    pub eps2_mm: f64,
}

/// The fitted parameters' covariance, in the units `parameters` gives them (degrees, mm, px):
/// `matrix[i][j]` for `parameters[i]`, `parameters[j]` (names as in `parameters`, dotted).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Covariance {
    pub parameters: Vec<String>,
    pub matrix: Vec<Vec<f64>>,
}

impl Covariance {
    /// The covariance of a fit: every fitted parameter (held ones left out) in external units.
    pub fn of(fit: &super::Fit, fitted: &[super::Param]) -> Covariance {
        let scale = |p: super::Param| {
            if p.is_angle() {
                180.0 / std::f64::consts::PI
            } else {
                1.0
            }
        };
        let kept: Vec<super::Param> = fitted
            .iter()
            .copied()
            .filter(|p| fit.std[p.index()].is_some())
            .collect();
        Covariance {
            parameters: kept.iter().map(|p| p.name().to_string()).collect(),
            matrix: kept
                .iter()
                .map(|p| {
                    kept.iter()
                        .map(|q| fit.covariance[p.index()][q.index()] * scale(*p) * scale(*q))
                        .collect()
                })
                .collect(),
        }
    }
}

impl ProfileParameters {
    /// The parameters with `name` (as in [`Covariance::parameters`]) moved by `delta`; `None`
    /// for a name it does not have.
    pub fn moved(&self, name: &str, delta: f64) -> Option<ProfileParameters> {
        let mut p = *self;
        let z = &mut p.axis_zero;
        let v = match name {
            "axis_zero.lens_tilt_deg" => &mut z.lens_tilt_deg,
            "axis_zero.lens_swing_deg" => &mut z.lens_swing_deg,
            "axis_zero.sensor_tilt_deg" => &mut z.sensor_tilt_deg,
            "axis_zero.sensor_distance_mm" => &mut z.sensor_distance_mm,
            "sensor_tilt_deg" => &mut p.sensor_tilt_deg,
            "sensor_swing_deg" => &mut p.sensor_swing_deg,
            "sensor_roll_deg" => &mut p.sensor_roll_deg,
            "pivot_px[0]" => &mut p.pivot_px[0],
            "pivot_px[1]" => &mut p.pivot_px[1],
            "pixel_aspect" => &mut p.pixel_aspect,
            "entrance_pupil_mm" => &mut p.entrance_pupil_mm,
            "eps1_mm" => &mut p.eps1_mm,
            "eps2_mm" => &mut p.eps2_mm,
            _ => return None,
        };
        *v += delta;
        Some(p)
    }
}

/// What the daemon reads of a profile file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Profile {
    /// `moving_pupil` or `fixed_pupil`.
    pub model: String,
    pub rms_px: f64,
    pub parameters: ProfileParameters,
    /// The nominal lens and sensor the fit started from (and holds known: f, m_p, the pupils'
    /// spacing, the pixel pitch).
    pub lens: Lens,
    pub sensor: SensorGrid,
    pub provenance: Provenance,
    /// Absent in a profile written before it was kept: then no uncertainty is propagated.
    #[serde(default)]
    pub covariance: Option<Covariance>,
}

/// Largest angle (deg) or length (mm) a profile's zero or mount may be: past it the profile is
/// of another rig, or broken.
const MAX_OFFSET: f64 = 10.0;

impl Profile {
    /// Reads a profile's JSON text; the error names the field.
    pub fn parse(text: &str) -> Result<Profile, InvalidInput> {
        let p: Profile = serde_json::from_str(text).map_err(|e| {
            InvalidInput::new("calibration", format!("not a calibration profile: {e}"))
        })?;
        p.validate()?;
        Ok(p)
    }

    fn validate(&self) -> Result<(), InvalidInput> {
        let q = &self.parameters;
        let z = &q.axis_zero;
        for (name, v) in [
            ("axis_zero.lens_tilt_deg", z.lens_tilt_deg),
            ("axis_zero.lens_swing_deg", z.lens_swing_deg),
            ("axis_zero.sensor_tilt_deg", z.sensor_tilt_deg),
            ("axis_zero.sensor_distance_mm", z.sensor_distance_mm),
            ("sensor_tilt_deg", q.sensor_tilt_deg),
            ("sensor_swing_deg", q.sensor_swing_deg),
            ("sensor_roll_deg", q.sensor_roll_deg),
        ] {
            if !(v.is_finite() && v.abs() <= MAX_OFFSET) {
                return Err(InvalidInput::new(
                    format!("calibration.parameters.{name}"),
                    format!("{v} is no rig's error (at most {MAX_OFFSET} degrees or mm)"),
                ));
            }
        }
        for (name, v) in [
            ("pivot_px[0]", q.pivot_px[0]),
            ("pivot_px[1]", q.pivot_px[1]),
            ("pixel_aspect", q.pixel_aspect),
            ("entrance_pupil_mm", q.entrance_pupil_mm),
            ("eps1_mm", q.eps1_mm),
            ("eps2_mm", q.eps2_mm),
        ] {
            if !v.is_finite() {
                return Err(InvalidInput::new(
                    format!("calibration.parameters.{name}"),
                    "not a number",
                ));
            }
        }
        if let Some(c) = &self.covariance {
            let n = c.parameters.len();
            if c.matrix.len() != n || c.matrix.iter().any(|r| r.len() != n) {
                return Err(InvalidInput::new(
                    "calibration.covariance.matrix",
                    format!("must be {n} x {n}, one row and column per parameter"),
                ));
            }
            if let Some(bad) = c.parameters.iter().find(|k| q.moved(k, 0.0).is_none()) {
                return Err(InvalidInput::new(
                    "calibration.covariance.parameters",
                    format!("{bad:?} is no calibration parameter"),
                ));
            }
            if c.matrix.iter().flatten().any(|v| !v.is_finite())
                || (0..n).any(|i| c.matrix[i][i] < 0.0)
            {
                return Err(InvalidInput::new(
                    "calibration.covariance.matrix",
                    "not a covariance (a number is missing, or a variance is negative)",
                ));
            }
        }
        self.lens
            .validate()
            .and_then(|_| self.sensor.validate())
            .map_err(|e| InvalidInput::new(format!("calibration.{}", e.field), e.message))?;
        Ok(())
    }

    /// The rig the profile measured, for a config whose lens and sensor are `lens` and `sensor`:
    /// the lens moved along its axis to the fitted entrance pupil (both pupils and the principal
    /// planes with it), the sensor's pivot pixel where it was found, the axes' zeros and the
    /// sensor's mount. Refused (naming `calibration`) when the profile was fitted against
    /// another lens or sensor.
    pub fn rig_optics(&self, lens: &Lens, sensor: &SensorGrid) -> Result<RigOptics, InvalidInput> {
        self.rig_optics_with(&self.parameters, lens, sensor)
    }

    /// [`Profile::rig_optics`] with other parameter values (for propagating the covariance).
    pub fn rig_optics_with(
        &self,
        q: &ProfileParameters,
        lens: &Lens,
        sensor: &SensorGrid,
    ) -> Result<RigOptics, InvalidInput> {
        if self.lens != *lens {
            return Err(InvalidInput::new(
                "calibration",
                format!(
                    "fitted against another lens ({:?}) than the config's ({lens:?})",
                    self.lens
                ),
            ));
        }
        let same_grid = self.sensor.pixel_pitch_um == sensor.pixel_pitch_um
            && self.sensor.width_px == sensor.width_px
            && self.sensor.height_px == sensor.height_px;
        if !same_grid {
            return Err(InvalidInput::new(
                "calibration",
                format!(
                    "fitted against another sensor ({:?}) than the config's ({sensor:?})",
                    self.sensor
                ),
            ));
        }
        let shift = q.entrance_pupil_mm - lens.entrance_pupil_mm;
        let true_lens = Lens {
            entrance_pupil_mm: lens.entrance_pupil_mm + shift,
            exit_pupil_mm: lens.exit_pupil_mm + shift,
            ..*lens
        };
        true_lens.validate().map_err(|e| {
            InvalidInput::new("calibration.parameters.entrance_pupil_mm", e.message)
        })?;
        let d = f64::to_radians;
        let roll: Matrix3<f64> =
            Rotation3::from_axis_angle(&Vector3::z_axis(), d(q.sensor_roll_deg)).into_inner();
        Ok(RigOptics {
            lens: true_lens,
            sensor: SensorGrid {
                pivot_px: Some(q.pivot_px),
                ..*sensor
            },
            geometry: RigGeometry {
                lens_tilt_zero: d(q.axis_zero.lens_tilt_deg),
                lens_swing_zero: d(q.axis_zero.lens_swing_deg),
                sensor_tilt_zero: d(q.axis_zero.sensor_tilt_deg),
                sensor_distance_zero_mm: q.axis_zero.sensor_distance_mm,
                sensor_mount: rotation(d(q.sensor_tilt_deg), d(q.sensor_swing_deg)) * roll,
            },
        })
    }
}

/// The calibration a daemon runs with: the profile, where it was read from, and the rig it
/// makes of the config's lens and sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct ActiveCalibration {
    pub path: std::path::PathBuf,
    pub profile: Profile,
    pub rig: RigOptics,
}

/// What `GET /v1/status` says of the active calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CalibrationInfo {
    /// The profile file, as the config names it resolved against the config's directory.
    pub path: String,
    pub model: String,
    pub rms_px: f64,
    pub provenance: Provenance,
}

impl ActiveCalibration {
    pub fn info(&self) -> CalibrationInfo {
        CalibrationInfo {
            path: self.path.display().to_string(),
            model: self.profile.model.clone(),
            rms_px: self.profile.rms_px,
            provenance: self.profile.provenance.clone(),
        }
    }
}
