//! A search for best focus from the pixels along one axis: step the axis over a range about
//! where it stands, a still frame at each step, the focus measure in a window
//! (`calibration::best_focus::sharpness`: the normalised Tenengrad of `quality::focus` in a window), coarse then fine about
//! the sharpest coarse step, and a parabola through the logarithm of the fine samples at their
//! peak (`best_focus::peak`). The calibration session's view at best focus runs it on the
//! sensor distance over the board's centre; `POST /v1/autofocus` on any focus axis over any
//! window.

use super::calibration_session::{gray, still_frame};
use super::error::{stage_problem, ApiError};
use super::state::blocking;
use crate::acquisition::{Acquisition, Motion, MotionError};
use crate::calibration::best_focus::{self, PeakError, Sample};
use crate::hardware::camera::Frame;
use crate::optics::{Axis, Pose};
use std::sync::Arc;

/// A coarse curve whose sharpest sample is not this many times its lowest is flat: pixel
/// noise alone moves a window's measure by a few percent from frame to frame (a blank
/// surface's curve peaks about 1.1 times over its lowest; a texture's, swept through a few
/// depths of focus, tens of times). The fine pass, a coarse step either side of the peak, may
/// be flatter: it is not held to this.
pub const FLAT_RATIO: f64 = 1.25;

/// Frames of the fine pass: the coarse step each side of the coarse peak, in fifths.
pub const FINE_STEPS: i32 = 5;

/// A search along `axis` over `center +- range` in coarse steps of `step` (degrees or mm, as
/// the axis reports), inside the soft limits `limits`.
#[derive(Debug, Clone, Copy)]
pub struct FocusSweep {
    pub axis: Axis,
    pub center: f64,
    pub range: f64,
    pub step: f64,
    pub limits: (f64, f64),
}

/// A window of the frame: its centre (px) and half its side (px).
pub type Window = ([f64; 2], u32);

/// What a search found.
#[derive(Debug, Clone)]
pub struct Found {
    pub coarse: Vec<Sample>,
    pub fine: Vec<Sample>,
    /// The fitted peak (degrees or mm).
    pub peak: f64,
}

/// The problem of a focus curve with no peak to fit.
pub fn no_peak(e: PeakError) -> ApiError {
    ApiError::problem(
        422,
        "no-focus-peak",
        "No sharpest frame in the range",
        e.to_string(),
    )
}

/// The problem of a step the stage did not make: refused or failed, or a stop that ended the
/// search.
pub fn motion_problem(e: &MotionError) -> ApiError {
    match e {
        MotionError::Stage(e) => stage_problem(e),
        MotionError::Stopped(reason) => ApiError::problem(
            409,
            "stopped",
            "Stopped",
            format!("a stop ({}) ended the search", reason.as_str()),
        ),
    }
}

impl FocusSweep {
    /// Coarse frames the search takes.
    pub fn coarse_frames(&self) -> i32 {
        (2.0 * self.range / self.step).floor() as i32 + 1
    }

    /// The axis at `at` (clamped into the soft limits), a still frame there, and the focus
    /// measure in `window`.
    pub async fn sample(
        &self,
        acq: &Acquisition,
        motion: &Motion,
        at: f64,
        window: Window,
    ) -> Result<(Sample, Arc<Frame>, Pose), ApiError> {
        let target = at.clamp(self.limits.0, self.limits.1);
        motion
            .move_to(&[(self.axis, target)])
            .await
            .map_err(|e| motion_problem(&e))?;
        let (frame, pose) = still_frame(acq).await?;
        let f = frame.clone();
        let sharpness = blocking("Measuring focus", move || {
            best_focus::sharpness(&gray(&f), window.0, window.1)
        })
        .await?
        .ok_or_else(|| {
            ApiError::problem(
                422,
                "window-outside",
                "The focus window left the frame",
                format!(
                    "the window at {:?} px, {} px each way, leaves too little of the frame",
                    window.0, window.1
                ),
            )
        })?;
        Ok((
            Sample {
                position: self.axis.to_external(pose.get(self.axis)),
                sharpness,
            },
            frame,
            pose,
        ))
    }

    async fn pass(
        &self,
        acq: &Acquisition,
        motion: &Motion,
        from: f64,
        step: f64,
        n: i32,
        window: Window,
    ) -> Result<Vec<Sample>, ApiError> {
        let mut out: Vec<Sample> = Vec::new();
        for k in 0..n {
            let (s, _, _) = self
                .sample(acq, motion, from + step * f64::from(k), window)
                .await?;
            // Clamped at a soft limit: the same position again adds nothing.
            if out
                .last()
                .is_none_or(|l| (l.position - s.position).abs() > 1e-9)
            {
                out.push(s);
            }
        }
        Ok(out)
    }

    /// The coarse pass, the fine pass about its sharpest step, and the peak fitted to the fine
    /// samples. Fails (a `no-focus-peak` problem) when the coarse curve peaks at an end of the
    /// range or is flat, with the coarse curve so far; the axis is then left where the search
    /// got to.
    pub async fn search(
        &self,
        acq: &Acquisition,
        motion: &Motion,
        window: Window,
    ) -> Result<Found, (ApiError, Vec<Sample>)> {
        let coarse = self
            .pass(
                acq,
                motion,
                self.center - self.range,
                self.step,
                self.coarse_frames(),
                window,
            )
            .await
            .map_err(|e| (e, vec![]))?;
        // The coarse curve must itself have a peak inside, standing clear of the noise.
        if let Err(e) = best_focus::peak(&coarse) {
            return Err((no_peak(e), coarse));
        }
        let (low, high) = coarse.iter().fold((f64::INFINITY, 0.0f64), |(l, h), s| {
            (l.min(s.sharpness), h.max(s.sharpness))
        });
        if high < FLAT_RATIO * low {
            return Err((no_peak(PeakError::Flat), coarse));
        }
        let Some(best) = coarse
            .iter()
            .max_by(|a, b| a.sharpness.total_cmp(&b.sharpness))
            .map(|s| s.position)
        else {
            return Err((no_peak(PeakError::TooFew), coarse));
        };
        let fine_step = self.step / f64::from(FINE_STEPS);
        let fine = match self
            .pass(
                acq,
                motion,
                best - self.step,
                fine_step,
                2 * FINE_STEPS + 1,
                window,
            )
            .await
        {
            Ok(fine) => fine,
            Err(e) => return Err((e, coarse)),
        };
        let peak = match best_focus::peak(&fine) {
            Ok(p) => p,
            Err(e) => return Err((no_peak(e), coarse)),
        };
        Ok(Found { coarse, fine, peak })
    }
}
