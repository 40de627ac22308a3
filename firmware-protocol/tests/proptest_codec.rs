//! Property tests: every message encodes and decodes to itself inside a frame; the decoder never
//! panics on arbitrary bytes and never accepts a frame whose bytes were altered.

use firmware_protocol::frame::{encode_frame, FrameDecoder, Header};
use firmware_protocol::message::{DeviceMessage, Event, EventKind, Request, Status, TriggerConfig};
use proptest::prelude::*;

fn request() -> impl Strategy<Value = Request> {
    prop_oneof![
        Just(Request::Identify),
        Just(Request::Ping),
        any::<u8>().prop_map(|axis| Request::AxisInfo { axis }),
        any::<u8>().prop_map(|axis| Request::GetPosition { axis }),
        any::<u16>().prop_map(|from| Request::GetEvents { from }),
        (any::<u16>(), any::<u8>(), any::<i32>()).prop_map(|(move_id, axis, target)| {
            Request::Move {
                move_id,
                axis,
                target,
            }
        }),
        (any::<u16>(), any::<u8>()).prop_map(|(move_id, axis)| Request::Home { move_id, axis }),
        any::<u8>().prop_map(|axis| Request::Stop { axis }),
        Just(Request::EmergencyStop),
        Just(Request::ClearFaults),
        (
            any::<u8>(),
            0u8..=1,
            any::<u16>(),
            any::<u32>(),
            any::<u32>()
        )
            .prop_map(|(line, polarity, pulse_us, settle_us, dwell_us)| {
                Request::TriggerSetup(TriggerConfig {
                    line,
                    polarity,
                    pulse_us,
                    settle_us,
                    dwell_us,
                })
            }),
        // Entries off the mask are not on the wire, so they decode as 0.
        (any::<u16>(), any::<u8>(), any::<[i32; 8]>()).prop_map(|(step, axes, mut targets)| {
            for (i, t) in targets.iter_mut().enumerate() {
                if axes & (1 << i) == 0 {
                    *t = 0;
                }
            }
            Request::QueueStep {
                step,
                axes,
                targets,
            }
        }),
    ]
}

fn status() -> impl Strategy<Value = Status> {
    (0u8..=9).prop_map(|v| Status::from_u8(v).unwrap())
}

fn device_message() -> impl Strategy<Value = DeviceMessage> {
    prop_oneof![
        (
            any::<u8>(),
            any::<u8>(),
            any::<[u8; 3]>(),
            any::<u32>(),
            any::<u8>(),
            any::<u16>()
        )
            .prop_map(
                |(req, protocol_version, firmware, boot_nonce, axis_count, next_event)| {
                    DeviceMessage::IdentifyReply {
                        req,
                        protocol_version,
                        firmware,
                        boot_nonce,
                        axis_count,
                        next_event,
                    }
                }
            ),
        (
            any::<u8>(),
            any::<u64>(),
            any::<u32>(),
            any::<u16>(),
            any::<u8>()
        )
            .prop_map(|(req, device_time_us, boot_nonce, next_event, faults)| {
                DeviceMessage::Pong {
                    req,
                    device_time_us,
                    boot_nonce,
                    next_event,
                    faults,
                }
            }),
        (
            any::<u8>(),
            any::<u8>(),
            any::<u8>(),
            any::<u32>(),
            any::<i32>(),
            any::<i32>(),
            any::<u32>(),
            any::<u32>()
        )
            .prop_map(
                |(
                    req,
                    axis,
                    kind,
                    steps_per_kilounit,
                    min_steps,
                    max_steps,
                    max_velocity,
                    max_accel,
                )| DeviceMessage::AxisInfoReply {
                    req,
                    axis,
                    kind,
                    steps_per_kilounit,
                    min_steps,
                    max_steps,
                    max_velocity,
                    max_accel
                }
            ),
        (
            any::<u8>(),
            any::<u8>(),
            any::<i32>(),
            any::<i32>(),
            any::<u64>(),
            any::<u8>()
        )
            .prop_map(|(req, axis, setpoint, measured, device_time_us, flags)| {
                DeviceMessage::PositionReply {
                    req,
                    axis,
                    setpoint,
                    measured,
                    device_time_us,
                    flags,
                }
            }),
        (any::<u8>(), status()).prop_map(|(req, status)| DeviceMessage::Ack { req, status }),
        (
            any::<u16>(),
            1u8..=6,
            any::<u8>(),
            any::<u16>(),
            any::<i32>(),
            any::<u8>(),
            any::<u64>()
        )
            .prop_map(|(seq, kind, axis, move_id, position, code, time_us)| {
                let kind = EventKind::from_u8(kind).unwrap();
                DeviceMessage::Event(Event {
                    seq,
                    kind,
                    axis,
                    move_id,
                    position,
                    code,
                    // Only a Triggered event carries its time on the wire.
                    time_us: if kind == EventKind::Triggered {
                        time_us
                    } else {
                        0
                    },
                })
            }),
    ]
}

fn framed(payload: &[u8], seq: u8) -> Vec<u8> {
    let mut out = [0u8; 64];
    let n = encode_frame(Header::seq(seq), payload, &mut out).unwrap();
    out[..n].to_vec()
}

fn decode_frames(bytes: &[u8]) -> Vec<(Header, Vec<u8>)> {
    let mut d = FrameDecoder::new();
    let mut out = Vec::new();
    d.feed(bytes, |h, p| out.push((h, p.to_vec())));
    out
}

proptest! {
    #[test]
    fn requests_round_trip(r in request(), seq in 0u8..16) {
        let mut p = [0u8; 64];
        let n = r.encode(&mut p).unwrap();
        let frames = decode_frames(&framed(&p[..n], seq));
        prop_assert_eq!(frames.len(), 1);
        prop_assert_eq!(frames[0].0.seq, seq);
        prop_assert_eq!(Request::decode(&frames[0].1).unwrap(), r);
    }

    #[test]
    fn device_messages_round_trip(m in device_message(), seq in 0u8..16) {
        let mut p = [0u8; 64];
        let n = m.encode(&mut p).unwrap();
        let frames = decode_frames(&framed(&p[..n], seq));
        prop_assert_eq!(frames.len(), 1);
        prop_assert_eq!(DeviceMessage::decode(&frames[0].1).unwrap(), m);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        for (_, payload) in decode_frames(&bytes) {
            let _ = Request::decode(&payload);
            let _ = DeviceMessage::decode(&payload);
        }
    }

    #[test]
    fn garbage_before_a_frame_does_not_hide_it(
        garbage in proptest::collection::vec(any::<u8>(), 0..200),
        r in request(),
    ) {
        let mut p = [0u8; 64];
        let n = r.encode(&mut p).unwrap();
        let frame = framed(&p[..n], 3);
        let mut stream = garbage.clone();
        // A sync byte ends whatever the garbage was; then the frame, repeated past the longest
        // frame a garbage length byte can announce (64 bytes), as a live link would.
        stream.push(0x7E);
        for _ in 0..12 {
            stream.extend_from_slice(&frame);
        }
        let got: Vec<_> = decode_frames(&stream).into_iter().filter(|(_, pl)| Request::decode(pl) == Ok(r)).collect();
        prop_assert!(!got.is_empty());
    }

    #[test]
    fn a_flipped_bit_is_never_accepted(r in request(), byte in 0usize..64, bit in 0u8..8) {
        let mut p = [0u8; 64];
        let n = r.encode(&mut p).unwrap();
        let mut frame = framed(&p[..n], 5);
        let i = byte % frame.len();
        frame[i] ^= 1 << bit;
        for (_, payload) in decode_frames(&frame) {
            prop_assert_ne!(Request::decode(&payload), Ok(r));
        }
    }
}
