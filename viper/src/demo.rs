//! `viper demo grasp|poke`: the network in the robot's loop. Camera frames
//! go through the trained network into the grasp or poke controller
//! (`drivers::grasp`, `drivers::poke`), which drives the robot over its
//! link; each frame's latency is kept and reported.
//!
//! `--simulate SEED` closes the loop without hardware: the robot simulator
//! serves the link on loopback, and the camera renders the synthetic
//! generator's lab scene with the fingertips as deep in the surface as the
//! simulator's joints put them (a table below for the grasp, a wall ahead
//! for the poke).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use drivers::camera::{CameraCalibration, Undistorter};
use drivers::control::{Estimate, Estimator, Robot, Stop};
use drivers::grasp::{GraspConfig, GraspController};
use drivers::poke::{PokeConfig, PokeController};
use drivers::sim::stretch::{SimStretch, SimStretchServer};
use drivers::source::{CameraSource, Frame, SourceError};
use drivers::stretch::Command;
use drivers::stretch_link::PubSubClient;
use nn::{Ctx, Viper};
use tensor::{Tensor, no_grad};

use crate::data::to_network_input;
use crate::eval::argmax_bins;
use crate::metrics::BIN_VALUES_KPA;
use crate::synth::LiveScene;

/// The pressure grid the controllers' constants are set for: the authors'
/// network output, 448 x 448. A network trained at another size has its map
/// resampled (nearest) to it, so sums and peak distances keep their meaning.
pub const CONTROL_GRID: usize = 448;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Task {
    /// descend to the table, centre on the target, close, lift, rehome
    Grasp,
    /// turn to the target, drive to contact, centre, press
    Poke,
}

/// Where one frame's time went.
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameLatency {
    /// waiting for and reading the frame (rendering it, in simulation)
    pub capture: Duration,
    /// undistortion, resizing, the network, the arg-max
    pub network: Duration,
}

/// The estimator of the controllers, backed by the network: a frame in,
/// the pressure map (bin values in kPa, on [`CONTROL_GRID`]) and the F/T
/// estimate out.
pub struct NetworkEstimator {
    model: Viper,
    size: usize,
    camera: Box<dyn CameraSource>,
    calibration: Option<CameraCalibration>,
    undistorter: Option<Undistorter>,
    pub latency: Vec<FrameLatency>,
}

impl NetworkEstimator {
    pub fn new(
        model: Viper,
        size: usize,
        camera: Box<dyn CameraSource>,
        calibration: Option<CameraCalibration>,
    ) -> Self {
        NetworkEstimator {
            model,
            size,
            camera,
            calibration,
            undistorter: None,
            latency: Vec::new(),
        }
    }

    /// One frame through the network: `size x size` kPa and the F/T.
    pub fn run(&mut self, f: &Frame) -> (Vec<f32>, [f64; 6]) {
        let (w, h) = (f.width as usize, f.height as usize);
        let bgr = match &self.calibration {
            Some(c) => {
                if self
                    .undistorter
                    .as_ref()
                    .is_none_or(|u| (u.width, u.height) != (w, h))
                {
                    self.undistorter = Some(Undistorter::new(c, w, h));
                }
                self.undistorter
                    .as_ref()
                    .expect("made above")
                    .apply(&f.bgr, 3)
            }
            None => f.bgr.clone(),
        };
        let s = self.size;
        let x = Tensor::from_vec(to_network_input(&bgr, w, h, s), &[1, 3, s, s]);
        let out = no_grad(|| self.model.forward(&x, 0.0, &mut Ctx::eval()));
        let kpa = argmax_bins(&out.seg)
            .iter()
            .map(|&b| BIN_VALUES_KPA[b] as f32)
            .collect();
        let ft = out.ft.to_vec_f64();
        (kpa, std::array::from_fn(|i| ft[i]))
    }
}

/// `size x size` resampled (nearest) to `grid x grid`.
fn to_grid(kpa: &[f32], size: usize, grid: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(grid * grid);
    for y in 0..grid {
        let sy = y * size / grid;
        for x in 0..grid {
            out.push(kpa[sy * size + x * size / grid]);
        }
    }
    out
}

impl Estimator for NetworkEstimator {
    fn estimate(&mut self) -> Result<Estimate, String> {
        let t0 = Instant::now();
        let f = self.camera.grab().map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        let (kpa, ft) = self.run(&f);
        self.latency.push(FrameLatency {
            capture: t1 - t0,
            network: t1.elapsed(),
        });
        Ok(Estimate {
            kpa: to_grid(&kpa, self.size, CONTROL_GRID),
            width: CONTROL_GRID,
            height: CONTROL_GRID,
            ft,
        })
    }
}

/// The simulated world of a task: how deep (mm) the fingertips are in the
/// surface for the simulator's joints.
#[derive(Clone, Copy, Debug)]
pub struct SimWorld {
    pub task: Task,
    /// grasp: the table's lift height (m); poke: the wall's base position (m)
    pub surface: f64,
}

impl SimWorld {
    /// 9 mm below the grasp's home height, or 11 mm ahead of the base.
    pub fn for_task(task: Task) -> SimWorld {
        let surface = match task {
            Task::Grasp => GraspConfig::default().home.z.unwrap_or(0.9) - 0.009,
            Task::Poke => 0.011,
        };
        SimWorld { task, surface }
    }

    pub fn depth_mm(&self, r: &SimStretch) -> f64 {
        match self.task {
            Task::Grasp => (self.surface - r.lift.pos) * 1000.0,
            Task::Poke => (r.base_x.pos - self.surface) * 1000.0,
        }
    }
}

/// The simulated camera: the live scene as deep as the robot is pressing.
pub struct SimCamera {
    pub scene: LiveScene,
    pub robot: Arc<Mutex<SimStretch>>,
    pub world: SimWorld,
    /// the indentation (mm) the newest frame shows
    pub seen: Arc<Mutex<f64>>,
    frames: u64,
}

impl SimCamera {
    pub fn new(scene: LiveScene, robot: Arc<Mutex<SimStretch>>, world: SimWorld) -> Self {
        SimCamera {
            scene,
            robot,
            world,
            seen: Arc::new(Mutex::new(f64::NAN)),
            frames: 0,
        }
    }
}

impl CameraSource for SimCamera {
    fn grab(&mut self) -> Result<Frame, SourceError> {
        let depth = {
            let r = self.robot.lock().unwrap_or_else(|e| e.into_inner());
            self.world.depth_mm(&r)
        };
        let (bgr, _) = self.scene.frame(depth, self.frames);
        *self.seen.lock().unwrap_or_else(|e| e.into_inner()) = depth;
        self.frames += 1;
        let (w, h) = self.scene.size();
        Ok(Frame {
            bgr,
            width: w as u32,
            height: h as u32,
            t_ms: drivers::source::now_ms(),
        })
    }
}

/// Where the demo's frames and robot come from.
pub enum Setup {
    /// the robot simulator on loopback and the rendered scene of `seed`
    Simulate {
        seed: u64,
        width: usize,
        height: usize,
    },
    /// a camera spec (`drivers::source::open`) and the robot's status
    /// publisher, with the camera's calibration when there is one
    Robot {
        camera: String,
        status: String,
        cmd_bind: String,
        calibration: Option<PathBuf>,
    },
}

pub struct DemoOptions {
    pub task: Task,
    pub weights: PathBuf,
    pub setup: Setup,
    /// the tracked target's place on the control grid (column, row); the
    /// tracker is not part of this program
    pub target: (f64, f64),
    pub max_steps: usize,
    /// the camera's rate: a step waits for the next frame time
    pub rate_hz: f64,
    pub out: Option<PathBuf>,
    /// of the network's products
    pub precision: crate::network::Precision,
}

/// One control step as it went.
#[derive(Clone, Debug)]
pub struct StepRecord {
    pub state: String,
    pub lift: f64,
    pub base_x: f64,
    /// the fingertips' true indentation in the step's frame (simulation only)
    pub true_depth_mm: Option<f64>,
    pub latency: FrameLatency,
    pub control: Duration,
}

/// What a demo did.
pub struct DemoReport {
    pub steps: Vec<StepRecord>,
    /// why it ended early (a controller stop), if it did
    pub stopped: Option<String>,
    pub done: bool,
}

impl DemoReport {
    /// Median and 95th percentile (ms) of the per-frame latencies.
    pub fn latency_summary(&self) -> String {
        let ms = |f: &dyn Fn(&StepRecord) -> Duration| {
            let mut v: Vec<f64> = self
                .steps
                .iter()
                .map(|s| f(s).as_secs_f64() * 1e3)
                .collect();
            v.sort_by(f64::total_cmp);
            let at = |q: f64| {
                v.get(((v.len() as f64 - 1.0) * q).round() as usize)
                    .copied()
            };
            (at(0.5).unwrap_or(0.0), at(0.95).unwrap_or(0.0))
        };
        let (c50, c95) = ms(&|s| s.latency.capture);
        let (n50, n95) = ms(&|s| s.latency.network);
        let (k50, k95) = ms(&|s| s.control);
        let (t50, t95) = ms(&|s| s.latency.capture + s.latency.network + s.control);
        format!(
            "latency per frame over {} frames (median / 95th percentile, ms): capture {c50:.1} / {c95:.1}, \
             network {n50:.1} / {n95:.1}, control (with its settle waits) {k50:.1} / {k95:.1}, total {t50:.1} / {t95:.1}",
            self.steps.len()
        )
    }

    /// The first step in `state`, if any.
    pub fn first_in(&self, state: &str) -> Option<&StepRecord> {
        self.steps.iter().find(|s| s.state == state)
    }

    fn csv(&self) -> String {
        let mut t = String::from(
            "step,state,lift_m,base_x_m,true_depth_mm,capture_ms,network_ms,control_ms\n",
        );
        for (k, s) in self.steps.iter().enumerate() {
            let _ = writeln!(
                t,
                "{k},{},{:.5},{:.5},{},{:.2},{:.2},{:.2}",
                s.state,
                s.lift,
                s.base_x,
                s.true_depth_mm.map_or(String::new(), |d| format!("{d:.3}")),
                s.latency.capture.as_secs_f64() * 1e3,
                s.latency.network.as_secs_f64() * 1e3,
                s.control.as_secs_f64() * 1e3
            );
        }
        t
    }
}

/// The grasp or the poke controller behind one step function.
enum Controller {
    Grasp(GraspController),
    Poke(PokeController),
}

impl Controller {
    fn new(task: Task) -> Controller {
        match task {
            Task::Grasp => Controller::Grasp(GraspController::new(GraspConfig::default())),
            Task::Poke => Controller::Poke(PokeController::new(PokeConfig::default())),
        }
    }
    fn home(&self) -> Command {
        match self {
            Controller::Grasp(g) => g.cfg.home.clone(),
            Controller::Poke(p) => p.cfg.home.clone(),
        }
    }
    /// One step; the state it is in after it, and whether it is done.
    fn step(
        &mut self,
        robot: &mut dyn Robot,
        est: &mut dyn Estimator,
        target: (f64, f64),
    ) -> Result<(String, bool), Stop> {
        Ok(match self {
            Controller::Grasp(g) => {
                let s = g.step(robot, est, target)?;
                (format!("{s:?}"), s == drivers::grasp::State::Done)
            }
            Controller::Poke(p) => {
                let s = p.step(robot, est, target)?;
                (format!("{s:?}"), s == drivers::poke::PokeState::Done)
            }
        })
    }
}

/// Runs the demo: home, then control steps at the camera's rate until the
/// controller is done, stops, or `max_steps` have run.
pub fn run(o: &DemoOptions) -> Result<DemoReport> {
    // the network runs on this thread, inside the scope: weights rounded once
    o.precision.run(|| run_loop(o))
}

fn run_loop(o: &DemoOptions) -> Result<DemoReport> {
    let (model, trained) = crate::forward::load_model(&o.weights, tensor::DType::F32)?;
    let size = trained.unwrap_or(448);
    if !(o.rate_hz > 0.0 && o.rate_hz.is_finite()) {
        bail!("--rate {}: expected a positive frame rate", o.rate_hz);
    }
    let mut link = PubSubClient::bind(
        match &o.setup {
            Setup::Simulate { .. } => "tcp://127.0.0.1:0",
            Setup::Robot { cmd_bind, .. } => cmd_bind,
        },
        Duration::from_millis(200),
    )?;
    let (camera, calibration, sim): (Box<dyn CameraSource>, _, _) = match &o.setup {
        Setup::Simulate {
            seed,
            width,
            height,
        } => {
            let server = SimStretchServer::start(
                link.cmd_endpoint(),
                "tcp://127.0.0.1:0",
                Duration::from_millis(10),
            )?;
            link.connect_status(&server.status_endpoint)?;
            let world = SimWorld::for_task(o.task);
            let scene = LiveScene::new(*width, *height, *seed);
            let cal = scene.calibration();
            let cam = SimCamera::new(scene, server.robot.clone(), world);
            let seen = cam.seen.clone();
            (
                Box::new(cam) as Box<dyn CameraSource>,
                Some(cal),
                Some((server, seen)),
            )
        }
        Setup::Robot {
            camera,
            status,
            calibration,
            ..
        } => {
            link.connect_status(status)?;
            let cal = calibration
                .as_ref()
                .map(CameraCalibration::from_npz)
                .transpose()
                .context("--calibration")?;
            if cal.is_none() {
                eprintln!(
                    "viper demo: no --calibration: frames go to the network without undistortion"
                );
            }
            (drivers::source::open::open_camera(camera)?, cal, None)
        }
    };
    link.wait_status(Duration::from_secs(5))
        .context("the robot's status")?;
    let mut est = NetworkEstimator::new(model, size, camera, calibration);
    let mut ctl = Controller::new(o.task);
    go_home(&mut link, &ctl.home())?;
    let period = Duration::from_secs_f64(1.0 / o.rate_hz);
    let mut report = DemoReport {
        steps: Vec::new(),
        stopped: None,
        done: false,
    };
    for _ in 0..o.max_steps {
        let t0 = Instant::now();
        let frames_before = est.latency.len();
        let stepped = ctl.step(&mut link, &mut est, o.target);
        let latency = est.latency.get(frames_before).copied().unwrap_or_default();
        let control = t0
            .elapsed()
            .saturating_sub(latency.capture + latency.network);
        let (state, done) = match stepped {
            Ok(s) => s,
            Err(e) => {
                report.stopped = Some(e.to_string());
                break;
            }
        };
        let (lift, base_x, true_depth_mm) = match &sim {
            Some((server, seen)) => {
                let r = server.robot.lock().unwrap_or_else(|e| e.into_inner());
                let d = *seen.lock().unwrap_or_else(|e| e.into_inner());
                (r.lift.pos, r.base_x.pos, Some(d))
            }
            None => {
                let s = link.status()?;
                (s.z, s.x, None)
            }
        };
        report.steps.push(StepRecord {
            state,
            lift,
            base_x,
            true_depth_mm,
            latency,
            control,
        });
        if done {
            report.done = true;
            break;
        }
        if let Some(rest) = period.checked_sub(t0.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    if let Some(dir) = &o.out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        drivers::recording::write_atomic(&dir.join("demo_log.csv"), report.csv().as_bytes())?;
    }
    Ok(report)
}

/// Sends the home pose and waits (10 s at most) until the robot is there.
fn go_home(link: &mut PubSubClient, home: &Command) -> Result<()> {
    link.send(home)?;
    let t0 = Instant::now();
    loop {
        let s = link.status()?;
        let near = |want: Option<f64>, is: f64| want.is_none_or(|w| (w - is).abs() < 2e-3);
        if near(home.z, s.z) && near(home.y, s.y) {
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(10) {
            bail!(
                "the robot did not reach the home pose within 10 s (at z {:.3}, y {:.3})",
                s.z,
                s.y
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}
