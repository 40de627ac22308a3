//! The REST API over real HTTP on loopback, against the built-in simulated rig: status, optics,
//! homing and moves as operations, a camera frame, and bad input answered with problem+json that
//! names the field and leaves the rig unmoved.

use scheimd::rig::{SimRig, SimRigOptions};
use scheimd::serve::{serve_on_loopback, ServeLimits};
use serde_json::Value;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

mod common;

use common::wait_op;

/// Status, content type and body of one request.
fn http(addr: SocketAddr, method: &str, path: &str, body: &str) -> (u16, String, Vec<u8>) {
    let r = common::http(addr, method, path, body);
    (r.status, r.content_type, r.body)
}

fn json(body: &[u8]) -> Value {
    serde_json::from_slice(body).unwrap_or(Value::Null)
}

#[test]
fn api_end_to_end_on_the_simulated_rig() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let storage = std::env::temp_dir().join(format!("scheimd-serve-e2e-{}", std::process::id()));
    let rig = rt
        .block_on(async { SimRig::start(SimRigOptions::new(&storage)) })
        .unwrap();
    let addr = serve_on_loopback(&rt, rig.state.clone(), ServeLimits::default()).unwrap();

    // Status, once the link is up.
    let deadline = Instant::now() + Duration::from_secs(5);
    let status = loop {
        let (code, ctype, body) = http(addr, "GET", "/v1/status", "");
        assert_eq!(code, 200);
        assert!(ctype.starts_with("application/json"));
        let v = json(&body);
        if v["stage"]["link_up"] == true {
            break v;
        }
        assert!(Instant::now() < deadline);
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(status["stage"]["axes"].as_array().unwrap().len(), 5);

    // A move before homing is refused before an operation exists, and the rig stays put.
    let before = rig.stage_sim.physical_steps();
    let (code, _, body) = http(addr, "POST", "/v1/stage/move", r#"{"lens_tilt_deg": 2}"#);
    assert_eq!(code, 409);
    let p = json(&body);
    assert_eq!(p["type"], "https://scheimd.dev/problems/needs-home", "{p}");
    assert_eq!(p["field"], "lens_tilt_deg", "{p}");
    assert_eq!(rig.stage_sim.physical_steps(), before);

    // Home, move, check the truth.
    let (code, _, body) = http(addr, "POST", "/v1/stage/home", "");
    assert_eq!(code, 202);
    assert_eq!(
        wait_op(addr, json(&body)["url"].as_str().unwrap())["state"],
        "succeeded"
    );
    let (code, _, body) = http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"lens_tilt_deg": 2.5, "sensor_distance_mm": 161}"#,
    );
    assert_eq!(code, 202);
    assert_eq!(
        wait_op(addr, json(&body)["url"].as_str().unwrap())["state"],
        "succeeded"
    );
    let truth = rig.stage_sim.physical_steps();
    assert!(
        (truth[0] - 1000.0).abs() < 1.0 && (truth[4] - 21000.0).abs() < 1.0,
        "{truth:?}"
    );
    let (_, _, body) = http(addr, "GET", "/v1/status", "");
    let v = json(&body);
    assert!(v["plane_of_sharp_focus"]["normal"].is_array(), "{v}");

    // Bad input: 4xx problem+json naming the field, and nothing moves.
    let before = rig.stage_sim.physical_steps();
    for (body, status, field) in [
        (
            r#"{"sensor_distance_mm": 400}"#,
            422,
            Some("sensor_distance_mm"),
        ),
        (r#"{"lens_roll_deg": 1}"#, 400, Some("lens_roll_deg")),
        (r#"{"lens_tilt_deg": "x"}"#, 400, Some("lens_tilt_deg")),
        (r#"{"lens_tilt_deg": 1e999}"#, 400, None),
        ("{", 400, None),
        ("{}", 422, None),
    ] {
        let (code, ctype, resp) = http(addr, "POST", "/v1/stage/move", body);
        assert_eq!(code, status, "{body}: {}", String::from_utf8_lossy(&resp));
        assert_eq!(ctype, "application/problem+json");
        if let Some(f) = field {
            assert_eq!(json(&resp)["field"], f, "{body}");
        }
    }
    // An empty move is the whole body's fault: no field (not an empty one), and the detail
    // lists what may be named (found by the api_body fuzz target).
    let (_, _, resp) = http(addr, "POST", "/v1/stage/move", "{}");
    let doc = json(&resp);
    assert!(doc.get("field").is_none(), "{doc}");
    assert!(
        doc["detail"]
            .as_str()
            .is_some_and(|d| d.contains("sensor_distance_mm")),
        "{doc}"
    );
    let (code, _, _) = http(addr, "POST", "/v1/optics/focus", r#"{"lens": {}}"#);
    assert_eq!(code, 400);
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(rig.stage_sim.physical_steps(), before);

    // Optics over HTTP: the same handler as the CLI.
    let focus = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/examples/focus.json"
    ))
    .unwrap();
    let (code, _, body) = http(addr, "POST", "/v1/optics/focus", &focus);
    assert_eq!(code, 200);
    assert_eq!(json(&body)["reachable"], true);

    // A frame, as PNG and as TIFF.
    let (code, ctype, png) = http(addr, "GET", "/v1/camera/frame", "");
    assert_eq!((code, ctype.as_str()), (200, "image/png"));
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let (code, ctype, tiff) = http(addr, "GET", "/v1/camera/frame?format=tiff", "");
    assert_eq!((code, ctype.as_str()), (200, "image/tiff"));
    assert!(tiff.starts_with(b"II*\0") || tiff.starts_with(b"MM\0*"));
    let (code, _, _) = http(addr, "GET", "/v1/camera/frame?format=bmp", "");
    assert_eq!(code, 400);
    let (code, _, _) = http(addr, "GET", "/v1/operations/999", "");
    assert_eq!(code, 404);
    drop(rig);
}
