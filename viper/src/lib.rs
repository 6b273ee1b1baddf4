//! `viper`: the program around the network — datasets in the reference's
//! recording layout, the built-in synthetic data, training with full + weak
//! batches, the paper's metrics and report, and inference.

pub mod config;
pub mod data;
pub mod demo;
pub mod dist;
pub mod eval;
pub mod export;
pub mod forward;
pub mod imageops;
pub mod infer;
pub mod metrics;
pub mod network;
pub mod quickstart;
pub mod report;
pub mod run_dir;
pub mod synth;
pub mod train;
pub mod view;
