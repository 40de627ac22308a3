//! Calibrating the rig the daemon drives, over the API: a session gathers views of a board
//! (each a frame captured now, its corners found, and the axes where the stage stood), shows
//! where they have looked ([`crate::calibration::coverage`]), solves (an operation) and
//! applies the result (the profile written under the storage directory and made the rig the
//! optics run with, at once).
//!
//! ```text
//! POST   /v1/calibration/sessions                  {target, model?}        201 session
//! GET    /v1/calibration/sessions/{id}                                     session, coverage, solution
//! GET    /v1/calibration/sessions/{id}/plan                                board placements and stage poses to take next
//! POST   /v1/calibration/sessions/{id}/views       {placement?, in_focus?} 201 the view and the coverage
//! POST   /v1/calibration/sessions/{id}/focus       {placement?, range_mm?} 202 operation: a view at best focus
//! DELETE /v1/calibration/sessions/{id}/views/{n}                           204
//! POST   /v1/calibration/sessions/{id}/solve                               202 operation
//! POST   /v1/calibration/sessions/{id}/apply                               200 the profile, active
//! DELETE /v1/calibration/sessions/{id}                                     204
//! ```
//!
//! Invariants, kept by [`CalibrationSessions`]'s methods under its one lock: at most
//! [`MAX_SESSIONS`] sessions and [`MAX_SESSION_VIEWS`] views each (what any client can make the
//! daemon hold is bounded); a view's index is never reused in its session; a solution names the
//! views it was solved from, and apply refuses a solution whose views have changed since.
//! The lens and sensor a session fits against are the config's (nominal), whatever
//! calibration is active: a calibration measures the rig, not the previous calibration.

use super::calibration::{
    calibrate, CalibrationRequest, CalibrationResult, ModelChoice, TargetSpec, ViewSpec,
};
use super::error::{camera_problem, motion_busy, ApiError};
use super::json::{JsonBody, OptionalJsonBody};
use super::state::{blocking, AppState};
use crate::acquisition::storage::{write_atomic, CALIBRATIONS_DIR};
use crate::acquisition::{lock, measured_pose, Acquisition, MotionBusy, OperationKind};
use crate::calibration::coverage::{coverage, BoardShape, Coverage, Seen};
use crate::calibration::plan::CapturePlan;
use crate::calibration::profile::{ActiveCalibration, CalibrationInfo, Profile};
use crate::calibration::{detect, Board};
use crate::hardware::camera::Frame;
use crate::hardware::camera::FrameImage;
use crate::hardware::stage::MoveState;
use crate::optics::Axis;
use crate::optics::Pose;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

mod focus;
pub use focus::{focus_view, FocusSearch, FocusViewRequest};

/// Sessions one daemon holds at once.
pub const MAX_SESSIONS: usize = 4;
/// Views one session holds.
pub const MAX_SESSION_VIEWS: usize = 100;
/// Inner corners of a board a session takes (a frame's worth, not a request's).
pub const MAX_SESSION_CORNERS: usize = 2000;

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionRequest {
    pub target: TargetSpec,
    /// The pupil model to fit (`moving_pupil` by default; seed 001's comparison fits every model).
    #[serde(default)]
    pub model: ModelChoice,
}

#[derive(Debug, Clone, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CaptureRequest {
    /// The board has not moved since the views of this placement (a number a previous
    /// capture answered): they share its pose. By default the view is a new placement.
    #[serde(default, deserialize_with = "crate::optics::wire::option_u32")]
    #[schemars(range(max = u32::MAX))]
    pub placement: Option<u32>,
    /// The stage stands at the board centre's best focus (the sharpest frame of a focal sweep
    /// over it): the fit then pins the lens-to-sensor distance.
    #[serde(default)]
    pub in_focus: bool,
}

/// A captured view.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct SessionView {
    /// Its number in the session, never reused.
    pub index: u32,
    pub placement: u32,
    pub in_focus: bool,
    /// Where the stage reported its axes (degrees, mm) while the frame was exposed.
    pub pose: Pose,
    /// The camera's frame counter of the frame the corners were found in.
    pub frame_sequence: u64,
    pub captured_ms: u64,
    /// Inner corners found (all of the board: a partial board is refused).
    pub corners_found: usize,
    /// Row-major from the board's first inner corner (`id = row * columns + column`), pixel
    /// centres at integer + 0.5; views of one placement numbered alike.
    pub corners_px: Vec<Option<[f64; 2]>>,
    /// Where the board's image sits in the frame (ROS camera_calibration's X, Y, size, skew).
    pub shape: Option<BoardShape>,
    /// How a view at best focus was found (`POST .../focus`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focus: Option<FocusSearch>,
}

/// A solve's outcome.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum Solution {
    Running {
        operation: u64,
        views: Vec<u32>,
    },
    Solved {
        operation: u64,
        /// The views it was solved from.
        views: Vec<u32>,
        result: Box<CalibrationResult>,
    },
    Failed {
        operation: u64,
        views: Vec<u32>,
        error: String,
        #[serde(skip_serializing_if = "Option::is_none")]
        field: Option<String>,
    },
}

impl Solution {
    fn operation(&self) -> u64 {
        match self {
            Solution::Running { operation, .. }
            | Solution::Solved { operation, .. }
            | Solution::Failed { operation, .. } => *operation,
        }
    }
}

#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct Session {
    pub id: String,
    pub created_ms: u64,
    pub target: TargetSpec,
    pub model: ModelChoice,
    pub views: Vec<SessionView>,
    pub coverage: Coverage,
    /// The last solve, if any.
    pub solution: Option<Solution>,
    /// The profile apply wrote, once applied.
    pub applied: Option<String>,
    #[serde(skip)]
    next_view: u32,
}

/// What a capture answers: the view, and the session's coverage with it.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct Captured {
    pub view: SessionView,
    pub coverage: Coverage,
}

/// What a solve answers.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct SolveAccepted {
    /// The operation (`GET /v1/operations/{id}`); the result is the session's `solution`.
    pub id: u64,
    pub url: String,
    pub session: String,
}

/// What an apply answers.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct Applied {
    /// The profile written: name it in the config (`calibration = "..."`) to run on it after
    /// a restart too.
    pub path: String,
    /// The calibration now active (as `GET /v1/status` names it).
    pub calibration: CalibrationInfo,
}

/// The sessions, behind one lock (held for an insert, a lookup or a clone, never across IO).
#[derive(Clone, Default)]
pub struct CalibrationSessions {
    inner: Arc<Mutex<BTreeMap<String, Session>>>,
}

fn board_of(target: &TargetSpec) -> Board {
    Board {
        inner_corners: target.inner_corners,
        square_mm: target.square_mm,
    }
}

fn no_session(id: &str) -> ApiError {
    ApiError::not_found(format!(
        "no calibration session {id} (POST /v1/calibration/sessions starts one)"
    ))
}

impl CalibrationSessions {
    fn with<T>(
        &self,
        id: &str,
        f: impl FnOnce(&mut Session) -> Result<T, ApiError>,
    ) -> Result<T, ApiError> {
        let mut all = lock(&self.inner);
        let s = all.get_mut(id).ok_or_else(|| no_session(id))?;
        f(s)
    }

    fn create(
        &self,
        target: TargetSpec,
        model: ModelChoice,
        axes_coverage: Coverage,
    ) -> Result<Session, ApiError> {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let mut all = lock(&self.inner);
        if all.len() >= MAX_SESSIONS {
            return Err(ApiError::problem(
                409,
                "too-many-sessions",
                "Too many calibration sessions",
                format!(
                    "{MAX_SESSIONS} sessions are open ({}): delete one first",
                    all.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            ));
        }
        let created_ms = crate::hardware::host_time_ms();
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let id = format!("cal-{created_ms}-{n}");
        let session = Session {
            id: id.clone(),
            created_ms,
            target,
            model,
            views: vec![],
            coverage: axes_coverage,
            solution: None,
            applied: None,
            next_view: 0,
        };
        all.insert(id, session.clone());
        Ok(session)
    }

    fn remove(&self, id: &str) -> Result<(), ApiError> {
        lock(&self.inner)
            .remove(id)
            .map(|_| ())
            .ok_or_else(|| no_session(id))
    }

    fn get(&self, id: &str) -> Result<Session, ApiError> {
        self.with(id, |s| Ok(s.clone()))
    }
}

/// What coverage needs of the rig: the configured sensor and the axes.
struct RigFacts {
    sensor: crate::optics::SensorGrid,
    axes: Vec<Axis>,
}

impl RigFacts {
    fn of(acq: &Acquisition) -> RigFacts {
        RigFacts {
            sensor: acq.nominal().1,
            axes: acq.axes(),
        }
    }
}

/// The session's coverage from its views.
fn recompute(s: &mut Session, facts: &RigFacts) {
    let board = board_of(&s.target);
    let sensor = facts.sensor;
    let seen: Vec<Seen> = s
        .views
        .iter()
        .map(|v| Seen {
            axes: &v.pose,
            corners_px: &v.corners_px,
            placement: v.placement as usize,
            in_focus: v.in_focus,
        })
        .collect();
    s.coverage = coverage(&board, &sensor, &facts.axes, &seen);
}

fn check_target(t: &TargetSpec) -> Result<(), ApiError> {
    let [cols, rows] = t.inner_corners;
    if cols < 2 || rows < 2 || cols as usize * rows as usize > MAX_SESSION_CORNERS {
        return Err(ApiError::invalid_field(
            "target.inner_corners",
            format!("at least 2 x 2 and at most {MAX_SESSION_CORNERS} inner corners"),
        ));
    }
    if !(t.square_mm.is_finite() && t.square_mm > 0.0 && t.square_mm <= 1e4) {
        return Err(ApiError::invalid_field(
            "target.square_mm",
            "a side in (0, 10000] mm",
        ));
    }
    detect::check_board(&board_of(t)).map_err(ApiError::from)
}

fn created<T: Serialize>(location: String, body: T) -> Response {
    (
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(body),
    )
        .into_response()
}

/// `POST /v1/calibration/sessions`.
pub async fn create(
    State(st): State<AppState>,
    body: JsonBody<SessionRequest>,
) -> Result<Response, ApiError> {
    let req = body.value;
    check_target(&req.target)?;
    let empty = coverage(
        &board_of(&req.target),
        &st.acq.nominal().1,
        &st.acq.axes(),
        &[],
    );
    let s = st.calibrations.create(req.target, req.model, empty)?;
    Ok(created(format!("/v1/calibration/sessions/{}", s.id), s))
}

/// `GET /v1/calibration/sessions/{id}`.
pub async fn get(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Session>, ApiError> {
    Ok(Json(st.calibrations.get(&id)?))
}

/// `DELETE /v1/calibration/sessions/{id}`: the views go; an applied profile stays.
pub async fn delete(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    st.calibrations.remove(&id)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Nothing else moves the rig: no sweep, no move, homing or focal search.
pub(crate) fn nothing_moving(acq: &Acquisition) -> Result<(), ApiError> {
    if let Some(id) = acq.running_sweeps().into_iter().next() {
        return Err(motion_busy(&MotionBusy::Sweep(id)));
    }
    if let Some(op) = acq.running_operation() {
        return Err(motion_busy(&op));
    }
    Ok(())
}

/// Where the stage stands, still, every axis homed and trusted: what a view's pose must be.
pub(crate) fn standing_pose(acq: &Acquisition) -> Result<Pose, ApiError> {
    let status = acq.stage().status();
    if let Some(a) = status.axes.iter().find(|a| a.needs_home || !a.homed) {
        return Err(ApiError::problem(
            409,
            "needs-home",
            "An axis needs homing",
            format!(
                "{} is not homed: its position is not known (POST /v1/stage/home)",
                a.axis
            ),
        ));
    }
    if let Some(a) = status.axes.iter().find(|a| {
        matches!(
            a.state,
            MoveState::Accepted | MoveState::Moving | MoveState::Homing
        )
    }) {
        return Err(ApiError::problem(
            409,
            "stage-moving",
            "The stage is moving",
            format!("{} is moving: capture once it has settled", a.axis),
        ));
    }
    measured_pose(&status).ok_or_else(no_position)
}

fn no_position() -> ApiError {
    ApiError::problem(
        409,
        "no-position",
        "The stage reports no position",
        "the stage has not reported every axis's position (POST /v1/stage/home)",
    )
}

/// A frame exposed with the stage standing still, and the pose it stood at (checked before
/// and after the exposure).
pub(crate) async fn still_frame(acq: &Acquisition) -> Result<(Arc<Frame>, Pose), ApiError> {
    let before = standing_pose(acq)?;
    let frame = acq.capture().await.map_err(|e| camera_problem(&e))?;
    let after = standing_pose(acq)?;
    let moved = crate::optics::Axis::ALL
        .iter()
        .any(|&a| (a.to_external(before.get(a)) - a.to_external(after.get(a))).abs() > 1e-9);
    if moved {
        return Err(ApiError::problem(
            409,
            "stage-moved",
            "The stage moved during the capture",
            "the axes changed while the frame was exposed: capture again once they have settled",
        ));
    }
    Ok((frame, after))
}

pub(crate) fn gray(frame: &Frame) -> image::GrayImage {
    match &frame.image {
        FrameImage::Mono8(g) => g.clone(),
        FrameImage::Mono16(g) => detect::to_gray8(g),
    }
}

/// The board's corners in `frame`, or a problem saying it was not found.
async fn find_board(frame: Arc<Frame>, board: Board) -> Result<Vec<Option<[f64; 2]>>, ApiError> {
    let sequence = frame.sequence;
    blocking("Finding the board", move || {
        detect::detect_board(&gray(&frame), &board)
    })
    .await?
    .map_err(|e| {
        ApiError::problem(
            422,
            "board-not-found",
            "The board was not found in the frame",
            format!(
                "frame {sequence}: {e}; nothing was kept (GET /v1/camera/frame shows what \
                     the camera sees)"
            ),
        )
    })
}

fn session_full() -> ApiError {
    ApiError::problem(
        409,
        "session-full",
        "The session is full",
        format!("{MAX_SESSION_VIEWS} views: drop one first"),
    )
}

/// The session's room for one more view, its board, and a check of the placement asked for.
fn room_for_view(
    sessions: &CalibrationSessions,
    id: &str,
    placement: Option<u32>,
) -> Result<TargetSpec, ApiError> {
    sessions.with(id, |s| {
        if s.views.len() >= MAX_SESSION_VIEWS {
            return Err(session_full());
        }
        if let Some(p) = placement {
            if !s.views.iter().any(|v| v.placement == p) {
                return Err(ApiError::invalid_field(
                    "placement",
                    format!("no view has placement {p}: leave it out for a new placement"),
                ));
            }
        }
        Ok(s.target.clone())
    })
}

/// What a new view is, besides its corners.
struct NewView {
    placement: Option<u32>,
    in_focus: bool,
    pose: Pose,
    frame_sequence: u64,
    focus: Option<FocusSearch>,
}

/// Adds a view to the session (numbered like the placement's other views) and gives it back
/// with the session's coverage.
fn add_view(
    sessions: &CalibrationSessions,
    id: &str,
    facts: &RigFacts,
    new: NewView,
    corners: Vec<Option<[f64; 2]>>,
) -> Result<Captured, ApiError> {
    sessions.with(id, |s| {
        if s.views.len() >= MAX_SESSION_VIEWS {
            return Err(session_full());
        }
        let placement = new
            .placement
            .unwrap_or_else(|| s.views.iter().map(|v| v.placement + 1).max().unwrap_or(0));
        // Views of one placement numbered alike (the detector numbers from the visual top-left,
        // which a board turned near a diagonal can have at either end).
        let corners = match s.views.iter().find(|v| v.placement == placement) {
            Some(first) => detect::align_to(&first.corners_px, corners),
            None => corners,
        };
        let view = SessionView {
            index: s.next_view,
            placement,
            in_focus: new.in_focus,
            pose: new.pose,
            frame_sequence: new.frame_sequence,
            captured_ms: crate::hardware::host_time_ms(),
            corners_found: corners.iter().flatten().count(),
            shape: crate::calibration::coverage::board_shape(
                &board_of(&s.target),
                &facts.sensor,
                &corners,
            ),
            corners_px: corners,
            focus: new.focus,
        };
        s.next_view += 1;
        s.views.push(view.clone());
        recompute(s, facts);
        Ok(Captured {
            view,
            coverage: s.coverage.clone(),
        })
    })
}

/// `POST /v1/calibration/sessions/{id}/views`: a frame now, its board's corners, the axes.
/// Refused, and nothing kept, while anything moves, when an axis is not homed, when the board
/// is not wholly found, or when the stage moved during the exposure.
pub async fn capture(
    State(st): State<AppState>,
    Path(id): Path<String>,
    OptionalJsonBody(req): OptionalJsonBody<CaptureRequest>,
) -> Result<Response, ApiError> {
    let req = req.unwrap_or_default();
    let target = room_for_view(&st.calibrations, &id, req.placement)?;
    nothing_moving(&st.acq)?;
    let (frame, pose) = still_frame(&st.acq).await?;
    let sequence = frame.sequence;
    let corners = find_board(frame, board_of(&target)).await?;
    let new = NewView {
        placement: req.placement,
        in_focus: req.in_focus,
        pose,
        frame_sequence: sequence,
        focus: None,
    };
    let captured = add_view(&st.calibrations, &id, &RigFacts::of(&st.acq), new, corners)?;
    Ok(created(
        format!(
            "/v1/calibration/sessions/{id}/views/{}",
            captured.view.index
        ),
        captured,
    ))
}

/// What `GET .../plan` answers.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct PlanResponse {
    #[serde(flatten)]
    pub plan: CapturePlan,
    /// The session's coverage hints: what the views still lack.
    pub hints: Vec<String>,
}

/// `GET /v1/calibration/sessions/{id}/plan`: board placements for the sensor regions the
/// session has not seen, and the stage poses to take each at, from where the stage stands
/// (`calibration::plan`). Moves nothing.
pub async fn plan(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<PlanResponse>, ApiError> {
    let (coverage, board) = st
        .calibrations
        .with(&id, |s| Ok((s.coverage.clone(), board_of(&s.target))))?;
    // The rig, the axes and the soft limits as a focus request for the rig sees them.
    let rig = super::optics::http::rig_context(&st.acq);
    let axes = rig.axes_now.ok_or_else(no_position)?;
    let plan =
        crate::calibration::plan::plan(&rig.optics, &board, &axes, &rig.soft_limits, &coverage)
            .map_err(|e| {
                ApiError::problem(409, "no-plan", "No plan from this pose", e.to_string())
            })?;
    Ok(Json(PlanResponse {
        plan,
        hints: coverage.hints,
    }))
}

/// `DELETE /v1/calibration/sessions/{id}/views/{index}`.
pub async fn drop_view(
    State(st): State<AppState>,
    Path((id, index)): Path<(String, u32)>,
) -> Result<StatusCode, ApiError> {
    st.calibrations.with(&id, |s| {
        let k = s
            .views
            .iter()
            .position(|v| v.index == index)
            .ok_or_else(|| ApiError::not_found(format!("session {id} has no view {index}")))?;
        s.views.remove(k);
        recompute(s, &RigFacts::of(&st.acq));
        Ok(())
    })?;
    Ok(StatusCode::NO_CONTENT)
}

/// The request `scheimd calibrate` would take for the session's views.
fn request_of(s: &Session, st: &AppState) -> CalibrationRequest {
    let (lens, sensor) = st.acq.nominal();
    CalibrationRequest {
        target: s.target.clone(),
        lens,
        sensor,
        model: s.model,
        views: s
            .views
            .iter()
            .map(|v| ViewSpec {
                corners_px: Some(v.corners_px.clone()),
                image: None,
                pose: v.pose,
                placement: Some(v.placement),
                in_focus: v.in_focus,
            })
            .collect(),
    }
}

/// `POST /v1/calibration/sessions/{id}/solve`: an operation; the result becomes the session's
/// `solution`. One solve per session at a time.
pub async fn solve(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let sessions = st.calibrations.clone();
    let acq = st.acq.clone();
    let op = st.calibrations.with(&id, |s| {
        if let Some(Solution::Running { operation, .. }) = &s.solution {
            return Err(ApiError::problem(
                409,
                "solving",
                "A solve is running",
                format!("operation {operation} is solving this session"),
            ));
        }
        if s.views.len() < 3 {
            return Err(ApiError::problem(
                409,
                "too-few-views",
                "Too few views",
                format!("{} views: a calibration needs at least 3 (20 or more, at several axis positions)", s.views.len()),
            ));
        }
        let request = request_of(s, &st);
        let views: Vec<u32> = s.views.iter().map(|v| v.index).collect();
        let session = id.clone();
        let done = sessions.clone();
        let solving = views.clone();
        let op = acq.start_job(OperationKind::Calibrate, move || {
            let r = calibrate(&request, std::path::Path::new("."));
            let outcome = match &r {
                Ok(_) => Ok(()),
                Err(e) => Err((e.detail.clone(), "calibration".to_string())),
            };
            // The session may have been deleted meanwhile: then there is nothing to record.
            let _ = done.with(&session, |s| {
                if s.solution.as_ref().is_some_and(|x| matches!(x, Solution::Running { views, .. } if *views == solving)) {
                    let operation = s.solution.as_ref().map_or(0, Solution::operation);
                    s.solution = Some(match r {
                        Ok(result) => Solution::Solved { operation, views: solving, result: Box::new(result) },
                        Err(e) => Solution::Failed { operation, views: solving, error: e.detail, field: e.field },
                    });
                }
                Ok(())
            });
            outcome
        });
        s.solution = Some(Solution::Running { operation: op, views });
        Ok(op)
    })?;
    let url = format!("/v1/operations/{op}");
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, url.clone())],
        Json(SolveAccepted {
            id: op,
            url,
            session: id,
        }),
    )
        .into_response())
}

/// `POST /v1/calibration/sessions/{id}/apply`: writes the solved profile to
/// `<storage>/calibrations/<session>.json` and runs the optics on it from now on. Refused
/// without a solution of the session's current views, and while a sweep runs.
pub async fn apply(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Applied>, ApiError> {
    let result = st.calibrations.with(&id, |s| {
        let current: Vec<u32> = s.views.iter().map(|v| v.index).collect();
        match &s.solution {
            Some(Solution::Solved { views, result, .. }) if *views == current => Ok(result.clone()),
            Some(Solution::Solved { .. }) => Err(ApiError::problem(
                409,
                "solution-stale",
                "The views changed since the solve",
                "views were captured or dropped after the last solve: solve again",
            )),
            Some(Solution::Running { operation, .. }) => Err(ApiError::problem(
                409,
                "solving",
                "A solve is running",
                format!("wait for operation {operation}"),
            )),
            _ => Err(ApiError::problem(
                409,
                "not-solved",
                "The session has no solution",
                "POST .../solve first (and wait for its operation to succeed)",
            )),
        }
    })?;
    let (lens, sensor) = st.acq.nominal();
    let text = serde_json::to_string_pretty(&result)
        .map_err(|e| ApiError::internal("Writing the profile", e))?
        + "\n";
    let profile = Profile::parse(&text)?;
    let rig = profile.rig_optics(&lens, &sensor)?;
    let dir = st.acq.store().root().join(CALIBRATIONS_DIR);
    let path = dir.join(format!("{id}.json"));
    if let Some(sweep) = st.acq.running_sweeps().into_iter().next() {
        return Err(motion_busy(&MotionBusy::Sweep(sweep)));
    }
    let file = path.clone();
    blocking("Writing the profile", move || {
        std::fs::create_dir_all(&dir)?;
        write_atomic(&file, text.as_bytes())
    })
    .await?
    .map_err(|e| ApiError::internal("Writing the profile", e))?;
    let active = ActiveCalibration {
        path: path.clone(),
        profile,
        rig,
    };
    let info = active.info();
    st.acq
        .activate_calibration(active)
        .map_err(|e| motion_busy(&e))?;
    tracing::info!(profile = %path.display(), "calibration applied");
    let shown = path.display().to_string();
    st.calibrations
        .with(&id, |s| {
            s.applied = Some(shown.clone());
            Ok(())
        })
        .ok();
    Ok(Json(Applied {
        path: shown,
        calibration: info,
    }))
}
