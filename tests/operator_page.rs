//! What the operator's page stands on, over HTTP on the built-in rig: the page itself (served
//! unframeable, calling nothing but this daemon's documented API), the coverage samples it
//! draws its heat map from (checked against the simulator's ray tracer), the single-pose plan it
//! asks for while the volume is dragged, and `GET /v1/optics/current`, which it draws the rig
//! from. The page in a real browser is scripts/browser_test.sh.

use nalgebra::Vector3;
use scheim_sim::raytrace::spot_diameter;
use scheimd::hardware::sim_camera::optical_rig;
use scheimd::optics::{Pose, SensorGrid};
use scheimd::rig::SimRigOptions;
use serde_json::{json, Value};

mod common;

use common::{http, serve_rig, temp_storage};

#[test]
fn the_page_is_unframeable_small_and_calls_only_the_documented_api() {
    let s = serve_rig(SimRigOptions::new(temp_storage("page-files")));
    let mut bytes = 0;
    let mut script = String::new();
    let mut html = String::new();
    for (path, mime, _) in scheimd::api::web::FILES {
        let r = http(s.addr, "GET", path, "");
        assert_eq!(r.status, 200, "{path}");
        assert!(
            r.content_type.starts_with(mime),
            "{path}: {}",
            r.content_type
        );
        let csp = r.header("content-security-policy").unwrap_or("");
        for rule in [
            "frame-ancestors 'none'",
            "script-src 'self'",
            "connect-src 'self'",
        ] {
            assert!(csp.contains(rule), "{path}: {csp}");
        }
        assert_eq!(r.header("x-frame-options"), Some("DENY"), "{path}");
        assert_eq!(
            r.header("x-content-type-options"),
            Some("nosniff"),
            "{path}"
        );
        bytes += r.body.len();
        if path.ends_with(".js") {
            script.push_str(&r.text());
        }
        if path == "/" {
            // Nothing from elsewhere: every src and href is this daemon's.
            html = r.text();
            for attr in ["src=\"", "href=\""] {
                for (i, _) in html.match_indices(attr) {
                    let v = &html[i + attr.len()..];
                    assert!(
                        v.starts_with('/') || v.starts_with("data:"),
                        "{path}: {attr}{}",
                        &v[..v.len().min(40)]
                    );
                }
            }
        }
    }
    // Issue 15's budget: under 300 KB uncompressed.
    assert!(bytes < 300_000, "the page weighs {bytes} bytes");
    assert_eq!(bytes, scheimd::api::web::PAGE_BYTES);

    // Every API path the script names is one the OpenAPI document lists (with its parameters
    // in place of the script's `${...}`), so the page uses the public API and nothing else.
    let doc = http(s.addr, "GET", "/v1/openapi.json", "").json();
    let documented: Vec<String> = doc["paths"]
        .as_object()
        .expect("paths")
        .keys()
        .cloned()
        .collect();
    let matches = |used: &str| {
        documented.iter().any(|d| {
            let (a, b): (Vec<&str>, Vec<&str>) =
                (d.split('/').collect(), used.split('/').collect());
            a.len() == b.len()
                && a.iter()
                    .zip(&b)
                    .all(|(x, y)| x == y || (x.starts_with('{') && *y == "${}"))
        })
    };
    let mut used = Vec::new();
    for text in [&script, &html] {
        for (i, _) in text.match_indices("/v1/") {
            used.push(api_path_at(&text[i..]));
        }
    }
    for path in &used {
        assert!(
            matches(path),
            "the page calls {path}, which the API does not document"
        );
    }
    for needed in [
        "/v1/status",
        "/v1/optics/current",
        "/v1/optics/volume",
        "/v1/events",
        "/v1/camera/live",
        "/v1/stage/emergency-stop",
        "/v1/lease",
    ] {
        assert!(
            used.iter().any(|u| u == needed),
            "the page never calls {needed}: {used:?}"
        );
    }
}

/// The volume request the page sends, on an explicit lens so the test knows the optics.
fn volume_body(extra: Value) -> Value {
    let mut body = json!({
        "lens": {"focal_length_mm": 150.0, "pupil_magnification": 0.85, "entrance_pupil_mm": -5.0,
                 "exit_pupil_mm": 20.0, "f_number": 4.0},
        "sensor": {"pixel_pitch_um": 3.45, "width_px": 1280, "height_px": 1024},
        "pose": {"sensor_distance_mm": 165.0},
        "volume": {"center_mm": [0.0, 10.0, -2000.0], "size_mm": [120.0, 60.0, 300.0]},
        "coc_um": 20.0,
        "axes": ["lens_tilt", "sensor_distance"],
        "grid": [5, 4, 9]
    });
    for (k, v) in extra.as_object().expect("object") {
        body[k] = v.clone();
    }
    body
}

/// `POST /v1/optics/volume` with [`volume_body`] and `extra`.
fn plan(addr: std::net::SocketAddr, extra: Value) -> common::Reply {
    http(
        addr,
        "POST",
        "/v1/optics/volume",
        &volume_body(extra).to_string(),
    )
}

#[test]
fn coverage_samples_are_what_the_ray_tracer_sees() {
    let s = serve_rig(SimRigOptions::new(temp_storage("page-samples")));
    let r = plan(s.addr, json!({"samples": true}));
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    let samples = v["samples"].as_array().expect("samples");
    assert_eq!(samples.len(), 5 * 4 * 9);
    // Their counts are the coverage's, and they are laid out x fastest, then y, then z.
    let count = |key: &str| samples.iter().filter(|s| s[key] == true).count() as u64;
    assert_eq!(
        count("sharp"),
        v["coverage"]["sharp"].as_u64().expect("sharp")
    );
    assert_eq!(
        count("in_frame"),
        v["coverage"]["in_frame"].as_u64().expect("in_frame")
    );
    let at = |k: usize| -> [f64; 3] {
        serde_json::from_value(samples[k]["at_mm"].clone()).expect("at_mm")
    };
    for (k, want) in [
        (0, [-60.0, -20.0, -2150.0]),
        (1, [-30.0, -20.0, -2150.0]),
        (5, [-60.0, 0.0, -2150.0]),
        (20, [-60.0, -20.0, -2112.5]),
    ] {
        let got = at(k);
        assert!(
            (0..3).all(|i| (got[i] - want[i]).abs() < 1e-9),
            "sample {k}: {got:?}"
        );
    }
    assert!(
        count("sharp") > 0 && count("sharp") < samples.len() as u64,
        "a volume deeper than one depth of field: {}",
        count("sharp")
    );

    // Each sample's verdict, traced: its ray bundle through the simulator's thick lens at the
    // answered pose (samples within 2 % of the circle are left out: the trace samples the rim).
    let pose: Pose = serde_json::from_value(v["pose"].clone()).expect("pose");
    let lens = serde_json::from_value(volume_body(json!({}))["lens"].clone()).expect("lens");
    let sensor: SensorGrid =
        serde_json::from_value(volume_body(json!({}))["sensor"].clone()).expect("sensor");
    let rig = optical_rig(&lens, &pose);
    let mut checked = 0;
    for sample in samples {
        let x = Vector3::from(at_of(sample));
        let blur_um = sample["blur_um"].as_f64().unwrap_or(f64::INFINITY);
        if (blur_um / 20.0 - 1.0).abs() < 0.02 {
            continue;
        }
        let chief = rig.chief_ray_image(&x);
        let in_frame = chief.is_some_and(|c| sensor.contains_mm(&c));
        let traced = in_frame && spot_diameter(&rig.spot(&x, 1, 90)) <= 0.020;
        assert_eq!(sample["in_frame"] == true, in_frame, "{sample}");
        assert_eq!(sample["sharp"] == true, traced, "{sample}");
        // The iris resolution from the traced chief rays of an 11 mm iris's ends.
        if in_frame {
            let end = |d: f64| rig.chief_ray_image(&(x + Vector3::new(d, 0.0, 0.0)));
            if let (Some(a), Some(b)) = (end(5.5), end(-5.5)) {
                let px = (a - b).norm() / (3.45e-3);
                let said = sample["iris_px"].as_f64().expect("iris_px");
                assert!(
                    said <= px * 1.001 + 1e-9,
                    "iris {said} px against {px} across x"
                );
                assert!(said > 0.9 * px, "iris {said} px against {px} across x");
            }
        }
        checked += 1;
    }
    assert!(checked > 150, "{checked} samples traced");
}

/// The API path a string of the page starts with, each `${...}` of a template literal (a path
/// parameter) made `${}`; up to the query, the closing quote or the end of the expression.
fn api_path_at(text: &str) -> String {
    let mut out = String::new();
    let mut depth = 0;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if depth == 0 {
            if c == '$' && chars.peek() == Some(&'{') {
                chars.next();
                depth = 1;
                out.push_str("${}");
                continue;
            }
            if matches!(c, '\'' | '`' | '?' | '"' | ')' | ',') || c.is_whitespace() {
                break;
            }
            out.push(c);
        } else if c == '{' {
            depth += 1;
        } else if c == '}' {
            depth -= 1;
        }
    }
    out.trim_end_matches('/').to_string()
}

fn at_of(sample: &Value) -> [f64; 3] {
    serde_json::from_value(sample["at_mm"].clone()).expect("at_mm")
}

#[test]
fn the_single_pose_plan_is_the_full_plans_pose_without_its_sweeps() {
    let s = serve_rig(SimRigOptions::new(temp_storage("page-single")));
    let full = plan(s.addr, json!({})).json();
    let r = plan(s.addr, json!({"sweeps": false}));
    assert_eq!(r.status, 200, "{}", r.text());
    let single = r.json();
    assert!(
        full["focal_sweep"].is_object() && full["tilt_sweep"].is_object(),
        "{full}"
    );
    assert!(
        single["focal_sweep"].is_null() && single["tilt_sweep"].is_null(),
        "{single}"
    );
    assert_eq!(single["pose"], full["pose"]);
    assert_eq!(single["coverage"], full["coverage"]);
    assert!(
        single.get("samples").is_none(),
        "samples only when asked for"
    );
    // Not a boolean: refused, naming the field.
    for field in ["sweeps", "samples"] {
        let r = plan(s.addr, json!({field: 1}));
        assert_eq!(r.status, 400, "{}", r.text());
        assert_eq!(r.json()["field"], field, "{}", r.text());
    }
}

#[test]
fn current_optics_is_the_status_focus_with_its_wedge_and_limits() {
    let s = serve_rig(SimRigOptions::new(temp_storage("page-current")));
    common::move_stage(
        s.addr,
        json!({"sensor_distance_mm": 162.0, "lens_tilt_deg": 4.0}),
    );
    let status = http(s.addr, "GET", "/v1/status", "").json();
    // What the page says about how it is reached: no token, loopback only, on this test rig.
    assert_eq!(
        status["access"],
        json!({"token_required": false, "loopback_only": true})
    );
    let r = http(s.addr, "GET", "/v1/optics/current?coc_um=25", "");
    assert_eq!(r.status, 200, "{}", r.text());
    let c = r.json();
    assert_eq!(c["coc_um"], 25.0);
    assert_eq!(c["plane_of_sharp_focus"], status["plane_of_sharp_focus"]);
    assert!(
        (c["pose"]["sensor_distance_mm"].as_f64().expect("pose") - 162.0).abs() < 1e-3,
        "{c}"
    );
    // The soft limits are the rig's: what a move beyond them is refused by.
    let max = c["soft_limits"]["lens_tilt"]["max"]
        .as_f64()
        .expect("limit");
    let r = http(
        s.addr,
        "POST",
        "/v1/stage/move",
        &json!({"lens_tilt_deg": max + 0.5}).to_string(),
    );
    assert_eq!(r.status, 422, "{}", r.text());
    let r = http(
        s.addr,
        "POST",
        "/v1/stage/move",
        &json!({"lens_tilt_deg": max - 0.5}).to_string(),
    );
    assert_eq!(r.status, 202, "{}", r.text());
    common::wait_op(s.addr, r.json()["url"].as_str().expect("url"));
    common::move_stage(s.addr, json!({"lens_tilt_deg": 4.0}));

    // The wedge: near and far planes on either side of the plane of sharp focus along z, and
    // all three through the hinge line (OPTICS.md "Depth of field around a tilted PoSF").
    let c = http(s.addr, "GET", "/v1/optics/current", "").json();
    let z = |p: &Value| p["point_mm"][2].as_f64().expect("z");
    let (posf, near, far) = (
        &c["plane_of_sharp_focus"],
        &c["depth_of_field"]["near"],
        &c["depth_of_field"]["far"],
    );
    assert!(
        z(near) > z(posf) && z(posf) > z(far),
        "near {} focus {} far {}",
        z(near),
        z(posf),
        z(far)
    );
    let hinge: [f64; 3] =
        serde_json::from_value(c["hinge_line"]["point_mm"].clone()).expect("hinge");
    for plane in [posf, near, far] {
        let n: [f64; 3] = serde_json::from_value(plane["normal"].clone()).expect("normal");
        let p: [f64; 3] = serde_json::from_value(plane["point_mm"].clone()).expect("point");
        let d: f64 = (0..3).map(|i| n[i] * (hinge[i] - p[i])).sum();
        assert!(
            d.abs() < 1e-6 * hinge[2].abs().max(1.0),
            "hinge off a plane by {d} mm: {plane}"
        );
    }
    // The lens tilted by 4 degrees about x, the sensor's corners its pixels apart.
    let axis: [f64; 3] = serde_json::from_value(c["lens"]["axis"].clone()).expect("axis");
    let tilt = (-axis[1]).atan2(axis[2]).to_degrees();
    assert!((tilt - 4.0).abs() < 1.0, "lens axis {axis:?}: {tilt} deg");
    let k: Vec<[f64; 3]> = serde_json::from_value(c["sensor_corners_mm"].clone()).expect("corners");
    let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
    let px = |key: &str| status["camera"][key].as_f64().expect("camera size");
    assert!(
        (dist(k[0], k[1]) - px("width_px") * 3.45e-3).abs() < 1e-9,
        "{k:?}"
    );
    assert!(
        (dist(k[1], k[2]) - px("height_px") * 3.45e-3).abs() < 1e-9,
        "{k:?}"
    );

    // Bad input: a number that is none is 400, one out of range 422, both naming the field.
    for (q, code) in [
        ("coc_um=abc", 400),
        ("coc_um=0", 422),
        ("coc_um=1e9", 422),
        ("circle=3", 400),
    ] {
        let r = http(s.addr, "GET", &format!("/v1/optics/current?{q}"), "");
        assert_eq!(r.status, code, "{q}: {}", r.text());
        assert!(
            r.content_type.starts_with("application/problem+json"),
            "{q}"
        );
        let field = if q.starts_with("circle") {
            "circle"
        } else {
            "coc_um"
        };
        assert!(r.text().contains(field), "{q}: {}", r.text());
    }
}
