//! ViPER's Stretch link over ZeroMQ (pure Rust, no libzmq; docs/devices.md):
//! the desktop publishes JSON commands on its bound PUB socket (5556), the robot publishes its status at ~50 Hz on its bound
//! PUB socket (5557), each side subscribes to the other with the empty
//! topic. A background thread keeps the newest status; motion is refused
//! while it is older than 0.2 s or malformed.
//!
//! The API is blocking: the sockets live on a private tokio runtime with one
//! worker thread (which keeps their connections serviced), so callers need
//! no async code.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use zeromq::{Socket, SocketRecv, SocketSend, ZmqMessage};

use crate::stretch::{Command, PosDict, StatusCache, StretchError, parse_python_json};

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("ZeroMQ {what} {endpoint}: {msg}")]
    Socket {
        what: &'static str,
        endpoint: String,
        msg: String,
    },
    #[error(transparent)]
    Robot(#[from] StretchError),
    #[error("no status socket connected (call connect_status first)")]
    NotConnected,
    #[error("no robot subscribed to the commands on {endpoint} within {waited:?}")]
    NoSubscriber { endpoint: String, waited: Duration },
    #[error("leveling failed: {0}")]
    Level(String),
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("a tokio runtime (no I/O resources left?)")
}

fn sock_err(what: &'static str, endpoint: &str, e: impl std::fmt::Display) -> LinkError {
    LinkError::Socket {
        what,
        endpoint: endpoint.to_string(),
        msg: e.to_string(),
    }
}

/// What the status thread has seen.
#[derive(Clone, Debug, Default)]
pub struct LinkCounters {
    pub received: u64,
    /// messages that were not JSON or lacked status fields (skipped)
    pub malformed: u64,
    pub last_error: Option<String>,
}

struct Shared {
    cache: StatusCache,
    counters: LinkCounters,
}

/// The desktop side of ViPER's PUB/SUB protocol.
pub struct PubSubClient {
    // the socket before its runtime: fields drop in order. XPUB rather than
    // PUB: it hears subscriptions, so a command sent before the robot's
    // subscriber has joined is held instead of silently dropped.
    cmd: zeromq::XPubSocket,
    rt: tokio::runtime::Runtime,
    cmd_endpoint: String,
    next_id: u64,
    subscribed: bool,
    /// how long a command waits for the robot's first subscription
    pub subscribe_timeout: Duration,
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    status_thread: Option<JoinHandle<()>>,
}

impl PubSubClient {
    /// Binds the command publisher (`tcp://*:5556` on the robot network;
    /// `tcp://127.0.0.1:0` picks a free port for tests).
    pub fn bind(cmd_endpoint: &str, stale_after: Duration) -> Result<Self, LinkError> {
        let rt = runtime();
        // sockets spawn their tasks on the runtime they are made in
        let mut cmd = {
            let _in_rt = rt.enter();
            zeromq::XPubSocket::new()
        };
        let ep = rt
            .block_on(cmd.bind(cmd_endpoint))
            .map_err(|e| sock_err("bind", cmd_endpoint, e))?;
        Ok(PubSubClient {
            cmd,
            rt,
            cmd_endpoint: ep.to_string(),
            next_id: 0,
            subscribed: false,
            subscribe_timeout: Duration::from_secs(2),
            shared: Arc::new(Mutex::new(Shared {
                cache: StatusCache::new(stale_after),
                counters: LinkCounters::default(),
            })),
            stop: Arc::new(AtomicBool::new(false)),
            status_thread: None,
        })
    }

    /// The endpoint the robot's command subscriber connects to.
    pub fn cmd_endpoint(&self) -> &str {
        &self.cmd_endpoint
    }

    /// Subscribes to the robot's status publisher; a thread keeps the newest.
    pub fn connect_status(&mut self, endpoint: &str) -> Result<(), LinkError> {
        let rt = runtime();
        let mut sub = {
            let _in_rt = rt.enter();
            zeromq::SubSocket::new()
        };
        rt.block_on(async {
            sub.connect(endpoint).await?;
            sub.subscribe("").await
        })
        .map_err(|e| sock_err("connect", endpoint, e))?;
        let (shared, stop) = (self.shared.clone(), self.stop.clone());
        self.status_thread = Some(std::thread::spawn(move || {
            rt.block_on(async move {
                while !stop.load(Ordering::Relaxed) {
                    let Ok(r) = tokio::time::timeout(Duration::from_millis(50), sub.recv()).await
                    else {
                        continue;
                    };
                    let now = Instant::now();
                    let mut s = shared.lock().unwrap_or_else(|e| e.into_inner());
                    match r {
                        Ok(msg) => {
                            let parsed = message_text(&msg)
                                .and_then(|t| parse_python_json(&t))
                                .and_then(|v| PosDict::from_status(&v));
                            match parsed {
                                Ok(p) => {
                                    s.cache.update(p, now);
                                    s.counters.received += 1;
                                }
                                Err(e) => {
                                    s.counters.malformed += 1;
                                    s.counters.last_error = Some(e.to_string());
                                }
                            }
                        }
                        Err(e) => s.counters.last_error = Some(e.to_string()),
                    }
                }
            })
        }));
        Ok(())
    }

    /// The newest status, if fresh.
    pub fn status(&self) -> Result<PosDict, LinkError> {
        if self.status_thread.is_none() {
            return Err(LinkError::NotConnected);
        }
        let s = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        Ok(s.cache.fresh(Instant::now())?.clone())
    }

    /// Waits up to `timeout` for a fresh status.
    pub fn wait_status(&self, timeout: Duration) -> Result<PosDict, LinkError> {
        let t0 = Instant::now();
        loop {
            match self.status() {
                Ok(p) => return Ok(p),
                Err(e) if t0.elapsed() >= timeout => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
    }

    pub fn counters(&self) -> LinkCounters {
        self.shared
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .counters
            .clone()
    }

    /// Reads subscription messages for up to `wait` (XPUB records a
    /// subscriber's topics only as they are read); true once any robot
    /// subscriber has joined.
    fn hear_subscriptions(&mut self, wait: Duration) -> bool {
        let t0 = Instant::now();
        loop {
            let left = wait
                .saturating_sub(t0.elapsed())
                .max(Duration::from_millis(1));
            let (rt, cmd) = (&self.rt, &mut self.cmd);
            // the timer needs the runtime's context: build it inside
            match rt.block_on(async { tokio::time::timeout(left, cmd.recv()).await }) {
                Ok(Ok(m)) => {
                    if m.get(0).is_some_and(|f| f.first() == Some(&1)) {
                        self.subscribed = true;
                    }
                }
                _ => return self.subscribed,
            }
            if self.subscribed && t0.elapsed() >= wait {
                return true;
            }
        }
    }

    /// Waits until the robot's command subscriber has joined.
    pub fn wait_subscribed(&mut self, timeout: Duration) -> Result<(), LinkError> {
        let t0 = Instant::now();
        while !self.hear_subscriptions(Duration::from_millis(10)) {
            if t0.elapsed() >= timeout {
                return Err(LinkError::NoSubscriber {
                    endpoint: self.cmd_endpoint.clone(),
                    waited: timeout,
                });
            }
        }
        Ok(())
    }

    /// The reference's `level_robot`: wrist and gripper to zero, one second
    /// to get there, then a fresh status must show |roll|, |pitch|, |yaw|
    /// <= `eps_rpy` rad and |gripper| <= `eps_grip` pct.
    pub fn level(&mut self, eps_rpy: f64, eps_grip: f64) -> Result<PosDict, LinkError> {
        self.send(&Command {
            roll: Some(0.0),
            pitch: Some(0.0),
            yaw: Some(0.0),
            gripper: Some(0.0),
            ..Command::default()
        })?;
        std::thread::sleep(Duration::from_secs(1));
        let s = self.status()?;
        let mut bad = Vec::new();
        for (name, v) in [("roll", s.roll), ("pitch", s.pitch), ("yaw", Some(s.yaw))] {
            if let Some(v) = v
                && (v.is_nan() || v.abs() > eps_rpy)
            {
                bad.push(format!("{name} is {v:.3} rad (limit {eps_rpy})"));
            }
        }
        if s.gripper.is_nan() || s.gripper.abs() > eps_grip {
            bad.push(format!(
                "gripper is {:.2} pct (limit {eps_grip})",
                s.gripper
            ));
        }
        if bad.is_empty() {
            Ok(s)
        } else {
            Err(LinkError::Level(bad.join(", ")))
        }
    }

    /// Sends a command (with the next `message_id`); refused while the
    /// robot's status is stale or missing; held until the robot's command
    /// subscriber has joined (up to `subscribe_timeout`). Returns the id.
    pub fn send(&mut self, c: &Command) -> Result<u64, LinkError> {
        self.status()?;
        self.hear_subscriptions(Duration::ZERO);
        if !self.subscribed {
            self.wait_subscribed(self.subscribe_timeout)?;
        }
        let id = self.next_id;
        let body = c.to_json(id)?;
        self.rt
            .block_on(self.cmd.send(ZmqMessage::from(body)))
            .map_err(|e| sock_err("send", &self.cmd_endpoint, e))?;
        self.next_id += 1;
        Ok(id)
    }
}

impl Drop for PubSubClient {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.status_thread.take() {
            let _ = t.join();
        }
    }
}

/// A message's frames joined as UTF-8 text (the JSON of either protocol).
pub fn message_text(m: &ZmqMessage) -> Result<String, StretchError> {
    let bytes: Vec<u8> = m.iter().flat_map(|f| f.to_vec()).collect();
    String::from_utf8(bytes).map_err(|e| StretchError::Json(e.to_string()))
}

/// JSON as Python's `json.dumps(d, indent=4)` lays it out.
pub fn to_json_indent4(v: &serde_json::Value) -> String {
    let mut buf = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut buf, fmt);
    serde::Serialize::serialize(v, &mut ser).expect("a JSON value serialises");
    String::from_utf8(buf).expect("serde_json writes UTF-8")
}

/// A `stretch_remote` move (docs/devices.md): unlike ViPER's protocol,
/// `x` is absolute; `delta_x` / `delta_rz` are relative base motions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RemoteMove {
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub z: Option<f64>,
    pub delta_x: Option<f64>,
    pub delta_rz: Option<f64>,
    pub roll: Option<f64>,
    pub pitch: Option<f64>,
    pub yaw: Option<f64>,
    pub gripper: Option<f64>,
}

impl RemoteMove {
    pub fn fields(&self) -> [(&'static str, Option<f64>); 9] {
        [
            ("x", self.x),
            ("y", self.y),
            ("z", self.z),
            ("delta_x", self.delta_x),
            ("delta_rz", self.delta_rz),
            ("roll", self.roll),
            ("pitch", self.pitch),
            ("yaw", self.yaw),
            ("gripper", self.gripper),
        ]
    }
    pub fn from_json(v: &serde_json::Value) -> RemoteMove {
        let g = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
        RemoteMove {
            x: g("x"),
            y: g("y"),
            z: g("z"),
            delta_x: g("delta_x"),
            delta_rz: g("delta_rz"),
            roll: g("roll"),
            pitch: g("pitch"),
            yaw: g("yaw"),
            gripper: g("gripper"),
        }
    }
}

/// The `stretch_remote` client: REQ with a receive timeout; after a
/// timeout the socket is dropped and a fresh one made on the next call
/// (a REQ socket cannot send again before it has received).
pub struct RemoteClient {
    sock: Option<zeromq::ReqSocket>,
    rt: tokio::runtime::Runtime,
    pub endpoint: String,
    pub timeout: Duration,
}

impl RemoteClient {
    /// `timeout`: the reference's 800 ms.
    pub fn new(endpoint: &str, timeout: Duration) -> Self {
        RemoteClient {
            sock: None,
            rt: runtime(),
            endpoint: endpoint.to_string(),
            timeout,
        }
    }

    /// One request: an optional move and the status (14-key compact dict
    /// or the full status) in reply.
    pub fn request(
        &mut self,
        mv: Option<&RemoteMove>,
        compact: bool,
    ) -> Result<serde_json::Value, LinkError> {
        let mut body = serde_json::Map::new();
        if let Some(m) = mv {
            let mut d = serde_json::Map::new();
            for (k, v) in m.fields() {
                if let Some(v) = v {
                    if !v.is_finite() {
                        return Err(StretchError::NonFinite { key: k, value: v }.into());
                    }
                    d.insert(k.into(), v.into());
                }
            }
            body.insert("move".into(), d.into());
        }
        body.insert("compact_status".into(), compact.into());
        let text = serde_json::Value::Object(body).to_string();
        if self.sock.is_none() {
            let mut s = {
                let _in_rt = self.rt.enter();
                zeromq::ReqSocket::new()
            };
            self.rt
                .block_on(s.connect(&self.endpoint))
                .map_err(|e| sock_err("connect", &self.endpoint, e))?;
            self.sock = Some(s);
        }
        let sock = self.sock.as_mut().expect("made above");
        let (timeout, ep) = (self.timeout, self.endpoint.clone());
        let r = self.rt.block_on(async {
            sock.send(ZmqMessage::from(text))
                .await
                .map_err(|e| sock_err("send", &ep, e))?;
            match tokio::time::timeout(timeout, sock.recv()).await {
                Ok(Ok(m)) => Ok(m),
                Ok(Err(e)) => Err(sock_err("receive", &ep, e)),
                Err(_) => Err(LinkError::Socket {
                    what: "receive",
                    endpoint: ep.clone(),
                    msg: format!("no reply within {timeout:?}"),
                }),
            }
        });
        match r {
            Ok(m) => Ok(parse_python_json(&message_text(&m)?)?),
            Err(e) => {
                // lazy pirate: a new socket next time
                if let Some(s) = self.sock.take() {
                    let _in_rt = self.rt.enter();
                    drop(s);
                }
                Err(e)
            }
        }
    }
}

impl Drop for RemoteClient {
    fn drop(&mut self) {
        if let Some(s) = self.sock.take() {
            let _in_rt = self.rt.enter();
            drop(s);
        }
    }
}
