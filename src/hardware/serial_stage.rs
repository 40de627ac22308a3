//! The stage over a serial port: one thread owns the port and the protocol's sans-IO host
//! endpoint (firmware-protocol) and runs the per-axis move state machines; cheap async handles
//! send it commands and watch its status.
//!
//! * Soft limits and `needs_home` are checked in the handle, before a command exists, so a bad
//!   move never reaches the wire.
//! * Each move gets a deadline from its distance and the axis's velocity and acceleration; it is
//!   "settled" only when the device reports the axis in position, plus the settle time.
//! * A device reset, a stall, a fault, a lost link or an unplugged port put every affected axis
//!   in `needs_home`; the port is reopened with back-off, without a restart.

use super::stage::{
    AxisConfig, AxisStatus, DeviceAxis, DeviceInfo, MoveReport, MoveState, Stage, StageError,
    StageStatus,
};
use crate::optics::Axis;
use firmware_protocol::host::{FailReason, Host, HostConfig, HostEvent, RequestId};
use firmware_protocol::message::{flag, DeviceMessage, EventKind, Request, Status, ALL_AXES};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, watch};

/// Options of the serial driver.
#[derive(Debug, Clone)]
pub struct SerialOptions {
    pub path: PathBuf,
    pub baud: u32,
    pub link: HostConfig,
    /// How often every axis's position is read while the link is up.
    pub position_poll: Duration,
    /// Back-off between attempts to reopen a vanished port: first and largest.
    pub reconnect_min: Duration,
    pub reconnect_max: Duration,
}

impl SerialOptions {
    pub fn new(path: impl Into<PathBuf>) -> SerialOptions {
        SerialOptions {
            path: path.into(),
            baud: 115_200,
            link: HostConfig::default(),
            position_poll: Duration::from_millis(250),
            reconnect_min: Duration::from_millis(20),
            reconnect_max: Duration::from_secs(1),
        }
    }
}

type Reply = oneshot::Sender<Result<MoveReport, StageError>>;

enum Command {
    Move {
        targets: Vec<(usize, f64)>,
        reply: Reply,
    },
    Home {
        axes: Vec<usize>,
        reply: Reply,
    },
    Stop {
        reply: oneshot::Sender<Result<(), StageError>>,
    },
    EmergencyStop,
    ClearFaults {
        reply: oneshot::Sender<Result<(), StageError>>,
    },
    Shutdown,
}

struct Shared {
    commands: mpsc::Sender<Command>,
    status: watch::Receiver<StageStatus>,
    axes: Vec<AxisConfig>,
}

/// Handle to the serial stage; clones share one driver thread.
#[derive(Clone)]
pub struct SerialStage {
    shared: Arc<Shared>,
}

impl Drop for Shared {
    fn drop(&mut self) {
        let _ = self.commands.send(Command::Shutdown);
    }
}

impl SerialStage {
    /// Starts the driver thread; it opens the port (and keeps reopening it) by itself.
    pub fn open(options: SerialOptions, axes: Vec<AxisConfig>) -> SerialStage {
        let (tx, rx) = mpsc::channel();
        let initial = StageStatus {
            axes: axes.iter().map(|c| initial_status(c.axis)).collect(),
            ..StageStatus::default()
        };
        let (status_tx, status_rx) = watch::channel(initial);
        let driver = Driver::new(options, axes.clone(), rx, status_tx);
        std::thread::Builder::new()
            .name("scheimd-stage".into())
            .spawn(move || driver.run())
            .expect("spawn the stage driver thread");
        SerialStage {
            shared: Arc::new(Shared {
                commands: tx,
                status: status_rx,
                axes,
            }),
        }
    }

    /// The configured soft limits of an axis (degrees or mm).
    pub fn soft_limits(&self, axis: Axis) -> Option<(f64, f64)> {
        self.shared
            .axes
            .iter()
            .find(|c| c.axis == axis)
            .map(|c| (c.soft_min, c.soft_max))
    }

    fn index_of(&self, axis: Axis) -> Result<usize, StageError> {
        self.shared
            .axes
            .iter()
            .position(|c| c.axis == axis)
            .ok_or(StageError::UnknownAxis { axis })
    }

    /// Waits until the link is up (or `timeout` passes).
    pub async fn wait_connected(&self, timeout: Duration) -> bool {
        let mut rx = self.shared.status.clone();
        tokio::time::timeout(timeout, rx.wait_for(|s| s.link_up))
            .await
            .is_ok_and(|r| r.is_ok())
    }

    async fn call(&self, make: impl FnOnce(Reply) -> Command) -> Result<MoveReport, StageError> {
        let (tx, rx) = oneshot::channel();
        self.shared
            .commands
            .send(make(tx))
            .map_err(|_| StageError::Shutdown)?;
        rx.await.map_err(|_| StageError::Shutdown)?
    }
}

fn initial_status(axis: Axis) -> AxisStatus {
    AxisStatus {
        axis,
        setpoint: f64::NAN,
        measured: f64::NAN,
        homed: false,
        needs_home: true,
        state: MoveState::Idle,
        device_time_us: 0,
        host_time_ms: 0,
    }
}

impl Stage for SerialStage {
    async fn identify(&self) -> Result<DeviceInfo, StageError> {
        let want = self.shared.axes.len();
        let mut rx = self.shared.status.clone();
        let described =
            |s: &StageStatus| s.link_up && s.device.as_ref().is_some_and(|d| d.axes.len() >= want);
        let waited = tokio::time::timeout(Duration::from_secs(5), async {
            rx.wait_for(described).await.map(|s| s.device.clone())
        })
        .await;
        match waited {
            Ok(Ok(device)) => device.ok_or(StageError::LinkDown),
            Ok(Err(_)) => Err(StageError::Shutdown),
            Err(_) => Err(StageError::LinkDown),
        }
    }

    async fn home(&self, axes: &[Axis]) -> Result<MoveReport, StageError> {
        let mut idx = Vec::new();
        for &a in axes {
            let i = self.index_of(a)?;
            if idx.contains(&i) {
                return Err(StageError::DuplicateAxis { axis: a });
            }
            idx.push(i);
        }
        self.call(|reply| Command::Home { axes: idx, reply }).await
    }

    async fn move_to(&self, targets: &[(Axis, f64)]) -> Result<MoveReport, StageError> {
        // Everything a caller could get wrong is refused here, before any byte is sent.
        let status = self.shared.status.borrow().clone();
        let mut checked = Vec::new();
        for &(axis, value) in targets {
            let i = self.index_of(axis)?;
            if checked.iter().any(|(j, _)| *j == i) {
                return Err(StageError::DuplicateAxis { axis });
            }
            if !value.is_finite() {
                return Err(StageError::NotFinite { axis });
            }
            let c = &self.shared.axes[i];
            if value < c.soft_min || value > c.soft_max {
                return Err(StageError::SoftLimit {
                    axis,
                    value,
                    min: c.soft_min,
                    max: c.soft_max,
                });
            }
            let name = axis.to_string();
            if let Some(detail) = status
                .config_errors
                .iter()
                .find(|e| e.starts_with(&format!("{name}:")))
            {
                return Err(StageError::ConfigMismatch {
                    axis,
                    detail: detail[name.len() + 1..].trim().to_string(),
                });
            }
            if status.axes[i].needs_home {
                return Err(StageError::NeedsHome { axis });
            }
            checked.push((i, value));
        }
        if !status.link_up {
            return Err(StageError::LinkDown);
        }
        self.call(|reply| Command::Move {
            targets: checked,
            reply,
        })
        .await
    }

    async fn stop(&self) -> Result<(), StageError> {
        let (tx, rx) = oneshot::channel();
        self.shared
            .commands
            .send(Command::Stop { reply: tx })
            .map_err(|_| StageError::Shutdown)?;
        rx.await.map_err(|_| StageError::Shutdown)?
    }

    fn emergency_stop(&self) {
        let _ = self.shared.commands.send(Command::EmergencyStop);
    }

    async fn clear_faults(&self) -> Result<(), StageError> {
        let (tx, rx) = oneshot::channel();
        self.shared
            .commands
            .send(Command::ClearFaults { reply: tx })
            .map_err(|_| StageError::Shutdown)?;
        rx.await.map_err(|_| StageError::Shutdown)?
    }

    fn status(&self) -> StageStatus {
        self.shared.status.borrow().clone()
    }

    fn subscribe(&self) -> watch::Receiver<StageStatus> {
        self.shared.status.clone()
    }
}

/// One operation (a move or a homing) over one or more axes.
struct Operation {
    reply: Option<Reply>,
    /// Axis indices still to finish.
    remaining: Vec<usize>,
    homing: bool,
}

/// Per-axis runtime state in the driver thread.
struct AxisRuntime {
    config: AxisConfig,
    status: AxisStatus,
    /// The operation this axis belongs to, its move id, deadline and settle time.
    op: Option<usize>,
    move_id: u16,
    deadline: Option<Instant>,
    settle_until: Option<Instant>,
    /// When the move's profile ends: past it with no MotionDone, the event may have been lost
    /// and the link is asked for it at once (`Host::probe_events`).
    motion_due: Option<Instant>,
    /// When homing last completed: position reports requested before then are stale.
    homed_at: Option<Instant>,
    /// Since when the driver knows this axis's position from something newer than a report
    /// asked for earlier: a move or homing issued, a device event. A position report asked
    /// for before then describes the past (on a lossy line it may be a cached answer to a
    /// retransmitted request, arriving after the move's MotionDone) and must not overwrite it.
    known_since: Option<Instant>,
}

struct Driver {
    options: SerialOptions,
    axes: Vec<AxisRuntime>,
    commands: mpsc::Receiver<Command>,
    status_tx: watch::Sender<StageStatus>,
    status: StageStatus,
    port: Option<Box<dyn serialport::SerialPort>>,
    host: Host,
    started: Instant,
    next_open: Instant,
    backoff: Duration,
    ops: HashMap<usize, Operation>,
    next_op: usize,
    next_move_id: u16,
    /// What each in-flight request is for (operation, axis) and when it was queued.
    requests: HashMap<RequestId, (Option<usize>, usize, Instant)>,
    /// The requests in `requests` that are moves, for the exactly-once counters.
    move_requests: std::collections::HashSet<RequestId>,
    moves_sent: u64,
    moves_acknowledged: u64,
    stop_replies: Vec<(RequestId, oneshot::Sender<Result<(), StageError>>)>,
    last_poll: Instant,
    /// When the last move or homing was asked for: position reads wait for a pause in motion.
    last_motion: Instant,
    first_connection: bool,
    /// Per axis: the next position report may clear `needs_home` from the device's own homed
    /// flag (only right after the first connection).
    trust_homed: Vec<bool>,
    dirty: bool,
}

fn status_text(s: Status) -> &'static str {
    match s {
        Status::Ok => "ok",
        Status::UnknownAxis => "unknown axis",
        Status::OutOfTravel => "target outside the axis travel",
        Status::NotHomed => "axis not homed",
        Status::Faulted => "a fault is latched",
        Status::Busy => "axis busy",
        Status::BadMessage => "bad message",
        Status::NotSynced => "device not synchronised",
        Status::EventsLost => "events lost",
    }
}

impl Driver {
    fn new(
        options: SerialOptions,
        axes: Vec<AxisConfig>,
        commands: mpsc::Receiver<Command>,
        status_tx: watch::Sender<StageStatus>,
    ) -> Driver {
        let started = Instant::now();
        let status = status_tx.borrow().clone();
        Driver {
            host: Host::new(options.link, 0),
            backoff: options.reconnect_min,
            options,
            axes: axes
                .into_iter()
                .map(|config| AxisRuntime {
                    status: initial_status(config.axis),
                    config,
                    op: None,
                    move_id: 0,
                    deadline: None,
                    settle_until: None,
                    motion_due: None,
                    homed_at: None,
                    known_since: None,
                })
                .collect(),
            commands,
            status_tx,
            status,
            port: None,
            started,
            next_open: started,
            ops: HashMap::new(),
            next_op: 1,
            next_move_id: 1,
            requests: HashMap::new(),
            move_requests: Default::default(),
            moves_sent: 0,
            moves_acknowledged: 0,
            stop_replies: Vec::new(),
            last_poll: started,
            last_motion: started,
            first_connection: true,
            trust_homed: Vec::new(),
            dirty: true,
        }
    }

    fn now_us(&self) -> u64 {
        self.started.elapsed().as_micros() as u64
    }

    fn run(mut self) {
        let mut buf = [0u8; 1024];
        loop {
            let now = Instant::now();
            if self.port.is_none() && now >= self.next_open {
                self.try_open(now);
            }
            // Bytes in.
            let mut lost = false;
            if let Some(port) = self.port.as_mut() {
                match port.read(&mut buf) {
                    Ok(0) => {}
                    Ok(n) => {
                        let t = self.started.elapsed().as_micros() as u64;
                        self.host.handle_bytes(t, &buf[..n]);
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::TimedOut
                                | std::io::ErrorKind::WouldBlock
                                | std::io::ErrorKind::Interrupted
                        ) => {}
                    Err(_) => lost = true,
                }
            } else {
                std::thread::sleep(Duration::from_millis(2));
            }
            if lost {
                self.port_lost(now);
            }
            let t = self.now_us();
            if self.port.is_some() && t >= self.host.poll_timeout() {
                self.host.handle_timeout(t);
            }
            // Commands from the handles.
            loop {
                match self.commands.try_recv() {
                    Ok(Command::Shutdown) | Err(mpsc::TryRecvError::Disconnected) => return,
                    Ok(cmd) => self.command(cmd, now),
                    Err(mpsc::TryRecvError::Empty) => break,
                }
            }
            while let Some(e) = self.host.poll_event() {
                self.host_event(e, now);
            }
            self.check_deadlines(now);
            // Position reads fill idle time only: they never queue ahead of a move, and wait
            // for a pause in motion (between the moves of a sweep, five reads in the window
            // would hold the next move back behind them; on a lossy line, for many timeouts).
            let paused = now.duration_since(self.last_motion) >= self.options.position_poll;
            let idle = self.ops.is_empty() && self.host.queued() == 0;
            if self.status.link_up
                && idle
                && paused
                && now.duration_since(self.last_poll) >= self.options.position_poll
            {
                self.last_poll = now;
                for i in 0..self.axes.len() {
                    let axis = self.axes[i].config.firmware_axis;
                    if let Ok(id) = self.host.send(Request::GetPosition { axis }) {
                        self.requests.insert(id, (None, i, Instant::now()));
                    }
                }
            }
            // Bytes out.
            let t = self.now_us();
            let n = self.host.poll_transmit(t, &mut buf);
            if n > 0 {
                if let Some(port) = self.port.as_mut() {
                    if port
                        .write_all(&buf[..n])
                        .and_then(|_| port.flush())
                        .is_err()
                    {
                        self.port_lost(now);
                    }
                }
            }
            self.publish();
        }
    }

    fn try_open(&mut self, now: Instant) {
        let opened = serialport::new(self.options.path.to_string_lossy(), self.options.baud)
            .timeout(Duration::from_millis(1))
            .open();
        match opened {
            Ok(port) => {
                self.port = Some(port);
                self.backoff = self.options.reconnect_min;
                self.status.connections += 1;
                let t = self.now_us();
                self.host.reset_link(t);
                self.dirty = true;
            }
            Err(_) => {
                self.next_open = now + self.backoff;
                self.backoff = (self.backoff * 2).min(self.options.reconnect_max);
            }
        }
    }

    fn port_lost(&mut self, now: Instant) {
        self.port = None;
        self.next_open = now + self.options.reconnect_min;
        self.link_down(StageError::LinkDown);
        // Forget the old link: what was in flight fails, a new sync starts on the next port.
        let t = self.now_us();
        self.host.reset_link(t);
        while let Some(e) = self.host.poll_event() {
            if let HostEvent::Failed { id, .. } = e {
                self.requests.remove(&id);
                self.move_requests.remove(&id);
            }
        }
    }

    /// The link went down or the device was reset: every axis needs homing and every operation
    /// fails.
    fn link_down(&mut self, error: StageError) {
        self.status.link_up = false;
        for a in &mut self.axes {
            a.status.needs_home = true;
            a.status.homed = false;
            if a.op.is_some() {
                a.status.state = MoveState::Faulted;
            }
            a.op = None;
            a.deadline = None;
            a.settle_until = None;
        }
        self.dirty = true;
        self.publish();
        for (_, mut op) in self.ops.drain() {
            if let Some(r) = op.reply.take() {
                let _ = r.send(Err(error.clone()));
            }
        }
        for (_, r) in self.stop_replies.drain(..) {
            let _ = r.send(Err(error.clone()));
        }
        self.requests.clear();
        self.move_requests.clear();
        self.dirty = true;
    }

    fn command(&mut self, cmd: Command, now: Instant) {
        if matches!(cmd, Command::Move { .. } | Command::Home { .. }) {
            self.last_motion = now;
        }
        match cmd {
            Command::Move { targets, reply } => {
                if !self.status.link_up {
                    let _ = reply.send(Err(StageError::LinkDown));
                    return;
                }
                for &(i, _) in &targets {
                    let a = &self.axes[i];
                    if a.status.needs_home {
                        let _ = reply.send(Err(StageError::NeedsHome {
                            axis: a.config.axis,
                        }));
                        return;
                    }
                    if a.op.is_some() {
                        let _ = reply.send(Err(StageError::Busy {
                            axis: a.config.axis,
                        }));
                        return;
                    }
                }
                let op = self.new_op(reply, targets.iter().map(|t| t.0).collect(), false);
                for (i, value) in targets {
                    let steps = self.axes[i].config.to_steps(value);
                    let move_id = self.next_move_id();
                    let a = &mut self.axes[i];
                    a.known_since = Some(now);
                    let distance = (value - a.status.measured).abs();
                    let distance = if distance.is_finite() {
                        distance
                    } else {
                        a.config.soft_max - a.config.soft_min
                    };
                    // Deadline: twice the profile time, plus the link's worst case.
                    let budget = 2.0 * a.config.move_time_s(distance)
                        + 2.0
                        + a.config.settle_ms as f64 / 1e3;
                    a.deadline = Some(now + Duration::from_secs_f64(budget));
                    // The profile's time, and a millisecond for the device's step loop.
                    a.motion_due =
                        Some(now + Duration::from_secs_f64(a.config.move_time_s(distance) + 1e-3));
                    a.op = Some(op);
                    a.move_id = move_id;
                    a.settle_until = None;
                    a.status.state = MoveState::Accepted;
                    a.status.setpoint = value;
                    let request = Request::Move {
                        move_id,
                        axis: a.config.firmware_axis,
                        target: steps,
                    };
                    self.send(request, Some(op), i);
                }
            }
            Command::Home { axes, reply } => {
                if !self.status.link_up {
                    let _ = reply.send(Err(StageError::LinkDown));
                    return;
                }
                if let Some(&i) = axes.iter().find(|&&i| self.axes[i].op.is_some()) {
                    let _ = reply.send(Err(StageError::Busy {
                        axis: self.axes[i].config.axis,
                    }));
                    return;
                }
                let op = self.new_op(reply, axes.clone(), true);
                for i in axes {
                    let move_id = self.next_move_id();
                    let a = &mut self.axes[i];
                    let travel = (a.config.soft_max - a.config.soft_min).abs() * 2.0;
                    let budget = 4.0 * a.config.move_time_s(travel) + 5.0;
                    a.deadline = Some(now + Duration::from_secs_f64(budget));
                    a.op = Some(op);
                    a.move_id = move_id;
                    // A homing's length is unknown: the heartbeat finds a lost HomingDone.
                    a.motion_due = None;
                    a.known_since = Some(now);
                    a.status.state = MoveState::Accepted;
                    let request = Request::Home {
                        move_id,
                        axis: a.config.firmware_axis,
                    };
                    self.send(request, Some(op), i);
                }
            }
            // A stop or a clear with no link would wait for an answer that cannot come (the
            // host queues requests until a device answers its sync): refused at once.
            Command::Stop { reply } | Command::ClearFaults { reply } if !self.status.link_up => {
                let _ = reply.send(Err(StageError::LinkDown));
            }
            Command::Stop { reply } => match self.host.send(Request::Stop { axis: ALL_AXES }) {
                Ok(id) => self.stop_replies.push((id, reply)),
                Err(_) => {
                    let _ = reply.send(Err(StageError::LinkDown));
                }
            },
            Command::ClearFaults { reply } => match self.host.send(Request::ClearFaults) {
                Ok(id) => self.stop_replies.push((id, reply)),
                Err(_) => {
                    let _ = reply.send(Err(StageError::LinkDown));
                }
            },
            Command::EmergencyStop => {
                self.host.emergency_stop();
                let t = self.now_us();
                let n = {
                    let mut buf = [0u8; 256];
                    let n = self.host.poll_transmit(t, &mut buf);
                    if let Some(port) = self.port.as_mut() {
                        let _ = port.write_all(&buf[..n]);
                    }
                    n
                };
                let _ = n;
            }
            Command::Shutdown => {}
        }
    }

    fn next_move_id(&mut self) -> u16 {
        let id = self.next_move_id;
        self.next_move_id = self.next_move_id.wrapping_add(1).max(1);
        id
    }

    fn new_op(&mut self, reply: Reply, remaining: Vec<usize>, homing: bool) -> usize {
        let id = self.next_op;
        self.next_op += 1;
        self.ops.insert(
            id,
            Operation {
                reply: Some(reply),
                remaining,
                homing,
            },
        );
        self.dirty = true;
        id
    }

    fn send(&mut self, request: Request, op: Option<usize>, axis: usize) {
        let is_move = matches!(request, Request::Move { .. });
        match self.host.send(request) {
            Ok(id) => {
                if is_move {
                    self.moves_sent += 1;
                    self.move_requests.insert(id);
                }
                self.requests.insert(id, (op, axis, Instant::now()));
            }
            Err(_) => {
                if let Some(op) = op {
                    let ax = self.axes[axis].config.axis;
                    self.fail_op(
                        op,
                        StageError::Faulted {
                            axis: ax,
                            reason: "the link's queue is full".into(),
                        },
                    );
                }
            }
        }
    }

    /// Ends an operation with an error; its axes stop being part of it.
    fn fail_op(&mut self, op: usize, error: StageError) {
        if let Some(mut o) = self.ops.remove(&op) {
            for a in &mut self.axes {
                if a.op == Some(op) {
                    a.op = None;
                    a.deadline = None;
                    a.settle_until = None;
                }
            }
            self.dirty = true;
            self.publish();
            if let Some(r) = o.reply.take() {
                let _ = r.send(Err(error));
            }
        }
        self.dirty = true;
    }

    /// One axis of an operation finished well.
    fn axis_done(&mut self, i: usize) {
        let Some(op) = self.axes[i].op.take() else {
            return;
        };
        self.axes[i].deadline = None;
        self.axes[i].settle_until = None;
        let finished = match self.ops.get_mut(&op) {
            Some(o) => {
                o.remaining.retain(|&j| j != i);
                o.remaining.is_empty()
            }
            None => false,
        };
        if finished {
            // The status a caller reads after the reply must already show the result.
            self.dirty = true;
            self.publish();
            if let Some(mut o) = self.ops.remove(&op) {
                let report = MoveReport {
                    axes: self.axes.iter().map(|a| a.status.clone()).collect(),
                };
                let _ = o.homing;
                if let Some(r) = o.reply.take() {
                    let _ = r.send(Ok(report));
                }
            }
        }
        self.dirty = true;
    }

    fn axis_index(&self, firmware_axis: u8) -> Option<usize> {
        self.axes
            .iter()
            .position(|a| a.config.firmware_axis == firmware_axis)
    }

    fn host_event(&mut self, e: HostEvent, now: Instant) {
        match e {
            HostEvent::Connected {
                boot_nonce,
                protocol_version,
                firmware,
                axis_count,
            } => {
                self.status.device = Some(DeviceInfo {
                    protocol_version,
                    firmware_version: format!("{}.{}.{}", firmware[0], firmware[1], firmware[2]),
                    boot_nonce,
                    axis_count,
                    axes: Vec::new(),
                });
                self.status.config_errors.clear();
                for i in 0..self.axes.len() {
                    let axis = self.axes[i].config.firmware_axis;
                    if axis >= axis_count {
                        self.status.config_errors.push(format!(
                            "{}: firmware axis {axis} does not exist (the device has {axis_count})",
                            self.axes[i].config.axis
                        ));
                    } else if let Ok(id) = self.host.send(Request::AxisInfo { axis }) {
                        self.requests.insert(id, (None, i, Instant::now()));
                    }
                }
                let reset = self.status.boot_nonce.is_some_and(|n| n != boot_nonce);
                if reset {
                    self.status.resets += 1;
                }
                self.status.boot_nonce = Some(boot_nonce);
                self.status.link_up = true;
                self.trust_homed = vec![self.first_connection; self.axes.len()];
                self.first_connection = false;
                // Positions are never restored blindly: on the first connection the device's
                // own homed flag is believed; after a reset or a lost link, nothing is.
                for i in 0..self.axes.len() {
                    let axis = self.axes[i].config.firmware_axis;
                    if let Ok(id) = self.host.send(Request::GetPosition { axis }) {
                        self.requests.insert(id, (None, i, Instant::now()));
                    }
                }
                self.dirty = true;
            }
            HostEvent::DeviceReset { .. } => {
                self.status.resets += 1;
                self.first_connection = false;
                self.link_down(StageError::DeviceReset);
            }
            HostEvent::LinkLost => {
                self.first_connection = false;
                self.link_down(StageError::LinkDown);
            }
            HostEvent::EventsLost => {
                // Motion events may be gone: nothing moving can be trusted.
                self.first_connection = false;
                let moving: Vec<usize> = self
                    .axes
                    .iter()
                    .enumerate()
                    .filter(|(_, a)| a.op.is_some())
                    .map(|(i, _)| i)
                    .collect();
                for i in moving {
                    self.axes[i].status.needs_home = true;
                    let axis = self.axes[i].config.axis;
                    if let Some(op) = self.axes[i].op {
                        self.fail_op(
                            op,
                            StageError::Faulted {
                                axis,
                                reason: "device events were lost".into(),
                            },
                        );
                    }
                }
            }
            HostEvent::Failed { id, reason, .. } => {
                self.move_requests.remove(&id);
                if let Some((Some(op), i, _)) = self.requests.remove(&id) {
                    let error = match reason {
                        FailReason::DeviceReset => StageError::DeviceReset,
                        _ => StageError::LinkDown,
                    };
                    self.axes[i].status.needs_home = true;
                    self.fail_op(op, error);
                }
            }
            HostEvent::Heartbeat { faults, .. } => {
                if self.status.faults != faults {
                    self.status.faults = faults;
                    self.dirty = true;
                }
            }
            HostEvent::Response { id, message, .. } => self.response(id, message, now),
            HostEvent::DeviceEvent(ev) => self.device_event(ev, now),
        }
    }

    fn response(&mut self, id: RequestId, message: DeviceMessage, _now: Instant) {
        if let Some(pos) = self.stop_replies.iter().position(|(r, _)| *r == id) {
            let (_, reply) = self.stop_replies.remove(pos);
            let _ = reply.send(Ok(()));
            return;
        }
        let Some((op, i, asked)) = self.requests.remove(&id) else {
            return;
        };
        match message {
            DeviceMessage::PositionReply {
                setpoint,
                measured,
                device_time_us,
                flags,
                ..
            } => {
                let a = &mut self.axes[i];
                if a.known_since.is_some_and(|t| asked < t) {
                    // Older than what the driver already knows (see `known_since`).
                    return;
                }
                a.status.measured = a.config.to_units(measured);
                if a.op.is_none() {
                    a.status.setpoint = a.config.to_units(setpoint);
                }
                a.status.device_time_us = device_time_us;
                a.status.host_time_ms = super::host_time_ms();
                let device_homed = flags & flag::HOMED != 0;
                let trust = self
                    .trust_homed
                    .get_mut(i)
                    .map(std::mem::take)
                    .unwrap_or(false);
                // A report asked for before the last homing finished says nothing about now.
                let stale = a.homed_at.is_some_and(|t| asked < t);
                if !stale {
                    if trust && device_homed && a.op.is_none() {
                        a.status.needs_home = false;
                    }
                    if !device_homed {
                        a.status.needs_home = true;
                    }
                    a.status.homed = device_homed && !a.status.needs_home;
                }
                self.dirty = true;
            }
            DeviceMessage::AxisInfoReply {
                axis,
                kind,
                steps_per_kilounit,
                min_steps,
                max_steps,
                max_velocity,
                max_accel,
                ..
            } => {
                use firmware_protocol::message::axis_kind;
                let c = &self.axes[i].config;
                let steps_per_unit = steps_per_kilounit as f64 / 1000.0;
                let mut problems = Vec::new();
                if (steps_per_unit - c.steps_per_unit).abs() > 1e-3 * c.steps_per_unit {
                    problems.push(format!(
                        "steps_per_unit is {} in the config, {steps_per_unit} on the device",
                        c.steps_per_unit
                    ));
                }
                let want_kind = if c.axis.is_angular() {
                    axis_kind::ROTARY
                } else {
                    axis_kind::LINEAR
                };
                if kind != want_kind {
                    problems.push(
                        "the device reports the other kind of axis (rotary or linear)".into(),
                    );
                }
                if c.to_steps(c.soft_min) < min_steps || c.to_steps(c.soft_max) > max_steps {
                    problems.push(format!(
                        "soft limits [{}, {}] reach outside the device's travel [{}, {}]",
                        c.soft_min,
                        c.soft_max,
                        c.to_units(min_steps),
                        c.to_units(max_steps)
                    ));
                }
                let name = c.axis;
                for p in problems {
                    self.status.config_errors.push(format!("{name}: {p}"));
                }
                if let Some(dev) = self.status.device.as_mut() {
                    dev.axes.push(DeviceAxis {
                        firmware_axis: axis,
                        kind: if kind == axis_kind::ROTARY {
                            "rotary"
                        } else {
                            "linear"
                        }
                        .into(),
                        steps_per_unit,
                        min_steps,
                        max_steps,
                        max_velocity_steps: max_velocity,
                        max_accel_steps: max_accel,
                    });
                }
                self.dirty = true;
            }
            DeviceMessage::Ack {
                status: Status::Ok, ..
            } => {
                if self.move_requests.remove(&id) {
                    self.moves_acknowledged += 1;
                    self.dirty = true;
                }
                let a = &mut self.axes[i];
                if op.is_some() && a.op == op {
                    a.status.state = if matches!(a.status.state, MoveState::Accepted)
                        && self.ops.get(&op.unwrap_or(0)).is_some_and(|o| o.homing)
                    {
                        MoveState::Homing
                    } else {
                        MoveState::Moving
                    };
                    self.dirty = true;
                }
            }
            DeviceMessage::Ack { status, .. } => {
                if let Some(op) = op {
                    let axis = self.axes[i].config.axis;
                    self.axes[i].status.state = MoveState::Idle;
                    if status == Status::NotHomed {
                        self.axes[i].status.needs_home = true;
                    }
                    self.fail_op(
                        op,
                        StageError::Rejected {
                            axis,
                            reason: status_text(status).into(),
                        },
                    );
                }
            }
            _ => {}
        }
    }

    fn device_event(&mut self, ev: firmware_protocol::message::Event, now: Instant) {
        let Some(i) = self.axis_index(ev.axis) else {
            return;
        };
        let a = &mut self.axes[i];
        let ours = a.op.is_some() && a.move_id == ev.move_id;
        a.status.measured = a.config.to_units(ev.position);
        a.known_since = Some(now);
        a.status.host_time_ms = super::host_time_ms();
        self.dirty = true;
        match ev.kind {
            EventKind::MotionDone if ours => {
                a.status.state = MoveState::Moving;
                a.settle_until = Some(now + Duration::from_millis(a.config.settle_ms));
            }
            EventKind::HomingDone => {
                a.homed_at = Some(now);
                a.status.homed = true;
                a.status.needs_home = false;
                a.status.measured = a.config.to_units(0);
                a.status.setpoint = a.status.measured;
                if ours {
                    a.status.state = MoveState::Settled;
                    self.axis_done(i);
                }
            }
            EventKind::Stopped => {
                a.status.state = MoveState::Stopped;
                if ev.code != 0 {
                    a.status.needs_home = true;
                }
                if ours {
                    let axis = a.config.axis;
                    if let Some(op) = a.op {
                        self.fail_op(
                            op,
                            StageError::Faulted {
                                axis,
                                reason: "stopped before the target".into(),
                            },
                        );
                    }
                }
            }
            EventKind::Fault | EventKind::LimitHit => {
                a.status.state = MoveState::Faulted;
                a.status.needs_home = true;
                a.status.homed = false;
                let axis = a.config.axis;
                let reason = if ev.kind == EventKind::LimitHit {
                    "limit switch hit"
                } else {
                    "stall or fault"
                };
                if let Some(op) = a.op {
                    self.fail_op(
                        op,
                        StageError::Faulted {
                            axis,
                            reason: reason.into(),
                        },
                    );
                }
            }
            _ => {}
        }
    }

    fn check_deadlines(&mut self, now: Instant) {
        let overdue = self.axes.iter().any(|a| {
            a.op.is_some() && a.settle_until.is_none() && a.motion_due.is_some_and(|t| now >= t)
        });
        if overdue {
            let t = self.now_us();
            self.host.probe_events(t);
        }
        for i in 0..self.axes.len() {
            let a = &self.axes[i];
            if a.settle_until.is_some_and(|t| now >= t) {
                self.axes[i].status.state = MoveState::Settled;
                self.axis_done(i);
                continue;
            }
            if a.op.is_some() && a.deadline.is_some_and(|d| now >= d) {
                let axis = a.config.axis;
                let op = a.op.unwrap_or(0);
                self.axes[i].status.state = MoveState::Faulted;
                self.axes[i].status.needs_home = true;
                self.fail_op(op, StageError::Timeout { axis });
            }
        }
    }

    fn publish(&mut self) {
        if !self.dirty {
            return;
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
        let s = self.status.clone();
        self.status_tx.send_replace(s);
    }
}
