//! Errors as the API reports them: a stable `type` per kind (RFC 9457 problem details), the field
//! at fault, and a sentence for people.

use crate::optics::InvalidInput;
use serde::{Deserialize, Serialize};

/// Base of the problem `type` URIs.
pub const PROBLEM_BASE: &str = "https://scheimd.dev/problems/";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ApiError {
    /// `https://scheimd.dev/problems/<kind>`.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    /// The HTTP status this maps to.
    pub status: u16,
    pub detail: String,
    /// JSON path of the offending field, when there is one.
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

    /// 409 while sweep `id` runs: sweeps and camera changes wait for it.
    pub fn sweep_running(id: &str) -> ApiError {
        ApiError::problem(
            409,
            "busy",
            "A sweep is running",
            format!("{id} is running: cancel it or wait for it to end"),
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

/// Parses a JSON body into `T`, naming the path of the first bad field
/// (`lens.focal_length_mm`, `axes[2]`) on failure.
pub fn parse_json<T: serde::de::DeserializeOwned>(body: &str) -> Result<T, ApiError> {
    let de = &mut serde_json::Deserializer::from_str(body);
    let value: T = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let field = (path != "." && !path.is_empty()).then_some(path);
        ApiError::malformed(inner.to_string(), field)
    })?;
    Ok(value)
}
