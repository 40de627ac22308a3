//! What to capture next: board placements and stage poses that make the rig observable
//! (OPTICS.md "Calibration"). Pure: the rig as the optics knows it now, the stage's pose and
//! limits, and the session's coverage in; a plan out.
//!
//! The board: one placement for each region of the sensor whose board image would cover cells
//! no corner has been seen in yet, those that add most first (of a
//! 3 x 3 set, the board's image at either edge of the frame or mid-way across and down, the
//! centre first; only the centre along a side the board's image nearly fills), its centre on the plane of
//! sharp focus at the axes where the stage stands, where the model's chief ray from that
//! region meets it, and turned off facing the camera by 25 deg about x or y in turn (the skew a
//! calibration learns the sensor's orientation from; seed 001 and ROS both ask for it).
//! The stage: for every placement the same five views, which together move each calibrated axis
//! while the board stands still (what makes its zero observable: the lens axes by a fifth of the
//! half field of view, so the board stays in frame; the sensor's by 4 deg and 0.5 mm), then a
//! focal search for the view at best focus (the lens-to-sensor distance).

use super::coverage::{Coverage, GRID};
use super::Board;
use crate::optics::{Axis, AxisLimits, Pose, RigOptics};
use nalgebra::{Rotation3, Vector2, Vector3};
use serde::Serialize;
use std::collections::BTreeMap;

/// Where to put the board next.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct PlannedPlacement {
    /// Where on the sensor the board's centre should image (px).
    pub image_px: [f64; 2],
    /// The board's centre ({C}, mm): on the plane of sharp focus at the stage's pose.
    pub center_mm: [f64; 3],
    /// The board's normal ({C}, unit), towards the camera.
    pub normal: [f64; 3],
}

/// What to do at a planned stage pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PlannedStep {
    /// `POST .../views` with the placement.
    Capture,
    /// `POST .../focus` with the placement, from this pose.
    Focus,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct PlannedPose {
    /// Axis positions (degrees, mm), inside the soft limits.
    pub pose: Pose,
    pub step: PlannedStep,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct CapturePlan {
    /// Board placements for the sensor regions not yet seen, the first the most wanted.
    pub placements: Vec<PlannedPlacement>,
    /// The stage poses to take each placement at, in order.
    pub poses: Vec<PlannedPose>,
}

/// Why there is no plan.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("the model refuses the stage's pose: it has no image there")]
    NoImaging,
    #[error("the stage's pose has no plane of sharp focus in front of the lens")]
    NoFocus,
}

/// Turns of the board off facing the camera, about {C}'s x or y (deg), in turn.
const TURNS: [(f64, f64); 4] = [(25.0, 0.0), (0.0, 25.0), (-25.0, 0.0), (0.0, -25.0)];

fn clamp(limits: &BTreeMap<Axis, AxisLimits>, axis: Axis, v: f64) -> f64 {
    match limits.get(&axis) {
        Some(l) => v.clamp(l.min.min(l.max), l.max.max(l.min)),
        None => v,
    }
}

/// The plan for `board` on the rig `rig` with the stage at `axes` (reported positions), inside `limits`
/// (degrees, mm), given what `coverage` has seen so far.
pub fn plan(
    rig: &RigOptics,
    board: &Board,
    axes: &Pose,
    limits: &BTreeMap<Axis, AxisLimits>,
    coverage: &Coverage,
) -> Result<CapturePlan, PlanError> {
    let im = rig.imaging_at(axes).ok_or(PlanError::NoImaging)?;
    let focus = im.plane_of_sharp_focus().ok_or(PlanError::NoFocus)?;
    let (w, h) = (
        f64::from(rig.sensor.width_px),
        f64::from(rig.sensor.height_px),
    );
    // The board's image at the frame's centre: half its width and height (px), with a margin.
    let (o, d) = im.chief_ray_from_sensor(&rig.sensor.px_to_mm(&Vector2::new(w / 2.0, h / 2.0)));
    let middle = focus.intersect_ray(&o, &d).ok_or(PlanError::NoFocus)?;
    let scale = 1.1 * im.transverse_magnification(&middle).abs() / rig.sensor.pitch_mm();
    let half = [
        f64::from(board.inner_corners[0] + 1) * board.square_mm / 2.0 * scale,
        f64::from(board.inner_corners[1] + 1) * board.square_mm / 2.0 * scale,
    ];
    // Where the image's centre may go along one side: the room the board leaves, at 0, 1/2 and
    // 1 of it (only the middle when it leaves under a fifth of the side).
    let places = |extent: f64, half: f64| -> Vec<f64> {
        if extent - 2.0 * half > 0.2 * extent {
            vec![half, extent / 2.0, extent - half]
        } else {
            vec![extent / 2.0]
        }
    };
    let mut regions = vec![[w / 2.0, h / 2.0]];
    for y in places(h, half[1]) {
        for x in places(w, half[0]) {
            if [x, y] != [w / 2.0, h / 2.0] {
                regions.push([x, y]);
            }
        }
    }
    // What a board there would add: the grid cells its image covers that no corner has been
    // seen in.
    let unseen = |[x, y]: [f64; 2]| {
        let cell =
            |v: f64, extent: f64, n: usize| ((v / extent * n as f64).max(0.0) as usize).min(n - 1);
        let (c0, c1) = (cell(x - half[0], w, GRID[0]), cell(x + half[0], w, GRID[0]));
        let (r0, r1) = (cell(y - half[1], h, GRID[1]), cell(y + half[1], h, GRID[1]));
        (r0..=r1)
            .flat_map(|r| (c0..=c1).map(move |c| (r, c)))
            .filter(|&(r, c)| coverage.grid.get(r).and_then(|row| row.get(c)) == Some(&0))
            .count()
    };
    // The regions that add most first (the centre first among equals: the sort is stable).
    let mut regions: Vec<([f64; 2], usize)> = regions.into_iter().map(|f| (f, unseen(f))).collect();
    regions.retain(|(_, n)| *n > 0);
    regions.sort_by_key(|r| std::cmp::Reverse(r.1));
    let mut placements = vec![];
    for (f, _) in regions {
        let px = Vector2::new(f[0], f[1]);
        let (origin, dir) = im.chief_ray_from_sensor(&rig.sensor.px_to_mm(&px));
        let Some(center) = focus.intersect_ray(&origin, &dir) else {
            continue;
        };
        if (center - origin).dot(&dir) <= 0.0 {
            continue;
        }
        let (ax, ay) = TURNS[placements.len() % TURNS.len()];
        let turn = Rotation3::from_euler_angles(ax.to_radians(), ay.to_radians(), 0.0);
        // Facing the camera: back along the chief ray, then turned.
        let normal: Vector3<f64> = turn * -dir;
        placements.push(PlannedPlacement {
            image_px: [px.x, px.y],
            center_mm: [center.x, center.y, center.z],
            normal: [normal.x, normal.y, normal.z],
        });
    }
    // The lens axes by a fifth of the half field of view (the board stays in frame).
    let half_field =
        (rig.sensor.half_diagonal_mm() / axes.sensor_distance_mm.abs().max(1.0)).atan();
    let lens_step = 0.2 * half_field;
    let sensor_step = 4f64.to_radians();
    let at = |changes: &[(Axis, f64)]| {
        let mut p = *axes;
        for &(axis, delta) in changes {
            let moved = axis.to_external(p.get(axis) + delta);
            p.set(axis, axis.to_internal(clamp(limits, axis, moved)));
        }
        p
    };
    let capture = |pose| PlannedPose {
        pose,
        step: PlannedStep::Capture,
    };
    let poses = vec![
        capture(*axes),
        capture(at(&[
            (Axis::LensTilt, lens_step),
            (Axis::SensorTilt, sensor_step),
        ])),
        capture(at(&[
            (Axis::LensSwing, lens_step),
            (Axis::SensorSwing, sensor_step),
        ])),
        capture(at(&[
            (Axis::LensTilt, -lens_step),
            (Axis::LensSwing, -lens_step),
            (Axis::SensorTilt, -sensor_step),
            (Axis::SensorDistance, 0.5),
        ])),
        capture(at(&[
            (Axis::SensorSwing, -sensor_step),
            (Axis::SensorDistance, -0.5),
        ])),
        PlannedPose {
            pose: *axes,
            step: PlannedStep::Focus,
        },
    ];
    Ok(CapturePlan { placements, poses })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::coverage::coverage;
    use crate::optics::{Lens, RigGeometry, SensorGrid};

    fn rig() -> RigOptics {
        RigOptics {
            lens: Lens {
                focal_length_mm: 150.0,
                f_number: 4.0,
                entrance_pupil_mm: -5.0,
                exit_pupil_mm: 20.0,
                pupil_magnification: 0.85,
            },
            sensor: SensorGrid {
                pixel_pitch_um: 3.45,
                width_px: 1280,
                height_px: 1024,
                pivot_px: None,
            },
            geometry: RigGeometry::nominal(),
        }
    }

    #[test]
    fn the_plan_puts_boards_where_the_model_images_them_and_moves_every_axis() {
        let rig = rig();
        let axes = Pose::fronto_parallel(160.0);
        let board = Board {
            inner_corners: [9, 7],
            square_mm: 3.0,
        };
        let limits: BTreeMap<Axis, AxisLimits> = [
            (
                Axis::LensTilt,
                AxisLimits {
                    min: -15.0,
                    max: 15.0,
                },
            ),
            (
                Axis::SensorDistance,
                AxisLimits {
                    min: 140.0,
                    max: 160.2,
                },
            ),
        ]
        .into();
        let empty = coverage(&board, &rig.sensor, &Axis::ALL, &[]);
        let p = plan(&rig, &board, &axes, &limits, &empty).unwrap();
        assert_eq!(p.placements.len(), 9);
        let im = rig.imaging_at(&axes).unwrap();
        let focus = im.plane_of_sharp_focus().unwrap();
        for q in &p.placements {
            // Each centre is sharp, and images where it was planned (the model's own inverse).
            let c = Vector3::from(q.center_mm);
            assert!(focus.signed_distance(&c).abs() < 1e-6, "{q:?}");
            let at = rig.sensor.mm_to_px(&im.chief_ray_image(&c).unwrap());
            assert!((at.x - q.image_px[0]).abs() < 1e-6 && (at.y - q.image_px[1]).abs() < 1e-6);
            // Facing the camera, turned 25 deg off its line of sight.
            let to_lens = (im.entrance_pupil() - c).normalize();
            let n = Vector3::from(q.normal);
            assert!(
                (n.dot(&to_lens).acos().to_degrees() - 25.0).abs() < 1.0,
                "{q:?}"
            );
        }
        assert_eq!(p.placements[0].image_px, [640.0, 512.0]);
        // Every axis moves from the first pose in some view; limits hold (the distance's +0.5
        // is clamped at 160.2).
        for axis in Axis::ALL {
            assert!(
                p.poses
                    .iter()
                    .any(|v| (v.pose.get(axis) - axes.get(axis)).abs() > 1e-9),
                "{axis}"
            );
        }
        assert!(p
            .poses
            .iter()
            .all(|v| v.pose.sensor_distance_mm <= 160.2 + 1e-12));
        assert_eq!(p.poses.last().map(|v| v.step), Some(PlannedStep::Focus));
        // Corners seen everywhere but in the top-left cell: only the board at the top left adds
        // anything.
        let corners: Vec<Option<[f64; 2]>> = (1..64)
            .map(|k| Some([(k % 8) as f64 * 160.0 + 80.0, (k / 8) as f64 * 128.0 + 64.0]))
            .collect();
        let seen = [crate::calibration::coverage::Seen {
            axes: &axes,
            corners_px: &corners,
            placement: 0,
            in_focus: false,
        }];
        let once = coverage(&board, &rig.sensor, &Axis::ALL, &seen);
        assert_eq!(once.grid_filled, 63.0 / 64.0);
        let p = plan(&rig, &board, &axes, &limits, &once).unwrap();
        assert_eq!(p.placements.len(), 1, "{:?}", p.placements);
        let [u, v] = p.placements[0].image_px;
        assert!(u < 640.0 && v < 512.0, "{u} {v}");
    }
}
