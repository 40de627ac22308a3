//! Sweeps as jobs: a list of poses, each frame taken as move, settle, expose, read out, record
//! the measured positions. The frame's encoding and its atomic write run while the next move
//! is under way (they cannot blur it: the exposure is over); the manifest is rewritten after
//! every stored frame, so a crash loses at most the frame in flight.

use super::event_body::{CameraNews, EventBody, SweepNews};
use super::metrics::Metrics;
use super::storage::{write_atomic, FrameRecord, Manifest, SweepOrigin, SweepState, TriggerSource};
use super::{lock, Acquisition, StopReason};
use crate::hardware::camera::{CameraError, Frame};
use crate::hardware::{host_time_ms, FrameImage};
use crate::optics::blur::blur_diameter_mm;
use crate::optics::Axis;
use nalgebra::Vector3;
use std::collections::BTreeMap;
use std::time::Duration;
use tokio::sync::watch;

/// Most frames one sweep may have.
pub const MAX_FRAMES: usize = 2000;

/// Captures tried per frame before the sweep fails (a dropped or incomplete frame is retried).
const CAPTURE_TRIES: usize = 5;

/// Of those, how many may time out: a frame that never came (a trigger the camera missed, a
/// frame lost whole on the way) is taken again once; a camera that stays silent fails the
/// frame after two timeouts rather than five.
const TIMEOUT_TRIES: usize = 2;

use super::frame_file::{encode_tagged, FrameTags};
pub use super::storage::FrameFormat;

/// A validated sweep: setpoints per frame (degrees or mm, axes of this rig, inside the soft
/// limits), and optionally points whose coverage the manifest should record.
#[derive(Debug, Clone)]
pub struct SweepPlan {
    pub kind: SweepOrigin,
    pub frames: Vec<Vec<(Axis, f64)>>,
    pub targets_mm: Vec<[f64; 3]>,
    pub coc_um: f64,
    pub format: FrameFormat,
    /// Measure each frame's quality (focus, iris) as it is stored.
    pub measure_quality: bool,
    /// Who starts each exposure: the stage's trigger output, or the host.
    pub trigger: SweepTrigger,
}

/// How a sweep's exposures are triggered.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum SweepTrigger {
    /// The stage's trigger output when both it and the camera's input are there (a triggered
    /// run), else the host's software trigger.
    #[default]
    Auto,
    /// Move, settle, trigger in software, wait for the frame, then the next move.
    Software,
    /// A triggered run, or a failed sweep saying why there can be none.
    Hardware,
}

/// Encodes a frame for storage or download.
pub fn encode(image: &FrameImage, format: FrameFormat) -> Result<Vec<u8>, image::ImageError> {
    let fmt = match format {
        FrameFormat::Tiff => image::ImageFormat::Tiff,
        FrameFormat::Png => image::ImageFormat::Png,
    };
    let mut bytes = std::io::Cursor::new(Vec::new());
    match image {
        FrameImage::Mono8(i) => i.write_to(&mut bytes, fmt)?,
        FrameImage::Mono16(i) => i.write_to(&mut bytes, fmt)?,
    }
    Ok(bytes.into_inner())
}

/// A frame's quality, whatever its bit depth: its focus measure, and the iris if one is in
/// view.
pub fn frame_quality(
    image: &FrameImage,
) -> (
    crate::quality::focus::FocusMeasure,
    Option<crate::quality::iris::IrisMeasure>,
) {
    use crate::quality::{focus::measure, iris::detect};
    // The two on their own threads: the last frame's quality is on every sweep's time (its
    // record is stored before the sweep ends), and the two take about as long.
    fn both<P: Copy + Into<f32> + Sync>(
        raw: &[P],
        width: u32,
        height: u32,
    ) -> (
        crate::quality::focus::FocusMeasure,
        Option<crate::quality::iris::IrisMeasure>,
    ) {
        std::thread::scope(|s| {
            let iris = s.spawn(|| detect(raw, width, height));
            let focus = measure(raw, width, height);
            let iris = iris.join().unwrap_or_else(|e| std::panic::resume_unwind(e));
            (focus, iris)
        })
    }
    match image {
        FrameImage::Mono8(i) => both(i.as_raw(), i.width(), i.height()),
        FrameImage::Mono16(i) => both(i.as_raw(), i.width(), i.height()),
    }
}

/// Why a sweep did not start.
#[derive(Debug)]
pub enum StartError {
    /// Another sweep is running: one at a time.
    Busy(String),
    /// An operation that moves the rig is running: the sweep would find its axes busy
    /// (`MotionBusy::Operation`).
    Operation(super::MotionBusy),
    /// The camera is being reconfigured.
    CameraBusy,
    /// The storage cannot hold the sweep: bytes it needs, bytes free.
    NoSpace {
        needed: u64,
        free: u64,
    },
    Storage(std::io::Error),
}

/// What every stored frame of one sweep shares: the rig that describes it (a calibration is
/// not activated while a sweep runs), the camera (its settings are not changed while a sweep
/// runs), the sweep's directory and what its plan asks of each record.
pub(super) struct FrameSink {
    rig: crate::optics::rig::RigOptics,
    camera: std::sync::Arc<crate::hardware::camera::CameraInfo>,
    dir: std::path::PathBuf,
    format: FrameFormat,
    measure_quality: bool,
    targets_mm: std::sync::Arc<Vec<[f64; 3]>>,
    coc_um: f64,
}

impl FrameSink {
    fn new(acq: &Acquisition, plan: &SweepPlan, dir: std::path::PathBuf) -> FrameSink {
        FrameSink {
            rig: acq.rig_optics(),
            camera: std::sync::Arc::new(acq.camera_view().0),
            dir,
            format: plan.format,
            measure_quality: plan.measure_quality,
            targets_mm: std::sync::Arc::new(plan.targets_mm.clone()),
            coc_um: plan.coc_um,
        }
    }

    /// Writes frame `index` with its record, on a blocking thread (measured there too, beside
    /// the encoding, while the next move runs): the plane of sharp focus and the targets
    /// covered at the measured pose, the quality if asked, the file atomically.
    pub(super) fn write(
        &self,
        index: usize,
        setpoints: BTreeMap<Axis, f64>,
        measured: BTreeMap<Axis, f64>,
        frame: std::sync::Arc<Frame>,
        move_started_ms: u64,
        settled_ms: u64,
    ) -> tokio::task::JoinHandle<Result<FrameRecord, String>> {
        let imaging = pose_of(&measured).and_then(|p| self.rig.imaging_at(&p));
        let plane = imaging
            .as_ref()
            .and_then(|im| im.plane_of_sharp_focus())
            .map(|p| p.api_spec());
        let covers = imaging
            .map(|im| {
                self.targets_mm
                    .iter()
                    .enumerate()
                    .filter(|(_, t)| {
                        blur_diameter_mm(&im, &Vector3::from(**t)) * 1e3 <= self.coc_um
                    })
                    .map(|(i, _)| i)
                    .collect()
            })
            .unwrap_or_default();
        let file = format!("frame-{index:05}.{}", self.format.extension());
        let (format, measure_quality) = (self.format, self.measure_quality);
        let camera = self.camera.clone();
        let dir = self.dir.clone();
        let pixel_pitch_um = self.rig.sensor.pixel_pitch_um;
        tokio::task::spawn_blocking(move || {
            let (focus, iris) = match measure_quality {
                true => {
                    let (f, i) = frame_quality(&frame.image);
                    (Some(f), i)
                }
                false => (None, None),
            };
            let record = FrameRecord {
                index,
                file,
                setpoints,
                measured,
                camera_sequence: frame.sequence,
                camera_timestamp_ns: frame.camera_timestamp_ns,
                host_time_ms: frame.host_time_ms,
                move_started_ms,
                settled_ms,
                exposure_us: frame.exposure_us,
                gain_db: frame.gain_db,
                readout_us: frame.readout_us,
                width_px: frame.image.width(),
                height_px: frame.image.height(),
                bit_depth: match frame.image {
                    FrameImage::Mono8(_) => 8,
                    FrameImage::Mono16(_) => 16,
                },
                plane_of_sharp_focus: plane,
                covers_targets: covers,
                focus,
                iris,
            };
            // The file carries its record (and the camera, the time, the pitch): a frame
            // copied out of the sweep still says what it is.
            let json = serde_json::to_string(&record).map_err(|e| e.to_string())?;
            let tags = FrameTags {
                record_json: &json,
                host_time_ms: record.host_time_ms,
                camera: &camera,
                pixel_pitch_um,
            };
            let bytes = encode_tagged(&frame.image, format, &tags)?;
            write_atomic(&dir.join(&record.file), &bytes)
                .map_err(|e| format!("{}: {e}", record.file))?;
            Ok(record)
        })
    }
}

/// The pose of measured axis positions (degrees and mm), when the sensor distance is among
/// them; axes absent keep their fronto-parallel value.
pub(super) fn pose_of(measured: &BTreeMap<Axis, f64>) -> Option<crate::optics::Pose> {
    let mut pose = crate::optics::Pose::fronto_parallel(f64::NAN);
    for (&axis, &v) in measured {
        if !v.is_finite() {
            return None;
        }
        pose.set(axis, axis.to_internal(v));
    }
    pose.sensor_distance_mm.is_finite().then_some(pose)
}

/// Bytes a frame of `width x height` takes on disk at `bytes_per_pixel`, at most (an
/// uncompressed TIFF or a PNG that did not compress, and their headers), in a sweep of
/// `targets` targets: its file carries its record (`frame_file`), 16 KiB and a few bytes per
/// covered target at most.
fn frame_bytes(width: u32, height: u32, bytes_per_pixel: u64, targets: usize) -> u64 {
    width as u64 * height as u64 * bytes_per_pixel + 16 * 1024 + 8 * targets as u64
}

impl Acquisition {
    /// Creates the sweep's directory and manifest and starts it; returns its id. The check
    /// that no other sweep runs and the registration of this one happen under one lock, so two
    /// requests at once cannot both start.
    pub fn start_sweep(&self, plan: SweepPlan) -> Result<String, StartError> {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let created = host_time_ms();
        let id = format!("sweep-{created}-{n}");
        let manifest = Manifest {
            id: id.clone(),
            state: SweepState::Running,
            kind: plan.kind,
            created_ms: created,
            finished_ms: None,
            planned_frames: plan.frames.len(),
            format: plan.format,
            targets_mm: plan.targets_mm.clone(),
            coc_um: plan.coc_um,
            plan: plan
                .frames
                .iter()
                .map(|f| f.iter().copied().collect())
                .collect(),
            error: None,
            stopped_by: None,
            products: None,
            triggered_by: None,
            retaken_frames: Vec::new(),
            frames: Vec::new(),
            start_pose: BTreeMap::new(),
            bound: None,
        };
        // Room for every frame at its largest, and the manifest with its reserve.
        let per_frame = {
            let c = self.camera.lock().unwrap_or_else(|e| e.into_inner());
            let s = c.settings();
            let bpp = match s.pixel_format {
                crate::hardware::camera::PixelFormat::Mono8 => 1,
                crate::hardware::camera::PixelFormat::Mono16 => 2,
            };
            frame_bytes(s.roi.width, s.roi.height, bpp, plan.targets_mm.len())
        };
        let needed = per_frame * plan.frames.len() as u64
            + super::storage::manifest_bytes(plan.frames.len());
        let free = self.store.free_bytes().map_err(StartError::Storage)?;
        if needed > free {
            return Err(StartError::NoSpace { needed, free });
        }
        let (tx, rx) = watch::channel(None);
        {
            // One lock decides who owns the motion: no second sweep, no sweep over a move.
            let mut running = lock(&self.sweeps);
            if let Some(other) = running.keys().next() {
                return Err(StartError::Busy(other.clone()));
            }
            if let Some(op) = self.running_operation() {
                return Err(StartError::Operation(op));
            }
            if self.camera_busy() {
                return Err(StartError::CameraBusy);
            }
            self.store.create(&manifest).map_err(StartError::Storage)?;
            running.insert(id.clone(), tx);
        }
        Metrics::inc(&self.metrics.sweeps_started);
        self.events.publish(EventBody::Sweep(SweepNews::Started {
            id: id.clone(),
            state: SweepState::Running,
            planned_frames: plan.frames.len(),
        }));
        let acq = self.clone();
        let task = tokio::spawn(async move { acq.run_sweep(manifest, plan, rx).await });
        let mut tasks = lock(&self.sweep_tasks);
        tasks.retain(|h| !h.is_finished());
        tasks.push(task);
        Ok(id)
    }

    /// Asks a running sweep to stop; false when it is not running.
    pub fn cancel_sweep(&self, id: &str) -> bool {
        let tx = lock(&self.sweeps).get(id).cloned();
        tx.is_some_and(|tx| tx.send(Some(StopReason::Cancel)).is_ok())
    }

    async fn run_sweep(
        self,
        mut manifest: Manifest,
        plan: SweepPlan,
        mut stop: watch::Receiver<Option<StopReason>>,
    ) {
        let mut pending: Option<tokio::task::JoinHandle<Result<FrameRecord, String>>> = None;
        let mut outcome: Result<(), String> = Ok(());
        let mut stopped: Option<StopReason> = None;
        let Some(dir) = self.store.dir(&manifest.id) else {
            // Never for an id start_sweep made; ended as failed all the same, not left running.
            self.finish_sweep(manifest, Err("bad sweep id".into()), None);
            return;
        };
        let sink = FrameSink::new(&self, &plan, dir);
        manifest.start_pose = self.measured_now();
        match self
            .triggered_sweep(&mut manifest, &plan, &sink, &mut stop)
            .await
        {
            super::triggered::Ran::Done {
                outcome: o,
                stopped: s,
            } => {
                self.finish_sweep(manifest, o, s);
                return;
            }
            super::triggered::Ran::Software => {}
        }
        for (index, setpoints) in plan.frames.iter().enumerate() {
            let asked = *stop.borrow();
            if asked.is_some() {
                stopped = asked;
                break;
            }
            let move_started_ms = host_time_ms();
            let motion = self.stage.move_to(setpoints);
            tokio::pin!(motion);
            let asked = tokio::select! {
                r = &mut motion => Err(r),
                r = stop.wait_for(|s| s.is_some()) => Ok(r.ok().and_then(|s| *s)),
            };
            let moved = match asked {
                // A move the stop cut short fails; the stop (sent before the device was
                // told) says why, whichever of the two the select took first.
                Err(Err(_)) if stop.borrow().is_some() => {
                    stopped = *stop.borrow();
                    break;
                }
                Err(moved) => moved,
                Ok(reason) => {
                    stopped = reason.or(Some(StopReason::Shutdown));
                    let _ = self.stage.stop().await;
                    let _ = (&mut motion).await;
                    break;
                }
            };
            // The previous frame's write overlapped this move; record it before going on.
            if let Some(h) = pending.take() {
                if let Err(e) = self.record(&mut manifest, h).await {
                    outcome = Err(e);
                    break;
                }
            }
            if let Err(e) = moved {
                outcome = Err(format!("frame {index}: the move failed: {e}"));
                break;
            }
            let settled_ms = host_time_ms();
            let status = self.stage.status();
            let measured: BTreeMap<Axis, f64> =
                status.axes.iter().map(|a| (a.axis, a.measured)).collect();
            let frame = match self.capture().await {
                Ok(f) => f,
                Err(e) => {
                    outcome = Err(format!("frame {index}: {e}"));
                    break;
                }
            };
            let setpoints: BTreeMap<Axis, f64> = setpoints.iter().copied().collect();
            pending = Some(sink.write(
                index,
                setpoints,
                measured,
                frame,
                move_started_ms,
                settled_ms,
            ));
        }
        if let Some(h) = pending.take() {
            if let Err(e) = self.record(&mut manifest, h).await {
                outcome = outcome.and(Err(e));
            }
        }
        self.finish_sweep(manifest, outcome, stopped);
    }

    /// The sweep's end: its state from how it ended, the final manifest, the counters and the
    /// event.
    pub(super) fn finish_sweep(
        &self,
        mut manifest: Manifest,
        outcome: Result<(), String>,
        stopped: Option<StopReason>,
    ) {
        manifest.state = match (stopped, &outcome) {
            (_, Err(_)) => SweepState::Failed,
            (Some(StopReason::Shutdown), _) => SweepState::Interrupted,
            (Some(_), _) => SweepState::Cancelled,
            (None, Ok(())) => SweepState::Completed,
        };
        manifest.error = outcome.err();
        manifest.stopped_by = stopped;
        if stopped == Some(StopReason::Shutdown) {
            manifest.error = Some("the daemon was stopped (SIGTERM) while the sweep ran".into());
        }
        manifest.finished_ms = Some(host_time_ms());
        if manifest.state == SweepState::Completed {
            manifest.bound = self.bound_of(&manifest);
        }
        let counter = match manifest.state {
            SweepState::Completed => &self.metrics.sweeps_completed,
            SweepState::Cancelled => &self.metrics.sweeps_cancelled,
            SweepState::Interrupted => &self.metrics.sweeps_interrupted,
            _ => &self.metrics.sweeps_failed,
        };
        Metrics::inc(counter);
        self.metrics
            .observe_sweep(host_time_ms().saturating_sub(manifest.created_ms) as f64 / 1000.0);
        // The store answers with this state even when it cannot be written.
        match self.store.save(&manifest) {
            Ok(()) => self.store.finish(&manifest.id),
            Err(e) => tracing::error!(sweep = %manifest.id, "cannot save the final manifest: {e}"),
        }
        lock(&self.sweeps).remove(&manifest.id);
        tracing::info!(sweep = %manifest.id, state = ?manifest.state, frames = manifest.frames.len(), "sweep ended");
        self.events.publish(EventBody::Sweep(SweepNews::Ended {
            id: manifest.id.clone(),
            state: manifest.state,
            frames: manifest.frames.len(),
            planned_frames: manifest.planned_frames,
            error: manifest.error.clone(),
            stopped_by: manifest.stopped_by,
        }));
    }

    /// A finished sweep's physical bound over its plan, from where it began, with the
    /// exposures and readouts its frames recorded (see [`super::bound`]).
    fn bound_of(&self, manifest: &Manifest) -> Option<super::bound::SweepBound> {
        let readout_hidden = manifest.triggered_by == Some(TriggerSource::Hardware)
            && lock(&self.camera)
                .trigger_input()
                .is_some_and(|i| i.global_shutter);
        let frames: Option<Vec<super::bound::BoundFrame>> = manifest
            .plan
            .iter()
            .enumerate()
            .map(|(k, setpoints)| {
                let f = manifest.frames.iter().find(|f| f.index == k)?;
                Some(super::bound::BoundFrame {
                    setpoints,
                    exposure_us: f.exposure_us,
                    readout_us: f.readout_us.unwrap_or(0.0),
                })
            })
            .collect();
        let took_s = manifest.finished_ms?.saturating_sub(manifest.created_ms) as f64 / 1e3;
        super::bound::physical_bound(
            &manifest.start_pose,
            &frames?,
            self.stage.axes(),
            readout_hidden,
            took_s,
        )
    }

    /// Waits for a frame's write and lists it in the manifest (rewritten atomically).
    pub(super) async fn record(
        &self,
        manifest: &mut Manifest,
        write: tokio::task::JoinHandle<Result<FrameRecord, String>>,
    ) -> Result<(), String> {
        let rec = write.await.map_err(|e| format!("frame writer: {e}"))??;
        manifest.frames.push(rec);
        self.store
            .save(manifest)
            .map_err(|e| format!("manifest: {e}"))?;
        Metrics::inc(&self.metrics.frames_stored);
        self.events.publish(EventBody::Sweep(SweepNews::Progress {
            id: manifest.id.clone(),
            state: SweepState::Running,
            frames: manifest.frames.len(),
            planned_frames: manifest.planned_frames,
        }));
        Ok(())
    }

    /// One frame, retried when the camera drops it or delivers it incomplete, or when none
    /// comes (at most [`TIMEOUT_TRIES`] times). A retry is a new snap: a fresh exposure at the
    /// same pose (the stage stands still meanwhile), so a late frame of the first can only be
    /// the same picture, and a snap's stream ends with it, so none is left for the next pose.
    pub async fn capture(&self) -> Result<std::sync::Arc<Frame>, CameraError> {
        let mut last = CameraError::NotStarted;
        let mut timeouts = 0;
        let intended = self.settings_out_of_run();
        for _ in 0..CAPTURE_TRIES {
            let cam = self.camera.clone();
            let r = tokio::task::spawn_blocking(move || {
                let mut c = cam.lock().unwrap_or_else(|e| e.into_inner());
                super::camera_state::out_of_run(c.as_mut(), &intended)?;
                let timeout = Duration::from_secs_f64(c.settings().exposure_us * 1e-6 + 2.0);
                c.snap(timeout)
            })
            .await
            .unwrap_or_else(|e| Err(CameraError::Backend(e.to_string())));
            // Every camera fault is an event: a lost frame (retried), and a camera that stops
            // answering, once, until a frame comes again.
            match r {
                Ok(f) => {
                    if self
                        .camera_failing
                        .swap(false, std::sync::atomic::Ordering::SeqCst)
                    {
                        self.events
                            .publish(EventBody::Camera(CameraNews::Delivering {
                                delivering: true,
                            }));
                    }
                    let f = std::sync::Arc::new(f);
                    self.show(&f);
                    return Ok(f);
                }
                Err(e)
                    if match e {
                        CameraError::Dropped { .. } | CameraError::Incomplete { .. } => true,
                        CameraError::Timeout(_) => timeouts + 1 < TIMEOUT_TRIES,
                        _ => false,
                    } =>
                {
                    if matches!(e, CameraError::Timeout(_)) {
                        timeouts += 1;
                    }
                    Metrics::inc(&self.metrics.frames_retried);
                    tracing::warn!("capture retried: {e}");
                    self.events
                        .publish(EventBody::Camera(CameraNews::FrameLost {
                            frame_lost: e.to_string(),
                            retrying: true,
                        }));
                    last = e;
                }
                Err(e) => {
                    self.camera_failed(&e);
                    return Err(e);
                }
            }
        }
        Err(last)
    }
}
