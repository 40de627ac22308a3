//! The stage over a serial port: cheap async handles ([`SerialStage`]) send commands to one
//! thread that owns the port and the sans-IO [`MotionCore`], and watch the status it publishes.
//!
//! * Everything a caller could get wrong (an unknown or repeated axis, a target that is not
//!   finite or lies past a soft limit, an axis that needs homing or disagrees with the device)
//!   is refused in the handle, before a command exists, so a bad move never reaches the wire.
//! * The thread is a thin loop: it blocks in poll(2) on the port and on a wake socket the
//!   handles write to, until the core's next deadline, and never spins. It opens the port, and
//!   reopens it with back-off after it vanishes, without a restart; why an open failed is
//!   logged once per distinct reason.
//! * Status before answer: the loop publishes the core's status before it answers a caller
//!   (the core holds completions back until its status is taken).

use super::motion::{self, Command, Completion, MotionCore, Outcome, Ticket};
use super::stage::{
    AxisConfig, DeviceInfo, MoveReport, Stage, StageError, StageFuture, StageStatus, TriggerFired,
    TriggerSink, TriggerTiming,
};
use crate::optics::Axis;
use firmware_protocol::host::HostConfig;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;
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

/// A port write blocks at most this long for room in the driver's buffer before the port
/// counts as gone (reads only follow poll(2) saying there are bytes).
const WRITE_TIMEOUT: Duration = Duration::from_millis(100);

/// Who is waiting for a command's completion.
enum Reply {
    Motion(oneshot::Sender<Result<MoveReport, StageError>>),
    Answer(oneshot::Sender<Result<(), StageError>>),
    /// A triggered run: its end, and where its pulses go as they come.
    Run(oneshot::Sender<Result<MoveReport, StageError>>, TriggerSink),
}

enum Request {
    Command(Command, Reply),
    EmergencyStop,
    Shutdown,
}

struct Shared {
    requests: mpsc::Sender<Request>,
    /// One byte written here wakes the thread from poll(2).
    wake: UnixStream,
    status: watch::Receiver<StageStatus>,
    axes: Vec<AxisConfig>,
}

impl Shared {
    fn post(&self, request: Request) -> Result<(), StageError> {
        self.requests
            .send(request)
            .map_err(|_| StageError::Shutdown)?;
        // A full socket already holds a wake-up: nothing is lost by ignoring WouldBlock.
        let _ = (&self.wake).write(&[1]);
        Ok(())
    }
}

impl Drop for Shared {
    fn drop(&mut self) {
        let _ = self.post(Request::Shutdown);
    }
}

/// Handle to the serial stage; clones share one driver thread.
#[derive(Clone)]
pub struct SerialStage {
    shared: Arc<Shared>,
}

impl SerialStage {
    /// Starts the driver thread; it opens the port (and keeps reopening it) by itself.
    pub fn open(options: SerialOptions, axes: Vec<AxisConfig>) -> SerialStage {
        let (tx, rx) = mpsc::channel();
        let (wake, woken) = UnixStream::pair().expect("a socket pair for the stage thread");
        wake.set_nonblocking(true)
            .expect("a non-blocking wake socket");
        woken
            .set_nonblocking(true)
            .expect("a non-blocking wake socket");
        let now = Instant::now();
        let core = MotionCore::new(
            axes.clone(),
            options.link,
            options.position_poll,
            now,
            super::host_time_ms(),
        );
        let initial = StageStatus {
            axes: axes.iter().map(motion::initial_status).collect(),
            ..StageStatus::default()
        };
        let (status_tx, status_rx) = watch::channel(initial);
        let driver = PortLoop {
            backoff: options.reconnect_min,
            next_open: now,
            options,
            core,
            requests: rx,
            woken,
            status: status_tx,
            port: None,
            replies: HashMap::new(),
            last_open_error: None,
        };
        std::thread::Builder::new()
            .name("scheimd-stage".into())
            .spawn(move || driver.run())
            .expect("spawn the stage driver thread");
        SerialStage {
            shared: Arc::new(Shared {
                requests: tx,
                wake,
                status: status_rx,
                axes,
            }),
        }
    }

    /// Waits until the link is up (or `timeout` passes).
    pub async fn wait_connected(&self, timeout: Duration) -> bool {
        let mut rx = self.shared.status.clone();
        tokio::time::timeout(timeout, rx.wait_for(|s| s.link_up))
            .await
            .is_ok_and(|r| r.is_ok())
    }

    fn index_of(&self, axis: Axis) -> Result<usize, StageError> {
        self.shared
            .axes
            .iter()
            .position(|c| c.axis == axis)
            .ok_or(StageError::UnknownAxis { axis })
    }

    async fn motion(&self, command: Command) -> Result<MoveReport, StageError> {
        let (tx, rx) = oneshot::channel();
        self.shared
            .post(Request::Command(command, Reply::Motion(tx)))?;
        rx.await.map_err(|_| StageError::Shutdown)?
    }

    async fn answer(&self, command: Command) -> Result<(), StageError> {
        let (tx, rx) = oneshot::channel();
        self.shared
            .post(Request::Command(command, Reply::Answer(tx)))?;
        rx.await.map_err(|_| StageError::Shutdown)?
    }

    /// The checks of a move that need no device: see the module doc.
    fn checked_targets(&self, targets: &[(Axis, f64)]) -> Result<Vec<(usize, f64)>, StageError> {
        let status = self.shared.status.borrow().clone();
        let mut checked: Vec<(usize, f64)> = Vec::new();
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
        Ok(checked)
    }
}

impl Stage for SerialStage {
    fn axes(&self) -> &[AxisConfig] {
        &self.shared.axes
    }

    fn identify(&self) -> StageFuture<'_, DeviceInfo> {
        Box::pin(async move {
            let want = self.shared.axes.len();
            let mut rx = self.shared.status.clone();
            let described = |s: &StageStatus| {
                s.link_up && s.device.as_ref().is_some_and(|d| d.axes.len() >= want)
            };
            let waited = tokio::time::timeout(Duration::from_secs(5), async {
                rx.wait_for(described).await.map(|s| s.device.clone())
            })
            .await;
            match waited {
                Ok(Ok(device)) => device.ok_or(StageError::LinkDown),
                Ok(Err(_)) => Err(StageError::Shutdown),
                Err(_) => Err(StageError::LinkDown),
            }
        })
    }

    fn home<'a>(&'a self, axes: &'a [Axis]) -> StageFuture<'a, MoveReport> {
        Box::pin(async move {
            let mut idx = Vec::new();
            for &a in axes {
                let i = self.index_of(a)?;
                if idx.contains(&i) {
                    return Err(StageError::DuplicateAxis { axis: a });
                }
                idx.push(i);
            }
            self.motion(Command::Home(idx)).await
        })
    }

    fn move_to<'a>(&'a self, targets: &'a [(Axis, f64)]) -> StageFuture<'a, MoveReport> {
        Box::pin(async move {
            let checked = self.checked_targets(targets)?;
            self.motion(Command::Move(checked)).await
        })
    }

    fn stop(&self) -> StageFuture<'_, ()> {
        Box::pin(self.answer(Command::Stop))
    }

    fn emergency_stop(&self) {
        let _ = self.shared.post(Request::EmergencyStop);
    }

    fn clear_faults(&self) -> StageFuture<'_, ()> {
        Box::pin(self.answer(Command::ClearFaults))
    }

    fn run_triggered<'a>(
        &'a self,
        timing: TriggerTiming,
        steps: &'a [Vec<(Axis, f64)>],
        fired: TriggerSink,
    ) -> StageFuture<'a, MoveReport> {
        Box::pin(async move {
            let mut checked = Vec::with_capacity(steps.len());
            for step in steps {
                checked.push(self.checked_targets(step)?);
            }
            let (tx, rx) = oneshot::channel();
            let command = Command::Run {
                timing,
                steps: checked,
            };
            self.shared
                .post(Request::Command(command, Reply::Run(tx, fired)))?;
            rx.await.map_err(|_| StageError::Shutdown)?
        })
    }

    fn status(&self) -> StageStatus {
        self.shared.status.borrow().clone()
    }

    fn subscribe(&self) -> watch::Receiver<StageStatus> {
        self.shared.status.clone()
    }
}

/// The thread: the port, the core, and the callers waiting on it.
struct PortLoop {
    options: SerialOptions,
    core: MotionCore,
    requests: mpsc::Receiver<Request>,
    woken: UnixStream,
    status: watch::Sender<StageStatus>,
    port: Option<serialport::TTYPort>,
    next_open: Instant,
    backoff: Duration,
    replies: HashMap<Ticket, Reply>,
    /// The reason the last open failed, so that a port that stays missing is logged once.
    last_open_error: Option<String>,
}

impl PortLoop {
    fn run(mut self) {
        let mut buf = [0u8; 1024];
        loop {
            let now = Instant::now();
            if self.port.is_none() && now >= self.next_open {
                self.try_open(now);
            }
            self.core.handle_timeout(now);
            self.transmit(&mut buf);
            self.publish();
            if !self.wait_and_read(&mut buf) {
                return;
            }
        }
    }

    /// Blocks until the port has bytes, a handle wrote to the wake socket, or the next
    /// deadline (the core's, or the next attempt to open the port); feeds what came. Returns
    /// false when the thread should end.
    fn wait_and_read(&mut self, buf: &mut [u8]) -> bool {
        let now = Instant::now();
        let mut until = self.core.poll_timeout();
        if self.port.is_none() {
            until = Some(until.map_or(self.next_open, |t| t.min(self.next_open)));
        }
        // Rounded up to the millisecond: waking early would only loop back into poll.
        let timeout_ms = until.map_or(-1, |t| {
            let us = t.saturating_duration_since(now).as_micros();
            us.div_ceil(1000).min(i32::MAX as u128) as i32
        });
        let mut fds = [
            libc::pollfd {
                fd: self.woken.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
            libc::pollfd {
                fd: self.port.as_ref().map_or(-1, |p| p.as_raw_fd()),
                events: libc::POLLIN,
                revents: 0,
            },
        ];
        // SAFETY: `fds` is a valid array of two pollfd for the length given; a negative fd is
        // ignored by poll(2).
        let n = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, timeout_ms) };
        if n < 0 {
            // EINTR; anything else would be a bug in the arguments above.
            return true;
        }
        if fds[0].revents != 0 {
            let mut sink = [0u8; 64];
            while matches!((&self.woken).read(&mut sink), Ok(n) if n > 0) {}
            if !self.take_requests() {
                return false;
            }
        }
        if fds[1].revents != 0 {
            self.read_port(buf);
        }
        true
    }

    /// Commands from the handles; false on shutdown (or when every handle is gone).
    fn take_requests(&mut self) -> bool {
        loop {
            match self.requests.try_recv() {
                Ok(Request::Command(command, reply)) => {
                    let ticket = self.core.handle_command(command, Instant::now());
                    self.replies.insert(ticket, reply);
                }
                Ok(Request::EmergencyStop) => {
                    self.core.emergency_stop();
                    // At once, ahead of publishing anything.
                    let mut buf = [0u8; 256];
                    self.transmit(&mut buf);
                }
                Ok(Request::Shutdown) | Err(mpsc::TryRecvError::Disconnected) => return false,
                Err(mpsc::TryRecvError::Empty) => return true,
            }
        }
    }

    fn read_port(&mut self, buf: &mut [u8]) {
        let Some(port) = self.port.as_mut() else {
            return;
        };
        match port.read(buf) {
            Ok(0) => {}
            Ok(n) => self.core.handle_bytes(&buf[..n], Instant::now()),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::Interrupted
                ) => {}
            Err(e) => self.port_lost(&e.to_string()),
        }
    }

    fn transmit(&mut self, buf: &mut [u8]) {
        let n = self.core.poll_transmit(Instant::now(), buf);
        if n == 0 {
            return;
        }
        let Some(port) = self.port.as_mut() else {
            return;
        };
        if let Err(e) = port.write_all(&buf[..n]).and_then(|_| port.flush()) {
            self.port_lost(&e.to_string());
        }
    }

    fn try_open(&mut self, now: Instant) {
        let path = self.options.path.to_string_lossy().into_owned();
        match serialport::new(&path, self.options.baud)
            .timeout(WRITE_TIMEOUT)
            .open_native()
        {
            Ok(port) => {
                tracing::info!(port = %path, baud = self.options.baud, "stage port open");
                self.port = Some(port);
                self.backoff = self.options.reconnect_min;
                self.last_open_error = None;
                self.core.handle_port_opened(now);
            }
            Err(e) => {
                let reason = e.to_string();
                if self.last_open_error.as_deref() != Some(reason.as_str()) {
                    tracing::warn!(
                        port = %path,
                        "cannot open the stage port: {reason}; retrying every {:?} at most",
                        self.options.reconnect_max
                    );
                    self.last_open_error = Some(reason);
                }
                self.next_open = now + self.backoff;
                self.backoff = (self.backoff * 2).min(self.options.reconnect_max);
            }
        }
    }

    fn port_lost(&mut self, reason: &str) {
        tracing::warn!(port = %self.options.path.display(), "stage port lost: {reason}");
        let now = Instant::now();
        self.port = None;
        self.next_open = now + self.options.reconnect_min;
        self.core.handle_port_lost(now);
    }

    /// The status first, then the pulses, then the answers (the core holds them back until
    /// the status is taken).
    fn publish(&mut self) {
        loop {
            if let Some(s) = self.core.poll_status() {
                self.status.send_replace(s);
            }
            while let Some(p) = self.core.poll_pulse() {
                if let Some(Reply::Run(_, sink)) = self.replies.get(&p.ticket) {
                    let measured = p
                        .measured
                        .iter()
                        .filter_map(|&(i, v)| self.core.axis(i).map(|c| (c.axis, v)))
                        .collect();
                    let _ = sink.send(TriggerFired {
                        step: p.step,
                        device_time_us: p.device_time_us,
                        pulse: p.pulse,
                        measured,
                    });
                }
            }
            let Some(Completion { ticket, result }) = self.core.poll_completion() else {
                break;
            };
            match (self.replies.remove(&ticket), result) {
                (Some(Reply::Motion(tx) | Reply::Run(tx, _)), Ok(Outcome::Motion(report))) => {
                    let _ = tx.send(Ok(report));
                }
                (Some(Reply::Answer(tx)), Ok(_)) => {
                    let _ = tx.send(Ok(()));
                }
                (Some(Reply::Motion(tx) | Reply::Run(tx, _)), Ok(Outcome::Answered)) => {
                    let _ = tx.send(Err(StageError::Shutdown));
                }
                (Some(Reply::Motion(tx) | Reply::Run(tx, _)), Err(e)) => {
                    let _ = tx.send(Err(e));
                }
                (Some(Reply::Answer(tx)), Err(e)) => {
                    let _ = tx.send(Err(e));
                }
                (None, _) => {}
            }
        }
    }
}
