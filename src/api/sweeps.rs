//! `/v1/sweeps`: a focal or tilt sweep given explicitly (a list of poses, or start/stop/step on
//! one axis) or planned from an iris volume; its progress and manifest; each frame; DELETE
//! cancels. Everything that can be refused is refused before the sweep exists.

use super::error::{stage_problem, ApiError};
use super::json::{JsonBody, QueryParams};
use super::optics::http::rig_context;
use super::optics::rig::RigContext;
use super::optics::{self as optics_api, ShorterSweep, VolumeRequest, VolumeSpec};
use super::present;
use super::state::{blocking, AppState};
use super::targets::{AxisTargets, RigAxes, Validated};
use crate::acquisition::event_body::{Deleted, EventBody, SweepNews};
use crate::acquisition::storage::{Manifest, SweepOrigin, SweepState};
use crate::acquisition::sweep::{FrameFormat, StartError, SweepPlan, SweepTrigger, MAX_FRAMES};
use crate::acquisition::Acquisition;
use crate::hardware::stage::StageError;
use crate::optics::volume::SweepKind;
use crate::optics::{Axis, Pose};
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use std::collections::BTreeMap;

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(extend("oneOf" = [{"required": ["poses"]}, {"required": ["scan"]}, {"required": ["volume"]}]))]
pub struct SweepRequest {
    /// Explicit frames: each a set of axis targets (absent axes keep the previous frame's).
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "Vec<AxisTargets>", length(min = 1, max = 2000))]
    pub poses: Option<Vec<AxisTargets>>,
    /// Start, stop and step on one axis, the other axes at `base` (or where they are).
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "ScanSpec")]
    pub scan: Option<ScanSpec>,
    /// Planned by the volume planner with this rig's lens, sensor, axes and soft limits.
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "VolumeSweepSpec")]
    pub volume: Option<VolumeSweepSpec>,
    /// `tiff` (default; 16-bit frames keep their depth) or `png`.
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "FrameFormat")]
    pub format: Option<FrameFormat>,
    /// Points (mm, {C}) whose coverage each frame's record lists (`covers_targets`).
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "Vec<[f64; 3]>", length(max = 10_000), inner(inner(range(min = -1e7, max = 1e7))))]
    pub targets_mm: Option<Vec<[f64; 3]>>,
    /// Circle of confusion for `covers_targets` (um); the volume's when planned, else 20.
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "f64", range(min = crate::optics::wire::MIN_COC_UM, max = crate::optics::wire::MAX_COC_UM))]
    pub coc_um: Option<f64>,
    /// Measure each frame as it is stored (default true): its focus, whole frame and tiles,
    /// and the iris if one is in view (about 16 ms of one core per 1280 x 1024 frame, while
    /// the next move runs). `false` leaves the records' `focus` and `iris` out, and
    /// `GET /v1/sweeps/{id}/best` with nothing to choose by.
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "bool")]
    pub quality: Option<bool>,
    /// Who starts each exposure (default `auto`): `hardware`, the stage's trigger output
    /// wired to the camera's input (the stage works through the frames by itself, no round
    /// trip between two; refused by the sweep, which then fails saying why, when either end
    /// has none); `software`, the host after each move has settled; `auto`, hardware when both
    /// ends have it. The manifest's `triggered_by` says which ran.
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "SweepTrigger")]
    pub trigger: Option<SweepTrigger>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ScanSpec {
    pub axis: Axis,
    /// Degrees or mm.
    #[schemars(range(min = -1e6, max = 1e6))]
    pub start: f64,
    #[schemars(range(min = -1e6, max = 1e6))]
    pub stop: f64,
    /// Non-zero, pointing from start to stop; at most 2000 frames.
    #[schemars(range(min = -1e6, max = 1e6), extend("not" = {"const": 0}))]
    pub step: f64,
    #[serde(default, deserialize_with = "present::value")]
    #[schemars(with = "AxisTargets")]
    pub base: Option<AxisTargets>,
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VolumeSweepSpec {
    pub volume: VolumeSpec,
    /// Circle of confusion on the sensor (um).
    #[schemars(range(min = crate::optics::wire::MIN_COC_UM, max = crate::optics::wire::MAX_COC_UM))]
    pub coc_um: f64,
    /// Which planned sweep to run (default `shorter`: the planner's choice).
    #[serde(default)]
    pub sweep: Option<SweepChoice>,
    /// Grid points per side, 1 to 40 each (as in `POST /v1/optics/volume`).
    #[serde(default, deserialize_with = "crate::optics::wire::grid")]
    #[schemars(inner(range(min = 1, max = 40)))]
    pub grid: Option<[usize; 3]>,
    /// As in `POST /v1/optics/volume`: the fraction of each depth of field by which
    /// consecutive frames overlap (default 0).
    #[serde(default)]
    #[schemars(range(min = 0.0, max = 0.95))]
    pub overlap: Option<f64>,
}

/// Which of a volume's planned sweeps to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SweepChoice {
    /// Lens tilt steps on a fan of planes of focus.
    Tilt,
    /// Sensor distance steps.
    Focal,
    /// The one the planner finds shorter (full coverage first, then fewer frames).
    Shorter,
}

/// Turns a request into a validated plan for `acq`'s rig.
pub fn plan(acq: &Acquisition, req: SweepRequest) -> Result<SweepPlan, ApiError> {
    let format = req.format.unwrap_or(FrameFormat::Tiff);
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
        crate::optics::wire::point(&format!("targets_mm[{i}]"), t)?;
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
            .map(|(i, p)| {
                p.validate(&rig, &format!("poses[{i}]"))
                    .map(Validated::into_inner)
            })
            .collect::<Result<Vec<_>, _>>()?;
        (SweepOrigin::Explicit, frames)
    } else if let Some(scan) = req.scan {
        let bound = |field: &str, v: f64| {
            crate::optics::wire::within(field, v, -1e6, 1e6).map_err(ApiError::from)
        };
        let (start, stop, step) = (
            bound("scan.start", scan.start)?,
            bound("scan.stop", scan.stop)?,
            bound("scan.step", scan.step)?,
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
            Some(b) => b.validate_partial(&rig, "scan.base")?.into_inner(),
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
            frames.push(one.validate(&rig, &field)?.into_inner());
        }
        (SweepOrigin::Scan, frames)
    } else if let Some(vol) = req.volume {
        coc_um = coc_um.or(Some(vol.coc_um));
        plan_from_volume(acq, &rig, vol)?
    } else {
        unreachable!("exactly one source was checked above")
    };
    let coc_um = {
        use crate::optics::wire::{within, MAX_COC_UM, MIN_COC_UM};
        within("coc_um", coc_um.unwrap_or(20.0), MIN_COC_UM, MAX_COC_UM)?
    };
    Ok(SweepPlan {
        kind,
        frames,
        targets_mm,
        coc_um,
        format,
        measure_quality: req.quality.unwrap_or(true),
        trigger: req.trigger.unwrap_or_default(),
    })
}

/// The planner's request for this rig: its lens, sensor and soft limits (through
/// [`optics_api::rig`]: the request leaves them to the rig), and where it is now.
pub fn volume_request(
    acq: &Acquisition,
    volume: VolumeSpec,
    coc_um: f64,
    grid: Option<[usize; 3]>,
    overlap: Option<f64>,
) -> (VolumeRequest, RigContext) {
    let rig = rig_context(acq);
    let pose = rig.axes_now.unwrap_or_else(|| {
        let mid = rig
            .soft_limits
            .get(&Axis::SensorDistance)
            .map_or(160.0, |l| 0.5 * (l.min + l.max));
        Pose::fronto_parallel(mid)
    });
    let request = VolumeRequest {
        lens: None,
        sensor: None,
        pose: Some(pose),
        volume,
        coc_um,
        axes: acq
            .axes()
            .into_iter()
            .filter(|a| matches!(a, Axis::LensTilt | Axis::SensorDistance))
            .collect(),
        limits: BTreeMap::new(),
        grid,
        framing_px: None,
        overlap,
        apply: false,
        best_effort: false,
        sweeps: Some(true),
        samples: false,
    };
    (request, rig)
}

/// Setpoints per frame.
type Frames = Vec<Vec<(Axis, f64)>>;

fn plan_from_volume(
    acq: &Acquisition,
    rig: &RigAxes,
    vol: VolumeSweepSpec,
) -> Result<(SweepOrigin, Frames), ApiError> {
    let (request, rig_optics) = volume_request(acq, vol.volume, vol.coc_um, vol.grid, vol.overlap);
    let resp = optics_api::volume_on(&request, Some(&rig_optics)).map_err(|mut e| {
        if let Some(f) = &e.field {
            e.field = Some(format!("volume.{f}"));
        }
        e
    })?;
    let sweep = match vol.sweep.unwrap_or(SweepChoice::Shorter) {
        SweepChoice::Tilt => resp.tilt_sweep,
        SweepChoice::Focal => resp.focal_sweep,
        SweepChoice::Shorter => match resp.shorter_sweep {
            ShorterSweep::Focal | ShorterSweep::SinglePose => resp.focal_sweep.or(resp.tilt_sweep),
            ShorterSweep::Tilt | ShorterSweep::Equal | ShorterSweep::None => {
                resp.tilt_sweep.or(resp.focal_sweep)
            }
        },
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
                .map(Validated::into_inner)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((sweep.kind.into(), frames))
}

/// One line of `GET /v1/sweeps`.
#[derive(Debug, Clone, serde::Serialize, schemars::JsonSchema)]
pub struct SweepSummary {
    pub id: String,
    /// Null when the manifest cannot be read (`error` says why).
    pub state: Option<SweepState>,
    /// Null when the manifest cannot be read.
    pub kind: Option<SweepOrigin>,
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
        state: Some(m.state),
        kind: Some(m.kind),
        planned_frames: m.planned_frames,
        frames: m.frames.len(),
        created_ms: m.created_ms,
        finished_ms: m.finished_ms,
        error: m.error.clone(),
        url: format!("/v1/sweeps/{}", m.id),
    }
}

/// A store that cannot be read is the daemon's failure, never a missing sweep.
fn storage_problem(id: &str, e: std::io::Error) -> ApiError {
    ApiError::internal(&format!("Reading sweep {id}"), e)
}

pub async fn list(State(st): State<AppState>) -> Result<Json<Vec<SweepSummary>>, ApiError> {
    let store = st.acq.store().clone();
    let list = blocking("Listing sweeps", move || store.list()).await?;
    Ok(Json(
        list.into_iter()
            .map(|(id, m)| match m {
                Ok(m) => summary(&m),
                Err(e) => SweepSummary {
                    url: format!("/v1/sweeps/{id}"),
                    id,
                    state: None,
                    kind: None,
                    planned_frames: 0,
                    frames: 0,
                    created_ms: 0,
                    finished_ms: None,
                    error: Some(format!("the manifest cannot be read: {e}")),
                },
            })
            .collect(),
    ))
}

pub async fn create(
    State(st): State<AppState>,
    body: JsonBody<SweepRequest>,
) -> Result<Response, ApiError> {
    if let Some(other) = st.acq.running_sweeps().first() {
        return Err(ApiError::sweep_running(other));
    }
    let acq = st.acq.clone();
    let req = body.value;
    let plan = blocking("The planner", move || plan(&acq, req)).await??;
    // A sweep whose axes must be homed first would fail at its first move: refuse it now.
    let status = st.acq.stage().status();
    let moving: std::collections::BTreeSet<Axis> =
        plan.frames.iter().flatten().map(|(a, _)| *a).collect();
    if let Some(a) = status
        .axes
        .iter()
        .find(|a| moving.contains(&a.axis) && a.needs_home)
    {
        return Err(stage_problem(&StageError::NeedsHome { axis: a.axis }));
    }
    let frames = plan.frames.len();
    let id = st.acq.start_sweep(plan).map_err(|e| match e {
        StartError::Busy(other) => ApiError::sweep_running(&other),
        StartError::Operation(op) => super::error::motion_busy(&op),
        StartError::CameraBusy => ApiError::problem(
            409,
            "camera-busy",
            "The camera is being reconfigured",
            "retry once PUT /v1/camera/settings has answered",
        ),
        StartError::NoSpace { needed, free } => ApiError::problem(
            507,
            "storage-full",
            "The sweep would not fit in the storage",
            format!(
                "{frames} frames need up to {:.1} MB; {:.1} MB are free",
                needed as f64 / 1e6,
                free as f64 / 1e6
            ),
        ),
        StartError::Storage(e) => {
            ApiError::problem(507, "storage", "The sweep cannot be stored", e.to_string())
        }
    })?;
    let url = format!("/v1/sweeps/{id}");
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, url.clone())],
        Json(SweepAccepted {
            id,
            url,
            planned_frames: frames,
        }),
    )
        .into_response())
}

pub(super) async fn manifest(st: &AppState, id: String) -> Result<Manifest, ApiError> {
    let store = st.acq.store().clone();
    let key = id.clone();
    blocking("Reading a manifest", move || store.load(&key))
        .await?
        .map_err(|e| storage_problem(&id, e))?
        .ok_or_else(|| ApiError::not_found(format!("sweep {id:?} does not exist")))
}

pub async fn get(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Manifest>, ApiError> {
    Ok(Json(manifest(&st, id).await?))
}

/// `POST /v1/sweeps/{id}/cancel`: a running sweep stops (202; the rig stops, the frames so far
/// are kept, it ends `cancelled`); one that has ended answers with its summary (200).
pub async fn cancel(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let m = manifest(&st, id.clone()).await?;
    if st.acq.cancel_sweep(&id) {
        Ok((StatusCode::ACCEPTED, Json(summary(&m))).into_response())
    } else {
        Ok(Json(summary(&m)).into_response())
    }
}

/// `DELETE /v1/sweeps/{id}`: a sweep that has ended is removed, frames and all (204); a running
/// one is refused (409: cancel it first).
pub async fn delete(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if st.acq.running_sweeps().contains(&id) {
        return Err(ApiError::sweep_running(&id));
    }
    let store = st.acq.store().clone();
    let key = id.clone();
    let products = st.products.clone();
    let removed = blocking("Removing a sweep", move || {
        products.removing(&key, || store.remove(&key))
    })
    .await??;
    match removed {
        Ok(true) => {
            st.acq
                .events()
                .publish(EventBody::Sweep(SweepNews::Deleted {
                    id,
                    state: Deleted::Deleted,
                }));
            Ok(StatusCode::NO_CONTENT)
        }
        Ok(false) => Err(ApiError::sweep_running(&id)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err(ApiError::not_found(format!("sweep {id:?} does not exist")))
        }
        Err(e) => Err(storage_problem(&id, e)),
    }
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameQuery {
    /// `tiff` or `png`: the format the sweep stores its frames in (its `format`); another is
    /// 406, not converted (a frame's file carries its record and its camera's tags, which a
    /// conversion here could not copy whole), so a client asking for PNG of a TIFF sweep
    /// learns it instead of receiving TIFF.
    format: Option<FrameFormat>,
}

pub async fn frame(
    State(st): State<AppState>,
    Path((id, index)): Path<(String, usize)>,
    QueryParams(q): QueryParams<FrameQuery>,
) -> Result<Response, ApiError> {
    let store = st.acq.store().clone();
    let key = id.clone();
    let found = blocking("Reading a frame", move || {
        let Some((path, rec)) = store.frame_path(&key, index)? else {
            return Ok(None);
        };
        let modified = std::fs::metadata(&path)?
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_secs());
        std::fs::read(path).map(|b| Some((b, rec, modified)))
    })
    .await?
    .map_err(|e| storage_problem(&id, e))?;
    let (bytes, rec, modified) = found
        .ok_or_else(|| ApiError::not_found(format!("sweep {id:?} has no stored frame {index}")))?;
    let (stored, mime) = if rec.file.ends_with(".png") {
        (FrameFormat::Png, "image/png")
    } else {
        (FrameFormat::Tiff, "image/tiff")
    };
    if let Some(asked) = q.format.filter(|&f| f != stored) {
        return Err(ApiError::problem(
            406,
            "frame-format",
            "The sweep stores its frames in another format",
            format!(
                "sweep {id:?} stores its frames as {}, not {}: ask for format={} (a sweep's \
                 format is chosen when it starts: \"format\" in POST /v1/sweeps)",
                stored.extension(),
                asked.extension(),
                stored.extension()
            ),
        )
        .with_field("format"));
    }
    // A stored frame never changes: its sweep, index, size and time name it.
    let etag = format!("\"{id}-{index}-{}-{modified}\"", bytes.len());
    let disposition = format!("inline; filename=\"{id}-{}\"", rec.file);
    Ok((
        [
            (header::CONTENT_TYPE, mime.to_string()),
            (header::ETAG, etag),
            (header::LAST_MODIFIED, crate::utc::http_date(modified)),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        bytes,
    )
        .into_response())
}
