//! The LibSensel binding (feature `sensel-ffi`): struct layouts against the C
//! declarations of `sensel.h` (x86-64 System V), and the whole open → read →
//! close path against a stand-in library compiled from `fake/libsensel.c`.
#![cfg(feature = "sensel-ffi")]

use std::mem::{align_of, offset_of, size_of};
use std::path::PathBuf;
use std::process::Command;

use drivers::sensel_ffi::*;
use drivers::source::SenselSource;

#[test]
fn struct_layouts_match_sensel_h() {
    // SenselSensorInfo { u8; u16; u16; float; float }
    assert_eq!(size_of::<SenselSensorInfo>(), 16);
    assert_eq!(offset_of!(SenselSensorInfo, num_rows), 2);
    assert_eq!(offset_of!(SenselSensorInfo, num_cols), 4);
    assert_eq!(offset_of!(SenselSensorInfo, width), 8);
    // SenselContact { u8; u8; unsigned int; 18 floats }
    assert_eq!(size_of::<SenselContact>(), 80);
    assert_eq!(offset_of!(SenselContact, state), 4);
    assert_eq!(offset_of!(SenselContact, x_pos), 8);
    assert_eq!(offset_of!(SenselContact, peak_force), 76);
    assert_eq!(size_of::<SenselAccelData>(), 12);
    // SenselFrameData { u8; int; u8; 4 pointers }
    assert_eq!(size_of::<SenselFrameData>(), 48);
    assert_eq!(offset_of!(SenselFrameData, lost_frame_count), 4);
    assert_eq!(offset_of!(SenselFrameData, n_contacts), 8);
    assert_eq!(offset_of!(SenselFrameData, contacts), 16);
    assert_eq!(offset_of!(SenselFrameData, force_array), 24);
    assert_eq!(offset_of!(SenselFrameData, labels_array), 32);
    assert_eq!(offset_of!(SenselFrameData, accel_data), 40);
    // SenselDeviceID { u8; u8[64]; u8[64] }, SenselDeviceList { u8; DeviceID[16] }
    assert_eq!(
        (size_of::<SenselDeviceId>(), align_of::<SenselDeviceId>()),
        (129, 1)
    );
    assert_eq!(offset_of!(SenselDeviceId, com_port), 65);
    assert_eq!(size_of::<SenselDeviceList>(), 1 + 16 * 129);
    assert_eq!(offset_of!(SenselDeviceList, devices), 1);
}

#[test]
fn layouts_agree_with_the_c_compiler() {
    let lib = fake_library();
    // SAFETY: the stand-in library is ours; fake_layout is `size_t (int)`.
    let c = |i: i32| unsafe {
        let l = libloading::Library::new(&lib).unwrap();
        let f: libloading::Symbol<unsafe extern "C" fn(i32) -> usize> =
            l.get(b"fake_layout\0").unwrap();
        f(i)
    };
    assert_eq!(c(0), size_of::<SenselSensorInfo>());
    assert_eq!(c(1), offset_of!(SenselSensorInfo, width));
    assert_eq!(c(2), size_of::<SenselFrameData>());
    assert_eq!(c(3), offset_of!(SenselFrameData, force_array));
    assert_eq!(c(4), size_of::<SenselDeviceId>());
    assert_eq!(c(5), size_of::<SenselDeviceList>());
}

/// Compiles the stand-in library once per test process (needs a C
/// compiler, as the opencv feature does).
fn fake_library() -> PathBuf {
    static LIB: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    LIB.get_or_init(compile_fake).clone()
}

fn compile_fake() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fake-sensel");
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("libsensel.so");
    let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fake/libsensel.c");
    let st = Command::new(std::env::var("CC").unwrap_or_else(|_| "cc".into()))
        .args(["-shared", "-fPIC", "-O1", "-Wall", "-Werror", "-o"])
        .arg(&out)
        .arg(&src)
        .status()
        .expect("a C compiler (cc) to build the stand-in libsensel.so");
    assert!(st.success(), "compiling {}", src.display());
    out
}

// The stand-in reads its fault knobs from the environment when called, so
// the tests that set them run in child processes of this test binary.
fn run_child(test: &str, env: &[(&str, &str)]) -> String {
    let mut c = Command::new(std::env::current_exe().unwrap());
    // the test's name in this binary carries its module's
    let test = format!("sensel_ffi::{test}");
    c.args([test.as_str(), "--exact", "--nocapture", "--include-ignored"]);
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{text}");
    text
}

#[test]
fn frames_arrive_bit_exact_and_lost_frames_are_counted() {
    let lib = fake_library();
    let mut dev = SenselDevice::open(Some(&lib)).unwrap();
    assert_eq!((dev.info.num_rows, dev.info.num_cols), (105, 185));
    let a = dev.frame().unwrap();
    assert_eq!(a.len(), 105 * 185);
    // frame k holds 1000 k + r * 185 + c, row-major like force_array
    let k = (a[0] / 1000.0) as u64;
    assert!(k >= 1);
    for (i, v) in a.iter().enumerate() {
        assert_eq!(*v, (1000 * k + i as u64) as f64);
    }
    let t = std::time::Instant::now();
    while dev.latest_age().unwrap().0 < 6 {
        assert!(t.elapsed().as_secs() < 5, "the reader stalled");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(dev.lost_frames() >= 4, "every third frame reports 2 lost");
    drop(dev);
}

#[test]
fn no_library_and_no_device_are_clear_errors() {
    let e = SenselDevice::open(Some(std::path::Path::new("/nonexistent/libsensel.so")))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("/nonexistent/libsensel.so") && e.contains("cannot load"),
        "{e}"
    );
    fake_library();
    run_child("child_no_device", &[("FAKE_SENSEL_DEVICES", "0")]);
    run_child("child_read_failure", &[("FAKE_SENSEL_FAIL_READ", "1")]);
}

#[test]
#[ignore = "run by no_library_and_no_device_are_clear_errors with FAKE_SENSEL_DEVICES=0"]
fn child_no_device() {
    let lib = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fake-sensel/libsensel.so");
    let e = SenselDevice::open(Some(&lib)).err().unwrap().to_string();
    assert!(e.contains("no Sensel device found"), "{e}");
}

#[test]
#[ignore = "run by no_library_and_no_device_are_clear_errors with FAKE_SENSEL_FAIL_READ=1"]
fn child_read_failure() {
    let lib = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fake-sensel/libsensel.so");
    let mut dev = SenselDevice::open(Some(&lib)).unwrap();
    let e = dev.frame().unwrap_err().to_string();
    assert!(e.contains("senselReadSensor failed"), "{e}");
}
