//! The Aravis backend against the real Aravis fake cameras (feature `aravis`): the GigE Vision
//! fake camera process `arv-fake-gv-camera-0.8` on loopback, opened by address, and the
//! in-process Fake interface.
#![cfg(feature = "aravis")]

mod common;

use common::fake_gv::{open_with_retry, FakeGv, FAKE};
use scheimd::hardware::aravis_camera::AravisCamera;
use scheimd::hardware::camera::Roi;
use scheimd::hardware::{
    Camera, CameraError, CameraSettings, FrameImage, PixelFormat, TriggerInput, TriggerMode,
};
use std::process::Command;
use std::time::{Duration, Instant};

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
