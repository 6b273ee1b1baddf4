//! viper's integration tests, in one binary: one link instead of one per file. Each
//! module is a former test file; cargo runs their tests side by side.

mod commands;
mod config;
mod data_pipeline;
mod demo;
mod distributed;
mod forward_cli;
mod metrics;
mod pad_pose;
