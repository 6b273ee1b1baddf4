//! A camera from a command-line spec.

use std::path::Path;

use super::{CameraSource, ReplayCamera, SourceError, SyntheticCamera};

/// A camera from a command-line spec: `synthetic`, a V4L2 device
/// (`/dev/video*`, feature `v4l`), a video file (feature `opencv`) or a
/// folder of images; replays loop.
pub fn open_camera(spec: &str) -> Result<Box<dyn CameraSource>, SourceError> {
    if spec == "synthetic" {
        return Ok(Box::new(SyntheticCamera::new(640, 480)));
    }
    if spec.starts_with("/dev/video") {
        #[cfg(feature = "v4l")]
        return Ok(Box::new(super::v4l2::V4l2Camera::open(
            spec.as_ref(),
            std::time::Duration::from_secs(2),
        )?));
        #[cfg(not(feature = "v4l"))]
        return Err(unsupported(
            spec,
            "v4l",
            "live V4L2 capture (it needs libclang-dev to build)",
        ));
    }
    if Path::new(spec).is_file() {
        #[cfg(feature = "opencv")]
        return super::video::VideoCamera::open(spec.as_ref(), true)
            .map(|v| Box::new(v) as Box<dyn CameraSource>)
            .map_err(|source| SourceError::Video {
                path: spec.to_string(),
                source,
            });
        #[cfg(not(feature = "opencv"))]
        return Err(unsupported(
            spec,
            "opencv",
            "replaying a video file (a folder of images replays without it)",
        ));
    }
    Ok(Box::new(ReplayCamera::open(spec.as_ref(), true)?))
}

#[cfg_attr(all(feature = "v4l", feature = "opencv"), allow(dead_code))]
fn unsupported(spec: &str, feature: &str, what: &str) -> SourceError {
    SourceError::Device {
        device: spec.to_string(),
        msg: format!("{what} needs the `{feature}` feature (rebuild with `--features {feature}`)"),
    }
}
