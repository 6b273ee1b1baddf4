//! batch_norm, group_norm, softmax/log_softmax and the losses: forward
//! against naive loops (f32 and f64), gradients by finite differences.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random};
use tensor::{BatchNormParams, Conv2dParams, DType, Tensor};

/// Naive per-channel statistics of `[N, C, S]`.
fn channel_stats(x: &[f64], n: usize, c: usize, s: usize) -> Vec<(f64, f64, f64)> {
    (0..c)
        .map(|ci| {
            let vals: Vec<f64> = (0..n)
                .flat_map(|ni| (0..s).map(move |si| (ni, si)))
                .map(|(ni, si)| x[(ni * c + ci) * s + si])
                .collect();
            let m = vals.iter().sum::<f64>() / vals.len() as f64;
            let var = vals.iter().map(|v| (v - m).powi(2)).sum::<f64>() / vals.len() as f64;
            let unb = if vals.len() > 1 {
                var * vals.len() as f64 / (vals.len() - 1) as f64
            } else {
                f64::NAN
            };
            (m, var, unb)
        })
        .collect()
}

/// The statistics and gradient sums run in `LANES` partial sums plus a
/// tail: planes of two whole lane blocks and a tail (and a group of
/// several such planes) reach both, forward against the naive loop and
/// gradients by finite differences (the random cases above are smaller
/// than one block).
#[test]
fn norm_sums_cover_their_lanes() {
    use tensor::ops::reduce::LANES;
    let (n, c, s) = (2, 3, 2 * LANES + 5);
    let x = random(&[n, c, s], 7).mul_scalar(2.0).add_scalar(0.3);
    let (w, b) = (random(&[c], 8), random(&[c], 9));
    let st = channel_stats(&x.to_vec_f64(), n, c, s);
    let p = BatchNormParams {
        training: true,
        momentum: 0.0,
        eps: 1e-5,
    };
    let y = x.batch_norm(None, None, None, None, p).to_vec_f64();
    let want: Vec<f64> = x
        .to_vec_f64()
        .iter()
        .enumerate()
        .map(|(i, &v)| (v - st[(i / s) % c].0) / (st[(i / s) % c].1 + 1e-5).sqrt())
        .collect();
    assert_close(&y, &want, 1e-10, 1e-10).unwrap();
    let tol = Tolerance {
        eps: 1e-6,
        atol: 1e-5,
        rtol: 1e-4,
    };
    let g = random(&[n, c, s], 10);
    let f = |t: &[Tensor]| {
        t[0].batch_norm(None, None, Some(&t[1]), Some(&t[2]), p)
            .mul(&g)
    };
    check_gradients(f, &[x.clone(), w.clone(), b.clone()], tol).unwrap();
    // one group of one plane per channel, then one group of all three planes
    for groups in [3, 1] {
        let f = |t: &[Tensor]| {
            t[0].group_norm(groups, Some(&t[1]), Some(&t[2]), 1e-5)
                .mul(&g)
        };
        check_gradients(f, &[x.clone(), w.clone(), b.clone()], tol).unwrap();
    }
    // the fused ReLU's mask, remade from the input inside both loops
    let f = |t: &[Tensor]| {
        t[0].batch_norm_relu(None, None, Some(&t[1]), Some(&t[2]), p)
            .mul(&g)
    };
    check_gradients(f, &[x.clone(), w.clone(), b.clone()], tol).unwrap();
    for groups in [3, 1] {
        let f = |t: &[Tensor]| {
            t[0].group_norm_relu(groups, Some(&t[1]), Some(&t[2]), 1e-5)
                .mul(&g)
        };
        check_gradients(f, &[x.clone(), w.clone(), b.clone()], tol).unwrap();
    }
}

/// Gradients of `inputs` through `f(inputs) * g`, summed.
fn grads_of(f: impl Fn(&[Tensor]) -> Tensor, inputs: &[Tensor], g: &Tensor) -> Vec<Vec<f64>> {
    let leaves: Vec<Tensor> = inputs
        .iter()
        .map(|t| t.detach().requires_grad_(true))
        .collect();
    f(&leaves).mul(g).sum_all().backward();
    leaves
        .iter()
        .map(|t| t.grad().expect("a gradient").to_vec_f64())
        .collect()
}

/// The fused norm + ReLU's gradients are those of the norm then the ReLU
/// to the bit in float32 (the mask is the forward's own expression, the
/// sums the same), at planes spanning whole lane blocks and a tail, with
/// about half the outputs cut by the ReLU; in training and eval mode.
#[test]
fn fused_norm_relu_gradients_are_the_unfused_bits() {
    use tensor::ops::reduce::LANES;
    let (n, c, s) = (2, 4, 2 * LANES + 7);
    let f32s = |t: Tensor| t.to_dtype(DType::F32);
    let x = f32s(random(&[n, c, s], 11).mul_scalar(2.0).add_scalar(0.1));
    let (w, b) = (f32s(random(&[c], 12)), f32s(random(&[c], 13)));
    let g = f32s(random(&[n, c, s], 14));
    let rm = Tensor::from_f64s(&vec![0.1; c], &[c], DType::F32);
    let rv = Tensor::from_f64s(&vec![1.3; c], &[c], DType::F32);
    let inputs = [x, w, b];
    for training in [true, false] {
        let p = BatchNormParams {
            training,
            momentum: 0.0,
            eps: 1e-5,
        };
        let (rm, rv) = (Some(&rm), Some(&rv));
        let fused = |t: &[Tensor]| t[0].batch_norm_relu(rm, rv, Some(&t[1]), Some(&t[2]), p);
        let apart = |t: &[Tensor]| t[0].batch_norm(rm, rv, Some(&t[1]), Some(&t[2]), p).relu();
        assert_eq!(
            grads_of(fused, &inputs, &g),
            grads_of(apart, &inputs, &g),
            "batch norm, training {training}"
        );
    }
    let fused = |t: &[Tensor]| t[0].group_norm_relu(2, Some(&t[1]), Some(&t[2]), 1e-5);
    let apart = |t: &[Tensor]| t[0].group_norm(2, Some(&t[1]), Some(&t[2]), 1e-5).relu();
    assert_eq!(
        grads_of(fused, &inputs, &g),
        grads_of(apart, &inputs, &g),
        "group norm"
    );
}

proptest! {
    #![proptest_config(crate::common::config(128))]

    #[test]
    fn batch_norm_train_and_eval(n in 1usize..4, c in 1usize..4, spatial in prop::collection::vec(1usize..4, 0..3), affine in any::<bool>(), seed in 0u64..1000) {
        let mut shape = vec![n, c];
        shape.extend(&spatial);
        let s: usize = spatial.iter().product();
        prop_assume!(n * s > 1);
        let x = random(&shape, seed);
        let w = random(&[c], seed + 1);
        let b = random(&[c], seed + 2);
        let (wo, bo) = if affine { (Some(&w), Some(&b)) } else { (None, None) };
        let xv = x.to_vec_f64();
        let st = channel_stats(&xv, n, c, s);
        let (wv, bv) = (w.to_vec_f64(), b.to_vec_f64());
        let norm = |mean: &dyn Fn(usize) -> f64, var: &dyn Fn(usize) -> f64| -> Vec<f64> {
            xv.iter().enumerate().map(|(i, &v)| {
                let ci = (i / s) % c;
                let y = (v - mean(ci)) / (var(ci) + 1e-5).sqrt();
                if affine { y * wv[ci] + bv[ci] } else { y }
            }).collect()
        };
        // train: batch statistics, running stats updated with momentum and unbiased variance
        let rm = Tensor::from_f64s(&vec![0.2; c], &[c], DType::F64);
        let rv = Tensor::from_f64s(&vec![1.5; c], &[c], DType::F64);
        let p = BatchNormParams { training: true, momentum: 0.1, eps: 1e-5 };
        let y = x.batch_norm(Some(&rm), Some(&rv), wo, bo, p);
        assert_close(&y.to_vec_f64(), &norm(&|ci| st[ci].0, &|ci| st[ci].1), 1e-10, 1e-10).map_err(TestCaseError::fail)?;
        let want_rm: Vec<f64> = st.iter().map(|s| 0.9 * 0.2 + 0.1 * s.0).collect();
        let want_rv: Vec<f64> = st.iter().map(|s| 0.9 * 1.5 + 0.1 * s.2).collect();
        assert_close(&rm.to_vec_f64(), &want_rm, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        assert_close(&rv.to_vec_f64(), &want_rv, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        // eval: running statistics
        let ye = x.batch_norm(Some(&rm), Some(&rv), wo, bo, BatchNormParams { training: false, ..p });
        assert_close(&ye.to_vec_f64(), &norm(&|ci| want_rm[ci], &|ci| want_rv[ci]), 1e-10, 1e-10).map_err(TestCaseError::fail)?;
        // f32 agrees
        let y32 = x.to_dtype(DType::F32).batch_norm(None, None, wo.map(|t| t.to_dtype(DType::F32)).as_ref(), bo.map(|t| t.to_dtype(DType::F32)).as_ref(), p);
        assert_close(&y32.to_vec_f64(), &y.to_vec_f64(), 1e-4, 1e-4).map_err(TestCaseError::fail)?;
        // gradients in both modes, to input and affine parameters
        for training in [true, false] {
            let (rm, rv) = (rm.clone(), rv.clone());
            let f = move |t: &[Tensor]| {
                let p = BatchNormParams { training, momentum: 0.0, eps: 1e-5 };
                let (w, b) = if affine { (Some(&t[1]), Some(&t[2])) } else { (None, None) };
                t[0].batch_norm(Some(&rm), Some(&rv), w, b, p)
            };
            check_gradients(f, &[x.clone(), w.clone(), b.clone()], Tolerance { eps: 1e-6, atol: 1e-5, rtol: 1e-4 })
                .map_err(|e| TestCaseError::fail(format!("training={training}: {e}")))?;
        }
    }

    #[test]
    fn group_norm(n in 1usize..3, groups in 1usize..4, cg in 1usize..3, s in 1usize..5, seed in 0u64..1000) {
        let c = groups * cg;
        prop_assume!(cg * s > 1);
        let x = random(&[n, c, s], seed);
        let w = random(&[c], seed + 1);
        let b = random(&[c], seed + 2);
        let xv = x.to_vec_f64();
        let (wv, bv) = (w.to_vec_f64(), b.to_vec_f64());
        let mut want = vec![0.0; xv.len()];
        for ni in 0..n {
            for gi in 0..groups {
                let r = (ni * c + gi * cg) * s..(ni * c + (gi + 1) * cg) * s;
                let vals = &xv[r.clone()];
                let m = vals.iter().sum::<f64>() / vals.len() as f64;
                let var = vals.iter().map(|v| (v - m).powi(2)).sum::<f64>() / vals.len() as f64;
                for i in r {
                    let ci = (i / s) % c;
                    want[i] = (xv[i] - m) / (var + 1e-5).sqrt() * wv[ci] + bv[ci];
                }
            }
        }
        assert_close(&x.group_norm(groups, Some(&w), Some(&b), 1e-5).to_vec_f64(), &want, 1e-10, 1e-10).map_err(TestCaseError::fail)?;
        let y32 = x.to_dtype(DType::F32).group_norm(groups, Some(&w.to_dtype(DType::F32)), Some(&b.to_dtype(DType::F32)), 1e-5);
        assert_close(&y32.to_vec_f64(), &want, 1e-4, 1e-4).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].group_norm(groups, Some(&t[1]), Some(&t[2]), 1e-5), &[x.clone(), w, b], Tolerance { eps: 1e-6, atol: 1e-5, rtol: 1e-4 }).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].permute(&[0, 2, 1]).contiguous().permute(&[0, 2, 1]).group_norm(groups, None, None, 1e-5), &[x], Tolerance { eps: 1e-6, atol: 1e-5, rtol: 1e-4 }).map_err(TestCaseError::fail)?;
    }

    /// The fused norm + ReLU ops equal the two ops and have their gradients.
    #[test]
    fn fused_norm_relu(n in 1usize..3, groups in 1usize..3, cg in 1usize..3, s in 2usize..5, seed in 0u64..1000, training in any::<bool>()) {
        let c = groups * cg;
        let x = random(&[n, c, s], seed);
        let w = random(&[c], seed + 1);
        let b = random(&[c], seed + 2);
        let rm = Tensor::from_f64s(&vec![0.1; c], &[c], DType::F64);
        let rv = Tensor::from_f64s(&vec![1.2; c], &[c], DType::F64);
        let p = BatchNormParams { training, momentum: 0.0, eps: 1e-5 };
        let a = x.batch_norm_relu(Some(&rm), Some(&rv), Some(&w), Some(&b), p).to_vec_f64();
        let e = x.batch_norm(Some(&rm), Some(&rv), Some(&w), Some(&b), p).relu().to_vec_f64();
        assert_close(&a, &e, 0.0, 0.0).map_err(TestCaseError::fail)?;
        let a = x.group_norm_relu(groups, Some(&w), Some(&b), 1e-5).to_vec_f64();
        let e = x.group_norm(groups, Some(&w), Some(&b), 1e-5).relu().to_vec_f64();
        assert_close(&a, &e, 0.0, 0.0).map_err(TestCaseError::fail)?;
        let tol = Tolerance { eps: 1e-6, atol: 1e-5, rtol: 1e-4 };
        let (rm2, rv2) = (rm.clone(), rv.clone());
        check_gradients(move |t| t[0].batch_norm_relu(Some(&rm2), Some(&rv2), Some(&t[1]), Some(&t[2]), p), &[x.clone(), w.clone(), b.clone()], tol).map_err(TestCaseError::fail)?;
        if cg * s > 1 {
            check_gradients(|t| t[0].group_norm_relu(groups, Some(&t[1]), Some(&t[2]), 1e-5), &[x, w, b], tol).map_err(TestCaseError::fail)?;
        }
    }

    /// A norm's output is not kept by the rules that read it: they remake it
    /// from the norm's input. Here the SE gate's product and a convolution
    /// read it; their gradients must be those of kept values.
    #[test]
    fn remade_norm_outputs_read_by_later_rules(n in 1usize..3, groups in 1usize..3, cg in 1usize..3, seed in 0u64..1000, training in any::<bool>(), relu in any::<bool>(), group in any::<bool>()) {
        let c = groups * cg;
        let x = random(&[n, c, 3, 3], seed);
        let (w, b) = (random(&[c], seed + 1), random(&[c], seed + 2));
        let gate = random(&[n, c, 1, 1], seed + 3);
        let wc = random(&[2, c, 3, 3], seed + 4);
        let rm = Tensor::from_f64s(&vec![0.1; c], &[c], DType::F64);
        let rv = Tensor::from_f64s(&vec![1.2; c], &[c], DType::F64);
        let p = BatchNormParams { training, momentum: 0.0, eps: 1e-5 };
        let conv = Conv2dParams { padding: (1, 1), ..Default::default() };
        let tol = Tolerance { eps: 1e-6, atol: 1e-5, rtol: 1e-4 };
        let f = move |t: &[Tensor]| {
            let y = match (group, relu) {
                (false, true) => t[0].batch_norm_relu(Some(&rm), Some(&rv), Some(&t[1]), Some(&t[2]), p),
                (false, false) => t[0].batch_norm(Some(&rm), Some(&rv), Some(&t[1]), Some(&t[2]), p),
                (true, true) => t[0].group_norm_relu(groups, Some(&t[1]), Some(&t[2]), 1e-5),
                (true, false) => t[0].group_norm(groups, Some(&t[1]), Some(&t[2]), 1e-5),
            };
            y.mul(&t[3]).conv2d(&t[4], None, conv).add(&y.sqr().sum(&[1], true))
        };
        check_gradients(f, &[x, w, b, gate, wc], tol).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn softmax_log_softmax(shape in prop::collection::vec(1usize..4, 1..4), seed in 0u64..1000, dim_pick in 0usize..3) {
        let dim = dim_pick % shape.len();
        let x = random(&shape, seed).mul_scalar(3.0);
        let lse = x.logsumexp(&[dim], true);
        let want_ls = x.sub(&lse).to_vec_f64();
        assert_close(&x.log_softmax(dim).to_vec_f64(), &want_ls, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        let want_s: Vec<f64> = want_ls.iter().map(|v| v.exp()).collect();
        assert_close(&x.softmax(dim).to_vec_f64(), &want_s, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        assert_close(&x.to_dtype(DType::F32).softmax(dim).to_vec_f64(), &want_s, 1e-6, 1e-5).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].softmax(dim), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].log_softmax(dim), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn losses(n in 1usize..3, c in 2usize..5, s in 1usize..4, seed in 0u64..1000) {
        let x = random(&[n, c, s], seed).mul_scalar(2.0);
        let targets: Vec<usize> = (0..n * s).map(|i| (i * 7 + seed as usize) % c).collect();
        let xv = x.to_vec_f64();
        let mut want = 0.0;
        for ni in 0..n {
            for si in 0..s {
                let col: Vec<f64> = (0..c).map(|ci| xv[(ni * c + ci) * s + si]).collect();
                let lse = col.iter().map(|v| v.exp()).sum::<f64>().ln();
                want += lse - col[targets[ni * s + si]];
            }
        }
        want /= (n * s) as f64;
        prop_assert!((x.cross_entropy(&targets).item() - want).abs() < 1e-12);
        check_gradients(|t| t[0].cross_entropy(&targets), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
        // probability targets that do not sum to 1
        let p = random(&[n, c, s], seed + 3).abs();
        let pv = p.to_vec_f64();
        let mut want = 0.0;
        for ni in 0..n {
            for si in 0..s {
                let col: Vec<f64> = (0..c).map(|ci| xv[(ni * c + ci) * s + si]).collect();
                let lse = col.iter().map(|v| v.exp()).sum::<f64>().ln();
                for ci in 0..c { want -= pv[(ni * c + ci) * s + si] * (col[ci] - lse); }
            }
        }
        want /= (n * s) as f64;
        prop_assert!((x.cross_entropy_soft(&p).item() - want).abs() < 1e-12);
        check_gradients(|t| t[0].cross_entropy_soft(&t[1]), &[x.clone(), p], Tolerance::default()).map_err(TestCaseError::fail)?;
        let y = random(&[n, c, s], seed + 4);
        let mse: f64 = xv.iter().zip(y.to_vec_f64()).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / xv.len() as f64;
        prop_assert!((x.mse_loss(&y).item() - mse).abs() < 1e-12);
        check_gradients(|t| t[0].mse_loss(&t[1]), &[x, y], Tolerance::default()).map_err(TestCaseError::fail)?;
    }
}
