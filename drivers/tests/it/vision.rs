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

/// Our precomputed-map undistortion against `cv::undistort(img, K, dist,
/// None, K)` on the real views. A float map would be off by ±1 grey level; ours emulates OpenCV's 1/32-px fixed point, so it must be identical.
#[test]
fn undistortion_matches_opencv_on_the_real_views() {
    use drivers::camera::Undistorter;
    let dir = release().join("fisheye/calibration_images");
    for cam in ["fisheye", "uc684"] {
        let cal =
            CameraCalibration::from_npz(release().join(cam).join("calibration_data.npz")).unwrap();
        let und = Undistorter::new(&cal, 640, 480);
        for name in ["img_118.png", "img_135.png", "img_171.png"] {
            let (bgr, w, h) = drivers::source::read_bgr(&dir.join(name)).unwrap();
            let ours = und.apply(&bgr, 3);
            let cv = drivers::vision::undistort(&cal, &bgr, w, h, 3).unwrap();
            assert_eq!(ours.len(), cv.len());
            let mut worst = 0i32;
            let mut off = 0usize;
            for (a, b) in ours.iter().zip(&cv) {
                let d = (*a as i32 - *b as i32).abs();
                worst = worst.max(d);
                off += (d > 1) as usize;
            }
            assert_eq!(worst, 0, "{cam} {name}: {off} values beyond ±1");
        }
    }
}

/// Worst distance (px) between where `pts` project with the estimated and
/// with the true pose.
fn reprojection_gap(
    k: &[f64; 9],
    est: ([f64; 3], [f64; 3]),
    truth: ([f64; 3], [f64; 3]),
    pts: &[[f64; 3]],
) -> f64 {
    pts.iter()
        .map(|&p| {
            let a = drivers::board::project(k, est.0, est.1, p).unwrap();
            let b = drivers::board::project(k, truth.0, truth.1, p).unwrap();
            (a.0 - b.0).hypot(a.1 - b.1)
        })
        .fold(0.0, f64::max)
}

/// Rendered poses: the board's face toward the camera (about x by ~180°),
/// 0.22-0.3 m away, tilted and off-centre, the pad's corners in the image.
const POSES: [([f64; 3], [f64; 3]); 3] = [
    ([3.0, 0.1, 0.05], [-0.12, 0.02, 0.25]),
    ([2.8, -0.25, 0.1], [-0.1, 0.05, 0.3]),
    ([-2.9, 0.3, -0.2], [-0.13, 0.0, 0.22]),
];

/// Detection + pose on rendered views. The pad's corners lie up to 0.19 m
/// beyond the markers and 0.09 m off the board plane, so pose noise grows
/// there. Measured over the three poses: with sub-pixel corners the marker
/// corners reproject within 0.18-0.29 px of the truth and the pad's within
/// 0.9-3.0 px; with the reference's unrefined corners (about half a pixel
/// inside each marker) 0.47-0.69 px and 2.7-6.3 px — a bias in the
/// reference's labels. A 0.5 px bound at the pad is not reachable from six
/// markers of ~35 px; it holds at the markers themselves.
#[test]
fn the_board_is_found_at_its_rendered_pose() {
    use drivers::board::{Board, pad_homography};
    use drivers::vision::{BoardDetector, CornerRefinement};
    let cal = CameraCalibration::from_npz(release().join("uc684/calibration_data.npz")).unwrap();
    let board = Board::angled_6x2();
    let k = [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0];
    let marker_pts: Vec<[f64; 3]> = board
        .markers()
        .iter()
        .flat_map(|(_, c)| c.to_vec())
        .collect();
    let pad_pts = board.sensel_corners();
    let sub = BoardDetector::new(&board, &cal, CornerRefinement::Subpixel).unwrap();
    let reference = BoardDetector::new(&board, &cal, CornerRefinement::Reference).unwrap();
    for (rvec, tvec) in POSES {
        let img = drivers::board::render_board_view(&cal, &board, rvec, tvec, 640, 480);
        for (det, marker_tol, pad_tol) in [(&sub, 0.4, 4.0), (&reference, 1.0, 8.0)] {
            let (pose, (_, corners)) = det
                .register(&img, 640, 480)
                .unwrap()
                .unwrap_or_else(|| panic!("no board found at rvec {rvec:?} tvec {tvec:?}"));
            let mut ids = pose.ids.clone();
            ids.sort();
            assert_eq!(ids, [0, 1, 2, 3, 4, 5], "markers at rvec {rvec:?}");
            assert_eq!(pose.markers_used, 6);
            let est = (pose.rvec, pose.tvec);
            let at_markers = reprojection_gap(&k, est, (rvec, tvec), &marker_pts);
            let at_pad = reprojection_gap(&k, est, (rvec, tvec), &pad_pts);
            assert!(
                at_markers < marker_tol && at_pad < pad_tol,
                "rvec {rvec:?}: markers off by {at_markers:.3} px, pad by {at_pad:.3} px"
            );
            // the saved imgpts are the pad corners under the estimated pose
            let (_, want) = pad_homography(&k, &board, est.0, est.1).unwrap();
            assert_eq!(corners, want);
        }
    }
    // nothing to see: no pose, no error
    assert_eq!(
        sub.detect(&vec![255u8; 640 * 480 * 3], 640, 480).unwrap(),
        None
    );
    // a wrong buffer is an error naming the sizes
    let e = sub.detect(&[0u8; 10], 640, 480).unwrap_err().to_string();
    assert!(e.contains("640x480x3"), "{e}");
}

#[test]
fn a_video_file_replays_as_a_camera() {
    use drivers::source::CameraSource;
    use drivers::source::video::VideoCamera;
    use opencv::prelude::*;
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("video-replay");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("clip.avi");
    // ten frames of distinct grey levels, MJPG in AVI (OpenCV's own writer)
    {
        let fourcc = opencv::videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
        let mut w = opencv::videoio::VideoWriter::new(
            path.to_str().unwrap(),
            fourcc,
            10.0,
            opencv::core::Size::new(640, 480),
            true,
        )
        .unwrap();
        assert!(w.is_opened().unwrap());
        for k in 0..10u8 {
            let m = opencv::core::Mat::new_rows_cols_with_default(
                480,
                640,
                opencv::core::CV_8UC3,
                opencv::core::Scalar::all(40.0 + 20.0 * k as f64),
            )
            .unwrap();
            w.write(&m).unwrap();
        }
    }
    let mean = |f: &drivers::source::Frame| {
        f.bgr.iter().map(|&v| v as f64).sum::<f64>() / f.bgr.len() as f64
    };
    let mut once = VideoCamera::open(&path, false).unwrap();
    for k in 0..10 {
        let f = once.grab().unwrap();
        assert_eq!((f.width, f.height), (640, 480));
        let m = mean(&f);
        assert!(
            (m - (40.0 + 20.0 * k as f64)).abs() < 3.0,
            "frame {k}: mean {m}"
        );
    }
    let e = once.grab().unwrap_err().to_string();
    assert!(e.contains("no more frames"), "{e}");
    let mut looped = VideoCamera::open(&path, true).unwrap();
    for _ in 0..10 {
        looped.grab().unwrap();
    }
    assert!(
        (mean(&looped.grab().unwrap()) - 40.0).abs() < 3.0,
        "the loop restarts"
    );
    // not a video / not there: errors naming the file
    std::fs::write(dir.join("junk.avi"), b"RIFF junk").unwrap();
    let e = VideoCamera::open(&dir.join("junk.avi"), false)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("junk.avi"), "{e}");
    let e = VideoCamera::open(&dir.join("none.avi"), false)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("none.avi") && e.contains("no such video file"),
        "{e}"
    );
}

/// The reference's `calibresult.png` is the last view (in name order)
/// undistorted with the alpha = 1 camera matrix and cropped to its ROI:
/// from the shipped calibration we rebuild it bit for bit (508 x 322).
#[test]
fn the_calibration_preview_matches_the_shipped_calibresult() {
    let dir = release().join("fisheye");
    let cal = CameraCalibration::from_npz(dir.join("calibration_data.npz")).unwrap();
    let (want, ww, wh) = drivers::source::read_bgr(&dir.join("calibresult.png")).unwrap();
    let last = calibration_images(&dir.join("calibration_images"))
        .unwrap()
        .pop()
        .unwrap();
    let (got, w, h) = drivers::vision::calibration_preview(&cal, &last).unwrap();
    assert_eq!((w, h), (ww, wh));
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    assert_eq!(worst, 0, "{}", last.display());
}

/// The printed sheet of `Board::reflectance` (which the synthetic lab frames
/// draw without OpenCV) carries OpenCV's own DICT_4X4_1000 markers: each
/// marker cell's centre against `drawMarker`'s image of the same id.
#[test]
fn board_reflectance_draws_opencvs_markers() {
    use drivers::board::Board;
    for board in [Board::angled_6x2(), Board::default_5x3()] {
        for (id, c) in board.markers() {
            let img = drivers::vision::marker_image(id as i32, 6).unwrap();
            // corners TL, TR, BR, BL; rows run from TL towards BL
            let (tl, tr, bl) = (c[0], c[1], c[3]);
            for row in 0..6 {
                for col in 0..6 {
                    let (fx, fy) = ((col as f64 + 0.5) / 6.0, (row as f64 + 0.5) / 6.0);
                    let x = tl[0] + fx * (tr[0] - tl[0]) + fy * (bl[0] - tl[0]);
                    let y = tl[1] + fx * (tr[1] - tl[1]) + fy * (bl[1] - tl[1]);
                    let want = if img[row * 6 + col] > 127 { 1.0 } else { 0.0 };
                    assert_eq!(
                        board.reflectance(x, y),
                        Some(want),
                        "board {board:?}, marker {id}, cell ({row}, {col})"
                    );
                }
            }
        }
        // the black squares, the paper margin, beyond the sheet
        assert_eq!(
            board.reflectance(board.square / 2.0, board.square / 2.0),
            Some(0.0)
        );
        assert_eq!(board.reflectance(-0.004, 0.01), Some(1.0));
        assert_eq!(board.reflectance(-0.02, 0.01), None);
    }
}
