//! The ZeroMQ Stretch link against the simulated robot on loopback
//! (protocol: docs/devices.md): round trip, relative base moves, ordered
//! message ids, stale status blocking motion, NaN and malformed status,
//! leveling, a late robot subscriber, the REQ/REP timeout and a status
//! publisher restart. Test 10, interop with pyzmq, is in `pyzmq_interop.rs`.

mod proc;

use std::time::{Duration, Instant};

use drivers::sim::stretch::SimStretchServer;
use drivers::stretch::{Command, StretchError};
use drivers::stretch_link::{LinkError, PubSubClient};

fn pair() -> (PubSubClient, SimStretchServer) {
    let mut c = PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200)).unwrap();
    let sim = SimStretchServer::start(
        c.cmd_endpoint(),
        "tcp://127.0.0.1:0",
        Duration::from_millis(20),
    )
    .unwrap();
    c.connect_status(&sim.status_endpoint).unwrap();
    c.wait_status(Duration::from_secs(5)).unwrap();
    (c, sim)
}

fn wait_until(c: &PubSubClient, what: &str, f: impl Fn(&drivers::stretch::PosDict) -> bool) {
    let t0 = Instant::now();
    loop {
        if let Ok(p) = c.status()
            && f(&p)
        {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn commands_move_the_robot_and_ids_arrive_in_order() {
    let (mut c, sim) = pair();
    c.send(&Command {
        z: Some(0.8),
        ..Default::default()
    })
    .unwrap();
    wait_until(&c, "lift at 0.8", |p| (p.z - 0.8).abs() < 1e-3);
    // x is relative: two +0.02 moves end at 0.04
    for _ in 0..2 {
        c.send(&Command {
            x: Some(0.02),
            ..Default::default()
        })
        .unwrap();
    }
    wait_until(&c, "base at 0.04", |p| (p.x - 0.04).abs() < 1e-3);
    let seen = sim.seen.lock().unwrap().clone();
    assert_eq!(seen, vec![0, 1, 2], "message ids in order, none lost");
    assert!(c.counters().received > 10);
}

#[test]
fn stale_status_blocks_motion() {
    let (mut c, sim) = pair();
    sim.faults.lock().unwrap().silent = true;
    std::thread::sleep(Duration::from_millis(300));
    match c.send(&Command {
        z: Some(0.5),
        ..Default::default()
    }) {
        Err(LinkError::Robot(StretchError::Stale { .. })) => {}
        other => panic!("expected a stale-status refusal, got {other:?}"),
    }
    sim.faults.lock().unwrap().silent = false;
    c.wait_status(Duration::from_secs(5)).unwrap();
    c.send(&Command {
        z: Some(0.5),
        ..Default::default()
    })
    .unwrap();
}

#[test]
fn nan_and_malformed_status() {
    let (c, sim) = pair();
    sim.faults.lock().unwrap().nan_lift = true;
    wait_until(&c, "a NaN lift", |p| p.z.is_nan());
    sim.faults.lock().unwrap().nan_lift = false;
    let before = c.counters().malformed;
    sim.faults.lock().unwrap().malformed = 5;
    let t0 = Instant::now();
    while c.counters().malformed < before + 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "malformed messages not counted"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // skipped, and the link carries on with good messages
    wait_until(&c, "a good status again", |p| p.z.is_finite());
    assert!(c.counters().last_error.is_some());
}

mod remote {
    use super::*;
    use drivers::sim::stretch::SimRemoteServer;
    use drivers::stretch_link::{RemoteClient, RemoteMove};

    fn poll(c: &mut RemoteClient, key: &str, want: f64) {
        let t0 = Instant::now();
        loop {
            let s = c.request(None, true).unwrap();
            if (s[key].as_f64().unwrap() - want).abs() < 1e-3 {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{key} never reached {want}: {s}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn absolute_x_relative_delta_and_compact_status() {
        let sim = SimRemoteServer::start("tcp://127.0.0.1:0").unwrap();
        let mut c = RemoteClient::new(&sim.endpoint, Duration::from_millis(800));
        let full = c.request(None, false).unwrap();
        assert!(
            full["end_of_arm"]["stretch_gripper"]["pos_pct"].is_number(),
            "{full}"
        );
        let mv = |x: Option<f64>, dx: Option<f64>| RemoteMove {
            x,
            delta_x: dx,
            z: Some(0.6),
            ..Default::default()
        };
        // x is absolute here: twice 0.03 ends at 0.03
        c.request(Some(&mv(Some(0.03), None)), true).unwrap();
        c.request(Some(&mv(Some(0.03), None)), true).unwrap();
        poll(&mut c, "x", 0.03);
        poll(&mut c, "z", 0.6);
        // delta_x is relative
        c.request(Some(&mv(None, Some(0.02))), true).unwrap();
        poll(&mut c, "x", 0.05);
        let s = c.request(None, true).unwrap();
        assert_eq!(s.as_object().unwrap().len(), 14);
    }

    #[test]
    fn a_late_reply_times_out_and_the_next_call_recovers() {
        let sim = SimRemoteServer::start("tcp://127.0.0.1:0").unwrap();
        let mut c = RemoteClient::new(&sim.endpoint, Duration::from_millis(300));
        c.request(None, true).unwrap();
        *sim.reply_delay.lock().unwrap() = Duration::from_millis(1000);
        let e = c.request(None, true).unwrap_err();
        assert!(e.to_string().contains("no reply within"), "{e}");
        *sim.reply_delay.lock().unwrap() = Duration::ZERO;
        // the server is still busy with the late reply for a moment; then a fresh socket works
        std::thread::sleep(Duration::from_millis(900));
        let t0 = Instant::now();
        loop {
            match c.request(None, true) {
                Ok(s) => {
                    assert!(s["z"].is_number());
                    break;
                }
                Err(e) => assert!(
                    t0.elapsed() < Duration::from_secs(5),
                    "never recovered: {e}"
                ),
            }
        }
        let bad = RemoteMove {
            z: Some(f64::NAN),
            ..Default::default()
        };
        assert!(
            c.request(Some(&bad), true).is_err(),
            "NaN is refused before sending"
        );
    }
}

#[test]
fn leveling_passes_at_zero_and_names_a_stuck_wrist() {
    let (mut c, sim) = pair();
    let s = c.level(0.1, 0.5).unwrap();
    assert!(s.yaw.abs() <= 0.1 && s.gripper.abs() <= 0.5);
    sim.faults.lock().unwrap().stuck_roll = Some(0.2);
    let e = c.level(0.1, 0.5).unwrap_err().to_string();
    assert!(
        e.contains("leveling failed: roll is 0.200 rad (limit 0.1)"),
        "{e}"
    );
}

/// The robot's status flows before its command subscriber joins: the first
/// command is held until the subscription is heard, not dropped as a plain
/// PUB socket would drop it.
#[test]
fn a_command_before_the_robot_subscribes_is_held() {
    let mut c = PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200)).unwrap();
    let sim = SimStretchServer::start_with(
        c.cmd_endpoint(),
        "tcp://127.0.0.1:0",
        Duration::from_millis(20),
        Duration::from_millis(400),
    )
    .unwrap();
    c.connect_status(&sim.status_endpoint).unwrap();
    c.wait_status(Duration::from_secs(5)).unwrap();
    let t0 = Instant::now();
    c.send(&Command {
        z: Some(0.8),
        ..Default::default()
    })
    .unwrap();
    assert!(
        t0.elapsed() > Duration::from_millis(100),
        "held until the robot subscribed"
    );
    wait_until(&c, "lift at 0.8", |p| (p.z - 0.8).abs() < 1e-3);
    assert_eq!(sim.seen.lock().unwrap().clone(), vec![0]);
    // a robot that never subscribes is an error naming the endpoint
    let mut lonely = PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200)).unwrap();
    lonely.subscribe_timeout = Duration::from_millis(200);
    lonely.connect_status(&sim.status_endpoint).unwrap();
    lonely.wait_status(Duration::from_secs(5)).unwrap();
    let e = lonely.send(&Command::default()).unwrap_err().to_string();
    assert!(
        e.contains("no robot subscribed") && e.contains(lonely.cmd_endpoint()),
        "{e}"
    );
}

/// The robot's status publisher goes away and comes back on the same
/// port: the subscriber reconnects by itself and status resumes.
#[test]
fn status_resumes_after_a_publisher_restart() {
    let (c, sim) = pair();
    let ep = sim.status_endpoint.clone();
    let before = c.counters().received;
    drop(sim);
    std::thread::sleep(Duration::from_millis(300));
    assert!(c.status().is_err(), "stale while the publisher is down");
    let sim2 = SimStretchServer::start(c.cmd_endpoint(), &ep, Duration::from_millis(20)).unwrap();
    assert_eq!(sim2.status_endpoint, ep);
    c.wait_status(Duration::from_secs(10))
        .expect("status resumed after the restart");
    assert!(c.counters().received > before);
}

/// A robot that consumes commands slowly: they queue up and are applied in
/// order, none lost, while its status stays fresh enough to keep sending.
#[test]
fn a_slow_command_consumer_gets_every_command_in_order() {
    let (mut c, sim) = pair();
    sim.faults.lock().unwrap().command_delay = Some(Duration::from_millis(30));
    for _ in 0..15 {
        c.send(&Command {
            x: Some(0.01),
            ..Default::default()
        })
        .unwrap();
    }
    wait_until(&c, "base at 0.15", |p| (p.x - 0.15).abs() < 1e-3);
    assert_eq!(
        sim.seen.lock().unwrap().clone(),
        (0..15).collect::<Vec<u64>>()
    );
}

/// The link through many cycles of a robot that stalls (publishes nothing
/// past the staleness limit) and whose publisher restarts on the same port:
/// every stall refuses motion, every restart resumes status by itself,
/// commands sent while fresh all arrive in order, and threads and memory
/// stay flat. `STRETCH_SOAK_CYCLES` sets the count (8 here; TESTING.md has
/// a longer run).
#[test]
fn the_link_survives_many_stalls_and_restarts() {
    let cycles: usize = std::env::var("STRETCH_SOAK_CYCLES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    let (mut c, mut sim) = pair();
    let ep = sim.status_endpoint.clone();
    let mut marks = Vec::new();
    let mut sent = 0u64;
    for cycle in 0..cycles {
        // fresh: commands go through, in order
        let first = sent;
        for _ in 0..3 {
            c.send(&Command {
                z: Some(0.5 + 0.01 * (sent % 10) as f64),
                ..Default::default()
            })
            .unwrap();
            sent += 1;
        }
        let t0 = Instant::now();
        while (sim.seen.lock().unwrap().len() as u64) < sent - first {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "cycle {cycle}: commands lost"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        let seen = sim.seen.lock().unwrap().clone();
        assert_eq!(seen, (first..sent).collect::<Vec<_>>(), "cycle {cycle}");
        // a stall: motion refused
        sim.faults.lock().unwrap().silent = true;
        std::thread::sleep(Duration::from_millis(300));
        match c.send(&Command {
            z: Some(0.5),
            ..Default::default()
        }) {
            Err(LinkError::Robot(StretchError::Stale { .. })) => {}
            other => panic!("cycle {cycle}: expected a stale refusal, got {other:?}"),
        }
        sim.faults.lock().unwrap().silent = false;
        c.wait_status(Duration::from_secs(5)).unwrap();
        // a restart on the same port
        drop(sim);
        std::thread::sleep(Duration::from_millis(100));
        sim = SimStretchServer::start(c.cmd_endpoint(), &ep, Duration::from_millis(20)).unwrap();
        c.wait_subscribed(Duration::from_secs(10)).unwrap();
        c.wait_status(Duration::from_secs(10))
            .unwrap_or_else(|e| panic!("cycle {cycle}: no status after the restart: {e}"));
        marks.push((proc::status("Threads:"), proc::status("VmRSS:")));
    }
    eprintln!("{cycles} cycles: (threads, RSS kB) per cycle {marks:?}");
    let later = &marks[marks.len().min(2)..];
    if let (Some(a), Some(b)) = (later.first(), later.last()) {
        assert!(b.0 <= a.0 + 1, "threads grew: {marks:?}");
        assert!(b.1 < a.1 + 4096, "memory grew: {marks:?}");
    }
}
