//! A triggered run's timing (PROTOCOL.md 5a's settle, dwell and pulse), from the camera's
//! exposure, its shutter and the plan's moves: pure, beside the run loop that uses it.

use crate::hardware::camera::TriggerInput;
use crate::hardware::stage::TriggerTiming;
use std::time::Duration;

/// Held after the exposure (or the readout) beyond what the camera needs: the next move must
/// not start inside the exposure. The device times the dwell from its own edge, and its step
/// loop can only start the move later, never sooner; what the margin covers is the camera's
/// side, the delay from the edge to the exposure's start (a few to some tens of us on
/// industrial global-shutter sensors, a trigger delay if one is set). Each frame of a sweep
/// pays it once: 0.5 ms, the first choice, was 0.5 % of a 20-frame tilt sweep.
const DWELL_MARGIN: Duration = Duration::from_micros(200);

/// The trigger pulse's width.
const PULSE: Duration = Duration::from_micros(100);

/// A triggered run's timing and the time (s) from each pulse to the next step's, the first
/// from the run's clock step (`moves` from [`crate::acquisition::bound::frame_moves`]). The device settles
/// a step from its axes' last motion, so one that moves nothing fires once the dwell before it
/// is over (PROTOCOL.md 5a); it holds the pose through the exposure after each edge (and
/// through the readout on a rolling shutter).
///
/// The camera sets a floor under the time between two pulses too: a global shutter exposes
/// the next frame while it reads the last one out, but not before that exposure has ended nor
/// so early that it would end before the readout; a rolling shutter, neither until its last
/// row is read. Where a step that moves little would come sooner, the dwell grows by the
/// shortfall (every step's: the device has one dwell), so no pulse finds the camera busy.
pub(super) fn trigger_timing(
    settle: Duration,
    input: &TriggerInput,
    exposure_us: f64,
    moves: &[(f64, u64)],
) -> (TriggerTiming, Vec<f64>) {
    let exposure_s = exposure_us * 1e-6;
    let readout_s = input.readout_us * 1e-6;
    let (hold_s, period_s) = match input.global_shutter {
        true => (exposure_s, exposure_s.max(readout_s)),
        false => (exposure_s + readout_s, exposure_s + readout_s),
    };
    let margin_s = DWELL_MARGIN.as_secs_f64();
    let mut dwell_s = hold_s + margin_s;
    let mut gaps: Vec<f64> = moves
        .iter()
        .map(|&(move_s, settle_ms)| {
            let settle_s = match move_s > 0.0 || settle_ms > 0 {
                true => settle.as_secs_f64(),
                false => 0.0,
            };
            dwell_s + move_s + settle_s
        })
        .collect();
    let shortfall = period_s + margin_s - gaps.iter().copied().fold(f64::INFINITY, f64::min);
    if shortfall > 0.0 {
        dwell_s += shortfall;
        gaps.iter_mut().for_each(|g| *g += shortfall);
    }
    let timing = TriggerTiming {
        settle,
        dwell: Duration::from_secs_f64(dwell_s),
        pulse: PULSE,
    };
    (timing, gaps)
}

#[cfg(test)]
mod timing_tests {
    use super::*;

    /// Steps that move hold the pose through the exposure only; a step that moves nothing
    /// comes one dwell after the last pulse, so where the camera's readout is longer than
    /// that the dwell grows until no pulse comes before the camera can take it.
    #[test]
    fn the_dwell_holds_the_exposure_and_no_pulse_comes_before_the_camera_is_ready() {
        let global = TriggerInput {
            global_shutter: true,
            readout_us: 8_000.0,
        };
        let moving = [(0.1, 5), (0.1, 5)];
        let (t, gaps) = trigger_timing(Duration::from_millis(5), &global, 10_000.0, &moving);
        assert_eq!(t.dwell, Duration::from_micros(10_200));
        assert!((gaps[0] - (0.0102 + 0.1 + 0.005)).abs() < 1e-9, "{gaps:?}");
        // A first frame where the stage stands: 10.2 ms after the clock's pulse, after the
        // camera's 10 ms exposure (its 8 ms readout overlaps the next).
        let still_first = [(0.0, 0), (0.1, 5)];
        let (t, gaps) = trigger_timing(Duration::from_millis(5), &global, 10_000.0, &still_first);
        assert_eq!(t.dwell, Duration::from_micros(10_200));
        assert!((gaps[0] - 0.0102).abs() < 1e-9, "{gaps:?}");
        // A 2 ms exposure: the dwell would be 2.2 ms, under the 8 ms readout: it grows to 8.2.
        let (t, gaps) = trigger_timing(Duration::from_millis(5), &global, 2_000.0, &still_first);
        assert_eq!(t.dwell, Duration::from_micros(8_200));
        assert!(gaps.iter().all(|g| *g >= 0.0082 - 1e-9), "{gaps:?}");
        // ... but not while every step moves long enough.
        let (t, _) = trigger_timing(Duration::from_millis(5), &global, 2_000.0, &moving);
        assert_eq!(t.dwell, Duration::from_micros(2_200));
        // A rolling shutter holds the pose through the readout as well.
        let rolling = TriggerInput {
            global_shutter: false,
            readout_us: 8_000.0,
        };
        let (t, _) = trigger_timing(Duration::from_millis(5), &rolling, 2_000.0, &still_first);
        assert_eq!(t.dwell, Duration::from_micros(10_200));
    }
}
