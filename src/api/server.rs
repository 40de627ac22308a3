//! The REST API: routes, shared state, authentication, the motion lease, idempotent retries,
//! and errors as RFC 9457 problem documents. Conventions: SYSTEM.md "HTTP API conventions".
//! The handlers are thin: validation here, the work in `acquisition`.

use super::error::{parse_json, ApiError};
use super::optics as optics_api;
use super::{camera, events, sweeps};
use crate::acquisition::lease::MAX_TTL;
use crate::acquisition::metrics::Metrics;
use crate::acquisition::sweep::StartError;
use crate::acquisition::{measured_pose, stage_error_kind, Acquisition};
use crate::hardware::stage::{Stage, StageError, StageStatus};
use crate::optics::{Axis, Imaging};
use axum::body::{Body, Bytes};
use axum::extract::{Path, Request, State};
use axum::http::{header, HeaderMap, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Largest request body accepted (bytes).
pub const MAX_BODY: usize = 1 << 20;

/// The header that carries the motion lease's id.
pub const LEASE_HEADER: &str = "motion-lease";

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

/// The problem document for a stage error; the `type` names the error kind.
pub fn stage_problem(e: &StageError) -> ApiError {
    let status = match e {
        StageError::SoftLimit { .. }
        | StageError::NotFinite { .. }
        | StageError::UnknownAxis { .. }
        | StageError::DuplicateAxis { .. } => 422,
        StageError::NeedsHome { .. }
        | StageError::Busy { .. }
        | StageError::ConfigMismatch { .. } => 409,
        _ => 503,
    };
    let mut p = ApiError::problem(
        status,
        &stage_error_kind(e).replace('_', "-"),
        "The stage could not do that",
        e.to_string(),
    );
    if let StageError::SoftLimit { axis, .. }
    | StageError::NotFinite { axis }
    | StageError::UnknownAxis { axis }
    | StageError::DuplicateAxis { axis } = e
    {
        p.field = Some(format!("{}_{}", axis.name(), axis.external_unit()));
    }
    p
}

/// A response kept for an `Idempotency-Key`: `None` while the first request is in flight.
#[derive(Clone)]
struct Kept {
    fingerprint: u64,
    response: Option<(StatusCode, Vec<u8>)>,
}

/// Responses by key, and the keys oldest first.
type KeptResponses = (HashMap<String, Kept>, std::collections::VecDeque<String>);

/// Idempotency keys remembered (oldest forgotten first).
const KEYS_KEPT: usize = 10_000;

#[derive(Clone)]
pub struct AppState {
    pub acq: Acquisition,
    /// Bearer token that mutating calls must present; `None` = open (loopback only).
    pub token: Option<Arc<str>>,
    idempotency: Arc<Mutex<KeptResponses>>,
    pub live: camera::LiveView,
}

impl AppState {
    pub fn new(acq: Acquisition, token: Option<String>) -> AppState {
        AppState {
            live: camera::LiveView::new(acq.clone()),
            acq,
            token: token.map(Arc::from),
            idempotency: Arc::default(),
        }
    }
}

/// One operation of the API: the router is built from this table and the OpenAPI document
/// is generated from it, so the two cannot disagree.
pub struct Route {
    pub method: Method,
    pub path: &'static str,
    pub summary: &'static str,
    /// What the body is, in words (the CLI's examples in config/examples/ show them whole).
    pub body: Option<&'static str>,
    /// Success status and media type.
    pub ok: (u16, &'static str),
    /// Refused while another client holds the motion lease.
    pub needs_lease: bool,
    /// JSON Schemas of the request and success bodies, from the types the handler parses and
    /// returns.
    pub request: Option<SchemaFn>,
    pub response: Option<SchemaFn>,
    pub handler: fn() -> axum::routing::MethodRouter<AppState>,
}

/// Adds a type's schema to the generator and returns a reference to it.
pub type SchemaFn = fn(&mut schemars::SchemaGenerator) -> schemars::Schema;

macro_rules! schema {
    ($t:ty) => {
        Some(|g: &mut schemars::SchemaGenerator| g.subschema_for::<$t>())
    };
}

const JSON: &str = "application/json";

macro_rules! route {
    ($m:ident $path:literal $summary:literal, body: $body:expr, ok: $ok:expr, lease: $lease:expr, $h:expr) => {
        route!($m $path $summary, body: $body, ok: $ok, lease: $lease, req: None, resp: None, $h)
    };
    ($m:ident $path:literal $summary:literal, body: $body:expr, ok: $ok:expr, lease: $lease:expr, req: $req:expr, resp: $resp:expr, $h:expr) => {
        Route {
            method: Method::$m,
            path: $path,
            summary: $summary,
            body: $body,
            ok: $ok,
            needs_lease: $lease,
            request: $req,
            response: $resp,
            handler: || $h,
        }
    };
}

/// Every route of the API.
pub fn routes() -> Vec<Route> {
    vec![
        route!(GET "/v1/status" "One snapshot: axes, camera, plane of sharp focus, operations, lease", body: None, ok: (200, JSON), lease: false, req: None, resp: schema!(StatusResponse), get(status)),
        route!(POST "/v1/optics/project" "Image points, conjugates, magnification, blur of world points", body: Some("ProjectRequest (as `scheimd optics project`)"), ok: (200, JSON), lease: false, req: schema!(optics_api::ProjectRequest), resp: schema!(optics_api::ProjectResponse), post(optics_project)),
        route!(POST "/v1/optics/focus" "The pose that puts the plane of sharp focus on a plane; with \"apply\": true the rig moves there (202)", body: Some("FocusRequest (as `scheimd optics focus`) + apply"), ok: (200, JSON), lease: true, req: schema!(optics_api::FocusRequest), resp: schema!(optics_api::FocusResponse), post(optics_focus)),
        route!(POST "/v1/optics/volume" "Best pose, coverage, iris resolution and sweeps for an iris volume; with \"apply\": true the rig moves to the pose (202)", body: Some("VolumeRequest (as `scheimd optics volume`) + apply"), ok: (200, JSON), lease: true, req: schema!(optics_api::VolumeRequest), resp: schema!(optics_api::VolumeResponse), post(optics_volume)),
        route!(POST "/v1/stage/home" "Home the given axes (all when the body is empty): an operation", body: Some("{\"axes\": [axis, ...]} or empty"), ok: (202, JSON), lease: true, req: schema!(HomeRequest), resp: schema!(Accepted), post(stage_home)),
        route!(POST "/v1/stage/move" "Move any subset of axes (degrees, mm): an operation", body: Some("AxisTargets: lens_tilt_deg, lens_swing_deg, sensor_tilt_deg, sensor_swing_deg, sensor_distance_mm"), ok: (202, JSON), lease: true, req: schema!(AxisTargets), resp: schema!(Accepted), post(stage_move)),
        route!(POST "/v1/stage/stop" "Decelerated stop of every axis (anyone may stop)", body: None, ok: (200, JSON), lease: false, post(stage_stop)),
        route!(POST "/v1/stage/emergency-stop" "Immediate stop; the axes need homing afterwards", body: None, ok: (200, JSON), lease: false, post(stage_estop)),
        route!(GET "/v1/operations/{id}" "A move's or homing's progress and outcome", body: None, ok: (200, JSON), lease: false, req: None, resp: schema!(crate::acquisition::Operation), get(operation)),
        route!(GET "/v1/lease" "The current motion lease, or null", body: None, ok: (200, JSON), lease: false, req: None, resp: schema!(Option<crate::acquisition::lease::LeaseInfo>), get(lease_get)),
        route!(POST "/v1/lease" "Take the motion lease (409 while another holder has it)", body: Some("{\"holder\": name, \"ttl_s\": seconds}"), ok: (201, JSON), lease: false, req: schema!(LeaseRequest), resp: schema!(crate::acquisition::lease::LeaseInfo), post(lease_acquire)),
        route!(PUT "/v1/lease/{id}" "Renew the lease", body: Some("{\"ttl_s\": seconds} or empty"), ok: (200, JSON), lease: false, req: schema!(Renew), resp: schema!(crate::acquisition::lease::LeaseInfo), put(lease_renew)),
        route!(DELETE "/v1/lease/{id}" "Give the lease back", body: None, ok: (204, JSON), lease: false, axum::routing::delete(lease_release)),
        route!(GET "/v1/camera/settings" "Exposure, gain, ROI, pixel format, trigger", body: None, ok: (200, JSON), lease: false, req: None, resp: schema!(crate::hardware::camera::CameraSettings), get(camera::get_settings)),
        route!(PUT "/v1/camera/settings" "Change the camera settings (409 during a sweep)", body: Some("CameraSettings, every field"), ok: (200, JSON), lease: false, req: schema!(crate::hardware::camera::CameraSettings), resp: schema!(crate::hardware::camera::CameraSettings), put(camera::put_settings)),
        route!(GET "/v1/camera/frame" "One frame: image/png, or image/tiff (16-bit) by ?format=tiff or Accept", body: None, ok: (200, "image/png"), lease: false, get(camera::frame)),
        route!(GET "/v1/camera/live" "The live view, multipart/x-mixed-replace MJPEG shared by every viewer", body: None, ok: (200, "multipart/x-mixed-replace"), lease: false, get(camera::live)),
        route!(GET "/v1/sweeps" "Every stored sweep, oldest first", body: None, ok: (200, JSON), lease: false, req: None, resp: schema!(Vec<sweeps::SweepSummary>), get(sweeps_list)),
        route!(POST "/v1/sweeps" "Start a sweep: explicit poses, a scan on one axis, or planned from a volume", body: Some("SweepRequest: one of poses | scan | volume; format, targets_mm, coc_um"), ok: (202, JSON), lease: true, req: schema!(sweeps::SweepRequest), resp: schema!(sweeps::SweepAccepted), post(sweeps_create)),
        route!(GET "/v1/sweeps/{id}" "A sweep's manifest: state, plan, and every stored frame's metadata", body: None, ok: (200, JSON), lease: false, req: None, resp: schema!(crate::acquisition::storage::Manifest), get(sweep_get)),
        route!(DELETE "/v1/sweeps/{id}" "Cancel a running sweep: the rig stops, the frames so far are kept", body: None, ok: (202, JSON), lease: false, axum::routing::delete(sweep_cancel)),
        route!(GET "/v1/sweeps/{id}/frames/{index}" "One stored frame (image/tiff or image/png as stored)", body: None, ok: (200, "image/tiff"), lease: false, get(sweep_frame)),
        route!(GET "/v1/events" "Server-sent events (state changes, progress, faults), resumable with Last-Event-ID", body: None, ok: (200, "text/event-stream"), lease: false, get(events::events)),
        route!(GET "/v1/openapi.json" "This document", body: None, ok: (200, JSON), lease: false, get(super::openapi::document)),
        route!(GET "/metrics" "Prometheus text format", body: None, ok: (200, "text/plain"), lease: false, get(metrics)),
    ]
}

pub fn router(state: AppState) -> Router {
    // Routes sharing a path are merged into one method router.
    let mut by_path: Vec<(&'static str, axum::routing::MethodRouter<AppState>)> = Vec::new();
    for r in routes() {
        match by_path.iter_mut().find(|(p, _)| *p == r.path) {
            Some((_, mr)) => *mr = std::mem::take(mr).merge((r.handler)()),
            None => by_path.push((r.path, (r.handler)())),
        }
    }
    by_path
        .into_iter()
        .fold(Router::new(), |router, (path, mr)| router.route(path, mr))
        .layer(axum::middleware::from_fn_with_state(state.clone(), guard))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY))
        .with_state(state)
}

/// Counts requests, and asks mutating ones for the bearer token when one is configured.
async fn guard(State(st): State<AppState>, req: Request, next: Next) -> Response {
    Metrics::inc(&st.acq.metrics.http_requests);
    let reads = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if let (Some(token), false) = (&st.token, reads) {
        let presented = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if presented != Some(token) {
            let mut r = ApiError::problem(
                401,
                "unauthorized",
                "A bearer token is needed",
                "mutating calls need `Authorization: Bearer <http.token>`",
            )
            .into_response();
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
            return r;
        }
    }
    next.run(req).await
}

/// Refuses motion while another client holds the lease (anyone may stop).
fn check_lease(st: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let presented = headers.get(LEASE_HEADER).and_then(|v| v.to_str().ok());
    st.acq.lease.check(presented).map_err(|c| {
        ApiError::problem(
            409,
            "lease-held",
            "Another client holds the motion lease",
            format!(
                "{:?} holds the motion lease for {:.0} s more; present its id in the Motion-Lease header, or wait",
                c.holder, c.expires_in_s
            ),
        )
    })
}

/// Runs `f` once per `Idempotency-Key`: a retry with the same key and body gets the first
/// answer again; the same key with another body is refused.
async fn idempotent<F, Fut>(
    st: &AppState,
    headers: &HeaderMap,
    route: &str,
    body: &[u8],
    f: F,
) -> Response
where
    F: FnOnce() -> Fut,
    Fut: std::future::Future<Output = Result<Response, ApiError>>,
{
    let f = || async { f().await.unwrap_or_else(|e| e.into_response()) };
    let Some(key) = headers.get("idempotency-key").and_then(|v| v.to_str().ok()) else {
        return f().await;
    };
    if key.is_empty() || key.len() > 200 {
        return ApiError::invalid_field("Idempotency-Key", "1 to 200 characters").into_response();
    }
    let fingerprint = {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        (route, body).hash(&mut h);
        h.finish()
    };
    {
        let mut g = st.idempotency.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(kept) = g.0.get(key) {
            if kept.fingerprint != fingerprint {
                return ApiError::invalid_field(
                    "Idempotency-Key",
                    "this key was used for a different request",
                )
                .into_response();
            }
            return match &kept.response {
                Some((code, bytes)) => (
                    *code,
                    [(header::CONTENT_TYPE, "application/json")],
                    bytes.clone(),
                )
                    .into_response(),
                None => ApiError::problem(
                    409,
                    "in-progress",
                    "The first request with this key is still running",
                    "retry shortly",
                )
                .into_response(),
            };
        }
        if g.1.len() >= KEYS_KEPT {
            if let Some(old) = g.1.pop_front() {
                g.0.remove(&old);
            }
        }
        g.0.insert(
            key.to_string(),
            Kept {
                fingerprint,
                response: None,
            },
        );
        g.1.push_back(key.to_string());
    }
    let resp = f().await;
    let (parts, body) = resp.into_parts();
    let bytes = axum::body::to_bytes(body, MAX_BODY)
        .await
        .unwrap_or_default();
    let mut g = st.idempotency.lock().unwrap_or_else(|e| e.into_inner());
    if parts.status.is_success() {
        if let Some(k) = g.0.get_mut(key) {
            k.response = Some((parts.status, bytes.to_vec()));
        }
    } else {
        // Refusals are not remembered: the client may fix the cause and retry with the key.
        g.0.remove(key);
    }
    Response::from_parts(parts, Body::from(bytes))
}

#[derive(Serialize, schemars::JsonSchema)]
struct StatusResponse {
    stage: StageStatus,
    /// The plane of sharp focus at the measured axis positions (when every axis is known).
    plane_of_sharp_focus: Option<crate::optics::PlaneSpec>,
    camera: crate::hardware::camera::CameraInfo,
    camera_settings: crate::hardware::camera::CameraSettings,
    operations_running: usize,
    sweeps_running: Vec<String>,
    lease: Option<crate::acquisition::lease::LeaseInfo>,
    last_event_id: u64,
}

async fn status(State(st): State<AppState>) -> Json<StatusResponse> {
    let stage = st.acq.stage.status();
    let plane = measured_pose(&stage)
        .and_then(|p| Imaging::new(&st.acq.lens, &p).ok())
        .and_then(|im| im.plane_of_sharp_focus())
        .map(|p| p.api_spec());
    let (camera, camera_settings) = {
        let c = st.acq.camera.lock().unwrap_or_else(|e| e.into_inner());
        (c.info(), c.settings())
    };
    Json(StatusResponse {
        stage,
        plane_of_sharp_focus: plane,
        camera,
        camera_settings,
        operations_running: st.acq.running_operations(),
        sweeps_running: st.acq.running_sweeps(),
        lease: st.acq.lease.current(),
        last_event_id: st.acq.events.last_id(),
    })
}

/// Runs blocking work (planning, file IO, a camera call) off the async workers; a panic in it
/// is a 500 that says what failed.
pub async fn blocking<T: Send + 'static>(
    what: &str,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::problem(500, "internal", &format!("{what} failed"), e.to_string()))
}

pub fn body_str(body: &Bytes) -> Result<&str, ApiError> {
    std::str::from_utf8(body).map_err(|_| ApiError::malformed("the body is not UTF-8", None))
}

async fn optics_project(body: Bytes) -> Result<Json<optics_api::ProjectResponse>, ApiError> {
    let req = parse_json(body_str(&body)?)?;
    Ok(Json(optics_api::project(&req)?))
}

/// Splits `"apply": true` off an optics body (the rest is the CLI's body, unchanged).
fn take_apply(text: &str) -> Result<(String, bool), ApiError> {
    let mut v: serde_json::Value = parse_json(text)?;
    let apply = match v.as_object_mut().and_then(|o| o.remove("apply")) {
        None => false,
        Some(serde_json::Value::Bool(b)) => b,
        Some(_) => return Err(ApiError::invalid_field("apply", "must be true or false")),
    };
    Ok((v.to_string(), apply))
}

/// Moves the rig to `pose` on this rig's axes (an operation), after the lease and the soft
/// limits allow it.
fn apply_pose(
    st: &AppState,
    headers: &HeaderMap,
    pose: &crate::optics::Pose,
) -> Result<serde_json::Value, ApiError> {
    check_lease(st, headers)?;
    let pairs: Vec<(Axis, f64)> = st
        .acq
        .axes()
        .into_iter()
        .map(|a| (a, a.to_external(pose.get(a))))
        .collect();
    let targets = AxisTargets::from_pairs(&pairs).validate(&RigAxes::of(&st.acq), "pose")?;
    let id = st.acq.start_move(targets.into_inner());
    Ok(serde_json::json!({ "id": id, "url": format!("/v1/operations/{id}") }))
}

/// The optics answer; with `apply`, also the move to `pose` (202, under the lease).
fn answer_or_apply(
    st: &AppState,
    headers: &HeaderMap,
    resp: &impl Serialize,
    pose: &crate::optics::Pose,
    apply: bool,
) -> Result<Response, ApiError> {
    let mut v = serde_json::to_value(resp).map_err(|e| ApiError::malformed(e.to_string(), None))?;
    if !apply {
        return Ok(Json(v).into_response());
    }
    v["applied"] = apply_pose(st, headers, pose)?;
    Ok((StatusCode::ACCEPTED, Json(v)).into_response())
}

async fn optics_focus(State(st): State<AppState>, headers: HeaderMap, body: Bytes) -> Response {
    let run = || async {
        let (text, apply) = take_apply(body_str(&body)?)?;
        let req = parse_json(&text)?;
        let resp = optics_api::focus(&req)?;
        answer_or_apply(&st, &headers, &resp, &resp.pose, apply)
    };
    idempotent(&st, &headers, "focus", &body, run).await
}

async fn optics_volume(State(st): State<AppState>, headers: HeaderMap, body: Bytes) -> Response {
    let run = || async {
        let (text, apply) = take_apply(body_str(&body)?)?;
        let req: optics_api::VolumeRequest = parse_json(&text)?;
        let resp = blocking("The planner", move || optics_api::volume(&req)).await??;
        answer_or_apply(&st, &headers, &resp, &resp.pose, apply)
    };
    idempotent(&st, &headers, "volume", &body, run).await
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct HomeRequest {
    #[serde(default)]
    axes: Option<Vec<Axis>>,
}

/// Axis targets in degrees and mm, as moves and sweep frames give them; absent axes stay where
/// they are.
#[derive(Debug, Clone, Default, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AxisTargets {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lens_tilt_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lens_swing_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_tilt_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_swing_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor_distance_mm: Option<f64>,
}

/// The rig's axes and their soft limits (degrees or mm), read once for a whole request.
#[derive(Debug, Clone)]
pub struct RigAxes(Vec<(Axis, Option<(f64, f64)>)>);

impl RigAxes {
    pub fn of(acq: &Acquisition) -> RigAxes {
        RigAxes(
            acq.axes()
                .into_iter()
                .map(|a| (a, acq.stage.soft_limits(a)))
                .collect(),
        )
    }
}

/// Targets that passed [`AxisTargets::validate`]: finite, axes of this rig, inside the soft
/// limits.
#[derive(Debug, Clone)]
pub struct Validated(pub Vec<(Axis, f64)>);

impl Validated {
    pub fn into_inner(self) -> Vec<(Axis, f64)> {
        self.0
    }
}

impl AxisTargets {
    pub fn from_pairs(pairs: &[(Axis, f64)]) -> AxisTargets {
        let mut t = AxisTargets::default();
        for &(a, v) in pairs {
            *t.slot(a) = Some(v);
        }
        t
    }

    fn slot(&mut self, a: Axis) -> &mut Option<f64> {
        match a {
            Axis::LensTilt => &mut self.lens_tilt_deg,
            Axis::LensSwing => &mut self.lens_swing_deg,
            Axis::SensorTilt => &mut self.sensor_tilt_deg,
            Axis::SensorSwing => &mut self.sensor_swing_deg,
            Axis::SensorDistance => &mut self.sensor_distance_mm,
        }
    }

    fn get(&self, a: Axis) -> Option<f64> {
        match a {
            Axis::LensTilt => self.lens_tilt_deg,
            Axis::LensSwing => self.lens_swing_deg,
            Axis::SensorTilt => self.sensor_tilt_deg,
            Axis::SensorSwing => self.sensor_swing_deg,
            Axis::SensorDistance => self.sensor_distance_mm,
        }
    }

    fn pairs(&self) -> Vec<(Axis, f64)> {
        Axis::ALL
            .into_iter()
            .filter_map(|a| self.get(a).map(|v| (a, v)))
            .collect()
    }

    /// At least one target, each valid for the rig; `prefix` leads the field names.
    pub fn validate(&self, rig: &RigAxes, prefix: &str) -> Result<Validated, ApiError> {
        let v = self.validate_partial(rig, prefix)?;
        if v.0.is_empty() {
            return Err(ApiError::invalid_field(
                prefix,
                "name at least one axis target",
            ));
        }
        Ok(v)
    }

    /// As [`AxisTargets::validate`], none allowed.
    pub fn validate_partial(&self, rig: &RigAxes, prefix: &str) -> Result<Validated, ApiError> {
        let field = |a: Axis| {
            let name = format!("{}_{}", a.name(), a.external_unit());
            if prefix.is_empty() {
                name
            } else {
                format!("{prefix}.{name}")
            }
        };
        let pairs = self.pairs();
        for &(axis, value) in &pairs {
            if !value.is_finite() {
                return Err(ApiError::invalid_field(
                    field(axis),
                    "must be a finite number",
                ));
            }
            let Some(&(_, limits)) = rig.0.iter().find(|(a, _)| *a == axis) else {
                return Err(ApiError::invalid_field(
                    field(axis),
                    format!("{axis} is not an axis of this rig"),
                ));
            };
            if let Some((min, max)) = limits {
                if !(value >= min && value <= max) {
                    return Err(ApiError::invalid_field(
                        field(axis),
                        format!("{value} is outside the soft limits [{min}, {max}]"),
                    ));
                }
            }
        }
        Ok(Validated(pairs))
    }
}

#[derive(Serialize, schemars::JsonSchema)]
struct Accepted {
    id: u64,
    url: String,
}

fn accepted(id: u64) -> Response {
    (
        StatusCode::ACCEPTED,
        [(header::LOCATION, format!("/v1/operations/{id}"))],
        Json(Accepted {
            id,
            url: format!("/v1/operations/{id}"),
        }),
    )
        .into_response()
}

async fn stage_home(State(st): State<AppState>, headers: HeaderMap, body: Bytes) -> Response {
    let run = || async {
        check_lease(&st, &headers)?;
        let text = body_str(&body)?;
        let req: HomeRequest = if text.trim().is_empty() {
            HomeRequest { axes: None }
        } else {
            parse_json(text)?
        };
        let rig = st.acq.axes();
        let axes = req.axes.unwrap_or_else(|| rig.clone());
        for (i, a) in axes.iter().enumerate() {
            if !rig.contains(a) {
                return Err(ApiError::invalid_field(
                    format!("axes[{i}]"),
                    format!("{a} is not an axis of this rig"),
                ));
            }
        }
        Ok::<_, ApiError>(accepted(st.acq.start_home(axes)))
    };
    idempotent(&st, &headers, "home", &body, run).await
}

async fn stage_move(State(st): State<AppState>, headers: HeaderMap, body: Bytes) -> Response {
    let run = || async {
        check_lease(&st, &headers)?;
        let req: AxisTargets = parse_json(body_str(&body)?)?;
        // Everything that can be refused is refused now, before an operation exists.
        let targets = req.validate(&RigAxes::of(&st.acq), "")?;
        Ok::<_, ApiError>(accepted(st.acq.start_move(targets.into_inner())))
    };
    idempotent(&st, &headers, "move", &body, run).await
}

async fn stage_stop(State(st): State<AppState>) -> Result<StatusCode, ApiError> {
    st.acq.stage.stop().await.map_err(|e| stage_problem(&e))?;
    Ok(StatusCode::OK)
}

async fn stage_estop(State(st): State<AppState>) -> StatusCode {
    st.acq.stage.emergency_stop();
    st.acq
        .events
        .publish("fault", serde_json::json!({ "emergency_stop": true }));
    StatusCode::OK
}

async fn operation(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<crate::acquisition::Operation>, ApiError> {
    let id: u64 = id
        .parse()
        .map_err(|_| ApiError::invalid_field("id", "operation ids are integers"))?;
    st.acq
        .operation(id)
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("operation {id} does not exist")))
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct LeaseRequest {
    /// Who the lease is for, as people read it ("acquisition-station-2").
    holder: String,
    /// Seconds until it lapses unless renewed; default 60.
    #[serde(default)]
    ttl_s: Option<f64>,
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Renew {
    /// Seconds until it lapses unless renewed again; default 60.
    #[serde(default)]
    ttl_s: Option<f64>,
}

fn ttl(ttl_s: Option<f64>) -> Result<Duration, ApiError> {
    let s = ttl_s.unwrap_or(60.0);
    if !(s > 0.0 && s <= MAX_TTL.as_secs_f64()) {
        return Err(ApiError::invalid_field(
            "ttl_s",
            format!("must be in (0, {}] seconds", MAX_TTL.as_secs()),
        ));
    }
    Ok(Duration::from_secs_f64(s))
}

async fn lease_get(
    State(st): State<AppState>,
) -> Json<Option<crate::acquisition::lease::LeaseInfo>> {
    Json(st.acq.lease.current())
}

async fn lease_acquire(State(st): State<AppState>, body: Bytes) -> Result<Response, ApiError> {
    let req: LeaseRequest = parse_json(body_str(&body)?)?;
    if req.holder.trim().is_empty() || req.holder.len() > 200 {
        return Err(ApiError::invalid_field("holder", "1 to 200 characters"));
    }
    let ttl = ttl(req.ttl_s)?;
    match st.acq.lease.acquire(&req.holder, ttl) {
        Ok(info) => {
            st.acq.events.publish(
                "lease",
                serde_json::json!({ "holder": info.holder, "state": "held" }),
            );
            Ok((StatusCode::CREATED, Json(info)).into_response())
        }
        Err(c) => Err(ApiError::problem(
            409,
            "lease-held",
            "Another client holds the motion lease",
            format!("{:?} holds it for {:.0} s more", c.holder, c.expires_in_s),
        )),
    }
}

async fn lease_renew(
    State(st): State<AppState>,
    Path(id): Path<String>,
    body: Bytes,
) -> Result<Response, ApiError> {
    let text = body_str(&body)?;
    let req: Renew = if text.trim().is_empty() {
        Renew { ttl_s: None }
    } else {
        parse_json(text)?
    };
    let ttl = ttl(req.ttl_s)?;
    st.acq
        .lease
        .renew(&id, ttl)
        .map(|i| Json(i).into_response())
        .ok_or_else(|| {
            ApiError::problem(
                409,
                "lease-lapsed",
                "That lease is not held",
                format!("{id} is not the current lease"),
            )
        })
}

async fn lease_release(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if st.acq.lease.release(&id) {
        st.acq
            .events
            .publish("lease", serde_json::json!({ "state": "free" }));
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!(
            "{id} is not the current lease"
        )))
    }
}

async fn sweeps_list(State(st): State<AppState>) -> Json<Vec<sweeps::SweepSummary>> {
    let store = st.acq.store.clone();
    let list = tokio::task::spawn_blocking(move || store.list())
        .await
        .unwrap_or_default();
    Json(list.iter().map(sweeps::summary).collect())
}

async fn sweeps_create(State(st): State<AppState>, headers: HeaderMap, body: Bytes) -> Response {
    let run = || async {
        check_lease(&st, &headers)?;
        let req: sweeps::SweepRequest = parse_json(body_str(&body)?)?;
        if let Some(other) = st.acq.running_sweeps().first() {
            return Err(ApiError::sweep_running(other));
        }
        let acq = st.acq.clone();
        let plan = blocking("The planner", move || sweeps::plan(&acq, req)).await??;
        // A sweep whose axes must be homed first would fail at its first move: refuse it now.
        let status = st.acq.stage.status();
        let moving: std::collections::BTreeSet<Axis> =
            plan.frames.iter().flatten().map(|(a, _)| *a).collect();
        if let Some(a) = status
            .axes
            .iter()
            .find(|a| moving.contains(&a.axis) && a.needs_home)
        {
            return Err(stage_problem(&StageError::NeedsHome { axis: a.axis }));
        }
        let frames = plan.frames.len();
        let id = st.acq.start_sweep(plan).map_err(|e| match e {
            StartError::Busy(other) => ApiError::sweep_running(&other),
            StartError::Storage(e) => {
                ApiError::problem(507, "storage", "The sweep cannot be stored", e.to_string())
            }
        })?;
        let url = format!("/v1/sweeps/{id}");
        Ok::<_, ApiError>(
            (
                StatusCode::ACCEPTED,
                [(header::LOCATION, url.clone())],
                Json(sweeps::SweepAccepted {
                    id,
                    url: url.clone(),
                    planned_frames: frames,
                }),
            )
                .into_response(),
        )
    };
    idempotent(&st, &headers, "sweeps", &body, run).await
}

fn sweep_manifest(
    st: &AppState,
    id: &str,
) -> Result<crate::acquisition::storage::Manifest, ApiError> {
    st.acq
        .store
        .load(id)
        .ok_or_else(|| ApiError::not_found(format!("sweep {id:?} does not exist")))
}

async fn sweep_get(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let m = sweep_manifest(&st, &id)?;
    Ok(Json(m).into_response())
}

async fn sweep_cancel(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let m = sweep_manifest(&st, &id)?;
    if st.acq.cancel_sweep(&id) {
        Ok((
            StatusCode::ACCEPTED,
            Json(serde_json::json!({ "id": id, "state": "cancelling" })),
        )
            .into_response())
    } else {
        Ok(Json(sweeps::summary(&m)).into_response())
    }
}

async fn sweep_frame(
    State(st): State<AppState>,
    Path((id, index)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let index: usize = index
        .parse()
        .map_err(|_| ApiError::invalid_field("index", "frame indices are integers"))?;
    let store = st.acq.store.clone();
    let found = tokio::task::spawn_blocking(move || {
        let (path, rec) = store.frame_path(&id, index)?;
        std::fs::read(path).ok().map(|b| (b, rec))
    })
    .await
    .ok()
    .flatten();
    let (bytes, rec) =
        found.ok_or_else(|| ApiError::not_found(format!("no stored frame {index}")))?;
    let mime = if rec.file.ends_with(".png") {
        "image/png"
    } else {
        "image/tiff"
    };
    Ok(([(header::CONTENT_TYPE, mime)], bytes).into_response())
}

async fn metrics(State(st): State<AppState>) -> Response {
    let m = &st.acq.metrics;
    let s = st.acq.stage.status();
    let c = |counter: &std::sync::atomic::AtomicU64| Metrics::get(counter) as f64;
    let rows: [(&str, &str, &str, f64); 20] = [
        (
            "scheimd_http_requests_total",
            "counter",
            "HTTP requests received.",
            c(&m.http_requests),
        ),
        (
            "scheimd_frames_stored_total",
            "counter",
            "Sweep frames written to storage.",
            c(&m.frames_stored),
        ),
        (
            "scheimd_frames_retried_total",
            "counter",
            "Captures retried after a dropped or incomplete frame.",
            c(&m.frames_retried),
        ),
        (
            "scheimd_sweeps_started_total",
            "counter",
            "Sweeps started.",
            c(&m.sweeps_started),
        ),
        (
            "scheimd_sweeps_completed_total",
            "counter",
            "Sweeps completed.",
            c(&m.sweeps_completed),
        ),
        (
            "scheimd_sweeps_cancelled_total",
            "counter",
            "Sweeps cancelled.",
            c(&m.sweeps_cancelled),
        ),
        (
            "scheimd_sweeps_failed_total",
            "counter",
            "Sweeps failed.",
            c(&m.sweeps_failed),
        ),
        (
            "scheimd_sweeps_interrupted_total",
            "counter",
            "Sweeps interrupted by a shutdown.",
            c(&m.sweeps_interrupted),
        ),
        (
            "scheimd_live_frames_total",
            "counter",
            "Frames encoded for the live view.",
            c(&m.live_frames),
        ),
        (
            "scheimd_live_viewers",
            "gauge",
            "Clients watching the live view.",
            c(&m.live_viewers),
        ),
        (
            "scheimd_stage_link_up",
            "gauge",
            "1 when the stage link is up.",
            if s.link_up { 1.0 } else { 0.0 },
        ),
        (
            "scheimd_stage_resets_total",
            "counter",
            "Stage device resets seen.",
            s.resets as f64,
        ),
        (
            "scheimd_stage_connections_total",
            "counter",
            "Times the serial port was opened.",
            s.connections as f64,
        ),
        (
            "scheimd_stage_retransmits_total",
            "counter",
            "Protocol frames sent again.",
            s.link.retransmits as f64,
        ),
        (
            "scheimd_stage_bad_frames_total",
            "counter",
            "Protocol frames received damaged.",
            s.link.bad_frames as f64,
        ),
        (
            "scheimd_stage_bytes_sent_total",
            "counter",
            "Bytes sent on the serial link.",
            s.link.bytes_sent as f64,
        ),
        (
            "scheimd_stage_bytes_received_total",
            "counter",
            "Bytes received on the serial link.",
            s.link.bytes_received as f64,
        ),
        (
            "scheimd_stage_faults",
            "gauge",
            "Latched device fault bits.",
            s.faults as f64,
        ),
        (
            "scheimd_axes_needing_home",
            "gauge",
            "Axes that must be homed before they move.",
            s.axes.iter().filter(|a| a.needs_home).count() as f64,
        ),
        (
            "scheimd_events_last_id",
            "counter",
            "Id of the newest event.",
            st.acq.events.last_id() as f64,
        ),
    ];
    let out: String = rows
        .iter()
        .map(|(name, kind, help, value)| {
            format!("# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}\n")
        })
        .collect();
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}
