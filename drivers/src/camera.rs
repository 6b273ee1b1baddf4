//! Camera intrinsics (pinhole + Brown–Conrady k1 k2 p1 p2 k3, as OpenCV's
//! `calibrateCamera`) from the reference's `calibration_data.npz`, and
//! undistortion with precomputed maps: `cv2.undistort(img, K, dist, None,
//! K)` — new camera matrix = K, same size, bilinear, black outside.

use std::path::Path;

use crate::npy::{NpyError, npy_f64, npz_bytes, read_npz};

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
        let a = read_npz(path)?;
        let bad = |msg: String| NpyError {
            path: path.display().to_string(),
            msg,
        };
        let mtx = a.get("mtx").ok_or_else(|| bad("no `mtx` array".into()))?;
        let dist = a.get("dist").ok_or_else(|| bad("no `dist` array".into()))?;
        if mtx.shape != [3, 3] {
            return Err(bad(format!(
                "`mtx` has shape {:?}, expected [3, 3]",
                mtx.shape
            )));
        }
        if dist.data.len() != 5 {
            return Err(bad(format!(
                "`dist` has shape {:?}, expected 5 coefficients",
                dist.shape
            )));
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

/// Precomputed undistortion maps for one image size.
pub struct Undistorter {
    pub width: usize,
    pub height: usize,
    /// raw-image sample position of every output pixel
    map: Vec<(f32, f32)>,
}

impl Undistorter {
    pub fn new(cal: &CameraCalibration, width: usize, height: usize) -> Self {
        let map = (0..height)
            .flat_map(|v| (0..width).map(move |u| (u, v)))
            .map(|(u, v)| {
                let (x, y) = cal.distort_pixel(u as f64, v as f64);
                (x as f32, y as f32)
            });
        Undistorter {
            width,
            height,
            map: map.collect(),
        }
    }

    /// Undistorts an interleaved image with `channels` bytes per pixel.
    pub fn apply(&self, src: &[u8], channels: usize) -> Vec<u8> {
        assert_eq!(
            src.len(),
            self.width * self.height * channels,
            "image size does not match the undistorter's {}x{}",
            self.width,
            self.height
        );
        let (w, h) = (self.width as isize, self.height as isize);
        let mut out = vec![0u8; src.len()];
        for (i, &(x, y)) in self.map.iter().enumerate() {
            let (x0, y0) = (x.floor() as isize, y.floor() as isize);
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            // constant-0 border: taps outside count as black
            let px = |xx: isize, yy: isize, c: usize| -> f32 {
                if xx < 0 || yy < 0 || xx >= w || yy >= h {
                    0.0
                } else {
                    src[((yy * w + xx) as usize) * channels + c] as f32
                }
            };
            for c in 0..channels {
                let v = (1.0 - fy) * ((1.0 - fx) * px(x0, y0, c) + fx * px(x0 + 1, y0, c))
                    + fy * ((1.0 - fx) * px(x0, y0 + 1, c) + fx * px(x0 + 1, y0 + 1, c));
                out[i * channels + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }
}
