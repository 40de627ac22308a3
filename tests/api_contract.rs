//! The API's contract: the OpenAPI document lists what the router serves (every documented
//! path and method is routed), and with a token configured mutating calls need it.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;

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
    options.token = Some("s3cret".into());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let rig = rt
        .block_on(async { scheimd::rig::SimRig::start(options) })
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let state = rig.state.clone();
    rt.spawn(async move {
        let _ = scheimd::rig::serve(state, "127.0.0.1:0".parse().unwrap(), |a| {
            let _ = tx.send(a);
        })
        .await;
    });
    let addr = rx.recv_timeout(std::time::Duration::from_secs(5)).unwrap();
    assert_eq!(http(addr, "GET", "/v1/status", "").status, 200);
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
        &[("Authorization", "Bearer s3cret")],
        "",
    );
    assert_eq!(ok.status, 202);
    assert_eq!(
        http(addr, "POST", "/v1/stage/emergency-stop", "").status,
        401
    );
}
