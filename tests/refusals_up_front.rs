//! What cannot succeed is refused before it starts, with a problem naming the field, and what
//! is not a sweep is never one: over HTTP on the simulated rig, each as a careless or hostile
//! client would try it.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use serde_json::{json, Value};
use std::time::Duration;

fn problem(r: &Reply, status: u16, kind: &str) -> Value {
    assert_eq!(r.status, status, "{}", r.text());
    assert_eq!(
        r.header("content-type"),
        Some("application/problem+json"),
        "{}",
        r.text()
    );
    let p = r.json();
    assert!(
        p["type"]
            .as_str()
            .unwrap_or("")
            .ends_with(&format!("/{kind}")),
        "{p}"
    );
    p
}

fn sweep(addr: std::net::SocketAddr, start: f64, stop: f64) -> String {
    let body = json!({ "scan": { "axis": "sensor_distance", "start": start, "stop": stop, "step": 1.0 }, "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", r.text());
    let id = r.json()["id"].as_str().expect("an id").to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "completed", "{m}");
    id
}

/// A directory under the storage that is not a sweep (the calibrations' own, where an applied
/// profile is written, or anything else) is no sweep: 404 on every sweep route, never a 500,
/// and not listed.
#[test]
fn what_is_not_a_sweep_is_never_one() {
    let storage = temp_storage("not-a-sweep");
    let s = serve_rig(SimRigOptions::new(&storage));
    let addr = s.addr;
    let id = sweep(addr, 158.0, 160.0);
    for name in ["calibrations", "notes"] {
        std::fs::create_dir_all(storage.join(name)).expect("a directory");
        std::fs::write(storage.join(name).join("profile.json"), "{}").expect("a file");
        for (method, path) in [
            ("GET", format!("/v1/sweeps/{name}")),
            ("GET", format!("/v1/sweeps/{name}/frames/0")),
            ("GET", format!("/v1/sweeps/{name}/best")),
            ("GET", format!("/v1/sweeps/{name}/composite")),
            ("POST", format!("/v1/sweeps/{name}/composite")),
            ("POST", format!("/v1/sweeps/{name}/cancel")),
            ("DELETE", format!("/v1/sweeps/{name}")),
        ] {
            problem(&http(addr, method, &path, ""), 404, "not-found");
        }
    }
    let listed = http(addr, "GET", "/v1/sweeps", "");
    assert_eq!(listed.status, 200, "{}", listed.text());
    let text = listed.text();
    assert!(text.contains(&id), "{text}");
    assert!(
        !text.contains("calibrations") && !text.contains("notes"),
        "{text}"
    );
    assert!(storage.join("notes").join("profile.json").exists());
}

/// A sweep whose products are being made is not deleted under them (409), and they are made
/// whole; once they are, it is deleted. A composite of a sweep of two frames is refused before
/// anything runs.
#[test]
fn a_sweep_is_not_deleted_under_its_products_and_too_few_frames_are_refused() {
    let s = serve_rig(SimRigOptions::new(temp_storage("products-delete")));
    let addr = s.addr;
    let id = sweep(addr, 156.0, 164.0);
    let r = http(addr, "POST", &format!("/v1/sweeps/{id}/composite"), "");
    assert_eq!(r.status, 202, "{}", r.text());
    let op = r.json()["url"].as_str().expect("url").to_string();
    let p = problem(
        &http(addr, "DELETE", &format!("/v1/sweeps/{id}"), ""),
        409,
        "products-busy",
    );
    assert!(p["detail"].as_str().unwrap_or("").contains(&id), "{p}");
    // A second product of the same sweep says so, not "another sweep's".
    let p = problem(
        &http(addr, "POST", &format!("/v1/sweeps/{id}/composite"), ""),
        409,
        "products-busy",
    );
    assert!(
        p["detail"].as_str().unwrap_or("").contains("already"),
        "{p}"
    );
    let done = wait_op(addr, &op);
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(
        http(addr, "DELETE", &format!("/v1/sweeps/{id}"), "").status,
        204
    );

    let two = sweep(addr, 158.0, 159.0);
    let p = problem(
        &http(addr, "POST", &format!("/v1/sweeps/{two}/composite"), ""),
        409,
        "sweep-unusable",
    );
    assert!(
        p["detail"].as_str().unwrap_or("").contains("2 frames"),
        "{p}"
    );
    // Nothing was started: no operation is running.
    let status = http(addr, "GET", "/v1/status", "").json();
    assert_eq!(status["operations_running"], 0, "{status}");
}

/// Path parameters are checked against their documented form first: a 400 naming the
/// parameter, never echoing what was sent.
#[test]
fn path_parameters_are_checked_and_named_and_never_echoed() {
    let s = serve_rig(SimRigOptions::new(temp_storage("path-params")));
    let addr = s.addr;
    for (method, path, field) in [
        ("GET", "/v1/sweeps/bad%00id", "id"),
        ("GET", "/v1/sweeps/a.b", "id"),
        ("GET", &format!("/v1/sweeps/{}", "x".repeat(65)), "id"),
        ("GET", "/v1/sweeps/s1/frames/one", "index"),
        ("GET", "/v1/sweeps/s1/frames/-1", "index"),
        ("GET", "/v1/operations/abc", "id"),
        ("GET", "/v1/calibration/sessions/cal%2Fx", "id"),
        (
            "DELETE",
            "/v1/calibration/sessions/cal-1/views/two",
            "index",
        ),
    ] {
        let r = http(addr, method, path, "");
        let p = problem(&r, 400, "malformed-request");
        assert_eq!(p["field"], field, "{path}: {p}");
        assert!(
            !r.text().contains('\u{0}') && !r.text().contains("\\u0000"),
            "{path}: {p}"
        );
    }
    // A well-formed id that names nothing is still a 404.
    problem(
        &http(addr, "GET", "/v1/sweeps/sweep-1-1", ""),
        404,
        "not-found",
    );
}

/// A body that lacks a field names it; an autofocus window mostly off the frame is refused
/// before anything moves.
#[test]
fn missing_fields_and_windows_off_the_frame_are_named() {
    let s = serve_rig(SimRigOptions::new(temp_storage("fields")));
    let addr = s.addr;
    let p = problem(
        &http(addr, "PUT", "/v1/sim/scene", r#"{"background": 0.1}"#),
        400,
        "malformed-request",
    );
    assert_eq!(p["field"], "planes", "{p}");
    move_stage(addr, json!({ "sensor_distance_mm": 160 }));
    // The test rig's frame is 640 x 512: a window of 200 px each way at its corner is a
    // quarter inside.
    let r = http(
        addr,
        "POST",
        "/v1/autofocus",
        r#"{"window": {"center_px": [630, 500], "half_px": 200}}"#,
    );
    let p = problem(&r, 422, "invalid-field");
    assert_eq!(p["field"], "window", "{p}");
    let status = http(addr, "GET", "/v1/status", "").json();
    assert_eq!(status["operations_running"], 0, "{status}");
}

/// Single frames in flight are bounded: a crowd asking at once gets each a frame or a 503
/// naming why, and the daemon serves frames after it.
#[test]
fn a_crowd_of_frame_requests_is_bounded() {
    let s = serve_rig(SimRigOptions::new(temp_storage("frame-crowd")));
    let addr = s.addr;
    let n = 80;
    let barrier = std::sync::Arc::new(std::sync::Barrier::new(n));
    let answers: Vec<(u16, String)> = (0..n)
        .map(|_| {
            let barrier = barrier.clone();
            std::thread::spawn(move || {
                barrier.wait();
                let r = http(addr, "GET", "/v1/camera/frame?quality=1", "");
                let kind = if r.status == 200 {
                    String::new()
                } else {
                    r.json()["type"].as_str().unwrap_or("").to_string()
                };
                (r.status, kind)
            })
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|h| h.join().expect("a client"))
        .collect();
    let served = answers.iter().filter(|(s, _)| *s == 200).count();
    let refused = answers
        .iter()
        .filter(|(s, k)| *s == 503 && k.ends_with("/frames-busy"))
        .count();
    eprintln!("{n} at once: {served} served, {refused} refused");
    assert_eq!(served + refused, n, "{answers:?}");
    assert!(served >= 2, "{answers:?}");
    assert!(refused >= 1, "no request was refused: nothing bounds them");
    assert_eq!(http(addr, "GET", "/v1/camera/frame", "").status, 200);
}

/// A request target too long for a request line (100 kB) is a problem document too, not
/// hyper's empty 414.
#[test]
fn a_target_too_long_is_a_problem_document() {
    let s = serve_rig(SimRigOptions::new(temp_storage("uri-too-long")));
    let path = format!("/v1/sweeps/{}", "a".repeat(100_000));
    let r = http(s.addr, "GET", &path, "");
    let p = problem(&r, 414, "uri-too-long");
    assert_eq!(p["status"], 414, "{p}");
    // The daemon serves on.
    assert_eq!(http(s.addr, "GET", "/v1/status", "").status, 200);
}
