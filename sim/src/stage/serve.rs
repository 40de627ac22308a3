//! Serving the simulated stage on a pty: the firmware's protocol endpoint behind a real
//! pseudo-terminal, with fault injection on the bytes in both directions, a device-side host
//! watchdog, and a control socket to reset, stall and unplug at run time.
//!
//! Control socket (a Unix stream socket, one command per line, one answer line each):
//!
//! | command            | effect                                                          |
//! |--------------------|-----------------------------------------------------------------|
//! | `reset`            | the device reboots: new boot nonce, axes unhomed, motion lost    |
//! | `stall AXIS`       | the axis's motor stops turning (the firmware detects the stall)  |
//! | `unstall AXIS`     | clears the injected stall                                        |
//! | `unplug MS`        | closes the pty; a new one appears (same `--link` path) after MS  |
//! | `drop-rate P`      | probability that a byte is lost, each direction                  |
//! | `corrupt-rate P`   | probability that a byte has a bit flipped, each direction        |
//! | `latency-ms N`     | one-way delay of every byte                                      |
//! | `miss-trigger K`   | the K-th trigger pulse from now never reaches the camera         |
//! | `truth`            | JSON: physical and measured positions, homed, moving, faults     |
//! | `stats`            | JSON: protocol counters of the device endpoint                   |

use super::axis::AxisSpec;
use super::firmware::{SimFirmware, FIRMWARE_VERSION};
use super::trigger::LineEdge;
use firmware_protocol::device::{Device, DeviceIdentity};
use firmware_protocol::message::fault;
use std::collections::VecDeque;
use std::ffi::CStr;
use std::io::{self, BufRead, BufReader, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Device-side watchdog: moving with no valid frame from the host for this long stops every axis
/// and latches HOST_TIMEOUT.
pub const HOST_TIMEOUT_US: u64 = 2_000_000;

#[derive(Debug, Clone)]
pub struct SimOptions {
    pub axes: Vec<AxisSpec>,
    /// Physical start positions, steps.
    pub start_positions: Vec<f64>,
    pub drop_rate: f64,
    pub corrupt_rate: f64,
    pub latency_ms: f64,
    pub seed: u64,
    /// Simulated seconds per real second.
    pub time_scale: f64,
    /// A stable path kept pointing at the current pty (as udev's /dev/serial/by-id links do).
    pub link: Option<PathBuf>,
    pub control: Option<PathBuf>,
}

impl SimOptions {
    /// These axes at these physical positions (steps) on a clean link: no loss, no
    /// corruption, no latency, seed 1, real time, no stable link path or control socket.
    pub fn new(axes: Vec<AxisSpec>, start_positions: Vec<f64>) -> SimOptions {
        SimOptions {
            axes,
            start_positions,
            drop_rate: 0.0,
            corrupt_rate: 0.0,
            latency_ms: 0.0,
            seed: 1,
            time_scale: 1.0,
            link: None,
            control: None,
        }
    }
}

/// Physical start positions (steps) a little off the middle of each axis's travel, each axis
/// by another amount: nothing sits at its home switch, so a homing has work to do.
pub fn off_centre_positions(axes: &[AxisSpec]) -> Vec<f64> {
    axes.iter()
        .enumerate()
        .map(|(i, s)| (s.min_steps as f64 + s.max_steps as f64) * 0.5 + 137.0 * (i as f64 + 1.0))
        .collect()
}

/// xorshift64*: reproducible fault injection without a dependency.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.max(1))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64) < p
    }
}

/// Byte-level faults and latency for one direction.
#[derive(Debug)]
pub struct FaultyWire {
    pub drop_rate: f64,
    pub corrupt_rate: f64,
    pub latency: Duration,
    queue: VecDeque<(Instant, u8)>,
    pub dropped: u64,
    pub corrupted: u64,
}

impl FaultyWire {
    pub fn new(drop_rate: f64, corrupt_rate: f64, latency: Duration) -> FaultyWire {
        FaultyWire {
            drop_rate,
            corrupt_rate,
            latency,
            queue: VecDeque::new(),
            dropped: 0,
            corrupted: 0,
        }
    }

    pub fn push(&mut self, now: Instant, bytes: &[u8], rng: &mut Rng) {
        for &b in bytes {
            if rng.chance(self.drop_rate) {
                self.dropped += 1;
                continue;
            }
            let b = if rng.chance(self.corrupt_rate) {
                self.corrupted += 1;
                b ^ (1 << (rng.next_u64() % 8))
            } else {
                b
            };
            self.queue.push_back((now + self.latency, b));
        }
    }

    pub fn take_due(&mut self, now: Instant) -> Vec<u8> {
        let mut out = Vec::new();
        while self.queue.front().is_some_and(|(t, _)| *t <= now) {
            out.push(self.queue.pop_front().map(|(_, b)| b).unwrap_or(0));
        }
        out
    }

    pub fn clear(&mut self) {
        self.queue.clear();
    }
}

/// A pseudo-terminal pair: the simulator keeps the master and also holds the slave open, so
/// that the master never reads as hung up while no host has the port open.
pub struct Pty {
    pub master: OwnedFd,
    _slave: OwnedFd,
    pub path: PathBuf,
}

impl Pty {
    pub fn open() -> io::Result<Pty> {
        let mut master = 0;
        let mut slave = 0;
        let mut name = [0 as libc::c_char; 256];
        // SAFETY: openpty writes two fds and a NUL-terminated name of at most 256 bytes into
        // the buffers we pass; termios and winsize may be null.
        let r = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                name.as_mut_ptr(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        if r != 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: both fds were just returned by openpty and are owned by nobody else.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        // SAFETY: `name` is NUL-terminated by openpty.
        let path = PathBuf::from(
            unsafe { CStr::from_ptr(name.as_ptr()) }
                .to_string_lossy()
                .into_owned(),
        );
        // Raw mode: no echo, no line editing, no CR/LF translation of protocol bytes.
        // SAFETY: tcgetattr fills the zeroed termios; cfmakeraw and tcsetattr only read it.
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(slave.as_raw_fd(), &mut t) == 0 {
                libc::cfmakeraw(&mut t);
                libc::tcsetattr(slave.as_raw_fd(), libc::TCSANOW, &t);
            }
            let flags = libc::fcntl(master.as_raw_fd(), libc::F_GETFL);
            libc::fcntl(master.as_raw_fd(), libc::F_SETFL, flags | libc::O_NONBLOCK);
        }
        Ok(Pty {
            master,
            _slave: slave,
            path,
        })
    }

    /// Non-blocking read; `Ok(0)` when nothing is there.
    pub fn read(&self, buf: &mut [u8]) -> io::Result<usize> {
        // SAFETY: reading into a valid buffer of the given length from an fd we own.
        let n = unsafe { libc::read(self.master.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::WouldBlock {
                return Ok(0);
            }
            return Err(e);
        }
        Ok(n as usize)
    }

    /// Blocks until the host has written something or `timeout` passes.
    pub fn wait_readable(&self, timeout: Duration) {
        let mut fd = libc::pollfd {
            fd: self.master.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd for the duration of the call.
        unsafe {
            libc::poll(&mut fd, 1, ms.max(1));
        }
    }

    /// Non-blocking write; bytes that do not fit (nobody reading) are dropped, as on a UART.
    pub fn write(&self, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        // SAFETY: writing from a valid buffer to an fd we own.
        unsafe {
            libc::write(self.master.as_raw_fd(), bytes.as_ptr().cast(), bytes.len());
        }
    }
}

/// The adapter vanishes: the pty closes, the bytes on the wire are lost, the link path goes.
pub(super) fn unplug_adapter(sim: &mut StageSim, pty: &mut Option<Pty>, link: Option<&Path>) {
    *pty = None;
    sim.to_device.clear();
    sim.to_host.clear();
    if let Some(link) = link {
        let _ = std::fs::remove_file(link);
    }
}

/// Plugged back in: a new pty, and the link path pointing at it.
pub(super) fn replug_adapter(link: Option<&Path>) -> io::Result<Pty> {
    let p = Pty::open()?;
    if let Some(link) = link {
        point_link(link, &p.path)?;
    }
    Ok(p)
}

/// Waits for host bytes (or 0.5 ms for the physics), so a request is answered as soon as it
/// arrives rather than at the next tick.
pub(super) fn wait_for_host(pty: &Option<Pty>) {
    match pty {
        Some(p) => p.wait_readable(Duration::from_micros(500)),
        None => std::thread::sleep(Duration::from_micros(500)),
    }
}

pub(super) fn point_link(link: &Path, target: &Path) -> io::Result<()> {
    let tmp = link.with_extension("tmp-link");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)?;
    std::fs::rename(&tmp, link)
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

fn new_nonce(rng: &mut Rng) -> u32 {
    (rng.next_u64() >> 32) as u32
}

/// The whole simulated stage with its link.
pub struct StageSim {
    pub options: SimOptions,
    pub device: Device,
    pub firmware: SimFirmware,
    rng: Rng,
    to_device: FaultyWire,
    to_host: FaultyWire,
    started: Instant,
    boot_us: u64,
    /// Moves started per axis in the boots before this one (the firmware's count restarts at a
    /// reset): with the current boot's, every move the device ever executed.
    moves_before: Vec<u64>,
    /// Trigger pulses fired and not yet put on the line, at this machine's clock.
    pub edges: Vec<LineEdge>,
    /// The axes' physical positions (steps) at this machine's clock, oldest first, not yet
    /// taken into a history: the firmware's breakpoints inside each step, then the positions
    /// at the step's end.
    pub poses: Vec<(Instant, Vec<f64>)>,
    /// `miss-trigger K`: the K-th pulse from now does not reach the camera (a loose trigger
    /// cable); the device still reports it.
    pub miss_pulse: Option<u32>,
}

impl StageSim {
    pub fn new(options: SimOptions) -> StageSim {
        let mut rng = Rng::new(options.seed);
        let nonce = new_nonce(&mut rng);
        let latency = Duration::from_secs_f64(options.latency_ms.max(0.0) / 1e3);
        StageSim {
            device: Device::new(DeviceIdentity {
                firmware: FIRMWARE_VERSION,
                axis_count: options.axes.len() as u8,
                boot_nonce: nonce,
            }),
            firmware: SimFirmware::new(&options.axes, &options.start_positions),
            to_device: FaultyWire::new(options.drop_rate, options.corrupt_rate, latency),
            to_host: FaultyWire::new(options.drop_rate, options.corrupt_rate, latency),
            rng,
            started: Instant::now(),
            boot_us: 0,
            moves_before: vec![0; options.axes.len()],
            edges: Vec::new(),
            poses: Vec::new(),
            miss_pulse: None,
            options,
        }
    }

    /// Simulated microseconds since the simulator started.
    fn sim_us(&self, now: Instant) -> u64 {
        (now.duration_since(self.started).as_secs_f64() * self.options.time_scale * 1e6) as u64
    }

    /// The device reboots: new nonce, axes where they physically are but unhomed, motion lost.
    pub fn reset(&mut self, now: Instant) {
        let nonce = new_nonce(&mut self.rng);
        self.device = Device::new(DeviceIdentity {
            firmware: FIRMWARE_VERSION,
            axis_count: self.options.axes.len() as u8,
            boot_nonce: nonce,
        });
        let physical: Vec<f64> = self.firmware.axes.iter().map(|a| a.physical()).collect();
        for (total, n) in self
            .moves_before
            .iter_mut()
            .zip(&self.firmware.moves_started)
        {
            *total += n;
        }
        self.firmware = SimFirmware::new(&self.options.axes, &physical);
        self.boot_us = self.sim_us(now);
    }

    pub fn truth_json(&self) -> String {
        let axes: Vec<serde_json::Value> = self
            .firmware
            .axes
            .iter()
            .enumerate()
            .map(|(i, a)| {
                serde_json::json!({
                    "name": a.spec.name,
                    "moves_started": self.firmware.moves_started.get(i).copied().unwrap_or(0),
                    "moves_started_total": self.firmware.moves_started.get(i).copied().unwrap_or(0)
                        + self.moves_before.get(i).copied().unwrap_or(0),
                    "physical_steps": a.physical(),
                    "measured_steps": a.measured(),
                    "homed": a.homed,
                    "moving": a.is_moving(),
                    "stalled": a.stall_injected,
                })
            })
            .collect();
        serde_json::json!({
            "boot_nonce": self.device.identity().boot_nonce,
            "faults": self.firmware.faults,
            "axes": axes,
        })
        .to_string()
    }

    fn stats_json(&self) -> String {
        let s = self.device.stats;
        serde_json::json!({
            "executed": s.executed,
            "duplicates": s.duplicates,
            "out_of_order": s.out_of_order,
            "bad_frames": s.bad_frames,
            "bytes_dropped": self.to_device.dropped + self.to_host.dropped,
            "bytes_corrupted": self.to_device.corrupted + self.to_host.corrupted,
        })
        .to_string()
    }

    /// Device time `device_us` on this machine's clock, given that `now` is device time
    /// `now_us` (both since this boot).
    fn local_time(&self, now: Instant, now_us: u64, device_us: u64) -> Instant {
        let back = now_us.saturating_sub(device_us) as f64 / self.options.time_scale.max(1e-9);
        now.checked_sub(Duration::from_secs_f64(back * 1e-6))
            .unwrap_or(now)
    }

    /// One step: bytes in, physics, watchdog, bytes out.
    pub fn step(&mut self, now: Instant, from_host: &[u8], dt_s: f64) -> Vec<u8> {
        let t = self.sim_us(now) - self.boot_us;
        self.to_device.push(now, from_host, &mut self.rng);
        let due = self.to_device.take_due(now);
        self.device.handle_bytes(t, &due, &mut self.firmware);
        let mut raised = self.firmware.tick(dt_s, t);
        for e in std::mem::take(&mut self.firmware.edges) {
            if let Some(k) = self.miss_pulse {
                self.miss_pulse = k.checked_sub(1).filter(|k| *k > 0);
                if k <= 1 {
                    continue;
                }
            }
            self.edges.push(LineEdge {
                at: self.local_time(now, t, e.time_us),
                device_time_us: e.time_us,
                pulse: e.pulse,
            });
        }
        for (time_us, physical) in std::mem::take(&mut self.firmware.breakpoints) {
            let at = self.local_time(now, t, time_us);
            self.poses.push((at, physical));
        }
        self.poses.push((
            now,
            self.firmware.axes.iter().map(|a| a.physical()).collect(),
        ));
        if self.edges.len() > 1024 {
            let extra = self.edges.len() - 1024;
            self.edges.drain(..extra);
        }
        if self.poses.len() > 4096 {
            let extra = self.poses.len() - 4096;
            self.poses.drain(..extra);
        }
        // The watchdog counts real time: a time-scaled simulation must not time the host out
        // faster than a real link would.
        let silent = self.device.last_rx_us().map_or(t, |r| t.saturating_sub(r));
        if self.firmware.any_moving()
            && silent as f64 > HOST_TIMEOUT_US as f64 * self.options.time_scale
        {
            self.firmware.halt_all(fault::HOST_TIMEOUT, &mut raised);
        }
        for (kind, axis, move_id, position, code, time_us) in raised {
            self.device
                .emit_at(kind, axis, move_id, position, code, time_us);
        }
        let mut buf = [0u8; 4096];
        let n = self.device.poll_transmit(&mut buf);
        self.to_host.push(now, &buf[..n], &mut self.rng);
        self.to_host.take_due(now)
    }

    pub(super) fn command(
        &mut self,
        line: &str,
        now: Instant,
        unplug: &mut Option<Duration>,
    ) -> String {
        let mut words = line.split_whitespace();
        let cmd = words.next().unwrap_or("");
        let arg = words.next();
        let num = |a: Option<&str>| {
            a.and_then(|s| s.parse::<f64>().ok())
                .filter(|v| v.is_finite() && *v >= 0.0)
        };
        let axis = |a: Option<&str>, n: usize| {
            a.and_then(|s| {
                s.parse::<usize>()
                    .ok()
                    .filter(|i| *i < n)
                    .or_else(|| self.options.axes.iter().position(|x| x.name == s))
            })
        };
        match cmd {
            "reset" => {
                self.reset(now);
                "ok".into()
            }
            "stall" | "unstall" => match axis(arg, self.firmware.axes.len()) {
                Some(i) => {
                    self.firmware.axes[i].stall_injected = cmd == "stall";
                    "ok".into()
                }
                None => "error: stall needs an axis number or name".into(),
            },
            "unplug" => match num(arg) {
                Some(ms) => {
                    *unplug = Some(Duration::from_secs_f64(ms / 1e3));
                    "ok".into()
                }
                None => "error: unplug needs milliseconds".into(),
            },
            "drop-rate" | "corrupt-rate" => match num(arg).filter(|p| *p <= 1.0) {
                Some(p) => {
                    for w in [&mut self.to_device, &mut self.to_host] {
                        if cmd == "drop-rate" {
                            w.drop_rate = p;
                        } else {
                            w.corrupt_rate = p;
                        }
                    }
                    "ok".into()
                }
                None => format!("error: {cmd} needs a probability in [0, 1]"),
            },
            "latency-ms" => match num(arg) {
                Some(ms) => {
                    for w in [&mut self.to_device, &mut self.to_host] {
                        w.latency = Duration::from_secs_f64(ms / 1e3);
                    }
                    "ok".into()
                }
                None => "error: latency-ms needs milliseconds".into(),
            },
            "miss-trigger" => match arg.and_then(|a| a.parse::<u32>().ok()).filter(|k| *k > 0) {
                Some(k) => {
                    self.miss_pulse = Some(k);
                    "ok".into()
                }
                None => "error: miss-trigger needs which pulse from now (1: the next)".into(),
            },
            "truth" => self.truth_json(),
            "stats" => self.stats_json(),
            "" => "error: empty command".into(),
            other => format!("error: unknown command {other:?}"),
        }
    }
}

/// Serves until SIGINT or SIGTERM. Prints `port: /dev/pts/N` first (and `link:`/`control:`
/// lines when set), flushing stdout so that a parent process can read them at once.
pub fn serve(options: SimOptions) -> io::Result<()> {
    install_signal_handlers();
    let mut sim = StageSim::new(options.clone());
    let mut pty = Some(Pty::open()?);
    let mut out = io::stdout();
    if let Some(p) = &pty {
        writeln!(out, "port: {}", p.path.display())?;
        if let Some(link) = &options.link {
            point_link(link, &p.path)?;
            writeln!(out, "link: {}", link.display())?;
        }
    }
    let listener = match &options.control {
        Some(path) => {
            let _ = std::fs::remove_file(path);
            let l = UnixListener::bind(path)?;
            l.set_nonblocking(true)?;
            writeln!(out, "control: {}", path.display())?;
            Some(l)
        }
        None => None,
    };
    out.flush()?;
    // Each control connection with the part of a line received so far.
    let mut clients: Vec<(BufReader<UnixStream>, String)> = Vec::new();
    let mut replug_at: Option<Instant> = None;
    let mut last = Instant::now();
    let mut buf = [0u8; 4096];
    while !STOP.load(Ordering::SeqCst) {
        let now = Instant::now();
        let dt = now.duration_since(last).as_secs_f64() * options.time_scale;
        last = now;
        let mut from_host = Vec::new();
        if let Some(p) = &pty {
            loop {
                match p.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => from_host.extend_from_slice(&buf[..n]),
                    Err(_) => break,
                }
            }
        }
        let to_host = sim.step(now, &from_host, dt);
        // No camera on this process's line: the pulses go nowhere, and no one looks back.
        sim.edges.clear();
        sim.poses.clear();
        if let Some(p) = &pty {
            p.write(&to_host);
        }
        // Control connections.
        if let Some(l) = &listener {
            while let Ok((stream, _)) = l.accept() {
                let _ = stream.set_nonblocking(true);
                clients.push((BufReader::new(stream), String::new()));
            }
        }
        let mut unplug = None;
        clients.retain_mut(|(c, partial)| {
            // read_line appends what it got before WouldBlock, so a line split across reads is
            // kept until its newline arrives.
            match c.read_line(partial) {
                Ok(0) => false,
                Ok(_) if partial.ends_with('\n') => {
                    let line = std::mem::take(partial);
                    let answer = sim.command(line.trim(), now, &mut unplug);
                    let stream = c.get_mut();
                    let _ = stream.set_nonblocking(false);
                    let _ = writeln!(stream, "{answer}");
                    let _ = stream.set_nonblocking(true);
                    true
                }
                Ok(_) => true,
                Err(e) => e.kind() == io::ErrorKind::WouldBlock,
            }
        });
        if let Some(d) = unplug {
            unplug_adapter(&mut sim, &mut pty, options.link.as_deref());
            replug_at = Some(now + d);
        }
        if replug_at.is_some_and(|t| now >= t) {
            replug_at = None;
            let p = replug_adapter(options.link.as_deref())?;
            writeln!(out, "port: {}", p.path.display())?;
            out.flush()?;
            pty = Some(p);
        }
        wait_for_host(&pty);
    }
    if let Some(link) = &options.link {
        let _ = std::fs::remove_file(link);
    }
    if let Some(path) = &options.control {
        let _ = std::fs::remove_file(path);
    }
    Ok(())
}
