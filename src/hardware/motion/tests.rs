//! The motion core on a virtual clock, wired byte for byte to the simulated firmware (its
//! protocol endpoint and stepper physics, `scheim_sim::stage::serve::StageSim`), with no pty,
//! no thread and no sleeping: a simulated minute runs in well under a second.
//!
//! Every step also checks the property the port loop relies on not to spin: after
//! `handle_timeout(now)`, the next deadline lies in the future.

use super::*;
use crate::hardware::sim_rig::sim_rig_axes;
use crate::optics::Axis;
use firmware_protocol::message::EventKind;
use scheim_sim::stage::firmware::default_axes;
use scheim_sim::stage::serve::{off_centre_positions, SimOptions, StageSim};

const TICK: Duration = Duration::from_millis(1);

struct Bench {
    core: MotionCore,
    sim: StageSim,
    now: Instant,
    /// False: the cable is cut (bytes are lost both ways), the port stays open.
    wire: bool,
    status: StageStatus,
    done: Vec<(Instant, Completion)>,
    /// Triggered runs' pulses as the core reported them.
    pulses: Vec<(Instant, Pulse)>,
    /// Times `handle_timeout` found something due (the wake-ups a real loop would make).
    wakeups: u64,
}

impl Bench {
    fn new() -> Bench {
        Bench::with_axes(sim_rig_axes())
    }

    fn with_axes(axes: Vec<AxisConfig>) -> Bench {
        Bench::with_link(axes, 0.0, 0.0)
    }

    /// The default axes over a link that loses `drop_rate` of its bytes and delays each by
    /// `latency_ms`, both ways.
    fn with_link(axes: Vec<AxisConfig>, drop_rate: f64, latency_ms: f64) -> Bench {
        let specs = default_axes();
        let start = off_centre_positions(&specs);
        let sim = StageSim::new(SimOptions {
            seed: 7,
            drop_rate,
            latency_ms,
            ..SimOptions::new(specs, start)
        });
        let now = Instant::now();
        let mut core = MotionCore::new(
            axes,
            HostConfig::default(),
            Duration::from_millis(250),
            now,
            0,
        );
        core.handle_port_opened(now);
        let mut b = Bench {
            core,
            sim,
            now,
            wire: true,
            status: StageStatus::default(),
            done: Vec::new(),
            pulses: Vec::new(),
            wakeups: 0,
        };
        assert!(
            b.run_until(Duration::from_secs(2), |b| b.status.link_up),
            "no link"
        );
        b
    }

    fn index(&self, axis: Axis) -> usize {
        self.status
            .axes
            .iter()
            .position(|a| a.axis == axis)
            .expect("axis")
    }

    /// One millisecond: the core's timers, bytes to the device, physics, bytes back.
    fn step(&mut self) {
        let now = self.now;
        if self.core.poll_timeout().is_some_and(|t| t <= now) {
            self.wakeups += 1;
        }
        self.core.handle_timeout(now);
        if let Some(t) = self.core.poll_timeout() {
            assert!(
                t > now,
                "a deadline in the past after handle_timeout: the loop would spin"
            );
        }
        let mut buf = [0u8; 2048];
        let n = self.core.poll_transmit(now, &mut buf);
        let sent = if self.wire { &buf[..n] } else { &[][..] };
        let back = self.sim.step(now, sent, TICK.as_secs_f64());
        if self.wire && !back.is_empty() {
            self.core.handle_bytes(&back, now);
        }
        self.drain();
        self.now += TICK;
    }

    fn drain(&mut self) {
        loop {
            if let Some(s) = self.core.poll_status() {
                self.status = s;
            }
            while let Some(p) = self.core.poll_pulse() {
                self.pulses.push((self.now, p));
            }
            match self.core.poll_completion() {
                Some(c) => self.done.push((self.now, c)),
                None => break,
            }
        }
    }

    fn run_until(&mut self, limit: Duration, done: impl Fn(&Bench) -> bool) -> bool {
        let end = self.now + limit;
        while self.now < end {
            if done(self) {
                return true;
            }
            self.step();
        }
        done(self)
    }

    fn run_for(&mut self, d: Duration) {
        self.run_until(d, |_| false);
    }

    fn command(&mut self, command: Command) -> Ticket {
        let t = self.core.handle_command(command, self.now);
        self.drain();
        t
    }

    fn completion(&self, ticket: Ticket) -> Option<&(Instant, Completion)> {
        self.done.iter().find(|(_, c)| c.ticket == ticket)
    }

    /// Runs until the command completes; its result and when it came.
    fn wait(&mut self, ticket: Ticket, limit: Duration) -> (Instant, Result<Outcome, StageError>) {
        assert!(
            self.run_until(limit, |b| b.completion(ticket).is_some()),
            "no completion within {limit:?}"
        );
        let (at, c) = self.completion(ticket).cloned().expect("completion");
        (at, c.result)
    }

    fn home_all(&mut self) {
        let all = (0..self.status.axes.len()).collect();
        let t = self.command(Command::Home(all));
        let (_, r) = self.wait(t, Duration::from_secs(20));
        assert!(matches!(r, Ok(Outcome::Motion(_))), "{r:?}");
        assert!(self.status.axes.iter().all(|a| a.homed && !a.needs_home));
    }
}

#[test]
fn a_move_settles_on_its_motion_done_plus_the_settle_time() {
    let mut b = Bench::new();
    b.home_all();
    let i = b.index(Axis::LensTilt);
    let t = b.command(Command::Move(vec![(i, 3.0)]));
    assert_eq!(b.status.axes[i].state, MoveState::Accepted);
    // The device's own view: the step at which the axis stopped moving.
    let mut stopped_at = None;
    let (at, r) = {
        let end = b.now + Duration::from_secs(5);
        while b.completion(t).is_none() && b.now < end {
            let moving = b.sim.firmware.axes[0].is_moving();
            b.step();
            if moving && !b.sim.firmware.axes[0].is_moving() {
                stopped_at.get_or_insert(b.now);
            }
        }
        b.completion(t)
            .cloned()
            .map(|(at, c)| (at, c.result))
            .expect("completion")
    };
    let report = match r {
        Ok(Outcome::Motion(report)) => report,
        other => panic!("{other:?}"),
    };
    assert!(
        (report.axes[i].measured - 3.0).abs() < 1e-2,
        "{:?}",
        report.axes[i]
    );
    assert_eq!(report.axes[i].state, MoveState::Settled);
    let settle = Duration::from_millis(sim_rig_axes()[i].settle_ms);
    let stopped_at = stopped_at.expect("the device finished the move");
    assert!(
        at >= stopped_at + settle - TICK,
        "settled before the settle time"
    );
    assert!(
        at <= stopped_at + settle + 3 * TICK,
        "settled late: {:?}",
        at - stopped_at
    );
    // The status a caller reads after the answer already shows it.
    assert_eq!(b.status.axes[i].state, MoveState::Settled);
}

#[test]
fn a_duplicate_motion_done_neither_extends_the_settle_nor_finishes_the_next_move() {
    let mut axes = sim_rig_axes();
    axes[0].settle_ms = 50;
    let mut b = Bench::with_axes(axes);
    b.home_all();
    let t = b.command(Command::Move(vec![(0, 2.0)]));
    assert!(
        b.run_until(Duration::from_secs(1), |b| b.sim.firmware.axes[0]
            .is_moving())
    );
    assert!(
        b.run_until(Duration::from_secs(5), |b| !b.sim.firmware.axes[0]
            .is_moving())
    );
    let done_at = b.now;
    // 20 ms into the settle time the device repeats the MotionDone (a replayed event).
    b.run_for(Duration::from_millis(20));
    let position = b.sim.firmware.axes[0].measured().round() as i32;
    let first_id = b.core.axes[0].move_id;
    b.sim
        .device
        .emit(EventKind::MotionDone, 0, first_id, position, 0);
    let (at, r) = b.wait(t, Duration::from_secs(1));
    assert!(r.is_ok(), "{r:?}");
    assert!(
        at <= done_at + Duration::from_millis(50 + 3),
        "the repeat pushed the settle back: settled {:?} after the MotionDone",
        at - done_at
    );
    // The next move, long; the old move's MotionDone repeated again must not finish it.
    let t2 = b.command(Command::Move(vec![(0, -10.0)]));
    b.run_for(Duration::from_millis(30));
    b.sim
        .device
        .emit(EventKind::MotionDone, 0, first_id, position, 0);
    b.run_for(Duration::from_millis(100));
    assert!(
        b.completion(t2).is_none(),
        "a stale MotionDone finished the next move"
    );
    assert!(b.sim.firmware.axes[0].is_moving());
    let (_, r) = b.wait(t2, Duration::from_secs(5));
    let Ok(Outcome::Motion(report)) = r else {
        panic!("{r:?}")
    };
    assert!((report.axes[0].measured + 10.0).abs() < 1e-2);
}

#[test]
fn a_reset_mid_move_fails_it_needs_home_and_homing_brings_it_back() {
    let mut b = Bench::new();
    b.home_all();
    let i = b.index(Axis::SensorDistance);
    let t = b.command(Command::Move(vec![(i, 190.0)]));
    b.run_for(Duration::from_millis(200));
    assert!(b.completion(t).is_none());
    let now = b.now;
    b.sim.reset(now);
    let (_, r) = b.wait(t, Duration::from_secs(3));
    assert_eq!(r, Err(StageError::DeviceReset));
    assert!(b.status.axes.iter().all(|a| a.needs_home && !a.homed));
    assert_eq!(b.status.resets, 1);
    // Refused until homed, then back to work.
    assert!(b.run_until(Duration::from_secs(2), |b| b.status.link_up));
    let t = b.command(Command::Move(vec![(i, 150.0)]));
    assert_eq!(
        b.completion(t).map(|c| c.1.result.clone()),
        Some(Err(StageError::NeedsHome {
            axis: Axis::SensorDistance
        }))
    );
    b.home_all();
    let t = b.command(Command::Move(vec![(i, 150.0)]));
    assert!(b.wait(t, Duration::from_secs(5)).1.is_ok());
}

#[test]
fn a_move_past_its_deadline_times_out_and_needs_home() {
    // The config claims the axis is twenty times faster than it is: the device is still
    // moving when twice the claimed profile time and the slack have passed.
    let mut axes = sim_rig_axes();
    let i = axes
        .iter()
        .position(|a| a.axis == Axis::SensorDistance)
        .expect("axis");
    axes[i].max_velocity *= 20.0;
    axes[i].max_accel *= 400.0;
    let mut b = Bench::with_axes(axes.clone());
    b.home_all();
    let started = b.now;
    let from = b.status.axes[i].measured;
    let t = b.command(Command::Move(vec![(i, 194.0)]));
    let (at, r) = b.wait(t, Duration::from_secs(10));
    let claimed = Duration::from_secs_f64(axes[i].move_time_s(194.0 - from));
    assert_eq!(
        r,
        Err(StageError::Timeout {
            axis: Axis::SensorDistance
        })
    );
    let deadline = 2 * claimed + MOVE_DEADLINE_SLACK + Duration::from_millis(axes[i].settle_ms);
    assert!(
        at >= started + deadline && at <= started + deadline + 3 * TICK,
        "timed out {:?} after the start, deadline {deadline:?}",
        at - started
    );
    assert!(
        b.sim.firmware.any_moving(),
        "the device finished: no timeout to test"
    );
    let a = &b.status.axes[i];
    assert!(a.needs_home && a.state == MoveState::Faulted, "{a:?}");
}

#[test]
fn a_stall_faults_the_axis_and_the_way_back_is_clear_and_home() {
    let mut b = Bench::new();
    b.home_all();
    let i = b.index(Axis::LensSwing);
    let t = b.command(Command::Move(vec![(i, 12.0)]));
    b.run_for(Duration::from_millis(100));
    b.sim.firmware.axes[1].stall_injected = true;
    let (_, r) = b.wait(t, Duration::from_secs(3));
    assert!(
        matches!(&r, Err(StageError::Faulted { axis: Axis::LensSwing, reason }) if reason.contains("stall")),
        "{r:?}"
    );
    assert!(b.status.axes[i].needs_home);
    b.sim.firmware.axes[1].stall_injected = false;
    let t = b.command(Command::ClearFaults);
    assert_eq!(b.wait(t, Duration::from_secs(1)).1, Ok(Outcome::Answered));
    b.home_all();
    let t = b.command(Command::Move(vec![(i, 12.0)]));
    assert!(b.wait(t, Duration::from_secs(5)).1.is_ok());
}

#[test]
fn an_emergency_stop_during_homing_fails_it_and_clear_then_home_recovers() {
    let mut b = Bench::new();
    let all: Vec<usize> = (0..b.status.axes.len()).collect();
    let t = b.command(Command::Home(all));
    b.run_for(Duration::from_millis(50));
    assert!(b.status.axes.iter().any(|a| a.state == MoveState::Homing));
    b.core.emergency_stop();
    let (_, r) = b.wait(t, Duration::from_secs(1));
    assert!(matches!(r, Err(StageError::Faulted { .. })), "{r:?}");
    assert!(!b.sim.firmware.any_moving(), "the device still moves");
    assert!(b.status.axes.iter().all(|a| a.needs_home));
    // The device latched the stop: homing is refused until it is cleared.
    assert!(b.run_until(Duration::from_millis(500), |b| b.status.faults != 0));
    let t = b.command(Command::Home(vec![0]));
    let (_, r) = b.wait(t, Duration::from_secs(1));
    assert!(matches!(r, Err(StageError::Rejected { .. })), "{r:?}");
    let t = b.command(Command::ClearFaults);
    assert_eq!(b.wait(t, Duration::from_secs(1)).1, Ok(Outcome::Answered));
    b.home_all();
}

#[test]
fn a_silent_device_loses_the_link_without_spinning_and_it_comes_back() {
    let mut b = Bench::new();
    b.home_all();
    let i = b.index(Axis::LensTilt);
    let t = b.command(Command::Move(vec![(i, 5.0)]));
    b.run_for(Duration::from_millis(20));
    b.wire = false;
    let (_, r) = b.wait(t, Duration::from_secs(3));
    assert_eq!(r, Err(StageError::LinkDown));
    assert!(!b.status.link_up && b.status.axes.iter().all(|a| a.needs_home));
    // Three seconds of silence after the loss: the step checks that nothing is due in the
    // past; here, that the core is woken only by the sync's retransmissions (one a
    // retransmission timeout, 10 ms at the floor), not once a millisecond.
    let before = b.wakeups;
    b.run_for(Duration::from_secs(3));
    let per_s = (b.wakeups - before) as f64 / 3.0;
    assert!(
        per_s <= 110.0,
        "{per_s} wake-ups a second beside a silent device"
    );
    let t = b.command(Command::Stop);
    assert_eq!(
        b.completion(t).map(|c| c.1.result.clone()),
        Some(Err(StageError::LinkDown))
    );
    b.wire = true;
    assert!(b.run_until(Duration::from_secs(2), |b| b.status.link_up));
    b.home_all();
}

#[test]
fn idle_and_linked_the_core_asks_for_few_wake_ups() {
    let mut b = Bench::new();
    b.home_all();
    b.run_for(Duration::from_secs(1));
    let before = b.wakeups;
    b.run_for(Duration::from_secs(5));
    let per_s = (b.wakeups - before) as f64 / 5.0;
    // Heartbeats (10 a second) and position reads (4 a second): the old loop woke 1000 times.
    assert!(per_s <= 20.0, "{per_s} wake-ups a second while idle");
    assert!(per_s >= 10.0, "{per_s}: the heartbeat stopped?");
}

#[test]
fn busy_axes_and_a_down_link_are_refused_at_once() {
    let mut b = Bench::new();
    b.home_all();
    let t = b.command(Command::Move(vec![(0, 10.0)]));
    let busy = b.command(Command::Home(vec![0]));
    assert_eq!(
        b.completion(busy).map(|c| c.1.result.clone()),
        Some(Err(StageError::Busy {
            axis: Axis::LensTilt
        }))
    );
    let nothing = b.command(Command::Move(Vec::new()));
    assert!(matches!(
        b.completion(nothing).map(|c| c.1.result.clone()),
        Some(Ok(Outcome::Motion(_)))
    ));
    let past = b.command(Command::Move(vec![(1, 99.0)]));
    assert!(matches!(
        b.completion(past).map(|c| c.1.result.clone()),
        Some(Err(StageError::SoftLimit { .. }))
    ));
    assert!(b.wait(t, Duration::from_secs(5)).1.is_ok());
}

/// A focal sweep's steps: the sensor distance from `from` mm by `by` mm, `n` steps.
fn focal_steps(b: &Bench, from: f64, by: f64, n: usize) -> Vec<Vec<(usize, f64)>> {
    let i = b.index(Axis::SensorDistance);
    (0..n).map(|k| vec![(i, from + by * k as f64)]).collect()
}

const TIMING: TriggerTiming = TriggerTiming {
    settle: Duration::from_millis(5),
    dwell: Duration::from_millis(10),
    pulse: Duration::from_micros(100),
};

/// Runs `steps` and checks what every run must show: a pulse per step, in order, each once,
/// the axis measured at its target, each move started exactly once.
fn run_and_check(b: &mut Bench, steps: Vec<Vec<(usize, f64)>>) {
    let i = b.index(Axis::SensorDistance);
    let started = b.sim.firmware.moves_started[4];
    let n = steps.len();
    b.pulses.clear();
    let t = b.command(Command::Run {
        timing: TIMING,
        steps: steps.clone(),
    });
    let (_, r) = b.wait(t, Duration::from_secs(60));
    assert!(matches!(r, Ok(Outcome::Motion(_))), "{r:?}");
    assert_eq!(b.pulses.len(), n);
    for (k, (_, p)) in b.pulses.iter().enumerate() {
        assert_eq!((p.ticket, p.step), (t, k));
        let target = steps[k][0].1;
        assert_eq!(p.measured.len(), 1);
        assert_eq!(p.measured[0].0, i);
        assert!((p.measured[0].1 - target).abs() < 2e-3, "{p:?} vs {target}");
        // The device counts pulses since its last TriggerSetup: one run's are consecutive.
        assert_eq!(p.pulse, b.pulses[0].1.pulse.wrapping_add(k as u8));
    }
    assert_eq!(
        b.sim.firmware.moves_started[4] - started,
        n as u64,
        "each step moved exactly once"
    );
}

#[test]
fn a_triggered_run_fires_every_step_in_order_with_no_round_trip_between_them() {
    for latency_ms in [0.0, 16.0] {
        let mut b = Bench::with_link(sim_rig_axes(), 0.0, latency_ms);
        b.home_all();
        let i = b.index(Axis::SensorDistance);
        let c = sim_rig_axes()[i].clone();
        let first = c.move_time_s(160.0 - b.status.axes[i].measured);
        let steps = focal_steps(&b, 160.0, 0.25, 20);
        let started = b.now;
        run_and_check(&mut b, steps);
        let done = b.done.last().map(|(at, _)| *at).expect("done");
        let times: Vec<u64> = b.pulses.iter().map(|(_, p)| p.device_time_us).collect();
        // Between two pulses: the move, the settle and the dwell, never a round trip (32 ms
        // at 16 ms a way).
        let gap = c.move_time_s(0.25) + (TIMING.settle + TIMING.dwell).as_secs_f64();
        for w in times.windows(2) {
            let d = (w[1] - w[0]) as f64 * 1e-6;
            assert!(
                (d - gap).abs() < 5e-3,
                "latency {latency_ms} ms: {d} s between pulses, the physics takes {gap}"
            );
        }
        // The whole run: the first move, the settle, 19 gaps, and the link's latency once
        // each way (and a few ticks).
        let whole = (done - started).as_secs_f64();
        let bound = first + TIMING.settle.as_secs_f64() + 19.0 * gap;
        assert!(
            whole < bound + 2.0 * latency_ms * 1e-3 + 0.02,
            "latency {latency_ms} ms: {whole} s against {bound} s of physics"
        );
    }
}

#[test]
fn a_triggered_run_is_exactly_once_through_a_lossy_link() {
    let mut b = Bench::with_link(sim_rig_axes(), 0.01, 2.0);
    b.home_all();
    for round in 0..3 {
        let steps = focal_steps(&b, 150.0 + round as f64, 0.1, 30);
        run_and_check(&mut b, steps);
    }
    assert!(b.core.link_stats().retransmits > 0, "the link lost nothing");
}

#[test]
fn a_stop_ends_a_triggered_run_and_the_device_goes_no_further() {
    let mut b = Bench::new();
    b.home_all();
    let steps = focal_steps(&b, 150.0, 1.0, 20);
    let t = b.command(Command::Run {
        timing: TIMING,
        steps,
    });
    assert!(b.run_until(Duration::from_secs(10), |b| b.pulses.len() >= 3));
    let stop = b.command(Command::Stop);
    let (_, r) = b.wait(t, Duration::from_secs(5));
    assert!(matches!(r, Err(StageError::Faulted { .. })), "{r:?}");
    let (_, r) = b.wait(stop, Duration::from_secs(5));
    assert!(matches!(r, Ok(Outcome::Answered)), "{r:?}");
    let fired = b.pulses.len();
    let moved = b.sim.firmware.moves_started[4];
    b.run_for(Duration::from_secs(3));
    assert_eq!(b.pulses.len(), fired, "no pulse after the stop");
    assert_eq!(
        b.sim.firmware.moves_started[4], moved,
        "no move after the stop"
    );
    assert!(!b.sim.firmware.trigger.busy());
    // The axis is the operator's again.
    let i = b.index(Axis::SensorDistance);
    let t = b.command(Command::Move(vec![(i, 152.0)]));
    let (_, r) = b.wait(t, Duration::from_secs(5));
    assert!(matches!(r, Ok(Outcome::Motion(_))), "{r:?}");
}

/// The device keeps its trigger configuration (PROTOCOL.md 5a): a second run with the same
/// timing queues its steps with no TriggerSetup before them (the device's pulse count goes on
/// from the first run's, where a TriggerSetup would have reset it), a run with another timing
/// sends one, and so does the first run after a device reset.
#[test]
fn a_run_with_the_timing_the_device_holds_sends_no_setup() {
    let mut b = Bench::new();
    b.home_all();
    let codes = |b: &Bench| -> Vec<u8> { b.pulses.iter().map(|(_, p)| p.pulse).collect() };
    let run = |b: &mut Bench, timing: TriggerTiming, from: f64| {
        b.pulses.clear();
        let steps = focal_steps(b, from, 0.5, 3);
        let t = b.command(Command::Run { timing, steps });
        let (_, r) = b.wait(t, Duration::from_secs(30));
        assert!(matches!(r, Ok(Outcome::Motion(_))), "{r:?}");
    };
    run(&mut b, TIMING, 160.0);
    assert_eq!(codes(&b), [1, 2, 3]);
    run(&mut b, TIMING, 165.0);
    assert_eq!(codes(&b), [4, 5, 6], "the same timing was set up again");
    let longer = TriggerTiming {
        dwell: Duration::from_millis(12),
        ..TIMING
    };
    run(&mut b, longer, 160.0);
    assert_eq!(codes(&b), [1, 2, 3], "a new timing went unsent");
    assert_eq!(
        b.sim.firmware.trigger.config.map(|c| c.dwell_us),
        Some(12_000)
    );
    let now = b.now;
    b.sim.reset(now);
    let resets = b.status.resets;
    assert!(
        b.run_until(Duration::from_secs(2), |b| b.status.resets > resets
            && b.status.link_up),
        "{:?}",
        b.status
    );
    b.home_all();
    run(&mut b, longer, 165.0);
    assert_eq!(
        codes(&b),
        [1, 2, 3],
        "after a reset the device holds no setup"
    );
}
