//! The recording layout: write a sequence against the F/T simulator, read it
//! back with the loader's pairing, offsets, filter and state sanitation.

use std::collections::BTreeMap;
use std::time::Duration;

use drivers::netft::{ForceTorqueSensor, NetFtClient};
use drivers::npy::npy_f32;
use drivers::recording::*;
use drivers::sim::netft::{SimConfig, SimNetFt};

fn tmpdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("rec-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn names_and_time_keys() {
    assert_eq!(stamp_name(1_678_312_345_123), "1678312345_123");
    assert_eq!(stamp_name(5), "0_005");
    assert_eq!(parse_stamp("1678312345_123"), Some(1_678_312_345_123));
    assert_eq!(parse_stamp("0_000"), Some(0));
    assert_eq!(parse_stamp("12a_3"), None);
}

#[test]
fn record_against_the_simulator_and_read_back() {
    // the sensor feels a ramp: sample k = base + k * step
    let sim = SimNetFt::start(SimConfig {
        signal: Box::new(|k| std::array::from_fn(|i| 1.0 + i as f64 + 0.01 * k as f64)),
        ..SimConfig::constant([0.0; 6])
    })
    .unwrap();
    let mut ft = NetFtClient::connect(sim.addr()).unwrap();
    ft.timeout = Duration::from_millis(100);
    let root = tmpdir("sim");
    let stage = root.join("train");
    let offset = ft.read().unwrap();
    let off32: [f32; 6] = std::array::from_fn(|i| offset.wrench[i] as f32);
    let mut w = RecordingWriter::create(&stage, "solid", off32).unwrap();
    assert!(w.dir.ends_with("solid_0"));
    let (wd, ht) = (64u32, 48u32);
    let img: Vec<u8> = (0..wd * ht * 3).map(|i| (i % 251) as u8).collect();
    let sensel = vec![10.0; 105 * 185];
    let pose = CamParams {
        homography: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        rvec: [0.1; 3],
        tvec: [0.2; 3],
        imgpts: [1.0; 8],
        ids: vec![1, 2, 3, 4, 5],
    };
    let mut truth = vec![];
    for k in 0..5u64 {
        let s = ft.read().unwrap();
        truth.push(s.wrench);
        let state: BTreeMap<String, f64> = [
            ("x".to_string(), 0.5),
            ("lift_effort".to_string(), 1e9),
            ("gripper".to_string(), f64::NAN),
        ]
        .into();
        w.write(&FrameRecord {
            bgr: &img,
            width: wd,
            height: ht,
            t_cam_ms: 1_000_000 + k * 40,
            ft: std::array::from_fn(|i| s.wrench[i] as f32),
            t_ft_ms: 1_000_001 + k * 40,
            state: Some(Some(state)),
            sensel: &sensel,
            // no new Sensel frame between iterations 1 and 2: the same time twice
            t_sensel_ms: if k == 2 {
                1_000_040
            } else {
                1_000_000 + k * 40
            },
            cam_params: if k == 3 { None } else { Some(&pose) },
            t_cam_params_ms: 1_000_002 + k * 40,
        })
        .unwrap();
    }
    // an interrupted write leaves a temp file, which readers ignore
    std::fs::write(
        w.dir.join("cam").join(".1000999_000.jpg.part"),
        b"half a jpeg",
    )
    .unwrap();
    let samples = pair_samples(std::slice::from_ref(&root)).unwrap();
    assert_eq!(samples.len(), 5, "the reused Sensel time got a unique name");
    for (k, s) in samples.iter().enumerate() {
        let f = load_ft(&s.ft).unwrap();
        for i in 0..6 {
            let want = truth[k][i] as f32 as f64 - off32[i] as f64;
            assert!(
                (f[i] - want).abs() < 1e-6,
                "frame {k} axis {i}: {} vs {want}",
                f[i]
            );
        }
        let st = load_state(&s.state).unwrap();
        assert_eq!(st[6], 0.5, "x kept");
        assert_eq!(st[0], 0.0, "|v| > 100 zeroed");
        assert_eq!(st[13], 0.0, "NaN zeroed");
        assert_eq!(load_sensel(&s.sensel).unwrap().data[0], 10.0);
        // with a pose (5 ids) or the 4-row placeholder: both pass the loader's filter
        assert!(passes_id_filter(&s.cam_params).unwrap());
        let jpg = image::open(&s.cam).unwrap().to_rgb8();
        assert_eq!(jpg.dimensions(), (wd, ht));
    }
    // the offset equals the first sample
    let off = drivers::npy::read_npy(w.dir.join("ft_calibration.npy")).unwrap();
    assert_eq!(off.shape, vec![6]);
    assert_eq!(off.data[0], off32[0] as f64);
    // a second recording gets the next index
    let w2 = RecordingWriter::create(&stage, "solid", off32).unwrap();
    assert!(w2.dir.ends_with("solid_1"));
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn state_sanitation_and_bad_layouts() {
    let d = tmpdir("state");
    let p = d.join("s.txt");
    std::fs::write(&p, r#"{"lift_effort": 3, "arm_effort": 2.5, "x": Infinity, "theta": -0.25, "z": NaN, "gripper": 50.0}"#).unwrap();
    let s = load_state(&p).unwrap();
    assert_eq!(s[0], 0.0, "integers become 0 as in the reference");
    assert_eq!(s[1], 2.5);
    assert_eq!((s[6], s[7], s[8], s[13]), (0.0, -0.25, 0.0, 50.0));
    std::fs::write(&p, "null").unwrap();
    assert_eq!(load_state(&p).unwrap(), [0.0; 14]);
    std::fs::write(&p, "{broken").unwrap();
    assert!(load_state(&p).unwrap_err().to_string().contains("s.txt"));
    // unequal modality counts are refused with the counts
    let seq = d.join("seq_0");
    for m in MODALITIES {
        std::fs::create_dir_all(seq.join(m)).unwrap();
    }
    std::fs::write(seq.join("ft").join("1_000.npy"), npy_f32(&[0.0; 6], &[6])).unwrap();
    let e = pair_samples(std::slice::from_ref(&d))
        .unwrap_err()
        .to_string();
    assert!(e.contains("different file counts"), "{e}");
    // a name that is not a time stamp is named
    std::fs::write(seq.join("cam").join("frame.jpg"), b"x").unwrap();
    let e = pair_samples(std::slice::from_ref(&d))
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame.jpg"), "{e}");
    // 1-3 detected markers fail the filter
    let few = CamParams {
        homography: [0.0; 9],
        rvec: [0.0; 3],
        tvec: [0.0; 3],
        imgpts: [0.0; 8],
        ids: vec![7, 8],
    };
    let cp = d.join("cp.npz");
    write_atomic(&cp, &cam_params_npz(Some(&few))).unwrap();
    assert!(!passes_id_filter(&cp).unwrap());
    std::fs::remove_dir_all(&d).ok();
}

/// Truncated or lying `.npy` files are refused with what is wrong (not
/// "failed to fill whole buffer"), before anything is allocated for them.
#[test]
fn npy_files_that_lie_about_their_size() {
    use drivers::npy::{FormatError, npy_f64, parse_npy};
    let whole = npy_f64(&[1.0; 6], &[6]);
    assert_eq!(parse_npy(&whole).unwrap().data, vec![1.0; 6]);
    let e = parse_npy(&whole[..whole.len() - 8]).unwrap_err();
    assert!(
        matches!(
            e,
            FormatError::Truncated {
                need: 48,
                present: 40,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(
        e.to_string()
            .contains("needs 48 bytes of data, the file has 40 after its header"),
        "{e}"
    );
    // a header length past the end, a shape past any memory, a deep header
    let mut lying = whole.clone();
    lying[8..10].copy_from_slice(&u16::MAX.to_le_bytes());
    let e = parse_npy(&lying).unwrap_err();
    assert!(e.to_string().contains("header declares 65535 bytes"), "{e}");
    let header = |h: &str| {
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend((h.len() as u16).to_le_bytes());
        b.extend(h.as_bytes());
        b
    };
    let e = parse_npy(&header(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296), }\n",
    ))
    .unwrap_err();
    assert!(matches!(e, FormatError::TooLarge(_)), "{e:?}");
    assert!(
        e.to_string().contains("more elements than memory holds"),
        "{e}"
    );
    let e = parse_npy(&header(&format!("{}\n", "{".repeat(40)))).unwrap_err();
    assert!(matches!(e, FormatError::Header(_)), "{e:?}");
    assert!(e.to_string().contains("nests deeper"), "{e}");
}

/// A writer killed while creating a recording leaves some modality
/// folders unmade (a kill test found it on a loaded machine): repair makes
/// them, and the recording pairs, with no frames.
#[test]
fn repair_completes_a_recording_killed_while_created() {
    let dir = tmpdir("half-made").join("train").join("k_0");
    std::fs::create_dir_all(dir.join("cam")).unwrap();
    std::fs::create_dir_all(dir.join("ft")).unwrap();
    assert_eq!(repair(&dir).unwrap(), Vec::<std::path::PathBuf>::new());
    for m in ["cam", "ft", "sensel", "state", "cam_params"] {
        assert!(dir.join(m).is_dir(), "{m}");
    }
    assert!(pair_samples(std::slice::from_ref(&dir)).unwrap().is_empty());
    std::fs::remove_dir_all(dir.parent().unwrap().parent().unwrap()).ok();
}

/// `kill -9` at many points of a recording in progress: after `repair`,
/// every recording pairs and every file of it reads back. The recorder is
/// this test binary itself, started again with `RECORDING_WRITER`.
#[test]
fn recordings_survive_kill_at_many_points() {
    let (w, h) = (64u32, 48u32);
    if let Ok(stage) = std::env::var("RECORDING_WRITER") {
        let mut rec = RecordingWriter::create(std::path::Path::new(&stage), "k", [0.0; 6]).unwrap();
        let img = vec![77u8; (w * h * 3) as usize];
        let sensel = vec![3.0; 105 * 185];
        for k in 0u64.. {
            let f = FrameRecord {
                bgr: &img,
                width: w,
                height: h,
                t_cam_ms: k * 10,
                ft: [k as f32; 6],
                t_ft_ms: k * 10,
                state: Some(None),
                sensel: &sensel,
                t_sensel_ms: k * 10,
                cam_params: None,
                t_cam_params_ms: k * 10,
            };
            rec.write(&f).unwrap();
        }
        return;
    }
    let stage = tmpdir("kills").join("train");
    // frames on disk so far (a loaded machine starts the writers slowly:
    // more kills then, until there is enough to test)
    let cams = |stage: &std::path::Path| -> usize {
        std::fs::read_dir(stage)
            .map(|d| {
                d.flatten()
                    .filter_map(|e| std::fs::read_dir(e.path().join("cam")).ok())
                    .map(|c| c.count())
                    .sum()
            })
            .unwrap_or(0)
    };
    let mut i = 0u64;
    while i < 24 || (cams(&stage) < 40 && i < 400) {
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "recording::recordings_survive_kill_at_many_points",
                "--nocapture",
            ])
            .env("RECORDING_WRITER", &stage)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // once it has begun (this binary links OpenCV: it can take longer to
        // start than the kill delays), kill it at a varying point: every
        // third time as its recording folder appears (while the modality
        // folders are being made), else while it writes frames
        let made = |stage: &std::path::Path| std::fs::read_dir(stage).map_or(0, |d| d.count());
        let (dirs, frames, t0) = (made(&stage), cams(&stage), std::time::Instant::now());
        let begun = || {
            if i.is_multiple_of(3) {
                made(&stage) > dirs
            } else {
                cams(&stage) > frames
            }
        };
        while !begun() && t0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_micros(200));
        }
        let delay = if i.is_multiple_of(3) {
            0
        } else {
            2 + (i * 13) % 40
        };
        std::thread::sleep(Duration::from_millis(delay));
        child.kill().unwrap();
        child.wait().unwrap();
        i += 1;
    }
    let mut frames = 0;
    for e in std::fs::read_dir(&stage).unwrap() {
        let dir = e.unwrap().path();
        repair(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        for s in pair_samples(std::slice::from_ref(&dir)).unwrap() {
            load_ft(&s.ft).unwrap();
            load_sensel(&s.sensel).unwrap();
            load_state(&s.state).unwrap();
            passes_id_filter(&s.cam_params).unwrap();
            let (_, iw, ih) = drivers::source::read_bgr(&s.cam).unwrap();
            assert_eq!((iw, ih), (w, h));
            frames += 1;
        }
    }
    assert!(
        frames > 24,
        "the kills left {frames} frames: too early to test much"
    );
    std::fs::remove_dir_all(stage.parent().unwrap()).ok();
}
