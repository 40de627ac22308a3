//! Camera routes: settings (GET, PUT), one frame (PNG or 16-bit TIFF, by `?format=` or
//! `Accept`), and the live view as a multipart MJPEG stream that every viewer shares: one
//! capture and one JPEG encoding per frame, however many watch.

use super::error::{parse_json, ApiError};
use super::server::{blocking, body_str, AppState};
use crate::acquisition::metrics::Metrics;
use crate::acquisition::sweep::{encode, FrameFormat};
use crate::acquisition::Acquisition;
use crate::hardware::camera::{validate_settings, CameraError, CameraSettings};
use crate::hardware::FrameImage;
use axum::body::{Body, Bytes};
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Largest frame the camera may be set to deliver (pixels).
pub const MAX_FRAME_PIXELS: u64 = 64 << 20;

/// Live view frame interval when the daemon captures for it (no sweep running).
const LIVE_INTERVAL: Duration = Duration::from_millis(100);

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

pub async fn get_settings(State(st): State<AppState>) -> Json<CameraSettings> {
    let c = st.acq.camera.lock().unwrap_or_else(|e| e.into_inner());
    Json(c.settings())
}

pub async fn put_settings(
    State(st): State<AppState>,
    body: Bytes,
) -> Result<Json<CameraSettings>, ApiError> {
    let settings: CameraSettings = parse_json(body_str(&body)?)?;
    if let Some(other) = st.acq.running_sweeps().first() {
        return Err(ApiError::sweep_running(other));
    }
    let roi_pixels = settings.roi.width as u64 * settings.roi.height as u64;
    if roi_pixels > MAX_FRAME_PIXELS {
        return Err(ApiError::invalid_field(
            "roi",
            format!("{roi_pixels} pixels; at most {MAX_FRAME_PIXELS}"),
        ));
    }
    let cam = st.acq.camera.clone();
    let applied = blocking("The camera task", move || {
        let mut c = cam.lock().unwrap_or_else(|e| e.into_inner());
        let info = c.info();
        validate_settings(&settings, info.width_px, info.height_px)?;
        c.configure(&settings)?;
        Ok::<_, CameraError>(c.settings())
    })
    .await?
    .map_err(|e| camera_problem(&e))?;
    st.acq
        .events
        .publish("camera", serde_json::json!({ "settings": applied }));
    Ok(Json(applied))
}

#[derive(Deserialize)]
pub struct FrameQuery {
    format: Option<String>,
}

pub async fn frame(
    State(st): State<AppState>,
    headers: HeaderMap,
    Query(q): Query<FrameQuery>,
) -> Result<Response, ApiError> {
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let format = match q.format.as_deref() {
        Some("png") => FrameFormat::Png,
        Some("tiff") => FrameFormat::Tiff,
        Some(other) => {
            return Err(ApiError::invalid_field(
                "format",
                format!("{other:?}: use png or tiff"),
            ))
        }
        None if accept.contains("image/tiff") => FrameFormat::Tiff,
        None => FrameFormat::Png,
    };
    let frame = st.acq.capture().await.map_err(|e| camera_problem(&e))?;
    let bytes = blocking("Encoding", move || encode(&frame.image, format))
        .await?
        .map_err(|e| ApiError::problem(500, "internal", "Encoding failed", e.to_string()))?;
    let mime = match format {
        FrameFormat::Png => "image/png",
        FrameFormat::Tiff => "image/tiff",
    };
    Ok(([(header::CONTENT_TYPE, mime)], bytes).into_response())
}

/// The shared live view: a producer task runs while anyone watches.
#[derive(Clone)]
pub struct LiveView {
    acq: Acquisition,
    tx: Arc<watch::Sender<Option<Bytes>>>,
    producing: Arc<AtomicBool>,
}

fn jpeg(image: &FrameImage) -> Option<Bytes> {
    let gray: image::GrayImage = match image {
        FrameImage::Mono8(i) => i.clone(),
        FrameImage::Mono16(i) => image::GrayImage::from_fn(i.width(), i.height(), |x, y| {
            image::Luma([(i.get_pixel(x, y).0[0] >> 8) as u8])
        }),
    };
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80)
        .encode_image(&gray)
        .ok()?;
    Some(Bytes::from(out))
}

impl LiveView {
    pub fn new(acq: Acquisition) -> LiveView {
        LiveView {
            acq,
            tx: Arc::new(watch::channel(None).0),
            producing: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Starts the producer unless it runs: it captures while no sweep does (a sweep's frames
    /// are shown as they are taken instead) and stops when the last viewer leaves.
    fn ensure_producer(&self) {
        if self.producing.swap(true, Ordering::SeqCst) {
            return;
        }
        let me = self.clone();
        tokio::spawn(async move {
            let mut latest = me.acq.latest_frame();
            while me.tx.receiver_count() > 0 {
                let frame = if me.acq.running_sweeps().is_empty() {
                    let f = me.acq.capture().await.ok();
                    tokio::time::sleep(LIVE_INTERVAL).await;
                    f.map(Arc::new)
                } else {
                    let _ =
                        tokio::time::timeout(Duration::from_millis(500), latest.changed()).await;
                    latest.borrow_and_update().clone()
                };
                if let Some(f) = frame {
                    if let Ok(Some(j)) = tokio::task::spawn_blocking(move || jpeg(&f.image)).await {
                        Metrics::inc(&me.acq.metrics.live_frames);
                        me.tx.send_replace(Some(j));
                    }
                }
            }
            me.producing.store(false, Ordering::SeqCst);
            // A viewer that came between the last check and the flag going down found the
            // flag still up and started nothing: start again for it.
            if me.tx.receiver_count() > 0 {
                me.ensure_producer();
            }
        });
    }
}

const BOUNDARY: &str = "scheimd-frame";

pub async fn live(State(st): State<AppState>) -> Response {
    let live = st.live.clone();
    let rx = live.tx.subscribe();
    live.ensure_producer();
    let metrics = st.acq.metrics.clone();
    Metrics::inc(&metrics.live_viewers);
    struct Viewer(Arc<crate::acquisition::metrics::Metrics>);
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
