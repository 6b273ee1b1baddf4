//! Every op: forward kernels, their gradient kernels, and the `Tensor`
//! methods that record them.

pub mod conv;
pub mod custom;
pub mod dropout;
pub mod elementwise;
pub mod fused;
pub mod matmul;
pub(crate) mod mixed;
pub mod norm;
pub(crate) mod packed;
pub mod pool;
pub mod reduce;
pub mod softmax;
pub mod upsample;
pub mod view;
