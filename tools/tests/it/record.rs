//! `tools record` against the simulators: the layout the loader reads, with
//! robot state and offset; a kill -9 mid-run leaves complete frames, and
//! `tools dataset repair` trims the frame in flight.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use drivers::recording::{load_ft, load_state, pair_samples};
use drivers::sim::netft::{SimConfig, SimNetFt};

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("tools-rec-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The simulated robot and a desktop link to it with a fresh status.
fn robot_link() -> (
    drivers::stretch_link::PubSubClient,
    drivers::sim::stretch::SimStretchServer,
) {
    let mut link =
        drivers::stretch_link::PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200))
            .unwrap();
    let robot = drivers::sim::stretch::SimStretchServer::start(
        link.cmd_endpoint(),
        "tcp://127.0.0.1:0",
        Duration::from_millis(20),
    )
    .unwrap();
    link.connect_status(&robot.status_endpoint).unwrap();
    link.wait_status(Duration::from_secs(5)).unwrap();
    (link, robot)
}

#[test]
fn records_against_the_simulators() {
    let ftsim = SimNetFt::start_on(
        "127.0.0.1:0".parse().unwrap(),
        SimConfig::constant([1.0, -2.0, 3.0, 0.1, 0.2, 0.3]),
    )
    .unwrap();
    let mut ft = drivers::netft::NetFtClient::connect(ftsim.addr()).unwrap();
    let (link, _robot) = robot_link();
    let status = || -> anyhow::Result<drivers::stretch::PosDict> { Ok(link.status()?) };
    let mut cam = drivers::source::SyntheticCamera::new(64, 48);
    let mut pad = drivers::source::NoSensel;
    let mut rec = tools::record::Recorder {
        camera: &mut cam,
        ft: &mut ft,
        robot: Some(&status),
        level: None,
        sensel: &mut pad,
        registration: None,
    };
    let out = tmp("lib");
    let dir = tools::record::record(&mut rec, &out, "seq", 6, 100.0, &|_| {}).unwrap();
    assert_eq!(dir, out.join("seq_0"));
    let s = pair_samples(std::slice::from_ref(&out)).unwrap();
    assert_eq!(s.len(), 6);
    for p in &s {
        // the offset is the first reading: a constant wrench reads as zero
        let f = load_ft(&p.ft).unwrap();
        assert!(f.iter().all(|v| v.abs() < 1e-5), "{f:?}");
        let st = load_state(&p.state).unwrap();
        assert_eq!(st[13], 55.0, "gripper position from the robot: {st:?}");
        assert!((st[8] - 0.75).abs() < 1e-9, "lift: {st:?}");
    }
}

fn count(d: &Path) -> usize {
    // finished images only (not the temp file of one being written)
    std::fs::read_dir(d)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
                .count()
        })
        .unwrap_or(0)
}

#[test]
fn a_killed_recording_is_readable_after_repair() {
    let ftsim = SimNetFt::start_on(
        "127.0.0.1:0".parse().unwrap(),
        SimConfig::constant([0.0, 0.0, 5.0, 0.0, 0.0, 0.0]),
    )
    .unwrap();
    let out = tmp("kill");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args([
            "record",
            "--out",
            out.to_str().unwrap(),
            "--folder",
            "k",
            "--netft",
            &ftsim.addr().to_string(),
            "--rate",
            "200",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let cam = out.join("k_0").join("cam");
    let t0 = Instant::now();
    while count(&cam) < 8 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "recording did not start"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let rec = out.join("k_0");
    let o = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args(["dataset", "repair", rec.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = pair_samples(std::slice::from_ref(&out)).unwrap();
    assert!(s.len() >= 8);
    let cal = out.join("calibration_data.npz");
    let k = drivers::camera::CameraCalibration {
        fx: 300.0,
        fy: 300.0,
        cx: 160.0,
        cy: 120.0,
        dist: [0.0; 5],
    };
    std::fs::write(&cal, k.to_npz()).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args(["dataset", "check", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn repair_trims_the_frame_in_flight_only() {
    let ftsim = SimNetFt::start_on(
        "127.0.0.1:0".parse().unwrap(),
        SimConfig::constant([0.0, 0.0, 5.0, 0.0, 0.0, 0.0]),
    )
    .unwrap();
    let mut ft = drivers::netft::NetFtClient::connect(ftsim.addr()).unwrap();
    let mut cam = drivers::source::SyntheticCamera::new(32, 24);
    let mut pad = drivers::source::NoSensel;
    let mut rec = tools::record::Recorder {
        camera: &mut cam,
        ft: &mut ft,
        robot: None,
        level: None,
        sensel: &mut pad,
        registration: None,
    };
    let out = tmp("trim");
    let dir = tools::record::record(&mut rec, &out, "t", 3, 1000.0, &|_| {}).unwrap();
    // what a kill between the F/T file and the image leaves
    std::fs::write(
        dir.join("ft/9999999999_999.npy"),
        drivers::npy::npy_f32(&[0.0; 6], &[6]),
    )
    .unwrap();
    std::fs::write(dir.join("state/9999999999_999.txt"), "null").unwrap();
    std::fs::write(dir.join("cam/.9999999999_999.jpg.tmp42"), b"half").unwrap();
    let e = pair_samples(std::slice::from_ref(&out)).unwrap_err();
    assert!(e.to_string().contains("tools dataset repair"), "{e}");
    let removed = drivers::recording::repair(&dir).unwrap();
    assert_eq!(removed.len(), 3, "{removed:?}");
    assert_eq!(pair_samples(std::slice::from_ref(&out)).unwrap().len(), 3);
    // a folder missing a whole modality file is not "in flight": refused
    let s = pair_samples(std::slice::from_ref(&out)).unwrap();
    std::fs::remove_file(&s[0].sensel).unwrap();
    assert!(drivers::recording::repair(&dir).is_err());
}

/// With a calibration (feature `opencv`), every frame's board pose and pad
/// homography are saved as the capture tool saves them.
#[cfg(feature = "opencv")]
#[test]
fn recording_registers_the_board_in_every_frame() {
    use drivers::board::{Board, pad_homography};
    let cal_path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/viper-release/calibration/camera_data/uc684/calibration_data.npz");
    let cal = drivers::camera::CameraCalibration::from_npz(&cal_path).unwrap();
    let board = Board::angled_6x2();
    let (rvec, tvec) = ([2.8, -0.25, 0.1], [-0.1, 0.05, 0.3]);
    let view = drivers::board::render_board_view(&cal, &board, rvec, tvec, 640, 480);
    let cams = tmp("board-cam");
    std::fs::create_dir_all(&cams).unwrap();
    let rgb: Vec<u8> = view
        .chunks_exact(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    image::RgbImage::from_raw(640, 480, rgb)
        .unwrap()
        .save(cams.join("0001.png"))
        .unwrap();
    let ftsim = SimNetFt::start_on(
        "127.0.0.1:0".parse().unwrap(),
        SimConfig::constant([0.0, 0.0, 5.0, 0.0, 0.0, 0.0]),
    )
    .unwrap();
    let out = tmp("board-rec");
    let o = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args(["record", "--out"])
        .arg(&out)
        .arg("--camera")
        .arg(&cams)
        .args([
            "--netft",
            &ftsim.addr().to_string(),
            "--frames",
            "3",
            "--calibration",
        ])
        .arg(&cal_path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = pair_samples(std::slice::from_ref(&out)).unwrap();
    assert_eq!(s.len(), 3);
    let k = [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0];
    let (_, want) = pad_homography(&k, &board, rvec, tvec).unwrap();
    for p in &s {
        assert!(drivers::recording::passes_id_filter(&p.cam_params).unwrap());
        let a = drivers::npy::read_npz(&p.cam_params).unwrap();
        let imgpts = &a["imgpts"].data;
        for (i, w) in want.iter().enumerate() {
            let d = (imgpts[2 * i] - w.0).hypot(imgpts[2 * i + 1] - w.1);
            // the reference's unrefined corners: a few px at the pad corners
            assert!(d < 8.0, "pad corner {i} off by {d} px");
        }
        let mut ids: Vec<f64> = a["ids"].data.clone();
        ids.sort_by(f64::total_cmp);
        assert_eq!(ids, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }
}

/// A camera that stops after some frames: the recording ends with an error
/// that names the camera, and what was recorded reads back whole.
#[test]
fn a_camera_that_stops_leaves_a_readable_recording() {
    struct Stops(drivers::source::SyntheticCamera, u32);
    impl drivers::source::CameraSource for Stops {
        fn grab(&mut self) -> Result<drivers::source::Frame, drivers::source::SourceError> {
            if self.1 == 0 {
                return Err(drivers::source::SourceError::Device {
                    device: "/dev/video0".into(),
                    msg: "no frame within 2 s (unplugged?)".into(),
                });
            }
            self.1 -= 1;
            self.0.grab()
        }
    }
    let ftsim = SimNetFt::start(SimConfig::constant([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])).unwrap();
    let mut ft = drivers::netft::NetFtClient::connect(ftsim.addr()).unwrap();
    let mut cam = Stops(drivers::source::SyntheticCamera::new(64, 48), 5);
    let mut pad = drivers::source::NoSensel;
    let mut rec = tools::record::Recorder {
        camera: &mut cam,
        ft: &mut ft,
        robot: None,
        level: None,
        sensel: &mut pad,
        registration: None,
    };
    let out = tmp("stops");
    let e = tools::record::record(&mut rec, &out, "seq", 0, 200.0, &|_| {}).unwrap_err();
    assert!(format!("{e:#}").contains("/dev/video0"), "{e:#}");
    let s = pair_samples(std::slice::from_ref(&out)).unwrap();
    assert_eq!(s.len(), 5);
    for p in &s {
        load_ft(&p.ft).unwrap();
        drivers::source::read_bgr(&p.cam).unwrap();
    }
}

/// A disk that fills during a recording (a 3 MB tmpfs, mounted in a
/// private mount namespace by `unshare`): `tools record` stops with an
/// error that says so, and after `dataset repair` every frame reads back.
#[test]
fn a_full_disk_leaves_a_readable_recording() {
    let ftsim = SimNetFt::start(SimConfig::constant([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])).unwrap();
    let work = tmp("full");
    let (disk, copy) = (work.join("disk"), work.join("copy"));
    std::fs::create_dir_all(&disk).unwrap();
    let tools = env!("CARGO_BIN_EXE_tools");
    // the mount lives only as long as the namespace: repair and copy out
    // inside it
    let script = format!(
        "mount -t tmpfs -o size=3m none '{d}' || exit 90\n\
         '{tools}' record --out '{d}' --folder f --netft {addr} --rate 500 --camera synthetic 2> '{w}/err'\n\
         echo $? > '{w}/rc'\n\
         '{tools}' dataset repair '{d}/f_0' > '{w}/repair' 2>&1 || exit 91\n\
         cp -r '{d}/f_0' '{c}'\n",
        d = disk.display(),
        w = work.display(),
        c = copy.display(),
        addr = ftsim.addr()
    );
    let o = Command::new("unshare")
        .args(["-rm", "sh", "-c", &script])
        .output()
        .expect("unshare (util-linux) runs");
    let read = |f: &str| std::fs::read_to_string(work.join(f)).unwrap_or_default();
    assert!(
        o.status.success(),
        "the namespace script failed ({:?}): {} {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr),
        read("repair")
    );
    let err = read("err");
    assert_ne!(read("rc").trim(), "0", "the recording stopped: {err}");
    assert!(err.contains("No space left"), "{err}");
    let samples = pair_samples(std::slice::from_ref(&copy)).unwrap();
    assert!(
        samples.len() >= 5,
        "{} frames before the disk filled",
        samples.len()
    );
    for p in samples {
        load_ft(&p.ft).unwrap();
        load_state(&p.state).unwrap();
        drivers::recording::load_sensel(&p.sensel).unwrap();
        drivers::source::read_bgr(&p.cam).unwrap();
    }
    std::fs::remove_dir_all(&work).ok();
}

/// The offset is taken after levelling, and not at all when the robot
/// cannot level or the sensor does not answer: then nothing is written.
#[test]
fn the_offset_waits_for_a_level_gripper_and_a_sensor_that_answers() {
    let ftsim = SimNetFt::start(SimConfig::constant([1.0, -2.0, 3.0, 0.1, 0.2, 0.3])).unwrap();
    let mut ft = drivers::netft::NetFtClient::connect(ftsim.addr()).unwrap();
    let (link, robot) = robot_link();
    let link = std::cell::RefCell::new(link);
    let status = || -> anyhow::Result<drivers::stretch::PosDict> { Ok(link.borrow().status()?) };
    let level = || -> anyhow::Result<()> { Ok(link.borrow_mut().level(0.1, 0.5).map(|_| ())?) };
    let mut cam = drivers::source::SyntheticCamera::new(64, 48);
    let mut pad = drivers::source::NoSensel;
    // a stuck wrist: refused, nothing written
    robot.faults.lock().unwrap().stuck_roll = Some(0.5);
    let out = tmp("level");
    let mut rec = tools::record::Recorder {
        camera: &mut cam,
        ft: &mut ft,
        robot: Some(&status),
        level: Some(&level),
        sensel: &mut pad,
        registration: None,
    };
    let e = format!(
        "{:#}",
        tools::record::record(&mut rec, &out, "seq", 3, 100.0, &|_| {}).unwrap_err()
    );
    assert!(
        e.contains("cannot level the gripper before taking the F/T offset; not recording")
            && e.contains("roll is 0.500 rad (limit 0.1)"),
        "{e}"
    );
    assert!(!out.join("seq_0").exists(), "a recording was started");
    // free again: levelled first, so every frame shows wrist and gripper at zero
    robot.faults.lock().unwrap().stuck_roll = None;
    let dir = tools::record::record(&mut rec, &out, "seq", 3, 100.0, &|_| {}).unwrap();
    let s = pair_samples(std::slice::from_ref(&dir)).unwrap();
    assert_eq!(s.len(), 3);
    for p in &s {
        let st = load_state(&p.state).unwrap();
        assert!(
            st[13].abs() <= 0.5 && st[10].abs() <= 0.1,
            "not level: {st:?}"
        );
    }
    // a box without its transducer reads zeros: refused
    let zeros = SimNetFt::start(SimConfig::constant([0.0; 6])).unwrap();
    let mut ft0 = drivers::netft::NetFtClient::connect(zeros.addr()).unwrap();
    let mut rec = tools::record::Recorder {
        camera: &mut cam,
        ft: &mut ft0,
        robot: None,
        level: None,
        sensel: &mut pad,
        registration: None,
    };
    let out0 = tmp("no-transducer");
    let e = format!(
        "{:#}",
        tools::record::record(&mut rec, &out0, "seq", 3, 100.0, &|_| {}).unwrap_err()
    );
    assert!(
        e.contains("no transducer answers behind the box; not recording"),
        "{e}"
    );
    assert!(!out0.join("seq_0").exists());
    // no box at all: the command line says so
    let silent = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args([
            "record",
            "--out",
            tmp("no-box").to_str().unwrap(),
            "--folder",
            "k",
        ])
        .args([
            "--netft",
            &silent.local_addr().unwrap().to_string(),
            "--frames",
            "2",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        e.contains(
            "the F/T sensor does not answer (its first reading is the offset); not recording"
        ) && e.contains("without levelling the gripper"),
        "{e}"
    );
}
