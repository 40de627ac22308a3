//! The built-in simulated rig, in process: scheim-sim's stage firmware behind a real pty (the
//! daemon reaches it through the same serial driver as a real rig) and the simulated camera
//! rendering at the axes' true positions.

use crate::acquisition::storage::SweepStore;
use crate::acquisition::Acquisition;
use crate::api::{AppState, Security};
use crate::hardware::serial_stage::SerialOptions;
use crate::hardware::sim_camera::{
    CameraFaults, ExposureLog, SimCamera, SimCameraOptions, SimTruth, TriggerWiring,
};
use crate::hardware::sim_rig::sim_rig_axes;
use crate::hardware::SerialStage;
use crate::optics::{Lens, Pose, SensorGrid};
use scheim_sim::camera::render::SensorSpec;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::stage::firmware::default_axes;
use scheim_sim::stage::in_process::InProcessStage;
use scheim_sim::stage::serve::{off_centre_positions, SimOptions};
use std::path::PathBuf;
use std::sync::Arc;

/// The 150 mm iris lens of config/lenses/iris-150mm.json (the benches' fixture).
pub fn sim_lens() -> Lens {
    crate::bench::iris_lens()
}

/// An iris in front of a checkerboard, around 2 m.
pub fn sim_scene() -> Scene {
    Scene {
        background: 0.1,
        planes: vec![
            TexturedPlane {
                rotation_deg: 0.0,
                center_mm: [0.0, 0.0, -2000.0],
                normal: [0.0, 0.0, 1.0],
                width_mm: 30.0,
                height_mm: 30.0,
                texture: Texture::Iris {
                    iris_diameter_mm: 11.0,
                    pupil_diameter_mm: 4.0,
                    seed: 1,
                },
            },
            TexturedPlane {
                rotation_deg: 0.0,
                center_mm: [0.0, 0.0, -2100.0],
                normal: [0.0, 0.0, 1.0],
                width_mm: 300.0,
                height_mm: 300.0,
                texture: Texture::Checkerboard { square_mm: 2.0 },
            },
        ],
    }
}

/// What the built-in rig is started with.
#[derive(Debug, Clone)]
pub struct SimRigOptions {
    /// Sweep storage root.
    pub storage: PathBuf,
    /// The lens as configured (the model's; [`SimRigOptions::truth`] may move the true one).
    pub lens: Lens,
    pub scene: Scene,
    pub sensor: SensorSpec,
    /// Bearer token for mutating calls (required when bound off loopback).
    pub token: Option<String>,
    /// Host names besides the daemon's addresses (`http.allowed_hosts`).
    pub allowed_hosts: Vec<String>,
    /// The stage's clock against the wall's (the soak runs motion faster than life).
    pub time_scale: f64,
    /// A path for the daemon to open that follows the stage's current pty, as a
    /// `/dev/serial/by-id` link follows an adapter: with it the stage can be unplugged and
    /// plugged back (`InProcessStage::control("unplug MS")`).
    pub link: Option<PathBuf>,
    /// How the rig truly differs from its config (the camera renders it; the daemon is never
    /// told): ideal by default.
    pub truth: SimTruth,
    /// How its camera renders (`[sim.camera]`).
    pub camera: SimCameraOptions,
    /// The calibration the daemon's optics run with (measured of this rig, or none): the
    /// daemon's side, apart from `truth`.
    pub calibration: Option<crate::calibration::profile::ActiveCalibration>,
    /// The stage's trigger output is wired to the camera's trigger input (`[sim]
    /// trigger_wired`, true by default); without the cable, sweeps trigger in software.
    pub trigger_wired: bool,
}

impl SimRigOptions {
    /// The test rig: [`sim_scene`], [`sim_lens`], a 640 x 512 sensor of 3.45 um pixels, the
    /// ideal truth, storing sweeps in `storage`. (Plain `scheimd` serves config/sim.toml's rig,
    /// [`crate::config::Config::builtin`], through [`crate::rig::from_config`].)
    pub fn new(storage: impl Into<PathBuf>) -> SimRigOptions {
        SimRigOptions {
            storage: storage.into(),
            lens: sim_lens(),
            scene: sim_scene(),
            sensor: SensorSpec {
                pixel_pitch_um: 3.45,
                width_px: 640,
                height_px: 512,
                pivot_px: None,
            },
            token: None,
            allowed_hosts: Vec::new(),
            time_scale: 1.0,
            link: None,
            truth: SimTruth::default(),
            camera: SimCameraOptions::default(),
            calibration: None,
            trigger_wired: true,
        }
    }

    /// The API's security settings for these options (the address is learned at bind time).
    pub fn security(&self) -> Security {
        Security {
            token: self.token.as_deref().map(Arc::from),
            hosts: crate::api::state::HostPolicy::new(
                std::net::SocketAddr::from(([127, 0, 0, 1], 0)),
                self.allowed_hosts.clone(),
            ),
        }
    }
}

/// A running simulated rig and the API state over it.
pub struct SimRig {
    pub stage_sim: InProcessStage,
    pub state: AppState,
    /// The simulated camera's fault injection (dropped frames, unplugging).
    pub camera_faults: Arc<CameraFaults>,
    /// The true pose at each exposure, by camera sequence (never shown to the daemon).
    pub exposures: Arc<ExposureLog>,
}

impl SimRig {
    /// Starts the stage firmware behind its pty, the serial driver on it, the simulated camera
    /// and the controller. Call inside a tokio runtime.
    pub fn start(options: SimRigOptions) -> std::io::Result<SimRig> {
        let axes = default_axes();
        let start = off_centre_positions(&axes);
        let stage_sim = InProcessStage::start(SimOptions {
            time_scale: options.time_scale,
            link: options.link.clone(),
            ..SimOptions::new(axes, start)
        })?;
        let config = sim_rig_axes();
        let stage = SerialStage::open(SerialOptions::new(stage_sim.path.clone()), config.clone());
        let truth = stage_sim.truth_handle();
        // The camera sees the axes' true positions: physical steps through the config's units.
        let axes_config = config.clone();
        let to_pose = move |steps: &[f64]| {
            let mut p = Pose::fronto_parallel(160.0);
            for c in &axes_config {
                if let Some(s) = steps.get(c.firmware_axis as usize) {
                    p.set(
                        c.axis,
                        c.axis.to_internal(c.home_position + s / c.steps_per_unit),
                    );
                }
            }
            p
        };
        let now_pose = to_pose.clone();
        let pose = Arc::new(move || {
            let steps = truth.lock().map(|g| g.clone()).unwrap_or_default();
            now_pose(&steps)
        });
        // And its trigger input is wired to the stage's trigger output.
        let history = stage_sim.history.clone();
        let wiring = TriggerWiring {
            line: stage_sim.trigger_line.clone(),
            pose_at: Arc::new(move |at| history.at(at).map(|steps| to_pose(&steps))),
        };
        let security = options.security();
        let sensor = options.sensor;
        let mut camera = SimCamera::new(options.lens, sensor, options.scene, pose)
            .with_truth(options.truth)
            .with_options(options.camera)
            .with_history(wiring.pose_at.clone());
        if options.trigger_wired {
            camera = camera.with_trigger(wiring);
        }
        let scene = camera.scene_handle();
        let camera_faults = camera.faults.clone();
        let exposures = camera.exposures.clone();
        let grid = SensorGrid {
            pixel_pitch_um: sensor.pixel_pitch_um,
            width_px: sensor.width_px,
            height_px: sensor.height_px,
            // The model's: the configured pivot (the camera's may differ, by the truth).
            pivot_px: sensor.pivot_px,
        };
        let store = SweepStore::open(&options.storage)?;
        let mut acq =
            Acquisition::new(Arc::new(stage), Box::new(camera), options.lens, grid, store)?;
        if let Some(c) = options.calibration {
            acq = acq.with_calibration(c);
        }
        let state = AppState::new(acq, security).with_sim_scene(scene);
        Ok(SimRig {
            stage_sim,
            state,
            camera_faults,
            exposures,
        })
    }
}
