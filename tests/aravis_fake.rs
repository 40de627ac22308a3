//! The Aravis backend against the real Aravis fake cameras (feature `aravis`): the GigE Vision
//! fake camera process `arv-fake-gv-camera-0.8` on loopback, opened by address, and the
//! in-process Fake interface.
#![cfg(feature = "aravis")]

use scheimd::hardware::aravis_camera::AravisCamera;
use scheimd::hardware::camera::Roi;
use scheimd::hardware::{
    Camera, CameraError, CameraSettings, FrameImage, PixelFormat, TriggerMode,
};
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

#[test]
fn camera_going_away_mid_stream_is_an_error_and_reconnect_recovers() {
    let _one = FAKE.lock().unwrap_or_else(|e| e.into_inner());
    let fake = FakeGv::start();
    let mut cam = open_with_retry("127.0.0.1");
    cam.start().unwrap();
    cam.next_frame(T).expect("a frame while it is there");
    drop(fake);
    let err = loop {
        match cam.next_frame(Duration::from_millis(500)) {
            Ok(_) => continue, // frames already in flight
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
    cam.next_frame(T).expect("frames after the reconnect");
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
