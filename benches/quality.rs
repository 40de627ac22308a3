//! Criterion bench of the per-frame quality (issue 14's figure: cheap enough for every frame of
//! a sweep): the focus measure on one 1280 x 1024 frame, 8 and 16 bit, of a noisy random
//! texture (its cost does not depend on what the frame shows), and the iris detector on the
//! built-in rig's frame of its scene (an iris before a checkerboard, in focus, 8 bit with
//! noise), and on the same frame of noise (no iris: every candidate tried).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use scheim_sim::camera::photometry::{to_digital, Photometry};
use scheim_sim::camera::render::{FastOptions, FastRenderer, SensorSpec};
use scheimd::hardware::sim_camera::optical_rig;
use scheimd::optics::Pose;
use scheimd::quality::focus::measure;
use scheimd::quality::iris::detect;

/// The built-in scene at the built-in sensor, focused on the iris 2 m away.
fn eye_frame() -> Vec<u8> {
    let lens = scheimd::rig::sim::sim_lens();
    // Where the lens images 2 m sharp: 1/f = 1/z + 1/z' about the principal planes.
    let pose = (1400..2000)
        .map(|k| Pose::fronto_parallel(k as f64 * 0.1))
        .min_by(|a, b| {
            let blur = |p: &Pose| {
                let rig = optical_rig(&lens, p);
                let image = rig.conjugate(&nalgebra::Vector3::new(0.0, 0.0, -2000.0));
                image.map_or(f64::INFINITY, |x| (x.z - p.sensor_distance_mm).abs())
            };
            blur(a).total_cmp(&blur(b))
        })
        .expect("a pose");
    let spec = SensorSpec {
        pixel_pitch_um: 3.45,
        width_px: 1280,
        height_px: 1024,
        pivot_px: None,
    };
    let rendered = FastRenderer::default()
        .render_with(
            &optical_rig(&lens, &pose),
            &spec,
            &scheimd::rig::sim::sim_scene(),
            FastOptions::supersampled(2),
        )
        .clone();
    let photometry = Photometry {
        exposure_us: 10_000.0,
        bit_depth: 8,
        noise: true,
        seed: 1,
        ..Photometry::default()
    };
    to_digital(&rendered.radiance, &photometry)
        .iter()
        .map(|&v| v as u8)
        .collect()
}

fn frames(c: &mut Criterion) {
    let (w, h) = (1280u32, 1024u32);
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mono8: Vec<u8> = (0..w * h).map(|_| (next() >> 56) as u8).collect();
    let mono16: Vec<u16> = (0..w * h).map(|_| (next() >> 48) as u16).collect();
    let mut g = c.benchmark_group("quality");
    g.bench_function("focus_1280x1024_mono8", |b| {
        b.iter(|| black_box(measure(black_box(&mono8), w, h)))
    });
    g.bench_function("focus_1280x1024_mono16", |b| {
        b.iter(|| black_box(measure(black_box(&mono16), w, h)))
    });
    let eye = eye_frame();
    assert!(
        detect(&eye, w, h).is_some(),
        "the bench's frame holds an iris"
    );
    g.bench_function("iris_1280x1024_eye", |b| {
        b.iter(|| black_box(detect(black_box(&eye), w, h)))
    });
    g.bench_function("iris_1280x1024_noise", |b| {
        b.iter(|| black_box(detect(black_box(&mono8), w, h)))
    });
    g.finish();
}

criterion_group!(benches, frames);
criterion_main!(benches);
