//! The serial stage driver against `scheim-sim`, through a real pty: homing, moves, a lossy
//! link, a device reset mid-move, an unplugged adapter, a stall, and soft limits.

use scheimd::hardware::serial_stage::SerialOptions;
use scheimd::hardware::sim_rig::sim_rig_axes;
use scheimd::hardware::{SerialStage, Stage, StageError};
use scheimd::optics::Axis;
use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

struct Sim {
    child: Child,
    dir: PathBuf,
}

static NEXT: AtomicUsize = AtomicUsize::new(0);

impl Sim {
    fn spawn(extra: &[&str]) -> Sim {
        let dir = std::env::temp_dir().join(format!(
            "scheimd-e2e-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::SeqCst)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_scheim-sim"))
            .arg("--link")
            .arg(dir.join("tty"))
            .arg("--control")
            .arg(dir.join("control"))
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("spawn scheim-sim");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first = lines.next().unwrap().unwrap();
        assert!(first.starts_with("port: /dev/pts/"), "first line: {first}");
        // Wait for the control line: the sim is fully up.
        for line in lines.by_ref() {
            if line.unwrap().starts_with("control:") {
                break;
            }
        }
        std::thread::spawn(move || for _ in lines {});
        Sim { child, dir }
    }

    fn link(&self) -> PathBuf {
        self.dir.join("tty")
    }

    fn control(&self, cmd: &str) -> String {
        let mut s = UnixStream::connect(self.dir.join("control")).unwrap();
        writeln!(s, "{cmd}").unwrap();
        let mut line = String::new();
        BufReader::new(s).read_line(&mut line).unwrap();
        line.trim().to_string()
    }

    fn truth(&self) -> Value {
        serde_json::from_str(&self.control("truth")).unwrap()
    }

    fn moves_started(&self) -> u64 {
        self.truth()["axes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["moves_started"].as_u64().unwrap())
            .sum()
    }

    /// Physical position of axis `i` in steps.
    fn physical(&self, i: usize) -> f64 {
        self.truth()["axes"][i]["physical_steps"].as_f64().unwrap()
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn stage(sim: &Sim) -> SerialStage {
    SerialStage::open(SerialOptions::new(sim.link()), sim_rig_axes())
}

const ALL: [Axis; 5] = Axis::ALL;

async fn connected_and_homed(sim: &Sim) -> SerialStage {
    let st = stage(sim);
    assert!(st.wait_connected(Duration::from_secs(5)).await, "no link");
    st.home(&ALL).await.expect("homing");
    st
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn home_move_and_read_positions() {
    let sim = Sim::spawn(&["--time-scale", "10"]);
    let st = stage(&sim);
    assert!(st.wait_connected(Duration::from_secs(5)).await);
    // Fresh from power-up nothing is homed, and nothing moves.
    assert!(st.status().axes.iter().all(|a| a.needs_home));
    assert!(matches!(
        st.move_to(&[(Axis::LensTilt, 1.0)]).await,
        Err(StageError::NeedsHome {
            axis: Axis::LensTilt
        })
    ));
    let device = st.identify().await.expect("identify");
    assert_eq!(device.protocol_version, 1);
    assert_eq!(device.axis_count, 5);
    assert_eq!(device.axes.len(), 5);
    assert!(
        st.status().config_errors.is_empty(),
        "{:?}",
        st.status().config_errors
    );
    st.home(&ALL).await.expect("homing");
    let report = st
        .move_to(&[(Axis::LensTilt, 5.0), (Axis::SensorDistance, 170.0)])
        .await
        .expect("move");
    let tilt = report
        .axes
        .iter()
        .find(|a| a.axis == Axis::LensTilt)
        .unwrap();
    let dist = report
        .axes
        .iter()
        .find(|a| a.axis == Axis::SensorDistance)
        .unwrap();
    assert!(
        (tilt.measured - 5.0).abs() < 1e-9 && (dist.measured - 170.0).abs() < 1e-9,
        "{report:?}"
    );
    assert!(tilt.homed && !tilt.needs_home);
    // The simulator's ground truth agrees: 5 deg = 2000 steps, 170 mm = 30000 steps from home.
    assert!(
        (sim.physical(0) - 2000.0).abs() < 1.0,
        "{}",
        sim.physical(0)
    );
    assert!(
        (sim.physical(4) - 30000.0).abs() < 1.0,
        "{}",
        sim.physical(4)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thousand_moves_over_a_lossy_link() {
    let sim = Sim::spawn(&[
        "--time-scale",
        "50",
        "--drop-rate",
        "0.01",
        "--corrupt-rate",
        "0.01",
        "--seed",
        "7",
    ]);
    let st = connected_and_homed(&sim).await;
    let before = sim.moves_started();
    let started = Instant::now();
    for k in 0..1000 {
        let target = if k % 2 == 0 { 1.0 } else { -1.0 } + (k % 7) as f64 * 0.25;
        let t0 = Instant::now();
        let report = st
            .move_to(&[(Axis::LensSwing, target)])
            .await
            .unwrap_or_else(|e| panic!("move {k}: {e}: {}", sim.control("stats")));
        if std::env::var("E2E_TRACE").is_ok() {
            eprintln!("move {k}: {:?}", t0.elapsed());
        }
        let swing = report
            .axes
            .iter()
            .find(|a| a.axis == Axis::LensSwing)
            .unwrap();
        assert!((swing.measured - target).abs() < 1e-9);
    }
    let elapsed = started.elapsed();
    // Exactly one execution per move on the device: none lost, none duplicated.
    assert_eq!(sim.moves_started() - before, 1000);
    let last = -1.0 + (999 % 7) as f64 * 0.25;
    assert!((sim.physical(1) - last * 400.0).abs() < 1.0);
    eprintln!(
        "1000 moves over the lossy link in {:.1} s",
        elapsed.as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reset_mid_move_fails_the_move_and_needs_home() {
    let sim = Sim::spawn(&["--time-scale", "1"]);
    let st = stage(&sim);
    assert!(st.wait_connected(Duration::from_secs(5)).await);
    st.home(&[Axis::SensorDistance]).await.expect("home");
    let mover = st.clone();
    let long_move =
        tokio::spawn(async move { mover.move_to(&[(Axis::SensorDistance, 190.0)]).await });
    tokio::time::sleep(Duration::from_millis(400)).await;
    let reset_at = Instant::now();
    assert_eq!(sim.control("reset"), "ok");
    let result = long_move.await.unwrap();
    let detected = reset_at.elapsed();
    assert_eq!(result, Err(StageError::DeviceReset));
    // Within one heartbeat (100 ms) and a round trip.
    assert!(detected < Duration::from_millis(300), "{detected:?}");
    let s = st.status();
    assert!(s.axes.iter().all(|a| a.needs_home), "{s:?}");
    assert!(st.wait_connected(Duration::from_secs(2)).await);
    assert_eq!(
        st.move_to(&[(Axis::SensorDistance, 150.0)]).await,
        Err(StageError::NeedsHome {
            axis: Axis::SensorDistance
        })
    );
    st.home(&[Axis::SensorDistance]).await.expect("home again");
    st.move_to(&[(Axis::SensorDistance, 150.0)])
        .await
        .expect("move after homing");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unplug_and_replug_reconnects_without_a_restart() {
    let sim = Sim::spawn(&["--time-scale", "10"]);
    let st = connected_and_homed(&sim).await;
    st.move_to(&[(Axis::LensTilt, 2.0)]).await.expect("move");
    assert_eq!(sim.control("unplug 300"), "ok");
    let mut rx = st.subscribe();
    tokio::time::timeout(Duration::from_secs(3), rx.wait_for(|s| !s.link_up))
        .await
        .expect("link loss noticed")
        .unwrap();
    tokio::time::timeout(
        Duration::from_secs(5),
        rx.wait_for(|s| s.link_up && s.connections >= 2),
    )
    .await
    .expect("reconnected")
    .unwrap();
    // The link was lost, so positions are not trusted until homed.
    assert!(matches!(
        st.move_to(&[(Axis::LensTilt, 0.0)]).await,
        Err(StageError::NeedsHome { .. })
    ));
    st.home(&ALL).await.expect("home after replug");
    st.move_to(&[(Axis::LensTilt, -3.0)])
        .await
        .expect("move after replug");
    assert!((sim.physical(0) + 1200.0).abs() < 1.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_move_past_a_soft_limit_never_reaches_the_wire() {
    let sim = Sim::spawn(&["--time-scale", "10"]);
    let st = connected_and_homed(&sim).await;
    let before = sim.moves_started();
    let where_before = sim.physical(0);
    for bad in [15.5, -40.0] {
        assert!(matches!(
            st.move_to(&[(Axis::LensTilt, bad)]).await,
            Err(StageError::SoftLimit {
                axis: Axis::LensTilt,
                ..
            })
        ));
    }
    // A bad axis in a multi-axis move stops the whole move before anything is sent.
    assert!(matches!(
        st.move_to(&[(Axis::LensSwing, 1.0), (Axis::SensorDistance, 300.0)])
            .await,
        Err(StageError::SoftLimit {
            axis: Axis::SensorDistance,
            ..
        })
    ));
    assert!(matches!(
        st.move_to(&[(Axis::LensTilt, f64::NAN)]).await,
        Err(StageError::NotFinite { .. })
    ));
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(sim.moves_started(), before);
    assert_eq!(sim.physical(0), where_before);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_config_that_disagrees_with_the_device_refuses_to_move() {
    let sim = Sim::spawn(&["--time-scale", "10"]);
    let mut axes = sim_rig_axes();
    axes[0].steps_per_unit = 200.0;
    let st = SerialStage::open(SerialOptions::new(sim.link()), axes);
    st.identify().await.expect("identify");
    st.home(&[Axis::LensTilt])
        .await
        .expect("homing works regardless");
    let r = st.move_to(&[(Axis::LensTilt, 1.0)]).await;
    assert!(
        matches!(
            r,
            Err(StageError::ConfigMismatch {
                axis: Axis::LensTilt,
                ..
            })
        ),
        "{r:?}"
    );
    assert_eq!(sim.moves_started(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stall_faults_the_axis_and_needs_home() {
    let sim = Sim::spawn(&["--time-scale", "1"]);
    let st = stage(&sim);
    assert!(st.wait_connected(Duration::from_secs(5)).await);
    st.home(&[Axis::SensorDistance]).await.expect("home");
    let mover = st.clone();
    let m = tokio::spawn(async move { mover.move_to(&[(Axis::SensorDistance, 190.0)]).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(sim.control("stall sensor_distance"), "ok");
    let r = m.await.unwrap();
    assert!(
        matches!(
            r,
            Err(StageError::Faulted {
                axis: Axis::SensorDistance,
                ..
            })
        ),
        "{r:?}"
    );
    let s = st.status();
    assert!(s.axes[4].needs_home);
}
