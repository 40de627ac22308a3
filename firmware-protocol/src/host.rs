//! The host end of the link, sans IO (the quinn-proto shape): `send` requests, feed received
//! bytes with `handle_bytes`, call `handle_timeout` when `poll_timeout` says, write what
//! `poll_transmit` gives, and read what happened from `poll_event`. Time is microseconds on any
//! monotonic clock, passed in.

use crate::frame::{encode_frame, FrameDecoder, Header, MAX_FRAME, SEQ_MASK};
use crate::message::{DeviceMessage, Event, Request, Status};
use crate::ring::{ByteQueue, Ring};
use crate::WINDOW;

/// Timing (PROTOCOL.md, "Timing").
/// Requests that may wait for the window.
const QUEUE: usize = 32;
/// Events the host holds for its caller.
const EVENTS: usize = 128;
/// Room the event ring keeps for what it must never drop: the answer (`Response` or `Failed`)
/// owed to every request queued or in flight, and a few link changes. Heartbeats and device
/// events stop short of it (see [`Host::has_room_for_news`]).
const EVENTS_RESERVED: usize = QUEUE + WINDOW + 4;

#[derive(Debug, Clone, Copy)]
pub struct HostConfig {
    /// A Ping is sent this often.
    pub heartbeat_us: u64,
    /// No valid frame from the device for this long: the link is lost.
    pub link_timeout_us: u64,
    /// Retransmission timeout before any round trip was measured.
    pub rto_initial_us: u64,
    /// Each retransmission of a frame doubles its timeout, up to this many times the current
    /// estimate (and `rto_max_us`). 1, no doubling, by default: a serial line has no
    /// congestion to back off from, a frame is lost to noise and the next try is as likely to
    /// pass as the first; the estimate already carries four deviations of margin, and a dead
    /// device is declared lost after `link_timeout_us` however often it was asked.
    pub backoff_limit: u64,
    pub rto_min_us: u64,
    pub rto_max_us: u64,
    /// Resend at once what the device's frames show lost (PROTOCOL.md section 2, "Fast
    /// retransmission"), instead of waiting for the timeout. Off only to measure the gain.
    pub fast_retransmit: bool,
}

impl Default for HostConfig {
    fn default() -> Self {
        HostConfig {
            heartbeat_us: 100_000,
            link_timeout_us: 1_500_000,
            rto_initial_us: 100_000,
            backoff_limit: 1,
            rto_min_us: 10_000,
            // A serial line has no congestion to back off from; the cap only keeps a dead
            // device from being flooded.
            rto_max_us: 200_000,
            fast_retransmit: true,
        }
    }
}

/// Handle of a request given to [`Host::send`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RequestId(pub u32);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailReason {
    /// The device was reset (new boot nonce, or it answered NotSynced).
    DeviceReset,
    /// Nothing valid came from the device for `link_timeout_us`, or the host reset the link.
    LinkLost,
    /// The request queue was flushed before the request could be sent.
    Flushed,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HostEvent {
    /// The link is synchronised with a device.
    Connected {
        boot_nonce: u32,
        protocol_version: u8,
        firmware: [u8; 3],
        axis_count: u8,
    },
    /// The answer to a request.
    Response {
        id: RequestId,
        request: Request,
        message: DeviceMessage,
    },
    /// A request that will never be answered.
    Failed {
        id: RequestId,
        request: Request,
        reason: FailReason,
    },
    /// A device event, in order, each exactly once.
    DeviceEvent(Event),
    /// Events were lost beyond replay: the host must re-read the device state.
    EventsLost,
    /// The device rebooted.
    DeviceReset {
        boot_nonce: Option<u32>,
    },
    LinkLost,
    /// A heartbeat answer.
    Heartbeat {
        device_time_us: u64,
        faults: u8,
    },
}

/// How many events past a gap the host holds back while it waits for the replay.
const REORDER: usize = 32;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Origin {
    User(RequestId),
    Sync,
    Ping,
    Replay,
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    origin: Origin,
    request: Request,
    seq: u8,
    frame: [u8; MAX_FRAME],
    len: usize,
    first_sent_us: u64,
    last_sent_us: u64,
    rto_us: u64,
    retransmitted: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LinkState {
    /// Waiting for the answer to the sync Identify.
    Syncing,
    Up,
}

/// Link counters, for diagnostics and the efficiency figures.
#[derive(Debug, Default, Clone, Copy)]
pub struct HostStats {
    pub frames_sent: u64,
    pub retransmits: u64,
    pub bytes_sent: u64,
    pub payload_bytes_sent: u64,
    pub bytes_received: u64,
    pub payload_bytes_received: u64,
    pub bad_frames: u64,
    pub resyncs: u64,
    /// Of `retransmits`, those sent before their timeout: on a NAK, or on an acknowledgement
    /// that passed a request whose answer never came.
    pub fast_retransmits: u64,
    /// NAK frames received (the device dropped a frame ahead of a lost one).
    pub naks_received: u64,
    /// GetEvents sent to fill a gap in the device's events.
    pub replays: u64,
    /// GetEvents sent or resent by [`Host::probe_events`].
    pub probes: u64,
    /// Heartbeats not reported because the caller had not taken its events (the next one
    /// follows in a heartbeat period).
    pub heartbeats_dropped: u64,
    /// Device events left with the device because the caller had not taken its events; they
    /// are asked for again (`GetEvents`) once there is room, so none is lost.
    pub events_deferred: u64,
}

#[derive(Debug)]
pub struct Host {
    config: HostConfig,
    state: LinkState,
    next_seq: u8,
    window: [Option<Slot>; WINDOW],
    queue: Ring<(RequestId, Request), QUEUE>,
    next_id: u32,
    srtt_us: Option<f64>,
    rttvar_us: f64,
    rto_us: u64,
    last_rx_us: u64,
    last_ping_us: u64,
    link_lost_reported: bool,
    boot_nonce: Option<u32>,
    next_event: Option<u16>,
    /// A replay of lost events is wanted from this event on (sent when the window has room).
    replay_wanted: Option<u16>,
    /// Events that arrived ahead of a gap, by distance past `next_event` (index 0 = 1 ahead).
    reorder: [Option<Event>; REORDER],
    /// A GetEvents is in flight.
    replay_pending: bool,
    decoder: FrameDecoder,
    events: Ring<HostEvent, EVENTS>,
    tx: ByteQueue<2048>,
    pub stats: HostStats,
}

impl Host {
    /// A host that starts synchronising at once.
    pub fn new(config: HostConfig, now_us: u64) -> Host {
        let mut h = Host {
            config,
            state: LinkState::Syncing,
            next_seq: 0,
            window: [None; WINDOW],
            queue: Ring::new(),
            next_id: 1,
            srtt_us: None,
            rttvar_us: 0.0,
            rto_us: config.rto_initial_us,
            last_rx_us: now_us,
            last_ping_us: now_us,
            link_lost_reported: false,
            boot_nonce: None,
            next_event: None,
            replay_wanted: None,
            reorder: [None; REORDER],
            replay_pending: false,
            decoder: FrameDecoder::new(),
            events: Ring::new(),
            tx: ByteQueue::new(),
            stats: HostStats::default(),
        };
        h.start_sync(now_us);
        h
    }

    pub fn is_connected(&self) -> bool {
        self.state == LinkState::Up
    }

    pub fn boot_nonce(&self) -> Option<u32> {
        self.boot_nonce
    }

    /// Asks for any device events past the last one received (`GetEvents` from the next one
    /// expected), now rather than at the next heartbeat: for a caller that knows an event is
    /// due (a move whose profile has run out), so that a lost `MotionDone` costs a round trip,
    /// not heartbeats. Answered with the missing events, if any, and a Pong. While one is
    /// unanswered, calling again resends it, at most once a round trip. Does nothing before
    /// the link is up.
    pub fn probe_events(&mut self, now_us: u64) {
        if self.state != LinkState::Up {
            return;
        }
        let Some(from) = self.next_event else { return };
        if let Some(i) = self
            .window
            .iter()
            .position(|s| s.is_some_and(|s| s.origin == Origin::Replay))
        {
            let Some(s) = self.window[i] else { return };
            let interval = self
                .srtt_us
                .map_or(self.rto_us, |srtt| srtt as u64)
                .max(self.config.rto_min_us / 4);
            if now_us.saturating_sub(s.last_sent_us) >= interval {
                self.stats.probes += 1;
                self.fast_resend(i, now_us);
            }
            return;
        }
        if self.replay_pending || self.window_used() >= WINDOW {
            return;
        }
        self.replay_pending = true;
        self.stats.probes += 1;
        self.send_internal(Origin::Replay, Request::GetEvents { from }, now_us);
    }

    /// Smoothed round-trip time, once measured.
    pub fn srtt_us(&self) -> Option<f64> {
        self.srtt_us
    }

    /// Queues a request. Fails when 32 are already waiting.
    pub fn send(&mut self, request: Request) -> Result<RequestId, Request> {
        let id = RequestId(self.next_id);
        self.queue.push((id, request)).map_err(|(_, r)| r)?;
        self.next_id = self.next_id.wrapping_add(1).max(1);
        Ok(id)
    }

    /// Sends an emergency stop outside the sequence, three times, ahead of everything queued.
    /// It needs no handshake: a device that has just booted obeys it too.
    pub fn emergency_stop(&mut self) {
        let mut payload = [0u8; 8];
        let Some(n) = Request::EmergencyStop.encode(&mut payload) else {
            return;
        };
        let header = Header {
            seq: 0,
            sync: false,
            unsequenced: true,
        };
        let mut frame = [0u8; MAX_FRAME];
        if let Some(len) = encode_frame(header, &payload[..n], &mut frame) {
            for _ in 0..3 {
                self.push_tx(&frame[..len], n);
            }
        }
    }

    /// Forgets the link (after the port was reopened, say): everything outstanding fails with
    /// `LinkLost` and a new synchronisation starts.
    pub fn reset_link(&mut self, now_us: u64) {
        self.fail_all(FailReason::LinkLost);
        self.decoder = FrameDecoder::new();
        self.tx.clear();
        self.last_rx_us = now_us;
        self.link_lost_reported = false;
        self.start_sync(now_us);
    }

    fn start_sync(&mut self, now_us: u64) {
        self.state = LinkState::Syncing;
        self.stats.resyncs += 1;
        self.next_event = None;
        self.replay_wanted = None;
        self.reorder = [None; REORDER];
        self.replay_pending = false;
        let seq = self.next_seq;
        self.next_seq = (seq + 1) & SEQ_MASK;
        self.transmit_new(Origin::Sync, Request::Identify, seq, true, now_us);
    }

    fn fail_all(&mut self, reason: FailReason) {
        for slot in self.window.iter_mut() {
            if let Some(s) = slot.take() {
                if let Origin::User(id) = s.origin {
                    self.events.push_overwrite(HostEvent::Failed {
                        id,
                        request: s.request,
                        reason,
                    });
                }
            }
        }
        while let Some((id, request)) = self.queue.pop() {
            self.events.push_overwrite(HostEvent::Failed {
                id,
                request,
                reason,
            });
        }
    }

    fn transmit_new(&mut self, origin: Origin, request: Request, seq: u8, sync: bool, now_us: u64) {
        let mut payload = [0u8; MAX_FRAME];
        let Some(n) = request.encode(&mut payload) else {
            return;
        };
        let mut frame = [0u8; MAX_FRAME];
        let header = Header {
            seq,
            sync,
            unsequenced: false,
        };
        let Some(len) = encode_frame(header, &payload[..n], &mut frame) else {
            return;
        };
        let Some(free) = self.window.iter_mut().find(|s| s.is_none()) else {
            return;
        };
        *free = Some(Slot {
            origin,
            request,
            seq,
            frame,
            len,
            first_sent_us: now_us,
            last_sent_us: now_us,
            rto_us: self.rto_us,
            retransmitted: false,
        });
        self.push_tx(&frame[..len], n);
    }

    fn push_tx(&mut self, frame: &[u8], payload_len: usize) {
        if self.tx.push_all(frame) {
            self.stats.frames_sent += 1;
            self.stats.bytes_sent += frame.len() as u64;
            self.stats.payload_bytes_sent += payload_len as u64;
        }
    }

    /// How far the sequence numbers in flight span: from the oldest unanswered to the next to
    /// be used. Answers can retire slots out of order, so the count of slots alone does not
    /// bound it; keeping the span within `WINDOW` keeps every retransmission within the
    /// device's duplicate horizon.
    fn window_used(&self) -> usize {
        self.window
            .iter()
            .flatten()
            .map(|s| (self.next_seq.wrapping_sub(s.seq) & SEQ_MASK) as usize)
            .max()
            .unwrap_or(0)
    }

    /// Sends queued requests while the window has room. While a replay of lost events is
    /// outstanding no new request goes out, so that the device's event history cannot overrun
    /// before the host has caught up.
    fn fill_window(&mut self, now_us: u64) {
        if self.state != LinkState::Up {
            return;
        }
        // A wish that the events since arrived have fulfilled is dropped; one for a gap still
        // open starts at the first event still missing.
        if let (Some(from), Some(next)) = (self.replay_wanted, self.next_event) {
            if from != next {
                self.replay_wanted = self.reorder.iter().any(|e| e.is_some()).then_some(next);
            }
        }
        if let Some(from) = self.replay_wanted {
            if !self.replay_pending && self.window_used() < WINDOW {
                self.replay_wanted = None;
                self.replay_pending = true;
                self.stats.replays += 1;
                self.send_internal(Origin::Replay, Request::GetEvents { from }, now_us);
            }
        }
        if self.replay_pending || self.replay_wanted.is_some() {
            return;
        }
        while self.window_used() < WINDOW {
            let Some((id, request)) = self.queue.pop() else {
                break;
            };
            let seq = self.next_seq;
            self.next_seq = (seq + 1) & SEQ_MASK;
            self.transmit_new(Origin::User(id), request, seq, false, now_us);
        }
    }

    fn send_internal(&mut self, origin: Origin, request: Request, now_us: u64) {
        if self.state != LinkState::Up || self.window_used() >= WINDOW {
            return;
        }
        let seq = self.next_seq;
        self.next_seq = (seq + 1) & SEQ_MASK;
        self.transmit_new(origin, request, seq, false, now_us);
    }

    /// Feeds bytes received from the device.
    pub fn handle_bytes(&mut self, now_us: u64, bytes: &[u8]) {
        self.stats.bytes_received += bytes.len() as u64;
        let mut frames: Ring<(Header, [u8; MAX_FRAME], usize), 16> = Ring::new();
        for chunk in bytes.chunks(MAX_FRAME) {
            let before = self.decoder.errors;
            self.decoder.feed(chunk, |h, p| {
                let mut copy = [0u8; MAX_FRAME];
                copy[..p.len()].copy_from_slice(p);
                frames.push_overwrite((h, copy, p.len()));
            });
            self.stats.bad_frames += (self.decoder.errors - before) as u64;
            while let Some((header, payload, len)) = frames.pop() {
                self.last_rx_us = now_us;
                self.link_lost_reported = false;
                self.stats.payload_bytes_received += len as u64;
                if len == 0 {
                    self.handle_nak(now_us, header.seq);
                    continue;
                }
                match DeviceMessage::decode(&payload[..len]) {
                    Ok(msg) => self.handle_message(now_us, msg),
                    Err(_) => self.stats.bad_frames += 1,
                }
                // The frame's CRC held, so its acknowledgement is the device's: read it after
                // the message, which may have answered a request it passes.
                self.handle_ack(now_us, header.seq);
            }
        }
        self.fill_window(now_us);
    }

    /// An acknowledgement `ack` (the number the device expects next) passes every request it
    /// is ahead of: those were executed. One among them still unanswered had its answer lost
    /// (the line keeps the device's frames in order, and the answer went before this frame):
    /// it is resent at once, and the device answers the duplicate from its cache.
    fn handle_ack(&mut self, now_us: u64, ack: u8) {
        if !self.config.fast_retransmit || self.state != LinkState::Up {
            return;
        }
        for i in 0..WINDOW {
            let Some(s) = self.window[i] else { continue };
            let passed = ack.wrapping_sub(s.seq) & SEQ_MASK;
            if passed >= 1 && passed as usize <= WINDOW {
                self.fast_resend(i, now_us);
            }
        }
    }

    /// A NAK: the device dropped a frame ahead of `expected`, so the frame numbered `expected`
    /// was lost and every later one in flight was dropped. They are resent in order (go back
    /// N from `expected`).
    fn handle_nak(&mut self, now_us: u64, expected: u8) {
        self.stats.naks_received += 1;
        if !self.config.fast_retransmit || self.state != LinkState::Up {
            return;
        }
        self.handle_ack(now_us, expected);
        // A NAK for a frame no longer outstanding is stale (the resend already arrived).
        if !self.window.iter().flatten().any(|s| s.seq == expected) {
            return;
        }
        for ahead in 0..WINDOW as u8 {
            let seq = expected.wrapping_add(ahead) & SEQ_MASK;
            if let Some(i) = self
                .window
                .iter()
                .position(|s| s.is_some_and(|s| s.seq == seq))
            {
                self.fast_resend(i, now_us);
            }
        }
    }

    /// Resends slot `i` now, unless it went out within the last half round trip: what
    /// arrives that soon after a resend was caused by frames sent before it (every NAK of the
    /// frames behind it says the same), and would resend it again. The first NAK or
    /// acknowledgement after a send comes a whole round trip later, so it is never held back.
    /// Its timeout is not doubled: nothing timed out.
    fn fast_resend(&mut self, i: usize, now_us: u64) {
        let Some(mut s) = self.window[i] else { return };
        let guard = self
            .srtt_us
            .map_or(self.rto_us / 2, |srtt| (srtt / 2.0) as u64);
        if now_us.saturating_sub(s.last_sent_us) < guard {
            return;
        }
        s.last_sent_us = now_us;
        s.retransmitted = true;
        self.window[i] = Some(s);
        self.stats.retransmits += 1;
        self.stats.fast_retransmits += 1;
        self.push_tx(&s.frame[..s.len], s.len - crate::frame::MIN_FRAME);
    }

    fn handle_message(&mut self, now_us: u64, msg: DeviceMessage) {
        if let DeviceMessage::Event(e) = msg {
            self.handle_event(now_us, e);
            return;
        }
        let Some(req) = msg.req() else { return };
        let Some(index) = self
            .window
            .iter()
            .position(|s| s.is_some_and(|s| s.seq == req))
        else {
            // An answer to something no longer outstanding (a duplicate): ignore.
            return;
        };
        let slot = self.window[index].take().expect("slot present");
        if !slot.retransmitted {
            self.sample_rtt(now_us.saturating_sub(slot.first_sent_us));
        }
        if let DeviceMessage::Ack {
            status: Status::NotSynced,
            ..
        } = msg
        {
            // The device has booted since we synchronised: whatever was in flight is lost,
            // this request included (it was not executed).
            if let Origin::User(id) = slot.origin {
                self.events.push_overwrite(HostEvent::Failed {
                    id,
                    request: slot.request,
                    reason: FailReason::DeviceReset,
                });
            }
            self.device_reset(now_us, None);
            return;
        }
        match slot.origin {
            Origin::Sync => self.handle_sync_reply(now_us, msg, slot),
            Origin::Ping => {
                if let DeviceMessage::Pong {
                    device_time_us,
                    boot_nonce,
                    next_event,
                    faults,
                    ..
                } = msg
                {
                    if self.boot_nonce.is_some_and(|n| n != boot_nonce) {
                        self.device_reset(now_us, Some(boot_nonce));
                        return;
                    }
                    if self.has_room_for_news() {
                        self.events.push_overwrite(HostEvent::Heartbeat {
                            device_time_us,
                            faults,
                        });
                    } else {
                        self.stats.heartbeats_dropped += 1;
                    }
                    self.check_events_behind(now_us, next_event);
                }
            }
            Origin::Replay => {
                self.replay_pending = false;
                match msg {
                    DeviceMessage::Ack {
                        status: Status::EventsLost,
                        ..
                    } => {
                        self.events.push_overwrite(HostEvent::EventsLost);
                        // Take the device's count from the next heartbeat.
                        self.next_event = None;
                    }
                    // Still behind after the replay (a replayed frame was lost): again at once.
                    DeviceMessage::Pong { next_event, .. } => {
                        self.check_events_behind(now_us, next_event)
                    }
                    _ => {}
                }
            }
            Origin::User(id) => self.events.push_overwrite(HostEvent::Response {
                id,
                request: slot.request,
                message: msg,
            }),
        }
    }

    fn handle_sync_reply(&mut self, now_us: u64, msg: DeviceMessage, slot: Slot) {
        let DeviceMessage::IdentifyReply {
            protocol_version,
            firmware,
            boot_nonce,
            axis_count,
            next_event,
            ..
        } = msg
        else {
            // Not an identify answer: try again.
            self.transmit_new(Origin::Sync, Request::Identify, slot.seq, true, now_us);
            return;
        };
        if self.boot_nonce.is_some_and(|n| n != boot_nonce) {
            self.events.push_overwrite(HostEvent::DeviceReset {
                boot_nonce: Some(boot_nonce),
            });
        }
        self.boot_nonce = Some(boot_nonce);
        self.next_event = Some(next_event);
        self.state = LinkState::Up;
        self.events.push_overwrite(HostEvent::Connected {
            boot_nonce,
            protocol_version,
            firmware,
            axis_count,
        });
        self.fill_window(now_us);
    }

    fn device_reset(&mut self, now_us: u64, nonce: Option<u32>) {
        self.fail_all(FailReason::DeviceReset);
        self.events
            .push_overwrite(HostEvent::DeviceReset { boot_nonce: nonce });
        self.boot_nonce = nonce;
        self.start_sync(now_us);
    }

    fn handle_event(&mut self, now_us: u64, e: Event) {
        let Some(expected) = self.next_event else {
            return;
        };
        let ahead = e.seq.wrapping_sub(expected) as i16;
        if ahead == 0 && !self.has_room_for_news() {
            // The caller has not taken its events: not accepted now. The device keeps it, and
            // the next Pong, showing the device ahead, asks for it again.
            self.stats.events_deferred += 1;
        } else if ahead == 0 {
            self.deliver(e);
        } else if ahead > 0 {
            // A gap: an earlier event was lost. Keep this one for later and ask for a replay
            // from the first missing one.
            if let Some(slot) = self.reorder.get_mut(ahead as usize - 1) {
                *slot = Some(e);
            }
            self.request_replay(now_us, expected);
        }
        // ahead < 0: a duplicate from a replay, already delivered.
    }

    /// Delivers the next event in order, and any held back that now follow it. `reorder[i]`
    /// holds the event `i + 1` past the next expected one, so each delivery shifts it by one.
    fn deliver(&mut self, e: Event) {
        self.events.push_overwrite(HostEvent::DeviceEvent(e));
        let mut next = e.seq.wrapping_add(1);
        loop {
            if !self.has_room_for_news() {
                // No room: the events held past this point wait too. Dropping the next one
                // keeps `reorder[i]` the event `i + 1` past the next expected one; the device
                // still has it, and a replay brings it back.
                if self.reorder[0].take().is_some() {
                    self.stats.events_deferred += 1;
                }
                self.reorder.rotate_left(1);
                break;
            }
            let first = self.reorder[0].take();
            self.reorder.rotate_left(1);
            match first {
                Some(h) if h.seq == next => {
                    self.events.push_overwrite(HostEvent::DeviceEvent(h));
                    next = next.wrapping_add(1);
                }
                _ => break,
            }
        }
        self.next_event = Some(next);
    }

    /// Whether a heartbeat or a device event may be added to the event ring without eating
    /// into the room kept for answers ([`EVENTS_RESERVED`]). An answer dropped there would
    /// leave its caller waiting for ever (`push_overwrite` drops the oldest entry, which could
    /// be a `Failed`).
    fn has_room_for_news(&self) -> bool {
        self.events.len() + EVENTS_RESERVED < EVENTS
    }

    fn check_events_behind(&mut self, now_us: u64, device_next: u16) {
        match self.next_event {
            None => self.next_event = Some(device_next),
            Some(ours) if ours != device_next && (device_next.wrapping_sub(ours) as i16) > 0 => {
                self.request_replay(now_us, ours)
            }
            _ => {}
        }
    }

    /// Asks for a replay from `from`. One already in flight may not fill the gap just seen (its
    /// own burst can lose frames), so the wish is kept and sent once that one is answered; new
    /// requests wait until the host has every event.
    fn request_replay(&mut self, now_us: u64, from: u16) {
        self.replay_wanted = Some(match self.replay_wanted {
            Some(w) if (from.wrapping_sub(w) as i16) > 0 => w,
            _ => from,
        });
        self.fill_window(now_us);
    }

    fn sample_rtt(&mut self, sample_us: u64) {
        // RFC 6298.
        let r = sample_us as f64;
        match self.srtt_us {
            None => {
                self.srtt_us = Some(r);
                self.rttvar_us = r / 2.0;
            }
            Some(srtt) => {
                self.rttvar_us = 0.75 * self.rttvar_us + 0.25 * (srtt - r).abs();
                self.srtt_us = Some(0.875 * srtt + 0.125 * r);
            }
        }
        let rto = self.srtt_us.unwrap_or(r) + 4.0 * self.rttvar_us;
        self.rto_us = (rto as u64).clamp(self.config.rto_min_us, self.config.rto_max_us);
    }

    /// The next time `handle_timeout` must be called. Once the link's loss is reported its
    /// timer is spent (until the device is heard again): only the sync's retransmissions are
    /// due, so a caller sleeping until this time does not spin beside a silent device.
    pub fn poll_timeout(&self) -> u64 {
        let mut t = if self.link_lost_reported {
            u64::MAX
        } else {
            self.last_rx_us + self.config.link_timeout_us
        };
        if self.state == LinkState::Up {
            t = t.min(self.last_ping_us + self.config.heartbeat_us);
        }
        for s in self.window.iter().flatten() {
            t = t.min(s.last_sent_us + s.rto_us);
        }
        t
    }

    pub fn handle_timeout(&mut self, now_us: u64) {
        if now_us.saturating_sub(self.last_rx_us) >= self.config.link_timeout_us
            && !self.link_lost_reported
        {
            self.link_lost_reported = true;
            self.events.push_overwrite(HostEvent::LinkLost);
            self.fail_all(FailReason::LinkLost);
            self.start_sync(now_us);
        }
        // Retransmit what timed out, oldest first, doubling each slot's timeout.
        for i in 0..WINDOW {
            let Some(mut s) = self.window[i] else {
                continue;
            };
            if now_us >= s.last_sent_us + s.rto_us {
                s.last_sent_us = now_us;
                s.rto_us = (s.rto_us * 2)
                    .min(self.rto_us * self.config.backoff_limit)
                    .min(self.config.rto_max_us);
                s.retransmitted = true;
                self.window[i] = Some(s);
                self.stats.retransmits += 1;
                let (frame, len) = (s.frame, s.len);
                self.push_tx(&frame[..len], len - crate::frame::MIN_FRAME);
            }
        }
        if self.state == LinkState::Up && now_us >= self.last_ping_us + self.config.heartbeat_us {
            self.last_ping_us = now_us;
            if !self
                .window
                .iter()
                .any(|s| s.is_some_and(|s| s.origin == Origin::Ping))
            {
                self.send_internal(Origin::Ping, Request::Ping, now_us);
            }
        }
        self.fill_window(now_us);
    }

    /// Moves bytes to send into `out`; returns how many.
    pub fn poll_transmit(&mut self, now_us: u64, out: &mut [u8]) -> usize {
        self.fill_window(now_us);
        self.tx.drain_into(out)
    }

    pub fn poll_event(&mut self) -> Option<HostEvent> {
        self.events.pop()
    }

    /// Requests waiting for a place in the window.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// Requests sent and not yet answered.
    pub fn in_flight(&self) -> usize {
        self.window
            .iter()
            .filter(|s| s.is_some_and(|s| matches!(s.origin, Origin::User(_))))
            .count()
    }
}
