//! Unary and broadcasting binary ops: forward against scalar f64 formulas,
//! backward against finite differences, on strided inputs too.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random};
use tensor::{DType, Tensor};

fn shape_strategy() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(1usize..4, 1..4)
}

/// Optionally view the input transposed (non-contiguous) before the op.
fn maybe_strided(x: &Tensor, strided: bool) -> Tensor {
    if strided && x.rank() >= 2 {
        x.t()
    } else {
        x.clone()
    }
}

type Unary = (&'static str, fn(&Tensor) -> Tensor, fn(f64) -> f64, bool);

fn unaries() -> Vec<Unary> {
    vec![
        ("neg", |t| t.neg(), |x| -x, false),
        ("exp", |t| t.exp(), f64::exp, false),
        (
            "log",
            |t| t.abs().add_scalar(0.5).log(),
            |x| (x.abs() + 0.5).ln(),
            false,
        ),
        (
            "sqrt",
            |t| t.abs().add_scalar(0.5).sqrt(),
            |x| (x.abs() + 0.5).sqrt(),
            false,
        ),
        ("abs", |t| t.abs(), f64::abs, false),
        ("relu", |t| t.relu(), |x| x.max(0.0), false),
        (
            "sigmoid",
            |t| t.sigmoid(),
            |x| 1.0 / (1.0 + (-x).exp()),
            false,
        ),
        ("tanh", |t| t.tanh(), f64::tanh, false),
        (
            "affine",
            |t| t.affine(-1.5, 0.25),
            |x| x * -1.5 + 0.25,
            false,
        ),
        ("add_scalar", |t| t.add_scalar(2.0), |x| x + 2.0, false),
        ("mul_scalar", |t| t.mul_scalar(3.0), |x| x * 3.0, false),
        ("sub_scalar", |t| t.sub_scalar(1.0), |x| x - 1.0, false),
        ("div_scalar", |t| t.div_scalar(4.0), |x| x / 4.0, false),
        (
            "powf",
            |t| t.abs().add_scalar(0.5).powf(2.5),
            |x| (x.abs() + 0.5).powf(2.5),
            false,
        ),
        ("sqr", |t| t.sqr(), |x| x * x, false),
        (
            "clamp",
            |t| t.clamp(-0.4, 0.3),
            |x| x.clamp(-0.4, 0.3),
            true,
        ),
    ]
}

proptest! {
    #![proptest_config(crate::common::config(96))]

    #[test]
    fn unary_forward_and_grad(shape in shape_strategy(), seed in 0u64..1000, strided in any::<bool>()) {
        let x = random(&shape, seed);
        for (name, f, reference, _) in unaries() {
            let y = f(&maybe_strided(&x, strided));
            let xv = maybe_strided(&x, strided).to_vec_f64();
            let want: Vec<f64> = xv.iter().map(|&v| reference(v)).collect();
            assert_close(&y.to_vec_f64(), &want, 1e-12, 1e-12).map_err(|e| TestCaseError::fail(format!("{name}: {e}")))?;
            check_gradients(|xs| f(&maybe_strided(&xs[0], strided)), std::slice::from_ref(&x), Tolerance::default())
                .map_err(|e| TestCaseError::fail(format!("{name}: {e}")))?;
        }
    }

    #[test]
    fn unary_f32_matches_f64(shape in shape_strategy(), seed in 0u64..1000) {
        let x = random(&shape, seed);
        let x32 = x.to_dtype(DType::F32);
        for (name, f, _, _) in unaries() {
            let a = f(&x32).to_vec_f64();
            let b = f(&x).to_vec_f64();
            assert_close(&a, &b, 1e-5, 1e-5).map_err(|e| TestCaseError::fail(format!("{name}: {e}")))?;
        }
    }

    /// Two shapes that broadcast: each dim of `b` is either the same, 1, or dropped.
    #[test]
    fn binary_broadcast(shape in shape_strategy(), mask in prop::collection::vec(0u8..3, 4), drop_lead in 0usize..2, seed in 0u64..1000, strided in any::<bool>()) {
        let bshape: Vec<usize> = shape.iter().enumerate().map(|(i, &d)| if mask[i] == 1 { 1 } else { d }).collect();
        let bshape = bshape[drop_lead.min(bshape.len() - 1)..].to_vec();
        let a = random(&shape, seed);
        let b = random(&bshape, seed + 7).abs().add_scalar(0.5); // keep away from 0 for div
        type Bin = (&'static str, fn(&Tensor, &Tensor) -> Tensor, fn(f64, f64) -> f64);
        let ops: Vec<Bin> = vec![
            ("add", |a, b| a + b, |x, y| x + y),
            ("sub", |a, b| a - b, |x, y| x - y),
            ("mul", |a, b| a * b, |x, y| x * y),
            ("div", |a, b| a / b, |x, y| x / y),
        ];
        for (name, f, reference) in ops {
            // the broadcast pattern both ways round
            let y = f(&a, &b);
            prop_assert_eq!(y.shape(), a.shape());
            let be = b.expand(a.shape()).to_vec_f64();
            let want: Vec<f64> = a.to_vec_f64().iter().zip(&be).map(|(&x, &y)| reference(x, y)).collect();
            assert_close(&y.to_vec_f64(), &want, 1e-12, 1e-12).map_err(|e| TestCaseError::fail(format!("{name}: {e}")))?;
            check_gradients(|xs| f(&maybe_strided(&xs[0], strided), &maybe_strided(&xs[1].expand(xs[0].shape()), strided)), &[a.clone(), b.clone()], Tolerance::default())
                .map_err(|e| TestCaseError::fail(format!("{name} (expanded): {e}")))?;
            // (a squared + 0.5 as the divisor, away from 0)
            check_gradients(|xs| f(&xs[1], &xs[0].sqr().add_scalar(0.5)), &[a.clone(), b.clone()], Tolerance::default())
                .map_err(|e| TestCaseError::fail(format!("{name} (b op a): {e}")))?;
        }
    }
}

#[test]
#[should_panic(expected = "do not broadcast")]
fn incompatible_shapes_are_rejected() {
    let _ = Tensor::zeros(&[2, 3], DType::F32).add(&Tensor::zeros(&[4], DType::F32));
}

/// A per-channel value broadcast over a dense tensor (`[N, C, H, W]` with
/// `[N, C, 1, 1]` or `[1, C, 1, 1]`, either side): the blocked path of
/// `broadcast_map` (dense side contiguous, the other constant over >= 16
/// trailing elements, at least `PAR_MIN` = 2^15 elements). Bit for bit the
/// op on the materialised broadcast, in f32 and f64; gradients by finite
/// differences.
#[test]
fn per_channel_broadcast_blocks() {
    let big = [2, 3, 74, 74]; // 32856 >= 2^15 elements
    for bshape in [[2, 3, 1, 1], [1, 3, 1, 1]] {
        for dt in [DType::F32, DType::F64] {
            let x = random(&big, 1).to_dtype(dt);
            let s = random(&bshape, 2).abs().add_scalar(0.5).to_dtype(dt);
            let se = s.expand(&big).contiguous();
            type Bin = fn(&Tensor, &Tensor) -> Tensor;
            let ops: [(&str, Bin); 4] = [
                ("add", |a, b| a.add(b)),
                ("sub", |a, b| a.sub(b)),
                ("mul", |a, b| a.mul(b)),
                ("div", |a, b| a.div(b)),
            ];
            for (name, f) in ops {
                for (got, want) in [(f(&x, &s), f(&x, &se)), (f(&s, &x), f(&se, &x))] {
                    assert_eq!(got.shape(), &big[..]);
                    let (g, w) = (got.to_vec_f64(), want.to_vec_f64());
                    assert!(
                        g.iter().zip(&w).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{name} {bshape:?} {dt:?}: blocked broadcast differs"
                    );
                }
            }
        }
    }
    // gradients at 2^15 elements: the scale's entry by entry; the input's
    // along random directions (entry by entry would take 65k evaluations)
    let x = random(&[1, 2, 128, 128], 3);
    let s = random(&[1, 2, 1, 1], 4);
    check_gradients(
        |t| x.mul(&t[0]),
        std::slice::from_ref(&s),
        Tolerance::default(),
    )
    .unwrap();
    let r = random(x.shape(), 5);
    let loss = |x: &Tensor| x.mul(&s).mul(&r).sum_all().item();
    let xl = x.requires_grad_(true);
    xl.mul(&s).mul(&r).sum_all().backward();
    let gx = xl.grad().unwrap();
    for seed in 0..3 {
        let v = random(x.shape(), 100 + seed);
        let h = 1e-6;
        let fd = (loss(&x.add(&v.mul_scalar(h))) - loss(&x.sub(&v.mul_scalar(h)))) / (2.0 * h);
        let an = gx.mul(&v).sum_all().item();
        assert!(
            (fd - an).abs() <= 1e-6 * an.abs().max(1.0),
            "direction {seed}: {fd} vs {an}"
        );
    }
}
