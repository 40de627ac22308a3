//! `/v1/lease`: the motion lease (one holder at a time; while it is held, motion needs its id in
//! the `Motion-Lease` header). Take, renew, give back.

use super::error::ApiError;
use super::json::{JsonBody, OptionalJsonBody};
use super::state::AppState;
use crate::acquisition::event_body::{EventBody, LeaseNews, LeaseState};
use crate::acquisition::lease::{LeaseInfo, MAX_TTL};
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use std::time::Duration;

/// Longest holder name.
pub const MAX_HOLDER: usize = 200;

/// Shortest lease (s): one that lapses before its holder can use it is none.
pub const MIN_TTL_S: f64 = 1.0;

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaseRequest {
    /// Who the lease is for, as people read it ("acquisition-station-2").
    #[schemars(length(min = 1, max = 200), regex(pattern = r"\S"))]
    holder: String,
    /// Seconds until it lapses unless renewed; default 60.
    #[serde(default)]
    #[schemars(range(min = 1.0, max = 3600.0))]
    ttl_s: Option<f64>,
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Renew {
    /// Seconds until it lapses unless renewed again; default 60.
    #[serde(default)]
    #[schemars(range(min = 1.0, max = 3600.0))]
    ttl_s: Option<f64>,
}

fn ttl(ttl_s: Option<f64>) -> Result<Duration, ApiError> {
    let s = ttl_s.unwrap_or(60.0);
    if !(s >= MIN_TTL_S && s <= MAX_TTL.as_secs_f64()) {
        return Err(ApiError::invalid_field(
            "ttl_s",
            format!("must be in [{MIN_TTL_S}, {}] seconds", MAX_TTL.as_secs()),
        ));
    }
    Ok(Duration::from_secs_f64(s))
}

pub async fn get(State(st): State<AppState>) -> Json<Option<LeaseInfo>> {
    Json(st.acq.lease().current())
}

pub async fn acquire(
    State(st): State<AppState>,
    body: JsonBody<LeaseRequest>,
) -> Result<Response, ApiError> {
    let req = body.value;
    if req.holder.trim().is_empty() || req.holder.chars().count() > MAX_HOLDER {
        return Err(ApiError::invalid_field(
            "holder",
            format!("1 to {MAX_HOLDER} characters, not only white space"),
        ));
    }
    let ttl = ttl(req.ttl_s)?;
    match st.acq.lease().acquire(&req.holder, ttl) {
        Ok(info) => {
            st.acq.events().publish(EventBody::Lease(LeaseNews {
                holder: Some(info.holder.clone()),
                state: LeaseState::Held,
            }));
            let url = format!("/v1/lease/{}", info.id);
            Ok((StatusCode::CREATED, [(header::LOCATION, url)], Json(info)).into_response())
        }
        Err(c) => Err(ApiError::problem(
            409,
            "lease-held",
            "Another client holds the motion lease",
            format!("{:?} holds it for {:.0} s more", c.holder, c.expires_in_s),
        )),
    }
}

pub async fn renew(
    State(st): State<AppState>,
    Path(id): Path<String>,
    OptionalJsonBody(req): OptionalJsonBody<Renew>,
) -> Result<Json<LeaseInfo>, ApiError> {
    let ttl = ttl(req.and_then(|r| r.ttl_s))?;
    // A lease that lapsed or was given back is no resource any more.
    st.acq.lease().renew(&id, ttl).map(Json).ok_or_else(|| {
        ApiError::problem(
            404,
            "lease-lapsed",
            "That lease is not held",
            format!("{id} is not the current lease: it lapsed or was given back"),
        )
    })
}

pub async fn release(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if st.acq.lease().release(&id) {
        st.acq.events().publish(EventBody::Lease(LeaseNews {
            holder: None,
            state: LeaseState::Free,
        }));
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::not_found(format!(
            "{id} is not the current lease"
        )))
    }
}
