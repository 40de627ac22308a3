//! Arbitrary request bodies into every route that takes one, on the built-in rig served over
//! loopback (started once per fuzzing process). The check is in `checks/api_body.rs`, which
//! `tests/fuzz_api_corpus.rs` also runs over the committed corpus.
#![no_main]

#[path = "../checks/api_body.rs"]
mod checks;

use scheimd::rig::{SimRig, SimRigOptions};
use scheimd::serve::{serve_on_loopback, ServeLimits};
use std::net::SocketAddr;
use std::sync::OnceLock;
use std::time::Duration;

struct Served {
    _rt: tokio::runtime::Runtime,
    _rig: SimRig,
    addr: SocketAddr,
}

fn served() -> &'static Served {
    static SERVED: OnceLock<Served> = OnceLock::new();
    SERVED.get_or_init(|| {
        let storage = std::env::temp_dir().join(format!("scheimd-fuzz-{}", std::process::id()));
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        let options = SimRigOptions {
            time_scale: 20.0,
            ..SimRigOptions::new(&storage)
        };
        let rig = rt.block_on(async { SimRig::start(options) }).expect("rig");
        let addr = serve_on_loopback(&rt, rig.state.clone(), ServeLimits::default())
            .expect("bound");
        std::thread::sleep(Duration::from_millis(500));
        // Homed, so that moves reach the motion code rather than stop at "needs home".
        let _ = checks::send(addr, "POST", "/v1/stage/home", b"");
        std::thread::sleep(Duration::from_secs(2));
        Served {
            _rt: rt,
            _rig: rig,
            addr,
        }
    })
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((route, body)) = checks::split(data) else {
        return;
    };
    let s = served();
    let reply = checks::send(s.addr, route.0, route.1, body).expect("an answer");
    checks::check_reply(route, body, &reply);
});
