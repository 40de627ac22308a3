//! `/v1/sweeps`: a focal or tilt sweep given explicitly (a list of poses, or start/stop/step on
//! one axis) or planned from an iris volume; its progress and manifest; each frame; DELETE
//! cancels. Everything that can be refused is refused before the sweep exists.

use super::error::ApiError;
use super::optics::{self as optics_api, VolumeRequest, VolumeSpec};
use super::server::{AxisTargets, RigAxes};
use crate::acquisition::storage::Manifest;
use crate::acquisition::sweep::{FrameFormat, SweepPlan, MAX_FRAMES};
use crate::acquisition::{measured_pose, Acquisition};
use crate::hardware::stage::Stage;
use crate::optics::volume::SweepKind;
use crate::optics::{Axis, AxisLimits, Pose};
use serde::Deserialize;
use std::collections::BTreeMap;

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepRequest {
    /// Explicit frames: each a set of axis targets (absent axes keep the previous frame's).
    #[serde(default)]
    pub poses: Option<Vec<AxisTargets>>,
    /// Start, stop and step on one axis, the other axes at `base` (or where they are).
    #[serde(default)]
    pub scan: Option<ScanSpec>,
    /// Planned by the volume planner with this rig's lens, sensor, axes and soft limits.
    #[serde(default)]
    pub volume: Option<VolumeSweepSpec>,
    /// "tiff" (default; 16-bit frames keep their depth) or "png".
    #[serde(default)]
    pub format: Option<String>,
    /// Points (mm, {C}) whose coverage each frame's record lists (`covers_targets`).
    #[serde(default)]
    pub targets_mm: Option<Vec<[f64; 3]>>,
    /// Circle of confusion for `covers_targets` (um); the volume's when planned, else 20.
    #[serde(default)]
    pub coc_um: Option<f64>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ScanSpec {
    pub axis: Axis,
    /// Degrees or mm.
    pub start: f64,
    pub stop: f64,
    pub step: f64,
    #[serde(default)]
    pub base: Option<AxisTargets>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VolumeSweepSpec {
    pub volume: VolumeSpec,
    pub coc_um: f64,
    /// "tilt", "focal", or "shorter" (default: the planner's choice).
    #[serde(default)]
    pub sweep: Option<String>,
    #[serde(default)]
    pub grid: Option<[usize; 3]>,
    /// As in `POST /v1/optics/volume`: the fraction of each depth of field by which
    /// consecutive frames overlap (default 0).
    #[serde(default)]
    pub overlap: Option<f64>,
}

fn finite(field: &str, v: f64) -> Result<f64, ApiError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ApiError::invalid_field(field, "must be a finite number"))
    }
}

/// Turns a request into a validated plan for `acq`'s rig.
pub fn plan(acq: &Acquisition, req: SweepRequest) -> Result<SweepPlan, ApiError> {
    let format = match req.format.as_deref() {
        None | Some("tiff") => FrameFormat::Tiff,
        Some("png") => FrameFormat::Png,
        Some(other) => {
            return Err(ApiError::invalid_field(
                "format",
                format!("{other:?}: use \"tiff\" or \"png\""),
            ))
        }
    };
    let given = [
        req.poses.is_some(),
        req.scan.is_some(),
        req.volume.is_some(),
    ]
    .iter()
    .filter(|g| **g)
    .count();
    if given != 1 {
        return Err(ApiError::invalid_field(
            "",
            "give exactly one of poses, scan or volume",
        ));
    }
    let targets_mm = req.targets_mm.unwrap_or_default();
    if targets_mm.len() > 10_000 {
        return Err(ApiError::invalid_field(
            "targets_mm",
            "at most 10000 targets",
        ));
    }
    for (i, t) in targets_mm.iter().enumerate() {
        for (k, v) in t.iter().enumerate() {
            finite(&format!("targets_mm[{i}][{k}]"), *v)?;
        }
    }
    let rig = RigAxes::of(acq);
    let mut coc_um = req.coc_um;
    let (kind, frames) = if let Some(poses) = req.poses {
        if poses.is_empty() || poses.len() > MAX_FRAMES {
            return Err(ApiError::invalid_field(
                "poses",
                format!("a sweep has 1 to {MAX_FRAMES} frames, got {}", poses.len()),
            ));
        }
        let frames = poses
            .iter()
            .enumerate()
            .map(|(i, p)| p.validate(&rig, &format!("poses[{i}]")).map(|v| v.0))
            .collect::<Result<Vec<_>, _>>()?;
        ("explicit".to_string(), frames)
    } else if let Some(scan) = req.scan {
        let (start, stop, step) = (
            finite("scan.start", scan.start)?,
            finite("scan.stop", scan.stop)?,
            finite("scan.step", scan.step)?,
        );
        if step == 0.0 || (stop - start) * step < 0.0 {
            return Err(ApiError::invalid_field(
                "scan.step",
                "must be non-zero and point from start to stop",
            ));
        }
        // Counted before anything is allocated, so a huge sweep costs nothing to refuse.
        let count = ((stop - start) / step + 1e-9).floor() + 1.0;
        if count > MAX_FRAMES as f64 {
            return Err(ApiError::invalid_field(
                "scan.step",
                format!("{count} frames; a sweep has at most {MAX_FRAMES}"),
            ));
        }
        let base = match &scan.base {
            Some(b) => b.validate_partial(&rig, "scan.base")?.0,
            None => Vec::new(),
        };
        let field = "scan.axis".to_string();
        let mut frames = Vec::with_capacity(count as usize);
        for k in 0..count as usize {
            let v = start + step * k as f64;
            let mut f: Vec<(Axis, f64)> = base
                .iter()
                .copied()
                .filter(|(a, _)| *a != scan.axis)
                .collect();
            f.push((scan.axis, v));
            let one = AxisTargets::from_pairs(&f);
            frames.push(one.validate(&rig, &field)?.0);
        }
        ("scan".to_string(), frames)
    } else if let Some(vol) = req.volume {
        coc_um = coc_um.or(Some(vol.coc_um));
        plan_from_volume(acq, &rig, vol)?
    } else {
        unreachable!("exactly one source was checked above")
    };
    let coc_um = finite("coc_um", coc_um.unwrap_or(20.0))?;
    if coc_um <= 0.0 {
        return Err(ApiError::invalid_field("coc_um", "must be positive"));
    }
    Ok(SweepPlan {
        kind,
        frames,
        targets_mm,
        coc_um,
        format,
    })
}

/// The planner's request for this rig: its lens, sensor, soft limits, and where it is now.
pub fn volume_request(
    acq: &Acquisition,
    volume: VolumeSpec,
    coc_um: f64,
    grid: Option<[usize; 3]>,
    overlap: Option<f64>,
) -> VolumeRequest {
    let status = acq.stage.status();
    let axes: Vec<Axis> = status.axes.iter().map(|a| a.axis).collect();
    let limits: BTreeMap<Axis, AxisLimits> = axes
        .iter()
        .filter_map(|a| {
            acq.stage
                .soft_limits(*a)
                .map(|(min, max)| (*a, AxisLimits { min, max }))
        })
        .collect();
    let pose = measured_pose(&status).unwrap_or_else(|| {
        let mid = limits
            .get(&Axis::SensorDistance)
            .map_or(160.0, |l| 0.5 * (l.min + l.max));
        Pose::fronto_parallel(mid)
    });
    VolumeRequest {
        lens: acq.lens,
        sensor: acq.sensor,
        pose,
        volume,
        coc_um,
        axes: axes
            .into_iter()
            .filter(|a| matches!(a, Axis::LensTilt | Axis::SensorDistance))
            .collect(),
        limits,
        grid,
        framing_px: None,
        overlap,
    }
}

/// Setpoints per frame.
type Frames = Vec<Vec<(Axis, f64)>>;

fn plan_from_volume(
    acq: &Acquisition,
    rig: &RigAxes,
    vol: VolumeSweepSpec,
) -> Result<(String, Frames), ApiError> {
    let request = volume_request(acq, vol.volume, vol.coc_um, vol.grid, vol.overlap);
    let resp = optics_api::volume(&request).map_err(|mut e| {
        if let Some(f) = &e.field {
            e.field = Some(format!("volume.{f}"));
        }
        e
    })?;
    let choice = vol.sweep.as_deref().unwrap_or("shorter");
    let sweep = match choice {
        "tilt" => resp.tilt_sweep,
        "focal" => resp.focal_sweep,
        "shorter" => match resp.shorter_sweep.as_str() {
            "focal" | "single_pose" => resp.focal_sweep.or(resp.tilt_sweep),
            _ => resp.tilt_sweep.or(resp.focal_sweep),
        },
        other => {
            return Err(ApiError::invalid_field(
                "volume.sweep",
                format!("{other:?}: use tilt, focal or shorter"),
            ))
        }
    };
    let Some(sweep) = sweep else {
        return Err(ApiError::invalid_field(
            "volume.sweep",
            "this rig's axes cannot make that sweep",
        ));
    };
    if sweep.frames.len() > MAX_FRAMES {
        return Err(ApiError::invalid_field(
            "volume",
            format!(
                "the plan has {} frames; at most {MAX_FRAMES}",
                sweep.frames.len()
            ),
        ));
    }
    let moving: &[Axis] = if sweep.kind == SweepKind::Tilt {
        &[Axis::LensTilt, Axis::SensorDistance]
    } else {
        &[Axis::SensorDistance]
    };
    let frames = sweep
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let pairs: Vec<(Axis, f64)> = moving
                .iter()
                .map(|a| (*a, a.to_external(f.pose.get(*a))))
                .collect();
            AxisTargets::from_pairs(&pairs)
                .validate(rig, &format!("volume (planned frame {i})"))
                .map(|v| v.0)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let kind = match sweep.kind {
        SweepKind::Focal => "focal",
        SweepKind::Tilt => "tilt",
    };
    Ok((kind.to_string(), frames))
}

/// One line of `GET /v1/sweeps`.
#[derive(Debug, Clone, serde::Serialize, schemars::JsonSchema)]
pub struct SweepSummary {
    pub id: String,
    pub state: crate::acquisition::storage::SweepState,
    pub kind: String,
    pub planned_frames: usize,
    /// Frames stored so far.
    pub frames: usize,
    pub created_ms: u64,
    pub finished_ms: Option<u64>,
    pub error: Option<String>,
    pub url: String,
}

/// The answer to `POST /v1/sweeps`.
#[derive(Debug, Clone, serde::Serialize, schemars::JsonSchema)]
pub struct SweepAccepted {
    pub id: String,
    pub url: String,
    pub planned_frames: usize,
}

pub fn summary(m: &Manifest) -> SweepSummary {
    SweepSummary {
        id: m.id.clone(),
        state: m.state,
        kind: m.kind.clone(),
        planned_frames: m.planned_frames,
        frames: m.frames.len(),
        created_ms: m.created_ms,
        finished_ms: m.finished_ms,
        error: m.error.clone(),
        url: format!("/v1/sweeps/{}", m.id),
    }
}
