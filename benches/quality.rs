//! Criterion bench of the per-frame focus measure (issue 14's figure: cheap enough for every
//! frame of a sweep): one 1280 x 1024 frame, 8 and 16 bit, of a noisy random texture (the
//! measure's cost does not depend on what the frame shows).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use scheimd::quality::focus::measure;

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
    g.finish();
}

criterion_group!(benches, frames);
criterion_main!(benches);
