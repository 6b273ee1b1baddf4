//! nn's integration tests, in one binary: one link instead of one per file. Each
//! module is a former test file; cargo runs their tests side by side.

mod common;
mod loss_optim;
mod model;
mod parity_eval;
mod parity_train;
mod pth;
