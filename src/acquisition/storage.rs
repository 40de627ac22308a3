//! Sweep storage (SYSTEM.md "Storage"): one directory per sweep under the storage root, frames
//! as 16-bit TIFF or PNG, and `manifest.json`. Every file is written to a temporary name,
//! fsynced, renamed and its directory fsynced, so a crash leaves either the old file or the
//! new one, never half of one; the manifest names a frame only after the frame is on disk. At
//! start-up [`SweepStore::recover`] marks the sweeps that were running as interrupted.
//!
//! A full disk must not leave a sweep `running` for ever: each sweep directory holds a reserve
//! file sized for its final manifest ([`RESERVE`]); when a write fails for want of space, the
//! reserve is given up and the manifest written in its place. A manifest that still cannot be
//! written (the disk gone read-only, say) is kept in memory, and [`SweepStore::load`] and
//! [`SweepStore::list`] answer with it, so the API reports the state the sweep truly ended in.

use crate::optics::{Axis, PlaneSpec};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

pub const MANIFEST: &str = "manifest.json";

/// The space kept free in each sweep directory for its final manifest (a temporary name, so
/// that recovery removes it like any other leftover).
pub const RESERVE: &str = ".reserve.tmp";

/// Manifest bytes per frame record, with room to spare (a record is about 900 bytes of pretty
/// JSON, and its focus measure's 64 tiles about 2 KB more).
pub const MANIFEST_BYTES_PER_FRAME: u64 = 6144;

/// Bytes a sweep of `frames` needs on disk besides its frames: every rewrite of the manifest
/// keeps the old one until the rename, so twice the final manifest, plus its reserve.
pub fn manifest_bytes(frames: usize) -> u64 {
    3 * (4096 + MANIFEST_BYTES_PER_FRAME * frames as u64)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SweepState {
    Running,
    Completed,
    /// Stopped on request (DELETE, a stop or an emergency stop: `stopped_by` says which); the
    /// frames so far are kept.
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
    /// How sharp the pixels are, whole frame and tiles (`quality::focus`); absent in sweeps
    /// stored before it was measured.
    #[serde(default)]
    pub focus: Option<crate::quality::focus::FocusMeasure>,
    /// The iris in the frame (`quality::iris`: pupil and limbus in pixels, ISO/IEC 19794-6
    /// grade, the ring's focus); absent where none was found or the frame was not measured
    /// (`focus` absent too).
    #[serde(default)]
    pub iris: Option<crate::quality::iris::IrisMeasure>,
}

impl FrameRecord {
    /// The pose the stage reported for this frame (degrees and mm in the record, the model's
    /// radians and mm out); `None` when the record has no sensor distance. Axes a record does
    /// not name stand at zero.
    pub fn measured_pose(&self) -> Option<crate::optics::Pose> {
        let mut pose = crate::optics::Pose::fronto_parallel(f64::NAN);
        for (axis, value) in &self.measured {
            pose.set(*axis, axis.to_internal(*value));
        }
        pose.sensor_distance_mm.is_finite().then_some(pose)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Manifest {
    pub id: String,
    pub state: SweepState,
    pub kind: SweepOrigin,
    pub created_ms: u64,
    pub finished_ms: Option<u64>,
    pub planned_frames: usize,
    pub format: FrameFormat,
    pub targets_mm: Vec<[f64; 3]>,
    pub coc_um: f64,
    /// The planned setpoints of every frame, in order.
    pub plan: Vec<BTreeMap<Axis, f64>>,
    pub error: Option<String>,
    /// What ended the sweep early, when something did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped_by: Option<StoppedBy>,
    pub frames: Vec<FrameRecord>,
    /// Who started the exposures: the stage's trigger output (a triggered run) or the host
    /// (software); `None` until the sweep has decided, and in manifests older than the
    /// triggered runs (all software).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub triggered_by: Option<TriggerSource>,
    /// Frames a triggered run missed (a trigger the camera did not see, a frame it dropped:
    /// no exposure fell on the frame's pulse), taken again in software after the run, in the
    /// order they were taken.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub retaken_frames: Vec<usize>,
    /// The composite, index map and depth from focus made from the frames
    /// (`acquisition::products`), once made; every file it names is whole on disk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub products: Option<super::products::SweepProducts>,
    /// Where every axis stood (measured) when the sweep began: its first move starts there.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub start_pose: BTreeMap<Axis, f64>,
    /// A completed sweep's physical bound, its parts and how far over it the sweep ran
    /// (`acquisition::bound`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bound: Option<super::bound::SweepBound>,
}

/// Who started a sweep's exposures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum TriggerSource {
    /// The stage controller's trigger output, wired to the camera's input.
    Hardware,
    /// The host, after each move had settled.
    Software,
}

/// Where a sweep's frames came from: explicit poses, a scan of one axis, or a volume's planned
/// focal or tilt sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SweepOrigin {
    Explicit,
    Scan,
    Focal,
    Tilt,
}

impl From<crate::optics::volume::SweepKind> for SweepOrigin {
    fn from(kind: crate::optics::volume::SweepKind) -> SweepOrigin {
        match kind {
            crate::optics::volume::SweepKind::Focal => SweepOrigin::Focal,
            crate::optics::volume::SweepKind::Tilt => SweepOrigin::Tilt,
        }
    }
}

/// How frames are stored or sent: TIFF (16-bit frames keep their depth) or PNG.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FrameFormat {
    Tiff,
    Png,
}

impl FrameFormat {
    /// The file name extension (and the `format` word in the API).
    pub fn extension(self) -> &'static str {
        match self {
            FrameFormat::Tiff => "tiff",
            FrameFormat::Png => "png",
        }
    }
}

/// What ended a sweep before its last frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum StoppedBy {
    /// `POST /v1/sweeps/{id}/cancel`.
    Cancel,
    /// `POST /v1/stage/stop`.
    Stop,
    /// `POST /v1/stage/emergency-stop`.
    EmergencyStop,
    /// The daemon was stopping (SIGTERM).
    Shutdown,
}

impl StoppedBy {
    /// The wire name (as serde writes it).
    pub fn as_str(self) -> &'static str {
        match self {
            StoppedBy::Cancel => "cancel",
            StoppedBy::Stop => "stop",
            StoppedBy::EmergencyStop => "emergency_stop",
            StoppedBy::Shutdown => "shutdown",
        }
    }
}

/// The storage root.
#[derive(Debug, Clone)]
pub struct SweepStore {
    root: PathBuf,
    /// Manifests whose last write failed, by sweep id: what the API reports for them.
    unsaved: std::sync::Arc<std::sync::Mutex<std::collections::HashMap<String, Manifest>>>,
}

fn is_full(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::StorageFull || e.raw_os_error() == Some(28)
}

/// Bytes available to an unprivileged writer on the filesystem holding `path` (statvfs).
pub fn free_bytes(path: &Path) -> io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes())
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "a NUL in the path"))?;
    // SAFETY: `c` is a valid NUL-terminated path and `s` a properly sized, writable statvfs
    // that the call fills in; nothing is retained past it.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(c.as_ptr(), &mut s) } != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(s.f_bavail as u64 * s.f_frsize as u64)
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

/// The directory under the storage root where a calibration session's apply writes its
/// profile: never a sweep.
pub const CALIBRATIONS_DIR: &str = "calibrations";

/// An id as the API documents them (`^[A-Za-z0-9_-]{1,64}$`): what may name a directory.
pub fn is_plain_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl SweepStore {
    pub fn open(root: impl Into<PathBuf>) -> io::Result<SweepStore> {
        let root = root.into();
        fs::create_dir_all(&root)?;
        Ok(SweepStore {
            root,
            unsaved: Default::default(),
        })
    }

    /// Bytes free for new sweeps.
    pub fn free_bytes(&self) -> io::Result<u64> {
        free_bytes(&self.root)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The directory of sweep `id`; ids are checked to be plain names, and the calibrations'
    /// directory is never a sweep's.
    pub fn dir(&self, id: &str) -> Option<PathBuf> {
        (is_plain_id(id) && id != CALIBRATIONS_DIR).then(|| self.root.join(id))
    }

    /// Creates the sweep's directory, its reserve (sized for `planned_frames`) and its first
    /// manifest.
    pub fn create(&self, manifest: &Manifest) -> io::Result<()> {
        let dir = self
            .dir(&manifest.id)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "bad sweep id"))?;
        fs::create_dir(&dir)?;
        File::open(&self.root)?.sync_all()?;
        let reserve = vec![0u8; manifest_bytes(manifest.planned_frames) as usize / 3];
        write_atomic(&dir.join(RESERVE), &reserve)?;
        self.save(manifest)
    }

    /// Replaces the manifest whole. Out of space, the reserve goes and the write is tried again;
    /// a manifest that cannot be written is remembered, and answered by [`SweepStore::load`].
    pub fn save(&self, manifest: &Manifest) -> io::Result<()> {
        let dir = self
            .dir(&manifest.id)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "bad sweep id"))?;
        let bytes = serde_json::to_vec_pretty(manifest).map_err(io::Error::other)?;
        let path = dir.join(MANIFEST);
        let mut r = write_atomic(&path, &bytes);
        if r.as_ref().is_err_and(is_full) && fs::remove_file(dir.join(RESERVE)).is_ok() {
            tracing::warn!(sweep = %manifest.id, "storage full: the manifest takes the reserve");
            r = write_atomic(&path, &bytes);
        }
        let mut unsaved = self.unsaved.lock().unwrap_or_else(|e| e.into_inner());
        match &r {
            Ok(()) => {
                unsaved.remove(&manifest.id);
            }
            Err(_) => {
                unsaved.insert(manifest.id.clone(), manifest.clone());
            }
        }
        r
    }

    /// A sweep's manifest has reached its final state: its reserve is no longer needed.
    pub fn finish(&self, id: &str) {
        if let Some(dir) = self.dir(id) {
            let _ = fs::remove_file(dir.join(RESERVE));
        }
    }

    /// The manifest of sweep `id`: `Ok(None)` when there is no such sweep, an error when its
    /// manifest cannot be read or is not a manifest (a sweep never vanishes behind a 404).
    pub fn load(&self, id: &str) -> io::Result<Option<Manifest>> {
        let unsaved = self
            .unsaved
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
            .cloned();
        if let Some(m) = unsaved {
            // What could not be written may be writable now (descriptors or space freed): try
            // again, and answer with it either way.
            if self.save(&m).is_ok() && m.state.is_final() {
                self.finish(id);
            }
            return Ok(Some(m));
        }
        let Some(dir) = self.dir(id) else {
            return Ok(None);
        };
        let text = match fs::read(dir.join(MANIFEST)) {
            Ok(t) => t,
            // A directory is a sweep's from its creation, which writes the reserve before the
            // first manifest: one with neither (or no directory) is not a sweep.
            Err(e) if e.kind() == io::ErrorKind::NotFound && !dir.join(RESERVE).exists() => {
                return Ok(None)
            }
            Err(e) => return Err(e),
        };
        let mut manifest: Manifest = serde_json::from_slice(&text)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("{MANIFEST}: {e}")))?;
        // A sweep is the directory it is in: a sweep's directory copied or renamed (taken off
        // the rig to fuse elsewhere, say) still holds the manifest naming the sweep it was
        // copied from, and [`SweepStore::save`] writes where the id says. Without this, the
        // products made from the copy would be recorded in the original's manifest (or fail
        // where the original is not).
        manifest.id = id.to_owned();
        Ok(Some(manifest))
    }

    /// Every sweep directory, oldest first: its manifest, or why it cannot be read.
    pub fn list(&self) -> Vec<(String, io::Result<Manifest>)> {
        let mut out: Vec<(String, io::Result<Manifest>)> = fs::read_dir(&self.root)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .filter_map(|e| {
                let id = e.file_name().to_string_lossy().to_string();
                self.dir(&id)?;
                // Only sweeps: a directory that is not one (see `load`) is not listed.
                let m = self.load(&id).transpose()?;
                Some((id, m))
            })
            .collect();
        let key = |(id, m): &(String, io::Result<Manifest>)| {
            (m.as_ref().map_or(u64::MAX, |m| m.created_ms), id.clone())
        };
        out.sort_by_key(key);
        out
    }

    /// The manifest lists which frames a sweep has; a path is returned only for those.
    pub fn frame_path(&self, id: &str, index: usize) -> io::Result<Option<(PathBuf, FrameRecord)>> {
        let Some(m) = self.load(id)? else {
            return Ok(None);
        };
        let Some(dir) = self.dir(id) else {
            return Ok(None);
        };
        Ok(m.frames
            .into_iter()
            .find(|f| f.index == index)
            .map(|rec| (dir.join(&rec.file), rec)))
    }

    /// Removes a sweep that has ended, frames and all. Refused (`Ok(false)`) while its manifest
    /// says it runs; `Ok(true)` once it is gone.
    pub fn remove(&self, id: &str) -> io::Result<bool> {
        let Some(m) = self.load(id)? else {
            return Err(io::Error::new(io::ErrorKind::NotFound, "no such sweep"));
        };
        if !m.state.is_final() {
            return Ok(false);
        }
        let dir = self
            .dir(id)
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "bad sweep id"))?;
        fs::remove_dir_all(&dir)?;
        File::open(&self.root)?.sync_all()?;
        self.unsaved
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id);
        Ok(true)
    }

    /// After a restart: sweeps still marked running are marked interrupted, and what a crash
    /// left behind goes: temporary files (and reserves), and frame files the manifest does not
    /// list (written, but not yet recorded, when the daemon died). Returns the ids marked.
    pub fn recover(&self) -> io::Result<Vec<String>> {
        let mut marked = Vec::new();
        for (id, m) in self.list() {
            let mut m = match m {
                Ok(m) => m,
                Err(e) => {
                    tracing::error!(sweep = %id, "cannot read the manifest: {e}");
                    continue;
                }
            };
            if let Some(dir) = self.dir(&m.id) {
                for e in fs::read_dir(&dir)?.flatten() {
                    let name = e.file_name().to_string_lossy().to_string();
                    let temporary = name.starts_with('.') && name.ends_with(".tmp");
                    let orphan =
                        name.starts_with("frame-") && !m.frames.iter().any(|f| f.file == name);
                    if temporary || orphan {
                        if orphan {
                            tracing::warn!(sweep = %m.id, file = %name, "removing a frame the manifest never listed");
                        }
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
            kind: SweepOrigin::Explicit,
            created_ms: 1,
            finished_ms: None,
            planned_frames: 2,
            format: FrameFormat::Png,
            targets_mm: vec![],
            coc_um: 20.0,
            plan: vec![],
            error: None,
            stopped_by: None,
            products: None,
            triggered_by: None,
            retaken_frames: vec![],
            frames: vec![],
            start_pose: BTreeMap::new(),
            bound: None,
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
        // A frame written whole but never recorded (the crash came between the two).
        fs::write(root.join("a").join("frame-00000.png"), b"whole").unwrap();
        assert_eq!(store.recover().unwrap(), vec!["a".to_string()]);
        assert_eq!(
            store.load("a").unwrap().unwrap().state,
            SweepState::Interrupted
        );
        assert_eq!(
            store.load("b").unwrap().unwrap().state,
            SweepState::Completed
        );
        // A corrupt manifest is an error, not a missing sweep.
        fs::write(root.join("b").join(MANIFEST), b"{ not json").unwrap();
        assert!(store.load("b").is_err());
        assert!(store.load("c").unwrap().is_none());
        assert!(store.list().iter().any(|(id, m)| id == "b" && m.is_err()));
        assert!(!root.join("a").join(".frame-0001.png.tmp").exists());
        assert!(!root.join("a").join("frame-00000.png").exists());
        assert!(!root.join("a").join(RESERVE).exists());
        assert!(store.dir("../etc").is_none());
        let _ = fs::remove_dir_all(&root);
    }

    #[test]
    fn a_copied_sweep_is_the_sweep_its_directory_names() {
        let root = std::env::temp_dir().join(format!("scheimd-store-copy-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        let store = SweepStore::open(&root).unwrap();
        let mut original = manifest("a");
        original.state = SweepState::Completed;
        store.create(&original).unwrap();
        fs::create_dir(root.join("copy")).unwrap();
        fs::copy(
            root.join("a").join(MANIFEST),
            root.join("copy").join(MANIFEST),
        )
        .unwrap();
        let mut copy = store.load("copy").unwrap().unwrap();
        assert_eq!(copy.id, "copy");
        copy.state = SweepState::Failed;
        store.save(&copy).unwrap();
        assert_eq!(
            store.load("copy").unwrap().unwrap().state,
            SweepState::Failed
        );
        // The sweep it was copied from is untouched.
        assert_eq!(
            store.load("a").unwrap().unwrap().state,
            SweepState::Completed
        );
        let _ = fs::remove_dir_all(&root);
    }
}
