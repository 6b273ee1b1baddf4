//! OpenCV-backed calibration, registration and undistortion parity
//! (`cargo test -p drivers --features opencv`).
#![cfg(feature = "opencv")]

use std::path::PathBuf;

use drivers::camera::CameraCalibration;
use drivers::vision::{calibrate_chessboard, calibration_images};

fn release() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/viper-release/calibration/camera_data")
}

#[test]
fn chessboard_calibration_reproduces_the_shipped_fisheye_file() {
    let images = calibration_images(&release().join("fisheye/calibration_images")).unwrap();
    assert_eq!(images.len(), 26);
    let c = calibrate_chessboard(&images, (9, 6)).unwrap();
    assert_eq!((c.used.len(), c.rejected.len()), (26, 0));
    assert_eq!(c.image_size, (640, 480));
    let want = CameraCalibration::from_npz(release().join("fisheye/calibration_data.npz")).unwrap();
    let got = &c.calibration;
    // The shipped file came from OpenCV 4.5.5; Debian's 4.6 refines corners a
    // hair differently: measured 4e-5 px on f, 1e-6 px on c, 1e-7 on dist.
    for (g, w, name) in [
        (got.fx, want.fx, "fx"),
        (got.fy, want.fy, "fy"),
        (got.cx, want.cx, "cx"),
        (got.cy, want.cy, "cy"),
    ] {
        assert!((g - w).abs() < 2e-4, "{name}: {g} vs shipped {w}");
    }
    for i in 0..5 {
        assert!(
            (got.dist[i] - want.dist[i]).abs() < 1e-6,
            "dist[{i}]: {} vs shipped {}",
            got.dist[i],
            want.dist[i]
        );
    }
    assert!((c.rms - 0.263).abs() < 5e-4, "rms {}", c.rms);
}
