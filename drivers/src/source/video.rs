//! A video file replayed as a camera (feature `opencv`): the frames as the
//! reference's `cv2.VideoCapture` delivers them, once or in a loop.

use std::path::Path;

use super::{CameraSource, Frame, SourceError, now_ms};
use crate::vision::{VideoReplay, VisionError};

pub struct VideoCamera(VideoReplay);

impl VideoCamera {
    pub fn open(path: &Path, looping: bool) -> Result<Self, VisionError> {
        VideoReplay::open(path, looping).map(VideoCamera)
    }
}

impl CameraSource for VideoCamera {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let next = self.0.next_bgr();
        let name = || self.0.path().display().to_string();
        match next {
            Ok(Some((bgr, width, height))) => Ok(Frame {
                bgr,
                width,
                height,
                t_ms: now_ms(),
            }),
            Ok(None) => Err(SourceError::Exhausted(name())),
            Err(source) => Err(SourceError::Video {
                path: name(),
                source,
            }),
        }
    }
}
