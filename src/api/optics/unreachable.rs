//! Why a plane is not reached, as the API says it (`unreachable` in the focus and volume
//! answers), and the rule that `apply` never drives the stage to a pose that does not focus
//! the plane unless the request asks for the best effort.

use crate::api::error::ApiError;
use crate::optics::solve::{FocusOutcome, Unreachable};
use crate::optics::Axis;
use serde::{Deserialize, Serialize};

/// What stops the plane from being reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum UnreachableReason {
    /// Soft limits: `axes` end at one.
    SoftLimit,
    /// The free axes lack the freedom (free a tilt or swing axis).
    Axes,
    /// No pose of this lens focuses the plane (nearer than its front focal plane).
    Geometry,
    /// The solver could not decide: a defect, logged.
    Failed,
}

/// Why the answer's pose does not focus the requested plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct UnreachableAnswer {
    pub reason: UnreachableReason,
    pub detail: String,
    /// The axes at a limit, for `soft_limit`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub axes: Vec<Axis>,
}

impl UnreachableReason {
    /// The wire name (as serde writes it).
    pub fn as_str(self) -> &'static str {
        match self {
            UnreachableReason::SoftLimit => "soft_limit",
            UnreachableReason::Axes => "axes",
            UnreachableReason::Geometry => "geometry",
            UnreachableReason::Failed => "failed",
        }
    }
}

impl UnreachableAnswer {
    /// The answer's `unreachable`: `None` when the plane is reached.
    pub fn of(outcome: &FocusOutcome) -> Option<UnreachableAnswer> {
        let (reason, detail, axes) = match outcome {
            FocusOutcome::Reached => return None,
            FocusOutcome::Unreachable(Unreachable::Limit { axes, detail }) => {
                (UnreachableReason::SoftLimit, detail.clone(), axes.clone())
            }
            FocusOutcome::Unreachable(Unreachable::Axes(d)) => {
                (UnreachableReason::Axes, d.clone(), vec![])
            }
            FocusOutcome::Unreachable(Unreachable::Geometry(d)) => {
                (UnreachableReason::Geometry, d.clone(), vec![])
            }
            FocusOutcome::Failed(d) => {
                tracing::error!("the focus solver could not decide: {d}");
                (UnreachableReason::Failed, d.clone(), vec![])
            }
        };
        Some(UnreachableAnswer {
            reason,
            detail,
            axes,
        })
    }
}

/// `apply` of an answer that does not reach its plane moves nothing (409 naming why), unless
/// the request wants the best effort: a stage is never sent to a limit by surprise.
pub fn may_apply(
    unreachable: Option<&UnreachableAnswer>,
    best_effort: bool,
) -> Result<(), ApiError> {
    match unreachable {
        Some(u) if !best_effort => Err(ApiError::problem(
            409,
            "unreachable",
            "The plane is not reached: nothing was moved",
            format!(
                "{} ({}); send \"best_effort\": true to move to the best pose anyway",
                u.detail,
                u.reason.as_str()
            ),
        )
        .with_field("apply")),
        _ => Ok(()),
    }
}
