//! `tools calibrate` as a program: the shipped fisheye file reproduced from
//! its 26 views (feature `opencv`), and clear errors for bad input.

use std::path::PathBuf;
use std::process::Command;

fn views() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/viper-release/calibration/camera_data/fisheye")
}

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn calibrate(images: &std::path::Path, pattern: &str, out: &std::path::Path) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args(["calibrate", "--images"])
        .arg(images)
        .args(["--pattern", pattern, "--output"])
        .arg(out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    (o.status.success(), text)
}

#[test]
fn a_malformed_pattern_is_named() {
    let d = tmp("calib_bad_pattern");
    let (ok, text) = calibrate(
        &views().join("calibration_images"),
        "9by6",
        &d.join("c.npz"),
    );
    assert!(!ok);
    assert!(
        text.contains("--pattern \"9by6\"") && text.contains("COLSxROWS"),
        "{text}"
    );
    assert!(!d.join("c.npz").exists());
}

#[cfg(not(feature = "opencv"))]
#[test]
fn without_the_feature_the_command_says_how_to_get_it() {
    let d = tmp("calib_no_feature");
    let (ok, text) = calibrate(&views().join("calibration_images"), "9x6", &d.join("c.npz"));
    assert!(!ok);
    assert!(text.contains("--features opencv"), "{text}");
}

#[cfg(feature = "opencv")]
#[test]
fn reproduces_the_shipped_fisheye_calibration() {
    use drivers::camera::CameraCalibration;
    let d = tmp("calib_fisheye");
    let out = d.join("calibration_data.npz");
    let (ok, text) = calibrate(&views().join("calibration_images"), "9x6", &out);
    assert!(ok, "{text}");
    assert!(
        text.contains("26 views, RMS reprojection error 0.263"),
        "{text}"
    );
    let got = CameraCalibration::from_npz(&out).unwrap();
    let want = CameraCalibration::from_npz(views().join("calibration_data.npz")).unwrap();
    assert!(
        (got.fx - want.fx).abs() < 2e-4 && (got.cy - want.cy).abs() < 2e-4,
        "{got:?}"
    );
    // same members, dtypes and shapes as np.savez wrote them
    let a = drivers::npy::read_npz(&out).unwrap();
    assert_eq!(a.keys().collect::<Vec<_>>(), ["dist", "mtx"]);
    assert_eq!(
        (a["mtx"].shape.clone(), a["dist"].shape.clone()),
        (vec![3, 3], vec![1, 5])
    );
    // calibresult.png as the reference writes it, next to the npz; against the
    // shipped one (our calibration differs from it by 4e-5 px on f): it
    // matches to 0.001 grey levels on average
    assert!(text.contains("calibresult.png"), "{text}");
    let (got, w, h) = drivers::source::read_bgr(&d.join("calibresult.png")).unwrap();
    let (want, ww, wh) = drivers::source::read_bgr(&views().join("calibresult.png")).unwrap();
    assert_eq!((w, h), (ww, wh));
    let mean = got
        .iter()
        .zip(&want)
        .map(|(a, b)| a.abs_diff(*b) as f64)
        .sum::<f64>()
        / got.len() as f64;
    println!("calibresult.png: mean |diff| {mean}");
    assert!(mean < 0.05, "mean |diff| {mean} (measured 0.001)");
}

#[cfg(feature = "opencv")]
#[test]
fn folders_without_boards_are_clear_errors() {
    let d = tmp("calib_no_boards");
    let (ok, text) = calibrate(&d, "9x6", &d.join("c.npz"));
    assert!(!ok && text.contains("no .png or .jpg images"), "{text}");
    // two views of the wrong pattern size: found in 0 of 2
    for name in ["img_118.png", "img_119.png"] {
        std::fs::copy(views().join("calibration_images").join(name), d.join(name)).unwrap();
    }
    let (ok, text) = calibrate(&d, "7x5", &d.join("c.npz"));
    assert!(!ok && text.contains("found in 0 of 2 images"), "{text}");
    std::fs::write(d.join("broken.png"), b"not a png").unwrap();
    let (ok, text) = calibrate(&d, "9x6", &d.join("c.npz"));
    assert!(
        !ok && text.contains("broken.png") && text.contains("not a readable image"),
        "{text}"
    );
    assert!(!d.join("c.npz").exists());
}
