//! Times one f32 product shape with our packed kernel and with faer,
//! alternating; with `bf16`, the product of bf16 operands on the bf16 unit
//! and on the float32 fallback (`tensor::isa::set_max_bf16_unit`) instead.
//! With `cold`, each call starts with the operands out of the caches (as a
//! layer's weight in a network step), timed call by call.
//! With `avx2`, on the AVX2 kernels (`tensor::isa::set_max_isa`).
//! Usage: gemm_probe M N K [ta tb] [bf16] [cold] [avx2]  (ta/tb = 1: that operand transposed)
use tensor::{DType, Tensor};
fn main() {
    // as a network run: the heap serves the products' outputs (see `on_pool`)
    tensor::on_pool(probe)
}

fn probe() {
    let v: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (m, n, k) = (v[0], v[1], v[2]);
    if std::env::args().any(|a| a == "avx2") {
        tensor::isa::set_max_isa(tensor::isa::Isa::Avx2);
    }
    let (ta, tb) = (v.get(3) == Some(&1), v.get(4) == Some(&1));
    let a = if ta {
        Tensor::randn(&[k, m], DType::F32, 1).t()
    } else {
        Tensor::randn(&[m, k], DType::F32, 1)
    };
    let b = if tb {
        Tensor::randn(&[n, k], DType::F32, 2).t()
    } else {
        Tensor::randn(&[k, n], DType::F32, 2)
    };
    let bf16 = std::env::args().any(|a| a == "bf16");
    let (a, b) = if bf16 {
        (a.to_dtype(DType::BF16), b.to_dtype(DType::BF16))
    } else {
        (a, b)
    };
    let _g = tensor::no_grad_guard();
    let cold = std::env::args().any(|a| a == "cold");
    let mut evict = vec![0u8; if cold { 256 << 20 } else { 0 }];
    let mut reps = (2e10 / (2.0 * (m * n * k) as f64)).clamp(3.0, 200.0) as usize;
    if cold {
        reps = reps.min(20);
    }
    // `other`: faer, or the float32 fallback of a bf16 product
    let mut time = |other: bool| {
        if bf16 {
            use tensor::isa::Bf16Unit;
            tensor::isa::set_max_bf16_unit(if other { Bf16Unit::Fp32 } else { Bf16Unit::Amx });
        } else {
            tensor::ops::matmul::force_faer(other);
        }
        drop(a.matmul(&b));
        let mut total = 0.0;
        for r in 0..reps {
            // with `cold`, writing 256 MiB pushes A and B out of L1, L2 and L3
            evict
                .iter_mut()
                .step_by(64)
                .for_each(|x| *x = x.wrapping_add(r as u8));
            let t = std::time::Instant::now();
            drop(a.matmul(&b));
            total += t.elapsed().as_secs_f64();
        }
        total / reps as f64
    };
    let (mut o, mut f) = (f64::MAX, f64::MAX);
    for _ in 0..3 {
        o = o.min(time(false));
        f = f.min(time(true));
    }
    let gf = |s: f64| 2.0 * (m * n * k) as f64 / s / 1e9;
    println!(
        "{m}x{n}x{k} ta={ta} tb={tb}{}: ours{} {:.3} ms {:.1} GF/s | {} {:.3} ms {:.1} GF/s",
        if cold { " cold" } else { "" },
        if bf16 { " bf16 unit" } else { "" },
        o * 1e3,
        gf(o),
        if bf16 { "fp32 fallback" } else { "faer" },
        f * 1e3,
        gf(f)
    );
}
