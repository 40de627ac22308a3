//! Every test vector in PROTOCOL.md decodes to what the document says, and encodes back to the
//! same bytes.

use firmware_protocol::frame::{encode_frame, FrameDecoder, Header};
use firmware_protocol::message::{DeviceMessage, Request};

mod common;

use common::{spec_vectors as vectors, SPEC};

fn describe(h: &Header, host_to_device: bool) -> String {
    if host_to_device {
        let mut s = String::new();
        if h.sync {
            s.push_str("sync ");
        }
        if h.unsequenced {
            s.push_str("unsequenced ");
        }
        format!("{s}seq={}", h.seq)
    } else {
        format!("ack={}", h.seq)
    }
}

#[test]
fn every_vector_in_the_spec_decodes_and_round_trips() {
    let all = vectors();
    assert!(all.len() >= 20, "found {} vectors", all.len());
    let mut kinds = std::collections::HashSet::new();
    for v in &all {
        let mut frames = Vec::new();
        let mut d = FrameDecoder::new();
        d.feed(&v.bytes, |h, p| frames.push((h, p.to_vec())));
        assert_eq!(frames.len(), 1, "{:02x?} is not one valid frame", v.bytes);
        let (header, payload) = &frames[0];
        assert_eq!(describe(header, v.host_to_device), v.header);
        let decoded = if v.host_to_device {
            let r = Request::decode(payload).unwrap();
            let mut p = [0u8; 64];
            let n = r.encode(&mut p).unwrap();
            assert_eq!(&p[..n], &payload[..]);
            format!("{r:?}")
        } else if payload.is_empty() {
            // A device frame with no payload is a NAK (PROTOCOL.md section 2).
            "Nak".to_string()
        } else {
            let m = DeviceMessage::decode(payload).unwrap();
            let mut p = [0u8; 64];
            let n = m.encode(&mut p).unwrap();
            assert_eq!(&p[..n], &payload[..]);
            format!("{m:?}")
        };
        assert_eq!(decoded, v.message);
        kinds.insert(decoded.split([' ', '(']).next().unwrap().to_string());
        let mut out = [0u8; 64];
        let n = encode_frame(*header, payload, &mut out).unwrap();
        assert_eq!(&out[..n], &v.bytes[..]);
    }
    // Every message kind has a vector.
    for k in [
        "Identify",
        "Ping",
        "AxisInfo",
        "GetPosition",
        "GetEvents",
        "Move",
        "Home",
        "Stop",
        "EmergencyStop",
        "ClearFaults",
        "TriggerSetup",
        "QueueStep",
        "IdentifyReply",
        "Pong",
        "AxisInfoReply",
        "PositionReply",
        "Ack",
        "Event",
        "Nak",
    ] {
        assert!(kinds.contains(k), "no vector for {k}");
    }
}

#[test]
fn crc_check_value_matches_the_spec() {
    assert!(SPEC.contains("0x29B1"));
    assert_eq!(firmware_protocol::crc::crc16(b"123456789"), 0x29B1);
}
