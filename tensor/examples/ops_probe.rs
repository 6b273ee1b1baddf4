//! Times memory-bound ops of a training step on one activation: batch norm
//! (+ReLU) forward in training mode and its backward, the same of the
//! group norm (+ReLU, 32 groups, as the FPN decoder's), a bf16 round trip,
//! an add and a ReLU; best of many repetitions.
//!
//! `cargo run --release -p tensor --example ops_probe -- N C H W [REPS]`

use std::time::Instant;

use tensor::ops::norm::BatchNormParams;
use tensor::{DType, Tensor};

fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let a: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| s.parse().expect("every argument is a whole number"))
        .collect();
    let [n, c, h, w] = a[..4] else {
        panic!("usage: ops_probe N C H W [REPS]");
    };
    let reps = a.get(4).copied().unwrap_or(20);
    let x = Tensor::randn(&[n, c, h, w], DType::F32, 1).requires_grad_(true);
    let g = Tensor::randn(&[n, c, h, w], DType::F32, 2);
    let (wt, b) = (
        Tensor::ones(&[c], DType::F32).requires_grad_(true),
        Tensor::zeros(&[c], DType::F32).requires_grad_(true),
    );
    let p = BatchNormParams {
        training: true,
        ..BatchNormParams::default()
    };
    let fwd = best(reps, || {
        tensor::no_grad(|| x.batch_norm_relu(None, None, Some(&wt), Some(&b), p));
    });
    let both = best(reps, || {
        let y = x.batch_norm_relu(None, None, Some(&wt), Some(&b), p);
        y.backward_with(&g);
    });
    let groups = if c % 32 == 0 { 32 } else { 1 };
    let gn_fwd = best(reps, || {
        tensor::no_grad(|| x.group_norm_relu(groups, Some(&wt), Some(&b), 1e-5));
    });
    let gn_both = best(reps, || {
        let y = x.group_norm_relu(groups, Some(&wt), Some(&b), 1e-5);
        y.backward_with(&g);
    });
    let cast = best(reps, || {
        tensor::no_grad(|| x.to_dtype(DType::BF16).to_dtype(DType::F32));
    });
    let add = best(reps, || {
        tensor::no_grad(|| x.add(&g));
    });
    let relu = best(reps, || {
        tensor::no_grad(|| x.relu());
    });
    println!(
        "bn+relu fwd {fwd:.2} ms, fwd+bwd {both:.2} ms, gn+relu ({groups} groups) fwd {gn_fwd:.2} ms, fwd+bwd {gn_both:.2} ms, bf16 round trip {cast:.2} ms, add {add:.2} ms, relu {relu:.2} ms"
    );
}
