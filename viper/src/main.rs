//! The `viper` command-line program.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "viper",
    version,
    about = "Visual contact pressure and force/torque estimation (ViPER) in pure Rust"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum Precision {
    F32,
    F64,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the network in eval mode on a tensor file (PyTorch parity check)
    Forward {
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
        precision: Precision,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = match cli.cmd {
        Cmd::Forward {
            weights,
            input,
            output,
            precision,
        } => {
            let dt = match precision {
                Precision::F32 => tensor::DType::F32,
                Precision::F64 => tensor::DType::F64,
            };
            viper::forward::run(&weights, &input, &output, dt)
        }
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("viper: {e:#}");
            ExitCode::FAILURE
        }
    }
}
