//! The Net F/T client against the loopback simulator (protocol:
//! docs/devices.md): request bytes, conversion, timeouts instead of hangs,
//! retries, malformed datagrams, buffered mode, streaming order and gaps,
//! status words.

mod proc;

use std::time::{Duration, Instant};

use drivers::netft::{
    ForceTorqueSensor, FtCalibration, FtError, NetFtClient, NetFtStream, RdtRecord, decode_records,
    encode_request,
};
use drivers::sim::netft::{FaultPlan, SimConfig, SimNetFt};

fn client(sim: &SimNetFt) -> NetFtClient {
    let mut c = NetFtClient::connect(sim.addr()).unwrap();
    c.timeout = Duration::from_millis(40);
    c
}

#[test]
fn one_shot_request_bytes_and_conversion() {
    assert_eq!(
        encode_request(2, 1),
        [0x12, 0x34, 0x00, 0x02, 0x00, 0x00, 0x00, 0x01]
    );
    let sim = SimNetFt::start(SimConfig::constant([
        1.5, -2.5, 9e-6, -7e-6, 12.345678, -1e-6,
    ]))
    .unwrap();
    let mut c = client(&sim);
    let s = c.read().unwrap();
    assert_eq!(s.counts, [1_500_000, -2_500_000, 9, -7, 12_345_678, -1]);
    let want = [1.5, -2.5, 9e-6, -7e-6, 12.345678, -1e-6];
    for (a, b) in s.wrench.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{:?}", s.wrench);
    }
    assert_eq!(sim.requests(), vec![(2, 1)]);
    // records round-trip through the wire format
    let r = RdtRecord {
        rdt_sequence: 7,
        ft_sequence: 9,
        status: 0x8000_0001,
        counts: [1, -2, 3, -4, 5, i32::MIN],
    };
    assert_eq!(decode_records(&r.encode()).unwrap(), vec![r]);
    // torque uses its own factor
    let cal = FtCalibration {
        counts_per_torque: 1e9,
        ..FtCalibration::default()
    };
    assert_eq!(
        cal.wrench(&[1_000_000, 0, 0, 1_000_000_000, 0, 0])[..4],
        [1.0, 0.0, 0.0, 1.0]
    );
}

#[test]
fn silence_times_out_instead_of_hanging_then_disconnects() {
    let sim = SimNetFt::start(SimConfig::constant([0.0; 6])).unwrap();
    sim.set_faults(FaultPlan {
        silent: true,
        ..FaultPlan::default()
    });
    let mut c = client(&sim);
    c.retries = 2;
    c.max_silent_reads = 2;
    let t0 = Instant::now();
    let e = c.read().unwrap_err();
    let took = t0.elapsed();
    assert!(matches!(e, FtError::Timeout { attempts: 3, .. }), "{e}");
    assert!(
        took >= Duration::from_millis(110) && took < Duration::from_millis(1500),
        "{took:?}"
    );
    assert!(matches!(
        c.read().unwrap_err(),
        FtError::Disconnected { count: 2, .. }
    ));
    // the fresh request of every retry reached the sensor
    assert_eq!(sim.requests().len(), 6);
}

#[test]
fn a_dropped_reply_is_retried() {
    let sim = SimNetFt::start(SimConfig::constant([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])).unwrap();
    sim.set_faults(FaultPlan {
        drop: vec![0],
        ..FaultPlan::default()
    });
    let mut c = client(&sim);
    let s = c.read().unwrap();
    assert_eq!(s.counts[0], 1_000_000);
    assert_eq!(sim.requests().len(), 2);
}

#[test]
fn malformed_datagrams_are_counted_and_ignored() {
    for plan in [
        FaultPlan {
            truncate: true,
            ..FaultPlan::default()
        },
        FaultPlan {
            oversize: true,
            ..FaultPlan::default()
        },
    ] {
        let sim = SimNetFt::start(SimConfig::constant([1.0; 6])).unwrap();
        sim.set_faults(plan);
        let mut c = client(&sim);
        c.retries = 1;
        assert!(matches!(c.read(), Err(FtError::Timeout { .. })));
        assert_eq!(c.malformed_count(), 2);
    }
    // buffered: 72 bytes are two records
    let two = [
        RdtRecord {
            rdt_sequence: 1,
            ft_sequence: 1,
            status: 0,
            counts: [1; 6],
        },
        RdtRecord {
            rdt_sequence: 2,
            ft_sequence: 2,
            status: 0,
            counts: [2; 6],
        },
    ];
    let bytes: Vec<u8> = two.iter().flat_map(|r| r.encode()).collect();
    assert_eq!(decode_records(&bytes).unwrap().len(), 2);
    assert!(matches!(
        decode_records(&bytes[..71]),
        Err(FtError::Malformed { len: 71 })
    ));
    assert!(matches!(
        decode_records(&[]),
        Err(FtError::Malformed { len: 0 })
    ));
}

#[test]
fn streaming_tracks_order_gaps_and_stops_on_drop() {
    let sim = SimNetFt::start(SimConfig {
        stream_rate_hz: 2000.0,
        ..SimConfig::constant([0.5; 6])
    })
    .unwrap();
    sim.set_faults(FaultPlan {
        reorder: true,
        drop: vec![10, 11, 12],
        ..FaultPlan::default()
    });
    let stream = NetFtStream::start(sim.addr(), FtCalibration::default(), 64).unwrap();
    let t0 = Instant::now();
    while stream.stats().received < 60 && t0.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let st = stream.stats();
    assert!(st.received >= 60, "{st:?}");
    // every swapped pair delivers one record older than the newest
    assert!(st.out_of_order >= 10, "{st:?}");
    // 3 dropped datagrams (and the reordering) show up as gaps
    assert!(st.lost >= 3, "{st:?}");
    let latest = stream.latest().unwrap();
    assert_eq!(latest.counts, [500_000; 6]);
    assert!(stream.nearest(Instant::now()).is_some());
    drop(stream);
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(sim.requests().first(), Some(&(2, 0)));
    assert_eq!(sim.requests().last(), Some(&(0, 0)), "stop sent on drop");
    // the simulator stopped streaming
    let n = sim.datagrams();
    std::thread::sleep(Duration::from_millis(30));
    assert!(sim.datagrams() - n <= 1);
}

#[test]
fn status_words_are_surfaced_and_latched() {
    let sim = SimNetFt::start(SimConfig::constant([0.0; 6])).unwrap();
    let mut c = client(&sim);
    assert_eq!(c.read().unwrap().status, 0);
    sim.set_faults(FaultPlan {
        status: 0x8000_0040,
        ..FaultPlan::default()
    });
    assert_eq!(c.read().unwrap().status, 0x8000_0040);
    sim.set_faults(FaultPlan::default());
    assert_eq!(c.read().unwrap().status, 0);
    assert_eq!(
        c.latched_status(),
        0x8000_0040,
        "the latch keeps past errors"
    );
    c.reject_bad_status = true;
    sim.set_faults(FaultPlan {
        status: 0x2,
        ..FaultPlan::default()
    });
    assert!(matches!(c.read(), Err(FtError::DeviceStatus(2))));
}

#[test]
fn bias_command_and_unreachable_port() {
    let sim = SimNetFt::start(SimConfig::constant([3.0, 2.0, 1.0, 0.3, 0.2, 0.1])).unwrap();
    let mut c = client(&sim);
    c.command(drivers::netft::Command::SetBias).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(c.read().unwrap().counts, [0; 6]);
    // nothing listening: ICMP port unreachable becomes a clear error
    let addr = sim.addr();
    drop(sim);
    let mut c = NetFtClient::connect(addr).unwrap();
    c.timeout = Duration::from_millis(30);
    c.retries = 0;
    match c.read() {
        Err(FtError::Unreachable(a)) => assert_eq!(a, addr),
        Err(FtError::Timeout { .. }) => {} // some kernels drop the ICMP reply; then it is a timeout
        other => panic!("{other:?}"),
    }
}

/// The box's own calibration, by READCALINFO and
/// by its XML page; an N-mm box is reported.
#[test]
fn calibration_from_the_box() {
    use drivers::netft::{fetch_xml_calibration, read_calinfo};
    use drivers::sim::netft::SimCalibration;
    let si = SimCalibration::start(1_000_000, 1_000_000, 2, 3).unwrap();
    let c = read_calinfo(si.tcp_addr, Duration::from_secs(1)).unwrap();
    assert_eq!(
        (
            c.counts_per_force,
            c.counts_per_torque,
            c.force_unit.as_str(),
            c.torque_unit.as_str()
        ),
        (1e6, 1e6, "N", "N-m")
    );
    assert!(c.warnings().is_empty());
    assert_eq!(
        fetch_xml_calibration(si.http_addr, Duration::from_secs(1)).unwrap(),
        c
    );
    let nmm = SimCalibration::start(1_000_000, 1_000_000_000, 2, 4).unwrap();
    let c = read_calinfo(nmm.tcp_addr, Duration::from_secs(1)).unwrap();
    assert_eq!(c.torque_unit, "N-mm");
    assert_eq!(c.warnings().len(), 2, "{:?}", c.warnings());
    assert_eq!(
        fetch_xml_calibration(nmm.http_addr, Duration::from_secs(1))
            .unwrap()
            .counts_per_torque,
        1e9
    );
    assert!(
        drivers::netft::parse_netftapi2_xml("<netft></netft>")
            .unwrap_err()
            .contains("cfgcpf")
    );
}

/// The UDP receive-buffer overflows of the whole machine (`/proc/net/snmp`):
/// datagrams the kernel dropped, which no client can tell from loss.
fn udp_rcvbuf_errors() -> Option<u64> {
    let t = std::fs::read_to_string("/proc/net/snmp").ok()?;
    let mut udp = t.lines().filter(|l| l.starts_with("Udp:"));
    let (names, values) = (udp.next()?, udp.next()?);
    let i = names.split_whitespace().position(|n| n == "RcvbufErrors")?;
    values.split_whitespace().nth(i)?.parse().ok()
}

/// The stream at the sensor's full RDT rate (7 kHz) for a while, with a
/// steady loss (every 97th datagram) and every pair swapped, across the
/// 2^32 wrap of the sequence numbers: every gap is counted exactly and the
/// memory stays flat. `NETFT_SOAK_SECONDS` sets the length (15 s here;
/// TESTING.md has a 10-minute run).
#[test]
fn stream_soak_at_full_rate_with_loss_and_reordering() {
    let secs: u64 = std::env::var("NETFT_SOAK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(15);
    let rate = 7000.0;
    let sim = SimNetFt::start(SimConfig {
        stream_rate_hz: rate,
        first_rdt_sequence: u32::MAX - (rate as u32 * secs as u32) / 2,
        ..SimConfig::constant([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    })
    .unwrap();
    sim.set_faults(FaultPlan {
        drop_one_in: 97,
        reorder: true,
        ..FaultPlan::default()
    });
    let kernel_drops = udp_rcvbuf_errors();
    let stream = NetFtStream::start(sim.addr(), FtCalibration::default(), 256).unwrap();
    let t0 = Instant::now();
    let mut rss = Vec::new();
    while t0.elapsed() < Duration::from_secs(secs) {
        std::thread::sleep(Duration::from_millis(500));
        assert_eq!(stream.latest().unwrap().counts[2], 3_000_000);
        if t0.elapsed() > Duration::from_secs(2) {
            rss.push(proc::status("VmRSS:"));
        }
    }
    let st = stream.stop();
    let kernel_drops = kernel_drops.zip(udp_rcvbuf_errors()).map(|(a, b)| b - a);
    let (first, newest) = (st.first_sequence.unwrap(), st.newest_sequence.unwrap());
    let span = newest.wrapping_sub(first) as u64 + 1;
    // the dropped records between the first and the newest received
    let expected = sim
        .dropped()
        .iter()
        .filter(|&&d| (d.wrapping_sub(first) as u64) < span)
        .count() as u64;
    eprintln!(
        "soak {secs} s: {st:?}, span {span}, {expected} dropped by the simulator, kernel drops {kernel_drops:?}, RSS {:?}..{:?} kB",
        rss.iter().min(),
        rss.iter().max()
    );
    assert!(newest < first, "the sequence wrapped during the run");
    assert!(
        st.received as f64 > 0.9 * rate * secs as f64,
        "full rate kept up: {st:?}"
    );
    assert!(
        st.out_of_order > st.received / 3,
        "every pair swapped: {st:?}"
    );
    match kernel_drops {
        Some(0) => assert_eq!(st.lost, expected, "gaps counted exactly: {st:?}"),
        // a loaded machine dropped datagrams too: those are real gaps
        Some(k) => assert!(st.lost >= expected && st.lost <= expected + k, "{st:?}"),
        None => assert!(st.lost >= expected, "{st:?}"),
    }
    assert_eq!(st.duplicates, 0);
    assert_eq!(st.malformed, 0);
    let (lo, hi) = (rss.iter().min().unwrap(), rss.iter().max().unwrap());
    assert!(hi - lo < 2048, "memory grew from {lo} to {hi} kB");
}
