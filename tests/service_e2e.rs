//! The daemon as a process: `kill -9` mid-sweep and a restart find the sweep interrupted with
//! every listed frame whole (twenty times, at random points); under a systemd-style notify
//! socket it reports READY and WATCHDOG, and SIGTERM stops motion, marks the running sweep and
//! exits 0, with the stage unplugged too; a full disk ends a sweep `failed`, not `running`.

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

fn sigterm_and_wait(child: &mut Child, within: Duration) -> std::process::ExitStatus {
    let term = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let deadline = Instant::now() + within;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("scheimd did not exit within {within:?} of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn sigterm_with_the_stage_unplugged_exits_promptly() {
    // The stage controller's process ends, as a pulled USB cable ends a real one.
    let dir = temp_storage("unplugged");
    std::fs::create_dir_all(&dir).unwrap();
    let (mut sim, link) = spawn_sim_stage(&dir, &[]);
    let cfg = rig_config(&dir, &link, &dir.join("sweeps"), None);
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
    let _ = sim.kill();
    let _ = sim.wait();
    let deadline = Instant::now() + Duration::from_secs(10);
    while http(addr, "GET", "/v1/status", "").json()["stage"]["link_up"] != false {
        assert!(
            Instant::now() < deadline,
            "the daemon never saw the stage go"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // A stop with no stage answers at once; it does not hang the caller.
    let t = Instant::now();
    let r = http(addr, "POST", "/v1/stage/stop", "");
    assert_eq!(r.status, 503, "{}", String::from_utf8_lossy(&r.body));
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    // Under systemd's default 15 s stop timeout, with room to spare.
    let t = Instant::now();
    let status = sigterm_and_wait(&mut daemon, Duration::from_secs(10));
    assert!(status.success(), "{status:?}");
    eprintln!("exited {:?} after SIGTERM", t.elapsed());
}

/// Files of a sweep directory that recovery should have removed: temporaries and frames the
/// manifest does not list.
fn leftovers(dir: &Path, m: &Value) -> Vec<String> {
    let listed: Vec<&str> = m["frames"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|f| f["file"].as_str())
        .collect();
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| {
            n.ends_with(".tmp") || (n.starts_with("frame-") && !listed.contains(&n.as_str()))
        })
        .collect()
}

fn metric(addr: SocketAddr, name: &str) -> f64 {
    let text = String::from_utf8(http(addr, "GET", "/metrics", "").body).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{name} ")))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name} not in {text}"))
}

#[test]
fn twenty_kill_9s_at_random_points_of_a_sweep_leave_whole_frames_and_nothing_else() {
    let storage = temp_storage("kill9-loop");
    // A deterministic spread of moments: before the first frame, during a write, between.
    let mut seed: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let (mut child, mut addr) = spawn_daemon(&storage, None);
    let mut interrupted: Vec<String> = Vec::new();
    for round in 0..20 {
        home(addr);
        let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 190.0, "step": 1.0 }, "format": "tiff" });
        let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
        assert_eq!(
            r.status,
            202,
            "round {round}: {}",
            String::from_utf8_lossy(&r.body)
        );
        let id = r.json()["id"].as_str().unwrap().to_string();
        std::thread::sleep(Duration::from_millis(next() % 1500));
        child.kill().expect("SIGKILL");
        child.wait().expect("reaped");
        interrupted.push(id.clone());
        (child, addr) = spawn_daemon(&storage, None);
        // Exactly the one sweep this start recovered is counted.
        assert_eq!(
            metric(addr, "scheimd_sweeps_interrupted_total"),
            1.0,
            "round {round}"
        );
        let m = http(addr, "GET", &format!("/v1/sweeps/{id}"), "").json();
        assert_eq!(m["state"], "interrupted", "round {round}: {m}");
        frames_are_whole(addr, &id, &m);
        let left = leftovers(&storage.join(&id), &m);
        assert!(left.is_empty(), "round {round}: {left:?}");
    }
    // Every sweep of the twenty is listed, interrupted, whole.
    let list = http(addr, "GET", "/v1/sweeps", "").json();
    for id in &interrupted {
        let s = list
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["id"] == id.as_str())
            .unwrap_or_else(|| panic!("{id} is not listed"));
        assert_eq!(s["state"], "interrupted");
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// `scheimd serve` in a mount namespace of its own over a 3 MB tmpfs at `mnt`; the shell there
/// fills the disk once a sweep directory appears. Needs root or unprivileged user namespaces.
fn spawn_on_small_disk(mnt: &Path) -> (Child, SocketAddr) {
    use std::io::BufRead;
    let script = format!(
        "mount -t tmpfs -o size=3m tmpfs '{m}' || exit 97; \
         ( until ls -d '{m}'/sweeps/sweep-* >/dev/null 2>&1; do sleep 0.02; done; sleep 0.4; \
           dd if=/dev/zero of='{m}/filler' bs=16k 2>/dev/null ) & \
         exec '{bin}' serve --bind 127.0.0.1:0 --storage '{m}/sweeps'",
        m = mnt.display(),
        bin = env!("CARGO_BIN_EXE_scheimd"),
    );
    let mut child = Command::new("unshare")
        .args(["--mount", "--map-root-user", "sh", "-c", &script])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .env_remove("NOTIFY_SOCKET")
        .spawn()
        .expect("unshare (util-linux) runs the daemon in a mount namespace of its own");
    let mut reader = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    reader.read_line(&mut line).unwrap();
    std::thread::spawn(move || std::io::copy(&mut reader, &mut std::io::sink()));
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split("/v1/status").next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| {
            let status = child.wait().ok();
            panic!(
                "no daemon on a 3 MB tmpfs (exit {status:?}): this test needs root or \
                 unprivileged user namespaces to mount one"
            )
        });
    (child, addr)
}

#[test]
fn a_full_disk_ends_the_sweep_failed_and_a_sweep_too_big_is_refused() {
    let dir = temp_storage("full-disk");
    let mnt = dir.join("mnt");
    std::fs::create_dir_all(&mnt).unwrap();
    let (mut child, addr) = spawn_on_small_disk(&mnt);
    home(addr);
    let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
    settings["pixel_format"] = json!("Mono16");
    // A 640 x 512 window of the built-in rig's 1280 x 1024 sensor.
    settings["roi"] = json!({ "x": 320, "y": 256, "width": 640, "height": 512 });
    assert_eq!(
        http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
        200
    );
    // 41 frames of 640 x 512 x 16 bit (27 MB) cannot fit in 3 MB: refused, with the figures.
    let big = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 190.0, "step": 1.0 }, "format": "tiff" });
    let r = http(addr, "POST", "/v1/sweeps", &big.to_string());
    assert_eq!(r.status, 507, "{}", String::from_utf8_lossy(&r.body));
    assert!(
        r.json()["detail"].as_str().unwrap().contains("MB"),
        "{}",
        r.json()
    );
    // Four frames (2.6 MB) fit when asked; then the disk fills under the sweep.
    let small = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 153.0, "step": 1.0 }, "format": "tiff" });
    let r = http(addr, "POST", "/v1/sweeps", &small.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = wait_sweep(addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "failed", "{m}");
    assert!(m["error"].as_str().unwrap().contains("space"), "{m}");
    frames_are_whole(addr, &id, &m);
    // The list agrees, and the daemon answers on.
    let list = http(addr, "GET", "/v1/sweeps", "").json();
    assert!(
        list.as_array()
            .unwrap()
            .iter()
            .any(|s| s["id"] == id.as_str() && s["state"] == "failed"),
        "{list}"
    );
    assert!(http(addr, "GET", "/v1/sweeps", "")
        .json()
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["state"] != "running"));
    let status = sigterm_and_wait(&mut child, Duration::from_secs(10));
    assert!(status.success(), "{status:?}");
}

#[test]
fn out_of_file_descriptors_a_sweep_fails_cleanly_and_the_daemon_recovers() {
    // 64 descriptors, and clients that want 150 connections (above http.max_connections'
    // default, as an attacker would be): the daemon runs out of descriptors in the middle of a
    // sweep. It must end that sweep in a state the API reports, and serve again once they go.
    let dir = temp_storage("nofile");
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("rig.toml");
    let sim = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/sim-ideal.toml"
    ))
    .unwrap();
    let lens = concat!(env!("CARGO_MANIFEST_DIR"), "/config/lenses/iris-150mm.json");
    let text = sim
        .replace(
            "lens = { profile = \"lenses/iris-150mm.json\" }",
            &format!("lens = {{ profile = \"{lens}\" }}"),
        )
        .replace("[http]", "[http]\nheader_read_timeout_s = 1.0");
    assert!(
        text.contains("header_read_timeout_s"),
        "the config template changed"
    );
    std::fs::write(&cfg, text).unwrap();
    let storage = dir.join("sweeps");
    let (mut child, addr) = spawn_scheimd_under(
        &["prlimit", "--nofile=64:64"],
        &[
            "serve".as_ref(),
            "--config".as_ref(),
            cfg.as_os_str(),
            "--bind".as_ref(),
            "127.0.0.1:0".as_ref(),
            "--storage".as_ref(),
            storage.as_os_str(),
        ],
        &[],
    );
    home(addr);
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 170.0, "step": 1.0 }, "format": "tiff" });
    let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let flood: Vec<std::net::TcpStream> = (0..150)
        .filter_map(|_| std::net::TcpStream::connect(addr).ok())
        .collect();
    std::thread::sleep(Duration::from_secs(3));
    drop(flood);
    // Back: the daemon answers, and the sweep ended one way or the other.
    let deadline = Instant::now() + Duration::from_secs(60);
    let m = loop {
        let r = request(addr, "GET", &format!("/v1/sweeps/{id}"), &[], "");
        if r.status == 200 && r.json()["state"] != "running" {
            break r.json();
        }
        assert!(
            Instant::now() < deadline,
            "the sweep never ended, or the daemon never came back"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    eprintln!(
        "sweep ended {} ({:?}) with {} frames",
        m["state"],
        m["error"],
        m["frames"].as_array().unwrap().len()
    );
    assert!(
        ["completed", "failed"].contains(&m["state"].as_str().unwrap()),
        "{m}"
    );
    frames_are_whole(addr, &id, &m);
    // The disk agrees once descriptors are free again.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let text =
            std::fs::read_to_string(storage.join(&id).join("manifest.json")).unwrap_or_default();
        if serde_json::from_str::<Value>(&text).is_ok_and(|d| d["state"] == m["state"]) {
            break;
        }
        let _ = http(addr, "GET", &format!("/v1/sweeps/{id}"), "");
        assert!(
            Instant::now() < deadline,
            "the manifest on disk never caught up: {text}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // And the next sweep runs whole.
    let small = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 152.0, "step": 1.0 }, "format": "png" });
    let r = http(addr, "POST", "/v1/sweeps", &small.to_string());
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let next = wait_sweep(
        addr,
        r.json()["id"].as_str().unwrap(),
        Duration::from_secs(60),
    );
    assert_eq!(next["state"], "completed", "{next}");
    let status = sigterm_and_wait(&mut child, Duration::from_secs(10));
    assert!(status.success(), "{status:?}");
}

/// A configured port that does not exist yet: the daemon says why it cannot open it (once, not
/// at every retry), keeps trying, and links up when the port appears, with no restart.
#[test]
fn a_missing_stage_port_is_logged_with_its_reason_and_found_when_it_appears() {
    use std::io::BufRead;
    let dir = temp_storage("missing-port");
    std::fs::create_dir_all(&dir).unwrap();
    let link = dir.join("ttySCHEIM");
    let cfg = rig_config(&dir, &link, &dir.join("sweeps"), None);
    let mut daemon = Command::new(env!("CARGO_BIN_EXE_scheimd"))
        .args(["serve", "--bind", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .env("RUST_LOG", "info")
        .env_remove("NOTIFY_SOCKET")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = daemon.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let _ = tx.send(line);
        }
    });
    let mut stdout = std::io::BufReader::new(daemon.stdout.take().unwrap());
    let mut first = String::new();
    stdout.read_line(&mut first).unwrap();
    std::thread::spawn(move || std::io::copy(&mut stdout, &mut std::io::sink()));
    let addr: std::net::SocketAddr = first
        .split("http://")
        .nth(1)
        .and_then(|r| r.split("/v1/status").next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no address in {first:?}"));
    let lines_for = |d: Duration| -> Vec<String> {
        let end = Instant::now() + d;
        let mut out = Vec::new();
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match rx.recv_timeout(left) {
                Ok(l) => out.push(l),
                Err(_) => break,
            }
        }
        out
    };
    // Two seconds of retries (every 20 ms doubling to 1 s): one line, with the path and why.
    let early = lines_for(Duration::from_secs(2));
    let cannot: Vec<&String> = early
        .iter()
        .filter(|l| l.contains("cannot open the stage port"))
        .collect();
    assert_eq!(cannot.len(), 1, "{early:#?}");
    assert!(
        cannot[0].contains(&link.display().to_string()) && cannot[0].contains("No such file"),
        "{}",
        cannot[0]
    );
    assert_eq!(
        http(addr, "GET", "/v1/status", "").json()["stage"]["link_up"],
        false
    );
    // The port appears: found without a restart.
    let (mut sim, _) = spawn_sim_stage(&dir, &[]);
    let later = lines_for(Duration::from_secs(3));
    assert!(
        later.iter().any(|l| l.contains("stage port open")),
        "{later:#?}"
    );
    home(addr);
    daemon.kill().unwrap();
    daemon.wait().unwrap();
    sim.kill().unwrap();
    sim.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
