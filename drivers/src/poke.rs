//! The reference's poke controller (`demo/poke_demo.py`, docs/devices.md):
//! turn the arm until the tracked target is centred, drive the base forward
//! until the fingertips touch, centre the contact on the target, then press
//! the gripper against it. On the same [`Robot`] and [`Estimator`] as the
//! grasp controller ([`crate::control`]), with the same safety (fresh status, 30 N, no
//! non-finite command) and these fixes:
//! * below two peaks the reference's means were NaN, so its error was NaN
//!   and NaN moves could be sent; here the step goes back to `navigate`
//!   without moving;
//! * the aiming column is the image centre (`aim_col`, 224 for 448 px); the
//!   reference hard-codes 240, kept as [`PokeConfig::reference`];
//! * left/right balance turns only when one side carries more pressure (the
//!   reference turned on ties too);
//! * `aim_gripper` moves the arm by `-k_p` per px of column error, the sign
//!   `angle_robot` uses; the reference's `+k_p` drives the contact away from
//!   the target in any world where `angle_robot` converges (kept under
//!   `legacy_axis_semantics`; to be confirmed on the robot);
//! * image axes are explicit, or swapped as the reference with
//!   `legacy_axis_semantics` (see [`crate::grasp`]).
//!
//! The tracker (CSRT, with the LK fallback) belongs to the caller: each
//! step takes the target's image position.

use std::time::Duration;

use crate::control::{Contact, Estimator, Robot, Stop, check_force};
use crate::stretch::Command;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PokeState {
    AimRobot,
    Navigate,
    AimGripper,
    Press,
    Done,
}

#[derive(Clone, Debug)]
pub struct PokeConfig {
    pub home: Command,
    /// image column the target is turned to
    pub aim_col: f64,
    /// `aim_gripper`'s pressure band and dead zone (px)
    pub aim_band: (f64, f64),
    pub aim_eps: f64,
    /// proportional gain (m per px) of the contact-to-target moves
    pub k_p: f64,
    pub max_force_n: f64,
    pub legacy_axis_semantics: bool,
}

impl Default for PokeConfig {
    fn default() -> Self {
        PokeConfig {
            home: Command {
                y: Some(0.1),
                roll: Some(0.0),
                pitch: Some(0.0),
                yaw: Some(std::f64::consts::FRAC_PI_2),
                gripper: Some(20.0),
                ..Command::default()
            },
            aim_col: 224.0,
            aim_band: (500.0, 600.0),
            aim_eps: 5.0,
            k_p: 5e-5,
            max_force_n: 30.0,
            legacy_axis_semantics: false,
        }
    }
}

impl PokeConfig {
    /// The released demo's constants, axis swap included.
    pub fn reference() -> Self {
        PokeConfig {
            aim_col: 240.0,
            legacy_axis_semantics: true,
            ..PokeConfig::default()
        }
    }
}

pub struct PokeController {
    pub cfg: PokeConfig,
    pub state: PokeState,
    /// every command sent, in order
    pub log: Vec<Command>,
}

impl PokeController {
    pub fn new(cfg: PokeConfig) -> Self {
        PokeController {
            cfg,
            state: PokeState::AimRobot,
            log: Vec::new(),
        }
    }

    fn send(&mut self, robot: &mut dyn Robot, c: Command) -> Result<(), Stop> {
        robot.send(&c)?;
        self.log.push(c);
        Ok(())
    }

    /// Turns the arm toward the target column; returns the column error.
    fn angle_robot(&mut self, robot: &mut dyn Robot, y: f64, target_col: f64) -> Result<f64, Stop> {
        let err = target_col - self.cfg.aim_col;
        let dy = if err > 2.0 {
            0.0025
        } else if err < -2.0 {
            -0.0025
        } else {
            0.0
        };
        if dy != 0.0 {
            self.send(
                robot,
                Command {
                    y: Some(y + dy),
                    ..Command::default()
                },
            )?;
        }
        robot.pause(Duration::from_millis(250));
        Ok(err)
    }

    /// Back off, regulate the pressure by the base, centre the contact on
    /// the target, balance the fingertips; press once centred.
    fn aim_gripper(
        &mut self,
        robot: &mut dyn Robot,
        c: &Contact,
        (tc, tr): (f64, f64),
    ) -> Result<(), Stop> {
        self.send(
            robot,
            Command {
                x: Some(-0.02),
                ..Command::default()
            },
        )?;
        robot.pause(Duration::from_secs(1));
        let (lo, hi) = self.cfg.aim_band;
        let dx = if c.sum <= 0.0 || c.sum < lo || c.peaks.len() < 2 {
            0.001
        } else if c.sum > hi {
            -0.001
        } else {
            0.0
        };
        if dx != 0.0 {
            self.send(
                robot,
                Command {
                    x: Some(dx),
                    ..Command::default()
                },
            )?;
        }
        let Some((mc, mr)) = c.mean else {
            // the reference's NaN error: back to driving in
            self.state = PokeState::Navigate;
            return Ok(());
        };
        // (mc, mr) are compared with the target's (col, row); under the
        // legacy semantics they are the swapped means, as the reference
        let (err_col, err_row) = (mc - tc, mr - tr);
        let eps = self.cfg.aim_eps;
        let s = robot.status()?;
        // the reference's `y += err * k_p` turns the arm away from the
        // target, against angle_robot's own sign; the fixed version
        // turns toward it (the toy world converges only this way)
        let y_gain = if self.cfg.legacy_axis_semantics {
            self.cfg.k_p
        } else {
            -self.cfg.k_p
        };
        let mut m = Command::default();
        if err_col.abs() > eps {
            m.y = Some(s.y + err_col * y_gain);
        }
        if err_row.abs() > eps {
            m.z = Some(s.z + err_row * self.cfg.k_p);
        }
        if m != Command::default() {
            self.send(robot, m)?;
        }
        // balance the two fingertips
        if c.left != c.right {
            let sign = if c.left > c.right { 1.0 } else { -1.0 };
            self.send(
                robot,
                Command {
                    theta: Some(0.005 * sign),
                    ..Command::default()
                },
            )?;
            self.send(
                robot,
                Command {
                    yaw: Some(s.yaw - 0.03 * sign),
                    ..Command::default()
                },
            )?;
        }
        self.state = if err_row.abs() < 8.0 && err_col.abs() < 8.0 {
            PokeState::Press
        } else {
            PokeState::Navigate
        };
        Ok(())
    }

    /// Back off, close the gripper, drive through the target.
    fn press(&mut self, robot: &mut dyn Robot) -> Result<(), Stop> {
        for (c, wait) in [
            (
                Command {
                    x: Some(-0.05),
                    ..Command::default()
                },
                1.0,
            ),
            (
                Command {
                    gripper: Some(-50.0),
                    ..Command::default()
                },
                1.0,
            ),
            (
                Command {
                    x: Some(0.1),
                    ..Command::default()
                },
                2.0,
            ),
        ] {
            self.send(robot, c)?;
            robot.pause(Duration::from_secs_f64(wait));
        }
        self.state = PokeState::Done;
        Ok(())
    }

    /// One control step toward the target at image `(col, row)`.
    pub fn step(
        &mut self,
        robot: &mut dyn Robot,
        est: &mut dyn Estimator,
        target: (f64, f64),
    ) -> Result<PokeState, Stop> {
        let s = robot.status()?;
        let e = est.estimate().map_err(Stop::SensorLost)?;
        check_force(&e, self.cfg.max_force_n)?;
        let c = Contact::of(&e, self.cfg.legacy_axis_semantics);
        let tc = target.0;
        match self.state {
            PokeState::AimRobot => {
                let err = self.angle_robot(robot, s.y, tc)?;
                if err.abs() < 20.0 {
                    self.state = PokeState::Navigate;
                }
            }
            PokeState::Navigate => {
                if c.sum > 1000.0 || (c.sum > 200.0 && c.peaks.len() >= 2) {
                    self.state = PokeState::AimGripper;
                } else {
                    self.angle_robot(robot, s.y, tc)?;
                    self.send(
                        robot,
                        Command {
                            x: Some(0.005),
                            ..Command::default()
                        },
                    )?;
                }
            }
            PokeState::AimGripper => self.aim_gripper(robot, &c, target)?,
            PokeState::Press => self.press(robot)?,
            PokeState::Done => {}
        }
        Ok(self.state)
    }
}
