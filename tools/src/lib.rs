//! `tools`: command-line tools around the drivers.

pub mod calibrate;
pub mod dataset;
pub mod fuzz;
pub mod record;
