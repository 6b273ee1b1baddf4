//! The ZeroMQ Stretch link against the simulated robot on loopback
//! (drivers.md §2.7 tests 1-5): round trip, relative base moves, ordered
//! message ids, stale status blocking motion, NaN and malformed status.

use std::time::{Duration, Instant};

use drivers::sim::stretch::SimStretchServer;
use drivers::stretch::{Command, StretchError};
use drivers::stretch_link::{LinkError, PubSubClient};

fn pair() -> (PubSubClient, SimStretchServer) {
    let mut c = PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200)).unwrap();
    let sim = SimStretchServer::start(c.cmd_endpoint(), Duration::from_millis(20)).unwrap();
    c.connect_status(&sim.status_endpoint).unwrap();
    c.wait_status(Duration::from_secs(5)).unwrap();
    // the robot's command subscription settles before its status flows; give it a beat more
    std::thread::sleep(Duration::from_millis(100));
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
