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
