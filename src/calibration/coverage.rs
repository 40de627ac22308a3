//! Where a calibration's views have looked: what an operator needs while capturing them, and
//! what tells them which view to take next. Pure: corners and axis positions in, a picture out.
//!
//! Two pictures. The sensor's: how often each cell of a coarse grid over the sensor has held a
//! corner (distortion and the centre of distortion are found where corners have been), and ROS
//! camera_calibration's four measures of each board image, X and Y (where it sits), size (how
//! much of the frame it fills) and skew (how far off square its outline is), whose spread over
//! the views is what a calibration learns from. And the rig's: a Scheimpflug rig's axes are part
//! of the model (OPTICS.md, "Calibration"), so each axis must have been seen at more than one
//! position with the board standing still, and each placement wants one view at best focus for
//! the lens-to-sensor distance.

use super::Board;
use crate::optics::{Axis, Pose, SensorGrid};
use serde::Serialize;
use std::collections::BTreeMap;

/// Cells of the sensor grid (columns, rows).
pub const GRID: [usize; 2] = [8, 8];

/// The spread of each measure over the views that makes it "done" (a bar at 1): ROS's goals
/// for X, Y, size and skew.
const GOALS: [f64; 4] = [0.7, 0.7, 0.4, 0.5];

/// Axis positions closer than this (degrees or mm) count as one.
const SAME_POSITION: f64 = 1e-3;

/// One board image's place in the frame (each 0 to 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
pub struct BoardShape {
    /// Across the frame, of the room the board leaves.
    pub x: f64,
    pub y: f64,
    /// The square root of the share of the frame the board's outline covers.
    pub size: f64,
    /// How far its outline's corner angle is from square (1: 30 deg or more).
    pub skew: f64,
}

/// How far the views have spread one measure: its range, and that range against its goal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
pub struct Bar {
    pub min: f64,
    pub max: f64,
    /// (max - min) / goal, at most 1.
    pub progress: f64,
}

/// The positions an axis was seen at.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct AxisSpread {
    /// Degrees or mm, as the stage reports.
    pub min: f64,
    pub max: f64,
    /// Distinct positions.
    pub positions: usize,
    /// Placements in which this axis was seen at two positions or more (what makes its zero
    /// observable: the board stood still while it moved).
    pub placements_moved: usize,
}

/// Everything the operator sees.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct Coverage {
    pub views: usize,
    pub placements: usize,
    /// Corners seen per sensor cell, rows from the top, [`GRID`] of them.
    pub grid: Vec<Vec<u32>>,
    /// Share of the cells with a corner.
    pub grid_filled: f64,
    pub x: Bar,
    pub y: Bar,
    pub size: Bar,
    pub skew: Bar,
    pub axes: BTreeMap<Axis, AxisSpread>,
    /// Placements with a view at best focus.
    pub placements_in_focus: usize,
    /// What to capture next, each a sentence; empty when the views determine the rig.
    pub hints: Vec<String>,
}

/// A view as coverage sees it.
pub struct Seen<'a> {
    pub axes: &'a Pose,
    pub corners_px: &'a [Option<[f64; 2]>],
    pub placement: usize,
    pub in_focus: bool,
}

/// The board's outline in the image: its four outer corners (first row's ends, last row's
/// ends), when all four were found.
fn outline(board: &Board, c: &[Option<[f64; 2]>]) -> Option<[[f64; 2]; 4]> {
    let [cols, rows] = [
        board.inner_corners[0] as usize,
        board.inner_corners[1] as usize,
    ];
    let at = |col: usize, row: usize| c.get(row * cols + col).copied().flatten();
    Some([
        at(0, 0)?,
        at(cols - 1, 0)?,
        at(cols - 1, rows - 1)?,
        at(0, rows - 1)?,
    ])
}

/// ROS camera_calibration's measures of one board image (its `get_parameters`), in our words.
pub fn board_shape(
    board: &Board,
    sensor: &SensorGrid,
    corners: &[Option<[f64; 2]>],
) -> Option<BoardShape> {
    let q = outline(board, corners)?;
    let (w, h) = (f64::from(sensor.width_px), f64::from(sensor.height_px));
    // The shoelace area of the outline.
    let area = 0.5
        * (0..4)
            .map(|i| {
                let (a, b) = (q[i], q[(i + 1) % 4]);
                a[0] * b[1] - b[0] * a[1]
            })
            .sum::<f64>()
            .abs();
    let border = area.sqrt();
    let mean = |k: usize| {
        corners.iter().flatten().map(|p| p[k]).sum::<f64>()
            / corners.iter().flatten().count() as f64
    };
    let place = |m: f64, extent: f64| {
        if extent > border {
            ((m - border / 2.0) / (extent - border)).clamp(0.0, 1.0)
        } else {
            0.5
        }
    };
    let (a, b, c) = (q[0], q[1], q[2]);
    let (ab, cb) = ([a[0] - b[0], a[1] - b[1]], [c[0] - b[0], c[1] - b[1]]);
    let angle = (ab[0] * cb[1] - ab[1] * cb[0])
        .atan2(ab[0] * cb[0] + ab[1] * cb[1])
        .abs();
    let angle = (std::f64::consts::FRAC_PI_2 - angle).abs();
    Some(BoardShape {
        x: place(mean(0), w),
        y: place(mean(1), h),
        size: (area / (w * h)).sqrt().min(1.0),
        skew: (2.0 * angle).min(1.0),
    })
}

/// One of [`BoardShape`]'s measures.
type Measure = fn(&BoardShape) -> f64;

fn bar(values: impl Iterator<Item = f64>, goal: f64) -> Bar {
    let (min, max) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if min > max {
        return Bar {
            min: 0.0,
            max: 0.0,
            progress: 0.0,
        };
    }
    Bar {
        min,
        max,
        progress: ((max - min) / goal).min(1.0),
    }
}

/// The pictures for `views` of `board` on `sensor`, over the rig's `axes`.
pub fn coverage(board: &Board, sensor: &SensorGrid, axes: &[Axis], views: &[Seen]) -> Coverage {
    let mut grid = vec![vec![0u32; GRID[0]]; GRID[1]];
    let (w, h) = (f64::from(sensor.width_px), f64::from(sensor.height_px));
    for v in views {
        for [u, r] in v.corners_px.iter().flatten() {
            if (0.0..w).contains(u) && (0.0..h).contains(r) {
                let col = ((u / w) * GRID[0] as f64) as usize;
                let row = ((r / h) * GRID[1] as f64) as usize;
                grid[row.min(GRID[1] - 1)][col.min(GRID[0] - 1)] += 1;
            }
        }
    }
    let filled = grid.iter().flatten().filter(|&&n| n > 0).count();
    let shapes: Vec<BoardShape> = views
        .iter()
        .filter_map(|v| board_shape(board, sensor, v.corners_px))
        .collect();
    let mut placements: BTreeMap<usize, Vec<&Seen>> = BTreeMap::new();
    for v in views {
        placements.entry(v.placement).or_default().push(v);
    }
    let mut spread = BTreeMap::new();
    let mut hints = vec![];
    for &axis in axes {
        let reported = |v: &Seen| axis.to_external(v.axes.get(axis));
        let mut positions: Vec<f64> = views.iter().map(reported).collect();
        positions.sort_by(f64::total_cmp);
        positions.dedup_by(|a, b| (*a - *b).abs() < SAME_POSITION);
        let placements_moved = placements
            .values()
            .filter(|vs| {
                let first = reported(vs[0]);
                vs.iter()
                    .any(|v| (reported(v) - first).abs() >= SAME_POSITION)
            })
            .count();
        if !views.is_empty() && placements_moved == 0 {
            hints.push(format!(
                "{axis}: never moved while a board stood still, so its zero is held at 0 \
                 (capture a placement again with {axis} a few {} away)",
                if axis == Axis::SensorDistance {
                    "mm"
                } else {
                    "degrees"
                }
            ));
        }
        spread.insert(
            axis,
            AxisSpread {
                min: positions.first().copied().unwrap_or(0.0),
                max: positions.last().copied().unwrap_or(0.0),
                positions: positions.len(),
                placements_moved,
            },
        );
    }
    let in_focus = placements
        .values()
        .filter(|vs| vs.iter().any(|v| v.in_focus))
        .count();
    if placements.len() < 3 {
        hints.insert(
            0,
            format!(
                "{} placements of the board: 3 or more, turned differently, are needed (5 \
                 give the example's accuracy)",
                placements.len()
            ),
        );
    }
    if views.len() < 20 {
        hints.push(format!(
            "{} views: 20 or more at several axis positions determine every parameter",
            views.len()
        ));
    }
    if !placements.is_empty() && in_focus == 0 {
        hints.push(
            "no view at best focus (in_focus): corners alone give a long lens's \
             lens-to-sensor distance to about 0.1 mm; mark the sharpest frame of a focal \
             sweep over the board"
                .into(),
        );
    }
    let measures: [(&str, Measure); 4] = [
        ("x", |s| s.x),
        ("y", |s| s.y),
        ("size", |s| s.size),
        ("skew", |s| s.skew),
    ];
    let [x, y, size, skew] = [0, 1, 2, 3].map(|k| {
        let (name, f) = measures[k];
        let b = bar(shapes.iter().map(f), GOALS[k]);
        if !shapes.is_empty() && b.progress < 1.0 {
            hints.push(format!(
                "{name}: the boards' images spread {:.2} of the {:.2} wanted (move or turn \
                 the board to fill it)",
                b.max - b.min,
                GOALS[k]
            ));
        }
        b
    });
    Coverage {
        views: views.len(),
        placements: placements.len(),
        grid_filled: filled as f64 / (GRID[0] * GRID[1]) as f64,
        grid,
        x,
        y,
        size,
        skew,
        axes: spread,
        placements_in_focus: in_focus,
        hints,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn board() -> Board {
        Board {
            inner_corners: [3, 2],
            square_mm: 1.0,
        }
    }

    fn sensor() -> SensorGrid {
        SensorGrid {
            pixel_pitch_um: 5.0,
            width_px: 1000,
            height_px: 800,
            pivot_px: None,
        }
    }

    /// A 3 x 2 board image: a square of side `s` px at (u0, v0), optionally sheared.
    fn square(u0: f64, v0: f64, s: f64, shear: f64) -> Vec<Option<[f64; 2]>> {
        (0..2)
            .flat_map(|r| (0..3).map(move |c| (c, r)))
            .map(|(c, r)| {
                let (x, y) = (f64::from(c) * s / 2.0, f64::from(r) * s);
                Some([u0 + x + shear * y, v0 + y])
            })
            .collect()
    }

    #[test]
    fn a_centred_square_board_sits_mid_frame_unskewed() {
        let s = board_shape(&board(), &sensor(), &square(400.0, 300.0, 200.0, 0.0)).unwrap();
        // Its corners' mean is at (500, 400): mid-frame.
        assert!(
            (s.x - 0.5).abs() < 1e-12 && (s.y - 0.5).abs() < 1e-12,
            "{s:?}"
        );
        assert!((s.size - (200.0f64 * 200.0 / 800_000.0).sqrt()).abs() < 1e-12);
        assert!(s.skew < 1e-12);
        // Sheared by 30 deg: the outline's corner is 60 deg, skew 2 x 30 deg = 1.05 rad, capped.
        let t = board_shape(&board(), &sensor(), &square(400.0, 300.0, 200.0, 0.577)).unwrap();
        assert!(t.skew > 0.99, "{t:?}");
        let q = board_shape(&board(), &sensor(), &square(400.0, 300.0, 200.0, 0.1)).unwrap();
        assert!((q.skew - 2.0 * 0.1f64.atan()).abs() < 1e-9, "{q:?}");
        // A missing outer corner: no outline.
        let mut partial = square(400.0, 300.0, 200.0, 0.0);
        partial[5] = None;
        assert!(board_shape(&board(), &sensor(), &partial).is_none());
    }

    #[test]
    fn coverage_counts_cells_spread_and_what_is_missing() {
        let axes = [Axis::LensTilt, Axis::SensorDistance];
        let mut a = Pose::fronto_parallel(160.0);
        // Cells are 125 x 100 px: each board image inside one corner cell.
        let left = square(10.0, 10.0, 80.0, 0.0);
        let right = square(900.0, 710.0, 80.0, 0.0);
        let one = [Seen {
            axes: &a,
            corners_px: &left,
            placement: 0,
            in_focus: false,
        }];
        let c = coverage(&board(), &sensor(), &axes, &one);
        assert_eq!(c.grid[0][0], 6);
        assert_eq!(c.grid.iter().flatten().sum::<u32>(), 6);
        assert_eq!(c.axes[&Axis::LensTilt].placements_moved, 0);
        assert!(
            c.hints
                .iter()
                .any(|h| h.starts_with("lens_tilt: never moved")),
            "{:?}",
            c.hints
        );
        assert!(c.hints.iter().any(|h| h.contains("best focus")));
        assert!(c.x.progress == 0.0);
        let b = {
            a.lens_tilt = 2f64.to_radians();
            a
        };
        let base = Pose::fronto_parallel(160.0);
        let two = [
            Seen {
                axes: &base,
                corners_px: &left,
                placement: 0,
                in_focus: false,
            },
            Seen {
                axes: &b,
                corners_px: &right,
                placement: 0,
                in_focus: true,
            },
        ];
        let c = coverage(&board(), &sensor(), &axes, &two);
        assert_eq!(c.grid[0][0], 6);
        assert_eq!(c.grid[7][7], 6, "{:?}", c.grid);
        let tilt = &c.axes[&Axis::LensTilt];
        assert_eq!((tilt.positions, tilt.placements_moved), (2, 1));
        assert!((tilt.max - 2.0).abs() < 1e-9);
        assert!(
            !c.hints.iter().any(|h| h.starts_with("lens_tilt")),
            "{:?}",
            c.hints
        );
        assert!(c
            .hints
            .iter()
            .any(|h| h.starts_with("sensor_distance: never moved")));
        assert_eq!(c.placements_in_focus, 1);
        assert!(
            c.x.progress > 0.99 && c.y.progress > 0.99,
            "{:?} {:?}",
            c.x,
            c.y
        );
        assert!(c.size.progress == 0.0);
    }
}
