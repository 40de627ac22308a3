//! A rig from a config: the serial stage on `stage.port` (`"sim"`: the built-in simulator's
//! firmware behind a pty) and the camera backend the config names.

use super::sim::{sim_scene, SimRig, SimRigOptions};
use crate::acquisition::storage::SweepStore;
use crate::acquisition::Acquisition;
use crate::api::state::HostPolicy;
use crate::api::{AppState, Security};
use crate::hardware::serial_stage::SerialOptions;
use crate::hardware::sim_camera::SimCamera;
use crate::hardware::SerialStage;
use crate::optics::{Pose, SensorGrid};
use scheim_sim::camera::render::SensorSpec;
use scheim_sim::stage::in_process::InProcessStage;
use std::sync::Arc;

/// The simulator's sensor for a config's sensor grid (the pivot is the optics' concern).
fn sensor_spec(g: &SensorGrid) -> SensorSpec {
    SensorSpec {
        pixel_pitch_um: g.pixel_pitch_um,
        width_px: g.width_px,
        height_px: g.height_px,
        // The camera's sensor is where the config says, unless [sim.truth] says otherwise.
        pivot_px: g.pivot_px,
    }
}

/// A started rig: the API state, and the in-process simulator when the rig is simulated.
pub struct Running {
    pub state: AppState,
    pub _sim: Option<InProcessStage>,
}

/// Starts the rig a config describes: the serial stage on `stage.port` (`"sim"`: the built-in
/// simulator's firmware behind a pty) and the camera backend it names.
pub fn from_config(
    config: &crate::config::Config,
    storage: &std::path::Path,
    token: Option<String>,
) -> Result<Running, String> {
    use crate::config::CameraBackend;
    let sim_camera_ok = config.camera.backend == CameraBackend::Sim;
    if config.stage.port == "sim" && sim_camera_ok {
        let mut options = SimRigOptions::new(storage);
        options.token = token;
        options.allowed_hosts = config.allowed_hosts.clone();
        options.sensor = sensor_spec(&config.sensor);
        options.truth = config.sim_truth;
        options.camera = config.sim_camera;
        options.trigger_wired = config.sim_trigger_wired;
        options.lens = config.lens;
        options.calibration = config.calibration.clone();
        let rig = SimRig::start(options).map_err(|e| e.to_string())?;
        return Ok(Running {
            state: rig.state.clone(),
            _sim: Some(rig.stage_sim),
        });
    }
    if config.stage.port == "sim" {
        return Err("stage.port = \"sim\" goes with camera.backend = \"sim\"".into());
    }
    let mut serial = SerialOptions::new(&config.stage.port);
    serial.baud = config.stage.baud;
    let stage = SerialStage::open(serial, config.axes.clone());
    // The camera, and its scene's handle when it is simulated.
    type Pair = (
        Box<dyn crate::hardware::camera::Camera>,
        Option<crate::hardware::sim_camera::SceneHandle>,
    );
    let (camera, scene_handle): Pair = match config.camera.backend {
        CameraBackend::Sim => {
            // A real stage with the simulated camera: it renders at the measured positions.
            let rx = crate::hardware::stage::Stage::subscribe(&stage);
            let pose = Arc::new(move || {
                let s = rx.borrow().clone();
                crate::acquisition::measured_pose(&s).unwrap_or(Pose::fronto_parallel(160.0))
            });
            let camera = SimCamera::new(config.lens, sensor_spec(&config.sensor), sim_scene(), pose)
                .with_truth(config.sim_truth)
                .with_options(config.sim_camera);
            let handle = camera.scene_handle();
            (Box::new(camera), Some(handle))
        }
        #[cfg(feature = "aravis")]
        CameraBackend::Aravis => {
            let mut camera =
                crate::hardware::aravis_camera::AravisCamera::open(config.camera.device.as_deref())
                    .map_err(|e| format!("camera: {e}"))?;
            if let Some((line, input)) = config.camera.trigger_input() {
                camera
                    .wire_trigger(&line, input)
                    .map_err(|e| format!("camera.{e}"))?;
            }
            (Box::new(camera), None)
        }
        #[cfg(feature = "v4l2")]
        CameraBackend::V4l2 => (
            Box::new(
                crate::hardware::v4l2_camera::V4l2Camera::open(
                    config.camera.device.as_deref().unwrap_or("/dev/video0"),
                )
                .map_err(|e| format!("camera: {e}"))?,
            ),
            None,
        ),
        #[allow(unreachable_patterns)]
        other => return Err(format!("camera.backend {other:?}: this build lacks its feature (build with --features aravis or v4l2)")),
    };
    let mut camera = camera;
    let mut settings = camera.settings();
    settings.exposure_us = config.camera.exposure_us;
    settings.gain_db = config.camera.gain_db;
    settings.pixel_format = config.camera.pixel_format;
    camera
        .configure(&settings)
        .map_err(|e| format!("camera.{e}"))?;
    let store = SweepStore::open(storage).map_err(|e| format!("storage.dir: {e}"))?;
    let mut acq = Acquisition::new(Arc::new(stage), camera, config.lens, config.sensor, store)
        .map_err(|e| format!("storage.dir: {e}"))?;
    if let Some(c) = &config.calibration {
        acq = acq.with_calibration(c.clone());
    }
    let security = Security {
        token: token.as_deref().map(Arc::from),
        hosts: HostPolicy::new(config.bind, config.allowed_hosts.clone()),
    };
    let state = AppState::new(acq, security);
    Ok(Running {
        state: match scene_handle {
            Some(scene) => state.with_sim_scene(scene),
            None => state,
        },
        _sim: None,
    })
}
