//! The synthetic data's camera: the authors' `uc684` intrinsics and lens
//! distortion, scaled to the image size.

use drivers::camera::CameraCalibration;
use rayon::prelude::*;

/// The authors' `uc684` intrinsics at 640 x 480 (`calibration_data.npz`).
pub const UC684: CameraCalibration = CameraCalibration {
    fx: 347.360511624918,
    fy: 348.1418915919132,
    cx: 332.31182030160704,
    cy: 244.31440154749117,
    dist: [
        -0.31871189763716096,
        0.118669107218875,
        -0.0006858728630953806,
        0.00012234360828688803,
        -0.021080262697008238,
    ],
};

/// The camera of the synthetic data at `width x height`.
pub fn calibration(width: usize, height: usize) -> CameraCalibration {
    let (sx, sy) = (width as f64 / 640.0, height as f64 / 480.0);
    CameraCalibration {
        fx: UC684.fx * sx,
        fy: UC684.fy * sy,
        cx: UC684.cx * sx,
        cy: UC684.cy * sy,
        dist: UC684.dist,
    }
}

/// The raw-pixel → ideal-pixel map of the camera's distortion.
pub(super) fn distortion_map(cal: &CameraCalibration, w: usize, h: usize) -> Vec<(f32, f32)> {
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (u, v) = cal.undistort_pixel((i % w) as f64, (i / w) as f64);
            (u as f32 + 0.5, v as f32 + 0.5)
        })
        .collect()
}
