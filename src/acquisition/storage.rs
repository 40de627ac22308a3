//! Sweep storage (SYSTEM.md "Storage"): one directory per sweep under the storage root, frames
//! as 16-bit TIFF or PNG, and `manifest.json`. Every file is written to a temporary name,
//! fsynced, renamed and its directory fsynced, so a crash leaves either the old file or the
//! new one, never half of one; the manifest names a frame only after the frame is on disk. At
//! start-up [`SweepStore::recover`] marks the sweeps that were running as interrupted.

use crate::optics::{Axis, PlaneSpec};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

pub const MANIFEST: &str = "manifest.json";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SweepState {
    Running,
    Completed,
    /// Stopped on request (DELETE); the frames so far are kept.
    Cancelled,
    /// Stopped by a hardware error, named in `error`.
    Failed,
    /// The daemon stopped (or died) while it ran; every frame listed is whole.
    Interrupted,
}

impl SweepState {
    pub fn is_final(self) -> bool {
        self != SweepState::Running
    }
}

/// One stored frame and what was true when it was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FrameRecord {
    pub index: usize,
    /// File name inside the sweep's directory.
    pub file: String,
    /// Targets sent for this frame (degrees or mm, per axis).
    pub setpoints: BTreeMap<Axis, f64>,
    /// Positions the device reported after settling (degrees or mm).
    pub measured: BTreeMap<Axis, f64>,
    pub camera_sequence: u64,
    pub camera_timestamp_ns: u64,
    /// Host clock at the end of readout (ms since the Unix epoch).
    pub host_time_ms: u64,
    /// Host clock when the move for this frame was sent and when it settled.
    pub move_started_ms: u64,
    pub settled_ms: u64,
    pub exposure_us: f64,
    pub gain_db: f64,
    /// Readout time after the exposure (us), when the camera reports it.
    #[serde(default)]
    pub readout_us: Option<f64>,
    pub width_px: u32,
    pub height_px: u32,
    pub bit_depth: u8,
    /// The model's plane of sharp focus at the measured pose.
    pub plane_of_sharp_focus: Option<PlaneSpec>,
    /// Indices into the sweep's `targets_mm` that the model says are sharp in this frame (blur
    /// diameter at most `coc_um`, at the measured pose).
    pub covers_targets: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Manifest {
    pub id: String,
    pub state: SweepState,
    /// "explicit", "scan", "focal" or "tilt".
    pub kind: String,
    pub created_ms: u64,
    pub finished_ms: Option<u64>,
    pub planned_frames: usize,
    /// "tiff" or "png".
    pub format: String,
    pub targets_mm: Vec<[f64; 3]>,
    pub coc_um: f64,
    /// The planned setpoints of every frame, in order.
    pub plan: Vec<BTreeMap<Axis, f64>>,
    pub error: Option<String>,
    pub frames: Vec<FrameRecord>,
}

/// The storage root.
#[derive(Debug, Clone)]
pub struct SweepStore {
    root: PathBuf,
}

/// Writes `bytes` to `path` so that a crash leaves the old file or the new one: a temporary
/// sibling, fsync, rename, fsync of the directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "no file name"))?;
    let tmp = dir.join(format!(".{}.tmp", name.to_string_lossy()));
    {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    File::open(dir)?.sync_all()
}

impl SweepStore {
    pub fn open(root: impl Into<PathBuf>) -> io::Result<SweepStore> {
        let root = root.into();
        fs::create_dir_all(&root)?;
        Ok(SweepStore { root })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The directory of sweep `id`; ids are checked to be plain names.
    pub fn dir(&self, id: &str) -> Option<PathBuf> {
        let plain = !id.is_empty()
            && id.len() <= 64
            && id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        plain.then(|| self.root.join(id))
    }

    pub fn create(&self, manifest: &Manifest) -> io::Result<()> {
        let dir = self
            .dir(&manifest.id)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "bad sweep id"))?;
        fs::create_dir(&dir)?;
        File::open(&self.root)?.sync_all()?;
        self.save(manifest)
    }

    pub fn save(&self, manifest: &Manifest) -> io::Result<()> {
        let dir = self
            .dir(&manifest.id)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "bad sweep id"))?;
        let bytes = serde_json::to_vec_pretty(manifest).map_err(io::Error::other)?;
        write_atomic(&dir.join(MANIFEST), &bytes)
    }

    pub fn load(&self, id: &str) -> Option<Manifest> {
        let text = fs::read(self.dir(id)?.join(MANIFEST)).ok()?;
        serde_json::from_slice(&text).ok()
    }

    /// Every sweep with a readable manifest, oldest first.
    pub fn list(&self) -> Vec<Manifest> {
        let mut out: Vec<Manifest> = fs::read_dir(&self.root)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| self.load(&e.file_name().to_string_lossy()))
            .collect();
        out.sort_by(|a, b| (a.created_ms, &a.id).cmp(&(b.created_ms, &b.id)));
        out
    }

    /// The path of a frame that the manifest of `id` lists.
    pub fn frame_path(&self, id: &str, index: usize) -> Option<(PathBuf, FrameRecord)> {
        let m = self.load(id)?;
        let rec = m.frames.into_iter().find(|f| f.index == index)?;
        Some((self.dir(id)?.join(&rec.file), rec))
    }

    /// After a restart: sweeps still marked running are marked interrupted, and temporary
    /// files left by a crash are removed. Returns the ids marked.
    pub fn recover(&self) -> io::Result<Vec<String>> {
        let mut marked = Vec::new();
        for mut m in self.list() {
            if let Some(dir) = self.dir(&m.id) {
                for e in fs::read_dir(&dir)?.flatten() {
                    let name = e.file_name().to_string_lossy().to_string();
                    if name.starts_with('.') && name.ends_with(".tmp") {
                        let _ = fs::remove_file(e.path());
                    }
                }
            }
            if m.state == SweepState::Running {
                m.state = SweepState::Interrupted;
                m.error = Some("the daemon stopped while the sweep ran".into());
                m.finished_ms = Some(crate::hardware::host_time_ms());
                self.save(&m)?;
                marked.push(m.id);
            }
        }
        Ok(marked)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(id: &str) -> Manifest {
        Manifest {
            id: id.into(),
            state: SweepState::Running,
            kind: "explicit".into(),
            created_ms: 1,
            finished_ms: None,
            planned_frames: 2,
            format: "png".into(),
            targets_mm: vec![],
            coc_um: 20.0,
            plan: vec![],
            error: None,
            frames: vec![],
        }
    }

    #[test]
    fn running_sweeps_become_interrupted_and_temporaries_go() {
        let root = std::env::temp_dir().join(format!("scheimd-store-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        let store = SweepStore::open(&root).unwrap();
        store.create(&manifest("a")).unwrap();
        let mut done = manifest("b");
        done.state = SweepState::Completed;
        store.create(&done).unwrap();
        fs::write(root.join("a").join(".frame-0001.png.tmp"), b"half").unwrap();
        assert_eq!(store.recover().unwrap(), vec!["a".to_string()]);
        assert_eq!(store.load("a").unwrap().state, SweepState::Interrupted);
        assert_eq!(store.load("b").unwrap().state, SweepState::Completed);
        assert!(!root.join("a").join(".frame-0001.png.tmp").exists());
        assert!(store.dir("../etc").is_none());
        let _ = fs::remove_dir_all(&root);
    }
}
