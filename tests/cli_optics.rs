//! `scheimd optics ...` end to end: JSON in, JSON out, and a clear error naming the field for
//! every kind of bad input.

use serde_json::{json, Value};
use std::io::Write;
use std::process::{Command, Stdio};

fn run(sub: &str, body: &str) -> (i32, Value, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_scheimd"))
        .args(["optics", sub])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn scheimd");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(body.as_bytes())
        .expect("write body");
    let out = child.wait_with_output().expect("wait");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let value = serde_json::from_str(&stdout).unwrap_or(Value::Null);
    (out.status.code().unwrap_or(-1), value, stderr)
}

fn example(name: &str) -> Value {
    let path = format!("{}/config/examples/{name}.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).expect("example")).expect("json")
}

/// The problem document printed on stderr's last line.
fn problem(stderr: &str) -> Value {
    stderr
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or(Value::Null)
}

#[test]
fn project_example() {
    let (code, v, err) = run("project", &example("project").to_string());
    assert_eq!(code, 0, "{err}");
    let image = v["image_mm"].as_array().unwrap();
    let px = v["image_px"].as_array().unwrap();
    assert_eq!(image.len(), 3);
    for (mm, px) in image.iter().zip(px) {
        let (x, u) = (mm[0].as_f64().unwrap(), px[0].as_f64().unwrap());
        assert!((u - (1024.0 + x / 0.00345)).abs() < 1e-6);
    }
    assert!(v["transverse_magnification"][0].as_f64().unwrap() < 0.0);
    assert!(
        v["hinge_line"].is_object(),
        "a 4 deg lens tilt has a hinge line"
    );
}

#[test]
fn focus_example_reaches_the_plane() {
    let (code, v, err) = run("focus", &example("focus").to_string());
    assert_eq!(code, 0, "{err}");
    assert_eq!(v["reachable"], json!(true));
    assert_eq!(v["method"], json!("closed_form_lens"));
    let n = &v["plane_of_sharp_focus"]["normal"];
    let norm = (1.0f64 + 0.25).sqrt();
    assert!((n[1].as_f64().unwrap() + 0.5 / norm).abs() < 1e-9);
    assert!((n[2].as_f64().unwrap() - 1.0 / norm).abs() < 1e-9);
    assert!(v["residual_mm"].as_f64().unwrap() < 1e-6);
}

#[test]
fn volume_example_reports_both_sweeps() {
    let (code, v, err) = run("volume", &example("volume").to_string());
    assert_eq!(code, 0, "{err}");
    for sweep in ["focal_sweep", "tilt_sweep"] {
        assert_eq!(
            v[sweep]["covered_fraction"],
            json!(1.0),
            "{sweep}: {}",
            v[sweep]
        );
        assert!(v[sweep]["frame_count"].as_u64().unwrap() >= 2);
        // Covered as a volume: nothing left, and the plan within a frame of its bound.
        assert_eq!(v[sweep]["uncovered_mm3"], json!(0.0), "{sweep}");
        assert_eq!(v[sweep]["largest_gap"], json!(null), "{sweep}");
        let frames = v[sweep]["frame_count"].as_u64().unwrap();
        let bound = v[sweep]["lower_bound_frames"].as_u64().unwrap();
        assert!(
            frames >= bound && frames <= bound + 1,
            "{sweep}: {frames} vs {bound}"
        );
    }
    // One pose holds part of the volume, and says what is left and why.
    let c = &v["coverage"];
    let f = c["covered_fraction"].as_f64().unwrap();
    assert!(f > 0.0 && f < 1.0, "{c}");
    assert_eq!(c["uncovered"][0]["reason"], json!("outside_depth_of_field"));
    assert!(["focal", "tilt", "equal"].contains(&v["shorter_sweep"].as_str().unwrap()));
    // Every frame respects the example's soft limits.
    for f in v["tilt_sweep"]["frames"].as_array().unwrap() {
        let t = f["pose"]["lens_tilt_deg"].as_f64().unwrap();
        let z = f["pose"]["sensor_distance_mm"].as_f64().unwrap();
        assert!(
            (-15.0..=15.0).contains(&t) && (150.0..=200.0).contains(&z),
            "{f}"
        );
    }
}

fn assert_bad(sub: &str, body: &str, field: &str) {
    let (code, v, err) = run(sub, body);
    assert_eq!(code, 2, "{sub} {body}: {err}");
    assert_eq!(v, Value::Null, "nothing on stdout");
    let p = problem(&err);
    assert_eq!(p["field"], json!(field), "{err}");
    assert!(p["type"]
        .as_str()
        .unwrap()
        .starts_with("https://scheimd.dev/problems/"));
    let status = p["status"].as_u64().unwrap();
    assert!((400..500).contains(&status));
}

#[test]
fn bad_input_names_the_field() {
    let mut v = example("focus");
    v["lens"]["focal_length_mm"] = json!(-1.0);
    assert_bad("focus", &v.to_string(), "lens.focal_length_mm");

    let mut v = example("focus");
    v["axes"] = json!(["lens_tilt", "lens_roll"]);
    assert_bad("focus", &v.to_string(), "axes[1]");

    let mut v = example("focus");
    v["axes"] = json!(["lens_tilt", "lens_tilt"]);
    assert_bad("focus", &v.to_string(), "axes[1]");

    let mut v = example("focus");
    v["pose"]["lens_tilt_deg"] = json!(120.0);
    assert_bad("focus", &v.to_string(), "pose.lens_tilt_deg");

    let mut v = example("focus");
    v["plane"]["normal"] = json!([0.0, 0.0, 0.0]);
    assert_bad("focus", &v.to_string(), "plane.normal");

    let mut v = example("focus");
    v["limits"] = json!({"lens_tilt": {"min": 5.0, "max": 10.0}});
    assert_bad("focus", &v.to_string(), "pose.lens_tilt_deg");

    let mut v = example("focus");
    v["pose"]["sensor_distance_mm"] = json!(10.0);
    assert_bad("focus", &v.to_string(), "pose.sensor_distance_mm");

    let mut v = example("volume");
    v["grid"] = json!([1000, 1000, 1000]);
    assert_bad("volume", &v.to_string(), "grid[0]");

    let mut v = example("volume");
    v["coc_um"] = json!(0.0);
    assert_bad("volume", &v.to_string(), "coc_um");

    for overlap in [json!(-0.1), json!(0.99), json!("half")] {
        let mut v = example("volume");
        v["overlap"] = overlap;
        assert_bad("volume", &v.to_string(), "overlap");
    }

    let mut v = example("volume");
    v["volume"]["center_mm"] = json!([0.0, 0.0, 500.0]);
    assert_bad("volume", &v.to_string(), "volume.center_mm");

    let mut v = example("volume");
    v["sensor"]["extra"] = json!(1);
    assert_bad("volume", &v.to_string(), "sensor.extra");

    let mut v = example("project");
    v["points_mm"] = json!([[0.0, 0.0, -100.0], [1.0, 2.0]]);
    assert_bad("project", &v.to_string(), "points_mm[1]");
}

#[test]
fn malformed_json_is_a_400() {
    for body in ["{", "not json", r#"{"lens": NaN}"#, ""] {
        let (code, _, err) = run("focus", body);
        assert_eq!(code, 2);
        let p = problem(&err);
        assert_eq!(p["status"], json!(400), "{body}: {err}");
        assert!(p["type"].as_str().unwrap().ends_with("malformed-request"));
    }
}
