//! tensor's integration tests but `isa_paths` (which caps the instruction set for
//! the whole process, so it keeps a binary of its own), in one binary: one link instead of one per file. Each
//! module is a former test file; cargo runs their tests side by side.

mod autograd;
mod common;
mod conv;
mod conv_branches;
mod elementwise;
mod fused;
mod gemm_branches;
mod kept_weights;
mod matmul;
mod mixed;
mod norm_softmax;
mod pool_upsample;
mod reduce;
mod views;
