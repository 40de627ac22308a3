//! The image sensor, behind one trait: the simulator, Aravis (GigE Vision / USB3 Vision) and V4L2
//! are implementations. Blocking calls: the acquisition layer runs a camera on a thread of its
//! own. A dropped or incomplete frame is an error, never a frame.

use serde::{Deserialize, Serialize};
use std::time::Duration;
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum PixelFormat {
    Mono8,
    Mono16,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum TriggerMode {
    /// The camera streams continuously.
    FreeRun,
    /// One frame per [`Camera::trigger`].
    Software,
    /// One frame per edge on the camera's trigger input (the stage controller's output):
    /// what a triggered sweep sets for its run, and nothing else (`PUT /v1/camera/settings`
    /// refuses it, as no edge would come).
    Hardware,
}

/// How a sensor exposes its rows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shutter {
    /// Every row exposed over the same interval: the stage may move on once the exposure
    /// ends, while the frame is read out.
    #[default]
    Global,
    /// The rows start exposing one after another, over the readout: the stage must hold
    /// until the last row has exposed.
    Rolling,
}

/// What a camera's trigger input offers a triggered sweep ([`Camera::trigger_input`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriggerInput {
    /// Every row exposed over the same interval, so the readout may overlap the next move; a
    /// rolling shutter holds the pose until its last row has exposed.
    pub global_shutter: bool,
    /// Time to read a full frame out at the current settings (us).
    pub readout_us: f64,
}

/// Region of interest in sensor pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Roi {
    #[serde(deserialize_with = "crate::optics::wire::u32")]
    pub x: u32,
    #[serde(deserialize_with = "crate::optics::wire::u32")]
    pub y: u32,
    #[serde(deserialize_with = "crate::optics::wire::u32")]
    #[schemars(range(min = 1))]
    pub width: u32,
    #[serde(deserialize_with = "crate::optics::wire::u32")]
    #[schemars(range(min = 1))]
    pub height: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CameraInfo {
    pub vendor: String,
    pub model: String,
    pub serial: String,
    pub width_px: u32,
    pub height_px: u32,
    pub pixel_formats: Vec<PixelFormat>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraSettings {
    /// Exposure time (us), more than 0 and at most 10 s.
    #[schemars(extend("exclusiveMinimum" = 0), range(max = 10_000_000.0))]
    pub exposure_us: f64,
    /// Analog gain, dB.
    #[schemars(range(min = 0.0, max = 48.0))]
    pub gain_db: f64,
    pub roi: Roi,
    pub pixel_format: PixelFormat,
    pub trigger: TriggerMode,
}

/// Pixels of a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameImage {
    Mono8(image::GrayImage),
    Mono16(image::ImageBuffer<image::Luma<u16>, Vec<u16>>),
}

impl FrameImage {
    pub fn width(&self) -> u32 {
        match self {
            FrameImage::Mono8(i) => i.width(),
            FrameImage::Mono16(i) => i.width(),
        }
    }
    pub fn height(&self) -> u32 {
        match self {
            FrameImage::Mono8(i) => i.height(),
            FrameImage::Mono16(i) => i.height(),
        }
    }
    /// Mean pixel value (digital numbers).
    pub fn mean(&self) -> f64 {
        let (sum, n) = match self {
            FrameImage::Mono8(i) => (i.pixels().map(|p| p.0[0] as f64).sum::<f64>(), i.len()),
            FrameImage::Mono16(i) => (i.pixels().map(|p| p.0[0] as f64).sum::<f64>(), i.len()),
        };
        if n == 0 {
            0.0
        } else {
            sum / n as f64
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The camera's frame counter: a gap means frames were lost.
    pub sequence: u64,
    /// The camera's clock (ns), as it stamps the frame.
    pub camera_timestamp_ns: u64,
    /// Host clock at reception (ms since the Unix epoch).
    pub host_time_ms: u64,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Time from the end of the exposure to the frame being read out (us), when the backend
    /// knows it (the simulated sensor models one; real backends do not report it).
    pub readout_us: Option<f64>,
    pub image: FrameImage,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum CameraError {
    #[error("{field}: {reason}")]
    InvalidSetting { field: String, reason: String },
    #[error("no frame within {0:?}")]
    Timeout(Duration),
    #[error("frame {sequence} was dropped")]
    Dropped { sequence: u64 },
    #[error("frame {sequence} is incomplete ({missing_packets} packets missing)")]
    Incomplete { sequence: u64, missing_packets: u64 },
    #[error("the camera is gone: {0}")]
    Disconnected(String),
    #[error("acquisition is not running")]
    NotStarted,
    #[error("camera backend: {0}")]
    Backend(String),
}

/// Checks settings against a sensor of `width` x `height`, naming the bad field.
pub fn validate_settings(s: &CameraSettings, width: u32, height: u32) -> Result<(), CameraError> {
    let bad = |field: &str, reason: String| {
        Err(CameraError::InvalidSetting {
            field: field.into(),
            reason,
        })
    };
    if !(s.exposure_us.is_finite() && s.exposure_us > 0.0 && s.exposure_us <= 10_000_000.0) {
        return bad(
            "exposure_us",
            format!("must be in (0, 10 s], got {}", s.exposure_us),
        );
    }
    if !(s.gain_db.is_finite() && (0.0..=48.0).contains(&s.gain_db)) {
        return bad(
            "gain_db",
            format!("must be within 0..=48 dB, got {}", s.gain_db),
        );
    }
    let r = s.roi;
    if r.width == 0 || r.height == 0 {
        return bad("roi", "width and height must be > 0".into());
    }
    if r.x.checked_add(r.width).is_none_or(|e| e > width)
        || r.y.checked_add(r.height).is_none_or(|e| e > height)
    {
        return bad(
            "roi",
            format!("{r:?} does not fit the {width} x {height} sensor"),
        );
    }
    Ok(())
}

/// An image sensor.
pub trait Camera: Send {
    fn info(&self) -> CameraInfo;
    fn settings(&self) -> CameraSettings;
    /// Applies settings (validated first; on error nothing changes).
    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CameraError>;
    /// Starts acquisition: streaming in free-run, armed in software trigger.
    fn start(&mut self) -> Result<(), CameraError>;
    fn stop(&mut self) -> Result<(), CameraError>;
    /// Software trigger: one frame.
    fn trigger(&mut self) -> Result<(), CameraError>;
    /// The next frame, or why there is none.
    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError>;

    /// The trigger input a triggered sweep can wire the stage to, and the sensor's shutter;
    /// `None`: this camera has none (V4L2), or it is not wired (the sweep then triggers in
    /// software).
    fn trigger_input(&self) -> Option<TriggerInput> {
        None
    }

    /// One frame: start, trigger if need be, take it, stop.
    fn snap(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        self.start()?;
        if self.settings().trigger == TriggerMode::Software {
            self.trigger()?;
        }
        let frame = self.next_frame(timeout);
        self.stop()?;
        frame
    }
}
