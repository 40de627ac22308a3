//! `POST /v1/autofocus`: focus by the image, for when the model is not to be trusted (an
//! uncalibrated rig, a lens that is not its data sheet). A focus search along one focus axis
//! (`focus_search`: coarse steps over a range about where it stands, fine steps about the
//! sharpest, a parabola through the logarithm of the measure at the peak), then a move to the
//! fitted peak and a confirming frame there. An operation: it moves the axis (the lease rule
//! applies). Its curve and fit are `GET /v1/autofocus/{operation}`. On a scene with nothing to
//! focus on (a flat curve), or a peak outside the range, the operation fails with kind
//! `no-focus-peak` and the axis goes back to where it stood. A stop ends it where it is, with
//! nothing more moved (`acquisition::operations`); its result then says `stopped`.

use super::calibration_session::{nothing_moving, standing_pose};
use super::error::{motion_busy, ApiError};
use super::focus_search::{FocusSweep, Window};
use super::json::OptionalJsonBody;
use super::state::AppState;
use crate::acquisition::OperationKind;
use crate::calibration::best_focus::Sample;
use crate::optics::Axis;
use axum::extract::{Path, State};
use axum::response::Response;
use axum::Json;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// Coarse frames an autofocus may take.
pub const MAX_COARSE_FRAMES: i32 = 81;
/// Autofocus results kept (the oldest forgotten first).
pub const RESULTS_KEPT: usize = 16;
/// The least share of a window's area that must lie in the frame.
pub const MIN_WINDOW_INSIDE: f64 = 0.5;

/// The share of `window`'s area inside a `w` x `h` px frame.
fn window_inside(window: WindowSpec, w: f64, h: f64) -> f64 {
    let half = f64::from(window.half_px);
    let span = |c: f64, size: f64| ((c + half).min(size) - (c - half).max(0.0)).max(0.0);
    let [u, v] = window.center_px;
    span(u, w) * span(v, h) / (4.0 * half * half)
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WindowSpec {
    /// The window's centre (px, centres at integer + 0.5).
    #[schemars(inner(range(min = 0.0, max = 1e5)))]
    pub center_px: [f64; 2],
    /// Half its side (px).
    #[serde(deserialize_with = "crate::optics::wire::u32")]
    #[schemars(range(min = 4, max = 1024))]
    pub half_px: u32,
}

#[derive(Debug, Clone, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AutofocusRequest {
    /// The axis that focuses: `sensor_distance` (the default) or any tilt axis.
    #[serde(default)]
    pub axis: Option<Axis>,
    /// How far each side of where the axis stands to look (mm or degrees; default 1.5 mm for
    /// the sensor distance, 3 deg for an angle).
    #[serde(default)]
    #[schemars(range(min = 0.001, max = 90.0))]
    pub range: Option<f64>,
    /// The coarse step (mm or degrees; default a tenth of the range); the fine pass steps a
    /// fifth of it. At most 81 coarse frames.
    #[serde(default)]
    #[schemars(range(min = 0.0001, max = 90.0))]
    pub step: Option<f64>,
    /// The part of the frame to focus (default: a square a quarter of the frame's shorter
    /// side across, at its centre).
    #[serde(default)]
    pub window: Option<WindowSpec>,
}

/// Where an autofocus is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum AutofocusState {
    Running,
    Focused,
    Failed,
    /// A stop ended it: the axis stays where the stop left it.
    Stopped,
}

/// An autofocus and what it found.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct AutofocusResult {
    /// The operation (`GET /v1/operations/{id}`).
    pub operation: u64,
    pub state: AutofocusState,
    pub axis: Axis,
    pub window: WindowSpec,
    /// Where the axis stood before (mm or degrees).
    pub start: f64,
    pub coarse: Vec<Sample>,
    pub fine: Vec<Sample>,
    /// The fitted peak (mm or degrees), and where the axis reported itself there.
    pub peak: Option<f64>,
    pub moved_to: Option<f64>,
    /// The focus measure of the confirming frame at the peak, and of the sharpest coarse
    /// frame: the first is expected at least the second's.
    pub confirmed_sharpness: Option<f64>,
    pub best_coarse_sharpness: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The results of the latest autofocus operations, by operation id.
#[derive(Debug, Clone, Default)]
pub struct AutofocusResults(Arc<Mutex<BTreeMap<u64, AutofocusResult>>>);

impl AutofocusResults {
    fn put(&self, r: AutofocusResult) {
        let mut m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        m.insert(r.operation, r);
        while m.len() > RESULTS_KEPT {
            let Some(oldest) = m.keys().next().copied() else {
                break;
            };
            m.remove(&oldest);
        }
    }

    fn update(&self, id: u64, f: impl FnOnce(&mut AutofocusResult)) {
        let mut m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(r) = m.get_mut(&id) {
            f(r);
        }
    }

    /// Marks a result still running as stopped: its job was dropped by a stop.
    fn stopped(&self, id: u64) {
        self.update(id, |r| {
            if r.state == AutofocusState::Running {
                r.state = AutofocusState::Stopped;
                r.error = Some("a stop ended the autofocus".into());
            }
        });
    }

    fn get(&self, id: u64) -> Option<AutofocusResult> {
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&id)
            .cloned()
    }
}

/// Marks its result stopped if the job is dropped while the result still says running.
struct StoppedOnDrop(AutofocusResults, u64);

impl Drop for StoppedOnDrop {
    fn drop(&mut self) {
        self.0.stopped(self.1);
    }
}

fn positive(field: &str, v: f64, max: f64) -> Result<f64, ApiError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(v)
    } else {
        Err(ApiError::invalid_field(
            field,
            format!("{v}: above 0, at most {max}"),
        ))
    }
}

pub async fn autofocus(
    State(st): State<AppState>,
    OptionalJsonBody(req): OptionalJsonBody<AutofocusRequest>,
) -> Result<Response, ApiError> {
    let req = req.unwrap_or_default();
    let axis = req.axis.unwrap_or(Axis::SensorDistance);
    let Some(limits) = st.acq.stage().soft_limits(axis) else {
        return Err(ApiError::invalid_field(
            "axis",
            format!("this rig has no {} axis", axis.name()),
        ));
    };
    let range = positive(
        "range",
        req.range
            .unwrap_or(if axis.is_angular() { 3.0 } else { 1.5 }),
        90.0,
    )?;
    let step = positive("step", req.step.unwrap_or(range / 10.0), 90.0)?;
    if step > range {
        return Err(ApiError::invalid_field(
            "step",
            format!("{step} is more than range ({range})"),
        ));
    }
    let sensor = st.acq.rig_optics().sensor;
    let (w, h) = (sensor.width_px as f64, sensor.height_px as f64);
    let window = req.window.unwrap_or(WindowSpec {
        center_px: [w / 2.0, h / 2.0],
        half_px: ((w.min(h) / 8.0) as u32).clamp(4, 1024),
    });
    let [u, v] = window.center_px;
    if !(u.is_finite() && v.is_finite() && (0.0..=w).contains(&u) && (0.0..=h).contains(&v)) {
        return Err(ApiError::invalid_field(
            "window.center_px",
            format!("[{u}, {v}] is outside the {w} x {h} px frame"),
        ));
    }
    if !(4..=1024).contains(&window.half_px) {
        return Err(ApiError::invalid_field(
            "window.half_px",
            format!("{}: from 4 to 1024", window.half_px),
        ));
    }
    // A window mostly off the frame measures a sliver at its edge: refused before anything
    // moves, rather than "focused" on it.
    let inside = window_inside(window, w, h);
    if inside < MIN_WINDOW_INSIDE {
        return Err(ApiError::invalid_field(
            "window",
            format!(
                "{:.0} % of the window lies in the {w} x {h} px frame: at least {:.0} % must",
                inside * 100.0,
                MIN_WINDOW_INSIDE * 100.0
            ),
        ));
    }
    nothing_moving(&st.acq)?;
    let start = axis.to_external(standing_pose(&st.acq)?.get(axis));
    let sweep = FocusSweep {
        axis,
        center: start,
        range,
        step,
        limits,
    };
    if sweep.coarse_frames() > MAX_COARSE_FRAMES {
        return Err(ApiError::invalid_field(
            "step",
            format!(
                "{} coarse frames: at most {MAX_COARSE_FRAMES}",
                sweep.coarse_frames()
            ),
        ));
    }
    let results = st.autofocus.clone();
    let win: Window = (window.center_px, window.half_px);
    // The operation's id is known once it has started: the job waits for it, and its entry
    // is in the results before the job looks for it.
    let (id_tx, id_rx) = tokio::sync::oneshot::channel::<u64>();
    let op = st
        .acq
        .start_motion(OperationKind::Autofocus, move |acq, motion| async move {
            let id = id_rx
                .await
                .map_err(|_| ("the request went away".to_string(), "internal".to_string()))?;
            // A stop drops this job at its next poll: the result, still running, is stopped.
            let _stopped = StoppedOnDrop(results.clone(), id);
            let record = |f: &dyn Fn(&mut AutofocusResult)| results.update(id, f);
            let found = match sweep.search(&acq, &motion, win).await {
                Ok(found) => found,
                // Ended by a stop: nothing more is done, and the result says stopped.
                Err((e, _)) if motion.stopped().is_some() => {
                    return Err((e.detail, "stopped".into()))
                }
                Err((e, coarse)) => {
                    // Back to where it stood: a refused autofocus leaves the rig as it found
                    // it (unless a stop ended it: the gate then refuses the move).
                    let _ = motion.move_to(&[(axis, start)]).await;
                    record(&|r| {
                        r.state = AutofocusState::Failed;
                        r.error = Some(e.detail.clone());
                        r.coarse = coarse.clone();
                    });
                    let kind = e.kind.rsplit('/').next().unwrap_or("autofocus").to_string();
                    return Err((e.detail, kind));
                }
            };
            let best = found
                .coarse
                .iter()
                .map(|s| s.sharpness)
                .fold(f64::NEG_INFINITY, f64::max);
            record(&|r| {
                r.coarse = found.coarse.clone();
                r.fine = found.fine.clone();
                r.peak = Some(found.peak);
                r.best_coarse_sharpness = Some(best);
            });
            match sweep.sample(&acq, &motion, found.peak, win).await {
                Ok((confirm, _, _)) => {
                    record(&|r| {
                        r.state = AutofocusState::Focused;
                        r.moved_to = Some(confirm.position);
                        r.confirmed_sharpness = Some(confirm.sharpness);
                    });
                    Ok(())
                }
                Err(e) if motion.stopped().is_some() => Err((e.detail, "stopped".into())),
                Err(e) => {
                    record(&|r| {
                        r.state = AutofocusState::Failed;
                        r.error = Some(e.detail.clone());
                    });
                    Err((e.detail, "autofocus".to_string()))
                }
            }
        })
        .map_err(|e| motion_busy(&e))?;
    st.autofocus.put(AutofocusResult {
        operation: op,
        state: AutofocusState::Running,
        axis,
        window,
        start,
        coarse: vec![],
        fine: vec![],
        peak: None,
        moved_to: None,
        confirmed_sharpness: None,
        best_coarse_sharpness: None,
        error: None,
    });
    // The job is waiting for this; it is gone only if it already failed to start.
    let _ = id_tx.send(op);
    Ok(super::targets::accepted(op))
}

pub async fn result(
    State(st): State<AppState>,
    Path(id): Path<u64>,
) -> Result<Json<AutofocusResult>, ApiError> {
    st.autofocus.get(id).map(Json).ok_or_else(|| {
        ApiError::not_found(format!(
            "no autofocus operation {id} (the latest {RESULTS_KEPT} are kept)"
        ))
    })
}
