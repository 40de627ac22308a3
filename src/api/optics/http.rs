//! `POST /v1/optics/project|focus|volume`: the CLI's computations over HTTP. With
//! `"apply": true`, focus and volume also move the rig to the pose they found (202, under the
//! motion lease, refused while a sweep owns the motion).

use super::rig::RigContext;
use super::{FocusRequest, ProjectRequest, ProjectResponse, VolumeRequest};
use crate::acquisition::{measured_pose, Acquisition};
use crate::api::error::{motion_busy, ApiError};
use crate::api::guard::lease_allows;
use crate::api::json::JsonBody;
use crate::api::state::{blocking, AppState};
use crate::api::targets::{AxisTargets, RigAxes};
use crate::optics::AxisLimits;
use crate::optics::{Axis, Pose};
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::collections::BTreeMap;

/// What a request that leaves the rig to the daemon is answered with: the lens and sensor as
/// calibrated, the axes' measured positions and soft limits, the active calibration.
pub fn rig_context(acq: &Acquisition) -> RigContext {
    let status = acq.stage().status();
    let soft_limits: BTreeMap<Axis, AxisLimits> = status
        .axes
        .iter()
        .filter_map(|a| {
            acq.stage()
                .soft_limits(a.axis)
                .map(|(min, max)| (a.axis, AxisLimits { min, max }))
        })
        .collect();
    let rig = acq.rig();
    RigContext {
        optics: rig.optics,
        axes_now: measured_pose(&status),
        soft_limits,
        calibration: rig.calibration,
    }
}

pub async fn project(body: JsonBody<ProjectRequest>) -> Result<Json<ProjectResponse>, ApiError> {
    let req = body.value;
    let resp = blocking("Projecting", move || super::project(&req)).await??;
    Ok(Json(resp))
}

/// The move to `pose` on this rig's axes (an operation), once the lease and the soft limits
/// allow it: `{id, url}`.
fn apply_pose(st: &AppState, headers: &HeaderMap, pose: &Pose) -> Result<(u64, String), ApiError> {
    lease_allows(st, headers)?;
    let pairs: Vec<(Axis, f64)> = st
        .acq
        .axes()
        .into_iter()
        .map(|a| (a, a.to_external(pose.get(a))))
        .collect();
    let targets = AxisTargets::from_pairs(&pairs).validate(&RigAxes::of(&st.acq), "pose")?;
    let id = st.acq.start_move(targets).map_err(|e| motion_busy(&e))?;
    Ok((id, format!("/v1/operations/{id}")))
}

/// The answer; with `apply`, also the move to `pose` (202, `applied: {id, url}`, and the
/// operation's `Location`).
fn answer_or_apply(
    st: &AppState,
    headers: &HeaderMap,
    resp: &impl Serialize,
    pose: &Pose,
    apply: Apply<'_>,
) -> Result<Response, ApiError> {
    let mut v = serde_json::to_value(resp).map_err(|e| ApiError::internal("Encoding", e))?;
    if !apply.asked {
        return Ok(Json(v).into_response());
    }
    super::unreachable::may_apply(apply.unreachable, apply.best_effort)?;
    let (id, url) = apply_pose(st, headers, pose)?;
    v["applied"] = serde_json::json!({ "id": id, "url": url });
    Ok((StatusCode::ACCEPTED, [(header::LOCATION, url)], Json(v)).into_response())
}

/// What a request said of `apply`, and whether its answer reaches its plane.
struct Apply<'a> {
    asked: bool,
    best_effort: bool,
    unreachable: Option<&'a super::unreachable::UnreachableAnswer>,
}

pub async fn focus(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: JsonBody<FocusRequest>,
) -> Result<Response, ApiError> {
    let req = body.value;
    let (asked, best_effort) = (req.apply, req.best_effort);
    // Off the async workers, as every computation is: however long it runs, the request
    // timeout can answer and the other requests go on.
    let rig = req.lens.is_none().then(|| rig_context(&st.acq));
    let resp = blocking("Solving", move || super::focus_on(&req, rig.as_ref())).await??;
    let apply = Apply {
        asked,
        best_effort,
        unreachable: resp.unreachable.as_ref(),
    };
    answer_or_apply(&st, &headers, &resp, &resp.pose, apply)
}

pub async fn volume(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: JsonBody<VolumeRequest>,
) -> Result<Response, ApiError> {
    let req = body.value;
    let (asked, best_effort) = (req.apply, req.best_effort);
    let rig = req.lens.is_none().then(|| rig_context(&st.acq));
    let resp = blocking("The planner", move || super::volume_on(&req, rig.as_ref())).await??;
    let apply = Apply {
        asked,
        best_effort,
        unreachable: resp.unreachable.as_ref(),
    };
    answer_or_apply(&st, &headers, &resp, &resp.pose, apply)
}
