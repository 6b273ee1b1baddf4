//! V4L2 capture (feature `v4l`): the frame conversions, clear errors for a
//! missing device, and a live grab when `VIPER_V4L2_DEVICE` names a camera.
#![cfg(feature = "v4l")]

use std::time::Duration;

use drivers::source::CameraSource;
use drivers::source::v4l2::{V4l2Camera, mjpg_to_bgr, yuyv_to_bgr};

#[test]
fn yuyv_known_colours() {
    // black, white and BT.601 red / blue in limited range, as pixel pairs
    let px = |y: u8, u: u8, v: u8| yuyv_to_bgr(&[y, u, y, v], 2, 1).unwrap();
    assert_eq!(px(16, 128, 128), [0, 0, 0, 0, 0, 0]);
    assert_eq!(px(235, 128, 128), [255; 6]);
    let red = px(81, 90, 240);
    assert!(red[2] >= 250 && red[0] <= 3 && red[1] <= 3, "{red:?}");
    let blue = px(41, 240, 110);
    assert!(blue[0] >= 250 && blue[1] <= 3 && blue[2] <= 3, "{blue:?}");
    // the two pixels of a pair share chroma but keep their own luma
    let pair = yuyv_to_bgr(&[16, 128, 235, 128], 2, 1).unwrap();
    assert_eq!(pair, [0, 0, 0, 255, 255, 255]);
    let e = yuyv_to_bgr(&[0; 10], 4, 2)
        .map(|_| ())
        .expect_err("short frame accepted");
    assert!(e.contains("needs 16 bytes, got 10"), "{e}");
}

#[cfg(feature = "opencv")]
#[test]
fn yuyv_matches_opencv_cvtcolor() {
    use opencv::core::Mat;
    use opencv::prelude::*;
    let (w, h) = (64usize, 16usize);
    let mut s = 0x9e3779b97f4a7c15u64;
    let data: Vec<u8> = (0..w * h * 2)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s as u8
        })
        .collect();
    let ours = yuyv_to_bgr(&data, w as u32, h as u32).unwrap();
    let src = Mat::from_slice(&data)
        .unwrap()
        .reshape(2, h as i32)
        .unwrap()
        .try_clone()
        .unwrap();
    let mut dst = Mat::default();
    opencv::imgproc::cvt_color_def(&src, &mut dst, opencv::imgproc::COLOR_YUV2BGR_YUYV).unwrap();
    assert_eq!(ours, dst.data_bytes().unwrap());
}

#[test]
fn mjpg_frames_decode_and_bad_ones_are_errors() {
    let img = image::RgbImage::from_fn(640, 480, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 200])
    });
    let mut jpg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 95)
        .encode_image(&img)
        .unwrap();
    let bgr = mjpg_to_bgr(&jpg, 640, 480).unwrap();
    assert_eq!(bgr.len(), 640 * 480 * 3);
    // BGR order: blue channel ~200 everywhere
    assert!(bgr.chunks_exact(3).all(|p| (p[0] as i32 - 200).abs() <= 8));
    let e = mjpg_to_bgr(&jpg, 320, 240)
        .map(|_| ())
        .expect_err("wrong size accepted");
    assert!(e.contains("640x480, expected 320x240"), "{e}");
    let e = mjpg_to_bgr(&jpg[..jpg.len() / 3], 640, 480)
        .map(|_| ())
        .expect_err("truncated frame accepted");
    assert!(e.contains("truncated"), "{e}");
    let e = mjpg_to_bgr(b"garbage", 640, 480)
        .map(|_| ())
        .expect_err("garbage accepted");
    assert!(e.contains("corrupt MJPG frame"), "{e}");
}

#[test]
fn a_missing_device_is_named() {
    let e = V4l2Camera::open(
        "/dev/video-does-not-exist".as_ref(),
        Duration::from_millis(100),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("/dev/video-does-not-exist") && e.contains("cannot open"),
        "{e}"
    );
}

/// Opt-in hardware test: `VIPER_V4L2_DEVICE=/dev/video0 cargo test -p drivers --features v4l`.
#[test]
fn live_camera_when_one_is_named() {
    let Ok(dev) = std::env::var("VIPER_V4L2_DEVICE") else {
        eprintln!("VIPER_V4L2_DEVICE not set: no camera to test");
        return;
    };
    let mut cam = V4l2Camera::open(dev.as_ref(), Duration::from_secs(2)).unwrap();
    for _ in 0..5 {
        let f = cam.grab().unwrap();
        assert_eq!((f.width, f.height, f.bgr.len()), (640, 480, 640 * 480 * 3));
    }
}
