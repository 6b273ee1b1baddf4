//! The grasp and poke controllers on the in-process robot model with a
//! simulated clock (`StepRobot`), so runs are deterministic: each run's
//! command log is compared with a golden JSON-lines file
//! (`UPDATE_GOLDEN=1` rewrites them after an intended change). The grasp's
//! run over real ZeroMQ is in `grasp.rs`.

use std::path::PathBuf;

use crate::common::{blobs, grasp_world};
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

/// `find_peaks` as first written: the box blur and the window test pixel
/// by pixel over the whole 2-D windows (the reference's definitions).
fn naive_peaks(
    kpa: &[f32],
    w: usize,
    h: usize,
    d: usize,
    thr: f32,
    rows_only: bool,
) -> Vec<(usize, usize)> {
    let r = 5isize;
    let rx = if rows_only { 0 } else { r };
    let refl = |v: isize, n: isize| {
        let v = if v < 0 { -v } else { v };
        (if v >= n { 2 * (n - 1) - v } else { v }).clamp(0, n - 1)
    };
    let mut blur = vec![0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let mut s = 0f64;
            for dy in -r..=r {
                for dx in -rx..=rx {
                    let (yy, xx) = (refl(y + dy, h as isize), refl(x + dx, w as isize));
                    s += kpa[(yy * w as isize + xx) as usize] as f64;
                }
            }
            blur[(y * w as isize + x) as usize] = (s / ((2 * r + 1) * (2 * rx + 1)) as f64) as f32;
        }
    }
    let mut cand = Vec::new();
    let di = d as isize;
    for y in 0..h {
        for x in 0..w {
            let v = blur[y * w + x];
            let higher =
                ((y as isize - di).max(0)..=(y as isize + di).min(h as isize - 1)).any(|yy| {
                    ((x as isize - di).max(0)..=(x as isize + di).min(w as isize - 1))
                        .any(|xx| blur[yy as usize * w + xx as usize] > v)
                });
            if v > thr && !higher {
                cand.push((v, y, x));
            }
        }
    }
    cand.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut out: Vec<(usize, usize)> = Vec::new();
    for (_, y, x) in cand {
        if out
            .iter()
            .all(|&(qy, qx)| y.abs_diff(qy) > d || x.abs_diff(qx) > d)
        {
            out.push((y, x));
        }
    }
    out
}

#[test]
fn peaks_match_the_whole_window_definition() {
    // bin-valued maps (plateaus, as the network's), random blobs, both blurs
    let mut rng = tensor_free_rng(7);
    for case in 0..40 {
        let (w, h) = (20 + case % 7 * 9, 16 + case % 5 * 11);
        let mut kpa = vec![0f32; w * h];
        for _ in 0..1 + case % 4 {
            let (cx, cy, amp) = (rng() * w as f64, rng() * h as f64, 2.0 + 30.0 * rng());
            for y in 0..h {
                for x in 0..w {
                    let d2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                    let p = amp * (-d2 / 20.0).exp();
                    kpa[y * w + x] +=
                        drivers::pressure::BIN_VALUES_KPA[drivers::pressure::bin_of(p)] as f32;
                }
            }
        }
        for rows_only in [false, true] {
            let got: Vec<(usize, usize)> =
                drivers::control::find_peaks(&kpa, w, h, 6, 2.0, rows_only)
                    .iter()
                    .map(|p| (p.row, p.col))
                    .collect();
            assert_eq!(
                got,
                naive_peaks(&kpa, w, h, 6, 2.0, rows_only),
                "case {case}, rows_only {rows_only}"
            );
        }
    }
}

/// A small SplitMix64 in [0, 1) (drivers does not depend on tensor).
fn tensor_free_rng(seed: u64) -> impl FnMut() -> f64 {
    let mut z = seed;
    move || {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut x = z;
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((x ^ (x >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}
