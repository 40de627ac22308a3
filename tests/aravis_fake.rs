//! The Aravis backend against the real Aravis fake cameras (feature `aravis`): the GigE Vision
//! fake camera process `arv-fake-gv-camera-0.8` on loopback, opened by address, and the
//! in-process Fake interface.
#![cfg(feature = "aravis")]

mod common;

use scheimd::hardware::aravis_camera::AravisCamera;
use scheimd::hardware::camera::Roi;
use scheimd::hardware::{
    Camera, CameraError, CameraSettings, FrameImage, PixelFormat, TriggerInput, TriggerMode,
};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The fake GigE camera binds fixed UDP ports: one test at a time.
static FAKE: Mutex<()> = Mutex::new(());

struct FakeGv(Child);

impl FakeGv {
    fn start() -> FakeGv {
        let child = Command::new("arv-fake-gv-camera-0.8")
            .args(["-i", "127.0.0.1"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("arv-fake-gv-camera-0.8 (Debian package aravis-tools)");
        std::thread::sleep(Duration::from_millis(500));
        FakeGv(child)
    }
}

impl Drop for FakeGv {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn open_with_retry(id: &str) -> AravisCamera {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match AravisCamera::open(Some(id)) {
            Ok(c) => return c,
            Err(e) if Instant::now() > deadline => panic!("cannot open {id}: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(200)),
        }
    }
}

const T: Duration = Duration::from_secs(2);

#[test]
fn gige_fake_camera_configure_free_run_and_software_trigger() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = FakeGv::start();
    let mut cam = open_with_retry("127.0.0.1");
    let info = cam.info();
    assert!(
        info.width_px > 0 && info.pixel_formats.contains(&PixelFormat::Mono8),
        "{info:?}"
    );
    let settings = CameraSettings {
        exposure_us: 2000.0,
        gain_db: 1.0,
        roi: Roi {
            x: 0,
            y: 0,
            width: 512,
            height: 512,
        },
        pixel_format: PixelFormat::Mono8,
        trigger: TriggerMode::FreeRun,
    };
    cam.configure(&settings).expect("configure");
    cam.start().unwrap();
    let mut last = None;
    for _ in 0..50 {
        let f = cam.next_frame(T).expect("free-run frame");
        assert!(matches!(f.image, FrameImage::Mono8(_)));
        assert_eq!((f.image.width(), f.image.height()), (512, 512));
        if let Some(l) = last {
            assert!(f.sequence > l);
        }
        last = Some(f.sequence);
    }
    let (_, failures, _, missing) = cam.stream_statistics().unwrap();
    assert_eq!((failures, missing), (0, 0), "loopback loses nothing");
    cam.stop().unwrap();

    cam.configure(&CameraSettings {
        trigger: TriggerMode::Software,
        ..settings
    })
    .unwrap();
    cam.start().unwrap();
    for _ in 0..10 {
        cam.trigger().unwrap();
        cam.next_frame(T).expect("triggered frame");
    }
    cam.stop().unwrap();
}

/// The value Aravis's fake camera puts at `(x, y)` of frame `frame_id`, at 10 000 us and gain
/// 0 (where its scale, 1 + gain + log10(exposure_us / 10 000), is exactly 1): a transcription
/// of `arv_fake_camera_diagonal_ramp` in Aravis 0.8, written from its source, not from ours.
fn fake_ramp(format: PixelFormat, x: u64, y: u64, frame_id: u64) -> u16 {
    match format {
        PixelFormat::Mono8 => ((x + y + frame_id) % 255) as u16,
        PixelFormat::Mono16 => ((256 * (x + y + frame_id)) % 65535) as u16,
    }
}

/// Frames are the camera's pixels, every one, in both formats and across more frames than the
/// pool holds (so through buffers lent afresh as well as the first ones): the stream writes
/// into memory of ours that becomes the image without a copy, and a wrong offset, length or
/// byte order, a stale buffer or one never written would each show here.
#[test]
fn frames_are_the_pixels_the_gige_fake_camera_sent() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = FakeGv::start();
    let mut cam = open_with_retry("127.0.0.1");
    for format in [PixelFormat::Mono8, PixelFormat::Mono16] {
        assert!(
            cam.info().pixel_formats.contains(&format),
            "the fake camera offers {format:?}: {:?}",
            cam.info()
        );
        let settings = CameraSettings {
            exposure_us: 10_000.0,
            gain_db: 0.0,
            roi: Roi {
                x: 0,
                y: 0,
                width: 200,
                height: 60,
            },
            pixel_format: format,
            trigger: TriggerMode::FreeRun,
        };
        cam.configure(&settings).expect("configure");
        cam.set_frame_rate(50.0).unwrap();
        cam.start().unwrap();
        let mut ids = Vec::new();
        for _ in 0..20 {
            let f = cam.next_frame(T).expect("frame");
            assert_eq!((f.image.width(), f.image.height()), (200, 60));
            let wrong = (0..60u32)
                .flat_map(|y| (0..200u32).map(move |x| (x, y)))
                .filter(|&(x, y)| {
                    let got = match &f.image {
                        FrameImage::Mono8(i) if format == PixelFormat::Mono8 => {
                            u16::from(i.get_pixel(x, y)[0])
                        }
                        FrameImage::Mono16(i) if format == PixelFormat::Mono16 => {
                            i.get_pixel(x, y)[0]
                        }
                        _ => panic!("a {format:?} stream gave another format"),
                    };
                    got != fake_ramp(format, x.into(), y.into(), f.sequence)
                })
                .count();
            assert_eq!(wrong, 0, "{format:?} frame {}: pixels not sent", f.sequence);
            ids.push(f.sequence);
        }
        // The camera's frame ids are 16 bits (1 to 65 535) and the fake camera's first was
        // 65 401 on Aravis 0.8.26: these 40 frames stay short of the wrap, which the ramp's
        // `frame_id` would see and our sequence might not.
        assert!(ids.windows(2).all(|w| w[1] > w[0]), "{ids:?}");
        cam.stop().unwrap();
    }
}

/// `[camera] trigger_line`: a camera whose line is said to be wired offers a trigger input
/// (its shutter and readout as configured) and a hardware trigger listens on that line; a
/// line its TriggerSource does not offer is refused naming the ones it does, and leaves the
/// camera unwired; unwired, it offers none (sweeps trigger it in software).
#[test]
fn gige_fake_camera_wires_its_trigger_line_as_configured() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let fake = FakeGv::start();
    let mut cam = open_with_retry("127.0.0.1");
    assert_eq!(
        cam.trigger_input(),
        None,
        "not wired until the config says so"
    );
    let input = TriggerInput {
        global_shutter: false,
        readout_us: 9000.0,
    };
    let e = cam.wire_trigger("Line3", input).unwrap_err();
    assert!(
        matches!(&e, CameraError::InvalidSetting { field, reason }
            if field == "trigger_line" && reason.contains("Line0") && reason.contains("Line3")),
        "{e}"
    );
    assert_eq!(cam.trigger_input(), None);
    cam.wire_trigger("Line0", input)
        .expect("the fake camera has Line0");
    assert_eq!(cam.trigger_input(), Some(input));
    cam.configure(&CameraSettings {
        trigger: TriggerMode::Hardware,
        ..cam.settings()
    })
    .expect("hardware trigger");
    assert_eq!(cam.feature("TriggerSource").unwrap(), "Line0");
    // A camera that goes away and comes back keeps its wiring.
    drop(fake);
    let _back = FakeGv::start();
    let deadline = Instant::now() + Duration::from_secs(20);
    while let Err(e) = cam.reconnect() {
        assert!(Instant::now() < deadline, "no reconnect: {e}");
        std::thread::sleep(Duration::from_millis(300));
    }
    assert_eq!(cam.trigger_input(), Some(input));
    assert_eq!(cam.feature("TriggerSource").unwrap(), "Line0");
}

/// The hardware trigger as far as the fake camera goes: its features are set as SFNC says
/// (a frame starts on Line0's rising edge), and with no edge (the fake camera has no line to
/// raise) no frame comes; back in software trigger, frames come again.
#[test]
fn gige_fake_camera_takes_the_hardware_trigger_settings() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = FakeGv::start();
    let mut cam = open_with_retry("127.0.0.1");
    let settings = CameraSettings {
        trigger: TriggerMode::Hardware,
        ..cam.settings()
    };
    cam.configure(&settings).expect("hardware trigger");
    for (feature, value) in [
        ("TriggerSelector", "FrameStart"),
        ("TriggerMode", "On"),
        ("TriggerSource", "Line0"),
        ("TriggerActivation", "RisingEdge"),
    ] {
        assert_eq!(cam.feature(feature).expect(feature), value, "{feature}");
    }
    cam.start().unwrap();
    assert!(
        matches!(
            cam.next_frame(Duration::from_millis(500)),
            Err(CameraError::Timeout(_))
        ),
        "a frame with no edge on Line0"
    );
    cam.stop().unwrap();
    cam.configure(&CameraSettings {
        trigger: TriggerMode::Software,
        ..settings
    })
    .unwrap();
    assert_eq!(cam.feature("TriggerSource").unwrap(), "Software");
    cam.start().unwrap();
    cam.trigger().unwrap();
    cam.next_frame(T).expect("a software-triggered frame");
    cam.stop().unwrap();
}

#[test]
fn camera_going_away_mid_stream_is_an_error_and_reconnect_recovers() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let fake = FakeGv::start();
    let mut cam = open_with_retry("127.0.0.1");
    cam.start().unwrap();
    cam.next_frame(T).expect("a frame while it is there");
    drop(fake);
    let deadline = Instant::now() + Duration::from_secs(10);
    let err = loop {
        assert!(
            Instant::now() < deadline,
            "frames kept coming after the camera went away"
        );
        match cam.next_frame(Duration::from_millis(500)) {
            // Frames already in flight, and the one the camera's going cut off.
            Ok(_) | Err(CameraError::Dropped { .. } | CameraError::Incomplete { .. }) => continue,
            Err(e) => break e,
        }
    };
    assert!(
        matches!(err, CameraError::Disconnected(_) | CameraError::Timeout(_)),
        "{err}"
    );
    let _back = FakeGv::start();
    let deadline = Instant::now() + Duration::from_secs(10);
    while cam.reconnect().is_err() {
        assert!(Instant::now() < deadline, "no reconnect");
        std::thread::sleep(Duration::from_millis(300));
    }
    cam.start().unwrap();
    // The first buffers after a restart can be partial; a good frame must follow at once.
    let good = (0..5).find_map(|_| cam.next_frame(T).ok());
    assert!(good.is_some(), "no good frame after the reconnect");
}

#[test]
fn in_process_fake_interface() {
    AravisCamera::enable_fake_interface();
    let mut cam = AravisCamera::open(Some("Fake_1")).expect("Fake_1");
    let s = CameraSettings {
        roi: Roi {
            x: 0,
            y: 0,
            width: 256,
            height: 128,
        },
        ..cam.settings()
    };
    cam.configure(&s).unwrap();
    let f = cam.snap(T).expect("snap");
    assert_eq!((f.image.width(), f.image.height()), (256, 128));
    // Bad settings name the field.
    let bad = CameraSettings {
        exposure_us: -5.0,
        ..s
    };
    assert!(
        matches!(cam.configure(&bad), Err(CameraError::InvalidSetting { field, .. }) if field == "exposure_us")
    );
}

// ---- Frame-rate figures (not a pass/fail test): run with
// `cargo test --release --features aravis --test aravis_fake -- --ignored --nocapture frame_rate`.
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

#[test]
fn the_daemon_sweeps_with_the_fake_gige_camera_on_a_serial_stage() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = FakeGv::start();
    drop(open_with_retry("127.0.0.1"));
    let dir = common::temp_storage("aravis-serve");
    std::fs::create_dir_all(&dir).unwrap();
    let (mut sim, link) = common::spawn_sim_stage(&dir, &[]);
    // Wired as a rig would say it; the fake camera has no line for the simulated stage's
    // output to raise, so it stands for a rig whose trigger cable is loose.
    let camera = "[camera]\nbackend = \"aravis\"\ndevice = \"127.0.0.1\"\nexposure_us = 2000.0\n\
                  trigger_line = \"Line0\"\n";
    let cfg = common::rig_config(&dir, &link, &dir.join("sweeps"), Some(camera));
    let args: Vec<&std::ffi::OsStr> = vec![
        "serve".as_ref(),
        "--bind".as_ref(),
        "127.0.0.1:0".as_ref(),
        "--config".as_ref(),
        cfg.as_os_str(),
    ];
    let (mut daemon, addr) = common::spawn_scheimd(&args, &[]);
    common::home(addr);
    let status = common::http(addr, "GET", "/v1/status", "").json();
    assert!(
        status["camera"]["model"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "{status}"
    );
    assert_eq!(status["camera_settings"]["exposure_us"], 2000.0);
    // A real camera has no scene to restage.
    let r = common::http(addr, "GET", "/v1/sim/scene", "");
    assert_eq!(r.status, 404);
    assert!(
        r.json()["type"]
            .as_str()
            .unwrap()
            .ends_with("not-simulated"),
        "{}",
        r.json()
    );
    let body =
        r#"{"poses": [{"sensor_distance_mm": 158}, {"sensor_distance_mm": 160}], "format": "png"}"#;
    let r = common::http(addr, "POST", "/v1/sweeps", body);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let m = common::wait_sweep(addr, &id, Duration::from_secs(60));
    assert_eq!(m["state"], "completed", "{m}");
    // The camera was armed on Line0 for a triggered run, saw no edge, and the sweep fell back
    // to the software trigger with the camera back in software mode.
    assert_eq!(m["triggered_by"], "software", "{m}");
    assert_eq!(m["frames"].as_array().map(|f| f.len()), Some(2));
    // Asked for the hardware trigger, it fails saying why, having stored nothing.
    let hard = body.replace("\"format\"", "\"trigger\": \"hardware\", \"format\"");
    let r = common::http(addr, "POST", "/v1/sweeps", &hard);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let failed = r.json()["id"].as_str().unwrap().to_string();
    let f = common::wait_sweep(addr, &failed, Duration::from_secs(60));
    assert_eq!(f["state"], "failed", "{f}");
    assert!(
        f["error"]
            .as_str()
            .is_some_and(|e| e.contains("trigger cable")),
        "{f}"
    );
    assert_eq!(f["frames"].as_array().map(|f| f.len()), Some(0), "{f}");
    // Frames are the camera's ROI.
    let info_w = status["camera_settings"]["roi"]["width"].as_u64().unwrap();
    for f in m["frames"].as_array().unwrap() {
        let r = common::http(
            addr,
            "GET",
            &format!("/v1/sweeps/{id}/frames/{}", f["index"]),
            "",
        );
        let img = image::load_from_memory(&r.body).unwrap();
        assert_eq!(img.width() as u64, info_w);
    }
    let _ = Command::new("kill")
        .args(["-TERM", &daemon.id().to_string()])
        .status();
    assert!(daemon.wait().unwrap().success());
    let _ = sim.kill();
    let _ = sim.wait();
}
