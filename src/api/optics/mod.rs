//! `optics project | focus | volume`: bodies and handlers shared by the CLI and the REST API
//! ([`http`] serves them). Degrees and mm in every field, frames named: `*_mm` vectors are in
//! {C} unless they say `image` (then {I}, mm) or `px` (pixels). A leaf for the rest of `api`:
//! the sweep planner calls [`volume`] too.

pub mod current;
pub mod http;
pub mod rig;
pub mod unreachable;

use super::error::ApiError;
use crate::optics::dof::depth_of_field;
use crate::optics::solve::SolveMethod;
use crate::optics::volume::{
    coverage_samples, plan_single_pose, CoverageSample, SweepFigures, SweepKind, IRIS_DIAMETER_MM,
};
use crate::optics::{
    plan_volume, solve_focus, Axis, AxisLimits, AxisSet, CaptureVolume, Coverage, FocusProblem,
    FocusTarget, Imaging, InvalidInput, Lens, Limits, Line, Plane, PlaneSpec, Pose, SensorGrid,
    SweepPlan, VolumeProblem,
};
use nalgebra::{Vector2, Vector3};
use rig::{RigAnswer, RigContext};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use unreachable::UnreachableAnswer;

/// Most points one `project` request may carry.
pub const MAX_PROJECT_POINTS: usize = 1_000_000;
/// Most grid points one `volume` request may ask for.
pub const MAX_VOLUME_GRID_POINTS: usize = 64_000;
/// Most grid points along one side (40^3 = [`MAX_VOLUME_GRID_POINTS`], so a grid within it per
/// side is within it whole: the schema can say this, not the product).
pub const MAX_GRID_SIDE: usize = 40;
/// Default grid across (x, y) a volume; along z the default follows the depth of field.
pub const DEFAULT_VOLUME_GRID: [usize; 3] = [9, 9, 9];
/// Most depth samples the default grid takes: what a request's grid may have, so that the
/// default is never refused (41 was, naming a `grid` the user never sent).
pub const MAX_DEFAULT_DEPTH_SAMPLES: usize = MAX_GRID_SIDE;

/// The default grid: 9 x 9 across, and along z at least 9 samples and enough that neighbours are
/// at most half the untilted depth of field apart (`2 N_w c / m_t^2` object side), up to 40. The
/// plans do not rest on it (coverage is measured on the continuous box); it samples the iris
/// resolution and cross-checks the plans at points they were not made on.
fn default_grid(
    lens: &Lens,
    center: &Vector3<f64>,
    size: &Vector3<f64>,
    coc_mm: f64,
) -> [usize; 3] {
    let im = Imaging::new_unchecked(lens, &Pose::fronto_parallel(lens.focal_length_mm));
    let m_t = im.transverse_magnification(center);
    let n_w = im.effective_f_number(center);
    let dof = 2.0 * n_w * coc_mm / (m_t * m_t);
    let depth = if dof.is_finite() && dof > 0.0 {
        ((size.z / (0.5 * dof)).ceil() as usize + 1)
            .clamp(DEFAULT_VOLUME_GRID[2], MAX_DEFAULT_DEPTH_SAMPLES)
    } else {
        DEFAULT_VOLUME_GRID[2]
    };
    [DEFAULT_VOLUME_GRID[0], DEFAULT_VOLUME_GRID[1], depth]
}

#[derive(Debug, Clone, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ProjectRequest {
    pub lens: Lens,
    pub pose: Pose,
    /// World points in {C} (mm).
    #[schemars(length(max = 1_000_000), inner(inner(range(min = -1e7, max = 1e7))))]
    pub points_mm: Vec<[f64; 3]>,
    /// With a sensor, pixel coordinates are reported too.
    #[serde(default)]
    pub sensor: Option<SensorGrid>,
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ProjectResponse {
    /// Chief-ray image points in {I} (mm), seed 000 Eq. 3.27; null where the ray misses.
    pub image_mm: Vec<Option<[f64; 2]>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_px: Option<Vec<Option<[f64; 2]>>>,
    /// Sharp (conjugate) image points in {C} (mm); null on the front focal plane.
    pub conjugate_mm: Vec<Option<[f64; 3]>>,
    /// Null for a point on the front focal plane (its image is at infinity).
    pub transverse_magnification: Vec<Option<f64>>,
    pub effective_f_number: Vec<Option<f64>>,
    /// Blur spot diameter on the sensor (um); null where undefined.
    pub blur_diameter_um: Vec<Option<f64>>,
    pub plane_of_sharp_focus: Option<PlaneSpec>,
    pub hinge_line: Option<Line>,
}

#[derive(Debug, Clone, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FocusRequest {
    /// The lens. Left out (REST only), the daemon's rig answers: its lens and sensor as
    /// calibrated, `pose` (default: where the axes stand now), `limits` (default: the soft
    /// limits) and the answer's `pose` are then axis positions, and the answer's `rig` gives
    /// the optical pose.
    #[serde(default)]
    pub lens: Option<Lens>,
    /// Where the axes stand now; axes not in `axes` keep these values. Required with `lens`.
    #[serde(default)]
    pub pose: Option<Pose>,
    pub plane: PlaneSpec,
    #[schemars(extend("uniqueItems" = true))]
    pub axes: Vec<Axis>,
    /// Soft limits per axis, degrees or mm.
    #[serde(default)]
    #[schemars(extend("propertyNames" = {"enum": ["lens_tilt", "lens_swing", "sensor_tilt", "sensor_swing", "sensor_distance"]}))]
    pub limits: BTreeMap<Axis, AxisLimits>,
    /// With a sensor, `framing_px` (default: the pivot pixel) is where `plane.point_mm` should
    /// image, using spare axes.
    #[serde(default)]
    pub sensor: Option<SensorGrid>,
    #[serde(default)]
    #[schemars(inner(range(min = -1e6, max = 1e6)))]
    pub framing_px: Option<[f64; 2]>,
    /// REST only: also move the rig to the pose (202, the move's operation in `applied`);
    /// refused (409 `unreachable`, nothing moved) when the pose does not reach the plane,
    /// unless `best_effort`.
    #[serde(default)]
    pub apply: bool,
    /// With `apply`: move to the best pose even when it does not reach the plane.
    #[serde(default)]
    pub best_effort: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FocusResponse {
    pub pose: Pose,
    /// Worst distance (mm, object side) of the requested plane's patch from the plane of sharp
    /// focus of `pose`; null when `pose` has no plane of sharp focus to measure against.
    pub residual_mm: Option<f64>,
    pub reachable: bool,
    /// Why not, when `reachable` is false.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unreachable: Option<UnreachableAnswer>,
    pub method: SolveMethod,
    pub at_limit: Vec<Axis>,
    pub plane_of_sharp_focus: Option<PlaneSpec>,
    pub hinge_line: Option<Line>,
    /// J = f / sin(phi) (mm); null when lens and sensor are parallel.
    pub hinge_distance_mm: Option<f64>,
    pub lens_sensor_angle_deg: f64,
    /// Where `plane.point_mm` images minus the framing target ({I}, mm).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub framing_error_mm: Option<[f64; 2]>,
    /// Present when the daemon's rig answered (`lens` left out): `pose` is then axis positions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<RigAnswer>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VolumeSpec {
    /// Centre of the box in {C} (mm), in front of the lens (z < 0).
    #[schemars(
        inner(range(min = -1e7, max = 1e7)),
        extend("prefixItems" = [{"type": "number"}, {"type": "number"}, {"type": "number", "exclusiveMaximum": 0}])
    )]
    pub center_mm: [f64; 3],
    /// Edge lengths along x, y, z of {C} (mm), each >= 0.
    #[schemars(inner(range(min = 0.0, max = 1e7)))]
    pub size_mm: [f64; 3],
}

#[derive(Debug, Clone, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VolumeRequest {
    /// The lens. Left out (REST only), the daemon's rig answers, as for focus: its lens and
    /// sensor as calibrated; `pose`, `limits` and every pose of the answer are axis positions.
    #[serde(default)]
    pub lens: Option<Lens>,
    /// Required with `lens`; default: the rig's.
    #[serde(default)]
    pub sensor: Option<SensorGrid>,
    /// Required with `lens`; default: where the rig's axes stand now.
    #[serde(default)]
    pub pose: Option<Pose>,
    pub volume: VolumeSpec,
    /// Circle of confusion on the sensor (um).
    #[schemars(range(min = crate::optics::wire::MIN_COC_UM, max = crate::optics::wire::MAX_COC_UM))]
    pub coc_um: f64,
    #[schemars(extend("uniqueItems" = true))]
    pub axes: Vec<Axis>,
    #[serde(default)]
    #[schemars(extend("propertyNames" = {"enum": ["lens_tilt", "lens_swing", "sensor_tilt", "sensor_swing", "sensor_distance"]}))]
    pub limits: BTreeMap<Axis, AxisLimits>,
    /// Sample points per side (x, y, z), 1 to 40 each; default 9 x 9 across, along z half a
    /// depth of field apart.
    #[serde(default, deserialize_with = "crate::optics::wire::grid")]
    #[schemars(inner(range(min = 1, max = 40)))]
    pub grid: Option<[usize; 3]>,
    #[serde(default)]
    #[schemars(inner(range(min = -1e6, max = 1e6)))]
    pub framing_px: Option<[f64; 2]>,
    /// Margin of each depth of field kept for a subject that moves between frames, as a
    /// fraction in [0, 0.95] (default 0): every point of the volume is planned to lie in the
    /// central `1 - overlap` of some frame's depth of field, so consecutive frames' depths of
    /// field overlap by that fraction.
    #[serde(default)]
    #[schemars(range(min = 0.0, max = 0.95))]
    pub overlap: Option<f64>,
    /// REST only: also move the rig to the planned single pose (202, the move's operation in
    /// `applied`); refused (409 `unreachable`) when that pose does not reach its plane, unless
    /// `best_effort`.
    #[serde(default)]
    pub apply: bool,
    /// With `apply`: move to the best pose even when it does not reach its plane.
    #[serde(default)]
    pub best_effort: bool,
    /// Plan the focal and tilt sweeps (default true). `false` answers the single pose and its
    /// coverage alone, in about a sixth of the time (`volume_single_pose_20_ms` against
    /// `volume_plan_20_ms` in `scheimd optics bench`): what a picture that follows a drag can
    /// ask on every move. Both sweeps are then null.
    #[serde(default)]
    pub sweeps: Option<bool>,
    /// Also answer every grid sample's verdict under the single pose (`samples`: where it is,
    /// sharp or not, in frame, pixels across an 11 mm iris, blur), for a heat map. Default false.
    #[serde(default)]
    pub samples: bool,
}

/// Largest `overlap` a volume request may ask for: at 0.95 a sweep already has 20 times the
/// frames it needs.
pub const MAX_OVERLAP: f64 = 0.95;

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepFrame {
    pub pose: Pose,
    pub plane_of_sharp_focus: Option<PlaneSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepResponse {
    /// `focal` (sensor distance steps) or `tilt` (lens tilt steps, the sensor distance following
    /// so that the planes of focus pivot on one line outside the volume).
    pub kind: SweepKind,
    pub frame_count: usize,
    pub frames: Vec<SweepFrame>,
    #[serde(flatten)]
    pub figures: SweepFigures,
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DepthOfFieldResponse {
    pub near: Option<PlaneSpec>,
    pub far: Option<PlaneSpec>,
    /// Wedge half-thickness along z at the volume centre, towards and away from the camera (mm).
    pub near_extent_mm: Option<f64>,
    pub far_extent_mm: Option<f64>,
    pub effective_f_number: f64,
}

impl DepthOfFieldResponse {
    /// The wedge of `im` for a circle of `coc_mm`, its extent along z measured at `at` ({C}).
    pub fn of(im: &Imaging, coc_mm: f64, at: &Vector3<f64>) -> Option<DepthOfFieldResponse> {
        depth_of_field(im, coc_mm, at).map(|d| {
            let (near, far) = d.extent_along(at, &Vector3::z());
            DepthOfFieldResponse {
                near: Some(plane_spec(&d.near)),
                far: d.far.as_ref().map(plane_spec),
                near_extent_mm: near.is_finite().then_some(near),
                far_extent_mm: far.is_finite().then_some(far),
                effective_f_number: d.effective_f_number,
            }
        })
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct VolumeResponse {
    pub pose: Pose,
    /// The plane through the volume centre that the chosen pose was solved for.
    pub target_plane: PlaneSpec,
    /// As in the focus answer; null when no candidate pose has a plane of sharp focus.
    pub residual_mm: Option<f64>,
    pub reachable: bool,
    /// Why not, when `reachable` is false.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unreachable: Option<UnreachableAnswer>,
    pub plane_of_sharp_focus: Option<PlaneSpec>,
    pub hinge_line: Option<Line>,
    pub depth_of_field: Option<DepthOfFieldResponse>,
    pub coverage: Coverage,
    pub iris_diameter_mm: f64,
    /// Null when the rig has no sensor-distance axis.
    pub focal_sweep: Option<SweepResponse>,
    /// Null without both a lens-tilt and a sensor-distance axis.
    pub tilt_sweep: Option<SweepResponse>,
    pub shorter_sweep: ShorterSweep,
    /// Present when the daemon's rig answered (`lens` left out): every `pose` is then axis
    /// positions, and this is the optical pose of the answer's `pose`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<RigAnswer>,
    /// With `"samples": true`: each grid sample's verdict under `pose`, x fastest, then y, then
    /// z (the order of `coverage`'s counts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<Vec<CoverageSample>>,
}

/// Which capture the planner prefers: `single_pose` when one pose covers every point, else the
/// sweep with fewer frames that covers the most (`focal`, `tilt`, or `equal` when they tie);
/// `none` when there is no sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ShorterSweep {
    SinglePose,
    Focal,
    Tilt,
    Equal,
    None,
}

/// A number JSON can carry, or null (serde_json would write an infinity as null all the same,
/// where the schema promised a number).
fn finite_or_null(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

fn limits_of(map: &BTreeMap<Axis, AxisLimits>) -> Result<Limits, InvalidInput> {
    Limits::from_external(map.iter().map(|(a, l)| (*a, l)), "limits")
}

fn axes_of(axes: &[Axis]) -> Result<AxisSet, InvalidInput> {
    let mut set = AxisSet::empty();
    for (i, a) in axes.iter().enumerate() {
        if set.contains(*a) {
            return Err(InvalidInput::new(
                format!("axes[{i}]"),
                format!("{a} is listed twice"),
            ));
        }
        set.insert(*a);
    }
    Ok(set)
}

fn check_limits_hold(pose: &Pose, limits: &Limits) -> Result<(), InvalidInput> {
    for a in Axis::ALL {
        if !limits.contains(a, pose.get(a)) {
            return Err(InvalidInput::new(
                format!("pose.{}_{}", a.name(), a.external_unit()),
                format!(
                    "{:.6} {} is outside the soft limits of {a}",
                    a.to_external(pose.get(a)),
                    a.external_unit()
                ),
            ));
        }
    }
    Ok(())
}

/// The API form of a plane ([`Plane::api_spec`]).
pub fn plane_spec(plane: &Plane) -> PlaneSpec {
    plane.api_spec()
}

fn framing_mm(
    sensor: Option<&SensorGrid>,
    framing_px: Option<[f64; 2]>,
) -> Result<Vector2<f64>, InvalidInput> {
    let m = crate::optics::wire::MAX_PIXEL_COORD;
    match (sensor, framing_px) {
        (_, Some([u, v])) if !(u.abs() <= m && v.abs() <= m) => Err(InvalidInput::new(
            "framing_px",
            format!("must be two numbers within +-{m}"),
        )),
        (Some(s), Some(px)) => Ok(s.px_to_mm(&Vector2::from(px))),
        (None, Some(_)) => Err(InvalidInput::new(
            "framing_px",
            "needs a sensor to convert pixels",
        )),
        (_, None) => Ok(Vector2::zeros()),
    }
}

pub fn project(req: &ProjectRequest) -> Result<ProjectResponse, ApiError> {
    let im = Imaging::new(&req.lens, &req.pose)?;
    if let Some(s) = &req.sensor {
        s.validate()?;
    }
    if req.points_mm.len() > MAX_PROJECT_POINTS {
        return Err(InvalidInput::new(
            "points_mm",
            format!(
                "{} points is more than the {MAX_PROJECT_POINTS} allowed",
                req.points_mm.len()
            ),
        )
        .into());
    }
    for (i, p) in req.points_mm.iter().enumerate() {
        crate::optics::wire::point(&format!("points_mm[{i}]"), p)?;
    }
    let projector = im.projector();
    let image: Vec<Option<[f64; 2]>> = req
        .points_mm
        .iter()
        .map(|x| {
            let p = projector.project(x);
            p[0].is_finite().then_some(p)
        })
        .collect();
    let image_px = req.sensor.map(|s| {
        image
            .iter()
            .map(|p| p.map(|p| s.mm_to_px(&Vector2::from(p)).into()))
            .collect()
    });
    let mut conjugate_mm = Vec::with_capacity(req.points_mm.len());
    let mut m_t = Vec::with_capacity(req.points_mm.len());
    let mut n_w = Vec::with_capacity(req.points_mm.len());
    let mut blur = Vec::with_capacity(req.points_mm.len());
    for x in &req.points_mm {
        let x = Vector3::from(*x);
        conjugate_mm.push(im.conjugate(&x).map(Into::into));
        m_t.push(finite_or_null(im.transverse_magnification(&x)));
        n_w.push(finite_or_null(im.effective_f_number(&x)));
        blur.push(crate::optics::blur_spot(&im, &x).map(|b| b.diameter_mm() * 1e3));
    }
    Ok(ProjectResponse {
        image_mm: image,
        image_px,
        conjugate_mm,
        transverse_magnification: m_t,
        effective_f_number: n_w,
        blur_diameter_um: blur,
        plane_of_sharp_focus: im.plane_of_sharp_focus().as_ref().map(plane_spec),
        hinge_line: im.hinge_line(),
    })
}

fn hinge_distance(im: &Imaging) -> Option<f64> {
    let j = im.hinge_distance_mm();
    j.is_finite().then_some(j).filter(|j| *j < 1e12)
}

/// `lens` left out where there is no rig to answer for it.
fn lens_required() -> InvalidInput {
    InvalidInput::new(
        "lens",
        "required (only the daemon's REST API answers for a rig of its own)",
    )
}

fn pose_required() -> InvalidInput {
    InvalidInput::new("pose", "required with lens")
}

/// `focus` on the request's own lens (the CLI).
pub fn focus(req: &FocusRequest) -> Result<FocusResponse, ApiError> {
    focus_on(req, None)
}

/// `focus`, the daemon's rig answering when `lens` is left out ([`rig`]).
pub fn focus_on(req: &FocusRequest, rig: Option<&RigContext>) -> Result<FocusResponse, ApiError> {
    match (req.lens, rig) {
        (Some(lens), _) => {
            let pose = req.pose.ok_or_else(pose_required)?;
            focus_model(req, &lens, &pose, &req.limits, req.sensor.as_ref())
        }
        (None, None) => Err(lens_required().into()),
        (None, Some(rig)) => {
            // The limits as sent are checked as sent (the fields named), before they move.
            limits_of(&req.limits)?;
            let axes = rig.axes_pose(req.pose)?;
            let (optical, limits) = rig.start(&req.axes, &req.limits, &axes);
            // Framing asks for a sensor: the rig's, unless one is sent.
            let sensor = req
                .sensor
                .or(req.framing_px.is_some().then_some(rig.optics.sensor));
            let mut resp = focus_model(req, &rig.optics.lens, &optical, &limits, sensor.as_ref())?;
            let optical = resp.pose;
            resp.pose = rig.axes_for(&optical, "plane")?;
            let at = Vector3::from(req.plane.point_mm);
            resp.rig = Some(rig.answer(optical, &resp.pose, &at));
            Ok(resp)
        }
    }
}

/// The focus solve on a lens at an optical pose, with optical limits.
fn focus_model(
    req: &FocusRequest,
    lens: &Lens,
    pose: &Pose,
    limits: &BTreeMap<Axis, AxisLimits>,
    sensor: Option<&SensorGrid>,
) -> Result<FocusResponse, ApiError> {
    // Validates lens and pose together (the sensor must be behind the exit pupil).
    Imaging::new(lens, pose)?;
    let plane = Plane::from_spec(&req.plane, "plane")?;
    if plane.offset_mm >= 0.0 {
        return Err(InvalidInput::new(
            "plane",
            "must lie in front of the lens (at z < 0 on its normal)",
        )
        .into());
    }
    let axes = axes_of(&req.axes)?;
    let limits = limits_of(limits)?;
    check_limits_hold(pose, &limits)?;
    if let Some(s) = sensor {
        s.validate()?;
    }
    let framing = (sensor.is_some() || req.framing_px.is_some())
        .then(|| framing_mm(sensor, req.framing_px))
        .transpose()?;
    let mut target = FocusTarget::on_plane(plane, &Vector3::from(req.plane.point_mm));
    target.framing_mm = framing;
    let sol = solve_focus(&FocusProblem {
        lens: *lens,
        current: *pose,
        axes,
        limits,
        target,
    });
    let im = Imaging::new_unchecked(lens, &sol.pose);
    Ok(FocusResponse {
        pose: sol.pose,
        residual_mm: finite_or_null(sol.residual_mm),
        reachable: sol.reachable,
        unreachable: UnreachableAnswer::of(&sol.outcome),
        method: sol.method,
        at_limit: sol.at_limit,
        plane_of_sharp_focus: im.plane_of_sharp_focus().as_ref().map(plane_spec),
        hinge_line: im.hinge_line(),
        hinge_distance_mm: hinge_distance(&im),
        lens_sensor_angle_deg: im.lens_sensor_angle().to_degrees(),
        framing_error_mm: sol.framing_error_mm.map(Into::into),
        rig: None,
    })
}

fn sweep_response(lens: &Lens, s: &SweepPlan) -> SweepResponse {
    SweepResponse {
        kind: s.kind,
        frame_count: s.frames.len(),
        frames: s
            .frames
            .iter()
            .map(|p| SweepFrame {
                pose: *p,
                plane_of_sharp_focus: Imaging::new_unchecked(lens, p)
                    .plane_of_sharp_focus()
                    .as_ref()
                    .map(plane_spec),
            })
            .collect(),
        figures: s.figures.clone(),
    }
}

/// Which sweep to prefer: full coverage first, then fewer frames.
fn shorter(single: &Coverage, focal: Option<&SweepPlan>, tilt: Option<&SweepPlan>) -> ShorterSweep {
    if single.volume.uncovered_mm3 <= single.volume.uncovered_tolerance_mm3
        && single.volume.covered_fraction > 0.0
    {
        return ShorterSweep::SinglePose;
    }
    let key = |s: &SweepPlan| {
        (
            -(s.figures.coverage.covered_fraction * 1e9).round() as i64,
            s.frames.len(),
        )
    };
    match (focal, tilt) {
        (Some(f), Some(t)) => match key(f).cmp(&key(t)) {
            std::cmp::Ordering::Less => ShorterSweep::Focal,
            std::cmp::Ordering::Greater => ShorterSweep::Tilt,
            std::cmp::Ordering::Equal => ShorterSweep::Equal,
        },
        (Some(_), None) => ShorterSweep::Focal,
        (None, Some(_)) => ShorterSweep::Tilt,
        (None, None) => ShorterSweep::None,
    }
}

/// `volume` on the request's own lens (the CLI).
pub fn volume(req: &VolumeRequest) -> Result<VolumeResponse, ApiError> {
    volume_on(req, None)
}

/// `volume`, the daemon's rig answering when `lens` is left out ([`rig`]); the sweep planner's
/// way in.
pub fn volume_on(
    req: &VolumeRequest,
    rig: Option<&RigContext>,
) -> Result<VolumeResponse, ApiError> {
    match (req.lens, rig) {
        (Some(lens), _) => {
            let pose = req.pose.ok_or_else(pose_required)?;
            let sensor = req
                .sensor
                .ok_or_else(|| InvalidInput::new("sensor", "required with lens"))?;
            volume_model(req, &lens, &sensor, &pose, &req.limits)
        }
        (None, None) => Err(lens_required().into()),
        (None, Some(rig)) => {
            // The limits as sent are checked as sent (the fields named), before they move.
            limits_of(&req.limits)?;
            let axes = rig.axes_pose(req.pose)?;
            let (optical, limits) = rig.start(&req.axes, &req.limits, &axes);
            let sensor = req.sensor.unwrap_or(rig.optics.sensor);
            let mut resp = volume_model(req, &rig.optics.lens, &sensor, &optical, &limits)?;
            let optical = resp.pose;
            resp.pose = rig.axes_for(&optical, "volume")?;
            let at = Vector3::from(req.volume.center_mm);
            resp.rig = Some(rig.answer(optical, &resp.pose, &at));
            for sweep in [&mut resp.focal_sweep, &mut resp.tilt_sweep]
                .into_iter()
                .flatten()
            {
                for (i, f) in sweep.frames.iter_mut().enumerate() {
                    f.pose = rig.axes_for(&f.pose, &format!("volume (planned frame {i})"))?;
                }
            }
            Ok(resp)
        }
    }
}

/// The planner on a lens and sensor at an optical pose, with optical limits.
fn volume_model(
    req: &VolumeRequest,
    lens: &Lens,
    sensor: &SensorGrid,
    pose: &Pose,
    limits: &BTreeMap<Axis, AxisLimits>,
) -> Result<VolumeResponse, ApiError> {
    Imaging::new(lens, pose)?;
    sensor.validate()?;
    let center = Vector3::from(req.volume.center_mm);
    let size = Vector3::from(req.volume.size_mm);
    crate::optics::wire::point("volume.center_mm", &req.volume.center_mm)?;
    if center.z >= 0.0 {
        return Err(
            InvalidInput::new("volume.center_mm", "must lie in front of the lens (z < 0)").into(),
        );
    }
    if size
        .iter()
        .any(|v| !(*v >= 0.0 && *v <= crate::optics::wire::MAX_COORD_MM))
    {
        return Err(
            InvalidInput::new("volume.size_mm", "must be three numbers from 0 to 1e7 mm").into(),
        );
    }
    if center.z + 0.5 * size.z >= 0.0 {
        return Err(InvalidInput::new(
            "volume.size_mm",
            "the box reaches behind the lens pivot (z >= 0)",
        )
        .into());
    }
    {
        use crate::optics::wire::{within, MAX_COC_UM, MIN_COC_UM};
        within("coc_um", req.coc_um, MIN_COC_UM, MAX_COC_UM)?;
    }
    // Only a grid the request sent is checked (and named): the default is within the caps.
    let grid = match req.grid {
        Some(g) => g,
        None => default_grid(lens, &center, &size, req.coc_um * 1e-3),
    };
    if let Some(i) = grid.iter().position(|&n| n == 0 || n > MAX_GRID_SIDE) {
        return Err(InvalidInput::new(
            format!("grid[{i}]"),
            format!("1 to {MAX_GRID_SIDE} points per side"),
        )
        .into());
    }
    let total = grid.iter().try_fold(1usize, |acc, &n| acc.checked_mul(n));
    if total.is_none_or(|t| t > MAX_VOLUME_GRID_POINTS) {
        return Err(InvalidInput::new(
            "grid",
            format!("more than the {MAX_VOLUME_GRID_POINTS} grid points allowed"),
        )
        .into());
    }
    let axes = axes_of(&req.axes)?;
    let limits = limits_of(limits)?;
    check_limits_hold(pose, &limits)?;
    let framing = framing_mm(Some(sensor), req.framing_px)?;
    let overlap = req.overlap.unwrap_or(0.0);
    if !(0.0..=MAX_OVERLAP).contains(&overlap) {
        return Err(InvalidInput::new(
            "overlap",
            format!("must be in [0, {MAX_OVERLAP}], got {overlap}"),
        )
        .into());
    }
    let problem = VolumeProblem {
        lens: *lens,
        sensor: *sensor,
        current: *pose,
        volume: CaptureVolume { center, size },
        coc_mm: req.coc_um * 1e-3,
        axes,
        limits,
        grid,
        framing_mm: framing,
        overlap,
    };
    let plan = if req.sweeps.unwrap_or(true) {
        plan_volume(&problem)
    } else {
        plan_single_pose(&problem)
    };
    let samples = req.samples.then(|| {
        coverage_samples(
            lens,
            sensor,
            &plan.focus.pose,
            problem.coc_mm,
            &problem.volume.grid(grid),
        )
    });
    let im = Imaging::new_unchecked(lens, &plan.focus.pose);
    let dof = DepthOfFieldResponse::of(&im, problem.coc_mm, &center);
    let shorter_sweep = shorter(
        &plan.coverage,
        plan.focal_sweep.as_ref(),
        plan.tilt_sweep.as_ref(),
    );
    Ok(VolumeResponse {
        pose: plan.focus.pose,
        target_plane: plane_spec(&plan.target_plane),
        residual_mm: finite_or_null(plan.focus.residual_mm),
        reachable: plan.focus.reachable,
        unreachable: UnreachableAnswer::of(&plan.focus.outcome),
        plane_of_sharp_focus: im.plane_of_sharp_focus().as_ref().map(plane_spec),
        hinge_line: im.hinge_line(),
        depth_of_field: dof,
        coverage: plan.coverage,
        iris_diameter_mm: IRIS_DIAMETER_MM,
        shorter_sweep,
        focal_sweep: plan.focal_sweep.as_ref().map(|s| sweep_response(lens, s)),
        tilt_sweep: plan.tilt_sweep.as_ref().map(|s| sweep_response(lens, s)),
        rig: None,
        samples,
    })
}
