//! The parts of calibration and registration that use OpenCV (feature
//! `opencv`, Debian's 4.6 with the contrib `aruco` module):
//!
//! - chessboard camera calibration exactly as the reference's
//!   `calibrate_camera.py` (`findChessboardCorners`, `cornerSubPix` 11x11 with
//!   30 iterations / 0.001, `calibrateCamera` with unit squares);
//! - ChArUco board detection and pose as `recording/aruco.py`
//!   (`detectMarkers` with the reference's three detector parameters,
//!   `refineDetectedMarkers`, `estimatePoseBoard` over marker corners). The
//!   board is built from our legacy-layout object points ([`Board::markers`]),
//!   because OpenCV 4.6's own `CharucoBoard` puts every marker of a board with
//!   an even row count one square off (docs/data.md);
//! - `cv::undistort(img, K, dist, None, K)`, for parity tests of
//!   [`crate::camera::Undistorter`];
//! - [`VideoReplay`], the frames of a video file through OpenCV's
//!   `VideoCapture` (its own MJPEG/AVI reader, FFmpeg for the rest), which
//!   `crate::source::video` offers as a camera;

use std::path::{Path, PathBuf};

use opencv::core::{self, Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{aruco, calib3d, imgcodecs, imgproc, videoio};

use crate::board::{Board, pad_homography};
use crate::camera::CameraCalibration;

#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("{path}: {msg}")]
    File { path: String, msg: String },
    #[error("{0}")]
    Input(String),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

fn file_err(p: &Path, msg: impl Into<String>) -> VisionError {
    VisionError::File {
        path: p.display().to_string(),
        msg: msg.into(),
    }
}

/// A finished chessboard calibration.
#[derive(Clone, Debug)]
pub struct ChessboardCalibration {
    pub calibration: CameraCalibration,
    /// RMS reprojection error (px), as `calibrateCamera` returns it
    pub rms: f64,
    pub image_size: (u32, u32),
    /// images whose board was found, in the order used
    pub used: Vec<PathBuf>,
    /// images without a complete board (skipped, as the reference does)
    pub rejected: Vec<PathBuf>,
}

/// The images of a folder that a calibration reads (`*.png`, `*.jpg`,
/// `*.jpeg`), sorted by name.
pub fn calibration_images(dir: &Path) -> Result<Vec<PathBuf>, VisionError> {
    let rd = std::fs::read_dir(dir).map_err(|e| file_err(dir, e.to_string()))?;
    let mut out: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| crate::camera::is_image_file(p))
        .collect();
    out.sort();
    if out.is_empty() {
        return Err(file_err(dir, "no .png or .jpg images in this folder"));
    }
    Ok(out)
}

fn read_grey(p: &Path) -> Result<Mat, VisionError> {
    let name = p
        .to_str()
        .ok_or_else(|| file_err(p, "path is not valid UTF-8"))?;
    if !p.is_file() {
        return Err(file_err(p, "no such file"));
    }
    let bgr = imgcodecs::imread(name, imgcodecs::IMREAD_COLOR)?;
    if bgr.empty() {
        return Err(file_err(p, "not a readable image"));
    }
    let mut grey = Mat::default();
    imgproc::cvt_color_def(&bgr, &mut grey, imgproc::COLOR_BGR2GRAY)?;
    Ok(grey)
}

/// Calibrates from chessboard views with `cols x rows` inner corners.
pub fn calibrate_chessboard(
    images: &[PathBuf],
    pattern: (u32, u32),
) -> Result<ChessboardCalibration, VisionError> {
    let (pc, pr) = (pattern.0 as i32, pattern.1 as i32);
    if pc < 2 || pr < 2 {
        return Err(VisionError::Input(format!(
            "pattern {}x{}: a chessboard needs at least 2x2 inner corners",
            pattern.0, pattern.1
        )));
    }
    let pattern_size = Size::new(pc, pr);
    let criteria = TermCriteria::new(
        core::TermCriteria_Type::EPS as i32 + core::TermCriteria_Type::COUNT as i32,
        30,
        0.001,
    )?;
    // object points: (i, j, 0) with unit squares, row-major over the pattern
    let objp: Vector<Point3f> = (0..pr)
        .flat_map(|j| (0..pc).map(move |i| Point3f::new(i as f32, j as f32, 0.0)))
        .collect();
    let mut obj_points = Vector::<Vector<Point3f>>::new();
    let mut img_points = Vector::<Vector<Point2f>>::new();
    let (mut used, mut rejected) = (Vec::new(), Vec::new());
    let mut size: Option<Size> = None;
    for p in images {
        let grey = read_grey(p)?;
        let s = grey.size()?;
        match size {
            None => size = Some(s),
            Some(first) if first != s => {
                return Err(file_err(
                    p,
                    format!(
                        "image is {}x{}, the first image was {}x{}: all views must share one size",
                        s.width, s.height, first.width, first.height
                    ),
                ));
            }
            _ => {}
        }
        let mut corners = Vector::<Point2f>::new();
        let found = calib3d::find_chessboard_corners_def(&grey, pattern_size, &mut corners)?;
        if !found {
            rejected.push(p.clone());
            continue;
        }
        imgproc::corner_sub_pix(
            &grey,
            &mut corners,
            Size::new(11, 11),
            Size::new(-1, -1),
            criteria,
        )?;
        obj_points.push(objp.clone());
        img_points.push(corners);
        used.push(p.clone());
    }
    if used.len() < 3 {
        return Err(VisionError::Input(format!(
            "a {}x{} chessboard was found in {} of {} images; calibration needs at least 3 views",
            pattern.0,
            pattern.1,
            used.len(),
            images.len()
        )));
    }
    let size = size.expect("at least one image was read");
    let mut k = Mat::default();
    let mut dist = Mat::default();
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let rms = calib3d::calibrate_camera_def(
        &obj_points,
        &img_points,
        size,
        &mut k,
        &mut dist,
        &mut rvecs,
        &mut tvecs,
    )?;
    let at = |m: &Mat, i: i32| -> Result<f64, VisionError> { Ok(*m.at::<f64>(i)?) };
    if dist.total() != 5 || k.total() != 9 {
        return Err(VisionError::Input(format!(
            "calibrateCamera returned {} intrinsics and {} distortion coefficients, expected 9 and 5",
            k.total(),
            dist.total()
        )));
    }
    Ok(ChessboardCalibration {
        calibration: CameraCalibration {
            fx: at(&k, 0)?,
            fy: at(&k, 4)?,
            cx: at(&k, 2)?,
            cy: at(&k, 5)?,
            dist: [
                at(&dist, 0)?,
                at(&dist, 1)?,
                at(&dist, 2)?,
                at(&dist, 3)?,
                at(&dist, 4)?,
            ],
        },
        rms,
        image_size: (size.width as u32, size.height as u32),
        used,
        rejected,
    })
}

fn k_mat(cal: &CameraCalibration) -> Result<Mat, VisionError> {
    let k = [cal.fx, 0.0, cal.cx, 0.0, cal.fy, cal.cy, 0.0, 0.0, 1.0];
    Ok(Mat::from_slice(&k)?.reshape(1, 3)?.try_clone()?)
}

fn dist_mat(cal: &CameraCalibration) -> Result<Mat, VisionError> {
    Ok(Mat::from_slice(&cal.dist)?.try_clone()?)
}

/// An interleaved 8-bit image as a Mat (copied).
fn image_mat(data: &[u8], width: u32, height: u32, channels: u32) -> Result<Mat, VisionError> {
    let n = (width * height * channels) as usize;
    if data.len() != n || width == 0 || height == 0 {
        return Err(VisionError::Input(format!(
            "image buffer holds {} bytes, expected {width}x{height}x{channels} = {n}",
            data.len()
        )));
    }
    Ok(Mat::from_slice(data)?
        .reshape(channels as i32, height as i32)?
        .try_clone()?)
}

fn mat_bytes(m: &Mat) -> Result<Vec<u8>, VisionError> {
    Ok(m.data_bytes()?.to_vec())
}

/// `cv::undistort(img, K, dist, None, K)` on an interleaved 8-bit image.
pub fn undistort(
    cal: &CameraCalibration,
    data: &[u8],
    width: u32,
    height: u32,
    channels: u32,
) -> Result<Vec<u8>, VisionError> {
    let src = image_mat(data, width, height, channels)?;
    let k = k_mat(cal)?;
    let mut dst = Mat::default();
    calib3d::undistort(&src, &mut dst, &k, &dist_mat(cal)?, &k)?;
    mat_bytes(&dst)
}

/// The reference calibration script's `calibresult.png`: `image`
/// undistorted with `getOptimalNewCameraMatrix(alpha = 1)` and cropped to
/// its valid-pixel ROI. Returns BGR bytes, width, height.
pub fn calibration_preview(
    cal: &CameraCalibration,
    image: &Path,
) -> Result<(Vec<u8>, u32, u32), VisionError> {
    let name = image
        .to_str()
        .ok_or_else(|| file_err(image, "path is not valid UTF-8"))?;
    let img = imgcodecs::imread(name, imgcodecs::IMREAD_COLOR)?;
    if img.empty() {
        return Err(file_err(image, "not a readable image"));
    }
    let size = img.size()?;
    let (k, dist) = (k_mat(cal)?, dist_mat(cal)?);
    let mut roi = core::Rect::default();
    let new_k =
        calib3d::get_optimal_new_camera_matrix(&k, &dist, size, 1.0, size, Some(&mut roi), false)?;
    let mut und = Mat::default();
    calib3d::undistort(&img, &mut und, &k, &dist, &new_k)?;
    if roi.width <= 0 || roi.height <= 0 {
        return Err(file_err(image, "the undistorted image has no valid region"));
    }
    let crop = Mat::roi(&und, roi)?.try_clone()?;
    Ok((mat_bytes(&crop)?, roi.width as u32, roi.height as u32))
}

/// A board pose as the capture code stores it.
#[derive(Clone, Debug, PartialEq)]
pub struct BoardPose {
    pub rvec: [f64; 3],
    pub tvec: [f64; 3],
    /// ids of the markers detected (after refinement)
    pub ids: Vec<i32>,
    /// how many markers the pose used
    pub markers_used: i32,
}

/// How marker corners are located.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CornerRefinement {
    /// As the reference labelled its data (OpenCV 4.5's default): the
    /// contour's polygon corners, biased about half a pixel inward, which
    /// moves the far corners of the tilted pad by a few pixels.
    Reference,
    /// `cornerSubPix` on each marker corner (OpenCV's `CORNER_REFINE_SUBPIX`)
    /// with a 5x5 window: larger ones reach the neighbouring black squares
    /// of markers ~35 px wide and pull corners off by pixels.
    Subpixel,
}

/// Detects the reference's ChArUco board in raw (distorted) camera frames.
pub struct BoardDetector {
    board: Board,
    cv_board: core::Ptr<aruco::Board>,
    dictionary: core::Ptr<aruco::Dictionary>,
    params: core::Ptr<aruco::DetectorParameters>,
    cal: CameraCalibration,
    k: Mat,
    dist: Mat,
}

/// The 4x4 dictionary with 1000 markers the reference prints its boards from.
pub fn dictionary() -> Result<core::Ptr<aruco::Dictionary>, VisionError> {
    Ok(aruco::get_predefined_dictionary(
        aruco::PREDEFINED_DICTIONARY_NAME::DICT_4X4_1000,
    )?)
}

/// A marker's image: `side` pixels square, with the one-bit black border.
pub fn marker_image(id: i32, side: i32) -> Result<Vec<u8>, VisionError> {
    let mut img = Mat::default();
    aruco::draw_marker(&dictionary()?, id, side, &mut img, 1)?;
    mat_bytes(&img)
}

impl BoardDetector {
    pub fn new(
        board: &Board,
        cal: &CameraCalibration,
        refinement: CornerRefinement,
    ) -> Result<Self, VisionError> {
        let dictionary = dictionary()?;
        let markers = board.markers();
        let obj: Vector<Vector<Point3f>> = markers
            .iter()
            .map(|(_, c)| {
                c.iter()
                    .map(|p| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32))
                    .collect::<Vector<Point3f>>()
            })
            .collect();
        let ids: Vector<i32> = markers.iter().map(|(id, _)| *id as i32).collect();
        let cv_board = aruco::Board::create(&obj, &dictionary, &ids)?;
        let mut params = aruco::DetectorParameters::create()?;
        params.set_adaptive_thresh_win_size_step(2);
        params.set_perspective_remove_pixel_per_cell(12);
        params.set_min_marker_perimeter_rate(0.01);
        if refinement == CornerRefinement::Subpixel {
            params.set_corner_refinement_method(aruco::CORNER_REFINE_SUBPIX);
            params.set_corner_refinement_win_size(2);
        }
        Ok(BoardDetector {
            board: board.clone(),
            cv_board,
            dictionary,
            params,
            cal: cal.clone(),
            k: k_mat(cal)?,
            dist: dist_mat(cal)?,
        })
    }

    /// The board pose in a raw BGR frame, or `None` when no board marker is seen.
    pub fn detect(
        &self,
        bgr: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Option<BoardPose>, VisionError> {
        let img = image_mat(bgr, width, height, 3)?;
        let mut grey = Mat::default();
        imgproc::cvt_color_def(&img, &mut grey, imgproc::COLOR_BGR2GRAY)?;
        let mut corners = Vector::<Vector<Point2f>>::new();
        let mut ids = Vector::<i32>::new();
        let mut rejected = Vector::<Vector<Point2f>>::new();
        aruco::detect_markers(
            &grey,
            &self.dictionary,
            &mut corners,
            &mut ids,
            &self.params,
            &mut rejected,
        )?;
        let mut recovered = Vector::<i32>::new();
        aruco::refine_detected_markers(
            &grey,
            &self.cv_board,
            &mut corners,
            &mut ids,
            &mut rejected,
            &self.k,
            &self.dist,
            10.0,
            3.0,
            true,
            &mut recovered,
            &self.params,
        )?;
        if ids.is_empty() {
            return Ok(None);
        }
        let mut rvec = Mat::default();
        let mut tvec = Mat::default();
        let used = aruco::estimate_pose_board(
            &corners,
            &ids,
            &self.cv_board,
            &self.k,
            &self.dist,
            &mut rvec,
            &mut tvec,
            false,
        )?;
        if used < 1 || rvec.total() != 3 || tvec.total() != 3 {
            return Ok(None);
        }
        let v3 = |m: &Mat| -> Result<[f64; 3], VisionError> {
            Ok([*m.at::<f64>(0)?, *m.at::<f64>(1)?, *m.at::<f64>(2)?])
        };
        Ok(Some(BoardPose {
            rvec: v3(&rvec)?,
            tvec: v3(&tvec)?,
            ids: ids.to_vec(),
            markers_used: used,
        }))
    }

    /// Detection followed by the pad homography, as the capture code saves it.
    pub fn register(
        &self,
        bgr: &[u8],
        width: u32,
        height: u32,
    ) -> Result<Option<(BoardPose, crate::board::PadProjection)>, VisionError> {
        let Some(pose) = self.detect(bgr, width, height)? else {
            return Ok(None);
        };
        let k = [
            self.cal.fx,
            0.0,
            self.cal.cx,
            0.0,
            self.cal.fy,
            self.cal.cy,
            0.0,
            0.0,
            1.0,
        ];
        Ok(pad_homography(&k, &self.board, pose.rvec, pose.tvec).map(|h| (pose, h)))
    }
}

/// Replays the frames of a video file as a camera: BGR, as the reference's
/// `cv2.VideoCapture` delivers them; once, or in a loop.
pub struct VideoReplay {
    cap: videoio::VideoCapture,
    path: PathBuf,
    pub looping: bool,
    /// frames delivered so far
    pub frames: u64,
}

impl VideoReplay {
    pub fn open(path: &Path, looping: bool) -> Result<Self, VisionError> {
        let name = path
            .to_str()
            .ok_or_else(|| file_err(path, "path is not valid UTF-8"))?;
        if !path.is_file() {
            return Err(file_err(path, "no such video file"));
        }
        let cap = videoio::VideoCapture::from_file(name, videoio::CAP_ANY)?;
        if !cap.is_opened()? {
            return Err(file_err(
                path,
                "OpenCV cannot open this as a video (unknown container or codec)",
            ));
        }
        Ok(VideoReplay {
            cap,
            path: path.to_path_buf(),
            looping,
            frames: 0,
        })
    }

    fn read(&mut self) -> Result<Option<Mat>, VisionError> {
        let mut m = Mat::default();
        Ok((self.cap.read(&mut m)? && !m.empty()).then_some(m))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The next frame, BGR, and its width and height; `None` at the end
    /// (where a looping replay starts over instead).
    pub fn next_bgr(&mut self) -> Result<Option<(Vec<u8>, u32, u32)>, VisionError> {
        let mut m = self.read()?;
        if m.is_none() && self.looping && self.frames > 0 {
            self.cap.set(videoio::CAP_PROP_POS_FRAMES, 0.0)?;
            m = self.read()?;
        }
        let Some(m) = m else {
            return Ok(None);
        };
        if m.typ() != core::CV_8UC3 {
            return Err(VisionError::Input(format!(
                "frame {} is not 8-bit BGR (OpenCV type {})",
                self.frames,
                m.typ()
            )));
        }
        let size = m.size()?;
        let bgr = mat_bytes(&m)?;
        self.frames += 1;
        Ok(Some((bgr, size.width as u32, size.height as u32)))
    }
}
