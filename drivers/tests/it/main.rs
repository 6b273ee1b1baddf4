//! drivers' integration tests but `netft` and `stretch_link` (their soak tests
//! read this process's thread count and memory, which other tests would move), in one binary: one link instead of one per file. Each
//! module is a former test file; cargo runs their tests side by side.

mod board;
mod camera;
mod common;
mod controllers;
mod grasp;
mod pyzmq_interop;
mod recording;
mod sensel_ffi;
mod stretch;
mod v4l2;
mod vision;
