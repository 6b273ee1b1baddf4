//! A convolution through the bf16 product (`ops/mixed.rs`), forward and
//! both gradients, against the bound derived in `mixed.rs` and against
//! float64 loops of the rounded operands (which shows they were rounded).
//! Shared by the bf16 tests of `mixed.rs` and the bf16 branch cases of
//! `conv_branches.rs`.

use super::conv_ref::Shapes;
use super::winograd_magnitudes::{F2, flipped};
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

/// Winograd's F(2x2, 3x3) on the bf16 unit rounds its transforms, `V = Bᵀ
/// d B` of the (rounded) input patches and `U = G g Gᵀ` of the (rounded)
/// kernel, as it packs them (and in the weight gradient `dM = A dY Aᵀ` and
/// `V`). Each rounded transform is `t (1 + e)`, |e| <= u, so a product of
/// two adds at most `(2u + u²) |U| |V|` to what the exact transforms of
/// the rounded operands would give, and that result is the direct sum of
/// the rounded operands (Winograd's identity), within the bound of
/// `check_bf16`. Through the output transform (`Aᵀ M A`, or `Gᵀ dU G`) the
/// added error is at most `(2u + u²) (1 + u)²` times `wmag`, the same
/// transforms on magnitudes (`|Aᵀ| (Σ |G| |g| |Gᵀ| ⊙ |Bᵀ| |d| |B|) |A|`,
/// `winograd_magnitudes.rs`), the `(1 + u)²` for the rounded operands inside
/// them; the float32 sums of the products and transforms add at most
/// `8 K 2^-24` of it. So, with `mag` the direct sum of magnitudes:
/// |y - y_exact| <= (2u + u² + 4 K 2^-24 (1 + u)²) mag
///                + ((2u + u²)(1 + u)² + 8 K 2^-24) wmag.
/// Unlike `check_bf16`, the result is not nearer to the rounded operands'
/// product than to the exact one (the transforms' rounding is of the same
/// size), so only the bound is checked.
pub fn check_bf16_winograd(
    what: &str,
    got: &[f64],
    exact: &[f64],
    (mag, wmag): (&[f64], &[f64]),
    k: usize,
) -> Result<(), String> {
    let f32_sum = k as f64 * 2f64.powi(-24);
    let direct = 2.0 * U + U * U + 4.0 * f32_sum * (1.0 + U).powi(2);
    let transforms = (2.0 * U + U * U) * (1.0 + U).powi(2) + 8.0 * f32_sum;
    for i in 0..got.len() {
        let (e, bound) = (
            (got[i] - exact[i]).abs(),
            direct * mag[i] + transforms * wmag[i],
        );
        if e > bound {
            return Err(format!(
                "{what}[{i}]: {} vs {} off by {e:e}, bound {bound:e} (Winograd on the unit)",
                got[i], exact[i]
            ));
        }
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
    // the passes on Winograd's route, where its products run on the unit
    let plan = tensor::conv2d_plan(&s.x, &s.w, s.p);
    let unit = tensor::isa::bf16_unit() != tensor::isa::Bf16Unit::Fp32;
    let wino = |k: tensor::ConvKernel| unit && k == tensor::ConvKernel::Winograd;
    let dims = [n, s.x[1], s.x[2], s.x[3]];
    let check = |what: &str,
                 on_wino: bool,
                 got: &[f64],
                 refs: [&[f64]; 3],
                 wmag: &dyn Fn() -> Vec<f64>,
                 k: usize| {
        let [exact, of_rounded, mag] = refs;
        if on_wino {
            check_bf16_winograd(what, got, exact, (mag, &wmag()), k)
        } else {
            check_bf16(what, got, exact, of_rounded, mag, k)
        }
    };
    let (ax, aw, ag) = (abs(&xv), abs(&wv), abs(&gv));
    // the bias is float32, added unrounded
    check(
        "forward",
        wino(plan.forward),
        &y.to_vec_f64(),
        [
            &s.forward(&xv, &wv, Some(&bv)),
            &s.forward(&xr, &wr, Some(&bv)),
            &s.forward(&ax, &aw, Some(&abs(&bv))),
        ],
        &|| F2.forward(&ax, &aw, dims, o),
        cg * kh * kw + 1,
    )?;
    let (gx, gw, gb) = s.backward(&xv, &wv, &gv);
    // the bias gradient reads the unrounded gradient: float32 sums
    let got_gb = bl.grad().expect("b grad").to_vec_f64();
    let sums = s.backward(&xv, &wv, &ag).2;
    for i in 0..gb.len() {
        let tol = (n * ho * wo) as f64 * 2f64.powi(-24) * sums[i];
        if (got_gb[i] - gb[i]).abs() > tol {
            return Err(format!("bias gradient[{i}]: {} vs {}", got_gb[i], gb[i]));
        }
    }
    let (gxr, gwr, _) = s.backward(&xr, &wr, &gr);
    let (mx, mw, _) = s.backward(&ax, &aw, &ag);
    let og = o / s.p.groups;
    let flipped = || flipped(&aw, o, s.x[1]);
    check(
        "input gradient",
        wino(plan.input_grad),
        &xl.grad().expect("x grad").to_vec_f64(),
        [&gx, &gxr, &mx],
        &|| F2.forward(&ag, &flipped(), [n, o, ho, wo], s.x[1]),
        og * kh * kw,
    )?;
    check(
        "weight gradient",
        wino(plan.weight_grad),
        &wl.grad().expect("w grad").to_vec_f64(),
        [&gw, &gwr, &mw],
        &|| F2.weight(&ag, &ax, dims, o),
        n * ho * wo,
    )
}
