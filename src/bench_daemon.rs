//! `scheimd bench-daemon`: the daemon's figures on the built-in simulated rig, over loopback
//! HTTP, printed as JSON. Sweep wall time against its physical bound (the sum over frames of
//! move + settle + exposure, the moves timed from the axes' trapezoidal profiles), status
//! requests per second, frame download MB/s, and memory while 20 clients watch the live view
//! during a sweep. The readout is the simulated sensor's (rows x its line time), as each
//! frame's record reports it.

use crate::hardware::sim_rig::sim_rig_axes;
use crate::loopback::{clock_ticks_per_s, rss_kib, thread_cpu_ticks, Conn};
use crate::rig::{SimRig, SimRigOptions};
use crate::serve::{serve_on_loopback, ServeLimits};
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

fn io(e: std::io::Error) -> String {
    e.to_string()
}

fn wait(
    c: &mut Conn,
    url: &str,
    key: &str,
    until: impl Fn(&Value) -> bool,
) -> Result<Value, String> {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let v = c.json("GET", url, "").map_err(io)?;
        if until(&v[key]) {
            return Ok(v);
        }
        if Instant::now() > deadline {
            return Err(format!("{url} did not finish: {v}"));
        }
        // Slow enough that the bench's own requests do not compete with the sweep.
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Runs a sweep and returns (manifest, wall seconds from the POST to the end).
fn sweep(c: &mut Conn, body: &Value) -> Result<(Value, f64), String> {
    let t0 = Instant::now();
    let r = c
        .json("POST", "/v1/sweeps", &body.to_string())
        .map_err(io)?;
    let id = r["id"]
        .as_str()
        .ok_or(format!("sweep refused: {r}"))?
        .to_string();
    let m = wait(c, &format!("/v1/sweeps/{id}"), "state", |s| s != "running")?;
    Ok((m, t0.elapsed().as_secs_f64()))
}

/// Moves the sensor to where the sweep starts (155 mm), so the bound and the sweep make the
/// same moves.
fn to_start(c: &mut Conn) -> Result<(), String> {
    move_to(c, &json!({"sensor_distance_mm": 155.0}))
}

fn move_to(c: &mut Conn, targets: &Value) -> Result<(), String> {
    let op = c
        .json("POST", "/v1/stage/move", &targets.to_string())
        .map_err(io)?;
    wait(c, op["url"].as_str().ok_or("move refused")?, "state", |s| {
        s != "running"
    })?;
    Ok(())
}

/// A sweep's physical bound from its manifest, moving one axis from `start`: every move's
/// trapezoid and settle, every exposure, and every readout in software; in a triggered run on
/// a global shutter the readout overlaps the next move, so only the last frame's counts.
fn bound_s(
    m: &Value,
    axis: &crate::hardware::stage::AxisConfig,
    start: f64,
    exposure_s: f64,
    triggered: bool,
) -> f64 {
    let name = axis.axis.to_string();
    let frames = m["plan"].as_array().cloned().unwrap_or_default();
    let mut previous = start;
    let mut bound = 0.0;
    // The readout a frame's record gives (the simulated sensor's rows x line time).
    let readout_s = m["frames"][0]["readout_us"].as_f64().unwrap_or(0.0) * 1e-6;
    for f in &frames {
        let target = f[&name].as_f64().unwrap_or(previous);
        if (target - previous).abs() > 1e-9 {
            bound += axis.move_time_s(target - previous) + axis.settle_ms as f64 * 1e-3;
        }
        bound += exposure_s + if triggered { 0.0 } else { readout_s };
        previous = target;
    }
    bound + if triggered { readout_s } else { 0.0 }
}

/// Software- against hardware-triggered sweeps, a 41-frame focal sweep and a 20-frame tilt
/// sweep, each at 0, 8 and 16 ms of one-way link latency, against their bounds (the
/// hardware-triggered one a second time without per-frame quality); time from
/// the daemon's own clock (the manifest's created to finished), beside the wall time a client
/// polling every 50 ms sees.
fn trigger_bench(c: &mut Conn, rig: &SimRig, exposure_s: f64) -> Result<Value, String> {
    let axes = sim_rig_axes();
    let find = |a| {
        axes.iter()
            .find(|c| c.axis == a)
            .cloned()
            .ok_or("no such axis")
    };
    let focal_axis = find(crate::optics::Axis::SensorDistance)?;
    let tilt_axis = find(crate::optics::Axis::LensTilt)?;
    let sweeps = [
        (
            "focal_41",
            json!({"sensor_distance_mm": 155.0, "lens_tilt_deg": 0.0}),
            json!({ "scan": { "axis": "sensor_distance", "start": 155.0, "stop": 165.0, "step": 0.25 }, "format": "tiff" }),
            focal_axis,
            155.0,
        ),
        (
            "tilt_20",
            json!({"sensor_distance_mm": 160.0, "lens_tilt_deg": -1.9}),
            json!({ "scan": { "axis": "lens_tilt", "start": -1.9, "stop": 1.9, "step": 0.2 }, "format": "tiff" }),
            tilt_axis,
            -1.9,
        ),
    ];
    let mut out = serde_json::Map::new();
    for latency_ms in [0, 8, 16] {
        rig.stage_sim.control(&format!("latency-ms {latency_ms}"));
        std::thread::sleep(Duration::from_millis(200));
        for (name, start, body, axis, from) in &sweeps {
            let mut row = serde_json::Map::new();
            // The hardware-triggered sweep also without its frames' quality: the last frame's
            // is on the sweep's time (its record is stored before the sweep ends).
            for (row_name, trigger, quality) in [
                ("software", "software", true),
                ("hardware", "hardware", true),
                ("hardware_unmeasured", "hardware", false),
            ] {
                move_to(c, start)?;
                let mut b = body.clone();
                b["trigger"] = json!(trigger);
                b["quality"] = json!(quality);
                let (m, wall) = sweep(c, &b)?;
                if m["state"] != "completed" {
                    return Err(format!("{name} {row_name} at {latency_ms} ms: {m}"));
                }
                let daemon_s = (m["finished_ms"].as_u64().unwrap_or(0)
                    - m["created_ms"].as_u64().unwrap_or(0)) as f64
                    / 1e3;
                let bound = bound_s(&m, axis, *from, exposure_s, trigger == "hardware");
                // The daemon's own bound (acquisition::bound), from the same plan: the two
                // computations must agree.
                let daemon_bound = m["bound"]["bound_s"].as_f64().unwrap_or(f64::NAN);
                if !((daemon_bound - bound).abs() <= 0.01 * bound) {
                    return Err(format!(
                        "{name} {trigger}: the manifest's bound {daemon_bound} s against {bound} s"
                    ));
                }
                row.insert(
                    row_name.into(),
                    json!({
                        "triggered_by": m["triggered_by"],
                        "frames": m["frames"].as_array().map_or(0, |f| f.len()),
                        "daemon_s": daemon_s,
                        "wall_s": wall,
                        "bound_s": bound,
                        "over_bound": daemon_s / bound - 1.0,
                    }),
                );
            }
            let speedup = row["software"]["daemon_s"].as_f64().unwrap_or(0.0)
                - row["hardware"]["daemon_s"].as_f64().unwrap_or(0.0);
            row.insert("software_minus_hardware_s".into(), json!(speedup));
            out.insert(format!("{name}_latency_{latency_ms}ms"), Value::Object(row));
        }
    }
    rig.stage_sim.control("latency-ms 0");
    Ok(Value::Object(out))
}

/// The whole benchmark, or with `triggered_only` its software- against hardware-triggered
/// sweeps alone.
pub fn run(triggered_only: bool) -> Result<Value, String> {
    let storage = std::env::temp_dir().join(format!("scheimd-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&storage);
    let rt = tokio::runtime::Runtime::new().map_err(io)?;
    let rig = rt
        .block_on(async { SimRig::start(SimRigOptions::new(&storage)) })
        .map_err(io)?;
    let addr = serve_on_loopback(&rt, rig.state.clone(), ServeLimits::default())?;
    let mut c = Conn::open(addr).map_err(io)?;
    wait(&mut c, "/v1/status", "stage", |s| s["link_up"] == true)?;
    let home = c.json("POST", "/v1/stage/home", "").map_err(io)?;
    let op = home["url"].as_str().ok_or("home refused")?.to_string();
    wait(&mut c, &op, "state", |s| s != "running")?;

    if triggered_only {
        let settings = c.json("GET", "/v1/camera/settings", "").map_err(io)?;
        let exposure_s = settings["exposure_us"].as_f64().unwrap_or(0.0) * 1e-6;
        let trigger = trigger_bench(&mut c, &rig, exposure_s)?;
        let _ = std::fs::remove_dir_all(&storage);
        return Ok(json!({ "trigger": trigger }));
    }

    // 0. The stage driver idle: linked and homed, nothing asked of it, no client.
    std::thread::sleep(Duration::from_secs(1));
    let idle_window = Duration::from_secs(5);
    let before = thread_cpu_ticks("scheimd-stage").ok_or("no scheimd-stage thread")?;
    std::thread::sleep(idle_window);
    let after = thread_cpu_ticks("scheimd-stage").ok_or("no scheimd-stage thread")?;
    let idle_percent =
        100.0 * (after - before) as f64 / clock_ticks_per_s() / idle_window.as_secs_f64();

    // 1. A focal sweep: 41 frames, 0.25 mm apart, exposure 10 ms.
    let settings = c.json("GET", "/v1/camera/settings", "").map_err(io)?;
    let exposure_s = settings["exposure_us"].as_f64().unwrap_or(0.0) * 1e-6;
    let body = json!({ "scan": { "axis": "sensor_distance", "start": 155.0, "stop": 165.0, "step": 0.25 }, "format": "tiff", "trigger": "software" });
    // Start where the sweep starts, so the bound and the sweep make the same moves.
    to_start(&mut c)?;
    let (m, wall) = sweep(&mut c, &body)?;
    let axis = sim_rig_axes()
        .into_iter()
        .find(|a| a.axis == crate::optics::Axis::SensorDistance)
        .ok_or("no sensor distance axis")?;
    let frames = m["frames"].as_array().cloned().unwrap_or_default();
    // move + settle + exposure + readout per frame, and the same without the readout.
    let mut bound = 0.0;
    let mut bound_without_readout = 0.0;
    let mut previous = 155.0;
    for f in &frames {
        let target = f["setpoints"]["sensor_distance"]
            .as_f64()
            .unwrap_or(previous);
        let moves = (target - previous).abs() > 1e-9;
        if moves {
            let motion = axis.move_time_s(target - previous) + axis.settle_ms as f64 * 1e-3;
            bound += motion;
            bound_without_readout += motion;
        }
        let readout_s = f["readout_us"].as_f64().unwrap_or(0.0) * 1e-6;
        bound += exposure_s + readout_s;
        bound_without_readout += exposure_s;
        previous = target;
    }
    let id = m["id"].as_str().unwrap_or_default().to_string();

    // 1b. The same sweep not measuring its frames (`"quality": false`): what the per-frame
    // focus measure and iris detector cost the sweep.
    to_start(&mut c)?;
    let mut unmeasured = body.clone();
    unmeasured["quality"] = json!(false);
    let (_, wall_unmeasured) = sweep(&mut c, &unmeasured)?;

    // 2. Status requests per second, one keep-alive client, then four.
    let rps = |clients: usize| -> Result<f64, String> {
        let window = Duration::from_secs(2);
        let handles: Vec<_> = (0..clients)
            .map(|_| {
                std::thread::spawn(move || -> Result<u64, String> {
                    let mut c = Conn::open(addr).map_err(io)?;
                    let t0 = Instant::now();
                    let mut n = 0u64;
                    while t0.elapsed() < window {
                        let (s, _) = c.call("GET", "/v1/status", "").map_err(io)?;
                        if s != 200 {
                            return Err(format!("status {s}"));
                        }
                        n += 1;
                    }
                    Ok(n)
                })
            })
            .collect();
        let mut total = 0;
        for h in handles {
            total += h.join().map_err(|_| "client panicked")??;
        }
        Ok(total as f64 / window.as_secs_f64())
    };
    let rps_1 = rps(1)?;
    let rps_4 = rps(4)?;

    // 3. Frame download, one client, the sweep's frames over and over.
    let t0 = Instant::now();
    let mut bytes = 0usize;
    let mut k = 0;
    while t0.elapsed() < Duration::from_secs(2) {
        let (s, b) = c
            .call(
                "GET",
                &format!("/v1/sweeps/{id}/frames/{}", k % frames.len().max(1)),
                "",
            )
            .map_err(io)?;
        if s != 200 {
            return Err(format!("frame download: status {s}"));
        }
        bytes += b.len();
        k += 1;
    }
    let mb_s = bytes as f64 / 1e6 / t0.elapsed().as_secs_f64();

    // 3b. Software against hardware trigger, at three link latencies.
    let trigger = trigger_bench(&mut c, &rig, exposure_s)?;

    // 4. Memory while 20 clients watch the live view during a sweep.
    let rss_before = rss_kib();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let viewers: Vec<_> = (0..20)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || -> u64 {
                let Ok(mut s) = TcpStream::connect(addr) else {
                    return 0;
                };
                let _ = s.set_read_timeout(Some(Duration::from_millis(500)));
                let _ = write!(s, "GET /v1/camera/live HTTP/1.1\r\nHost: {addr}\r\n\r\n");
                let mut buf = vec![0u8; 1 << 16];
                let mut got = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    match s.read(&mut buf) {
                        Ok(0) => break,
                        Ok(n) => got += n as u64,
                        Err(_) => {}
                    }
                }
                got
            })
        })
        .collect();
    let peak = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(rss_before));
    let sampling = {
        let (peak, stop) = (peak.clone(), stop.clone());
        std::thread::spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                peak.fetch_max(rss_kib(), std::sync::atomic::Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(20));
            }
        })
    };
    std::thread::sleep(Duration::from_millis(500));
    let (_, wall_watched) = sweep(&mut c, &body)?;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let live_bytes: u64 = viewers.into_iter().map(|v| v.join().unwrap_or(0)).sum();
    let _ = sampling.join();
    let _ = std::fs::remove_dir_all(&storage);
    Ok(json!({
        "rig": "built-in simulated rig, 640 x 512 Mono8 TIFF frames, in process, loopback HTTP",
        "sweep": {
            "frames": frames.len(),
            "wall_s": wall,
            "physical_bound_s": bound,
            "overhead_vs_bound": wall / bound - 1.0,
            "readout_s_in_bound": bound - bound_without_readout,
            "overhead_vs_bound_without_readout": wall / bound_without_readout - 1.0,
            "wall_s_not_measuring_frames": wall_unmeasured,
            "overhead_vs_bound_not_measuring_frames": wall_unmeasured / bound - 1.0,
            "wall_s_with_20_live_viewers": wall_watched,
        },
        "stage_driver_idle": {
            "percent_of_one_core": idle_percent,
            "window_s": idle_window.as_secs_f64(),
            "resolution_percent": 100.0 / clock_ticks_per_s() / idle_window.as_secs_f64(),
        },
        "status_requests_per_s": { "one_client": rps_1, "four_clients": rps_4 },
        "frame_download_mb_per_s": mb_s,
        "trigger": trigger,
        "live_view": {
            "viewers": 20,
            "rss_before_kib": rss_before,
            "rss_peak_during_sweep_kib": peak.load(std::sync::atomic::Ordering::Relaxed),
            "mjpeg_bytes_received_by_all": live_bytes,
        },
    }))
}
