//! The link harness shared by the lossy-link tests and the throughput bench: a Host and a
//! Device over a seeded lossy in-memory serial line, on a virtual clock.
#![allow(dead_code)]

use firmware_protocol::device::{Device, DeviceIdentity, EventSink, Firmware};
use firmware_protocol::host::{Host, HostConfig, HostEvent, HostStats};
use firmware_protocol::message::{DeviceMessage, EventKind, Request, Status};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;

/// Firmware that records what it executed and raises one MotionDone per Move.
#[derive(Default)]
pub struct Recorder {
    pub executed: Vec<u16>,
}

impl Firmware for Recorder {
    fn execute(
        &mut self,
        _now: u64,
        seq: u8,
        req: &Request,
        events: &mut EventSink,
    ) -> DeviceMessage {
        if let Request::Move {
            move_id,
            axis,
            target,
        } = *req
        {
            self.executed.push(move_id);
            events.push(EventKind::MotionDone, axis, move_id, target, 0);
        }
        DeviceMessage::Ack {
            req: seq,
            status: Status::Ok,
        }
    }
    fn faults(&self) -> u8 {
        0
    }
}

/// One direction of a serial line: bytes in order, each lost, corrupted or (per write)
/// duplicated at random, delivered after a latency and, with `byte_us`, no faster than the
/// line's baud rate.
pub struct Channel {
    rng: SmallRng,
    drop: f64,
    corrupt: f64,
    duplicate: f64,
    latency_us: u64,
    /// Time on the wire per byte (87 us at 115200 baud, 8N1); 0 for an unlimited line.
    byte_us: f64,
    /// When the line is next free, for `byte_us`.
    free_at: f64,
    in_flight: VecDeque<(u64, u8)>,
}

impl Channel {
    pub fn new(seed: u64, line: &Line) -> Channel {
        Channel {
            rng: SmallRng::seed_from_u64(seed),
            drop: line.drop,
            corrupt: line.corrupt,
            duplicate: line.duplicate,
            latency_us: 800,
            byte_us: line.byte_us,
            free_at: 0.0,
            in_flight: VecDeque::new(),
        }
    }

    pub fn write(&mut self, now: u64, bytes: &[u8]) {
        let copies = if self.rng.gen_bool(self.duplicate) {
            2
        } else {
            1
        };
        for _ in 0..copies {
            for &b in bytes {
                // The byte occupies the line whether or not it arrives.
                self.free_at = self.free_at.max(now as f64) + self.byte_us;
                if self.rng.gen_bool(self.drop) {
                    continue;
                }
                let b = if self.rng.gen_bool(self.corrupt) {
                    b ^ (1 << self.rng.gen_range(0..8))
                } else {
                    b
                };
                let jitter = self.rng.gen_range(0..200);
                let at = self.free_at as u64 + self.latency_us + jitter;
                // Bytes keep their order on a serial line.
                let at = self.in_flight.back().map_or(at, |&(t, _)| at.max(t));
                self.in_flight.push_back((at, b));
            }
        }
    }

    pub fn read(&mut self, now: u64) -> Vec<u8> {
        let mut out = Vec::new();
        while self.in_flight.front().is_some_and(|&(t, _)| t <= now) {
            out.push(self.in_flight.pop_front().unwrap().1);
        }
        out
    }
}

/// The line's faults, the same both ways.
#[derive(Debug, Clone, Copy, Default)]
pub struct Line {
    pub drop: f64,
    pub corrupt: f64,
    pub duplicate: f64,
    pub byte_us: f64,
}

pub struct Outcome {
    pub executed: Vec<u16>,
    pub answered: Vec<u16>,
    pub events: Vec<u16>,
    pub spurious: Vec<HostEvent>,
    pub simulated_s: f64,
    pub host: HostStats,
    pub srtt_us: Option<f64>,
}

/// `commands` Moves over a line, the host's queue kept topped up; runs until every one is
/// answered and its event delivered. `config` is the host's; its link timeout should be long
/// (at 5 % byte loss four round trips in five fail, and 1.5 s of silence comes by chance now
/// and then: the tests are about exactly-once delivery).
pub fn run(commands: u16, seed: u64, line: Line, config: HostConfig) -> Outcome {
    let mut host = Host::new(config, 0);
    let mut device = Device::new(DeviceIdentity {
        firmware: [0, 1, 0],
        axis_count: 1,
        boot_nonce: 0xC0FFEE,
    });
    let mut fw = Recorder::default();
    let mut to_device = Channel::new(seed, &line);
    let mut to_host = Channel::new(seed ^ 0x5555, &line);
    let mut next_cmd: u16 = 0;
    let mut answered = Vec::new();
    let mut events = Vec::new();
    let mut spurious = Vec::new();
    let mut connected = false;
    let mut now: u64 = 0;
    let mut buf = [0u8; 4096];
    while (answered.len() < commands as usize || events.len() < commands as usize)
        && now < 36_000_000_000
    {
        now += 250;
        // Keep the host's queue topped up.
        while connected && next_cmd < commands && host.queued() < 8 {
            host.send(Request::Move {
                move_id: next_cmd,
                axis: 0,
                target: next_cmd as i32,
            })
            .unwrap();
            next_cmd += 1;
        }
        let rx = to_device.read(now);
        device.handle_bytes(now, &rx, &mut fw);
        let n = device.poll_transmit(&mut buf);
        to_host.write(now, &buf[..n]);
        let rx = to_host.read(now);
        host.handle_bytes(now, &rx);
        if now >= host.poll_timeout() {
            host.handle_timeout(now);
        }
        let n = host.poll_transmit(now, &mut buf);
        to_device.write(now, &buf[..n]);
        while let Some(e) = host.poll_event() {
            match e {
                HostEvent::Connected { .. } if !connected => connected = true,
                HostEvent::Response {
                    request: Request::Move { move_id, .. },
                    message:
                        DeviceMessage::Ack {
                            status: Status::Ok, ..
                        },
                    ..
                } => answered.push(move_id),
                HostEvent::DeviceEvent(ev) if ev.kind == EventKind::MotionDone => {
                    events.push(ev.move_id)
                }
                HostEvent::Heartbeat { .. } => {}
                other => spurious.push(other),
            }
        }
    }
    Outcome {
        executed: fw.executed,
        answered,
        events,
        spurious,
        simulated_s: now as f64 / 1e6,
        host: host.stats,
        srtt_us: host.srtt_us(),
    }
}

/// PROTOCOL.md, which the tests read their vectors from.
pub const SPEC: &str = include_str!("../../PROTOCOL.md");

/// One line of the spec's ```vectors block: direction, bytes, and the two descriptions.
pub struct SpecVector {
    pub host_to_device: bool,
    pub bytes: Vec<u8>,
    pub header: String,
    pub message: String,
}

/// Every vector in PROTOCOL.md, in order.
pub fn spec_vectors() -> Vec<SpecVector> {
    let block = SPEC
        .split("```vectors")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("a vectors block in PROTOCOL.md");
    block
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|line| {
            let mut parts = line.split('|').map(str::trim);
            let mut words = parts.next().unwrap_or_default().split_whitespace();
            let host_to_device = words.next() == Some("h2d");
            SpecVector {
                host_to_device,
                bytes: words
                    .map(|w| u8::from_str_radix(w, 16).expect("hex in a vector"))
                    .collect(),
                header: parts.next().unwrap_or_default().to_string(),
                message: parts.next().unwrap_or_default().to_string(),
            }
        })
        .collect()
}
