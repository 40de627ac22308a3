//! Depth from focus (seed 001, section 5): each pixel's focus peak (`stack::Peak`, in frames)
//! turned into metric depth through the model: the pose at the fitted peak (the measured poses
//! of the two frames about it, interpolated), its plane of sharp focus, and where the
//! reference pixel's chief ray meets that plane. With a calibration active, the model is the
//! calibrated one (the daemon's `RigOptics`).
//!
//! Depth is `-z` of that point in {C} (mm): its distance in front of the camera along the
//! camera's axis (OPTICS.md: the scene lies at negative z).

use super::composite::FocusStack;
use crate::optics::{Plane, Pose, RigOptics};
use nalgebra::{Vector2, Vector3};

/// Poses interpolated per frame interval: the plane is looked up on this grid and the depth
/// interpolated between its two nearest planes (the planes turn smoothly with the pose; at 16
/// steps the interpolation's error is far under the fit's).
pub const STEPS_PER_FRAME: usize = 16;

/// A depth map in the reference frame's pixels.
#[derive(Debug, Clone)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    /// Depth (mm, `-z` in {C}); NaN where no frame covered the pixel, the model refused the
    /// pose, or the ray runs parallel to the plane.
    pub depth_mm: Vec<f32>,
    /// The peak's confidence (`stack::Peak::confidence`), 0 where depth is NaN.
    pub confidence: Vec<f32>,
    /// The fitted peak in frames (NaN where none).
    pub position: Vec<f32>,
}

fn lerp_pose(a: &Pose, b: &Pose, t: f64) -> Pose {
    let (va, vb) = (a.to_vector(), b.to_vector());
    let mut v = [0.0; 5];
    for i in 0..5 {
        v[i] = va[i] + t * (vb[i] - va[i]);
    }
    Pose::from_vector(&v)
}

/// Where the ray `origin + t direction` (t > 0) meets `plane`, as depth (`-z`, mm).
fn depth_on(plane: &Plane, origin: &Vector3<f64>, direction: &Vector3<f64>) -> Option<f64> {
    if plane.normal.dot(direction).abs() < 1e-12 {
        return None;
    }
    let x = plane.intersect_ray(origin, direction)?;
    ((x - origin).dot(direction) > 0.0).then_some(-x.z)
}

/// The planes of sharp focus along a sweep, on a grid of [`STEPS_PER_FRAME`] poses per frame
/// interval (the measured poses interpolated): where a pixel's ray meets the focus surface at a
/// stack position between frames.
#[derive(Debug, Clone)]
pub struct FocusPlanes {
    planes: Vec<Option<Plane>>,
}

impl FocusPlanes {
    /// The planes of the frames' measured `poses` (stack order) through `optics`; a pose the
    /// model refuses, or one with no plane of sharp focus, leaves a gap.
    pub fn new(optics: &RigOptics, poses: &[Pose]) -> FocusPlanes {
        let steps = poses.len().saturating_sub(1) * STEPS_PER_FRAME + 1;
        let planes = (0..steps)
            .map(|s| {
                let k = s / STEPS_PER_FRAME;
                let t = (s % STEPS_PER_FRAME) as f64 / STEPS_PER_FRAME as f64;
                let pose = if t == 0.0 {
                    poses[k]
                } else {
                    lerp_pose(&poses[k], &poses[k + 1], t)
                };
                optics.imaging_at(&pose)?.plane_of_sharp_focus()
            })
            .collect();
        FocusPlanes { planes }
    }

    /// The depth (`-z` in {C}, mm) at which the ray `origin + t direction` ({C}, t > 0) is in
    /// focus at stack position `position` (frames, clamped to the stack): interpolated
    /// between the two nearest planes of the grid. `None` where either misses the ray.
    pub fn depth_at(
        &self,
        origin: &Vector3<f64>,
        direction: &Vector3<f64>,
        position: f64,
    ) -> Option<f64> {
        let last = self.planes.len().checked_sub(1)?;
        let s = (position * STEPS_PER_FRAME as f64).clamp(0.0, last as f64);
        let (s0, t) = (s.floor() as usize, s.fract());
        let s1 = (s0 + 1).min(last);
        let at = |j: usize| {
            self.planes[j]
                .as_ref()
                .and_then(|p| depth_on(p, origin, direction))
        };
        Some(match (at(s0), at(s1)) {
            (Some(a), Some(b)) => a + t * (b - a),
            _ => return None,
        })
    }

    /// The point ({C}, mm) of the ray at [`FocusPlanes::depth_at`]'s depth.
    pub fn point_at(
        &self,
        origin: &Vector3<f64>,
        direction: &Vector3<f64>,
        position: f64,
    ) -> Option<Vector3<f64>> {
        let depth = self.depth_at(origin, direction, position)?;
        // -z grows along the ray as -direction.z per unit length.
        (direction.z < 0.0).then(|| origin + direction * ((-depth - origin.z) / direction.z))
    }
}

/// The depth map of `stack`, whose frames stood at the measured `poses` (stack order), seen
/// from the reference frame's pose `reference`, through `optics`. `None` when the model
/// refuses the reference pose.
pub fn depth_map(
    optics: &RigOptics,
    reference: &Pose,
    poses: &[Pose],
    stack: &FocusStack,
) -> Option<DepthMap> {
    let rays = optics.pixel_rays(reference)?;
    let planes = FocusPlanes::new(optics, poses);
    let (w, h) = (stack.width, stack.height);
    let mut depth_mm = vec![f32::NAN; w * h];
    let mut confidence = vec![0.0f32; w * h];
    let mut position = vec![f32::NAN; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let Some(peak) = stack.peaks[i] else { continue };
            let Some((origin, direction)) = rays.ray(&Vector2::new(x as f64 + 0.5, y as f64 + 0.5))
            else {
                continue;
            };
            let Some(d) = planes.depth_at(&origin, &direction, peak.position as f64) else {
                continue;
            };
            depth_mm[i] = d as f32;
            confidence[i] = peak.confidence;
            position[i] = peak.position;
        }
    }
    Some(DepthMap {
        width: w,
        height: h,
        depth_mm,
        confidence,
        position,
    })
}
