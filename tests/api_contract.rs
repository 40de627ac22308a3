//! The API's contract: the OpenAPI document lists what the router serves (every documented
//! path and method is routed), and with a token configured mutating calls need it.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use std::time::Duration;

#[test]
fn every_documented_operation_is_routed() {
    let s = serve_rig(SimRigOptions::new(temp_storage("contract")));
    let doc = http(s.addr, "GET", "/v1/openapi.json", "").json();
    assert_eq!(doc["openapi"], "3.1.0");
    let paths = doc["paths"].as_object().unwrap();
    assert!(paths.len() >= 15, "{}", paths.len());
    let mut checked = 0;
    for (path, ops) in paths {
        for (method, op) in ops.as_object().unwrap() {
            if path.ends_with("/live") || path.ends_with("/events") {
                continue; // streams: they never end; served in sweep_e2e
            }
            let concrete = path.replace("{id}", "none").replace("{index}", "0");
            let r = http(s.addr, &method.to_uppercase(), &concrete, "");
            // Routed: anything but the router's own 404 (empty body) or 405.
            assert_ne!(r.status, 405, "{method} {path}");
            assert!(
                r.status != 404 || r.content_type == "application/problem+json",
                "{method} {path}: unrouted"
            );
            assert!(op["summary"].as_str().is_some_and(|s| !s.is_empty()));
            checked += 1;
        }
    }
    assert!(checked >= 20, "{checked}");
    // And an undocumented path is the router's plain 404.
    assert_eq!(http(s.addr, "GET", "/v1/nothing", "").status, 404);
}

#[test]
fn with_a_token_mutating_calls_need_it_and_reads_do_not() {
    let mut options = SimRigOptions::new(temp_storage("token"));
    options.token = Some("a-long-r4ndom-t0ken".into());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let rig = rt
        .block_on(async { scheimd::rig::SimRig::start(options) })
        .unwrap();
    let limits = scheimd::serve::ServeLimits::default();
    let addr = scheimd::serve::serve_on_loopback(&rt, rig.state.clone(), limits).unwrap();
    assert_eq!(http(addr, "GET", "/v1/status", "").status, 200);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while http(addr, "GET", "/v1/status", "").json()["stage"]["link_up"] != true {
        assert!(std::time::Instant::now() < deadline, "link never came up");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let r = http(addr, "POST", "/v1/stage/home", "");
    assert_eq!(r.status, 401);
    assert_eq!(r.content_type, "application/problem+json");
    let wrong = request(
        addr,
        "POST",
        "/v1/stage/home",
        &[("Authorization", "Bearer nope")],
        "",
    );
    assert_eq!(wrong.status, 401);
    let ok = request(
        addr,
        "POST",
        "/v1/stage/home",
        &[("Authorization", "bearer a-long-r4ndom-t0ken")],
        "",
    );
    assert_eq!(ok.status, 202);
    // Anyone may stop: the stops need no token (they never move a motor, and a person at the
    // rig must always be able to stop it).
    assert_eq!(http(addr, "POST", "/v1/stage/stop", "").status, 200);
    assert_eq!(
        http(addr, "POST", "/v1/stage/emergency-stop", "").status,
        200
    );
    // The token's prefix, or the token with more after it, is not the token.
    for wrong in [
        "Bearer a-long-r4ndom",
        "Bearer a-long-r4ndom-t0kenX",
        "Basic a-long-r4ndom-t0ken",
    ] {
        let r = request(
            addr,
            "POST",
            "/v1/stage/clear-faults",
            &[("Authorization", wrong)],
            "",
        );
        assert_eq!(r.status, 401, "{wrong}");
    }
}

#[test]
fn the_live_view_is_mjpeg_and_camera_settings_are_validated() {
    use std::io::{Read, Write};
    let s = serve_rig(SimRigOptions::new(temp_storage("live")));
    let addr = s.addr;
    // Two viewers at once; each gets whole JPEG parts.
    let mut socks: Vec<std::net::TcpStream> = (0..2)
        .map(|_| {
            let mut sock = std::net::TcpStream::connect(addr).unwrap();
            sock.set_read_timeout(Some(std::time::Duration::from_secs(10)))
                .unwrap();
            write!(
                sock,
                "GET /v1/camera/live HTTP/1.1\r\nHost: {}\r\n\r\n",
                s.addr
            )
            .unwrap();
            sock
        })
        .collect();
    for sock in &mut socks {
        let mut raw = Vec::new();
        let mut buf = [0u8; 65536];
        let parts = |raw: &[u8]| raw.windows(15).filter(|w| w == b"--scheimd-frame").count();
        while parts(&raw) < 3 {
            let n = sock.read(&mut buf).unwrap();
            assert!(n > 0, "the stream ended");
            raw.extend_from_slice(&buf[..n]);
        }
        let text = String::from_utf8_lossy(&raw);
        assert!(text.contains("multipart/x-mixed-replace; boundary=scheimd-frame"));
        // The first part's JPEG decodes (between its headers and the next boundary).
        let start = raw
            .windows(4)
            .position(|w| w == b"\xff\xd8\xff\xe0" || w[..3] == *b"\xff\xd8\xff")
            .unwrap();
        let end = start
            + raw[start..]
                .windows(2)
                .position(|w| w == b"\xff\xd9")
                .unwrap()
            + 2;
        let img = image::load_from_memory_with_format(&raw[start..end], image::ImageFormat::Jpeg)
            .unwrap();
        assert_eq!((img.width(), img.height()), (640, 512));
    }
    drop(socks);
    // Settings: a bad ROI, a bad exposure, an unknown field, each a 4xx naming the field.
    let settings = http(addr, "GET", "/v1/camera/settings", "").json();
    let mut roi = settings.clone();
    roi["roi"]["width"] = serde_json::json!(5000);
    let r = http(addr, "PUT", "/v1/camera/settings", &roi.to_string());
    assert_eq!((r.status, r.json()["field"].as_str()), (422, Some("roi")));
    let mut exposure = settings.clone();
    exposure["exposure_us"] = serde_json::json!(-1.0);
    let r = http(addr, "PUT", "/v1/camera/settings", &exposure.to_string());
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (422, Some("exposure_us"))
    );
    let mut unknown = settings.clone();
    unknown["shutter"] = serde_json::json!("fast");
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &unknown.to_string()).status,
        400
    );
    assert_eq!(
        http(addr, "GET", "/v1/camera/settings", "").json(),
        settings
    );
    let bmp = http(addr, "GET", "/v1/camera/frame?format=bmp", "");
    assert_eq!(bmp.status, 400);
    assert_eq!(bmp.json()["field"], "format");
    let tiff = request(
        addr,
        "GET",
        "/v1/camera/frame",
        &[("Accept", "image/tiff")],
        "",
    );
    assert_eq!(tiff.content_type, "image/tiff");
}

#[test]
fn binding_off_loopback_without_a_token_is_refused() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_scheimd"))
        .args(["serve", "--bind", "0.0.0.0:0", "--storage"])
        .arg(temp_storage("offloop"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("http.token"));
}

/// Every kind of event the daemon sends, checked against the `Event` schema the document gives
/// for `/v1/events`: a lease taken and given back, a move, camera settings, a sweep stored and
/// deleted, a lossy link, a lost frame, an emergency stop and the clear.
#[test]
fn every_event_kind_matches_the_documents_event_schema() {
    let s = serve_rig(SimRigOptions::new(temp_storage("event-schema")));
    let addr = s.addr;
    let doc = http(addr, "GET", "/v1/openapi.json", "").json();
    let schema = doc["paths"]["/v1/events"]["get"]["responses"]["200"]["content"]
        ["text/event-stream"]["x-event-data"]
        .clone();
    assert!(
        !schema.is_null(),
        "the document gives no schema for an event"
    );
    let lease = http(
        addr,
        "POST",
        "/v1/lease",
        r#"{"holder": "contract", "ttl_s": 30}"#,
    );
    assert_eq!(lease.status, 201);
    let lease_id = lease.json()["id"].as_str().expect("lease id").to_string();
    let moved = request(
        addr,
        "POST",
        "/v1/stage/move",
        &[
            ("Motion-Lease", lease_id.as_str()),
            ("Content-Type", "application/json"),
        ],
        r#"{"sensor_distance_mm": 158.0}"#,
    );
    assert_eq!(
        moved.status,
        202,
        "{}",
        String::from_utf8_lossy(&moved.body)
    );
    wait_op(addr, moved.json()["url"].as_str().expect("url"));
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/lease/{lease_id}"), "").status,
        204
    );
    let settings = http(addr, "GET", "/v1/camera/settings", "").json();
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        200
    );
    // Frames lost by the camera (a viewer's capture, retried, then refused), then a lossy
    // link while a sweep runs.
    let drop = |p: f64| {
        *s.rig
            .camera_faults
            .drop_rate
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = p;
    };
    drop(1.0);
    assert!(http(addr, "GET", "/v1/camera/frame", "").status >= 500);
    drop(0.0);
    s.rig.stage_sim.control("drop-rate 0.02");
    let body = r#"{"poses": [{"sensor_distance_mm": 159.0}, {"sensor_distance_mm": 160.0}], "format": "png"}"#;
    let r = http(addr, "POST", "/v1/sweeps", body);
    assert_eq!(r.status, 202);
    let id = r.json()["id"].as_str().expect("id").to_string();
    wait_sweep(addr, &id, Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(1200));
    s.rig.stage_sim.control("drop-rate 0");
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/sweeps/{id}"), "").status,
        204
    );
    assert_eq!(
        http(addr, "POST", "/v1/stage/emergency-stop", "").status,
        200
    );
    assert!(http(addr, "POST", "/v1/stage/clear-faults", "").status < 300);
    std::thread::sleep(Duration::from_millis(300));

    let events = read_events(addr, None);
    let mut kinds = std::collections::BTreeSet::new();
    for (id, kind, data) in &events {
        if let Err(e) = conforms(&doc, &schema, data, "event") {
            panic!("event {id} ({kind}) does not match the document: {e}\n{data}");
        }
        assert_eq!(data["kind"], kind.as_str(), "the SSE name is the kind");
        kinds.insert(kind.clone());
    }
    for want in [
        "stage",
        "fault",
        "operation",
        "sweep",
        "link",
        "lease",
        "camera",
    ] {
        assert!(kinds.contains(want), "no {want} event among {kinds:?}");
    }
    // And a shape the document does not allow is refused by the same check.
    let forged =
        serde_json::json!({"id": 1, "host_time_ms": 0, "kind": "sweep", "data": {"id": "x"}});
    assert!(conforms(&doc, &schema, &forged, "forged").is_err());
}
