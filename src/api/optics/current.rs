//! `GET /v1/optics/current`: the optics where the axes stand now, in {C} (mm), for a picture:
//! the lens's axis and pupils, the sensor's corners, the plane of sharp focus, its hinge line
//! and the depth of field's near and far planes for a circle of confusion. Everything is the
//! model's (through the active calibration), not a measurement.

use super::{plane_spec, DepthOfFieldResponse};
use crate::api::error::ApiError;
use crate::api::json::QueryParams;
use crate::api::state::AppState;
use crate::optics::wire::{within, MAX_COC_UM, MIN_COC_UM};
use crate::optics::{Axis, AxisLimits, Line, PlaneSpec, Pose};
use axum::extract::State;
use axum::Json;
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CurrentQuery {
    /// Circle of confusion on the sensor for the depth of field (um); default 20.
    #[schemars(range(min = crate::optics::wire::MIN_COC_UM, max = crate::optics::wire::MAX_COC_UM))]
    coc_um: Option<f64>,
}

/// The lens as it stands ({C}, mm).
#[derive(Serialize, schemars::JsonSchema)]
pub struct LensNow {
    /// Unit vector of the lens axis (`R_l e_z`).
    pub axis: [f64; 3],
    pub entrance_pupil_mm: [f64; 3],
    pub exit_pupil_mm: [f64; 3],
    pub entrance_pupil_diameter_mm: f64,
    pub exit_pupil_diameter_mm: f64,
    pub focal_length_mm: f64,
    pub f_number: f64,
}

#[derive(Serialize, schemars::JsonSchema)]
pub struct CurrentOptics {
    /// The axes' measured positions (degrees, mm); null until every axis has reported.
    pub pose: Option<Pose>,
    /// The soft limits of each axis (degrees, mm).
    pub soft_limits: BTreeMap<Axis, AxisLimits>,
    /// The circle of confusion the depth of field is for (um).
    pub coc_um: f64,
    /// Null with `pose`, or where the model refuses the pose.
    pub lens: Option<LensNow>,
    /// The active area's corners ({C}, mm), in order around it.
    pub sensor_corners_mm: Option<[[f64; 3]; 4]>,
    pub plane_of_sharp_focus: Option<PlaneSpec>,
    pub hinge_line: Option<Line>,
    /// Near and far limits about where the plane of sharp focus meets the z axis (or the lens
    /// axis's foot on it).
    pub depth_of_field: Option<DepthOfFieldResponse>,
}

pub async fn current(
    State(st): State<AppState>,
    QueryParams(q): QueryParams<CurrentQuery>,
) -> Result<Json<CurrentOptics>, ApiError> {
    let coc_um = q.coc_um.unwrap_or(20.0);
    within("coc_um", coc_um, MIN_COC_UM, MAX_COC_UM)?;
    let context = super::http::rig_context(&st.acq);
    let pose = context.axes_now;
    let im = pose.and_then(|p| context.optics.imaging_at(&p));
    let sensor = context.optics.sensor;
    let lens = context.optics.lens;
    let plane = im.as_ref().and_then(|im| im.plane_of_sharp_focus());
    let at = plane.as_ref().map(|p| Vector3::from(p.api_spec().point_mm));
    let dof = match (&im, at) {
        (Some(im), Some(at)) => DepthOfFieldResponse::of(im, coc_um * 1e-3, &at),
        _ => None,
    };
    let corners = im.as_ref().map(|im| {
        let (lo, hi) = sensor.active_area_mm();
        let c = |x: f64, y: f64| {
            let p = im.sensor_to_camera(&Vector2::new(x, y));
            [p.x, p.y, p.z]
        };
        [
            c(lo[0], lo[1]),
            c(hi[0], lo[1]),
            c(hi[0], hi[1]),
            c(lo[0], hi[1]),
        ]
    });
    let arr = |v: Vector3<f64>| [v.x, v.y, v.z];
    Ok(Json(CurrentOptics {
        pose,
        soft_limits: context.soft_limits,
        coc_um,
        lens: im.as_ref().map(|im| LensNow {
            axis: arr(im.lens_axis()),
            entrance_pupil_mm: arr(im.entrance_pupil()),
            exit_pupil_mm: arr(im.exit_pupil()),
            entrance_pupil_diameter_mm: lens.entrance_pupil_diameter_mm(),
            exit_pupil_diameter_mm: lens.exit_pupil_diameter_mm(),
            focal_length_mm: lens.focal_length_mm,
            f_number: lens.f_number,
        }),
        sensor_corners_mm: corners,
        plane_of_sharp_focus: plane.as_ref().map(plane_spec),
        hinge_line: im.as_ref().and_then(|im| im.hinge_line()),
        depth_of_field: dof,
    }))
}
