//! This CPU's fp32 FMA peak, the figure the benchmarks' "% of peak" divide
//! by: independent FMA chains on the widest vectors the CPU has (AVX-512:
//! 24 zmm, AVX2: 12 ymm, enough to cover a 4-cycle latency on two ports),
//! on one thread and on every thread of the pool (`RAYON_NUM_THREADS`),
//! three runs each. Prints the median of the all-thread runs; then, where
//! the CPU has AVX-512-BF16, the same for `vdpbf16ps` chains (the bf16
//! products' peak).
//! Usage: `cargo run --release -p tensor --example fma_peak`

use std::time::Instant;

use rayon::prelude::*;

/// Seconds for `iters` rounds of `N` independent FMA chains of `lanes`
/// f32 each, and the flops they did.
type Probe = fn(u64) -> (f64, f64);

#[cfg(target_arch = "x86_64")]
mod probes {
    use std::arch::x86_64::*;
    use std::hint::black_box;
    use std::time::Instant;

    /// `$iters` rounds of `$n` independent chains `x = $step(x)` from
    /// `$init(k)`, each kept in its `$reg` register by an empty asm:
    /// (seconds, flops), `$flops` flops per step.
    macro_rules! time_chains {
        ($n:expr, $init:expr, $step:expr, $reg:ident, $flops:expr, $iters:expr) => {{
            let mut a: [_; $n] = std::array::from_fn($init);
            let t = Instant::now();
            for _ in 0..$iters {
                for x in a.iter_mut() {
                    *x = $step(*x);
                }
                for x in a.iter_mut() {
                    // SAFETY: an empty instruction: keeps the chain in its register.
                    unsafe {
                        std::arch::asm!("/* {0} */", inout($reg) * x, options(nomem, nostack))
                    };
                }
            }
            let s = t.elapsed().as_secs_f64();
            black_box(a);
            (s, $iters as f64 * $n as f64 * $flops)
        }};
    }

    pub fn avx2(iters: u64) -> (f64, f64) {
        // SAFETY: chosen only where the CPU has AVX2 and FMA (main).
        unsafe { avx2_chains(iters) }
    }

    /// 12 ymm FMA chains.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2_chains(iters: u64) -> (f64, f64) {
        let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        let init = |k: usize| _mm256_set1_ps(1.0 + 0.01 * k as f32);
        time_chains!(
            12,
            init,
            |x| _mm256_fmadd_ps(x, m, c),
            ymm_reg,
            8.0 * 2.0,
            iters
        )
    }

    pub fn avx512(iters: u64) -> (f64, f64) {
        // SAFETY: chosen only where the CPU has AVX-512F (main).
        unsafe { avx512_chains(iters) }
    }

    /// 24 zmm FMA chains.
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512_chains(iters: u64) -> (f64, f64) {
        let (m, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        let init = |k: usize| _mm512_set1_ps(1.0 + 0.01 * k as f32);
        time_chains!(
            24,
            init,
            |x| _mm512_fmadd_ps(x, m, c),
            zmm_reg,
            16.0 * 2.0,
            iters
        )
    }

    pub fn avx512_bf16(iters: u64) -> (f64, f64) {
        // SAFETY: chosen only where the CPU has AVX-512-BF16 (main).
        unsafe { avx512_bf16_chains(iters) }
    }

    /// 24 zmm `vdpbf16ps` chains: two bf16 products per f32 lane and
    /// instruction.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn avx512_bf16_chains(iters: u64) -> (f64, f64) {
        // SAFETY: a reinterpretation of 64 bytes of plain bits (bf16 pairs 1e-3, 1e-3).
        let m: __m512bh = unsafe { std::mem::transmute(_mm512_set1_epi32(0x3a83_3a83)) };
        let init = |k: usize| _mm512_set1_ps(1.0 + 0.01 * k as f32);
        time_chains!(
            24,
            init,
            |x| _mm512_dpbf16_ps(x, m, m),
            zmm_reg,
            32.0 * 2.0,
            iters
        )
    }
}

fn gflops(probe: Probe, threads: usize) -> f64 {
    let iters = 100_000_000 / threads.max(1) as u64 * threads as u64 / 4;
    let t = Instant::now();
    let flops: f64 = (0..threads).into_par_iter().map(|_| probe(iters).1).sum();
    flops / t.elapsed().as_secs_f64() / 1e9
}

fn main() {
    use tensor::isa::Isa;
    let (name, probe): (&str, Probe) = match tensor::isa::active() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => ("AVX-512 (24 zmm chains)", probes::avx512),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => ("AVX2 + FMA (12 ymm chains)", probes::avx2),
        _ => {
            eprintln!("fma_peak: this CPU has neither AVX2 + FMA nor AVX-512");
            std::process::exit(1);
        }
    };
    let threads = rayon::current_num_threads();
    let _warm_up = gflops(probe, 1); // the clock ramps up
    report(&format!("fp32 FMA peak, {name}"), "median", probe, threads);
    #[cfg(target_arch = "x86_64")]
    if tensor::isa::bf16_unit() == tensor::isa::Bf16Unit::Avx512Bf16 {
        // the bf16 products' peak, what `bf16.sh`'s shares divide by
        let title = "bf16 peak, AVX-512-BF16 (24 zmm vdpbf16ps chains)";
        report(title, "median bf16", probes::avx512_bf16, threads);
    }
}

/// Three runs on one thread and three on `threads`, printed under `title`,
/// then the median of the latter (`kernels.sh` reads the "median," line).
fn report(title: &str, median: &str, probe: Probe, threads: usize) {
    let one: Vec<f64> = (0..3).map(|_| gflops(probe, 1)).collect();
    let mut all: Vec<f64> = (0..3).map(|_| gflops(probe, threads)).collect();
    println!("{title}");
    println!("1 thread: {one:.1?} GFLOP/s");
    println!("{threads} threads: {all:.1?} GFLOP/s");
    all.sort_by(f64::total_cmp);
    println!("{median}, {threads} threads: {:.1} GFLOP/s", all[1]);
}
