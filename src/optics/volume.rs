//! Planning for an iris capture volume (OPTICS.md "The iris capture volume"): the single pose
//! that covers most of a box, how much of it is sharp and at what iris resolution, and the
//! shortest focal and tilt sweeps after which every grid point was sharp in some frame.
//!
//! Sharpness is always decided by the exact blur spot ([`super::blur`]) and the chief-ray image
//! landing on the active area, never by the wedge approximation.

use super::blur::{blur_of_image_point, blur_spot};
use super::imaging::{DefocusMap, Imaging};
use super::lens::Lens;
use super::plane::Plane;
use super::pose::{Axis, AxisSet, Limits, Pose};
use super::sensor::SensorGrid;
use super::solve::{solve_focus, FocusProblem, FocusSolution, FocusTarget};
use nalgebra::{Vector2, Vector3};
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
}

/// How much of the grid one pose images sharply.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Coverage {
    pub points: usize,
    pub sharp: usize,
    pub in_frame: usize,
    pub fraction_sharp: f64,
    /// Pixels across an 11 mm iris (the smaller of its horizontal and vertical extent), over all
    /// grid points that image on the sensor.
    pub iris_px_min: f64,
    pub iris_px_max: f64,
    /// Largest blur diameter among the sharp points (um, sensor side).
    pub max_sharp_blur_um: f64,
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

/// Coverage of `points` by one pose.
pub fn coverage(
    lens: &Lens,
    sensor: &SensorGrid,
    pose: &Pose,
    coc_mm: f64,
    points: &[Vector3<f64>],
) -> Coverage {
    let im = Imaging::new_unchecked(lens, pose);
    let mut c = Coverage {
        points: points.len(),
        sharp: 0,
        in_frame: 0,
        fraction_sharp: 0.0,
        iris_px_min: f64::INFINITY,
        iris_px_max: 0.0,
        max_sharp_blur_um: 0.0,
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
    c.fraction_sharp = if points.is_empty() {
        0.0
    } else {
        c.sharp as f64 / points.len() as f64
    };
    c
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SweepKind {
    /// Sensor distance steps, everything else fixed.
    Focal,
    /// Lens tilt steps, the sensor distance following so that the volume centre stays in focus.
    Tilt,
}

/// A sweep: frames in the order they are to be taken, and what they achieve.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct SweepPlan {
    pub kind: SweepKind,
    pub frames: Vec<Pose>,
    /// Fraction of grid points sharp in at least one frame, checked with the exact blur.
    pub covered_fraction: f64,
    /// Grid points that no frame of the sweep images sharply: no setting of the swept axis
    /// within its limits brings them into focus (or onto the sensor).
    pub uncoverable_points: usize,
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

/// Plans a volume: best single pose, its coverage, and both sweeps.
pub fn plan_volume(p: &VolumeProblem) -> VolumePlan {
    let points = p.volume.grid(p.grid);
    let half_extent = 0.5 * p.volume.size.x.max(p.volume.size.y).max(10.0);
    let mut best: Option<(Plane, FocusSolution, usize)> = None;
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
        let sharp = points
            .iter()
            .filter(|x| is_sharp(&im, &p.sensor, p.coc_mm, x))
            .count();
        let better = match &best {
            None => true,
            // More sharp points wins; on a tie, the plane that was reached (then the first tried,
            // which is the least tilted).
            Some((_, bs, bc)) => sharp > *bc || (sharp == *bc && sol.reachable && !bs.reachable),
        };
        if better {
            best = Some((plane, sol, sharp));
        }
    }
    let best = best.map(|(plane, sol, _)| {
        let cov = coverage(&p.lens, &p.sensor, &sol.pose, p.coc_mm, &points);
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
        };
        let cov = coverage(&p.lens, &p.sensor, &p.current, p.coc_mm, &points);
        let plane = Plane::through(&p.volume.center, &Vector3::z()).expect("unit normal");
        (plane, sol, cov)
    });
    let focal_sweep = p
        .axes
        .contains(Axis::SensorDistance)
        .then(|| focal_sweep(p, &focus.pose, &points));
    let tilt_sweep = (p.axes.contains(Axis::SensorDistance) && p.axes.contains(Axis::LensTilt))
        .then(|| tilt_sweep(p, &focus.pose, &points));
    VolumePlan {
        target_plane,
        focus,
        coverage: cov,
        focal_sweep,
        tilt_sweep,
    }
}

/// Shrinks a sharp interval by a relative hair so that a frame placed on its end is sharp when
/// checked again with the exact blur.
const EDGE_MARGIN: f64 = 1e-7;

/// Minimum number of stabbing values that hit every interval (greedy by right end, optimal for
/// intervals). Returns the values in increasing order.
fn stab(intervals: &mut [(f64, f64)]) -> Vec<f64> {
    intervals.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut out: Vec<f64> = Vec::new();
    for &(lo, hi) in intervals.iter() {
        if out.last().is_none_or(|&last| last < lo) {
            out.push(hi);
        }
    }
    out
}

/// Marks the points that `frame` images sharply; points already marked are not evaluated again.
fn mark_covered(p: &VolumeProblem, frame: &Pose, points: &[Vector3<f64>], covered: &mut [bool]) {
    let im = Imaging::new_unchecked(&p.lens, frame);
    for (x, c) in points.iter().zip(covered.iter_mut()) {
        if !*c {
            *c = is_sharp(&im, &p.sensor, p.coc_mm, x);
        }
    }
}

fn is_sharp(im: &Imaging, sensor: &SensorGrid, coc_mm: f64, x: &Vector3<f64>) -> bool {
    im.chief_ray_image(x)
        .is_some_and(|q| sensor.contains_mm(&q))
        && blur_spot(im, x).is_some_and(|b| b.diameter_mm() <= coc_mm)
}

/// Checks the planned frames with the exact blur, adds a frame at its best setting for any point
/// whose interval was estimated too generously (skipping points an added frame already covers),
/// and orders the frames along the swept axis.
fn finish_sweep(
    p: &VolumeProblem,
    kind: SweepKind,
    mut frames: Vec<Pose>,
    best_for_point: &[Option<Pose>],
    points: &[Vector3<f64>],
) -> SweepPlan {
    let mut covered = vec![false; points.len()];
    for f in &frames {
        mark_covered(p, f, points, &mut covered);
    }
    for i in 0..points.len() {
        if covered[i] {
            continue;
        }
        if let Some(extra) = best_for_point[i] {
            mark_covered(p, &extra, points, &mut covered);
            frames.push(extra);
        }
    }
    let key = |f: &Pose| match kind {
        SweepKind::Focal => f.sensor_distance_mm,
        SweepKind::Tilt => f.lens_tilt,
    };
    frames.sort_by(|a, b| key(a).total_cmp(&key(b)));
    let covered = covered.iter().filter(|c| **c).count();
    let uncoverable = points.len() - covered;
    SweepPlan {
        kind,
        frames,
        covered_fraction: if points.is_empty() {
            0.0
        } else {
            covered as f64 / points.len() as f64
        },
        uncoverable_points: uncoverable,
    }
}

/// Focal sweep: the orientation of `base` fixed, the sensor distance stepped. A parallel shift
/// of the sensor cuts the blur cone of a point at distances proportional to the shift, so the
/// blur is exactly `kappa |z - z0|` and each point's sharp interval of z is closed-form.
fn focal_sweep(p: &VolumeProblem, base: &Pose, points: &[Vector3<f64>]) -> SweepPlan {
    let im = Imaging::new_unchecked(&p.lens, base);
    let n = im.sensor_normal();
    let (zmin, zmax) = p
        .limits
        .get(Axis::SensorDistance)
        .unwrap_or((p.lens.exit_pupil_mm.max(0.0) + 0.1, f64::INFINITY));
    let mut intervals = Vec::with_capacity(points.len());
    let mut best_for_point = Vec::with_capacity(points.len());
    for x in points {
        let Some(xi) = im.conjugate(x) else {
            best_for_point.push(None);
            continue;
        };
        let z0 = n.dot(&xi) / n.z;
        let mut probe = *base;
        probe.sensor_distance_mm = z0 + 1.0;
        let kappa = blur_of_image_point(&Imaging::new_unchecked(&p.lens, &probe), &xi)
            .map_or(f64::NAN, |b| b.diameter_mm());
        let half = p.coc_mm / kappa * (1.0 - EDGE_MARGIN);
        let (lo, hi) = ((z0 - half).max(zmin), (z0 + half).min(zmax));
        if !(half.is_finite() && lo <= hi) {
            best_for_point.push(None);
            continue;
        }
        let mut best = *base;
        best.sensor_distance_mm = z0.clamp(lo, hi);
        // A point that never lands on the sensor cannot be covered.
        let on_sensor = Imaging::new_unchecked(&p.lens, &best)
            .chief_ray_image(x)
            .is_some_and(|q| p.sensor.contains_mm(&q));
        if !on_sensor {
            best_for_point.push(None);
            continue;
        }
        best_for_point.push(Some(best));
        intervals.push((lo, hi));
    }
    let frames = stab(&mut intervals)
        .into_iter()
        .map(|z| {
            let mut f = *base;
            f.sensor_distance_mm = z;
            f
        })
        .collect();
    finish_sweep(p, SweepKind::Focal, frames, &best_for_point, points)
}

/// A fan of planes of focus for a tilt sweep: the lens tilt is stepped and the sensor distance
/// follows so that every plane passes through the fan's pivot point (on a line parallel to x).
/// Every point of space lies on one plane through that line, so a fan pivoted outside the volume
/// sweeps all of it; where the pivot sits decides how steep the planes get and how many frames
/// the fan needs, so [`tilt_sweep`] tries several.
struct TiltFan<'a> {
    p: &'a VolumeProblem,
    base: Pose,
    pivot: Vector3<f64>,
}

impl TiltFan<'_> {
    /// The imaging at lens tilt `alpha`: the sensor distance puts the pivot's conjugate on the
    /// sensor.
    fn imaging(&self, alpha: f64) -> Option<Imaging> {
        let mut pose = self.base;
        pose.lens_tilt = alpha;
        let im = Imaging::new_unchecked(&self.p.lens, &pose);
        let xc = im.conjugate(&self.pivot)?;
        let n = im.sensor_normal();
        let z = n.dot(&xc) / n.z;
        (z > 0.0).then(|| im.with_sensor_distance(z))
    }

    fn pose(&self, alpha: f64) -> Option<Pose> {
        self.imaging(alpha).map(|im| im.pose)
    }

    /// Signed image-side defocus of `x` at lens tilt `alpha`.
    fn defocus(&self, alpha: f64, x: &Vector3<f64>) -> f64 {
        self.imaging(alpha)
            .and_then(|im| Some(im.sensor_plane().signed_distance(&im.conjugate(x)?)))
            .unwrap_or(f64::NAN)
    }

    fn blur(&self, alpha: f64, x: &Vector3<f64>) -> f64 {
        self.imaging(alpha)
            .and_then(|im| blur_spot(&im, x))
            .map_or(f64::INFINITY, |b| b.diameter_mm())
    }
}

/// Number of samples of the lens tilt range used to bracket each point's in-focus tilt.
const TILT_SAMPLES: usize = 31;

/// Default half-range of a tilt sweep when the lens tilt has no soft limits (rad).
const DEFAULT_TILT_RANGE_RAD: f64 = 20.0 * std::f64::consts::PI / 180.0;

/// Where the fan's pivot line may sit: below or above the volume centre by these multiples of
/// the volume's half-height (and at least 10 mm).
const FAN_PIVOT_OFFSETS: [f64; 4] = [-3.0, -8.0, 3.0, 8.0];

/// Tilt sweep: the best of the fans pivoted at [`FAN_PIVOT_OFFSETS`] (full coverage first, then
/// fewest frames).
fn tilt_sweep(p: &VolumeProblem, base: &Pose, points: &[Vector3<f64>]) -> SweepPlan {
    let half_height = (0.5 * p.volume.size.y).max(10.0);
    let mut best: Option<SweepPlan> = None;
    for k in FAN_PIVOT_OFFSETS {
        let fan = TiltFan {
            p,
            base: *base,
            pivot: p.volume.center + Vector3::y() * (k * half_height),
        };
        let plan = fan_sweep(&fan, points);
        let better = best.as_ref().is_none_or(|b| {
            plan.covered_fraction > b.covered_fraction
                || (plan.covered_fraction == b.covered_fraction
                    && plan.frames.len() < b.frames.len())
        });
        if better {
            best = Some(plan);
        }
    }
    best.expect("at least one fan")
}

/// One fan's sweep. Each point's in-focus tilt is bracketed on a grid of tilts and found by
/// regula falsi on its defocus; the ends of its sharp interval by the secant method on the exact
/// blur minus the circle of confusion; then the fewest tilts that stab every interval.
fn fan_sweep(fan: &TiltFan, points: &[Vector3<f64>]) -> SweepPlan {
    let p = fan.p;
    let (amin, amax) = p
        .limits
        .get(Axis::LensTilt)
        .unwrap_or((-DEFAULT_TILT_RANGE_RAD, DEFAULT_TILT_RANGE_RAD));
    let alphas: Vec<f64> = (0..TILT_SAMPLES)
        .map(|k| amin + (amax - amin) * k as f64 / (TILT_SAMPLES - 1) as f64)
        .collect();
    let sampled: Vec<Option<DefocusMap>> = alphas
        .iter()
        .map(|&a| fan.imaging(a).map(|im| im.defocus_map()))
        .collect();
    let mut intervals = Vec::with_capacity(points.len());
    let mut best_for_point = Vec::with_capacity(points.len());
    let mut g = vec![0.0; TILT_SAMPLES];
    for x in points {
        for (gk, s) in g.iter_mut().zip(&sampled) {
            *gk = s.as_ref().map_or(f64::NAN, |map| map.eval(x));
        }
        let root = (0..TILT_SAMPLES - 1)
            .find(|&k| {
                g[k].is_finite() && g[k + 1].is_finite() && g[k].signum() != g[k + 1].signum()
            })
            .map(|k| {
                secant_root(
                    |a| fan.defocus(a, x),
                    alphas[k],
                    alphas[k + 1],
                    g[k],
                    g[k + 1],
                )
            });
        // Without an exact focus in range, the setting of least defocus may still be sharp.
        let alpha0 = root.or_else(|| {
            (0..TILT_SAMPLES)
                .filter(|&k| g[k].is_finite())
                .min_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs()))
                .map(|k| alphas[k])
        });
        let Some(alpha0) = alpha0 else {
            best_for_point.push(None);
            continue;
        };
        let b0 = fan.blur(alpha0, x);
        let best = fan.pose(alpha0);
        let on_sensor = best.is_some_and(|pose| {
            Imaging::new_unchecked(&p.lens, &pose)
                .chief_ray_image(x)
                .is_some_and(|q| p.sensor.contains_mm(&q))
        });
        if !(b0 <= p.coc_mm) || !on_sensor {
            best_for_point.push(None);
            continue;
        }
        best_for_point.push(best);
        // Blur grows about linearly with |alpha - alpha0|: estimate each edge, then refine.
        let h = 1e-5;
        let slope = ((fan.blur(alpha0 + h, x) + fan.blur(alpha0 - h, x)) * 0.5 - b0) / h;
        let c = p.coc_mm * (1.0 - EDGE_MARGIN);
        let edge = |dir: f64| {
            let guess = if slope > 0.0 { (c - b0) / slope } else { h };
            let f = |a: f64| fan.blur(a, x) - c;
            let a1 = alpha0 + dir * guess.max(1e-9);
            let e = secant_root(f, alpha0, a1, b0 - c, f(a1));
            // Stay on the sharp side of the edge.
            let e = if f(e) > 0.0 {
                alpha0 + (e - alpha0) * 0.999
            } else {
                e
            };
            if dir > 0.0 {
                e.min(amax)
            } else {
                e.max(amin)
            }
        };
        let (lo, hi) = (edge(-1.0), edge(1.0));
        intervals.push((lo.min(alpha0), hi.max(alpha0)));
    }
    let frames = stab(&mut intervals)
        .into_iter()
        .filter_map(|a| fan.pose(a))
        .collect();
    finish_sweep(p, SweepKind::Tilt, frames, &best_for_point, points)
}

/// A root of `f` from two starting points with values `fa`, `fb`: the Illinois variant of regula
/// falsi when they bracket a sign change (guaranteed to converge), the secant method otherwise.
/// Returns the best point seen when the function stops being finite.
fn secant_root(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64, mut fa: f64, mut fb: f64) -> f64 {
    // 1e-10 rad of lens tilt is far below any axis resolution; the plan is verified exactly.
    const TOL: f64 = 1e-10;
    let bracketed = fa.signum() != fb.signum();
    let mut side = 0i8;
    for _ in 0..60 {
        if !(fa.is_finite() && fb.is_finite()) || fb == fa {
            break;
        }
        let c = b - fb * (b - a) / (fb - fa);
        let fc = f(c);
        if !fc.is_finite() {
            break;
        }
        if fc == 0.0 || (c - b).abs() <= TOL * (1.0 + c.abs()) {
            return c;
        }
        if bracketed {
            if fc.signum() == fb.signum() {
                b = c;
                fb = fc;
                if side == -1 {
                    fa *= 0.5;
                }
                side = -1;
            } else {
                a = c;
                fa = fc;
                if side == 1 {
                    fb *= 0.5;
                }
                side = 1;
            }
        } else {
            a = b;
            fa = fb;
            b = c;
            fb = fc;
        }
    }
    if fa.abs() < fb.abs() {
        a
    } else {
        b
    }
}
