//! What the grasp and poke controllers share: the estimator and robot
//! traits, the peak finder, the contact summary of one pressure estimate,
//! the 30 N guard and the reasons to stop.

use crate::stretch::{Command, PosDict};
use crate::stretch_link::{LinkError, PubSubClient};

/// What the estimator sees at one instant.
#[derive(Clone, Debug)]
pub struct Estimate {
    /// `height x width` pressure in kPa (bin values)
    pub kpa: Vec<f32>,
    pub width: usize,
    pub height: usize,
    /// the wrench (N, N·m), estimated or measured
    pub ft: [f64; 6],
}

pub trait Estimator {
    fn estimate(&mut self) -> Result<Estimate, String>;
}

/// The motion side the controller needs.
pub trait Robot {
    fn status(&self) -> Result<PosDict, LinkError>;
    fn send(&mut self, c: &Command) -> Result<u64, LinkError>;
    /// The controllers' fixed waits (the poke's settle times); a simulated
    /// robot advances its own clock instead of sleeping.
    fn pause(&mut self, d: std::time::Duration) {
        std::thread::sleep(d);
    }
}

impl Robot for PubSubClient {
    fn status(&self) -> Result<PosDict, LinkError> {
        PubSubClient::status(self)
    }
    fn send(&mut self, c: &Command) -> Result<u64, LinkError> {
        PubSubClient::send(self, c)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Peak {
    pub row: usize,
    pub col: usize,
    pub kpa: f32,
}

/// 11 x 11 box blur, then local maxima above `threshold` kPa at least
/// `min_distance` pixels apart (as `peak_local_max`, strongest first).
/// `rows_only`: the reference's blur, 11 taps along the rows (H) axis only,
/// which is what `cv2.blur` did to its `1 x H x W` array.
pub fn find_peaks(
    kpa: &[f32],
    w: usize,
    h: usize,
    min_distance: usize,
    threshold: f32,
    rows_only: bool,
) -> Vec<Peak> {
    let r = 5usize;
    let rx = if rows_only { 0 } else { r };
    // the box sum, separably: along each row, then down each column
    let along_rows = box_sum(kpa, w, h, rx, 1, w);
    let sums = box_sum(&along_rows, h, w, r, w, 1);
    let n = ((2 * r + 1) * (2 * rx + 1)) as f32;
    let blur: Vec<f32> = sums.iter().map(|s| s / n).collect();
    // a pixel is a peak candidate when nothing within `min_distance` (a
    // square window) is higher: the window maximum, separably
    let d = min_distance;
    let row_max = window_max(&blur, w, h, d, 1, w);
    let win_max = window_max(&row_max, h, w, d, w, 1);
    let mut cand: Vec<Peak> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = blur[y * w + x];
            if v > threshold && v >= win_max[y * w + x] {
                cand.push(Peak {
                    row: y,
                    col: x,
                    kpa: v,
                });
            }
        }
    }
    cand.sort_by(|a, b| b.kpa.total_cmp(&a.kpa));
    let mut out: Vec<Peak> = Vec::new();
    for p in cand {
        let far = out
            .iter()
            .all(|q| p.row.abs_diff(q.row) > d || p.col.abs_diff(q.col) > d);
        if far {
            out.push(p);
        }
    }
    out
}

/// OpenCV's default border (reflect-101) of index `v` in `0..n`.
fn reflect_101(v: isize, n: usize) -> usize {
    let n = n as isize;
    let v = if v < 0 { -v } else { v };
    let v = if v >= n { 2 * (n - 1) - v } else { v };
    v.clamp(0, n - 1) as usize
}

/// Sums of `2r + 1` taps along one axis of an image: `lines` lines of
/// `len` values, `step` apart within a line and `stride` between lines;
/// borders reflect-101.
fn box_sum(
    src: &[f32],
    len: usize,
    lines: usize,
    r: usize,
    step: usize,
    stride: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; src.len()];
    let r = r as isize;
    for line in 0..lines {
        for i in 0..len {
            let mut s = 0.0;
            for k in -r..=r {
                s += src[line * stride + reflect_101(i as isize + k, len) * step];
            }
            out[line * stride + i * step] = s;
        }
    }
    out
}

/// The maximum over `2d + 1` values along one axis (clipped at the
/// borders), laid out as [`box_sum`]'s.
fn window_max(
    src: &[f32],
    len: usize,
    lines: usize,
    d: usize,
    step: usize,
    stride: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; src.len()];
    for line in 0..lines {
        for i in 0..len {
            let (lo, hi) = (i.saturating_sub(d), (i + d).min(len - 1));
            out[line * stride + i * step] = (lo..=hi)
                .map(|j| src[line * stride + j * step])
                .fold(f32::NEG_INFINITY, f32::max);
        }
    }
    out
}

/// What the controllers read off one pressure estimate.
#[derive(Clone, Debug)]
pub struct Contact {
    /// sum of kPa over the pixels (the reference's `force_pred.sum()`)
    pub sum: f64,
    pub peaks: Vec<Peak>,
    /// the peaks' mean as (compared with the target's column, with its
    /// row); `None` below two peaks, where the reference computed NaN
    pub mean: Option<(f64, f64)>,
    /// kPa summed over the left and right image halves
    pub left: f64,
    pub right: f64,
}

impl Contact {
    /// `legacy`: the reference's axis swap (the mean row is compared with
    /// the target column and vice versa) and its one-axis blur.
    pub fn of(e: &Estimate, legacy: bool) -> Contact {
        let sum: f64 = e.kpa.iter().map(|&v| v as f64).sum();
        let peaks = find_peaks(&e.kpa, e.width, e.height, 20, 2.0, legacy);
        let mean = (peaks.len() >= 2).then(|| {
            let n = peaks.len() as f64;
            let col = peaks.iter().map(|p| p.col as f64).sum::<f64>() / n;
            let row = peaks.iter().map(|p| p.row as f64).sum::<f64>() / n;
            if legacy { (row, col) } else { (col, row) }
        });
        let (mut left, mut right) = (0.0, 0.0);
        for (i, &v) in e.kpa.iter().enumerate() {
            if (i % e.width.max(1)) < e.width / 2 {
                left += v as f64;
            } else {
                right += v as f64;
            }
        }
        Contact {
            sum,
            peaks,
            mean,
            left,
            right,
        }
    }
}

/// The 30 N guard on the wrench's force part.
pub fn check_force(e: &Estimate, limit: f64) -> Result<(), Stop> {
    let f = (e.ft[0] * e.ft[0] + e.ft[1] * e.ft[1] + e.ft[2] * e.ft[2]).sqrt();
    if !f.is_finite() || f > limit {
        return Err(Stop::OverForce(f));
    }
    Ok(())
}

/// Why the controller stopped.
#[derive(Debug, thiserror::Error)]
pub enum Stop {
    #[error("force {0:.1} N above the 30 N limit")]
    OverForce(f64),
    #[error("robot: {0}")]
    Robot(#[from] LinkError),
    #[error("pressure/force estimator lost: {0}")]
    SensorLost(String),
}
