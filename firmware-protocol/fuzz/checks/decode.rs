//! The check behind the `decode` fuzz target, shared with `tests/fuzz_corpus.rs`, which replays
//! the committed corpus on the stable toolchain: arbitrary bytes into both ends of the link (the
//! frame decoder, the message decoders, and the sans-IO Device and Host endpoints, the latter
//! two both before and after a handshake). Nothing may panic; every frame that decodes must
//! encode back to the same bytes; the host never has more than a window of requests in flight.

use firmware_protocol::device::{Device, DeviceIdentity, EventSink, Firmware};
use firmware_protocol::frame::{encode_frame, FrameDecoder};
use firmware_protocol::host::{Host, HostConfig, HostEvent};
use firmware_protocol::message::{DeviceMessage, Request, Status};

struct Null;

impl Firmware for Null {
    fn execute(&mut self, _: u64, seq: u8, _: &Request, _: &mut EventSink) -> DeviceMessage {
        DeviceMessage::Ack {
            req: seq,
            status: Status::Ok,
        }
    }
    fn faults(&self) -> u8 {
        0
    }
}

/// The window the host may never exceed (PROTOCOL.md section 2).
const WINDOW: usize = 4;

pub fn check(data: &[u8]) {
    let mut d = FrameDecoder::new();
    d.feed(data, |header, payload| {
        let mut out = [0u8; 64];
        let n = encode_frame(header, payload, &mut out).expect("a decoded frame re-encodes");
        assert!(n >= 5);
        if let Ok(r) = Request::decode(payload) {
            let mut p = [0u8; 64];
            let m = r.encode(&mut p).expect("encodes");
            assert_eq!(&p[..m], payload);
        }
        if let Ok(msg) = DeviceMessage::decode(payload) {
            let mut p = [0u8; 64];
            let m = msg.encode(&mut p).expect("encodes");
            assert_eq!(&p[..m], payload);
        }
    });

    let identity = DeviceIdentity {
        firmware: [0, 1, 0],
        axis_count: 5,
        boot_nonce: 1,
    };
    let mut buf = [0u8; 4096];

    // Cold: neither end has synchronised.
    let mut device = Device::new(identity);
    device.handle_bytes(0, data, &mut Null);
    let _ = device.poll_transmit(&mut buf);
    let mut host = Host::new(HostConfig::default(), 0);
    host.handle_bytes(10, data);
    host.handle_timeout(2_000_000);
    let _ = host.poll_transmit(2_000_000, &mut buf);
    while host.poll_event().is_some() {}

    // Warm: a clean handshake first, three requests in flight, then the bytes into both ends
    // between the real traffic.
    let mut host = Host::new(HostConfig::default(), 0);
    let mut device = Device::new(identity);
    let mut now = 0u64;
    let mut connected = false;
    while !connected && now < 1_000_000 {
        now += 1_000;
        let n = host.poll_transmit(now, &mut buf);
        device.handle_bytes(now, &buf[..n], &mut Null);
        let n = device.poll_transmit(&mut buf);
        host.handle_bytes(now, &buf[..n]);
        while let Some(e) = host.poll_event() {
            connected |= matches!(e, HostEvent::Connected { .. });
        }
    }
    assert!(connected, "a clean link connects");
    for id in 0..3 {
        let _ = host.send(Request::Move {
            move_id: id,
            axis: 0,
            target: 1,
        });
    }
    for chunk in data.chunks(61).take(64) {
        now += 1_000;
        let n = host.poll_transmit(now, &mut buf);
        device.handle_bytes(now, &buf[..n], &mut Null);
        device.handle_bytes(now, chunk, &mut Null);
        let n = device.poll_transmit(&mut buf);
        host.handle_bytes(now, &buf[..n]);
        host.handle_bytes(now, chunk);
        if now >= host.poll_timeout() {
            host.handle_timeout(now);
        }
        host.probe_events(now);
        assert!(host.in_flight() <= WINDOW, "{} in flight", host.in_flight());
        while host.poll_event().is_some() {}
    }
}
