//! bf16: the rounding against a naive nearest-value search, conversions
//! and views, and the mixed-precision products (`ops/mixed.rs`) and bf16
//! autocast against float64 loops.
//!
//! The products round their operands, so their gradients are not those of
//! a smooth function and central finite differences say nothing of them.
//! What is checked instead, forward and backward, on one shape per kernel
//! route (every `ConvKernel` is reached, asserted through `conv2d_plan`):
//! 1. the derived bound against the float64 result of the unrounded
//!    operands. With u = 2^-8 (bf16's unit roundoff) each rounded operand
//!    is v (1 + d), |d| <= u; a product of two bf16 values is exact in
//!    float32; a float32 sum of K terms adds at most K 2^-24 of the sum of
//!    their magnitudes (first order, times 4 for Winograd's transforms).
//!    So |y - y_exact| <= (2u + u^2 + 4 K 2^-24 (1 + u)^2) sum |x| |w|.
//! 2. that the operands were rounded at all: the result is nearer (by 4x
//!    at least) to the float64 product of the rounded operands than to
//!    that of the unrounded ones.
//!
//! Where Winograd's products run on the bf16 unit, which rounds the
//! transforms too, the bound has a second term and 2. does not hold
//! (`common/bf16_conv.rs`, `check_bf16_winograd`).

use proptest::prelude::*;
use tensor::autocast::{weight_casts, with_bf16_autocast};
use tensor::gradcheck::random;
use tensor::{Bf16, Conv2dParams, ConvKernel, DType, Tensor, conv2d_plan};

use crate::common::config;
use crate::conv_branches::Shapes;
use crate::conv_branches::bf16_conv::{abs, check_bf16, conv_case, rounded};

/// The bf16 nearest to `v` by search: the two bf16 values around it, the
/// nearer in f64, ties to the even one; beyond the largest finite one,
/// infinity stands for 2^128 (where IEEE rounding sends the overflow).
fn nearest_bf16(v: f32) -> u16 {
    let bits = v.to_bits();
    let (sign, mag) = (bits & 0x8000_0000, bits & 0x7fff_ffff);
    let lo = mag & 0xffff_0000;
    let hi = lo + 0x1_0000;
    let value = |m: u32| {
        if m == 0x7f80_0000 {
            2f64.powi(128)
        } else {
            f32::from_bits(m) as f64
        }
    };
    let x = f32::from_bits(mag) as f64;
    let (dl, dh) = (x - value(lo), value(hi) - x);
    let pick = if dl < dh || (dl == dh && (lo >> 16) % 2 == 0) {
        lo
    } else {
        hi
    };
    ((sign | pick) >> 16) as u16
}

#[test]
fn rounding_special_values() {
    let cases: &[(f32, u16)] = &[
        (0.0, 0x0000),
        (-0.0, 0x8000),
        (1.0, 0x3f80),
        (f32::from_bits(0x3f80_8000), 0x3f80), // tie, even stays
        (f32::from_bits(0x3f81_8000), 0x3f82), // tie, odd goes up
        (f32::from_bits(0x3f80_8001), 0x3f81), // above the tie
        (f32::from_bits(0x3f80_7fff), 0x3f80), // below the tie
        (f32::MAX, 0x7f80),                    // overflows to infinity
        (f32::from_bits(0x7f7f_7fff), 0x7f7f), // largest that stays finite
        (f32::INFINITY, 0x7f80),
        (f32::NEG_INFINITY, 0xff80),
        (f32::from_bits(0x0000_8001), 0x0001), // subnormal, above the tie
        (f32::from_bits(0x8000_8000), 0x8000), // subnormal tie to -0
    ];
    for &(v, want) in cases {
        assert_eq!(Bf16::from_f32(v).0, want, "{v:e} ({:#010x})", v.to_bits());
    }
    for nan in [f32::NAN, -f32::NAN, f32::from_bits(0x7f80_0001)] {
        let r = Bf16::from_f32(nan).to_f32();
        assert!(r.is_nan(), "{:#x} stays NaN", nan.to_bits());
        assert_eq!(r.is_sign_negative(), nan.is_sign_negative());
    }
}

proptest! {
    #![proptest_config(config(4096))]
    #[test]
    fn rounding_is_nearest_even(bits in any::<u32>()) {
        let v = f32::from_bits(bits);
        prop_assume!(!v.is_nan());
        prop_assert_eq!(Bf16::from_f32(v).0, nearest_bf16(v), "{:#010x}", bits);
        // and back exactly
        let b = Bf16::from_f32(v);
        prop_assert_eq!(Bf16::from_f32(b.to_f32()), b);
    }
}

#[test]
fn conversions_and_views() {
    let x = random(&[3, 4, 5], 1).to_dtype(DType::F32);
    let b = x.to_dtype(DType::BF16);
    assert_eq!(b.dtype(), DType::BF16);
    let want: Vec<f64> = x
        .to_vec::<f32>()
        .iter()
        .map(|&v| Bf16::from_f32(v).to_f32() as f64)
        .collect();
    assert_eq!(b.to_vec_f64(), want);
    assert_eq!(b.to_dtype(DType::F32).to_vec_f64(), want);
    assert_eq!(b.to_dtype(DType::F64).to_vec_f64(), want);
    // from f64 through f32, as PyTorch converts
    let x64 = random(&[7], 2);
    let via32: Vec<f64> = x64
        .to_vec::<f64>()
        .iter()
        .map(|&v| Bf16::from_f32(v as f32).to_f32() as f64)
        .collect();
    assert_eq!(x64.to_dtype(DType::BF16).to_vec_f64(), via32);
    // views and copies move the bits
    let p = b.permute(&[2, 0, 1]).narrow(1, 1, 2);
    let pf = x.permute(&[2, 0, 1]).narrow(1, 1, 2);
    assert!(!p.is_contiguous());
    let pc = p.contiguous();
    assert_eq!(pc.dtype(), DType::BF16);
    assert_eq!(
        pc.to_vec_f64(),
        pf.to_dtype(DType::BF16).to_vec_f64(),
        "bf16 permute/narrow/contiguous"
    );
    assert_eq!(b.reshape(&[12, 5]).shape(), &[12, 5]);
}

/// A permuted view of dense values (a transposed weight) is converted as
/// stored and viewed permuted again, not gathered: the same values, a
/// non-contiguous result, and the gradient reaches the source through the
/// permutations. (A view with gaps takes the gather: `conversions_and_views`.)
#[test]
fn a_permuted_view_converts_as_stored() {
    let x = random(&[3, 4, 5], 3)
        .to_dtype(DType::F32)
        .requires_grad_(true);
    let p = x.permute(&[2, 0, 1]);
    let b = p.to_dtype(DType::BF16);
    assert_eq!(b.shape(), &[5, 3, 4]);
    assert!(!b.is_contiguous(), "converted as stored, viewed permuted");
    assert_eq!(
        b.to_vec_f64(),
        p.contiguous().to_dtype(DType::BF16).to_vec_f64()
    );
    let g = random(&[5, 3, 4], 4).to_dtype(DType::F32);
    b.to_dtype(DType::F32).backward_with(&g);
    assert_eq!(
        x.grad().expect("x has a gradient").to_vec_f64(),
        g.permute(&[1, 2, 0]).contiguous().to_vec_f64()
    );
}

#[test]
fn the_cast_backward_gives_float32() {
    let x = random(&[2, 3], 3).to_dtype(DType::F32).requires_grad_(true);
    let w = random(&[3, 4], 4).to_dtype(DType::F32).requires_grad_(true);
    let y = x.to_dtype(DType::BF16).matmul(&w.to_dtype(DType::BF16));
    assert_eq!(y.dtype(), DType::F32);
    y.sum_all().backward();
    assert_eq!(x.grad().expect("x grad").dtype(), DType::F32);
    assert_eq!(w.grad().expect("w grad").dtype(), DType::F32);
}

#[test]
#[should_panic(expected = "not bf16")]
fn arithmetic_on_bf16_panics_naming_the_way_out() {
    let b = Tensor::ones(&[2], DType::F32).to_dtype(DType::BF16);
    let _ = b.add(&b);
}

fn conv_shapes() -> Vec<Shapes> {
    let p = |s, pad, g| Conv2dParams::new(s, pad, 1, g);
    vec![
        // grouped, 2 channels per group: direct
        Shapes {
            x: [2, 64, 8, 8],
            w: [64, 2, 3, 3],
            p: p(1, 1, 32),
        },
        // dense 3x3 on a 32x32 map: Winograd
        Shapes {
            x: [1, 16, 32, 32],
            w: [16, 16, 3, 3],
            p: p(1, 1, 1),
        },
        // small dense 3x3: shifted forward, batched im2col gradients
        Shapes {
            x: [2, 5, 12, 12],
            w: [6, 5, 3, 3],
            p: p(1, 1, 1),
        },
        // the stem's: a direct forward of one group, im2col gradients
        Shapes {
            x: [1, 3, 20, 22],
            w: [9, 3, 7, 7],
            p: p(2, 3, 1),
        },
        // strided: im2col
        Shapes {
            x: [1, 8, 40, 40],
            w: [8, 8, 3, 3],
            p: p(2, 1, 1),
        },
        // pointwise
        Shapes {
            x: [2, 16, 7, 7],
            w: [32, 16, 1, 1],
            p: p(1, 0, 1),
        },
    ]
}

#[test]
fn bf16_conv2d_on_every_kernel_route() {
    let mut reached = Vec::new();
    for (i, s) in conv_shapes().into_iter().enumerate() {
        let plan = conv2d_plan(&s.x, &s.w, s.p);
        reached.extend([plan.forward, plan.input_grad, plan.weight_grad]);
        conv_case(s, 10 * i as u64).unwrap_or_else(|e| panic!("{s:?} ({plan:?}): {e}"));
    }
    use ConvKernel::*;
    for k in [Direct, Shifted, Winograd, Im2col, Im2colBatched] {
        assert!(reached.contains(&k), "no shape reaches {k:?}");
    }
}

/// On the bf16 unit a float32 denormal operand counts as zero however it
/// is packed (`vcvtne2ps2bf16` flushes it; the packing's scalar tails do
/// the same), even one that would round up to the least normal bf16: at
/// the start of a row (the vector part) and past the last 32 (the tail), on
/// either side of the product.
#[test]
fn denormals_count_as_zero_on_the_bf16_unit() {
    if tensor::isa::bf16_unit() != tensor::isa::Bf16Unit::Avx512Bf16 {
        return;
    }
    for (k, at) in [(64, 0), (65, 64), (97, 95)] {
        let mut a = vec![0f32; k];
        a[at] = f32::from_bits(0x007f_ffff);
        let ones = Tensor::from_vec(vec![1f32; k], &[k, 1]);
        let a = Tensor::from_vec(a, &[1, k]);
        let row = with_bf16_autocast(|| a.matmul(&ones));
        let col = with_bf16_autocast(|| ones.t().matmul(&a.t()));
        assert_eq!(
            (row.to_vec_f64()[0], col.to_vec_f64()[0]),
            (0.0, 0.0),
            "k {k}, denormal at {at}"
        );
    }
}

/// Operands strided in both dimensions (every other element of a row, every
/// third of a column): under autocast the unit's packing reads the float32
/// sources as they are, where neither rows nor columns are contiguous, so it
/// packs them as float32 and pairs the panels in place. Products of a whole
/// KC block and a remainder, several row panels and a partial column panel.
#[test]
fn bf16_matmul_of_strided_views() {
    let (m, k, n) = (29, 300, 45);
    let a = random(&[m, k, 2], 8).to_dtype(DType::F32);
    let b = random(&[k, n, 3], 9).to_dtype(DType::F32);
    let (a, b) = (a.narrow(2, 0, 1).squeeze(2), b.narrow(2, 2, 1).squeeze(2));
    let y = with_bf16_autocast(|| a.matmul(&b));
    let f64mm = |a: &[f64], b: &[f64]| {
        let (ta, tb) = (
            Tensor::from_f64s(a, &[m, k], DType::F64),
            Tensor::from_f64s(b, &[k, n], DType::F64),
        );
        ta.matmul(&tb).to_vec_f64()
    };
    let (av, bv) = (a.to_vec_f64(), b.to_vec_f64());
    check_bf16(
        "strided forward",
        &y.to_vec_f64(),
        &f64mm(&av, &bv),
        &f64mm(&rounded(&av), &rounded(&bv)),
        &f64mm(&abs(&av), &abs(&bv)),
        k,
    )
    .unwrap();
}

/// A transposed bf16 operand (a `Linear` weight as its product reads it)
/// is widened as stored and read transposed (`Tensor::to_dtype`): the same
/// bits, forward and both gradients, as through a contiguous copy of it.
#[test]
fn bf16_matmul_of_a_transposed_operand_matches_its_contiguous_copy() {
    let (m, k, n) = (37, 300, 45);
    let x = random(&[m, k], 12).to_dtype(DType::F32);
    let w = random(&[n, k], 13).to_dtype(DType::F32);
    let bits = |t: &Tensor| -> Vec<u64> { t.to_vec_f64().iter().map(|v| v.to_bits()).collect() };
    let run = |contiguous: bool| {
        let xg = x.requires_grad_(true);
        let wg = w.requires_grad_(true);
        let wt = wg.to_dtype(DType::BF16).t();
        let wt = if contiguous { wt.contiguous() } else { wt };
        assert_eq!(wt.is_contiguous(), contiguous);
        let y = xg.to_dtype(DType::BF16).matmul(&wt);
        y.backward_with(&random(&[m, n], 14).to_dtype(DType::F32));
        (
            bits(&y),
            bits(&xg.grad().expect("x has a gradient")),
            bits(&wg.grad().expect("w has a gradient")),
        )
    };
    assert_eq!(run(false), run(true));
}

#[test]
fn bf16_matmul_with_broadcast_batches() {
    let (m, k, n) = (37, 29, 41);
    let a = random(&[3, m, k], 5);
    let b = random(&[k, n], 6);
    let g = random(&[3, m, n], 7);
    let (al, bl) = (
        a.to_dtype(DType::F32).requires_grad_(true),
        b.to_dtype(DType::F32).requires_grad_(true),
    );
    let y = al.to_dtype(DType::BF16).matmul(&bl.to_dtype(DType::BF16));
    y.backward_with(&g.to_dtype(DType::F32));
    // float64 references: the same product of rounded or unrounded values
    let f64mm = |a: &[f64], b: &[f64], g: &[f64]| {
        let (ta, tb, tg) = (
            Tensor::from_f64s(a, &[3, m, k], DType::F64),
            Tensor::from_f64s(b, &[k, n], DType::F64),
            Tensor::from_f64s(g, &[3, m, n], DType::F64),
        );
        let y = ta.matmul(&tb);
        let ga = tg.matmul(&tb.t());
        let gb = ta.t().matmul(&tg).sum_to(&[k, n]);
        (y.to_vec_f64(), ga.to_vec_f64(), gb.to_vec_f64())
    };
    let (av, bv, gv) = (a.to_vec_f64(), b.to_vec_f64(), g.to_vec_f64());
    let exact = f64mm(&av, &bv, &gv);
    let of_rounded = f64mm(&rounded(&av), &rounded(&bv), &rounded(&gv));
    let mag = f64mm(&abs(&av), &abs(&bv), &abs(&gv));
    let got = [
        y.to_vec_f64(),
        al.grad().expect("a grad").to_vec_f64(),
        bl.grad().expect("b grad").to_vec_f64(),
    ];
    for (i, (what, terms)) in [
        ("forward", k),
        ("left gradient", n),
        ("right gradient", 3 * m),
    ]
    .into_iter()
    .enumerate()
    {
        let pick = |t: &(Vec<f64>, Vec<f64>, Vec<f64>)| [&t.0, &t.1, &t.2][i].clone();
        check_bf16(
            what,
            &got[i],
            &pick(&exact),
            &pick(&of_rounded),
            &pick(&mag),
            terms,
        )
        .unwrap_or_else(|e| panic!("{e}"));
    }
}

/// conv -> relu -> conv, with the first weight used by two branches.
fn two_layers(x: &Tensor, w1: &Tensor, w2: &Tensor) -> Tensor {
    let p = Conv2dParams::new(1, 1, 1, 1);
    let h = x.conv2d(w1, None, p).relu();
    let h2 = x.mul_scalar(0.5).conv2d(w1, None, p).relu();
    h.add(&h2).conv2d(w2, None, p)
}

#[test]
fn autocast_runs_products_in_bf16_with_one_copy_per_weight() {
    let f32_of = |t: Tensor| t.to_dtype(DType::F32);
    let x = f32_of(random(&[1, 3, 9, 9], 20));
    let w1 = f32_of(random(&[5, 3, 3, 3], 21)).requires_grad_(true);
    let w2 = f32_of(random(&[2, 5, 3, 3], 22)).requires_grad_(true);
    // the same graph with every product's operands cast by hand
    let (e1, e2) = (
        f32_of(random(&[5, 3, 3, 3], 21)).requires_grad_(true),
        f32_of(random(&[2, 5, 3, 3], 22)).requires_grad_(true),
    );
    let p = Conv2dParams::new(1, 1, 1, 1);
    let bf = |t: &Tensor| t.to_dtype(DType::BF16);
    let (c1, c2) = (bf(&e1), bf(&e2));
    let h = bf(&x).conv2d(&c1, None, p).relu();
    let h2 = bf(&x.mul_scalar(0.5)).conv2d(&c1, None, p).relu();
    let by_hand = bf(&h.add(&h2)).conv2d(&c2, None, p);

    // a convolution whose passes all run on the bf16 unit takes no copies
    // (the unit rounds as it packs); the others one per weight
    let on_unit = |cin: usize, cout: usize| {
        let plan = conv2d_plan(&[1, cin, 9, 9], &[cout, cin, 3, 3], p);
        let unit = tensor::isa::bf16_unit() != tensor::isa::Bf16Unit::Fp32;
        // every route but Winograd's runs on the unit
        let route = |k: ConvKernel| k != ConvKernel::Winograd;
        unit && route(plan.forward) && route(plan.input_grad) && route(plan.weight_grad)
    };
    let copies = [(3, 5), (5, 2)]
        .iter()
        .filter(|&&(i, o)| !on_unit(i, o))
        .count();
    let auto = with_bf16_autocast(|| {
        let y = two_layers(&x, &w1, &w2);
        assert_eq!(
            weight_casts(),
            copies,
            "one bf16 copy per weight off the unit"
        );
        y
    });
    assert_eq!(weight_casts(), 0, "copies dropped with the scope");
    assert_eq!(auto.to_vec_f64(), by_hand.to_vec_f64());
    // with no graph recorded, products on a bf16 unit read the float32
    // operands and round them as they pack: the same bits
    let inferred = tensor::no_grad(|| with_bf16_autocast(|| two_layers(&x, &w1, &w2)));
    assert_eq!(inferred.to_vec_f64(), by_hand.to_vec_f64());
    let plain = two_layers(&x, &w1, &w2);
    assert_ne!(
        plain.to_vec_f64(),
        auto.to_vec_f64(),
        "outside the scope: float32"
    );
    auto.sum_all().backward();
    by_hand.sum_all().backward();
    for (a, b) in [(&w1, &e1), (&w2, &e2)] {
        let (ga, gb) = (a.grad().expect("grad"), b.grad().expect("grad"));
        assert_eq!(ga.dtype(), DType::F32, "master weights' gradient");
        assert_eq!(ga.to_vec_f64(), gb.to_vec_f64());
    }
}

#[test]
fn autocast_takes_a_weight_handed_over_as_a_view() {
    use tensor::autocast::weight;
    let x = random(&[4, 6], 30).to_dtype(DType::F32);
    let w = random(&[5, 6], 31)
        .to_dtype(DType::F32)
        .requires_grad_(true);
    let by_hand = x.to_dtype(DType::BF16).matmul(&w.to_dtype(DType::BF16).t());
    let auto = with_bf16_autocast(|| {
        let a = x.matmul(&weight(&w).t());
        let b = x.matmul(&weight(&w).t());
        assert_eq!(weight_casts(), 1, "the view's parameter is rounded once");
        assert_eq!(a.to_vec_f64(), b.to_vec_f64());
        a
    });
    assert_eq!(auto.to_vec_f64(), by_hand.to_vec_f64());
    // outside a scope, `weight` is the parameter itself
    assert!(weight(&w).shares_storage(&w));
}
