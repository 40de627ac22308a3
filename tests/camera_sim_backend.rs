//! The simulated camera through the `Camera` trait: settings, formats, ROI, triggering, and
//! faults that must never produce a good-looking frame.

mod common;

use scheim_sim::camera::render::SensorSpec;
use scheim_sim::camera::scene::{Scene, Texture, TexturedPlane};
use scheimd::hardware::camera::Roi;
use scheimd::hardware::sim_camera::SimCamera;
use scheimd::hardware::{
    Camera, CameraError, CameraSettings, FrameImage, PixelFormat, TriggerMode,
};
use scheimd::optics::Pose;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

/// The iris lens 2 m from a square plate of `texture`, `side_mm` across, on a 160 x 128
/// sensor of 10 um pixels, the axes where `pose` says.
fn camera_seeing(
    texture: Texture,
    side_mm: f64,
    pose: scheimd::hardware::sim_camera::PoseSource,
) -> SimCamera {
    let scene = Scene {
        background: 0.1,
        planes: vec![TexturedPlane {
            rotation_deg: 0.0,
            center_mm: [0.0, 0.0, -2000.0],
            normal: [0.0, 0.0, 1.0],
            width_mm: side_mm,
            height_mm: side_mm,
            texture,
        }],
    };
    let sensor = SensorSpec {
        pixel_pitch_um: 10.0,
        width_px: 160,
        height_px: 128,
        pivot_px: None,
    };
    SimCamera::new(scheimd::bench::iris_lens(), sensor, scene, pose)
}

fn camera() -> SimCamera {
    camera_seeing(
        Texture::Uniform { radiance: 0.3 },
        500.0,
        Arc::new(|| Pose::fronto_parallel(159.9)),
    )
}

const T: Duration = Duration::from_millis(50);

#[test]
fn exposure_and_gain_scale_the_signal() {
    let mut cam = camera();
    let base = cam.settings();
    // The signal over the sensor's black level (which neither exposure nor gain scales).
    let black = scheim_sim::camera::photometry::Photometry::default().black_dn();
    let mean = |cam: &mut SimCamera, s: CameraSettings| {
        cam.configure(&s).unwrap();
        cam.snap(T).unwrap().image.mean() - black
    };
    let m1 = mean(
        &mut cam,
        CameraSettings {
            exposure_us: 5_000.0,
            ..base
        },
    );
    let m2 = mean(
        &mut cam,
        CameraSettings {
            exposure_us: 10_000.0,
            ..base
        },
    );
    assert!((m2 / m1 - 2.0).abs() < 0.05, "{m1} {m2}");
    let g = mean(
        &mut cam,
        CameraSettings {
            exposure_us: 5_000.0,
            gain_db: 6.0206,
            ..base
        },
    );
    assert!((g / m1 - 2.0).abs() < 0.05, "{m1} {g}");
    // Saturation: a long exposure clips at full scale.
    let sat = mean(
        &mut cam,
        CameraSettings {
            exposure_us: 1_000_000.0,
            ..base
        },
    );
    assert_eq!(sat + black, 255.0);
}

#[test]
fn formats_and_roi() {
    let mut cam = camera();
    let s = CameraSettings {
        pixel_format: PixelFormat::Mono16,
        roi: Roi {
            x: 10,
            y: 20,
            width: 64,
            height: 32,
        },
        ..cam.settings()
    };
    cam.configure(&s).unwrap();
    let f = cam.snap(T).unwrap();
    assert!(matches!(f.image, FrameImage::Mono16(_)));
    assert_eq!((f.image.width(), f.image.height()), (64, 32));
    assert!(f.image.mean() > 255.0, "16-bit values");
    assert_eq!(f.exposure_us, s.exposure_us);
}

#[test]
fn software_trigger_gives_one_frame_per_trigger_with_rising_sequence() {
    let mut cam = camera();
    cam.configure(&CameraSettings {
        trigger: TriggerMode::Software,
        ..cam.settings()
    })
    .unwrap();
    cam.start().unwrap();
    assert_eq!(
        cam.next_frame(Duration::from_millis(5)),
        Err(CameraError::Timeout(Duration::from_millis(5)))
    );
    let mut last = 0;
    for _ in 0..10 {
        cam.trigger().unwrap();
        let f = cam.next_frame(T).unwrap();
        assert!(f.sequence > last);
        last = f.sequence;
    }
    cam.stop().unwrap();
}

#[test]
fn dropped_frames_are_reported_never_passed_on() {
    let mut cam = camera();
    *cam.faults.drop_rate.lock().unwrap() = 0.3;
    cam.start().unwrap();
    let (mut good, mut dropped) = (0, 0);
    let mut seen = Vec::new();
    for _ in 0..50 {
        match cam.next_frame(T) {
            Ok(f) => {
                good += 1;
                seen.push(f.sequence);
            }
            Err(CameraError::Dropped { sequence }) => {
                dropped += 1;
                seen.push(sequence);
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(dropped > 5 && good > 20, "{good} good, {dropped} dropped");
    // Sequence numbers keep counting through the drops: gaps are visible to the consumer.
    assert!(seen.windows(2).all(|w| w[1] == w[0] + 1));
}

#[test]
fn unplugged_camera_errors_and_recovers() {
    let mut cam = camera();
    cam.start().unwrap();
    cam.next_frame(T).unwrap();
    cam.faults.disconnected.store(true, Ordering::SeqCst);
    assert!(matches!(
        cam.next_frame(T),
        Err(CameraError::Disconnected(_))
    ));
    cam.faults.disconnected.store(false, Ordering::SeqCst);
    cam.start().unwrap();
    assert!(cam.next_frame(T).is_ok());
}

#[test]
fn bad_settings_name_the_field_and_change_nothing() {
    let mut cam = camera();
    let before = cam.settings();
    let cases = [
        (
            CameraSettings {
                exposure_us: -1.0,
                ..before
            },
            "exposure_us",
        ),
        (
            CameraSettings {
                exposure_us: f64::NAN,
                ..before
            },
            "exposure_us",
        ),
        (
            CameraSettings {
                gain_db: 100.0,
                ..before
            },
            "gain_db",
        ),
        (
            CameraSettings {
                roi: Roi {
                    x: 100,
                    y: 0,
                    width: 100,
                    height: 10,
                },
                ..before
            },
            "roi",
        ),
        (
            CameraSettings {
                roi: Roi {
                    x: 0,
                    y: 0,
                    width: 0,
                    height: 10,
                },
                ..before
            },
            "roi",
        ),
    ];
    for (s, field) in cases {
        match cam.configure(&s) {
            Err(CameraError::InvalidSetting { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{other:?}"),
        }
        assert_eq!(cam.settings(), before);
    }
}

/// A camera looking at a vertical edge while the lens swings at `deg_per_s`, with `shutter`.
fn moving_edge_camera(
    shutter: scheimd::hardware::sim_camera::Shutter,
    deg_per_s: f64,
) -> SimCamera {
    // The swing starts from zero at the camera's first look at the stage (the exposure's
    // start), so a still frame sees the edge upright. The camera reads the swing as the stage's
    // history, so a loaded machine that renders late still sees each band at its instant.
    let start = Arc::new(std::sync::OnceLock::<std::time::Instant>::new());
    let swing = move |start: std::time::Instant, at: std::time::Instant| {
        let mut p = Pose::fronto_parallel(161.0);
        p.lens_swing = (deg_per_s * at.saturating_duration_since(start).as_secs_f64()).to_radians();
        p
    };
    let now_start = start.clone();
    let mut cam = camera_seeing(
        Texture::SlantedEdge { angle_deg: 90.0 },
        800.0,
        Arc::new(move || {
            let now = std::time::Instant::now();
            swing(*now_start.get_or_init(|| now), now)
        }),
    )
    .with_history(Arc::new(move |at| {
        Some(swing(*start.get_or_init(|| at), at))
    }))
    .with_options(scheimd::hardware::sim_camera::SimCameraOptions {
        shutter,
        ..Default::default()
    });
    let s = CameraSettings {
        pixel_format: PixelFormat::Mono16,
        exposure_us: 10_000.0,
        ..cam.settings()
    };
    cam.configure(&s).unwrap();
    cam
}

/// Mean column where the edge crosses rows `rows`: the rows' bright part measured as its area,
/// `sum (v - dark) / (bright - dark)` over the middle columns, the levels the means of the
/// rows' first and last 30 pixels (noise averages out, where a first crossing would jump).
fn edge_column(image: &FrameImage, rows: std::ops::Range<u32>) -> f64 {
    let FrameImage::Mono16(img) = image else {
        panic!("a 16-bit frame")
    };
    let w = img.width();
    let v = |x: u32, y: u32| img.get_pixel(x, y).0[0] as f64;
    let n = rows.len() as f64;
    let level = |xs: std::ops::Range<u32>| {
        let count = xs.len() as f64 * n;
        xs.flat_map(|x| rows.clone().map(move |y| (x, y)))
            .map(|(x, y)| v(x, y))
            .sum::<f64>()
            / count
    };
    let (left, right) = (level(0..30), level(w - 30..w));
    let (dark, bright) = (left.min(right), left.max(right));
    // Over the 80 middle columns, where the edge is: the rest is level and only adds noise.
    let (x0, x1) = (w / 2 - 40, w / 2 + 40);
    x0 as f64
        + rows
            .clone()
            .map(|y| {
                (x0..x1)
                    .map(|x| (v(x, y) - dark) / (bright - dark))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / n
}

#[test]
fn a_rolling_shutter_shows_a_moving_stage_row_by_row_and_a_global_one_does_not() {
    use scheimd::hardware::sim_camera::Shutter;
    // 400 deg/s: over the 2 ms the 128 rows take to read out, 0.8 deg, some 7 px of image.
    let mut shear = Vec::new();
    for shutter in [Shutter::Global, Shutter::Rolling] {
        let mut cam = moving_edge_camera(shutter, 400.0);
        let f = cam.snap(T).unwrap();
        let s = edge_column(&f.image, 112..124) - edge_column(&f.image, 4..16);
        println!("{shutter:?} shutter: the edge moves {s:.2} px from the top rows to the bottom");
        shear.push(s);
    }
    assert!(
        shear[0].abs() < 0.5,
        "a global shutter sees one pose: {}",
        shear[0]
    );
    assert!(
        shear[1].abs() > 3.0,
        "a rolling shutter shears: {}",
        shear[1]
    );
}

/// The hardware trigger: a frame exposes on an edge of its trigger input, at the poses the
/// stage truly holds from the edge to the exposure's end. A stage that moves while it exposes
/// smears the frame (and the simulator's truth says how far it moved), so a timing mistake in
/// a triggered sweep shows in the pixels; a stage at rest gives the sharp frame.
#[test]
fn a_hardware_triggered_exposure_sees_the_stage_move_and_blurs() {
    use scheim_sim::stage::trigger::{LineEdge, TriggerLine};
    use scheimd::hardware::sim_camera::TriggerWiring;
    use std::time::Instant;
    let line = Arc::new(TriggerLine::default());
    // The sensor's speed (mm/s) from an instant on, in focus (159.9 mm) there.
    let motion = Arc::new(std::sync::Mutex::new((0.0f64, Instant::now())));
    let m = motion.clone();
    let wiring = TriggerWiring {
        line: line.clone(),
        pose_at: Arc::new(move |at: Instant| {
            let (speed, from) = *m.lock().unwrap();
            let moved = speed * at.saturating_duration_since(from).as_secs_f64();
            Some(Pose::fronto_parallel(159.9 + moved))
        }),
    };
    let still_pose = Arc::new(|| Pose::fronto_parallel(159.9));
    let mut unwired = camera_seeing(
        Texture::Checkerboard { square_mm: 2.0 },
        400.0,
        still_pose.clone(),
    );
    let mut s = unwired.settings();
    s.trigger = TriggerMode::Hardware;
    let e = unwired.configure(&s).unwrap_err();
    assert!(
        matches!(e, CameraError::InvalidSetting { ref field, .. } if field == "trigger"),
        "{e:?}"
    );

    let mut cam = camera_seeing(Texture::Checkerboard { square_mm: 2.0 }, 400.0, still_pose)
        .with_trigger(wiring);
    assert!(cam.trigger_input().is_some_and(|i| i.global_shutter));
    let mut s = cam.settings();
    s.trigger = TriggerMode::Hardware;
    s.exposure_us = 40_000.0;
    s.pixel_format = PixelFormat::Mono16;
    cam.configure(&s).unwrap();
    // An edge before the camera is armed exposes nothing.
    line.raise(LineEdge {
        at: Instant::now(),
        device_time_us: 1,
        pulse: 1,
    });
    cam.start().unwrap();
    assert!(matches!(
        cam.next_frame(Duration::from_millis(100)),
        Err(CameraError::Timeout(_))
    ));
    let mut expose = |mm_per_s: f64| {
        let edge = Instant::now();
        *motion.lock().unwrap() = (mm_per_s, edge);
        line.raise(LineEdge {
            at: edge,
            device_time_us: 2,
            pulse: 2,
        });
        let f = cam.next_frame(Duration::from_secs(5)).unwrap();
        let truth = cam.exposures.truth(f.sequence).unwrap();
        let FrameImage::Mono16(img) = f.image else {
            panic!("mono16")
        };
        let sharpness = common::laplacian_variance(&img, 80.0, 64.0, 40);
        (sharpness, truth.motion)
    };
    let (sharp_still, moved_still) = expose(0.0);
    // The sensor at 20 mm/s through the 40 ms exposure: 0.8 mm out of focus by its end.
    let (sharp_moving, moved) = expose(20.0);
    assert_eq!(moved_still, 0.0);
    assert!(
        (moved - 0.8).abs() < 0.01,
        "the truth says it moved {moved} mm"
    );
    assert!(
        sharp_moving < 0.5 * sharp_still,
        "a frame exposed while the stage moved is as sharp as a still one: {sharp_moving} vs {sharp_still}"
    );
}
