//! Arbitrary request bodies into every route that takes one, on the built-in rig served over
//! loopback (started once per fuzzing process). The check is in `checks/api_body.rs`, which
//! `tests/fuzz_api_corpus.rs` also runs over the committed corpus.
#![no_main]

#[path = "../checks/api_body.rs"]
mod checks;

use scheimd::rig::{SimRig, SimRigOptions};
use scheimd::serve::{serve, ServeLimits};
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
        let (tx, rx) = std::sync::mpsc::channel();
        let state = rig.state.clone();
        rt.spawn(async move {
            let addr = "127.0.0.1:0".parse().expect("addr");
            let _ = serve(state, addr, ServeLimits::default(), move |a| {
                let _ = tx.send(a);
            })
            .await;
        });
        let addr = rx.recv_timeout(Duration::from_secs(5)).expect("bound");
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
