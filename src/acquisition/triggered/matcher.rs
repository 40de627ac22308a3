//! Pairing a triggered run's pulses with the camera's frames, by time (pure: no IO, no clock).
//!
//! The camera stamps each frame with its own clock, the device each pulse with its own, so a
//! frame belongs to the pulse it falls on once the two clocks' offset is known, within
//! [`MATCH_TOLERANCE`], the offset following each match (a slow drift between the clocks). A
//! pulse no frame falls on fails its frame (a trigger the camera missed, a frame it dropped);
//! a frame no pulse explains is refused; neither ever lends its pose to another frame.
//!
//! The offset. The run's first step is a clock step: no axis, one pulse where the stage
//! stands, then the sweep's first move (PROTOCOL.md section 5a). Its frame gives the offset;
//! but a camera that missed that pulse would make the sweep's first frame look like the
//! clock's, and with the sweep's evenly spaced pulses every later frame would then fall one
//! pulse late. So the clock's frame is taken as such only when the next frame's distance from
//! it (camera clock) is the clock pulse's distance from one of the next pulses (device clock)
//! and no distance between two of the sweep's own pulses: the clock step's gap (its dwell, the
//! first move and a settle) is unlike the sweep's gaps, and [`clock_gap_is_distinct`] checks,
//! before the run, that it is for this plan. Otherwise no frame of the run is labelled and
//! every one is taken again in software (never mislabelled).

use crate::hardware::camera::Frame;
use crate::hardware::stage::TriggerFired;
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

/// How far a frame's exposure start may lie from its pulse, once the clocks' offset is known:
/// the stage's step loop and the camera's timestamping, with room for drift between matches.
pub const MATCH_TOLERANCE: Duration = Duration::from_millis(3);

/// How many of the sweep's pulses after the clock's the frame after the clock's may fall on
/// (the ones before it missed).
pub const CLOCK_LOOKAHEAD: usize = 3;

/// How far apart (s) the clock pulse's distances must lie from every distance between the
/// sweep's own pulses, as planned: twice the match tolerance (both frames' stamps) and a
/// millisecond for the plan's error (the step loop, the profiles).
const DISTINCT_MARGIN_S: f64 = 2.0 * 0.003 + 0.001;

/// Whether the clock step's gap tells its frame from the sweep's: `gaps_s[k]` is the planned
/// time (s) from pulse k to pulse k + 1, pulse 0 the clock's. Every distance from the clock
/// pulse to one of the next [`CLOCK_LOOKAHEAD`] pulses must differ by more than the margin
/// from every distance between two of the sweep's own pulses.
pub fn clock_gap_is_distinct(gaps_s: &[f64]) -> bool {
    let Some((_, rest)) = gaps_s.split_first() else {
        return false;
    };
    if rest.is_empty() {
        // One frame: nothing comes after its frame to confirm the clock's.
        return false;
    }
    let mut from_clock = 0.0;
    for gap in gaps_s.iter().take(CLOCK_LOOKAHEAD) {
        from_clock += gap;
        // Any span: a camera that missed the clock pulse may have missed more after it.
        for a in 0..rest.len() {
            let mut span = 0.0;
            for g in &rest[a..] {
                span += g;
                if (span - from_clock).abs() <= DISTINCT_MARGIN_S {
                    return false;
                }
                if span > from_clock + DISTINCT_MARGIN_S {
                    break;
                }
            }
        }
    }
    true
}

/// What the matcher made of what it holds.
pub enum Paired {
    /// A frame and its pulse, with when (host ms) the pulse was reported.
    Frame(TriggerFired, u64, Arc<Frame>),
    /// A pulse no frame fell on.
    Missed(TriggerFired),
    /// A frame no pulse explains.
    Unexplained(Arc<Frame>),
    /// The clock step's pulse and its frame: the clocks' offset is known from here on.
    Clock(TriggerFired, u64),
    /// A frame of a run whose clock frame could not be told: not labelled, not stored.
    Unlabelled(Arc<Frame>),
}

/// Whether the clocks' offset is known.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Sync {
    /// Camera clock minus device clock (us), from the last match.
    Known(f64),
    /// Waiting for the clock step's frame and the one after it.
    Waiting,
    /// The clock step's frame could not be told: every pulse is missed, every frame unlabelled.
    Lost,
}

/// The stage's pulses and the camera's frames, paired by time.
pub struct Matcher {
    sync: Sync,
    pulses: VecDeque<(TriggerFired, u64)>,
    frames: VecDeque<Arc<Frame>>,
}

impl Matcher {
    /// Pairs from the start with a known offset (us, camera clock minus device clock).
    pub fn with_offset(offset_us: f64) -> Matcher {
        Matcher {
            sync: Sync::Known(offset_us),
            pulses: VecDeque::new(),
            frames: VecDeque::new(),
        }
    }

    /// Finds the offset from the run's first pulse, a clock step's, and its frame.
    pub fn with_clock_step() -> Matcher {
        Matcher {
            sync: Sync::Waiting,
            ..Matcher::with_offset(0.0)
        }
    }

    pub fn push_pulse(&mut self, pulse: TriggerFired, reported_ms: u64) {
        self.pulses.push_back((pulse, reported_ms));
    }

    pub fn push_frame(&mut self, frame: Arc<Frame>) {
        self.frames.push_back(frame);
    }

    /// The clocks' offset as the last match left it (us, camera clock minus device clock),
    /// once known.
    pub fn offset_us(&self) -> Option<f64> {
        match self.sync {
            Sync::Known(o) => Some(o),
            Sync::Waiting | Sync::Lost => None,
        }
    }

    /// A clock step's pulse is waiting for its frame and no frame has come at all.
    pub fn no_frame_yet(&self) -> bool {
        self.sync == Sync::Waiting && self.frames.is_empty()
    }

    /// Pulses not yet paired.
    pub fn pulses_pending(&self) -> bool {
        !self.pulses.is_empty()
    }

    /// Empties the matcher at the run's end: the pulses no frame came for are missed (the
    /// clock step's is no frame's), the frames left are unexplained, or unlabelled when the
    /// clock's frame was never told.
    pub fn finish(&mut self, out: &mut Vec<Paired>) {
        for (p, _) in self.pulses.drain(..) {
            if !(p.step == 0 && self.sync == Sync::Waiting) {
                out.push(Paired::Missed(p));
            }
        }
        let synced = matches!(self.sync, Sync::Known(_));
        out.extend(self.frames.drain(..).map(|f| match synced {
            true => Paired::Unexplained(f),
            false => Paired::Unlabelled(f),
        }));
    }

    /// Pairs what can be paired now; `run_over`: every pulse of the run has been reported.
    pub fn pair(&mut self, run_over: bool, out: &mut Vec<Paired>) {
        if self.sync == Sync::Waiting {
            self.sync = self.find_clock(run_over);
            if let Sync::Known(_) = self.sync {
                let (p, at) = self.pulses.pop_front().expect("the clock's pulse");
                self.frames.pop_front();
                out.push(Paired::Clock(p, at));
            }
        }
        let offset_us = match self.sync {
            Sync::Known(o) => o,
            Sync::Waiting => return,
            Sync::Lost => {
                for (p, _) in self.pulses.drain(..) {
                    if p.step > 0 {
                        out.push(Paired::Missed(p));
                    }
                }
                out.extend(self.frames.drain(..).map(Paired::Unlabelled));
                return;
            }
        };
        let tol = MATCH_TOLERANCE.as_micros() as f64;
        let mut offset_us = offset_us;
        while let (Some((p, _)), Some(f)) = (self.pulses.front(), self.frames.front()) {
            let camera_us = f.camera_timestamp_ns as f64 / 1e3;
            let d = camera_us - (p.device_time_us as f64 + offset_us);
            if d.abs() <= tol {
                offset_us = camera_us - p.device_time_us as f64;
                let (p, at) = self.pulses.pop_front().expect("a pulse");
                let f = self.frames.pop_front().expect("a frame");
                out.push(Paired::Frame(p, at, f));
            } else if d > tol {
                let (p, _) = self.pulses.pop_front().expect("a pulse");
                out.push(Paired::Missed(p));
            } else {
                let f = self.frames.pop_front().expect("a frame");
                out.push(Paired::Unexplained(f));
            }
        }
        self.sync = Sync::Known(offset_us);
    }

    /// Tells the clock's frame, when the first two frames and enough pulses are in.
    fn find_clock(&self, run_over: bool) -> Sync {
        let tol = MATCH_TOLERANCE.as_micros() as f64;
        let (Some(f0), Some(f1)) = (self.frames.front(), self.frames.get(1)) else {
            // A frame still to come, or never (then [`Matcher::finish`] says so).
            return Sync::Waiting;
        };
        let time = |k: usize| self.pulses.get(k).map(|(p, _)| p.device_time_us as f64);
        let Some(clock) = time(0) else {
            return Sync::Waiting;
        };
        let d = (f1.camera_timestamp_ns as f64 - f0.camera_timestamp_ns as f64) / 1e3;
        // The frame after the clock's falls on one of the next pulses...
        let on_clock = (1..=CLOCK_LOOKAHEAD)
            .filter_map(time)
            .any(|t| (d - (t - clock)).abs() <= tol);
        if !on_clock {
            let all_in = self.pulses.len() > CLOCK_LOOKAHEAD || run_over;
            return if all_in { Sync::Lost } else { Sync::Waiting };
        }
        // ... and on no distance between two of the sweep's own pulses reported so far (the
        // plan's check covers those still to come).
        let sweep: Vec<f64> = (1..self.pulses.len()).filter_map(time).collect();
        for (a, ta) in sweep.iter().enumerate() {
            for tc in &sweep[a + 1..] {
                if (d - (tc - ta)).abs() <= tol {
                    return Sync::Lost;
                }
                if tc - ta > d + tol {
                    break;
                }
            }
        }
        Sync::Known(f0.camera_timestamp_ns as f64 / 1e3 - clock)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hardware::camera::FrameImage;

    fn pulse(step: usize, device_time_us: u64) -> TriggerFired {
        TriggerFired {
            step,
            device_time_us,
            pulse: step as u8,
            measured: Vec::new(),
        }
    }

    /// A frame exposed at `device_us` on a camera whose clock runs 5 s ahead of the device's.
    fn frame(sequence: u64, device_us: u64) -> Arc<Frame> {
        Arc::new(Frame {
            sequence,
            camera_timestamp_ns: (device_us + 5_000_000) * 1000,
            host_time_ms: 0,
            exposure_us: 10_000.0,
            gain_db: 0.0,
            readout_us: None,
            image: FrameImage::Mono8(image::GrayImage::new(1, 1)),
        })
    }

    /// The clock pulse at 5 ms, the sweep's pulses 15.5 ms after it and every 105 ms on.
    fn pulses(n: usize) -> Vec<TriggerFired> {
        let mut t = 5_000;
        (0..=n)
            .map(|k| {
                let p = pulse(k, t);
                t += if k == 0 { 15_500 } else { 105_000 };
                p
            })
            .collect()
    }

    /// Feeds every pulse, then the frames of the pulses `exposed` (by run step), and returns
    /// the run steps the frames were labelled with (`None`: unlabelled) and the missed steps.
    fn run(n: usize, exposed: &[usize]) -> (Vec<Option<usize>>, Vec<usize>) {
        let ps = pulses(n);
        let mut m = Matcher::with_clock_step();
        let mut out = Vec::new();
        for p in &ps {
            m.push_pulse(p.clone(), 0);
        }
        for (seq, &k) in exposed.iter().enumerate() {
            m.push_frame(frame(seq as u64, ps[k].device_time_us + 40));
            m.pair(false, &mut out);
        }
        m.pair(true, &mut out);
        m.finish(&mut out);
        let mut labels = Vec::new();
        let mut missed = Vec::new();
        for p in out {
            match p {
                Paired::Frame(p, _, _) => labels.push(Some(p.step)),
                Paired::Unlabelled(_) => labels.push(None),
                Paired::Missed(p) => missed.push(p.step),
                Paired::Clock(p, _) => assert_eq!(p.step, 0),
                Paired::Unexplained(f) => panic!("frame {} unexplained", f.sequence),
            }
        }
        (labels, missed)
    }

    #[test]
    fn every_frame_is_labelled_with_its_own_pulse() {
        let (labels, missed) = run(10, &(0..=10).collect::<Vec<_>>());
        assert_eq!(labels, (1..=10).map(Some).collect::<Vec<_>>());
        assert!(missed.is_empty());
    }

    #[test]
    fn a_frame_missed_after_the_clock_fails_only_itself() {
        let exposed: Vec<usize> = (0..=10).filter(|&k| k != 1 && k != 6).collect();
        let (labels, missed) = run(10, &exposed);
        assert_eq!(
            labels,
            [2, 3, 4, 5, 7, 8, 9, 10].map(Some).to_vec(),
            "{missed:?}"
        );
        assert_eq!(missed, vec![1, 6]);
    }

    /// The camera missed the clock's pulse: its first frame is the sweep's first, which by
    /// order alone would be taken for the clock's and every frame after labelled one late.
    #[test]
    fn a_missed_clock_pulse_labels_no_frame_rather_than_every_frame_wrong() {
        let (labels, missed) = run(10, &(1..=10).collect::<Vec<_>>());
        assert_eq!(labels, vec![None; 10]);
        assert_eq!(missed, (1..=10).collect::<Vec<_>>());
    }

    /// Steps the same distance apart as the clock step's gap: the plan's check refuses the
    /// clock step, and at run time the frames are not labelled either.
    #[test]
    fn a_clock_gap_like_the_sweeps_is_refused() {
        assert!(clock_gap_is_distinct(&[0.0155, 0.105, 0.105, 0.105]));
        assert!(!clock_gap_is_distinct(&[0.105, 0.105, 0.105, 0.105]));
        // Within the margin of two of the sweep's gaps (0.2105 against 0.21).
        assert!(!clock_gap_is_distinct(&[0.1055, 0.105, 0.105, 0.105]));
        // A first move as long as five of the sweep's steps (a camera that missed the clock
        // pulse and the four after it would see the clock's distance between its frames).
        let mut five = vec![0.5255];
        five.extend([0.105; 8]);
        assert!(!clock_gap_is_distinct(&five));
        five[0] = 0.5655;
        assert!(clock_gap_is_distinct(&five));
        assert!(!clock_gap_is_distinct(&[0.0155]));
        assert!(clock_gap_is_distinct(&[0.0155, 0.105]));
        let mut m = Matcher::with_clock_step();
        let mut out = Vec::new();
        for (k, t) in [0u64, 105_000, 210_000, 315_000, 420_000]
            .iter()
            .enumerate()
        {
            m.push_pulse(pulse(k, *t), 0);
        }
        // The camera missed the clock pulse; its frames are 105 ms apart, as the clock's
        // distance to the next pulse is.
        m.push_frame(frame(0, 105_040));
        m.push_frame(frame(1, 210_040));
        m.pair(true, &mut out);
        assert!(out
            .iter()
            .all(|p| matches!(p, Paired::Unlabelled(_) | Paired::Missed(_))));
    }

    #[test]
    fn the_clock_waits_for_the_frame_after_it() {
        let ps = pulses(3);
        let mut m = Matcher::with_clock_step();
        let mut out = Vec::new();
        m.push_pulse(ps[0].clone(), 0);
        m.push_frame(frame(0, ps[0].device_time_us + 40));
        m.pair(false, &mut out);
        assert!(out.is_empty() && !m.no_frame_yet());
        m.push_pulse(ps[1].clone(), 0);
        m.push_frame(frame(1, ps[1].device_time_us + 40));
        m.pair(false, &mut out);
        assert!(matches!(out[0], Paired::Clock(..)));
        assert!(matches!(out[1], Paired::Frame(ref p, _, _) if p.step == 1));
    }
}
