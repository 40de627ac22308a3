//! Every route of the API, in one table: the router is built from it and the OpenAPI document is
//! generated from it ([`super::openapi`]), and each route's flags choose the layers it passes
//! ([`super::guard`], [`super::idempotency`]), so behaviour, table and document cannot disagree.
//! This is the only module that names the handlers.

use super::error::ApiError;
use super::json::MAX_BODY;
use super::state::AppState;
use super::{
    calibration_session as calib, camera, events, guard, idempotency, lease, metrics, openapi,
    optics, sim, stage, status, sweeps,
};
use axum::http::Method;
use axum::middleware::{from_fn, from_fn_with_state};
use axum::routing::{delete, get, post, put, MethodRouter};
use axum::Router;

/// Who may call a route.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Reads: anyone who may reach the daemon.
    Read,
    /// Changes state: the bearer token when one is configured.
    Mutate,
    /// Changes state, yet anyone may: the stops (SYSTEM.md "Anyone may stop"). They never move a
    /// motor, and a person at the rig must always be able to stop it.
    Anyone,
}

/// When the motion lease is checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeaseRule {
    None,
    /// The route always moves the rig: checked before the handler.
    Always,
    /// The route moves the rig when its body says `"apply": true`: the handler checks then.
    WhenApplied,
}

/// The request body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Body {
    None,
    Required(&'static str),
    /// May be empty.
    Optional(&'static str),
}

/// A path parameter's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    /// A whole number from 0 to this.
    Integer(u64),
    /// An id this daemon issued: letters, digits, `-` and `_`, 1 to 64 of them.
    Id,
}

impl Param {
    /// Why `value` is not of this parameter's form (never echoing it: it may hold anything).
    fn refuse(self, value: &str) -> Option<String> {
        match self {
            Param::Id if crate::acquisition::storage::is_plain_id(value) => None,
            Param::Id => Some("not an id: 1 to 64 letters, digits, '-' or '_'".into()),
            Param::Integer(max) => match value.parse::<u64>() {
                Ok(n) if n <= max && !value.starts_with('+') => None,
                _ => Some(format!("not a whole number from 0 to {max}")),
            },
        }
    }
}

/// The route's path parameters checked against their declared form before anything uses
/// them: a 400 naming the parameter, as a query parameter's is (axum's own extractor answers
/// in plain text, naming nothing, and a handler would echo the value).
async fn checked_params(
    axum::extract::State(params): axum::extract::State<&'static [(&'static str, Param)]>,
    raw: Result<axum::extract::RawPathParams, axum::extract::rejection::RawPathParamsRejection>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let Ok(raw) = raw else {
        return ApiError::malformed("a path parameter is not UTF-8".to_string(), None)
            .into_response();
    };
    for (key, value) in raw.iter() {
        let refused = params
            .iter()
            .find(|(name, _)| *name == key)
            .and_then(|(_, param)| param.refuse(value));
        if let Some(why) = refused {
            let mut p = ApiError::malformed(why, Some(key.to_string()));
            p.title = "A path parameter is not valid".into();
            return p.into_response();
        }
    }
    next.run(req).await
}

/// Operation ids count up from 1 (2^53 - 1: the largest integer JSON carries exactly).
const MAX_ID: u64 = (1 << 53) - 1;

/// An OpenAPI link: from a success response to another operation, with the values its
/// parameters take from that response (runtime expressions such as `$response.body#/id`).
#[derive(Debug, Clone, Copy)]
pub struct Link {
    pub status: u16,
    pub name: &'static str,
    pub operation_id: &'static str,
    pub parameters: &'static [(&'static str, &'static str)],
}

/// Adds a type's schema to the generator and returns a reference to it.
pub type SchemaFn = fn(&mut schemars::SchemaGenerator) -> schemars::Schema;

pub struct Route {
    pub method: Method,
    pub path: &'static str,
    /// snake_case, unique: what generated clients call the operation.
    pub operation_id: &'static str,
    pub summary: &'static str,
    pub body: Body,
    /// Success statuses, each with its media type (`None`: no body).
    pub ok: &'static [(u16, Option<&'static str>)],
    pub params: &'static [(&'static str, Param)],
    pub access: Access,
    pub lease: LeaseRule,
    /// Takes an `Idempotency-Key`.
    pub idempotent: bool,
    /// A stream (events, live view): no request timeout.
    pub stream: bool,
    /// JSON Schemas of the request body, the success body and the query string, from the
    /// types the handler parses and returns.
    pub request: Option<SchemaFn>,
    pub response: Option<SchemaFn>,
    pub query: Option<SchemaFn>,
    pub links: &'static [Link],
    pub handler: fn() -> MethodRouter<AppState>,
}

macro_rules! schema {
    ($t:ty) => {
        Some(|g: &mut schemars::SchemaGenerator| g.subschema_for::<$t>())
    };
}

const JSON: Option<&str> = Some("application/json");

/// The defaults every route starts from.
const fn base(
    method: Method,
    path: &'static str,
    operation_id: &'static str,
    summary: &'static str,
    handler: fn() -> MethodRouter<AppState>,
) -> Route {
    Route {
        method,
        path,
        operation_id,
        summary,
        body: Body::None,
        ok: &[(200, JSON)],
        params: &[],
        access: Access::Read,
        lease: LeaseRule::None,
        idempotent: false,
        stream: false,
        request: None,
        response: None,
        query: None,
        links: &[],
        handler,
    }
}

const BODY_ID: &[(&str, &str)] = &[("id", "$response.body#/id")];
const APPLIED_ID: &[(&str, &str)] = &[("id", "$response.body#/applied/id")];
const TO_OPERATION: &[Link] = &[Link {
    status: 202,
    name: "operation",
    operation_id: "get_operation",
    parameters: BODY_ID,
}];
const APPLIED_OPERATION: &[Link] = &[Link {
    status: 202,
    name: "operation",
    operation_id: "get_operation",
    parameters: APPLIED_ID,
}];
const TO_SWEEP: &[Link] = &[
    Link {
        status: 202,
        name: "manifest",
        operation_id: "get_sweep",
        parameters: BODY_ID,
    },
    Link {
        status: 202,
        name: "cancel",
        operation_id: "cancel_sweep",
        parameters: BODY_ID,
    },
    Link {
        status: 202,
        name: "delete",
        operation_id: "delete_sweep",
        parameters: BODY_ID,
    },
    Link {
        status: 202,
        name: "first_frame",
        operation_id: "get_sweep_frame",
        parameters: &[("id", "$response.body#/id"), ("index", "0")],
    },
];
const TO_LEASE: &[Link] = &[
    Link {
        status: 201,
        name: "renew",
        operation_id: "renew_lease",
        parameters: BODY_ID,
    },
    Link {
        status: 201,
        name: "release",
        operation_id: "release_lease",
        parameters: BODY_ID,
    },
];

const TO_SESSION: &[Link] = &[
    Link {
        status: 201,
        name: "session",
        operation_id: "get_calibration_session",
        parameters: BODY_ID,
    },
    Link {
        status: 201,
        name: "capture",
        operation_id: "capture_calibration_view",
        parameters: BODY_ID,
    },
    Link {
        status: 201,
        name: "solve",
        operation_id: "solve_calibration",
        parameters: BODY_ID,
    },
    Link {
        status: 201,
        name: "apply",
        operation_id: "apply_calibration",
        parameters: BODY_ID,
    },
    Link {
        status: 201,
        name: "delete",
        operation_id: "delete_calibration_session",
        parameters: BODY_ID,
    },
];

/// Every route of the API.
pub fn routes() -> Vec<Route> {
    use crate::acquisition::lease::LeaseInfo;
    use crate::hardware::camera::CameraSettings;
    vec![
        Route {
            response: schema!(status::StatusResponse),
            ..base(Method::GET, "/v1/status", "get_status", "One snapshot: axes, camera, plane of sharp focus, operations, lease", || get(status::status))
        },
        Route {
            body: Body::Required("ProjectRequest (as `scheimd optics project`)"),
            access: Access::Mutate,
            request: schema!(optics::ProjectRequest),
            response: schema!(optics::ProjectResponse),
            ..base(Method::POST, "/v1/optics/project", "project_points", "Image points, conjugates, magnification, blur of world points", || post(optics::http::project))
        },
        Route {
            body: Body::Required("FocusRequest (as `scheimd optics focus`); \"apply\": true also moves the rig there"),
            ok: &[(200, JSON), (202, JSON)],
            access: Access::Mutate,
            lease: LeaseRule::WhenApplied,
            idempotent: true,
            request: schema!(optics::FocusRequest),
            response: schema!(optics::FocusResponse),
            links: APPLIED_OPERATION,
            ..base(Method::POST, "/v1/optics/focus", "solve_focus", "The pose that puts the plane of sharp focus on a plane; with \"apply\": true the rig moves there (202)", || post(optics::http::focus))
        },
        Route {
            body: Body::Required("VolumeRequest (as `scheimd optics volume`); \"apply\": true also moves the rig to the pose"),
            ok: &[(200, JSON), (202, JSON)],
            access: Access::Mutate,
            lease: LeaseRule::WhenApplied,
            idempotent: true,
            request: schema!(optics::VolumeRequest),
            response: schema!(optics::VolumeResponse),
            links: APPLIED_OPERATION,
            ..base(Method::POST, "/v1/optics/volume", "plan_volume", "Best pose, coverage, iris resolution and sweeps for an iris volume; with \"apply\": true the rig moves to the pose (202)", || post(optics::http::volume))
        },
        Route {
            query: schema!(optics::current::CurrentQuery),
            response: schema!(optics::current::CurrentOptics),
            ..base(Method::GET, "/v1/optics/current", "get_optics_current", "The optics where the axes stand, in {C} (mm): the lens's axis and pupils, the sensor's corners, the plane of sharp focus, its hinge line, the depth of field's near and far planes (for ?coc_um, default 20), the soft limits", || get(optics::current::current))
        },
        Route {
            body: Body::Optional("{\"axes\": [axis, ...]}, or empty for every axis"),
            ok: &[(202, JSON)],
            access: Access::Mutate,
            lease: LeaseRule::Always,
            idempotent: true,
            request: schema!(stage::HomeRequest),
            response: schema!(super::targets::Accepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/stage/home", "home_axes", "Home the given axes (all when the body is empty): an operation", || post(stage::home))
        },
        Route {
            body: Body::Required("AxisTargets: lens_tilt_deg, lens_swing_deg, sensor_tilt_deg, sensor_swing_deg, sensor_distance_mm"),
            ok: &[(202, JSON)],
            access: Access::Mutate,
            lease: LeaseRule::Always,
            idempotent: true,
            request: schema!(super::targets::AxisTargets),
            response: schema!(super::targets::Accepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/stage/move", "move_axes", "Move any subset of axes (degrees, mm): an operation; refused while a sweep runs", || post(stage::move_to))
        },
        Route {
            access: Access::Anyone,
            response: schema!(stage::Stopped),
            ..base(Method::POST, "/v1/stage/stop", "stop", "Decelerated stop of every axis; ends a running sweep (anyone may stop)", || post(stage::stop))
        },
        Route {
            access: Access::Anyone,
            response: schema!(stage::Stopped),
            ..base(Method::POST, "/v1/stage/emergency-stop", "emergency_stop", "Immediate stop; latches the device's fault (POST /v1/stage/clear-faults, then home); ends a running sweep (anyone may stop)", || post(stage::emergency_stop))
        },
        Route {
            access: Access::Mutate,
            lease: LeaseRule::Always,
            response: schema!(stage::Cleared),
            ..base(Method::POST, "/v1/stage/clear-faults", "clear_faults", "Clear the device's latched faults (after an emergency stop): homing is possible again", || post(stage::clear_faults))
        },
        Route {
            params: &[("id", Param::Integer(MAX_ID))],
            response: schema!(crate::acquisition::Operation),
            ..base(Method::GET, "/v1/operations/{id}", "get_operation", "A move's or homing's progress and outcome", || get(stage::operation))
        },
        Route {
            response: schema!(Option<LeaseInfo>),
            ..base(Method::GET, "/v1/lease", "get_lease", "The current motion lease, or null", || get(lease::get))
        },
        Route {
            body: Body::Required("{\"holder\": name, \"ttl_s\": seconds}"),
            ok: &[(201, JSON)],
            access: Access::Mutate,
            idempotent: true,
            request: schema!(lease::LeaseRequest),
            response: schema!(LeaseInfo),
            links: TO_LEASE,
            ..base(Method::POST, "/v1/lease", "take_lease", "Take the motion lease (409 while another holder has it)", || post(lease::acquire))
        },
        Route {
            body: Body::Optional("{\"ttl_s\": seconds}, or empty for 60 s"),
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            idempotent: true,
            request: schema!(lease::Renew),
            response: schema!(LeaseInfo),
            ..base(Method::PUT, "/v1/lease/{id}", "renew_lease", "Renew the lease", || put(lease::renew))
        },
        Route {
            ok: &[(204, None)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            ..base(Method::DELETE, "/v1/lease/{id}", "release_lease", "Give the lease back", || delete(lease::release))
        },
        Route {
            response: schema!(scheim_sim::camera::scene::Scene),
            ..base(Method::GET, "/v1/sim/scene", "get_sim_scene", "The simulated camera's scene (404 when the camera is not simulated)", || get(sim::get_scene))
        },
        Route {
            body: Body::Required("Scene: background and textured planes, as scheim-sim render --scene takes"),
            access: Access::Mutate,
            idempotent: true,
            request: schema!(scheim_sim::camera::scene::Scene),
            response: schema!(scheim_sim::camera::scene::Scene),
            ..base(Method::PUT, "/v1/sim/scene", "put_sim_scene", "Restage the simulated camera's scene: frames exposed from now on see it (404 when the camera is not simulated)", || put(sim::put_scene))
        },
        Route {
            response: schema!(CameraSettings),
            ..base(Method::GET, "/v1/camera/settings", "get_camera_settings", "Exposure, gain, ROI, pixel format, trigger", || get(camera::get_settings))
        },
        Route {
            body: Body::Required("CameraSettings, every field"),
            access: Access::Mutate,
            idempotent: true,
            request: schema!(CameraSettings),
            response: schema!(CameraSettings),
            ..base(Method::PUT, "/v1/camera/settings", "put_camera_settings", "Change the camera settings (409 during a sweep)", || put(camera::put_settings))
        },
        Route {
            ok: &[(200, Some("image/png")), (200, Some("image/tiff"))],
            query: schema!(camera::FrameQuery),
            ..base(Method::GET, "/v1/camera/frame", "get_camera_frame", "One frame: image/png, or image/tiff (16-bit) by ?format=tiff or Accept; during a sweep, the sweep's newest frame", || get(camera::frame))
        },
        Route {
            ok: &[(200, Some("multipart/x-mixed-replace"))],
            stream: true,
            ..base(Method::GET, "/v1/camera/live", "get_camera_live", "The live view, multipart/x-mixed-replace MJPEG shared by every viewer", || get(camera::live))
        },
        Route {
            response: schema!(Vec<sweeps::SweepSummary>),
            ..base(Method::GET, "/v1/sweeps", "list_sweeps", "Every stored sweep, oldest first", || get(sweeps::list))
        },
        Route {
            body: Body::Required("SweepRequest: one of poses | scan | volume; format, targets_mm, coc_um"),
            ok: &[(202, JSON)],
            access: Access::Mutate,
            lease: LeaseRule::Always,
            idempotent: true,
            request: schema!(sweeps::SweepRequest),
            response: schema!(sweeps::SweepAccepted),
            links: TO_SWEEP,
            ..base(Method::POST, "/v1/sweeps", "start_sweep", "Start a sweep: explicit poses, a scan on one axis, or planned from a volume", || post(sweeps::create))
        },
        Route {
            params: &[("id", Param::Id)],
            response: schema!(crate::acquisition::storage::Manifest),
            ..base(Method::GET, "/v1/sweeps/{id}", "get_sweep", "A sweep's manifest: state, plan, and every stored frame's metadata", || get(sweeps::get))
        },
        Route {
            ok: &[(200, JSON), (202, JSON)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            response: schema!(sweeps::SweepSummary),
            ..base(Method::POST, "/v1/sweeps/{id}/cancel", "cancel_sweep", "Cancel a running sweep (202; the rig stops, the frames so far are kept); one that has ended answers 200", || post(sweeps::cancel))
        },
        Route {
            ok: &[(204, None)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            ..base(Method::DELETE, "/v1/sweeps/{id}", "delete_sweep", "Remove a sweep that has ended, frames and all (409 while it runs)", || delete(sweeps::delete))
        },
        Route {
            ok: &[(200, Some("image/tiff")), (200, Some("image/png"))],
            params: &[("id", Param::Id), ("index", Param::Integer(crate::acquisition::sweep::MAX_FRAMES as u64 - 1))],
            query: schema!(sweeps::FrameQuery),
            ..base(Method::GET, "/v1/sweeps/{id}/frames/{index}", "get_sweep_frame", "One stored frame (image/tiff or image/png as stored; ?format= naming the other is 406)", || get(sweeps::frame))
        },
        Route {
            params: &[("id", Param::Id)],
            query: schema!(super::best_frame::BestQuery),
            response: schema!(super::best_frame::BestFrame),
            ..base(Method::GET, "/v1/sweeps/{id}/best", "get_sweep_best_frame", "The sweep's sharpest frame by its pixels' focus measure: the whole frame, ?tile=column,row, ?target=index (the tile the target images into), or ?iris=1 (the iris ring, where an iris is found); with the focus curve", || get(super::best_frame::best))
        },
        Route {
            ok: &[(202, JSON)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            idempotent: true,
            response: schema!(super::products::ProductsAccepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/sweeps/{id}/composite", "make_sweep_composite", "Make the sweep's all-in-focus composite, index map and depth from focus (an operation, 202; 409 while the sweep runs or another is being made); the manifest's products names them", || post(super::products::start_composite))
        },
        Route {
            body: Body::Optional("DepthRequest: method? (focus_peak | generative)"),
            ok: &[(202, JSON)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            idempotent: true,
            request: schema!(super::products::DepthRequest),
            response: schema!(super::products::ProductsAccepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/sweeps/{id}/depth", "make_sweep_depth", "Make the sweep's depth from focus (with its composite and index map: one pass makes all; an operation, 202); method generative refines each pixel's focus peak by synthesising the frames' blur from the composite (seed 001 section 5)", || post(super::products::start_depth))
        },
        Route {
            ok: &[(200, Some("image/tiff")), (200, Some("image/png"))],
            params: &[("id", Param::Id)],
            query: schema!(super::products::CompositeQuery),
            ..base(Method::GET, "/v1/sweeps/{id}/composite", "get_sweep_composite", "The sweep's all-in-focus composite (image/tiff at the frames' bit depth, or image/png; ?format= or Accept); 409 until made", || get(super::products::composite))
        },
        Route {
            ok: &[(200, Some("image/png"))],
            params: &[("id", Param::Id)],
            ..base(Method::GET, "/v1/sweeps/{id}/composite/index", "get_sweep_composite_index", "The composite's index map: per pixel the index of the frame its detail came from (16-bit PNG; 65535 where no frame covered it)", || get(super::products::composite_index))
        },
        Route {
            ok: &[(200, Some("image/tiff"))],
            params: &[("id", Param::Id)],
            query: schema!(super::products::DepthQuery),
            ..base(Method::GET, "/v1/sweeps/{id}/depth", "get_sweep_depth", "Depth from focus (32-bit float TIFF: mm in front of the camera, NaN where unknown), or ?map=confidence (0 to 1); 409 until made", || get(super::products::depth))
        },
        Route {
            body: Body::Optional("AutofocusRequest: axis?, range?, step?, window? {center_px, half_px}"),
            ok: &[(202, JSON)],
            access: Access::Mutate,
            lease: LeaseRule::Always,
            idempotent: true,
            request: schema!(super::autofocus::AutofocusRequest),
            response: schema!(super::targets::Accepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/autofocus", "autofocus", "Focus by the image: a coarse then fine search along one focus axis over a window of the frame, a move to the fitted peak and a confirming frame (an operation; it moves the axis, and back on a flat curve); the curve and fit at /v1/autofocus/{id}", || post(super::autofocus::autofocus))
        },
        Route {
            params: &[("id", Param::Integer(MAX_ID))],
            response: schema!(super::autofocus::AutofocusResult),
            ..base(Method::GET, "/v1/autofocus/{id}", "get_autofocus", "An autofocus operation's focus curve (coarse and fine), fitted peak, and the confirming frame's measure", || get(super::autofocus::result))
        },
        Route {
            ok: &[(200, Some("text/event-stream"))],
            stream: true,
            query: schema!(events::EventsQuery),
            response: schema!(crate::acquisition::events::Event),
            ..base(Method::GET, "/v1/events", "get_events", "Server-sent events (state changes, progress, faults), resumable with Last-Event-ID", || get(events::events))
        },
        Route {
            body: Body::Required("SessionRequest: target {inner_corners, square_mm}, model?"),
            ok: &[(201, JSON)],
            access: Access::Mutate,
            idempotent: true,
            request: schema!(calib::SessionRequest),
            response: schema!(calib::Session),
            links: TO_SESSION,
            ..base(Method::POST, "/v1/calibration/sessions", "create_calibration_session", "Start calibrating the rig: views of a board are captured into the session, then solved and applied", || post(calib::create))
        },
        Route {
            params: &[("id", Param::Id)],
            response: schema!(calib::Session),
            ..base(Method::GET, "/v1/calibration/sessions/{id}", "get_calibration_session", "A calibration session: its views, their coverage of the sensor and the axes, what to capture next, the solution", || get(calib::get))
        },
        Route {
            params: &[("id", Param::Id)],
            response: schema!(calib::PlanResponse),
            ..base(Method::GET, "/v1/calibration/sessions/{id}/plan", "plan_calibration", "What to capture next: board placements for the sensor regions not yet seen and the stage poses to take each at, from where the stage stands", || get(calib::plan))
        },
        Route {
            ok: &[(204, None)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            ..base(Method::DELETE, "/v1/calibration/sessions/{id}", "delete_calibration_session", "End a calibration session (an applied profile stays)", || delete(calib::delete))
        },
        Route {
            body: Body::Optional("{\"placement\": n (the board has not moved since that placement's views), \"in_focus\": bool}, or empty"),
            ok: &[(201, JSON)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            idempotent: true,
            request: schema!(calib::CaptureRequest),
            response: schema!(calib::Captured),
            ..base(Method::POST, "/v1/calibration/sessions/{id}/views", "capture_calibration_view", "Capture a view now: a frame, the board's corners in it, the axes where the stage stands (409 while anything moves)", || post(calib::capture))
        },
        Route {
            body: Body::Optional("{\"placement\": n, \"range_mm\": 1.5, \"step_mm\": 0.15}, or empty"),
            ok: &[(202, JSON)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            lease: LeaseRule::Always,
            idempotent: true,
            request: schema!(calib::FocusViewRequest),
            response: schema!(super::targets::Accepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/calibration/sessions/{id}/focus", "capture_calibration_view_in_focus", "A view at the board centre's best focus: a focal search over the sensor distance about where it stands, the view taken at the peak (an operation; it moves the sensor)", || post(calib::focus_view))
        },
        Route {
            ok: &[(204, None)],
            params: &[("id", Param::Id), ("index", Param::Integer(u32::MAX as u64))],
            access: Access::Mutate,
            ..base(Method::DELETE, "/v1/calibration/sessions/{id}/views/{index}", "drop_calibration_view", "Drop a view from the session", || delete(calib::drop_view))
        },
        Route {
            ok: &[(202, JSON)],
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            idempotent: true,
            response: schema!(calib::SolveAccepted),
            links: TO_OPERATION,
            ..base(Method::POST, "/v1/calibration/sessions/{id}/solve", "solve_calibration", "Fit the rig to the session's views: an operation; the result is the session's solution", || post(calib::solve))
        },
        Route {
            params: &[("id", Param::Id)],
            access: Access::Mutate,
            idempotent: true,
            response: schema!(calib::Applied),
            ..base(Method::POST, "/v1/calibration/sessions/{id}/apply", "apply_calibration", "Write the solved profile under the storage directory and run the optics on it from now on (409 while a sweep runs)", || post(calib::apply))
        },
        Route {
            ..base(Method::GET, "/v1/openapi.json", "get_openapi", "This document", || get(openapi::document))
        },
        Route {
            ok: &[(200, Some("text/plain")), (200, Some("application/openmetrics-text"))],
            ..base(Method::GET, "/metrics", "get_metrics", "Prometheus text format (counters, gauges, the sweep-duration and per-operation latency histograms), or OpenMetrics 1.0 when Accept asks for application/openmetrics-text", || get(metrics::metrics))
        },
    ]
}

/// The route's handler behind the layers its flags ask for: (outermost) its latency's
/// histogram, the token, the lease, idempotency, the request timeout.
fn layered(r: &Route, st: &AppState) -> MethodRouter<AppState> {
    let mut mr = (r.handler)();
    // route_layer, not layer: a method the route lacks gets its 405 without passing these.
    if !r.params.is_empty() {
        mr = mr.route_layer(from_fn_with_state(r.params, checked_params));
    }
    if !r.stream {
        mr = mr.route_layer(from_fn(guard::timeout));
    }
    if r.idempotent {
        let key: &'static str = r.operation_id;
        mr = mr.route_layer(from_fn_with_state(
            (st.idempotency.clone(), key),
            idempotency::layer,
        ));
    }
    if r.lease == LeaseRule::Always {
        mr = mr.route_layer(from_fn_with_state(st.clone(), guard::lease));
    }
    if r.access == Access::Mutate {
        mr = mr.route_layer(from_fn_with_state(st.clone(), guard::auth));
    }
    // Outermost of the route's layers: the time to the answer's head, refusals included.
    mr = mr.route_layer(from_fn_with_state(
        (st.acq.metrics().clone(), r.operation_id),
        guard::timed,
    ));
    mr
}

pub fn router(state: AppState) -> Router {
    // Routes sharing a path are merged into one method router.
    let mut by_path: Vec<(&'static str, MethodRouter<AppState>)> = Vec::new();
    for r in routes() {
        let mr = layered(&r, &state);
        match by_path.iter_mut().find(|(p, _)| *p == r.path) {
            Some((_, existing)) => *existing = std::mem::take(existing).merge(mr),
            None => by_path.push((r.path, mr)),
        }
    }
    by_path
        .into_iter()
        .fold(Router::new(), |router, (path, mr)| router.route(path, mr))
        .merge(super::web::router())
        .fallback(|| async {
            ApiError::not_found("no route has this path (GET /v1/openapi.json lists them)")
        })
        .layer(from_fn_with_state(state.clone(), guard::site))
        .layer(from_fn(guard::problems))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY))
        .with_state(state)
}
