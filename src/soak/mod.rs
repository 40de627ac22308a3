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

mod events;
mod faults;
mod sweeps;

use events::{follow_events, Signal};
use faults::{inject, Fault, FaultTally, Rng, FAULTS};
use sweeps::{io, run_sweeps};

use crate::loopback::{rss_kib, Conn};
use crate::rig::{SimRig, SimRigOptions};
use crate::serve::{serve_on_loopback, ServeLimits};
use serde_json::{json, Value};
use std::collections::BTreeMap;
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

/// The rig's handles the soak drives the faults with and reads the truth from.
struct Handles {
    stage: Arc<scheim_sim::stage::in_process::InProcessStage>,
    camera: Arc<crate::hardware::sim_camera::CameraFaults>,
    exposures: Arc<crate::hardware::sim_camera::ExposureLog>,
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
