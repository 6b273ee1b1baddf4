//! The grasp controller in closed loop against the robot simulator over
//! real ZeroMQ on loopback, with a contact world standing in for the
//! network: it descends to contact, centres on the target, closes, lifts
//! and rehomes; and it stops on over-force, stale status and a lost sensor.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::grasp_world;
use drivers::control::{Estimate, Estimator, Stop};
use drivers::grasp::{GraspConfig, GraspController, State};
use drivers::sim::stretch::{SimStretch, SimStretchServer};
use drivers::stretch_link::PubSubClient;

/// The shared contact world on the served simulator's robot, with an extra
/// force and a sensor failure to inject.
struct World {
    robot: Arc<Mutex<SimStretch>>,
    extra_force: f64,
    fail: bool,
}

impl Estimator for World {
    fn estimate(&mut self) -> Result<Estimate, String> {
        if self.fail {
            return Err("camera frame timed out".into());
        }
        let mut e = grasp_world(&self.robot.lock().unwrap());
        e.ft[2] += self.extra_force;
        Ok(e)
    }
}

/// Where the tracked object appears: it moves in the image as the base and arm move.
fn target(r: &SimStretch, obj: (f64, f64)) -> (f64, f64) {
    (
        56.0 + (r.base_x.pos - obj.0) * 1000.0,
        70.0 + (r.arm.pos - obj.1) * 1000.0,
    )
}

fn setup() -> (PubSubClient, SimStretchServer) {
    let mut c = PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200)).unwrap();
    let sim = SimStretchServer::start(
        c.cmd_endpoint(),
        "tcp://127.0.0.1:0",
        Duration::from_millis(10),
    )
    .unwrap();
    c.connect_status(&sim.status_endpoint).unwrap();
    c.wait_status(Duration::from_secs(5)).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let home = GraspConfig::default().home;
    c.send(&home).unwrap();
    let t0 = Instant::now();
    while (c.status().unwrap().z - 0.9).abs() > 1e-3 || (c.status().unwrap().y - 0.1).abs() > 1e-3 {
        assert!(t0.elapsed() < Duration::from_secs(10), "never reached home");
        std::thread::sleep(Duration::from_millis(10));
    }
    (c, sim)
}

#[test]
fn grasps_lifts_and_rehomes() {
    let (mut c, sim) = setup();
    let mut world = World {
        robot: sim.robot.clone(),
        extra_force: 0.0,
        fail: false,
    };
    let mut g = GraspController::new(GraspConfig::default());
    // the object sits 37 px right and 20 px below the fingertips' blobs
    let obj = (-0.037, 0.08);
    let mut visited = vec![State::Hover];
    let mut max_grip_sum = 0.0f64;
    let mut centred = None;
    let t0 = Instant::now();
    while g.state != State::Done {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "stuck in {:?}",
            g.state
        );
        let tgt = target(&sim.robot.lock().unwrap(), obj);
        let before = g.state;
        let s = g.step(&mut c, &mut world, tgt).unwrap();
        if s != *visited.last().unwrap() {
            visited.push(s);
            if s == State::Grasp {
                centred = Some(tgt);
            }
        }
        if before == State::Grasp {
            let e = world.estimate().unwrap();
            max_grip_sum = max_grip_sum.max(e.kpa.iter().map(|&v| v as f64).sum());
        }
        std::thread::sleep(Duration::from_millis(30));
    }
    assert_eq!(
        visited,
        [
            State::Hover,
            State::Approach,
            State::Grasp,
            State::Lift,
            State::Rehome,
            State::Done
        ]
    );
    // hover steps went down by 1-2 mm
    let first: Vec<f64> = g.log.iter().take(5).map(|c| c.z.unwrap()).collect();
    assert!(
        first
            .windows(2)
            .all(|w| (w[0] - w[1]) > 0.0009 && (w[0] - w[1]) < 0.0031),
        "{first:?}"
    );
    // it closed below the target before lifting, and lifted holding on
    let lift_at = g
        .log
        .iter()
        .position(|c| c.z == Some(0.9) && c.gripper.is_none())
        .unwrap();
    let last_close = g.log[..lift_at]
        .iter()
        .rev()
        .find_map(|c| c.gripper)
        .unwrap();
    assert!(last_close < -33.0, "closed to {last_close}");
    assert!(
        g.log[lift_at..g.log.len() - 1]
            .iter()
            .all(|c| c.gripper.is_none()),
        "no release while lifting"
    );
    // the object was centred between the fingertips when the grasp began
    let (tc, tr) = centred.unwrap();
    assert!(
        (tc - 56.0).abs() < 6.0 && (tr - 70.0).abs() < 6.0,
        "grasp began with the target at ({tc}, {tr})"
    );
    assert!(max_grip_sum > 0.0);
    // every command is finite and within the joints' ranges
    for c in &g.log {
        for v in [c.x, c.y, c.z, c.gripper].into_iter().flatten() {
            assert!(v.is_finite());
        }
        if let Some(z) = c.z {
            assert!((0.0..=1.1).contains(&z));
        }
    }
}

#[test]
fn stops_on_over_force_stale_status_and_lost_sensor() {
    let (mut c, sim) = setup();
    // descend into contact first
    let mut world = World {
        robot: sim.robot.clone(),
        extra_force: 0.0,
        fail: false,
    };
    let mut g = GraspController::new(GraspConfig::default());
    let t0 = Instant::now();
    while g.state == State::Hover {
        assert!(t0.elapsed() < Duration::from_secs(30));
        g.step(&mut c, &mut world, (56.0, 70.0)).unwrap();
        std::thread::sleep(Duration::from_millis(30));
    }
    let n = g.log.len();
    world.extra_force = 35.0;
    assert!(
        matches!(g.step(&mut c, &mut world, (56.0, 70.0)), Err(Stop::OverForce(f)) if f > 30.0)
    );
    assert_eq!(g.log.len(), n, "nothing sent after the over-force");
    world.extra_force = 0.0;
    world.fail = true;
    assert!(matches!(
        g.step(&mut c, &mut world, (56.0, 70.0)),
        Err(Stop::SensorLost(_))
    ));
    world.fail = false;
    sim.faults.lock().unwrap().silent = true;
    std::thread::sleep(Duration::from_millis(300));
    let e = g.step(&mut c, &mut world, (56.0, 70.0)).unwrap_err();
    assert!(e.to_string().contains("motion blocked"), "{e}");
    assert_eq!(g.log.len(), n);
}
