//! Camera intrinsics (pinhole + Brown–Conrady k1 k2 p1 p2 k3, as OpenCV's
//! `calibrateCamera`) from the reference's `calibration_data.npz`, and
//! undistortion with precomputed maps: `cv2.undistort(img, K, dist, None,
//! K)` — new camera matrix = K, same size, bilinear, black outside.

use std::collections::BTreeMap;
use std::path::Path;

use crate::npy::{Array, FormatError, NpyError, npy_f64, npz_bytes, read_npz};

#[derive(Clone, Debug, PartialEq)]
pub struct CameraCalibration {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// k1, k2, p1, p2, k3
    pub dist: [f64; 5],
}

impl CameraCalibration {
    /// Reads `mtx` (3x3) and `dist` (1x5) from an `np.savez` file.
    pub fn from_npz(path: impl AsRef<Path>) -> Result<Self, NpyError> {
        let path = path.as_ref();
        Self::from_arrays(&read_npz(path)?).map_err(|e| NpyError::format(path, e))
    }

    /// From the arrays of a calibration file (`mtx` 3x3, `dist` 5 values).
    pub fn from_arrays(a: &BTreeMap<String, Array>) -> Result<Self, FormatError> {
        let mtx = a.get("mtx").ok_or(FormatError::Missing("mtx"))?;
        let dist = a.get("dist").ok_or(FormatError::Missing("dist"))?;
        if mtx.shape != [3, 3] {
            return Err(FormatError::Shape {
                name: "mtx",
                shape: mtx.shape.clone(),
                expected: "[3, 3]",
            });
        }
        if dist.data.len() != 5 {
            return Err(FormatError::Shape {
                name: "dist",
                shape: dist.shape.clone(),
                expected: "5 coefficients",
            });
        }
        let m = &mtx.data;
        Ok(CameraCalibration {
            fx: m[0],
            fy: m[4],
            cx: m[2],
            cy: m[5],
            dist: std::array::from_fn(|i| dist.data[i]),
        })
    }

    /// `np.savez(mtx=K, dist=d)` bytes, as the reference's calibration file
    /// (`mtx` 3x3 and `dist` 1x5, float64).
    pub fn to_npz(&self) -> Vec<u8> {
        let k = [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0];
        npz_bytes(&[
            ("mtx", npy_f64(&k, &[3, 3])),
            ("dist", npy_f64(&self.dist, &[1, 5])),
        ])
    }

    /// The forward model: ideal normalised (x, y) to distorted normalised coordinates.
    pub fn distort_normalised(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Where undistorted pixel (u, v) is sampled in the raw image.
    pub fn distort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let (x, y) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        let (xd, yd) = self.distort_normalised(x, y);
        (self.fx * xd + self.cx, self.fy * yd + self.cy)
    }

    /// The inverse: the undistorted pixel of raw pixel (u, v), by fixed-point
    /// iteration as OpenCV's `undistortPoints` (converges for these lenses
    /// within the image).
    pub fn undistort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.dist;
        let (xd, yd) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let r2 = x * x + y * y;
            let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
            let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
            let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
            x = (xd - dx) / radial;
            y = (yd - dy) / radial;
        }
        (self.fx * x + self.cx, self.fy * y + self.cy)
    }
}

/// Precomputed undistortion maps for one image size, in OpenCV's fixed
/// point (`initUndistortRectifyMap` to `CV_16SC2` + `remap` `INTER_LINEAR`):
/// sample positions rounded to 1/32 px, bilinear weights in 15-bit integers.
/// On sharp edges a float map differs from `cv2.undistort` by up to 5 grey
/// levels (measured on the chessboard views); this one agrees within 1.
pub struct Undistorter {
    pub width: usize,
    pub height: usize,
    /// raw-image tap (x0, y0) and the 1/32-px fractions of every output pixel
    map: Vec<(i32, i32, u8, u8)>,
}

/// 1/32-px steps, as OpenCV's `INTER_BITS = 5`.
const TAB: f64 = 32.0;

impl Undistorter {
    pub fn new(cal: &CameraCalibration, width: usize, height: usize) -> Self {
        let map = (0..height)
            .flat_map(|v| (0..width).map(move |u| (u, v)))
            .map(|(u, v)| {
                let (x, y) = cal.distort_pixel(u as f64, v as f64);
                // cvRound: round half to even; the saturation keeps far-off
                // samples far off (they read as border)
                let (ix, iy) = (
                    (x * TAB).round_ties_even().clamp(-1e9, 1e9) as i64,
                    (y * TAB).round_ties_even().clamp(-1e9, 1e9) as i64,
                );
                (
                    (ix >> 5) as i32,
                    (iy >> 5) as i32,
                    (ix & 31) as u8,
                    (iy & 31) as u8,
                )
            });
        Undistorter {
            width,
            height,
            map: map.collect(),
        }
    }

    /// Undistorts an interleaved image with `channels` bytes per pixel.
    /// Panics if `src` is not `width x height x channels` (the undistorter is
    /// built for one frame size).
    pub fn apply(&self, src: &[u8], channels: usize) -> Vec<u8> {
        assert_eq!(
            src.len(),
            self.width * self.height * channels,
            "image size does not match the undistorter's {}x{}",
            self.width,
            self.height
        );
        let (w, h) = (self.width as i32, self.height as i32);
        let mut out = vec![0u8; src.len()];
        for (i, &(x0, y0, ax, ay)) in self.map.iter().enumerate() {
            let (ax, ay) = (ax as i32, ay as i32);
            // the weights sum to 1 << 15 exactly (i * j * 32 for linear taps)
            let wts = [
                (32 - ax) * (32 - ay) * 32,
                ax * (32 - ay) * 32,
                (32 - ax) * ay * 32,
                ax * ay * 32,
            ];
            let taps = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
            for c in 0..channels {
                let mut acc = 0i32;
                for (&(xx, yy), &wt) in taps.iter().zip(&wts) {
                    // constant-0 border: taps outside count as black
                    if xx >= 0 && yy >= 0 && xx < w && yy < h {
                        acc += src[((yy * w + xx) as usize) * channels + c] as i32 * wt;
                    }
                }
                out[i * channels + c] = ((acc + (1 << 14)) >> 15).clamp(0, 255) as u8;
            }
        }
        out
    }
}

/// Whether a path names an image the readers take (by extension, any case:
/// .jpg, .jpeg, .png).
pub fn is_image_file(p: &std::path::Path) -> bool {
    p.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .is_some_and(|e| matches!(e.as_str(), "jpg" | "jpeg" | "png"))
}
