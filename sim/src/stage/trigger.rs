//! The stage's trigger output and its queue of steps (PROTOCOL.md section 5a): the firmware
//! moves through the queued steps by itself and pulses the line when each has settled, so no
//! round trip to the host sits between two frames.

use firmware_protocol::message::TriggerConfig;
use std::collections::VecDeque;

/// One queued step: absolute targets (steps) of the axes it moves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Step {
    pub id: u16,
    pub targets: Vec<(u8, i32)>,
}

/// Where the runner is in its current step.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// No step running: the next queued one starts at once.
    Idle,
    /// The step's axes are moving.
    Moving(Step),
    /// Every axis stands still; the pulse fires at `until_us`.
    Settling { step: Step, until_us: f64 },
    /// The pulse fired; the next step may move from `until_us`.
    Dwelling { until_us: f64 },
}

/// What the firmware does next for the runner.
#[derive(Debug, Clone, PartialEq)]
pub enum RunnerAction {
    /// Start these moves (move id = the step's id).
    Start(Step),
    /// Pulse the line for this step.
    Fire(Step),
}

/// The trigger output: its configuration, its queue and where the current step is.
#[derive(Debug, Clone, Default)]
pub struct TriggerOutput {
    pub config: Option<TriggerConfig>,
    pub queue: VecDeque<Step>,
    phase: Option<Phase>,
    /// Pulses fired since the last `TriggerSetup`.
    pub pulses: u32,
}

impl TriggerOutput {
    /// Whether a step is queued, moving or settling (TriggerSetup is refused then; the dwell
    /// after the last pulse goes on under a new setup, so the pose is still held).
    pub fn busy(&self) -> bool {
        !self.queue.is_empty() || matches!(self.phase(), Phase::Moving(_) | Phase::Settling { .. })
    }

    fn phase(&self) -> &Phase {
        self.phase.as_ref().unwrap_or(&Phase::Idle)
    }

    /// The axes the current step moves (a `Move` of theirs is refused until it fires).
    pub fn running_axes(&self) -> Vec<u8> {
        match self.phase() {
            Phase::Moving(s) | Phase::Settling { step: s, .. } => {
                s.targets.iter().map(|t| t.0).collect()
            }
            _ => Vec::new(),
        }
    }

    /// The step's axes stand still: it fires once `until_us` has come, and the dwell begins.
    fn settle(&mut self, step: Step, until_us: f64, now_us: f64) -> Option<RunnerAction> {
        let config = self.config?;
        if now_us >= until_us {
            self.pulses = self.pulses.wrapping_add(1);
            self.phase = Some(Phase::Dwelling {
                until_us: now_us + config.dwell_us as f64,
            });
            Some(RunnerAction::Fire(step))
        } else {
            self.phase = Some(Phase::Settling { step, until_us });
            None
        }
    }

    pub fn setup(&mut self, config: TriggerConfig) {
        self.config = Some(config);
        self.pulses = 0;
    }

    /// Drops every step not yet started (a stop, a fault, a host timeout); a move under way is
    /// the axis's to end, and fires nothing.
    pub fn abort(&mut self) {
        self.queue.clear();
        self.phase = None;
    }

    /// Advances the runner to device time `now_us`; `still_since` says since when (device us)
    /// every axis of the current step has stood still, `None` while one moves (and
    /// `f64::NEG_INFINITY` for a step with no axis). Returns what the firmware must do now.
    ///
    /// The settle is for the ringing of a motion: it counts from each axis's last motion, so a
    /// step whose axes stand on their targets already (or a step with no axis) fires as soon as
    /// they are still, with no settle of its own.
    pub fn poll(
        &mut self,
        now_us: f64,
        still_since: impl Fn(&Step) -> Option<f64>,
    ) -> Option<RunnerAction> {
        let config = self.config?;
        match self.phase.take().unwrap_or(Phase::Idle) {
            Phase::Idle => match self.queue.pop_front() {
                Some(step) => {
                    self.phase = Some(Phase::Moving(step.clone()));
                    Some(RunnerAction::Start(step))
                }
                None => None,
            },
            Phase::Moving(step) => match still_since(&step) {
                Some(since) => self.settle(step, since + config.settle_us as f64, now_us),
                None => {
                    self.phase = Some(Phase::Moving(step));
                    None
                }
            },
            Phase::Settling { step, until_us } => self.settle(step, until_us, now_us),
            Phase::Dwelling { until_us } => {
                if now_us < until_us {
                    self.phase = Some(Phase::Dwelling { until_us });
                }
                None
            }
        }
    }
}

/// One pulse as the wire to the camera carries it: when it happened on this machine's clock
/// (the simulated camera's), with the device's own timestamp and count beside it for tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LineEdge {
    pub at: std::time::Instant,
    pub device_time_us: u64,
    pub pulse: u32,
}

/// How many edges the line holds for a camera that has not taken them.
const LINE_BACKLOG: usize = 256;

/// The trigger cable from the stage controller to the camera: the simulated firmware raises
/// edges on it, the simulated camera waits for them. An edge nobody takes within
/// [`LINE_BACKLOG`] newer ones is lost, as a camera not armed ignores its input.
#[derive(Debug, Default)]
pub struct TriggerLine {
    edges: std::sync::Mutex<VecDeque<LineEdge>>,
    raised: std::sync::Condvar,
}

impl TriggerLine {
    pub fn raise(&self, edge: LineEdge) {
        let mut e = self.edges.lock().unwrap_or_else(|e| e.into_inner());
        if e.len() >= LINE_BACKLOG {
            e.pop_front();
        }
        e.push_back(edge);
        self.raised.notify_all();
    }

    /// The oldest edge not yet taken, waiting up to `timeout` for one.
    pub fn wait(&self, timeout: std::time::Duration) -> Option<LineEdge> {
        let deadline = std::time::Instant::now() + timeout;
        let mut e = self.edges.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(edge) = e.pop_front() {
                return Some(edge);
            }
            let left = deadline.checked_duration_since(std::time::Instant::now())?;
            e = self
                .raised
                .wait_timeout(e, left)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// Forgets edges no one took (a camera arming ignores what came before).
    pub fn clear(&self) {
        self.edges.lock().unwrap_or_else(|e| e.into_inner()).clear();
    }
}

/// How many samples of the axes' positions [`PoseHistory`] keeps: one per step of the
/// simulator's loop (about 1 kHz) in which an axis moved, so a minute of motion, and any time
/// at rest. A simulated camera whose rendering lags the stage looks this far back.
const HISTORY: usize = 1 << 16;

/// The axes' physical positions (steps) as they were, sample by sample: a camera that renders
/// a frame after its exposure looks up where the stage truly was during it.
#[derive(Debug, Default)]
pub struct PoseHistory {
    samples: std::sync::Mutex<VecDeque<(std::time::Instant, Vec<f64>)>>,
    /// How far the stage's loop has published: every motion up to here is in `samples`.
    published: std::sync::Mutex<Option<std::time::Instant>>,
}

impl PoseHistory {
    /// Adds a sample, unless the positions are those of the last one (which then holds on).
    /// A sample dated before the last one (by the rounding of a device time) is dated at it,
    /// so the history stays in order.
    pub fn record(&self, at: std::time::Instant, steps: Vec<f64>) {
        let mut s = self.samples.lock().unwrap_or_else(|e| e.into_inner());
        let at = match s.back() {
            Some((_, last)) if *last == steps => return,
            Some((t, _)) => at.max(*t),
            None => at,
        };
        if s.len() >= HISTORY {
            s.pop_front();
        }
        s.push_back((at, steps));
    }

    /// The stage's loop has recorded every motion up to `until`.
    pub fn published(&self, until: std::time::Instant) {
        let mut p = self.published.lock().unwrap_or_else(|e| e.into_inner());
        *p = Some(p.map_or(until, |t| t.max(until)));
    }

    /// Whether the positions at `at` are final: the loop has published past it (before, a
    /// motion that began meanwhile may still be on its way).
    pub fn known(&self, at: std::time::Instant) -> bool {
        self.published
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_some_and(|t| t >= at)
    }

    /// The positions at `at`: the last sample taken at or before it (the stage's loop holds
    /// them until its next step); `None` while the loop has not published past `at` ([`known`](Self::known)),
    /// or when `at` is older than every sample kept (never a wrong pose).
    pub fn at(&self, at: std::time::Instant) -> Option<Vec<f64>> {
        if !self.known(at) {
            return None;
        }
        let s = self.samples.lock().unwrap_or_else(|e| e.into_inner());
        let i = s.partition_point(|(t, _)| *t <= at);
        i.checked_sub(1)
            .and_then(|i| s.get(i))
            .map(|(_, p)| p.clone())
    }
}

#[cfg(test)]
mod history_tests {
    use super::PoseHistory;
    use std::time::{Duration, Instant};

    /// A pose is final only once the loop has published past it: a camera that asked sooner
    /// could take a held pose for one a motion already changed. Samples hold until the next.
    #[test]
    fn a_pose_is_known_once_the_loop_has_published_past_it() {
        let h = PoseHistory::default();
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        assert!(!h.known(t0), "nothing published yet");
        h.record(t0, vec![0.0]);
        h.published(ms(1));
        assert!(h.known(ms(1)) && !h.known(ms(2)));
        // At rest the loop records nothing new, and still publishes.
        h.record(ms(2), vec![0.0]);
        h.published(ms(2));
        assert!(h.known(ms(2)));
        assert_eq!(h.at(ms(2)), Some(vec![0.0]));
        h.record(ms(3), vec![5.0]);
        h.published(ms(3));
        assert_eq!(h.at(ms(2)), Some(vec![0.0]));
        assert_eq!(h.at(ms(3)), Some(vec![5.0]));
        // Published times never go back.
        h.published(ms(1));
        assert!(h.known(ms(3)));
        assert_eq!(h.at(t0 - Duration::from_millis(1)), None);
    }
}
