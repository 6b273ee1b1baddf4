//! A kinematic Stretch: joints with limits and speeds move toward their
//! targets; commands follow ViPER's semantics (`x`, `theta` relative); the
//! status is the `robot.get_status()` subset the reference reads.

use serde_json::json;

use crate::stretch::Command;

/// One joint: position, target, speed (units/s), limits.
#[derive(Clone, Debug)]
pub struct Joint {
    pub pos: f64,
    pub target: f64,
    pub speed: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Joint {
    fn new(pos: f64, speed: f64, lo: f64, hi: f64) -> Joint {
        Joint {
            pos,
            target: pos,
            speed,
            lo,
            hi,
        }
    }
    fn step(&mut self, dt: f64) {
        let d = self.target - self.pos;
        let m = self.speed * dt;
        self.pos += d.clamp(-m, m);
    }
    fn set(&mut self, t: f64) {
        self.target = t.clamp(self.lo, self.hi);
    }
}

/// The simulated robot (RE1 limits: lift 0-1.10 m, arm 0-0.52 m).
#[derive(Clone, Debug)]
pub struct SimStretch {
    pub base_x: Joint,
    pub base_theta: Joint,
    pub lift: Joint,
    pub arm: Joint,
    pub roll: Joint,
    pub pitch: Joint,
    pub yaw: Joint,
    pub gripper: Joint,
    /// force on the fingertips (N), from a contact model of the caller
    pub gripper_effort: f64,
}

impl Default for SimStretch {
    fn default() -> Self {
        SimStretch {
            base_x: Joint::new(0.0, 0.15, f64::NEG_INFINITY, f64::INFINITY),
            base_theta: Joint::new(0.0, 0.5, f64::NEG_INFINITY, f64::INFINITY),
            lift: Joint::new(0.75, 0.15, 0.0, 1.10),
            arm: Joint::new(0.1, 0.15, 0.0, 0.52),
            roll: Joint::new(0.0, 3.0, -std::f64::consts::PI, std::f64::consts::PI),
            pitch: Joint::new(-0.3, 3.0, -1.57, 0.56),
            yaw: Joint::new(0.0, 3.0, -1.75, 4.0),
            gripper: Joint::new(55.0, 100.0, -100.0, 50.0),
            gripper_effort: 0.0,
        }
    }
}

impl SimStretch {
    /// Applies a command as ViPER's `navigate_robot_abs`.
    pub fn apply(&mut self, c: &Command) {
        if let Some(x) = c.x {
            self.base_x.target += x;
        }
        if let Some(y) = c.y {
            self.arm.set(y);
        }
        if let Some(z) = c.z {
            self.lift.set(z);
        }
        if let Some(v) = c.roll {
            self.roll.set(v);
        }
        if let Some(v) = c.pitch {
            self.pitch.set(v);
        }
        if let Some(v) = c.yaw {
            self.yaw.set(v);
        }
        if let Some(v) = c.gripper {
            self.gripper.set(v);
        }
        if let Some(t) = c.theta {
            self.base_theta.target += t;
        }
    }
    /// Advances every joint by `dt` seconds.
    pub fn step(&mut self, dt: f64) {
        for j in [
            &mut self.base_x,
            &mut self.base_theta,
            &mut self.lift,
            &mut self.arm,
            &mut self.roll,
            &mut self.pitch,
            &mut self.yaw,
            &mut self.gripper,
        ] {
            j.step(dt);
        }
    }
    /// The status dictionary (nested as stretch_body's).
    pub fn status(&self) -> serde_json::Value {
        json!({
            "base": {"x": self.base_x.pos, "theta": self.base_theta.pos.rem_euclid(std::f64::consts::TAU)},
            "lift": {"pos": self.lift.pos, "force": 0.0},
            "arm": {"pos": self.arm.pos, "force": 0.0},
            "end_of_arm": {
                "wrist_roll": {"pos": self.roll.pos, "effort": 0.0},
                "wrist_pitch": {"pos": self.pitch.pos, "effort": 0.0},
                "wrist_yaw": {"pos": self.yaw.pos, "effort": 0.0},
                "stretch_gripper": {"pos_pct": self.gripper.pos, "effort": self.gripper_effort},
            },
        })
    }
}
