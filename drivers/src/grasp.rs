//! The reference's grasp-from-clutter controller (docs/devices.md) on top
//! of a robot link and a pressure / F/T estimator
//! (the ViPER model, or a test double), with the reference's defects fixed:
//! * image axes are explicit: the peaks' mean **column** is compared with
//!   the target's column (base x), the mean **row** with its row (arm y);
//!   the reference's 3-D array made them swap (docs/devices.md). The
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

use crate::control::{Contact, Estimator, Robot, Stop, check_force};
use crate::stretch::{Command, PosDict};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    Hover,
    Approach,
    Grasp,
    Lift,
    Rehome,
    Done,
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
    /// reproduce the reference's swapped image axes (docs/devices.md)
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
