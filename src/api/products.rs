//! A sweep's products over the API (`acquisition::products`): `POST /v1/sweeps/{id}/composite`
//! or `/depth` starts the operation that makes them (both make all: the composite, the index
//! map and depth from focus come from one pass over the frames), `GET .../composite`,
//! `.../composite/index` and `.../depth` download them.
//!
//! One product operation runs at a time (it takes the cores for a second or so and up to
//! `quality::composite::KEEP_BYTES` and some 100 MB more): a second is refused with 409, as is
//! one on a sweep still running or with too few frames to fuse. A sweep whose products are
//! being made is not deleted (409): [`ProductJobs`] is the lock both take.

use super::error::ApiError;
use super::json::{OptionalJsonBody, QueryParams};
use super::state::AppState;
use super::sweeps::manifest;
use crate::acquisition::lock;
use crate::acquisition::products::{
    make_products, record_products, DepthMethod, ProductError, SweepProducts,
};
use crate::acquisition::storage::FrameFormat;
use crate::acquisition::OperationKind;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};

/// The sweep whose products are being made, if any (one at a time). Deleting a sweep holds
/// the same lock through the removal, so a product is never started on a sweep being deleted,
/// nor a sweep deleted under its product.
#[derive(Debug, Clone, Default)]
pub struct ProductJobs(Arc<Mutex<Option<String>>>);

impl ProductJobs {
    /// Runs `remove` unless sweep `id`'s products are being made (`Err` with the refusal).
    pub fn removing<T>(&self, id: &str, remove: impl FnOnce() -> T) -> Result<T, ApiError> {
        let making = lock(&self.0);
        if making.as_deref() == Some(id) {
            return Err(ApiError::problem(
                409,
                "products-busy",
                "The sweep's products are being made",
                format!("sweep {id}'s composite and depth are being made from its frames: delete it once the operation has ended"),
            ));
        }
        Ok(remove())
    }
}

/// The fewest frames a sweep's products are made from (`make_products`'s own check).
pub const MIN_FRAMES: usize = 3;

/// What starting the products answers.
#[derive(Debug, Clone, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ProductsAccepted {
    /// The operation (`GET /v1/operations/{id}`); when it succeeds the manifest's `products`
    /// names the files.
    pub id: u64,
    pub url: String,
    pub sweep: String,
    /// Where the results will be.
    pub composite_url: String,
    pub depth_url: String,
}

async fn start(
    st: AppState,
    id: String,
    kind: OperationKind,
    method: DepthMethod,
) -> Result<Response, ApiError> {
    let m = manifest(&st, id.clone()).await?;
    if st.acq.running_sweeps().contains(&id) || !m.state.is_final() {
        return Err(ApiError::sweep_running(&id));
    }
    let dir = st
        .acq
        .store()
        .dir(&id)
        .ok_or_else(|| ApiError::not_found(format!("sweep {id:?} does not exist")))?;
    if m.frames.len() < MIN_FRAMES {
        return Err(ApiError::problem(
            409,
            "sweep-unusable",
            "The sweep has too few frames to fuse",
            format!(
                "sweep {id} has {} frames: a composite needs at least {MIN_FRAMES}",
                m.frames.len()
            ),
        ));
    }
    let jobs = st.products.0.clone();
    {
        // Not waited for: a delete holds it while it removes the files.
        let mut making = match jobs.try_lock() {
            Ok(g) => g,
            Err(std::sync::TryLockError::Poisoned(e)) => e.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => {
                return Err(ApiError::problem(
                    409,
                    "products-busy",
                    "A sweep is being deleted",
                    "a sweep's files are being removed: retry in a moment",
                ))
            }
        };
        if let Some(other) = making.as_deref() {
            let detail = if other == id {
                format!("sweep {id}'s composite and depth are already being made (GET /v1/sweeps/{id} names them when done)")
            } else {
                format!("sweep {other}'s composite and depth are being made; one sweep at a time")
            };
            return Err(ApiError::problem(
                409,
                "products-busy",
                "Products are being made",
                detail,
            ));
        }
        // Deleted between the manifest's read and now? A delete holds this lock through the
        // whole removal, so a manifest still there is a sweep that was not.
        if !dir.join(crate::acquisition::storage::MANIFEST).exists() {
            return Err(ApiError::not_found(format!("sweep {id:?} does not exist")));
        }
        *making = Some(id.clone());
    }
    let optics = st.acq.rig_optics();
    let store = st.acq.store().clone();
    let sweep = id.clone();
    let op = st.acq.start_job(kind, move || {
        struct Release(Arc<Mutex<Option<String>>>);
        impl Drop for Release {
            fn drop(&mut self) {
                *lock(&self.0) = None;
            }
        }
        let _release = Release(jobs);
        let products = make_products(&dir, &m, &optics, method).map_err(|e| match e {
            ProductError::Unusable(m) => (m, "sweep-unusable".to_string()),
            ProductError::Io(m) => (m, "io".to_string()),
        })?;
        record_products(&store, &sweep, products).map_err(|e| {
            (
                format!("the manifest of sweep {sweep:?}: {e}"),
                "io".to_string(),
            )
        })
    });
    let url = format!("/v1/operations/{op}");
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, url.clone())],
        Json(ProductsAccepted {
            id: op,
            url,
            composite_url: format!("/v1/sweeps/{id}/composite"),
            depth_url: format!("/v1/sweeps/{id}/depth"),
            sweep: id,
        }),
    )
        .into_response())
}

pub async fn start_composite(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    start(st, id, OperationKind::Composite, DepthMethod::default()).await
}

/// `POST /v1/sweeps/{id}/depth`'s body, which may be absent.
#[derive(Debug, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DepthRequest {
    /// `focus_peak` (the default: each pixel's focus peak) or `generative` (the peak refined by
    /// synthesising each frame's blur from the composite, seed 001 section 5; slower, finer).
    pub method: Option<DepthMethod>,
}

pub async fn start_depth(
    State(st): State<AppState>,
    Path(id): Path<String>,
    OptionalJsonBody(req): OptionalJsonBody<DepthRequest>,
) -> Result<Response, ApiError> {
    let method = req.and_then(|r| r.method).unwrap_or_default();
    start(st, id, OperationKind::Depth, method).await
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CompositeQuery {
    /// `tiff` (16-bit frames give a 16-bit composite) or `png`; default by `Accept`, else PNG.
    format: Option<FrameFormat>,
}

#[derive(Debug, Clone, Copy, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum DepthMapKind {
    /// Depth (mm: -z in {C}, the distance in front of the camera), NaN where unknown.
    Depth,
    /// The depth's confidence, 0 to 1.
    Confidence,
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DepthQuery {
    /// Which map: `depth` (the default) or `confidence`; both 32-bit float TIFF.
    map: Option<DepthMapKind>,
}

/// The products of sweep `id`, or 409 when they have not been made.
async fn products(st: &AppState, id: &str) -> Result<SweepProducts, ApiError> {
    manifest(st, id.to_string()).await?.products.ok_or_else(|| {
        ApiError::problem(
            409,
            "no-products",
            "Not made yet",
            format!(
                "sweep {id:?} has no composite or depth yet: POST /v1/sweeps/{id}/composite \
                 makes them"
            ),
        )
    })
}

async fn file(
    st: &AppState,
    id: &str,
    name: String,
    mime: &'static str,
) -> Result<Response, ApiError> {
    let dir = st
        .acq
        .store()
        .dir(id)
        .ok_or_else(|| ApiError::not_found(format!("sweep {id:?} does not exist")))?;
    let path = dir.join(&name);
    let bytes = super::state::blocking("Reading a product", move || std::fs::read(path))
        .await?
        .map_err(|e| {
            ApiError::problem(
                500,
                "storage",
                "Reading a product failed",
                format!("{name}: {e}"),
            )
        })?;
    Ok(([(header::CONTENT_TYPE, mime)], bytes).into_response())
}

pub async fn composite(
    State(st): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    QueryParams(q): QueryParams<CompositeQuery>,
) -> Result<Response, ApiError> {
    let p = products(&st, &id).await?;
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let format = match q.format {
        Some(f) => f,
        None if accept.contains("image/tiff") => FrameFormat::Tiff,
        None => FrameFormat::Png,
    };
    match format {
        FrameFormat::Tiff => file(&st, &id, p.files.composite_tiff, "image/tiff").await,
        FrameFormat::Png => file(&st, &id, p.files.composite_png, "image/png").await,
    }
}

pub async fn composite_index(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let p = products(&st, &id).await?;
    file(&st, &id, p.files.index_png, "image/png").await
}

pub async fn depth(
    State(st): State<AppState>,
    Path(id): Path<String>,
    QueryParams(q): QueryParams<DepthQuery>,
) -> Result<Response, ApiError> {
    let p = products(&st, &id).await?;
    let name = match q.map.unwrap_or(DepthMapKind::Depth) {
        DepthMapKind::Depth => p.files.depth_tiff,
        DepthMapKind::Confidence => p.files.confidence_tiff,
    };
    file(&st, &id, name, "image/tiff").await
}
