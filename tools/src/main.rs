//! The `tools` program.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "tools",
    version,
    about = "ViPER tools: simulators and dataset checks"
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
    /// Datasets in the reference's recording layout
    Dataset {
        #[command(subcommand)]
        cmd: DatasetCmd,
    },
}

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
    /// Check counts, names, dtypes, shapes and offsets as the loader will read them
    Check { roots: Vec<PathBuf> },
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
        Cmd::Sim {
            device:
                Device::Netft {
                    port,
                    wrench,
                    seconds,
                },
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
        Cmd::Sim {
            device:
                Device::Stretch {
                    cmd,
                    status,
                    seconds,
                },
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
        Cmd::Sim {
            device: Device::StretchRemote { bind, seconds },
        } => {
            let sim = drivers::sim::stretch::SimRemoteServer::start(&bind)?;
            println!("stretch_remote simulator on {}", sim.endpoint);
            run_for(seconds);
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Dataset {
            cmd: DatasetCmd::Check { roots },
        } => {
            anyhow::ensure!(!roots.is_empty(), "name at least one dataset folder");
            let r = tools::dataset::check(&roots);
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
