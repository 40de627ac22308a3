//! Fast retransmission (PROTOCOL.md section 2), frame by frame on a virtual clock: the device
//! NAKs a frame ahead of a lost one with the bytes the spec gives; the host resends on a NAK
//! and on an acknowledgement that passes an unanswered request, long before its timeout; and
//! with fast retransmission off the same losses wait out the timeout.

mod common;

use common::Recorder;
use firmware_protocol::device::{Device, DeviceIdentity};
use firmware_protocol::frame::{encode_frame, FrameDecoder, Header};
use firmware_protocol::host::{Host, HostConfig, HostEvent};
use firmware_protocol::message::{DeviceMessage, Request};

/// The bytes of the spec's vector whose line starts with `line_start` (direction and the
/// first bytes).
fn hex(line_start: &str) -> Vec<u8> {
    let want: Vec<&str> = line_start.split_whitespace().collect();
    common::spec_vectors()
        .into_iter()
        .find(|v| {
            let dir = if v.host_to_device { "h2d" } else { "d2h" };
            let have: Vec<String> = v.bytes.iter().map(|b| format!("{b:02x}")).collect();
            want[0] == dir && want[1..].iter().zip(&have).all(|(w, h)| w == h)
        })
        .unwrap_or_else(|| panic!("no vector starting {line_start:?} in PROTOCOL.md"))
        .bytes
}

fn device() -> Device {
    Device::new(DeviceIdentity {
        firmware: [0, 1, 0],
        axis_count: 1,
        boot_nonce: 7,
    })
}

/// The frames in `bytes`, as (header, payload).
fn frames(bytes: &[u8]) -> Vec<(Header, Vec<u8>)> {
    let mut out = Vec::new();
    FrameDecoder::new().feed(bytes, |h, p| out.push((h, p.to_vec())));
    out
}

fn encode(header: Header, payload: &[u8]) -> Vec<u8> {
    let mut buf = [0u8; 64];
    let n = encode_frame(header, payload, &mut buf).expect("fits");
    buf[..n].to_vec()
}

#[test]
fn the_device_naks_a_frame_ahead_of_a_lost_one_with_the_specs_bytes() {
    let mut dev = device();
    let mut fw = Recorder::default();
    let mut out = [0u8; 512];
    // Identify (sync, 0), Ping (1), AxisInfo (2): executed in order.
    for v in ["h2d 06 30 01", "h2d 06 11 02", "h2d 07 12 03"] {
        dev.handle_bytes(0, &hex(v), &mut fw);
    }
    let n = dev.poll_transmit(&mut out);
    assert_eq!(frames(&out[..n]).len(), 3, "three answers");
    // Frame 3 is lost; frame 4 (GetEvents) arrives: dropped, and NAKed with ack = 3.
    dev.handle_bytes(0, &hex("h2d 08 14 05"), &mut fw);
    let n = dev.poll_transmit(&mut out);
    assert_eq!(&out[..n], &hex("d2h 05 13 c0 a8")[..]);
    assert_eq!(dev.stats.naks_sent, 1);
    assert_eq!(dev.stats.executed, 3);
    // Five ahead is outside the window: dropped without a NAK.
    let far = encode(Header::seq(8), &hex("h2d 07 18 12")[2..4]);
    dev.handle_bytes(0, &far, &mut fw);
    assert_eq!(dev.poll_transmit(&mut out), 0, "no NAK beyond the window");
    // A duplicate is answered from the cache, not NAKed.
    dev.handle_bytes(0, &hex("h2d 06 11 02"), &mut fw);
    let n = dev.poll_transmit(&mut out);
    let answer = frames(&out[..n]);
    assert_eq!(answer.len(), 1);
    assert!(matches!(
        DeviceMessage::decode(&answer[0].1),
        Ok(DeviceMessage::Pong { req: 1, .. })
    ));
    assert_eq!(dev.stats.naks_sent, 1);
}

/// A host and a device joined by a line with `one_way_us` of latency each way, stepped by
/// hand so that a test can lose chosen frames.
struct Bench {
    host: Host,
    dev: Device,
    fw: Recorder,
    now: u64,
    one_way_us: u64,
    /// Device frames in flight to the host, with their arrival time.
    to_host: Vec<(u64, Vec<u8>)>,
    to_dev: Vec<(u64, Vec<u8>)>,
}

impl Bench {
    fn new(config: HostConfig) -> Bench {
        let mut b = Bench {
            host: Host::new(config, 0),
            dev: device(),
            fw: Recorder::default(),
            now: 0,
            one_way_us: 2_000,
            to_host: Vec::new(),
            to_dev: Vec::new(),
        };
        // Handshake and a few heartbeats, so that the round trip is measured.
        let mut connected = false;
        while b.now < 350_000 {
            b.step(|_| true);
            while let Some(e) = b.host.poll_event() {
                connected |= matches!(e, HostEvent::Connected { .. });
            }
        }
        assert!(connected && b.host.srtt_us().is_some());
        b
    }

    /// Queues Moves `0..n` (axis 0).
    fn send_moves(&mut self, n: u16) {
        for id in 0..n {
            self.host
                .send(Request::Move {
                    move_id: id,
                    axis: 0,
                    target: 10,
                })
                .expect("room in the queue");
        }
    }

    /// One 500 us step; `keep` decides, per frame the host sends now, whether it arrives.
    /// Returns the frames the host sent in this step.
    fn step(&mut self, mut keep: impl FnMut(&(Header, Vec<u8>)) -> bool) -> Vec<(Header, Vec<u8>)> {
        self.now += 500;
        let now = self.now;
        let (due, later): (Vec<_>, Vec<_>) = self.to_dev.drain(..).partition(|(t, _)| *t <= now);
        self.to_dev = later;
        for (_, f) in due {
            self.dev.handle_bytes(now, &f, &mut self.fw);
        }
        let mut buf = [0u8; 4096];
        let n = self.dev.poll_transmit(&mut buf);
        if n > 0 {
            self.to_host
                .push((now + self.one_way_us, buf[..n].to_vec()));
        }
        let (due, later): (Vec<_>, Vec<_>) = self.to_host.drain(..).partition(|(t, _)| *t <= now);
        self.to_host = later;
        for (_, f) in due {
            self.host.handle_bytes(now, &f);
        }
        if now >= self.host.poll_timeout() {
            self.host.handle_timeout(now);
        }
        let n = self.host.poll_transmit(now, &mut buf);
        let sent = frames(&buf[..n]);
        for f in &sent {
            if keep(f) {
                self.to_dev.push((now + self.one_way_us, encode(f.0, &f.1)));
            }
        }
        sent
    }

    /// Steps until `until_us` losing nothing; returns the move ids the host sent (first sends
    /// and resends) with the time of sending.
    fn run_until(&mut self, until_us: u64) -> Vec<(u64, u16)> {
        let mut moves = Vec::new();
        while self.now < until_us {
            for (_, p) in self.step(|_| true) {
                if let Ok(Request::Move { move_id, .. }) = Request::decode(&p) {
                    moves.push((self.now, move_id));
                }
            }
        }
        moves
    }
}

fn move_id(f: &(Header, Vec<u8>)) -> Option<u16> {
    match Request::decode(&f.1) {
        Ok(Request::Move { move_id, .. }) => Some(move_id),
        _ => None,
    }
}

/// Three moves, the first one's frame lost: returns when each move was resent after `t0`, and
/// the bench for its counters.
fn lose_the_first_of_three(config: HostConfig) -> (Bench, u64, Vec<(u64, u16)>) {
    let mut b = Bench::new(config);
    b.send_moves(3);
    let t0 = b.now + 500;
    let sent = b.step(|f| move_id(f) != Some(0));
    let ids: Vec<_> = sent.iter().filter_map(move_id).collect();
    assert_eq!(ids, [0, 1, 2], "the three moves go out together");
    let resent = b.run_until(t0 + 300_000);
    (b, t0, resent)
}

#[test]
fn a_nak_resends_the_lost_frame_and_those_after_it_within_a_round_trip() {
    let (b, t0, resent) = lose_the_first_of_three(HostConfig::default());
    let srtt = b.host.srtt_us().unwrap() as u64;
    let rto_floor = HostConfig::default().rto_min_us;
    // The NAKs for 1 and 2 arrive one round trip after the send; the host goes back to 0.
    let first: Vec<_> = resent
        .iter()
        .filter(|(t, _)| *t <= t0 + srtt + 1_000)
        .collect();
    assert_eq!(
        first.iter().map(|(_, id)| *id).collect::<Vec<_>>(),
        [0, 1, 2],
        "go back N on the NAK (srtt {srtt} us): {resent:?}"
    );
    assert!(
        first[0].0 - t0 < rto_floor,
        "resent before any timeout could fire"
    );
    // The second NAK, caused by the same loss, does not resend them again.
    assert_eq!(resent.len(), 3, "each frame resent once: {resent:?}");
    assert_eq!(b.fw.executed, [0, 1, 2], "executed once each, in order");
    assert!(b.host.stats.naks_received >= 1);
    assert_eq!(b.host.stats.fast_retransmits, 3);
}

#[test]
fn without_fast_retransmission_the_same_loss_waits_for_the_timeout() {
    let config = HostConfig {
        fast_retransmit: false,
        ..HostConfig::default()
    };
    let (b, t0, resent) = lose_the_first_of_three(config);
    let first = resent.first().expect("resent eventually");
    assert!(
        first.0 - t0 >= config.rto_min_us,
        "resent after {} us, before the timeout",
        first.0 - t0
    );
    assert_eq!(b.fw.executed, [0, 1, 2]);
    assert_eq!(b.host.stats.fast_retransmits, 0);
}

#[test]
fn an_acknowledgement_past_an_unanswered_request_resends_it() {
    let mut b = Bench::new(HostConfig::default());
    b.send_moves(2);
    let t0 = b.now + 500;
    b.step(|_| true);
    // Both arrive and execute; the answer to the first is lost on its way back.
    let mut lost_answer = false;
    while b.to_host.is_empty() {
        b.step(|_| true);
    }
    for (_, bytes) in &mut b.to_host {
        let kept: Vec<u8> = frames(bytes)
            .into_iter()
            .filter(|(_, p)| {
                let first = !lost_answer
                    && matches!(DeviceMessage::decode(p), Ok(DeviceMessage::Ack { .. }));
                if first {
                    lost_answer = true;
                }
                !first
            })
            .flat_map(|(h, p)| encode(h, &p))
            .collect();
        *bytes = kept;
    }
    assert!(lost_answer);
    let resent = b.run_until(t0 + 300_000);
    assert_eq!(resent.first().map(|r| r.1), Some(0), "{resent:?}");
    assert!(resent[0].0 - t0 < HostConfig::default().rto_min_us);
    assert_eq!(
        b.fw.executed,
        [0, 1],
        "the resend is a duplicate, not executed"
    );
    assert!(b.host.stats.fast_retransmits >= 1);
}
