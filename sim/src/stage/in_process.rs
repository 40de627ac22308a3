//! The simulated stage on a thread of the calling process, served on a pty: what `scheimd
//! serve` runs when no real rig is configured. The same [`StageSim`] as the `scheim-sim`
//! process, with the trigger cable and the axes' history handed to the simulated camera, and
//! the control socket's commands taken from a queue.

use super::serve::{
    point_link, replug_adapter, unplug_adapter, wait_for_host, Pty, SimOptions, StageSim,
};
use super::trigger::{PoseHistory, TriggerLine};
use std::io;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A control command for the in-process stage and, for a query, where its answer goes.
type Queued = (String, Option<std::sync::mpsc::Sender<String>>);

/// A simulated stage served on a pty from a thread of the calling process: what `scheimd serve`
/// uses when no real rig is configured. The axes' physical positions are published after every
/// step, for the simulated camera.
pub struct InProcessStage {
    pub path: PathBuf,
    truth: std::sync::Arc<std::sync::Mutex<Vec<f64>>>,
    /// The cable from the controller's trigger output to the camera.
    pub trigger_line: std::sync::Arc<TriggerLine>,
    /// Where the axes physically were, sample by sample.
    pub history: std::sync::Arc<PoseHistory>,
    /// Control-socket commands waiting for the simulator's thread (fault injection, queries),
    /// each with where its answer goes.
    commands: std::sync::Arc<std::sync::Mutex<Vec<Queued>>>,
    stop: std::sync::Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl InProcessStage {
    /// Starts the simulator's thread. With `options.link` the daemon is to open that path: it
    /// follows the current pty, so the stage can be unplugged (`unplug MS`) and comes back there,
    /// as a `/dev/serial/by-id` link does; without it, `path` is the pty itself.
    pub fn start(options: SimOptions) -> io::Result<InProcessStage> {
        let first = Pty::open()?;
        let path = match &options.link {
            Some(link) => {
                point_link(link, &first.path)?;
                link.clone()
            }
            None => first.path.clone(),
        };
        let truth = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let commands = std::sync::Arc::new(std::sync::Mutex::new(Vec::<Queued>::new()));
        let trigger_line = std::sync::Arc::new(TriggerLine::default());
        let history = std::sync::Arc::new(PoseHistory::default());
        let (t, s, c) = (truth.clone(), stop.clone(), commands.clone());
        let (line, hist) = (trigger_line.clone(), history.clone());
        let thread = std::thread::Builder::new()
            .name("scheim-sim-stage".into())
            .spawn(move || {
                let mut sim = StageSim::new(options.clone());
                let mut pty = Some(first);
                let mut replug_at: Option<Instant> = None;
                let mut last = Instant::now();
                let mut buf = [0u8; 4096];
                while !s.load(Ordering::SeqCst) {
                    let now = Instant::now();
                    let queued: Vec<Queued> = c
                        .lock()
                        .map(|mut q| q.drain(..).collect())
                        .unwrap_or_default();
                    let mut unplug = None;
                    for (line, reply) in queued {
                        let answer = sim.command(&line, now, &mut unplug);
                        if let Some(r) = reply {
                            let _ = r.send(answer);
                        }
                    }
                    let dt = now.duration_since(last).as_secs_f64() * options.time_scale;
                    last = now;
                    let mut from_host = Vec::new();
                    if let Some(p) = &pty {
                        while let Ok(n) = p.read(&mut buf) {
                            if n == 0 {
                                break;
                            }
                            from_host.extend_from_slice(&buf[..n]);
                        }
                    }
                    let out = sim.step(now, &from_host, dt);
                    if let Some(p) = &pty {
                        p.write(&out);
                    }
                    if let (Some((_, physical)), Ok(mut guard)) = (sim.poses.last(), t.lock()) {
                        *guard = physical.clone();
                    }
                    for (at, physical) in sim.poses.drain(..) {
                        hist.record(at, physical);
                    }
                    hist.published(now);
                    for e in sim.edges.drain(..) {
                        line.raise(e);
                    }
                    // Without a link path the daemon could not find the new pty: no unplug.
                    if let (Some(d), Some(_)) = (unplug, &options.link) {
                        unplug_adapter(&mut sim, &mut pty, options.link.as_deref());
                        replug_at = Some(now + d);
                    }
                    if replug_at.is_some_and(|at| now >= at) {
                        replug_at = None;
                        match replug_adapter(options.link.as_deref()) {
                            Ok(p) => pty = Some(p),
                            // Try again shortly, as a re-enumerating adapter would.
                            Err(_) => replug_at = Some(now + Duration::from_millis(100)),
                        }
                    }
                    wait_for_host(&pty);
                }
                if let Some(link) = &options.link {
                    let _ = std::fs::remove_file(link);
                }
            })?;
        Ok(InProcessStage {
            path,
            truth,
            trigger_line,
            history,
            commands,
            stop,
            thread: Some(thread),
        })
    }

    /// Physical positions of the axes (steps from each home switch).
    pub fn physical_steps(&self) -> Vec<f64> {
        self.truth.lock().map(|g| g.clone()).unwrap_or_default()
    }

    /// Injects a fault as the control socket would (`reset`, `stall N`, `unstall N`,
    /// `drop-rate P`, `corrupt-rate P`, `latency-ms MS`, and `unplug MS` when started with a
    /// link); carried out at the next step.
    pub fn control(&self, line: &str) {
        if let Ok(mut q) = self.commands.lock() {
            q.push((line.to_string(), None));
        }
    }

    /// Asks the simulator's thread as the control socket would (`truth`, `stats`, or a fault
    /// command) and waits for its answer (JSON for the queries).
    pub fn query(&self, line: &str) -> Option<String> {
        let (tx, rx) = std::sync::mpsc::channel();
        self.commands
            .lock()
            .ok()?
            .push((line.to_string(), Some(tx)));
        rx.recv_timeout(Duration::from_secs(5)).ok()
    }

    /// Moves the device started, per axis, in this boot (from `truth`).
    pub fn moves_started(&self) -> Vec<u64> {
        self.truth_counts("moves_started")
    }

    /// Moves the device started, per axis, in every boot.
    pub fn moves_started_total(&self) -> Vec<u64> {
        self.truth_counts("moves_started_total")
    }

    fn truth_counts(&self, key: &str) -> Vec<u64> {
        let truth: serde_json::Value = self
            .query("truth")
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        truth["axes"]
            .as_array()
            .map(|a| a.iter().map(|x| x[key].as_u64().unwrap_or(0)).collect())
            .unwrap_or_default()
    }

    /// A cheap handle to the same positions, for other threads.
    pub fn truth_handle(&self) -> std::sync::Arc<std::sync::Mutex<Vec<f64>>> {
        self.truth.clone()
    }
}

impl Drop for InProcessStage {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
