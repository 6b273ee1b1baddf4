//! Across the crates: a frame recorded against the F/T simulator is read
//! back with the loader's rules, undistorted with the authors' camera
//! calibration, turned into the network's input (BGR in [0, 1]) and run
//! through the fixture network in inference mode.

use std::path::PathBuf;
use std::time::Duration;

use drivers::camera::{CameraCalibration, Undistorter};
use drivers::netft::{ForceTorqueSensor, NetFtClient};
use drivers::recording::{FrameRecord, RecordingWriter, load_ft, pair_samples};
use drivers::sim::netft::{SimConfig, SimNetFt};
use nn::Ctx;
use tensor::{DType, Tensor, UpsampleMode, no_grad};

#[test]
fn record_read_undistort_and_infer() {
    let sim = SimNetFt::start(SimConfig::constant([0.5, -0.2, 4.0, 0.01, 0.02, 0.0])).unwrap();
    let mut ft = NetFtClient::connect(sim.addr()).unwrap();
    ft.timeout = Duration::from_millis(100);
    let root = std::env::temp_dir().join(format!("e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let off = ft.read().unwrap().wrench.map(|v| v as f32);
    let mut w = RecordingWriter::create(&root.join("weak_train"), "e2e", off).unwrap();
    let (wd, ht) = (640u32, 480u32);
    let bgr: Vec<u8> = (0..wd * ht)
        .flat_map(|i| [(i % 200) as u8, (i / 640 % 256) as u8, 90])
        .collect();
    let s = ft.read().unwrap();
    let sensel = vec![0.0; 105 * 185];
    w.write(&FrameRecord {
        bgr: &bgr,
        width: wd,
        height: ht,
        t_cam_ms: 10,
        ft: s.wrench.map(|v| v as f32),
        t_ft_ms: 11,
        state: None,
        sensel: &sensel,
        t_sensel_ms: 12,
        cam_params: None,
        t_cam_params_ms: 13,
    })
    .unwrap();

    let samples = pair_samples(std::slice::from_ref(&root)).unwrap();
    assert_eq!(samples.len(), 1);
    // a constant wrench minus its own first reading is zero
    assert!(
        load_ft(&samples[0].ft)
            .unwrap()
            .iter()
            .all(|v| v.abs() < 1e-6)
    );
    let img = image::open(&samples[0].cam).unwrap().to_rgb8();
    let raw_bgr: Vec<u8> = img.pixels().flat_map(|p| [p[2], p[1], p[0]]).collect();
    let cal_path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/viper-release/calibration/camera_data/uc684/calibration_data.npz");
    let und = Undistorter::new(
        &CameraCalibration::from_npz(cal_path).unwrap(),
        wd as usize,
        ht as usize,
    )
    .apply(&raw_bgr, 3);
    // HWC BGR bytes -> 1 x 3 x H x W in [0, 1], resized bilinearly (align_corners = false) to 64 x 64
    let chw: Vec<f32> = (0..3)
        .flat_map(|c| {
            und.iter()
                .skip(c)
                .step_by(3)
                .map(|&v| v as f32 / 255.0)
                .collect::<Vec<_>>()
        })
        .collect();
    let x = Tensor::from_vec(chw, &[1, 3, ht as usize, wd as usize]).upsample(
        (64, 64),
        UpsampleMode::Bilinear {
            align_corners: false,
        },
    );
    let model = nn::fixtures::fixture_model(DType::F32);
    let out = no_grad(|| model.forward(&x, 1.0, &mut Ctx::eval()));
    assert_eq!(out.seg.shape(), &[1, 9, 64, 64]);
    assert!(
        out.seg
            .to_vec_f64()
            .iter()
            .chain(out.ft.to_vec_f64().iter())
            .all(|v| v.is_finite())
    );
    std::fs::remove_dir_all(&root).ok();
}
