//! `viper`: the program around the network. So far: running the network on
//! tensors from files (`viper forward`); datasets, training, evaluation
//! and live inference follow (issue 4).

pub mod forward;
pub mod metrics;
