//! `GET /v1/status`: one snapshot of the rig.

use super::state::AppState;
use crate::acquisition::measured_pose;
use crate::hardware::stage::StageStatus;
use axum::extract::State;
use axum::Json;
use serde::Serialize;

#[derive(Serialize, schemars::JsonSchema)]
pub struct StatusResponse {
    stage: StageStatus,
    /// The plane of sharp focus at the measured axis positions (when every axis is known),
    /// through the active calibration.
    plane_of_sharp_focus: Option<crate::optics::PlaneSpec>,
    /// The calibration profile the optics use (`calibration` in the config); null: the config's
    /// lens, sensor and axes as written.
    calibration: Option<crate::calibration::profile::CalibrationInfo>,
    camera: crate::hardware::camera::CameraInfo,
    camera_settings: crate::hardware::camera::CameraSettings,
    operations_running: usize,
    sweeps_running: Vec<String>,
    lease: Option<crate::acquisition::lease::LeaseInfo>,
    last_event_id: u64,
    access: Access,
}

/// How the daemon may be reached, for a client that has to say so (the operator's page).
#[derive(Serialize, schemars::JsonSchema)]
pub struct Access {
    /// Mutating calls need `Authorization: Bearer <http.token>`.
    token_required: bool,
    /// It listens on a loopback address only; false: other machines can reach it.
    loopback_only: bool,
}

pub async fn status(State(st): State<AppState>) -> Json<StatusResponse> {
    let stage = st.acq.stage().status();
    let rig = st.acq.rig();
    let plane = measured_pose(&stage)
        .and_then(|p| rig.optics.imaging_at(&p))
        .and_then(|im| im.plane_of_sharp_focus())
        .map(|p| p.api_spec());
    let (camera, camera_settings) = st.acq.camera_view();
    Json(StatusResponse {
        stage,
        plane_of_sharp_focus: plane,
        calibration: rig.calibration.map(|c| c.info()),
        camera,
        camera_settings,
        operations_running: st.acq.running_operations(),
        sweeps_running: st.acq.running_sweeps(),
        lease: st.acq.lease().current(),
        last_event_id: st.acq.events().last_id(),
        access: Access {
            token_required: st.security.token.is_some(),
            loopback_only: st.security.hosts.loopback_only(),
        },
    })
}
