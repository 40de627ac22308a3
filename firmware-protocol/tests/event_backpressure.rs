//! A caller that is slow to take the host's events loses none of them: every request still gets
//! exactly one answer (`Response` or `Failed`), however many heartbeats and device events came
//! meanwhile, and every device event is delivered once, in order, when the caller catches up.

mod common;

use common::Recorder;
use firmware_protocol::device::{Device, DeviceIdentity};
use firmware_protocol::host::{Host, HostConfig, HostEvent};
use firmware_protocol::message::Request;

struct Link {
    host: Host,
    dev: Device,
    fw: Recorder,
    now: u64,
}

impl Link {
    fn new() -> Link {
        Link {
            host: Host::new(HostConfig::default(), 0),
            dev: Device::new(DeviceIdentity {
                firmware: [0, 1, 0],
                axis_count: 1,
                boot_nonce: 9,
            }),
            fw: Recorder::default(),
            now: 0,
        }
    }

    /// Runs a lossless line for `us`, in 1 ms steps; takes the host's events only if `poll`.
    fn run(&mut self, us: u64, poll: bool) -> Vec<HostEvent> {
        let mut out = Vec::new();
        let mut buf = [0u8; 4096];
        let until = self.now + us;
        while self.now < until {
            self.now += 1_000;
            let n = self.host.poll_transmit(self.now, &mut buf);
            self.dev.handle_bytes(self.now, &buf[..n], &mut self.fw);
            let n = self.dev.poll_transmit(&mut buf);
            self.host.handle_bytes(self.now, &buf[..n]);
            if self.now >= self.host.poll_timeout() {
                self.host.handle_timeout(self.now);
            }
            if poll {
                out.extend(std::iter::from_fn(|| self.host.poll_event()));
            }
        }
        out
    }

    fn drain(&mut self) -> Vec<HostEvent> {
        std::iter::from_fn(|| self.host.poll_event()).collect()
    }
}

#[test]
fn answers_survive_a_caller_that_does_not_poll_and_events_are_deferred_not_lost() {
    let mut l = Link::new();
    l.run(50_000, true);
    let mut ids = Vec::new();
    for k in 0..30u16 {
        let id = l
            .host
            .send(Request::Move {
                move_id: k,
                axis: 0,
                target: k as i32,
            })
            .expect("queued");
        ids.push(id);
    }
    // 20 s without taking events: 200 heartbeats and 30 MotionDones offered to a ring of 128.
    l.run(20_000_000, false);
    let held = l.drain();
    let answered: Vec<_> = held
        .iter()
        .filter_map(|e| match e {
            HostEvent::Response { id, .. } | HostEvent::Failed { id, .. } => Some(*id),
            _ => None,
        })
        .collect();
    assert_eq!(answered, ids, "every request answered once, in order");
    assert!(l.host.stats.heartbeats_dropped > 0, "{:?}", l.host.stats);
    // The device events: those not taken then come by replay now, each once and in order.
    let mut done: Vec<u16> = held
        .iter()
        .filter_map(|e| match e {
            HostEvent::DeviceEvent(ev) => Some(ev.move_id),
            _ => None,
        })
        .collect();
    let later = l.run(2_000_000, true);
    done.extend(later.iter().filter_map(|e| match e {
        HostEvent::DeviceEvent(ev) => Some(ev.move_id),
        _ => None,
    }));
    assert_eq!(done, (0..30).collect::<Vec<_>>());
    assert_eq!(l.fw.executed, (0..30).collect::<Vec<_>>());
}

#[test]
fn a_link_loss_while_the_caller_is_away_fails_every_request_once() {
    let mut l = Link::new();
    l.run(50_000, true);
    // Fill the ring with heartbeats first, then queue requests and lose the link before any
    // is sent: each must still get its Failed, however long the caller stays away after.
    l.run(15_000_000, false);
    let ids: Vec<_> = (0..32u16)
        .map(|k| {
            l.host
                .send(Request::Move {
                    move_id: k,
                    axis: 0,
                    target: 1,
                })
                .expect("queued")
        })
        .collect();
    l.host.reset_link(l.now);
    // The link comes back and beats on while the caller is still away.
    l.run(15_000_000, false);
    let failed: Vec<_> = l
        .drain()
        .into_iter()
        .filter_map(|e| match e {
            HostEvent::Failed { id, .. } => Some(id),
            _ => None,
        })
        .collect();
    assert_eq!(failed, ids);
}
