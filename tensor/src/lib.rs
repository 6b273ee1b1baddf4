//! `tensor`: n-dimensional f32/f64 arrays with reverse-mode autograd and
//! fast CPU kernels (GEMM through faer, convolutions parallel with rayon).
//!
//! Layout: `dtype` (element types and storage), `layout` (shape/strides),
//! `tensor` (the handle), `backprop` (graph and `backward`), `ops/` (one
//! file per op family, forward and backward side by side), `gradcheck`
//! (finite-difference checker shared by every test).

pub mod backprop;
pub mod dtype;
pub mod gradcheck;
pub mod layout;
pub mod ops;
pub mod rng;
mod tensor;

pub use backprop::{BackwardFn, GradModeGuard, grad_enabled, no_grad, no_grad_guard};
pub use dtype::{DType, Float, Storage};
pub use layout::Layout;
pub use ops::conv::Conv2dParams;
pub use ops::norm::BatchNormParams;
pub use ops::pool::Pool2dParams;
pub use ops::upsample::UpsampleMode;
pub use rng::Rng;
pub use tensor::{Contig, Tensor};

/// Sets the number of worker threads of the global pool (kernels and
/// faer). Must be called before any parallel work; otherwise the count
/// comes from `RAYON_NUM_THREADS` or the number of CPUs. Results are
/// deterministic for a given thread count.
pub fn set_num_threads(n: usize) -> Result<(), String> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|e| {
            format!("cannot set the thread count to {n}: {e} (the pool was already started)")
        })
}

/// Worker threads the kernels use.
pub fn num_threads() -> usize {
    rayon::current_num_threads()
}
