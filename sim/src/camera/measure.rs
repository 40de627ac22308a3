//! The simulator's own instruments for measuring its renders (the benchmark and the tests use
//! them; the daemon has its own detectors): a sub-pixel corner.

/// Sub-pixel corner by the gradient-orthogonality condition (as OpenCV's cornerSubPix): near
/// a corner q, each pixel p's gradient g is orthogonal to p - q, so q solves
/// (sum w g g^T) q = sum w g g^T p, here with w = 1/|g|; iterated from `start` over a window
/// of half-size `half`.
/// Coordinates are continuous pixels (pixel i spans [i, i + 1)).
pub fn refine_corner(img: &[f32], w: usize, start: (f64, f64), half: i64) -> (f64, f64) {
    let mut q = start;
    for _ in 0..20 {
        let (cx, cy) = (q.0.floor() as i64, q.1.floor() as i64);
        let (mut a, mut b, mut c, mut bx, mut by) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for y in cy - half..=cy + half {
            for x in cx - half..=cx + half {
                let at = |x: i64, y: i64| img[y as usize * w + x as usize] as f64;
                let gx = 0.5 * (at(x + 1, y) - at(x - 1, y));
                let gy = 0.5 * (at(x, y + 1) - at(x, y - 1));
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                // Weighted by 1/|g|: the |g|-weighted centre of an edge's gradient profile
                // is the edge itself for an area-sampled step (g^2 weights pull it towards
                // the pixel the edge crosses, by up to 0.06 px).
                let norm = gx.hypot(gy);
                if norm < 1e-9 {
                    continue;
                }
                let (gx, gy) = (gx / norm.sqrt(), gy / norm.sqrt());
                a += gx * gx;
                b += gx * gy;
                c += gy * gy;
                bx += gx * gx * px + gx * gy * py;
                by += gx * gy * px + gy * gy * py;
            }
        }
        let det = a * c - b * b;
        let next = ((c * bx - b * by) / det, (a * by - b * bx) / det);
        let moved = (next.0 - q.0).hypot(next.1 - q.1);
        q = next;
        if moved < 1e-4 {
            break;
        }
    }
    q
}
