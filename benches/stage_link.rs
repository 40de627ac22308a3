//! Stage link figures, printed as JSON (`cargo bench --bench stage_link`):
//! - request round trip over the pty through scheim-sim (GetPosition -> PositionReply), p50 and
//!   p99, next to a raw echo over a pty measured in the same run;
//! - short moves per second through the whole driver, next to the profile's physical bound;
//! - link efficiency: message bytes over bytes on the wire.

use firmware_protocol::host::{Host, HostConfig, HostEvent};
use firmware_protocol::message::Request;
use scheim_sim::stage::serve::Pty;
use scheimd::hardware::serial_stage::SerialOptions;
use scheimd::hardware::sim_rig::sim_rig_axes;
use scheimd::hardware::{SerialStage, Stage};
use scheimd::optics::Axis;
use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn open(path: &std::path::Path) -> Box<dyn serialport::SerialPort> {
    serialport::new(path.to_string_lossy(), 115_200)
        .timeout(Duration::from_millis(1))
        .open()
        .expect("open pty")
}

/// Raw echo: a thread copies every byte that reaches the pty master straight back; the client
/// writes a 13-byte frame-sized message and waits for it.
fn raw_echo(samples: usize) -> Vec<f64> {
    let pty = Pty::open().expect("pty");
    let path = pty.path.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 256];
        loop {
            pty.wait_readable(Duration::from_millis(1));
            match pty.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => pty.write(&buf[..n]),
                Err(_) => return,
            }
        }
    });
    let mut port = open(&path);
    let msg = [
        0x0du8, 0x15, 0x10, 7, 0, 4, 0x30, 0x75, 0, 0, 0xff, 0xd7, 0x7e,
    ];
    let mut out = Vec::with_capacity(samples);
    let mut buf = [0u8; 64];
    for _ in 0..samples {
        let t0 = Instant::now();
        port.write_all(&msg).unwrap();
        let mut got = 0;
        while got < msg.len() {
            match port.read(&mut buf) {
                Ok(n) => got += n,
                Err(_) => continue,
            }
        }
        out.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    out
}

fn spawn_sim(dir: &std::path::Path, scale: &str) -> std::process::Child {
    let mut child = Command::new(env!("CARGO_BIN_EXE_scheim-sim"))
        .args(["--time-scale", scale, "--link"])
        .arg(dir.join("tty"))
        .stdout(Stdio::piped())
        .spawn()
        .expect("scheim-sim");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    for line in lines.by_ref() {
        if line.unwrap().starts_with("link:") {
            break;
        }
    }
    std::thread::spawn(move || for _ in lines {});
    child
}

/// Protocol round trips with the sans-IO host driven directly on the port.
fn protocol_round_trips(path: &std::path::Path, samples: usize) -> (Vec<f64>, f64) {
    let mut port = open(path);
    let start = Instant::now();
    let now = || start.elapsed().as_micros() as u64;
    let config = HostConfig {
        heartbeat_us: 10_000_000,
        ..HostConfig::default()
    };
    let mut host = Host::new(config, now());
    let mut buf = [0u8; 1024];
    let mut pump = |host: &mut Host, port: &mut Box<dyn serialport::SerialPort>| {
        let n = host.poll_transmit(now(), &mut buf);
        if n > 0 {
            port.write_all(&buf[..n]).unwrap();
        }
        if let Ok(n) = port.read(&mut buf) {
            host.handle_bytes(now(), &buf[..n]);
        }
        if now() >= host.poll_timeout() {
            host.handle_timeout(now());
        }
    };
    loop {
        pump(&mut host, &mut port);
        if let Some(HostEvent::Connected { .. }) = host.poll_event() {
            break;
        }
    }
    let mut out = Vec::with_capacity(samples);
    for _ in 0..samples {
        let t0 = Instant::now();
        let id = host.send(Request::GetPosition { axis: 0 }).unwrap();
        'wait: loop {
            pump(&mut host, &mut port);
            while let Some(e) = host.poll_event() {
                if matches!(e, HostEvent::Response { id: got, .. } if got == id) {
                    break 'wait;
                }
            }
        }
        out.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    let s = host.stats;
    let efficiency = (s.payload_bytes_sent + s.payload_bytes_received) as f64
        / (s.bytes_sent + s.bytes_received) as f64;
    (out, efficiency)
}

/// Short moves per second through the whole driver (0.05 deg back and forth, each waited for
/// as a sweep waits for its moves) over the in-process simulator's pty, `drop` of the bytes
/// lost in each direction; the link with or without fast retransmission.
fn moves_under_loss(drop: f64, fast_retransmit: bool, n: usize) -> serde_json::Value {
    use scheim_sim::stage::firmware::default_axes;
    use scheim_sim::stage::in_process::InProcessStage;
    use scheim_sim::stage::serve::SimOptions;
    let axes = default_axes();
    let start_positions = axes.iter().map(|_| 0.0).collect();
    let sim = InProcessStage::start(SimOptions {
        seed: 7,
        ..SimOptions::new(axes, start_positions)
    })
    .expect("simulator");
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut options = SerialOptions::new(sim.path.clone());
        options.link.fast_retransmit = fast_retransmit;
        // A bad line is not a dead one: these figures are about throughput.
        options.link.link_timeout_us = 10_000_000;

        let stage = SerialStage::open(options, sim_rig_axes());
        assert!(stage.wait_connected(Duration::from_secs(5)).await);
        stage.home(&[Axis::LensSwing]).await.unwrap();
        sim.control(&format!("drop-rate {drop}"));
        tokio::time::sleep(Duration::from_millis(50)).await;
        let before = stage.status().link;
        let step = 0.05;
        let t0 = Instant::now();
        let mut failed = 0;
        for k in 0..n {
            let target = if k % 2 == 0 { step } else { 0.0 };
            if stage.move_to(&[(Axis::LensSwing, target)]).await.is_err() {
                failed += 1;
            }
        }
        let elapsed = t0.elapsed().as_secs_f64();
        let after = stage.status().link;
        serde_json::json!({
            "byte_loss": drop,
            "fast_retransmit": fast_retransmit,
            "moves": n,
            "failed": failed,
            "moves_per_second": n as f64 / elapsed,
            "retransmits": after.retransmits - before.retransmits,
        })
    })
}

fn main() {
    if std::env::args().any(|a| a == "--loss-only") {
        loss_report();
        return;
    }
    let samples = 2000;
    let dir = std::env::temp_dir().join(format!("scheimd-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();

    let mut echo = raw_echo(samples);
    echo.sort_by(f64::total_cmp);

    let mut sim = spawn_sim(&dir, "1");
    let (mut rt, rt_efficiency) = protocol_round_trips(&dir.join("tty"), samples);
    rt.sort_by(f64::total_cmp);
    let _ = sim.kill();
    let _ = sim.wait();

    // Short moves through the whole driver at real speed: 0.05 deg back and forth.
    let mut sim = spawn_sim(&dir, "1");
    let rt_handle = tokio::runtime::Runtime::new().unwrap();
    let (moves_per_s, physical_moves_per_s, move_efficiency, moves) = rt_handle.block_on(async {
        let stage = SerialStage::open(SerialOptions::new(dir.join("tty")), sim_rig_axes());
        assert!(stage.wait_connected(Duration::from_secs(5)).await);
        stage.home(&[Axis::LensSwing]).await.unwrap();
        let before = stage.status().link;
        let n = 200;
        let step = 0.05;
        let t0 = Instant::now();
        for k in 0..n {
            let target = if k % 2 == 0 { step } else { 0.0 };
            stage.move_to(&[(Axis::LensSwing, target)]).await.unwrap();
        }
        let elapsed = t0.elapsed().as_secs_f64();
        let after = stage.status().link;
        let cfg = &sim_rig_axes()[1];
        let physical = cfg.move_time_s(step) + cfg.settle_ms as f64 / 1e3;
        let payload = (after.payload_bytes_sent - before.payload_bytes_sent)
            + (after.payload_bytes_received - before.payload_bytes_received);
        let wire =
            (after.bytes_sent - before.bytes_sent) + (after.bytes_received - before.bytes_received);
        (
            n as f64 / elapsed,
            1.0 / physical,
            payload as f64 / wire as f64,
            n,
        )
    });
    let _ = sim.kill();
    let _ = sim.wait();
    let _ = std::fs::remove_dir_all(&dir);

    let loss = loss_table();
    let report = serde_json::json!({
        "moves_under_loss": loss,
        "samples": samples,
        "raw_pty_echo_us": { "p50": percentile(&echo, 0.5), "p99": percentile(&echo, 0.99) },
        "protocol_round_trip_us": { "p50": percentile(&rt, 0.5), "p99": percentile(&rt, 0.99) },
        "round_trip_over_echo_p50": percentile(&rt, 0.5) / percentile(&echo, 0.5),
        "link_efficiency_round_trips": rt_efficiency,
        "short_moves": {
            "moves": moves,
            "step_deg": 0.05,
            "moves_per_second": moves_per_s,
            "physical_bound_moves_per_second": physical_moves_per_s,
            "overhead_fraction": physical_moves_per_s / moves_per_s - 1.0,
            "link_efficiency": move_efficiency,
        },
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
    let _ = std::io::stdout().flush();
}

/// Moves per second at 0, 1 and 5 % byte loss, with and without fast retransmission, each as a
/// fraction of the lossless rate with the same setting, in one run.
fn loss_table() -> Vec<serde_json::Value> {
    let n = 200;
    let mut rows = Vec::new();
    for fast in [false, true] {
        let mut lossless = 0.0;
        for drop in [0.0, 0.01, 0.05] {
            let mut row = moves_under_loss(drop, fast, n);
            let rate = row["moves_per_second"].as_f64().unwrap_or(0.0);
            if drop == 0.0 {
                lossless = rate;
            }
            row["of_lossless"] = serde_json::json!(rate / lossless);
            rows.push(row);
        }
    }
    rows
}

fn loss_report() {
    let rows = loss_table();
    println!("{}", serde_json::to_string_pretty(&rows).unwrap());
}
