//! The fit: Levenberg-Marquardt on every corner's reprojection error (pixels), over the rig's
//! parameters and each view's board pose, with the Jacobian from jets; then the covariance, the
//! observability check and the report.
//!
//! The normal equations are dense (13 rig parameters and 6 per view: 133 unknowns for 20
//! views), so they are formed and solved whole: the Schur complement would save nothing worth
//! its code at this size. Damping is Marquardt's, scaled by the normal matrix's diagonal, so the
//! parameters' very different units (pixels, mm, radians) need no hand-set scales. A board's
//! rotation is updated on the manifold: the unknowns are a small rotation `w` after the current
//! one (`R <- R Exp(w)`), so no rotation vector wraps or locks.

use super::init;
use super::jet::Jet;
pub use super::model::CameraModel;
use super::model::{
    defocus_in, exp_so3, from_m3, mm, project_in, to_m3, view_rig, BoardPose, Nominal, Param,
    RIG_PARAMS,
};
use super::{Board, View};
use crate::optics::InvalidInput;
use nalgebra::{DMatrix, DVector, Matrix3, SymmetricEigen, Vector3};

/// Most rig parameters a model fits at once (the moving pupil's 13: the classical model's four
/// distortion terms stand in for the pupil's two and the sensor's tilt and swing).
const MAX_FREE: usize = 13;

/// Jet width: the free rig parameters and one view's six. Held parameters ride as constants:
/// the jets' arithmetic, most of the solver's time, grows with the square of the width.
const J: usize = MAX_FREE + 6;

/// Below this share of the largest eigenvalue (of the normal matrix scaled to unit diagonal), a
/// direction of the parameters is not determined by the views.
const DEGENERATE: f64 = 1e-12;

/// A fitted calibration.
#[derive(Debug, Clone)]
pub struct Fit {
    pub model: CameraModel,
    /// The rig's parameters (indexed by [`Param`]; radians, mm, px).
    pub rig: [f64; RIG_PARAMS],
    /// Their standard deviations from the covariance; `None` when held fixed.
    pub std: [Option<f64>; RIG_PARAMS],
    /// The board's pose at each placement ({C}).
    pub boards: Vec<BoardPose>,
    pub rms_px: f64,
    /// Per view: RMS reprojection error (px) and how many corners it had.
    pub views: Vec<(f64, usize)>,
    /// The largest reprojection errors: (view, corner id, px).
    pub worst: Vec<(usize, usize, f64)>,
    pub warnings: Vec<String>,
    pub iterations: usize,
    /// The noise level the residuals imply (px), which scales the covariance.
    pub sigma_px: f64,
    /// The rig parameters' covariance (indexed by [`Param`], internal units; the board poses
    /// marginalised out; rows and columns of held parameters zero).
    pub covariance: [[f64; RIG_PARAMS]; RIG_PARAMS],
}

/// How well a focal sweep's sharpest frame places the board centre's sharp image (mm, image
/// side): an eighth of the image-side depth of field `2 N c` at f/4 and a 10 um circle.
pub const FOCUS_SD_MM: f64 = 0.01;

/// The corner noise (px) a focus residual is weighed against: a sharp-frame residual of
/// [`FOCUS_SD_MM`] counts as a corner this far off. (The covariance is then scaled by the
/// noise the residuals show, the corners' mostly.)
const FOCUS_WEIGHT_PX: f64 = 0.05;

/// A found corner: its id, where it is on the board (board frame, mm), where it was seen (px).
type Corner = (usize, [f64; 3], [f64; 2]);

/// The corners of every view, in board frame and pixels, by view.
struct Data<'a> {
    nominal: &'a Nominal,
    model: CameraModel,
    views: &'a [View],
    board_points: Vec<Vec<Corner>>,
}

/// The state the iteration moves.
#[derive(Debug, Clone)]
struct State {
    rig: [f64; RIG_PARAMS],
    boards: Vec<BoardPose>,
}

impl Data<'_> {
    fn residuals(&self, s: &State) -> Option<Vec<f64>> {
        let mut r = Vec::new();
        for (v, pts) in self.board_points.iter().enumerate() {
            let b = &s.boards[self.views[v].placement];
            let rot = to_m3::<f64>(&b.rotation);
            let t = [b.translation.x, b.translation.y, b.translation.z];
            let view = view_rig(self.nominal, &s.rig, &self.views[v].axes, self.model);
            for (_, p, obs) in pts {
                let q = project_in(&view, &rot, &t, p)?;
                r.push(q[0] - obs[0]);
                r.push(q[1] - obs[1]);
            }
            if self.views[v].in_focus {
                r.push(defocus_in(&view, &t)? * (FOCUS_WEIGHT_PX / FOCUS_SD_MM));
            }
        }
        Some(r)
    }

    fn cost(&self, s: &State) -> Option<f64> {
        self.residuals(s)
            .map(|r| r.iter().map(|x| x * x).sum::<f64>())
    }

    /// `J^T J` and `J^T r` over the free parameters (`columns`: where each rig parameter goes,
    /// placements after them, 6 each).
    fn normal(
        &self,
        s: &State,
        columns: &[Option<usize>; RIG_PARAMS],
        n: usize,
    ) -> Option<(DMatrix<f64>, DVector<f64>)> {
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut g = DVector::<f64>::zeros(n);
        // Free parameter c's derivative is the jet's slot c, a placement's six follow MAX_FREE.
        let rig: [Jet<J>; RIG_PARAMS] = std::array::from_fn(|k| match columns[k] {
            Some(c) => Jet::var(s.rig[k], c),
            None => <Jet<J> as super::jet::Real>::cst(s.rig[k]),
        });
        let free = columns.iter().filter(|c| c.is_some()).count();
        for (v, pts) in self.board_points.iter().enumerate() {
            let placement = self.views[v].placement;
            let b = &s.boards[placement];
            let w: [Jet<J>; 3] = std::array::from_fn(|k| Jet::var(0.0, MAX_FREE + k));
            let rot = mm(&to_m3(&b.rotation), &exp_so3(&w));
            let t: [Jet<J>; 3] =
                std::array::from_fn(|k| Jet::var(b.translation[k], MAX_FREE + 3 + k));
            let base = free + 6 * placement;
            let mut idx = [usize::MAX; J];
            for (slot, column) in idx.iter_mut().enumerate().take(free) {
                *column = slot;
            }
            for k in 0..6 {
                idx[MAX_FREE + k] = base + k;
            }
            let view = view_rig(self.nominal, &rig, &self.views[v].axes, self.model);
            // The sharp-frame residual (the board centre's defocus, weighed) rides along as
            // one more observation of value 0.
            let focus = if self.views[v].in_focus {
                Some(defocus_in(&view, &t)? * (FOCUS_WEIGHT_PX / FOCUS_SD_MM))
            } else {
                None
            };
            let corners = pts.iter().map(|(_, p, obs)| {
                project_in(&view, &rot, &t, p).map(|q| [(q[0], obs[0]), (q[1], obs[1])])
            });
            let focus =
                focus.map(|d| Some([(d, 0.0), (<Jet<J> as super::jet::Real>::cst(0.0), 0.0)]));
            for pair in corners.chain(focus) {
                for (qi, oi) in pair? {
                    let r = qi.v - oi;
                    for a in 0..J {
                        if idx[a] == usize::MAX || qi.d[a] == 0.0 {
                            continue;
                        }
                        g[idx[a]] += qi.d[a] * r;
                        for b in 0..J {
                            if idx[b] != usize::MAX {
                                h[(idx[a], idx[b])] += qi.d[a] * qi.d[b];
                            }
                        }
                    }
                }
            }
        }
        Some((h, g))
    }
}

impl State {
    /// The state moved by `delta` (free rig parameters, then 6 per placement).
    fn step(&self, delta: &DVector<f64>, columns: &[Option<usize>; RIG_PARAMS]) -> State {
        let mut s = self.clone();
        for (value, column) in s.rig.iter_mut().zip(columns) {
            if let Some(c) = column {
                *value += delta[*c];
            }
        }
        let free = columns.iter().filter(|c| c.is_some()).count();
        for (v, b) in s.boards.iter_mut().enumerate() {
            let o = free + 6 * v;
            let w = [delta[o], delta[o + 1], delta[o + 2]];
            b.rotation *= from_m3(&exp_so3(&w));
            b.translation += Vector3::new(delta[o + 3], delta[o + 4], delta[o + 5]);
        }
        s
    }
}

/// Fits `model` to the views' corners of `board`: from `start` if given, else from the
/// nominal rig with each placement's board from its homography (or the homography's mirror
/// twin, see [`board_poses`]). Errors name the input that cannot be fitted: too few corners,
/// a view that fixes no pose, views that leave a parameter undetermined.
pub fn calibrate(
    nominal: &Nominal,
    board: &Board,
    views: &[View],
    model: CameraModel,
    start: Option<&Fit>,
) -> Result<Fit, InvalidInput> {
    // The moving pupil starts from the fixed pupil's fit (seed 001's order): from the nominal
    // rig the pupil's motion and the sensor's distance trade against each other, and the
    // fit can settle where neither is right.
    if start.is_none() {
        let poses = board_poses(nominal, board, views, model)?;
        let mut best = fit(nominal, board, views, model, Some(&poses), false)?;
        // A placement that still fits worse than the rest may sit in its Necker twin's
        // basin, which the nominal rig's errors hid when the poses were chosen: try the twin
        // with the fitted rig, and keep it if the whole fit improves.
        let per_placement = placement_rms(views, &best);
        let mut sorted = per_placement.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        for (k, rms) in per_placement.iter().enumerate() {
            if *rms > 1.5 * median {
                let mut start = best.clone();
                start.boards[k] = twin(nominal, &start.boards[k]);
                if let Ok(f) = fit(nominal, board, views, model, Some(&start), false) {
                    if f.rms_px < best.rms_px {
                        best = f;
                    }
                }
            }
        }
        return Ok(best);
    }
    fit(nominal, board, views, model, start, false)
}

/// Each placement's board pose with the rig held nominal, from the homography and from its
/// mirror twin, whichever fits better. A board seen by a narrow-field lens is nearly an affine
/// view, and an affine view of a plane tilted one way is the image of it tilted the other way
/// about the line of sight (the Necker reversal, which IPPE-style planar pose solvers report as
/// the second solution); the homography picks one by small perspective cues that a nominal
/// rig's errors can outweigh, and no descent crosses from one to the other.
fn board_poses(
    nominal: &Nominal,
    board: &Board,
    views: &[View],
    model: CameraModel,
) -> Result<Fit, InvalidInput> {
    let direct = fit(nominal, board, views, model, None, true)?;
    let mut twins = direct.clone();
    for b in &mut twins.boards {
        *b = twin(nominal, b);
    }
    let twins = fit(nominal, board, views, model, Some(&twins), true)?;
    let (a, b) = (placement_rms(views, &direct), placement_rms(views, &twins));
    let mut best = direct;
    for k in 0..a.len() {
        if b[k] < a[k] {
            best.boards[k] = twins.boards[k];
        }
    }
    Ok(best)
}

/// A board pose's Necker twin: the board reflected about the plane through its centre normal to
/// the line of sight from the entrance pupil, so that an affine camera sees the same image.
fn twin(nominal: &Nominal, b: &BoardPose) -> BoardPose {
    let e = Vector3::new(0.0, 0.0, nominal.lens.entrance_pupil_mm);
    let l = (b.translation - e).normalize();
    let mirror = Matrix3::identity() - 2.0 * l * l.transpose();
    BoardPose {
        rotation: mirror * b.rotation * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)),
        translation: b.translation,
    }
}

/// Each placement's RMS reprojection error over its views.
fn placement_rms(views: &[View], f: &Fit) -> Vec<f64> {
    let mut ss = vec![0.0; f.boards.len()];
    let mut n = vec![0usize; f.boards.len()];
    for (v, (rms, k)) in views.iter().zip(&f.views) {
        ss[v.placement] += rms * rms * *k as f64;
        n[v.placement] += k;
    }
    ss.iter()
        .zip(&n)
        .map(|(s, k)| (s / (*k).max(1) as f64).sqrt())
        .collect()
}

fn fit(
    nominal: &Nominal,
    board: &Board,
    views: &[View],
    model: CameraModel,
    start: Option<&Fit>,
    poses_only: bool,
) -> Result<Fit, InvalidInput> {
    let mut warnings = Vec::new();
    let board_points: Vec<Vec<Corner>> = views
        .iter()
        .map(|v| {
            v.corners_px
                .iter()
                .enumerate()
                .filter_map(|(id, c)| c.map(|px| (id, board.corner(id), px)))
                .collect()
        })
        .collect();
    if views.is_empty() {
        return Err(InvalidInput::new("views", "no views: give at least three"));
    }
    let placements = views.iter().map(|v| v.placement).max().unwrap_or(0) + 1;
    for k in 0..placements {
        if !views.iter().any(|v| v.placement == k) {
            return Err(InvalidInput::new(
                "views",
                format!("board placement {k} has no view: number placements from 0 without gaps"),
            ));
        }
    }
    let data = Data {
        nominal,
        model,
        views,
        board_points,
    };

    // What is held: everything but the boards when only they are fitted; the pupil motion in
    // the fixed model (and on a lens that cannot carry it); the sensor tilt's zero unless the
    // swing axis moves (the zero only says where the swing axis points); a lens axis's zero
    // unless that axis moves. The sensor distance's zero is seen at one position too (the
    // image's scale against the board's known size), so it stays free.
    let mut held = if poses_only {
        Param::ALL.to_vec()
    } else {
        vec![]
    };
    held.extend(Param::ALL.iter().filter(|p| !model.has(**p)));
    if !nominal.supports_pupil_motion() {
        held.extend([Param::Eps1, Param::Eps2]);
        if model == CameraModel::MovingPupil {
            warnings.push(
                "eps1_mm, eps2_mm: held at 0: a lens with m_p = 1 has its pupils on its \
                 principal planes and seed 001's moving pupil does not apply"
                    .to_string(),
            );
        }
    }
    let moves = |f: fn(&crate::optics::Pose) -> f64| {
        let first = f(&views[0].axes);
        views.iter().any(|v| (f(&v.axes) - first).abs() > 1e-9)
    };
    if !moves(|p| p.sensor_swing) {
        held.push(Param::SensorTiltZero);
        warnings.push(
            "axis_zero.sensor_tilt_deg: held at 0: every view has the same sensor swing, and \
             the tilt's zero is seen only through where it carries the swing axis"
                .to_string(),
        );
    }
    // With no axis turning, the lens axis is the one line the rig singles out, and turning the
    // sensor about it with every board turns nothing in the images: of the sensor's three
    // angles only its tilt off the lens axis and that tilt's direction on the pixel grid are
    // seen, so its roll is held (the tilt and swing then give that tilt).
    if ![
        moves(|p| p.lens_tilt),
        moves(|p| p.lens_swing),
        moves(|p| p.sensor_tilt),
        moves(|p| p.sensor_swing),
    ]
    .contains(&true)
    {
        held.push(Param::SensorRoll);
        warnings.push(
            "sensor_roll_deg: held at 0: no axis turns in these views, and turning the sensor \
             about the lens axis with every board changes no image"
                .to_string(),
        );
    }
    // With the lens standing still, moving its centre of projection along its axis and the
    // sensor with it, and every board by as much, leaves every image as it was: the pupil's
    // offset is seen only in the parallax of a lens that turns (thesis 3.7).
    if !moves(|p| p.lens_tilt) && !moves(|p| p.lens_swing) {
        held.push(Param::EntrancePupil);
        warnings.push(
            "entrance_pupil_mm: held at the lens profile's: the lens never turns in these \
             views, and where its pupil sits on its axis is seen only in the parallax of a \
             turning lens"
                .to_string(),
        );
    }
    for (param, axis_moves, name) in [
        (Param::LensTiltZero, moves(|p| p.lens_tilt), "lens tilt"),
        (Param::LensSwingZero, moves(|p| p.lens_swing), "lens swing"),
    ] {
        if !axis_moves {
            held.push(param);
            warnings.push(format!(
                "{}: held at 0: every view has the same {name}, and an axis's zero is seen only \
                 from more than one of its positions",
                param.name()
            ));
        }
    }

    let mut columns = [None; RIG_PARAMS];
    let mut free = 0;
    for p in Param::ALL {
        if !held.contains(&p) {
            columns[p.index()] = Some(free);
            free += 1;
        }
    }
    // Every model holds enough (`CameraModel::has`) to fit in the jets' slots (a unit test
    // checks each).
    if free > MAX_FREE {
        return Err(InvalidInput::new(
            "model",
            format!("{model:?} would fit {free} rig parameters, more than {MAX_FREE}"),
        ));
    }
    let n = free + 6 * placements;
    let corner_coordinates: usize = data.board_points.iter().map(|p| 2 * p.len()).sum();
    let m = corner_coordinates + views.iter().filter(|v| v.in_focus).count();
    if m <= n {
        return Err(InvalidInput::new(
            "views",
            format!("{m} corner coordinates cannot fix {n} unknowns: give more views or corners"),
        ));
    }

    // The start: the previous fit, or the nominal rig with each board from its homography.
    let mut state = match start {
        Some(f) => State {
            rig: f.rig,
            boards: f.boards.clone(),
        },
        None => {
            let rig = nominal.initial();
            let mut boards = Vec::with_capacity(placements);
            for placement in 0..placements {
                // The placement's view with the most corners.
                let (k, (v, pts)) = views
                    .iter()
                    .zip(&data.board_points)
                    .enumerate()
                    .filter(|(_, (v, _))| v.placement == placement)
                    .max_by_key(|(_, (_, pts))| pts.len())
                    .expect("every placement has a view");
                let b: Vec<[f64; 3]> = pts.iter().map(|p| p.1).collect();
                let px: Vec<[f64; 2]> = pts.iter().map(|p| p.2).collect();
                let pose = init::board_pose(nominal, &v.axes, &b, &px).ok_or_else(|| {
                    InvalidInput::new(
                        format!("views[{k}].corners_px"),
                        "these corners fix no board pose through the nominal rig (fewer than 4, \
                         all on a line, or behind the lens)",
                    )
                })?;
                boards.push(pose);
            }
            State { rig, boards }
        }
    };
    // What the model does not have is 0 (a start from another model's fit may carry it).
    for p in Param::ALL {
        if !model.has(p) || (held.contains(&p) && matches!(p, Param::Eps1 | Param::Eps2)) {
            state.rig[p.index()] = 0.0;
        }
    }

    let unprojectable = || {
        InvalidInput::new(
            "views",
            "a corner left the model's reach during the fit (behind the lens or off the \
             sensor plane): the nominal lens, sensor or poses are far from this rig",
        )
    };
    let mut cost = data.cost(&state).ok_or_else(unprojectable)?;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    for _ in 0..100 {
        iterations += 1;
        let (h, g) = data.normal(&state, &columns, n).ok_or_else(unprojectable)?;
        // Solved scaled to a unit diagonal (Jacobi): the unknowns' units differ by orders of
        // magnitude, and the scaled system is what Cholesky can solve to full precision.
        let scale: Vec<f64> = (0..n).map(|k| 1.0 / h[(k, k)].max(1e-300).sqrt()).collect();
        let hs = DMatrix::from_fn(n, n, |i, j| h[(i, j)] * scale[i] * scale[j]);
        let gs = DVector::from_fn(n, |i, _| g[i] * scale[i]);
        let mut improved = None;
        while lambda < 1e12 {
            let mut a = hs.clone();
            for k in 0..n {
                a[(k, k)] += lambda;
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let scaled_step = chol.solve(&(-&gs));
            let delta = DVector::from_fn(n, |i, _| scaled_step[i] * scale[i]);
            let trial = state.step(&delta, &columns);
            match data.cost(&trial) {
                Some(c) if c < cost => {
                    improved = Some((trial, c));
                    lambda = (lambda / 10.0).max(1e-12);
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        let Some((next, c)) = improved else { break };
        let gain = cost - c;
        state = next;
        cost = c;
        if gain <= 1e-14 * cost.max(1e-300) || cost < 1e-24 {
            break;
        }
    }

    // Covariance and observability at the solution.
    let (h, _) = data.normal(&state, &columns, n).ok_or_else(unprojectable)?;
    let sigma2 = cost / (m - n) as f64;
    let d: Vec<f64> = (0..n).map(|k| 1.0 / h[(k, k)].max(1e-300).sqrt()).collect();
    let scaled = DMatrix::from_fn(n, n, |i, j| h[(i, j)] * d[i] * d[j]);
    let eig = SymmetricEigen::new(scaled);
    let top = eig.eigenvalues.max();
    let mut unobservable: Vec<&'static str> = vec![];
    let mut pinv = DMatrix::<f64>::zeros(n, n);
    for k in 0..n {
        let e = eig.eigenvalues[k];
        let vk = eig.eigenvectors.column(k);
        if e <= DEGENERATE * top {
            for p in Param::ALL {
                if let Some(c) = columns[p.index()] {
                    if vk[c].abs() > 0.2 && !unobservable.contains(&p.name()) {
                        unobservable.push(p.name());
                    }
                }
            }
            continue;
        }
        pinv += vk * vk.transpose() / e;
    }
    if !unobservable.is_empty() {
        return Err(InvalidInput::new(
            "views",
            format!(
                "these views do not determine {}: add views that move the rig's axes and show \
                 the board obliquely across the whole field",
                unobservable.join(", ")
            ),
        ));
    }
    let mut std = [None; RIG_PARAMS];
    let mut covariance = [[0.0; RIG_PARAMS]; RIG_PARAMS];
    for p in Param::ALL {
        if let Some(c) = columns[p.index()] {
            std[p.index()] = Some((pinv[(c, c)] * sigma2).sqrt() * d[c]);
            for q in Param::ALL {
                if let Some(k) = columns[q.index()] {
                    covariance[p.index()][q.index()] = pinv[(c, k)] * sigma2 * d[c] * d[k];
                }
            }
        }
    }

    // The report.
    let r = data.residuals(&state).ok_or_else(unprojectable)?;
    let mut per_view = Vec::with_capacity(views.len());
    let mut worst = Vec::new();
    let mut at = 0;
    let mut corner_ss = 0.0;
    for (v, pts) in data.board_points.iter().enumerate() {
        let mut ss = 0.0;
        for (id, _, _) in pts {
            let e = (r[at] * r[at] + r[at + 1] * r[at + 1]).sqrt();
            ss += e * e;
            worst.push((v, *id, e));
            at += 2;
        }
        if views[v].in_focus {
            at += 1;
        }
        corner_ss += ss;
        per_view.push(((ss / pts.len().max(1) as f64).sqrt(), pts.len()));
    }
    worst.sort_by(|a, b| b.2.total_cmp(&a.2));
    worst.truncate(5);
    Ok(Fit {
        model,
        rig: state.rig,
        std,
        boards: state.boards,
        rms_px: (corner_ss / (corner_coordinates / 2) as f64).sqrt(),
        views: per_view,
        worst,
        warnings,
        iterations,
        sigma_px: sigma2.sqrt(),
        covariance,
    })
}

/// The rotation between two orientations (degrees).
pub fn rotation_angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let r = a.transpose() * b;
    ((r.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_model_fits_in_the_jets() {
        for model in [
            CameraModel::Classical,
            CameraModel::FixedPupil,
            CameraModel::MovingPupil,
        ] {
            let n = Param::ALL.iter().filter(|p| model.has(**p)).count();
            assert!(n <= MAX_FREE, "{model:?}: {n}");
        }
    }
}
