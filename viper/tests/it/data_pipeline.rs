//! The synthetic generator and the recording reader: layout, labels that
//! agree with each other (force = integral of pressure), determinism, the
//! per-sample pipeline, and the image operations against naive loops.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use drivers::npy::{read_npy, read_npz};
use drivers::pressure::{cell_force_n, counts_to_kpa};
use drivers::recording::{load_ft, pair_samples};
use nalgebra::{Rotation3, Vector3};
use tensor::Rng;
use viper::data::{Dataset, Stage};
use viper::imageops::{Jitter, apply_h, resize_bins, resize_planes, warp_perspective};
use viper::synth::{self, SynthOptions};

fn tiny() -> SynthOptions {
    SynthOptions {
        width: 96,
        height: 72,
        frames_per_recording: 12,
        recordings: [2, 2, 1, 1],
        seed: 7,
    }
}

fn root_for(tag: &str) -> PathBuf {
    std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("viper-data-{tag}"))
}

/// One generated set shared by the tests of this file.
fn data() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let r = root_for("shared");
        let _ = std::fs::remove_dir_all(&r);
        synth::generate(&r, &tiny(), &|| {}).unwrap();
        r
    })
}

#[test]
fn layout_pairs_and_domains() {
    let r = data();
    for (folder, n) in [
        (synth::LAB_TRAIN, 24),
        (synth::WILD_TRAIN, 24),
        (synth::LAB_TEST, 12),
        (synth::WILD_TEST, 12),
    ] {
        let s = pair_samples(&[r.join(folder)]).unwrap();
        assert_eq!(s.len(), n, "{folder}");
        let posed = s
            .iter()
            .filter(|p| {
                read_npz(&p.cam_params).unwrap()["homography"]
                    .data
                    .iter()
                    .any(|&v| v != -1.0)
            })
            .count();
        // weak training data carries F/T only
        let expect = if folder == synth::WILD_TRAIN { 0 } else { n };
        assert_eq!(posed, expect, "{folder}: frames with a board pose");
    }
    assert!(r.join(synth::CALIBRATION).is_file());
}

/// The board pose a `cam_params` file saves (board → camera).
fn saved_board_pose(cam_params: &Path) -> (Rotation3<f64>, Vector3<f64>) {
    let npz = read_npz(cam_params).unwrap();
    let v3 = |d: &[f64]| Vector3::new(d[0], d[1], d[2]);
    (
        Rotation3::from_scaled_axis(v3(&npz["rvec"].data)),
        v3(&npz["tvec"].data),
    )
}

#[test]
fn force_is_the_integral_of_pressure_along_the_normal() {
    let r = data();
    let mut pressed = 0;
    for p in pair_samples(&[r.join(synth::LAB_TRAIN)]).unwrap() {
        let ft = load_ft(&p.ft).unwrap();
        let sensel = read_npy(&p.sensel).unwrap();
        let total: f64 = sensel
            .data
            .iter()
            .map(|&c| cell_force_n(counts_to_kpa(c)))
            .sum();
        let pose = read_npz(&p.cam_params).unwrap();
        // the saved pose is the board's; the pad's normal (towards the
        // camera) is a2 x a1 of its column and row axes
        let board = drivers::board::Board::angled_6x2();
        let (rot, t) = saved_board_pose(&p.cam_params);
        let to_cam = |b: [f64; 3]| rot * Vector3::from(b) + t;
        let at = |c: f64, r: f64| Vector3::from(board.sensel_point(c, r));
        let (a1, a2) = (at(1.0, 0.0) - at(0.0, 0.0), at(0.0, 1.0) - at(0.0, 0.0));
        let n = rot * a2.cross(&a1).normalize();
        // the contact force pushes back against the camera-facing normal
        let normal = ft[0] * n.x + ft[1] * n.y + ft[2] * n.z;
        assert!(
            (normal - total).abs() < 0.3,
            "{}: F·n = {normal:.3} N but the pad integrates to {total:.3} N",
            p.ft.display()
        );
        if total > 1.0 {
            pressed += 1;
            // the homography is the board pose's: cell (10, 20) where the
            // pinhole projects the board point under it
            let cal = synth::calibration(96, 72);
            let h: Vec<f64> = pose["homography"].data.clone();
            let (u, v) = apply_h(&h.clone().try_into().unwrap(), 10.0, 20.0);
            let x = to_cam(board.sensel_point(10.0, 20.0));
            assert!(
                (u - (cal.fx * x[0] / x[2] + cal.cx)).abs() < 1e-6,
                "{u} {x:?} {h:?}"
            );
            assert!((v - (cal.fy * x[1] / x[2] + cal.cy)).abs() < 1e-6);
        }
    }
    assert!(pressed >= 4, "only {pressed} pressed frames");
}

#[test]
fn same_seed_same_files() {
    let a = data();
    let b = root_for("again");
    let _ = std::fs::remove_dir_all(&b);
    synth::generate(&b, &tiny(), &|| {}).unwrap();
    let pa = pair_samples(&[a.join(synth::WILD_TEST)]).unwrap();
    let pb = pair_samples(&[b.join(synth::WILD_TEST)]).unwrap();
    for (x, y) in pa.iter().zip(&pb).step_by(5) {
        for (f, g) in [(&x.cam, &y.cam), (&x.ft, &y.ft), (&x.sensel, &y.sensel)] {
            assert_eq!(std::fs::read(f).unwrap(), std::fs::read(g).unwrap());
        }
    }
    // a non-empty folder is refused, not mixed into
    let e = synth::generate(&b, &tiny(), &|| {}).unwrap_err();
    assert!(format!("{e:#}").contains("not empty"), "{e:#}");
    std::fs::remove_dir_all(&b).unwrap();
}

#[test]
fn reader_pipeline_gives_consistent_samples() {
    let r = data();
    let cal = r.join(synth::CALIBRATION);
    let ds = Dataset::open("t", &[r.join(synth::LAB_TEST)], &cal, Stage::Test, 64, None).unwrap();
    let mut contact = 0;
    for i in 0..ds.len() {
        let s = ds.load(i, 0).unwrap();
        assert_eq!(s.image.len(), 3 * 64 * 64);
        assert_eq!(s.bins.len(), 64 * 64);
        assert!(s.has_pose);
        assert!(s.image.iter().all(|v| (0.0..=1.0).contains(v)));
        // the bin map and the kPa map tell the same story
        let maxk = s.kpa.iter().fold(0f32, |a, &v| a.max(v));
        let maxb = *s.bins.iter().max().unwrap();
        if maxk >= 2.0 {
            assert!(maxb >= 2, "{maxk} kPa but bins up to {maxb}");
        }
        if maxk == 0.0 {
            assert_eq!(maxb, 0);
        }
        let fz = (s.ft[0].powi(2) + s.ft[1].powi(2) + s.ft[2].powi(2)).sqrt();
        if maxk > 4.0 {
            contact += 1;
            assert!(fz > 0.5, "pressure {maxk} kPa but |F| = {fz} N");
        }
        if maxk == 0.0 {
            assert!(fz < 0.5, "no pressure but |F| = {fz} N");
        }
    }
    assert!(contact > 0);
    // weak training frames: no pose, zero pressure
    let w = Dataset::open(
        "w",
        &[r.join(synth::WILD_TRAIN)],
        &cal,
        Stage::Train,
        32,
        Some(Jitter::reference()),
    )
    .unwrap();
    let s = w.load(0, 1).unwrap();
    assert!(!s.has_pose && s.bins.iter().all(|&b| b == 0));
    // jitter is seeded: same seed, same image; other seed, other image
    assert_eq!(w.load(0, 1).unwrap().image, s.image);
    assert_ne!(w.load(0, 2).unwrap().image, s.image);
}

#[test]
fn bad_inputs_name_the_file() {
    let r = root_for("bad");
    let _ = std::fs::remove_dir_all(&r);
    let o = SynthOptions {
        recordings: [1, 0, 0, 0],
        frames_per_recording: 3,
        ..tiny()
    };
    synth::generate(&r, &o, &|| {}).unwrap();
    let cal = r.join(synth::CALIBRATION);
    let folder = r.join(synth::LAB_TRAIN);
    let open = || {
        Dataset::open(
            "t",
            std::slice::from_ref(&folder),
            &cal,
            Stage::Test,
            32,
            None,
        )
    };
    // missing folder
    let e = Dataset::open("t", &[r.join("nope")], &cal, Stage::Test, 32, None)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("does not exist"), "{e:#}");
    let ps = pair_samples(std::slice::from_ref(&folder)).unwrap();
    // a frame of another size than its recording's
    let whole = std::fs::read(&ps[0].cam).unwrap();
    let other = image::RgbImage::new(40, 30);
    let mut b = std::io::Cursor::new(Vec::new());
    other.write_to(&mut b, image::ImageFormat::Jpeg).unwrap();
    std::fs::write(&ps[0].cam, b.into_inner()).unwrap();
    let ds = open().unwrap();
    ds.load(2, 0).unwrap();
    let e = ds.load(0, 0).unwrap_err();
    assert!(format!("{e:#}").contains("the image is 40x30"), "{e:#}");
    // a JPEG cut to a third: the decoder would fill the rest with grey
    std::fs::write(&ps[0].cam, &whole[..whole.len() / 3]).unwrap();
    let e = open().unwrap().load(0, 0).unwrap_err();
    assert!(format!("{e:#}").contains("truncated JPEG"), "{e:#}");
    // corrupt JPEG
    std::fs::write(&ps[0].cam, b"\xff\xd8\xff\xe0 not really").unwrap();
    let e = open().unwrap().load(0, 0).unwrap_err();
    let m = format!("{e:#}");
    assert!(
        m.contains(&ps[0].cam.display().to_string()) && m.contains("image"),
        "{m}"
    );
    // wrong Sensel shape
    std::fs::write(&ps[1].sensel, drivers::npy::npy_f64(&[0.0; 12], &[3, 4])).unwrap();
    let e = open().unwrap().load(1, 0).unwrap_err();
    let m = format!("{e:#}");
    assert!(
        m.contains(&ps[1].sensel.display().to_string()) && m.contains("105, 185"),
        "{m}"
    );
    // skipping counts what it drops
    let ds = open().unwrap();
    let skipped = std::sync::Mutex::new(Vec::new());
    let got = viper::data::load_many(&ds, &[(0, 0), (1, 0), (2, 0)], true, &skipped).unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(skipped.lock().unwrap().len(), 2);
    assert!(viper::data::load_many(&ds, &[(0, 0)], false, &skipped).is_err());
    // a missing modality file breaks the pairing, named
    std::fs::remove_file(&ps[2].ft).unwrap();
    let e = open().err().unwrap();
    assert!(format!("{e:#}").contains("different file counts"), "{e:#}");
    std::fs::remove_dir_all(&r).unwrap();
}

fn naive_bilinear(src: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    let mut out = vec![0f32; oh * ow];
    for y in 0..oh {
        for x in 0..ow {
            let sy = ((y as f64 + 0.5) * h as f64 / oh as f64 - 0.5).max(0.0);
            let sx = ((x as f64 + 0.5) * w as f64 / ow as f64 - 0.5).max(0.0);
            let at = |yy: f64, xx: f64| {
                src[(yy as usize).min(h - 1) * w + (xx as usize).min(w - 1)] as f64
            };
            let (y0, x0) = (sy.floor(), sx.floor());
            let (fy, fx) = (sy - y0, sx - x0);
            out[y * ow + x] = ((1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x0 + 1.0))
                + fy * ((1.0 - fx) * at(y0 + 1.0, x0) + fx * at(y0 + 1.0, x0 + 1.0)))
                as f32;
        }
    }
    out
}

#[test]
fn resize_matches_a_naive_loop_and_rounds_bins() {
    let mut rng = Rng::new(1);
    for &(h, w, oh, ow) in &[(7, 9, 4, 5), (5, 5, 11, 13), (48, 64, 32, 32), (1, 3, 2, 6)] {
        let src: Vec<f32> = (0..h * w).map(|_| rng.uniform() as f32).collect();
        let a = resize_planes(&src, 1, h, w, oh, ow);
        let b = naive_bilinear(&src, h, w, oh, ow);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5);
        }
    }
    // a 0 | 8 edge halved: the middle samples interpolate to 4 (an intermediate bin)
    let bins = [0u8, 0, 8, 8];
    assert_eq!(resize_bins(&bins, 1, 4, 1, 2), vec![0, 8]);
    let up = resize_bins(&bins, 1, 4, 1, 8);
    assert_eq!(up, vec![0, 0, 0, 2, 6, 8, 8, 8]);
}

#[test]
fn warp_moves_pixels_where_the_homography_says() {
    // a translation by (+3, +2) and a scale by 2
    let (sh, sw) = (6, 8);
    let src: Vec<f32> = (0..sh * sw).map(|i| i as f32).collect();
    let h = [2.0, 0.0, 3.0, 0.0, 2.0, 2.0, 0.0, 0.0, 1.0];
    let out = warp_perspective(&src, sh, sw, &h, 16, 20).unwrap();
    for y in 0..16 {
        for x in 0..20 {
            let (sx, sy) = ((x as f64 - 3.0) / 2.0, (y as f64 - 2.0) / 2.0);
            let v = out[y * 20 + x];
            if sx >= 0.0 && sy >= 0.0 && sx <= (sw - 1) as f64 && sy <= (sh - 1) as f64 {
                // bilinear of a linear ramp is exact
                let want = sy * sw as f64 + sx;
                assert!((v as f64 - want).abs() < 1e-4, "({x},{y}): {v} vs {want}");
            } else if sx < -1.0 || sy < -1.0 || sx > sw as f64 || sy > sh as f64 {
                assert_eq!(v, 0.0, "({x},{y}) is outside");
            }
        }
    }
    assert!(warp_perspective(&src, sh, sw, &[0.0; 9], 4, 4).is_none());
}

#[test]
fn jitter_identity_and_ranges() {
    let mut rng = Rng::new(5);
    let img: Vec<f32> = (0..3 * 16).map(|_| rng.uniform() as f32).collect();
    let none = Jitter {
        brightness: 0.0,
        contrast: 0.0,
        saturation: 0.0,
        hue: 0.0,
    };
    let mut a = img.clone();
    none.apply(&mut a, &mut Rng::new(9));
    for (x, y) in a.iter().zip(&img) {
        assert!((x - y).abs() < 1e-5);
    }
    // brightness alone scales (clamped)
    let b = Jitter {
        brightness: 0.5,
        ..none
    };
    let mut c = img.clone();
    b.apply(&mut c, &mut Rng::new(3));
    let ratio = c[0] / img[0];
    assert!((0.5..=1.5).contains(&ratio));
    for (x, y) in c.iter().zip(&img) {
        assert!((x - (y * ratio).min(1.0)).abs() < 1e-5);
    }
    let mut d = img.clone();
    Jitter::reference().apply(&mut d, &mut Rng::new(4));
    assert!(d.iter().all(|v| (0.0..=1.0).contains(v)));
}

#[test]
fn vfts_input_is_the_bottom_crop_left_of_centre() {
    use viper::data::vfts_input;
    // a frame already at the resized size (366 x 275: 640 x 480 with its
    // short side at 275) is cropped, not resampled: rows 51.., columns 59..
    let (w, h) = (366, 275);
    let px = |x: usize, y: usize| [(x % 251) as u8, (y % 241) as u8, ((x + 2 * y) % 239) as u8];
    let bgr: Vec<u8> = (0..w * h).flat_map(|k| px(k % w, k / w)).collect();
    let got = vfts_input(&bgr, w, h, 224);
    assert_eq!(got.len(), 3 * 224 * 224);
    for c in 0..3 {
        for y in 0..224 {
            for x in 0..224 {
                let want = px(59 + x, 51 + y)[c] as f32 / 255.0;
                assert_eq!(
                    got[(c * 224 + y) * 224 + x],
                    want,
                    "channel {c} at {x}, {y}"
                );
            }
        }
    }
    // from 640 x 480 the crop keeps the frame's bottom rows: a frame dark
    // above row 400 and bright below gives a crop bright in its last rows
    let (w, h) = (640, 480);
    let bgr: Vec<u8> = (0..w * h)
        .flat_map(|k| [if k / w >= 400 { 255u8 } else { 0 }; 3])
        .collect();
    let got = vfts_input(&bgr, w, h, 224);
    let row_mean = |y: usize| got[y * 224..(y + 1) * 224].iter().sum::<f32>() / 224.0;
    // 400 of 480 rows is row 229 of 275, row 178 of the crop
    assert_eq!(row_mean(223), 1.0);
    assert_eq!(row_mean(180), 1.0);
    assert_eq!(row_mean(176), 0.0);
    assert_eq!(row_mean(0), 0.0);
}

#[test]
fn a_last_batch_of_one_sample_is_skipped() {
    use std::sync::Arc;
    use viper::data::{BatchStream, Split};
    let d = data();
    let ds = Dataset::open(
        "train",
        &[d.join(synth::LAB_TRAIN)],
        &d.join(synth::CALIBRATION),
        Stage::Train,
        32,
        None,
    )
    .unwrap();
    let n = ds.len();
    assert!(n > 3);
    // batches of n - 1 leave one sample over each pass: BatchNorm cannot
    // train on it, so the stream goes on with the next shuffle
    let split = Split {
        rank: 0,
        ranks: 1,
        accumulate: 1,
    };
    let stream = BatchStream::new(Arc::new(ds), n - 1, 5, false, split);
    for _ in 0..4 {
        let step = stream.next_step().unwrap();
        let sizes: Vec<usize> = step.pieces.iter().flatten().map(|b| b.len()).collect();
        assert_eq!(sizes, [n - 1]);
    }
}

/// Lab frames show the ChArUco board where its saved pose puts it: the
/// centres of its black squares are dark and the white paper beside them
/// bright in the raw (distorted) image (OpenCV's detection on such frames
/// is tested in `pad_pose`, feature `opencv`).
#[test]
fn lab_frames_show_the_board_at_its_saved_pose() {
    let root = root_for("board");
    let _ = std::fs::remove_dir_all(&root);
    let opts = SynthOptions {
        width: 320,
        height: 240,
        frames_per_recording: 2,
        recordings: [3, 0, 0, 0],
        seed: 5,
    };
    synth::generate(&root, &opts, &|| {}).unwrap();
    let cal = synth::calibration(320, 240);
    let board = drivers::board::Board::angled_6x2();
    let s = board.square;
    for p in pair_samples(&[root.join(synth::LAB_TRAIN)]).unwrap() {
        let (rot, t) = saved_board_pose(&p.cam_params);
        let (bgr, w, _) = viper::data::read_bgr(&p.cam).unwrap();
        // grey level in the raw image at board point (x, y)
        let grey = |x: f64, y: f64| {
            let c = rot * Vector3::new(x, y, 0.0) + t;
            let (u, v) =
                cal.distort_pixel(cal.fx * c.x / c.z + cal.cx, cal.fy * c.y / c.z + cal.cy);
            let i = (v.round() as usize * w + u.round() as usize) * 3;
            bgr[i..i + 3].iter().map(|&b| b as f64).sum::<f64>() / 3.0
        };
        let black: Vec<f64> = (0..board.squares_y)
            .flat_map(|y| (0..board.squares_x).map(move |x| (x, y)))
            .filter(|(x, y)| x % 2 == y % 2)
            .map(|(x, y)| grey((x as f64 + 0.5) * s, (y as f64 + 0.5) * s))
            .collect();
        // the paper along the board's edge next to the pad
        let edge = board.squares_y as f64 * s + drivers::board::PAPER_MARGIN / 2.0;
        let paper: Vec<f64> = (0..board.squares_x)
            .map(|x| grey((x as f64 + 0.5) * s, edge))
            .collect();
        let darkest_paper = paper.iter().copied().fold(f64::MAX, f64::min);
        let lightest_black = black.iter().copied().fold(0.0, f64::max);
        assert!(
            darkest_paper - lightest_black > 80.0,
            "{}: black squares up to {lightest_black:.0}, paper from {darkest_paper:.0}",
            p.cam.display()
        );
    }
}
