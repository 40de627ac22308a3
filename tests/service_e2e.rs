//! The daemon as a process: `kill -9` mid-sweep and a restart find the sweep interrupted with
//! every listed frame whole; under a systemd-style notify socket it reports READY and
//! WATCHDOG, and SIGTERM stops motion, marks the running sweep and exits 0.

mod common;

use common::*;
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

fn spawn_daemon(storage: &Path, notify: Option<&Path>) -> (Child, SocketAddr) {
    let mut args: Vec<&std::ffi::OsStr> = ["serve", "--bind", "127.0.0.1:0", "--storage"]
        .iter()
        .map(|s| s.as_ref())
        .collect();
    args.push(storage.as_os_str());
    let envs: Vec<(&str, &std::ffi::OsStr)> = match notify {
        Some(sock) => vec![
            ("NOTIFY_SOCKET", sock.as_os_str()),
            ("WATCHDOG_USEC", "300000".as_ref()),
        ],
        None => vec![],
    };
    spawn_scheimd(&args, &envs)
}

/// Starts a long sweep and waits until `frames` are stored; returns its id.
fn sweep_until(addr: SocketAddr, frames: usize) -> String {
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 190.0, "step": 0.5 }, "format": "tiff" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    wait_frames(addr, &id, frames);
    id
}

#[test]
fn after_kill_9_and_a_restart_the_sweep_is_interrupted_with_its_frames_intact() {
    let storage = temp_storage("kill9");
    let (mut child, addr) = spawn_daemon(&storage, None);
    home(addr);
    let id = sweep_until(addr, 3);
    child.kill().expect("SIGKILL");
    child.wait().expect("reaped");

    let (mut child, addr) = spawn_daemon(&storage, None);
    let m = http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json();
    assert_eq!(m["state"], "interrupted", "{m}");
    let n = m["frames"].as_array().unwrap().len();
    assert!(
        n >= 3 && n < m["planned_frames"].as_u64().unwrap() as usize,
        "{n}"
    );
    frames_are_whole(addr, &id, &m);
    let leftovers: Vec<_> = std::fs::read_dir(storage.join(&id))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let _ = child.kill();
    let _ = child.wait();
}

#[test]
fn under_systemd_it_notifies_and_sigterm_marks_the_sweep_and_exits_0() {
    let storage = temp_storage("sigterm");
    std::fs::create_dir_all(&storage).unwrap();
    let sock_path = storage.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    // Read notifications as systemd does, all the time.
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let log = seen.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = sock.recv(&mut buf) {
            log.lock()
                .unwrap()
                .push(String::from_utf8_lossy(&buf[..n]).to_string());
        }
    });
    let (mut child, addr) = spawn_daemon(&storage.join("sweeps"), Some(&sock_path));
    let recv_until = |what: &str, within: Duration| {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if seen
                .lock()
                .unwrap()
                .iter()
                .any(|m| m.lines().any(|l| l == what))
            {
                return true;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    };
    assert!(recv_until("READY=1", Duration::from_secs(10)), "{seen:?}");
    assert!(recv_until("WATCHDOG=1", Duration::from_secs(2)), "{seen:?}");
    home(addr);
    let id = sweep_until(addr, 2);
    let term = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let deadline = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < deadline, "scheimd did not exit on SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status:?}");
    assert!(recv_until("STOPPING=1", Duration::from_secs(1)), "{seen:?}");
    let text =
        std::fs::read_to_string(storage.join("sweeps").join(&id).join("manifest.json")).unwrap();
    let m: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(m["state"], "interrupted", "{m}");
    assert!(m["error"].as_str().unwrap().contains("SIGTERM"));
    assert!(m["frames"].as_array().unwrap().len() >= 2);
}

#[test]
fn a_configured_rig_on_a_serial_port_runs_a_sweep() {
    // The stage is scheim-sim in its own process behind a pty, reached at a stable link path
    // as a udev by-id link would be, over a link that loses 1 % of its bytes.
    let dir = temp_storage("configured");
    std::fs::create_dir_all(&dir).unwrap();
    let (mut sim, link) = spawn_sim_stage(&dir, &["--drop-rate", "0.01"]);
    let cfg = rig_config(&dir, &link, &dir.join("sweeps"), None);
    let check = Command::new(env!("CARGO_BIN_EXE_scheimd"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let (mut daemon, addr) = spawn_scheimd(
        &[
            "serve".as_ref(),
            "--bind".as_ref(),
            "127.0.0.1:0".as_ref(),
            "--config".as_ref(),
            cfg.as_os_str(),
        ],
        &[],
    );
    home(addr);
    let status = http(addr, "GET", "/v1/status", "").json();
    assert_eq!(status["stage"]["device"]["axis_count"], 5, "{status}");
    assert_eq!(status["camera"]["width_px"], 1280);
    let body = json!({ "scan": { "axis": "lens_tilt", "start": -1.0, "stop": 1.0, "step": 1.0 }, "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "completed", "{m}");
    for (k, f) in m["frames"].as_array().unwrap().iter().enumerate() {
        let want = -1.0 + k as f64;
        let got = f["measured"]["lens_tilt"].as_f64().unwrap();
        assert!((got - want).abs() < 0.01, "frame {k}: {got}");
    }
    frames_are_whole(addr, &id, &m);
    assert!(dir.join("sweeps").join(&id).join("manifest.json").exists());
    let _ = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status();
    let _ = daemon.wait();
    let _ = sim.kill();
    let _ = sim.wait();
}
