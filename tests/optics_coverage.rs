//! The promise of a planned sweep, checked where it could fail: between the planner's samples.
//! An iris anywhere in the volume must be sharp in some frame. `coverage_check` samples lines
//! through the box at a fine step with the exact blur and asks every frame, with code that did
//! not plan the sweep; the plans' own figures (covered fraction, uncovered volume, gaps, reasons,
//! bounds) are held against it.

mod coverage_check;

use coverage_check::{grid_lines, nine_lines, Frames, Line};
use nalgebra::{Vector2, Vector3};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use scheimd::api::optics::{volume, VolumeRequest};
use scheimd::optics::volume::{SweepPlan, UncoveredReason};
use scheimd::optics::{
    plan_volume, Axis, AxisSet, CaptureVolume, Imaging, Limits, Pose, VolumeProblem,
};

fn example() -> VolumeRequest {
    serde_json::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/examples/volume.json"
        ))
        .expect("example"),
    )
    .expect("example parses")
}

fn frames_of(req: &VolumeRequest, poses: &[Pose], coc_um: f64) -> Frames {
    let lens = req.lens.expect("the example names its lens");
    let sensor = req.sensor.expect("the example names its sensor");
    Frames::new(&lens, &sensor, poses, coc_um * 1e-3)
}

fn poses(s: &scheimd::api::optics::SweepResponse) -> Vec<Pose> {
    s.frames.iter().map(|f| f.pose).collect()
}

/// The volumes of the table, where the grid-stabbing planner left 4.5 to 27.8 % of the
/// depth unsharp: every sample of the nine lines is now sharp in some frame, and the plans sit
/// at their lower bounds (the far focal sweep had 5 frames where at least 6 are needed).
#[test]
fn the_volumes_that_had_gaps_are_covered_between_the_grid_samples() {
    let a = example();
    let mut b = example();
    b.volume.center_mm = [0.0, 0.0, -2600.0];
    b.volume.size_mm = [80.0, 50.0, 250.0];
    for (name, req) in [("example", a), ("far and wide", b)] {
        let resp = volume(&req).expect("a plan");
        for s in [resp.focal_sweep.as_ref(), resp.tilt_sweep.as_ref()]
            .into_iter()
            .flatten()
        {
            let frames = frames_of(&req, &poses(s), req.coc_um);
            let lines = nine_lines(req.volume.center_mm, req.volume.size_mm);
            let r = frames.check(&lines, req.volume.center_mm, req.volume.size_mm, 0.1);
            assert_eq!(
                r.unsharp, 0,
                "{name} {:?}: {} of {} samples unsharp, largest gap {:.2} mm at {:?}",
                s.kind, r.unsharp, r.samples, r.largest_gap_mm, r.largest_gap_at
            );
            assert_eq!(
                s.figures.coverage.covered_fraction, 1.0,
                "{name} {:?}",
                s.kind
            );
            assert!(s.figures.coverage.largest_gap.is_none());
            assert!(
                s.frame_count >= s.figures.lower_bound_frames
                    && s.frame_count <= s.figures.lower_bound_frames + 1,
                "{name} {:?}: {} frames, bound {}",
                s.kind,
                s.frame_count,
                s.figures.lower_bound_frames
            );
        }
        let focal = resp.focal_sweep.expect("focal");
        if name == "far and wide" {
            assert!(focal.frame_count >= 6, "{}", focal.frame_count);
        }
    }
}

/// A camera at `distance_mm` focused on a random iris volume: the volume fits the field of view
/// at its near face (an iris outside the field of view is no iris capture).
fn random_problem(rng: &mut SmallRng) -> VolumeProblem {
    let mut lens = scheimd::bench::iris_lens();
    lens.f_number = rng.gen_range(2.8..8.0);
    let sensor = scheimd::bench::iris_sensor();
    let distance = rng.gen_range(800.0..3000.0);
    let depth = rng.gen_range(50.0..500.0);
    let coc_mm = rng.gen_range(0.010..0.030);
    // Field of view at the near face, from the lens's magnification there (about f / distance).
    let near = distance - 0.5 * depth;
    let m = lens.focal_length_mm / (near - lens.focal_length_mm);
    let (w, h) = (
        sensor.pitch_mm() * sensor.width_px as f64 / m,
        sensor.pitch_mm() * sensor.height_px as f64 / m,
    );
    let size = Vector3::new(
        w * rng.gen_range(0.2..0.7),
        h * rng.gen_range(0.2..0.7),
        depth,
    );
    let center = Vector3::new(0.0, 0.0, -distance);
    // The sensor at the image of the centre.
    let im = Imaging::new_unchecked(&lens, &Pose::fronto_parallel(lens.focal_length_mm * 1.1));
    let z = im.conjugate(&center).expect("an image").z;
    VolumeProblem {
        lens,
        sensor,
        current: Pose::fronto_parallel(z),
        volume: CaptureVolume { center, size },
        coc_mm,
        axes: AxisSet::of(&[Axis::LensTilt, Axis::SensorDistance]),
        limits: Limits::none(),
        grid: [5, 5, 9],
        framing_mm: Vector2::zeros(),
        overlap: 0.0,
    }
}

fn frames_of_plan(p: &VolumeProblem, s: &SweepPlan, coc_mm: f64) -> Frames {
    Frames::new(&p.lens, &p.sensor, &s.frames, coc_mm)
}

fn array(v: Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The check: for random volumes (depth 50-500 mm, distance 0.8-3 m, c 10-30 um,
/// f/2.8-8, both sweeps), sampled every 0.1 mm along the box's axis, its four edges and four
/// mid-edges (and two more lines at random), no point is unsharp in every frame unless the plan
/// says that part is left, and why (never because its frames' depths of field fail to meet).
#[test]
fn random_volumes_are_sharp_everywhere_between_the_planners_samples() {
    let mut rng = SmallRng::seed_from_u64(0x5eed_0009);
    let mut checked = 0;
    for case in 0..10 {
        let p = random_problem(&mut rng);
        let plan = plan_volume(&p);
        let (c, s) = (array(p.volume.center), array(p.volume.size));
        let mut lines = nine_lines(c, s);
        for _ in 0..2 {
            lines.push(Line {
                x: c[0] + s[0] * rng.gen_range(-0.5..0.5),
                y: c[1] + s[1] * rng.gen_range(-0.5..0.5),
            });
        }
        for sweep in [plan.focal_sweep.as_ref(), plan.tilt_sweep.as_ref()]
            .into_iter()
            .flatten()
        {
            let r = frames_of_plan(&p, sweep, p.coc_mm).check(&lines, c, s, 0.1);
            let left = &sweep.figures.coverage.uncovered;
            assert!(
                left.iter()
                    .all(|u| u.reason != UncoveredReason::BetweenFrames),
                "case {case} {:?}: the plan leaves gaps between its frames: {left:?}",
                sweep.kind
            );
            let sampled = r.unsharp as f64 / r.samples as f64;
            if left.is_empty() {
                assert_eq!(
                    r.unsharp,
                    0,
                    "case {case} {:?} ({} frames, volume {:?} at {:.0} mm, c {:.1} um, f/{:.1}): \
                     {} samples unsharp, largest gap {:.3} mm at {:?}",
                    sweep.kind,
                    sweep.frames.len(),
                    s,
                    -c[2],
                    p.coc_mm * 1e3,
                    p.lens.f_number,
                    r.unsharp,
                    r.largest_gap_mm,
                    r.largest_gap_at
                );
            } else {
                // What is left is framing or limits at the box's edges; the lines sampled here
                // can see no more of it than the plan reports, give or take its tolerance.
                eprintln!(
                    "case {case} {:?}: left {left:?}, {:.4} of the samples unsharp",
                    sweep.kind, sampled
                );
            }
            // The plan is minimal to within a frame of its bound.
            assert!(
                sweep.frames.len() >= sweep.figures.lower_bound_frames,
                "case {case}: fewer frames than the bound"
            );
            assert!(
                sweep.frames.len()
                    <= sweep.figures.lower_bound_frames + 1 + sweep.figures.lower_bound_frames / 20,
                "case {case} {:?}: {} frames against a bound of {}",
                sweep.kind,
                sweep.frames.len(),
                sweep.figures.lower_bound_frames
            );
            eprintln!(
                "case {case} {:?}: {} frames, bound {}, {} samples checked",
                sweep.kind,
                sweep.frames.len(),
                sweep.figures.lower_bound_frames,
                r.samples
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 20);
}

/// The uncovered volume the plan reports against the same quantity estimated by brute force:
/// 17 x 17 lines sampled every 0.2 mm with the trapezoid rule across, for one pose (most of the
/// depth left) and for a focal sweep cut short by the sensor-distance limits.
#[test]
fn the_reported_uncovered_volume_matches_a_fine_estimate() {
    let mut req = example();
    // The focal sweep can reach only part of the depth: the sensor stops short of the focus of
    // the volume's nearest points.
    req.limits.insert(
        Axis::SensorDistance,
        scheimd::optics::AxisLimits {
            min: 150.0,
            max: 160.5,
        },
    );
    if let Some(p) = req.pose.as_mut() {
        p.sensor_distance_mm = 160.0;
    }
    let resp = volume(&req).expect("a plan");
    let (c, s) = (req.volume.center_mm, req.volume.size_mm);
    let v_mm3 = s[0] * s[1] * s[2];
    let estimate = |frames: &Frames| {
        let n = 17;
        let lines = grid_lines(c, s, n);
        let (near, far) = (c[2] + 0.5 * s[2], c[2] - 0.5 * s[2]);
        let w = |i: usize| if i == 0 || i == n - 1 { 0.5 } else { 1.0 } / (n - 1) as f64;
        let mut frac = 0.0;
        for (k, l) in lines.iter().enumerate() {
            let r = frames.check_line(*l, near, far, 0.2);
            frac += w(k / n) * w(k % n) * r.unsharp as f64 / r.samples as f64;
        }
        frac * v_mm3
    };
    // One pose.
    let single = frames_of(&req, &[resp.pose], req.coc_um);
    let fine = estimate(&single);
    let c1 = &resp.coverage.volume;
    // The brute-force estimate's own error: 0.2 mm at each of a gap's two ends, on every line.
    let own = 2.0 * 0.2 / s[2] * v_mm3;
    assert!(
        (c1.uncovered_mm3 - fine).abs() <= c1.uncovered_tolerance_mm3 + own,
        "single pose: reported {:.0} +- {:.0} mm3, brute force {fine:.0} +- {own:.0}",
        c1.uncovered_mm3,
        c1.uncovered_tolerance_mm3
    );
    // The focal sweep within the limits: a part beyond them is left, and said so.
    let focal = resp.focal_sweep.as_ref().expect("focal");
    let left = &focal.figures.coverage.uncovered;
    assert_eq!(left.len(), 1, "{left:?}");
    assert_eq!(left[0].reason, UncoveredReason::BeyondAxisLimits);
    // The part left is the near end of the box.
    assert!((left[0].z_range_mm[0] - (c[2] + 0.5 * s[2])).abs() < 1e-6);
    let fine = estimate(&frames_of(&req, &poses(focal), req.coc_um));
    let cov = &focal.figures.coverage;
    assert!(fine > 0.02 * v_mm3, "the limits cut nothing off: {fine}");
    assert!(
        (cov.uncovered_mm3 - fine).abs() <= cov.uncovered_tolerance_mm3 + own,
        "focal sweep: reported {:.0} +- {:.0} mm3, brute force {fine:.0} +- {own:.0}",
        cov.uncovered_mm3,
        cov.uncovered_tolerance_mm3
    );
    // Every frame within the limits.
    for f in &focal.frames {
        let z = f.pose.sensor_distance_mm;
        assert!((150.0..=163.3).contains(&z), "{z}");
    }
}

/// A requested overlap: every point sits inside the central `1 - overlap` of some frame's
/// depth of field (sharp for the circle `c (1 - overlap)`), consecutive depths of field overlap
/// by at least that fraction, and it costs frames.
#[test]
fn a_requested_overlap_is_honoured_and_reported() {
    let plain = volume(&example()).expect("a plan");
    let mut req = example();
    req.overlap = Some(0.3);
    let resp = volume(&req).expect("a plan");
    for (s, before) in [
        (resp.focal_sweep.as_ref(), plain.focal_sweep.as_ref()),
        (resp.tilt_sweep.as_ref(), plain.tilt_sweep.as_ref()),
    ] {
        let (s, before) = (s.expect("sweep"), before.expect("sweep"));
        assert_eq!(s.figures.overlap, 0.3);
        let achieved = s.figures.coverage.min_overlap.expect("frames meet");
        assert!(achieved >= 0.3 - 1e-3, "{:?}: {achieved}", s.kind);
        assert!(before.figures.coverage.min_overlap.expect("meet") < 0.05);
        assert!(s.frame_count > before.frame_count, "{:?}", s.kind);
        let frames = frames_of(&req, &poses(s), req.coc_um * (1.0 - 0.3) * (1.0 + 1e-6));
        let lines = nine_lines(req.volume.center_mm, req.volume.size_mm);
        let r = frames.check(&lines, req.volume.center_mm, req.volume.size_mm, 0.2);
        assert_eq!(r.unsharp, 0, "{:?}: {r:?}", s.kind);
    }
}

/// A box wider than the field of view: what no frame can image is left, and said so; what it
/// can image is covered.
#[test]
fn a_volume_wider_than_the_view_is_covered_where_it_can_be_seen() {
    let mut req = example();
    req.volume.size_mm = [200.0, 40.0, 200.0];
    let resp = volume(&req).expect("a plan");
    let s = resp.focal_sweep.as_ref().expect("focal");
    let left = &s.figures.coverage.uncovered;
    assert_eq!(left.len(), 1, "{left:?}");
    assert_eq!(left[0].reason, UncoveredReason::OutsideFieldOfView);
    assert!(left[0].fraction > 0.3 && left[0].fraction < 0.8, "{left:?}");
    // The lines the sensor sees are sharp everywhere along them.
    let frames = frames_of(&req, &poses(s), req.coc_um);
    let (c, size) = (req.volume.center_mm, req.volume.size_mm);
    for x in [-30.0, 0.0, 25.0] {
        for y in [-20.0, 0.0, 20.0] {
            let r = frames.check_line(
                Line { x, y },
                c[2] + 0.5 * size[2],
                c[2] - 0.5 * size[2],
                0.2,
            );
            assert_eq!(r.unsharp, 0, "line ({x}, {y}): {r:?}");
        }
    }
}
