//! `drivers`: robot I/O with loopback simulators. Independent of `tensor`.
//!
//! So far: the ATI Net F/T over RDT/UDP ([`netft`]) and its simulator
//! ([`sim::netft`]). The Stretch link, cameras, Sensel and the recording
//! tools follow (issue 5).

pub mod netft;
pub mod sim;
