//! Wall time of each convolution pass, with its shape and kernel: what the
//! network bench's `--conv-trace` prints. Off unless switched on; off, a
//! pass costs one relaxed load.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use super::{Conv2dParams, ConvKernel, Geom};

/// Which pass of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ConvPass {
    Forward,
    InputGrad,
    WeightGrad,
}

/// One timed pass: input `x` (NCHW), weight `w` (OIHW), the convolution's
/// parameters, the kernel that ran it and its wall time.
#[derive(Clone, Debug)]
pub struct ConvTiming {
    pub pass: ConvPass,
    pub x: [usize; 4],
    pub w: [usize; 4],
    pub params: Conv2dParams,
    pub kernel: ConvKernel,
    pub bf16: bool,
    /// multiply-adds of the direct sum (each pass has the forward's count)
    pub macs: f64,
    pub ms: f64,
}

static ON: AtomicBool = AtomicBool::new(false);
static TIMINGS: Mutex<Vec<ConvTiming>> = Mutex::new(Vec::new());

/// Starts (or stops) recording convolution passes.
pub fn set_conv_trace(on: bool) {
    ON.store(on, Ordering::Relaxed);
}

/// The passes recorded since the last call, oldest first.
pub fn take_conv_trace() -> Vec<ConvTiming> {
    std::mem::take(&mut *TIMINGS.lock().unwrap_or_else(|e| e.into_inner()))
}

/// Runs `f`, the `pass` of the convolution `geo` on `kernel`, and records
/// its time when tracing is on.
pub(super) fn timed<R>(pass: ConvPass, geo: &Geom, kernel: ConvKernel, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) {
        return f();
    }
    let t0 = Instant::now();
    let r = f();
    let timing = ConvTiming {
        pass,
        x: [geo.n, geo.c, geo.h, geo.w],
        w: [geo.o, geo.cg, geo.kh, geo.kw],
        params: geo.p,
        kernel,
        bf16: geo.bf16,
        macs: (geo.n * geo.o * geo.k() * geo.ho * geo.wo) as f64,
        ms: t0.elapsed().as_secs_f64() * 1e3,
    };
    TIMINGS
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(timing);
    r
}
