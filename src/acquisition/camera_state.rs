//! The camera outside a sweep's frames: viewers' frames (one capture for all who ask at once,
//! the sweep's newest while a sweep runs), its settings (applied only while no sweep runs, and
//! kept apart from the camera so status never waits a readout), and the news of its failing.

use super::event_body::{CameraNews, EventBody};
use super::{lock, Acquisition, CameraView, MotionBusy};
use crate::hardware::camera::{Camera, CameraError, CameraSettings, Frame, TriggerMode};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use tokio::sync::watch;

/// A frame and when it was captured.
pub(super) type Captured = (std::time::Instant, Arc<Frame>);

/// Outside a triggered run the camera is never in hardware trigger. A run whose camera went
/// away could not put its settings back and left it so (a camera's settings change only when
/// it answers); the first use afterwards, under the camera's lock, puts back `intended`
/// ([`Acquisition::settings_out_of_run`]) before anything else.
pub(crate) fn out_of_run(c: &mut dyn Camera, intended: &CameraSettings) -> Result<(), CameraError> {
    if c.settings().trigger == TriggerMode::Hardware {
        c.configure(intended)?;
    }
    Ok(())
}

/// Where a viewer's frame came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSource {
    /// Captured for this request (or for a viewer that asked at the same moment).
    Fresh,
    /// The running sweep's newest frame: viewers never take the camera from a sweep.
    Sweep,
}

/// Why the camera settings were not changed.
#[derive(Debug)]
pub enum ConfigureError {
    Busy(MotionBusy),
    Camera(CameraError),
}

impl Acquisition {
    /// Follows the newest captured frame.
    pub fn latest_frame(&self) -> watch::Receiver<Option<Arc<Frame>>> {
        self.latest.subscribe()
    }

    /// The camera stopped delivering (gone, stopped, silent): one "camera" event until a good
    /// frame clears it, and the last triggered run's clock forgotten (the camera may come
    /// back with a clock of its own).
    pub(crate) fn camera_failed(&self, e: &CameraError) {
        *lock(&self.known_clock) = None;
        if !self.camera_failing.swap(true, Ordering::SeqCst) {
            self.events.publish(EventBody::Camera(CameraNews::Failing {
                delivering: false,
                error: e.to_string(),
            }));
        }
    }

    pub(crate) fn show(&self, shared: &Arc<Frame>) {
        *lock(&self.last_frame) = Some((std::time::Instant::now(), shared.clone()));
        if self.latest.receiver_count() > 0 {
            self.latest.send_replace(Some(shared.clone()));
        }
    }

    /// A frame for a viewer (`GET /v1/camera/frame`, the live view). While a sweep runs it is
    /// the sweep's newest frame: a viewer never takes the camera from a sweep. Otherwise one
    /// capture serves every viewer that asked while it ran.
    pub async fn frame_for_viewer(&self) -> Result<(Arc<Frame>, FrameSource), CameraError> {
        let asked = std::time::Instant::now();
        let newest = || {
            lock(&self.last_frame)
                .as_ref()
                .map(|(at, f)| (*at, f.clone()))
        };
        // A sweep's newest frame while one runs (looked at again after the gate: a sweep may
        // have started while this viewer waited).
        let of_sweep = || {
            (!self.running_sweeps().is_empty()).then(|| {
                newest()
                    .map(|(_, f)| (f, FrameSource::Sweep))
                    .ok_or(CameraError::NotStarted)
            })
        };
        if let Some(r) = of_sweep() {
            return r;
        }
        let _one_at_a_time = self.viewer_gate.lock().await;
        if let Some((at, f)) = newest() {
            if at >= asked {
                return Ok((f, FrameSource::Fresh));
            }
        }
        if let Some(r) = of_sweep() {
            return r;
        }
        Ok((self.capture().await?, FrameSource::Fresh))
    }

    /// Applies camera settings, refused while a sweep runs; a sweep cannot start while they are
    /// being applied (the check and the mark are made under the lock that registers sweeps).
    pub async fn configure_camera(
        &self,
        settings: CameraSettings,
    ) -> Result<CameraSettings, ConfigureError> {
        {
            let running = lock(&self.sweeps);
            if let Some(id) = running.keys().next() {
                return Err(ConfigureError::Busy(MotionBusy::Sweep(id.clone())));
            }
            self.camera_busy.store(true, Ordering::SeqCst);
        }
        struct Done(Arc<std::sync::atomic::AtomicBool>);
        impl Drop for Done {
            fn drop(&mut self) {
                self.0.store(false, Ordering::SeqCst);
            }
        }
        let _done = Done(self.camera_busy.clone());
        let cam = self.camera.clone();
        let applied = tokio::task::spawn_blocking(move || {
            let mut c = cam.lock().unwrap_or_else(|e| e.into_inner());
            let info = c.info();
            crate::hardware::camera::validate_settings(&settings, info.width_px, info.height_px)?;
            c.configure(&settings)?;
            Ok::<_, CameraError>((c.info(), c.settings()))
        })
        .await
        .unwrap_or_else(|e| Err(CameraError::Backend(e.to_string())))
        .map_err(ConfigureError::Camera)?;
        let (info, applied) = applied;
        *lock(&self.camera_view) = (info, applied);
        self.events.publish(EventBody::Camera(CameraNews::Settings {
            settings: applied,
        }));
        Ok(applied)
    }

    /// The settings the camera is to hold outside a triggered run: those last applied
    /// ([`Acquisition::configure_camera`] never applies a hardware trigger).
    pub(crate) fn settings_out_of_run(&self) -> CameraSettings {
        lock(&self.camera_view).1
    }

    /// The camera's description and settings, without waiting for the camera.
    pub fn camera_view(&self) -> CameraView {
        lock(&self.camera_view).clone()
    }

    /// Whether the camera is being reconfigured (a sweep waits).
    pub(crate) fn camera_busy(&self) -> bool {
        self.camera_busy.load(Ordering::SeqCst)
    }
}
