//! Focus solvers: the pose that puts the plane of sharp focus on a requested object plane
//! (OPTICS.md "Focus", "Redundant axes").
//!
//! * Solve A (sensor tilt, swing and distance; lens fixed) and Solve B (lens tilt, swing and
//!   sensor distance; sensor orientation fixed) are closed forms (B with a Newton step for a pivot
//!   away from H).
//! * An axis set that holds a full closed-form set and spare angles (say all five axes) keeps
//!   the plane exact by construction and spends the spare angles on framing, else on least
//!   motion ([`least_squares::manifold_solve`]).
//! * Every other axis set goes through a prioritized Gauss-Newton solve
//!   ([`least_squares::gauss_newton`]): first the plane (three degrees of freedom), then, in
//!   what is left, framing (the plane's reference point lands on the chosen pixel), then least
//!   motion from the current pose. Soft limits are enforced by an active set: an axis at a
//!   bound that the step would push past is fixed there and the step recomputed without it.
//!
//! * The sensor distance alone is a class of its own ([`distance`]): in closed form where the
//!   angles fit the plane, else a bracketed search over the whole travel among real conjugates.
//!   Nothing in it depends on where the distance stands.
//!
//! `closed.rs` holds the closed forms, `least_squares.rs` the iterative solves, `distance.rs`
//! the distance-only class.
//!
//! A plane that the axes cannot reach is not an error: the best pose comes back with its
//! residual, `reachable = false` and the reason ([`FocusOutcome`]). The iterative solves are
//! seeded from the closed forms and from starts spread over the travel, never from the current
//! pose alone, so that whether a plane is reached does not depend on where the axes stand.

mod closed;
mod distance;
mod least_squares;

pub use closed::{solve_lens, solve_sensor};
pub use distance::centre_conjugate_distance;
use least_squares::{gauss_newton, manifold_solve};

use super::imaging::Imaging;
use super::lens::Lens;
use super::plane::Plane;
use super::pose::{Axis, AxisSet, Limits, Pose, MAX_ROTATION_RAD};
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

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

/// Which method produced a solution: `closed_form_sensor` (OPTICS.md Solve A, the sensor
/// moves), `closed_form_lens` (Solve B, the lens moves), `sensor_follows_lens` (Solve A for
/// every trial lens orientation, the spare lens angles chosen for framing, else least motion),
/// `lens_follows_sensor` (Solve B for every trial sensor orientation, likewise),
/// `least_squares` (the prioritized Gauss-Newton solve: plane, then framing, then motion, for
/// axis sets without that structure), `sensor_distance` (the distance alone: the centre's
/// conjugate in closed form, else a search over the travel), `unchanged` (nothing to move, or
/// nothing needed moving).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SolveMethod {
    ClosedFormSensor,
    ClosedFormLens,
    SensorFollowsLens,
    LensFollowsSensor,
    LeastSquares,
    SensorDistance,
    Unchanged,
}

/// Why a plane is not reached.
#[derive(Debug, Clone, PartialEq)]
pub enum Unreachable {
    /// Soft limits stop it: these axes end at a limit.
    Limit { axes: Vec<Axis>, detail: String },
    /// The free axes lack the freedom (a distance alone cannot tilt the plane of focus).
    Axes(String),
    /// No pose of this lens focuses the plane (nearer than its front focal plane).
    Geometry(String),
}

/// How a solve ended: the plane reached exactly, not reachable (the best pose, and why), or
/// undecided (a defect: the solver found no pose with a plane of sharp focus to measure).
#[derive(Debug, Clone, PartialEq)]
pub enum FocusOutcome {
    Reached,
    Unreachable(Unreachable),
    Failed(String),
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
    /// Reached, or why not.
    pub outcome: FocusOutcome,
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
    let at_limit: Vec<Axis> = problem
        .axes
        .iter()
        .filter(|&a| {
            limits.get(a).is_some_and(|(lo, hi)| {
                let v = pose.get(a);
                (v - lo).abs() < 1e-12 || (v - hi).abs() < 1e-12
            })
        })
        .collect();
    let reachable = residual_mm <= REACHABLE_TOLERANCE_MM;
    let outcome = if reachable {
        FocusOutcome::Reached
    } else if !residual_mm.is_finite() {
        FocusOutcome::Failed("no pose tried has a plane of sharp focus to measure".into())
    } else if !at_limit.is_empty() {
        let names: Vec<&str> = at_limit.iter().map(|a: &Axis| a.name()).collect();
        FocusOutcome::Unreachable(Unreachable::Limit {
            detail: format!(
                "the best pose has {} at a limit, {residual_mm:.3} mm from the plane",
                names.join(", ")
            ),
            axes: at_limit.clone(),
        })
    } else {
        FocusOutcome::Unreachable(Unreachable::Axes(format!(
            "the free axes cannot put the plane of sharp focus on this plane: the best is \
             {residual_mm:.3} mm from it"
        )))
    };
    FocusSolution {
        pose,
        residual_mm,
        reachable,
        method,
        at_limit,
        framing_error_mm: framing_residual(&problem.lens, &pose, &problem.target),
        iterations,
        outcome,
    }
}

fn within_limits(pose: &Pose, axes: AxisSet, limits: &Limits) -> bool {
    axes.iter().all(|a| limits.contains(a, pose.get(a)))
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
    if exactly(&[Axis::SensorDistance]) {
        let answer = distance::solve_distance(problem, &limits);
        let mut sol = finish(
            problem,
            answer.pose,
            SolveMethod::SensorDistance,
            answer.iterations,
            &limits,
        );
        if let (false, Some(why)) = (sol.reachable, answer.why_not) {
            sol.outcome = FocusOutcome::Unreachable(why);
        }
        return sol;
    }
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
    // Seeds for the general solve: the current pose, whatever the closed forms give for the
    // axes that are free, and starts spread over the travel (each with the distance that
    // focuses the target's centre at its angles, where that is a real image).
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
    seeds.extend(spread_starts(problem, &limits));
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

/// Fractions of each free axis's travel the spread starts stand at.
const SPREAD: [f64; 3] = [0.5, 0.25, 0.75];
/// The spread starts' angles stay within this of zero (rad): the model's own +-80 deg is no
/// travel a rig has, and a start there only costs iterations.
const SPREAD_ANGLE_RAD: f64 = 0.35;

/// Starts for the iterative solve that do not depend on the current pose: each free angle at a
/// fraction of its travel ([`SPREAD`]), the sensor distance (if free) at the real conjugate of
/// the target's centre for those angles, else at the same fraction of its travel.
fn spread_starts(problem: &FocusProblem, limits: &Limits) -> Vec<Pose> {
    SPREAD
        .iter()
        .map(|&t| {
            let mut p = problem.current;
            for a in problem.axes.iter().filter(|a| a.is_angular()) {
                let (lo, hi) = limits
                    .get(a)
                    .unwrap_or((-SPREAD_ANGLE_RAD, SPREAD_ANGLE_RAD));
                let (lo, hi) = (lo.max(-SPREAD_ANGLE_RAD), hi.min(SPREAD_ANGLE_RAD));
                p.set(
                    a,
                    if lo <= hi {
                        lo + t * (hi - lo)
                    } else {
                        limits.clamp(a, 0.0)
                    },
                );
            }
            if problem.axes.contains(Axis::SensorDistance) {
                let d = centre_conjugate_distance(problem, &p).or_else(|| {
                    limits
                        .get(Axis::SensorDistance)
                        .map(|(lo, hi)| lo + t * (hi.min(lo * 4.0) - lo))
                });
                if let Some(d) = d {
                    p.sensor_distance_mm = limits.clamp(Axis::SensorDistance, d);
                }
            }
            p
        })
        .collect()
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

    /// Four angles, no distance: the plane takes three degrees of freedom and one is left, so
    /// the least-squares solve must spend it (framing when asked, else motion). Checked from
    /// outside the solver: along the curve of poses that focus the plane, the answer is a
    /// local minimum of what the spare freedom should minimise.
    fn angles_only() -> FocusProblem {
        let mut p = problem(&[
            Axis::LensTilt,
            Axis::LensSwing,
            Axis::SensorTilt,
            Axis::SensorSwing,
        ]);
        // At the distance Solve A would choose, so that poses focusing the plane exist (Solve
        // A's among them); the solve starts fronto-parallel.
        let a = solve_sensor(&lens(), &p.current, &plane()).expect("Solve A");
        p.current = Pose::fronto_parallel(a.sensor_distance_mm);
        p
    }

    /// Checks, from outside the prioritized solve, that `sol` is the best along the curve of
    /// poses that focus the plane: each neighbour fixes one angle a little off the answer and
    /// solves the other three for the plane alone (a square problem, no priority involved);
    /// none may score lower on `measure`.
    fn assert_best_on_the_plane(
        p: &FocusProblem,
        sol: &FocusSolution,
        measure: impl Fn(&Pose) -> f64,
    ) {
        let best = measure(&sol.pose);
        let angles = [
            Axis::LensTilt,
            Axis::LensSwing,
            Axis::SensorTilt,
            Axis::SensorSwing,
        ];
        let mut checked = 0;
        for fixed in angles {
            for delta in [-2e-3, -5e-4, 5e-4, 2e-3] {
                let mut q = *p;
                q.current = sol.pose;
                q.current.set(fixed, sol.pose.get(fixed) + delta);
                let rest: Vec<Axis> = angles.into_iter().filter(|a| *a != fixed).collect();
                q.axes = AxisSet::of(&rest);
                q.target.framing_mm = None;
                let neighbour = solve_focus(&q);
                if !neighbour.reachable {
                    continue;
                }
                checked += 1;
                let m = measure(&neighbour.pose);
                assert!(
                    m >= best - 1e-9 * (1.0 + best),
                    "a neighbour on the plane does better: {m} < {best} ({fixed:?} {delta})"
                );
            }
        }
        assert!(checked >= 8, "only {checked} neighbours focus the plane");
    }

    #[test]
    fn four_angles_spend_the_spare_freedom_on_framing() {
        let mut p = angles_only();
        p.target.framing_mm = Some(Vector2::new(0.0, 0.5));
        let sol = solve_focus(&p);
        assert_eq!(sol.method, SolveMethod::LeastSquares);
        assert!(sol.reachable, "{sol:?}");
        let target = p.target;
        assert_best_on_the_plane(&p, &sol, |pose| {
            framing_residual(&lens(), pose, &target).map_or(f64::INFINITY, |e| e.norm())
        });
    }

    #[test]
    fn four_angles_spend_the_spare_freedom_on_least_motion() {
        let p = angles_only();
        let sol = solve_focus(&p);
        assert_eq!(sol.method, SolveMethod::LeastSquares);
        assert!(sol.reachable, "{sol:?}");
        let current = p.current;
        assert_best_on_the_plane(&p, &sol, |pose| {
            motion_residuals(pose, &current, p.axes)
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
        });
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
