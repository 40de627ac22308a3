//! Image checks the renderer tests share: one render against another (the corner estimator is
//! the simulator's, `scheim_sim::camera::measure::refine_corner`).

use scheim_sim::camera::render::Rendered;

/// Two renders of one view agree: depth and blur maps within 1e-3 wherever both are defined,
/// and the sharp images except where rounding puts a pixel on the other side of an edge (under
/// 0.1 % of the pixels).
pub fn assert_renders_agree(a: &Rendered, b: &Rendered, what: &str) {
    let max_diff = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .filter(|(p, q)| p.is_finite() && q.is_finite())
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max)
    };
    assert!(max_diff(&a.depth_mm, &b.depth_mm) < 1e-3, "{what}: depth");
    assert!(max_diff(&a.blur_px, &b.blur_px) < 1e-3, "{what}: blur");
    let differing = a
        .sharp
        .iter()
        .zip(&b.sharp)
        .filter(|(p, q)| (*p - *q).abs() > 1e-4)
        .count();
    assert!(
        differing * 1000 < a.sharp.len(),
        "{what}: {differing} pixels differ"
    );
}
