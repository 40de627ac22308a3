//! How much of a box some frames hold sharp, as a volume: not a count of grid samples.
//!
//! On each line of a grid over the cross-section ([`CaptureVolume::line_grid`]) every frame's
//! sharp and in-view points form one exact interval ([`super::lines`]); their union leaves the
//! line's gaps. The uncovered volume is the trapezoid rule over the lines of the uncovered length
//! on each, and its stated tolerance is the difference from the same rule on every other line
//! (three times the Richardson estimate of the finer rule's error, so on the safe side while the
//! uncovered length varies smoothly across the section).

use super::lines::{in_view, sharp_zone, DepthLine};
use super::CaptureVolume;
use crate::optics::imaging::Imaging;
use crate::optics::sensor::SensorGrid;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Lines per side of the measurement grid (the tolerance comes from its (n + 1) / 2 subgrid).
pub const MEASURE_LINES: usize = 9;

/// How far past the box a frame's zone is followed, as a fraction of the box's depth: enough to
/// know the length of the zones of consecutive frames that meet inside the box.
const ZONE_WINDOW: f64 = 0.5;

/// Gaps shorter than this (mm) are rounding, not gaps.
const GAP_FLOOR_MM: f64 = 1e-6;

/// Why a part of the volume is sharp in no frame.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum UncoveredReason {
    /// No frame that could hold it sharp images it onto the active area (framing).
    OutsideFieldOfView,
    /// It is in focus only where the swept axis's soft limits do not reach.
    BeyondAxisLimits,
    /// A frame could hold it sharp, yet none of the plan's does: the frames' depths of field do
    /// not meet there.
    BetweenFrames,
    /// One pose: it lies outside that pose's depth of field.
    OutsideDepthOfField,
    /// The plan stopped at its most frames.
    FrameLimit,
}

/// The longest run along z that no frame holds sharp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DepthGap {
    /// Its length along z (mm).
    pub depth_mm: f64,
    /// The line it lies on: (x, y) in {C} (mm).
    pub at_mm: [f64; 2],
    /// Its ends along z ({C}, mm), nearer the camera first.
    pub z_range_mm: [f64; 2],
    pub reason: UncoveredReason,
}

/// The part of the volume left for one reason.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct UncoveredPart {
    pub reason: UncoveredReason,
    pub volume_mm3: f64,
    /// Fraction of the box's volume.
    pub fraction: f64,
    /// The z span (near first) of the gaps of this kind on the measured lines ({C}, mm).
    pub z_range_mm: [f64; 2],
}

/// The continuous coverage of a box by a set of frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct VolumeCoverage {
    /// Fraction of the box's volume sharp (exact blur within the circle of confusion, chief ray on
    /// the active area) in at least one frame.
    pub covered_fraction: f64,
    /// The volume sharp in no frame (mm^3).
    pub uncovered_mm3: f64,
    /// How far `uncovered_mm3` may be from the true value (mm^3), from the lateral integration.
    pub uncovered_tolerance_mm3: f64,
    /// The longest run along z held sharp by no frame, on the measured lines; null when none.
    pub largest_gap: Option<DepthGap>,
    /// What is left, by reason.
    pub uncovered: Vec<UncoveredPart>,
    /// The smallest overlap of consecutive frames' depths of field where they meet inside the
    /// box, as a fraction of the shorter of the two (negative: a gap); null for fewer than two
    /// frames or frames whose depths of field never meet inside the box.
    pub min_overlap: Option<f64>,
}

/// A measurement, and where its planning gaps are (to add frames there).
pub struct Measured {
    pub coverage: VolumeCoverage,
    /// The middle of each gap whose reason is [`UncoveredReason::BetweenFrames`], widest first.
    pub between_frames: Vec<(f64, Vector3<f64>)>,
}

/// Weights of the trapezoid rule on `n` points of one side, or one point for a collapsed side.
fn side_weights(n: usize, size: f64) -> Vec<f64> {
    if size <= 0.0 || n < 2 {
        return vec![1.0];
    }
    (0..n)
        .map(|i| if i == 0 || i == n - 1 { 0.5 } else { 1.0 } / (n - 1) as f64)
        .collect()
}

/// The union of `zones` within [0, 1]: the gaps left, in order.
fn gaps_of(mut zones: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    zones.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut gaps = Vec::new();
    let mut reach = 0.0;
    for (lo, hi) in zones {
        if lo > reach {
            gaps.push((reach, lo));
        }
        reach = f64::max(reach, hi);
    }
    if reach < 1.0 {
        gaps.push((reach, 1.0));
    }
    gaps
}

/// Measures `frames` (in the order of the sweep) on the box; `why` names the reason a point is
/// held by none.
pub fn measure(
    frames: &[Imaging],
    sensor: &SensorGrid,
    coc_mm: f64,
    volume: &CaptureVolume,
    why: &dyn Fn(&Vector3<f64>) -> UncoveredReason,
) -> Measured {
    let n = MEASURE_LINES;
    let (wx, wy) = (
        side_weights(n, volume.size.x),
        side_weights(n, volume.size.y),
    );
    let coarse_n = n.div_ceil(2);
    let (cwx, cwy) = (
        side_weights(coarse_n, volume.size.x),
        side_weights(coarse_n, volume.size.y),
    );
    let lines = volume.line_grid(n);
    let total_mm3 = volume.size.x * volume.size.y * volume.size.z;
    let (mut fine, mut coarse) = (0.0, 0.0);
    let mut largest: Option<DepthGap> = None;
    let mut parts: Vec<UncoveredPart> = Vec::new();
    let mut between = Vec::new();
    let mut min_overlap: Option<f64> = None;
    for (idx, (line, _)) in lines.iter().enumerate() {
        let (ix, iy) = (idx % wx.len(), idx / wx.len());
        let mut zones = Vec::with_capacity(frames.len());
        let mut wide: Vec<Option<(f64, f64)>> = Vec::with_capacity(frames.len());
        for im in frames {
            // What the frame sees of the line first (closed form): a frame that sees none of it
            // holds none of it, and its blur need not be asked.
            let Some((va, vb)) = in_view(im, sensor, line, 0.0, 1.0) else {
                wide.push(None);
                continue;
            };
            let zone = sharp_zone(im, line, coc_mm, -ZONE_WINDOW, 1.0 + ZONE_WINDOW);
            wide.push(zone);
            zones.extend(zone.and_then(|(a, b)| {
                let (a, b) = (a.max(va), b.min(vb));
                (a <= b).then_some((a, b))
            }));
        }
        if let Some(o) = overlap_on_line(&wide) {
            min_overlap = Some(min_overlap.map_or(o, |m: f64| m.min(o)));
        }
        let gaps = if line.is_point() {
            // A flat box: the point is held or not.
            if zones.is_empty() {
                vec![(0.0, 1.0)]
            } else {
                Vec::new()
            }
        } else {
            gaps_of(zones)
                .into_iter()
                .filter(|(a, b)| (b - a) * line.length_mm() > GAP_FLOOR_MM)
                .collect()
        };
        let uncovered: f64 = gaps.iter().map(|(a, b)| b - a).sum();
        fine += wx[ix] * wy[iy] * uncovered;
        if ix % 2 == 0 && iy % 2 == 0 {
            let (cx, cy) = (
                if cwx.len() == 1 { 0 } else { ix / 2 },
                if cwy.len() == 1 { 0 } else { iy / 2 },
            );
            coarse += cwx[cx] * cwy[cy] * uncovered;
        }
        for (a, b) in gaps {
            let mid = line.at(0.5 * (a + b));
            let reason = why(&mid);
            let depth_mm = (b - a) * line.length_mm();
            let (z_a, z_b) = (line.z_at(a), line.z_at(b));
            let z_range_mm = [z_a.max(z_b), z_a.min(z_b)];
            if reason == UncoveredReason::BetweenFrames {
                between.push((depth_mm, mid));
            }
            if largest.is_none_or(|g| depth_mm > g.depth_mm) {
                largest = Some(DepthGap {
                    depth_mm,
                    at_mm: [line.x, line.y],
                    z_range_mm,
                    reason,
                });
            }
            let volume_mm3 = wx[ix] * wy[iy] * (b - a) * total_mm3;
            match parts.iter_mut().find(|p| p.reason == reason) {
                Some(p) => {
                    p.volume_mm3 += volume_mm3;
                    p.z_range_mm = [
                        p.z_range_mm[0].max(z_range_mm[0]),
                        p.z_range_mm[1].min(z_range_mm[1]),
                    ];
                }
                None => parts.push(UncoveredPart {
                    reason,
                    volume_mm3,
                    fraction: 0.0,
                    z_range_mm,
                }),
            }
        }
    }
    for p in &mut parts {
        p.fraction = if total_mm3 > 0.0 {
            p.volume_mm3 / total_mm3
        } else {
            0.0
        };
    }
    parts.sort_by_key(|p| p.reason);
    between.sort_by(|a, b| b.0.total_cmp(&a.0));
    let floor = 1e-9 * total_mm3;
    Measured {
        coverage: VolumeCoverage {
            covered_fraction: (1.0 - fine).clamp(0.0, 1.0),
            uncovered_mm3: fine * total_mm3,
            uncovered_tolerance_mm3: ((fine - coarse).abs() * total_mm3).max(floor),
            largest_gap: largest,
            uncovered: parts,
            min_overlap,
        },
        between_frames: between,
    }
}

/// The smallest overlap, as a fraction of the shorter zone, of consecutive frames' sharp zones
/// on one line, counting only pairs that meet (or fail to meet) inside the box and whose zones
/// end inside the window (so that their lengths are known).
fn overlap_on_line(zones: &[Option<(f64, f64)>]) -> Option<f64> {
    let known = |z: Option<(f64, f64)>| {
        z.filter(|(a, b)| *a > -ZONE_WINDOW && *b < 1.0 + ZONE_WINDOW && b > a)
    };
    let mut out: Option<f64> = None;
    for pair in zones.windows(2) {
        let (Some(p), Some(q)) = (known(pair[0]), known(pair[1])) else {
            continue;
        };
        let (lo, hi) = (p.0.max(q.0), p.1.min(q.1));
        let junction = 0.5 * (lo + hi);
        if !(0.0..=1.0).contains(&junction) {
            continue;
        }
        let o = (hi - lo) / (p.1 - p.0).min(q.1 - q.0);
        out = Some(out.map_or(o, |m: f64| m.min(o)));
    }
    out
}

/// The share of the box one frame holds sharp, on a 5 x 5 grid of lines without gaps or
/// reasons: cheap enough to compare candidate poses.
pub fn quick_fraction(
    im: &Imaging,
    sensor: &SensorGrid,
    coc_mm: f64,
    volume: &CaptureVolume,
) -> f64 {
    volume
        .line_grid(5)
        .iter()
        .map(|(line, w)| w * held_length(im, sensor, coc_mm, line))
        .sum()
}

/// Fraction of `line` that `im` holds sharp and in view.
fn held_length(im: &Imaging, sensor: &SensorGrid, coc_mm: f64, line: &DepthLine) -> f64 {
    sharp_zone(im, line, coc_mm, 0.0, 1.0)
        .and_then(|(a, b)| in_view(im, sensor, line, a, b))
        .map_or(0.0, |(a, b)| if line.is_point() { 1.0 } else { b - a })
}
