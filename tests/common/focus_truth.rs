//! The simulator's truth about a plane of sharp focus, for the closed-loop tests: where the
//! built-in rig's true optics (its `[sim.truth]`, which the daemon is never told) put the plane
//! of sharp focus at given axes, held against a tilted plane target. Found by the simulator's own
//! ray tracing: rays from a sensor point back through its exit pupil meet at the object point
//! that is sharp there.

#![allow(dead_code)]

use nalgebra::Vector3;
use scheim_sim::raytrace::{nearest_point, spot_diameter};
use scheimd::config::Config;
use scheimd::hardware::sim_camera::SimTruth;
use scheimd::optics::{Lens, Pose};

/// The reported sensor distance at which the truth's rig, at `axes` otherwise, has the object
/// point `x` ({C}) in focus: where the sensor meets the point's sharp image, which lies on its
/// (distorted) image-side chief ray at the depth of its Newton conjugate (what the simulator's
/// renderer blurs by). Two secant steps on `axes.sensor_distance_mm` (the image moves across a
/// tilted sensor as the sensor moves: nearly linear).
pub fn sharpest_sensor_distance(
    truth: &SimTruth,
    lens: &Lens,
    axes: &Pose,
    x: &Vector3<f64>,
) -> f64 {
    let behind = |d: f64| {
        let rig = truth.rig(
            lens,
            &Pose {
                sensor_distance_mm: d,
                ..*axes
            },
        );
        let axis: Vector3<f64> = rig.lens_rotation().column(2).into();
        let (exit, _) = rig.exit_pupil().expect("an exit pupil");
        let sharp = rig.newton_conjugate(x).expect("the point has an image");
        let at = rig
            .chief_ray_image(x)
            .expect("the point images on the sensor");
        axis.dot(&(rig.sensor_point(at.x, at.y) - exit)) - axis.dot(&(sharp - exit))
    };
    let (mut d0, mut d1) = (axes.sensor_distance_mm, axes.sensor_distance_mm + 0.1);
    let (mut g0, mut g1) = (behind(d0), behind(d1));
    for _ in 0..4 {
        if g1.abs() < 1e-12 || (g1 - g0).abs() < 1e-15 {
            break;
        }
        let d2 = d1 - g1 * (d1 - d0) / (g1 - g0);
        (d0, g0) = (d1, g1);
        d1 = d2;
        g1 = behind(d1);
    }
    d1
}

/// The tilted target: a plane through (0, 0, -2000) mm turned 30 deg about x of {C}.
pub fn target() -> (Vector3<f64>, Vector3<f64>) {
    let t = 30f64.to_radians();
    (
        Vector3::new(0.0, 0.0, -2000.0),
        Vector3::new(0.0, t.sin(), t.cos()),
    )
}

/// How far the truth's plane of sharp focus at `axes` is from the target: (distance along z at
/// the target's centre, mm; angle between the two planes, deg; worst blur spot over the
/// target's patch on the sensor, um).
pub fn truth_error(config: &Config, axes: &Pose) -> (f64, f64, f64) {
    let rig = config.sim_truth.rig(&config.lens, axes);
    let (c, n) = target();
    let u = Vector3::x();
    let v = n.cross(&u).normalize();
    let (exit, radius) = rig.exit_pupil().expect("an exit pupil");
    let lens_x: Vector3<f64> = rig.lens_rotation().column(0).into();
    let lens_y: Vector3<f64> = rig.lens_rotation().column(1).into();
    let pupil = [(0.7, 0.0), (-0.35, 0.6), (-0.35, -0.6)]
        .map(|(a, b)| exit + (lens_x * a + lens_y * b) * radius);
    let mut sharp = Vec::new();
    let mut worst_blur = 0f64;
    for (a, b) in [
        (0.0, 0.0),
        (-25.0, -20.0),
        (25.0, -20.0),
        (-25.0, 20.0),
        (25.0, 20.0),
    ] {
        let x = c + u * a + v * b;
        // The sensor point the target point images on, and the object point sharp there.
        let s2 = rig.chief_ray_image(&x).expect("images");
        let s = rig.sensor_point(s2.x, s2.y);
        let rays: Vec<_> = pupil
            .iter()
            .map(|p| rig.back_project(p, &s).expect("a ray back"))
            .collect();
        sharp.push(nearest_point(&rays).expect("the rays meet"));
        worst_blur = worst_blur.max(spot_diameter(&rig.spot(&x, 4, 16)) * 1e3);
    }
    // The plane through the sharp points (the four corners' best fit, through their mean).
    let mean = sharp.iter().sum::<Vector3<f64>>() / sharp.len() as f64;
    let normal = (sharp[4] - sharp[1])
        .cross(&(sharp[3] - sharp[2]))
        .normalize();
    let normal = if normal.z < 0.0 { -normal } else { normal };
    // Along z through the target's centre to the fitted plane.
    let dz = normal.dot(&(mean - c)) / normal.z;
    let angle = normal.dot(&n).clamp(-1.0, 1.0).acos().to_degrees();
    (dz, angle, worst_blur)
}
