//! The `viper` command-line program.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use viper::config::{Ablation, Config};
use viper::synth;

#[derive(Parser)]
#[command(
    name = "viper",
    version,
    about = "Visual contact pressure and force/torque estimation (ViPER) in pure Rust"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
    /// no progress bars or notes (warnings and errors still show)
    #[arg(long, global = true)]
    quiet: bool,
}

/// `viper forward`'s arithmetic: float64 besides the network's precisions.
#[derive(Clone, Copy, ValueEnum)]
enum ForwardPrecision {
    F32,
    F64,
    /// bf16 products with float32 sums
    Bf16,
}

use viper::network::Precision;

#[derive(Subcommand)]
enum Cmd {
    /// Generate synthetic data, train at reduced resolution, evaluate on the wild test set, write a report
    Quickstart(QuickstartArgs),
    /// Write the built-in synthetic data set (the reference's recording layout)
    Synth(SynthArgs),
    /// Train (config keys mirror the reference's ViPER_final_model)
    Train(TrainArgs),
    /// Export what the network sees and is trained against (and, with weights, predicts) as .npy files with an index
    Export(ExportArgs),
    /// Evaluate weights and write a report with pictures
    Eval(EvalArgs),
    /// Run the network on an image, a folder, a recording, or paths on stdin (`-`)
    Infer(InferArgs),
    /// Convert PyTorch .pth weights (state dict or whole module) to safetensors
    Import(ImportArgs),
    /// Run the network in eval mode on a tensor file (PyTorch parity check)
    Forward(ForwardArgs),
    /// Run the grasp or poke controller on the network's estimates against the robot (or its simulator)
    Demo(DemoArgs),
}

#[derive(Args)]
struct DemoArgs {
    /// grasp or poke
    #[arg(value_enum)]
    task: viper::demo::Task,
    #[arg(long)]
    weights: PathBuf,
    /// no hardware: the robot simulator on loopback and a rendered lab scene of this seed
    #[arg(long, conflicts_with_all = ["camera", "robot"])]
    simulate: Option<u64>,
    /// the simulated camera's frame size
    #[arg(long, default_value_t = 128)]
    sim_width: usize,
    #[arg(long, default_value_t = 96)]
    sim_height: usize,
    /// camera spec: synthetic, a folder of images, a video file (feature opencv), /dev/videoN (feature v4l)
    #[arg(long, required_unless_present = "simulate")]
    camera: Option<String>,
    /// the robot's status publisher (tcp://<robot>:5557)
    #[arg(long, required_unless_present = "simulate")]
    robot: Option<String>,
    /// where to bind the command publisher the robot subscribes to
    #[arg(long, default_value = "tcp://0.0.0.0:5555")]
    robot_cmd_bind: String,
    /// the camera's calibration_data.npz (frames are undistorted as in training)
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// the tracked target on the 448 x 448 control grid: COLUMN,ROW
    #[arg(long, value_delimiter = ',', default_value = "224,300")]
    target: Vec<f64>,
    /// control steps at most
    #[arg(long, default_value_t = 200)]
    steps: usize,
    /// the camera's frame rate (a step waits for the next frame time)
    #[arg(long, default_value_t = 15.0)]
    rate: f64,
    /// write demo_log.csv (per step: state, pose, latency) here
    #[arg(long)]
    out: Option<PathBuf>,
    /// of the network's products (bf16: bf16 operands, float32 sums)
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
}

#[derive(Args)]
struct QuickstartArgs {
    /// output folder (data, checkpoints, report)
    #[arg(long, default_value = "quickstart")]
    out: PathBuf,
    #[arg(long, default_value_t = 64)]
    size: usize,
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// fully labelled samples per epoch
    #[arg(long, default_value_t = 128)]
    samples_per_epoch: usize,
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Adam's learning rate
    #[arg(long, default_value_t = 3e-4)]
    lr: f64,
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// recordings per split: lab train, wild train, lab test, wild test
    #[arg(long, value_delimiter = ',', default_value = "10,10,2,4")]
    recordings: Vec<usize>,
    /// also train the paper's baselines (VPEC, VFTS) at the same budget and
    /// open the report with their Table I beside ViPER's
    #[arg(long)]
    baselines: bool,
    /// of the convolutions and matrix products (bf16: bf16 operands, float32 sums)
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
}

#[derive(Args)]
struct SynthArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 480)]
    height: usize,
    #[arg(long, default_value_t = 50)]
    frames: usize,
    /// recordings per split: lab train, wild train, lab test, wild test
    #[arg(long, value_delimiter = ',', default_value = "16,16,4,8")]
    recordings: Vec<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// instead: the simulated demo's scene of this seed (`viper demo --simulate SEED`),
    /// --frames labelled frames from 6 mm above the surface to 6 mm into it
    #[arg(long)]
    live_scene: Option<u64>,
}

#[derive(Args)]
struct TrainArgs {
    /// TOML config; without it, the defaults on the synthetic layout of --data
    #[arg(long)]
    config: Option<PathBuf>,
    /// data root (overrides the config's data_root)
    #[arg(long)]
    data: Option<PathBuf>,
    /// run folder: config, checkpoints, logs, curves, final weights
    #[arg(long)]
    out: PathBuf,
    /// continue the run in --out from its last checkpoint
    #[arg(long)]
    resume: bool,
    /// override the config's ablation
    #[arg(long, value_enum)]
    ablation: Option<Ablation>,
    /// start the encoder from ImageNet weights (Cadene's se_resnext50_32x4d .pth, or safetensors)
    #[arg(long, conflicts_with = "init_from")]
    encoder_weights: Option<PathBuf>,
    /// start the whole network from a run folder or weights file (fine-tuning)
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// override the config's precision of the products
    #[arg(long, value_enum)]
    precision: Option<Precision>,
}

#[derive(Args)]
struct ExportArgs {
    /// data root in the reference's layout
    #[arg(long, required_unless_present = "config")]
    data: Option<PathBuf>,
    /// take data_root, folders, calibration and pad pose from a config
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    /// network input size
    #[arg(long, default_value_t = 448)]
    size: usize,
    /// also export the predictions of these weights
    #[arg(long)]
    weights: Option<PathBuf>,
}

#[derive(Args)]
struct EvalArgs {
    /// weights file or run folder, `LABEL=PATH` to name it; several give
    /// the paper's Table I over them, each network's report in OUT/LABEL/
    #[arg(long, required = true)]
    weights: Vec<String>,
    /// data root with the reference's test folders (and calibration_data.npz)
    #[arg(long, required_unless_present = "config")]
    data: Option<PathBuf>,
    /// take data_root, test folders and calibration from a config
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    calibration: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    /// network input size (default: the one recorded in the weights, else 448)
    #[arg(long)]
    size: Option<usize>,
    /// the released evaluator's sample: 1000 images with replacement
    #[arg(long)]
    paper_compatible: bool,
    #[arg(long, default_value_t = 6)]
    examples: usize,
    #[arg(long, default_value_t = 14)]
    batch: usize,
    /// skip unreadable samples (counted in the report) instead of stopping
    #[arg(long)]
    skip_bad: bool,
    /// of the products (default: the config's, else f32)
    #[arg(long, value_enum)]
    precision: Option<Precision>,
}

#[derive(Args)]
struct InferArgs {
    #[arg(long)]
    weights: PathBuf,
    /// an image, a folder or recording, `-` (paths on stdin), or
    /// camera:synthetic / camera:/dev/videoN (live; feature `v4l` for devices)
    #[arg(long)]
    input: PathBuf,
    /// live frames to process (0: until stopped)
    #[arg(long, default_value_t = 0)]
    frames: u64,
    #[arg(long)]
    out: PathBuf,
    /// undistort with this calibration_data.npz first
    #[arg(long)]
    calibration: Option<PathBuf>,
    #[arg(long)]
    size: Option<usize>,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// of the products (bf16: bf16 operands, float32 sums)
    #[arg(long, value_enum, default_value = "f32")]
    precision: Precision,
}

#[derive(Args)]
struct ImportArgs {
    #[arg(long)]
    pth: PathBuf,
    #[arg(long)]
    output: PathBuf,
}

#[derive(Args)]
struct ForwardArgs {
    /// weights: safetensors or PyTorch .pth (state dict or whole module), either naming
    #[arg(long)]
    weights: PathBuf,
    /// safetensors file with a float32 tensor `input`, N x 3 x H x W
    #[arg(long)]
    input: PathBuf,
    /// where to write `seg_logits`, `ft` and `dom` (float32 safetensors)
    #[arg(long)]
    output: PathBuf,
    /// arithmetic precision
    #[arg(long, value_enum, default_value = "f32")]
    precision: ForwardPrecision,
}

fn four(v: &[usize]) -> Result<[usize; 4]> {
    v.try_into().map_err(|_| {
        anyhow::anyhow!(
            "--recordings {v:?}: expected four counts (lab train, wild train, lab test, wild test)"
        )
    })
}

fn run(cmd: Cmd, quiet: bool) -> Result<()> {
    if !matches!(cmd, Cmd::Train(_))
        && let Some(n) = viper::dist::launcher_size().filter(|&n| n > 1)
    {
        // N copies would each write the same outputs
        bail!(
            "started as one of {n} MPI ranks: only `viper train` runs over ranks; run this as one process"
        );
    }
    match cmd {
        Cmd::Quickstart(a) => quickstart_cmd(a, quiet),
        Cmd::Synth(a) => synth_cmd(a),
        Cmd::Train(a) => train_cmd(a, quiet),
        Cmd::Export(a) => export_cmd(a, quiet),
        Cmd::Eval(a) => eval_cmd(a, quiet),
        Cmd::Infer(a) => infer_cmd(a, quiet),
        Cmd::Import(a) => import_cmd(a),
        Cmd::Forward(a) => forward_cmd(a),
        Cmd::Demo(a) => demo_cmd(a, quiet),
    }
}

fn demo_cmd(a: DemoArgs, quiet: bool) -> Result<()> {
    let [col, row] = a.target[..] else {
        bail!("--target {:?}: expected COLUMN,ROW", a.target);
    };
    let setup = match a.simulate {
        Some(seed) => viper::demo::Setup::Simulate {
            seed,
            width: a.sim_width,
            height: a.sim_height,
        },
        None => viper::demo::Setup::Robot {
            camera: a.camera.unwrap_or_default(),
            status: a.robot.unwrap_or_default(),
            cmd_bind: a.robot_cmd_bind,
            calibration: a.calibration,
        },
    };
    let sim = matches!(setup, viper::demo::Setup::Simulate { .. });
    note_precision(a.precision, quiet);
    let r = viper::demo::run(&viper::demo::DemoOptions {
        task: a.task,
        weights: a.weights,
        setup,
        target: (col, row),
        max_steps: a.steps,
        rate_hz: a.rate,
        out: a.out,
        precision: a.precision,
    })?;
    let mut states: Vec<&str> = Vec::new();
    for s in &r.steps {
        if states.last() != Some(&s.state.as_str()) {
            states.push(&s.state);
        }
    }
    println!("states: {}", states.join(" → "));
    if sim {
        // the first step out of the approach phase: where the network saw contact
        let first = match a.task {
            viper::demo::Task::Grasp => "Approach",
            viper::demo::Task::Poke => "AimGripper",
        };
        match r.first_in(first).and_then(|s| s.true_depth_mm) {
            Some(d) => println!("contact seen at a true indentation of {d:.2} mm"),
            None => println!("contact never seen"),
        }
    }
    match &r.stopped {
        Some(why) => println!("stopped: {why}"),
        None if r.done => println!("done"),
        None => println!("step limit reached"),
    }
    println!("{}", r.latency_summary());
    if !quiet {
        eprintln!("{} control steps", r.steps.len());
    }
    Ok(())
}

fn quickstart_cmd(a: QuickstartArgs, quiet: bool) -> Result<()> {
    let QuickstartArgs {
        out,
        size,
        epochs,
        samples_per_epoch,
        batch,
        lr,
        frames,
        recordings,
        baselines,
        precision,
    } = a;
    note_precision(precision, quiet);
    let q = viper::quickstart::QuickOptions {
        baselines,
        precision,
        learning_rate: lr,
        image_size: size,
        epochs,
        samples_per_epoch,
        batch_size: batch,
        frames_per_recording: frames,
        recordings: four(&recordings)?,
        quiet,
        ..viper::quickstart::QuickOptions::new(&out)
    };
    let s = viper::quickstart::run(&q)?;
    println!(
        "wild test: contact accuracy {:.1}% (zero guesser {:.1}%), volumetric IoU {:.1}% (zero guesser {:.1}%)",
        100.0 * s.pressure.kpa.contact_accuracy(),
        100.0 * s.zero_pressure.kpa.contact_accuracy(),
        100.0 * s.pressure.kpa.volumetric_iou(),
        100.0 * s.zero_pressure.kpa.volumetric_iou()
    );
    println!("report: {}", out.join("run").join("report.md").display());
    Ok(())
}

fn synth_cmd(a: SynthArgs) -> Result<()> {
    let SynthArgs {
        out,
        width,
        height,
        frames,
        recordings,
        seed,
        live_scene,
    } = a;
    if let Some(scene) = live_scene {
        synth::generate_live(&out, width, height, frames, scene)?;
        println!(
            "live scene {scene}: {frames} training frames, {} test frames",
            frames - 1
        );
        return Ok(());
    }
    let opts = synth::SynthOptions {
        width,
        height,
        frames_per_recording: frames,
        recordings: four(&recordings)?,
        seed,
    };
    let bar = indicatif::ProgressBar::new(opts.recordings.iter().sum::<usize>() as u64);
    let s = synth::generate(&out, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    for x in s {
        println!(
            "{}: {} recordings, {} frames, {} in contact",
            x.folder, x.recordings, x.frames, x.contact_frames
        );
    }
    Ok(())
}

fn train_cmd(a: TrainArgs, quiet: bool) -> Result<()> {
    let TrainArgs {
        config,
        data,
        out,
        resume,
        ablation,
        encoder_weights,
        init_from,
        precision,
    } = a;
    let mut cfg = match (&config, &data, resume) {
        (Some(c), _, _) => Config::from_file(c)?,
        (None, _, true) if viper::run_dir::RunDir::new(&out).config().exists() => {
            Config::from_file(&viper::run_dir::RunDir::new(&out).config())?
        }
        (None, Some(d), _) => Config::for_synthetic(d),
        (None, None, _) => bail!("give --config FILE or --data DIR"),
    };
    if let Some(d) = data {
        cfg.data_root = d;
    }
    if let Some(a) = ablation {
        cfg.ablation = a;
    }
    if let Some(p) = precision {
        cfg.precision = p;
    }
    note_precision(cfg.precision, quiet);
    if encoder_weights.is_some() {
        (cfg.encoder_weights, cfg.init_from) = (encoder_weights, None);
    }
    if init_from.is_some() {
        (cfg.init_from, cfg.encoder_weights) = (init_from, None);
    }
    let ranks = viper::dist::Ranks::from_launcher()?;
    let size = ranks.size();
    let opts = viper::train::TrainOptions {
        out,
        resume,
        quiet,
        ranks,
    };
    if let Err(e) = viper::train::train(&cfg, &opts) {
        if size > 1 {
            // the other ranks would wait for this one until their watchdogs fire
            eprintln!("viper: rank {}: {e:#}", opts.ranks.rank());
            opts.ranks.abort_others(1);
        }
        return Err(e);
    }
    Ok(())
}

fn export_cmd(a: ExportArgs, quiet: bool) -> Result<()> {
    let ExportArgs {
        data,
        config,
        out,
        size,
        weights,
    } = a;
    let cfg = config_or_defaults(config.as_deref(), data)?;
    let sets: Vec<(String, Vec<PathBuf>)> = [
        ("train", &cfg.train_folder),
        ("weak_train", &cfg.weak_train_folder),
        ("test", &cfg.test_folder),
        ("weak_test", &cfg.weak_test_folder),
    ]
    .into_iter()
    .map(|(n, f)| {
        // the folders of a split that are there (a note for the rest)
        let (there, missing): (Vec<PathBuf>, Vec<PathBuf>) =
            cfg.resolve_all(f).into_iter().partition(|p| p.is_dir());
        if !there.is_empty() && !missing.is_empty() && !quiet {
            eprintln!("{n}: not found, not exported: {missing:?}");
        }
        (n.to_string(), there)
    })
    .filter(|(_, f)| !f.is_empty())
    .collect();
    if sets.is_empty() {
        bail!(
            "{}: has none of the configured data folders",
            cfg.data_root.display()
        );
    }
    let n = viper::export::run(&viper::export::ExportOptions {
        sets,
        calibration: cfg.resolve(&cfg.camera_calibration),
        size,
        weights,
        pad_pose: cfg.pad_pose,
        out: out.clone(),
        quiet,
    })?
    .len();
    println!("{n} samples; {}", out.join("index.jsonl").display());
    Ok(())
}

fn eval_cmd(a: EvalArgs, quiet: bool) -> Result<()> {
    let EvalArgs {
        weights,
        data,
        config,
        calibration,
        out,
        size,
        paper_compatible,
        examples,
        batch,
        skip_bad,
        precision,
    } = a;
    let cfg = config_or_defaults(config.as_deref(), data)?;
    let precision = precision.unwrap_or(cfg.precision);
    note_precision(precision, quiet);
    let mut sets = Vec::new();
    for (name, f) in [
        ("test", &cfg.test_folder),
        ("weak_test", &cfg.weak_test_folder),
    ] {
        let folders = cfg.resolve_all(f);
        if !folders.is_empty() && folders.iter().all(|p| p.is_dir()) {
            sets.push((name.to_string(), folders));
        }
    }
    if sets.is_empty() {
        bail!(
            "{}: has none of the test folders {:?} / {:?}",
            cfg.data_root.display(),
            cfg.test_folder,
            cfg.weak_test_folder
        );
    }
    let named = weights
        .iter()
        .map(|w| labelled_weights(w))
        .collect::<Vec<_>>();
    let several = named.len() > 1;
    let mut rows = Vec::new();
    for (label, file) in named {
        if several && rows.iter().any(|(l, _)| l == &label) {
            bail!("--weights {label}=…: two networks with one label; name them LABEL=PATH");
        }
        let o = viper::eval::EvalOptions {
            weights: file,
            sets: sets.clone(),
            calibration: calibration
                .clone()
                .unwrap_or_else(|| cfg.resolve(&cfg.camera_calibration)),
            size,
            out: if several {
                out.join(&label)
            } else {
                out.clone()
            },
            paper_compatible,
            examples,
            batch,
            skip_bad,
            quiet,
            seed: 0,
            pad_pose: cfg.pad_pose,
            precision,
        };
        let ev = viper::eval::run(&o)?;
        viper::report::write_evaluation(&o, &ev, "ViPER evaluation report", "`viper eval`")?;
        rows.push((label, ev.sets));
    }
    if several {
        let table: Vec<(String, &[viper::eval::EvalSet])> =
            rows.iter().map(|(l, s)| (l.clone(), &s[..])).collect();
        let mut md = String::from(
            "# Evaluation: the paper's Table I\n\n`viper eval` over several networks. Per network: \
             its report in `LABEL/report.md`. Metrics as there (the released evaluator's volumetric IoU \
             takes the bin index as ground truth); \"–\": the network does not estimate it.\n\n",
        );
        md.push_str(&viper::report::table_one(&table, "test", "weak_test"));
        md.push('\n');
        for (label, _) in &rows {
            md.push_str(&format!("- [{label}]({label}/report.md)\n"));
        }
        let path = out.join("report.md");
        drivers::recording::write_atomic(&path, md.as_bytes())?;
        if !quiet {
            eprintln!("Table I: {}", path.display());
        }
    }
    Ok(())
}

/// `LABEL=PATH` or `PATH`, labelled by its run folder (a folder, or the
/// folder of a run's `model.safetensors`) or else its file name; a run
/// folder means its final weights.
fn labelled_weights(arg: &str) -> (String, PathBuf) {
    let (label, path) = match arg.split_once('=') {
        Some((l, p)) if !l.is_empty() && !l.contains('/') => {
            (Some(l.to_string()), PathBuf::from(p))
        }
        _ => (None, PathBuf::from(arg)),
    };
    let run = viper::run_dir::RunDir::new(&path);
    let (file, named) = if path.is_dir() {
        (run.final_weights(), path.clone())
    } else if path.file_name() == run.final_weights().file_name() {
        (
            path.clone(),
            path.parent()
                .map(std::path::Path::to_path_buf)
                .unwrap_or_default(),
        )
    } else {
        (path.clone(), path.with_extension(""))
    };
    let label = label.unwrap_or_else(|| {
        named.file_name().map_or_else(
            || "weights".to_string(),
            |n| n.to_string_lossy().to_string(),
        )
    });
    (label, file)
}

fn infer_cmd(a: InferArgs, quiet: bool) -> Result<()> {
    let InferArgs {
        weights,
        input,
        frames,
        out,
        calibration,
        size,
        batch,
        precision,
    } = a;
    note_precision(precision, quiet);
    let n = viper::infer::run(&viper::infer::InferOptions {
        precision,
        weights,
        input,
        frames,
        out: out.clone(),
        calibration,
        size,
        batch,
        quiet,
    })?;
    if !quiet {
        eprintln!("{n} images; {}", out.join("predictions.jsonl").display());
    }
    Ok(())
}

fn import_cmd(a: ImportArgs) -> Result<()> {
    let ImportArgs { pth, output } = a;
    // its errors name the file already
    let (model, _) = viper::forward::load_model(&pth, tensor::DType::F32)?;
    nn::safetensors_io::save_module(&model, &output, None)?;
    println!("{} → {}", pth.display(), output.display());
    Ok(())
}

fn forward_cmd(a: ForwardArgs) -> Result<()> {
    let ForwardArgs {
        weights,
        input,
        output,
        precision,
    } = a;
    let (dt, products) = match precision {
        ForwardPrecision::F32 => (tensor::DType::F32, Precision::F32),
        ForwardPrecision::F64 => (tensor::DType::F64, Precision::F32),
        ForwardPrecision::Bf16 => (tensor::DType::F32, Precision::Bf16),
    };
    products.run(|| viper::forward::run(&weights, &input, &output, dt))
}

/// A config file's settings, or the defaults, with `--data` over its root.
/// Says, once per command, what `--precision bf16` buys on this build.
fn note_precision(p: Precision, quiet: bool) {
    if p == Precision::Bf16 && !quiet {
        let unit = match tensor::isa::bf16_unit() {
            tensor::isa::Bf16Unit::Amx => "AMX tiles (and AVX-512-BF16 for the rest)",
            tensor::isa::Bf16Unit::Avx512Bf16 => "AVX-512-BF16 (this CPU has no AMX)",
            tensor::isa::Bf16Unit::Fp32 => {
                "the float32 kernels (this CPU has no AVX-512-BF16 or AMX: bf16's accuracy, not its speed)"
            }
        };
        eprintln!("note: bf16 products run on {unit}");
    }
}

fn config_or_defaults(config: Option<&std::path::Path>, data: Option<PathBuf>) -> Result<Config> {
    let mut cfg = match config {
        Some(c) => Config::from_file(c)?,
        None => Config::default(),
    };
    if let Some(d) = data {
        cfg.data_root = d;
    }
    Ok(cfg)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // on a pool worker, so the kernels' parallel parts start where they run
    match tensor::on_pool(|| run(cli.cmd, cli.quiet)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("viper: {e:#}");
            ExitCode::FAILURE
        }
    }
}
