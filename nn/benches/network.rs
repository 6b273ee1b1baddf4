//! The whole network: eval forward at 448x448 (batch 1), and one training
//! step of the reference objective with 2 full + 2 weak images (two forward
//! passes, one backward, one Adam step). Prints wall time, GFLOP/s (from
//! the 26.07 G multiply-adds per 448x448 image of docs/network.md) and peak RSS.
//! Run one mode per process so peak RSS is that mode's:
//!   cargo bench -p nn --bench network -- infer
//!   cargo bench -p nn --bench network -- train
//! `--size S` scales the images, `--full N --weak M` the training batches
//! (the quickstart's step: `train --size 64 --full 4 --weak 4`); `--faer`
//! runs every product on faer instead of our packed kernel; `--bf16` runs
//! the forwards under bf16 autocast (the step's: one scope per step);
//! `--conv-trace` prints, after the timed runs, every convolution pass by
//! shape and kernel: calls, time per run, share and GFLOP/s, and with
//! `--peak G` (GFLOP/s: fma_peak's figure for the unit that runs them) the
//! share of that peak each reached.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use nn::loss::{LossWeights, viper_objective};
use nn::optim::Adam;
use nn::{Ctx, ModuleExt, Viper};
use tensor::{DType, Tensor, no_grad};

/// Forward multiply-adds per 448x448 image (docs/network.md), scaled by area.
fn gmacs(size: usize) -> f64 {
    26.07 * (size as f64 / 448.0).powi(2)
}

fn peak_rss_mb() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// The system allocator, counting the bytes live and their peak: with the
/// peak RSS it tells what the graph keeps from what the heap wastes.
struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded unchanged to `System`; the counters are
// only atomics beside it.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        // SAFETY: the caller's contract for `alloc` is passed on as is.
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let live = LIVE.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as for `alloc`: `p` came from `System.alloc` with `l`.
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        // SAFETY: as for `alloc`: `p` came from `System` with `l`.
        let q = unsafe { System.realloc(p, l, new) };
        if !q.is_null() {
            let live = LIVE.fetch_add(new, Ordering::Relaxed) + new;
            PEAK.fetch_max(live, Ordering::Relaxed);
            LIVE.fetch_sub(l.size(), Ordering::Relaxed);
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn mb(bytes: usize) -> f64 {
    bytes as f64 / (1 << 20) as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    tensor::on_pool(run);
}

/// The convolution passes recorded over `runs` runs, one line per pass,
/// shape and kernel, the costliest first.
fn print_conv_trace(runs: usize, peak: Option<f64>) {
    use std::collections::BTreeMap;
    let mut by: BTreeMap<String, (usize, f64, f64)> = BTreeMap::new();
    for t in tensor::take_conv_trace() {
        let key = format!(
            "{:<10} x {:?} w {:?} s{:?} p{:?} g{} {:?}{}",
            format!("{:?}", t.pass),
            t.x,
            t.w,
            t.params.stride,
            t.params.padding,
            t.params.groups,
            t.kernel,
            if t.bf16 { " bf16" } else { "" }
        );
        let e = by.entry(key).or_default();
        *e = (e.0 + 1, e.1 + t.ms, e.2 + t.macs);
    }
    let total: f64 = by.values().map(|v| v.1).sum();
    let mut rows: Vec<_> = by.into_iter().collect();
    rows.sort_by(|a, b| b.1.1.total_cmp(&a.1.1));
    println!(
        "convolution passes, per run (of {runs}): {:.1} ms in all{}",
        total / runs as f64,
        peak.map_or(String::new(), |p| format!(
            "; shares of a {p:.1} GFLOP/s peak"
        ))
    );
    for (key, (calls, ms, macs)) in rows {
        let gflops = 2.0 * macs / (ms * 1e6);
        let share = peak.map_or(String::new(), |p| {
            format!(" {:>5.1} %pk", 100.0 * gflops / p)
        });
        println!(
            "  {:>8.2} ms {:>5.1} % {gflops:>6.1} GFLOP/s{share} {:>3}x  {key}",
            ms / runs as f64,
            100.0 * ms / total,
            calls / runs
        );
    }
}

fn run() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args
        .iter()
        .find(|a| *a == "infer" || *a == "train")
        .cloned()
        .unwrap_or_else(|| "infer".into());
    let flag = |name: &str, default: usize| -> usize {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|s| s.parse().ok())
            .unwrap_or(default)
    };
    let reps = flag("--reps", if mode == "infer" { 7 } else { 3 });
    let (nfull, nweak) = (flag("--full", 2), flag("--weak", 2));
    let size = flag("--size", 448);
    // --faer: every product through faer instead of our packed kernel
    let faer = args.iter().any(|a| a == "--faer");
    tensor::ops::matmul::force_faer(faer);
    let bf16 = args.iter().any(|a| a == "--bf16");
    let trace = args.iter().any(|a| a == "--conv-trace");
    let peak = args.iter().position(|a| a == "--peak").map(|i| {
        match args.get(i + 1).and_then(|v| v.parse::<f64>().ok()) {
            Some(p) if p > 0.0 => p,
            _ => {
                eprintln!("network: --peak takes a positive number of GFLOP/s");
                std::process::exit(2)
            }
        }
    });
    let products = |f: &mut dyn FnMut()| {
        if bf16 {
            tensor::autocast::with_bf16_autocast(f)
        } else {
            f()
        }
    };
    println!(
        "threads: {}, size {size}, mode {mode}{}{}",
        tensor::num_threads(),
        if faer { ", products on faer" } else { "" },
        if bf16 {
            format!(", bf16 autocast on {:?}", tensor::isa::bf16_unit())
        } else {
            String::new()
        }
    );
    let base = peak_rss_mb();
    if mode == "infer" {
        for fold in [false, true] {
            let mut m = Viper::new(DType::F32, 0);
            if fold {
                m.fold_batchnorm();
            }
            let x = Tensor::rand_uniform(&[1, 3, size, size], 0.0, 1.0, DType::F32, 1);
            // inference keeps one scope: the weights are rounded once, at the first run
            let _scope = bf16.then(tensor::autocast::bf16_autocast);
            let run = || no_grad(|| drop(m.forward(&x, 1.0, &mut Ctx::eval())));
            let t0 = Instant::now();
            run();
            let first = t0.elapsed().as_secs_f64();
            tensor::set_conv_trace(trace);
            let t: Vec<f64> = (0..reps)
                .map(|_| {
                    let s = Instant::now();
                    run();
                    s.elapsed().as_secs_f64()
                })
                .collect();
            // the best run too: what to compare across builds on a noisy VM
            let best = t.iter().copied().fold(f64::INFINITY, f64::min);
            let med = median(t);
            println!(
                "infer bs1 {}: first {:.1} ms, median {:.1} ms, best {:.1} ms, {:.1} GFLOP/s",
                if fold { "BN folded" } else { "BN as layers" },
                first * 1e3,
                med * 1e3,
                best * 1e3,
                2.0 * gmacs(size) / med
            );
            tensor::set_conv_trace(false);
            if trace {
                print_conv_trace(reps, peak);
            }
        }
    } else {
        let m = Viper::new(DType::F32, 0);
        let mut opt = Adam::new(m.named_parameters(), 1e-3);
        let full = Tensor::rand_uniform(&[nfull, 3, size, size], 0.0, 1.0, DType::F32, 1);
        let weak = Tensor::rand_uniform(&[nweak, 3, size, size], 0.0, 1.0, DType::F32, 2);
        let bins: Vec<usize> = (0..nfull * size * size).map(|i| (i / 97) % 9).collect();
        let ft = Tensor::randn(&[nfull, 6], DType::F32, 3);
        let ftw = Tensor::randn(&[nweak, 6], DType::F32, 4);
        let w = LossWeights::default();
        let mut phases = (vec![], vec![], vec![]);
        for rep in 0..=reps {
            let t0 = Instant::now();
            m.zero_grad();
            let mut ctx = Ctx::train(rep as u64);
            let mut terms = None;
            products(&mut || {
                let of = m.forward(&full, 0.5, &mut ctx);
                let ow = m.forward_heads(&weak, 0.5, &mut ctx);
                terms = Some(viper_objective(&of, Some(&ow), &bins, &ft, Some(&ftw), &w));
            });
            let terms = terms.expect("the forward ran");
            let after_forward = LIVE.load(Ordering::Relaxed);
            let t1 = Instant::now();
            terms.total.backward();
            let t2 = Instant::now();
            opt.step();
            let t3 = Instant::now();
            // the first step, which packs and allocates, is not timed
            tensor::set_conv_trace(trace);
            if rep > 0 {
                phases.0.push((t1 - t0).as_secs_f64());
                phases.1.push((t2 - t1).as_secs_f64());
                phases.2.push((t3 - t2).as_secs_f64());
            }
            println!(
                "  step {rep}: {:.2} s (loss {:.4}), live heap after forward {:.0} MB",
                (t3 - t0).as_secs_f64(),
                terms.total.item(),
                mb(after_forward)
            );
        }
        tensor::set_conv_trace(false);
        if trace {
            print_conv_trace(reps, peak);
        }
        let (f, b, o) = (
            median(phases.0.clone()),
            median(phases.1.clone()),
            median(phases.2.clone()),
        );
        let total: Vec<f64> = (0..phases.0.len())
            .map(|i| phases.0[i] + phases.1[i] + phases.2[i])
            .collect();
        let step = median(total);
        // forward + backward ~ 3x the forward multiply-adds
        let imgs = (nfull + nweak) as f64;
        println!(
            "train {nfull}+{nweak} step: median {step:.3} s (forward {f:.3}, backward {b:.3}, adam {o:.3}), {:.1} GFLOP/s",
            3.0 * imgs * 2.0 * gmacs(size) / step
        );
    }
    println!(
        "peak RSS: {:.0} MB (at start {:.0} MB), peak live heap {:.0} MB",
        peak_rss_mb(),
        base,
        mb(PEAK.load(Ordering::Relaxed))
    );
}
