//! Blur across depth edges: the scene rendered as layers, one per plane, composited front to
//! back.
//!
//! A pixel near the edge of a defocused near plane receives light from the near plane through
//! part of the pupil and from whatever lies behind through the rest; so does a pixel just
//! outside that edge. Blurring one image of nearest hits, each pixel by its own blur, gets
//! neither: the near plane's blur never spills over a sharp far one, nor past its own edge
//! (29 % of full scale off the exact renderer there). Here each plane is rendered alone, with
//! its coverage (the fraction of the pixel's chief rays that meet it: 0 or 1, fractional when
//! supersampled) and its blur over its whole unbounded extension; its premultiplied radiance
//! and its coverage are blurred alike by that blur, and the layers are composited nearest
//! first with the "under" operator (Porter and Duff): `C += (1 - A) C_i`, `A += (1 - A) A_i`,
//! the background last. This is the layered depth-of-field model of the rendering literature
//! (e.g. Kraus and Strengert 2007, "Depth-of-Field Rendering by Pyramidal Image Processing"),
//! with the blur of each layer the exact cone's, not a constant.
//!
//! Order: planes are composited by the depth of their centres. Planes that cross each other in
//! view are composited in that one order everywhere, so where the farther-centred plane is in
//! front its occlusion is wrong; the scenes of the tests and the built-in rig have planes that
//! do not cross. Compositing stops once every pixel is wholly covered (a plane filling the
//! view costs one layer, about what the one-image render costs).
//!
//! The truth maps come from the same layers: the all-in-focus image composited from the
//! unblurred layers, and the depth and blur of the nearest layer that meets each pixel.

use super::box_blur::SummedArea;
use super::{chief_pass, refill, FastRenderer, SensorSpec, Setup};
use crate::aberration::ScaleTable;
use crate::raytrace::OpticalRig;

/// Renders `s` layer by layer into `r.frame` (radiance unvignetted, truth maps), reusing
/// `sat`'s buffer, which it hands back.
// The composite adds several buffers pixel by pixel: one index reads clearer than a zip of five.
#[allow(clippy::needless_range_loop)]
pub(super) fn render(
    r: &mut FastRenderer,
    rig: &OpticalRig,
    sensor: &SensorSpec,
    s: &Setup,
    table: Option<&ScaleTable>,
    k: usize,
    mut sat: SummedArea,
) -> SummedArea {
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let n = w * h;
    if s.planes.len() <= 1 {
        // One layer over the background: one image, blurred once (with the plane's blur past
        // its edge), straight into the frame.
        let one = s.planes.first().map(|p| s.layer(p, s.background));
        let f = &mut r.frame;
        chief_pass(
            rig,
            sensor,
            one.as_ref().unwrap_or(s),
            table,
            k,
            f,
            &mut r.fine,
            &mut sat,
            None,
        );
        sat.box_blur_into(&f.sharp, &f.blur_px, &mut f.radiance);
        return sat;
    }
    let f = &mut r.frame;
    (f.width, f.height) = (w, h);
    refill(&mut f.radiance, n, 0.0);
    refill(&mut f.sharp, n, 0.0);
    refill(&mut f.depth_mm, n, f32::NAN);
    refill(&mut f.blur_px, n, 0.0);
    refill(&mut r.acc_alpha, n, 0.0);
    refill(&mut r.truth_alpha, n, 0.0);
    // Nearest first: {C}'s z is negative in front of the camera, nearer is larger.
    let mut order: Vec<usize> = (0..s.planes.len()).collect();
    order.sort_by(|&a, &b| s.planes[b].center.z.total_cmp(&s.planes[a].center.z));
    // The background's weight still to add (none once the last layer carries it).
    let mut background_left = true;
    let count = order.len();
    for (rank, i) in order.into_iter().enumerate() {
        // The farthest layer has only the background behind it: rendered over the background
        // and blurred as one image, `P + (1 - A) bg` in one blur (the same box blurs both), so
        // it needs no coverage of its own. A scene of one plane costs one blur, as before.
        let last = rank + 1 == count;
        let layer = s.layer(&s.planes[i], if last { s.background } else { 0.0 });
        sat = SummedArea::reuse(w, h, sat.sat);
        let l = &mut r.layer;
        chief_pass(
            rig,
            sensor,
            &layer,
            table,
            k,
            l,
            &mut r.fine,
            &mut sat,
            Some(&mut r.coverage),
        );
        let cov = &r.coverage;
        let (mut any, mut all) = (false, true);
        for &c in cov {
            any |= c > 0.0;
            all &= c >= 1.0;
        }
        if !any && !last {
            continue;
        }
        // The layer's premultiplied radiance (its background is 0), blurred: into `radiance`.
        sat.box_blur_into(&l.sharp, &l.blur_px, &mut r.blurred);
        composite_under(
            &mut r.frame,
            &mut r.truth_alpha,
            &r.acc_alpha,
            &r.blurred,
            &r.layer,
            &r.coverage,
        );
        let (l, cov) = (&r.layer, &r.coverage);
        // Its coverage, blurred alike (a layer that covers every pixel stays 1).
        if last {
            background_left = false;
            break;
        }
        if all {
            r.acc_alpha.fill(1.0);
            break;
        }
        sat = SummedArea::reuse(w, h, sat.sat);
        for row in cov.chunks_exact(w) {
            sat.push_row(row);
        }
        sat.box_blur_into(cov, &l.blur_px, &mut r.blurred);
        let mut covered = true;
        for q in 0..n {
            let a = &mut r.acc_alpha[q];
            *a += (1.0 - *a) * r.blurred[q];
            covered &= *a >= 1.0 - 1e-6 && r.truth_alpha[q] >= 1.0 - 1e-6;
        }
        if covered {
            break;
        }
    }
    if !background_left {
        return sat;
    }
    let bg = s.background as f32;
    let f = &mut r.frame;
    for q in 0..n {
        f.radiance[q] += (1.0 - r.acc_alpha[q]) * bg;
        f.sharp[q] += (1.0 - r.truth_alpha[q]) * bg;
    }
    sat
}

/// Composites a layer under what lies in front of it (Porter and Duff's "under"): its blurred
/// premultiplied radiance `blurred` under the blurred coverage so far `acc_alpha`, its sharp
/// radiance under the sharp coverage `truth_alpha` (which its coverage then adds to), and its
/// depth and blur where no nearer layer met the pixel. A pass over six buffers, in bands of
/// pixels on every core (a layer that fills the view makes this the frame's one composite).
fn composite_under(
    f: &mut super::Rendered,
    truth_alpha: &mut [f32],
    acc_alpha: &[f32],
    blurred: &[f32],
    layer: &super::Rendered,
    cov: &[f32],
) {
    let n = truth_alpha.len();
    let threads = super::pass_threads(n);
    let cut = n.div_ceil(threads).max(1);
    let bands = f
        .radiance
        .chunks_mut(cut)
        .zip(f.sharp.chunks_mut(cut))
        .zip(f.depth_mm.chunks_mut(cut))
        .zip(f.blur_px.chunks_mut(cut))
        .zip(truth_alpha.chunks_mut(cut));
    std::thread::scope(|scope| {
        for (b, ((((radiance, sharp), depth), blur), truth)) in bands.enumerate() {
            let o = b * cut;
            let mut work = move || {
                for i in 0..radiance.len() {
                    let q = o + i;
                    radiance[i] += (1.0 - acc_alpha[q]) * blurred[q];
                    let tt = 1.0 - truth[i];
                    // (On the last layer `layer.sharp` is over the background already.)
                    sharp[i] += tt * layer.sharp[q];
                    if cov[q] > 0.0 && depth[i].is_nan() {
                        depth[i] = layer.depth_mm[q];
                        blur[i] = layer.blur_px[q];
                    }
                    truth[i] += tt * cov[q];
                }
            };
            if threads == 1 {
                work();
            } else {
                scope.spawn(work);
            }
        }
    });
}
