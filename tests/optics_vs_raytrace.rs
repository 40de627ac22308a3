//! The daemon's closed-form optics against the simulator's exact ray tracer (sim/raytrace.rs),
//! which shares no code with it: randomized lenses (m_p 0.5 to 3, pivots away from the entrance
//! pupil) and poses (lens and sensor up to +-30 deg).

use nalgebra::{Vector2, Vector3};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use scheim_sim::raytrace::{spot_diameter, OpticalRig};
use scheimd::hardware::sim_camera::optical_rig;
use scheimd::optics::solve::{solve_lens, solve_sensor};
use scheimd::optics::{
    blur_spot, solve_focus, Axis, AxisSet, FocusProblem, FocusTarget, Imaging, Lens, Limits, Plane,
    Pose,
};

const TOL_MM: f64 = 1e-9;

fn sim_rig(lens: &Lens, pose: &Pose) -> OpticalRig {
    optical_rig(lens, pose)
}

fn random_lens(rng: &mut SmallRng) -> Lens {
    Lens {
        focal_length_mm: rng.gen_range(8.0..200.0),
        pupil_magnification: rng.gen_range(0.5..3.0),
        entrance_pupil_mm: rng.gen_range(-30.0..30.0),
        exit_pupil_mm: rng.gen_range(-30.0..30.0),
        f_number: rng.gen_range(1.4..16.0),
    }
}

fn deg(rng: &mut SmallRng, max: f64) -> f64 {
    rng.gen_range(-max..max).to_radians()
}

/// A random pose within +-30 deg whose sensor sits at the conjugate of an on-axis object point
/// 4 to 20 focal lengths away (found with the simulator's trace), if that is a valid pose.
fn random_pose(rng: &mut SmallRng, lens: &Lens) -> Option<(Pose, f64)> {
    let distance = rng.gen_range(4.0..20.0) * lens.focal_length_mm;
    let mut pose = Pose {
        lens_tilt: deg(rng, 30.0),
        lens_swing: deg(rng, 30.0),
        sensor_tilt: deg(rng, 30.0),
        sensor_swing: deg(rng, 30.0),
        sensor_distance_mm: 1.0,
    };
    let untilted = sim_rig(lens, &Pose::fronto_parallel(1.0));
    let image = untilted.conjugate(&Vector3::new(0.0, 0.0, -distance))?;
    pose.sensor_distance_mm = image.z;
    Imaging::new(lens, &pose).ok().map(|_| (pose, distance))
}

#[test]
fn chief_ray_points_and_conjugates_match_the_ray_trace() {
    let mut rng = SmallRng::seed_from_u64(3);
    let mut checked = 0;
    while checked < 300 {
        let lens = random_lens(&mut rng);
        let Some((pose, distance)) = random_pose(&mut rng, &lens) else {
            continue;
        };
        let im = Imaging::new(&lens, &pose).unwrap();
        let projector = im.projector();
        let rig = sim_rig(&lens, &pose);
        for _ in 0..20 {
            let x = Vector3::new(
                rng.gen_range(-0.3..0.3) * distance,
                rng.gen_range(-0.3..0.3) * distance,
                -distance * rng.gen_range(0.7..1.3),
            );
            let Some(truth) = rig.chief_ray_image(&x) else {
                continue;
            };
            let Some(model) = im.chief_ray_image(&x) else {
                panic!("model lost the chief ray of {x} that the trace finds at {truth}")
            };
            let scale = truth.norm().max(1.0);
            assert!(
                (model - truth).norm() < TOL_MM * scale,
                "chief ray {model} vs {truth}"
            );
            let batched = Vector2::from(projector.project(&x.into()));
            assert!(
                (batched - truth).norm() < TOL_MM * scale,
                "batched {batched} vs {truth}"
            );
            let conj_truth = rig.conjugate(&x).unwrap();
            let conj = im.conjugate(&x).unwrap();
            let scale = conj_truth.norm().max(1.0);
            assert!(
                (conj - conj_truth).norm() < TOL_MM * scale,
                "conjugate {conj} vs {conj_truth}"
            );
            checked += 1;
        }
    }
}

#[test]
fn blur_ellipse_is_the_traced_ray_bundle() {
    let mut rng = SmallRng::seed_from_u64(11);
    let mut checked = 0;
    while checked < 200 {
        let lens = random_lens(&mut rng);
        let Some((pose, distance)) = random_pose(&mut rng, &lens) else {
            continue;
        };
        let im = Imaging::new(&lens, &pose).unwrap();
        let rig = sim_rig(&lens, &pose);
        let x = Vector3::new(
            rng.gen_range(-0.2..0.2) * distance,
            rng.gen_range(-0.2..0.2) * distance,
            -distance * rng.gen_range(0.8..1.25),
        );
        let Some(b) = blur_spot(&im, &x) else {
            continue;
        };
        // Rays through the rim of the entrance pupil land on the rim of the blur ellipse.
        let rim = rig.spot(&x, 1, 64);
        if rim.len() < 65 {
            continue;
        }
        let (s, c) = b.angle_rad.sin_cos();
        let center = Vector2::from(b.center_mm);
        for p in &rim[1..] {
            let d = p - center;
            let (u, v) = (d.x * c + d.y * s, -d.x * s + d.y * c);
            let level = (u / b.semi_major_mm).powi(2) + (v / b.semi_minor_mm).powi(2);
            assert!(
                (level - 1.0).abs() < 1e-6,
                "rim point off the ellipse: level {level}"
            );
        }
        let traced = spot_diameter(&rim);
        assert!(
            (traced - b.diameter_mm()).abs() < 1e-3 * b.diameter_mm() + TOL_MM,
            "diameter {} vs traced {traced}",
            b.diameter_mm()
        );
        checked += 1;
    }
}

fn random_plane(rng: &mut SmallRng, f: f64) -> Plane {
    let tilt = deg(rng, 25.0);
    let swing = deg(rng, 25.0);
    let n = Vector3::new(swing.sin(), -tilt.sin(), 1.0);
    let distance = rng.gen_range(5.0..20.0) * f;
    Plane::through(&Vector3::new(0.0, 0.0, -distance), &n).unwrap()
}

/// Bundles from points of the requested plane must converge on the sensor of the solved pose.
fn assert_plane_is_sharp(lens: &Lens, pose: &Pose, plane: &Plane, half_extent: f64) {
    let rig = sim_rig(lens, pose);
    let (u, v) = plane.basis();
    let c = plane.project(&Vector3::zeros());
    for (a, b) in [(0.0, 0.0), (1.0, 0.0), (0.0, -1.0), (-0.7, 0.7)] {
        let x = c + (u * a + v * b) * half_extent;
        let spot = rig.spot(&x, 3, 12);
        let d = spot_diameter(&spot);
        let scale = spot[0].norm().max(1.0);
        assert!(d < TOL_MM * scale, "spot of {d} mm at {x} for {pose:?}");
    }
}

#[test]
fn solved_poses_focus_the_requested_plane_in_the_ray_trace() {
    let mut rng = SmallRng::seed_from_u64(5);
    let axis_sets: [&[Axis]; 5] = [
        &[Axis::SensorTilt, Axis::SensorSwing, Axis::SensorDistance],
        &[Axis::LensTilt, Axis::LensSwing, Axis::SensorDistance],
        &[
            Axis::LensTilt,
            Axis::SensorTilt,
            Axis::SensorSwing,
            Axis::SensorDistance,
        ],
        &[
            Axis::LensTilt,
            Axis::LensSwing,
            Axis::SensorSwing,
            Axis::SensorDistance,
        ],
        &Axis::ALL,
    ];
    let mut solved = [0usize; 5];
    let mut tried = [0usize; 5];
    for case in 0..250 {
        let lens = random_lens(&mut rng);
        let plane = random_plane(&mut rng, lens.focal_length_mm);
        let k = case % axis_sets.len();
        let untilted = sim_rig(&lens, &Pose::fronto_parallel(1.0));
        let z0 = untilted
            .conjugate(&plane.project(&Vector3::zeros()))
            .unwrap()
            .z;
        let current = Pose::fronto_parallel(z0);
        if Imaging::new(&lens, &current).is_err() {
            continue;
        }
        let mut target = FocusTarget::on_plane(plane, &Vector3::zeros());
        if k == 4 {
            target.framing_mm = Some(Vector2::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            ));
        }
        let problem = FocusProblem {
            lens,
            current,
            axes: AxisSet::of(axis_sets[k]),
            limits: Limits::none(),
            target,
        };
        tried[k] += 1;
        let sol = solve_focus(&problem);
        if !sol.reachable {
            continue;
        }
        solved[k] += 1;
        assert!(Imaging::new(&lens, &sol.pose).is_ok(), "{sol:?}");
        assert_plane_is_sharp(&lens, &sol.pose, &plane, target.half_extent_mm);
        if let Some(goal) = target.framing_mm {
            // Framing is a best effort (with the pivot at the pupils lens rotation barely moves
            // the image field), but the error the solver reports must be the true one.
            let rig = sim_rig(&lens, &sol.pose);
            let at = rig.chief_ray_image(&target.center).unwrap();
            let reported = sol.framing_error_mm.unwrap();
            assert!(
                (at - goal - reported).norm() < 1e-9,
                "framing {at} vs {goal}: {sol:?}"
            );
        }
    }
    // Every axis set that can reach a plane (three degrees of freedom) must reach nearly all.
    for k in 0..axis_sets.len() {
        assert!(
            solved[k] * 100 >= tried[k] * 95,
            "axis set {k}: solved {} of {}",
            solved[k],
            tried[k]
        );
    }
}

#[test]
fn pose_to_plane_of_focus_to_pose_round_trips() {
    let mut rng = SmallRng::seed_from_u64(9);
    let mut checked = 0;
    let mut other_roots = 0;
    while checked < 200 {
        let lens = random_lens(&mut rng);
        let Some((pose, _)) = random_pose(&mut rng, &lens) else {
            continue;
        };
        let im = Imaging::new(&lens, &pose).unwrap();
        let Some(posf) = im.plane_of_sharp_focus() else {
            continue;
        };
        // Only planes a camera is used for: in front of the lens, within 60 deg of fronto-parallel.
        // (For wilder planes more than one lens pose can give the same plane of focus.)
        if posf.offset_mm >= 0.0 || posf.normal.z < 0.5 {
            continue;
        }
        // Solve A from a pose with the right lens and a wrong sensor.
        let mut start = pose;
        start.sensor_tilt = 0.0;
        start.sensor_swing = 0.0;
        start.sensor_distance_mm *= 1.1;
        let a = solve_sensor(&lens, &start, &posf).unwrap();
        assert!((a.sensor_tilt - pose.sensor_tilt).abs() < 1e-9);
        assert!((a.sensor_swing - pose.sensor_swing).abs() < 1e-9);
        assert!(
            (a.sensor_distance_mm - pose.sensor_distance_mm).abs() < 1e-9 * pose.sensor_distance_mm
        );
        // Solve B from a pose with the right sensor orientation and the lens 0.5 deg off. With a
        // pivot far from H several lens poses can focus one plane (they can lie within a degree
        // of each other); the solver takes the one nearest the start, so it returns the original
        // pose unless another exact solution lies nearer still.
        let mut start = pose;
        start.lens_tilt += 0.5f64.to_radians();
        start.lens_swing -= 0.5f64.to_radians();
        if let Some(b) = solve_lens(&lens, &start, &posf) {
            let same = (b.lens_tilt - pose.lens_tilt).abs() < 1e-9
                && (b.lens_swing - pose.lens_swing).abs() < 1e-9
                && (b.sensor_distance_mm - pose.sensor_distance_mm).abs()
                    < 1e-9 * pose.sensor_distance_mm;
            if !same {
                let dist = |p: &Pose| {
                    (p.lens_tilt - start.lens_tilt).abs() + (p.lens_swing - start.lens_swing).abs()
                };
                assert!(
                    dist(&b) <= dist(&pose) + 1e-12,
                    "{b:?} vs {pose:?} for {lens:?}"
                );
                assert_plane_is_sharp(&lens, &b, &posf, 0.05 * posf.offset_mm.abs());
                other_roots += 1;
            }
        } else {
            panic!("solve B found no pose for a plane that {pose:?} focuses ({lens:?})");
        }
        // And the plane of focus really is sharp in the trace.
        assert_plane_is_sharp(&lens, &pose, &posf, 0.05 * posf.offset_mm.abs());
        checked += 1;
    }
    // Nearby second solutions are the exception, not the rule.
    assert!(
        other_roots * 20 <= checked,
        "{other_roots} of {checked} round trips found another root"
    );
}

/// Seed 000 Table 3.1. The thesis prints the world points and image points but not all the
/// parameters; fitting Eq. 3.27 to the table recovers them as round numbers: f = 24 mm,
/// m_p = 2, d_e = -5 mm, d'_e = -25 mm, alpha = (-20, 10) deg, beta = (15, -5) deg, and the
/// sensor pivot at the untilted image of the plane z = -509 mm (z'_o = 24.1707 mm).
#[test]
fn reproduces_seed_table_3_1() {
    let lens = Lens {
        focal_length_mm: 24.0,
        pupil_magnification: 2.0,
        entrance_pupil_mm: -5.0,
        exit_pupil_mm: -25.0,
        f_number: 4.0,
    };
    let untilted = sim_rig(&lens, &Pose::fronto_parallel(1.0));
    let z_o = untilted
        .conjugate(&Vector3::new(0.0, 0.0, -509.0))
        .unwrap()
        .z;
    assert!((z_o - 24.1707).abs() < 1e-4, "{z_o}");
    let pose = Pose {
        lens_tilt: -20f64.to_radians(),
        lens_swing: 10f64.to_radians(),
        sensor_tilt: 15f64.to_radians(),
        sensor_swing: -5f64.to_radians(),
        sensor_distance_mm: z_o,
    };
    let im = Imaging::new(&lens, &pose).unwrap();
    let rig = sim_rig(&lens, &pose);
    let table = [
        ([0.0, 0.0, -509.0], [-0.3108, -0.6291]),
        ([10.0, -10.0, -509.0], [-0.8003, -0.0863]),
        ([-50.0, 50.0, -509.0], [2.1291, -3.3352]),
        ([70.71, 70.71, -509.0], [-4.2013, -5.0221]),
        ([100.0, 0.0, -509.0], [-5.5251, -1.0101]),
        ([0.0, 100.0, -509.0], [-0.6031, -6.4387]),
        ([100.0, 100.0, -509.0], [-5.8238, -6.8542]),
    ];
    for (x, printed) in table {
        let x = Vector3::from(x);
        let model = im.chief_ray_image(&x).unwrap();
        let traced = rig.chief_ray_image(&x).unwrap();
        for k in 0..2 {
            assert!(
                (model[k] - printed[k]).abs() <= 5e-5,
                "{x}: model {model} vs {printed:?}"
            );
            assert!(
                (traced[k] - printed[k]).abs() <= 5e-5,
                "{x}: trace {traced} vs {printed:?}"
            );
        }
        assert!((model - traced).norm() < 1e-12);
    }
}
