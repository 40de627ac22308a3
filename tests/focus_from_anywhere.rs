//! Focus from anywhere: whether a plane is reached, and where the distance alone puts the
//! sensor, must not depend on where the axes stand when the solve starts.
//!
//! For every lens of config/lenses and of the example requests (and a 75 mm lens), planes at three distances and
//! three tilts, and every set of free axes: starts with the sensor inside the focal length, with
//! every free axis at its lower and at its upper soft limit, and at random inside the travel.
//! Every start must agree: all reach the plane (residual within 1e-9 mm, checked by this test
//! against the pose's plane of sharp focus, not the solver's own figure) or none does; and with
//! the sensor distance alone free, every start gives the same distance. Checked with the
//! optics' forward model (`Imaging`), which the solvers invert.

use nalgebra::Vector3;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use scheimd::optics::solve::FocusOutcome;
use scheimd::optics::{
    solve_focus, Axis, AxisSet, FocusProblem, FocusTarget, Imaging, Lens, LensDatasheet, Limits,
    Plane, Pose,
};

const EXACT_MM: f64 = 1e-9;

fn lenses() -> Vec<(String, Lens)> {
    let root = env!("CARGO_MANIFEST_DIR");
    let mut out = Vec::new();
    for entry in std::fs::read_dir(format!("{root}/config/lenses")).expect("config/lenses") {
        let path = entry.expect("an entry").path();
        let text = std::fs::read_to_string(&path).expect("a lens file");
        // A lens file is the model's numbers or a data sheet.
        let lens = serde_json::from_str::<Lens>(&text).unwrap_or_else(|_| {
            let sheet: LensDatasheet = serde_json::from_str(&text).expect("a data sheet");
            Lens::from_datasheet(&sheet).expect("a lens")
        });
        out.push((path.display().to_string(), lens));
    }
    for example in ["focus", "volume", "calibration"] {
        let text = std::fs::read_to_string(format!("{root}/config/examples/{example}.json"))
            .expect("an example");
        let v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
        let lens: Lens = serde_json::from_value(v["lens"].clone()).expect("its lens");
        if !out.iter().any(|(_, l)| *l == lens) {
            out.push((format!("config/examples/{example}.json"), lens));
        }
    }
    // And a 75 mm lens with its pupils off its principal planes (the solver's unit tests'
    // lens), where the distance alone was lost from starts near f.
    out.push((
        "a 75 mm lens".into(),
        Lens {
            focal_length_mm: 75.0,
            pupil_magnification: 0.8,
            entrance_pupil_mm: 5.0,
            exit_pupil_mm: -3.0,
            f_number: 4.0,
        },
    ));
    assert!(out.len() >= 3, "{out:?}");
    out
}

/// Every non-empty set of the five axes.
fn axis_sets() -> Vec<Vec<Axis>> {
    (1u32..32)
        .map(|bits| {
            Axis::ALL
                .iter()
                .enumerate()
                .filter(|(i, _)| bits & (1 << i) != 0)
                .map(|(_, a)| *a)
                .collect()
        })
        .collect()
}

/// A rig's travel for `lens`: +-15 deg, and the sensor from well inside the focal length to
/// three times it (never in front of the exit pupil).
fn limits(lens: &Lens) -> Limits {
    let mut l = Limits::none();
    for a in Axis::ALL {
        if a.is_angular() {
            l.set(a, -15f64.to_radians(), 15f64.to_radians());
        }
    }
    let f = lens.focal_length_mm;
    l.set(
        Axis::SensorDistance,
        (0.6 * f).max(lens.exit_pupil_mm.max(0.0) + 1.0),
        3.0 * f,
    );
    l
}

/// The worst distance of the target's patch (its centre and four points 10 % of its distance
/// away) from the plane of sharp focus at `pose`, by the forward model.
fn residual(lens: &Lens, pose: &Pose, plane: &Plane, center: &Vector3<f64>) -> f64 {
    let Some(posf) = Imaging::new_unchecked(lens, pose).plane_of_sharp_focus() else {
        return f64::INFINITY;
    };
    let (u, v) = plane.basis();
    let r = (0.1 * center.norm()).max(10.0);
    [
        *center,
        center + u * r,
        center - u * r,
        center + v * r,
        center - v * r,
    ]
    .iter()
    .map(|p| posf.signed_distance(p).abs())
    .fold(0.0, f64::max)
}

/// The starts for a free set: the sensor inside f, every free axis at its lower and at its
/// upper limit, and three at random; the other axes stand at `rest`.
fn starts(rest: &Pose, free: &[Axis], lim: &Limits, lens: &Lens, rng: &mut SmallRng) -> Vec<Pose> {
    let mut out = Vec::new();
    if free.contains(&Axis::SensorDistance) {
        let mut p = *rest;
        let (lo, _) = lim.get(Axis::SensorDistance).expect("a distance limit");
        p.sensor_distance_mm = (0.95 * lens.focal_length_mm).max(lo);
        out.push(p);
    }
    for end in [0, 1] {
        let mut p = *rest;
        for &a in free {
            let (lo, hi) = lim.get(a).expect("a limit");
            p.set(a, if end == 0 { lo } else { hi });
        }
        out.push(p);
    }
    for _ in 0..3 {
        let mut p = *rest;
        for &a in free {
            let (lo, hi) = lim.get(a).expect("a limit");
            p.set(a, rng.gen_range(lo..=hi));
        }
        out.push(p);
    }
    out
}

#[test]
fn whether_a_plane_is_reached_does_not_depend_on_where_the_axes_stand() {
    let mut rng = SmallRng::seed_from_u64(39);
    let mut cases = 0;
    let mut reached = 0;
    let mut disagreements = Vec::new();
    for (name, lens) in lenses() {
        let lim = limits(&lens);
        let f = lens.focal_length_mm;
        for distance in [8.0 * f, 18.0 * f, 40.0 * f] {
            for tilt_deg in [0.0f64, 8.0, 20.0] {
                let t = tilt_deg.to_radians();
                let center = Vector3::new(0.0, 0.0, -distance);
                let normal = Vector3::new(0.0, t.sin(), t.cos());
                let plane = Plane::through(&center, &normal).expect("a plane");
                // The rest pose: untilted, the sensor at the frontal conjugate of the centre.
                let rest_d = {
                    let im = Imaging::new_unchecked(&lens, &Pose::fronto_parallel(f * 1.1));
                    let y = im.conjugate(&center).expect("a conjugate");
                    y.z.clamp(lim.get(Axis::SensorDistance).unwrap().0, 3.0 * f)
                };
                let rest = Pose::fronto_parallel(rest_d);
                for free in axis_sets() {
                    cases += 1;
                    let answers: Vec<(Pose, f64, bool, FocusOutcome)> =
                        starts(&rest, &free, &lim, &lens, &mut rng)
                            .into_iter()
                            .map(|start| {
                                let sol = solve_focus(&FocusProblem {
                                    lens,
                                    current: start,
                                    axes: AxisSet::of(&free),
                                    limits: lim,
                                    target: FocusTarget::on_plane(plane, &center),
                                });
                                let r = residual(&lens, &sol.pose, &plane, &center);
                                (sol.pose, r, sol.reachable, sol.outcome)
                            })
                            .collect();
                    let what = format!(
                        "{name}: plane at {distance:.0} mm tilted {tilt_deg} deg, free {free:?}"
                    );
                    for (_, r, reachable, outcome) in &answers {
                        // The solver's word agrees with the forward model's.
                        if *reachable {
                            assert!(*r <= EXACT_MM, "{what}: reachable with residual {r}");
                            assert_eq!(*outcome, FocusOutcome::Reached, "{what}");
                        } else {
                            assert!(
                                matches!(outcome, FocusOutcome::Unreachable(_)),
                                "{what}: {outcome:?}"
                            );
                        }
                    }
                    let n_reached = answers.iter().filter(|a| a.2).count();
                    if n_reached != 0 && n_reached != answers.len() {
                        disagreements.push(format!(
                            "{what}: {n_reached} of {} starts reach it; residuals {:?}",
                            answers.len(),
                            answers.iter().map(|a| a.1).collect::<Vec<_>>()
                        ));
                    }
                    if n_reached == answers.len() {
                        reached += 1;
                    }
                    if free == [Axis::SensorDistance] {
                        let d0 = answers[0].0.sensor_distance_mm;
                        for (p, _, _, _) in &answers {
                            assert!(
                                (p.sensor_distance_mm - d0).abs() < 1e-9,
                                "{what}: the distance depends on the start: {} vs {d0}",
                                p.sensor_distance_mm
                            );
                        }
                        if tilt_deg == 0.0 {
                            assert_eq!(n_reached, answers.len(), "{what}: a frontal plane");
                        }
                    }
                }
            }
        }
    }
    eprintln!("{cases} cases, {reached} reached from every start");
    assert!(
        disagreements.is_empty(),
        "{} of {cases} cases depend on the start:\n{}",
        disagreements.len(),
        disagreements.join("\n")
    );
}

mod common;

/// Over HTTP on the simulated rig, from where homing leaves the sensor (140 mm, inside the
/// 150 mm lens's focal length and below its 145 mm soft limit): the distance alone focuses a
/// frontal plane at 2 m; a plane it cannot reach says why; `apply` of an unreachable answer
/// moves nothing unless the best effort is asked for; and a deep volume with no grid plans.
#[test]
fn over_the_api_focus_from_home_reaches_and_apply_never_surprises() {
    use common::*;
    use serde_json::json;
    let s = serve_rig(scheimd::rig::SimRigOptions::new(temp_storage(
        "focus-anywhere",
    )));
    let addr = s.addr;
    let lens = scheimd::rig::sim_lens();
    let frontal = |z: f64| json!({ "point_mm": [0.0, 0.0, z], "normal": [0.0, 0.0, 1.0] });
    let r = http(
        addr,
        "POST",
        "/v1/optics/focus",
        &json!({ "plane": frontal(-2000.0), "axes": ["sensor_distance"] }).to_string(),
    );
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    assert_eq!(v["reachable"], true, "{v}");
    assert!(v.get("unreachable").is_none(), "{v}");
    // Where the forward model images the plane's centre, untilted.
    let want = Imaging::new_unchecked(&lens, &Pose::fronto_parallel(160.0))
        .conjugate(&Vector3::new(0.0, 0.0, -2000.0))
        .expect("a conjugate")
        .z;
    let got = v["pose"]["sensor_distance_mm"]
        .as_f64()
        .expect("a distance");
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    assert!(
        v["residual_mm"].as_f64().expect("a residual") <= 1e-6,
        "{v}"
    );

    // A plane at 400 mm images past the 195 mm soft limit: unreachable, said why, and an
    // apply moves nothing.
    let before = s.rig.stage_sim.physical_steps();
    let body = json!({ "plane": frontal(-400.0), "axes": ["sensor_distance"], "apply": true });
    let r = http(addr, "POST", "/v1/optics/focus", &body.to_string());
    assert_eq!(r.status, 409, "{}", r.text());
    let p = r.json();
    assert!(
        p["type"].as_str().unwrap_or("").ends_with("/unreachable"),
        "{p}"
    );
    assert_eq!(p["field"], "apply", "{p}");
    assert!(
        p["detail"].as_str().unwrap_or("").contains("soft_limit"),
        "{p}"
    );
    let r = http(
        addr,
        "POST",
        "/v1/optics/focus",
        &json!({ "plane": frontal(-400.0), "axes": ["sensor_distance"] }).to_string(),
    );
    let v = r.json();
    assert_eq!(v["reachable"], false, "{v}");
    assert_eq!(v["unreachable"]["reason"], "soft_limit", "{v}");
    assert_eq!(v["unreachable"]["axes"], json!(["sensor_distance"]), "{v}");
    std::thread::sleep(std::time::Duration::from_millis(300));
    assert_eq!(s.rig.stage_sim.physical_steps(), before, "an axis moved");
    let status = http(addr, "GET", "/v1/status", "").json();
    assert_eq!(status["operations_running"], 0, "{status}");
    // Asked for, the best effort goes to the limit.
    let body = json!({ "plane": frontal(-400.0), "axes": ["sensor_distance"], "apply": true, "best_effort": true });
    let r = http(addr, "POST", "/v1/optics/focus", &body.to_string());
    assert_eq!(r.status, 202, "{}", r.text());
    let op = wait_op(
        addr,
        r.json()["applied"]["url"].as_str().expect("an operation"),
    );
    assert_eq!(op["state"], "succeeded", "{op}");

    // A tilted plane: a distance alone cannot tilt the plane of sharp focus.
    let tilted = json!({ "point_mm": [0.0, 0.0, -2000.0], "normal": [0.0, 0.3, 1.0] });
    let v = http(
        addr,
        "POST",
        "/v1/optics/focus",
        &json!({ "plane": tilted, "axes": ["sensor_distance"] }).to_string(),
    )
    .json();
    assert_eq!(v["unreachable"]["reason"], "axes", "{v}");

    // A volume 400 mm deep at 1.2 m, f/5.6, CoC 25 um, no grid: it plans.
    let mut f56 = serde_json::to_value(lens).expect("a lens");
    f56["f_number"] = json!(5.6);
    let body = json!({
        "lens": f56,
        "sensor": { "pixel_pitch_um": 3.45, "width_px": 1280, "height_px": 1024 },
        "pose": { "sensor_distance_mm": 170.0 },
        "volume": { "center_mm": [0.0, 0.0, -1200.0], "size_mm": [20.0, 15.0, 400.0] },
        "coc_um": 25.0,
        "axes": ["lens_tilt", "sensor_distance"],
    });
    let r = http(addr, "POST", "/v1/optics/volume", &body.to_string());
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    // Its focal sweep, measured as every plan is (on lines the planner did not use), holds
    // the whole box (20 x 15 mm across: in view at its near face).
    let sweep = &v["focal_sweep"];
    let covered = sweep["covered_fraction"]
        .as_f64()
        .expect("a covered fraction");
    eprintln!(
        "the 400 mm volume: {} frames, covered_fraction {covered}",
        v["focal_sweep"]["frame_count"]
    );
    assert!(covered > 0.99, "{}", sweep["uncovered"]);
}
