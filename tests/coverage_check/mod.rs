//! An independent check of a sweep's promise, written without the planner: sample lines along
//! the depth of the box (its axis, the four edges, the four mid-edges, and more where asked) at
//! a fine step, and for every sample ask the exact blur of the model and the chief ray whether
//! some frame holds it sharp on the sensor. Only the physics oracle (`blur_spot`,
//! `chief_ray_image`, themselves checked against the simulator's ray trace elsewhere) is shared
//! with the planner; the sampling, the search over frames and the bookkeeping are this file's.
#![allow(dead_code)]

use nalgebra::Vector3;
use scheimd::optics::{blur_spot, Imaging, Lens, Pose, SensorGrid};

/// A line of constant (x, y) through the box, near face to far face.
#[derive(Debug, Clone, Copy)]
pub struct Line {
    pub x: f64,
    pub y: f64,
}

/// The nine lines of the box: axis, four edges (corners of the cross-section), four mid-edges.
pub fn nine_lines(center: [f64; 3], size: [f64; 3]) -> Vec<Line> {
    let mut out = Vec::new();
    for fx in [-0.5, 0.0, 0.5] {
        for fy in [-0.5, 0.0, 0.5] {
            out.push(Line {
                x: center[0] + fx * size[0],
                y: center[1] + fy * size[1],
            });
        }
    }
    out
}

/// `n x n` lines evenly over the cross-section, edges included.
pub fn grid_lines(center: [f64; 3], size: [f64; 3], n: usize) -> Vec<Line> {
    let mut out = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let fx = i as f64 / (n - 1) as f64 - 0.5;
            let fy = j as f64 / (n - 1) as f64 - 0.5;
            out.push(Line {
                x: center[0] + fx * size[0],
                y: center[1] + fy * size[1],
            });
        }
    }
    out
}

#[derive(Clone, Default)]
pub struct LineReport {
    pub samples: usize,
    pub unsharp: usize,
    /// Longest run of consecutive unsharp samples, as depth (mm), and where it starts (z, mm).
    pub largest_gap_mm: f64,
    pub largest_gap_at: Option<[f64; 3]>,
    /// Every unsharp sample.
    pub unsharp_points: Vec<[f64; 3]>,
}

impl std::fmt::Debug for LineReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} of {} samples unsharp, largest gap {:.3} mm starting at {:?}",
            self.unsharp, self.samples, self.largest_gap_mm, self.largest_gap_at
        )
    }
}

pub struct Frames {
    pub lens: Lens,
    pub sensor: SensorGrid,
    pub imagings: Vec<Imaging>,
    pub coc_mm: f64,
}

impl Frames {
    pub fn new(lens: &Lens, sensor: &SensorGrid, poses: &[Pose], coc_mm: f64) -> Frames {
        Frames {
            lens: *lens,
            sensor: *sensor,
            imagings: poses
                .iter()
                .map(|p| Imaging::new(lens, p).expect("a valid frame"))
                .collect(),
            coc_mm,
        }
    }

    fn sharp_in(&self, k: usize, x: &Vector3<f64>) -> bool {
        let im = &self.imagings[k];
        im.chief_ray_image(x)
            .is_some_and(|p| self.sensor.contains_mm(&p))
            && blur_spot(im, x).is_some_and(|b| b.diameter_mm() <= self.coc_mm)
    }

    /// Whether some frame holds `x` sharp. Frames are searched by how far the conjugate of `x`
    /// lies from each sensor (all of them, cheap), then the exact blur is asked of every frame
    /// whose defocus is within twice the smallest plus a hair: the blur grows with defocus, so no
    /// sharper frame can be skipped.
    pub fn sharp_somewhere(&self, x: &Vector3<f64>) -> bool {
        let defocus: Vec<f64> = self
            .imagings
            .iter()
            .map(|im| {
                im.conjugate(x).map_or(f64::INFINITY, |c| {
                    im.sensor_plane().signed_distance(&c).abs()
                })
            })
            .collect();
        let min = defocus.iter().cloned().fold(f64::INFINITY, f64::min);
        (0..self.imagings.len())
            .filter(|&k| defocus[k] <= 2.0 * min + 1e-9)
            .any(|k| self.sharp_in(k, x))
    }

    /// Samples `line` from `z_near` to `z_far` every `step_mm`, ends included.
    pub fn check_line(&self, line: Line, z_near: f64, z_far: f64, step_mm: f64) -> LineReport {
        let n = ((z_near - z_far) / step_mm).round() as usize + 1;
        let mut r = LineReport::default();
        let mut run = 0usize;
        let mut run_start = 0.0;
        for k in 0..n {
            let z = z_near - (z_near - z_far) * k as f64 / (n - 1) as f64;
            let x = Vector3::new(line.x, line.y, z);
            r.samples += 1;
            if self.sharp_somewhere(&x) {
                run = 0;
                continue;
            }
            r.unsharp += 1;
            r.unsharp_points.push([line.x, line.y, z]);
            if run == 0 {
                run_start = z;
            }
            run += 1;
            let gap = (run as f64) * (z_near - z_far) / (n - 1) as f64;
            if gap > r.largest_gap_mm {
                r.largest_gap_mm = gap;
                r.largest_gap_at = Some([line.x, line.y, run_start]);
            }
        }
        r
    }

    /// Every line of `lines` through the box `center`, `size`.
    pub fn check(
        &self,
        lines: &[Line],
        center: [f64; 3],
        size: [f64; 3],
        step_mm: f64,
    ) -> LineReport {
        let (near, far) = (center[2] + 0.5 * size[2], center[2] - 0.5 * size[2]);
        let mut all = LineReport::default();
        for l in lines {
            let r = self.check_line(*l, near, far, step_mm);
            all.samples += r.samples;
            all.unsharp += r.unsharp;
            if r.largest_gap_mm > all.largest_gap_mm {
                all.largest_gap_mm = r.largest_gap_mm;
                all.largest_gap_at = r.largest_gap_at;
            }
            all.unsharp_points.extend(r.unsharp_points);
        }
        all
    }
}
