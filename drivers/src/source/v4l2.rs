//! Live capture from a V4L2 camera (feature `v4l`, the `v4l` crate; its
//! bindgen backend needs Debian's `libclang-dev` at build time). What the
//! reference's `cv2.VideoCapture` delivers: 640x480 BGR, two driver buffers
//! so a frame is never more than one period old. YUYV is asked for first and
//! converted as OpenCV's `COLOR_YUV2BGR_YUYV` does (BT.601, limited range,
//! 20-bit fixed point); MJPG is the fallback. Any other size is an error,
//! because the calibration only holds at 640x480.
//!
//! No camera can be looped back in CI (no v4l2loopback module), so the
//! conversions are tested here and a device test runs only when
//! `VIPER_V4L2_DEVICE` names a camera.

use std::path::Path;
use std::time::Duration;

use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::prelude::*;
use v4l::video::Capture;
use v4l::{Format, FourCC};

use super::{CameraSource, Frame, SourceError, jpeg_is_whole, now_ms};

/// The size the calibration was made at.
pub const WIDTH: u32 = 640;
pub const HEIGHT: u32 = 480;

fn dev_err(device: &Path, msg: impl Into<String>) -> SourceError {
    SourceError::Device {
        device: device.display().to_string(),
        msg: msg.into(),
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Yuyv,
    Mjpg,
}

pub struct V4l2Camera {
    // the stream's mapped buffers are unmapped before the device closes
    stream: Stream<'static>,
    _device: Device,
    path: std::path::PathBuf,
    pub format: PixelFormat,
    timeout: Duration,
}

impl V4l2Camera {
    /// Opens `/dev/videoN` (or any path) at 640x480, YUYV or MJPG, 2 buffers.
    /// `timeout` bounds each grab (the reference blocks forever).
    pub fn open(path: &Path, timeout: Duration) -> Result<Self, SourceError> {
        let device =
            Device::with_path(path).map_err(|e| dev_err(path, format!("cannot open: {e}")))?;
        let mut chosen = None;
        for (fourcc, pf) in [(b"YUYV", PixelFormat::Yuyv), (b"MJPG", PixelFormat::Mjpg)] {
            let want = Format::new(WIDTH, HEIGHT, FourCC::new(fourcc));
            let got = device
                .set_format(&want)
                .map_err(|e| dev_err(path, format!("setting the format: {e}")))?;
            if got.fourcc == want.fourcc {
                if (got.width, got.height) != (WIDTH, HEIGHT) {
                    return Err(dev_err(
                        path,
                        format!(
                            "delivers {}x{} instead of {WIDTH}x{HEIGHT} (the calibration holds only at {WIDTH}x{HEIGHT})",
                            got.width, got.height
                        ),
                    ));
                }
                chosen = Some(pf);
                break;
            }
        }
        let format = chosen.ok_or_else(|| {
            dev_err(
                path,
                "offers neither YUYV nor MJPG at 640x480 (unsupported camera format)",
            )
        })?;
        let mut stream = Stream::with_buffers(&device, Type::VideoCapture, 2)
            .map_err(|e| dev_err(path, format!("starting the capture stream: {e}")))?;
        stream.set_timeout(timeout);
        Ok(V4l2Camera {
            stream,
            _device: device,
            path: path.to_path_buf(),
            format,
            timeout,
        })
    }
}

impl CameraSource for V4l2Camera {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let (buf, meta) = self.stream.next().map_err(|e| {
            if e.kind() == std::io::ErrorKind::TimedOut {
                dev_err(&self.path, format!("no frame within {:?}", self.timeout))
            } else {
                dev_err(&self.path, format!("capture failed (unplugged?): {e}"))
            }
        })?;
        let data = &buf[..(meta.bytesused as usize).min(buf.len())];
        let bgr = match self.format {
            PixelFormat::Yuyv => yuyv_to_bgr(data, WIDTH, HEIGHT)
                .map_err(|m| dev_err(&self.path, format!("frame {}: {m}", meta.sequence)))?,
            PixelFormat::Mjpg => mjpg_to_bgr(data, WIDTH, HEIGHT)
                .map_err(|m| dev_err(&self.path, format!("frame {}: {m}", meta.sequence)))?,
        };
        Ok(Frame {
            bgr,
            width: WIDTH,
            height: HEIGHT,
            t_ms: now_ms(),
        })
    }
}

/// OpenCV's `COLOR_YUV2BGR_YUYV`: `ITUR_BT_601_*` coefficients in 20-bit
/// fixed point, Y offset 16, chroma offset 128, rounding, saturation.
pub fn yuyv_to_bgr(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, String> {
    const SHIFT: i32 = 20;
    const CY: i32 = 1220542;
    const CUB: i32 = 2116026;
    const CUG: i32 = -409993;
    const CVG: i32 = -852492;
    const CVR: i32 = 1673527;
    let (w, h) = (width as usize, height as usize);
    if w % 2 != 0 || data.len() < w * h * 2 {
        return Err(format!(
            "a YUYV frame of {width}x{height} needs {} bytes, got {}",
            w * h * 2,
            data.len()
        ));
    }
    let clip = |v: i32| v.clamp(0, 255) as u8;
    let mut out = vec![0u8; w * h * 3];
    for (src, dst) in data[..w * h * 2]
        .chunks_exact(4)
        .zip(out.chunks_exact_mut(6))
    {
        let (u, v) = (src[1] as i32 - 128, src[3] as i32 - 128);
        let ruv = (1 << (SHIFT - 1)) + CVR * v;
        let guv = (1 << (SHIFT - 1)) + CVG * v + CUG * u;
        let buv = (1 << (SHIFT - 1)) + CUB * u;
        for (k, &yy) in [src[0], src[2]].iter().enumerate() {
            let y = (yy as i32 - 16).max(0) * CY;
            dst[k * 3] = clip((y + buv) >> SHIFT);
            dst[k * 3 + 1] = clip((y + guv) >> SHIFT);
            dst[k * 3 + 2] = clip((y + ruv) >> SHIFT);
        }
    }
    Ok(out)
}

/// A motion-JPEG frame to BGR; a corrupt, truncated or wrongly sized frame
/// is an error (the decoder would fill a truncated frame with grey).
pub fn mjpg_to_bgr(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, String> {
    if !data.starts_with(&[0xFF, 0xD8]) {
        return Err("corrupt MJPG frame: no JPEG start marker".into());
    }
    if !jpeg_is_whole(data) {
        return Err("corrupt MJPG frame: truncated (no JPEG end marker after its scan)".into());
    }
    let img = image::load_from_memory_with_format(data, image::ImageFormat::Jpeg)
        .map_err(|e| format!("corrupt MJPG frame: {e}"))?
        .to_rgb8();
    if img.dimensions() != (width, height) {
        return Err(format!(
            "MJPG frame is {}x{}, expected {width}x{height}",
            img.width(),
            img.height()
        ));
    }
    let mut bgr = img.into_raw();
    bgr.chunks_exact_mut(3).for_each(|px| px.swap(0, 2));
    Ok(bgr)
}
