//! The shared live view: while anyone watches, one producer task turns frames into JPEG, and
//! every viewer gets the same encoding. It captures through [`Acquisition::frame_for_viewer`],
//! so during a sweep it shows the sweep's frames and never takes the camera from it. A leaf
//! module (state, not a handler): `camera::live` serves it.

use crate::acquisition::metrics::Metrics;
use crate::acquisition::Acquisition;
use crate::hardware::FrameImage;
use axum::body::Bytes;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Live view frame interval when the producer captures (no sweep running).
const LIVE_INTERVAL: Duration = Duration::from_millis(100);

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

    /// A viewer: the JPEG frames as they are encoded. Starts the producer if need be.
    pub fn watch(&self) -> watch::Receiver<Option<Bytes>> {
        let rx = self.tx.subscribe();
        self.ensure_producer();
        rx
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
                    let f = me.acq.frame_for_viewer().await.ok().map(|(f, _)| f);
                    tokio::time::sleep(LIVE_INTERVAL).await;
                    f
                } else {
                    let _ =
                        tokio::time::timeout(Duration::from_millis(500), latest.changed()).await;
                    latest.borrow_and_update().clone()
                };
                if let Some(f) = frame {
                    if let Ok(Some(j)) = tokio::task::spawn_blocking(move || jpeg(&f.image)).await {
                        Metrics::inc(&me.acq.metrics().live_frames);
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
