//! Where the iris is in a frame and how large: the pupil and the limbus (the iris's outer
//! boundary) as circles in pixels, the ISO/IEC 19794-6 grade of the iris's diameter, and the
//! sharpness of the iris ring itself.
//!
//! The detector is Daugman's (2004) in two stages, each a search and then a fit:
//!
//! 1. **Pupil.** On a copy of the frame reduced to at most [`COARSE_SIDE`] px across, candidate
//!    centres are the darkest spots (local minima of a 5 x 5 mean). From each, a hill climb on
//!    the integro-differential operator: over circles of every radius about a centre, the step
//!    of the mean along the circle from just inside to just outside, scored as the step times
//!    its Michelson contrast (the pupil is the darkest, most contrasted disc of an eye in the
//!    near infrared; the limbus has a step as large but a third of the contrast). Then on the
//!    full frame: the edge along [`RAYS`] rays from that centre (the steepest rise of the ray's
//!    profile, to a fraction of a pixel), and a circle fitted to those edge points by least
//!    squares with outliers dropped (eyelashes, a specular reflection in the pupil).
//! 2. **Limbus.** The same search for a brighter outside, about the pupil's centre (within a
//!    fifth of its radius: the pupil sits off the iris's centre by up to that in a real eye), at
//!    radii from 1.3 to 5 pupil radii (ISO/IEC 29794-6's pupil-to-iris ratios lie in 0.2..0.7),
//!    and on **the lateral sectors only** (45 deg either side of the horizontal): on a real eye
//!    the lids and lashes hide the top and bottom of the limbus. Fitted the same way.
//!
//! What it is not: on a real eye it would also want the lids (two parabolas) and a mask of
//! reflections before measuring the ring, and an ellipse where the eye looks off axis; the
//! simulator's iris is a flat disc, seen by a Scheimpflug camera nearly head on, whose image is
//! a circle to a small fraction of a pixel. Against the simulator it finds the centre and the
//! diameter of the iris to a small fraction of ISO's tolerances (tests/iris.rs).
//!
//! A frame with no iris gives `None`: each circle must hold most of its rays' edge points
//! ([`MIN_INLIERS`]) within a pixel or so, the pupil be much darker than the ring, and the two
//! circles nest as an eye's do.

mod search;

use search::{Edge, Gray, Radii, Sectors};
use serde::{Deserialize, Serialize};

/// The reduced frame's larger side, at most (px): searches are made there.
pub const COARSE_SIDE: usize = 320;
/// Rays per circle in the full-resolution fit.
pub const RAYS: usize = 96;
/// The fraction of a circle's rays whose edge points the fitted circle must hold.
pub const MIN_INLIERS: f64 = 0.6;
/// ISO/IEC 19794-6 (2005, 6.3.2): an iris of at least 200 px across is of good quality, 150 to
/// 200 px acceptable, less fails.
pub const ISO_PASS_PX: f64 = 200.0;
pub const ISO_MARGINAL_PX: f64 = 150.0;

/// A circle in the frame: centre in pixels (the frame's pixel centres at integer + 0.5, u to
/// the right and v down from the top-left corner) and its diameter in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Circle {
    pub center_px: [f64; 2],
    pub diameter_px: f64,
}

/// ISO/IEC 19794-6's grade of an iris by its diameter in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum IsoGrade {
    /// At least 200 px across.
    Pass,
    /// 150 to 200 px.
    Marginal,
    /// Under 150 px.
    Fail,
}

impl IsoGrade {
    pub fn of_diameter(diameter_px: f64) -> IsoGrade {
        if diameter_px >= ISO_PASS_PX {
            IsoGrade::Pass
        } else if diameter_px >= ISO_MARGINAL_PX {
            IsoGrade::Marginal
        } else {
            IsoGrade::Fail
        }
    }
}

/// An iris found in a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct IrisMeasure {
    /// The limbus: the iris's outer boundary.
    pub iris: Circle,
    pub pupil: Circle,
    /// ISO/IEC 19794-6's grade of `iris.diameter_px`.
    pub grade: IsoGrade,
    /// The focus measure (`quality::focus`, normalised Tenengrad) over the ring between the
    /// pupil and the limbus, its inner and outer tenths left out: how sharp the iris itself is,
    /// comparable between the frames of a sweep.
    pub focus: f64,
    /// RMS distance of the limbus's edge points from its circle (px).
    pub limbus_residual_px: f64,
}

/// The iris in a `width x height` frame of `pixels` (row-major, any bit depth), or `None`.
pub fn detect<P: Copy + Into<f32> + Sync>(
    pixels: &[P],
    width: u32,
    height: u32,
) -> Option<IrisMeasure> {
    let full = Gray::new(pixels, width as usize, height as usize)?;
    let coarse = full.reduced();
    let short = coarse.w.min(coarse.h) as f64;
    // 1. Pupil candidates: dark discs, 2 coarse px to a sixth of the short side in radius,
    // best first. Something else dark and contrasted (a dark square of a chart behind) can
    // outscore a blurred pupil, so each is taken through to the end until one makes an eye.
    let radii = Radii {
        lo: 2.0,
        hi: (short / 6.0).max(3.0),
    };
    // The climbs are half the detector's time and independent: two threads share them (the
    // order of the candidates is kept, so the result is the one a single thread finds).
    let spots = coarse.dark_spots(9);
    let climbs = |spots: &[[f64; 2]]| -> Vec<([f64; 2], f64, f64)> {
        spots
            .iter()
            .filter_map(|&start| coarse.climb(start, &radii, Edge::Pupil, &Sectors::Whole, None))
            .collect()
    };
    let mut starts = on_two_threads(&spots, |half| climbs(half));
    starts.sort_by(|a, b| b.2.total_cmp(&a.2));
    starts
        .into_iter()
        .find_map(|(c, r, _)| eye_about(&full, &coarse, pixels, c, r))
}

/// `work` over each half of `items`, the first half on a thread of its own, the results in
/// the items' order (so what comes out is what one thread would give).
fn on_two_threads<T: Sync, R: Send>(items: &[T], work: impl Fn(&[T]) -> Vec<R> + Sync) -> Vec<R> {
    let (first, second) = items.split_at(items.len() / 2);
    super::composite::on_threads(vec![first, second], &[0, 1], |half, _| work(half))
        .into_iter()
        .flatten()
        .collect()
}

/// The eye whose pupil the coarse search put at `c`, radius `r` (coarse px), if it is one.
fn eye_about<P: Copy + Into<f32> + Sync>(
    full: &Gray<P>,
    coarse: &Gray,
    pixels: &[P],
    c: [f64; 2],
    r: f64,
) -> Option<IrisMeasure> {
    let scale = full.w as f64 / coarse.w as f64;
    let pupil = full.fit([c[0] * scale, c[1] * scale], r * scale, &Sectors::Whole)?;
    let (pc, pr) = (pupil.center_px, 0.5 * pupil.diameter_px);
    // Much darker inside than around it.
    let inside = full.ring_mean(pc, 0.5 * pr, &Sectors::Whole)?;
    let around = full.ring_mean(pc, 1.3 * pr, &Sectors::Whole)?;
    if !(inside < 0.6 * around) {
        return None;
    }

    // 2. The limbus, about the pupil.
    let (cp, rp) = ([pc[0] / scale, pc[1] / scale], pr / scale);
    let radii = Radii {
        lo: 1.3 * rp,
        hi: 5.0 * rp,
    };
    let (c, r, _) = coarse.climb(cp, &radii, Edge::Limbus, &Sectors::Lateral, Some(0.2 * rp))?;
    let limbus = full.fit([c[0] * scale, c[1] * scale], r * scale, &Sectors::Lateral)?;
    let (ic, ir) = (limbus.center_px, 0.5 * limbus.diameter_px);
    // Nested as an eye's: the pupil inside the iris, near its centre, 0.15..0.8 of its size.
    let offset = (ic[0] - pc[0]).hypot(ic[1] - pc[1]);
    let ratio = pr / ir;
    if !(offset < 0.25 * pr + 1.0 && (0.15..0.8).contains(&ratio)) {
        return None;
    }
    let (inner, outer) = (pr + 0.1 * (ir - pr), ir - 0.1 * (ir - pr));
    let window = [
        (ic[0] - outer).max(0.0) as usize,
        (ic[1] - outer).max(0.0) as usize,
        (ic[0] + outer + 1.0).max(0.0) as usize,
        (ic[1] + outer + 1.0).max(0.0) as usize,
    ];
    // Squared distances: the same ring, without a hypot per pixel of the window.
    let (inner2, outer2) = (inner * inner, outer * outer);
    let focus =
        super::focus::measure_region(pixels, full.w as u32, full.h as u32, window, |x, y| {
            let (du, dv) = (x as f64 + 0.5 - ic[0], y as f64 + 0.5 - ic[1]);
            let d2 = du * du + dv * dv;
            d2 >= inner2 && d2 <= outer2
        })?;
    Some(IrisMeasure {
        iris: limbus.circle(),
        pupil: pupil.circle(),
        grade: IsoGrade::of_diameter(limbus.diameter_px),
        focus,
        limbus_residual_px: limbus.residual_px,
    })
}

#[cfg(test)]
mod tests {
    use super::search::fit_circle;
    use super::*;

    /// A drawn eye: pupil, ring, sclera, each pixel the area-weighted mean of its 4 x 4
    /// sub-samples.
    fn eye(w: u32, h: u32, c: [f64; 2], rp: f64, ri: f64) -> Vec<u8> {
        (0..w * h)
            .map(|k| {
                let (x, y) = ((k % w) as f64, (k / w) as f64);
                let mut s = 0.0;
                for j in 0..4 {
                    for i in 0..4 {
                        let (u, v) = (x + (i as f64 + 0.5) / 4.0, y + (j as f64 + 0.5) / 4.0);
                        let d = (u - c[0]).hypot(v - c[1]);
                        // Fibres in the ring, so it is not flat.
                        let theta = (v - c[1]).atan2(u - c[0]);
                        s += if d < rp {
                            10.0
                        } else if d < ri {
                            100.0 + 20.0 * (theta * 30.0).sin()
                        } else {
                            200.0
                        };
                    }
                }
                (s / 16.0).round() as u8
            })
            .collect()
    }

    #[test]
    fn a_drawn_eye_is_found_where_it_was_drawn() {
        let (w, h) = (640u32, 480u32);
        let c = [301.3, 247.8];
        let m = detect(&eye(w, h, c, 40.0, 110.0), w, h).expect("an iris");
        for (got, want) in [(m.iris, 220.0), (m.pupil, 80.0)] {
            assert!((got.center_px[0] - c[0]).abs() < 0.3, "{got:?}");
            assert!((got.center_px[1] - c[1]).abs() < 0.3, "{got:?}");
            assert!((got.diameter_px / want - 1.0).abs() < 0.005, "{got:?}");
        }
        assert_eq!(m.grade, IsoGrade::Pass);
        assert!(m.focus > 0.0);
    }

    #[test]
    fn no_eye_no_iris() {
        let (w, h) = (320u32, 240u32);
        assert!(detect(&vec![128u8; (w * h) as usize], w, h).is_none());
        // A dark disc on grey with no ring about it is a pupil without an iris.
        let disc: Vec<u8> = eye(w, h, [160.0, 120.0], 30.0, 0.0)
            .iter()
            .map(|&v| if v > 150 { 120 } else { v })
            .collect();
        assert!(detect(&disc, w, h).is_none());
    }

    #[test]
    fn the_grade_follows_iso_19794_6() {
        assert_eq!(IsoGrade::of_diameter(250.0), IsoGrade::Pass);
        assert_eq!(IsoGrade::of_diameter(200.0), IsoGrade::Pass);
        assert_eq!(IsoGrade::of_diameter(199.9), IsoGrade::Marginal);
        assert_eq!(IsoGrade::of_diameter(150.0), IsoGrade::Marginal);
        assert_eq!(IsoGrade::of_diameter(149.0), IsoGrade::Fail);
    }

    #[test]
    fn a_circle_through_points_on_it() {
        let pts: Vec<[f64; 2]> = (0..12)
            .map(|k| {
                let t = k as f64 * 0.3;
                [5.0 + 7.0 * t.cos(), -3.0 + 7.0 * t.sin()]
            })
            .collect();
        let (c, r) = fit_circle(&pts).unwrap();
        assert!((c[0] - 5.0).abs() < 1e-9 && (c[1] + 3.0).abs() < 1e-9 && (r - 7.0).abs() < 1e-9);
    }
}
