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
    let r = 5isize;
    let rx = if rows_only { 0 } else { r };
    let mut blur = vec![0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let mut s = 0.0;
            for dy in -r..=r {
                for dx in -rx..=rx {
                    // border: reflect-101, as OpenCV's default
                    let refl = |v: isize, n: isize| {
                        let v = if v < 0 { -v } else { v };
                        if v >= n { 2 * (n - 1) - v } else { v }
                    };
                    let (yy, xx) = (refl(y + dy, h as isize), refl(x + dx, w as isize));
                    s += kpa[(yy.clamp(0, h as isize - 1) * w as isize
                        + xx.clamp(0, w as isize - 1)) as usize];
                }
            }
            blur[(y * w as isize + x) as usize] = s / ((2 * r + 1) * (2 * rx + 1)) as f32;
        }
    }
    let mut cand: Vec<Peak> = Vec::new();
    let d = min_distance as isize;
    for y in 0..h {
        for x in 0..w {
            let v = blur[y * w + x];
            if v <= threshold {
                continue;
            }
            let mut is_max = true;
            'win: for yy in (y as isize - d).max(0)..=(y as isize + d).min(h as isize - 1) {
                for xx in (x as isize - d).max(0)..=(x as isize + d).min(w as isize - 1) {
                    if blur[yy as usize * w + xx as usize] > v {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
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
        let far = out.iter().all(|q| {
            (p.row as isize - q.row as isize).abs() > d
                || (p.col as isize - q.col as isize).abs() > d
        });
        if far {
            out.push(p);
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
