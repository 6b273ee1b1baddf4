//! Kernel benchmark: GEMM 1024^3 and the convolutions ViPER runs at 448x448,
//! forward and backward (input + weight), as GFLOP/s and as a share of the
//! fp32 FMA peak given in `FMA_PEAK_GFLOPS` (from fma_peak.c, same thread
//! count). Run: `cargo bench -p tensor --bench kernels` (see BENCHMARKS.md).

use std::time::Instant;

use tensor::ops::conv::{conv2d_backward, conv2d_backward_input, conv2d_backward_weight};
use tensor::{Conv2dParams, DType, Tensor, no_grad};

/// (name, input NCHW, weight OIHW, stride, padding, groups)
type ConvCase = (&'static str, [usize; 4], [usize; 4], usize, usize, usize);

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn timed(f: &mut impl FnMut()) -> f64 {
    let s = Instant::now();
    f();
    s.elapsed().as_secs_f64()
}

/// Median seconds of `f` with our packed GEMM and, when `compare`, with
/// every product through faer, the two alternated repetition by
/// repetition so the VM's drift hits both alike.
fn median_secs(reps: usize, compare: bool, mut f: impl FnMut()) -> (f64, Option<f64>) {
    f(); // warm-up
    let (mut ours, mut faer) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        ours.push(timed(&mut f));
        if compare {
            tensor::ops::matmul::force_faer(true);
            faer.push(timed(&mut f));
            tensor::ops::matmul::force_faer(false);
        }
    }
    (median(ours), compare.then(|| median(faer)))
}

fn main() {
    let peak: Option<f64> = std::env::var("FMA_PEAK_GFLOPS")
        .ok()
        .and_then(|v| v.parse().ok());
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 3 } else { 11 };
    // BENCH_COMPARE_FAER=1: every figure also with faer's GEMM in place of ours
    let compare = std::env::var_os("BENCH_COMPARE_FAER").is_some();
    println!("threads: {}", tensor::num_threads());
    println!(
        "{:<44} {:>10} {:>10} {:>8} {:>10}",
        "op", "ms", "GFLOP/s", "% peak", "faer ms"
    );
    let row = |name: &str, (secs, faer): (f64, Option<f64>), gflop: f64| {
        let gfs = gflop / secs;
        let share = peak.map_or("-".to_string(), |p| format!("{:.1}", 100.0 * gfs / p));
        let faer = faer.map_or("-".to_string(), |f| format!("{:.2}", f * 1e3));
        println!(
            "{name:<44} {:>10.2} {gfs:>10.1} {share:>8} {faer:>10}",
            secs * 1e3
        );
    };
    let _g = tensor::no_grad_guard();

    let a = Tensor::randn(&[1024, 1024], DType::F32, 1);
    let b = Tensor::randn(&[1024, 1024], DType::F32, 2);
    let gemm = median_secs(reps, compare, || drop(a.matmul(&b)));
    row("gemm 1024^3", gemm, 2.0 * 1024f64.powi(3) / 1e9);

    let convs: [ConvCase; 6] = [
        (
            "stem 7x7/2 3->64 @448",
            [1, 3, 448, 448],
            [64, 3, 7, 7],
            2,
            3,
            1,
        ),
        (
            "1x1 256->128 @112",
            [1, 256, 112, 112],
            [128, 256, 1, 1],
            1,
            0,
            1,
        ),
        (
            "3x3 g32 128->128 @112",
            [1, 128, 112, 112],
            [128, 4, 3, 3],
            1,
            1,
            32,
        ),
        (
            "3x3 g32 s2 256->256 @112->56",
            [1, 256, 112, 112],
            [256, 8, 3, 3],
            2,
            1,
            32,
        ),
        (
            "3x3 dense 256->128 @112",
            [1, 256, 112, 112],
            [128, 256, 3, 3],
            1,
            1,
            1,
        ),
        (
            "1x1 2048->2048 @14",
            [1, 2048, 14, 14],
            [2048, 2048, 1, 1],
            1,
            0,
            1,
        ),
    ];
    let filter = std::env::var("BENCH_FILTER").unwrap_or_default();
    for (name, xs, ws, s, p, g) in convs {
        if !name.contains(filter.as_str()) {
            continue;
        }
        let x = Tensor::randn(&xs, DType::F32, 3);
        let w = Tensor::randn(&ws, DType::F32, 4).mul_scalar(0.05);
        let prm = Conv2dParams::new(s, p, 1, g);
        let y = no_grad(|| x.conv2d(&w, None, prm));
        let gy = Tensor::randn(y.shape(), DType::F32, 5);
        let gflop = 2.0 * (y.numel() * ws[1] * ws[2] * ws[3]) as f64 / 1e9;
        let fwd = median_secs(reps, compare, || drop(x.conv2d(&w, None, prm)));
        row(&format!("{name} fwd"), fwd, gflop);
        let bwd = median_secs(reps, compare, || {
            drop(conv2d_backward(&x, &w, false, &prm, &gy))
        });
        row(&format!("{name} bwd dx+dw"), bwd, 2.0 * gflop);
        let dx = median_secs(reps, compare, || {
            drop(conv2d_backward_input(x.shape(), &w, &prm, &gy))
        });
        row(&format!("{name} bwd dx"), dx, gflop);
        let dw = median_secs(reps, compare, || {
            drop(conv2d_backward_weight(&x, w.shape(), &prm, &gy))
        });
        row(&format!("{name} bwd dw"), dw, gflop);
    }
}
