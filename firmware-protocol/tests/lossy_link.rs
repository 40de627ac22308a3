//! Host and Device over a seeded lossy in-memory channel: byte loss, corruption, duplicated
//! writes and latency. Every command must execute exactly once, in order; every event must reach
//! the host exactly once, in order; nothing spurious may happen.

mod common;

use common::{run, Line, Outcome, Recorder};
use firmware_protocol::device::{Device, DeviceIdentity, EventSink, Firmware};
use firmware_protocol::host::{FailReason, Host, HostConfig, HostEvent};
use firmware_protocol::message::{DeviceMessage, Request, Status};

/// A long link timeout: these tests are about exactly-once delivery, not about declaring a
/// bad line dead.
fn patient() -> HostConfig {
    HostConfig {
        link_timeout_us: 10_000_000,
        ..HostConfig::default()
    }
}

fn lossy(drop: f64, corrupt: f64, duplicate: f64) -> Line {
    Line {
        drop,
        corrupt,
        duplicate,
        byte_us: 0.0,
    }
}

/// `got` is exactly 0..n in order; on failure says where it first differs.
fn assert_sequence(what: &str, got: &[u16], n: u16) {
    let first_bad = got
        .iter()
        .enumerate()
        .find(|(i, v)| **v as usize != *i)
        .map(|(i, _)| i);
    assert!(
        got.len() == n as usize && first_bad.is_none(),
        "{what}: {} of {n}, first out of place at {first_bad:?}: {:?}",
        got.len(),
        first_bad.map(|i| &got[i.saturating_sub(2)..(i + 3).min(got.len())])
    );
}

fn assert_exactly_once(o: &Outcome, commands: u16) {
    assert!(
        o.spurious.is_empty(),
        "spurious host events: {:?}",
        &o.spurious[..o.spurious.len().min(5)]
    );
    eprintln!(
        "simulated {:.1} s, {} answered, {} events",
        o.simulated_s,
        o.answered.len(),
        o.events.len()
    );
    // Executed exactly once each, in the order sent.
    assert_sequence("device executions", &o.executed, commands);
    // Every answer arrives exactly once; with several requests in flight a lost answer can let
    // a later one overtake it, so their order is not part of the contract.
    let mut answered = o.answered.clone();
    answered.sort_unstable();
    assert_sequence("answers", &answered, commands);
    // Events: exactly once and in order.
    assert_sequence("events", &o.events, commands);
}

#[test]
fn clean_link() {
    let o = run(500, 1, lossy(0.0, 0.0, 0.0), patient());
    assert_exactly_once(&o, 500);
}

#[test]
fn ten_thousand_commands_over_a_bad_link() {
    // 5 % of bytes lost, 1 % corrupted, 2 % of writes duplicated, in both directions.
    let o = run(10_000, 42, lossy(0.05, 0.01, 0.02), patient());
    assert_exactly_once(&o, 10_000);
    eprintln!("simulated {:.1} s", o.simulated_s);
}

#[test]
fn several_seeds() {
    for seed in 100..105 {
        let o = run(1_000, seed, lossy(0.05, 0.01, 0.02), patient());
        assert_exactly_once(&o, 1_000);
    }
}

#[test]
fn device_reset_fails_what_was_in_flight_and_resyncs() {
    let mut host = Host::new(HostConfig::default(), 0);
    let identity = |nonce| DeviceIdentity {
        firmware: [0, 1, 0],
        axis_count: 1,
        boot_nonce: nonce,
    };
    let mut device = Device::new(identity(1));
    let mut fw = Recorder::default();
    let mut buf = [0u8; 4096];
    let mut now = 0;
    let mut pump =
        |host: &mut Host, device: &mut Device, fw: &mut Recorder, now: &mut u64, until: u64| {
            let mut seen = Vec::new();
            while *now < until {
                *now += 1000;
                let n = host.poll_transmit(*now, &mut buf);
                device.handle_bytes(*now, &buf[..n], fw);
                let n = device.poll_transmit(&mut buf);
                host.handle_bytes(*now, &buf[..n]);
                if *now >= host.poll_timeout() {
                    host.handle_timeout(*now);
                }
                while let Some(e) = host.poll_event() {
                    seen.push(e);
                }
            }
            seen
        };
    let seen = pump(&mut host, &mut device, &mut fw, &mut now, 10_000);
    assert!(matches!(
        seen[0],
        HostEvent::Connected { boot_nonce: 1, .. }
    ));
    // The device reboots; a move sent now reaches a device that is not synchronised.
    device = Device::new(identity(2));
    let id = host
        .send(Request::Move {
            move_id: 7,
            axis: 0,
            target: 5,
        })
        .unwrap();
    let seen = pump(&mut host, &mut device, &mut fw, &mut now, 20_000);
    assert!(
        seen.contains(&HostEvent::Failed {
            id,
            request: Request::Move {
                move_id: 7,
                axis: 0,
                target: 5
            },
            reason: FailReason::DeviceReset
        }),
        "{seen:?}"
    );
    assert!(seen
        .iter()
        .any(|e| matches!(e, HostEvent::DeviceReset { .. })));
    assert!(
        seen.iter()
            .any(|e| matches!(e, HostEvent::Connected { boot_nonce: 2, .. })),
        "{seen:?}"
    );
    assert!(
        fw.executed.is_empty(),
        "the move must not run on the rebooted device"
    );
}

#[test]
fn silent_device_is_detected_within_the_link_timeout() {
    let config = HostConfig::default();
    let mut host = Host::new(config, 0);
    let mut device = Device::new(DeviceIdentity {
        firmware: [0, 1, 0],
        axis_count: 1,
        boot_nonce: 9,
    });
    let mut fw = Recorder::default();
    let mut buf = [0u8; 4096];
    let mut now = 0;
    let mut lost_at = None;
    let silent_from = 200_000;
    while now < 3_000_000 && lost_at.is_none() {
        now += 1000;
        let n = host.poll_transmit(now, &mut buf);
        if now < silent_from {
            device.handle_bytes(now, &buf[..n], &mut fw);
            let n = device.poll_transmit(&mut buf);
            host.handle_bytes(now, &buf[..n]);
        }
        if now >= host.poll_timeout() {
            host.handle_timeout(now);
        }
        while let Some(e) = host.poll_event() {
            if e == HostEvent::LinkLost {
                lost_at = Some(now);
            }
        }
    }
    let lost_at = lost_at.expect("link loss detected");
    assert!(
        lost_at - silent_from <= config.link_timeout_us + config.heartbeat_us,
        "{lost_at}"
    );
}

#[test]
fn emergency_stop_needs_no_handshake() {
    struct Estop(bool);
    impl Firmware for Estop {
        fn execute(&mut self, _: u64, seq: u8, req: &Request, _: &mut EventSink) -> DeviceMessage {
            if *req == Request::EmergencyStop {
                self.0 = true;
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
    // A device that was never synchronised still obeys.
    let mut device = Device::new(DeviceIdentity {
        firmware: [0, 1, 0],
        axis_count: 1,
        boot_nonce: 3,
    });
    let mut host = Host::new(HostConfig::default(), 0);
    let mut buf = [0u8; 4096];
    host.poll_transmit(0, &mut buf); // the sync frame: lost
    host.emergency_stop();
    let n = host.poll_transmit(0, &mut buf);
    let mut fw = Estop(false);
    device.handle_bytes(0, &buf[..n], &mut fw);
    assert!(fw.0);
}
