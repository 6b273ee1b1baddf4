//! `tools dataset check` on a recording made by the writer, and on a broken
//! one; `tools sim netft` answers a client.

use std::process::Command;
use std::time::Duration;

use drivers::netft::{ForceTorqueSensor, NetFtClient};
use drivers::recording::{CamParams, FrameRecord, RecordingWriter};

#[test]
fn dataset_check_reports_good_and_bad_recordings() {
    let root = std::env::temp_dir().join(format!("tools-ds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let mut w = RecordingWriter::create(&root.join("train"), "seq", [0.0; 6]).unwrap();
    let img = vec![128u8; 32 * 24 * 3];
    let sensel = vec![0.0; 105 * 185];
    let few = CamParams {
        homography: [0.0; 9],
        rvec: [0.0; 3],
        tvec: [0.0; 3],
        imgpts: [0.0; 8],
        ids: vec![1, 2],
    };
    for k in 0..3u64 {
        let f = FrameRecord {
            bgr: &img,
            width: 32,
            height: 24,
            t_cam_ms: k * 40,
            ft: [0.0; 6],
            t_ft_ms: k * 40,
            state: Some(None),
            sensel: &sensel,
            t_sensel_ms: k * 40,
            cam_params: if k == 1 { Some(&few) } else { None },
            t_cam_params_ms: k * 40,
        };
        w.write(&f).unwrap();
    }
    let run = || {
        Command::new(env!("CARGO_BIN_EXE_tools"))
            .args(["dataset", "check", root.to_str().unwrap()])
            .output()
            .unwrap()
    };
    // without the camera calibration training needs: a problem
    let o = run();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        !o.status.success() && out.contains("no calibration_data.npz"),
        "{out}"
    );
    let cal = drivers::camera::CameraCalibration {
        fx: 30.0,
        fy: 30.0,
        cx: 16.0,
        cy: 12.0,
        dist: [0.0; 5],
    };
    std::fs::write(root.join("calibration_data.npz"), cal.to_npz()).unwrap();
    let o = run();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}");
    assert!(
        out.contains(
            "3 samples, 1 dropped by the marker filter of full-label stages, 2 without a board pose"
        ),
        "{out}"
    );
    let mut cams: Vec<_> = std::fs::read_dir(w.dir.join("cam"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    cams.sort();
    let whole = std::fs::read(&cams[1]).unwrap();
    // a JPEG cut short, then one of another size: each named
    std::fs::write(&cams[1], &whole[..whole.len() / 3]).unwrap();
    let o = run();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        !o.status.success() && out.contains("truncated JPEG"),
        "{out}"
    );
    let other = image::RgbImage::new(16, 24);
    let mut bytes = std::io::Cursor::new(Vec::new());
    other
        .write_to(&mut bytes, image::ImageFormat::Jpeg)
        .unwrap();
    std::fs::write(&cams[1], bytes.into_inner()).unwrap();
    let o = run();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(!o.status.success() && out.contains("16x24, but"), "{out}");
    std::fs::write(&cams[1], &whole).unwrap();
    // remove one camera frame: counts differ, the check fails and says so
    std::fs::remove_file(&cams[0]).unwrap();
    let o = run();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        !o.status.success() && out.contains("different file counts"),
        "{out}"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn netft_simulator_as_a_program() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args([
            "sim",
            "netft",
            "--wrench",
            "1",
            "-2",
            "3",
            "0",
            "0",
            "0.5",
            "--seconds",
            "5",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::BufRead;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line.trim().rsplit(' ').next().unwrap().to_string();
    let mut c = NetFtClient::connect(addr.as_str()).unwrap();
    c.timeout = Duration::from_millis(200);
    let s = c.read().unwrap();
    assert_eq!(s.counts, [1_000_000, -2_000_000, 3_000_000, 0, 0, 500_000]);
    child.kill().ok();
    child.wait().ok();
}

#[test]
fn sim_stretch_remote_answers_a_client() {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_tools"))
        .args([
            "sim",
            "stretch-remote",
            "--bind",
            "tcp://127.0.0.1:0",
            "--seconds",
            "20",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let ep = line.trim().rsplit(' ').next().unwrap().to_string();
    assert!(ep.starts_with("tcp://127.0.0.1:"), "{line}");
    let mut c = drivers::stretch_link::RemoteClient::new(&ep, Duration::from_secs(2));
    let s = c.request(None, true).unwrap();
    assert!(s["gripper"].is_number(), "{s}");
    let _ = child.kill();
    let _ = child.wait();
}
