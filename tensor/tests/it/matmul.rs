//! Matrix products: every transposition case and broadcast batches, against
//! a naive triple loop, with gradients.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random};
use tensor::{DType, Tensor};

fn naive(a: &[f64], b: &[f64], m: usize, k: usize, n: usize) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            for p in 0..k {
                c[i * n + j] += a[i * k + p] * b[p * n + j];
            }
        }
    }
    c
}

/// `[m, k] x [k, n]` against the naive loop in f64 and f32, with gradients;
/// `ta` / `tb` pass transposed storage viewed back (same values, strided).
fn product_case(
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
    seed: u64,
) -> Result<(), TestCaseError> {
    let a = random(&[m, k], seed);
    let b = random(&[k, n], seed + 1);
    let want = naive(&a.to_vec_f64(), &b.to_vec_f64(), m, k, n);
    let av = |a: &Tensor| {
        if ta {
            a.t().contiguous().t()
        } else {
            a.clone()
        }
    };
    let bv = |b: &Tensor| {
        if tb {
            b.t().contiguous().t()
        } else {
            b.clone()
        }
    };
    let got = av(&a).matmul(&bv(&b));
    assert_close(&got.to_vec_f64(), &want, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
    let got32 = av(&a)
        .to_dtype(DType::F32)
        .matmul(&bv(&b).to_dtype(DType::F32));
    assert_close(&got32.to_vec_f64(), &want, 1e-5, 1e-5).map_err(TestCaseError::fail)?;
    check_gradients(
        |t| av(&t[0]).matmul(&bv(&t[1])),
        &[a, b],
        Tolerance::default(),
    )
    .map_err(TestCaseError::fail)
}

proptest! {
    #![proptest_config(crate::common::config(128))]

    #[test]
    fn all_transposition_cases(m in 1usize..9, k in 1usize..9, n in 1usize..9, ta in any::<bool>(), tb in any::<bool>(), seed in 0u64..1000) {
        product_case(m, k, n, ta, tb, seed)?;
    }

    /// Few contiguous output columns against many rows: the product runs
    /// column-major and is transposed back (`ops::matmul::gemm`).
    #[test]
    fn narrow_products(n in 1usize..20, extra in 0usize..40, k in 16usize..30, ta in any::<bool>(), tb in any::<bool>(), seed in 0u64..1000) {
        product_case(2 * n + extra, k, n, ta, tb, seed)?;
    }

    #[test]
    fn batched_with_broadcast(bs in 1usize..4, m in 1usize..5, k in 1usize..5, n in 1usize..5, bcast in 0u8..3, seed in 0u64..1000) {
        let (sa, sb) = match bcast {
            0 => (vec![bs, m, k], vec![bs, k, n]),
            1 => (vec![bs, m, k], vec![k, n]),
            _ => (vec![1, m, k], vec![bs, k, n]),
        };
        let a = random(&sa, seed);
        let b = random(&sb, seed + 1);
        let c = a.matmul(&b);
        prop_assert_eq!(c.shape(), &[bs, m, n][..]);
        for i in 0..bs {
            let ai = if sa[0] == 1 { a.narrow(0, 0, 1) } else if sa.len() == 3 { a.narrow(0, i, 1) } else { a.clone() };
            let bi = if sb.len() == 2 { b.clone() } else { b.narrow(0, i, 1) };
            let want = naive(&ai.to_vec_f64(), &bi.to_vec_f64(), m, k, n);
            assert_close(&c.narrow(0, i, 1).to_vec_f64(), &want, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        }
        check_gradients(|t| t[0].matmul(&t[1]), &[a.clone(), b.clone()], Tolerance::default()).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[1].t().matmul(&t[0].t()), &[a, b], Tolerance::default()).map_err(TestCaseError::fail)?;
    }
}

#[test]
fn large_parallel_product_matches_naive() {
    let (m, k, n) = (130, 300, 70);
    let a = random(&[m, k], 1);
    let b = random(&[n, k], 2).t();
    let want = naive(&a.to_vec_f64(), &b.to_vec_f64(), m, k, n);
    assert_close(&a.matmul(&b).to_vec_f64(), &want, 1e-10, 1e-10).unwrap();
}

#[test]
#[should_panic(expected = "inner dims differ")]
fn mismatched_inner_dims() {
    let _ = Tensor::zeros(&[2, 3], DType::F32).matmul(&Tensor::zeros(&[4, 2], DType::F32));
}
