//! Intrinsics from the authors' calibration files, undistortion against the
//! analytic model, Sensel units and pressure bins.

use std::path::PathBuf;

use drivers::camera::{CameraCalibration, Undistorter};
use drivers::pressure::{BIN_VALUES_KPA, bin_of, cell_force_n, counts_to_kpa};

fn calib(cam: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/viper-release/calibration/camera_data")
        .join(cam)
        .join("calibration_data.npz")
}

#[test]
fn both_calibration_files_parse_to_the_released_values() {
    // the released files' values, digit for digit (a few fisheye values rounded)
    let close = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= 1e-13 * y.abs())
    };
    let u = CameraCalibration::from_npz(calib("uc684")).unwrap();
    assert!(close(
        &[u.fx, u.fy, u.cx, u.cy],
        &[
            347.360511624918,
            348.1418915919132,
            332.31182030160704,
            244.31440154749117
        ]
    ));
    assert!(
        close(
            &u.dist,
            &[
                -0.31871189763716096,
                0.118669107218875,
                -6.858_728_630_953_806e-4,
                1.223_436_082_868_880_3e-4,
                -2.108_026_269_700_824e-2
            ]
        ),
        "{:?}",
        u.dist
    );
    let f = CameraCalibration::from_npz(calib("fisheye")).unwrap();
    assert!(close(
        &[f.fx, f.fy, f.cx, f.cy],
        &[
            202.98509565613534,
            202.77818977245144,
            318.68676216015547,
            235.1930045546657
        ]
    ));
    assert!(
        close(
            &f.dist,
            &[
                -0.35500824692121036,
                0.13427342937533976,
                -8.0528110628573e-4,
                -6.3779373060259e-4,
                -2.368672425424012e-2
            ]
        ),
        "{:?}",
        f.dist
    );
    // a wrong file is an error naming it
    let bad = std::env::temp_dir().join(format!("bad-{}.npz", std::process::id()));
    std::fs::write(&bad, b"nope").unwrap();
    let e = CameraCalibration::from_npz(&bad).unwrap_err().to_string();
    assert!(e.contains("bad-") && e.contains("zip"), "{e}");
    std::fs::remove_file(&bad).ok();
}

#[test]
fn point_model_round_trips() {
    let c = CameraCalibration::from_npz(calib("uc684")).unwrap();
    for (u, v) in [(320.0, 240.0), (100.0, 80.0), (600.0, 420.0), (10.0, 470.0)] {
        let (du, dv) = c.distort_pixel(u, v);
        let (uu, vv) = c.undistort_pixel(du, dv);
        assert!(
            (uu - u).abs() < 1e-6 && (vv - v).abs() < 1e-6,
            "({u}, {v}) -> ({du}, {dv}) -> ({uu}, {vv})"
        );
    }
    // the principal point does not move; barrel distortion pulls corners inwards
    let (pu, pv) = c.distort_pixel(c.cx, c.cy);
    assert!((pu - c.cx).abs() < 1e-12 && (pv - c.cy).abs() < 1e-12);
    let (du, _) = c.distort_pixel(c.cx + 250.0, c.cy);
    assert!(du < c.cx + 250.0);
}

/// A raw image rendered through the forward model from a smooth pattern in
/// ideal coordinates comes back as the pattern after undistortion.
#[test]
fn undistorting_a_rendered_image_recovers_the_pattern() {
    let c = CameraCalibration::from_npz(calib("uc684")).unwrap();
    let (w, h) = (640usize, 480usize);
    let pattern = |u: f64, v: f64| 128.0 + 60.0 * (u / 23.0).sin() + 60.0 * (v / 31.0).cos();
    let mut raw = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let (u, v) = c.undistort_pixel(x as f64, y as f64);
            raw[y * w + x] = pattern(u, v).round() as u8;
        }
    }
    let und = Undistorter::new(&c, w, h).apply(&raw, 1);
    let (mut n, mut worst) = (0, 0f64);
    for y in 40..h - 40 {
        for x in 40..w - 40 {
            let (du, dv) = c.distort_pixel(x as f64, y as f64);
            if du < 1.0 || dv < 1.0 || du > (w - 2) as f64 || dv > (h - 2) as f64 {
                continue;
            }
            worst = worst.max((und[y * w + x] as f64 - pattern(x as f64, y as f64)).abs());
            n += 1;
        }
    }
    assert!(n > 100_000);
    // bilinear sampling of a pattern with ~4 grey levels per pixel of slope, plus rounding
    assert!(worst <= 6.0, "worst error {worst} grey levels");
}

/// Pincushion distortion samples the corners outside the raw image: black.
#[test]
fn samples_outside_the_raw_image_are_black() {
    let c = CameraCalibration {
        fx: 300.0,
        fy: 300.0,
        cx: 320.0,
        cy: 240.0,
        dist: [0.4, 0.0, 0.0, 0.0, 0.0],
    };
    let (du, dv) = c.distort_pixel(0.0, 0.0);
    assert!(du < 0.0 && dv < 0.0);
    let raw = vec![200u8; 640 * 480 * 3];
    let und = Undistorter::new(&c, 640, 480).apply(&raw, 3);
    assert_eq!(&und[..3], &[0, 0, 0]);
    let centre = (240 * 640 + 320) * 3;
    assert_eq!(&und[centre..centre + 3], &[200, 200, 200]);
}

#[test]
fn sensel_units_and_bins() {
    assert!((counts_to_kpa(1.0) - 0.368_663_594_470_046_1).abs() < 1e-12);
    assert_eq!(counts_to_kpa(-5.0), 0.0);
    assert!(
        (cell_force_n(counts_to_kpa(1736.0)) - 1.0).abs() < 1e-12,
        "1736 counts = 1 N on one cell"
    );
    let cases = [
        (0.0, 0),
        (0.49, 0),
        (0.5, 1),
        (0.99, 1),
        (1.0, 2),
        (3.9, 3),
        (4.0, 4),
        (15.9, 5),
        (16.0, 6),
        (32.0, 7),
        (63.9, 7),
        (64.0, 8),
        (1e6, 8),
    ];
    for (kpa, b) in cases {
        assert_eq!(bin_of(kpa), b, "{kpa} kPa");
    }
    assert_eq!(
        BIN_VALUES_KPA,
        [0.0, 0.75, 1.5, 3.0, 6.0, 12.0, 24.0, 48.0, 80.0]
    );
}
