//! Vignetting: the natural falloff (cos^4 of the chief ray's angle at the exit pupil, the
//! sensor's tilt, the bellows factor) and the lens's own, where its front rim clips off-axis
//! bundles.

use super::{pixel_center, SensorSpec, Setup};
use crate::raytrace::{FrontRim, OpticalRig};
use nalgebra::Vector3;

/// Natural vignetting: scales the radiance each pixel sees to the irradiance the exit pupil
/// puts on it. A small pupil of area A at distance d from the pixel gives `L A cos(t_p)
/// cos(t_s) / d^2`, with t_p the chief ray's angle to the lens axis (the pupil's normal) and
/// t_s its angle to the sensor's normal: the cos^4 law on a sensor square to the axis, and on a
/// tilted one the tilt's foreshortening too. It is taken relative to the irradiance on the axis
/// of a lens focused at infinity (the pupil at `m_p f`, where `L pi / (4 N^2)` holds), so a lens
/// focused closer darkens by the bellows factor as a real one does. With `D` the vector from
/// the exit pupil's centre to the pixel ({L}), the factor is `Dz (n.D) (m_p f)^2 / |D|^4`.
/// `region` is `(x0, y0, w, h)` of the pixels in `out`.
pub(super) fn vignette(
    rig: &OpticalRig,
    sensor: &SensorSpec,
    s: &Setup,
    (x0, y0, w, h): (usize, usize, usize, usize),
    out: &mut [f32],
) {
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let rlt = rig.lens_rotation().transpose();
    let du = rlt * (rig.sensor_rotation() * Vector3::x()) * pitch;
    let dv = rlt * (rig.sensor_rotation() * Vector3::y()) * pitch;
    let normal = rlt * rig.sensor_normal();
    let d00 = rlt * pixel_center(rig, sensor, x0, y0) - Vector3::new(0.0, 0.0, s.exit_z);
    let m_p = s.exit_radius / rig.lens.entrance_pupil_radius;
    let reference = (m_p * rig.lens.focal_length).powi(2);
    // In f32, a row at a time, so that the pass vectorises (the factor is smooth and near 1:
    // f32's 1e-7 is far below any photometric effect).
    let (du, dv) = (du.cast::<f32>(), dv.cast::<f32>());
    let normal = normal.cast::<f32>();
    let reference = reference as f32;
    for j in 0..h {
        let start = (d00 + dv.cast::<f64>() * j as f64).cast::<f32>();
        let row = &mut out[j * w..(j + 1) * w];
        for (i, v) in row.iter_mut().enumerate() {
            let x = i as f32;
            let (dx, dy, dz) = (start.x + du.x * x, start.y + du.y * x, start.z + du.z * x);
            let d2 = dx * dx + dy * dy + dz * dz;
            let cos_product = dz * (normal.x * dx + normal.y * dy + normal.z * dz);
            *v *= cos_product.abs() * reference / (d2 * d2);
        }
    }
}

/// The lens's own vignetting ([`FrontRim`]): each pixel's light times the fraction of its
/// scene point's bundle the rim passes, from the chief ray's object-space field tangent
/// (`m_p` times the image side's, the pupils' angular magnification: exact for the ideal lens,
/// the ideal lens's on an aberrated one) and the point's distance from the pupil (the depth
/// map; a distant point where there is none). A pixel whose bundle the rim cannot reach costs
/// one comparison.
pub(super) fn rim_vignette(
    rig: &OpticalRig,
    sensor: &SensorSpec,
    s: &Setup,
    rim: &FrontRim,
    depth_mm: &[f32],
    out: &mut [f32],
) {
    let (w, h) = (sensor.width_px as usize, sensor.height_px as usize);
    let pitch = sensor.pixel_pitch_um * 1e-3;
    let rlt = rig.lens_rotation().transpose();
    let du = rlt * (rig.sensor_rotation() * Vector3::x()) * pitch;
    let dv = rlt * (rig.sensor_rotation() * Vector3::y()) * pitch;
    let d00 = rlt * pixel_center(rig, sensor, 0, 0) - Vector3::new(0.0, 0.0, s.exit_z);
    let pupil = rig.lens.entrance_pupil_radius;
    let m_p = s.exit_radius / pupil;
    // Bundles within this field tangent pass whole (even at the pupil's full size).
    let clear = (rim.radius_mm - pupil).max(0.0) / rim.distance_mm.max(1e-12);
    for j in 0..h {
        for i in 0..w {
            let d = d00 + du * i as f64 + dv * j as f64;
            let tan_field = m_p * d.xy().norm() / d.z.abs();
            if tan_field <= clear {
                continue;
            }
            let z = depth_mm[j * w + i] as f64;
            let distance = if z.is_finite() {
                rig.lens.entrance_pupil - z
            } else {
                f64::INFINITY
            };
            out[j * w + i] *= rim.transmission(pupil, tan_field, distance) as f32;
        }
    }
}
