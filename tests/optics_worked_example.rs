//! OPTICS.md's worked example: f = 150 mm, N = 4, c = 20 um, 2 m standoff, 3.45 um pixels.

use nalgebra::Vector3;
use scheimd::optics::dof::depth_of_field;
use scheimd::optics::{Imaging, Lens, Pose};

fn lens() -> Lens {
    Lens {
        focal_length_mm: 150.0,
        pupil_magnification: 1.0,
        entrance_pupil_mm: 0.0,
        exit_pupil_mm: 0.0,
        f_number: 4.0,
    }
}

/// The pose with the given lens tilt whose plane of focus passes through (0, 0, -2000).
fn focused_at_2m(lens_tilt_deg: f64) -> Imaging {
    let mut pose = Pose::fronto_parallel(160.0);
    pose.lens_tilt = lens_tilt_deg.to_radians();
    let xc = Imaging::new(&lens(), &pose)
        .unwrap()
        .conjugate(&Vector3::new(0.0, 0.0, -2000.0))
        .unwrap();
    pose.sensor_distance_mm = xc.z;
    Imaging::new(&lens(), &pose).unwrap()
}

#[test]
fn untilted_magnification_iris_pixels_and_depth_of_field() {
    let im = focused_at_2m(0.0);
    let x = Vector3::new(0.0, 0.0, -2000.0);
    let m_t = im.transverse_magnification(&x);
    assert!((m_t - -0.081).abs() < 0.0005, "m_t = {m_t}");
    let iris_px = 11.0 * m_t.abs() / 3.45e-3;
    assert_eq!(iris_px.round(), 259.0, "{iris_px}");
    let dof = depth_of_field(&im, 0.02, &x).unwrap();
    let (near, far) = dof.extent_along(&x, &Vector3::z());
    assert!(
        (near + far - 26.0).abs() < 0.5,
        "total depth of field {}",
        near + far
    );
}

#[test]
fn six_degree_tilt_hinge_and_wedge() {
    let im = focused_at_2m(6.0);
    assert!(
        (im.hinge_distance_mm() - 1435.0).abs() < 0.5,
        "J = {}",
        im.hinge_distance_mm()
    );
    let x = Vector3::new(0.0, 0.0, -2000.0);
    let dof = depth_of_field(&im, 0.02, &x).unwrap();
    let posf = dof.plane_of_focus;
    // The wedge's half-thickness across the axis (along y, in the plane of the tilt) at points of
    // the plane of focus at depths 1.5, 2 and 3 m.
    for (z, expected) in [(-1500.0, 7.0), (-2000.0, 9.3), (-3000.0, 14.0)] {
        let y = (posf.offset_mm - posf.normal.z * z) / posf.normal.y;
        let p = Vector3::new(0.0, y, z);
        let (near, far) = dof.extent_along(&p, &Vector3::y());
        assert!((near - expected).abs() < 0.05, "near {near} at {z}");
        assert!((far - expected).abs() < 0.05, "far {far} at {z}");
    }
}
