//! The device end of the link, sans IO: fed bytes and time, it hands each new request to the
//! firmware exactly once, answers duplicates from its cache, and queues frames to send.

use crate::frame::{encode_frame, FrameDecoder, Header, MAX_FRAME, SEQ_MASK};
use crate::message::{DeviceMessage, Event, EventKind, Request, Status};
use crate::ring::{ByteQueue, Ring};
use crate::{PROTOCOL_VERSION, WINDOW};

/// What the firmware does with a request. Called exactly once per sequenced request.
pub trait Firmware {
    /// Executes `req` and returns the answer (which must answer `req_seq`). Events it causes at
    /// once (a Stopped on EmergencyStop, say) go into `events`.
    fn execute(
        &mut self,
        now_us: u64,
        req_seq: u8,
        req: &Request,
        events: &mut EventSink,
    ) -> DeviceMessage;
    /// Latched fault bits ([`crate::message::fault`]).
    fn faults(&self) -> u8;
}

/// Events raised while executing one request.
#[derive(Debug, Default)]
pub struct EventSink {
    items: Ring<(EventKind, u8, u16, i32, u8), 8>,
}

impl EventSink {
    pub fn push(&mut self, kind: EventKind, axis: u8, move_id: u16, position: i32, code: u8) {
        self.items
            .push_overwrite((kind, axis, move_id, position, code));
    }
}

/// Static facts the device reports in IdentifyReply.
#[derive(Debug, Clone, Copy)]
pub struct DeviceIdentity {
    pub firmware: [u8; 3],
    pub axis_count: u8,
    /// Changes at every boot.
    pub boot_nonce: u32,
}

/// How many past events the device keeps for replay.
pub const EVENT_HISTORY: usize = 128;

#[derive(Debug)]
pub struct Device {
    identity: DeviceIdentity,
    decoder: FrameDecoder,
    /// `None` until the first sync frame after boot.
    expected: Option<u8>,
    /// Last answer per sequence number (index = seq).
    cache: [Option<DeviceMessage>; 16],
    next_event: u16,
    history: Ring<Event, EVENT_HISTORY>,
    tx: ByteQueue<4096>,
    last_rx_us: Option<u64>,
    pub stats: DeviceStats,
}

#[derive(Debug, Default, Clone, Copy)]
pub struct DeviceStats {
    pub executed: u32,
    pub duplicates: u32,
    pub out_of_order: u32,
    pub naks_sent: u32,
    pub bad_frames: u32,
    pub tx_overflow: u32,
}

impl Device {
    pub fn new(identity: DeviceIdentity) -> Device {
        Device {
            identity,
            decoder: FrameDecoder::new(),
            expected: None,
            cache: [None; 16],
            next_event: 0,
            history: Ring::new(),
            tx: ByteQueue::new(),
            last_rx_us: None,
            stats: DeviceStats::default(),
        }
    }

    pub fn identity(&self) -> &DeviceIdentity {
        &self.identity
    }

    /// Device time of the last valid frame from the host.
    pub fn last_rx_us(&self) -> Option<u64> {
        self.last_rx_us
    }

    /// Feeds bytes received from the host.
    pub fn handle_bytes<F: Firmware>(&mut self, now_us: u64, bytes: &[u8], fw: &mut F) {
        // Frames are copied out of the decoder first, then handled.
        let mut frames: Ring<(Header, [u8; MAX_FRAME], usize), 16> = Ring::new();
        for chunk in bytes.chunks(MAX_FRAME) {
            let before = self.decoder.errors;
            self.decoder.feed(chunk, |h, p| {
                let mut copy = [0u8; MAX_FRAME];
                copy[..p.len()].copy_from_slice(p);
                frames.push_overwrite((h, copy, p.len()));
            });
            self.stats.bad_frames += self.decoder.errors - before;
            while let Some((header, payload, len)) = frames.pop() {
                self.last_rx_us = Some(now_us);
                self.handle_frame(now_us, header, &payload[..len], fw);
            }
        }
    }

    fn handle_frame<F: Firmware>(
        &mut self,
        now_us: u64,
        header: Header,
        payload: &[u8],
        fw: &mut F,
    ) {
        let Ok(req) = Request::decode(payload) else {
            self.stats.bad_frames += 1;
            self.send(DeviceMessage::Ack {
                req: header.seq,
                status: Status::BadMessage,
            });
            return;
        };
        if header.unsequenced {
            // Emergency stop needs no handshake: executed at once, sequence state untouched.
            if req == Request::EmergencyStop {
                let answer = self.execute(now_us, header.seq, &req, fw);
                self.send(answer);
            }
            return;
        }
        if header.sync {
            // A retransmitted copy of the sync frame already executed is a duplicate, not a
            // second resynchronisation (which would rewind the sequence).
            let repeat = self.expected.is_some_and(|e| {
                let behind = e.wrapping_sub(header.seq) & SEQ_MASK;
                behind >= 1
                    && behind as usize <= 2 * WINDOW
                    && matches!(
                        self.cache[header.seq as usize],
                        Some(DeviceMessage::IdentifyReply { .. })
                    )
            });
            if !repeat {
                self.expected = Some(header.seq);
                self.cache = [None; 16];
            }
        }
        let Some(expected) = self.expected else {
            self.send(DeviceMessage::Ack {
                req: header.seq,
                status: Status::NotSynced,
            });
            return;
        };
        let behind = expected.wrapping_sub(header.seq) & SEQ_MASK;
        if header.seq == expected {
            let answer = self.execute(now_us, header.seq, &req, fw);
            self.cache[header.seq as usize] = Some(answer);
            self.expected = Some((expected + 1) & SEQ_MASK);
            self.stats.executed += 1;
            self.send(answer);
        } else if behind >= 1 && behind as usize <= 2 * WINDOW {
            // A retransmission of something already executed: answer again, do not execute.
            self.stats.duplicates += 1;
            match self.cache[header.seq as usize] {
                Some(answer) => self.send(answer),
                None => self.send(DeviceMessage::Ack {
                    req: header.seq,
                    status: Status::NotSynced,
                }),
            }
        } else {
            // Ahead of a lost frame: dropped; the host resends in order. A NAK tells it at
            // once, so that it need not wait out its timeout.
            self.stats.out_of_order += 1;
            let ahead = header.seq.wrapping_sub(expected) & SEQ_MASK;
            if ahead as usize <= WINDOW {
                self.send_nak();
            }
        }
    }

    fn execute<F: Firmware>(
        &mut self,
        now_us: u64,
        seq: u8,
        req: &Request,
        fw: &mut F,
    ) -> DeviceMessage {
        let mut sink = EventSink::default();
        let answer = match *req {
            Request::Identify => DeviceMessage::IdentifyReply {
                req: seq,
                protocol_version: PROTOCOL_VERSION,
                firmware: self.identity.firmware,
                boot_nonce: self.identity.boot_nonce,
                axis_count: self.identity.axis_count,
                next_event: self.next_event,
            },
            Request::Ping => DeviceMessage::Pong {
                req: seq,
                device_time_us: now_us,
                boot_nonce: self.identity.boot_nonce,
                next_event: self.next_event,
                faults: fw.faults(),
            },
            Request::GetEvents { from } => match self.replay(from) {
                // Answered with a Pong: its event count tells the host at once whether the
                // replayed frames all arrived.
                Status::Ok => DeviceMessage::Pong {
                    req: seq,
                    device_time_us: now_us,
                    boot_nonce: self.identity.boot_nonce,
                    next_event: self.next_event,
                    faults: fw.faults(),
                },
                status => DeviceMessage::Ack { req: seq, status },
            },
            _ => fw.execute(now_us, seq, req, &mut sink),
        };
        while let Some((kind, axis, move_id, position, code)) = sink.items.pop() {
            self.emit(kind, axis, move_id, position, code);
        }
        answer
    }

    /// Re-sends every event from `from` on.
    fn replay(&mut self, from: u16) -> Status {
        let held = self.history.len() as u16;
        let oldest = self.next_event.wrapping_sub(held);
        let back = self.next_event.wrapping_sub(from);
        if back > held {
            return Status::EventsLost;
        }
        let start = from.wrapping_sub(oldest) as usize;
        for i in start..self.history.len() {
            if let Some(e) = self.history.get(i).copied() {
                self.send(DeviceMessage::Event(e));
            }
        }
        Status::Ok
    }

    /// Raises an event: numbered, kept for replay, and sent.
    pub fn emit(
        &mut self,
        kind: EventKind,
        axis: u8,
        move_id: u16,
        position: i32,
        code: u8,
    ) -> u16 {
        self.emit_at(kind, axis, move_id, position, code, 0)
    }

    /// [`Device::emit`] with the device time the event happened at (us since boot): what a
    /// `Triggered` event carries on the wire.
    pub fn emit_at(
        &mut self,
        kind: EventKind,
        axis: u8,
        move_id: u16,
        position: i32,
        code: u8,
        time_us: u64,
    ) -> u16 {
        let e = Event {
            seq: self.next_event,
            kind,
            axis,
            move_id,
            position,
            code,
            time_us,
        };
        self.next_event = self.next_event.wrapping_add(1);
        self.history.push_overwrite(e);
        self.send(DeviceMessage::Event(e));
        e.seq
    }

    fn send(&mut self, msg: DeviceMessage) {
        let mut payload = [0u8; MAX_FRAME];
        let Some(n) = msg.encode(&mut payload) else {
            return;
        };
        let ack = self.expected.unwrap_or(0);
        let mut frame = [0u8; MAX_FRAME];
        if let Some(len) = encode_frame(Header::seq(ack), &payload[..n], &mut frame) {
            if !self.tx.push_all(&frame[..len]) {
                self.stats.tx_overflow += 1;
            }
        }
    }

    /// A frame with no payload: the expected number alone (PROTOCOL.md section 2).
    fn send_nak(&mut self) {
        let ack = self.expected.unwrap_or(0);
        let mut frame = [0u8; MAX_FRAME];
        if let Some(len) = encode_frame(Header::seq(ack), &[], &mut frame) {
            if !self.tx.push_all(&frame[..len]) {
                self.stats.tx_overflow += 1;
            }
            self.stats.naks_sent += 1;
        }
    }

    /// Moves queued bytes into `out`; returns how many.
    pub fn poll_transmit(&mut self, out: &mut [u8]) -> usize {
        self.tx.drain_into(out)
    }

    pub fn has_pending_transmit(&self) -> bool {
        !self.tx.is_empty()
    }
}
