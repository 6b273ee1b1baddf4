//! `tensor`: n-dimensional f32/f64 arrays (and bf16 operands) with reverse-mode autograd and
//! fast CPU kernels (our packed f32 GEMM on AVX2 or AVX-512, faer elsewhere;
//! convolutions and elementwise kernels parallel with rayon).
//!
//! Layout: `dtype` (element types and storage), `layout` (shape/strides),
//! `node` (what a tensor is: storage, layout, its graph node and the
//! gradient rule of the op that made it), `tensor` (the handle's methods),
//! `grad_mode`, `backprop` (the walk of `backward`), `ops/` (one file per
//! op family: forward, its gradient rule and kernels side by side),
//! `gradcheck` (finite-difference checker shared by every test).
//!
//! Adding an op touches `ops/` only: a forward that calls
//! `Tensor::from_result` (or `view`) with a struct implementing
//! `node::Backward` that keeps what its gradient reads.

pub mod autocast;
mod backprop;
pub mod bf16;
pub mod dtype;
mod grad_mode;
pub mod gradcheck;
pub mod isa;
pub mod layout;
mod node;
pub mod ops;
pub mod rng;
mod tensor;

pub use bf16::Bf16;
pub use dtype::{DType, Element, Float, Storage};
pub use grad_mode::{GradModeGuard, grad_enabled, no_grad, no_grad_guard};
pub use layout::Layout;
pub use node::{BackwardFn, Tensor};
pub use ops::conv::{
    Conv2dParams, ConvKernel, ConvPass, ConvPlan, ConvTiming, conv2d_plan, set_conv_trace,
    take_conv_trace,
};
pub use ops::norm::BatchNormParams;
pub use ops::pool::Pool2dParams;
pub use ops::upsample::UpsampleMode;
pub use rng::Rng;
pub use tensor::Contig;

/// Sets the number of worker threads of the global pool (kernels and
/// faer). Must be called before any parallel work; otherwise the count
/// comes from `RAYON_NUM_THREADS` or the number of CPUs. Results are
/// deterministic for a given thread count. Fails (keeping rayon's error
/// as the source) when the pool has already started.
pub fn set_num_threads(n: usize) -> Result<(), ThreadCountError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .stack_size(WORKER_STACK)
        .build_global()
        .map_err(|source| ThreadCountError { n, source })
}

/// The thread count could not be set.
#[derive(Debug)]
pub struct ThreadCountError {
    pub n: usize,
    pub source: rayon::ThreadPoolBuildError,
}

impl std::fmt::Display for ThreadCountError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "cannot set the thread count to {} (the pool was already started)",
            self.n
        )
    }
}

impl std::error::Error for ThreadCountError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

/// Runs `f` on a worker thread of the global pool and returns its result.
///
/// A parallel kernel called from a pool worker queues its parts on that
/// worker and runs them there and on the others; called from any other
/// thread (`main`, a test), every parallel op is handed to the pool and the
/// caller sleeps until it is done — two thread switches per op, which for
/// the thousands of small ops of a step at 64x64 cost more than the ops.
/// Drivers of whole runs (training, evaluation, benchmarks) wrap their
/// work in this. Grad mode is per thread: `f` sees the default (enabled).
///
/// On glibc it first limits malloc to one arena: a worker thread would
/// otherwise allocate from its own arena of 64 MiB heaps, mapped and
/// unmapped as a step's activations come and go (measured: the 448x448
/// training forward 25-75 % slower there than on `main`; with one arena,
/// as fast); and it serves large blocks from that heap instead of fresh
/// mappings (see `single_malloc_arena`).
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    single_malloc_arena();
    // a whole program runs there: give the workers a main thread's stack
    // (an error only means the pool was started before, as it stays)
    let _ = rayon::ThreadPoolBuilder::new()
        .stack_size(WORKER_STACK)
        .build_global();
    rayon::join(f, || ()).0
}

/// Stack of the pool's workers: 16 MiB (a main thread has 8, other threads 2).
const WORKER_STACK: usize = 16 << 20;

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn single_malloc_arena() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // SAFETY: mallopt only sets a parameter of glibc's allocator (under
        // its own lock); each value is in its documented range.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 1);
            // Activations above glibc's mmap threshold (up to 32 MiB) were
            // mapped fresh and unmapped on free, so every step faulted
            // them in again and the kernel zeroed each page: 30 % of the
            // 448x448 training step's cycles in `clear_page`. From the heap,
            // never trimmed (-1), freed activations are reused in place:
            // that step 7.2 -> 6.0 s, the same peak RSS.
            libc::mallopt(libc::M_MMAP_MAX, 0);
            libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
        }
    });
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn single_malloc_arena() {}

/// Worker threads the kernels use.
pub fn num_threads() -> usize {
    rayon::current_num_threads()
}

/// Floats of weight panels kept for convolutions that record nothing (see
/// `ops/packed/kept.rs`: each registered weight's products are packed once
/// and reused until the weight changes or is dropped).
pub fn kept_weight_floats() -> usize {
    ops::packed::kept_floats()
}
