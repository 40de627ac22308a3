//! Stop means stop, for every operation that moves the rig, over HTTP on the simulated rig.
//!
//! A property test over the phase and the instant: each operation (a move, a homing, an
//! autofocus, a sweep) is stopped, by `POST /v1/stage/stop` or `/emergency-stop`, at an instant
//! drawn from its own measured duration, once the simulator's true axes are in the phase the
//! trial asks for (moving, or standing between moves: settling, exposing, computing). Then, by
//! the simulator's physical step counts, which the daemon never reads: no axis moves farther
//! than its stopping distance after the stop's answer, and none moves at all after that; and
//! the operation's end says it was stopped, and by which stop. The seed is printed; set
//! `STOP_SEED` to replay one.
//!
//! Beside it, what may not run together is refused up front, naming the owner.

mod common;

use common::*;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use scheimd::rig::SimRigOptions;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

/// Where the true axes are when a trial stops its operation.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Moving,
    Standing,
}

/// One stop of one operation.
#[derive(Debug, Clone, Copy)]
struct Trial {
    phase: Phase,
    /// How far into the operation's measured duration to look for the phase.
    at: Duration,
    emergency: bool,
}

fn rng(name: &str) -> SmallRng {
    let seed = std::env::var("STOP_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(38u64);
    eprintln!("{name}: STOP_SEED={seed}");
    SmallRng::seed_from_u64(seed ^ name.len() as u64)
}

/// Trials over `phases`, each stop kind in turn, at instants spread over `duration`.
fn trials(rng: &mut SmallRng, phases: &[Phase], n: usize, duration: Duration) -> Vec<Trial> {
    (0..n)
        .map(|k| Trial {
            phase: phases[k % phases.len()],
            at: duration.mul_f64(rng.gen_range(0.05..0.8)),
            emergency: (k / phases.len()) % 2 == 1,
        })
        .collect()
}

/// The simulator's true positions, in steps from each home switch.
fn physical(s: &Served) -> Vec<f64> {
    s.rig.stage_sim.physical_steps()
}

/// Whether the true axes move now: two reads of the physical steps a few ms apart.
fn moving_now(s: &Served) -> bool {
    let a = physical(s);
    std::thread::sleep(Duration::from_millis(3));
    a != physical(s)
}

/// The farthest any axis may still travel after a stop (steps), and how long it may take:
/// a full-speed deceleration, v^2 / 2a and v / a, with room for the link's latency.
fn stopping(s: &Served) -> (f64, Duration) {
    let axes = s.rig.state.acq.stage().axes().to_vec();
    let steps = axes
        .iter()
        .map(|a| a.max_velocity * a.max_velocity / (2.0 * a.max_accel) * a.steps_per_unit)
        .fold(0.0, f64::max);
    let time = axes
        .iter()
        .map(|a| a.max_velocity / a.max_accel)
        .fold(0.0, f64::max);
    (steps * 1.2 + 40.0, Duration::from_secs_f64(time + 0.15))
}

fn running(s: &Served, url: &str) -> bool {
    http(s.addr, "GET", url, "").json()["state"] == "running"
}

/// Waits `trial.at`, then for the trial's phase, and stops. `None` when the operation ended
/// before (the trial is then not counted); else when the stop answered and where the true
/// axes were then.
fn stop_in_phase(
    s: &Served,
    url: &str,
    started: Instant,
    trial: Trial,
) -> Option<(Instant, Vec<f64>)> {
    let wait = trial.at.saturating_sub(started.elapsed());
    std::thread::sleep(wait);
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        if (moving_now(s) == (trial.phase == Phase::Moving)) || Instant::now() > deadline {
            break;
        }
    }
    if !running(s, url) {
        return None;
    }
    let route = if trial.emergency {
        "/v1/stage/emergency-stop"
    } else {
        "/v1/stage/stop"
    };
    let r = http(s.addr, "POST", route, "");
    assert_eq!(r.status, 200, "{route}: {}", r.text());
    Some((Instant::now(), physical(s)))
}

/// After a stop answered at `answered` with the true axes at `at_answer`: none goes farther
/// than its stopping distance, then none moves at all for a second and a half.
fn nothing_moves_after(s: &Served, answered: Instant, at_answer: &[f64], what: &str) {
    let (distance, time) = stopping(s);
    std::thread::sleep(time.saturating_sub(answered.elapsed()));
    let stopped = physical(s);
    for (i, (a, b)) in at_answer.iter().zip(&stopped).enumerate() {
        assert!(
            (a - b).abs() <= distance,
            "{what}: axis {i} went on {} steps after the stop answered (stopping distance {distance})",
            (a - b).abs()
        );
    }
    let until = Instant::now() + Duration::from_millis(1500);
    while Instant::now() < until {
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(
            physical(s),
            stopped,
            "{what}: an axis moved after the stop had taken effect"
        );
    }
}

/// The operation at `url` ended stopped, by the trial's stop.
fn ended_stopped(s: &Served, url: &str, trial: Trial, what: &str) -> Value {
    let op = wait_op(s.addr, url);
    let by = if trial.emergency {
        "emergency_stop"
    } else {
        "stop"
    };
    assert_eq!(op["state"], "stopped", "{what}: {op}");
    assert_eq!(op["stopped_by"], by, "{what}: {op}");
    assert_eq!(op["error_kind"], "stopped", "{what}: {op}");
    op
}

/// Back to a rig that moves: faults cleared after an emergency stop, every axis homed.
fn recover(s: &Served) {
    let r = http(s.addr, "POST", "/v1/stage/clear-faults", "");
    assert_eq!(r.status, 200, "{}", r.text());
    home(s.addr);
}

/// Starts an operation with `start` (which answers its URL), measures its duration once to
/// its end, then runs `n` trials over `phases` on it.
fn property(
    name: &str,
    phases: &[Phase],
    n: usize,
    prepare: impl Fn(&Served),
    start: impl Fn(&Served) -> String,
    check_end: impl Fn(&Served, &str, Trial, &str),
) {
    let s = serve_rig(SimRigOptions::new(temp_storage(name)));
    prepare(&s);
    let t0 = Instant::now();
    let url = start(&s);
    let deadline = Instant::now() + Duration::from_secs(60);
    while running(&s, &url) {
        assert!(Instant::now() < deadline, "{name} never ended");
        std::thread::sleep(Duration::from_millis(20));
    }
    let duration = t0.elapsed();
    eprintln!("{name}: runs {:.2} s unstopped", duration.as_secs_f64());
    let mut rng = rng(name);
    let mut landed = Vec::new();
    for trial in trials(&mut rng, phases, n, duration) {
        prepare(&s);
        let started = Instant::now();
        let url = start(&s);
        let what = format!("{name} {trial:?}");
        let Some((answered, at_answer)) = stop_in_phase(&s, &url, started, trial) else {
            eprintln!("{what}: ended before the stop; not counted");
            continue;
        };
        nothing_moves_after(&s, answered, &at_answer, &what);
        check_end(&s, &url, trial, &what);
        landed.push(trial.phase);
        recover(&s);
    }
    for phase in phases {
        assert!(
            landed.contains(phase),
            "{name}: no trial stopped it while {phase:?} ({landed:?})"
        );
    }
}

fn accepted_url(r: &Reply) -> String {
    assert_eq!(r.status, 202, "{}", r.text());
    r.json()["url"]
        .as_str()
        .expect("an operation url")
        .to_string()
}

fn sensor_at(s: &Served, mm: f64) {
    move_stage(s.addr, json!({ "sensor_distance_mm": mm }));
}

#[test]
fn a_stop_ends_a_move_at_any_moment() {
    property(
        "stop-move",
        &[Phase::Moving],
        3,
        |s| sensor_at(s, 150.0),
        |s| {
            accepted_url(&http(
                s.addr,
                "POST",
                "/v1/stage/move",
                r#"{"sensor_distance_mm": 190, "lens_tilt_deg": 8}"#,
            ))
        },
        |s, url, t, what| {
            ended_stopped(s, url, t, what);
        },
    );
}

#[test]
fn a_stop_ends_a_homing_at_any_moment() {
    property(
        "stop-home",
        &[Phase::Moving],
        3,
        |s| {
            move_stage(
                s.addr,
                json!({ "sensor_distance_mm": 190, "lens_tilt_deg": 10 }),
            )
        },
        |s| accepted_url(&http(s.addr, "POST", "/v1/stage/home", "")),
        |s, url, t, what| {
            ended_stopped(s, url, t, what);
        },
    );
}

#[test]
fn a_stop_ends_an_autofocus_in_any_phase_and_nothing_moves_back() {
    property(
        "stop-autofocus",
        &[Phase::Moving, Phase::Standing],
        6,
        |s| sensor_at(s, 160.0),
        |s| {
            accepted_url(&http(
                s.addr,
                "POST",
                "/v1/autofocus",
                r#"{"range": 1.5, "step": 0.15}"#,
            ))
        },
        |s, url, t, what| {
            let op = ended_stopped(s, url, t, what);
            let result = http(s.addr, "GET", &format!("/v1/autofocus/{}", op["id"]), "").json();
            assert_eq!(result["state"], "stopped", "{what}: {result}");
        },
    );
}

#[test]
fn a_stop_ends_a_sweep_in_any_phase() {
    property(
        "stop-sweep",
        &[Phase::Moving, Phase::Standing],
        4,
        |_| {},
        |s| {
            let body = json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 175.0, "step": 1.0 }, "format": "png" });
            let r = http(s.addr, "POST", "/v1/sweeps", &body.to_string());
            assert_eq!(r.status, 202, "{}", r.text());
            format!("/v1/sweeps/{}", r.json()["id"].as_str().expect("an id"))
        },
        |s, url, t, what| {
            let id = url.rsplit('/').next().expect("an id");
            let m = wait_sweep(s.addr, id, Duration::from_secs(30));
            let by = if t.emergency {
                "emergency_stop"
            } else {
                "stop"
            };
            assert_ne!(m["state"], "completed", "{what}: {m}");
            assert_eq!(m["stopped_by"], by, "{what}: {m}");
        },
    );
}

/// While an autofocus owns the motion, nothing else that moves starts (409 naming it), and it
/// does not start beside a move; reads and stops still answer.
#[test]
fn what_may_not_run_together_is_refused_up_front_naming_the_owner() {
    let s = serve_rig(SimRigOptions::new(temp_storage("stop-exclusive")));
    let addr = s.addr;
    sensor_at(&s, 160.0);
    let url = accepted_url(&http(
        addr,
        "POST",
        "/v1/autofocus",
        r#"{"range": 1.5, "step": 0.15}"#,
    ));
    let op = url.rsplit('/').next().expect("an id").to_string();
    let refused: [(&str, &str, String); 5] = [
        ("POST", "/v1/stage/move", r#"{"sensor_distance_mm": 170}"#.into()),
        ("POST", "/v1/stage/move", r#"{"lens_tilt_deg": 2}"#.into()),
        ("POST", "/v1/stage/home", String::new()),
        ("POST", "/v1/autofocus", String::new()),
        (
            "POST",
            "/v1/sweeps",
            json!({ "scan": { "axis": "sensor_distance", "start": 150.0, "stop": 152.0, "step": 1.0 } })
                .to_string(),
        ),
    ];
    for (method, path, body) in &refused {
        let r = http(addr, method, path, body);
        assert_eq!(r.status, 409, "{path} {body}: {}", r.text());
        let p = r.json();
        assert!(
            p["type"]
                .as_str()
                .unwrap_or("")
                .ends_with("/operation-running"),
            "{path}: {p}"
        );
        let detail = p["detail"].as_str().unwrap_or("");
        assert!(
            detail.contains("autofocus") && detail.contains(&op),
            "{path}: the refusal does not name the owner: {p}"
        );
    }
    assert!(
        running(&s, &url),
        "a refused request disturbed the autofocus"
    );
    assert_eq!(http(addr, "POST", "/v1/stage/stop", "").status, 200);
    assert_eq!(wait_op(addr, &url)["state"], "stopped");
    // The axis decelerates after the stop has answered: a move starts once it stands.
    let deadline = Instant::now() + Duration::from_secs(5);
    while moving_now(&s) {
        assert!(Instant::now() < deadline, "the axes never came to rest");
    }
    std::thread::sleep(Duration::from_millis(100));

    // And an autofocus does not start while a move runs.
    let mv = accepted_url(&http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 190}"#,
    ));
    let r = http(addr, "POST", "/v1/autofocus", "");
    assert_eq!(r.status, 409, "{}", r.text());
    let detail = r.json()["detail"].as_str().unwrap_or("").to_string();
    assert!(detail.contains("a move"), "{detail}");
    assert_eq!(wait_op(addr, &mv)["state"], "succeeded");
}

/// A raw connection that has sent `bytes` and reads nothing back.
fn holding(addr: std::net::SocketAddr, bytes: &str) -> Option<std::net::TcpStream> {
    use std::io::Write;
    let mut c = std::net::TcpStream::connect(addr).ok()?;
    c.write_all(bytes.as_bytes()).ok()?;
    Some(c)
}

/// The stops get through a connection table held full by event streams and by clients that
/// never finish their heads, while another client fills the stop lane with half-sent stops
/// and reconnects whenever it is closed.
#[test]
fn the_stops_get_through_a_table_held_full() {
    use std::io::Read;
    let limits = scheimd::serve::ServeLimits {
        max_connections: 8,
        header_read_timeout: Duration::from_secs(10),
    };
    let s = serve_rig_with(SimRigOptions::new(temp_storage("stop-crowded")), limits);
    let addr = s.addr;
    sensor_at(&s, 150.0);
    let mv = accepted_url(&http(
        addr,
        "POST",
        "/v1/stage/move",
        r#"{"sensor_distance_mm": 190}"#,
    ));
    // Four event streams, each answered and held open.
    let streams: Vec<_> = (0..4)
        .map(|_| {
            let mut c = holding(
                addr,
                &format!(
                    "GET /v1/events HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n"
                ),
            )
            .expect("a stream");
            let mut head = [0u8; 12];
            c.read_exact(&mut head).expect("the stream's answer");
            assert_eq!(&head, b"HTTP/1.1 200", "an event stream was refused");
            c
        })
        .collect();
    // Four that never finish their heads.
    let slow: Vec<_> = (0..4)
        .map(|_| holding(addr, "GET /v1/status HTTP/1.1\r\nHost: ").expect("a slow client"))
        .collect();
    // Full: an ordinary request is refused.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let r = http(addr, "GET", "/v1/status", "");
        if r.status == 503 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the table never filled: {}",
            r.status
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The lane flooded with half-sent stops, reconnecting as they are closed.
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flood = {
        let done = done.clone();
        std::thread::spawn(move || {
            let mut held = std::collections::VecDeque::new();
            let mut opened = 0u32;
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(c) = holding(addr, "POST /v1/stage/stop HTTP/1.1\r\nHost: ") {
                    held.push_back(c);
                    opened += 1;
                }
                if held.len() > 40 {
                    held.pop_front();
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            opened
        })
    };
    std::thread::sleep(Duration::from_millis(300));
    let t = Instant::now();
    let r = http(addr, "POST", "/v1/stage/stop", "");
    let stop_ms = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(r.status, 200, "the stop was crowded out: {}", r.text());
    let t = Instant::now();
    let r = http(addr, "POST", "/v1/stage/emergency-stop", "");
    let estop_ms = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(
        r.status,
        200,
        "the emergency stop was crowded out: {}",
        r.text()
    );
    // Still full for anything else.
    assert_eq!(http(addr, "GET", "/v1/status", "").status, 503);
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let opened = flood.join().expect("the flood");
    eprintln!(
        "table full (4 streams, 4 half-sent heads), {opened} half-sent stops in the lane: \
         stop answered in {stop_ms:.1} ms, emergency stop in {estop_ms:.1} ms"
    );
    drop((streams, slow));
    // The table empties as the daemon notices the closed connections.
    let deadline = Instant::now() + Duration::from_secs(15);
    while http(addr, "GET", "/v1/status", "").status == 503 {
        assert!(Instant::now() < deadline, "the table never emptied");
        std::thread::sleep(Duration::from_millis(100));
    }
    let op = wait_op(addr, &mv);
    assert_eq!(op["state"], "stopped", "{op}");
}
