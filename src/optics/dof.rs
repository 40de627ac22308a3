//! Depth of field around a (possibly tilted) plane of sharp focus (OPTICS.md "Depth of field").
//!
//! The near and far limits are the object-side images of the two planes parallel to the sensor
//! at `+-delta`, `delta = N_w c`. All three planes pass through the hinge line, so the in-focus
//! zone is a wedge. This is the textbook wedge; the exact test of whether a point is sharp is its
//! blur spot ([`super::blur`]), which the volume planner uses.

use super::imaging::Imaging;
use super::plane::Plane;
use nalgebra::Vector3;

#[derive(Debug, Clone, Copy)]
pub struct DepthOfField {
    pub plane_of_focus: Plane,
    /// The limit nearer to the camera (image side: sensor plane + delta).
    pub near: Plane,
    /// The limit further from the camera (image side: sensor plane - delta); `None` when it lies
    /// at or beyond infinity (the hyperfocal case).
    pub far: Option<Plane>,
    /// delta = N_w c (mm, image side, along the sensor normal).
    pub delta_mm: f64,
    /// N_w at the reference point.
    pub effective_f_number: f64,
}

/// The wedge for circle of confusion `coc_mm`, with N_w evaluated at `reference` ({C}), usually
/// the centre of the volume of interest.
pub fn depth_of_field(im: &Imaging, coc_mm: f64, reference: &Vector3<f64>) -> Option<DepthOfField> {
    let plane_of_focus = im.plane_of_sharp_focus()?;
    let n_w = im.effective_f_number(reference);
    let delta = n_w * coc_mm;
    let s = im.sensor_plane();
    let shifted = |d: f64| Plane {
        normal: s.normal,
        offset_mm: s.offset_mm + d,
    };
    let near = im.object_of_plane(&shifted(delta))?;
    // The far limit is at infinity once the shifted plane reaches the rear focal plane or beyond.
    let far = im
        .object_of_plane(&shifted(-delta))
        .filter(|p| p.signed_distance(&im.entrance_pupil()) > 0.0);
    Some(DepthOfField {
        plane_of_focus,
        near,
        far,
        delta_mm: delta,
        effective_f_number: n_w,
    })
}

impl DepthOfField {
    /// Half-thicknesses of the wedge at point `p` of the plane of focus, measured along the unit
    /// direction `dir` ({C}): distance to the near limit and to the far limit (mm, both >= 0;
    /// infinite where the limit is at infinity or parallel to `dir`).
    pub fn extent_along(&self, p: &Vector3<f64>, dir: &Vector3<f64>) -> (f64, f64) {
        let dist = |plane: &Plane| {
            plane
                .intersect_ray(p, dir)
                .map_or(f64::INFINITY, |q| (q - p).norm())
        };
        (
            dist(&self.near),
            self.far.as_ref().map_or(f64::INFINITY, dist),
        )
    }

    /// Half-thicknesses at `p` measured perpendicular to the plane of focus.
    pub fn extent_normal(&self, p: &Vector3<f64>) -> (f64, f64) {
        self.extent_along(p, &self.plane_of_focus.normal)
    }
}
