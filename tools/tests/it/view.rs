//! `tools view` as a program on a generated recording: per-frame pictures
//! with the pressure label, the F/T plot and the index; bad input named.

use std::path::PathBuf;
use std::process::Command;

use viper::synth::{self, SynthOptions};

fn data() -> PathBuf {
    let r = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("tools-view-data");
    let _ = std::fs::remove_dir_all(&r);
    let opts = SynthOptions {
        width: 160,
        height: 120,
        frames_per_recording: 9,
        recordings: [1, 1, 1, 1],
        seed: 3,
    };
    synth::generate(&r, &opts, &|| {}).unwrap();
    r
}

fn view(args: &[&std::ffi::OsStr]) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_tools"))
        .arg("view")
        .args(args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    (o.status.success(), text)
}

#[test]
fn a_recording_becomes_pictures_a_plot_and_an_index() {
    let root = data();
    let rec = root.join(synth::LAB_TRAIN).join("lab_0");
    let cal = root.join(synth::CALIBRATION);
    let out = root.join("view");
    let (ok, text) = view(&[
        rec.as_os_str(),
        "--calibration".as_ref(),
        cal.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--every".as_ref(),
        "4".as_ref(),
        "--size".as_ref(),
        "64".as_ref(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("9 frames, 3 pictures"), "{text}");
    for f in [
        "frame_00000.png",
        "frame_00004.png",
        "frame_00008.png",
        "ft.png",
    ] {
        let img = image::open(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(img.width() > 300 && img.height() > 200, "{f}");
    }
    let index = std::fs::read_to_string(out.join("index.md")).unwrap();
    assert!(
        index.contains("![frame_00004.png](frame_00004.png)"),
        "{index}"
    );

    let (ok, text) = view(&[
        root.join("nowhere").as_os_str(),
        "--calibration".as_ref(),
        cal.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(
        !ok && text.contains("nowhere") && text.contains("does not exist"),
        "{text}"
    );
    let (ok, text) = view(&[
        rec.as_os_str(),
        "--calibration".as_ref(),
        rec.join("cam").as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    assert!(!ok && text.contains("calibration"), "{text}");
}
