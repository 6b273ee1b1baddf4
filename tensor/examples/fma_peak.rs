//! This CPU's fp32 FMA peak, the figure the benchmarks' "% of peak" divide
//! by: independent FMA chains on the widest vectors the CPU has (AVX-512:
//! 24 zmm, AVX2: 12 ymm, enough to cover a 4-cycle latency on two ports),
//! on one thread and on every thread of the pool (`RAYON_NUM_THREADS`),
//! three runs each. Prints the median of the all-thread runs; then, where
//! the CPU has AVX-512-BF16, the same for `vdpbf16ps` chains (the bf16
//! products' peak), and where it has AMX (and the OS allows it), for
//! `tdpbf16ps` on four tile accumulators; then the rate at which the threads read memory and the
//! time a cache line takes to go from one thread to another and back,
//! which on a shared VM move in phases the FMA peak does not show (perhaps
//! where its vCPUs sit: one core complex, or two).
//! With `placement`, only those two (a few seconds: what network.sh prints
//! between its timed sections). On the 2-vCPU Zen 4 they came in two
//! states: a round trip of ~60 ns with memory read at ~35 GB/s (both vCPUs
//! on one core complex, sharing its L3) and ~350 ns with ~52 GB/s (one on
//! each of two complexes, each link to memory its own).
//! Usage: `cargo run --release -p tensor --example fma_peak [placement]`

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

#[cfg(target_arch = "x86_64")]
mod amx {
    use std::time::Instant;

    pub fn probe(iters: u64) -> (f64, f64) {
        // about an FMA probe's time: 64 cycles an iteration against its 12
        // SAFETY: chosen only where `tensor::isa::amx_permitted` (main).
        unsafe { tiles(iters / 4) }
    }

    /// Four independent `tdpbf16ps` accumulators (tmm0-3) over two A and
    /// two B tiles (tmm4-7), all 16 rows of 64 bytes: 16 x 16 x 32 x 2
    /// flops per instruction.
    ///
    /// # Safety
    /// The CPU's AMX, with the OS's permission for this process.
    unsafe fn tiles(iters: u64) -> (f64, f64) {
        #[repr(C, align(64))]
        struct Config([u8; 64]);
        let mut cfg = Config([0; 64]);
        cfg.0[0] = 1; // palette 1
        for t in 0..8 {
            cfg.0[16 + 2 * t] = 64; // bytes per row
            cfg.0[48 + t] = 16; // rows
        }
        let t = Instant::now();
        // SAFETY: a valid palette-1 configuration; the tiles are zeroed
        // before the products and released after; no memory is touched but
        // the configuration's.
        unsafe {
            std::arch::asm!(
                "ldtilecfg [{cfg}]",
                "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
                "tilezero tmm4", "tilezero tmm5", "tilezero tmm6", "tilezero tmm7",
                cfg = in(reg) &cfg,
                options(nostack, readonly)
            );
            for _ in 0..iters {
                std::arch::asm!(
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    options(nostack, nomem)
                );
            }
            std::arch::asm!("tilerelease", options(nostack, nomem));
        }
        let s = t.elapsed().as_secs_f64();
        (s, iters as f64 * 4.0 * (16 * 16 * 32 * 2) as f64)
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
    if std::env::args().any(|a| a == "placement") {
        memory_read(threads);
        return handoff();
    }
    let _warm_up = gflops(probe, 1); // the clock ramps up
    report(&format!("fp32 FMA peak, {name}"), "median", probe, threads);
    #[cfg(target_arch = "x86_64")]
    if tensor::isa::Bf16Unit::Avx512Bf16.supported() {
        // the bf16 products' peak, what `bf16.sh`'s shares divide by
        let title = "bf16 peak, AVX-512-BF16 (24 zmm vdpbf16ps chains)";
        report(title, "median bf16", probes::avx512_bf16, threads);
    }
    #[cfg(target_arch = "x86_64")]
    if tensor::isa::amx_permitted() {
        // the AMX tiles' peak, what the AMX kernel's shares divide by
        let title = "bf16 peak, AMX (4 tdpbf16ps tile accumulators)";
        report(title, "median bf16 AMX", amx::probe, threads);
    }
    memory_read(threads);
    handoff();
}

/// Nanoseconds per round trip of one cache line between two threads, each
/// waiting for the other's write (what every fork and join of the pool
/// costs at least), three runs.
fn handoff() {
    use std::sync::atomic::{AtomicU64, Ordering};
    const ROUNDS: u64 = 200_000;
    let runs: Vec<f64> = (0..3)
        .map(|_| {
            let flag = AtomicU64::new(0);
            let wait = |v: u64| {
                while flag.load(Ordering::Acquire) != v {
                    std::hint::spin_loop();
                }
            };
            std::thread::scope(|s| {
                s.spawn(|| {
                    for i in 0..ROUNDS {
                        wait(2 * i + 1);
                        flag.store(2 * i + 2, Ordering::Release);
                    }
                });
                let t = Instant::now();
                for i in 0..ROUNDS {
                    flag.store(2 * i + 1, Ordering::Release);
                    wait(2 * i + 2);
                }
                t.elapsed().as_secs_f64() / ROUNDS as f64 * 1e9
            })
        })
        .collect();
    println!("thread handoff, round trip: {runs:.0?} ns");
}

/// GB/s of `threads` threads summing their shares of a 512 MiB buffer
/// (far beyond any cache), three runs.
fn memory_read(threads: usize) {
    let words = (512usize << 20) / 8;
    let buf: Vec<u64> = (0..words as u64).collect();
    let chunk = words.div_ceil(threads.max(1));
    let runs: Vec<f64> = (0..3)
        .map(|_| {
            let t = Instant::now();
            let sum: u64 = buf
                .par_chunks(chunk)
                .map(|c| c.iter().fold(0u64, |a, &x| a.wrapping_add(x)))
                .reduce(|| 0, u64::wrapping_add);
            std::hint::black_box(sum);
            (words * 8) as f64 / t.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    println!("memory read, {threads} threads: {runs:.1?} GB/s");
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
