//! Times one convolution's forward, input gradient and weight gradient,
//! best and median of many repetitions (the best is what to compare across
//! builds on a noisy VM), and names the kernel of each pass.
//!
//! `cargo run --release -p tensor --example conv_probe -- N C H W O K STRIDE PAD GROUPS [REPS]`
//! e.g. the ResNeXt 3x3 g32 layer at 112²: `1 128 112 112 128 3 1 1 32`.
//! With `BF16=1` in the environment: the forward under bf16 autocast, and
//! forward + both gradients of the mixed-precision op through autograd.
//! With `AVX2=1`: on the AVX2 kernels (`tensor::isa::set_max_isa`).

use std::time::Instant;

use tensor::ops::conv::{conv2d_backward_input, conv2d_backward_weight};
use tensor::{Conv2dParams, DType, Tensor, conv2d_plan, no_grad_guard};

fn main() {
    let a: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("every argument is a whole number"))
        .collect();
    let [n, c, h, w, o, k, s, p, g] = a[..9] else {
        panic!("usage: conv_probe N C H W O K STRIDE PAD GROUPS [REPS]");
    };
    let reps = a.get(9).copied().unwrap_or(30);
    if std::env::var_os("AVX2").is_some() {
        tensor::isa::set_max_isa(tensor::isa::Isa::Avx2);
    }
    let _g = no_grad_guard();
    let prm = Conv2dParams::new(s, p, 1, g);
    let x = Tensor::randn(&[n, c, h, w], DType::F32, 3);
    let wt = Tensor::randn(&[o, c / g, k, k], DType::F32, 4).mul_scalar(0.05);
    let y = x.conv2d(&wt, None, prm);
    let gy = Tensor::randn(y.shape(), DType::F32, 5);
    let gflop = 2.0 * (y.numel() * (c / g) * k * k) as f64 / 1e9;
    println!(
        "threads {}, plan {:?}",
        tensor::num_threads(),
        conv2d_plan(x.shape(), wt.shape(), prm)
    );
    let time = |name: &str, f: &dyn Fn()| {
        f();
        let mut t: Vec<f64> = (0..reps)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64()
            })
            .collect();
        t.sort_by(f64::total_cmp);
        println!(
            "{name:<4} best {:8.3} ms ({:6.1} GFLOP/s)  median {:8.3} ms",
            t[0] * 1e3,
            gflop / t[0],
            t[reps / 2] * 1e3
        );
    };
    if std::env::var_os("BF16").is_some() {
        use tensor::autocast::with_bf16_autocast;
        time("fwd", &|| {
            drop(with_bf16_autocast(|| x.conv2d(&wt, None, prm)))
        });
        drop(_g);
        let (xl, wl) = (x.requires_grad_(true), wt.requires_grad_(true));
        time("f+b", &|| {
            let y = with_bf16_autocast(|| xl.conv2d(&wl, None, prm));
            y.backward_with(&gy);
        });
        return;
    }
    time("fwd", &|| drop(x.conv2d(&wt, None, prm)));
    time("dx", &|| {
        drop(conv2d_backward_input(x.shape(), &wt, &prm, &gy))
    });
    time("dw", &|| {
        drop(conv2d_backward_weight(&x, wt.shape(), &prm, &gy))
    });
}
