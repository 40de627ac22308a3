//! V4L2 cameras (/dev/videoN) through nokhwa (feature `v4l2`; nokhwa's V4L2 input needs libclang
//! at build time). Kept small: Mono8 (decoded to luma), exposure and gain where the device has
//! those controls, a software ROI, and a software trigger that takes the next frame. A device
//! path that does not exist is a clear `Disconnected` error before any driver call.

use super::camera::{
    validate_settings, Camera, CameraError, CameraInfo, CameraSettings, Frame, FrameImage,
    PixelFormat, Roi, TriggerMode,
};
use nokhwa::pixel_format::LumaFormat;
use nokhwa::utils::{
    CameraIndex, ControlValueSetter, KnownCameraControl, RequestedFormat, RequestedFormatType,
};
use std::path::Path;
use std::time::{Duration, Instant};

/// nokhwa's camera is a `Box<dyn CaptureBackendTrait>` without a `Send` bound, because some of
/// its backends (AVFoundation, Media Foundation) are thread-affine. This crate enables only the
/// Linux V4L2 backend, whose device is a file descriptor and mmap'd buffers that any thread may
/// use, and a `V4l2Camera` is used by one thread at a time (`&mut self`), so moving it to the
/// acquisition thread is sound.
struct SendCamera(nokhwa::Camera);

// SAFETY: see `SendCamera`: only the V4L2 backend is compiled in, and it is not thread-affine.
unsafe impl Send for SendCamera {}

impl std::ops::Deref for SendCamera {
    type Target = nokhwa::Camera;
    fn deref(&self) -> &nokhwa::Camera {
        &self.0
    }
}

impl std::ops::DerefMut for SendCamera {
    fn deref_mut(&mut self) -> &mut nokhwa::Camera {
        &mut self.0
    }
}

pub struct V4l2Camera {
    camera: SendCamera,
    settings: CameraSettings,
    info: CameraInfo,
    sequence: u64,
    running: bool,
    pending_triggers: u32,
    started: Instant,
}

/// `/dev/videoN` or `N` -> N.
pub fn device_index(device: &str) -> Result<u32, CameraError> {
    let digits = device.strip_prefix("/dev/video").unwrap_or(device);
    digits.parse().map_err(|_| CameraError::InvalidSetting {
        field: "device".into(),
        reason: format!("{device:?} is neither /dev/videoN nor an index"),
    })
}

impl V4l2Camera {
    pub fn open(device: &str) -> Result<V4l2Camera, CameraError> {
        let index = device_index(device)?;
        let path = format!("/dev/video{index}");
        if !Path::new(&path).exists() {
            return Err(CameraError::Disconnected(format!(
                "{path}: no such V4L2 device"
            )));
        }
        let requested =
            RequestedFormat::new::<LumaFormat>(RequestedFormatType::AbsoluteHighestResolution);
        let camera = nokhwa::Camera::new(CameraIndex::Index(index), requested)
            .map_err(|e| CameraError::Disconnected(format!("{path}: {e}")))?;
        let res = camera.resolution();
        let info = CameraInfo {
            vendor: String::new(),
            model: camera.info().human_name(),
            serial: camera.info().misc(),
            width_px: res.width_x,
            height_px: res.height_y,
            pixel_formats: vec![PixelFormat::Mono8],
        };
        let settings = CameraSettings {
            exposure_us: 10_000.0,
            gain_db: 0.0,
            roi: Roi {
                x: 0,
                y: 0,
                width: res.width_x,
                height: res.height_y,
            },
            pixel_format: PixelFormat::Mono8,
            trigger: TriggerMode::FreeRun,
        };
        Ok(V4l2Camera {
            camera: SendCamera(camera),
            settings,
            info,
            sequence: 0,
            running: false,
            pending_triggers: 0,
            started: Instant::now(),
        })
    }
}

impl Camera for V4l2Camera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    fn settings(&self) -> CameraSettings {
        self.settings
    }

    fn configure(&mut self, s: &CameraSettings) -> Result<(), CameraError> {
        validate_settings(s, self.info.width_px, self.info.height_px)?;
        if s.trigger == TriggerMode::Hardware {
            return Err(CameraError::InvalidSetting {
                field: "trigger".into(),
                reason: "V4L2 has no trigger input; a sweep on this camera triggers in software"
                    .into(),
            });
        }
        if s.pixel_format != PixelFormat::Mono8 {
            return Err(CameraError::InvalidSetting {
                field: "pixel_format".into(),
                reason: "V4L2 frames are decoded to Mono8".into(),
            });
        }
        let controls = self.camera.supported_camera_controls().unwrap_or_default();
        if controls.contains(&KnownCameraControl::Exposure) {
            // V4L2's exposure_time_absolute counts 100 us units.
            let units = (s.exposure_us / 100.0).round().max(1.0) as i64;
            self.camera
                .set_camera_control(
                    KnownCameraControl::Exposure,
                    ControlValueSetter::Integer(units),
                )
                .map_err(|e| CameraError::InvalidSetting {
                    field: "exposure_us".into(),
                    reason: e.to_string(),
                })?;
        }
        if controls.contains(&KnownCameraControl::Gain) {
            self.camera
                .set_camera_control(
                    KnownCameraControl::Gain,
                    ControlValueSetter::Integer(s.gain_db.round() as i64),
                )
                .map_err(|e| CameraError::InvalidSetting {
                    field: "gain_db".into(),
                    reason: e.to_string(),
                })?;
        }
        self.settings = *s;
        Ok(())
    }

    fn start(&mut self) -> Result<(), CameraError> {
        self.camera
            .open_stream()
            .map_err(|e| CameraError::Disconnected(e.to_string()))?;
        self.running = true;
        self.pending_triggers = 0;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CameraError> {
        if self.running {
            let _ = self.camera.stop_stream();
        }
        self.running = false;
        Ok(())
    }

    fn trigger(&mut self) -> Result<(), CameraError> {
        if !self.running {
            return Err(CameraError::NotStarted);
        }
        self.pending_triggers += 1;
        Ok(())
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        if !self.running {
            return Err(CameraError::NotStarted);
        }
        if self.settings.trigger == TriggerMode::Software {
            if self.pending_triggers == 0 {
                return Err(CameraError::Timeout(timeout));
            }
            self.pending_triggers -= 1;
        }
        let buffer = self
            .camera
            .frame()
            .map_err(|e| CameraError::Disconnected(e.to_string()))?;
        self.sequence += 1;
        let sequence = self.sequence;
        let luma = buffer
            .decode_image::<LumaFormat>()
            .map_err(|_| CameraError::Incomplete {
                sequence,
                missing_packets: 0,
            })?;
        let r = self.settings.roi;
        let crop = image::imageops::crop_imm(&luma, r.x, r.y, r.width, r.height).to_image();
        let gray = image::GrayImage::from_raw(crop.width(), crop.height(), crop.into_raw()).ok_or(
            CameraError::Incomplete {
                sequence,
                missing_packets: 0,
            },
        )?;
        Ok(Frame {
            sequence,
            camera_timestamp_ns: self.started.elapsed().as_nanos() as u64,
            host_time_ms: super::host_time_ms(),
            exposure_us: self.settings.exposure_us,
            gain_db: self.settings.gain_db,
            readout_us: None,
            image: FrameImage::Mono8(gray),
        })
    }
}
