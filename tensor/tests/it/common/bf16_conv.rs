//! A convolution through the bf16 product (`ops/mixed.rs`), forward and
//! both gradients, against the bound derived in `mixed.rs` and against
//! float64 loops of the rounded operands (which shows they were rounded).
//! Shared by the bf16 tests of `mixed.rs` and the bf16 branch cases of
//! `conv_branches.rs`.

use super::conv_ref::Shapes;
use tensor::gradcheck::random;
use tensor::{Bf16, DType};

pub fn rounded(v: &[f64]) -> Vec<f64> {
    v.iter()
        .map(|&x| Bf16::from_f32(x as f32).to_f32() as f64)
        .collect()
}

pub fn abs(v: &[f64]) -> Vec<f64> {
    v.iter().map(|x| x.abs()).collect()
}

/// bf16's unit roundoff: 8 bits of precision, so half an ulp of 1 is 2^-8.
const U: f64 = 1.0 / 256.0;

/// Checks `got` against the two float64 references of the module comment:
/// `exact` of unrounded operands, `of_rounded` of rounded ones, `mag` the
/// sums of magnitudes, `k` the terms per sum.
pub fn check_bf16(
    what: &str,
    got: &[f64],
    exact: &[f64],
    of_rounded: &[f64],
    mag: &[f64],
    k: usize,
) -> Result<(), String> {
    let bound = 2.0 * U + U * U + 4.0 * k as f64 * 2f64.powi(-24) * (1.0 + U).powi(2);
    let (mut near, mut far) = (0f64, 0f64);
    for i in 0..got.len() {
        let e = (got[i] - exact[i]).abs();
        if e > bound * mag[i] {
            return Err(format!(
                "{what}[{i}]: {} vs {} off by {e:e}, bound {:e}",
                got[i],
                exact[i],
                bound * mag[i]
            ));
        }
        near = near.max((got[i] - of_rounded[i]).abs());
        far = far.max(e);
    }
    if near * 4.0 > far {
        return Err(format!(
            "{what}: not rounded? {near:e} from the rounded operands' product, {far:e} from the exact"
        ));
    }
    Ok(())
}

/// One convolution through the bf16 product, forward and both gradients.
pub fn conv_case(s: Shapes, seed: u64) -> Result<(), String> {
    let x = random(&s.x, seed);
    let w = random(&s.w, seed + 1);
    let gy = random(&s.out(), seed + 2);
    let b = random(&[s.w[0]], seed + 3);
    let (xv, wv, gv, bv) = (
        x.to_vec_f64(),
        w.to_vec_f64(),
        gy.to_vec_f64(),
        b.to_vec_f64(),
    );
    let (xr, wr, gr) = (rounded(&xv), rounded(&wv), rounded(&gv));
    let xl = x.to_dtype(DType::F32).requires_grad_(true);
    let wl = w.to_dtype(DType::F32).requires_grad_(true);
    let bl = b.to_dtype(DType::F32).requires_grad_(true);
    let y = xl
        .to_dtype(DType::BF16)
        .conv2d(&wl.to_dtype(DType::BF16), Some(&bl), s.p);
    if y.dtype() != DType::F32 {
        return Err(format!("result is {:?}", y.dtype()));
    }
    y.backward_with(&gy.to_dtype(DType::F32));
    let [_, cg, kh, kw] = s.w;
    let [n, o, ho, wo] = s.out();
    // the bias is float32, added unrounded
    check_bf16(
        "forward",
        &y.to_vec_f64(),
        &s.forward(&xv, &wv, Some(&bv)),
        &s.forward(&xr, &wr, Some(&bv)),
        &s.forward(&abs(&xv), &abs(&wv), Some(&abs(&bv))),
        cg * kh * kw + 1,
    )?;
    let (gx, gw, gb) = s.backward(&xv, &wv, &gv);
    // the bias gradient reads the unrounded gradient: float32 sums
    let got_gb = bl.grad().expect("b grad").to_vec_f64();
    let sums = s.backward(&xv, &wv, &abs(&gv)).2;
    for i in 0..gb.len() {
        let tol = (n * ho * wo) as f64 * 2f64.powi(-24) * sums[i];
        if (got_gb[i] - gb[i]).abs() > tol {
            return Err(format!("bias gradient[{i}]: {} vs {}", got_gb[i], gb[i]));
        }
    }
    let (gxr, gwr, _) = s.backward(&xr, &wr, &gr);
    let (mx, mw, _) = s.backward(&abs(&xv), &abs(&wv), &abs(&gv));
    let og = o / s.p.groups;
    check_bf16(
        "input gradient",
        &xl.grad().expect("x grad").to_vec_f64(),
        &gx,
        &gxr,
        &mx,
        og * kh * kw,
    )?;
    check_bf16(
        "weight gradient",
        &wl.grad().expect("w grad").to_vec_f64(),
        &gw,
        &gwr,
        &mw,
        n * ho * wo,
    )
}
