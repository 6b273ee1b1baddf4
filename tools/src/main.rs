//! The `tools` program.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "tools",
    version,
    about = "ViPER tools: recording, calibration, viewing, simulators and dataset checks"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start a device simulator on loopback until interrupted
    Sim {
        #[command(subcommand)]
        device: Device,
    },
    /// Record camera, F/T, robot state and Sensel into the reference's layout
    Record(tools::record::RecordArgs),
    /// Calibrate a camera from chessboard views (needs the `opencv` feature)
    Calibrate {
        /// folder of .png/.jpg views
        #[arg(long)]
        images: PathBuf,
        /// inner corners, COLSxROWS
        #[arg(long, default_value = "9x6")]
        pattern: String,
        /// the calibration_data.npz to write (mtx, dist)
        #[arg(long)]
        output: PathBuf,
    },
    /// Browse a recording: per-frame PNGs (image under its pressure label, F/T, robot state), an F/T plot, index.md
    View {
        /// the recording folder (cam/, ft/, sensel/, cam_params/, state/)
        recording: PathBuf,
        /// the camera's calibration_data.npz
        #[arg(long)]
        calibration: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// a picture of every k-th frame
        #[arg(long, default_value_t = 10)]
        every: usize,
        /// resolution the label is shown at (the network's input size)
        #[arg(long, default_value_t = 448)]
        size: usize,
    },
    /// Datasets in the reference's recording layout
    Dataset {
        #[command(subcommand)]
        cmd: DatasetCmd,
    },
    /// Fuzz the readers of untrusted bytes (TESTING.md): mutated inputs until a panic, an oversized allocation or an abort
    Fuzz {
        /// targets to run (default: all); `--list` names them
        targets: Vec<String>,
        /// mutated inputs per target
        #[arg(long, default_value_t = 100_000)]
        inputs: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// where findings go (`findings/<target>/`) and the input in flight (`current-<target>.bin`)
        #[arg(long, default_value = "fuzz-out")]
        out: PathBuf,
        /// list the targets and what they read
        #[arg(long)]
        list: bool,
    },
}

#[global_allocator]
static ALLOC: tools::fuzz::alloc::Counting = tools::fuzz::alloc::Counting;

#[derive(Subcommand)]
enum Device {
    /// ATI Net F/T (RDT over UDP) answering with a constant wrench
    Netft {
        /// UDP port (0: any free port)
        #[arg(long, default_value_t = 0)]
        port: u16,
        /// Fx Fy Fz Tx Ty Tz (N, N·m)
        #[arg(long, num_args = 6, default_values_t = [0.0, 0.0, 5.0, 0.0, 0.0, 0.0], allow_hyphen_values = true)]
        wrench: Vec<f64>,
        /// stop after this many seconds (default: run until killed)
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// The Stretch robot, ViPER's PUB/SUB protocol: subscribes to the desktop's commands, publishes status at 50 Hz
    Stretch {
        /// the desktop's command publisher (ViPER: tcp://<desktop>:5556)
        #[arg(long)]
        cmd: String,
        /// where to bind the status publisher (ViPER: port 5557)
        #[arg(long, default_value = "tcp://127.0.0.1:5557")]
        status: String,
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// The Stretch robot, stretch_remote's REQ/REP protocol
    StretchRemote {
        #[arg(long, default_value = "tcp://127.0.0.1:5556")]
        bind: String,
        #[arg(long)]
        seconds: Option<f64>,
    },
}

fn run_for(seconds: Option<f64>) {
    match seconds {
        Some(s) => std::thread::sleep(Duration::from_secs_f64(s)),
        None => loop {
            std::thread::sleep(Duration::from_secs(3600));
        },
    }
}

#[derive(Subcommand)]
enum DatasetCmd {
    /// Check counts, names, dtypes, shapes, offsets, images and the camera calibration as the loader will read them
    Check {
        roots: Vec<PathBuf>,
        /// the camera's calibration_data.npz (default: the one in a root or a folder above)
        #[arg(long)]
        calibration: Option<PathBuf>,
    },
    /// Trim what an interrupted recording left (temp files, the frame in flight)
    Repair { recordings: Vec<PathBuf> },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("tools: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.cmd {
        Cmd::Sim { device } => sim(device),
        Cmd::Record(a) => {
            let dir = tools::record::from_args(a)?;
            println!("recorded {}", dir.display());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Calibrate {
            images,
            pattern,
            output,
        } => {
            let s = tools::calibrate::calibrate(&images, &pattern, &output)?;
            for r in &s.rejected {
                println!("no complete {pattern} board in {r}: skipped");
            }
            println!(
                "{} views, RMS reprojection error {:.6} px\nfx {} fy {} cx {} cy {}\ndist {:?}\nwrote {}",
                s.used,
                s.rms,
                s.fx,
                s.fy,
                s.cx,
                s.cy,
                s.dist,
                output.display()
            );
            if let Some(p) = &s.preview {
                println!(
                    "wrote {} (the last view undistorted, alpha = 1)",
                    p.display()
                );
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::View {
            recording,
            calibration,
            out,
            every,
            size,
        } => {
            let s = viper::view::view(&viper::view::ViewOptions {
                recording,
                calibration,
                out,
                every,
                size,
            })?;
            println!(
                "{} frames, {} pictures, {} and {}",
                s.frames,
                s.pictures.len(),
                s.plot.display(),
                s.index.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Fuzz {
            targets,
            inputs,
            seed,
            out,
            list,
        } => fuzz(&targets, inputs, seed, &out, list),
        Cmd::Dataset {
            cmd: DatasetCmd::Repair { recordings },
        } => {
            for r in &recordings {
                let removed = drivers::recording::repair(r)?;
                println!("{}: removed {} files", r.display(), removed.len());
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Dataset {
            cmd: DatasetCmd::Check { roots, calibration },
        } => {
            anyhow::ensure!(!roots.is_empty(), "name at least one dataset folder");
            let r = tools::dataset::check(&roots, calibration.as_deref());
            println!(
                "{} samples, {} dropped by the marker filter of full-label stages, {} without a board pose",
                r.samples, r.filtered_out, r.placeholders
            );
            for p in &r.problems {
                println!("problem: {p}");
            }
            Ok(if r.problems.is_empty() {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
    }
}

fn fuzz(
    names: &[String],
    inputs: u64,
    seed: u64,
    out: &std::path::Path,
    list: bool,
) -> anyhow::Result<ExitCode> {
    let all = tools::fuzz::targets::all();
    if list {
        for t in &all {
            println!("{:14} {} ({} seeds)", t.name, t.what, t.seeds.len());
        }
        return Ok(ExitCode::SUCCESS);
    }
    for n in names {
        anyhow::ensure!(
            all.iter().any(|t| t.name == n),
            "no fuzz target `{n}` (tools fuzz --list names them)"
        );
    }
    std::fs::create_dir_all(out)?;
    let mut findings = 0;
    println!("target          inputs   inputs/s  accepted  outcomes  corpus  findings");
    for t in all
        .iter()
        .filter(|t| names.is_empty() || names.iter().any(|n| n == t.name))
    {
        let bar = indicatif::ProgressBar::new(inputs).with_message(t.name);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg:14} {bar:30} {pos}/{len} {per_sec} eta {eta}",
            )
            .expect("a valid template"),
        );
        let current = out.join(format!("current-{}.bin", t.name));
        let r = tools::fuzz::campaign(t, inputs, seed, Some(&current), |n| bar.set_position(n))?;
        bar.finish_and_clear();
        std::fs::remove_file(&current).ok();
        println!(
            "{:14} {:>7} {:>10.0} {:>9} {:>9} {:>7} {:>9}",
            t.name,
            r.inputs,
            r.inputs as f64 / r.seconds,
            r.accepted,
            r.outcomes,
            r.corpus,
            r.findings.len()
        );
        for f in &r.findings {
            let p = tools::fuzz::save(f, &out.join("findings"))?;
            println!("  finding: {} ({})", f.what, p.display());
        }
        findings += r.findings.len();
    }
    Ok(if findings == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// `tools sim DEVICE`: a simulator on loopback until the time is up.
fn sim(device: Device) -> anyhow::Result<ExitCode> {
    match device {
        Device::Netft {
            port,
            wrench,
            seconds,
        } => {
            let w: [f64; 6] = std::array::from_fn(|i| wrench[i]);
            let addr = format!("127.0.0.1:{port}").parse()?;
            let sim = drivers::sim::netft::SimNetFt::start_on(
                addr,
                drivers::sim::netft::SimConfig::constant(w),
            )?;
            println!("netft simulator on {}", sim.addr());
            run_for(seconds);
            Ok(ExitCode::SUCCESS)
        }
        Device::Stretch {
            cmd,
            status,
            seconds,
        } => {
            let sim = drivers::sim::stretch::SimStretchServer::start(
                &cmd,
                &status,
                Duration::from_millis(20),
            )?;
            println!(
                "stretch simulator: status on {}, commands from {cmd}",
                sim.status_endpoint
            );
            run_for(seconds);
            Ok(ExitCode::SUCCESS)
        }
        Device::StretchRemote { bind, seconds } => {
            let sim = drivers::sim::stretch::SimRemoteServer::start(&bind)?;
            println!("stretch_remote simulator on {}", sim.endpoint);
            run_for(seconds);
            Ok(ExitCode::SUCCESS)
        }
    }
}
