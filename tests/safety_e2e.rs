//! Safety and security over HTTP against the built-in rig, each as an attacker or a clumsy
//! operator would try it: an emergency stop and the way back; a sweep that owns the motion;
//! requests a foreign web page could forge; bodies of the wrong shape; errors that are always
//! problem documents; viewers that never take the camera from a sweep; clients that hold
//! connections open.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// Headers of a forged request, the status it gets, the field the problem names.
type Forged<'a> = (Vec<(&'a str, &'a str)>, u16, &'a str);

/// Method, path, headers, body, and the status the refusal has.
type Refused<'a> = (&'a str, &'a str, &'a [(&'a str, &'a str)], String, u16);

fn faults(addr: std::net::SocketAddr) -> u64 {
    http(addr, "GET", "/v1/status", "").json()["stage"]["faults"]
        .as_u64()
        .unwrap_or(0)
}

fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while !cond() {
        assert!(Instant::now() < deadline, "{what} never happened");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn start_scan(addr: std::net::SocketAddr) -> String {
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 190.0, "step": 1.0 }, "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    wait_frames(addr, &id, 2);
    id
}

#[test]
fn an_emergency_stop_latches_until_cleared_then_the_rig_homes_and_moves() {
    let s = serve_rig(SimRigOptions::new(temp_storage("estop")));
    let addr = s.addr;
    // Stopped dead in the middle of a long move: that axis's position is no longer known.
    let r = http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 190}"#,
    );
    assert_eq!(r.status, 202);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(
        http(addr, "POST", "/v1/stage/emergency-stop", "").status,
        200
    );
    let op = wait_op(addr, r.json()["url"].as_str().unwrap());
    assert_eq!(op["state"], "stopped", "{op}");
    assert_eq!(op["stopped_by"], "emergency_stop", "{op}");
    wait_for("the latched fault", || faults(addr) & 1 == 1);
    // Latched: homing fails, as it did for ever before ClearFaults was sent.
    let r = http(addr, "POST", "/v1/stage/home", "");
    assert_eq!(r.status, 202);
    let op = wait_op(addr, r.json()["url"].as_str().unwrap());
    assert_eq!(op["state"], "failed", "{op}");
    assert!(op["error"].as_str().unwrap().contains("fault"), "{op}");
    // The way back.
    let r = http(addr, "POST", "/v1/stage/clear-faults", "");
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.json()["faults_before"], 1);
    assert_eq!(
        r.json()["needs_home"],
        json!(["sensor_distance"]),
        "{}",
        r.json()
    );
    wait_for("the fault to clear", || faults(addr) == 0);
    // The stopped axis moves only once it is homed again.
    let r = http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 161}"#,
    );
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.body));
    let r = http(addr, "POST", "/v1/stage/home", "");
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().unwrap())["state"],
        "succeeded"
    );
    let r = http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 161}"#,
    );
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().unwrap())["state"],
        "succeeded"
    );
}

#[test]
fn a_running_sweep_owns_the_motion_and_the_stops_end_it_saying_why() {
    let s = serve_rig(SimRigOptions::new(temp_storage("own")));
    let addr = s.addr;
    let id = start_scan(addr);
    let before = s.rig.stage_sim.moves_started();
    // Every way to move the rig is refused, naming the sweep.
    let focus = {
        let mut f: Value = serde_json::from_str(
            &std::fs::read_to_string(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/config/examples/focus.json"
            ))
            .unwrap(),
        )
        .unwrap();
        f["apply"] = json!(true);
        f.to_string()
    };
    for (method, path, body) in [
        ("POST", "/v1/stage/move", r#"{"lens_tilt_deg": 3}"#),
        ("POST", "/v1/stage/home", ""),
        ("POST", "/v1/optics/focus", focus.as_str()),
        ("POST", "/v1/stage/clear-faults", ""),
    ] {
        let r = http(addr, method, path, body);
        assert_eq!(
            r.status,
            409,
            "{path}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert!(
            r.json()["detail"].as_str().unwrap().contains(&id),
            "{path}: {}",
            r.json()
        );
    }
    // Computing is not moving.
    let mut plain: Value = serde_json::from_str(&focus).unwrap();
    plain["apply"] = json!(false);
    assert_eq!(
        http(addr, "POST", "/v1/optics/focus", &plain.to_string()).status,
        200
    );
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["gain_db"] = json!(3.0);
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        409
    );
    // No lens tilt reached the device: the sweep's own moves only.
    std::thread::sleep(Duration::from_millis(200));
    let tilt_moves = s.rig.stage_sim.moves_started()[0] - before[0];
    assert_eq!(tilt_moves, 0);
    // A stop ends the sweep, which says so.
    let r = http(addr, "POST", "/v1/stage/stop", "");
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["sweep"], id.as_str());
    let m = wait_sweep(addr, &id, Duration::from_secs(20));
    assert_eq!(
        (m["state"].as_str(), m["stopped_by"].as_str()),
        (Some("cancelled"), Some("stop")),
        "{m}"
    );
    // An emergency stop does too, and the rig is back after a clear and a homing.
    let id = start_scan(addr);
    assert_eq!(
        http(addr, "POST", "/v1/stage/emergency-stop", "").status,
        200
    );
    let m = wait_sweep(addr, &id, Duration::from_secs(20));
    assert_eq!(
        (m["state"].as_str(), m["stopped_by"].as_str()),
        (Some("cancelled"), Some("emergency_stop")),
        "{m}"
    );
    assert_eq!(http(addr, "POST", "/v1/stage/clear-faults", "").status, 200);
    home(addr);
    // A sweep does not start over a move that is still running.
    let r = http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 190}"#,
    );
    assert_eq!(r.status, 202);
    let body = json!({ "poses": [{ "sensor_distance_mm": 160 }] });
    let r2 = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r2.status, 409, "{}", String::from_utf8_lossy(&r2.body));
    assert_eq!(
        wait_op(addr, r.json()["url"].as_str().unwrap())["state"],
        "succeeded"
    );
}

#[test]
fn a_foreign_web_page_cannot_move_the_motors() {
    let s = serve_rig(SimRigOptions::new(temp_storage("csrf")));
    let addr = s.addr;
    let before = s.rig.stage_sim.physical_steps();
    let mv = r#"{"lens_tilt_deg": 2}"#;
    let own = format!("http://{addr}");
    let rebound = format!("evil.example:{}", addr.port());
    let cases: Vec<Forged> = vec![
        // The "simple" request a page may send anywhere without asking first.
        (vec![("Content-Type", "text/plain")], 415, "Content-Type"),
        (
            vec![("Content-Type", "application/x-www-form-urlencoded")],
            415,
            "Content-Type",
        ),
        // A page of another site.
        (vec![("Origin", "http://evil.example")], 403, "Origin"),
        (vec![("Origin", "null")], 403, "Origin"),
        (
            vec![("Sec-Fetch-Site", "cross-site")],
            403,
            "Sec-Fetch-Site",
        ),
        // A page whose DNS name was rebound to 127.0.0.1 reaches us under its own name.
        (vec![("Host", rebound.as_str())], 403, "Host"),
    ];
    for (headers, status, field) in &cases {
        let r = request(addr, "POST", "/v1/stage/move", headers, mv);
        assert_eq!(
            r.status,
            *status,
            "{headers:?}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(r.content_type, "application/problem+json");
        assert_eq!(r.json()["field"], *field, "{headers:?}");
    }
    // Nor read frames through a rebound name, nor stop the rig from a foreign page.
    let r = request(
        addr,
        "GET",
        "/v1/camera/frame",
        &[("Host", rebound.as_str())],
        "",
    );
    assert_eq!(r.status, 403);
    let r = request(
        addr,
        "POST",
        "/v1/stage/emergency-stop",
        &[("Origin", "http://evil.example")],
        "",
    );
    assert_eq!(r.status, 403);
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(
        s.rig.stage_sim.physical_steps(),
        before,
        "a forged request moved the rig"
    );
    assert_eq!(faults(addr), 0);
    // The daemon's own origin, by address or by localhost, may.
    let local = format!("http://localhost:{}", addr.port());
    for origin in [own.as_str(), local.as_str()] {
        let r = request(addr, "POST", "/v1/stage/move", &[("Origin", origin)], mv);
        assert_eq!(
            r.status,
            202,
            "{origin}: {}",
            String::from_utf8_lossy(&r.body)
        );
        wait_op(addr, r.json()["url"].as_str().unwrap());
    }
}

#[test]
fn bodies_of_the_wrong_shape_move_nothing_and_every_error_is_a_problem_document() {
    let s = serve_rig(SimRigOptions::new(temp_storage("shape")));
    let addr = s.addr;
    let before = s.rig.stage_sim.physical_steps();
    // serde alone reads `[1]` as the first field: lens tilt 1 degree.
    for body in ["[1]", "[1, 2, 3, 4, 160]", r#"{"scan": [1, 2, 3, 4]}"#] {
        let path = if body.contains("scan") {
            "/v1/sweeps"
        } else {
            "/v1/stage/move"
        };
        let r = http(addr, "POST", path, body);
        assert_eq!(
            r.status,
            400,
            "{body}: {}",
            String::from_utf8_lossy(&r.body)
        );
    }
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(s.rig.stage_sim.physical_steps(), before);
    let big = format!("{{\"holder\": \"{}\"}}", "x".repeat(2 << 20));
    let cases: Vec<Refused> = vec![
        ("GET", "/v1/nothing", &[], String::new(), 404),
        ("DELETE", "/v1/status", &[], String::new(), 405),
        ("PATCH", "/v1/stage/move", &[], String::new(), 405),
        ("POST", "/v1/lease", &[], big, 413),
        (
            "GET",
            "/v1/events?last_event_id=abc",
            &[],
            String::new(),
            400,
        ),
        (
            "GET",
            "/v1/events",
            &[("Last-Event-ID", "x1")],
            String::new(),
            400,
        ),
        ("GET", "/v1/operations/abc", &[], String::new(), 400),
        ("GET", "/v1/sweeps/x/frames/-1", &[], String::new(), 400),
    ];
    for (method, path, headers, body, status) in cases {
        let r = request(addr, method, path, headers, &body);
        assert_eq!(r.status, status, "{method} {path}");
        assert_eq!(
            r.content_type, "application/problem+json",
            "{method} {path}"
        );
        let p = r.json();
        assert_eq!(p["status"], status, "{method} {path}: {p}");
        assert!(p["type"]
            .as_str()
            .unwrap()
            .starts_with("https://scheimd.dev/problems/"));
    }
}

#[test]
fn viewers_never_take_the_camera_from_a_sweep() {
    let s = serve_rig(SimRigOptions::new(temp_storage("viewers")));
    let addr = s.addr;
    let id = start_scan(addr);
    // Four clients asking for frames as fast as they can while the sweep runs.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let clients: Vec<_> = (0..4)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut got = 0;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let r = http(addr, "GET", "/v1/camera/frame", "");
                    if r.status == 200 {
                        got += 1;
                    }
                }
                got
            })
        })
        .collect();
    let m = wait_sweep(addr, &id, Duration::from_secs(120));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let served: usize = clients.into_iter().map(|c| c.join().unwrap()).sum();
    assert_eq!(m["state"], "completed", "{m}");
    assert!(served > 4, "the viewers were served {served} frames");
    // Consecutive camera sequence numbers: no capture was taken between the sweep's frames.
    let seq: Vec<u64> = m["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["camera_sequence"].as_u64().unwrap())
        .collect();
    for w in seq.windows(2) {
        assert_eq!(
            w[1],
            w[0] + 1,
            "a viewer's capture came between frames: {seq:?}"
        );
    }
}

/// Reads until the peer closes (or `within` passes); true when it closed.
fn closed_within(sock: &mut TcpStream, within: Duration) -> bool {
    sock.set_read_timeout(Some(within)).unwrap();
    let mut buf = [0u8; 1024];
    let start = Instant::now();
    loop {
        match sock.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return false
            }
            // Reset by the peer: closed too.
            Err(_) => return true,
        }
        if start.elapsed() > within {
            return false;
        }
    }
}

#[test]
fn idle_and_half_sent_connections_are_closed_and_the_number_of_them_is_bounded() {
    let limits = scheimd::serve::ServeLimits {
        max_connections: 6,
        // Long enough that the held connections are still held when the seventh comes, on a
        // machine busy with the rest of the suite.
        header_read_timeout: Duration::from_millis(2500),
    };
    let s = serve_rig_with(SimRigOptions::new(temp_storage("conns")), limits);
    let addr = s.addr;
    // A sweep runs through all of this and must not notice.
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 170.0, "step": 1.0 }, "format": "png" });
    let id = http(addr, "POST", "/v1/sweeps", &body.to_string()).json()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // The daemon's count of open connections: first until the earlier requests' connections
    // are closed on its side (one still open would take a slot from the six below), then until
    // it has accepted all six (a fixed wait failed on a loaded machine).
    let open =
        || scheimd::acquisition::metrics::Metrics::get(&s.rig.state.acq.metrics().connections_open);
    let wait_for = |n: u64| {
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while open() != n {
            assert!(
                std::time::Instant::now() < deadline,
                "{} open, not {n}",
                open()
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    wait_for(0);
    // Six connections held: idle ones, and one that sent half a request head.
    let mut held: Vec<TcpStream> = (0..5).map(|_| TcpStream::connect(addr).unwrap()).collect();
    let mut half = TcpStream::connect(addr).unwrap();
    half.write_all(b"GET /v1/status HTTP/1.1\r\nHost: ")
        .unwrap();
    wait_for(6);
    // The seventh, which sends no head either, is answered 503 (a problem document) once the
    // stop lane's head timeout has passed: only a stop would have been served.
    let mut extra = TcpStream::connect(addr).unwrap();
    extra
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let mut text = String::new();
    let _ = extra.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 503"), "{text:?}");
    assert!(text.contains("application/problem+json"));
    // Within the header timeout every held connection is closed by the daemon.
    assert!(
        closed_within(&mut half, Duration::from_secs(6)),
        "a half-sent request was kept"
    );
    for sock in &mut held {
        assert!(
            closed_within(sock, Duration::from_secs(6)),
            "an idle connection was kept"
        );
    }
    // And new clients are served again.
    assert_eq!(http(addr, "GET", "/v1/status", "").status, 200);
    let metrics = String::from_utf8(http(addr, "GET", "/metrics", "").body).unwrap();
    assert!(
        metrics.contains("scheimd_http_connections_refused_total 1"),
        "{metrics}"
    );
    let m = wait_sweep(addr, &id, Duration::from_secs(120));
    assert_eq!(m["state"], "completed", "{m}");
}

/// A capture holds the camera's lock for a whole frame (and a camera that hangs holds it for
/// its timeout): what clients poll must not wait for it. An 8 s exposure holds it here.
#[test]
fn status_and_camera_settings_do_not_wait_for_the_camera() {
    let storage = temp_storage("camera-lock");
    let s = serve_rig(SimRigOptions::new(&storage));
    let addr = s.addr;
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["exposure_us"] = serde_json::json!(8_000_000.0);
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        200
    );
    let capture = std::thread::spawn(move || http(addr, "GET", "/v1/camera/frame", "").status);
    std::thread::sleep(Duration::from_millis(500));
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for path in ["/v1/status", "/v1/camera/settings", "/v1/openapi.json"] {
            let _ = tx.send((path, http(addr, "GET", path, "").status));
        }
    });
    for _ in 0..3 {
        // Well before the exposure ends (8 s after the capture began).
        let answer = rx.recv_timeout(Duration::from_secs(4));
        assert!(
            matches!(answer, Ok((_, 200))),
            "{answer:?} while the camera is busy"
        );
    }
    assert_eq!(capture.join().expect("capture"), 200);
    let _ = std::fs::remove_dir_all(storage);
}

/// The soak's and the benchmark's kept connection: the daemon closes it once idle for its
/// header timeout, so the client opens a new one first when it has sat idle (a starved soak
/// once wrote into a closed socket: "Broken pipe"), and a connection closed under it is an
/// error, never a status of 0.
#[test]
fn a_kept_loopback_connection_is_opened_afresh_after_sitting_idle() {
    use scheimd::loopback::Conn;
    let limits = scheimd::serve::ServeLimits {
        max_connections: 16,
        header_read_timeout: Duration::from_millis(800),
    };
    let s = serve_rig_with(SimRigOptions::new(temp_storage("idle-conn")), limits);
    let mut kept = Conn::open(s.addr)
        .unwrap()
        .reopening_after(Duration::from_millis(300));
    assert_eq!(kept.call("GET", "/v1/status", "").unwrap().0, 200);
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(kept.call("GET", "/v1/status", "").unwrap().0, 200);
    // One that does not reopen in time finds the daemon gone from the other end.
    let mut stale = Conn::open(s.addr)
        .unwrap()
        .reopening_after(Duration::from_secs(60));
    assert_eq!(stale.call("GET", "/v1/status", "").unwrap().0, 200);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(stale.call("GET", "/v1/status", "").is_err());
}
