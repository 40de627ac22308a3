//! Shared fixtures and the measurement loop behind `scheimd optics bench` and the criterion
//! benches: one place defines what "the projection benchmark" is, so the two report the same
//! thing.

use crate::optics::imaging::chief_ray_image_naive;
use crate::optics::{
    plan_volume, solve_focus, Axis, AxisSet, CaptureVolume, FocusProblem, FocusTarget, Imaging,
    Lens, Limits, Plane, Pose, SensorGrid, VolumeProblem,
};
use nalgebra::{Vector2, Vector3};
use serde::Serialize;
use std::hint::black_box;
use std::time::{Duration, Instant};

/// The 150 mm iris lens of OPTICS.md's worked example, with its pivot 5 mm behind the entrance
/// pupil and a pupil magnification away from 1, so that no term of the model vanishes.
pub fn iris_lens() -> Lens {
    Lens {
        focal_length_mm: 150.0,
        pupil_magnification: 0.85,
        entrance_pupil_mm: -5.0,
        exit_pupil_mm: 20.0,
        f_number: 4.0,
    }
}

pub fn iris_sensor() -> SensorGrid {
    SensorGrid {
        pixel_pitch_um: 3.45,
        width_px: 2048,
        height_px: 1536,
        pivot_px: None,
    }
}

/// A tilted, swung pose focused near 2 m.
pub fn tilted_pose() -> Pose {
    Pose {
        lens_tilt: 4f64.to_radians(),
        lens_swing: -2f64.to_radians(),
        sensor_tilt: 3f64.to_radians(),
        sensor_swing: 1.5f64.to_radians(),
        sensor_distance_mm: 170.0,
    }
}

/// `n` points spread over a 400 x 300 x 600 mm box around 2 m, deterministic.
pub fn world_points(n: usize) -> Vec<[f64; 3]> {
    let mut s: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    (0..n)
        .map(|_| [400.0 * next(), 300.0 * next(), -2000.0 + 600.0 * next()])
        .collect()
}

/// A plane tilted 26.6 deg, from a fronto-parallel start. With all five axes the target centre
/// must also land where it images at a reference pose (lens at 5 deg tilt, -3 deg swing, the
/// sensor from Solve A), so that the framing is known to be reachable.
pub fn focus_problem(axes: &[Axis]) -> FocusProblem {
    let plane = Plane::new(Vector3::new(0.0, -0.5, 1.0), -1900.0).expect("plane");
    let mut target = FocusTarget::on_plane(plane, &Vector3::new(0.0, 0.0, -2000.0));
    if axes.len() == 5 {
        let mut reference = Pose::fronto_parallel(165.0);
        reference.lens_tilt = 5f64.to_radians();
        reference.lens_swing = -3f64.to_radians();
        let reference = crate::optics::solve::solve_sensor(&iris_lens(), &reference, &plane)
            .expect("reference pose");
        target.framing_mm =
            Imaging::new_unchecked(&iris_lens(), &reference).chief_ray_image(&target.center);
    }
    FocusProblem {
        lens: iris_lens(),
        current: Pose::fronto_parallel(165.0),
        axes: AxisSet::of(axes),
        limits: Limits::none(),
        target,
    }
}

/// An iris volume 300 x 200 x 400 mm at 2 m, a 20 um circle of confusion.
pub fn volume_problem(grid: usize) -> VolumeProblem {
    VolumeProblem {
        lens: iris_lens(),
        sensor: iris_sensor(),
        current: Pose::fronto_parallel(165.0),
        volume: CaptureVolume {
            center: Vector3::new(0.0, 0.0, -2000.0),
            size: Vector3::new(300.0, 200.0, 400.0),
        },
        coc_mm: 0.02,
        axes: AxisSet::of(&[Axis::LensTilt, Axis::SensorDistance]),
        limits: Limits::none(),
        grid: [grid; 3],
        framing_mm: Vector2::zeros(),
        overlap: 0.0,
    }
}

/// Iris volumes for the sweep-length figures: config/examples/volume.json (2 m, 60 x 40 x 300 mm,
/// c 20 um, f/4) and three others (far and wide; near and deep at f/2.8; far and deep at f/8),
/// each with a 20 x 20 x 20 grid and no soft limits on the two swept axes.
pub fn iris_volumes() -> Vec<(&'static str, VolumeProblem)> {
    let make = |center_z: f64, size: [f64; 3], coc_um: f64, f_number: f64| {
        let mut p = volume_problem(20);
        p.lens.f_number = f_number;
        p.volume = CaptureVolume {
            center: Vector3::new(0.0, 0.0, center_z),
            size: Vector3::from(size),
        };
        p.coc_mm = coc_um * 1e-3;
        p
    };
    vec![
        (
            "example_2m_60x40x300",
            make(-2000.0, [60.0, 40.0, 300.0], 20.0, 4.0),
        ),
        (
            "far_2.6m_80x50x250",
            make(-2600.0, [80.0, 50.0, 250.0], 20.0, 4.0),
        ),
        (
            "near_1.2m_30x20x400_f2.8",
            make(-1200.0, [30.0, 20.0, 400.0], 15.0, 2.8),
        ),
        (
            "far_3m_100x80x600_f8",
            make(-3000.0, [100.0, 80.0, 600.0], 30.0, 8.0),
        ),
    ]
}

/// Frames of one planned sweep against the lower bound for its family.
#[derive(Debug, Clone, Serialize)]
pub struct SweepLength {
    pub volume: &'static str,
    pub kind: crate::optics::volume::SweepKind,
    pub frames: usize,
    pub lower_bound_frames: usize,
    pub dof_integral: f64,
    pub covered_fraction: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct OpticsBenchReport {
    pub points: usize,
    /// Batched [`crate::optics::Projector`], one thread.
    pub projection_points_per_second: f64,
    /// Eq. 3.27 evaluated from scratch per point, one thread.
    pub naive_points_per_second: f64,
    pub batched_over_naive: f64,
    pub focus_closed_form_sensor_us: f64,
    pub focus_closed_form_lens_us: f64,
    /// Four axes (lens tilt, sensor tilt, swing, distance): prioritized Gauss-Newton.
    pub focus_general_4_axes_us: f64,
    /// All five axes with framing.
    pub focus_general_5_axes_us: f64,
    /// The sensor distance alone, a frontal plane at 2 m from a start inside the focal length:
    /// the closed form.
    pub focus_distance_frontal_us: f64,
    /// The sensor distance alone, the tilted plane (unreachable): the search over the travel.
    pub focus_distance_tilted_us: f64,
    /// Lens tilt, sensor tilt and distance (Gauss-Newton, reached).
    pub focus_general_3_axes_us: f64,
    /// Three angles, the distance fixed, a plane they cannot reach: every seed is tried.
    pub focus_unreachable_3_angles_us: f64,
    /// 20 x 20 x 20 grid, best pose + focal sweep + tilt sweep, on a 300 x 200 x 400 mm box at
    /// 2 m (wider than the field of view, so planned where it is seen).
    pub volume_plan_20_ms: f64,
    /// The best single pose and its coverage alone, without sweeps, on the same grid: what the
    /// operator's page asks for while the volume is dragged (`"sweeps": false`).
    pub volume_single_pose_20_ms: f64,
    /// The same for config/examples/volume.json's box (60 x 40 x 300 mm, within the view).
    pub volume_plan_example_ms: f64,
    /// Frames of each planned sweep against its lower bound, for [`iris_volumes`].
    pub sweep_lengths: Vec<SweepLength>,
}

/// Runs `f` repeatedly for at least `budget`, returns the mean seconds per call.
fn time_per_call(budget: Duration, mut f: impl FnMut()) -> f64 {
    f();
    let mut calls = 0u64;
    let start = Instant::now();
    while start.elapsed() < budget || calls == 0 {
        f();
        calls += 1;
    }
    start.elapsed().as_secs_f64() / calls as f64
}

/// The whole optics benchmark; `budget` is the time spent on each figure.
pub fn run_optics_bench(points: usize, budget: Duration) -> OpticsBenchReport {
    let lens = iris_lens();
    let pose = tilted_pose();
    let pts = world_points(points);
    let mut out = vec![[0.0; 2]; points];
    let batched = time_per_call(budget, || {
        let pr = Imaging::new_unchecked(&lens, &pose).projector();
        pr.project_into(black_box(&pts), &mut out);
        black_box(&out);
    });
    let naive = time_per_call(budget, || {
        for (x, o) in pts.iter().zip(out.iter_mut()) {
            *o = chief_ray_image_naive(black_box(&lens), black_box(&pose), x)
                .unwrap_or([f64::NAN; 2]);
        }
        black_box(&out);
    });
    let solve = |axes: &[Axis]| {
        let problem = focus_problem(axes);
        time_per_call(budget, || {
            black_box(solve_focus(black_box(&problem)));
        }) * 1e6
    };
    let vp = volume_problem(20);
    let volume = time_per_call(budget, || {
        black_box(plan_volume(black_box(&vp)));
    }) * 1e3;
    let single_pose = time_per_call(budget, || {
        black_box(crate::optics::volume::plan_single_pose(black_box(&vp)));
    }) * 1e3;
    let volumes = iris_volumes();
    let example = time_per_call(budget, || {
        black_box(plan_volume(black_box(&volumes[0].1)));
    }) * 1e3;
    let sweep_lengths = volumes
        .iter()
        .flat_map(|(name, p)| {
            let plan = plan_volume(p);
            [plan.focal_sweep, plan.tilt_sweep]
                .into_iter()
                .flatten()
                .map(|s| SweepLength {
                    volume: name,
                    kind: s.kind,
                    frames: s.frames.len(),
                    lower_bound_frames: s.figures.lower_bound_frames,
                    dof_integral: s.figures.dof_integral,
                    covered_fraction: s.figures.coverage.covered_fraction,
                })
                .collect::<Vec<_>>()
        })
        .collect();
    OpticsBenchReport {
        points,
        projection_points_per_second: points as f64 / batched,
        naive_points_per_second: points as f64 / naive,
        batched_over_naive: naive / batched,
        focus_closed_form_sensor_us: solve(&[
            Axis::SensorTilt,
            Axis::SensorSwing,
            Axis::SensorDistance,
        ]),
        focus_closed_form_lens_us: solve(&[Axis::LensTilt, Axis::LensSwing, Axis::SensorDistance]),
        focus_general_4_axes_us: solve(&[
            Axis::LensTilt,
            Axis::SensorTilt,
            Axis::SensorSwing,
            Axis::SensorDistance,
        ]),
        focus_general_5_axes_us: solve(&Axis::ALL),
        focus_distance_frontal_us: {
            let mut problem = focus_problem(&[Axis::SensorDistance]);
            problem.current = Pose::fronto_parallel(140.0);
            let plane = Plane::new(Vector3::z(), -2000.0).expect("plane");
            problem.target = FocusTarget::on_plane(plane, &Vector3::new(0.0, 0.0, -2000.0));
            time_per_call(budget, || {
                black_box(solve_focus(black_box(&problem)));
            }) * 1e6
        },
        focus_distance_tilted_us: solve(&[Axis::SensorDistance]),
        focus_general_3_axes_us: solve(&[Axis::LensTilt, Axis::SensorTilt, Axis::SensorDistance]),
        focus_unreachable_3_angles_us: {
            let mut problem = focus_problem(&[Axis::LensTilt, Axis::LensSwing, Axis::SensorTilt]);
            problem.current = Pose::fronto_parallel(140.0);
            time_per_call(budget, || {
                black_box(solve_focus(black_box(&problem)));
            }) * 1e6
        },
        volume_plan_20_ms: volume,
        volume_single_pose_20_ms: single_pose,
        volume_plan_example_ms: example,
        sweep_lengths,
    }
}
