//! The grasp and poke controllers on the in-process robot model with a
//! simulated clock (`StepRobot`), so runs are deterministic: each run's
//! command log is compared with a golden JSON-lines file
//! (`UPDATE_GOLDEN=1` rewrites them after an intended change). The grasp's
//! run over real ZeroMQ is in `grasp.rs`.

use std::path::PathBuf;

mod common;

use common::{blobs, grasp_world};
use drivers::control::{Estimate, Estimator, Robot};
use drivers::grasp::{GraspConfig, GraspController, State};
use drivers::poke::{PokeConfig, PokeController, PokeState};
use drivers::sim::stretch::{SimStretch, StepRobot};
use drivers::stretch::Command;

/// Hands the controller one precomputed estimate.
struct Fixed(Option<Estimate>);

impl Estimator for Fixed {
    fn estimate(&mut self) -> Result<Estimate, String> {
        self.0.take().ok_or_else(|| "no frame".to_string())
    }
}

/// The poke world: the base drives toward a wall at x = 0.05 m.
fn poke_world(r: &SimStretch) -> Estimate {
    let depth = (r.base_x.pos - 0.05).max(0.0);
    blobs(4000.0 * depth, 14.0, 1500.0 * depth)
}

fn golden(name: &str, log: &[Command]) {
    let text: String = log
        .iter()
        .enumerate()
        .map(|(i, c)| c.to_json(i as u64).unwrap() + "\n")
        .collect();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name);
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &text).unwrap();
    }
    let want = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (UPDATE_GOLDEN=1 writes it)", path.display()));
    if want != text {
        let line = want
            .lines()
            .zip(text.lines())
            .position(|(a, b)| a != b)
            .unwrap_or(want.lines().count().min(text.lines().count()));
        panic!(
            "{name}: the command log differs from the golden file from line {} ({} vs {} lines)\n  golden: {:?}\n  now:    {:?}",
            line + 1,
            want.lines().count(),
            text.lines().count(),
            want.lines().nth(line),
            text.lines().nth(line)
        );
    }
}

fn assert_sane(log: &[Command]) {
    for c in log {
        for v in [c.x, c.theta, c.y, c.z, c.roll, c.pitch, c.yaw, c.gripper]
            .into_iter()
            .flatten()
        {
            assert!(v.is_finite(), "{c:?}");
        }
        assert!(c.y.is_none_or(|y| (0.0..=0.52).contains(&y)), "{c:?}");
        assert!(c.z.is_none_or(|z| (0.0..=1.1).contains(&z)), "{c:?}");
    }
}

/// Where the grasp target appears: it moves with the base and the arm.
fn grasp_target(r: &SimStretch, obj: (f64, f64)) -> (f64, f64) {
    (
        56.0 + (r.base_x.pos - obj.0) * 1000.0,
        70.0 + (r.arm.pos - obj.1) * 1000.0,
    )
}

struct GraspRun {
    visited: Vec<State>,
    /// the target's image position when the grasp began
    at_grasp: Option<(f64, f64)>,
    log: Vec<Command>,
}

fn run_grasp(cfg: GraspConfig, max_steps: usize) -> GraspRun {
    let mut robot = StepRobot::new(SimStretch::default());
    let home = cfg.home.clone();
    robot.send(&home).unwrap();
    robot.tick(5.0);
    let mut g = GraspController::new(cfg);
    let obj = (-0.037, 0.08);
    let mut run = GraspRun {
        visited: vec![State::Hover],
        at_grasp: None,
        log: Vec::new(),
    };
    for _ in 0..max_steps {
        if g.state == State::Done {
            break;
        }
        let tgt = grasp_target(&robot.sim, obj);
        let mut est = Fixed(Some(grasp_world(&robot.sim)));
        let s = g.step(&mut robot, &mut est, tgt).unwrap();
        if s != *run.visited.last().unwrap() {
            run.visited.push(s);
            if s == State::Grasp {
                run.at_grasp = Some(tgt);
            }
        }
        robot.tick(0.03);
    }
    run.log = g.log;
    run
}

#[test]
fn grasp_is_deterministic_and_matches_its_golden_log() {
    let a = run_grasp(GraspConfig::default(), 3000);
    assert_eq!(
        a.visited,
        [
            State::Hover,
            State::Approach,
            State::Grasp,
            State::Lift,
            State::Rehome,
            State::Done
        ]
    );
    let (tc, tr) = a.at_grasp.unwrap();
    assert!(
        (tc - 56.0).abs() < 6.0 && (tr - 70.0).abs() < 6.0,
        "({tc}, {tr})"
    );
    assert_sane(&a.log);
    let b = run_grasp(GraspConfig::default(), 3000);
    assert_eq!(a.log, b.log, "two seeded runs differ");
    golden("grasp_commands.jsonl", &a.log);
}

/// What the reference's swapped axes do (docs/devices.md): the peaks' mean
/// row is steered onto the target's column and the mean column onto its
/// row, so the grasp begins with the object off the fingertips' centre by
/// the blobs' (row - col) offset in both axes — here 14 px — instead of
/// between them.
#[test]
fn legacy_axis_semantics_grasp_off_centre() {
    let run = run_grasp(
        GraspConfig {
            legacy_axis_semantics: true,
            ..GraspConfig::default()
        },
        3000,
    );
    let (tc, tr) = run.at_grasp.expect("the legacy run reached the grasp");
    println!("legacy: grasp began with the target at ({tc:.1}, {tr:.1}); centre (56, 70)");
    assert!(
        (tc - 70.0).abs() < 6.0 && (tr - 56.0).abs() < 6.0,
        "({tc}, {tr})"
    );
    assert_sane(&run.log);
    golden("grasp_commands_legacy_axes.jsonl", &run.log);
}

/// The poke target on the wall: its column moves against the arm, its row
/// with the lift.
fn poke_target(r: &SimStretch, obj: (f64, f64)) -> (f64, f64) {
    (
        56.0 - (r.arm.pos - obj.0) * 1000.0,
        70.0 + (r.lift.pos - obj.1) * 1000.0,
    )
}

struct PokeRun {
    visited: Vec<PokeState>,
    steps: usize,
    log: Vec<Command>,
    aim_errors: Vec<f64>,
}

fn run_poke(cfg: PokeConfig, max_steps: usize) -> PokeRun {
    let mut robot = StepRobot::new(SimStretch::default());
    let home = cfg.home.clone();
    robot.send(&home).unwrap();
    robot.tick(5.0);
    // the object 60 px right of centre, 12 px below the contact row
    let obj = (0.1 + 0.06, robot.sim.lift.pos + 0.012);
    let mut p = PokeController::new(cfg);
    let mut run = PokeRun {
        visited: vec![PokeState::AimRobot],
        steps: 0,
        log: Vec::new(),
        aim_errors: Vec::new(),
    };
    for k in 0..max_steps {
        if p.state == PokeState::Done {
            break;
        }
        let tgt = poke_target(&robot.sim, obj);
        if p.state == PokeState::AimRobot {
            run.aim_errors.push(tgt.0 - p.cfg.aim_col);
        }
        let mut est = Fixed(Some(poke_world(&robot.sim)));
        let s = p.step(&mut robot, &mut est, tgt).unwrap();
        if s != *run.visited.last().unwrap() {
            run.visited.push(s);
        }
        robot.tick(0.03);
        run.steps = k + 1;
    }
    run.log = p.log;
    run
}

#[test]
fn poke_aims_drives_in_centres_and_presses() {
    let cfg = PokeConfig {
        aim_col: 56.0,
        ..PokeConfig::default()
    };
    let run = run_poke(cfg.clone(), 2000);
    println!("poke: {:?} in {} steps", run.visited, run.steps);
    assert_eq!(run.visited.first(), Some(&PokeState::AimRobot));
    assert_eq!(
        run.visited.last(),
        Some(&PokeState::Done),
        "{:?}",
        run.visited
    );
    // aim_robot turned the arm in 2.5 mm steps until |err| < 20
    assert!(run.aim_errors[0] > 50.0, "{:?}", run.aim_errors);
    assert!(run.aim_errors.last().unwrap().abs() < 22.5);
    // the press is the documented three moves, last
    let n = run.log.len();
    assert_eq!(
        run.log[n - 3..],
        [
            Command {
                x: Some(-0.05),
                ..Command::default()
            },
            Command {
                gripper: Some(-50.0),
                ..Command::default()
            },
            Command {
                x: Some(0.1),
                ..Command::default()
            },
        ]
    );
    assert_sane(&run.log);
    let again = run_poke(cfg, 2000);
    assert_eq!(run.log, again.log, "two seeded runs differ");
    golden("poke_commands.jsonl", &run.log);
}

#[test]
fn poke_stops_on_over_force_and_lost_sensor() {
    let mut robot = StepRobot::new(SimStretch::default());
    let mut p = PokeController::new(PokeConfig::default());
    let mut hard = blobs(100.0, 14.0, 35.0);
    hard.ft[0] = 1.0;
    let e = p
        .step(&mut robot, &mut Fixed(Some(hard)), (56.0, 70.0))
        .unwrap_err();
    assert!(e.to_string().contains("above the 30 N limit"), "{e}");
    let e = p
        .step(&mut robot, &mut Fixed(None), (56.0, 70.0))
        .unwrap_err();
    assert!(e.to_string().contains("estimator lost"), "{e}");
    assert!(p.log.is_empty(), "nothing sent after a stop");
}

/// The released constants (aim column 240 of 448, here 60 of 112) and the
/// reference's axis swap and arm sign, in the same world: it keeps
/// bouncing between navigate and aim_gripper and never presses (measured:
/// 319 aim_gripper visits in 2000 steps), where the fixed version presses
/// after 9. Evidence for which axis mapping is right (docs/devices.md), to
/// confirm on the robot.
#[test]
fn poke_with_the_reference_semantics() {
    let run = run_poke(
        PokeConfig {
            aim_col: 60.0,
            ..PokeConfig::reference()
        },
        2000,
    );
    let aims = run
        .visited
        .iter()
        .filter(|s| **s == PokeState::AimGripper)
        .count();
    println!(
        "reference poke: {} steps, {aims} aim_gripper visits",
        run.steps
    );
    assert!(aims > 100, "{aims}");
    assert!(!run.visited.contains(&PokeState::Press));
    assert_sane(&run.log);
}
