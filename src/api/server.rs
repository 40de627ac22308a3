//! The REST API (first slice): status, the optics endpoints, stage operations, one camera
//! frame; errors as RFC 9457 problem documents. Conventions: SYSTEM.md "HTTP API conventions".

use super::error::{parse_json, ApiError};
use super::optics as optics_api;
use crate::hardware::camera::Camera;
use crate::hardware::stage::{Stage, StageError, StageStatus};
use crate::hardware::{FrameImage, SerialStage};
use crate::optics::{Axis, Imaging, Lens, Pose};
use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Largest request body accepted (bytes).
pub const MAX_BODY: usize = 1 << 20;

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::BAD_REQUEST);
        let body = serde_json::to_vec(&self).unwrap_or_default();
        (
            status,
            [(header::CONTENT_TYPE, "application/problem+json")],
            body,
        )
            .into_response()
    }
}

fn stage_problem(e: &StageError) -> ApiError {
    let (kind, status, field) = match e {
        StageError::SoftLimit { axis, .. } | StageError::NotFinite { axis } => {
            ("invalid-field", 422, Some(axis.to_string()))
        }
        StageError::UnknownAxis { axis } | StageError::DuplicateAxis { axis } => {
            ("invalid-field", 422, Some(axis.to_string()))
        }
        StageError::NeedsHome { .. } => ("needs-home", 409, None),
        StageError::Busy { .. } => ("busy", 409, None),
        StageError::ConfigMismatch { .. } => ("config-mismatch", 409, None),
        StageError::LinkDown | StageError::DeviceReset | StageError::Shutdown => {
            ("stage-unavailable", 503, None)
        }
        StageError::Rejected { .. } | StageError::Timeout { .. } | StageError::Faulted { .. } => {
            ("stage-fault", 500, None)
        }
    };
    ApiError {
        kind: format!("{}{kind}", super::error::PROBLEM_BASE),
        title: "The stage could not do that".into(),
        status,
        detail: e.to_string(),
        field,
    }
}

/// A long operation's state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Operation {
    pub id: u64,
    pub kind: String,
    /// "running", "succeeded" or "failed".
    pub state: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<ApiError>,
}

#[derive(Clone)]
pub struct AppState {
    pub stage: SerialStage,
    pub camera: Arc<Mutex<Box<dyn Camera>>>,
    pub lens: Lens,
    ops: Arc<Mutex<HashMap<u64, Operation>>>,
    next_op: Arc<AtomicU64>,
}

impl AppState {
    pub fn new(stage: SerialStage, camera: Box<dyn Camera>, lens: Lens) -> AppState {
        AppState {
            stage,
            camera: Arc::new(Mutex::new(camera)),
            lens,
            ops: Arc::new(Mutex::new(HashMap::new())),
            next_op: Arc::new(AtomicU64::new(1)),
        }
    }

    fn begin(&self, kind: &str) -> u64 {
        let id = self.next_op.fetch_add(1, Ordering::SeqCst);
        if let Ok(mut ops) = self.ops.lock() {
            ops.insert(
                id,
                Operation {
                    id,
                    kind: kind.into(),
                    state: "running".into(),
                    error: None,
                },
            );
        }
        id
    }

    fn finish(&self, id: u64, result: Result<(), ApiError>) {
        if let Ok(mut ops) = self.ops.lock() {
            if let Some(op) = ops.get_mut(&id) {
                match result {
                    Ok(()) => op.state = "succeeded".into(),
                    Err(e) => {
                        op.state = "failed".into();
                        op.error = Some(e);
                    }
                }
            }
        }
    }
}

pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/v1/status", get(status))
        .route("/v1/optics/project", post(optics_project))
        .route("/v1/optics/focus", post(optics_focus))
        .route("/v1/optics/volume", post(optics_volume))
        .route("/v1/stage/home", post(stage_home))
        .route("/v1/stage/move", post(stage_move))
        .route("/v1/stage/stop", post(stage_stop))
        .route("/v1/stage/emergency-stop", post(stage_estop))
        .route("/v1/operations/{id}", get(operation))
        .route("/v1/camera/frame", get(camera_frame))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY))
        .with_state(state)
}

#[derive(Serialize)]
struct StatusResponse {
    stage: StageStatus,
    /// The plane of sharp focus at the measured axis positions (when every axis is known).
    plane_of_sharp_focus: Option<crate::optics::PlaneSpec>,
    camera: crate::hardware::camera::CameraInfo,
    operations_running: usize,
}

/// The measured pose, when every configured axis has a position.
fn measured_pose(s: &StageStatus) -> Option<Pose> {
    let mut pose = Pose::fronto_parallel(f64::NAN);
    for a in &s.axes {
        if !a.measured.is_finite() {
            return None;
        }
        pose.set(a.axis, a.axis.to_internal(a.measured));
    }
    pose.sensor_distance_mm.is_finite().then_some(pose)
}

async fn status(State(st): State<AppState>) -> Json<StatusResponse> {
    let stage = st.stage.status();
    let plane = measured_pose(&stage)
        .and_then(|p| Imaging::new(&st.lens, &p).ok())
        .and_then(|im| im.plane_of_sharp_focus())
        .map(|p| optics_api::plane_spec(&p));
    let camera = st
        .camera
        .lock()
        .map(|c| c.info())
        .unwrap_or_else(|e| e.into_inner().info());
    let running = st
        .ops
        .lock()
        .map(|o| o.values().filter(|o| o.state == "running").count())
        .unwrap_or(0);
    Json(StatusResponse {
        stage,
        plane_of_sharp_focus: plane,
        camera,
        operations_running: running,
    })
}

fn body_str(body: &Bytes) -> Result<&str, ApiError> {
    std::str::from_utf8(body).map_err(|_| ApiError::malformed("the body is not UTF-8", None))
}

async fn optics_project(body: Bytes) -> Result<Json<optics_api::ProjectResponse>, ApiError> {
    let req = parse_json(body_str(&body)?)?;
    Ok(Json(optics_api::project(&req)?))
}

async fn optics_focus(body: Bytes) -> Result<Json<optics_api::FocusResponse>, ApiError> {
    let req = parse_json(body_str(&body)?)?;
    Ok(Json(optics_api::focus(&req)?))
}

async fn optics_volume(body: Bytes) -> Result<Json<optics_api::VolumeResponse>, ApiError> {
    let req = parse_json(body_str(&body)?)?;
    let resp = tokio::task::spawn_blocking(move || optics_api::volume(&req))
        .await
        .map_err(|e| ApiError::malformed(format!("planner failed: {e}"), None))??;
    Ok(Json(resp))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HomeRequest {
    #[serde(default)]
    axes: Option<Vec<Axis>>,
}

/// Targets in degrees and mm; absent axes stay where they are.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MoveRequest {
    lens_tilt_deg: Option<f64>,
    lens_swing_deg: Option<f64>,
    sensor_tilt_deg: Option<f64>,
    sensor_swing_deg: Option<f64>,
    sensor_distance_mm: Option<f64>,
}

#[derive(Serialize)]
struct Accepted {
    id: u64,
    url: String,
}

fn accepted(id: u64) -> (StatusCode, Json<Accepted>) {
    (
        StatusCode::ACCEPTED,
        Json(Accepted {
            id,
            url: format!("/v1/operations/{id}"),
        }),
    )
}

async fn stage_home(
    State(st): State<AppState>,
    body: Bytes,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let text = body_str(&body)?;
    let req: HomeRequest = if text.trim().is_empty() {
        HomeRequest { axes: None }
    } else {
        parse_json(text)?
    };
    let axes: Vec<Axis> = req
        .axes
        .unwrap_or_else(|| st.stage.status().axes.iter().map(|a| a.axis).collect());
    let id = st.begin("home");
    let s = st.clone();
    tokio::spawn(async move {
        let r = s
            .stage
            .home(&axes)
            .await
            .map(|_| ())
            .map_err(|e| stage_problem(&e));
        s.finish(id, r);
    });
    Ok(accepted(id))
}

async fn stage_move(
    State(st): State<AppState>,
    body: Bytes,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let req: MoveRequest = parse_json(body_str(&body)?)?;
    let targets: Vec<(Axis, f64)> = [
        (Axis::LensTilt, req.lens_tilt_deg),
        (Axis::LensSwing, req.lens_swing_deg),
        (Axis::SensorTilt, req.sensor_tilt_deg),
        (Axis::SensorSwing, req.sensor_swing_deg),
        (Axis::SensorDistance, req.sensor_distance_mm),
    ]
    .into_iter()
    .filter_map(|(a, v)| v.map(|v| (a, v)))
    .collect();
    if targets.is_empty() {
        return Err(ApiError::invalid_field("", "name at least one axis target"));
    }
    // Everything that can be refused is refused now, before an operation exists.
    let status = st.stage.status();
    for &(axis, value) in &targets {
        let Some(cfg) = status.axes.iter().position(|a| a.axis == axis) else {
            return Err(ApiError::invalid_field(
                format!("{}_{}", axis.name(), axis.external_unit()),
                format!("{axis} is not an axis of this rig"),
            ));
        };
        let _ = cfg;
        if let Some(limit) = st.stage.soft_limits(axis) {
            if !(value >= limit.0 && value <= limit.1) {
                return Err(ApiError::invalid_field(
                    format!("{}_{}", axis.name(), axis.external_unit()),
                    format!(
                        "{value} is outside the soft limits [{}, {}]",
                        limit.0, limit.1
                    ),
                ));
            }
        }
    }
    let id = st.begin("move");
    let s = st.clone();
    tokio::spawn(async move {
        let r = s
            .stage
            .move_to(&targets)
            .await
            .map(|_| ())
            .map_err(|e| stage_problem(&e));
        s.finish(id, r);
    });
    Ok(accepted(id))
}

async fn stage_stop(State(st): State<AppState>) -> Result<StatusCode, ApiError> {
    st.stage.stop().await.map_err(|e| stage_problem(&e))?;
    Ok(StatusCode::OK)
}

async fn stage_estop(State(st): State<AppState>) -> StatusCode {
    st.stage.emergency_stop();
    StatusCode::OK
}

async fn operation(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Operation>, ApiError> {
    let id: u64 = id
        .parse()
        .map_err(|_| ApiError::invalid_field("id", "operation ids are integers"))?;
    st.ops
        .lock()
        .ok()
        .and_then(|o| o.get(&id).cloned())
        .map(Json)
        .ok_or_else(|| ApiError {
            kind: format!("{}not-found", super::error::PROBLEM_BASE),
            title: "No such operation".into(),
            status: 404,
            detail: format!("operation {id} does not exist"),
            field: None,
        })
}

#[derive(Deserialize)]
struct FrameQuery {
    format: Option<String>,
}

async fn camera_frame(
    State(st): State<AppState>,
    Query(q): Query<FrameQuery>,
) -> Result<Response, ApiError> {
    let format = q.format.unwrap_or_else(|| "png".into());
    if format != "png" && format != "tiff" {
        return Err(ApiError::invalid_field(
            "format",
            format!("{format:?}: use png or tiff"),
        ));
    }
    let cam = st.camera.clone();
    let frame = tokio::task::spawn_blocking(move || {
        let mut c = cam
            .lock()
            .map_err(|_| ApiError::malformed("camera lock poisoned", None))?;
        c.snap(Duration::from_secs(2)).map_err(|e| ApiError {
            kind: format!("{}camera-error", super::error::PROBLEM_BASE),
            title: "The camera gave no frame".into(),
            status: 503,
            detail: e.to_string(),
            field: None,
        })
    })
    .await
    .map_err(|e| ApiError::malformed(format!("camera task failed: {e}"), None))??;
    let mut bytes = std::io::Cursor::new(Vec::new());
    let (fmt, mime) = if format == "tiff" {
        (image::ImageFormat::Tiff, "image/tiff")
    } else {
        (image::ImageFormat::Png, "image/png")
    };
    let written = match &frame.image {
        FrameImage::Mono8(i) => i.write_to(&mut bytes, fmt),
        FrameImage::Mono16(i) => i.write_to(&mut bytes, fmt),
    };
    written.map_err(|e| ApiError::malformed(format!("encoding failed: {e}"), None))?;
    Ok(([(header::CONTENT_TYPE, mime)], bytes.into_inner()).into_response())
}
