//! The built-in simulated rig, in process: scheim-sim's stage firmware behind a real pty (the
//! daemon reaches it through the same serial driver as a real rig) and the simulated camera
//! rendering at the axes' true positions.

use crate::api::server::{router, AppState};
use crate::hardware::serial_stage::SerialOptions;
use crate::hardware::sim_camera::SimCamera;
use crate::hardware::sim_rig::sim_rig_axes;
use crate::hardware::SerialStage;
use crate::optics::{Lens, Pose};
use scheim_sim::camera::render::SensorSpec;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheim_sim::stage::firmware::default_axes;
use scheim_sim::stage::serve::{InProcessStage, SimOptions};
use std::net::SocketAddr;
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

/// A running simulated rig and the API state over it.
pub struct SimRig {
    pub stage_sim: InProcessStage,
    pub state: AppState,
}

impl SimRig {
    pub fn start() -> std::io::Result<SimRig> {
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
        let sensor = SensorSpec {
            pixel_pitch_um: 3.45,
            width_px: 640,
            height_px: 512,
        };
        let camera = SimCamera::new(sim_lens(), sensor, sim_scene(), pose);
        let state = AppState::new(stage, Box::new(camera), sim_lens());
        Ok(SimRig { stage_sim, state })
    }
}

/// Serves the API of `state` on `bind` until the listener fails; returns the bound address
/// through `on_bound` first.
pub async fn serve(
    state: AppState,
    bind: SocketAddr,
    on_bound: impl FnOnce(SocketAddr),
) -> std::io::Result<()> {
    let listener = tokio::net::TcpListener::bind(bind).await?;
    on_bound(listener.local_addr()?);
    axum::serve(listener, router(state))
        .with_graceful_shutdown(async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await
}
