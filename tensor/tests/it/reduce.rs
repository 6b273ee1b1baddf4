//! Reductions over random dim sets: forward against naive loops, gradients
//! against finite differences.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random, random_distinct};
use tensor::{DType, Tensor};

/// Naive reduction: groups elements by their index with `dims` zeroed.
fn naive(x: &Tensor, dims: &[usize], f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let shape = x.shape().to_vec();
    let v = x.to_vec_f64();
    let out_shape: Vec<usize> = shape
        .iter()
        .enumerate()
        .map(|(d, &s)| if dims.contains(&d) { 1 } else { s })
        .collect();
    let n_out: usize = out_shape.iter().product();
    let mut groups = vec![Vec::new(); n_out];
    for (flat, &val) in v.iter().enumerate() {
        let mut rem = flat;
        let mut idx = vec![0; shape.len()];
        for d in (0..shape.len()).rev() {
            idx[d] = rem % shape[d];
            rem /= shape[d];
        }
        let mut o = 0;
        for d in 0..shape.len() {
            o = o * out_shape[d] + if dims.contains(&d) { 0 } else { idx[d] };
        }
        groups[o].push(val);
    }
    groups.iter().map(|g| f(g)).collect()
}

fn case() -> impl Strategy<Value = (Vec<usize>, Vec<usize>, bool, u64)> {
    prop::collection::vec(1usize..4, 1..4).prop_flat_map(|shape| {
        let r = shape.len();
        (
            Just(shape),
            prop::collection::vec(0..r, 1..=r),
            any::<bool>(),
            0u64..1000,
        )
    })
}

proptest! {
    #![proptest_config(crate::common::config(128))]

    #[test]
    fn sum_mean_var_logsumexp((shape, dims, keepdim, seed) in case()) {
        let x = random(&shape, seed);
        let mut d = dims.clone();
        d.sort();
        d.dedup();
        let n: usize = d.iter().map(|&i| shape[i]).product();
        let sum = naive(&x, &d, |g| g.iter().sum());
        assert_close(&x.sum(&d, keepdim).to_vec_f64(), &sum, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
        assert_close(&x.mean(&d, keepdim).to_vec_f64(), &mean, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        for unbiased in [false, true] {
            if unbiased && n < 2 { continue; }
            let var = naive(&x, &d, |g| {
                let m = g.iter().sum::<f64>() / g.len() as f64;
                g.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (g.len() - unbiased as usize) as f64
            });
            assert_close(&x.var(&d, unbiased, keepdim).to_vec_f64(), &var, 1e-12, 1e-10).map_err(TestCaseError::fail)?;
            check_gradients(|xs| xs[0].var(&d, unbiased, keepdim), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
        }
        let lse = naive(&x, &d, |g| g.iter().map(|v| v.exp()).sum::<f64>().ln());
        assert_close(&x.logsumexp(&d, keepdim).to_vec_f64(), &lse, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        let y = x.sum(&d, keepdim);
        let expect_rank = if keepdim { shape.len() } else { shape.len() - d.len() };
        prop_assert_eq!(y.rank(), expect_rank);
        for f in [
            (|t: &Tensor, d: &[usize], k: bool| t.sum(d, k)) as fn(&Tensor, &[usize], bool) -> Tensor,
            |t, d, k| t.mean(d, k),
            |t, d, k| t.logsumexp(d, k),
        ] {
            check_gradients(|xs| f(&xs[0], &d, keepdim), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
            // on a permuted (non-contiguous) view as well
            if shape.len() >= 2 {
                check_gradients(|xs| f(&xs[0].t(), &d, keepdim), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
            }
        }
    }

    #[test]
    fn max_and_argmax((shape, dims, keepdim, seed) in case()) {
        let x = random_distinct(&shape, seed, 0.01);
        let mut d = dims.clone();
        d.sort();
        d.dedup();
        let want = naive(&x, &d, |g| g.iter().cloned().fold(f64::NEG_INFINITY, f64::max));
        let (m, idx) = x.max_with_indices(&d, keepdim);
        assert_close(&m.to_vec_f64(), &want, 0.0, 0.0).map_err(TestCaseError::fail)?;
        let xv = x.to_vec_f64();
        for (i, &j) in idx.iter().enumerate() {
            prop_assert_eq!(xv[j], want[i]);
        }
        check_gradients(|xs| xs[0].max(&d, keepdim), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
        // argmax along one dim agrees with the max
        let a = x.argmax(d[0]);
        let m1 = x.max(&[d[0]], false).to_vec_f64();
        let strides = tensor::layout::contiguous_strides(&shape);
        let mut k = 0;
        for (o, &mv) in m1.iter().enumerate() {
            // rebuild the flat index of (o, a[o]) and check the value
            let mut rem = o;
            let mut flat = 0;
            for dd in (0..shape.len()).rev() {
                if dd == d[0] { continue; }
                flat += (rem % shape[dd]) * strides[dd];
                rem /= shape[dd];
            }
            flat += a[o] * strides[d[0]];
            prop_assert_eq!(xv[flat], mv);
            k += 1;
        }
        prop_assert_eq!(k, a.len());
    }
}

/// Sums whose kept dims are one block with >= 16 reduced values after it
/// (`[N, C, H, W]` over N, H, W, or over C, H, W; over H, W): summed in
/// place, segment by segment. Bit for bit the f64 running sum in the row
/// order (kept dims first, then reduced), in f32 and f64; a pattern that
/// does not qualify (kept dims 1 and 3) alongside.
#[test]
fn sums_over_trailing_blocks_in_place() {
    let shape = [3, 4, 5, 7];
    for dt in [DType::F32, DType::F64] {
        let x = random(&shape, 9).to_dtype(dt);
        for (dims, kept) in [
            (&[0usize, 2, 3][..], &[1usize][..]),
            (&[1, 2, 3], &[0]),
            (&[2, 3], &[0, 1]),
            (&[0, 2], &[1, 3]),
        ] {
            let red: Vec<usize> = dims.to_vec();
            let perm: Vec<usize> = kept.iter().chain(&red).copied().collect();
            let p = x.permute(&perm).to_vec_f64();
            let r: usize = red.iter().map(|&d| shape[d]).product();
            let want: Vec<f64> = p
                .chunks(r)
                .map(|row| {
                    let s = row.iter().fold(-0.0f64, |a, &v| a + v);
                    if dt == DType::F32 { s as f32 as f64 } else { s }
                })
                .collect();
            let got = x.sum(dims, false).to_vec_f64();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{dims:?} {dt:?}: {got:?} vs {want:?}"
            );
        }
    }
    let x = random(&[2, 3, 4, 5], 10);
    check_gradients(|t| t[0].sum(&[0, 2, 3], true), &[x], Tolerance::default()).unwrap();
}
