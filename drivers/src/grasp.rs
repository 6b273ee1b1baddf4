//! The reference's grasp-from-clutter controller (reference.md §8.1,
//! drivers.md §5.3) on top of a robot link and a pressure / F/T estimator
//! (the ViPER model, or a test double), with the reference's defects fixed:
//! * image axes are explicit: the peaks' mean **column** is compared with
//!   the target's column (base x), the mean **row** with its row (arm y);
//!   the reference's 3-D array made them swap (drivers.md §5.2). The
//!   `legacy_axis_semantics` flag reproduces the swap (and its one-axis
//!   blur) for parity; the closed-loop test shows where each one grasps;
//! * the hover step uses the parameterised vertical loop it meant to call
//!   (the released one raises `TypeError`);
//! * the object is held while lifting (the reference re-opens the gripper
//!   before rising) and released only at home;
//! * the peak finder blurs over both image axes (the reference's `cv2.blur`
//!   on a `1 x H x W` array blurred along one).
//!
//! Safety: every step reads a fresh status first (stale → stop), and stops
//! on an estimator error or when the force magnitude exceeds 30 N; no
//! command is sent after a stop, none carries a non-finite value.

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

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    Hover,
    Approach,
    Grasp,
    Lift,
    Rehome,
    Done,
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

#[derive(Clone, Debug)]
pub struct GraspConfig {
    pub home: Command,
    pub hover: (f64, f64),
    pub approach: (f64, f64),
    pub grasp: (f64, f64),
    pub slop_px: f64,
    pub close_target: f64,
    pub max_force_n: f64,
    pub lift_z: f64,
    /// reproduce the reference's swapped image axes (drivers.md §5.2)
    pub legacy_axis_semantics: bool,
}

impl Default for GraspConfig {
    fn default() -> Self {
        GraspConfig {
            home: Command {
                y: Some(0.1),
                z: Some(0.9),
                roll: Some(0.0),
                pitch: Some(-0.5),
                yaw: Some(0.0),
                gripper: Some(25.0),
                ..Command::default()
            },
            hover: (100.0, 3000.0),
            approach: (1000.0, 2000.0),
            grasp: (4000.0, 6000.0),
            slop_px: 3.0,
            close_target: -35.0,
            max_force_n: 30.0,
            lift_z: 0.9,
            legacy_axis_semantics: false,
        }
    }
}

pub struct GraspController {
    pub cfg: GraspConfig,
    pub state: State,
    /// every command sent, in order
    pub log: Vec<Command>,
}

impl GraspController {
    pub fn new(cfg: GraspConfig) -> Self {
        GraspController {
            cfg,
            state: State::Hover,
            log: Vec::new(),
        }
    }

    fn send(&mut self, robot: &mut dyn Robot, c: Command) -> Result<(), Stop> {
        robot.send(&c)?;
        self.log.push(c);
        Ok(())
    }

    /// Pressure regulation by lift height (the intended, parameterised loop).
    fn vertical(
        &mut self,
        robot: &mut dyn Robot,
        s: &PosDict,
        sum: f64,
        peaks: usize,
        range: (f64, f64),
    ) -> Result<(), Stop> {
        let dz = if sum <= 0.0 {
            -0.002
        } else if sum < range.0 || peaks < 2 {
            -0.001
        } else if sum > range.1 {
            0.001
        } else {
            return Ok(());
        };
        self.send(
            robot,
            Command {
                z: Some(s.z + dz),
                ..Command::default()
            },
        )
    }

    /// One control step towards the target at image `(col, row)`.
    pub fn step(
        &mut self,
        robot: &mut dyn Robot,
        est: &mut dyn Estimator,
        target: (f64, f64),
    ) -> Result<State, Stop> {
        let s = robot.status()?;
        let e = est.estimate().map_err(Stop::SensorLost)?;
        check_force(&e, self.cfg.max_force_n)?;
        let c = Contact::of(&e, self.cfg.legacy_axis_semantics);
        let (sum, peaks) = (c.sum, c.peaks.len());
        match self.state {
            State::Hover => {
                self.vertical(robot, &s, sum, peaks, self.cfg.hover)?;
                if sum > self.cfg.hover.0 && c.mean.is_some() {
                    self.state = State::Approach;
                }
            }
            State::Approach => {
                self.vertical(robot, &s, sum, peaks, self.cfg.approach)?;
                if let Some((mean_col, mean_row)) = c.mean {
                    let (tc, tr) = target;
                    let slop = self.cfg.slop_px;
                    let dx = if mean_col < tc - slop {
                        -0.005
                    } else if mean_col > tc + slop {
                        0.005
                    } else {
                        0.0
                    };
                    let dy = if mean_row < tr - slop {
                        -0.003
                    } else if mean_row > tr + slop {
                        0.003
                    } else {
                        0.0
                    };
                    if dx != 0.0 || dy != 0.0 {
                        self.send(
                            robot,
                            Command {
                                x: Some(dx),
                                y: Some(s.y + dy),
                                ..Command::default()
                            },
                        )?;
                    }
                    let err = ((mean_col - tc).powi(2) + (mean_row - tr).powi(2)).sqrt();
                    if err < 5.0 {
                        self.state = State::Grasp;
                    }
                }
            }
            State::Grasp => {
                let (lo, hi) = self.cfg.grasp;
                if (sum > lo && sum < hi) || s.gripper < 0.0 {
                    self.send(
                        robot,
                        Command {
                            gripper: Some(s.gripper - 2.0),
                            ..Command::default()
                        },
                    )?;
                } else {
                    self.vertical(robot, &s, sum, peaks, self.cfg.grasp)?;
                }
                if s.gripper < self.cfg.close_target {
                    self.state = State::Lift;
                }
            }
            State::Lift => {
                // hold the object while rising
                self.send(
                    robot,
                    Command {
                        z: Some(self.cfg.lift_z),
                        ..Command::default()
                    },
                )?;
                if s.z > self.cfg.lift_z - 0.01 {
                    self.state = State::Rehome;
                }
            }
            State::Rehome => {
                let home = self.cfg.home.clone();
                self.send(robot, home)?;
                self.state = State::Done;
            }
            State::Done => {}
        }
        Ok(self.state)
    }
}
