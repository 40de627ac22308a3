//! The `api_body` fuzz target's check (fuzz/checks/api_body.rs) over its committed corpus
//! (fuzz/corpus/api_body/), against the built-in rig served over loopback: no 5xx, every
//! refusal a problem document (a 422 naming its field), every success JSON, and, from the
//! simulator's own positions, no motor ever past its soft limits. fuzz/README.md says how to
//! grow the corpus with cargo-fuzz.

mod common;

#[path = "../fuzz/checks/api_body.rs"]
mod checks;

use scheimd::hardware::sim_rig::sim_rig_axes;
use scheimd::rig::SimRigOptions;
use std::path::Path;
use std::time::{Duration, Instant};

/// Every axis's true position (from the simulator, in degrees or mm) within its soft limits,
/// to a step, or on its way to or at its home switch (homing drives to the switch, which on
/// the built-in rig sits outside the soft range, as on many real stages; no request can
/// move an axis there otherwise).
fn assert_within_soft_limits(served: &common::Served, after: &str) {
    let steps = served.rig.stage_sim.physical_steps();
    for a in sim_rig_axes() {
        let Some(&s) = steps.get(a.firmware_axis as usize) else {
            panic!("no position for {:?}", a.axis)
        };
        let at = a.home_position + s / a.steps_per_unit;
        let step = 1.0 / a.steps_per_unit;
        let (lo, hi) = (
            a.soft_min.min(a.home_position),
            a.soft_max.max(a.home_position),
        );
        assert!(
            at >= lo - step && at <= hi + step,
            "{:?} at {at} outside [{lo}, {hi}] after {after}",
            a.axis
        );
    }
}

#[test]
fn the_committed_corpus_passes_the_fuzz_check() {
    let storage = common::temp_storage("fuzz-api");
    let served = common::serve_rig(SimRigOptions {
        time_scale: 8.0,
        ..SimRigOptions::new(&storage)
    });
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/api_body");
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("a directory entry").path())
        .collect();
    paths.sort();
    let mut by_status = std::collections::BTreeMap::new();
    for path in &paths {
        let data = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let Some((route, body)) = checks::split(&data) else {
            continue;
        };
        let reply = checks::send(served.addr, route.0, route.1, body)
            .unwrap_or_else(|| panic!("no answer to {} ({} {})", path.display(), route.0, route.1));
        checks::check_reply(route, body, &reply);
        *by_status.entry(reply.status).or_insert(0u32) += 1;
        assert_within_soft_limits(&served, &path.display().to_string());
    }
    eprintln!("{} inputs: {by_status:?}", paths.len());
    assert!(
        paths.len() >= 50,
        "the corpus has only {} inputs",
        paths.len()
    );
    // The corpus reaches past the parser: some inputs were accepted, some refused by value.
    assert!(
        by_status.keys().any(|s| (200..300).contains(s)),
        "no input was accepted: {by_status:?}"
    );
    assert!(
        by_status.contains_key(&422),
        "no input refused by value: {by_status:?}"
    );
    // Whatever the corpus started, once it has come to rest, nothing is past a limit.
    common::http(served.addr, "POST", "/v1/stage/stop", "");
    let deadline = Instant::now() + Duration::from_secs(20);
    while common::http(served.addr, "GET", "/v1/status", "").json()["operations_running"] != 0 {
        assert!(Instant::now() < deadline, "operations never ended");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_within_soft_limits(&served, "the corpus");
    let _ = std::fs::remove_dir_all(storage);
}
