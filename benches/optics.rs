//! Criterion benches of the optics hot paths; `scheimd optics bench` prints the same figures as
//! JSON from the same fixtures (`scheimd::bench`).

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use scheimd::bench::{focus_problem, iris_lens, tilted_pose, volume_problem, world_points};
use scheimd::optics::imaging::chief_ray_image_naive;
use scheimd::optics::{plan_volume, solve_focus, Axis, Imaging};

fn projection(c: &mut Criterion) {
    let lens = iris_lens();
    let pose = tilted_pose();
    let mut g = c.benchmark_group("projection");
    for n in [1_000usize, 100_000] {
        let pts = world_points(n);
        let mut out = vec![[0.0; 2]; n];
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("batched", n), &pts, |b, pts| {
            b.iter(|| {
                let pr = Imaging::new_unchecked(&lens, &pose).projector();
                pr.project_into(black_box(pts), &mut out);
            })
        });
        g.bench_with_input(BenchmarkId::new("naive", n), &pts, |b, pts| {
            b.iter(|| {
                for (x, o) in pts.iter().zip(out.iter_mut()) {
                    *o = chief_ray_image_naive(&lens, &pose, black_box(x)).unwrap_or([f64::NAN; 2]);
                }
            })
        });
    }
    g.finish();
}

fn focus(c: &mut Criterion) {
    let mut g = c.benchmark_group("focus");
    let cases: [(&str, &[Axis]); 4] = [
        (
            "closed_form_sensor",
            &[Axis::SensorTilt, Axis::SensorSwing, Axis::SensorDistance],
        ),
        (
            "closed_form_lens",
            &[Axis::LensTilt, Axis::LensSwing, Axis::SensorDistance],
        ),
        (
            "general_4_axes",
            &[
                Axis::LensTilt,
                Axis::SensorTilt,
                Axis::SensorSwing,
                Axis::SensorDistance,
            ],
        ),
        ("general_5_axes_framing", &Axis::ALL),
    ];
    for (name, axes) in cases {
        let p = focus_problem(axes);
        g.bench_function(name, |b| b.iter(|| solve_focus(black_box(&p))));
    }
    g.finish();
}

fn volume(c: &mut Criterion) {
    let p = volume_problem(20);
    let mut g = c.benchmark_group("volume");
    g.sample_size(10);
    g.bench_function("plan_20x20x20", |b| b.iter(|| plan_volume(black_box(&p))));
    let example = &scheimd::bench::iris_volumes()[0].1;
    g.bench_function("plan_example_20x20x20", |b| {
        b.iter(|| plan_volume(black_box(example)))
    });
    g.finish();
}

criterion_group!(benches, projection, focus, volume);
criterion_main!(benches);
