//! `scheimd soak`: the daemon on the built-in rig for a number of minutes, sweeps back to back
//! over loopback HTTP, and a fault every few seconds chosen at random: a firmware reset, the
//! stage's cable pulled and plugged back, a stalled motor, a burst of corrupted bytes, frames
//! lost by the camera and the camera unplugged. The stage runs on a scaled clock (moves take a
//! fraction of their physical time), so an hour covers many more sweeps than it would on a rig.
//!
//! Afterwards, from the simulator's own records, which the daemon never sees:
//! - no move lost or doubled: the device's count of moves started, over every boot, lies between
//!   the moves it acknowledged and the moves the daemon sent;
//! - no frame mislabelled: the pose each stored frame's manifest records matches the pose the
//!   simulated camera truly exposed it at (its exposure log, by camera sequence), to two steps;
//! - every fault surfaced as an event (`/v1/events`), and the link and the camera came back;
//! - every sweep reached a terminal state;
//! - resident memory flat: the end within 25 % + 16 MiB of the value after the first sweep.
//!
//! The report is JSON; `ok` is false (and the command fails) when any check fails.

use crate::hardware::sim_rig::sim_rig_axes;
use crate::loopback::{rss_kib, Conn};
use crate::optics::Axis;
use crate::rig::{SimRig, SimRigOptions};
use crate::serve::{serve_on_loopback, ServeLimits};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How often the report's memory trace is sampled.
const RSS_SAMPLE: Duration = Duration::from_secs(15);

/// What `scheimd soak` is run with.
#[derive(Debug, Clone)]
pub struct SoakOptions {
    pub minutes: f64,
    pub seed: u64,
    /// The stage's clock against the wall's.
    pub time_scale: f64,
    /// Quiet time between one fault's end and the next (s, drawn uniformly in this range).
    pub fault_gap_s: (f64, f64),
}

impl Default for SoakOptions {
    fn default() -> SoakOptions {
        SoakOptions {
            minutes: 1.0,
            seed: 1,
            time_scale: 4.0,
            fault_gap_s: (1.0, 4.0),
        }
    }
}

/// The faults injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Fault {
    Reset,
    Unplug,
    Stall,
    CorruptionBurst,
    CameraDrop,
    CameraUnplug,
}

const FAULTS: [Fault; 6] = [
    Fault::Reset,
    Fault::Unplug,
    Fault::Stall,
    Fault::CorruptionBurst,
    Fault::CameraDrop,
    Fault::CameraUnplug,
];

impl Fault {
    fn name(self) -> &'static str {
        match self {
            Fault::Reset => "reset",
            Fault::Unplug => "unplug",
            Fault::Stall => "stall",
            Fault::CorruptionBurst => "corruption_burst",
            Fault::CameraDrop => "camera_drop",
            Fault::CameraUnplug => "camera_unplug",
        }
    }
}

/// What an event from `/v1/events` says, as far as the faults go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Signal {
    DeviceReset,
    LinkDown,
    LinkUp,
    DeviceFault,
    LinkDamaged,
    FrameLost,
    CameraSilent,
    CameraBack,
    /// The stream said events were skipped (a `gap` or `reset` marker).
    Missed,
}

/// Reads an event's meaning; `resets` is the device-reset count seen so far.
fn signals(kind: &str, event: &Value, resets: &mut u64, out: &mut Vec<Signal>) {
    let data = &event["data"];
    match kind {
        "stage" | "fault" => {
            if let Some(r) = data["resets"].as_u64() {
                if r > *resets {
                    out.push(Signal::DeviceReset);
                }
                *resets = r;
            }
            match data["link_up"].as_bool() {
                Some(false) => out.push(Signal::LinkDown),
                Some(true) => out.push(Signal::LinkUp),
                None => {}
            }
            if kind == "fault" {
                out.push(Signal::DeviceFault);
            }
        }
        "link" if data["bad_frames"].as_u64().unwrap_or(0) > 0 => out.push(Signal::LinkDamaged),
        "camera" => {
            if data.get("frame_lost").is_some() {
                out.push(Signal::FrameLost);
            }
            match data["delivering"].as_bool() {
                Some(false) => out.push(Signal::CameraSilent),
                Some(true) => out.push(Signal::CameraBack),
                None => {}
            }
        }
        "gap" | "reset" => out.push(Signal::Missed),
        _ => {}
    }
}

/// Follows `/v1/events` (reconnecting with `Last-Event-ID`) and sends what it means.
fn follow_events(addr: SocketAddr, tx: mpsc::Sender<Signal>, done: Arc<AtomicBool>) {
    let mut last_id: Option<u64> = None;
    let mut resets = 0u64;
    while !done.load(Ordering::SeqCst) {
        let Ok(mut s) = TcpStream::connect(addr) else {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        };
        let _ = s.set_read_timeout(Some(Duration::from_millis(500)));
        let resume = last_id
            .map(|id| format!("Last-Event-ID: {id}\r\n"))
            .unwrap_or_default();
        if write!(s, "GET /v1/events HTTP/1.1\r\nHost: {addr}\r\n{resume}\r\n").is_err() {
            continue;
        }
        let mut r = BufReader::new(s);
        let mut line = String::new();
        // The head, then a chunked body of SSE lines.
        loop {
            line.clear();
            match r.read_line(&mut line) {
                Ok(0) => break,
                Ok(_) if line == "\r\n" => break,
                Ok(_) => {}
                Err(_) if !done.load(Ordering::SeqCst) => {}
                Err(_) => return,
            }
        }
        let mut text = String::new();
        let mut kind = String::new();
        'chunks: while !done.load(Ordering::SeqCst) {
            line.clear();
            match r.read_line(&mut line) {
                Ok(0) => break,
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => break,
            }
            let Ok(size) = usize::from_str_radix(line.trim(), 16) else {
                continue;
            };
            let mut chunk = vec![0; size + 2];
            let mut got = 0;
            while got < chunk.len() {
                match r.read(&mut chunk[got..]) {
                    Ok(0) => break 'chunks,
                    Ok(n) => got += n,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) =>
                    {
                        if done.load(Ordering::SeqCst) {
                            return;
                        }
                    }
                    Err(_) => break 'chunks,
                }
            }
            text.push_str(&String::from_utf8_lossy(&chunk[..size]));
            while let Some(end) = text.find('\n') {
                let l: String = text.drain(..=end).collect();
                let l = l.trim_end();
                if let Some(k) = l.strip_prefix("event:") {
                    kind = k.trim().to_string();
                } else if let Some(id) = l.strip_prefix("id:") {
                    last_id = id.trim().parse().ok().or(last_id);
                } else if let Some(d) = l.strip_prefix("data:") {
                    let v: Value = serde_json::from_str(d.trim()).unwrap_or(Value::Null);
                    let mut out = Vec::new();
                    signals(&kind, &v, &mut resets, &mut out);
                    for s in out {
                        let _ = tx.send(s);
                    }
                }
            }
        }
    }
}

/// xorshift64*: the soak's choices, reproducible from `--seed`.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn pick<T: Copy>(&mut self, of: &[T]) -> T {
        of[(self.next() % of.len() as u64) as usize]
    }
}

/// Waits for `want` among the signals, at most `within`.
fn wait_signal(rx: &mpsc::Receiver<Signal>, want: Signal, within: Duration) -> bool {
    let deadline = Instant::now() + within;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(s) if s == want => return true,
            Ok(_) => {}
            Err(_) => return false,
        }
    }
}

#[derive(Debug, Default, Clone, Copy)]
struct FaultTally {
    injected: u64,
    surfaced: u64,
    /// The way back was seen (the link or the camera came back), where there is one to see.
    recovered: u64,
    recoverable: u64,
}

/// Injects one fault, waits for its event and undoes it; returns (surfaced, recovered).
fn inject(fault: Fault, rig: &Handles, rx: &mpsc::Receiver<Signal>, rng: &mut Rng) -> FaultTally {
    while rx.try_recv().is_ok() {}
    let mut t = FaultTally {
        injected: 1,
        ..FaultTally::default()
    };
    let seen = |ok: bool| u64::from(ok);
    match fault {
        Fault::Reset => {
            rig.stage.control("reset");
            t.surfaced = seen(wait_signal(
                rx,
                Signal::DeviceReset,
                Duration::from_secs(10),
            ));
            t.recoverable = 1;
            t.recovered = seen(wait_signal(rx, Signal::LinkUp, Duration::from_secs(15)));
        }
        Fault::Unplug => {
            let ms = rng.uniform(300.0, 2000.0).round();
            rig.stage.control(&format!("unplug {ms}"));
            t.surfaced = seen(wait_signal(rx, Signal::LinkDown, Duration::from_secs(10)));
            t.recoverable = 1;
            t.recovered = seen(wait_signal(rx, Signal::LinkUp, Duration::from_secs(20)));
        }
        Fault::Stall => {
            // The stall shows when the axis next moves: a sweep's or a homing's move.
            let axis = rng.pick(&[0u8, 4]);
            rig.stage.control(&format!("stall {axis}"));
            t.surfaced = seen(wait_signal(
                rx,
                Signal::DeviceFault,
                Duration::from_secs(30),
            ));
            rig.stage.control(&format!("unstall {axis}"));
        }
        Fault::CorruptionBurst => {
            let corrupted = || {
                rig.stage
                    .query("stats")
                    .and_then(|j| serde_json::from_str::<Value>(&j).ok())
                    .and_then(|v| v["bytes_corrupted"].as_u64())
            };
            let before = corrupted();
            let p = rng.uniform(0.005, 0.05);
            rig.stage.control(&format!("corrupt-rate {p:.4}"));
            std::thread::sleep(Duration::from_secs_f64(rng.uniform(0.5, 2.0)));
            rig.stage.control("corrupt-rate 0");
            // A short, light burst on a quiet link can hit no byte at all (the simulator says
            // so): then nothing was injected and nothing is owed an event.
            if before.is_some() && corrupted() == before {
                t.injected = 0;
            } else {
                // Reported once a second.
                t.surfaced = seen(wait_signal(rx, Signal::LinkDamaged, Duration::from_secs(3)));
            }
        }
        Fault::CameraDrop => {
            set_drop_rate(rig, rng.uniform(0.1, 0.4));
            t.surfaced = seen(wait_signal(rx, Signal::FrameLost, Duration::from_secs(30)));
            set_drop_rate(rig, 0.0);
        }
        Fault::CameraUnplug => {
            rig.camera.disconnected.store(true, Ordering::SeqCst);
            t.surfaced = seen(wait_signal(
                rx,
                Signal::CameraSilent,
                Duration::from_secs(30),
            ));
            std::thread::sleep(Duration::from_secs_f64(rng.uniform(0.2, 1.5)));
            rig.camera.disconnected.store(false, Ordering::SeqCst);
            t.recoverable = 1;
            t.recovered = seen(wait_signal(rx, Signal::CameraBack, Duration::from_secs(60)));
        }
    }
    t
}

fn set_drop_rate(rig: &Handles, p: f64) {
    *rig.camera
        .drop_rate
        .lock()
        .unwrap_or_else(|e| e.into_inner()) = p;
}

/// The rig's handles the soak drives the faults with and reads the truth from.
struct Handles {
    stage: Arc<scheim_sim::stage::serve::InProcessStage>,
    camera: Arc<crate::hardware::sim_camera::CameraFaults>,
    exposures: Arc<crate::hardware::sim_camera::ExposureLog>,
}

#[derive(Debug, Default)]
struct SweepTally {
    by_state: BTreeMap<String, u64>,
    /// Sweeps that had not ended a while after they should have.
    stuck: u64,
    frames: u64,
    mislabelled: u64,
    /// Frames whose exposure had left the simulator's log before they were checked.
    unverified: u64,
    worst_label_error_steps: f64,
    refused: u64,
    /// The first few mislabelled frames, in full, for the report.
    mislabelled_frames: Vec<Value>,
}

/// How many mislabelled frames the report describes.
const MISLABELLED_REPORTED: usize = 10;

/// The one place the soak's requests could fail: named errors, never a panic.
fn io(e: std::io::Error) -> String {
    e.to_string()
}

/// Waits for `url`'s `key` to leave "running", at most `within`.
fn wait_done(c: &mut Conn, url: &str, within: Duration) -> Result<Option<Value>, String> {
    let deadline = Instant::now() + within;
    loop {
        let v = c.json("GET", url, "").map_err(io)?;
        if v["state"].as_str().is_some_and(|s| s != "running") {
            return Ok(Some(v));
        }
        if Instant::now() > deadline {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Brings the rig back to where a sweep can run: link up, faults cleared, every axis homed.
fn recover(c: &mut Conn, until: Instant) -> Result<bool, String> {
    while Instant::now() < until {
        let st = c.json("GET", "/v1/status", "").map_err(io)?;
        let stage = &st["stage"];
        if stage["link_up"] != true {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        if stage["faults"].as_u64().unwrap_or(0) != 0 {
            c.call("POST", "/v1/stage/clear-faults", "").map_err(io)?;
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        let needs_home = stage["axes"]
            .as_array()
            .is_some_and(|a| a.iter().any(|x| x["needs_home"] == true));
        if !needs_home {
            return Ok(true);
        }
        let op = c.json("POST", "/v1/stage/home", "").map_err(io)?;
        if let Some(url) = op["url"].as_str() {
            wait_done(c, url, Duration::from_secs(120))?;
        } else {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    Ok(false)
}

/// Compares a manifest's frames with the simulator's exposure log.
fn check_frames(
    manifest: &Value,
    exposures: &crate::hardware::sim_camera::ExposureLog,
    t: &mut SweepTally,
) {
    let steps: BTreeMap<Axis, f64> = sim_rig_axes()
        .iter()
        .map(|a| (a.axis, a.steps_per_unit))
        .collect();
    for f in manifest["frames"].as_array().into_iter().flatten() {
        t.frames += 1;
        let Some(pose) = f["camera_sequence"]
            .as_u64()
            .and_then(|s| exposures.pose(s))
        else {
            t.unverified += 1;
            continue;
        };
        let mut worst = 0.0f64;
        let mut wrong = Vec::new();
        for (&axis, &per_unit) in &steps {
            let Some(labelled) = f["measured"][axis.to_string()].as_f64() else {
                continue;
            };
            let truth = axis.to_external(pose.get(axis));
            let error = (truth - labelled).abs() * per_unit;
            worst = worst.max(error);
            if error > 2.0 {
                wrong.push(
                    json!({ "axis": axis.to_string(), "labelled": labelled, "truth": truth }),
                );
            }
        }
        t.worst_label_error_steps = t.worst_label_error_steps.max(worst);
        if worst > 2.0 {
            t.mislabelled += 1;
            if t.mislabelled_frames.len() < MISLABELLED_REPORTED {
                t.mislabelled_frames.push(json!({
                    "sweep": manifest["id"], "kind": manifest["kind"], "state": manifest["state"],
                    "index": f["index"], "camera_sequence": f["camera_sequence"],
                    "host_time_ms": f["host_time_ms"], "settled_ms": f["settled_ms"],
                    "setpoints": f["setpoints"], "wrong": wrong,
                }));
            }
        }
    }
}

/// The sweeps the soak alternates: a focal scan and a lens-tilt scan.
fn sweep_bodies() -> [Value; 2] {
    [
        json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 165.0, "step": 1.5 }, "format": "tiff" }),
        json!({ "scan": { "axis": "lens_tilt", "start": -2.0, "stop": 2.0, "step": 0.5 }, "format": "tiff" }),
    ]
}

/// Sweeps back to back until `until`; each is checked, then deleted (the disk stays small).
fn run_sweeps(
    addr: SocketAddr,
    exposures: &crate::hardware::sim_camera::ExposureLog,
    until: Instant,
    warm: &Mutex<Option<u64>>,
) -> Result<SweepTally, String> {
    let mut c = Conn::open(addr).map_err(io)?;
    let mut t = SweepTally::default();
    let bodies = sweep_bodies();
    let mut n = 0usize;
    while Instant::now() < until {
        if !recover(&mut c, until)? {
            break;
        }
        let body = &bodies[n % bodies.len()];
        n += 1;
        let (status, reply) = c
            .call("POST", "/v1/sweeps", &body.to_string())
            .map_err(io)?;
        let reply: Value = serde_json::from_slice(&reply).unwrap_or(Value::Null);
        let Some(id) = reply["id"].as_str().map(str::to_string) else {
            // Refused (a fault between the recovery and the start): counted, tried again.
            if status >= 500 {
                return Err(format!("POST /v1/sweeps answered {status}: {reply}"));
            }
            t.refused += 1;
            continue;
        };
        let url = format!("/v1/sweeps/{id}");
        let manifest = match wait_done(&mut c, &url, Duration::from_secs(120))? {
            Some(m) => m,
            None => {
                t.stuck += 1;
                c.call("POST", &format!("{url}/cancel"), "").map_err(io)?;
                match wait_done(&mut c, &url, Duration::from_secs(30))? {
                    Some(m) => m,
                    None => continue,
                }
            }
        };
        let state = manifest["state"].as_str().unwrap_or("?").to_string();
        *t.by_state.entry(state).or_default() += 1;
        check_frames(&manifest, exposures, &mut t);
        c.call("DELETE", &url, "").map_err(io)?;
        if let Ok(mut w) = warm.lock() {
            w.get_or_insert_with(rss_kib);
        }
    }
    Ok(t)
}

/// Runs the soak and returns its report (`ok` says whether every check held).
pub fn run(options: &SoakOptions) -> Result<Value, String> {
    let storage = std::env::temp_dir().join(format!("scheimd-soak-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&storage);
    std::fs::create_dir_all(&storage).map_err(io)?;
    let rt = tokio::runtime::Runtime::new().map_err(io)?;
    let mut rig_options = SimRigOptions::new(storage.join("sweeps"));
    rig_options.time_scale = options.time_scale;
    rig_options.link = Some(storage.join("stage-link"));
    let rig = rt
        .block_on(async { SimRig::start(rig_options) })
        .map_err(io)?;
    let SimRig {
        stage_sim,
        state,
        camera_faults,
        exposures,
    } = rig;
    let handles = Handles {
        stage: Arc::new(stage_sim),
        camera: camera_faults,
        exposures,
    };
    let addr = serve_on_loopback(&rt, state.clone(), ServeLimits::default())?;

    let done = Arc::new(AtomicBool::new(false));
    let (signal_tx, signal_rx) = mpsc::channel();
    let events = {
        let done = done.clone();
        std::thread::spawn(move || follow_events(addr, signal_tx, done))
    };
    let started = Instant::now();
    let until = started + Duration::from_secs_f64(options.minutes * 60.0);
    let warm = Arc::new(Mutex::new(None));
    let sweeps = {
        let exposures = handles.exposures.clone();
        let warm = warm.clone();
        std::thread::spawn(move || run_sweeps(addr, &exposures, until, &warm))
    };

    // Resident memory every RSS_SAMPLE, for the report's trace.
    let trace = Arc::new(Mutex::new(Vec::new()));
    let sampler = {
        let trace = trace.clone();
        let done = done.clone();
        std::thread::spawn(move || {
            let mut next = Instant::now();
            while !done.load(Ordering::SeqCst) {
                if Instant::now() >= next {
                    if let Ok(mut t) = trace.lock() {
                        t.push(rss_kib());
                    }
                    next += RSS_SAMPLE;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        })
    };

    // Faults, one at a time, until the end (the first after the rig is homed and sweeping).
    let mut rng = Rng(options.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let mut tally: BTreeMap<Fault, FaultTally> = BTreeMap::new();
    let mut missed_events = 0u64;
    let mut fault_log: Vec<(u64, &str)> = Vec::new();
    std::thread::sleep(Duration::from_secs(3).min(until.saturating_duration_since(Instant::now())));
    while Instant::now() + Duration::from_secs(5) < until {
        let fault = rng.pick(&FAULTS);
        fault_log.push((crate::hardware::host_time_ms(), fault.name()));
        let t = inject(fault, &handles, &signal_rx, &mut rng);
        let e = tally.entry(fault).or_default();
        e.injected += t.injected;
        e.surfaced += t.surfaced;
        e.recovered += t.recovered;
        e.recoverable += t.recoverable;
        let gap = rng.uniform(options.fault_gap_s.0, options.fault_gap_s.1);
        std::thread::sleep(Duration::from_secs_f64(gap));
    }
    let sweeps = sweeps
        .join()
        .map_err(|_| "the sweep driver panicked".to_string())??;
    while let Ok(s) = signal_rx.try_recv() {
        missed_events += u64::from(s == Signal::Missed);
    }

    // Exactly-once: read once the link is quiet.
    let mut c = Conn::open(addr).map_err(io)?;
    let settle = Instant::now() + Duration::from_secs(30);
    let mut status = Value::Null;
    while Instant::now() < settle {
        status = c.json("GET", "/v1/status", "").map_err(io)?;
        if status["stage"]["link_up"] == true && status["operations_running"].as_u64() == Some(0) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    let status = c
        .json("GET", "/v1/status", "")
        .map_err(io)
        .unwrap_or(status);
    let link = &status["stage"]["link"];
    let sent = link["moves_sent"].as_u64().unwrap_or(0);
    let acknowledged = link["moves_acknowledged"].as_u64().unwrap_or(0);
    let started_on_device: u64 = handles.stage.moves_started_total().iter().sum();
    let rss_end = rss_kib();
    let rss_start = warm.lock().ok().and_then(|w| *w).unwrap_or(rss_end);
    done.store(true, Ordering::SeqCst);
    let _ = events.join();
    let _ = sampler.join();
    let trace: Vec<u64> = trace.lock().map(|t| t.clone()).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&storage);

    let faults_json: serde_json::Map<String, Value> = tally
        .iter()
        .map(|(f, t)| {
            (
                f.name().to_string(),
                json!({ "injected": t.injected, "surfaced": t.surfaced,
                        "recovered": t.recovered, "recoverable": t.recoverable }),
            )
        })
        .collect();
    let injected: u64 = tally.values().map(|t| t.injected).sum();
    let unsurfaced: u64 = tally.values().map(|t| t.injected - t.surfaced).sum();
    let unrecovered: u64 = tally.values().map(|t| t.recoverable - t.recovered).sum();
    let sweeps_run: u64 = sweeps.by_state.values().sum();
    // Each mislabelled frame with the faults injected in the 10 s before it.
    let mislabelled_frames: Vec<Value> = sweeps
        .mislabelled_frames
        .iter()
        .map(|f| {
            let at = f["host_time_ms"].as_u64().unwrap_or(0);
            let before: Vec<Value> = fault_log
                .iter()
                .filter(|(t, _)| *t <= at && at - *t <= 10_000)
                .map(|(t, name)| json!({ "fault": name, "ms_before": at - t }))
                .collect();
            let mut f = f.clone();
            f["faults_before"] = Value::Array(before);
            f
        })
        .collect();
    let terminal = sweeps.by_state.get("running").copied().unwrap_or(0) == 0;
    let memory_flat = rss_end <= rss_start + rss_start / 4 + 16 * 1024;
    let exactly_once = acknowledged <= started_on_device && started_on_device <= sent;
    let mut failures = Vec::new();
    if !exactly_once {
        failures.push(format!(
            "moves: acknowledged {acknowledged}, started on the device {started_on_device}, sent {sent}"
        ));
    }
    if sweeps.mislabelled > 0 || sweeps.unverified > 0 {
        failures.push(format!(
            "frames: {} mislabelled, {} unverified",
            sweeps.mislabelled, sweeps.unverified
        ));
    }
    if unsurfaced > 0 || unrecovered > 0 {
        failures.push(format!(
            "faults: {unsurfaced} without an event, {unrecovered} without the way back"
        ));
    }
    if !terminal || sweeps.stuck > 0 {
        failures.push(format!("sweeps: {} stuck", sweeps.stuck));
    }
    if !memory_flat {
        failures.push(format!("memory: {rss_start} KiB -> {rss_end} KiB"));
    }
    if sweeps_run == 0 {
        failures.push("no sweep ran".into());
    }
    Ok(json!({
        "ok": failures.is_empty(),
        "failures": failures,
        "minutes": started.elapsed().as_secs_f64() / 60.0,
        "seed": options.seed,
        "time_scale": options.time_scale,
        "faults_injected": injected,
        "faults": faults_json,
        "events_missed_markers": missed_events,
        "moves": { "sent": sent, "acknowledged": acknowledged, "started_on_device": started_on_device,
                   "lost": acknowledged.saturating_sub(started_on_device),
                   "doubled": started_on_device.saturating_sub(sent) },
        "sweeps": { "run": sweeps_run, "by_state": sweeps.by_state, "stuck": sweeps.stuck,
                    "refused_at_start": sweeps.refused },
        "frames": { "stored": sweeps.frames, "mislabelled": sweeps.mislabelled,
                    "unverified": sweeps.unverified,
                    "worst_label_error_steps": sweeps.worst_label_error_steps,
                    "mislabelled_frames": mislabelled_frames },
        "rss_kib": { "after_first_sweep": rss_start, "end": rss_end,
                     "every_15_s": trace },
        "link": link,
    }))
}
