//! tools' integration tests, in one binary: one link instead of one per file. Each
//! module is a former test file; cargo runs their tests side by side.

mod calibrate;
mod cli;
mod fuzz;
mod record;
mod view;
