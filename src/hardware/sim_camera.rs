//! The simulated camera as a [`Camera`]: it renders, with scheim-sim's ray-traced renderer, what
//! the rig sees at the pose its `PoseSource` reports (the simulated axes' true positions), and
//! injects dropped frames and disconnection on demand.

use super::camera::{
    validate_settings, Camera, CameraError, CameraInfo, CameraSettings, Frame, FrameImage,
    PixelFormat, Roi, TriggerInput, TriggerMode,
};
use crate::optics::{Lens, Pose};
use scheim_sim::camera::photometry::{to_digital, Photometry};
use scheim_sim::camera::render::{Diffraction, FastOptions, FastRenderer, Occlusion, SensorSpec};
use scheim_sim::camera::scene::Scene;
use scheim_sim::raytrace::{FrontRim, OpticalRig, ThickLens};
use scheim_sim::stage::trigger::TriggerLine;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The simulator's ray-traced rig for a lens and a pose given in scheimd's terms. Only plain
/// numbers cross: the simulator builds its own thick lens from them.
pub fn optical_rig(lens: &Lens, pose: &Pose) -> OpticalRig {
    OpticalRig::new(
        ThickLens::from_pupils(
            lens.focal_length_mm,
            lens.pupil_magnification,
            lens.entrance_pupil_mm,
            lens.exit_pupil_mm,
            lens.f_number,
        ),
        pose.lens_tilt,
        pose.lens_swing,
        pose.sensor_tilt,
        pose.sensor_swing,
        pose.sensor_distance_mm,
    )
}

/// Where the rig's axes truly are when a frame is exposed.
pub type PoseSource = Arc<dyn Fn() -> Pose + Send + Sync>;

/// Where the rig's axes truly were at an instant (the simulated stage's history); `None`
/// while that is not known (yet: the stage has not published past it; or any more: before the
/// history's first sample).
pub type PoseAt = Arc<dyn Fn(Instant) -> Option<Pose> + Send + Sync>;

/// The simulated camera's trigger input: the cable from the simulated stage controller, and
/// the stage's history, so that a frame shows the poses the stage truly held while it exposed.
#[derive(Clone)]
pub struct TriggerWiring {
    pub line: Arc<TriggerLine>,
    pub pose_at: PoseAt,
}

/// Samples of the pose across a global-shutter exposure, to see whether the stage moved
/// during it.
pub const EXPOSURE_SAMPLES: usize = 5;

/// How long after an instant its pose may take to reach the stage's history: the stage's
/// loop publishes about every millisecond, much later only when the machine is starved.
const HISTORY_PATIENCE: Duration = Duration::from_millis(250);

/// Poses rendered across an exposure during which the stage moved, the radiance averaged: a
/// smear rather than a few ghosts, so a timing mistake shows in the pixels.
pub const MOTION_SAMPLES: usize = 24;

mod truth;
pub use truth::{AxisZero, ExposureLog, ExposureTruth, SimTruth, EXPOSURES_KEPT};

/// Faults to inject.
#[derive(Debug, Default)]
pub struct CameraFaults {
    /// Probability that a frame is lost in transit.
    pub drop_rate: std::sync::Mutex<f64>,
    /// The camera is unplugged.
    pub disconnected: AtomicBool,
    /// The next this many software-triggered or free-run frames never arrive: the camera
    /// missed the trigger or the frame was lost whole (the receiver times out).
    pub vanish: std::sync::atomic::AtomicU32,
}

/// Readout time per sensor row (us): a 60 frames/s class 1280 x 1024 sensor reads a full
/// frame in 16 ms. The simulated camera delivers a frame exposure + rows x this after it
/// starts, as such a sensor would.
pub const LINE_TIME_US: f64 = 16.0;

/// Row bands of a rolling-shutter frame, each rendered at the pose of its mid-exposure.
pub const ROLLING_BANDS: usize = 16;

pub use super::camera::Shutter;

/// `[sim.camera]`: how the simulated camera renders. Physics the renderer can leave out for
/// speed, or the sensor's kind; not truth (the daemon may know it), so not in `[sim.truth]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimCameraOptions {
    /// Global: every row exposed over the same interval (a stage that moves during a
    /// triggered exposure smears the whole frame). Rolling: row `r` starts
    /// exposing `r` line times after the first ([`LINE_TIME_US`]), so a stage that moves
    /// during the readout shears the frame: [`ROLLING_BANDS`] bands of rows, each seen at the
    /// pose the stage truly holds at its mid-exposure.
    pub shutter: Shutter,
    /// `"layered"` (the default: a defocused near plane's blur spreads over what lies behind
    /// it) or `"gather"` (cheaper, one image of nearest hits).
    pub occlusion: Occlusion,
    /// The Airy pattern of the pupil at this wavelength (nm); absent: none. Costs a
    /// convolution of each frame (`scheim-sim bench-render` states it).
    pub diffraction_nm: Option<f64>,
    /// The lens's front rim, `{ radius_mm, distance_mm }` in front of the entrance pupil: it
    /// clips off-axis bundles (the lens's own vignetting, beyond the natural cos^4).
    pub front_rim: Option<FrontRim>,
}

impl SimCameraOptions {
    /// Checks the wavelength; the error names the field under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<(), crate::optics::InvalidInput> {
        if let Some(nm) = self.diffraction_nm {
            if !(200.0..=2000.0).contains(&nm) {
                return Err(crate::optics::InvalidInput::new(
                    format!("{prefix}.diffraction_nm"),
                    "a wavelength from 200 to 2000 nm",
                ));
            }
        }
        if let Some(rim) = &self.front_rim {
            for (name, v) in [
                ("radius_mm", rim.radius_mm),
                ("distance_mm", rim.distance_mm),
            ] {
                if !(v.is_finite() && v > 0.0 && v <= 1e4) {
                    return Err(crate::optics::InvalidInput::new(
                        format!("{prefix}.front_rim.{name}"),
                        "a length from 0 to 10 m (mm, > 0)",
                    ));
                }
            }
        }
        Ok(())
    }

    fn render_options(&self) -> FastOptions {
        FastOptions {
            occlusion: self.occlusion,
            diffraction: self
                .diffraction_nm
                .map(|wavelength_nm| Diffraction { wavelength_nm }),
            ..FastOptions::default()
        }
    }
}

/// The simulated camera's scene, shared with whoever may restage it (`PUT /v1/sim/scene`):
/// a frame renders the scene current when its exposure starts.
#[derive(Debug, Clone)]
pub struct SceneHandle(Arc<std::sync::RwLock<Arc<Scene>>>);

impl SceneHandle {
    pub fn new(scene: Scene) -> SceneHandle {
        SceneHandle(Arc::new(std::sync::RwLock::new(Arc::new(scene))))
    }

    pub fn get(&self) -> Arc<Scene> {
        self.0.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Replaces the scene after checking it; the error is `(field, what is wrong)` and leaves
    /// the scene as it was.
    pub fn set(&self, scene: Scene) -> Result<Arc<Scene>, (String, String)> {
        scene.validate()?;
        let scene = Arc::new(scene);
        *self.0.write().unwrap_or_else(|e| e.into_inner()) = scene.clone();
        Ok(scene)
    }
}

pub struct SimCamera {
    lens: Lens,
    truth: SimTruth,
    sensor: SensorSpec,
    scene: SceneHandle,
    pose: PoseSource,
    settings: CameraSettings,
    running: bool,
    triggered: u32,
    sequence: u64,
    started: Instant,
    rng: u64,
    /// Keeps the render buffers from frame to frame.
    renderer: FastRenderer,
    options: SimCameraOptions,
    /// The trigger input, when the simulated stage's output is wired to it.
    wiring: Option<TriggerWiring>,
    /// The stage's history, when the camera can read it: a rolling-shutter frame's bands are
    /// then seen at the poses the stage held at their instants, however late the render runs
    /// (without it, each band waits for its instant in real time and reads the pose then,
    /// which a loaded machine makes late).
    history: Option<PoseAt>,
    pub faults: Arc<CameraFaults>,
    pub exposures: Arc<ExposureLog>,
}

impl SimCamera {
    pub fn new(lens: Lens, sensor: SensorSpec, scene: Scene, pose: PoseSource) -> SimCamera {
        SimCamera {
            lens,
            truth: SimTruth::default(),
            sensor,
            scene: SceneHandle::new(scene),
            pose,
            settings: CameraSettings {
                exposure_us: 10_000.0,
                gain_db: 0.0,
                roi: Roi {
                    x: 0,
                    y: 0,
                    width: sensor.width_px,
                    height: sensor.height_px,
                },
                pixel_format: PixelFormat::Mono8,
                trigger: TriggerMode::FreeRun,
            },
            running: false,
            triggered: 0,
            sequence: 0,
            started: Instant::now(),
            rng: 0x5EED,
            renderer: FastRenderer::default(),
            options: SimCameraOptions::default(),
            wiring: None,
            history: None,
            faults: Arc::new(CameraFaults::default()),
            exposures: Arc::default(),
        }
    }

    /// The handle through which the scene can be restaged while the camera runs.
    pub fn scene_handle(&self) -> SceneHandle {
        self.scene.clone()
    }

    /// The rig as it truly is (the daemon never sees this). A truth the simulator cannot
    /// render (see [`SimTruth::check_with`]) is refused by the config; here its aberrations
    /// would be left out.
    pub fn with_truth(mut self, truth: SimTruth) -> SimCamera {
        self.truth = truth;
        if truth.pivot_px.is_some() {
            self.sensor.pivot_px = truth.pivot_px;
        }
        self
    }

    /// How it renders: shutter, occlusion, diffraction.
    pub fn with_options(mut self, options: SimCameraOptions) -> SimCamera {
        self.options = options;
        self
    }

    /// Wires the trigger input to the simulated stage's output (and, unless given apart, reads
    /// the stage's history through it).
    pub fn with_trigger(mut self, wiring: TriggerWiring) -> SimCamera {
        self.history.get_or_insert_with(|| wiring.pose_at.clone());
        self.wiring = Some(wiring);
        self
    }

    /// Reads the stage's history: where the axes were at an instant.
    pub fn with_history(mut self, pose_at: PoseAt) -> SimCamera {
        self.history = Some(pose_at);
        self
    }

    /// The instants at which a rolling-shutter frame whose first row starts exposing at
    /// `start` sees each of its [`ROLLING_BANDS`] bands: the band's middle row starts
    /// `(row - roi.y)` line times after the first row read and exposes for the exposure time,
    /// so its mid-exposure is half that later.
    fn band_instants(&self, start: Instant) -> Vec<Instant> {
        let h = self.sensor.height_px as f64;
        (0..ROLLING_BANDS)
            .map(|b| {
                let row = (b as f64 + 0.5) * h / ROLLING_BANDS as f64;
                let us = (row - self.settings.roi.y as f64).max(0.0) * LINE_TIME_US
                    + 0.5 * self.settings.exposure_us;
                start + Duration::from_secs_f64(us.max(0.0) * 1e-6)
            })
            .collect()
    }

    /// The stage's poses at `instants` from its history, once the stage's loop has published
    /// past the last of them (it does about every millisecond: asked again every 0.2 ms until
    /// then); `None` without a history, or when the poses are still unknown
    /// [`HISTORY_PATIENCE`] after the last instant (before the history's first sample).
    fn history_at(&self, instants: &[Instant]) -> Option<Vec<Pose>> {
        let history = self.history.as_ref()?;
        let Some(&last) = instants.last() else {
            return Some(Vec::new());
        };
        if let Some(wait) = last.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        loop {
            if let Some(poses) = instants.iter().map(|t| history(*t)).collect() {
                return Some(poses);
            }
            if last.elapsed() >= HISTORY_PATIENCE {
                return None;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// The stage's poses at `instants`: from its history ([`SimCamera::history_at`]), else
    /// read in real time as each instant comes.
    fn poses_at(&self, instants: &[Instant]) -> Vec<Pose> {
        self.history_at(instants).unwrap_or_else(|| {
            instants
                .iter()
                .map(|at| {
                    if let Some(wait) = at.checked_duration_since(Instant::now()) {
                        std::thread::sleep(wait);
                    }
                    (self.pose)()
                })
                .collect()
        })
    }

    fn chance(&mut self, p: f64) -> bool {
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        ((self.rng >> 11) as f64 / (1u64 << 53) as f64) < p
    }

    /// Renders at the poses of the frame's row bands (one pose: a global shutter), or, with
    /// `blurred`, at each pose in turn with the radiance averaged (a global shutter exposed
    /// while the stage moved).
    fn render(&mut self, axes: &[Pose], blurred: bool) -> FrameImage {
        let rim = self.options.front_rim;
        let rigs: Vec<OpticalRig> = axes
            .iter()
            .map(|a| {
                let rig = self.truth.rig(&self.lens, a);
                rim.map_or(rig, |r| rig.with_front_rim(r))
            })
            .collect();
        let scene = self.scene.get();
        let options = self.options.render_options();
        let (radiance, w): (std::borrow::Cow<[f32]>, usize) = if blurred {
            let mut averaged: Vec<f32> = Vec::new();
            let mut width = 0;
            for rig in &rigs {
                let r = self
                    .renderer
                    .render_with(rig, &self.sensor, &scene, options);
                width = r.width;
                if averaged.is_empty() {
                    averaged = vec![0.0; r.radiance.len()];
                }
                for (a, v) in averaged.iter_mut().zip(&r.radiance) {
                    *a += v / rigs.len() as f32;
                }
            }
            (std::borrow::Cow::Owned(averaged), width)
        } else {
            let frame = match rigs.as_slice() {
                [rig] => self
                    .renderer
                    .render_with(rig, &self.sensor, &scene, options),
                bands => self
                    .renderer
                    .render_rolling(bands, &self.sensor, &scene, options),
            };
            (std::borrow::Cow::Borrowed(&frame.radiance[..]), frame.width)
        };
        let bit_depth = match self.settings.pixel_format {
            PixelFormat::Mono8 => 8,
            PixelFormat::Mono16 => 16,
        };
        let photometry = Photometry {
            exposure_us: self.settings.exposure_us,
            gain: 10f64.powf(self.settings.gain_db / 20.0),
            bit_depth,
            noise: true,
            seed: self.sequence + 1,
            ..Photometry::default()
        };
        let dn = to_digital(&radiance, &photometry);
        let r = self.settings.roi;
        let crop: Vec<u16> = (r.y..r.y + r.height)
            .flat_map(|y| (r.x..r.x + r.width).map(move |x| (y as usize, x as usize)))
            .map(|(y, x)| dn[y * w + x])
            .collect();
        match self.settings.pixel_format {
            PixelFormat::Mono8 => FrameImage::Mono8(
                image::GrayImage::from_raw(
                    r.width,
                    r.height,
                    crop.iter().map(|&v| v as u8).collect(),
                )
                .expect("roi-sized buffer"),
            ),
            PixelFormat::Mono16 => FrameImage::Mono16(
                image::ImageBuffer::from_raw(r.width, r.height, crop).expect("roi-sized buffer"),
            ),
        }
    }

    /// One frame exposed on the next edge of the trigger input: at the poses the stage truly
    /// held from the edge to the exposure's end (looked up in its history, so a render that
    /// lags does not move the exposure), blurred if the stage moved meanwhile, delivered no
    /// sooner than a real sensor would have read it out, stamped with the edge's time on this
    /// camera's clock.
    fn next_triggered(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        let Some(wiring) = self.wiring.clone() else {
            return Err(CameraError::NotStarted);
        };
        let edge = wiring
            .line
            .wait(timeout)
            .ok_or(CameraError::Timeout(timeout))?;
        self.check_connected()?;
        let exposure_us = self.settings.exposure_us;
        let readout_us = self.settings.roi.height as f64 * LINE_TIME_US;
        let after = |us: f64| edge.at + Duration::from_secs_f64(us.max(0.0) * 1e-6);
        let instants: Vec<Instant> = match self.options.shutter {
            Shutter::Global => (0..EXPOSURE_SAMPLES)
                .map(|k| after(exposure_us * k as f64 / (EXPOSURE_SAMPLES - 1) as f64))
                .collect(),
            Shutter::Rolling => self.band_instants(edge.at),
        };
        let global = self.options.shutter == Shutter::Global;
        // A global shutter's frame is rendered at the edge's pose while the exposure goes on
        // (a render takes longer than a readout; a real sensor's frame is done one readout
        // after the exposure): kept if the stage held that pose throughout, which the whole
        // exposure's history says once it is over; a stage that moved is rendered again,
        // blurred. The image is the same either way, only sooner.
        let early = match global {
            true => self
                .history_at(&instants[..1])
                .map(|edge_pose| self.render(&edge_pose, false)),
            false => None,
        };
        // A wired camera reads the history (`with_trigger`).
        let poses = self
            .history_at(&instants)
            .ok_or_else(|| CameraError::Backend("the simulated stage has no history".into()))?;
        let truth = ExposureTruth::of(&poses);
        let blurred = global && truth.motion > 1e-9;
        let image = if global && !blurred {
            // At rest: every sample is the edge's pose, the one rendered.
            match early {
                Some(image) => image,
                None => self.render(&poses[..1], false),
            }
        } else if blurred {
            let instants: Vec<Instant> = (0..MOTION_SAMPLES)
                .map(|k| after(exposure_us * (k as f64 + 0.5) / MOTION_SAMPLES as f64))
                .collect();
            let smear = self
                .history_at(&instants)
                .ok_or_else(|| CameraError::Backend("the simulated stage has no history".into()))?;
            self.render(&smear, true)
        } else {
            self.render(&poses, false)
        };
        let delivered = after(exposure_us + readout_us);
        if let Some(wait) = delivered.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let stamp = edge.at.saturating_duration_since(self.started);
        self.deliver(truth, image, stamp, readout_us)
    }

    /// A frame read out: numbered, its truth logged, then lost in transit at the injected
    /// rate, or handed over stamped `stamp` on this camera's clock.
    fn deliver(
        &mut self,
        truth: ExposureTruth,
        image: FrameImage,
        stamp: Duration,
        readout_us: f64,
    ) -> Result<Frame, CameraError> {
        self.sequence += 1;
        let sequence = self.sequence;
        self.exposures.record(sequence, truth);
        let drop_rate = *self
            .faults
            .drop_rate
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if self.chance(drop_rate) {
            return Err(CameraError::Dropped { sequence });
        }
        Ok(Frame {
            sequence,
            camera_timestamp_ns: stamp.as_nanos() as u64,
            host_time_ms: super::host_time_ms(),
            exposure_us: self.settings.exposure_us,
            gain_db: self.settings.gain_db,
            readout_us: Some(readout_us),
            image,
        })
    }

    fn check_connected(&self) -> Result<(), CameraError> {
        if self.faults.disconnected.load(Ordering::SeqCst) {
            Err(CameraError::Disconnected(
                "the simulated camera was unplugged".into(),
            ))
        } else {
            Ok(())
        }
    }
}

impl Camera for SimCamera {
    fn info(&self) -> CameraInfo {
        CameraInfo {
            vendor: "scheimd".into(),
            model: "scheim-sim camera".into(),
            serial: "SIM-0001".into(),
            width_px: self.sensor.width_px,
            height_px: self.sensor.height_px,
            pixel_formats: vec![PixelFormat::Mono8, PixelFormat::Mono16],
        }
    }

    fn settings(&self) -> CameraSettings {
        self.settings
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CameraError> {
        self.check_connected()?;
        validate_settings(settings, self.sensor.width_px, self.sensor.height_px)?;
        if settings.trigger == TriggerMode::Hardware && self.wiring.is_none() {
            return Err(CameraError::InvalidSetting {
                field: "trigger".into(),
                reason: "no trigger input is wired to this simulated camera".into(),
            });
        }
        self.settings = *settings;
        Ok(())
    }

    fn start(&mut self) -> Result<(), CameraError> {
        self.check_connected()?;
        self.running = true;
        self.triggered = 0;
        if let (TriggerMode::Hardware, Some(w)) = (self.settings.trigger, &self.wiring) {
            // Armed now: edges from before do not expose.
            w.line.clear();
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), CameraError> {
        self.running = false;
        Ok(())
    }

    fn trigger(&mut self) -> Result<(), CameraError> {
        self.check_connected()?;
        if !self.running {
            return Err(CameraError::NotStarted);
        }
        self.triggered += 1;
        Ok(())
    }

    fn trigger_input(&self) -> Option<TriggerInput> {
        self.wiring.as_ref().map(|_| TriggerInput {
            global_shutter: self.options.shutter == Shutter::Global,
            readout_us: self.settings.roi.height as f64 * LINE_TIME_US,
        })
    }

    fn next_frame(&mut self, timeout: Duration) -> Result<Frame, CameraError> {
        self.check_connected()?;
        if !self.running {
            return Err(CameraError::NotStarted);
        }
        if self.settings.trigger == TriggerMode::Hardware {
            return self.next_triggered(timeout);
        }
        if self.settings.trigger == TriggerMode::Software {
            if self.triggered == 0 {
                std::thread::sleep(timeout);
                return Err(CameraError::Timeout(timeout));
            }
            self.triggered -= 1;
        }
        if self
            .faults
            .vanish
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
            .is_ok()
        {
            std::thread::sleep(timeout);
            return Err(CameraError::Timeout(timeout));
        }
        // The render stands in for the exposure and the readout; the frame is not delivered
        // before a real sensor would have exposed and read it out, so sweeps take their
        // physical time.
        let exposing = Instant::now();
        let readout_us = self.settings.roi.height as f64 * LINE_TIME_US;
        let poses = match self.options.shutter {
            Shutter::Global => vec![(self.pose)()],
            // Each band at the pose the stage holds at its mid-exposure.
            Shutter::Rolling => self.poses_at(&self.band_instants(exposing)),
        };
        // The truth a test reads: the pose of the frame's middle (all of it, globally).
        let truth = ExposureTruth::of(&poses);
        let image = self.render(&poses, false);
        let physical = Duration::from_secs_f64((self.settings.exposure_us + readout_us) * 1e-6);
        if let Some(rest) = physical.checked_sub(exposing.elapsed()) {
            std::thread::sleep(rest);
        }
        let stamp = self.started.elapsed();
        self.deliver(truth, image, stamp, readout_us)
    }
}
