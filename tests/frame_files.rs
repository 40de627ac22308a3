//! Stored frames over HTTP against the built-in simulated rig: what each file says of itself,
//! and how downloads are named and dated.

mod common;

use common::*;
use scheimd::rig::SimRigOptions;
use serde_json::{json, Value};
use std::time::Duration;

/// Frames describe themselves: a stored TIFF, read with the `tiff` crate, holds its manifest
/// record in ImageDescription, with DateTime, Software (the version), Make, Model, the serial
/// and the resolution of the sensor's pixel pitch, and keeps the camera's bit depth (8 with
/// Mono8, 16 with Mono16); a PNG holds the record in its Description text; downloads are
/// named and dated.
#[test]
fn stored_frames_carry_their_record_and_downloads_are_named() {
    use tiff::decoder::{ifd::Value as Tv, Decoder};
    use tiff::tags::Tag;
    let s = serve_rig(SimRigOptions::new(temp_storage("frame-files")));
    let addr = s.addr;
    let mut checked = 0;
    for (pixel_format, format, bits) in [
        ("Mono8", "tiff", 8),
        ("Mono16", "tiff", 16),
        ("Mono16", "png", 16),
    ] {
        let mut settings = http(addr, "GET", "/v1/camera/settings", "").json();
        settings["pixel_format"] = json!(pixel_format);
        assert_eq!(
            http(addr, "PUT", "/v1/camera/settings", &settings.to_string()).status,
            200
        );
        let body = json!({ "poses": [{ "sensor_distance_mm": 159.0 }], "format": format });
        let r = http(addr, "POST", "/v1/sweeps", &body.to_string());
        assert_eq!(r.status, 202);
        let id = r.json()["id"].as_str().unwrap().to_string();
        let m = wait_sweep(addr, &id, Duration::from_secs(30));
        assert_eq!(m["state"], "completed", "{m}");
        let record = &m["frames"][0];
        let r = http(addr, "GET", &format!("/v1/sweeps/{id}/frames/0"), "");
        assert_eq!(r.status, 200);
        let disposition = r.header("content-disposition").expect("named");
        assert!(
            disposition.contains(&format!("{id}-{}", record["file"].as_str().unwrap())),
            "{disposition}"
        );
        assert!(r.header("etag").is_some_and(|e| e.starts_with('"')));
        // ?format= names the stored format or is refused, naming the field: never the other
        // format's bytes under a request for this one.
        let same = http(
            addr,
            "GET",
            &format!("/v1/sweeps/{id}/frames/0?format={format}"),
            "",
        );
        assert_eq!(same.status, 200);
        assert_eq!(same.body, r.body);
        let other = if format == "tiff" { "png" } else { "tiff" };
        let refused = http(
            addr,
            "GET",
            &format!("/v1/sweeps/{id}/frames/0?format={other}"),
            "",
        );
        assert_eq!(
            refused.status,
            406,
            "{}",
            String::from_utf8_lossy(&refused.body)
        );
        let problem = refused.json();
        assert_eq!(problem["field"], "format", "{problem}");
        assert!(
            problem["detail"]
                .as_str()
                .unwrap()
                .contains(&format!("as {format}, not {other}")),
            "{problem}"
        );
        let unknown = http(
            addr,
            "GET",
            &format!("/v1/sweeps/{id}/frames/0?format=gif"),
            "",
        );
        assert!((400..500).contains(&unknown.status), "{}", unknown.status);
        assert_eq!(unknown.json()["field"], "format", "{}", unknown.json());
        assert!(r
            .header("last-modified")
            .is_some_and(|d| d.ends_with(" GMT")));
        let description = if format == "tiff" {
            let mut tiff = Decoder::new(std::io::Cursor::new(r.body.clone())).unwrap();
            assert_eq!(
                tiff.colortype().unwrap(),
                tiff::ColorType::Gray(bits),
                "{pixel_format}"
            );
            let software = tiff.get_tag_ascii_string(Tag::Software).unwrap();
            assert_eq!(software, format!("scheimd {}", env!("CARGO_PKG_VERSION")));
            let date = tiff.get_tag_ascii_string(Tag::DateTime).unwrap();
            assert_eq!(date.len(), 19, "{date}");
            assert!(!tiff.get_tag_ascii_string(Tag::Make).unwrap().is_empty());
            assert!(!tiff.get_tag_ascii_string(Tag::Model).unwrap().is_empty());
            assert!(!tiff
                .get_tag_ascii_string(Tag::Unknown(0xA431))
                .unwrap()
                .is_empty());
            // 3.45 um pixels: 2898.551 per centimetre.
            match tiff.get_tag(Tag::XResolution).unwrap() {
                Tv::Rational(n, d) => {
                    assert!((n as f64 / d as f64 - 1e4 / 3.45).abs() < 0.01, "{n}/{d}")
                }
                other => panic!("{other:?}"),
            }
            tiff.get_tag_ascii_string(Tag::ImageDescription).unwrap()
        } else {
            let reader = png::Decoder::new(std::io::Cursor::new(r.body.clone()))
                .read_info()
                .unwrap();
            let info = reader.info();
            assert_eq!(info.bit_depth, png::BitDepth::Sixteen);
            let chunk = info
                .utf8_text
                .iter()
                .find(|c| c.keyword == "Description")
                .expect("a Description");
            chunk.get_text().unwrap()
        };
        let carried: Value = serde_json::from_str(&description).unwrap();
        assert_eq!(&carried, record, "{pixel_format} {format}");
        checked += 1;
    }
    assert_eq!(checked, 3);
}
