//! `GET /v1/sweeps/{id}/best`: a sweep's sharpest frame by its pixels (the focus measure each
//! frame's record carries, `quality::focus`): over the whole frame, in one tile, in the tile
//! where one of the sweep's targets images, or on the iris ring (`quality::iris`). The answer names the frame and gives the focus
//! curve it was chosen from, so a client can see how clear the peak is.

use super::error::ApiError;
use super::json::QueryParams;
use super::state::AppState;
use super::sweeps::manifest;
use axum::extract::{Path, State};
use axum::Json;
use serde::{Deserialize, Serialize};

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BestQuery {
    /// A tile of the focus grid, `column,row` from the top-left (0-based; the grid is
    /// `FocusMeasure::tiles`).
    #[serde(default)]
    #[schemars(regex(pattern = r"^[0-9]{1,9},[0-9]{1,9}$"))]
    tile: Option<String>,
    /// An index into the sweep's `targets_mm`: the tile it images into at each frame's measured
    /// pose, through the optics the daemon runs now.
    #[serde(default)]
    #[schemars(range(max = 9999))]
    target: Option<usize>,
    /// `1`: by the iris, the frame whose iris ring is sharpest (`quality::iris`), among the
    /// frames where an iris was found.
    #[serde(default)]
    #[schemars(range(max = 1))]
    iris: Option<u8>,
}

/// What the sharpest frame was chosen by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    Frame,
    Tile,
    Target,
    Iris,
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CurvePoint {
    pub index: usize,
    /// The frame's focus measure where it was compared; absent where it could not be (the
    /// target out of the frame, or a frame stored before frames were measured).
    pub focus: Option<f64>,
    /// The tile compared (for `tile` and `target`).
    pub tile: Option<[u32; 2]>,
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BestFrame {
    pub by: Criterion,
    /// The sharpest frame: its index, file, measure, and where to download it.
    pub index: usize,
    pub file: String,
    pub focus: f64,
    pub url: String,
    /// Every frame's measure, in sweep order.
    pub curve: Vec<CurvePoint>,
}

fn parse_tile(text: &str) -> Result<[u32; 2], ApiError> {
    let bad = || ApiError::invalid_field("tile", format!("{text:?}: give column,row (e.g. 3,4)"));
    let (c, r) = text.split_once(',').ok_or_else(bad)?;
    // As the schema's pattern says: digits, a comma, digits (`parse` alone would take "+3").
    let number = |t: &str| {
        if t.is_empty() || t.len() > 9 || !t.bytes().all(|b| b.is_ascii_digit()) {
            return Err(bad());
        }
        t.parse::<u32>().map_err(|_| bad())
    };
    Ok([number(c)?, number(r)?])
}

pub async fn best(
    State(st): State<AppState>,
    Path(id): Path<String>,
    QueryParams(q): QueryParams<BestQuery>,
) -> Result<Json<BestFrame>, ApiError> {
    let m = manifest(&st, id.clone()).await?;
    let by_iris = super::json::query_flag("iris", q.iris, "to choose by the iris")?;
    let (by, tile, target) = match (&q.tile, q.target) {
        _ if by_iris && (q.tile.is_some() || q.target.is_some()) => {
            return Err(ApiError::invalid_field(
                "iris",
                "give one of tile, target or iris",
            ))
        }
        _ if by_iris => (Criterion::Iris, None, None),
        (Some(_), Some(_)) => {
            return Err(ApiError::invalid_field(
                "target",
                "give tile or target, not both",
            ))
        }
        (Some(t), None) => (Criterion::Tile, Some(parse_tile(t)?), None),
        (None, Some(k)) => {
            let x = m.targets_mm.get(k).copied().ok_or_else(|| {
                ApiError::invalid_field(
                    "target",
                    format!("the sweep has {} targets", m.targets_mm.len()),
                )
            })?;
            (Criterion::Target, None, Some(x))
        }
        (None, None) => (Criterion::Frame, None, None),
    };
    let rig = st.acq.rig_optics();
    let mut curve = Vec::with_capacity(m.frames.len());
    for rec in &m.frames {
        let Some(f) = &rec.focus else {
            curve.push(CurvePoint {
                index: rec.index,
                focus: None,
                tile,
            });
            continue;
        };
        if let Some([c, r]) = tile {
            if f.tile(c, r).is_none() {
                return Err(ApiError::invalid_field(
                    "tile",
                    format!(
                        "[{c}, {r}] is outside the {} x {} grid",
                        f.tiles[0], f.tiles[1]
                    ),
                ));
            }
        }
        let at = match (tile, target) {
            (Some(t), _) => Some(t),
            (None, Some(x)) => rec
                .measured_pose()
                .and_then(|pose| rig.pixel_of(&pose, &x))
                .and_then(|px| f.tile_of(rec.width_px, rec.height_px, px.x, px.y)),
            (None, None) => None,
        };
        let focus = match (by, at) {
            (Criterion::Frame, _) => Some(f.focus),
            (Criterion::Iris, _) => rec.iris.as_ref().map(|i| i.focus),
            (_, Some([c, r])) => f.tile(c, r),
            (_, None) => None,
        };
        curve.push(CurvePoint {
            index: rec.index,
            focus,
            tile: at,
        });
    }
    let best = curve
        .iter()
        .filter_map(|p| p.focus.map(|f| (p.index, f)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .ok_or_else(|| {
            ApiError::problem(
                409,
                "no-measured-frame",
                "No frame of the sweep is measured there",
                format!(
                    "sweep {id:?} has no frame measured there (no frames yet, frames not \
                     measured, the target images in none, or no iris found in any)"
                ),
            )
        })?;
    let rec =
        m.frames.iter().find(|r| r.index == best.0).ok_or_else(|| {
            ApiError::internal("Choosing a frame", "the curve names a lost frame")
        })?;
    Ok(Json(BestFrame {
        by,
        index: best.0,
        file: rec.file.clone(),
        focus: best.1,
        url: format!("/v1/sweeps/{id}/frames/{}", best.0),
        curve,
    }))
}
