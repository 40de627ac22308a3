//! Focus solvers: the pose that puts the plane of sharp focus on a requested object plane
//! (OPTICS.md "Focus", "Redundant axes").
//!
//! * Solve A (sensor tilt, swing and distance; lens fixed) and Solve B (lens tilt, swing and
//!   sensor distance; sensor orientation fixed) are closed forms (B with a Newton step for a pivot
//!   away from H).
//! * Every other axis set goes through a prioritized Gauss-Newton solve: first the plane (three
//!   degrees of freedom), then, in what is left, framing (the plane's reference point lands on the
//!   chosen pixel), then least motion from the current pose. Soft limits are enforced by fixing
//!   an axis at its bound once a step would cross it (an active set).
//!
//! A plane that the axes cannot reach is not an error: the best pose comes back with its residual
//! and `reachable = false`.

use super::frames::{angles_of_direction, axis_direction};
use super::imaging::Imaging;
use super::lens::Lens;
use super::plane::Plane;
use super::pose::{Axis, AxisSet, Limits, Pose, MAX_ROTATION_RAD};
use nalgebra::{DMatrix, DVector, Vector2, Vector3};
use serde::Serialize;

/// A pose counts as reaching the plane when no reference point is further than this from the
/// plane of sharp focus (object side).
pub const REACHABLE_TOLERANCE_MM: f64 = 1e-6;

/// What the solver should focus on.
#[derive(Debug, Clone, Copy)]
pub struct FocusTarget {
    /// The requested plane of sharp focus ({C}).
    pub plane: Plane,
    /// The point of the plane that framing puts on `framing_mm` (usually the volume centre).
    pub center: Vector3<f64>,
    /// Half-size of the patch of the plane whose points are checked (mm); the residual is the
    /// worst distance of that patch's corners from the solved plane of focus.
    pub half_extent_mm: f64,
    /// Where in {I} (mm) the centre should image; `None`: no framing objective.
    pub framing_mm: Option<Vector2<f64>>,
}

impl FocusTarget {
    /// A target on `plane` around the foot of the perpendicular from `near`, with a patch size
    /// that scales with distance.
    pub fn on_plane(plane: Plane, near: &Vector3<f64>) -> FocusTarget {
        let center = plane.project(near);
        FocusTarget {
            plane,
            center,
            half_extent_mm: (0.1 * center.norm()).max(10.0),
            framing_mm: None,
        }
    }

    /// The patch's reference points: the centre and four points around it on the plane.
    fn reference_points(&self) -> [Vector3<f64>; 4] {
        let (u, v) = self.plane.basis();
        let r = self.half_extent_mm;
        let c = self.center;
        [c + u * r, c - u * r, c + v * r, c - v * r]
    }
}

/// Which method produced a solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SolveMethod {
    /// OPTICS.md Solve A (sensor moves).
    ClosedFormSensor,
    /// OPTICS.md Solve B (lens moves).
    ClosedFormLens,
    /// Solve A for every trial lens orientation, the spare lens angles chosen for framing and
    /// least motion.
    SensorFollowsLens,
    /// Solve B for every trial sensor orientation, the spare sensor angles chosen likewise.
    LensFollowsSensor,
    /// Gauss-Newton on the plane for axis sets without that structure (best effort).
    LeastSquares,
    /// Nothing to move, or nothing needed moving.
    Unchanged,
}

#[derive(Debug, Clone)]
pub struct FocusSolution {
    pub pose: Pose,
    /// Worst object-side distance (mm) of the target patch from the solved plane of focus.
    pub residual_mm: f64,
    pub reachable: bool,
    pub method: SolveMethod,
    /// Axes that ended at a soft limit.
    pub at_limit: Vec<Axis>,
    /// Where the target centre images, minus the framing target ({I}, mm), if framing was asked.
    pub framing_error_mm: Option<Vector2<f64>>,
    pub iterations: usize,
}

/// A focus problem: lens, where the axes stand now, which may move and how far.
#[derive(Debug, Clone, Copy)]
pub struct FocusProblem {
    pub lens: Lens,
    pub current: Pose,
    pub axes: AxisSet,
    pub limits: Limits,
    pub target: FocusTarget,
}

/// Limits that the model itself imposes on top of the soft limits: rotations within +-80 deg,
/// and the sensor pivot at least 0.1 mm behind both the lens pivot and the exit pupil and at
/// most [`super::wire::MAX_SENSOR_DISTANCE_MM`] from it (a pose past that is no answer for any
/// rig, and no pose the API accepts back).
fn effective_limits(problem: &FocusProblem) -> Limits {
    let mut lim = problem.limits;
    for axis in Axis::ALL {
        let (lo, hi) = if axis.is_angular() {
            (-MAX_ROTATION_RAD, MAX_ROTATION_RAD)
        } else {
            (
                problem.lens.exit_pupil_mm.max(0.0) + 0.1,
                super::wire::MAX_SENSOR_DISTANCE_MM,
            )
        };
        let (a, b) = lim.get(axis).unwrap_or((lo, hi));
        lim.set(axis, a.max(lo), b.min(hi));
    }
    lim
}

/// Object-side residuals of the target patch against the pose's plane of focus (mm). A pose with
/// no plane of focus gets a large, smooth-ish penalty.
fn plane_residuals(lens: &Lens, pose: &Pose, target: &FocusTarget, out: &mut [f64; 4]) {
    let im = Imaging::new_unchecked(lens, pose);
    match im.plane_of_sharp_focus() {
        Some(posf) => {
            for (o, p) in out.iter_mut().zip(target.reference_points().iter()) {
                *o = posf.signed_distance(p);
            }
        }
        None => *out = [1e9; 4],
    }
}

fn framing_residual(lens: &Lens, pose: &Pose, target: &FocusTarget) -> Option<Vector2<f64>> {
    let goal = target.framing_mm?;
    let im = Imaging::new_unchecked(lens, pose);
    Some(
        im.chief_ray_image(&target.center)
            .map_or(Vector2::new(1e6, 1e6), |p| p - goal),
    )
}

fn finish(
    problem: &FocusProblem,
    pose: Pose,
    method: SolveMethod,
    iterations: usize,
    limits: &Limits,
) -> FocusSolution {
    let mut r = [0.0; 4];
    plane_residuals(&problem.lens, &pose, &problem.target, &mut r);
    let residual_mm = r.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let at_limit = problem
        .axes
        .iter()
        .filter(|&a| {
            limits.get(a).is_some_and(|(lo, hi)| {
                let v = pose.get(a);
                (v - lo).abs() < 1e-12 || (v - hi).abs() < 1e-12
            })
        })
        .collect();
    FocusSolution {
        pose,
        residual_mm,
        reachable: residual_mm <= REACHABLE_TOLERANCE_MM,
        method,
        at_limit,
        framing_error_mm: framing_residual(&problem.lens, &pose, &problem.target),
        iterations,
    }
}

fn within_limits(pose: &Pose, axes: AxisSet, limits: &Limits) -> bool {
    axes.iter().all(|a| limits.contains(a, pose.get(a)))
}

/// Solve A: lens fixed, the sensor takes the orientation and distance of the image plane.
pub fn solve_sensor(lens: &Lens, current: &Pose, plane: &Plane) -> Option<Pose> {
    let im = Imaging::new_unchecked(lens, current);
    let img = im.image_of_plane(plane)?;
    // n_i oriented with n_i(3) > 0 (Plane::new does this); z'_o = offset / n_i(3).
    if img.normal.z <= 1e-12 {
        return None;
    }
    let (bx, by) = angles_of_direction(&img.normal);
    let mut pose = *current;
    pose.sensor_tilt = bx;
    pose.sensor_swing = by;
    pose.sensor_distance_mm = img.offset_mm / img.normal.z;
    Some(pose)
}

/// Solve B: sensor orientation fixed; the lens axis turns in the plane of n_i and n_o by phi,
/// `g(phi) = f sin(theta) + c_o sin(phi) - z_H sin(phi) cos(theta - phi) = 0`, then the sensor
/// distance from Solve A's formula. With z_H = 0 the root is the hinge rule
/// `sin(phi) = -f sin(theta) / c_o`. With the pivot far from H (|z_H| comparable to the object
/// distance) g can have several roots, each a lens pose that focuses the same plane: all are
/// found (bracketed on a 1 degree grid, refined by safeguarded Newton) and the one nearest the
/// current lens angles is taken.
pub fn solve_lens(lens: &Lens, current: &Pose, plane: &Plane) -> Option<Pose> {
    let n_i = axis_direction(current.sensor_tilt, current.sensor_swing);
    let n_o = plane.normal;
    let c_o = plane.offset_mm;
    let f = lens.focal_length_mm;
    let z_h = lens.front_principal_mm();
    let cos_t = n_o.dot(&n_i).clamp(-1.0, 1.0);
    let perp = n_o - n_i * cos_t;
    let sin_t = perp.norm();
    let axes: Vec<Vector3<f64>> = if sin_t < 1e-15 {
        vec![n_i]
    } else {
        let t = perp / sin_t;
        let theta = sin_t.atan2(cos_t);
        let g = |phi: f64| f * sin_t + c_o * phi.sin() - z_h * phi.sin() * (theta - phi).cos();
        let dg = |phi: f64| c_o * phi.cos() - z_h * (theta - 2.0 * phi).cos();
        lens_angle_roots(g, dg, MAX_ROTATION_RAD)
            .into_iter()
            .map(|phi| n_i * phi.cos() + t * phi.sin())
            .collect()
    };
    let mut best: Option<(f64, Pose)> = None;
    for r in axes {
        if r.z <= 0.0 {
            continue;
        }
        let (ax, ay) = angles_of_direction(&r);
        let mut pose = *current;
        pose.lens_tilt = ax;
        pose.lens_swing = ay;
        let im = Imaging::new_unchecked(lens, &pose);
        let Some(img) = im.image_of_plane(plane) else {
            continue;
        };
        if img.normal.z <= 1e-12 {
            continue;
        }
        pose.sensor_distance_mm = img.offset_mm / img.normal.z;
        let motion = (ax - current.lens_tilt).abs() + (ay - current.lens_swing).abs();
        if best.as_ref().is_none_or(|(m, _)| motion < *m) {
            best = Some((motion, pose));
        }
    }
    best.map(|(_, p)| p)
}

/// Every root of `g` in `(-max, max)`: sign changes on a 1 degree grid, each refined by Newton
/// steps kept inside its bracket (bisection when a step would leave it).
fn lens_angle_roots(g: impl Fn(f64) -> f64, dg: impl Fn(f64) -> f64, max: f64) -> Vec<f64> {
    let n = (2.0 * max.to_degrees()).ceil() as usize;
    let step = 2.0 * max / n as f64;
    let mut roots = Vec::new();
    let mut a = -max;
    let mut ga = g(a);
    for k in 1..=n {
        let b = -max + step * k as f64;
        let gb = g(b);
        if ga == 0.0 {
            roots.push(a);
        } else if ga.signum() != gb.signum() {
            let (mut lo, mut hi, mut glo) = (a, b, ga);
            let mut x = 0.5 * (lo + hi);
            for _ in 0..100 {
                let gx = g(x);
                if gx == 0.0 {
                    break;
                }
                if gx.signum() == glo.signum() {
                    lo = x;
                    glo = gx;
                } else {
                    hi = x;
                }
                let d = dg(x);
                let newton = x - gx / d;
                let next = if d != 0.0 && newton > lo && newton < hi {
                    newton
                } else {
                    0.5 * (lo + hi)
                };
                if (next - x).abs() < 1e-16 {
                    x = next;
                    break;
                }
                x = next;
            }
            roots.push(x);
        }
        a = b;
        ga = gb;
    }
    roots
}

const SENSOR_AXES: [Axis; 3] = [Axis::SensorTilt, Axis::SensorSwing, Axis::SensorDistance];
const LENS_AXES: [Axis; 3] = [Axis::LensTilt, Axis::LensSwing, Axis::SensorDistance];

/// Solves a focus problem (see the module docs for the strategy).
pub fn solve_focus(problem: &FocusProblem) -> FocusSolution {
    let limits = effective_limits(problem);
    let axes = problem.axes;
    if axes.is_empty() {
        return finish(problem, problem.current, SolveMethod::Unchanged, 0, &limits);
    }
    let wants_framing = problem.target.framing_mm.is_some();
    let exactly = |set: &[Axis]| axes.len() == set.len() && set.iter().all(|a| axes.contains(*a));
    // Closed forms answer when they fit the axis set exactly (no spare freedom to spend on
    // framing) and stay inside the limits.
    let closed = if exactly(&SENSOR_AXES) {
        solve_sensor(&problem.lens, &problem.current, &problem.target.plane)
            .map(|p| (p, SolveMethod::ClosedFormSensor))
    } else if exactly(&LENS_AXES) && !wants_framing {
        solve_lens(&problem.lens, &problem.current, &problem.target.plane)
            .map(|p| (p, SolveMethod::ClosedFormLens))
    } else {
        None
    };
    if let Some((pose, method)) = closed {
        if within_limits(&pose, axes, &limits) && pose.validate().is_ok() {
            let sol = finish(problem, pose, method, 0, &limits);
            if sol.reachable {
                return sol;
            }
        }
    }
    if let Some((pose, iterations, method)) = manifold_solve(problem, &limits) {
        if within_limits(&pose, axes, &limits) && pose.validate().is_ok() {
            let sol = finish(problem, pose, method, iterations, &limits);
            if sol.reachable {
                return sol;
            }
        }
    }
    // Seeds for the general solve: the current pose, and whatever the closed forms give for the
    // axes that are free.
    let mut seeds = vec![problem.current];
    let lens_free = axes.contains(Axis::LensTilt) || axes.contains(Axis::LensSwing);
    let sensor_free = axes.contains(Axis::SensorTilt) || axes.contains(Axis::SensorSwing);
    if sensor_free {
        if let Some(p) = solve_sensor(&problem.lens, &problem.current, &problem.target.plane) {
            seeds.push(restrict(&problem.current, &p, axes, &limits));
        }
    }
    if lens_free {
        if let Some(p) = solve_lens(&problem.lens, &problem.current, &problem.target.plane) {
            seeds.push(restrict(&problem.current, &p, axes, &limits));
        }
    }
    let mut best: Option<FocusSolution> = None;
    for seed in seeds {
        let (pose, iterations) = gauss_newton(problem, &seed, &limits);
        let sol = finish(
            problem,
            pose,
            SolveMethod::LeastSquares,
            iterations,
            &limits,
        );
        let better = match &best {
            None => true,
            Some(b) => score(&sol, problem) < score(b, problem),
        };
        if better {
            best = Some(sol);
        }
        let framed = |b: &FocusSolution| b.framing_error_mm.is_none_or(|e| e.norm() < 1e-9);
        if best.as_ref().is_some_and(|b| b.reachable && framed(b)) {
            break;
        }
    }
    best.expect("at least one seed")
}

/// Lexicographic preference: the plane first, then framing, then motion.
fn score(sol: &FocusSolution, problem: &FocusProblem) -> (u8, f64, f64) {
    let framing = sol.framing_error_mm.map_or(0.0, |e| e.norm());
    let motion: f64 = motion_residuals(&sol.pose, &problem.current, problem.axes)
        .iter()
        .map(|v| v * v)
        .sum();
    if sol.reachable {
        (0, framing, motion)
    } else {
        (1, sol.residual_mm, framing)
    }
}

/// `to` on the axes in `axes`, `from` elsewhere, clamped into the limits.
fn restrict(from: &Pose, to: &Pose, axes: AxisSet, limits: &Limits) -> Pose {
    let mut p = *from;
    for a in axes.iter() {
        p.set(a, limits.clamp(a, to.get(a)));
    }
    p
}

/// Motion cost per free axis: degrees for rotations, mm for the distance.
fn motion_residuals(pose: &Pose, current: &Pose, axes: AxisSet) -> Vec<f64> {
    axes.iter()
        .map(|a| a.to_external(pose.get(a) - current.get(a)))
        .collect()
}

/// Sweeps an SVD of the solver's small Jacobians may take: they converge in a few dozen.
const SVD_MAX_ITERATIONS: usize = 500;

/// Pseudo-inverse of `a` (m x d) and an orthonormal basis (d x d') of its null space, from one
/// SVD. Singular values below `1e-9` of the largest count as zero, so that round-off in an
/// already-projected Jacobian is not inverted into a huge step.
fn pinv_and_null(a: &DMatrix<f64>) -> (DMatrix<f64>, DMatrix<f64>) {
    let (m, d) = a.shape();
    // A Jacobian that is not finite has no step to give (and nalgebra's SVD, given no cap on
    // its iterations, never ends on one): no step, nothing fixed.
    let no_step = || (DMatrix::zeros(d, m), DMatrix::identity(d, d));
    if a.iter().any(|v| !v.is_finite()) {
        return no_step();
    }
    // Pad to at least d rows so that the SVD returns a full V.
    let rows = m.max(d);
    let mut padded = DMatrix::zeros(rows, d);
    padded.view_mut((0, 0), (m, d)).copy_from(a);
    let Some(svd) = padded.try_svd(true, true, f64::EPSILON * 5.0, SVD_MAX_ITERATIONS) else {
        return no_step();
    };
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return no_step();
    };
    let sigma = &svd.singular_values;
    let max = sigma.iter().cloned().fold(0.0, f64::max);
    let tol = max * 1e-9;
    let mut pinv = DMatrix::zeros(d, m);
    let mut null_cols = Vec::new();
    for i in 0..sigma.len() {
        let v_i = v_t.row(i).transpose();
        if max > 0.0 && sigma[i] > tol {
            let u_i = u.column(i).rows(0, m).into_owned();
            pinv += &v_i * u_i.transpose() / sigma[i];
        } else {
            null_cols.push(v_i);
        }
    }
    let null = if null_cols.is_empty() {
        DMatrix::zeros(d, 0)
    } else {
        DMatrix::from_columns(&null_cols)
    };
    (pinv, null)
}

/// One task-priority Gauss-Newton step: each task is solved in least squares inside the freedom
/// that the tasks above it leave (Siciliano & Slotine's recursive null-space scheme, with
/// explicit null-space bases).
fn prioritized_step(jacobians: &[DMatrix<f64>], errors: &[DVector<f64>], k: usize) -> DVector<f64> {
    let mut dq = DVector::zeros(k);
    let mut basis = DMatrix::identity(k, k);
    for (j, e) in jacobians.iter().zip(errors) {
        if basis.ncols() == 0 {
            break;
        }
        if j.nrows() == 0 {
            continue;
        }
        let jz = j * &basis;
        let residual = e - j * &dq;
        let (pinv, null) = pinv_and_null(&jz);
        dq += &basis * (pinv * residual);
        basis = &basis * null;
    }
    dq
}

fn norm4(r: &[f64; 4]) -> f64 {
    r.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// All residual tasks at `pose`, in priority order: plane (4), framing (0 or 2), motion (k).
fn tasks(problem: &FocusProblem, pose: &Pose, free: &[Axis]) -> [DVector<f64>; 3] {
    let mut r = [0.0; 4];
    plane_residuals(&problem.lens, pose, &problem.target, &mut r);
    let framing = framing_residual(&problem.lens, pose, &problem.target).map_or_else(
        || DVector::zeros(0),
        |e| DVector::from_row_slice(&[e.x, e.y]),
    );
    let motion = DVector::from_iterator(
        free.len(),
        free.iter()
            .map(|a| a.to_external(pose.get(*a) - problem.current.get(*a))),
    );
    [DVector::from_row_slice(&r), framing, motion]
}

/// Forward-difference Jacobians of the tasks at `pose` (one column per free axis), and the task
/// values there.
fn jacobians(
    problem: &FocusProblem,
    pose: &Pose,
    free: &[Axis],
) -> ([DVector<f64>; 3], [DMatrix<f64>; 3]) {
    let base = tasks(problem, pose, free);
    let k = free.len();
    let mut jac = [
        DMatrix::zeros(base[0].len(), k),
        DMatrix::zeros(base[1].len(), k),
        DMatrix::zeros(base[2].len(), k),
    ];
    for (j, &axis) in free.iter().enumerate() {
        let h = if axis.is_angular() {
            1e-7
        } else {
            1e-7 * pose.sensor_distance_mm.max(1.0)
        };
        let mut p = *pose;
        p.set(axis, pose.get(axis) + h);
        let t = tasks(problem, &p, free);
        for task in 0..3 {
            jac[task].set_column(j, &((&t[task] - &base[task]) / h));
        }
    }
    (base, jac)
}

fn plane_norm(problem: &FocusProblem, pose: &Pose) -> f64 {
    let mut r = [0.0; 4];
    plane_residuals(&problem.lens, pose, &problem.target, &mut r);
    norm4(&r)
}

/// `pose + step * dq` on the free axes, clamped into the limits.
fn stepped(pose: &Pose, free: &[Axis], dq: &DVector<f64>, step: f64, limits: &Limits) -> Pose {
    let mut out = *pose;
    for (j, &axis) in free.iter().enumerate() {
        out.set(axis, limits.clamp(axis, pose.get(axis) + step * dq[j]));
    }
    out
}

/// Restoration: Gauss-Newton on the plane alone (minimum-norm steps, backtracking), which pulls
/// a pose back onto the set of poses that focus the plane. Returns the pose and the iterations
/// used.
fn restore(
    problem: &FocusProblem,
    seed: &Pose,
    free: &[Axis],
    limits: &Limits,
    max_iter: usize,
) -> (Pose, usize) {
    let mut pose = *seed;
    let mut r0 = plane_norm(problem, &pose);
    let mut used = 0;
    for _ in 0..max_iter {
        if r0 < 1e-12 || free.is_empty() {
            break;
        }
        used += 1;
        let (base, jac) = jacobians(problem, &pose, free);
        let dq = prioritized_step(&jac[..1], &[-&base[0]], free.len());
        let mut step = 1.0;
        let mut accepted = None;
        while step >= 1e-4 {
            let candidate = stepped(&pose, free, &dq, step, limits);
            let r = plane_norm(problem, &candidate);
            if r < r0 {
                accepted = Some((candidate, r));
                break;
            }
            step *= 0.5;
        }
        let Some((next, r)) = accepted else { break };
        let progress = r0 - r;
        pose = next;
        r0 = r;
        if progress <= 1e-15 * (1.0 + r0) {
            break;
        }
    }
    (pose, used)
}

/// The general fallback for axis sets without the structure of Solve A or B: Gauss-Newton on the
/// plane alone, minimum-norm steps from the seed (so it stays near the seed in the directions the
/// plane does not fix). Returns the pose and the number of iterations.
fn gauss_newton(problem: &FocusProblem, seed: &Pose, limits: &Limits) -> (Pose, usize) {
    let free: Vec<Axis> = problem.axes.iter().collect();
    restore(problem, seed, &free, limits, 60)
}

/// Solves with the plane exact by construction when the axes contain a full closed-form set:
/// with sensor tilt, swing and distance free, every lens orientation has exactly one sensor pose
/// that focuses the plane (Solve A); with lens tilt, swing and sensor distance free, every
/// sensor orientation has its lens pose (Solve B). The remaining free angles (up to two) are
/// then chosen by Levenberg-Marquardt on framing if it is asked for, else on motion (degrees or
/// mm from the current pose): a problem of at most two unknowns.
fn manifold_solve(problem: &FocusProblem, limits: &Limits) -> Option<(Pose, usize, SolveMethod)> {
    let axes = problem.axes;
    let sensor_full = SENSOR_AXES.iter().all(|a| axes.contains(*a));
    let lens_full = LENS_AXES.iter().all(|a| axes.contains(*a));
    let (params, method): (Vec<Axis>, SolveMethod) = if sensor_full {
        (
            [Axis::LensTilt, Axis::LensSwing]
                .into_iter()
                .filter(|a| axes.contains(*a))
                .collect(),
            SolveMethod::SensorFollowsLens,
        )
    } else if lens_full {
        (
            [Axis::SensorTilt, Axis::SensorSwing]
                .into_iter()
                .filter(|a| axes.contains(*a))
                .collect(),
            SolveMethod::LensFollowsSensor,
        )
    } else {
        return None;
    };
    let plane = problem.target.plane;
    let pose_at = |p: &[f64]| -> Option<Pose> {
        let mut start = problem.current;
        for (axis, v) in params.iter().zip(p) {
            start.set(*axis, *v);
        }
        if sensor_full {
            solve_sensor(&problem.lens, &start, &plane)
        } else {
            solve_lens(&problem.lens, &start, &plane)
        }
    };
    let residual = |pose: &Pose| -> DVector<f64> {
        let framing = framing_residual(&problem.lens, pose, &problem.target);
        let motion = motion_residuals(pose, &problem.current, axes);
        // Framing when it is asked for (with at most two spare angles it takes them all), else
        // least motion: a strict priority, not a weighted compromise.
        match framing {
            Some(e) => DVector::from_row_slice(&[e.x, e.y]),
            None => DVector::from_vec(motion),
        }
    };
    let mut p: Vec<f64> = params.iter().map(|a| problem.current.get(*a)).collect();
    let mut pose = pose_at(&p)?;
    let mut r = residual(&pose);
    let mut iterations = 0;
    let mut lambda = 1e-6;
    for _ in 0..50 {
        if params.is_empty() {
            break;
        }
        iterations += 1;
        let d = params.len();
        let mut jac = DMatrix::zeros(r.len(), d);
        let mut ok = true;
        for j in 0..d {
            let mut q = p.clone();
            q[j] += 1e-7;
            match pose_at(&q) {
                Some(pq) => jac.set_column(j, &((residual(&pq) - &r) / 1e-7)),
                None => ok = false,
            }
        }
        if !ok {
            break;
        }
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * &r;
        let cost = r.norm_squared();
        let mut accepted = None;
        while lambda < 1e10 {
            let mut a = jtj.clone();
            for k in 0..d {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-9);
            }
            let Some(dq) = a.cholesky().map(|c| c.solve(&(-&jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let q: Vec<f64> = p
                .iter()
                .zip(params.iter())
                .enumerate()
                .map(|(k, (v, axis))| limits.clamp(*axis, v + dq[k]))
                .collect();
            if let Some(pq) = pose_at(&q) {
                let rq = residual(&pq);
                if rq.norm_squared() < cost {
                    accepted = Some((q, pq, rq));
                    lambda = (lambda * 0.3).max(1e-12);
                    break;
                }
            }
            lambda *= 4.0;
        }
        let Some((q, pq, rq)) = accepted else { break };
        let moved = q
            .iter()
            .zip(&p)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let gain = (cost - rq.norm_squared()) / cost.max(1e-300);
        p = q;
        pose = pq;
        r = rq;
        if moved < 1e-12 || gain < 1e-14 {
            break;
        }
    }
    Some((pose, iterations, method))
}

#[cfg(test)]
mod hang_tests {
    use super::*;

    #[test]
    fn a_jacobian_of_infinities_ends_the_solve_instead_of_an_endless_svd() {
        // A lens and a plane far outside any rig (what a fuzzer sends): every derivative
        // overflows. nalgebra's SVD, given no cap, never returned on such a matrix.
        let lens = Lens {
            focal_length_mm: 1e308,
            pupil_magnification: 1e16,
            entrance_pupil_mm: -1e-136,
            exit_pupil_mm: 1e-55,
            f_number: 1e307,
        };
        let plane = Plane::new(Vector3::new(-1.5e16, -3.4e38, 5.7e16), -1.0).unwrap();
        let mut current = Pose::fronto_parallel(1e308);
        current.lens_swing = -0.4;
        let problem = FocusProblem {
            lens,
            current,
            axes: AxisSet::of(&[Axis::SensorDistance, Axis::SensorTilt, Axis::LensSwing]),
            limits: Limits::none(),
            target: FocusTarget::on_plane(plane, &Vector3::new(-1.6e16, 5.9e16, 1e-15)),
        };
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(solve_focus(&problem).iterations);
        });
        assert!(
            rx.recv_timeout(std::time::Duration::from_secs(10)).is_ok(),
            "the solver did not return"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lens() -> Lens {
        Lens {
            focal_length_mm: 75.0,
            pupil_magnification: 0.8,
            entrance_pupil_mm: 5.0,
            exit_pupil_mm: -3.0,
            f_number: 4.0,
        }
    }

    fn plane() -> Plane {
        Plane::new(Vector3::new(0.0, 0.4, 1.0), -900.0).unwrap()
    }

    fn problem(axes: &[Axis]) -> FocusProblem {
        let current = Pose::fronto_parallel(85.0);
        FocusProblem {
            lens: lens(),
            current,
            axes: AxisSet::of(axes),
            limits: Limits::none(),
            target: FocusTarget::on_plane(plane(), &Vector3::new(0.0, 0.0, -900.0)),
        }
    }

    fn assert_focuses(sol: &FocusSolution) {
        assert!(sol.reachable, "{sol:?}");
        let im = Imaging::new(&lens(), &sol.pose).unwrap();
        let posf = im.plane_of_sharp_focus().unwrap();
        assert!((posf.normal - plane().normal).norm() < 1e-9, "{:?}", posf);
        assert!((posf.offset_mm - plane().offset_mm).abs() < 1e-6);
    }

    #[test]
    fn closed_form_sensor() {
        let sol = solve_focus(&problem(&SENSOR_AXES));
        assert_eq!(sol.method, SolveMethod::ClosedFormSensor);
        assert_focuses(&sol);
        assert!(sol.pose.lens_tilt == 0.0 && sol.pose.lens_swing == 0.0);
    }

    #[test]
    fn closed_form_lens_with_pivot_away_from_h() {
        let sol = solve_focus(&problem(&LENS_AXES));
        assert_eq!(sol.method, SolveMethod::ClosedFormLens);
        assert_focuses(&sol);
        assert!(sol.pose.sensor_tilt == 0.0);
    }

    #[test]
    fn general_solve_with_four_axes() {
        let sol = solve_focus(&problem(&[
            Axis::LensTilt,
            Axis::SensorTilt,
            Axis::SensorSwing,
            Axis::SensorDistance,
        ]));
        assert_eq!(sol.method, SolveMethod::SensorFollowsLens);
        assert_focuses(&sol);
    }

    #[test]
    fn five_axes_frame_the_centre() {
        let mut p = problem(&Axis::ALL);
        p.target.framing_mm = Some(Vector2::new(0.3, -0.2));
        let sol = solve_focus(&p);
        assert_focuses(&sol);
        let err = sol.framing_error_mm.unwrap();
        assert!(err.norm() < 1e-6, "framing error {err}");
    }

    #[test]
    fn distance_only_is_unreachable_but_best() {
        let sol = solve_focus(&problem(&[Axis::SensorDistance]));
        assert!(!sol.reachable);
        assert!(sol.residual_mm.is_finite() && sol.residual_mm > 1.0);
        // The best distance focuses the target's centre region: moving either way is worse.
        let mut worse = 0;
        for dz in [-0.5, 0.5] {
            let mut pose = sol.pose;
            pose.sensor_distance_mm += dz;
            let mut r = [0.0; 4];
            plane_residuals(&lens(), &pose, &problem(&[]).target, &mut r);
            let n: f64 = r.iter().map(|v| v * v).sum::<f64>().sqrt();
            let mut r0 = [0.0; 4];
            plane_residuals(&lens(), &sol.pose, &problem(&[]).target, &mut r0);
            if n > r0.iter().map(|v| v * v).sum::<f64>().sqrt() {
                worse += 1;
            }
        }
        assert_eq!(worse, 2);
    }

    #[test]
    fn limits_are_respected() {
        let mut p = problem(&SENSOR_AXES);
        p.limits
            .set(Axis::SensorTilt, -1f64.to_radians(), 1f64.to_radians());
        let sol = solve_focus(&p);
        assert!(!sol.reachable);
        assert!(sol.pose.sensor_tilt.abs() <= 1f64.to_radians() + 1e-15);
        assert!(sol.at_limit.contains(&Axis::SensorTilt));
    }
}
