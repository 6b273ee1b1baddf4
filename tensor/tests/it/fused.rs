//! Fused elementwise chains: forward against the naive loop and bit for bit
//! against the ops they replace, gradients by finite differences.
//!
//! Branches: the gate's gradient sums in `LANES` partial sums plus a tail,
//! so planes are drawn across zero, one and two lane blocks with tails;
//! each gradient is made only when asked for, so inputs take turns not
//! requiring one.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random};
use tensor::ops::reduce::LANES;
use tensor::{DType, Tensor};

proptest! {
    #![proptest_config(crate::common::config(48))]

    #[test]
    fn gate_add_relu(n in 1usize..3, c in 1usize..4, blocks in 0usize..3, tail in 0usize..LANES, seed in 0u64..1000, frozen in 0usize..4) {
        let plane = blocks * LANES + tail;
        prop_assume!(plane > 0);
        let (w, hgt) = (plane, 1);
        let h = random(&[n, c, hgt, w], seed);
        let gate = random(&[n, c, 1, 1], seed + 1);
        let short = random(&[n, c, hgt, w], seed + 2);
        let (hv, gv, sv) = (h.to_vec_f64(), gate.to_vec_f64(), short.to_vec_f64());
        let want: Vec<f64> = (0..hv.len()).map(|i| (hv[i] * gv[i / plane] + sv[i]).max(0.0)).collect();
        assert_close(&h.gate_add_relu(&gate, &short).to_vec_f64(), &want, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        // f32: the same bits as the three ops
        let f = |t: &Tensor| t.to_dtype(DType::F32);
        let fused = f(&h).gate_add_relu(&f(&gate), &f(&short)).to_vec::<f32>();
        let chain = f(&h).mul(&f(&gate)).add(&f(&short)).relu().to_vec::<f32>();
        prop_assert_eq!(fused, chain);
        // gradients, with one input (or none) not taking one
        let tol = Tolerance { eps: 1e-6, atol: 1e-5, rtol: 1e-4 };
        let mut inputs = vec![h, gate, short];
        let fixed = (frozen < 3).then(|| inputs.remove(frozen));
        let op = |t: &[Tensor]| {
            let mut all = t.to_vec();
            if let Some(x) = &fixed {
                all.insert(frozen, x.clone());
            }
            all[0].gate_add_relu(&all[1], &all[2])
        };
        check_gradients(op, &inputs, tol).map_err(TestCaseError::fail)?;
    }
}

/// `conv2d_relu` against `conv2d(..).relu()`, bit for bit: with no graph
/// (the fused in-place bias + ReLU), with a bias and without, in float32
/// and float64 and under bf16 autocast; with a graph recorded it is the two
/// ops, gradients included. Values straddle zero so the ReLU cuts some.
#[test]
fn conv2d_relu_is_conv_then_relu() {
    use tensor::autocast::with_bf16_autocast;
    use tensor::{Conv2dParams, no_grad};
    let p = Conv2dParams::new(1, 1, 1, 1);
    for dt in [DType::F32, DType::F64] {
        let x = random(&[2, 3, 7, 5], 40).to_dtype(dt);
        let w = random(&[4, 3, 3, 3], 41).to_dtype(dt);
        let b = random(&[4], 42).to_dtype(dt);
        for bias in [None, Some(&b)] {
            let want = x.conv2d(&w, bias, p).relu();
            let got = no_grad(|| x.conv2d_relu(&w, bias, p));
            assert!(want.to_vec_f64().contains(&0.0), "the ReLU cuts");
            assert_eq!(
                got.to_vec_f64(),
                want.to_vec_f64(),
                "{dt:?}, bias {}",
                bias.is_some()
            );
            if dt == DType::F32 {
                let auto = |f: &dyn Fn() -> Tensor| no_grad(|| with_bf16_autocast(f));
                assert_eq!(
                    auto(&|| x.conv2d_relu(&w, bias, p)).to_vec_f64(),
                    auto(&|| x.conv2d(&w, bias, p).relu()).to_vec_f64(),
                    "under autocast, bias {}",
                    bias.is_some()
                );
            }
        }
        let wg = w.requires_grad_(true);
        let y = x.conv2d_relu(&wg, Some(&b), p);
        y.sum_all().backward();
        let g = wg.grad().expect("weight grad");
        let we = w.detach().requires_grad_(true);
        x.conv2d(&we, Some(&b), p).relu().sum_all().backward();
        assert_eq!(g.to_vec_f64(), we.grad().expect("grad").to_vec_f64());
    }
}
