//! `scheim-sim render` as a user runs it: the data-sheet lens, a lens that distorts, a sensor
//! off square, partial photometry; bad documents refused with the field named.

use std::path::{Path, PathBuf};
use std::process::Command;

fn sim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_scheim-sim"))
}

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("scheim-render-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

const SCENE: &str = r#"{"background": 0.1, "planes": [{"center_mm": [0, 0, -300], "width_mm": 300,
    "height_mm": 260, "texture": {"kind": "chessboard", "inner_corners": [9, 7], "square_mm": 24}}]}"#;
const SENSOR: &str = r#"{"pixel_pitch_um": 9.9, "width_px": 656, "height_px": 494}"#;
const POSE: &str = r#"{"sensor_distance_mm": 11.93}"#;

fn cinegon_with(extra: &str) -> String {
    let sheet = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/lenses/cinegon-1.4-8.2.json"
    ))
    .expect("lens file");
    let sheet = sheet.trim().trim_end_matches('}');
    format!("{sheet}{extra}}}")
}

fn render(lens: &str, sensor: &str, out: &Path) -> std::process::Output {
    sim()
        .args(["render", "--scene", SCENE, "--lens", lens, "--pose", POSE])
        .args(["--sensor", sensor, "--photometry", r#"{"noise": false}"#])
        .arg("--out")
        .arg(out)
        .output()
        .expect("scheim-sim runs")
}

fn pixels(path: &Path) -> Vec<u8> {
    image::open(path).expect("a PNG").to_luma8().into_raw()
}

#[test]
fn the_data_sheet_lens_renders_and_its_moving_pupil_moves_the_image() {
    let dir = out_dir("sheet");
    let lens_file = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/lenses/cinegon-1.4-8.2.json"
    );
    let ideal = render(lens_file, SENSOR, &dir.join("ideal.png"));
    assert!(
        ideal.status.success(),
        "{}",
        String::from_utf8_lossy(&ideal.stderr)
    );
    let moving =
        cinegon_with(r#", "entrance_pupil_motion": {"eps1_mm": -5.304, "eps2_mm": 6.474}"#);
    let out = render(&moving, SENSOR, &dir.join("moving.png"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (a, b) = (
        pixels(&dir.join("ideal.png")),
        pixels(&dir.join("moving.png")),
    );
    assert_eq!(a.len(), 656 * 494);
    let changed = a.iter().zip(&b).filter(|(p, q)| p != q).count();
    assert!(changed > 1000, "the moving pupil changed {changed} pixels");
    // A sensor off square in its mount changes the frame too.
    let off = render(
        lens_file,
        r#"{"pixel_pitch_um": 9.9, "width_px": 656, "height_px": 494, "tilt_error_deg": [0.0, 0.0], "roll_error_deg": 2.0}"#,
        &dir.join("rolled.png"),
    );
    assert!(
        off.status.success(),
        "{}",
        String::from_utf8_lossy(&off.stderr)
    );
    let c = pixels(&dir.join("rolled.png"));
    assert!(a.iter().zip(&c).filter(|(p, q)| p != q).count() > 1000);
}

#[test]
fn bad_lens_and_sensor_documents_are_refused_naming_the_field() {
    let dir = out_dir("bad");
    for (lens, sensor, field) in [
        (
            cinegon_with(r#", "radial_distortion": {"k1": "big"}"#),
            SENSOR.to_string(),
            "radial_distortion",
        ),
        (
            cinegon_with(r#", "pupil_magnification": 1.2"#),
            SENSOR.to_string(),
            "data-sheet form",
        ),
        (
            cinegon_with(r#", "entrance_pupil_motion": {"eps1_mm": 1.0}"#),
            SENSOR.to_string(),
            "eps2_mm",
        ),
        (
            cinegon_with(""),
            r#"{"roll_error_deg": 95.0}"#.to_string(),
            "sensor.roll_error_deg",
        ),
        (
            cinegon_with(""),
            r#"{"tilt_error": [1, 0]}"#.to_string(),
            "tilt_error",
        ),
    ] {
        let out = render(&lens, &sensor, &dir.join("x.png"));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "accepted {lens} {sensor}");
        assert!(err.contains(field), "{field} not named: {err}");
        assert!(!dir.join("x.png").exists(), "an image was written");
    }
}
