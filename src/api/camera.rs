//! Camera routes: settings (GET, PUT), one frame (PNG or 16-bit TIFF, by `?format=` or
//! `Accept`), and the live view as a multipart MJPEG stream that every viewer shares.

use super::error::{camera_problem, motion_busy, ApiError};
use super::json::{JsonBody, QueryParams};
use super::state::{blocking, AppState};
use crate::acquisition::metrics::Metrics;
use crate::acquisition::sweep::{encode, frame_quality, FrameFormat};
use crate::acquisition::{ConfigureError, FrameSource};
use crate::hardware::camera::CameraSettings;
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// Largest frame the camera may be set to deliver (pixels).
pub const MAX_FRAME_PIXELS: u64 = 64 << 20;

pub async fn get_settings(State(st): State<AppState>) -> Json<CameraSettings> {
    Json(st.acq.camera_view().1)
}

pub async fn put_settings(
    State(st): State<AppState>,
    body: JsonBody<CameraSettings>,
) -> Result<Json<CameraSettings>, ApiError> {
    let settings = body.value;
    if settings.trigger == crate::hardware::camera::TriggerMode::Hardware {
        return Err(ApiError::invalid_field(
            "trigger",
            "\"hardware\" is a triggered sweep's own mode (no edge comes outside one); ask for \
             a sweep with \"trigger\": \"hardware\" instead",
        ));
    }
    let roi_pixels = settings.roi.width as u64 * settings.roi.height as u64;
    if roi_pixels > MAX_FRAME_PIXELS {
        return Err(ApiError::invalid_field(
            "roi",
            format!("{roi_pixels} pixels; at most {MAX_FRAME_PIXELS}"),
        ));
    }
    let applied = st
        .acq
        .configure_camera(settings)
        .await
        .map_err(|e| match e {
            ConfigureError::Busy(b) => motion_busy(&b),
            ConfigureError::Camera(c) => camera_problem(&c),
        })?;
    Ok(Json(applied))
}

#[derive(Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameQuery {
    /// `png` (8 or 16 bit) or `tiff` (16-bit frames keep their depth); default by `Accept`,
    /// else PNG.
    format: Option<FrameFormat>,
    /// `1`: measure the frame too: its focus (`quality::focus`: the whole frame's and each
    /// tile's normalised Tenengrad) as JSON in the `Frame-Focus` header, and the iris
    /// (`quality::iris`: pupil and limbus circles in pixels, ISO/IEC 19794-6 grade, the ring's
    /// focus) as JSON in `Frame-Iris`, `null` where none is found.
    #[serde(default)]
    #[schemars(range(max = 1))]
    quality: Option<u8>,
}

pub async fn frame(
    State(st): State<AppState>,
    headers: HeaderMap,
    QueryParams(q): QueryParams<FrameQuery>,
) -> Result<Response, ApiError> {
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let with_quality =
        super::json::query_flag("quality", q.quality, "to measure the frame's quality")?;
    let format = match q.format {
        Some(f) => f,
        None if accept.contains("image/tiff") => FrameFormat::Tiff,
        None => FrameFormat::Png,
    };
    let Ok(_held) = st.frames.in_flight.clone().try_acquire_owned() else {
        return Err(ApiError::problem(
            503,
            "frames-busy",
            "Too many frame requests",
            format!(
                "{} single frames are being served: retry, or follow GET /v1/camera/live",
                super::state::FrameRequests::IN_FLIGHT
            ),
        ));
    };
    // The frame is taken once it can be encoded: a waiting request holds no pixels.
    let _encoding = st
        .frames
        .encoding
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::internal("Encoding", "the encoders are closed"))?;
    let (frame, source) = st.acq.frame_for_viewer().await.map_err(|e| {
        match st.acq.running_sweeps().first() {
            // A sweep runs and has not captured yet: nothing to show, and the camera is its.
            Some(id) => ApiError::sweep_running(id),
            None => camera_problem(&e),
        }
    })?;
    let (bytes, focus) = blocking("Encoding", move || {
        let quality = with_quality.then(|| frame_quality(&frame.image));
        encode(&frame.image, format).map(|b| (b, quality))
    })
    .await?
    .map_err(|e| ApiError::internal("Encoding", e))?;
    let mime = match format {
        FrameFormat::Png => "image/png",
        FrameFormat::Tiff => "image/tiff",
    };
    let source = match source {
        FrameSource::Fresh => "fresh",
        FrameSource::Sweep => "sweep",
    };
    let mut response = (
        [
            (header::CONTENT_TYPE, mime),
            (header::CACHE_CONTROL, "no-store"),
            (header::HeaderName::from_static("frame-source"), source),
        ],
        bytes,
    )
        .into_response();
    if let Some((focus, iris)) = focus {
        let json = |v: serde_json::Result<String>| {
            v.ok()
                .and_then(|j| header::HeaderValue::from_str(&j).ok())
                .ok_or_else(|| ApiError::internal("Encoding the frame's quality", "not JSON"))
        };
        let headers = response.headers_mut();
        headers.insert(
            header::HeaderName::from_static("frame-focus"),
            json(serde_json::to_string(&focus))?,
        );
        headers.insert(
            header::HeaderName::from_static("frame-iris"),
            json(serde_json::to_string(&iris))?,
        );
    }
    Ok(response)
}

const BOUNDARY: &str = "scheimd-frame";

pub async fn live(State(st): State<AppState>) -> Response {
    let rx = st.live.watch();
    let metrics = st.acq.metrics().clone();
    Metrics::inc(&metrics.live_viewers);
    struct Viewer(Arc<Metrics>);
    impl Drop for Viewer {
        fn drop(&mut self) {
            self.0.live_viewers.fetch_sub(1, Ordering::Relaxed);
        }
    }
    let viewer = Viewer(metrics);
    let stream = futures_util::stream::unfold((rx, viewer), |(mut rx, viewer)| async move {
        rx.changed().await.ok()?;
        let jpeg = rx.borrow_and_update().clone()?;
        let mut part = format!(
            "--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
            jpeg.len()
        )
        .into_bytes();
        part.extend_from_slice(&jpeg);
        part.extend_from_slice(b"\r\n");
        Some((
            Ok::<_, std::convert::Infallible>(Bytes::from(part)),
            (rx, viewer),
        ))
    });
    (
        [
            (
                header::CONTENT_TYPE,
                format!("multipart/x-mixed-replace; boundary={BOUNDARY}"),
            ),
            (header::CACHE_CONTROL, "no-store".to_string()),
        ],
        Body::from_stream(stream),
    )
        .into_response()
}
