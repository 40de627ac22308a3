//! Aravis's fake GigE Vision camera (`arv-fake-gv-camera-0.8` on loopback) for the tests of
//! the Aravis backend (feature `aravis`).

use scheimd::hardware::aravis_camera::AravisCamera;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The fake GigE camera binds fixed UDP ports: one test at a time.
pub static FAKE: Mutex<()> = Mutex::new(());

pub struct FakeGv(Child);

impl FakeGv {
    pub fn start() -> FakeGv {
        let child = Command::new("arv-fake-gv-camera-0.8")
            .args(["-i", "127.0.0.1"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("arv-fake-gv-camera-0.8 (Debian package aravis-tools)");
        std::thread::sleep(Duration::from_millis(500));
        FakeGv(child)
    }
}

impl Drop for FakeGv {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn open_with_retry(id: &str) -> AravisCamera {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        match AravisCamera::open(Some(id)) {
            Ok(c) => return c,
            Err(e) if Instant::now() > deadline => panic!("cannot open {id}: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(200)),
        }
    }
}
