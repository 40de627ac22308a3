//! Stage routes: home, move, stop, emergency stop, clear faults; the operations they start.
//! Everything that can be refused is refused before an operation exists: a target outside the
//! soft limits or not an axis of this rig (422, the field named), motion while a sweep owns it
//! (409). Anyone may stop.

use super::error::{clear_problem, motion_busy, stage_problem, ApiError};
use super::json::{JsonBody, OptionalJsonBody};
use super::state::AppState;
use super::targets::{accepted, AxisTargets, RigAxes};
use crate::acquisition::Operation;
use crate::optics::Axis;
use axum::extract::{Path, State};
use axum::response::Response;
use axum::Json;
use serde::{Deserialize, Serialize};

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HomeRequest {
    /// The axes to home, each once; all of the rig's when absent (or null).
    #[serde(default)]
    #[schemars(length(min = 1, max = 5), extend("uniqueItems" = true))]
    pub axes: Option<Vec<Axis>>,
}

pub async fn home(
    State(st): State<AppState>,
    OptionalJsonBody(req): OptionalJsonBody<HomeRequest>,
) -> Result<Response, ApiError> {
    let rig = st.acq.axes();
    let axes = req.and_then(|r| r.axes).unwrap_or_else(|| rig.clone());
    for (i, a) in axes.iter().enumerate() {
        if !rig.contains(a) {
            return Err(ApiError::invalid_field(
                format!("axes[{i}]"),
                format!("{a} is not an axis of this rig"),
            ));
        }
        if axes[..i].contains(a) {
            return Err(ApiError::invalid_field(
                format!("axes[{i}]"),
                format!("{a} is listed twice"),
            ));
        }
    }
    let id = st.acq.start_home(axes).map_err(|e| motion_busy(&e))?;
    Ok(accepted(id))
}

pub async fn move_to(
    State(st): State<AppState>,
    body: JsonBody<AxisTargets>,
) -> Result<Response, ApiError> {
    // Everything that can be refused is refused now, before an operation exists: a target that
    // is no axis of this rig or outside its soft limits, an axis that must be homed first.
    let targets = body.value.validate(&RigAxes::of(&st.acq), "")?;
    let status = st.acq.stage().status();
    if let Some(a) = status
        .axes
        .iter()
        .find(|a| a.needs_home && targets.targets().iter().any(|(t, _)| *t == a.axis))
    {
        return Err(stage_problem(
            &crate::hardware::stage::StageError::NeedsHome { axis: a.axis },
        ));
    }
    let id = st.acq.start_move(targets).map_err(|e| motion_busy(&e))?;
    Ok(accepted(id))
}

/// What a stop did.
#[derive(Serialize, schemars::JsonSchema)]
pub struct Stopped {
    /// The sweep the stop ended, if one ran.
    pub sweep: Option<String>,
}

fn stopped(st: &AppState) -> Stopped {
    Stopped {
        sweep: st.acq.running_sweeps().into_iter().next(),
    }
}

pub async fn stop(State(st): State<AppState>) -> Result<Json<Stopped>, ApiError> {
    let s = stopped(&st);
    st.acq.stop().await.map_err(|e| stage_problem(&e))?;
    Ok(Json(s))
}

pub async fn emergency_stop(State(st): State<AppState>) -> Json<Stopped> {
    let s = stopped(&st);
    st.acq.emergency_stop();
    Json(s)
}

/// The device's faults after a clear.
#[derive(Serialize, schemars::JsonSchema)]
pub struct Cleared {
    /// Latched fault bits before the clear (1 ESTOP, 2 STALL, 4 LIMIT, 8 HOST_TIMEOUT).
    pub faults_before: u8,
    /// Every axis needs homing after a fault; these do.
    pub needs_home: Vec<Axis>,
}

pub async fn clear_faults(State(st): State<AppState>) -> Result<Json<Cleared>, ApiError> {
    let faults_before = st.acq.stage().status().faults;
    st.acq.clear_faults().await.map_err(|e| clear_problem(&e))?;
    let needs_home = st
        .acq
        .stage()
        .status()
        .axes
        .iter()
        .filter(|a| a.needs_home)
        .map(|a| a.axis)
        .collect();
    Ok(Json(Cleared {
        faults_before,
        needs_home,
    }))
}

pub async fn operation(
    State(st): State<AppState>,
    Path(id): Path<u64>,
) -> Result<Json<Operation>, ApiError> {
    st.acq
        .operation(id)
        .map(Json)
        .ok_or_else(|| ApiError::not_found(format!("operation {id} does not exist")))
}
