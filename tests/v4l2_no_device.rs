//! The V4L2 backend (feature `v4l2`) on a machine without a video device: opening one is a
//! clear error naming the device, never a panic.
#![cfg(feature = "v4l2")]

use scheimd::hardware::v4l2_camera::{device_index, V4l2Camera};
use scheimd::hardware::CameraError;

#[test]
fn a_missing_device_is_a_clear_error() {
    // Find a /dev/videoN that does not exist (all of them, on CI).
    let n = (0..64)
        .find(|i| !std::path::Path::new(&format!("/dev/video{i}")).exists())
        .unwrap();
    match V4l2Camera::open(&format!("/dev/video{n}")) {
        Err(CameraError::Disconnected(msg)) => {
            assert!(msg.contains(&format!("/dev/video{n}")), "{msg}")
        }
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("opened a device that does not exist"),
    }
}

#[test]
fn device_names_parse_or_name_the_field() {
    assert_eq!(device_index("/dev/video3").unwrap(), 3);
    assert_eq!(device_index("7").unwrap(), 7);
    assert!(
        matches!(device_index("/dev/ttyUSB0"), Err(CameraError::InvalidSetting { field, .. }) if field == "device")
    );
}
