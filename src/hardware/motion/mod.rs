//! The motion core: the per-axis move state machines, homing, deadlines and `needs_home` over
//! the protocol's sans-IO host endpoint, and sans-IO itself (the quinn-proto shape). Commands,
//! received bytes and time go in (`handle_command`, `handle_bytes`, `handle_timeout`,
//! `handle_port_opened`, `handle_port_lost`); bytes to send, the status, completed operations
//! and the next deadline come out (`poll_transmit`, `poll_status`, `poll_completion`,
//! `poll_timeout`). It never reads a clock, a port or the wall time: [`super::serial_stage`] is
//! the thin loop that does, and the unit tests (`tests.rs`) drive it on a virtual clock against
//! the simulated firmware, with no pty and no thread.
//!
//! Invariants kept here:
//! * An axis belongs to at most one operation: a move or homing on a busy axis is refused.
//! * A move is settled only after the device's `MotionDone` for *its* move id, plus the axis's
//!   settle time; a duplicate or stale `MotionDone` changes nothing.
//! * A reset, a stall, a fault, a limit, a lost link, lost events or a missed deadline put
//!   every affected axis in `needs_home`, and fail its operation with the reason.
//! * The status before the answer: `poll_completion` yields nothing while a status change is
//!   unread, so a caller woken by a completion reads a status that already shows it.
//! * A position report asked for before the driver learnt something newer (a move, homing or
//!   device event on that axis) is dropped: on a lossy line it may answer a retransmission and
//!   arrive after the move it predates.

mod moves;
mod replies;
mod run;
#[cfg(test)]
mod tests;

pub use run::Pulse;

use super::stage::{
    AxisConfig, AxisStatus, MoveReport, MoveState, StageError, StageStatus, TriggerTiming,
};
use firmware_protocol::host::{Host, HostConfig, HostEvent, RequestId};
use firmware_protocol::message::{Request, TriggerConfig};
use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

/// Slack on a move's deadline beyond twice its profile time: the link's worst case (a
/// `MotionDone` retransmitted through a line dropping frames, the probes at a round trip each)
/// and a device that starts the move late. Past the deadline the axis is not trusted.
pub(super) const MOVE_DEADLINE_SLACK: Duration = Duration::from_secs(2);

/// Slack on a homing's deadline beyond four times the profile time over twice the travel (the
/// search may cross the whole travel, back off and approach slowly).
pub(super) const HOME_DEADLINE_SLACK: Duration = Duration::from_secs(5);

/// The device's step loop: a move's `MotionDone` is due this long after its profile ends.
pub(super) const STEP_LOOP: Duration = Duration::from_millis(1);

/// While a `MotionDone` is overdue, the host is asked to probe for it this often; the host
/// itself resends a probe at most once a round trip (`Host::probe_events`), so this only sets
/// how soon the core notices that a round trip has passed. Probing less often (doubling gaps)
/// was measured to cut throughput at 5 % byte loss from ~50 % to 31-37 % of lossless.
const PROBE_RECHECK: Duration = Duration::from_millis(1);

/// Identifies one command's completion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Ticket(u64);

/// What the core is asked to do. Axes are indices into the configured axes; the caller has
/// checked targets against the soft limits (they are checked again here).
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Absolute targets, degrees or mm.
    Move(Vec<(usize, f64)>),
    Home(Vec<usize>),
    /// Decelerated stop of every axis.
    Stop,
    ClearFaults,
    /// A triggered run (`run.rs`): the trigger output set up with `timing`, then the steps
    /// queued in the device, each firing its pulse once settled.
    Run {
        timing: TriggerTiming,
        steps: Vec<Vec<(usize, f64)>>,
    },
}

/// How a command ended well.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// A move or homing: every axis settled.
    Motion(MoveReport),
    /// A stop or a clear: the device answered.
    Answered,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Completion {
    pub ticket: Ticket,
    pub result: Result<Outcome, StageError>,
}

/// What an operation (a move or a homing over one or more axes) still waits for.
struct Operation {
    remaining: Vec<usize>,
    homing: bool,
}

/// What a request in flight is for.
struct Pending {
    /// The operation it belongs to, or `None` for reads.
    op: Option<Ticket>,
    axis: usize,
    asked: Instant,
}

/// One axis in the core.
struct AxisRuntime {
    config: AxisConfig,
    status: AxisStatus,
    /// The operation this axis belongs to, with its move id, deadline and settle time.
    op: Option<Ticket>,
    move_id: u16,
    deadline: Option<Instant>,
    settle_until: Option<Instant>,
    /// When the move's profile ends: past it with no MotionDone, the event may have been lost
    /// and the link is asked for it at once (`Host::probe_events`).
    motion_due: Option<Instant>,
    /// When homing last completed: position reports requested before then are stale.
    homed_at: Option<Instant>,
    /// Since when the core knows this axis's position from something newer than a report
    /// asked for earlier (see the module's invariants).
    known_since: Option<Instant>,
}

impl AxisRuntime {
    fn new(config: AxisConfig) -> AxisRuntime {
        AxisRuntime {
            status: initial_status(&config),
            config,
            op: None,
            move_id: 0,
            deadline: None,
            settle_until: None,
            motion_due: None,
            homed_at: None,
            known_since: None,
        }
    }

    /// The axis joins operation `ticket` (a move, a homing, a run): nothing of an earlier
    /// operation's timing is left, its position counts as known from `now` (see the module's
    /// invariants), and the device has yet to accept.
    pub(super) fn take(
        &mut self,
        ticket: Ticket,
        now: Instant,
        deadline: Option<Instant>,
        motion_due: Option<Instant>,
    ) {
        self.op = Some(ticket);
        self.deadline = deadline;
        self.motion_due = motion_due;
        self.settle_until = None;
        self.known_since = Some(now);
        self.status.state = MoveState::Accepted;
    }

    /// The axis leaves its operation.
    pub(super) fn release(&mut self) {
        self.op = None;
        self.deadline = None;
        self.settle_until = None;
        self.motion_due = None;
    }
}

/// An axis before the device said anything of it.
pub fn initial_status(config: &AxisConfig) -> AxisStatus {
    AxisStatus {
        axis: config.axis,
        setpoint: f64::NAN,
        measured: f64::NAN,
        homed: false,
        needs_home: true,
        state: MoveState::Idle,
        device_time_us: 0,
        host_time_ms: 0,
    }
}

pub struct MotionCore {
    axes: Vec<AxisRuntime>,
    host: Host,
    /// The instant the host endpoint's microsecond clock counts from.
    started: Instant,
    /// The wall clock at `started` (ms since the Unix epoch), for the `host_time_ms` of reports.
    unix_ms_at_start: u64,
    /// How often every axis's position is read while the link is up and nothing moves.
    position_poll: Duration,
    status: StageStatus,
    port_open: bool,
    ops: HashMap<Ticket, Operation>,
    next_ticket: u64,
    next_move_id: u16,
    requests: HashMap<RequestId, Pending>,
    /// The requests in `requests` that are moves, for the exactly-once counters.
    move_requests: HashSet<RequestId>,
    moves_sent: u64,
    moves_acknowledged: u64,
    /// Stops and clears waiting for the device's answer.
    answers: Vec<(RequestId, Ticket)>,
    /// Triggered runs in progress (at most one per axis, as for any operation).
    runs: HashMap<Ticket, run::Run>,
    /// The `TriggerSetup` the device holds, as far as the core knows for sure: that of the
    /// last run that fired all its pulses, until the link goes down. A run with the same
    /// timing does not send it again, so its first steps have the link's window to
    /// themselves (at 16 ms a way, four requests per 32 ms round trip).
    trigger_setup: Option<TriggerConfig>,
    /// Pulses of the runs, in order, not yet taken.
    pulses: VecDeque<Pulse>,
    completions: VecDeque<Completion>,
    last_poll: Instant,
    /// When the last move or homing was asked for: position reads wait for a pause in motion.
    last_motion: Instant,
    last_probe: Option<Instant>,
    first_connection: bool,
    /// Per axis: the next position report may clear `needs_home` from the device's own homed
    /// flag (only right after the first connection).
    trust_homed: Vec<bool>,
    dirty: bool,
}

impl MotionCore {
    /// A core for these axes; `unix_ms` is the wall clock at `now`.
    pub fn new(
        axes: Vec<AxisConfig>,
        link: HostConfig,
        position_poll: Duration,
        now: Instant,
        unix_ms: u64,
    ) -> MotionCore {
        let status = StageStatus {
            axes: axes.iter().map(initial_status).collect(),
            ..StageStatus::default()
        };
        MotionCore {
            axes: axes.into_iter().map(AxisRuntime::new).collect(),
            host: Host::new(link, 0),
            started: now,
            unix_ms_at_start: unix_ms,
            position_poll,
            status,
            port_open: false,
            ops: HashMap::new(),
            next_ticket: 1,
            next_move_id: 1,
            requests: HashMap::new(),
            move_requests: HashSet::new(),
            moves_sent: 0,
            moves_acknowledged: 0,
            answers: Vec::new(),
            runs: HashMap::new(),
            trigger_setup: None,
            pulses: VecDeque::new(),
            completions: VecDeque::new(),
            last_poll: now,
            last_motion: now,
            last_probe: None,
            first_connection: true,
            trust_homed: Vec::new(),
            dirty: true,
        }
    }

    fn us(&self, now: Instant) -> u64 {
        now.saturating_duration_since(self.started).as_micros() as u64
    }

    fn instant(&self, us: u64) -> Instant {
        self.started + Duration::from_micros(us)
    }

    fn unix_ms(&self, now: Instant) -> u64 {
        self.unix_ms_at_start + now.saturating_duration_since(self.started).as_millis() as u64
    }

    /// The port was opened: a new link starts (a fresh handshake with whatever device is there).
    pub fn handle_port_opened(&mut self, now: Instant) {
        self.port_open = true;
        self.status.connections += 1;
        let t = self.us(now);
        self.host.reset_link(t);
        self.dirty = true;
    }

    /// The port failed or vanished: every operation fails, every axis needs homing, and what
    /// was in flight is forgotten.
    pub fn handle_port_lost(&mut self, now: Instant) {
        self.port_open = false;
        self.link_down(StageError::LinkDown);
        let t = self.us(now);
        self.host.reset_link(t);
        while let Some(e) = self.host.poll_event() {
            if let HostEvent::Failed { id, .. } = e {
                self.requests.remove(&id);
                self.move_requests.remove(&id);
            }
        }
    }

    /// Bytes from the port.
    pub fn handle_bytes(&mut self, bytes: &[u8], now: Instant) {
        let t = self.us(now);
        self.host.handle_bytes(t, bytes);
        self.drain_host_events(now);
    }

    /// Does what is due at `now`: the link's timers, settle times, deadlines, probes for an
    /// overdue `MotionDone`, position reads. Calling it early is harmless.
    pub fn handle_timeout(&mut self, now: Instant) {
        let t = self.us(now);
        if self.port_open && t >= self.host.poll_timeout() {
            self.host.handle_timeout(t);
        }
        self.drain_host_events(now);
        self.check_deadlines(now);
        self.read_positions(now);
    }

    /// When `handle_timeout` must next run; `None`: only new input can change anything.
    pub fn poll_timeout(&self) -> Option<Instant> {
        let mut next: Option<Instant> = None;
        let mut at = |t: Instant| next = Some(next.map_or(t, |n: Instant| n.min(t)));
        if self.port_open {
            at(self.instant(self.host.poll_timeout()));
        }
        for a in self.axes.iter().filter(|a| a.op.is_some()) {
            if let Some(t) = a.settle_until {
                at(t);
            }
            if let Some(t) = a.deadline {
                at(t);
            }
            if let (None, Some(due)) = (a.settle_until, a.motion_due) {
                at(self.last_probe.map_or(due, |p| due.max(p + PROBE_RECHECK)));
            }
        }
        if let Some(t) = self.run_deadline() {
            at(t);
        }
        if self.position_reads_wanted() {
            at(self.last_poll.max(self.last_motion) + self.position_poll);
        }
        next
    }

    /// Bytes to write to the port; returns how many were put in `out`.
    pub fn poll_transmit(&mut self, now: Instant, out: &mut [u8]) -> usize {
        let t = self.us(now);
        self.host.poll_transmit(t, out)
    }

    /// The status, when it changed since it was last taken.
    pub fn poll_status(&mut self) -> Option<StageStatus> {
        if !self.dirty {
            return None;
        }
        self.dirty = false;
        self.status.axes = self.axes.iter().map(|a| a.status.clone()).collect();
        let h = self.host.stats;
        self.status.link = super::stage::LinkCounters {
            bytes_sent: h.bytes_sent,
            payload_bytes_sent: h.payload_bytes_sent,
            bytes_received: h.bytes_received,
            payload_bytes_received: h.payload_bytes_received,
            retransmits: h.retransmits,
            bad_frames: h.bad_frames,
            moves_sent: self.moves_sent,
            moves_acknowledged: self.moves_acknowledged,
        };
        Some(self.status.clone())
    }

    /// A finished command; nothing while a status change is unread (see the invariants).
    pub fn poll_completion(&mut self) -> Option<Completion> {
        if self.dirty {
            return None;
        }
        self.completions.pop_front()
    }

    /// A triggered run's next pulse, in order; like completions, nothing while a status
    /// change is unread. Take every pulse before the completions: a run's last pulse comes
    /// out before its end.
    pub fn poll_pulse(&mut self) -> Option<Pulse> {
        if self.dirty {
            return None;
        }
        self.pulses.pop_front()
    }

    /// The configuration of axis `i`.
    pub fn axis(&self, i: usize) -> Option<&AxisConfig> {
        self.axes.get(i).map(|a| &a.config)
    }

    /// The link's own counters (retransmissions, probes, replays, ...).
    pub fn link_stats(&self) -> firmware_protocol::host::HostStats {
        self.host.stats
    }

    /// Immediate stop, outside the sequence, ahead of everything queued; no answer is awaited.
    pub fn emergency_stop(&mut self) {
        self.host.emergency_stop();
    }

    /// Starts a command; its completion comes out of `poll_completion` (at once if refused).
    pub fn handle_command(&mut self, command: Command, now: Instant) -> Ticket {
        let ticket = Ticket(self.next_ticket);
        self.next_ticket += 1;
        let refused = match command {
            // Nothing to do is done at once (an operation with no axes would never finish).
            Command::Move(ref v) if v.is_empty() => return self.done_at_once(ticket),
            Command::Home(ref v) if v.is_empty() => return self.done_at_once(ticket),
            Command::Move(targets) => self.start_move(ticket, targets, now).err(),
            Command::Home(axes) => self.start_home(ticket, axes, now).err(),
            Command::Stop => {
                // A run between two moves would see no Stopped event: it ends here.
                self.stop_runs();
                self.ask(
                    ticket,
                    Request::Stop {
                        axis: firmware_protocol::message::ALL_AXES,
                    },
                )
            }
            Command::ClearFaults => self.ask(ticket, Request::ClearFaults),
            Command::Run { ref steps, .. } if steps.is_empty() => return self.done_at_once(ticket),
            Command::Run { timing, steps } => self.start_run(ticket, timing, steps, now).err(),
        };
        if let Some(error) = refused {
            self.complete(ticket, Err(error));
        }
        ticket
    }

    fn done_at_once(&mut self, ticket: Ticket) -> Ticket {
        let report = MoveReport {
            axes: self.axes.iter().map(|a| a.status.clone()).collect(),
        };
        self.complete(ticket, Ok(Outcome::Motion(report)));
        ticket
    }

    /// A request whose only answer is the device's: a stop or a clear. With no link it would
    /// wait for an answer that cannot come (the host queues requests until a device answers
    /// its sync), so it is refused at once.
    fn ask(&mut self, ticket: Ticket, request: Request) -> Option<StageError> {
        if !self.status.link_up {
            return Some(StageError::LinkDown);
        }
        match self.host.send(request) {
            Ok(id) => {
                self.answers.push((id, ticket));
                None
            }
            Err(_) => Some(StageError::LinkDown),
        }
    }

    pub(super) fn next_move_id(&mut self) -> u16 {
        let id = self.next_move_id;
        self.next_move_id = self.next_move_id.wrapping_add(1).max(1);
        id
    }

    pub(super) fn new_op(&mut self, ticket: Ticket, remaining: Vec<usize>, homing: bool) {
        self.ops.insert(ticket, Operation { remaining, homing });
        self.dirty = true;
    }

    pub(super) fn send(&mut self, request: Request, op: Option<Ticket>, axis: usize, now: Instant) {
        let is_move = matches!(request, Request::Move { .. });
        match self.host.send(request) {
            Ok(id) => {
                if is_move {
                    self.moves_sent += 1;
                    self.move_requests.insert(id);
                }
                self.requests.insert(
                    id,
                    Pending {
                        op,
                        axis,
                        asked: now,
                    },
                );
            }
            Err(_) => {
                if let Some(op) = op {
                    let axis = self.axes[axis].config.axis;
                    self.fail_op(
                        op,
                        StageError::Faulted {
                            axis,
                            reason: "the link's queue is full".into(),
                        },
                    );
                }
            }
        }
    }

    pub(super) fn complete(&mut self, ticket: Ticket, result: Result<Outcome, StageError>) {
        self.completions.push_back(Completion { ticket, result });
    }

    /// Ends an operation with an error; its axes stop being part of it (and a run's steps
    /// still queued in the device are stopped).
    pub(super) fn fail_op(&mut self, op: Ticket, error: StageError) {
        self.end_run(op);
        if self.ops.remove(&op).is_some() {
            for a in self.axes.iter_mut().filter(|a| a.op == Some(op)) {
                a.release();
            }
            self.dirty = true;
            self.complete(op, Err(error));
        }
    }

    /// One axis of an operation finished well; the operation completes with its last axis.
    fn axis_done(&mut self, i: usize) {
        let Some(op) = self.axes[i].op else {
            return;
        };
        self.axes[i].release();
        self.dirty = true;
        let finished = self.ops.get_mut(&op).is_some_and(|o| {
            o.remaining.retain(|&j| j != i);
            o.remaining.is_empty()
        });
        if finished {
            self.ops.remove(&op);
            let report = MoveReport {
                axes: self.axes.iter().map(|a| a.status.clone()).collect(),
            };
            self.complete(op, Ok(Outcome::Motion(report)));
        }
    }

    /// The link went down or the device was reset: every axis needs homing, every operation
    /// and every stop or clear awaiting an answer fails.
    fn link_down(&mut self, error: StageError) {
        self.status.link_up = false;
        for a in &mut self.axes {
            a.status.needs_home = true;
            a.status.homed = false;
            if a.op.is_some() {
                a.status.state = MoveState::Faulted;
            }
            a.release();
        }
        self.dirty = true;
        let mut failed: Vec<Ticket> = self.ops.drain().map(|(t, _)| t).collect();
        failed.sort();
        failed.extend(self.answers.drain(..).map(|(_, t)| t));
        for t in failed {
            self.complete(t, Err(error.clone()));
        }
        self.requests.clear();
        self.move_requests.clear();
        self.runs.clear();
        // A reset device has no trigger configuration, and one behind a lost link may have.
        self.trigger_setup = None;
    }

    fn check_deadlines(&mut self, now: Instant) {
        let overdue = self.axes.iter().any(|a| {
            a.op.is_some() && a.settle_until.is_none() && a.motion_due.is_some_and(|t| now >= t)
        });
        if overdue && self.last_probe.is_none_or(|p| now >= p + PROBE_RECHECK) {
            self.last_probe = Some(now);
            let t = self.us(now);
            self.host.probe_events(t);
        }
        for i in 0..self.axes.len() {
            let a = &self.axes[i];
            let Some(op) = a.op else { continue };
            if a.settle_until.is_some_and(|t| now >= t) {
                self.axes[i].status.state = MoveState::Settled;
                self.axis_done(i);
            } else if a.deadline.is_some_and(|d| now >= d) {
                let axis = a.config.axis;
                self.axes[i].status.state = MoveState::Faulted;
                self.axes[i].status.needs_home = true;
                self.fail_op(op, StageError::Timeout { axis });
            }
        }
        self.check_run_deadlines(now);
    }

    /// Position reads fill idle time only: they never queue ahead of a move, and wait for a
    /// pause in motion (between the moves of a sweep, five reads in the window would hold the
    /// next move back behind them; on a lossy line, for many timeouts).
    fn position_reads_wanted(&self) -> bool {
        self.status.link_up && self.ops.is_empty() && self.host.queued() == 0
    }

    fn read_positions(&mut self, now: Instant) {
        if !self.position_reads_wanted()
            || now < self.last_motion + self.position_poll
            || now < self.last_poll + self.position_poll
        {
            return;
        }
        self.last_poll = now;
        self.request_positions(now);
    }

    fn request_positions(&mut self, now: Instant) {
        for i in 0..self.axes.len() {
            let axis = self.axes[i].config.firmware_axis;
            self.read(Request::GetPosition { axis }, i, now);
        }
    }

    /// Sends a read about axis `i` (no operation waits for it); a full queue skips it, the
    /// next poll asks again.
    fn read(&mut self, request: Request, i: usize, now: Instant) {
        if let Ok(id) = self.host.send(request) {
            let pending = Pending {
                op: None,
                axis: i,
                asked: now,
            };
            self.requests.insert(id, pending);
        }
    }

    fn drain_host_events(&mut self, now: Instant) {
        while let Some(e) = self.host.poll_event() {
            self.host_event(e, now);
        }
    }
}
