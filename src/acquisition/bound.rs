//! The physical bound a sweep is measured against: the least time its frames could take by
//! physics alone, written into its manifest beside the time it took.
//!
//! Each frame's move runs its axes together on their trapezoidal profiles (the slowest axis
//! sets the time, `AxisConfig::move_time_s`), from the previous frame's setpoints (the first
//! from where the stage stood when the sweep began); the slowest moved axis then settles; then
//! the exposure. The readout counts for every frame in software (the next move waits for the
//! frame) and on a rolling shutter (the pose is held through it); on a triggered global
//! shutter only the last frame's (the others overlap the next move).

use crate::hardware::stage::AxisConfig;
use crate::optics::Axis;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A sweep's bound, its parts, and how far over it the sweep ran.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepBound {
    /// Sum of the frames' moves (s).
    pub moves_s: f64,
    /// Sum of the settles after them (s).
    pub settles_s: f64,
    /// Sum of the exposures (s).
    pub exposures_s: f64,
    /// The readouts that cannot overlap a move (s).
    pub readouts_s: f64,
    /// Their sum: the least time the sweep could take (s).
    pub bound_s: f64,
    /// What it took, from its creation to its end (s).
    pub took_s: f64,
    /// `took_s / bound_s - 1`.
    pub over_bound: f64,
}

/// One frame as the bound sees it: its setpoints, exposure and readout (us).
pub struct BoundFrame<'a> {
    pub setpoints: &'a BTreeMap<Axis, f64>,
    pub exposure_us: f64,
    pub readout_us: f64,
}

/// The bound of `frames` taken in order from `start`; `readout_hidden`: a triggered run on a
/// global shutter. `None` for no frames.
pub fn physical_bound(
    start: &BTreeMap<Axis, f64>,
    frames: &[BoundFrame],
    axes: &[AxisConfig],
    readout_hidden: bool,
    took_s: f64,
) -> Option<SweepBound> {
    let last = frames.len().checked_sub(1)?;
    let moves = frame_moves(
        start,
        frames
            .iter()
            .map(|f| f.setpoints.iter().map(|(a, v)| (*a, *v))),
        axes,
    );
    let (mut moves_s, mut settles_s, mut exposures_s, mut readouts_s) = (0.0, 0.0, 0.0, 0.0);
    for (k, (f, (move_s, settle_ms))) in frames.iter().zip(moves).enumerate() {
        moves_s += move_s;
        settles_s += settle_ms as f64 * 1e-3;
        exposures_s += f.exposure_us * 1e-6;
        if !readout_hidden || k == last {
            readouts_s += f.readout_us * 1e-6;
        }
    }
    let bound_s = moves_s + settles_s + exposures_s + readouts_s;
    Some(SweepBound {
        moves_s,
        settles_s,
        exposures_s,
        readouts_s,
        bound_s,
        took_s,
        over_bound: if bound_s > 0.0 {
            took_s / bound_s - 1.0
        } else {
            0.0
        },
    })
}

/// Each frame's move, taken in order from `start`: its axes together on their trapezoidal
/// profiles from the previous frame's setpoints, the slowest setting the time (s), and the
/// settle of the slowest-settling axis it moved (ms; 0 when nothing moved, to the step).
pub fn frame_moves<F>(
    start: &BTreeMap<Axis, f64>,
    frames: impl IntoIterator<Item = F>,
    axes: &[AxisConfig],
) -> Vec<(f64, u64)>
where
    F: IntoIterator<Item = (Axis, f64)>,
{
    let mut at = start.clone();
    frames
        .into_iter()
        .map(|setpoints| {
            let mut slowest = 0.0f64;
            let mut settle_ms = 0u64;
            for (axis, target) in setpoints {
                let from = at.insert(axis, target);
                let Some(config) = axes.iter().find(|c| c.axis == axis) else {
                    continue;
                };
                let distance = from.map_or(0.0, |from| target - from);
                // The device moves whole steps: a target on the step the axis stands on
                // moves nothing, and needs no settle.
                let moved =
                    from.is_some_and(|from| config.to_steps(from) != config.to_steps(target));
                if moved {
                    slowest = slowest.max(config.move_time_s(distance));
                    settle_ms = settle_ms.max(config.settle_ms);
                }
            }
            (slowest, settle_ms)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis(axis: Axis, settle_ms: u64) -> AxisConfig {
        AxisConfig {
            axis,
            firmware_axis: 0,
            steps_per_unit: 1000.0,
            home_position: 0.0,
            soft_min: 0.0,
            soft_max: 100.0,
            max_velocity: 10.0,
            max_accel: 100.0,
            settle_ms,
        }
    }

    /// Two frames 2 mm apart on one axis, then a frame that also turns a slower-settling axis:
    /// the moves take the slowest axis's profile, the settles the slowest moved axis's, and the
    /// readout hides under the moves only when triggered on a global shutter (but the last).
    #[test]
    fn the_bound_adds_the_slowest_move_settle_exposure_and_the_readouts_that_show() {
        let axes = [axis(Axis::SensorDistance, 5), axis(Axis::LensTilt, 20)];
        let start = BTreeMap::from([(Axis::SensorDistance, 150.0), (Axis::LensTilt, 0.0)]);
        let poses = [
            BTreeMap::from([(Axis::SensorDistance, 150.0)]),
            BTreeMap::from([(Axis::SensorDistance, 152.0)]),
            BTreeMap::from([(Axis::SensorDistance, 153.0), (Axis::LensTilt, 4.0)]),
        ];
        let frames: Vec<BoundFrame> = poses
            .iter()
            .map(|p| BoundFrame {
                setpoints: p,
                exposure_us: 10_000.0,
                readout_us: 8_000.0,
            })
            .collect();
        let software = physical_bound(&start, &frames, &axes, false, 1.0).expect("frames");
        // 2 mm at 10 mm/s, 100 mm/s^2: 0.1 s accelerating to 10 mm/s, 1 mm ramps, 1 mm at
        // speed: 0.3 s. 4 units: 0.5 s (slower than the 1 mm, 0.2 s).
        let m = axes[0].move_time_s(2.0) + axes[1].move_time_s(4.0);
        assert!((m - 0.8).abs() < 1e-9, "{m}");
        assert!((software.moves_s - 0.8).abs() < 1e-9, "{software:?}");
        assert!((software.settles_s - 0.025).abs() < 1e-12, "{software:?}");
        assert!((software.exposures_s - 0.03).abs() < 1e-12);
        assert!((software.readouts_s - 0.024).abs() < 1e-12);
        assert!((software.bound_s - 0.879).abs() < 1e-9);
        assert!((software.over_bound - (1.0 / 0.879 - 1.0)).abs() < 1e-9);
        let triggered = physical_bound(&start, &frames, &axes, true, 1.0).expect("frames");
        assert!(
            (triggered.readouts_s - 0.008).abs() < 1e-12,
            "{triggered:?}"
        );
        assert!(physical_bound(&start, &[], &axes, true, 1.0).is_none());
    }
}
