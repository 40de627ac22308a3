//! GigE Vision and USB3 Vision cameras through Aravis (feature `aravis`; Debian's
//! libaravis-dev 0.8.26). Exposure and gain go through Aravis's camera API, which picks
//! ExposureTime or ExposureTimeAbs and Gain or GainRaw by what the device offers; streaming uses a
//! pool of buffers over memory of ours ([`super::aravis_buffers`]): a complete frame's memory
//! becomes its image without a copy and a fresh buffer takes its place, any other buffer goes
//! back as it is. A buffer that did not arrive whole is reported (dropped or incomplete, with
//! the missing-packet count), never returned as a frame.

use super::aravis_buffers;
use super::camera::{
    validate_settings, Camera, CameraError, CameraInfo, CameraSettings, Frame, PixelFormat, Roi,
    TriggerInput, TriggerMode,
};
use aravis::glib::prelude::Cast;
use aravis::prelude::*;
use aravis::{AcquisitionMode, BufferStatus, Stream};
use std::time::Duration;

/// Buffers in the streaming pool. Few, so that the frames the stream writes into are still in
/// the cache when they are read: with 50 (arv-camera-test's pool) the fake camera's 1024 x 1024
/// stream ran at 0.63x of arv-camera-test where 8 ran at 0.94x, in one run of the
/// frame-rate figures (tests/aravis_frame_rate.rs), and neither pool had an underrun. (Measured when
/// the loop still copied each frame out of the buffer; lent buffers have not been compared.)
const POOL: usize = 8;

pub struct AravisCamera {
    id: Option<String>,
    camera: aravis::Camera,
    stream: Option<Stream>,
    /// What the stream's buffers are lent as (bytes, pixel format), fixed when it starts: the
    /// payload and format the camera then had.
    lent: (usize, PixelFormat),
    settings: CameraSettings,
    info: CameraInfo,
    /// The input a hardware trigger listens on (SFNC `TriggerSource`): Line0 unless the
    /// config wires another ([`AravisCamera::wire_trigger`]).
    trigger_line: String,
    /// Set when the config says the line is wired to the stage's trigger output.
    wired: Option<TriggerInput>,
}

fn backend(e: impl std::fmt::Display) -> CameraError {
    CameraError::Backend(e.to_string())
}

impl AravisCamera {
    /// Makes Aravis's in-process fake camera ("Fake_1") discoverable, for tests.
    pub fn enable_fake_interface() {
        let name = std::ffi::CString::new("Fake").expect("no NUL");
        // SAFETY: a NUL-terminated interface name; Aravis copies what it needs.
        unsafe { aravis_sys::arv_enable_interface(name.as_ptr()) }
    }

    /// Opens a camera by Aravis device id or by address (GigE Vision: its IP); `None` takes the
    /// first camera found.
    pub fn open(id: Option<&str>) -> Result<AravisCamera, CameraError> {
        let camera = aravis::Camera::new(id)
            .map_err(|e| CameraError::Disconnected(format!("cannot open {id:?}: {e}")))?;
        // GigE Vision: the largest stream packet the path carries (jumbo frames where the
        // NIC and the switch have them), found by Aravis's probe as its viewer does: fewer
        // packets a frame is less work on both ends at a high frame rate. A camera that
        // refuses the probe keeps its own size.
        if camera.is_gv_device() {
            if let Err(e) = camera.gv_auto_packet_size() {
                tracing::warn!(camera = ?id, "packet size probe failed, keeping the camera's: {e}");
            }
        }
        let (w, h) = camera.sensor_size().map_err(backend)?;
        let formats = camera
            .dup_available_pixel_formats()
            .unwrap_or_default()
            .into_iter()
            .filter_map(|f| match f as u32 {
                x if x == aravis::PixelFormat::MONO_8.raw() => Some(PixelFormat::Mono8),
                x if x == aravis::PixelFormat::MONO_16.raw() => Some(PixelFormat::Mono16),
                _ => None,
            })
            .collect();
        let info = CameraInfo {
            vendor: camera
                .vendor_name()
                .map(|s| s.to_string())
                .unwrap_or_default(),
            model: camera
                .model_name()
                .map(|s| s.to_string())
                .unwrap_or_default(),
            serial: camera
                .device_serial_number()
                .map(|s| s.to_string())
                .unwrap_or_default(),
            width_px: w.max(0) as u32,
            height_px: h.max(0) as u32,
            pixel_formats: formats,
        };
        let (x, y, rw, rh) = camera.region().map_err(backend)?;
        let format = match camera.pixel_format().map_err(backend)? {
            f if f == aravis::PixelFormat::MONO_16 => PixelFormat::Mono16,
            _ => PixelFormat::Mono8,
        };
        let settings = CameraSettings {
            exposure_us: camera.exposure_time().map_err(backend)?,
            gain_db: camera.gain().unwrap_or(0.0),
            roi: Roi {
                x: x.max(0) as u32,
                y: y.max(0) as u32,
                width: rw.max(1) as u32,
                height: rh.max(1) as u32,
            },
            pixel_format: format,
            trigger: TriggerMode::FreeRun,
        };
        Ok(AravisCamera {
            id: id.map(str::to_owned),
            camera,
            stream: None,
            lent: (0, format),
            settings,
            info,
            trigger_line: "Line0".into(),
            wired: None,
        })
    }

    /// Says the camera's `line` is wired to the stage controller's trigger output, with the
    /// sensor's shutter and readout: triggered sweeps then use it. A line the camera's
    /// `TriggerSource` does not offer is refused, naming the ones it does.
    pub fn wire_trigger(&mut self, line: &str, input: TriggerInput) -> Result<(), CameraError> {
        let offered: Vec<String> = self
            .camera
            .dup_available_enumerations_as_strings("TriggerSource")
            .map_err(|e| CameraError::InvalidSetting {
                field: "trigger_line".into(),
                reason: format!("the camera has no TriggerSource feature: {e}"),
            })?
            .iter()
            .map(|s| s.to_string())
            .collect();
        if !offered.iter().any(|o| o == line) {
            return Err(CameraError::InvalidSetting {
                field: "trigger_line".into(),
                reason: format!(
                    "{line:?} is not one of the camera's trigger sources ({})",
                    offered.join(", ")
                ),
            });
        }
        self.trigger_line = line.to_string();
        self.wired = Some(input);
        Ok(())
    }

    /// Opens the same camera again (after it went away) and restores the settings.
    pub fn reconnect(&mut self) -> Result<(), CameraError> {
        let settings = self.settings;
        let mut fresh = AravisCamera::open(self.id.as_deref())?;
        if let Some(input) = self.wired {
            fresh.wire_trigger(&self.trigger_line, input)?;
        }
        fresh.configure(&settings)?;
        *self = fresh;
        Ok(())
    }

    /// Sets the free-run frame rate (AcquisitionFrameRate), for cameras that have it.
    pub fn set_frame_rate(&self, hz: f64) -> Result<(), CameraError> {
        if !(hz.is_finite() && hz > 0.0) {
            return Err(CameraError::InvalidSetting {
                field: "frame_rate".into(),
                reason: format!("must be > 0, got {hz}"),
            });
        }
        self.camera.set_frame_rate(hz).map_err(backend)
    }

    /// A GenICam feature's value as text (an enumeration's entry, a string), as the camera
    /// reports it: what the trigger settings look like on the device.
    pub fn feature(&self, name: &str) -> Result<String, CameraError> {
        self.camera
            .string(name)
            .map(|v| v.to_string())
            .map_err(backend)
    }

    /// The GigE Vision stream packet size (bytes); `None` for other transports.
    pub fn packet_size(&self) -> Option<u32> {
        if !self.camera.is_gv_device() {
            return None;
        }
        self.camera.gv_get_packet_size().ok()
    }

    /// (completed buffers, failures, underruns, missing packets) of the current stream.
    pub fn stream_statistics(&self) -> Option<(u64, u64, u64, u64)> {
        self.stream.as_ref().map(|s| {
            let (done, failures, underruns) = s.statistics();
            (
                done,
                failures,
                underruns,
                s.info_uint64_by_name("n_missing_packets"),
            )
        })
    }

    /// Whether the device still answers a register read.
    fn alive(&self) -> bool {
        self.camera.exposure_time().is_ok()
    }
}

impl Camera for AravisCamera {
    fn info(&self) -> CameraInfo {
        self.info.clone()
    }

    fn settings(&self) -> CameraSettings {
        self.settings
    }

    fn configure(&mut self, s: &CameraSettings) -> Result<(), CameraError> {
        validate_settings(s, self.info.width_px, self.info.height_px)?;
        if !self.info.pixel_formats.contains(&s.pixel_format) {
            return Err(CameraError::InvalidSetting {
                field: "pixel_format".into(),
                reason: format!(
                    "{:?} is not offered by this camera ({:?})",
                    s.pixel_format, self.info.pixel_formats
                ),
            });
        }
        let c = &self.camera;
        let setting = |field: &str| {
            let field = field.to_string();
            move |e: aravis::glib::Error| CameraError::InvalidSetting {
                field: field.clone(),
                reason: e.to_string(),
            }
        };
        c.set_region(
            s.roi.x as i32,
            s.roi.y as i32,
            s.roi.width as i32,
            s.roi.height as i32,
        )
        .map_err(setting("roi"))?;
        c.set_pixel_format(match s.pixel_format {
            PixelFormat::Mono8 => aravis::PixelFormat::MONO_8,
            PixelFormat::Mono16 => aravis::PixelFormat::MONO_16,
        })
        .map_err(setting("pixel_format"))?;
        c.set_exposure_time(s.exposure_us)
            .map_err(setting("exposure_us"))?;
        if c.is_gain_available().unwrap_or(false) {
            c.set_gain(s.gain_db).map_err(setting("gain_db"))?;
        }
        match s.trigger {
            TriggerMode::FreeRun => {
                let _ = c.clear_triggers();
                c.set_acquisition_mode(AcquisitionMode::Continuous)
                    .map_err(setting("trigger"))?;
            }
            TriggerMode::Software => c.set_trigger("Software").map_err(setting("trigger"))?,
            // SFNC: a frame starts on the rising edge of the wired line, the stage
            // controller's output.
            TriggerMode::Hardware => {
                c.set_acquisition_mode(AcquisitionMode::Continuous)
                    .map_err(setting("trigger"))?;
                c.set_string("TriggerSelector", "FrameStart")
                    .map_err(setting("trigger"))?;
                c.set_string("TriggerMode", "On")
                    .map_err(setting("trigger"))?;
                c.set_string("TriggerSource", &self.trigger_line)
                    .map_err(setting("trigger"))?;
                c.set_string("TriggerActivation", "RisingEdge")
                    .map_err(setting("trigger"))?;
            }
        }
        self.settings = *s;
        Ok(())
    }

    fn start(&mut self) -> Result<(), CameraError> {
        if self.stream.is_some() {
            return Ok(());
        }
        let payload = self.camera.payload().map_err(backend)? as usize;
        let stream = self.camera.create_stream().map_err(backend)?;
        // GigE Vision: the kernel's receive buffer for the stream socket sized to a whole
        // frame (Aravis's "auto" policy) instead of the system default (212 992 bytes on
        // Debian: 1.7 ms of a saturated gigabit link, 0.2 ms of the fake camera's 1 GB/s on
        // loopback). Packets that arrive while the stream thread is descheduled wait there
        // instead of being dropped; Aravis's guide to Ethernet cameras recommends it under CPU
        // load, which is where the daemon is during a sweep. The kernel caps it at
        // net.core.rmem_max.
        if let Some(gv) = stream.downcast_ref::<aravis::GvStream>() {
            gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Auto);
            gv.set_socket_buffer_size(0);
        }
        self.lent = (payload, self.settings.pixel_format);
        for _ in 0..POOL {
            stream.push_buffer(aravis_buffers::lend(payload, self.settings.pixel_format));
        }
        self.camera.start_acquisition().map_err(|e| {
            if self.alive() {
                backend(e)
            } else {
                CameraError::Disconnected(e.to_string())
            }
        })?;
        self.stream = Some(stream);
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CameraError> {
        if let Some(stream) = self.stream.take() {
            let _ = self.camera.stop_acquisition();
            drop(stream);
        }
        Ok(())
    }

    fn trigger_input(&self) -> Option<TriggerInput> {
        self.wired
    }

    fn trigger(&mut self) -> Result<(), CameraError> {
        if self.stream.is_none() {
            return Err(CameraError::NotStarted);
        }
        self.camera
            .software_trigger()
            .map_err(|e| CameraError::Disconnected(e.to_string()))
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        let Some(stream) = self.stream.as_ref() else {
            return Err(CameraError::NotStarted);
        };
        let Some(buffer) = stream.timeout_pop_buffer(timeout.as_micros() as u64) else {
            // Nothing came: a camera that no longer answers is gone, else it is a timeout.
            return Err(if self.alive() {
                CameraError::Timeout(timeout)
            } else {
                CameraError::Disconnected("the camera stopped answering".into())
            });
        };
        let sequence = buffer.frame_id();
        let status = buffer.status();
        let result = match status {
            BufferStatus::Success => aravis_buffers::take_image(&buffer).map(|image| Frame {
                sequence,
                camera_timestamp_ns: buffer.timestamp(),
                host_time_ms: super::host_time_ms(),
                exposure_us: self.settings.exposure_us,
                gain_db: self.settings.gain_db,
                readout_us: None,
                image,
            }),
            BufferStatus::MissingPackets => Err(CameraError::Incomplete {
                sequence,
                missing_packets: stream.info_uint64_by_name("n_missing_packets"),
            }),
            _ => Err(CameraError::Dropped { sequence }),
        };
        // The pool stays full: a buffer whose memory became a frame is replaced by a fresh
        // one, any other (a failed frame) goes back as it is.
        if aravis_buffers::still_lent(&buffer) {
            stream.push_buffer(buffer);
        } else {
            let (payload, format) = self.lent;
            stream.push_buffer(aravis_buffers::lend(payload, format));
        }
        result
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}
