//! The fewest frames of a [`SweepFamily`] after which every point of the box (not only of a grid)
//! was sharp in one of them.
//!
//! Every point x of the box has an interval `[lo(x), hi(x)]` of the swept parameter t over which
//! it is sharp ([`SweepFamily::sharp_interval`]); a sweep covers the box when every interval
//! holds one of its frames. Choosing the fewest such frames is interval stabbing, and the greedy
//! rule is optimal for any family of intervals, finite or not: each next frame is the smallest
//! `hi(x)` among the points not yet held (`lo(x) > t_k`).
//!
//! That minimum is found line by line. Along a line of constant (x, y) the focus t0 of its points
//! is monotonic (a frame's plane of focus meets the line once), and so are `lo` and `hi`; orient
//! the line so that they grow. Then the points of a line not yet held by frame `t_k` are those
//! past the far end of frame `t_k`'s sharp zone on it, and the smallest `hi` among them is the
//! one at that end: `t_{k+1} = min over lines of hi(end of t_k's zone)`. So consecutive frames'
//! zones meet exactly on the line that binds.
//!
//! Which lines bind: the step from one frame to the next is the width of `[lo, hi]` at the zone's
//! end, so the binding line is where that width is smallest, i.e. where the blur grows fastest
//! with the swept parameter. For a focal sweep that is where the chief ray is most oblique to the
//! sensor (the blur cone's section is then elongated): over the cross-section, a corner of the
//! box, because the obliquity grows with the distance of the image from the foot of the sensor
//! normal through the exit pupil and a convex region attains such a maximum on its boundary. For
//! a tilt sweep it is also where the wedge of depth of field is thinnest, the side of the box
//! nearest the hinge line. So the planner samples the boundary densely
//! ([`CaptureVolume::planning_lines`]) and the interior sparsely, and the plan is then measured on
//! a grid of lines it did not plan on ([`super::measure`]); a gap found there gets a frame.

use super::family::SweepFamily;
use super::lines::{sharp_zone_end, DepthLine};
use super::measure::UncoveredReason;
use crate::optics::sensor::SensorGrid;
use nalgebra::Vector3;

/// A plan never has more frames than this: past it the request is not an iris volume.
pub const MAX_PLAN_FRAMES: usize = 2000;

/// What the greedy produced for one family.
#[derive(Debug, Clone)]
pub struct PlannedFrames {
    /// The swept parameter of each frame, increasing.
    pub params: Vec<f64>,
    /// The line (x, y) that set the most steps.
    pub binding_line_mm: Option<[f64; 2]>,
    /// Lower bound on the frames of any sweep of this family ([`envelope_integral`] rounded
    /// up): to first order in the change of the depth of field across one frame's zone, no
    /// sweep of the family covers the planning lines with fewer.
    pub lower_bound_frames: usize,
    pub dof_integral: f64,
    /// Stopped at [`MAX_PLAN_FRAMES`].
    pub truncated: bool,
    /// Share of the planning lines' length that some frame of the family can hold (the rest is
    /// beyond the limits or the field of view).
    pub coverable_fraction: f64,
}

/// A line oriented so that the focus parameter grows along it, and the part of it that any
/// frame of the family can hold sharp (within the axis limits, on the sensor).
struct PreparedLine {
    line: DepthLine,
    coverable: Option<(f64, f64)>,
    /// Focus parameter at the start of the coverable part.
    t0_start: f64,
}

/// Whether the frames of `fam` that hold `x` sharp (blur within `coc_mm`, within the range) all
/// image it onto the active area, and if not, why. That is what the planner can promise: such a
/// point is held by any frame inside its sharp interval. A lens tilt shifts the image field, so
/// near the edge of the field of view a point may be sharp at tilts that image it off the sensor;
/// its interval is then checked at both ends and at its focus (its image moves steadily across
/// so short an interval).
pub fn coverability(
    fam: &dyn SweepFamily,
    sensor: &SensorGrid,
    coc_mm: f64,
    x: &Vector3<f64>,
) -> Result<(), UncoveredReason> {
    let (tmin, tmax) = fam.range();
    let interval = fam
        .focus_of(x)
        .and_then(|t0| Some((t0, fam.sharp_interval(x, t0, coc_mm)?)));
    let Some((t0, (lo, hi))) = interval else {
        return Err(UncoveredReason::BeyondAxisLimits);
    };
    if lo > tmax || hi < tmin {
        return Err(UncoveredReason::BeyondAxisLimits);
    }
    let (lo, hi) = (lo.max(tmin), hi.min(tmax));
    let seen = |t: f64| {
        fam.imaging(t)
            .and_then(|im| im.chief_ray_image(x))
            .is_some_and(|p| sensor.contains_mm(&p))
    };
    if [lo, t0.clamp(lo, hi), hi].into_iter().all(seen) {
        Ok(())
    } else {
        Err(UncoveredReason::OutsideFieldOfView)
    }
}

fn coverable(fam: &dyn SweepFamily, sensor: &SensorGrid, coc_mm: f64, x: &Vector3<f64>) -> bool {
    coverability(fam, sensor, coc_mm, x).is_ok()
}

/// The end of the run of coverable points that starts at `inside` (coverable) towards
/// `outside` (not), by bisection.
fn coverable_edge(
    fam: &dyn SweepFamily,
    sensor: &SensorGrid,
    coc_mm: f64,
    line: &DepthLine,
    mut inside: f64,
    mut outside: f64,
) -> f64 {
    // 2^-14 of a line of 400 mm is 0.025 mm; the planner needs no finer edge of what it may
    // cover, and the measurement afterwards is exact.
    for _ in 0..14 {
        let mid = 0.5 * (inside + outside);
        if coverable(fam, sensor, coc_mm, &line.at(mid)) {
            inside = mid;
        } else {
            outside = mid;
        }
    }
    inside
}

fn prepare(
    fam: &dyn SweepFamily,
    sensor: &SensorGrid,
    coc_mm: f64,
    line: &DepthLine,
) -> PreparedLine {
    let mut line = *line;
    if let (Some(a), Some(b)) = (fam.focus_of(&line.at(0.0)), fam.focus_of(&line.at(1.0))) {
        if b < a {
            line = line.reversed();
        }
    }
    let is = |s: f64| coverable(fam, sensor, coc_mm, &line.at(s));
    // The coverable part of a line is one run (the limits cut the ends of a monotonic focus, the
    // sensor's edges cut a line's image once on each side): when both ends are coverable, so is
    // all of it; otherwise find a coverable point, then its run's two ends.
    const PROBES: usize = 8;
    let step = 1.0 / PROBES as f64;
    let (start, end) = (is(0.0), is(1.0));
    let coverable = if start && end {
        Some((0.0, 1.0))
    } else {
        let inner = |k: usize| k as f64 * step;
        let first = if start {
            Some(0.0)
        } else {
            (1..=PROBES).map(inner).find(|&s| is(s))
        };
        first.map(|s| {
            let lo = if s == 0.0 {
                0.0
            } else {
                coverable_edge(fam, sensor, coc_mm, &line, s, s - step)
            };
            let last = if end {
                1.0
            } else {
                (0..PROBES)
                    .rev()
                    .map(inner)
                    .find(|&q| q >= s && is(q))
                    .unwrap_or(s)
            };
            let hi = if last == 1.0 {
                1.0
            } else {
                coverable_edge(fam, sensor, coc_mm, &line, last, last + step)
            };
            (lo, hi)
        })
    };
    let t0_start = coverable
        .and_then(|(a, _)| fam.focus_of(&line.at(a)))
        .unwrap_or(f64::NAN);
    PreparedLine {
        line,
        coverable,
        t0_start,
    }
}

/// The upper end of `x`'s sharp interval, within the range.
fn upper_end(fam: &dyn SweepFamily, coc_mm: f64, x: &Vector3<f64>) -> Option<f64> {
    let t0 = fam.focus_of(x)?;
    Some(fam.sharp_end(x, t0, coc_mm, 1.0)?.min(fam.range().1))
}

/// Frames of `fam` that hold every coverable point of `lines` sharp for the circle `coc_mm`
/// (already reduced by any overlap margin).
pub fn plan_frames(
    fam: &dyn SweepFamily,
    sensor: &SensorGrid,
    lines: &[DepthLine],
    coc_mm: f64,
) -> PlannedFrames {
    let prepared: Vec<PreparedLine> = lines
        .iter()
        .map(|l| prepare(fam, sensor, coc_mm, l))
        .collect();
    let mut params: Vec<f64> = Vec::new();
    let mut binding_count = vec![0usize; prepared.len()];
    let mut truncated = false;
    let mut t = f64::NEG_INFINITY;
    loop {
        let im = if t.is_finite() { fam.imaging(t) } else { None };
        let mut next = f64::INFINITY;
        let mut binding = None;
        for (i, p) in prepared.iter().enumerate() {
            let Some((sa, sb)) = p.coverable else {
                continue;
            };
            // The first point of the line that frame t does not hold sharp.
            let s_next = match &im {
                None => sa,
                Some(im) => match sharp_zone_end(im, &p.line, coc_mm, sa, sb) {
                    Some((_, upper)) if upper >= sb => continue,
                    Some((_, upper)) if upper > sa => upper,
                    // Frame t holds nothing of this part: it is all ahead of t, or all behind.
                    _ if p.t0_start > t => sa,
                    _ => continue,
                },
            };
            if let Some(hi) = upper_end(fam, coc_mm, &p.line.at(s_next)) {
                if hi < next {
                    next = hi;
                    binding = Some(i);
                }
            }
        }
        if !next.is_finite() {
            break;
        }
        if params.len() >= MAX_PLAN_FRAMES {
            truncated = true;
            break;
        }
        // Progress is guaranteed in exact arithmetic; a rounding stall ends the plan, and the
        // measurement reports whatever it left.
        if next <= t {
            break;
        }
        if let Some(i) = binding {
            binding_count[i] += 1;
        }
        params.push(next);
        t = next;
    }
    let binding_line_mm = binding_count
        .iter()
        .enumerate()
        .filter(|(_, c)| **c > 0)
        .max_by_key(|(_, c)| **c)
        .map(|(i, _)| [prepared[i].line.x, prepared[i].line.y]);
    let dof_integral = envelope_integral(fam, coc_mm, &prepared, BOUND_SAMPLES);
    let coverable_fraction = coverable_share(&prepared);
    PlannedFrames {
        params,
        coverable_fraction,
        binding_line_mm,
        lower_bound_frames: (dof_integral - 1e-9).ceil().max(0.0) as usize,
        dof_integral,
        truncated,
    }
}

/// Share of the lines' length that is coverable.
fn coverable_share(prepared: &[PreparedLine]) -> f64 {
    prepared
        .iter()
        .map(|p| p.coverable.map_or(0.0, |(a, b)| b - a))
        .sum::<f64>()
        / prepared.len().max(1) as f64
}

/// Samples along the coverable part of each line for [`envelope_integral`]: for the reported
/// bound, and for a forecast.
const BOUND_SAMPLES: usize = 7;
const FORECAST_SAMPLES: usize = 4;

/// Steps of the integral over the parameter.
const BOUND_STEPS: usize = 256;

/// The lower bound of [`PlannedFrames::lower_bound_frames`] before rounding. A set of points whose
/// sharp intervals do not overlap needs one frame each; the narrowest intervals, placed end to
/// end across the parameter range the lines span, give `integral dt / w_min(t)`, where
/// `w_min(t)` is the narrowest width `hi - lo` among the lines' points focused at t (widths
/// interpolated between samples along each line; t0 within the range). For a focal sweep, whose
/// lines all span about the same range, this is the integral of dz / DOF(z) along the line of
/// thinnest depth of field; a tilt fan's lines span different ranges, and the bound counts
/// their union.
fn envelope_integral(
    fam: &dyn SweepFamily,
    coc_mm: f64,
    prepared: &[PreparedLine],
    per_line: usize,
) -> f64 {
    let (tmin, tmax) = fam.range();
    let samples: Vec<Vec<(f64, f64)>> = prepared
        .iter()
        .filter_map(|p| {
            let (sa, sb) = p.coverable?;
            let mut v: Vec<(f64, f64)> = (0..per_line)
                .filter_map(|k| {
                    let s = sa + (sb - sa) * k as f64 / (per_line - 1) as f64;
                    let x = p.line.at(s);
                    let t0 = fam.focus_of(&x)?;
                    let (lo, hi) = fam.sharp_interval(&x, t0, coc_mm)?;
                    (hi > lo).then_some((t0.clamp(tmin, tmax), hi - lo))
                })
                .collect();
            v.sort_by(|a, b| a.0.total_cmp(&b.0));
            (v.len() >= 2).then_some(v)
        })
        .collect();
    let (t_lo, t_hi) = samples
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v[0].0), b.max(v[v.len() - 1].0))
        });
    if !(t_hi > t_lo) {
        return if samples.is_empty() { 0.0 } else { 1.0 };
    }
    let w_min = |t: f64| {
        samples
            .iter()
            .filter(|v| t >= v[0].0 && t <= v[v.len() - 1].0)
            .map(|v| {
                let k = v.partition_point(|(t0, _)| *t0 < t).clamp(1, v.len() - 1);
                let ((t0, w0), (t1, w1)) = (v[k - 1], v[k]);
                if t1 > t0 {
                    w0 + (w1 - w0) * (t - t0) / (t1 - t0)
                } else {
                    w0.min(w1)
                }
            })
            .fold(f64::INFINITY, f64::min)
    };
    let h = (t_hi - t_lo) / BOUND_STEPS as f64;
    let inv: Vec<f64> = (0..=BOUND_STEPS)
        .map(|k| 1.0 / w_min(t_lo + h * k as f64))
        .collect();
    let integral: f64 = inv.windows(2).map(|w| 0.5 * (w[0] + w[1]) * h).sum();
    // At least one frame for anything coverable.
    integral.max(1.0)
}

/// The fewest frames a family can need on `lines` (its envelope bound) and the share of them it
/// can cover: a cheap forecast of [`plan_frames`] for choosing among families.
pub fn forecast(
    fam: &dyn SweepFamily,
    sensor: &SensorGrid,
    lines: &[DepthLine],
    coc_mm: f64,
) -> (f64, f64) {
    let prepared: Vec<PreparedLine> = lines
        .iter()
        .map(|l| prepare(fam, sensor, coc_mm, l))
        .collect();
    (
        coverable_share(&prepared),
        envelope_integral(fam, coc_mm, &prepared, FORECAST_SAMPLES),
    )
}

/// The focus parameter of `x`, clamped into the range: where a frame added for `x` goes.
pub fn frame_for(fam: &dyn SweepFamily, x: &Vector3<f64>) -> Option<f64> {
    let (tmin, tmax) = fam.range();
    fam.focus_of(x).map(|t| t.clamp(tmin, tmax))
}
