//! Loopback simulators of the devices, with fault injection, for tests and
//! for running the tools without hardware.

pub mod netft;
pub mod stretch;
