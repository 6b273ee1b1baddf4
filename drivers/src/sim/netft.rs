//! A loopback Net F/T: speaks RDT on `127.0.0.1:<ephemeral>` (one-shot,
//! streaming, buffered, bias, stop) with a fault plan for tests: dropped,
//! delayed, truncated, oversized, duplicated and reordered replies, an
//! injected status word, a stalled ft_sequence, total silence.

use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::netft::{Command, RdtRecord, decode_request};

/// The wrench the simulated sensor feels at internal sample `k`.
pub type Signal = Box<dyn Fn(u64) -> [f64; 6] + Send>;

/// Faults applied to the replies (indices count every datagram sent).
#[derive(Clone, Debug, Default)]
pub struct FaultPlan {
    /// datagram indices (0-based) never sent
    pub drop: Vec<u64>,
    /// also never sent: every n-th datagram (0: none), as a steady loss rate
    pub drop_one_in: u64,
    pub delay: Duration,
    /// send 35-byte datagrams
    pub truncate: bool,
    /// send 37-byte datagrams
    pub oversize: bool,
    /// send every datagram twice
    pub duplicate: bool,
    /// swap each pair of consecutive stream datagrams
    pub reorder: bool,
    /// the status word of every record
    pub status: u32,
    /// ft_sequence stops advancing
    pub stall_ft_sequence: bool,
    /// answer nothing at all
    pub silent: bool,
}

pub struct SimConfig {
    pub signal: Signal,
    pub counts_per_force: f64,
    pub counts_per_torque: f64,
    /// records per second while streaming
    pub stream_rate_hz: f64,
    /// records per datagram in buffered mode (the box's `comrdtbsiz`)
    pub buffer_size: usize,
    /// the first record's rdt sequence number (the box starts at 1; near
    /// 2^32 tests the wrap-around)
    pub first_rdt_sequence: u32,
    pub faults: FaultPlan,
}

impl SimConfig {
    /// A constant wrench.
    pub fn constant(w: [f64; 6]) -> Self {
        SimConfig {
            signal: Box::new(move |_| w),
            counts_per_force: 1e6,
            counts_per_torque: 1e6,
            stream_rate_hz: 1000.0,
            buffer_size: 2,
            first_rdt_sequence: 1,
            faults: FaultPlan::default(),
        }
    }
}

struct State {
    cfg: SimConfig,
    rdt_seq: u32,
    ft_seq: u32,
    sent: u64,
    bias: [f64; 6],
    held: Option<Vec<u8>>,
    requests: Vec<(u16, u32)>,
    /// records deliberately not sent, by rdt sequence number
    dropped: Vec<u32>,
}

impl State {
    fn record(&mut self) -> RdtRecord {
        let w = (self.cfg.signal)(self.ft_seq as u64);
        let counts = std::array::from_fn(|i| {
            let cpu = if i < 3 {
                self.cfg.counts_per_force
            } else {
                self.cfg.counts_per_torque
            };
            ((w[i] - self.bias[i]) * cpu).round() as i32
        });
        let r = RdtRecord {
            rdt_sequence: self.rdt_seq,
            ft_sequence: self.ft_seq,
            status: self.cfg.faults.status,
            counts,
        };
        self.rdt_seq = self.rdt_seq.wrapping_add(1);
        if !self.cfg.faults.stall_ft_sequence {
            self.ft_seq = self.ft_seq.wrapping_add(1);
        }
        r
    }
    fn send(&mut self, sock: &UdpSocket, to: SocketAddr, records: &[RdtRecord], streaming: bool) {
        let idx = self.sent;
        self.sent += 1;
        let f = &self.cfg.faults;
        let one_in = f.drop_one_in > 0 && (idx + 1).is_multiple_of(f.drop_one_in);
        if f.silent || one_in || f.drop.contains(&idx) {
            if !f.silent {
                self.dropped.extend(records.iter().map(|r| r.rdt_sequence));
            }
            return;
        }
        let f = f.clone();
        let mut bytes: Vec<u8> = records.iter().flat_map(|r| r.encode()).collect();
        if f.truncate {
            bytes.pop();
        }
        if f.oversize {
            bytes.push(0);
        }
        if !f.delay.is_zero() {
            std::thread::sleep(f.delay);
        }
        if f.reorder && streaming {
            match self.held.take() {
                None => {
                    self.held = Some(bytes);
                    return;
                }
                Some(prev) => {
                    let _ = sock.send_to(&bytes, to);
                    let _ = sock.send_to(&prev, to);
                    return;
                }
            }
        }
        let _ = sock.send_to(&bytes, to);
        if f.duplicate {
            let _ = sock.send_to(&bytes, to);
        }
    }
}

/// A running simulator; stops when dropped.
pub struct SimNetFt {
    addr: SocketAddr,
    state: Arc<Mutex<State>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SimNetFt {
    /// Binds `127.0.0.1:0` and serves until dropped.
    pub fn start(cfg: SimConfig) -> io::Result<Self> {
        Self::start_on("127.0.0.1:0".parse().expect("addr"), cfg)
    }
    pub fn start_on(bind: SocketAddr, cfg: SimConfig) -> io::Result<Self> {
        let sock = UdpSocket::bind(bind)?;
        sock.set_read_timeout(Some(Duration::from_millis(2)))?;
        let addr = sock.local_addr()?;
        let state = Arc::new(Mutex::new(State {
            rdt_seq: cfg.first_rdt_sequence,
            cfg,
            ft_seq: 0,
            sent: 0,
            bias: [0.0; 6],
            held: None,
            requests: Vec::new(),
            dropped: Vec::new(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (st, sp) = (state.clone(), stop.clone());
        let thread = std::thread::spawn(move || serve(sock, st, sp));
        Ok(SimNetFt {
            addr,
            state,
            stop,
            thread: Some(thread),
        })
    }
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
    /// Every request received: (command, sample count).
    pub fn requests(&self) -> Vec<(u16, u32)> {
        self.state.lock().expect("sim").requests.clone()
    }
    pub fn set_faults(&self, f: FaultPlan) {
        self.state.lock().expect("sim").cfg.faults = f;
    }
    /// The rdt sequence numbers of the records deliberately dropped.
    pub fn dropped(&self) -> Vec<u32> {
        self.state.lock().expect("sim").dropped.clone()
    }
    /// Datagrams sent or deliberately dropped so far.
    pub fn datagrams(&self) -> u64 {
        self.state.lock().expect("sim").sent
    }
}

impl Drop for SimNetFt {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn serve(sock: UdpSocket, state: Arc<Mutex<State>>, stop: Arc<AtomicBool>) {
    let mut buf = [0u8; 64];
    // (peer, buffered, records left or None = until stopped)
    let mut stream: Option<(SocketAddr, bool, Option<u32>)> = None;
    let mut next = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        if let Ok((n, peer)) = sock.recv_from(&mut buf) {
            let mut st = state.lock().expect("sim");
            let Some((cmd, count)) = decode_request(&buf[..n]) else {
                continue;
            };
            st.requests.push((cmd, count));
            match cmd {
                c if c == Command::RealTime as u16 || c == Command::Buffered as u16 => {
                    let buffered = c == Command::Buffered as u16;
                    if count == 0 {
                        stream = Some((peer, buffered, None));
                        next = Instant::now();
                    } else if buffered {
                        let mut left = count as usize;
                        while left > 0 {
                            let k = left.min(st.cfg.buffer_size.max(1));
                            let recs: Vec<RdtRecord> = (0..k).map(|_| st.record()).collect();
                            st.send(&sock, peer, &recs, false);
                            left -= k;
                        }
                    } else {
                        for _ in 0..count {
                            let r = st.record();
                            st.send(&sock, peer, &[r], false);
                        }
                    }
                }
                c if c == Command::Stop as u16 => stream = None,
                c if c == Command::SetBias as u16 => {
                    let w = (st.cfg.signal)(st.ft_seq as u64);
                    st.bias = w;
                }
                _ => {} // reset latch, multi-unit: accepted, no effect here
            }
        }
        if let Some((peer, buffered, left)) = stream {
            let mut st = state.lock().expect("sim");
            let period = Duration::from_secs_f64(1.0 / st.cfg.stream_rate_hz.max(1.0));
            while Instant::now() >= next {
                let k = if buffered {
                    st.cfg.buffer_size.max(1)
                } else {
                    1
                };
                let recs: Vec<RdtRecord> = (0..k).map(|_| st.record()).collect();
                st.send(&sock, peer, &recs, true);
                next += period * k as u32;
                if let Some(l) = left {
                    if l <= 1 {
                        stream = None;
                        break;
                    }
                    stream = Some((peer, buffered, Some(l - 1)));
                }
            }
        }
    }
}

/// Serves READCALINFO (TCP) and `/netftapi2.xml` (HTTP) on loopback for
/// the calibration readers; stops when dropped.
pub struct SimCalibration {
    pub tcp_addr: SocketAddr,
    pub http_addr: SocketAddr,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl SimCalibration {
    pub fn start(
        counts_per_force: u32,
        counts_per_torque: u32,
        force_unit: u8,
        torque_unit: u8,
    ) -> io::Result<Self> {
        use std::io::{Read, Write};
        use std::net::TcpListener;
        let tcp = TcpListener::bind("127.0.0.1:0")?;
        let http = TcpListener::bind("127.0.0.1:0")?;
        tcp.set_nonblocking(true)?;
        http.set_nonblocking(true)?;
        let (tcp_addr, http_addr) = (tcp.local_addr()?, http.local_addr()?);
        let stop = Arc::new(AtomicBool::new(false));
        let s1 = stop.clone();
        let t1 = std::thread::spawn(move || {
            while !s1.load(Ordering::Relaxed) {
                match tcp.accept() {
                    Ok((mut c, _)) => {
                        let _ = c.set_nonblocking(false);
                        let mut cmd = [0u8; 20];
                        if c.read_exact(&mut cmd).is_ok() && cmd[0] == 0x01 {
                            let mut r = [0u8; 24];
                            r[0..2].copy_from_slice(&0x1234u16.to_be_bytes());
                            r[2] = force_unit;
                            r[3] = torque_unit;
                            r[4..8].copy_from_slice(&counts_per_force.to_be_bytes());
                            r[8..12].copy_from_slice(&counts_per_torque.to_be_bytes());
                            let _ = c.write_all(&r);
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(2)),
                }
            }
        });
        let s2 = stop.clone();
        let fu = crate::netft::force_unit_name(force_unit);
        let tu = crate::netft::torque_unit_name(torque_unit);
        let body = format!(
            "<?xml version=\"1.0\"?><netft><cfgcpf>{counts_per_force}</cfgcpf><cfgcpt>{counts_per_torque}</cfgcpt><scfgfu>{fu}</scfgfu><scfgtu>{tu}</scfgtu><comrdtrate>7000</comrdtrate></netft>"
        );
        let t2 = std::thread::spawn(move || {
            while !s2.load(Ordering::Relaxed) {
                match http.accept() {
                    Ok((mut c, _)) => {
                        let _ = c.set_nonblocking(false);
                        let mut req = [0u8; 1024];
                        let n = c.read(&mut req).unwrap_or(0);
                        let ok =
                            String::from_utf8_lossy(&req[..n]).starts_with("GET /netftapi2.xml");
                        let resp = if ok {
                            format!(
                                "HTTP/1.0 200 OK\r\nContent-Type: text/xml\r\nContent-Length: {}\r\n\r\n{body}",
                                body.len()
                            )
                        } else {
                            "HTTP/1.0 404 Not Found\r\nContent-Length: 0\r\n\r\n".to_string()
                        };
                        let _ = c.write_all(resp.as_bytes());
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(2)),
                }
            }
        });
        Ok(SimCalibration {
            tcp_addr,
            http_addr,
            stop,
            threads: vec![t1, t2],
        })
    }
}

impl Drop for SimCalibration {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
