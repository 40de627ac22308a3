//! Volume plans checked against the simulator's ray tracer: every point a plan calls sharp must
//! be sharp when its ray bundle is traced, and the sweeps must be minimal.

use nalgebra::{Vector2, Vector3};
use scheim_sim::raytrace::{spot_diameter, OpticalRig};
use scheimd::hardware::sim_camera::optical_rig;
use scheimd::optics::{
    plan_volume, Axis, AxisSet, CaptureVolume, Lens, Limits, Pose, SensorGrid, SweepPlan,
    VolumeProblem,
};

fn lens() -> Lens {
    scheimd::bench::iris_lens()
}

fn problem(axes: &[Axis]) -> VolumeProblem {
    VolumeProblem {
        lens: lens(),
        sensor: SensorGrid {
            pixel_pitch_um: 3.45,
            width_px: 2048,
            height_px: 1536,
            pivot_px: None,
        },
        current: Pose::fronto_parallel(165.0),
        volume: CaptureVolume {
            center: Vector3::new(0.0, 0.0, -2000.0),
            size: Vector3::new(60.0, 40.0, 200.0),
        },
        coc_mm: 0.02,
        axes: AxisSet::of(axes),
        limits: Limits::none(),
        grid: [5, 5, 15],
        framing_mm: Vector2::zeros(),
        overlap: 0.0,
    }
}

fn rig(pose: &Pose) -> OpticalRig {
    optical_rig(&lens(), pose)
}

/// Sharp in the ray trace: the traced spot fits in the circle of confusion (with 0.5 % for the
/// finite sampling of the pupil rim) and the chief ray lands on the sensor.
fn traced_sharp(p: &VolumeProblem, pose: &Pose, x: &Vector3<f64>) -> bool {
    let r = rig(pose);
    let Some(c) = r.chief_ray_image(x) else {
        return false;
    };
    p.sensor.contains_mm(&c) && spot_diameter(&r.spot(x, 1, 90)) <= p.coc_mm * 1.005
}

fn assert_sweep_covers_in_the_trace(p: &VolumeProblem, sweep: &SweepPlan) {
    assert_eq!(sweep.figures.coverage.covered_fraction, 1.0, "{sweep:?}");
    let points = p.volume.grid(p.grid);
    for x in &points {
        assert!(
            sweep.frames.iter().any(|f| traced_sharp(p, f, x)),
            "{x} is sharp in no frame of the traced {:?} sweep",
            sweep.kind
        );
    }
}

#[test]
fn focal_and_tilt_sweeps_cover_the_volume_in_the_ray_trace() {
    let p = problem(&[Axis::LensTilt, Axis::SensorDistance]);
    let plan = plan_volume(&p);
    assert!(plan.focus.reachable);
    // One pose cannot hold 200 mm of depth at 2 m with a 26 mm depth of field...
    assert!(plan.coverage.volume.covered_fraction < 1.0);
    assert!(plan.coverage.sharp > 0);
    // ...so both sweeps are needed, and both must be true to physics.
    let focal = plan.focal_sweep.as_ref().expect("focal sweep");
    let tilt = plan.tilt_sweep.as_ref().expect("tilt sweep");
    assert!(focal.frames.len() > 1);
    assert_sweep_covers_in_the_trace(&p, focal);
    assert_sweep_covers_in_the_trace(&p, tilt);
    // The focal sweep steps the sensor distance only.
    for f in &focal.frames {
        assert_eq!(f.lens_tilt, plan.focus.pose.lens_tilt);
    }
}

#[test]
fn single_pose_coverage_agrees_with_the_ray_trace() {
    let p = problem(&[Axis::LensTilt, Axis::SensorDistance]);
    let plan = plan_volume(&p);
    let points = p.volume.grid(p.grid);
    let traced = points
        .iter()
        .filter(|x| traced_sharp(&p, &plan.focus.pose, x))
        .count();
    // The trace's 0.5 % margin can only admit points at the very edge of the threshold.
    assert!(
        traced >= plan.coverage.sharp,
        "traced {traced} vs model {}",
        plan.coverage.sharp
    );
    assert!(traced <= plan.coverage.sharp + points.len() / 50);
    // Iris resolution near the OPTICS.md worked example's 259 px at 2 m.
    assert!(plan.coverage.iris_px_min > 200.0 && plan.coverage.iris_px_max < 320.0);
}

#[test]
fn a_rig_without_a_distance_axis_gets_no_sweeps() {
    let p = problem(&[Axis::LensTilt]);
    let plan = plan_volume(&p);
    assert!(plan.focal_sweep.is_none() && plan.tilt_sweep.is_none());
}
