//! ATI Net F/T over RDT (UDP, big-endian), docs/devices.md: one-shot
//! reads with a timeout and retries (the reference blocks forever on a lost
//! reply), and a streaming mode with a receiver thread that tracks sequence
//! gaps and reordering. Status words are never dropped: every sample carries
//! its own, and the client keeps a latched OR of all of them.

use std::collections::VecDeque;
use std::io::ErrorKind;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

/// The RDT port of the box.
pub const RDT_PORT: u16 = 49152;
/// First field of every request.
pub const COMMAND_HEADER: u16 = 0x1234;
/// Bytes of one response record.
pub const RECORD_LEN: usize = 36;

/// RDT command codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u16)]
pub enum Command {
    Stop = 0x0000,
    RealTime = 0x0002,
    Buffered = 0x0003,
    MultiUnit = 0x0004,
    ResetLatch = 0x0041,
    SetBias = 0x0042,
}

/// The 8-byte request datagram.
pub fn encode_request(command: u16, sample_count: u32) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[0..2].copy_from_slice(&COMMAND_HEADER.to_be_bytes());
    b[2..4].copy_from_slice(&command.to_be_bytes());
    b[4..8].copy_from_slice(&sample_count.to_be_bytes());
    b
}

/// Parses a request; `None` if it is not 8 bytes with the right header.
pub fn decode_request(b: &[u8]) -> Option<(u16, u32)> {
    if b.len() != 8 || u16::from_be_bytes([b[0], b[1]]) != COMMAND_HEADER {
        return None;
    }
    Some((
        u16::from_be_bytes([b[2], b[3]]),
        u32::from_be_bytes([b[4], b[5], b[6], b[7]]),
    ))
}

/// One record as the box sends it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RdtRecord {
    pub rdt_sequence: u32,
    pub ft_sequence: u32,
    pub status: u32,
    pub counts: [i32; 6],
}

impl RdtRecord {
    pub fn encode(&self) -> [u8; RECORD_LEN] {
        let mut b = [0u8; RECORD_LEN];
        b[0..4].copy_from_slice(&self.rdt_sequence.to_be_bytes());
        b[4..8].copy_from_slice(&self.ft_sequence.to_be_bytes());
        b[8..12].copy_from_slice(&self.status.to_be_bytes());
        for (i, c) in self.counts.iter().enumerate() {
            b[12 + 4 * i..16 + 4 * i].copy_from_slice(&c.to_be_bytes());
        }
        b
    }
}

/// The records of one datagram: its length must be a positive multiple of 36.
pub fn decode_records(b: &[u8]) -> Result<Vec<RdtRecord>, FtError> {
    if b.is_empty() || !b.len().is_multiple_of(RECORD_LEN) {
        return Err(FtError::Malformed { len: b.len() });
    }
    let be = |o: usize| u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    Ok(b.chunks_exact(RECORD_LEN)
        .enumerate()
        .map(|(k, _)| {
            let o = k * RECORD_LEN;
            RdtRecord {
                rdt_sequence: be(o),
                ft_sequence: be(o + 4),
                status: be(o + 8),
                counts: std::array::from_fn(|i| be(o + 12 + 4 * i) as i32),
            }
        })
        .collect())
}

/// Counts per unit; the reference hard-codes 1e6 / 1e6 (N and N·m on a box
/// configured for SI units).
#[derive(Clone, Debug, PartialEq)]
pub struct FtCalibration {
    pub counts_per_force: f64,
    pub counts_per_torque: f64,
    pub force_unit: String,
    pub torque_unit: String,
}

impl Default for FtCalibration {
    fn default() -> Self {
        FtCalibration {
            counts_per_force: 1e6,
            counts_per_torque: 1e6,
            force_unit: "N".into(),
            torque_unit: "N-m".into(),
        }
    }
}

impl FtCalibration {
    /// `[Fx, Fy, Fz, Tx, Ty, Tz]` in units from counts (torques by the torque factor).
    pub fn wrench(&self, counts: &[i32; 6]) -> [f64; 6] {
        std::array::from_fn(|i| {
            counts[i] as f64
                / if i < 3 {
                    self.counts_per_force
                } else {
                    self.counts_per_torque
                }
        })
    }
}

/// One reading.
#[derive(Clone, Copy, Debug)]
pub struct FtSample {
    pub rdt_sequence: u32,
    pub ft_sequence: u32,
    pub status: u32,
    pub counts: [i32; 6],
    pub wrench: [f64; 6],
    pub t_mono: Instant,
    pub t_wall: SystemTime,
}

#[derive(Debug, thiserror::Error)]
pub enum FtError {
    #[error("no reply from the F/T sensor at {addr} after {attempts} attempt(s) of {timeout:?}")]
    Timeout {
        addr: SocketAddr,
        attempts: u32,
        timeout: Duration,
    },
    #[error("F/T datagram of {len} bytes (expected a multiple of 36)")]
    Malformed { len: usize },
    #[error("F/T calibration reply (READCALINFO): {0}")]
    CalInfo(String),
    #[error("F/T sensor at {0} is unreachable (nothing listens on that port)")]
    Unreachable(SocketAddr),
    #[error("F/T sensor at {addr} silent for {count} consecutive reads: disconnected")]
    Disconnected { addr: SocketAddr, count: u32 },
    #[error("F/T sensor reports status 0x{0:08x}")]
    DeviceStatus(u32),
    #[error("F/T I/O: {0}")]
    Io(#[from] std::io::Error),
}

/// A force/torque sensor (the real client, a simulator or a test double).
pub trait ForceTorqueSensor: Send {
    fn read(&mut self) -> Result<FtSample, FtError>;
    fn calibration(&self) -> &FtCalibration;
}

fn sample(r: &RdtRecord, cal: &FtCalibration) -> FtSample {
    FtSample {
        rdt_sequence: r.rdt_sequence,
        ft_sequence: r.ft_sequence,
        status: r.status,
        counts: r.counts,
        wrench: cal.wrench(&r.counts),
        t_mono: Instant::now(),
        t_wall: SystemTime::now(),
    }
}

fn connect(addr: impl ToSocketAddrs) -> Result<(UdpSocket, SocketAddr), FtError> {
    let addr = addr
        .to_socket_addrs()?
        .next()
        .ok_or_else(|| std::io::Error::new(ErrorKind::InvalidInput, "no address"))?;
    let bind: SocketAddr = if addr.is_ipv4() {
        "0.0.0.0:0".parse().expect("addr")
    } else {
        "[::]:0".parse().expect("addr")
    };
    let sock = UdpSocket::bind(bind)?;
    sock.connect(addr)?;
    Ok((sock, addr))
}

/// The one-shot client: one request `{0x1234, 2, 1}` per read, a timeout
/// per attempt, fresh requests on retry.
pub struct NetFtClient {
    sock: UdpSocket,
    addr: SocketAddr,
    cal: FtCalibration,
    pub timeout: Duration,
    pub retries: u32,
    /// consecutive timed-out reads after which `read` reports `Disconnected`
    pub max_silent_reads: u32,
    /// reject samples whose status is non-zero (default: deliver and latch)
    pub reject_bad_status: bool,
    silent_reads: u32,
    latched: u32,
    malformed: u64,
}

impl NetFtClient {
    pub fn connect(addr: impl ToSocketAddrs) -> Result<Self, FtError> {
        let (sock, addr) = connect(addr)?;
        Ok(NetFtClient {
            sock,
            addr,
            cal: FtCalibration::default(),
            timeout: Duration::from_millis(50),
            retries: 3,
            max_silent_reads: 5,
            reject_bad_status: false,
            silent_reads: 0,
            latched: 0,
            malformed: 0,
        })
    }
    pub fn with_calibration(mut self, cal: FtCalibration) -> Self {
        self.cal = cal;
        self
    }
    /// OR of every status word seen.
    pub fn latched_status(&self) -> u32 {
        self.latched
    }
    /// Datagrams of a wrong length seen (and ignored).
    pub fn malformed_count(&self) -> u64 {
        self.malformed
    }
    /// Sends a bare command (bias, stop, reset latch).
    pub fn command(&self, c: Command) -> Result<(), FtError> {
        self.sock.send(&encode_request(c as u16, 0))?;
        Ok(())
    }
}

impl ForceTorqueSensor for NetFtClient {
    fn read(&mut self) -> Result<FtSample, FtError> {
        self.sock.set_read_timeout(Some(self.timeout))?;
        let mut buf = [0u8; 1500];
        for _attempt in 0..=self.retries {
            self.sock
                .send(&encode_request(Command::RealTime as u16, 1))?;
            let deadline = Instant::now() + self.timeout;
            loop {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                self.sock.set_read_timeout(Some(left))?;
                match self.sock.recv(&mut buf) {
                    Ok(n) => match decode_records(&buf[..n]) {
                        Ok(recs) => {
                            let r = recs[recs.len() - 1];
                            self.silent_reads = 0;
                            self.latched |= r.status;
                            if r.status != 0 && self.reject_bad_status {
                                return Err(FtError::DeviceStatus(r.status));
                            }
                            return Ok(sample(&r, &self.cal));
                        }
                        Err(_) => self.malformed += 1,
                    },
                    Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                        break;
                    }
                    Err(e) if e.kind() == ErrorKind::ConnectionRefused => {
                        return Err(FtError::Unreachable(self.addr));
                    }
                    Err(e) => return Err(e.into()),
                }
            }
        }
        self.silent_reads += 1;
        if self.silent_reads >= self.max_silent_reads {
            return Err(FtError::Disconnected {
                addr: self.addr,
                count: self.silent_reads,
            });
        }
        Err(FtError::Timeout {
            addr: self.addr,
            attempts: self.retries + 1,
            timeout: self.timeout,
        })
    }
    fn calibration(&self) -> &FtCalibration {
        &self.cal
    }
}

/// What the streaming receiver has seen.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// records received, duplicates included
    pub received: u64,
    /// rdt sequence numbers up to the newest that never arrived (a late
    /// record that fills a gap within [`LATE_WINDOW`] is not lost)
    pub lost: u64,
    /// records that arrived after a newer one (counted, never delivered as
    /// newest)
    pub out_of_order: u64,
    /// records whose sequence number had already arrived
    pub duplicates: u64,
    pub malformed: u64,
    pub latched_status: u32,
    /// the first record's rdt sequence number, and the newest one's
    pub first_sequence: Option<u32>,
    pub newest_sequence: Option<u32>,
}

/// How far behind the newest record a late one is still recognised (and
/// its gap closed); older ones are counted late but their gap stays lost.
pub const LATE_WINDOW: u32 = 64;

/// Which recent sequence numbers arrived: bit `k` is `newest - k`. The
/// sequence wraps at 2^32 (after about a week at 7 kHz): distances are
/// taken modulo 2^32, newer meaning less than half the circle ahead.
#[derive(Clone, Copy, Debug, Default)]
struct SeqWindow {
    newest: Option<u32>,
    seen: u64,
    /// how many of `seen`'s bits are since the first record
    valid: u32,
}

/// What one record's sequence number means for the counts.
#[derive(Debug, PartialEq, Eq)]
enum Arrival {
    /// the newest so far, after this many missing ones
    Newest {
        skipped: u32,
    },
    /// older than the newest; `filled` when it closes a counted gap
    Late {
        filled: bool,
    },
    Duplicate,
}

impl SeqWindow {
    fn arrive(&mut self, seq: u32) -> Arrival {
        let Some(newest) = self.newest else {
            (self.newest, self.seen, self.valid) = (Some(seq), 1, 1);
            return Arrival::Newest { skipped: 0 };
        };
        let ahead = seq.wrapping_sub(newest);
        if ahead == 0 {
            return Arrival::Duplicate;
        }
        if ahead < 1 << 31 {
            self.seen = if ahead >= 64 { 0 } else { self.seen << ahead };
            self.seen |= 1;
            self.newest = Some(seq);
            self.valid = self.valid.saturating_add(ahead).min(64);
            return Arrival::Newest { skipped: ahead - 1 };
        }
        // older than the window, or than the first record: its gap was
        // never counted
        let behind = newest.wrapping_sub(seq);
        if behind >= LATE_WINDOW.min(self.valid) {
            return Arrival::Late { filled: false };
        }
        if self.seen >> behind & 1 == 1 {
            return Arrival::Duplicate;
        }
        self.seen |= 1 << behind;
        Arrival::Late { filled: true }
    }
}

struct Shared {
    ring: VecDeque<FtSample>,
    stats: StreamStats,
    window: SeqWindow,
}

/// Streaming mode: `{0x1234, 2, 0}`, a receiver thread, a ring of recent
/// samples; `{0x1234, 0, 0}` on drop.
pub struct NetFtStream {
    sock: UdpSocket,
    shared: Arc<Mutex<Shared>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl NetFtStream {
    pub fn start(
        addr: impl ToSocketAddrs,
        cal: FtCalibration,
        capacity: usize,
    ) -> Result<Self, FtError> {
        let (sock, _) = connect(addr)?;
        sock.set_read_timeout(Some(Duration::from_millis(20)))?;
        sock.send(&encode_request(Command::RealTime as u16, 0))?;
        let shared = Arc::new(Mutex::new(Shared {
            ring: VecDeque::with_capacity(capacity),
            stats: StreamStats::default(),
            window: SeqWindow::default(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (rsock, rshared, rstop) = (sock.try_clone()?, shared.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 65536];
            while !rstop.load(Ordering::Relaxed) {
                let n = match rsock.recv(&mut buf) {
                    Ok(n) => n,
                    Err(_) => continue,
                };
                let mut sh = rshared.lock().expect("stream state");
                match decode_records(&buf[..n]) {
                    Err(_) => sh.stats.malformed += 1,
                    Ok(recs) => {
                        for r in recs {
                            sh.stats.received += 1;
                            sh.stats.first_sequence.get_or_insert(r.rdt_sequence);
                            sh.stats.latched_status |= r.status;
                            match sh.window.arrive(r.rdt_sequence) {
                                Arrival::Newest { skipped } => {
                                    sh.stats.lost += skipped as u64;
                                    sh.stats.newest_sequence = Some(r.rdt_sequence);
                                }
                                Arrival::Late { filled } => {
                                    sh.stats.out_of_order += 1;
                                    sh.stats.lost -= filled as u64;
                                    continue;
                                }
                                Arrival::Duplicate => {
                                    sh.stats.duplicates += 1;
                                    continue;
                                }
                            }
                            if sh.ring.len() == capacity.max(1) {
                                sh.ring.pop_front();
                            }
                            sh.ring.push_back(sample(&r, &cal));
                        }
                    }
                }
            }
        });
        Ok(NetFtStream {
            sock,
            shared,
            stop,
            thread: Some(thread),
        })
    }
    pub fn latest(&self) -> Option<FtSample> {
        self.shared
            .lock()
            .expect("stream state")
            .ring
            .back()
            .copied()
    }
    /// The buffered sample closest in time to `t`.
    pub fn nearest(&self, t: Instant) -> Option<FtSample> {
        let sh = self.shared.lock().expect("stream state");
        sh.ring
            .iter()
            .min_by_key(|s| {
                if s.t_mono > t {
                    s.t_mono - t
                } else {
                    t - s.t_mono
                }
            })
            .copied()
    }
    pub fn stats(&self) -> StreamStats {
        self.shared.lock().expect("stream state").stats.clone()
    }
    /// Stops the stream and returns what it saw, all of it.
    pub fn stop(mut self) -> StreamStats {
        self.halt();
        self.stats()
    }
    fn halt(&mut self) {
        let _ = self.sock.send(&encode_request(Command::Stop as u16, 0));
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for NetFtStream {
    fn drop(&mut self) {
        self.halt();
    }
}

/// Force unit names of READCALINFO's codes.
pub fn force_unit_name(code: u8) -> &'static str {
    match code {
        1 => "lbf",
        2 => "N",
        3 => "klbf",
        4 => "kN",
        5 => "kgf",
        6 => "gf",
        _ => "?",
    }
}

/// Torque unit names of READCALINFO's codes.
pub fn torque_unit_name(code: u8) -> &'static str {
    match code {
        1 => "lbf-in",
        2 => "lbf-ft",
        3 => "N-m",
        4 => "N-mm",
        5 => "kgf-cm",
        6 => "kN-m",
        _ => "?",
    }
}

/// The TCP port of the box's calibration service.
pub const CAL_PORT: u16 = 49151;

/// READCALINFO over TCP (`addr` normally `box:49151`): 20-byte command,
/// 24-byte big-endian reply.
pub fn read_calinfo(addr: SocketAddr, timeout: Duration) -> Result<FtCalibration, FtError> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect_timeout(&addr, timeout)?;
    s.set_read_timeout(Some(timeout))?;
    let mut cmd = [0u8; 20];
    cmd[0] = 0x01;
    s.write_all(&cmd)?;
    let mut r = [0u8; 24];
    let mut got = 0;
    while got < r.len() {
        match s.read(&mut r[got..])? {
            0 => {
                return Err(FtError::CalInfo(format!(
                    "the box closed the connection after {got} of 24 bytes"
                )));
            }
            n => got += n,
        }
    }
    let header = u16::from_be_bytes([r[0], r[1]]);
    if header != COMMAND_HEADER {
        return Err(FtError::CalInfo(format!(
            "header 0x{header:04x}, expected 0x{COMMAND_HEADER:04x}"
        )));
    }
    Ok(FtCalibration {
        counts_per_force: u32::from_be_bytes([r[4], r[5], r[6], r[7]]) as f64,
        counts_per_torque: u32::from_be_bytes([r[8], r[9], r[10], r[11]]) as f64,
        force_unit: force_unit_name(r[2]).into(),
        torque_unit: torque_unit_name(r[3]).into(),
    })
}

/// The calibration from the box's `netftapi2.xml` (`cfgcpf`, `cfgcpt`, `scfgfu`, `scfgtu`).
pub fn parse_netftapi2_xml(xml: &str) -> Result<FtCalibration, String> {
    let tag = |t: &str| -> Option<String> {
        let open = format!("<{t}>");
        let s = xml.find(&open)? + open.len();
        let e = xml[s..].find(&format!("</{t}>"))? + s;
        Some(xml[s..e].trim().to_string())
    };
    let num = |t: &str| -> Result<f64, String> {
        tag(t)
            .ok_or(format!("netftapi2.xml has no <{t}>"))?
            .parse()
            .map_err(|e| format!("<{t}>: {e}"))
    };
    Ok(FtCalibration {
        counts_per_force: num("cfgcpf")?,
        counts_per_torque: num("cfgcpt")?,
        force_unit: tag("scfgfu").unwrap_or_else(|| "?".into()),
        torque_unit: tag("scfgtu").unwrap_or_else(|| "?".into()),
    })
}

/// The longest `/netftapi2.xml` reply read.
const MAX_XML_REPLY: u64 = 1 << 20;

/// Fetches `/netftapi2.xml` over plain HTTP from `addr` (the box's web server).
pub fn fetch_xml_calibration(
    addr: SocketAddr,
    timeout: Duration,
) -> Result<FtCalibration, FtError> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect_timeout(&addr, timeout)?;
    s.set_read_timeout(Some(timeout))?;
    s.write_all(format!("GET /netftapi2.xml HTTP/1.0\r\nHost: {addr}\r\n\r\n").as_bytes())?;
    // the box's file is a few kB: a server that sends more is not one
    let mut body = String::new();
    s.take(MAX_XML_REPLY).read_to_string(&mut body)?;
    let xml = body
        .split_once("\r\n\r\n")
        .map_or(body.as_str(), |(_, b)| b);
    parse_netftapi2_xml(xml).map_err(|m| {
        FtError::Io(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("{addr}: {m}"),
        ))
    })
}

impl FtCalibration {
    /// What differs from the reference's assumption (1e6 counts per N and per N·m).
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if self.counts_per_force != 1e6 || self.counts_per_torque != 1e6 {
            w.push(format!(
                "the box reports {} counts per force and {} per torque unit; the reference assumes 1e6 / 1e6",
                self.counts_per_force, self.counts_per_torque
            ));
        }
        if self.force_unit != "N" || self.torque_unit != "N-m" {
            w.push(format!(
                "the box is set to {} and {}; the reference assumes N and N-m",
                self.force_unit, self.torque_unit
            ));
        }
        w
    }
}

#[cfg(test)]
mod tests {
    use super::{Arrival, SeqWindow};

    fn counts(seqs: &[u32]) -> (u64, u64, u64) {
        let (mut w, mut lost, mut late, mut dup) = (SeqWindow::default(), 0u64, 0, 0);
        for &s in seqs {
            match w.arrive(s) {
                Arrival::Newest { skipped } => lost += skipped as u64,
                Arrival::Late { filled } => {
                    late += 1;
                    lost -= filled as u64;
                }
                Arrival::Duplicate => dup += 1,
            }
        }
        (lost, late, dup)
    }

    #[test]
    fn gaps_reordering_duplicates_and_the_wrap() {
        assert_eq!(counts(&[1, 2, 3, 5, 6]), (1, 0, 0));
        // swapped pairs: late, but nothing lost (the first pair's older
        // record predates the stream as received: late, no gap)
        assert_eq!(counts(&[2, 1, 4, 3, 6, 5]), (0, 3, 0));
        assert_eq!(counts(&[1, 2, 2, 3, 1]), (0, 0, 2));
        // across 2^32
        let m = u32::MAX;
        assert_eq!(counts(&[m - 1, m, 0, 1, 3]), (1, 0, 0));
        assert_eq!(counts(&[m, 1, 0]), (0, 1, 0));
        // a long gap, and a record too late to close its gap
        assert_eq!(counts(&[10, 1010]), (999, 0, 0));
        assert_eq!(counts(&[1, 3, 200, 2]), (197, 1, 0));
        // older than the first record: late, and no gap to close
        assert_eq!(counts(&[5, 4, 6]), (0, 1, 0));
    }
}
