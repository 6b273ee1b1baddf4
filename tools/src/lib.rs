//! `tools`: command-line tools around the drivers.

pub mod dataset;
pub mod record;
