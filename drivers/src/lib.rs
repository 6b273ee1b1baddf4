//! `drivers`: robot I/O with loopback simulators. Independent of `tensor`.
//!
//! So far: the ATI Net F/T over RDT/UDP ([`netft`]) and its simulator
//! ([`sim::netft`]); camera intrinsics and undistortion ([`camera`]);
//! `.npy`/`.npz` reading ([`npy`]); Sensel units and pressure bins
//! ([`pressure`]). The Stretch link, capture, Sensel device, ChArUco and the
//! recording tools follow (issue 5).

pub mod board;
pub mod camera;
pub mod grasp;
pub mod netft;
pub mod npy;
pub mod poke;
pub mod pressure;
pub mod recording;
#[cfg(feature = "sensel-ffi")]
pub mod sensel_ffi;
pub mod sim;
pub mod source;
pub mod stretch;
pub mod stretch_link;
#[cfg(feature = "v4l")]
pub mod v4l2;
#[cfg(feature = "opencv")]
pub mod vision;
