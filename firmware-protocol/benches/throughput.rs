//! Link throughput under byte loss, printed as JSON (`cargo bench -p firmware-protocol --bench
//! throughput`): Moves per second (each answered and its MotionDone delivered, the host's queue
//! kept full) over a simulated 115200 baud line with 0.8 ms latency, at 0, 1 and 5 % byte loss
//! in both directions, with fast retransmission (PROTOCOL.md section 2) and without it (the
//! retransmission timeout alone), in one run. Virtual time: the figures do not depend on the
//! machine.

#[path = "../tests/common/mod.rs"]
mod common;

use common::{run, Line};
use firmware_protocol::host::HostConfig;

const SEEDS: [u64; 3] = [11, 12, 13];

fn rate(commands: u16, drop: f64, fast_retransmit: bool) -> (f64, u64, u64) {
    let line = Line {
        drop,
        corrupt: 0.0,
        duplicate: 0.0,
        byte_us: 1e6 / 11_520.0,
    };
    let config = HostConfig {
        link_timeout_us: 10_000_000,
        fast_retransmit,
        ..HostConfig::default()
    };
    let (mut seconds, mut retransmits, mut fast) = (0.0, 0, 0);
    for seed in SEEDS {
        let o = run(commands, seed, line, config);
        assert_eq!(
            o.executed.len(),
            commands as usize,
            "every move executed once"
        );
        seconds += o.simulated_s;
        retransmits += o.host.retransmits;
        fast += o.host.fast_retransmits;
    }
    (
        commands as f64 * SEEDS.len() as f64 / seconds,
        retransmits,
        fast,
    )
}

fn main() {
    let commands = 1000;
    let mut rows = Vec::new();
    let mut lossless = [0.0; 2];
    for drop in [0.0, 0.01, 0.05] {
        for (k, fast) in [false, true].into_iter().enumerate() {
            let (per_s, retransmits, fast_retransmits) = rate(commands, drop, fast);
            if drop == 0.0 {
                lossless[k] = per_s;
            }
            rows.push(serde_json::json!({
                "byte_loss": drop,
                "fast_retransmit": fast,
                "moves_per_second": per_s,
                "of_lossless": per_s / lossless[k],
                "retransmits": retransmits,
                "fast_retransmits": fast_retransmits,
            }));
        }
    }
    let report = serde_json::json!({
        "line": "115200 baud, 0.8 ms latency, byte loss both ways",
        "moves_per_run": commands,
        "seeds": SEEDS,
        "runs": rows,
    });
    println!(
        "{}",
        serde_json::to_string_pretty(&report).unwrap_or_default()
    );
}
