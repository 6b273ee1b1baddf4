//! Frame sources for capture: the camera and Sensel traits, and the
//! sources that need nothing (a replayed folder of images, a synthetic
//! pattern; replayed Sensel frames, or none). The others implement the same
//! traits behind features: V4L2 capture (`v4l2`, feature `v4l`), a video
//! file (`video`, feature `opencv`) and the Sensel pad (`crate::sensel_ffi`,
//! feature `sensel-ffi`); `open` picks a camera from a command-line spec.

pub mod open;
#[cfg(feature = "v4l")]
pub mod v4l2;
#[cfg(feature = "opencv")]
pub mod video;

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{path}: {msg}")]
    File { path: String, msg: String },
    #[error("{path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Recording(#[from] crate::recording::RecordingError),
    /// a video file OpenCV cannot open or read on
    #[cfg(feature = "opencv")]
    #[error("{path}")]
    Video {
        path: String,
        #[source]
        source: crate::vision::VisionError,
    },
    #[error("{0}: no more frames")]
    Exhausted(String),
    #[error("{device}: {msg}")]
    Device { device: String, msg: String },
}

fn ferr(p: &Path, msg: impl std::fmt::Display) -> SourceError {
    SourceError::File {
        path: p.display().to_string(),
        msg: msg.to_string(),
    }
}

fn ioerr(p: &Path, source: std::io::Error) -> SourceError {
    SourceError::Io {
        path: p.display().to_string(),
        source,
    }
}

/// Wall-clock milliseconds (the recording layout's time stamps).
pub fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// One camera frame, interleaved BGR as OpenCV delivers it.
#[derive(Clone, Debug)]
pub struct Frame {
    pub bgr: Vec<u8>,
    pub width: u32,
    pub height: u32,
    pub t_ms: u64,
}

/// Reads an image file as interleaved BGR bytes (OpenCV's order), with its size.
pub fn read_bgr(p: &Path) -> Result<(Vec<u8>, u32, u32), SourceError> {
    let bytes = std::fs::read(p).map_err(|e| ioerr(p, e))?;
    decode_bgr(&bytes).map_err(|e| ferr(p, e))
}

/// Whether a JPEG's last scan is followed by its end marker. In scan data
/// a 0xFF byte is always stuffed, so after the last start-of-scan marker
/// `FF D9` can only be the real end (in the tables before it, the same
/// bytes may be plain values).
pub(crate) fn jpeg_is_whole(b: &[u8]) -> bool {
    let sos = b.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    let eoi = b.windows(2).rposition(|w| w == [0xFF, 0xD9]);
    matches!((sos, eoi), (Some(s), Some(e)) if e > s)
}

/// More pixels per byte of file than any real PNG or JPEG holds.
const PIXELS_PER_BYTE: u64 = 2048;

/// The largest image side read (cameras here give 640 x 480 to 1920 x 1080).
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Decodes PNG or JPEG bytes to interleaved BGR. A JPEG without its end
/// marker is refused (the decoder would fill the missing part with grey);
/// the decoder may allocate no more than the image's declared size, which
/// is bounded by [`MAX_IMAGE_SIDE`].
pub fn decode_bgr(bytes: &[u8]) -> Result<(Vec<u8>, u32, u32), String> {
    let reader = || {
        image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| format!("not a readable image: {e}"))
    };
    if reader()?.format() == Some(image::ImageFormat::Jpeg) && !jpeg_is_whole(bytes) {
        return Err("truncated JPEG image (no end marker after its scan)".into());
    }
    let (w, h) = reader()?
        .into_dimensions()
        .map_err(|e| format!("not a readable image: {e}"))?;
    // neither PNG's deflate nor JPEG packs more than a few hundred pixels
    // into a byte: a header claiming more is lying, and is refused before
    // the decoder allocates for it
    let most = PIXELS_PER_BYTE * bytes.len() as u64 + (1 << 20);
    if w as u64 * h as u64 > most {
        return Err(format!(
            "the image declares {w}x{h} pixels, more than {} bytes can hold",
            bytes.len()
        ));
    }
    let mut r = reader()?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(4 * (MAX_IMAGE_SIDE as u64).pow(2));
    r.limits(limits);
    let img = r
        .decode()
        .map_err(|e| format!("not a readable image: {e}"))?
        .to_rgb8();
    let (width, height) = img.dimensions();
    let mut bgr = img.into_raw();
    bgr.chunks_exact_mut(3).for_each(|px| px.swap(0, 2));
    Ok((bgr, width, height))
}

pub trait CameraSource: Send {
    fn grab(&mut self) -> Result<Frame, SourceError>;
}

/// Replays the images of a folder (sorted by name), once or in a loop.
pub struct ReplayCamera {
    files: Vec<PathBuf>,
    next: usize,
    pub looping: bool,
    dir: PathBuf,
}

impl ReplayCamera {
    pub fn open(dir: &Path, looping: bool) -> Result<Self, SourceError> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| ioerr(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| crate::camera::is_image_file(p))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(ferr(dir, "holds no .jpg or .png images"));
        }
        Ok(ReplayCamera {
            files,
            next: 0,
            looping,
            dir: dir.to_path_buf(),
        })
    }
}

impl CameraSource for ReplayCamera {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        if self.next >= self.files.len() {
            if !self.looping {
                return Err(SourceError::Exhausted(self.dir.display().to_string()));
            }
            self.next = 0;
        }
        let p = &self.files[self.next];
        self.next += 1;
        let (bgr, width, height) = read_bgr(p)?;
        Ok(Frame {
            bgr,
            width,
            height,
            t_ms: now_ms(),
        })
    }
}

/// A moving test pattern (bars that shift every frame), for running the
/// capture chain without a camera.
pub struct SyntheticCamera {
    pub width: u32,
    pub height: u32,
    n: u32,
}

impl SyntheticCamera {
    pub fn new(width: u32, height: u32) -> Self {
        SyntheticCamera {
            width,
            height,
            n: 0,
        }
    }
}

impl CameraSource for SyntheticCamera {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let (w, h, n) = (self.width, self.height, self.n);
        self.n += 1;
        let mut bgr = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                let band = ((x + 4 * n) / 16) % 2 == 0;
                let v = if band { 200 } else { 60 };
                bgr.extend_from_slice(&[v, (y * 255 / h.max(1)) as u8, 255 - v]);
            }
        }
        Ok(Frame {
            bgr,
            width: w,
            height: h,
            t_ms: now_ms(),
        })
    }
}

/// Sensel frames: 105 x 185 counts.
pub trait SenselSource: Send {
    fn frame(&mut self) -> Result<Vec<f64>, SourceError>;
}

/// No pad in the scene (weakly labelled data): zero frames.
pub struct NoSensel;

impl SenselSource for NoSensel {
    fn frame(&mut self) -> Result<Vec<f64>, SourceError> {
        Ok(vec![0.0; 105 * 185])
    }
}

/// Replays the `sensel/*.npy` frames of a recording, in a loop.
pub struct ReplaySensel {
    files: Vec<PathBuf>,
    next: usize,
}

impl ReplaySensel {
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| ioerr(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "npy"))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(ferr(dir, "holds no .npy Sensel frames"));
        }
        Ok(ReplaySensel { files, next: 0 })
    }
}

impl SenselSource for ReplaySensel {
    fn frame(&mut self) -> Result<Vec<f64>, SourceError> {
        let p = &self.files[self.next % self.files.len()];
        self.next += 1;
        let a = crate::recording::load_sensel(p)?;
        Ok(a.data)
    }
}
