//! The simulated rig's own routes: its scene, which a test, a calibration session or an
//! autofocus demo restages over the API (`PUT /v1/sim/scene`: targets at new poses, while the
//! camera runs). A rig whose camera is real has no scene: 404 there, saying so.

use super::error::ApiError;
use super::json::JsonBody;
use super::state::AppState;
use crate::hardware::sim_camera::SceneHandle;
use axum::extract::State;
use axum::Json;
use scheim_sim::camera::scene::Scene;

fn handle(st: &AppState) -> Result<&SceneHandle, ApiError> {
    st.sim_scene.as_ref().ok_or_else(|| {
        ApiError::problem(
            404,
            "not-simulated",
            "The camera is not simulated",
            "only a simulated camera has a scene to set (camera.backend = \"sim\")",
        )
    })
}

/// The scene the simulated camera renders now.
pub async fn get_scene(State(st): State<AppState>) -> Result<Json<Scene>, ApiError> {
    Ok(Json(handle(&st)?.get().as_ref().clone()))
}

/// Replaces the scene; frames exposed from now on see the new one. An invalid scene is refused
/// (naming the field) and the old one stays.
pub async fn put_scene(
    State(st): State<AppState>,
    body: JsonBody<Scene>,
) -> Result<Json<Scene>, ApiError> {
    let scene = handle(&st)?
        .set(body.value)
        .map_err(|(field, what)| ApiError::invalid_field(field, what))?;
    Ok(Json(scene.as_ref().clone()))
}
