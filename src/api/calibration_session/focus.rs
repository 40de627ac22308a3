//! `POST /v1/calibration/sessions/{id}/focus`: the view at the board centre's best focus, found
//! by a focal search over the sensor distance (`calibration::best_focus` measures and fits; this
//! moves the sensor, captures and keeps the view in the session).

use super::{
    add_view, board_of, find_board, nothing_moving, room_for_view, standing_pose, still_frame,
    NewView, RigFacts,
};
use crate::acquisition::{Acquisition, Motion, OperationKind};
use crate::api::error::{motion_busy, ApiError};
use crate::api::focus_search::FocusSweep;
use crate::api::json::OptionalJsonBody;
use crate::api::state::AppState;
use crate::calibration::best_focus::{self, Sample};
use crate::calibration::Board;
use crate::hardware::camera::Frame;
use crate::optics::{Axis, Pose};
use axum::extract::{Path, State};
use axum::response::Response;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Frames of the coarse pass of a focal search, at most.
const MAX_FOCUS_FRAMES: f64 = 81.0;

#[derive(Debug, Clone, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FocusViewRequest {
    /// As a capture's: the board has not moved since that placement's views.
    #[serde(default, deserialize_with = "crate::optics::wire::option_u32")]
    #[schemars(range(max = u32::MAX))]
    pub placement: Option<u32>,
    /// How far each side of where the sensor stands the search looks (mm, default 1.5).
    #[serde(default)]
    #[schemars(range(min = 0.01, max = 20.0))]
    pub range_mm: Option<f64>,
    /// The coarse pass's step (mm, default 0.15); the fine pass steps a fifth of it.
    #[serde(default)]
    #[schemars(range(min = 0.005, max = 5.0))]
    pub step_mm: Option<f64>,
}

/// How a view at best focus was found: the focus measure at the board's centre along the
/// sensor distance, and the peak fitted to it.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct FocusSearch {
    /// The window measured: the board centre's image and half its side (px).
    pub window_center_px: [f64; 2],
    pub window_half_px: u32,
    pub coarse: Vec<Sample>,
    pub fine: Vec<Sample>,
    /// The sensor distance the view was taken at (mm, as reported).
    pub peak_mm: f64,
}

fn check_step(
    field: &str,
    v: Option<f64>,
    default: f64,
    min: f64,
    max: f64,
) -> Result<f64, ApiError> {
    let v = v.unwrap_or(default);
    if !(v.is_finite() && (min..=max).contains(&v)) {
        return Err(ApiError::invalid_field(
            field,
            format!("from {min} to {max} mm"),
        ));
    }
    Ok(v)
}

/// `POST /v1/calibration/sessions/{id}/focus`: a view at the board centre's best focus, found
/// by a focal search over the sensor distance about where it stands (coarse, then fine about
/// the sharpest coarse frame), the view taken at the fitted peak (`in_focus`). An operation:
/// it moves the sensor; the other axes stay. Refused before it starts (nothing moved) for what
/// can be checked then; the operation fails, the sensor left where it got to, if the board is
/// not found, the peak lies outside the range, or the stage fails.
pub async fn focus_view(
    State(st): State<AppState>,
    Path(id): Path<String>,
    OptionalJsonBody(req): OptionalJsonBody<FocusViewRequest>,
) -> Result<Response, ApiError> {
    let req = req.unwrap_or_default();
    let range = check_step("range_mm", req.range_mm, 1.5, 0.01, 20.0)?;
    let step = check_step("step_mm", req.step_mm, 0.15, 0.005, 5.0)?;
    if step > range {
        return Err(ApiError::invalid_field(
            "step_mm",
            format!("{step} mm is more than range_mm ({range} mm)"),
        ));
    }
    if (2.0 * range / step).floor() + 1.0 > MAX_FOCUS_FRAMES {
        return Err(ApiError::invalid_field(
            "step_mm",
            format!(
                "{} coarse frames: at most {MAX_FOCUS_FRAMES}",
                (2.0 * range / step).floor() + 1.0
            ),
        ));
    }
    let target = room_for_view(&st.calibrations, &id, req.placement)?;
    let Some((lo, hi)) = st.acq.stage().soft_limits(Axis::SensorDistance) else {
        return Err(ApiError::problem(
            409,
            "no-sensor-distance",
            "The rig has no sensor distance axis",
            "a focal search moves the sensor distance, which this rig cannot",
        ));
    };
    nothing_moving(&st.acq)?;
    let start = standing_pose(&st.acq)?;
    let sessions = st.calibrations.clone();
    let facts = RigFacts::of(&st.acq);
    let session = id.clone();
    let op = st
        .acq
        .start_motion(OperationKind::Focus, move |acq, motion| async move {
            let search = FocusPlan {
                board: board_of(&target),
                sweep: FocusSweep {
                    axis: Axis::SensorDistance,
                    center: start.sensor_distance_mm,
                    range,
                    step,
                    limits: (lo, hi),
                },
            };
            let (frame, pose, corners, found) = search.run(&acq, &motion).await.map_err(|e| {
                let kind = e.kind.rsplit('/').next().unwrap_or("focus").to_string();
                (e.detail, kind)
            })?;
            let new = NewView {
                placement: req.placement,
                in_focus: true,
                pose,
                frame_sequence: frame.sequence,
                focus: Some(found),
            };
            add_view(&sessions, &session, &facts, new, corners)
                .map(|_| ())
                .map_err(|e| (e.detail, "calibration".to_string()))
        })
        .map_err(|e| motion_busy(&e))?;
    Ok(crate::api::targets::accepted(op))
}

/// A focal search's parameters.
struct FocusPlan {
    board: Board,
    sweep: FocusSweep,
}

impl FocusPlan {
    async fn run(
        &self,
        acq: &Acquisition,
        motion: &Motion,
    ) -> Result<(Arc<Frame>, Pose, Vec<Option<[f64; 2]>>, FocusSearch), ApiError> {
        let (first, _) = still_frame(acq).await?;
        let corners = find_board(first, self.board).await?;
        let window = best_focus::window(&self.board, &corners).ok_or_else(|| {
            ApiError::problem(
                422,
                "board-not-found",
                "The board's centre was not found",
                "no corner near the board's centre",
            )
        })?;
        let found = self
            .sweep
            .search(acq, motion, window)
            .await
            .map_err(|(e, _)| e)?;
        let (_, frame, pose) = self.sweep.sample(acq, motion, found.peak, window).await?;
        let corners = find_board(frame.clone(), self.board).await?;
        Ok((
            frame,
            pose,
            corners,
            FocusSearch {
                window_center_px: window.0,
                window_half_px: window.1,
                coarse: found.coarse,
                fine: found.fine,
                peak_mm: pose.sensor_distance_mm,
            },
        ))
    }
}
