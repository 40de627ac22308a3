//! What the simulated rig truly is and what it truly did, which the daemon never reads: how
//! the rig differs from its config (`SimTruth`, `[sim.truth]`: what calibration must find) and
//! where the axes were during each exposure (`ExposureLog`: what a test compares a sweep's
//! labels with).

use super::optical_rig;
use crate::optics::{Lens, Pose};
use scheim_sim::aberration::{Aberrations, PupilMotion, RadialDistortion};
use scheim_sim::raytrace::OpticalRig;

/// How the simulated rig truly differs from its config: what calibration must find, and what
/// the daemon is never told. Only the simulated camera reads it (`[sim.truth]` in a config).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimTruth {
    /// Each axis's true optical position where the stage reports zero of it: the true pose is
    /// the reported one plus these (degrees, and mm for the sensor distance).
    pub axis_zero: AxisZero,
    /// The sensor off square in its mount: [tilt, swing] degrees, at every axis position.
    pub sensor_tilt_error_deg: [f64; 2],
    /// The sensor rolled about its own normal (degrees).
    pub sensor_roll_error_deg: f64,
    /// Where the sensor's pivot truly falls on the pixel grid (pixels from the top-left
    /// corner); none: where the config's sensor says (its centre by default).
    pub pivot_px: Option<[f64; 2]>,
    /// Where the lens's entrance pupil truly sits along its axis from the lens pivot (mm; the
    /// principal planes and the exit pupil move with it); none: where the config's lens says.
    pub entrance_pupil_mm: Option<f64>,
    /// Seed 001's moving entrance pupil (Eq. 5): the lens distorts.
    pub entrance_pupil_motion: Option<PupilMotion>,
    /// Brown-Conrady radial distortion of the chief rays.
    pub radial_distortion: Option<RadialDistortion>,
}

/// Largest |eps| (mm) the truth takes: a few focal lengths of pupil motion is no lens.
const MAX_EPS_MM: f64 = 5000.0;

/// Per-axis zero offsets of [`SimTruth`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AxisZero {
    pub lens_tilt_deg: f64,
    pub lens_swing_deg: f64,
    pub sensor_tilt_deg: f64,
    pub sensor_swing_deg: f64,
    pub sensor_distance_mm: f64,
}

impl SimTruth {
    /// Problems with the numbers, naming the field (under `prefix`).
    pub fn validate(&self, prefix: &str) -> Result<(), crate::optics::InvalidInput> {
        use crate::optics::error::finite;
        let z = &self.axis_zero;
        for (name, v) in [
            ("axis_zero.lens_tilt_deg", z.lens_tilt_deg),
            ("axis_zero.lens_swing_deg", z.lens_swing_deg),
            ("axis_zero.sensor_tilt_deg", z.sensor_tilt_deg),
            ("axis_zero.sensor_swing_deg", z.sensor_swing_deg),
            ("axis_zero.sensor_distance_mm", z.sensor_distance_mm),
            ("sensor_tilt_error_deg[0]", self.sensor_tilt_error_deg[0]),
            ("sensor_tilt_error_deg[1]", self.sensor_tilt_error_deg[1]),
            ("sensor_roll_error_deg", self.sensor_roll_error_deg),
        ] {
            finite(&format!("{prefix}.{name}"), v)?;
            if v.abs() > 10.0 {
                return Err(crate::optics::InvalidInput::new(
                    format!("{prefix}.{name}"),
                    format!("{v} is no manufacturing error (at most 10 degrees or mm)"),
                ));
            }
        }
        if let Some([u, v]) = self.pivot_px {
            finite(&format!("{prefix}.pivot_px[0]"), u)?;
            finite(&format!("{prefix}.pivot_px[1]"), v)?;
        }
        if let Some(d) = self.entrance_pupil_mm {
            let name = format!("{prefix}.entrance_pupil_mm");
            finite(&name, d)?;
            crate::optics::wire::within(
                &name,
                d,
                -crate::optics::wire::MAX_PUPIL_OFFSET_MM,
                crate::optics::wire::MAX_PUPIL_OFFSET_MM,
            )?;
        }
        if let Some(m) = self.entrance_pupil_motion {
            for (name, v) in [("eps1_mm", m.eps1_mm), ("eps2_mm", m.eps2_mm)] {
                let name = format!("{prefix}.entrance_pupil_motion.{name}");
                finite(&name, v)?;
                crate::optics::wire::within(&name, v, -MAX_EPS_MM, MAX_EPS_MM)?;
            }
        }
        if let Some(d) = self.radial_distortion {
            for (name, v) in [("k1", d.k1), ("k2", d.k2)] {
                finite(&format!("{prefix}.radial_distortion.{name}"), v)?;
            }
        }
        Ok(())
    }

    /// The lens as it truly is: the config's, moved along its axis to the true entrance pupil.
    pub fn true_lens(&self, lens: &Lens) -> Lens {
        match self.entrance_pupil_mm {
            None => *lens,
            Some(d) => Lens {
                entrance_pupil_mm: d,
                exit_pupil_mm: lens.exit_pupil_mm + (d - lens.entrance_pupil_mm),
                ..*lens
            },
        }
    }

    /// The chief-ray aberrations of the true lens.
    pub fn aberrations(&self) -> Aberrations {
        Aberrations {
            entrance_pupil_motion: self.entrance_pupil_motion,
            radial_distortion: self.radial_distortion,
        }
    }

    /// Whether the simulator can render this truth with `lens` (a moving pupil needs the pupils
    /// off the principal planes); the error names the field.
    pub fn check_with(&self, lens: &Lens, prefix: &str) -> Result<(), crate::optics::InvalidInput> {
        optical_rig(
            &self.true_lens(lens),
            &Pose::fronto_parallel(lens.focal_length_mm * 1.1),
        )
        .with_aberrations(self.aberrations())
        .map(|_| ())
        .map_err(|e| {
            let field = if self.entrance_pupil_motion.is_some() {
                "entrance_pupil_motion"
            } else {
                "radial_distortion"
            };
            crate::optics::InvalidInput::new(format!("{prefix}.{field}"), e)
        })
    }

    /// The simulator's rig as it truly is when the stage reports `axes`, for a config that says
    /// `lens`: the one definition of how the truth makes a rig (the camera renders through it;
    /// tests take their ground truth from it). A truth the simulator cannot render (refused by
    /// [`SimTruth::check_with`] when it was set) leaves the lens ideal.
    pub fn rig(&self, lens: &Lens, axes: &Pose) -> OpticalRig {
        let rig = optical_rig(&self.true_lens(lens), &self.optical(axes)).with_sensor_mount(
            self.sensor_tilt_error_deg[0].to_radians(),
            self.sensor_tilt_error_deg[1].to_radians(),
            self.sensor_roll_error_deg.to_radians(),
        );
        rig.with_aberrations(self.aberrations()).unwrap_or(rig)
    }

    /// The true optical pose for the axes' reported one.
    fn optical(&self, pose: &Pose) -> Pose {
        let z = &self.axis_zero;
        Pose {
            lens_tilt: pose.lens_tilt + z.lens_tilt_deg.to_radians(),
            lens_swing: pose.lens_swing + z.lens_swing_deg.to_radians(),
            sensor_tilt: pose.sensor_tilt + z.sensor_tilt_deg.to_radians(),
            sensor_swing: pose.sensor_swing + z.sensor_swing_deg.to_radians(),
            sensor_distance_mm: pose.sensor_distance_mm + z.sensor_distance_mm,
        }
    }
}

/// What the simulator knows of one exposure: where the axes truly were at its start, its
/// middle and its end, and whether any of them moved while it exposed. The daemon never
/// reads it; tests compare a sweep's records with it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExposureTruth {
    pub start: Pose,
    pub middle: Pose,
    pub end: Pose,
    /// The largest change of any axis across the exposure's samples (degrees or mm).
    pub motion: f64,
}

impl ExposureTruth {
    pub(super) fn of(samples: &[Pose]) -> ExposureTruth {
        let first = samples
            .first()
            .copied()
            .unwrap_or(Pose::fronto_parallel(0.0));
        let motion = samples
            .iter()
            .map(|p| pose_distance(&first, p))
            .fold(0.0, f64::max);
        ExposureTruth {
            start: first,
            middle: samples[samples.len() / 2],
            end: samples.last().copied().unwrap_or(first),
            motion,
        }
    }
}

/// The largest difference of any axis between two poses, in degrees or mm.
fn pose_distance(a: &Pose, b: &Pose) -> f64 {
    [
        (a.lens_tilt - b.lens_tilt).to_degrees(),
        (a.lens_swing - b.lens_swing).to_degrees(),
        (a.sensor_tilt - b.sensor_tilt).to_degrees(),
        (a.sensor_swing - b.sensor_swing).to_degrees(),
        a.sensor_distance_mm - b.sensor_distance_mm,
    ]
    .iter()
    .fold(0.0, |m, d| m.max(d.abs()))
}

/// How many exposures the [`ExposureLog`] keeps (the soak checks each sweep as it ends).
pub const EXPOSURES_KEPT: usize = 4096;

/// The simulator's truth of where the axes were when each frame was exposed, by camera
/// sequence number: what a test compares a manifest's labels with. The daemon never reads it.
#[derive(Debug, Default)]
pub struct ExposureLog {
    entries: std::sync::Mutex<std::collections::VecDeque<(u64, ExposureTruth)>>,
}

impl ExposureLog {
    pub(super) fn record(&self, sequence: u64, truth: ExposureTruth) {
        let mut e = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        if e.len() >= EXPOSURES_KEPT {
            e.pop_front();
        }
        e.push_back((sequence, truth));
    }

    /// The true pose of frame `sequence` (at its exposure's middle), while it is among the
    /// newest [`EXPOSURES_KEPT`].
    pub fn pose(&self, sequence: u64) -> Option<Pose> {
        self.truth(sequence).map(|t| t.middle)
    }

    /// Everything the simulator knows of frame `sequence`'s exposure.
    pub fn truth(&self, sequence: u64) -> Option<ExposureTruth> {
        let e = self.entries.lock().unwrap_or_else(|e| e.into_inner());
        e.iter()
            .rev()
            .find(|(s, _)| *s == sequence)
            .map(|(_, t)| *t)
    }
}
