//! The least-squares solves (OPTICS.md "Redundant axes"): the prioritized Gauss-Newton solve
//! with its active set, for axis sets without the structure of a closed form, and the manifold
//! solve that spends the spare angles of a full closed-form set on framing or motion.

use super::closed::{solve_lens, solve_sensor};
use super::{
    framing_residual, motion_residuals, plane_residuals, FocusProblem, SolveMethod, LENS_AXES,
    SENSOR_AXES,
};
use crate::optics::pose::{Axis, Limits, Pose};
use nalgebra::{DMatrix, DVector};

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

/// The tasks at `pose`, in priority order: the plane (4 residuals, mm), framing (0 or 2, mm in
/// {I}) and motion (one per free axis: degrees or mm from the current pose). `lower: false`
/// leaves the last two empty (what restoration needs).
fn tasks(problem: &FocusProblem, pose: &Pose, free: &[Axis], lower: bool) -> [DVector<f64>; 3] {
    let mut r = [0.0; 4];
    plane_residuals(&problem.lens, pose, &problem.target, &mut r);
    if !lower {
        return [
            DVector::from_row_slice(&r),
            DVector::zeros(0),
            DVector::zeros(0),
        ];
    }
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
/// values there; only the plane's unless `lower`.
fn jacobians(
    problem: &FocusProblem,
    pose: &Pose,
    free: &[Axis],
    lower: bool,
) -> ([DVector<f64>; 3], [DMatrix<f64>; 3]) {
    let base = tasks(problem, pose, free, lower);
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
        let t = tasks(problem, &p, free, lower);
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
/// a pose back onto the set of poses that focus the plane, moving as little as it can (so the
/// framing and motion a step has just bought are kept to first order). Returns the pose and the
/// iterations used.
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
        let (base, jac) = jacobians(problem, &pose, free, false);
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

/// The plane counts as solved below this norm of its residuals (mm): restoration stops there,
/// and a step for framing or motion may not leave the plane worse than this (a thousandth of
/// [`super::REACHABLE_TOLERANCE_MM`]).
const PLANE_FLAT_MM: f64 = 1e-9;

/// Where a pose stands in the priority order: the plane's residual, then framing's, then
/// motion's (norms).
#[derive(Debug, Clone, Copy)]
struct Standing {
    plane: f64,
    framing: f64,
    motion: f64,
}

impl Standing {
    fn of(problem: &FocusProblem, pose: &Pose) -> Standing {
        let framing =
            framing_residual(&problem.lens, pose, &problem.target).map_or(0.0, |e| e.norm());
        let motion = motion_residuals(pose, &problem.current, problem.axes)
            .iter()
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt();
        Standing {
            plane: plane_norm(problem, pose),
            framing,
            motion,
        }
    }

    /// Strictly better in the priority order: a lower task counts only while the plane is
    /// solved (and stays so), and motion only while framing does not get worse.
    fn better_than(&self, other: &Standing) -> bool {
        let solved = PLANE_FLAT_MM.max(other.plane);
        if other.plane > PLANE_FLAT_MM && self.plane < other.plane * (1.0 - 1e-9) {
            return true;
        }
        if self.plane > solved {
            return false;
        }
        let tie = 1e-12 * (1.0 + other.framing);
        self.framing < other.framing - tie
            || (self.framing <= other.framing + tie && self.motion < other.motion * (1.0 - 1e-12))
    }
}

/// Iterations of the prioritized solve.
const PRIORITIZED_ITERATIONS: usize = 60;

/// The general solve for axis sets without the structure of Solve A or B (module docs): a
/// prioritized Gauss-Newton step over the plane, framing and motion (each task in least squares
/// inside the freedom the tasks above it leave), then restoration onto the plane, accepted when
/// it improves the pose in the priority order ([`Standing::better_than`]). Soft limits by an
/// active set: an axis at a bound whose step points outward is fixed there and the step
/// recomputed over the others (it is released as soon as the step points back inside), and a
/// step is cut where it would first cross a bound. Returns the pose and the iterations used.
pub(super) fn gauss_newton(problem: &FocusProblem, seed: &Pose, limits: &Limits) -> (Pose, usize) {
    let axes: Vec<Axis> = problem.axes.iter().collect();
    let (mut pose, mut used) = restore(problem, seed, &axes, limits, PRIORITIZED_ITERATIONS);
    let mut standing = Standing::of(problem, &pose);
    for _ in 0..PRIORITIZED_ITERATIONS {
        let Some((free, dq)) = active_set_step(problem, &pose, &axes, limits) else {
            break;
        };
        used += 1;
        // Cut where the step first crosses a bound: that axis lands on it.
        let mut step = free
            .iter()
            .zip(dq.iter())
            .map(|(&a, &d)| room(limits, a, pose.get(a), d))
            .fold(1.0f64, f64::min);
        let mut accepted = None;
        // Backtracking: halving down to a millionth of the (cut) step.
        for _ in 0..20 {
            let trial = stepped(&pose, &free, &dq, step, limits);
            let (candidate, _) = restore(problem, &trial, &axes, limits, 10);
            let s = Standing::of(problem, &candidate);
            if s.better_than(&standing) {
                accepted = Some((candidate, s));
                break;
            }
            step *= 0.5;
        }
        let Some((next, s)) = accepted else { break };
        let moved = axes
            .iter()
            .map(|&a| (next.get(a) - pose.get(a)).abs())
            .fold(0.0, f64::max);
        pose = next;
        standing = s;
        if moved < 1e-13 {
            break;
        }
    }
    (pose, used)
}

/// The fraction of a step `d` from `v` that stays inside the axis's limits (1 if all of it).
fn room(limits: &Limits, axis: Axis, v: f64, d: f64) -> f64 {
    let Some((lo, hi)) = limits.get(axis) else {
        return 1.0;
    };
    if d > 0.0 && v + d > hi {
        ((hi - v) / d).clamp(0.0, 1.0)
    } else if d < 0.0 && v + d < lo {
        ((lo - v) / d).clamp(0.0, 1.0)
    } else {
        1.0
    }
}

/// The prioritized step with the active set: the axes it moves and the step for each; `None`
/// when nothing can move or the step is negligible.
fn active_set_step(
    problem: &FocusProblem,
    pose: &Pose,
    axes: &[Axis],
    limits: &Limits,
) -> Option<(Vec<Axis>, DVector<f64>)> {
    let mut fixed: Vec<Axis> = Vec::new();
    loop {
        let free: Vec<Axis> = axes
            .iter()
            .copied()
            .filter(|a| !fixed.contains(a))
            .collect();
        if free.is_empty() {
            return None;
        }
        let (base, jac) = jacobians(problem, pose, &free, true);
        let errors = [-&base[0], -&base[1], -&base[2]];
        let dq = prioritized_step(&jac, &errors, free.len());
        if dq.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let blocked = free.iter().zip(dq.iter()).find(|(&a, &d)| {
            limits.get(a).is_some_and(|(lo, hi)| {
                let v = pose.get(a);
                (d > 0.0 && v >= hi) || (d < 0.0 && v <= lo)
            })
        });
        match blocked {
            Some((&a, _)) => fixed.push(a),
            None if dq.amax() < 1e-15 => return None,
            None => return Some((free, dq)),
        }
    }
}

/// Solves with the plane exact by construction when the axes contain a full closed-form set:
/// with sensor tilt, swing and distance free, every lens orientation has exactly one sensor pose
/// that focuses the plane (Solve A); with lens tilt, swing and sensor distance free, every
/// sensor orientation has its lens pose (Solve B). The remaining free angles (up to two) are
/// then chosen by Levenberg-Marquardt on framing if it is asked for, else on motion (degrees or
/// mm from the current pose): a problem of at most two unknowns.
pub(super) fn manifold_solve(
    problem: &FocusProblem,
    limits: &Limits,
) -> Option<(Pose, usize, SolveMethod)> {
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
