//! Pressure labels from a re-detected board (feature `opencv`), as the
//! reference's loader makes them, against the saved homography: a recording
//! whose saved pose is deliberately 3 cm off gets its labels where the board
//! in the image says the pad is; and on the synthetic lab frames, which
//! show the board the pad is mounted on, the two agree.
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
    let img = drivers::board::render_board_view(&cal, &board, rvec, tvec, 640, 480);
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

/// The synthetic lab frames carry the board the pad is mounted on: on each
/// frame (640 x 480, as the real rig's) the board re-detected from the raw
/// image gives a pad homography that lands every pad cell in the image
/// within `MAX_CELL_PX` pixels of where the saved one (the true pose) puts
/// it, and the pressure labels made the two ways agree on at least
/// `MIN_AGREE` of the contact pixels (those either label presses) and
/// `MIN_AGREE_ALL` of all pixels at the network's 224 x 224; no board is
/// found in the wild frames.
///
/// Measured on these 18 frames: 5.1 px at worst (the pad's near edge, up to
/// 0.19 m beyond the markers, where the reference's unrefined marker corners
/// leave a pose bias: sub-pixel corners give 2.1-2.9 px; the drivers' vision
/// tests measure the same on views of the board alone); the labels agree on
/// 85.3 % of the contact pixels (their edges move by a pixel or two at 224)
/// and 99.72 % of all.
#[test]
fn synthetic_lab_frames_redetect_the_saved_pad() {
    const MAX_CELL_PX: f64 = 6.0;
    const MIN_AGREE: f64 = 0.8;
    const MIN_AGREE_ALL: f64 = 0.995;
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("viper-synth-redetect");
    let _ = std::fs::remove_dir_all(&root);
    let opts = viper::synth::SynthOptions {
        width: 640,
        height: 480,
        frames_per_recording: 6,
        recordings: [3, 1, 0, 0],
        seed: 11,
    };
    viper::synth::generate(&root, &opts, &|| {}).unwrap();
    let cal = viper::synth::calibration(640, 480);
    let det = drivers::vision::BoardDetector::new(
        &Board::angled_6x2(),
        &cal,
        drivers::vision::CornerRefinement::Reference,
    )
    .unwrap();
    let lab = [root.join(viper::synth::LAB_TRAIN)];
    let samples = drivers::recording::pair_samples(&lab).unwrap();
    assert_eq!(samples.len(), 18);
    let mut worst: f64 = 0.0;
    for p in &samples {
        let (bgr, w, h) = viper::data::read_bgr(&p.cam).unwrap();
        let (pose, (h_re, _)) = det
            .register(&bgr, w as u32, h as u32)
            .unwrap()
            .unwrap_or_else(|| panic!("{}: no board found", p.cam.display()));
        assert_eq!(pose.markers_used, 6, "{}", p.cam.display());
        let npz = drivers::npy::read_npz(&p.cam_params).unwrap();
        let h_saved: [f64; 9] = std::array::from_fn(|i| npz["homography"].data[i]);
        let mut fw: f64 = 0.0;
        for row in (0..=105).step_by(5) {
            for col in (0..=185).step_by(5) {
                let a = viper::imageops::apply_h(&h_re, col as f64, row as f64);
                let b = viper::imageops::apply_h(&h_saved, col as f64, row as f64);
                if b.0 < 0.0 || b.1 < 0.0 || b.0 > 639.0 || b.1 > 479.0 {
                    continue; // beyond the image
                }
                fw = fw.max((a.0 - b.0).hypot(a.1 - b.1));
            }
        }
        worst = worst.max(fw);
    }
    assert!(worst < MAX_CELL_PX, "worst pad cell {worst:.3} px apart");
    // wild frames, as the real ones, show no board
    for p in drivers::recording::pair_samples(&[root.join(viper::synth::WILD_TRAIN)]).unwrap() {
        let (bgr, w, h) = viper::data::read_bgr(&p.cam).unwrap();
        let found = det.detect(&bgr, w as u32, h as u32).unwrap();
        assert!(
            found.is_none(),
            "{}: a board in a wild frame",
            p.cam.display()
        );
    }

    let cal_path = root.join(viper::synth::CALIBRATION);
    let open = |pose| {
        Dataset::open("lab", &lab, &cal_path, Stage::Test, 224, None)
            .unwrap()
            .with_pad_pose(pose)
            .unwrap()
    };
    let (saved, redetected) = (open(PadPose::Saved), open(PadPose::Redetect));
    let (mut contact, mut agree, mut all, mut same) = (0usize, 0usize, 0usize, 0usize);
    for i in 0..saved.len() {
        let (a, b) = (saved.load(i, 0).unwrap(), redetected.load(i, 0).unwrap());
        assert!(a.has_pose && b.has_pose);
        for (x, y) in a.bins.iter().zip(&b.bins) {
            all += 1;
            same += (x == y) as usize;
            if *x > 0 || *y > 0 {
                contact += 1;
                agree += (x == y) as usize;
            }
        }
    }
    assert!(
        contact > 1000,
        "too few contact pixels ({contact}) to compare"
    );
    let (share, share_all) = (agree as f64 / contact as f64, same as f64 / all as f64);
    eprintln!(
        "worst cell {worst:.3} px; labels agree on {share:.4} of {contact} contact pixels, \
         {share_all:.5} of all"
    );
    assert!(
        share >= MIN_AGREE,
        "labels agree on {share:.4} of {contact} contact pixels"
    );
    assert!(
        share_all >= MIN_AGREE_ALL,
        "labels agree on {share_all:.5} of all pixels"
    );
}
