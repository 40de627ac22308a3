//! The part of a box's cross-section (x, y) that a pose can see: where the planner's lines go.
//!
//! A pose sees the pyramid of chief rays that land on the active area; it is convex, and so is
//! the slab between the box's near and far faces, so the lateral footprint of what it sees of the
//! box is convex too: the hull of the pyramid's sections by the two faces, clipped by the box's
//! rectangle. When the box fits in view this is the rectangle itself.

use super::lines::DepthLine;
use super::CaptureVolume;
use crate::optics::imaging::Imaging;
use crate::optics::sensor::SensorGrid;
use nalgebra::{Vector2, Vector3};

/// A convex polygon of the cross-section (x, y) of {C}, counter-clockwise.
#[derive(Debug, Clone, PartialEq)]
pub struct Section(pub Vec<Vector2<f64>>);

fn cross(o: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    (a - o).perp(&(b - o))
}

/// Andrew's monotone chain: the convex hull, counter-clockwise.
fn hull(mut pts: Vec<Vector2<f64>>) -> Vec<Vector2<f64>> {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let mut out: Vec<Vector2<f64>> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = out.len();
        let iter: Box<dyn Iterator<Item = &Vector2<f64>>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for p in iter {
            while out.len() >= start + 2
                && cross(&out[out.len() - 2], &out[out.len() - 1], p) <= 0.0
            {
                out.pop();
            }
            out.push(*p);
        }
        out.pop();
    }
    out
}

/// Sutherland-Hodgman: `poly` clipped by the half-plane left of `a -> b`.
fn clip(poly: &[Vector2<f64>], a: &Vector2<f64>, b: &Vector2<f64>) -> Vec<Vector2<f64>> {
    let mut out = Vec::with_capacity(poly.len() + 1);
    for i in 0..poly.len() {
        let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
        let (dp, dq) = (cross(a, b, &p), cross(a, b, &q));
        if dp >= 0.0 {
            out.push(p);
        }
        if (dp >= 0.0) != (dq >= 0.0) {
            out.push(p + (q - p) * (dp / (dp - dq)));
        }
    }
    out
}

impl Section {
    /// The box's rectangle.
    pub fn of_box(v: &CaptureVolume) -> Section {
        let (hx, hy) = (0.5 * v.size.x, 0.5 * v.size.y);
        let c = Vector2::new(v.center.x, v.center.y);
        Section(vec![
            c + Vector2::new(-hx, -hy),
            c + Vector2::new(hx, -hy),
            c + Vector2::new(hx, hy),
            c + Vector2::new(-hx, hy),
        ])
    }

    /// What `im` sees of the box's cross-section (see the module doc); the rectangle when the
    /// view's footprint cannot be formed (a face behind the entrance pupil), and `None` when it
    /// sees nothing of the box.
    pub fn in_view(im: &Imaging, sensor: &SensorGrid, v: &CaptureVolume) -> Option<Section> {
        Section::seen_by(im, im, sensor, v)
    }

    /// As [`Section::in_view`], the near face seen by `near` and the far face by `far`: for a
    /// sweep, the frames that focus them.
    pub fn seen_by(
        near: &Imaging,
        far: &Imaging,
        sensor: &SensorGrid,
        v: &CaptureVolume,
    ) -> Option<Section> {
        let rect = Section::of_box(v);
        let (lo, hi) = sensor.active_area_mm();
        let corners = [
            [lo[0], lo[1]],
            [hi[0], lo[1]],
            [hi[0], hi[1]],
            [lo[0], hi[1]],
        ];
        let mut pts = Vec::with_capacity(8);
        for (im, z) in [
            (near, v.center.z + 0.5 * v.size.z),
            (far, v.center.z - 0.5 * v.size.z),
        ] {
            for c in corners {
                let (e, d) = im.chief_ray_from_sensor(&Vector2::from(c));
                let mu = (z - e.z) / d.z;
                if !(mu > 0.0 && mu.is_finite()) {
                    return Some(rect);
                }
                let x: Vector3<f64> = e + d * mu;
                pts.push(Vector2::new(x.x, x.y));
            }
        }
        let mut poly = hull(pts);
        let r = &rect.0;
        for i in 0..4 {
            if poly.len() < 3 {
                break;
            }
            poly = clip(&poly, &r[i], &r[(i + 1) % 4]);
        }
        (poly.len() >= 3).then_some(Section(poly))
    }

    /// Lines through the box along the polygon's boundary (each vertex and `per_edge` points along
    /// each edge) and at the points of an `interior` x `interior` grid over its bounding box that
    /// fall inside it, plus its centroid.
    pub fn planning_lines(
        &self,
        v: &CaptureVolume,
        per_edge: usize,
        interior: usize,
    ) -> Vec<DepthLine> {
        let mut out: Vec<DepthLine> = Vec::new();
        let mut push = |p: Vector2<f64>| {
            if !out
                .iter()
                .any(|o| (o.x - p.x).abs() < 1e-9 && (o.y - p.y).abs() < 1e-9)
            {
                out.push(v.line_at(p.x, p.y));
            }
        };
        let n = self.0.len();
        for i in 0..n {
            let (a, b) = (self.0[i], self.0[(i + 1) % n]);
            for k in 0..=per_edge {
                push(a + (b - a) * (k as f64 / (per_edge + 1) as f64));
            }
        }
        let (min, max) = self.0.iter().fold(
            (
                Vector2::repeat(f64::INFINITY),
                Vector2::repeat(f64::NEG_INFINITY),
            ),
            |(lo, hi), p| (lo.inf(p), hi.sup(p)),
        );
        for i in 0..interior {
            for j in 0..interior {
                let f = Vector2::new(
                    (i as f64 + 0.5) / interior as f64,
                    (j as f64 + 0.5) / interior as f64,
                );
                let p = min + (max - min).component_mul(&f);
                if self.contains(&p) {
                    push(p);
                }
            }
        }
        let centroid = self.0.iter().sum::<Vector2<f64>>() / n.max(1) as f64;
        push(centroid);
        out
    }

    /// The polygon shrunk towards its centroid by `f` (0: unchanged).
    pub fn shrunk(&self, f: f64) -> Section {
        let c = self.0.iter().sum::<Vector2<f64>>() / self.0.len().max(1) as f64;
        Section(self.0.iter().map(|p| p + (c - p) * f).collect())
    }

    pub fn contains(&self, p: &Vector2<f64>) -> bool {
        let n = self.0.len();
        (0..n).all(|i| cross(&self.0[i], &self.0[(i + 1) % n], p) >= -1e-9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optics::Pose;

    #[test]
    fn a_box_in_view_is_its_rectangle_and_a_wide_one_is_clipped_to_the_view() {
        let lens = crate::bench::iris_lens();
        let sensor = crate::bench::iris_sensor();
        let im = Imaging::new(&lens, &Pose::fronto_parallel(162.0)).unwrap();
        let small = CaptureVolume {
            center: Vector3::new(0.0, 0.0, -2000.0),
            size: Vector3::new(40.0, 30.0, 200.0),
        };
        let s = Section::in_view(&im, &sensor, &small).unwrap();
        assert_eq!(s.0.len(), 4);
        let area = |s: &Section| {
            let n = s.0.len();
            0.5 * (0..n).map(|i| s.0[i].perp(&s.0[(i + 1) % n])).sum::<f64>()
        };
        assert!((area(&s) - 1200.0).abs() < 1e-6, "{}", area(&s));
        // A box much wider than the field of view (about 90 mm at 2 m): what is seen is inside
        // the box, and each of its corners is seen somewhere along the box's depth (the hull's
        // edges are the sections' edges or the corner rays' projections).
        let wide = CaptureVolume {
            size: Vector3::new(300.0, 200.0, 400.0),
            ..small
        };
        let s = Section::in_view(&im, &sensor, &wide).unwrap();
        assert!(area(&s) < 0.2 * 300.0 * 200.0 && area(&s) > 1000.0);
        for p in &s.0 {
            let seen = (0..=400).map(|k| -1800.0 - k as f64).any(|z| {
                im.chief_ray_image(&Vector3::new(p.x, p.y, z))
                    .is_some_and(|q| {
                        let px = sensor.mm_to_px(&q);
                        px.x > -1.0
                            && px.y > -1.0
                            && px.x < sensor.width_px as f64 + 1.0
                            && px.y < sensor.height_px as f64 + 1.0
                    })
            });
            assert!(seen, "{p}");
        }
        // Its planning lines all lie in the section.
        for l in s.planning_lines(&wide, 3, 3) {
            assert!(s.contains(&Vector2::new(l.x, l.y)));
        }
    }
}
