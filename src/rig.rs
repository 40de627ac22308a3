//! The built-in simulated rig, in process: scheim-sim's stage firmware behind a real pty (the
//! daemon reaches it through the same serial driver as a real rig) and the simulated camera
//! rendering at the axes' true positions.

use crate::acquisition::storage::SweepStore;
use crate::acquisition::Acquisition;
use crate::api::server::{router, AppState};
use crate::hardware::serial_stage::SerialOptions;
use crate::hardware::sim_camera::{CameraFaults, SimCamera};
use crate::hardware::sim_rig::sim_rig_axes;
use crate::hardware::SerialStage;
use crate::optics::{Lens, Pose, SensorGrid};
use crate::service;
use scheim_sim::camera::render::SensorSpec;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::stage::firmware::default_axes;
use scheim_sim::stage::serve::{InProcessStage, SimOptions};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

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
    pub scene: Scene,
    pub sensor: SensorSpec,
    /// Bearer token for mutating calls (required when bound off loopback).
    pub token: Option<String>,
}

impl SimRigOptions {
    /// The built-in rig: [`sim_scene`], a 640 x 512 sensor of 3.45 um pixels, storing sweeps in
    /// `storage`.
    pub fn new(storage: impl Into<PathBuf>) -> SimRigOptions {
        SimRigOptions {
            storage: storage.into(),
            scene: sim_scene(),
            sensor: SensorSpec {
                pixel_pitch_um: 3.45,
                width_px: 640,
                height_px: 512,
            },
            token: None,
        }
    }
}

/// A running simulated rig and the API state over it.
pub struct SimRig {
    pub stage_sim: InProcessStage,
    pub state: AppState,
    /// The simulated camera's fault injection (dropped frames, unplugging).
    pub camera_faults: Arc<CameraFaults>,
}

impl SimRig {
    /// Starts the stage firmware behind its pty, the serial driver on it, the simulated camera
    /// and the controller. Call inside a tokio runtime.
    pub fn start(options: SimRigOptions) -> std::io::Result<SimRig> {
        let axes = default_axes();
        let start_positions = axes
            .iter()
            .enumerate()
            .map(|(i, s)| {
                (s.min_steps as f64 + s.max_steps as f64) * 0.5 + 137.0 * (i as f64 + 1.0)
            })
            .collect();
        let stage_sim = InProcessStage::start(SimOptions {
            axes,
            start_positions,
            drop_rate: 0.0,
            corrupt_rate: 0.0,
            latency_ms: 0.0,
            seed: 1,
            time_scale: 1.0,
            link: None,
            control: None,
        })?;
        let config = sim_rig_axes();
        let stage = SerialStage::open(SerialOptions::new(stage_sim.path.clone()), config.clone());
        let truth = stage_sim.truth_handle();
        // The camera sees the axes' true positions: physical steps through the config's units.
        let pose = Arc::new(move || {
            let steps = truth.lock().map(|g| g.clone()).unwrap_or_default();
            let mut p = Pose::fronto_parallel(160.0);
            for c in &config {
                if let Some(s) = steps.get(c.firmware_axis as usize) {
                    p.set(
                        c.axis,
                        c.axis.to_internal(c.home_position + s / c.steps_per_unit),
                    );
                }
            }
            p
        });
        let sensor = options.sensor;
        let camera = SimCamera::new(sim_lens(), sensor, options.scene, pose);
        let camera_faults = camera.faults.clone();
        let grid = SensorGrid {
            pixel_pitch_um: sensor.pixel_pitch_um,
            width_px: sensor.width_px,
            height_px: sensor.height_px,
            pivot_px: None,
        };
        let store = SweepStore::open(&options.storage)?;
        let acq = Acquisition::new(stage, Box::new(camera), sim_lens(), grid, store)?;
        let state = AppState::new(acq, options.token);
        Ok(SimRig {
            stage_sim,
            state,
            camera_faults,
        })
    }
}

/// Resolves on SIGTERM or Ctrl-C.
async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term => {}
    }
}

/// How long open streams (events, live view) may hold the exit up after a shutdown signal.
const DRAIN: Duration = Duration::from_secs(2);

/// Serves the API of `state` on `bind` until SIGTERM or Ctrl-C, reporting the bound address
/// through `on_bound` and to systemd. On the signal: stop motion, mark the running sweep as
/// interrupted, let requests in flight finish (streams get [`DRAIN`]), return `Ok`.
pub async fn serve(
    state: AppState,
    bind: SocketAddr,
    on_bound: impl FnOnce(SocketAddr),
) -> std::io::Result<()> {
    let listener = tokio::net::TcpListener::bind(bind).await?;
    let addr = listener.local_addr()?;
    on_bound(addr);
    service::notify(&format!("READY=1\nSTATUS=serving on http://{addr}"));
    tracing::info!(%addr, "serving");
    if let Some(every) = service::watchdog_interval() {
        tokio::spawn(async move {
            loop {
                service::notify("WATCHDOG=1");
                tokio::time::sleep(every).await;
            }
        });
    }
    let acq = state.acq.clone();
    let stopping = Arc::new(tokio::sync::Notify::new());
    let told = stopping.clone();
    let server = axum::serve(listener, router(state)).with_graceful_shutdown(async move {
        shutdown_signal().await;
        tracing::info!("stopping: motion stops, a running sweep is marked interrupted");
        service::notify("STOPPING=1");
        acq.shutdown().await;
        told.notify_one();
    });
    tokio::select! {
        r = server => r,
        _ = async { stopping.notified().await; tokio::time::sleep(DRAIN).await } => Ok(()),
    }
}

/// The simulator's sensor for a config's sensor grid (the pivot is the optics' concern).
fn sensor_spec(g: &SensorGrid) -> SensorSpec {
    SensorSpec {
        pixel_pitch_um: g.pixel_pitch_um,
        width_px: g.width_px,
        height_px: g.height_px,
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
        options.sensor = sensor_spec(&config.sensor);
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
    let camera: Box<dyn crate::hardware::camera::Camera> = match config.camera.backend {
        CameraBackend::Sim => {
            // A real stage with the simulated camera: it renders at the measured positions.
            let rx = crate::hardware::stage::Stage::subscribe(&stage);
            let pose = Arc::new(move || {
                let s = rx.borrow().clone();
                crate::acquisition::measured_pose(&s).unwrap_or(Pose::fronto_parallel(160.0))
            });
            Box::new(SimCamera::new(config.lens, sensor_spec(&config.sensor), sim_scene(), pose))
        }
        #[cfg(feature = "aravis")]
        CameraBackend::Aravis => Box::new(
            crate::hardware::aravis_camera::AravisCamera::open(config.camera.device.as_deref())
                .map_err(|e| format!("camera: {e}"))?,
        ),
        #[cfg(feature = "v4l2")]
        CameraBackend::V4l2 => Box::new(
            crate::hardware::v4l2_camera::V4l2Camera::open(
                config.camera.device.as_deref().unwrap_or("/dev/video0"),
            )
            .map_err(|e| format!("camera: {e}"))?,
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
    let acq = Acquisition::new(stage, camera, config.lens, config.sensor, store)
        .map_err(|e| format!("storage.dir: {e}"))?;
    Ok(Running {
        state: AppState::new(acq, token),
        _sim: None,
    })
}
