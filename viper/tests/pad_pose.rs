//! Pressure labels from a re-detected board (feature `opencv`), as the
//! reference's loader makes them, against the saved homography: a recording
//! whose saved pose is deliberately 3 cm off gets its labels where the board
//! in the image says the pad is.
#![cfg(feature = "opencv")]

use std::path::PathBuf;

use drivers::board::{Board, pad_homography};
use drivers::recording::{CamParams, FrameRecord, RecordingWriter};
use viper::data::{Dataset, PadPose, Stage};

/// Contact-weighted centroid (col, row) of an `s x s` kPa map.
fn centroid(kpa: &[f32], s: usize) -> (f64, f64) {
    let (mut m, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for (i, &v) in kpa.iter().enumerate() {
        let v = v as f64;
        m += v;
        cx += v * (i % s) as f64;
        cy += v * (i / s) as f64;
    }
    assert!(m > 0.0, "no pressure in the label");
    (cx / m, cy / m)
}

#[test]
fn redetected_labels_follow_the_board_in_the_image() {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("viper-pad-pose");
    let _ = std::fs::remove_dir_all(&root);
    let cal = viper::synth::calibration(640, 480);
    let cal_path = root.join("calibration_data.npz");
    std::fs::create_dir_all(&root).unwrap();
    std::fs::write(&cal_path, cal.to_npz()).unwrap();
    let k = [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0];
    let board = Board::angled_6x2();
    let (rvec, tvec) = ([3.0, 0.1, 0.05], [-0.12, 0.02, 0.25]);
    let img = drivers::vision::render_board_view(&cal, &board, rvec, tvec, 640, 480).unwrap();
    // a square press in the middle of the pad
    let mut sensel = vec![0.0; 105 * 185];
    for r in 40..65 {
        for c in 80..105 {
            sensel[r * 185 + c] = 300.0;
        }
    }
    let wrong_t = [tvec[0] + 0.03, tvec[1], tvec[2]];
    let (h_saved, imgpts) = pad_homography(&k, &board, rvec, wrong_t).unwrap();
    let saved = CamParams {
        homography: h_saved,
        rvec,
        tvec: wrong_t,
        imgpts: [
            imgpts[0].0,
            imgpts[0].1,
            imgpts[1].0,
            imgpts[1].1,
            imgpts[2].0,
            imgpts[2].1,
            imgpts[3].0,
            imgpts[3].1,
        ],
        ids: vec![0, 1, 2, 3, 4, 5],
    };
    let mut w = RecordingWriter::create(&root.join("lab"), "rec", [0.0; 6]).unwrap();
    w.write(&FrameRecord {
        bgr: &img,
        width: 640,
        height: 480,
        t_cam_ms: 1_000,
        ft: [0.0; 6],
        t_ft_ms: 1_000,
        state: None,
        sensel: &sensel,
        t_sensel_ms: 1_000,
        cam_params: Some(&saved),
        t_cam_params_ms: 1_000,
    })
    .unwrap();
    let s = 448;
    let open =
        || Dataset::open("lab", &[root.join("lab")], &cal_path, Stage::Test, s, None).unwrap();
    // where the press centre lands in the undistorted image, scaled to 448
    let at = |t: [f64; 3]| {
        let (h, _) = pad_homography(&k, &board, rvec, t).unwrap();
        let (x, y) = viper::imageops::apply_h(&h, 92.5, 52.5);
        (x * s as f64 / 640.0, y * s as f64 / 480.0)
    };
    let (truth, off) = (at(tvec), at(wrong_t));
    let gap = |a: (f64, f64), b: (f64, f64)| (a.0 - b.0).hypot(a.1 - b.1);
    assert!(gap(truth, off) > 20.0, "the saved pose must be visibly off");

    let saved_label = open().load(0, 0).unwrap();
    let c = centroid(&saved_label.kpa, s);
    assert!(gap(c, off) < 3.0, "saved: centroid {c:?}, expected {off:?}");

    let redetected = open()
        .with_pad_pose(PadPose::Redetect)
        .unwrap()
        .load(0, 0)
        .unwrap();
    assert!(redetected.has_pose);
    let c = centroid(&redetected.kpa, s);
    assert!(
        gap(c, truth) < 4.0,
        "redetected: centroid {c:?}, expected {truth:?}"
    );
}
