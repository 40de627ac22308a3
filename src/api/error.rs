//! Errors as the API reports them: a stable `type` per kind (RFC 9457 problem details), the field
//! at fault, and a sentence for people. A leaf module: it knows the domain's errors, no handler.

use crate::acquisition::{stage_error_kind, ClearError, MotionBusy};
use crate::hardware::camera::CameraError;
use crate::hardware::stage::StageError;
use crate::optics::InvalidInput;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

/// Base of the problem `type` URIs.
pub const PROBLEM_BASE: &str = "https://scheimd.dev/problems/";

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ApiError {
    /// `https://scheimd.dev/problems/<kind>`.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    /// The HTTP status this maps to.
    pub status: u16,
    pub detail: String,
    /// JSON path of the offending field (or the header's name), when there is one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

impl ApiError {
    pub fn invalid_field(field: impl Into<String>, detail: impl Into<String>) -> ApiError {
        ApiError {
            kind: format!("{PROBLEM_BASE}invalid-field"),
            title: "A field of the request is invalid".into(),
            status: 422,
            detail: detail.into(),
            field: Some(field.into()),
        }
    }

    /// Any other problem: `kind` is the last segment of the `type` URI.
    pub fn problem(status: u16, kind: &str, title: &str, detail: impl Into<String>) -> ApiError {
        ApiError {
            kind: format!("{PROBLEM_BASE}{kind}"),
            title: title.into(),
            status,
            detail: detail.into(),
            field: None,
        }
    }

    pub fn with_field(mut self, field: impl Into<String>) -> ApiError {
        self.field = Some(field.into());
        self
    }

    /// 409 while sweep `id` runs: it owns the motion and the camera until it ends.
    pub fn sweep_running(id: &str) -> ApiError {
        ApiError::problem(
            409,
            "sweep-running",
            "A sweep is running",
            format!(
                "{id} is running and owns the motion and the camera: wait for it, cancel it \
                 (POST /v1/sweeps/{id}/cancel), or stop the stage (POST /v1/stage/stop)"
            ),
        )
    }

    pub fn not_found(detail: impl Into<String>) -> ApiError {
        ApiError::problem(404, "not-found", "No such resource", detail)
    }

    pub fn malformed(detail: impl Into<String>, field: Option<String>) -> ApiError {
        ApiError {
            kind: format!("{PROBLEM_BASE}malformed-request"),
            title: "The request body is not valid JSON of the expected shape".into(),
            status: 400,
            detail: detail.into(),
            field,
        }
    }

    /// An internal failure: the detail goes to the log, the client gets the title.
    pub fn internal(what: &str, detail: impl std::fmt::Display) -> ApiError {
        ApiError::problem(
            500,
            "internal",
            &format!("{what} failed"),
            detail.to_string(),
        )
    }

    /// Whether this error is the server's (5xx).
    pub fn is_server_error(&self) -> bool {
        self.status >= 500
    }
}

impl From<InvalidInput> for ApiError {
    fn from(e: InvalidInput) -> Self {
        let detail = e.to_string();
        ApiError::invalid_field(e.field, detail)
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.field {
            Some(field) if !self.detail.starts_with(field.as_str()) => {
                write!(f, "{field}: {}", self.detail)
            }
            _ => f.write_str(&self.detail),
        }
    }
}

impl std::error::Error for ApiError {}

impl IntoResponse for ApiError {
    fn into_response(mut self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::BAD_REQUEST);
        // An internal error's detail can name files and internals: it is logged, not sent.
        if status == StatusCode::INTERNAL_SERVER_ERROR {
            tracing::error!(kind = %self.kind, "{}: {}", self.title, self.detail);
            self.detail = "the daemon's log has the details".into();
        }
        let body = serde_json::to_vec(&self).unwrap_or_default();
        (status, [(header::CONTENT_TYPE, PROBLEM_JSON)], body).into_response()
    }
}

/// The problem document for a stage error; the `type` names the error kind.
pub fn stage_problem(e: &StageError) -> ApiError {
    let status = match e {
        StageError::SoftLimit { .. }
        | StageError::NotFinite { .. }
        | StageError::UnknownAxis { .. }
        | StageError::DuplicateAxis { .. } => 422,
        StageError::NeedsHome { .. }
        | StageError::Busy { .. }
        | StageError::ConfigMismatch { .. } => 409,
        _ => 503,
    };
    let mut p = ApiError::problem(
        status,
        &stage_error_kind(e).replace('_', "-"),
        "The stage could not do that",
        e.to_string(),
    );
    if let StageError::SoftLimit { axis, .. }
    | StageError::NotFinite { axis }
    | StageError::UnknownAxis { axis }
    | StageError::DuplicateAxis { axis }
    | StageError::NeedsHome { axis } = e
    {
        p.field = Some(format!("{}_{}", axis.name(), axis.external_unit()));
    }
    p
}

/// 409: the motion belongs to a sweep, or a move runs under a sweep that was asked for.
pub fn motion_busy(e: &MotionBusy) -> ApiError {
    match e {
        MotionBusy::Sweep(id) => ApiError::sweep_running(id),
        MotionBusy::Operation { id, kind } => ApiError::problem(
            409,
            "operation-running",
            "Another operation moves the rig",
            format!(
                "{} (operation {id}) is running and owns the motion: wait for it (GET \
                 /v1/operations/{id}) or stop it (POST /v1/stage/stop)",
                kind.describe()
            ),
        ),
    }
}

pub fn clear_problem(e: &ClearError) -> ApiError {
    match e {
        ClearError::Busy(b) => motion_busy(b),
        ClearError::Stage(s) => stage_problem(s),
    }
}

pub fn camera_problem(e: &CameraError) -> ApiError {
    match e {
        CameraError::InvalidSetting { field, reason } => {
            ApiError::invalid_field(field.clone(), reason.clone())
        }
        other => ApiError::problem(
            503,
            "camera-unavailable",
            "The camera gave no frame",
            other.to_string(),
        ),
    }
}
