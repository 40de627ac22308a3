//! Frame-rate figures of the Aravis backend on Aravis's fake GigE camera, next to
//! arv-camera-test-0.8's in the same run (not a pass/fail test): run with
//! `cargo test --release --features aravis --test aravis_frame_rate -- --ignored --nocapture`.
#![cfg(feature = "aravis")]

mod common;

use common::fake_gv::{FakeGv, FAKE};
use scheimd::hardware::aravis_camera::AravisCamera;
use scheimd::hardware::camera::Roi;
use scheimd::hardware::{Camera, CameraSettings, PixelFormat, TriggerMode};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

// The same loop built as a `harness = false` bench binary could not get GigE control access
// from the fake camera ("Controller privilege required"), while it works from the test harness;
// until that is understood the figures come from here.

const REQUESTED_HZ: f64 = 1000.0;
const EXPOSURE_US: f64 = 500.0;
const SECONDS: f64 = 4.0;
/// Rounds of each frame-rate figure, taken in turn.
const ROUNDS: usize = 3;

/// CPU time (ns) every thread of process `pid` has run, from the scheduler's own count
/// (`/proc/PID/task/*/schedstat`); `None` where it cannot be read.
fn cpu_ns(pid: u32) -> Option<u64> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).ok()?;
    let mut total = 0;
    for t in tasks.flatten() {
        let stat = std::fs::read_to_string(t.path().join("schedstat")).ok()?;
        total += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

/// What [`ours_fps`] measures.
struct Ours {
    /// Frames per second, the median of the seconds after the first.
    fps: f64,
    /// Frame errors (dropped or incomplete) in those seconds.
    errors: u64,
    /// Frame errors in the first second (start-up), not in the median's seconds.
    first_second_errors: u64,
    /// The stream's underruns and missing packets, from the start.
    underruns: u64,
    missing_packets: u64,
    packet_size: Option<u32>,
    /// CPU time of the whole process (every thread: Aravis's stream threads and the loop) per
    /// frame, over the seconds after the first. Stable where the frame rate is not: the fake
    /// camera's rate swings by a third from run to run with what else the machine does.
    cpu_us_per_frame: Option<f64>,
    /// Frames the camera sent that the loop never saw, from the gaps in the frame ids after
    /// the first second.
    frame_id_gaps: u64,
}

/// Our frame loop's frame rate, as arv-camera-test states its own: frames counted in each
/// second from the start of acquisition, the first second dropped (start-up), the median of
/// the rest; and its losses ([`Ours`]).
fn ours_fps(size: u32) -> Ours {
    let mut cam = AravisCamera::open(Some("127.0.0.1")).expect("fake camera");
    let packet_size = cam.packet_size();
    cam.configure(&CameraSettings {
        exposure_us: EXPOSURE_US,
        gain_db: 0.0,
        roi: Roi {
            x: 0,
            y: 0,
            width: size,
            height: size,
        },
        pixel_format: PixelFormat::Mono8,
        trigger: TriggerMode::FreeRun,
    })
    .unwrap();
    cam.set_frame_rate(REQUESTED_HZ).expect("frame rate");
    cam.start().unwrap();
    let t0 = Instant::now();
    let mut per_second = vec![0u64; SECONDS as usize + 1];
    let mut errors_per_second = vec![0u64; SECONDS as usize + 1];
    let (mut cpu0, mut last, mut frame_id_gaps) = (None, None::<u64>, 0u64);
    loop {
        let got = cam.next_frame(Duration::from_secs(1));
        let second = t0.elapsed().as_secs() as usize;
        if second >= per_second.len() {
            break;
        }
        if second >= 1 && cpu0.is_none() {
            cpu0 = cpu_ns(std::process::id());
        }
        match got {
            Ok(frame) => {
                if let Some(previous) = last.filter(|_| second >= 1) {
                    frame_id_gaps += frame.sequence.saturating_sub(previous + 1);
                }
                last = Some(frame.sequence);
                per_second[second] += 1
            }
            Err(_) => errors_per_second[second] += 1,
        }
    }
    let cpu1 = cpu_ns(std::process::id());
    let counted: u64 = per_second[1..].iter().sum();
    let cpu_us_per_frame = cpu0
        .zip(cpu1)
        .map(|(a, b)| b.saturating_sub(a) as f64 / 1e3 / counted.max(1) as f64);
    let (underruns, missing_packets) = cam.stream_statistics().map_or((0, 0), |s| (s.2, s.3));
    cam.stop().unwrap();
    let mut rates: Vec<u64> = per_second.into_iter().skip(1).collect();
    rates.sort_unstable();
    Ours {
        fps: rates[rates.len() / 2] as f64,
        errors: errors_per_second[1..].iter().sum(),
        first_second_errors: errors_per_second[0],
        underruns,
        missing_packets,
        packet_size,
        cpu_us_per_frame,
        frame_id_gaps,
    }
}

/// What [`arv_camera_test`] reports: its median frame rate, the frame errors in the seconds
/// the median is over, and its stream's missing packets and frames (from the statistics it
/// prints when interrupted; `None` if it printed none).
struct Reference {
    fps: f64,
    errors: u64,
    missing_packets: Option<u64>,
    missing_frames: Option<u64>,
    /// Its CPU time per frame, from its second rate line to its end: the frames of the rate
    /// lines after the first over the CPU it used meanwhile, as [`Ours`] counts its own.
    cpu_us_per_frame: Option<f64>,
}

/// arv-camera-test's figures ([`Reference`]), with the camera's packet size or `packet` bytes.
fn arv_camera_test(size: u32, packet: Option<u32>) -> Option<Reference> {
    let packet = packet.map(|p| vec!["-i".to_string(), p.to_string()]);
    let mut child = Command::new("stdbuf")
        .args(["-oL", "arv-camera-test-0.8", "-n", "127.0.0.1"])
        .args(packet.unwrap_or_default())
        .args(["-w", &size.to_string(), "-h", &size.to_string()])
        .args([
            "-f",
            &REQUESTED_HZ.to_string(),
            "-e",
            &EXPOSURE_US.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    let out = child.stdout.take()?;
    let start = Instant::now();
    let mut rates = Vec::new();
    let (mut missing_packets, mut missing_frames, mut interrupted) = (None, None, false);
    let (mut cpu0, mut cpu1, mut counted) = (None, None, 0.0);
    for line in BufReader::new(out).lines() {
        let Ok(line) = line else { break };
        if let Some(v) = line
            .split_whitespace()
            .next()
            .and_then(|w| w.parse::<f64>().ok())
        {
            if line.contains("frames/s") && !interrupted {
                // "%3d frames/s - %7.3g MiB/s[ - %d error(s)]"
                let errors = line
                    .split(" - ")
                    .find(|p| p.contains("error"))
                    .and_then(|p| p.split_whitespace().next()?.parse::<u64>().ok())
                    .unwrap_or(0);
                // Each line states the frames of the second it closes: the CPU read at the
                // first line and at the last one spans the frames of the lines after the first.
                if rates.is_empty() {
                    cpu0 = cpu_ns(child.id());
                } else {
                    cpu1 = cpu_ns(child.id());
                    counted += v;
                }
                rates.push((v, errors));
            }
        }
        // Its stream's statistics, printed when it is interrupted: "n_missing_packets = N".
        let stat = |name: &str| {
            line.strip_prefix(name)
                .and_then(|rest| rest.trim_start().strip_prefix('='))
                .and_then(|v| v.trim().parse::<u64>().ok())
        };
        if let Some(n) = stat("n_missing_packets") {
            missing_packets = Some(n);
        }
        if let Some(n) = stat("n_missing_frames") {
            missing_frames = Some(n);
        }
        if start.elapsed().as_secs_f64() > SECONDS + 1.0 && !interrupted {
            // SIGINT, as a user's ^C: it stops and prints its statistics, read to the end.
            // SAFETY: kill(2) on the pid of a child we spawned and have not reaped.
            unsafe {
                libc::kill(child.id() as libc::pid_t, libc::SIGINT);
            }
            interrupted = true;
        }
        if start.elapsed().as_secs_f64() > SECONDS + 5.0 {
            break;
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    // Drop the first second (start-up), take the median.
    let kept: Vec<(f64, u64)> = rates.into_iter().skip(1).collect();
    let errors = kept.iter().map(|r| r.1).sum();
    let mut r: Vec<f64> = kept.iter().map(|r| r.0).collect();
    r.sort_by(f64::total_cmp);
    r.get(r.len() / 2).map(|&fps| Reference {
        fps,
        errors,
        missing_packets,
        missing_frames,
        cpu_us_per_frame: cpu0
            .zip(cpu1)
            .filter(|_| counted > 0.0)
            .map(|(a, b)| b.saturating_sub(a) as f64 / 1e3 / counted),
    })
}

#[test]
#[ignore = "prints frame-rate figures; run explicitly"]
fn frame_rate_figures_next_to_arv_camera_test() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = FakeGv::start();
    let mut rows = Vec::new();
    // Rounds taken in turn, ours then arv-camera-test's at the camera's packet size and at
    // ours, so that what else the machine does falls on all three alike; the medians compared.
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    for size in [512u32, 1024] {
        let (mut ours, mut reference, mut same_packets) = (vec![], vec![], vec![]);
        // CPU time per frame, ours and arv-camera-test's at our packet size.
        let (mut our_cpu, mut same_packets_cpu) = (vec![], vec![]);
        let mut frame_id_gaps = 0;
        let mut reference_errors = [0u64; 2];
        // Summed over the rounds; None while any round printed no statistics.
        let mut reference_missing = [Some((0u64, 0u64)); 2];
        let tally = |m: &mut Option<(u64, u64)>, r: &Reference| {
            *m = m
                .zip(r.missing_packets.zip(r.missing_frames))
                .map(|((p, f), (rp, rf))| (p + rp, f + rf));
        };
        let (mut errors, mut first_second_errors, mut underruns, mut missing) = (0, 0, 0, 0);
        let mut packet = None;
        for _ in 0..ROUNDS {
            // Let the previous controller's heartbeat (3 s on the fake camera) lapse.
            std::thread::sleep(Duration::from_millis(3500));
            let o = ours_fps(size);
            errors += o.errors;
            first_second_errors += o.first_second_errors;
            underruns += o.underruns;
            missing += o.missing_packets;
            packet = o.packet_size;
            frame_id_gaps += o.frame_id_gaps;
            ours.push(o.fps);
            our_cpu.extend(o.cpu_us_per_frame);
            std::thread::sleep(Duration::from_millis(3500));
            if let Some(r) = arv_camera_test(size, None) {
                reference.push(r.fps);
                reference_errors[0] += r.errors;
                tally(&mut reference_missing[0], &r);
            }
            std::thread::sleep(Duration::from_millis(3500));
            // The same packet size as ours: what is left is the frame loop's own cost.
            if let Some(r) = arv_camera_test(size, packet) {
                same_packets.push(r.fps);
                same_packets_cpu.extend(r.cpu_us_per_frame);
                reference_errors[1] += r.errors;
                tally(&mut reference_missing[1], &r);
            }
        }
        let (fps, reference, same_packets) = (
            median(ours.clone()),
            median(reference.clone()),
            median(same_packets.clone()),
        );
        let (our_cpu, same_packets_cpu) = (median(our_cpu), median(same_packets_cpu));
        rows.push(serde_json::json!({
            "size": format!("{size}x{size} Mono8"),
            "rounds": ROUNDS,
            "scheimd_fps": fps,
            "scheimd_packet_size": packet,
            "scheimd_frame_errors": errors,
            "scheimd_first_second_frame_errors": first_second_errors,
            "scheimd_underruns": underruns,
            "scheimd_missing_packets": missing,
            "scheimd_frame_id_gaps": frame_id_gaps,
            "scheimd_cpu_us_per_frame": our_cpu,
            "arv_camera_test_fps": reference,
            "arv_camera_test_frame_errors": reference_errors[0],
            "arv_camera_test_missing_packets": reference_missing[0].map(|m| m.0),
            "arv_camera_test_missing_frames": reference_missing[0].map(|m| m.1),
            "scheimd_over_arv_camera_test": fps.zip(reference).map(|(a, b)| a / b),
            "arv_camera_test_same_packet_size_fps": same_packets,
            "arv_camera_test_same_packet_size_frame_errors": reference_errors[1],
            "arv_camera_test_same_packet_size_missing_packets": reference_missing[1].map(|m| m.0),
            "arv_camera_test_same_packet_size_missing_frames": reference_missing[1].map(|m| m.1),
            "scheimd_over_arv_camera_test_same_packet_size":
                fps.zip(same_packets).map(|(a, b)| a / b),
            "arv_camera_test_same_packet_size_cpu_us_per_frame": same_packets_cpu,
            // Our loop hands every frame on as an image; arv-camera-test only counts them: 1
            // is a frame loop that costs nothing beyond receiving the frame.
            "scheimd_cpu_over_arv_camera_test_same_packet_size":
                our_cpu.zip(same_packets_cpu).map(|(a, b)| a / b),
        }));
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "requested_frame_rate_hz": REQUESTED_HZ,
            "exposure_us": EXPOSURE_US,
            "results": rows,
        }))
        .unwrap()
    );
}
