//! `drivers`: robot I/O with loopback simulators. Independent of `tensor`.
//!
//! The ATI Net F/T over RDT/UDP ([`netft`], [`sim::netft`]); the Stretch
//! link over ZeroMQ ([`stretch`], [`stretch_link`], [`sim::stretch`]);
//! camera intrinsics and undistortion ([`camera`]), frame sources
//! ([`source`], and live V4L2 capture in `source::v4l2` with the `v4l` feature);
//! Sensel units and bins ([`pressure`]) and the live pad (`sensel_ffi`,
//! feature `sensel-ffi`); ChArUco geometry ([`board`]) and, with the
//! `opencv` feature, detection and calibration (`vision`); the grasp and
//! poke controllers ([`grasp`], [`poke`], sharing [`control`]); the recording layout
//! ([`recording`], [`npy`]).

pub mod board;
pub mod camera;
pub mod control;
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
#[cfg(feature = "opencv")]
pub mod vision;
