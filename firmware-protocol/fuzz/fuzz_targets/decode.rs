//! Arbitrary bytes into both ends of the link: the frame decoder, the message decoders, and the
//! sans-IO Device and Host endpoints. Nothing may panic; every frame that decodes must encode
//! back to the same bytes.
#![no_main]

use firmware_protocol::device::{Device, DeviceIdentity, EventSink, Firmware};
use firmware_protocol::frame::{encode_frame, FrameDecoder};
use firmware_protocol::host::{Host, HostConfig};
use firmware_protocol::message::{DeviceMessage, Request, Status};
use libfuzzer_sys::fuzz_target;

struct Null;
impl Firmware for Null {
    fn execute(&mut self, _: u64, seq: u8, _: &Request, _: &mut EventSink) -> DeviceMessage {
        DeviceMessage::Ack { req: seq, status: Status::Ok }
    }
    fn faults(&self) -> u8 {
        0
    }
}

fuzz_target!(|data: &[u8]| {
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
    let mut device = Device::new(DeviceIdentity { firmware: [0, 1, 0], axis_count: 5, boot_nonce: 1 });
    let mut fw = Null;
    device.handle_bytes(0, data, &mut fw);
    let mut buf = [0u8; 4096];
    let _ = device.poll_transmit(&mut buf);
    let mut host = Host::new(HostConfig::default(), 0);
    host.handle_bytes(10, data);
    host.handle_timeout(2_000_000);
    let _ = host.poll_transmit(2_000_000, &mut buf);
    while host.poll_event().is_some() {}
});
