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

/// The simulated robot driven in-process on a simulated clock, for
/// deterministic controller runs (the served simulator's timing depends on
/// the machine): commands apply at once, [`crate::control::Robot::pause`] and
/// [`StepRobot::tick`] advance the joints, status reads the model.
#[derive(Clone, Debug, Default)]
pub struct StepRobot {
    pub sim: SimStretch,
    /// simulated seconds since the start
    pub t: f64,
    next_id: u64,
}

impl StepRobot {
    pub fn new(sim: SimStretch) -> Self {
        StepRobot {
            sim,
            t: 0.0,
            next_id: 0,
        }
    }
    /// Advances the model by `dt` seconds in 10 ms steps.
    pub fn tick(&mut self, dt: f64) {
        let n = (dt / 0.01).round().max(1.0) as usize;
        for _ in 0..n {
            self.sim.step(dt / n as f64);
        }
        self.t += dt;
    }
}

impl crate::control::Robot for StepRobot {
    fn status(&self) -> Result<crate::stretch::PosDict, crate::stretch_link::LinkError> {
        Ok(crate::stretch::PosDict::from_status(&self.sim.status())?)
    }
    fn send(&mut self, c: &Command) -> Result<u64, crate::stretch_link::LinkError> {
        // the wire's refusal of non-finite values, without the wire
        c.to_json(self.next_id)?;
        self.sim.apply(c);
        self.next_id += 1;
        Ok(self.next_id - 1)
    }
    fn pause(&mut self, d: std::time::Duration) {
        self.tick(d.as_secs_f64());
    }
}

/// Faults the served simulator can be told to inject.
#[derive(Clone, Debug, Default)]
pub struct Faults {
    /// publish nothing (the client's status goes stale)
    pub silent: bool,
    /// the next this many status messages are not JSON
    pub malformed: usize,
    /// report the lift position as NaN (Python's `NaN` token)
    pub nan_lift: bool,
    /// the wrist roll is stuck at this angle (rad) whatever is commanded
    pub stuck_roll: Option<f64>,
    /// a slow command consumer: at most one command per status period, each
    /// taking this long (the rest queue up in ZeroMQ)
    pub command_delay: Option<std::time::Duration>,
}

/// The simulator on ZeroMQ, robot side of ViPER's PUB/SUB protocol: its
/// command subscriber connects to the desktop's publisher; its status
/// publisher is bound on 127.0.0.1 (a free port) and sends the status as
/// indented JSON with a `message_id` every `period`.
pub struct SimStretchServer {
    pub status_endpoint: String,
    pub robot: std::sync::Arc<std::sync::Mutex<SimStretch>>,
    pub faults: std::sync::Arc<std::sync::Mutex<Faults>>,
    /// `message_id`s of the commands received, in arrival order
    pub seen: std::sync::Arc<std::sync::Mutex<Vec<u64>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SimStretchServer {
    /// `status_bind`: `tcp://127.0.0.1:0` for a free port.
    pub fn start(
        cmd_endpoint: &str,
        status_bind: &str,
        period: std::time::Duration,
    ) -> Result<Self, crate::stretch_link::LinkError> {
        Self::start_with(cmd_endpoint, status_bind, period, std::time::Duration::ZERO)
    }

    /// As [`Self::start`], with the command subscriber connecting only after
    /// `subscribe_after` (a robot that joins late: status flows first).
    pub fn start_with(
        cmd_endpoint: &str,
        status_bind: &str,
        period: std::time::Duration,
        subscribe_after: std::time::Duration,
    ) -> Result<Self, crate::stretch_link::LinkError> {
        use std::sync::atomic::Ordering;
        use std::sync::{Arc, Mutex};
        use zeromq::Socket;
        let err = |what, ep: &str, e: zeromq::ZmqError| crate::stretch_link::LinkError::Socket {
            what,
            endpoint: ep.to_string(),
            msg: e.to_string(),
        };
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("a tokio runtime");
        let (mut sub, mut publ) = {
            let _in_rt = rt.enter();
            (zeromq::SubSocket::new(), zeromq::PubSocket::new())
        };
        let late = !subscribe_after.is_zero();
        let status_endpoint = rt
            .block_on(async {
                if !late {
                    sub.connect(cmd_endpoint)
                        .await
                        .map_err(|e| err("connect", cmd_endpoint, e))?;
                    sub.subscribe("")
                        .await
                        .map_err(|e| err("subscribe", cmd_endpoint, e))?;
                }
                publ.bind(status_bind)
                    .await
                    .map_err(|e| err("bind", status_bind, e))
            })?
            .to_string();
        let cmd_endpoint = cmd_endpoint.to_string();
        let robot = Arc::new(Mutex::new(SimStretch::default()));
        let faults = Arc::new(Mutex::new(Faults::default()));
        let seen = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (r, f, s, st) = (robot.clone(), faults.clone(), seen.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            rt.block_on(async move {
                let mut id = 0u64;
                let start = std::time::Instant::now();
                let mut last = start;
                let mut subscribed = !late;
                while !st.load(Ordering::Relaxed) {
                    if !subscribed && start.elapsed() >= subscribe_after {
                        // errors surface as commands never arriving
                        if sub.connect(&cmd_endpoint).await.is_ok() {
                            let _ = sub.subscribe("").await;
                        }
                        subscribed = true;
                    }
                    take_commands(&mut sub, &r, &f, &s).await;
                    let now = std::time::Instant::now();
                    let dt = now.duration_since(last).as_secs_f64();
                    last = now;
                    publish_status(&mut publ, &r, &f, dt, &mut id).await;
                    tokio::time::sleep(period).await;
                }
            })
        });
        Ok(SimStretchServer {
            status_endpoint,
            robot,
            faults,
            seen,
            stop,
            thread: Some(thread),
        })
    }
}

/// Applies the commands that arrived meanwhile (one per period when the
/// `command_delay` fault slows the robot), noting their `message_id`s.
async fn take_commands(
    sub: &mut zeromq::SubSocket,
    r: &std::sync::Mutex<SimStretch>,
    f: &std::sync::Mutex<Faults>,
    s: &std::sync::Mutex<Vec<u64>>,
) {
    use zeromq::SocketRecv;
    let slow = f.lock().unwrap_or_else(|e| e.into_inner()).command_delay;
    let mut taken = 0;
    while slow.is_none() || taken == 0 {
        let Ok(Ok(m)) = tokio::time::timeout(std::time::Duration::from_millis(1), sub.recv()).await
        else {
            break;
        };
        taken += 1;
        if let Some(d) = slow {
            tokio::time::sleep(d).await;
        }
        let text = crate::stretch_link::message_text(&m).unwrap_or_default();
        if let Ok(c) = Command::from_json(&text) {
            r.lock().unwrap_or_else(|e| e.into_inner()).apply(&c);
            if let Some(i) = crate::stretch::parse_python_json(&text)
                .ok()
                .and_then(|v| v.get("message_id").and_then(|i| i.as_u64()))
            {
                s.lock().unwrap_or_else(|e| e.into_inner()).push(i);
            }
        }
    }
}

/// Advances the joints by `dt` and publishes the status (unless the
/// `silent` fault holds it), with the faults that corrupt it.
async fn publish_status(
    publ: &mut zeromq::PubSocket,
    r: &std::sync::Mutex<SimStretch>,
    f: &std::sync::Mutex<Faults>,
    dt: f64,
    id: &mut u64,
) {
    use zeromq::SocketSend;
    let fl = f.lock().unwrap_or_else(|e| e.into_inner()).clone();
    let mut status = {
        let mut rb = r.lock().unwrap_or_else(|e| e.into_inner());
        rb.step(dt);
        if let Some(v) = fl.stuck_roll {
            rb.roll.pos = v;
            rb.roll.target = v;
        }
        rb.status()
    };
    if !fl.silent {
        status["message_id"] = json!(*id);
        let mut text = crate::stretch_link::to_json_indent4(&status);
        if fl.nan_lift {
            let pos = status["lift"]["pos"].to_string();
            text = text.replacen(&format!("\"pos\": {pos}"), "\"pos\": NaN", 1);
        }
        if fl.malformed > 0 {
            text = format!("{{\"base\": {{\"x\": {}", &text[..text.len() / 3]);
            f.lock().unwrap_or_else(|e| e.into_inner()).malformed -= 1;
        }
        let _ = publ.send(zeromq::ZmqMessage::from(text)).await;
        *id += 1;
    }
}

impl Drop for SimStretchServer {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl SimStretch {
    /// Applies a `stretch_remote` move: `x` absolute (translate by x − base
    /// x), `delta_x` only without `x`, `delta_rz` only without both.
    pub fn apply_remote(&mut self, m: &crate::stretch_link::RemoteMove) {
        match (m.x, m.delta_x, m.delta_rz) {
            (Some(x), _, _) => self.base_x.target = x,
            (None, Some(d), _) => self.base_x.target += d,
            (None, None, Some(r)) => self.base_theta.target += r,
            _ => {}
        }
        self.apply(&Command {
            y: m.y,
            z: m.z,
            roll: m.roll,
            pitch: m.pitch,
            yaw: m.yaw,
            gripper: m.gripper,
            ..Command::default()
        });
    }

    /// The 14-key compact status of the reply.
    pub fn compact_status(&self) -> serde_json::Value {
        let p = crate::stretch::PosDict::from_status(&self.status()).expect("the sim's own status");
        let m: serde_json::Map<String, serde_json::Value> = p
            .entries()
            .iter()
            .map(|(k, v)| (k.to_string(), json!(v)))
            .collect();
        serde_json::Value::Object(m)
    }
}

/// The simulator as a `stretch_remote` REP server on 127.0.0.1 (free port);
/// the joints advance in real time; `reply_delay` injects a slow reply.
pub struct SimRemoteServer {
    pub endpoint: String,
    pub reply_delay: std::sync::Arc<std::sync::Mutex<std::time::Duration>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl SimRemoteServer {
    /// `bind`: `tcp://127.0.0.1:0` for a free port.
    pub fn start(bind: &str) -> Result<Self, crate::stretch_link::LinkError> {
        use std::sync::atomic::Ordering;
        use std::sync::{Arc, Mutex};
        use zeromq::{Socket, SocketRecv, SocketSend};
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("a tokio runtime");
        let mut rep = {
            let _in_rt = rt.enter();
            zeromq::RepSocket::new()
        };
        let endpoint = rt
            .block_on(rep.bind(bind))
            .map_err(|e| crate::stretch_link::LinkError::Socket {
                what: "bind",
                endpoint: bind.into(),
                msg: e.to_string(),
            })?
            .to_string();
        let delay = Arc::new(Mutex::new(std::time::Duration::ZERO));
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (d, st) = (delay.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            rt.block_on(async move {
                let mut robot = SimStretch::default();
                let mut last = std::time::Instant::now();
                while !st.load(Ordering::Relaxed) {
                    let r = tokio::time::timeout(std::time::Duration::from_millis(20), rep.recv())
                        .await;
                    let now = std::time::Instant::now();
                    robot.step(now.duration_since(last).as_secs_f64());
                    last = now;
                    let Ok(Ok(m)) = r else { continue };
                    let req = crate::stretch_link::message_text(&m)
                        .and_then(|t| crate::stretch::parse_python_json(&t));
                    let reply = match req {
                        Ok(v) => {
                            if let Some(mv) = v.get("move") {
                                robot.apply_remote(&crate::stretch_link::RemoteMove::from_json(mv));
                            }
                            if v.get("compact_status").and_then(|c| c.as_bool()) == Some(true) {
                                robot.compact_status()
                            } else {
                                robot.status()
                            }
                        }
                        Err(e) => json!({"error": e.to_string()}),
                    };
                    let wait = *d.lock().unwrap_or_else(|e| e.into_inner());
                    tokio::time::sleep(wait).await;
                    let _ = rep.send(zeromq::ZmqMessage::from(reply.to_string())).await;
                }
            })
        });
        Ok(SimRemoteServer {
            endpoint,
            reply_delay: delay,
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for SimRemoteServer {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
