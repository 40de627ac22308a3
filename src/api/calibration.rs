//! `scheimd calibrate`: the request (a board, the nominal lens and sensor, views of corners at
//! stage poses) and the result (parameters with their standard deviations under the simulator
//! truth's names, per-view errors, warnings, seed 001's model comparison). Degrees and mm in
//! every field; `*_px` in pixels (centres at integer + 0.5, OPTICS.md).

use super::error::ApiError;
use crate::calibration::profile::{Covariance, Provenance};
use crate::calibration::{self, detect, Board, CameraModel, Fit, Nominal, Param, View};
use crate::optics::{InvalidInput, Lens, Pose, SensorGrid};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Most views one request may carry, and most corners per board.
pub const MAX_VIEWS: usize = 500;
pub const MAX_BOARD_CORNERS: usize = 10_000;

#[derive(Debug, Clone, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetSpec {
    /// [columns, rows] of inner corners.
    #[serde(deserialize_with = "crate::optics::wire::u32_pair")]
    #[schemars(inner(range(min = 2, max = 10_000)))]
    pub inner_corners: [u32; 2],
    /// The side of a square (mm).
    #[schemars(range(min = 1e-6, max = 1e4))]
    pub square_mm: f64,
}

#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ModelChoice {
    /// Seed 001's entrance pupil that moves with the field angle (Eq. 5).
    #[default]
    MovingPupil,
    /// A point entrance pupil (eps1 = eps2 = 0).
    FixedPupil,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSpec {
    /// The board's inner corners, row-major from its first (`id = row * columns + column`),
    /// `null` where one was not found.
    #[serde(default)]
    pub corners_px: Option<Vec<Option<[f64; 2]>>>,
    /// An image (PNG or TIFF, 8 or 16 bit) to detect the corners in, relative to the request
    /// file's directory.
    #[serde(default)]
    pub image: Option<String>,
    /// Where the stage reported its axes for this view.
    pub pose: Pose,
    /// Views with the same placement saw the board standing still (they share its pose); by
    /// default each view has a placement of its own.
    #[serde(default)]
    pub placement: Option<u32>,
    /// The stage was at the board centre's best focus for this view (the sharpest frame of a
    /// focal sweep over the board): the fit then also holds the centre's sharp image on the
    /// sensor, which pins the lens-to-sensor distance (default false).
    #[serde(default)]
    pub in_focus: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRequest {
    pub target: TargetSpec,
    pub lens: Lens,
    pub sensor: SensorGrid,
    pub views: Vec<ViewSpec>,
    #[serde(default)]
    pub model: ModelChoice,
}

/// A view's fit.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ViewReport {
    pub placement: usize,
    pub corners: usize,
    pub rms_px: f64,
}

/// A board placement's fitted pose in {C}.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PlacementReport {
    /// The board's centre (its frame's origin), {C} mm.
    pub center_mm: [f64; 3],
    /// The board's normal (its frame's z), {C}.
    pub normal: [f64; 3],
}

#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct WorstCorner {
    pub view: usize,
    pub corner: usize,
    pub error_px: f64,
}

/// A model of seed 001's Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ComparedModel {
    /// Category 1 (Heikkila, Zhang; OpenCV's default): thin lens, frontal sensor, radial and
    /// decentering distortion (k1, k2, p1, p2) on the sensor. The rig's axes move it as they
    /// move the others.
    Classical,
    FixedPupil,
    MovingPupil,
}

impl ComparedModel {
    fn name(self) -> &'static str {
        match self {
            ComparedModel::Classical => "classical",
            ComparedModel::FixedPupil => "fixed-pupil",
            ComparedModel::MovingPupil => "moving-pupil",
        }
    }

    fn camera(self) -> CameraModel {
        match self {
            ComparedModel::Classical => CameraModel::Classical,
            ComparedModel::FixedPupil => CameraModel::FixedPupil,
            ComparedModel::MovingPupil => CameraModel::MovingPupil,
        }
    }

    /// Table 1's imaging model, sensor orientation and distortion model.
    fn described(self) -> (&'static str, &'static str, &'static str) {
        match self {
            ComparedModel::Classical => ("thin lens", "frontal", "radial + decentering"),
            ComparedModel::FixedPupil => ("pupil-centric", "non-frontal", "none"),
            ComparedModel::MovingPupil => (
                "pupil-centric, moving entrance pupil",
                "non-frontal",
                "none",
            ),
        }
    }
}

/// One model's fit of the same corners (a column of seed 001's Table 1, and of its Table 2's
/// standard deviations).
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ModelFit {
    pub model: ComparedModel,
    pub imaging: String,
    pub sensor: String,
    pub distortion: String,
    pub rms_px: f64,
    /// The model's parameters, under the result's names (`k1`, `k2`, `p1`, `p2` for the
    /// classical distortion, normalised coordinates about `pivot_px` as OpenCV's).
    pub parameters: serde_json::Value,
    pub std: serde_json::Value,
}

/// The result, and the profile `--out` writes.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct CalibrationResult {
    pub model: ModelChoice,
    /// RMS of the corners' reprojection errors (px, both coordinates: OpenCV's figure).
    pub rms_px: f64,
    /// The noise the residuals imply per coordinate (px): what scales `std`.
    pub sigma_px: f64,
    /// The fitted rig, under the simulator truth's names (degrees, mm, px).
    pub parameters: serde_json::Value,
    /// One standard deviation of each, the same keys (a held parameter is absent).
    pub std: serde_json::Value,
    pub views: Vec<ViewReport>,
    pub placements: Vec<PlacementReport>,
    pub worst: Vec<WorstCorner>,
    pub warnings: Vec<String>,
    /// Every pupil model on the same corners.
    pub comparison: Vec<ModelFit>,
    /// The fitted parameters' covariance (degrees, mm, px): what the daemon propagates into
    /// the uncertainty of a plane of sharp focus.
    pub covariance: Covariance,
    /// The nominal lens and sensor the fit started from: a config that names this profile must
    /// have these.
    pub lens: Lens,
    pub sensor: SensorGrid,
    pub provenance: Provenance,
}

fn nested(values: &[(Param, f64)]) -> serde_json::Value {
    let mut top = serde_json::Map::new();
    let mut zero = serde_json::Map::new();
    let mut pivot = [None, None];
    for (p, v) in values {
        let v = p.external(*v);
        match p.name().split_once('.') {
            Some((_, leaf)) => {
                zero.insert(leaf.to_string(), v.into());
            }
            None => match p {
                Param::PivotU => pivot[0] = Some(v),
                Param::PivotV => pivot[1] = Some(v),
                _ => {
                    top.insert(p.name().to_string(), v.into());
                }
            },
        }
    }
    if let [Some(u), Some(v)] = pivot {
        top.insert("pivot_px".into(), serde_json::json!([u, v]));
    }
    if !zero.is_empty() {
        top.insert("axis_zero".into(), zero.into());
    }
    top.into()
}

/// A fit's parameters (those its model has) and the standard deviations of the fitted ones.
type Values = Vec<(Param, f64)>;
fn values_and_std(fit: &Fit) -> (Values, Values) {
    let params = Param::ALL
        .iter()
        .filter(|p| fit.model.has(**p))
        .map(|p| (*p, fit.rig[p.index()]))
        .collect();
    let std = Param::ALL
        .iter()
        .filter_map(|p| fit.std[p.index()].map(|s| (*p, s)))
        .collect();
    (params, std)
}

fn model_fit(fit: &Fit, model: ComparedModel) -> ModelFit {
    debug_assert_eq!(fit.model, model.camera());
    let (imaging, sensor, distortion) = model.described();
    let (params, std) = values_and_std(fit);
    ModelFit {
        model,
        imaging: imaging.into(),
        sensor: sensor.into(),
        distortion: distortion.into(),
        rms_px: fit.rms_px,
        parameters: nested(&params),
        std: nested(&std),
    }
}

/// The comparison as seed 001's Tables 1 and 2 print it: a row per parameter, a column per
/// model, each value with its standard deviation (a blank where the model has no such
/// parameter, `held` where the views held it).
pub fn comparison_table(comparison: &[ModelFit]) -> String {
    let rows: [(&str, &str); 17] = [
        ("imaging", ""),
        ("sensor", ""),
        ("distortion", ""),
        ("pixel_aspect", "s_x / s_y - 1"),
        (
            "axis_zero.sensor_distance_mm",
            "lambda at zero - nominal (mm)",
        ),
        ("pivot_px[0]", "CoD / principal point u (px)"),
        ("pivot_px[1]", "CoD / principal point v (px)"),
        ("entrance_pupil_mm", "d_e (mm)"),
        ("k1", ""),
        ("k2", ""),
        ("p1", ""),
        ("p2", ""),
        ("eps1_mm", "epsilon_1 (mm)"),
        ("eps2_mm", "epsilon_2 (mm)"),
        ("sensor_tilt_deg", "sensor rotation alpha (deg)"),
        ("sensor_swing_deg", "sensor rotation beta (deg)"),
        ("rms_px", "re-projection error (px)"),
    ];
    let lookup = |v: &serde_json::Value, key: &str| -> Option<f64> {
        match key.split_once('[') {
            Some((k, i)) => v
                .get(k)?
                .get(i.trim_end_matches(']').parse::<usize>().ok()?)?
                .as_f64(),
            None => match key.split_once('.') {
                Some((a, b)) => v.get(a)?.get(b)?.as_f64(),
                None => v.get(key)?.as_f64(),
            },
        }
    };
    let mut out = String::from("| parameter |");
    for m in comparison {
        let name = serde_json::to_value(m.model).unwrap_or_default();
        out += &format!(" {} |", name.as_str().unwrap_or("?"));
    }
    out += "\n|---|";
    out += &"---|".repeat(comparison.len());
    out += "\n";
    for (key, label) in rows {
        out += &format!("| {} |", if label.is_empty() { key } else { label });
        for m in comparison {
            let cell = match key {
                "imaging" => m.imaging.clone(),
                "sensor" => m.sensor.clone(),
                "distortion" => m.distortion.clone(),
                "rms_px" => format!("{:.4}", m.rms_px),
                _ => match (lookup(&m.parameters, key), lookup(&m.std, key)) {
                    (Some(v), Some(sd)) => format!("{v:.5} +- {sd:.2e}"),
                    (Some(v), None) => format!("{v:.5} (held)"),
                    _ => String::new(),
                },
            };
            out += &format!(" {cell} |");
        }
        out += "\n";
    }
    out
}

/// The views as the solver takes them, corners detected in the images (paths relative to
/// `base_dir`); errors name the field.
fn views(
    req: &CalibrationRequest,
    board: &Board,
    base_dir: &Path,
) -> Result<Vec<View>, InvalidInput> {
    let mut detected = vec![];
    if req.views.len() < 3 {
        return Err(InvalidInput::new(
            "views",
            format!(
                "{} views: a calibration needs at least 3 (20 or more, at several axis \
                 positions, to determine every parameter)",
                req.views.len()
            ),
        ));
    }
    if req.views.len() > MAX_VIEWS {
        return Err(InvalidInput::new(
            "views",
            format!("at most {MAX_VIEWS} views"),
        ));
    }
    // Placements as given, renumbered densely in order of first appearance; a view without one
    // gets its own.
    let mut numbering: BTreeMap<u32, usize> = BTreeMap::new();
    let mut next = 0;
    let mut out = Vec::with_capacity(req.views.len());
    for (k, v) in req.views.iter().enumerate() {
        let at = |f: &str| format!("views[{k}].{f}");
        let corners = match (&v.corners_px, &v.image) {
            (Some(c), None) => c.clone(),
            (None, Some(path)) => {
                detect::check_board(board)?;
                let file = base_dir.join(path);
                let image = image::open(&file).map_err(|e| {
                    InvalidInput::new(at("image"), format!("cannot read {}: {e}", file.display()))
                })?;
                let gray = match image {
                    image::DynamicImage::ImageLuma16(g) => detect::to_gray8(&g),
                    other => other.to_luma8(),
                };
                let found = detect::detect_board(&gray, board).map_err(|e| {
                    InvalidInput::new(at("image"), format!("{}: {e}", file.display()))
                })?;
                detected.push(k);
                found
            }
            (Some(_), Some(_)) => {
                return Err(InvalidInput::new(
                    at("image"),
                    "give corners_px or image, not both",
                ))
            }
            (None, None) => {
                return Err(InvalidInput::new(at("corners_px"), "missing"));
            }
        };
        if corners.len() != board.corners() {
            return Err(InvalidInput::new(
                at("corners_px"),
                format!(
                    "{} entries for a board of {} inner corners (one per corner, null where \
                     not found)",
                    corners.len(),
                    board.corners()
                ),
            ));
        }
        for (c, px) in corners.iter().enumerate() {
            if let Some([u, w]) = px {
                if !(u.is_finite() && w.is_finite()) || u.abs() > 1e6 || w.abs() > 1e6 {
                    return Err(InvalidInput::new(
                        format!("views[{k}].corners_px[{c}]"),
                        "a pixel position must be finite (and within 1e6 px)",
                    ));
                }
            }
        }
        if corners.iter().flatten().count() < 4 {
            return Err(InvalidInput::new(
                at("corners_px"),
                "fewer than 4 corners found: the view fixes no board pose",
            ));
        }
        v.pose
            .validate()
            .map_err(|e| InvalidInput::new(at("pose"), e.message))?;
        let placement = match v.placement {
            Some(p) => *numbering.entry(p).or_insert_with(|| {
                next += 1;
                next - 1
            }),
            None => {
                next += 1;
                next - 1
            }
        };
        out.push(View {
            axes: v.pose,
            corners_px: corners,
            placement,
            in_focus: v.in_focus,
        });
    }
    // Detected views of one placement numbered alike: the detector numbers from the visual
    // top-left, and a board turned near a diagonal can have it at either end.
    for &k in &detected {
        let placement = out[k].placement;
        if let Some(first) = detected.iter().find(|&&j| out[j].placement == placement) {
            if *first != k {
                let reference = out[*first].corners_px.clone();
                let corners = std::mem::take(&mut out[k].corners_px);
                out[k].corners_px = detect::align_to(&reference, corners);
            }
        }
    }
    Ok(out)
}

/// The fit for a request (image paths relative to `base_dir`): the chosen model, and every
/// model for the comparison.
pub fn calibrate(req: &CalibrationRequest, base_dir: &Path) -> Result<CalibrationResult, ApiError> {
    req.lens.validate()?;
    req.sensor.validate()?;
    let [cols, rows] = req.target.inner_corners;
    if cols < 2 || rows < 2 || cols as usize * rows as usize > MAX_BOARD_CORNERS {
        return Err(ApiError::invalid_field(
            "target.inner_corners",
            format!("at least 2 x 2 and at most {MAX_BOARD_CORNERS} inner corners"),
        ));
    }
    let s = req.target.square_mm;
    if !(s.is_finite() && s > 0.0 && s <= 1e4) {
        return Err(ApiError::invalid_field(
            "target.square_mm",
            "a side in (0, 10000] mm",
        ));
    }
    let board = Board {
        inner_corners: req.target.inner_corners,
        square_mm: s,
    };
    let views = views(req, &board, base_dir)?;
    let nominal = Nominal {
        lens: req.lens,
        sensor: req.sensor,
    };
    let fit_model =
        |model, start: Option<&Fit>| calibration::calibrate(&nominal, &board, &views, model, start);
    // The chosen model must fit; the others are for seed 001's comparison, and one that these
    // views cannot determine (a sensor tilt without distortion is not seen from one stage pose)
    // is a warning, not a failure.
    let moving = nominal
        .supports_pupil_motion()
        .then(|| fit_model(CameraModel::MovingPupil, None));
    let model = match (req.model, &moving) {
        (ModelChoice::MovingPupil, Some(_)) => ModelChoice::MovingPupil,
        _ => ModelChoice::FixedPupil,
    };
    // The fixed pupil from the moving pupil's rig (its eps dropped): on a lens whose pupil
    // moves, the fixed model's best fit lies near it, and from the nominal rig its descent
    // wanders the long valley that lens zeros, sensor swing and pivot make for the unexplained
    // distortion.
    let fixed = fit_model(
        CameraModel::FixedPupil,
        moving.as_ref().and_then(|m| m.as_ref().ok()),
    );
    // The classical model from the nominal rig: it has no sensor tilt to start from.
    let classical = fit_model(CameraModel::Classical, None);
    let mut comparison = vec![];
    let mut comparison_warnings = vec![];
    for (fit, compared) in [
        (Some(&classical), ComparedModel::Classical),
        (Some(&fixed), ComparedModel::FixedPupil),
        (moving.as_ref(), ComparedModel::MovingPupil),
    ] {
        let chosen = compared.camera()
            == match model {
                ModelChoice::MovingPupil => CameraModel::MovingPupil,
                ModelChoice::FixedPupil => CameraModel::FixedPupil,
            };
        match fit {
            Some(Ok(f)) => comparison.push(model_fit(f, compared)),
            // The chosen model's failure is the answer's.
            Some(Err(_)) if chosen => {}
            Some(Err(e)) => comparison_warnings.push(format!(
                "comparison: the {} model could not be fitted: {}",
                compared.name(),
                e.message
            )),
            None => {}
        }
    }
    let chosen = match model {
        ModelChoice::MovingPupil => moving,
        ModelChoice::FixedPupil => Some(fixed),
    };
    let fit = chosen.unwrap_or_else(|| {
        Err(InvalidInput::new(
            "model",
            "the moving pupil needs m_p != 1 (seed 001 Eq. 6-8)",
        ))
    })?;
    let mut warnings = fit.warnings.clone();
    warnings.extend(comparison_warnings);
    if req.model == ModelChoice::MovingPupil && model == ModelChoice::FixedPupil {
        warnings.push(
            "model: the moving pupil needs m_p != 1 (seed 001 Eq. 6-8); fitted the fixed pupil"
                .into(),
        );
    }
    let (params, std) = values_and_std(&fit);
    let fitted: Vec<Param> = params.iter().map(|(p, _)| *p).collect();
    let covariance = Covariance::of(&fit, &fitted);
    let corners = views
        .iter()
        .map(|v| v.corners_px.iter().flatten().count())
        .sum();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    Ok(CalibrationResult {
        model,
        rms_px: fit.rms_px,
        sigma_px: fit.sigma_px,
        parameters: nested(&params),
        std: nested(&std),
        views: views
            .iter()
            .zip(&fit.views)
            .map(|(v, (rms, n))| ViewReport {
                placement: v.placement,
                corners: *n,
                rms_px: *rms,
            })
            .collect(),
        placements: fit
            .boards
            .iter()
            .map(|b| {
                let n = b.rotation.column(2);
                PlacementReport {
                    center_mm: [b.translation.x, b.translation.y, b.translation.z],
                    normal: [n[0], n[1], n[2]],
                }
            })
            .collect(),
        worst: fit
            .worst
            .iter()
            .map(|&(view, corner, error_px)| WorstCorner {
                view,
                corner,
                error_px,
            })
            .collect(),
        warnings,
        comparison,
        covariance,
        lens: req.lens,
        sensor: req.sensor,
        provenance: Provenance {
            date: crate::utc::rfc3339(now),
            software: format!("scheimd {}", env!("CARGO_PKG_VERSION")),
            views: views.len(),
            corners,
        },
    })
}
