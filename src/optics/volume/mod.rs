//! Planning for an iris capture volume (OPTICS.md "The iris capture volume"): the single pose
//! that holds most of a box sharp, how much of it and at what iris resolution, and the fewest
//! focal and tilt sweep frames after which every point of the box (not only of a grid) was sharp
//! in some frame.
//!
//! * [`lines`]: lines along z through the box, and the exact interval of each that one frame
//!   holds sharp and in view.
//! * [`family`]: the swept parameter (sensor distance, or lens tilt on a fan of planes) and each
//!   point's exact sharp interval of it.
//! * [`plan`]: the greedy that is optimal for interval stabbing, run on the continuous box.
//! * [`section`]: the part of the box's cross-section a frame sees, whose boundary the planner
//!   samples.
//! * [`measure`]: what a list of frames truly holds, as a volume, with what is left and why.
//!
//! Sharpness is always decided by the exact blur spot ([`super::blur`]) and the chief-ray image
//! landing on the active area, never by the wedge approximation. The grid of samples remains for
//! the iris resolution and as a cross-check.

pub mod family;
pub mod lines;
pub mod measure;
pub mod plan;
pub mod section;

use super::blur::blur_spot;
use super::imaging::{DefocusMap, Imaging};
use super::lens::Lens;
use super::plane::Plane;
use super::pose::{Axis, AxisSet, Limits, Pose};
use super::sensor::SensorGrid;
use super::solve::{solve_focus, FocusProblem, FocusSolution, FocusTarget};
use family::{FocalFamily, SweepFamily, TiltFan};
pub use lines::DepthLine;
use measure::{measure, quick_fraction};
pub use measure::{DepthGap, UncoveredPart, UncoveredReason, VolumeCoverage};
use nalgebra::{Vector2, Vector3};
use plan::{coverability, forecast, frame_for, plan_frames};
use section::Section;
use serde::{Deserialize, Serialize};

/// Nominal adult iris diameter (mm); adults range from 10.2 to 13 mm.
pub const IRIS_DIAMETER_MM: f64 = 11.0;

/// An axis-aligned box in {C}.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureVolume {
    pub center: Vector3<f64>,
    pub size: Vector3<f64>,
}

impl CaptureVolume {
    /// `n[0] x n[1] x n[2]` points spread evenly over the box, corners included (a side with one
    /// point samples its middle).
    pub fn grid(&self, n: [usize; 3]) -> Vec<Vector3<f64>> {
        let coord = |i: usize, count: usize, axis: usize| {
            if count <= 1 {
                self.center[axis]
            } else {
                self.center[axis] + self.size[axis] * (i as f64 / (count - 1) as f64 - 0.5)
            }
        };
        let mut out = Vec::with_capacity(n[0] * n[1] * n[2]);
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    out.push(Vector3::new(
                        coord(i, n[0], 0),
                        coord(j, n[1], 1),
                        coord(k, n[2], 2),
                    ));
                }
            }
        }
        out
    }
}

/// Everything a volume plan needs.
#[derive(Debug, Clone)]
pub struct VolumeProblem {
    pub lens: Lens,
    pub sensor: SensorGrid,
    pub current: Pose,
    pub volume: CaptureVolume,
    /// Circle of confusion on the sensor (mm).
    pub coc_mm: f64,
    pub axes: AxisSet,
    pub limits: Limits,
    pub grid: [usize; 3],
    /// Where the volume centre should image ({I}, mm).
    pub framing_mm: Vector2<f64>,
    /// Margin of each depth of field kept for subjects that move between frames, as a fraction
    /// in [0, 1): every point is planned to lie in the central `1 - overlap` of some frame's
    /// depth of field.
    pub overlap: f64,
}

/// How much of the box one pose holds sharp: as a volume ([`VolumeCoverage`]), and on the grid
/// of samples, which also gives the iris resolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Coverage {
    /// Grid samples (the request's `grid`), those sharp, those imaged on the active area.
    pub points: usize,
    pub sharp: usize,
    pub in_frame: usize,
    /// Pixels across an 11 mm iris (the smaller of its horizontal and vertical extent), over all
    /// grid points that image on the sensor.
    pub iris_px_min: f64,
    pub iris_px_max: f64,
    /// Largest blur diameter among the sharp grid points (um, sensor side).
    pub max_sharp_blur_um: f64,
    #[serde(flatten)]
    pub volume: VolumeCoverage,
}

/// Per-point verdict of one pose.
#[derive(Debug, Clone, Copy)]
struct PointState {
    sharp: bool,
    in_frame: bool,
    iris_px: f64,
    blur_mm: f64,
}

fn evaluate_point(im: &Imaging, sensor: &SensorGrid, coc_mm: f64, x: &Vector3<f64>) -> PointState {
    let image = im.chief_ray_image(x);
    let in_frame = image.is_some_and(|p| sensor.contains_mm(&p));
    let blur_mm = blur_spot(im, x).map_or(f64::INFINITY, |b| b.diameter_mm());
    let r = 0.5 * IRIS_DIAMETER_MM;
    let extent =
        |d: Vector3<f64>| match (im.chief_ray_image(&(x + d)), im.chief_ray_image(&(x - d))) {
            (Some(a), Some(b)) => (a - b).norm() / sensor.pitch_mm(),
            _ => 0.0,
        };
    let iris_px = extent(Vector3::x() * r).min(extent(Vector3::y() * r));
    PointState {
        sharp: in_frame && blur_mm <= coc_mm,
        in_frame,
        iris_px,
        blur_mm,
    }
}

/// One grid sample's verdict under one pose, for a picture of the coverage (the operator's page
/// draws these as a heat map).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CoverageSample {
    /// The sample point ({C}, mm).
    pub at_mm: [f64; 3],
    /// Held sharp: in frame, and its blur within the circle.
    pub sharp: bool,
    /// Its chief ray lands on the active area.
    pub in_frame: bool,
    /// Pixels across an 11 mm iris there (0 when it does not image).
    pub iris_px: f64,
    /// Its blur diameter on the sensor (um); null when it has none (no conjugate).
    pub blur_um: Option<f64>,
}

/// Each of `points`' verdict under one pose ([`coverage`] counts the same verdicts).
pub fn coverage_samples(
    lens: &Lens,
    sensor: &SensorGrid,
    pose: &Pose,
    coc_mm: f64,
    points: &[Vector3<f64>],
) -> Vec<CoverageSample> {
    let im = Imaging::new_unchecked(lens, pose);
    points
        .iter()
        .map(|x| {
            let s = evaluate_point(&im, sensor, coc_mm, x);
            CoverageSample {
                at_mm: [x.x, x.y, x.z],
                sharp: s.sharp,
                in_frame: s.in_frame,
                iris_px: if s.iris_px.is_finite() {
                    s.iris_px
                } else {
                    0.0
                },
                blur_um: s.blur_mm.is_finite().then_some(s.blur_mm * 1e3),
            }
        })
        .collect()
}

/// Coverage of the box by one pose: the volume measured line by line, and the grid `points`.
pub fn coverage(
    lens: &Lens,
    sensor: &SensorGrid,
    pose: &Pose,
    coc_mm: f64,
    volume: &CaptureVolume,
    points: &[Vector3<f64>],
) -> Coverage {
    let im = Imaging::new_unchecked(lens, pose);
    let why = |x: &Vector3<f64>| {
        if im
            .chief_ray_image(x)
            .is_some_and(|p| sensor.contains_mm(&p))
        {
            UncoveredReason::OutsideDepthOfField
        } else {
            UncoveredReason::OutsideFieldOfView
        }
    };
    let mut c = Coverage {
        points: points.len(),
        sharp: 0,
        in_frame: 0,
        iris_px_min: f64::INFINITY,
        iris_px_max: 0.0,
        max_sharp_blur_um: 0.0,
        volume: measure(&[im], sensor, coc_mm, volume, &why).coverage,
    };
    for x in points {
        let s = evaluate_point(&im, sensor, coc_mm, x);
        if s.in_frame {
            c.in_frame += 1;
            c.iris_px_min = c.iris_px_min.min(s.iris_px);
            c.iris_px_max = c.iris_px_max.max(s.iris_px);
        }
        if s.sharp {
            c.sharp += 1;
            c.max_sharp_blur_um = c.max_sharp_blur_um.max(s.blur_mm * 1e3);
        }
    }
    if c.in_frame == 0 {
        c.iris_px_min = 0.0;
    }
    c
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SweepKind {
    /// Sensor distance steps, everything else fixed.
    Focal,
    /// Lens tilt steps, the sensor distance following so that every plane of focus passes
    /// through one pivot line outside the volume.
    Tilt,
}

/// What a planned sweep achieves, and against what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepFigures {
    /// What the frames hold sharp, measured on the continuous box with the exact blur:
    /// `covered_fraction` is a fraction of the volume, not of grid samples.
    #[serde(flatten)]
    pub coverage: VolumeCoverage,
    /// The overlap the plan was made for: each point is planned to sit inside the central
    /// `1 - overlap` of some frame's depth of field, so consecutive depths of field overlap by that
    /// fraction (`min_overlap` is what the frames achieve).
    pub overlap: f64,
    /// No sweep of this kind covers the volume with fewer frames (to first order in the change of
    /// the depth of field across a frame): `dof_integral` rounded up. For a tilt sweep, among the
    /// sweeps of the plan's fan.
    pub lower_bound_frames: usize,
    /// The integral of dt / w(t) over the swept parameter, w the narrowest sharp interval of the
    /// points focused at t: for a focal sweep, the integral of dz / DOF(z) along the line of
    /// thinnest depth of field.
    pub dof_integral: f64,
    /// The line (x, y) of {C} (mm) whose depth of field set most steps between frames.
    pub binding_line_mm: Option<[f64; 2]>,
    /// Tilt sweeps: a point of the line (parallel to x) the planes of focus pivot on ({C}, mm).
    pub fan_pivot_mm: Option<[f64; 3]>,
    /// Grid samples that no frame holds sharp (a cross-check at points the plan was not made
    /// on).
    pub uncoverable_points: usize,
}

/// A sweep: frames in the order they are to be taken, and what they achieve.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct SweepPlan {
    pub kind: SweepKind,
    pub frames: Vec<Pose>,
    #[serde(flatten)]
    pub figures: SweepFigures,
    /// Frames the measurement added where the planner's lines left a gap (0 when the planner's
    /// lines bound the whole box, as they should).
    #[serde(skip)]
    pub frames_added_by_check: usize,
}

/// The whole plan for a volume.
#[derive(Debug, Clone)]
pub struct VolumePlan {
    pub target_plane: Plane,
    pub focus: FocusSolution,
    pub coverage: Coverage,
    pub focal_sweep: Option<SweepPlan>,
    pub tilt_sweep: Option<SweepPlan>,
}

/// The planes through the volume centre that are tried for the single best pose: fronto-parallel,
/// and tilted (about x) or swung (about y) towards the box's diagonals, halfway and fully.
fn candidate_planes(v: &CaptureVolume) -> Vec<Plane> {
    let mut out = Vec::new();
    let tilt_max = v.size.z.atan2(v.size.y.max(1e-9));
    let swing_max = v.size.z.atan2(v.size.x.max(1e-9));
    for frac in [0.0, 0.5, -0.5, 1.0, -1.0] {
        let t: f64 = frac * tilt_max;
        let n = Vector3::new(0.0, -t.sin(), t.cos());
        out.extend(Plane::through(&v.center, &n));
        if frac != 0.0 {
            let s: f64 = frac * swing_max;
            let n = Vector3::new(s.sin(), 0.0, s.cos());
            out.extend(Plane::through(&v.center, &n));
        }
    }
    out
}

/// Plans a volume: best single pose, its coverage, and both sweeps. (Planning the two sweeps on
/// two threads was tried and gained nothing: the tilt sweep is about three quarters of the work.)
pub fn plan_volume(p: &VolumeProblem) -> VolumePlan {
    let points = p.volume.grid(p.grid);
    let mut plan = single_pose_on(p, &points);
    plan.focal_sweep = planned_focal_sweep(p, &plan.focus.pose, &points);
    plan.tilt_sweep = planned_tilt_sweep(p, &plan.focus.pose, &points);
    plan
}

/// The focal sweep when the rig can make one: it needs a sensor-distance axis.
fn planned_focal_sweep(
    p: &VolumeProblem,
    base: &Pose,
    points: &[Vector3<f64>],
) -> Option<SweepPlan> {
    p.axes
        .contains(Axis::SensorDistance)
        .then(|| focal_sweep(p, base, points))
}

/// The tilt sweep when the rig can make one: it needs lens tilt and sensor distance.
fn planned_tilt_sweep(
    p: &VolumeProblem,
    base: &Pose,
    points: &[Vector3<f64>],
) -> Option<SweepPlan> {
    (p.axes.contains(Axis::SensorDistance) && p.axes.contains(Axis::LensTilt))
        .then(|| tilt_sweep(p, base, points))
}

/// The best single pose and its coverage, without sweeps (a quarter of [`plan_volume`]'s work:
/// what a picture that follows a drag can afford on every move).
pub fn plan_single_pose(p: &VolumeProblem) -> VolumePlan {
    single_pose_on(p, &p.volume.grid(p.grid))
}

/// [`plan_single_pose`] with the grid's points already made.
fn single_pose_on(p: &VolumeProblem, points: &[Vector3<f64>]) -> VolumePlan {
    let half_extent = 0.5 * p.volume.size.x.max(p.volume.size.y).max(10.0);
    let mut best: Option<(Plane, FocusSolution, f64)> = None;
    for plane in candidate_planes(&p.volume) {
        let problem = FocusProblem {
            lens: p.lens,
            current: p.current,
            axes: p.axes,
            limits: p.limits,
            target: FocusTarget {
                plane,
                center: p.volume.center,
                half_extent_mm: half_extent,
                framing_mm: Some(p.framing_mm),
            },
        };
        let sol = solve_focus(&problem);
        if Imaging::new(&p.lens, &sol.pose).is_err() {
            continue;
        }
        let im = Imaging::new_unchecked(&p.lens, &sol.pose);
        let held = quick_fraction(&im, &p.sensor, p.coc_mm, &p.volume);
        let better = match &best {
            None => true,
            // More of the volume wins; on a tie, the plane that was reached (then the first
            // tried, which is the least tilted).
            Some((_, bs, bh)) => {
                held > *bh + 1e-9 || ((held - *bh).abs() <= 1e-9 && sol.reachable && !bs.reachable)
            }
        };
        if better {
            best = Some((plane, sol, held));
        }
    }
    let best = best.map(|(plane, sol, _)| {
        let cov = coverage(&p.lens, &p.sensor, &sol.pose, p.coc_mm, &p.volume, points);
        (plane, sol, cov)
    });
    let (target_plane, focus, cov) = best.unwrap_or_else(|| {
        let sol = FocusSolution {
            pose: p.current,
            residual_mm: f64::INFINITY,
            reachable: false,
            method: super::solve::SolveMethod::Unchanged,
            at_limit: Vec::new(),
            framing_error_mm: None,
            iterations: 0,
            outcome: super::solve::FocusOutcome::Failed(
                "no candidate plane through the volume gave a pose".into(),
            ),
        };
        let cov = coverage(&p.lens, &p.sensor, &p.current, p.coc_mm, &p.volume, points);
        let plane = Plane::through(&p.volume.center, &Vector3::z()).expect("unit normal");
        (plane, sol, cov)
    });
    VolumePlan {
        target_plane,
        focus,
        coverage: cov,
        focal_sweep: None,
        tilt_sweep: None,
    }
}

fn is_sharp(im: &Imaging, sensor: &SensorGrid, coc_mm: f64, x: &Vector3<f64>) -> bool {
    im.chief_ray_image(x)
        .is_some_and(|q| sensor.contains_mm(&q))
        && blur_spot(im, x).is_some_and(|b| b.diameter_mm() <= coc_mm)
}

/// The planner works with a circle smaller by this relative hair, so that a frame placed where
/// two zones meet is sharp when measured again with the full circle.
const EDGE_MARGIN: f64 = 1e-7;

/// Lines the planner samples: points along each edge of the section it sees (where sweeps bind)
/// and an interior grid.
const PLANNING_EDGE_POINTS: usize = 7;
const PLANNING_INTERIOR: usize = 3;

/// Times the plan is made again with the lines where its measurement found a gap.
const REPLANS: usize = 2;

/// Why a point of the box is held sharp by no frame of a sweep of `fam`.
fn why_uncovered(
    fam: &dyn SweepFamily,
    sensor: &SensorGrid,
    coc_mm: f64,
    truncated: bool,
    x: &Vector3<f64>,
) -> UncoveredReason {
    match coverability(fam, sensor, coc_mm, x) {
        Err(reason) => reason,
        Ok(()) if truncated => UncoveredReason::FrameLimit,
        Ok(()) => UncoveredReason::BetweenFrames,
    }
}

/// Grid points sharp in no frame. The frame that can hold a point sharp is one of those whose
/// sensor lies nearest its conjugate; the exact blur is asked of the two nearest.
fn grid_unsharp(p: &VolumeProblem, frames: &[Imaging], points: &[Vector3<f64>]) -> usize {
    let maps: Vec<DefocusMap> = frames.iter().map(|im| im.defocus_map()).collect();
    points
        .iter()
        .filter(|x| {
            let mut near = [(f64::INFINITY, usize::MAX); 2];
            for (k, m) in maps.iter().enumerate() {
                let d = m.eval(x).abs();
                if d < near[0].0 {
                    near = [(d, k), near[0]];
                } else if d < near[1].0 {
                    near[1] = (d, k);
                }
            }
            !near
                .iter()
                .filter(|(_, k)| *k != usize::MAX)
                .any(|(_, k)| is_sharp(&frames[*k], &p.sensor, p.coc_mm, x))
        })
        .count()
}

/// The circle the planner plans with: the overlap's margin and [`EDGE_MARGIN`] taken off.
fn planning_coc_mm(p: &VolumeProblem) -> f64 {
    p.coc_mm * (1.0 - p.overlap) * (1.0 - EDGE_MARGIN)
}

/// What the frames of `fam` see of the box's cross-section ([`Section::seen_by`]: the near face
/// through the frame that focuses its centre, the far face likewise); the whole rectangle when
/// that cannot be formed.
fn seen_section(p: &VolumeProblem, fam: &dyn SweepFamily) -> Section {
    let v = &p.volume;
    let face =
        |dz: f64| frame_for(fam, &(v.center + Vector3::z() * dz)).and_then(|t| fam.imaging(t));
    match (face(0.5 * v.size.z), face(-0.5 * v.size.z)) {
        (Some(near), Some(far)) => Section::seen_by(&near, &far, &p.sensor, v),
        _ => None,
    }
    .unwrap_or_else(|| Section::of_box(v))
}

/// Plans `fam` on its lines, measures the plan on the measurement grid, and plans again with the
/// lines where a gap was found (a few times); a gap that survives gets a frame of its own.
fn sweep(
    p: &VolumeProblem,
    fam: &dyn SweepFamily,
    fan_pivot_mm: Option<[f64; 3]>,
    points: &[Vector3<f64>],
) -> SweepPlan {
    let coc = planning_coc_mm(p);
    let mut lines =
        seen_section(p, fam).planning_lines(&p.volume, PLANNING_EDGE_POINTS, PLANNING_INTERIOR);
    let mut planned = plan_frames(fam, &p.sensor, &lines, coc);
    let why =
        |x: &Vector3<f64>, truncated: bool| why_uncovered(fam, &p.sensor, p.coc_mm, truncated, x);
    let measure_params = |params: &[f64], truncated: bool| {
        let frames: Vec<Imaging> = params.iter().filter_map(|&t| fam.imaging(t)).collect();
        let m = measure(&frames, &p.sensor, p.coc_mm, &p.volume, &|x| {
            why(x, truncated)
        });
        (frames, m)
    };
    let (mut frames, mut measured) = measure_params(&planned.params, planned.truncated);
    for _ in 0..REPLANS {
        if measured.between_frames.is_empty() {
            break;
        }
        lines.extend(
            measured
                .between_frames
                .iter()
                .map(|(_, x)| p.volume.line_at(x.x, x.y)),
        );
        planned = plan_frames(fam, &p.sensor, &lines, coc);
        (frames, measured) = measure_params(&planned.params, planned.truncated);
    }
    let mut params = planned.params.clone();
    let mut added = 0;
    if !measured.between_frames.is_empty() {
        params.extend(
            measured
                .between_frames
                .iter()
                .filter_map(|(_, x)| frame_for(fam, x)),
        );
        params.sort_by(f64::total_cmp);
        params.dedup_by(|a, b| (*a - *b).abs() <= 1e-9 * b.abs().max(1.0));
        added = params.len() - planned.params.len();
        (frames, measured) = measure_params(&params, planned.truncated);
    }
    SweepPlan {
        kind: fam.kind(),
        frames: frames.iter().map(|im| im.pose).collect(),
        figures: SweepFigures {
            coverage: measured.coverage,
            overlap: p.overlap,
            lower_bound_frames: planned.lower_bound_frames,
            dof_integral: planned.dof_integral,
            binding_line_mm: planned.binding_line_mm,
            fan_pivot_mm,
            uncoverable_points: grid_unsharp(p, &frames, points),
        },
        frames_added_by_check: added,
    }
}

/// Focal sweep: the orientation of `base` fixed, the sensor distance stepped.
fn focal_sweep(p: &VolumeProblem, base: &Pose, points: &[Vector3<f64>]) -> SweepPlan {
    let range = p.limits.get(Axis::SensorDistance).unwrap_or((
        p.lens.exit_pupil_mm.max(0.0) + 0.1,
        super::wire::MAX_SENSOR_DISTANCE_MM,
    ));
    let fam = FocalFamily::new(&p.lens, base, range);
    sweep(p, &fam, None, points)
}

/// Default half-range of a tilt sweep when the lens tilt has no soft limits (rad).
const DEFAULT_TILT_RANGE_RAD: f64 = 20.0 * std::f64::consts::PI / 180.0;

/// Where the fan's pivot line may sit: below or above the volume centre by these multiples of
/// the volume's half-height (and at least 10 mm). Every point of space lies on one plane through
/// a line, so a fan pivoted outside the volume sweeps all of it; how far out decides how steep
/// its planes get (a near pivot tilts them steeply, which needs large lens tilts and moves the
/// image field the most) and how many frames it needs (a far pivot approaches a focal sweep).
/// Pivots nearer than 8 half-heights were tried and never won: steeper planes need more frames
/// and larger lens tilts.
const FAN_PIVOT_OFFSETS: [f64; 6] = [-8.0, -20.0, -50.0, 8.0, 20.0, 50.0];

/// How far inside what a fan sees its forecast looks.
const FORECAST_INSET: f64 = 0.1;

/// Tilt sweep: among the fans pivoted at [`FAN_PIVOT_OFFSETS`], the one forecast to hold most of
/// the volume with the fewest frames (its envelope bound on the corners and centre of what it
/// sees, [`forecast`]), then planned in full. For its fan the greedy is optimal, so the plan is
/// measured against that fan's bound.
fn tilt_sweep(p: &VolumeProblem, base: &Pose, points: &[Vector3<f64>]) -> SweepPlan {
    let range = p
        .limits
        .get(Axis::LensTilt)
        .unwrap_or((-DEFAULT_TILT_RANGE_RAD, DEFAULT_TILT_RANGE_RAD));
    let half_height = (0.5 * p.volume.size.y).max(10.0);
    let coc = planning_coc_mm(p);
    let mut best: Option<(TiltFan, (f64, f64))> = None;
    for k in FAN_PIVOT_OFFSETS {
        let pivot = p.volume.center + Vector3::y() * (k * half_height);
        let fan = TiltFan::new(&p.lens, base, pivot, range);
        // The corners of what it sees, a little inside (fully in view), and the centre.
        let few = seen_section(p, &fan)
            .shrunk(FORECAST_INSET)
            .planning_lines(&p.volume, 0, 1);
        let (share, bound) = forecast(&fan, &p.sensor, &few, coc);
        let better = best.as_ref().is_none_or(|(_, (s, b))| {
            share > s + 1e-9 || ((share - s).abs() <= 1e-9 && bound < *b)
        });
        if better {
            best = Some((fan, (share, bound)));
        }
    }
    let (fan, _) = best.expect("at least one fan");
    let pivot = fan.pivot.into();
    sweep(p, &fan, Some(pivot), points)
}
