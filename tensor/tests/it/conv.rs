//! conv2d against a naive seven-loop reference (f32 and f64), and its
//! gradients to input, weight and bias, over random shapes, strides,
//! paddings, dilations and groups, on strided inputs too.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random};
use tensor::{Conv2dParams, DType, Tensor};

#[allow(clippy::too_many_arguments)]
fn naive(
    x: &[f64],
    xs: [usize; 4],
    w: &[f64],
    ws: [usize; 4],
    b: Option<&[f64]>,
    p: Conv2dParams,
) -> (Vec<f64>, usize, usize) {
    let [n, c, h, wd] = xs;
    let [o, cg, kh, kw] = ws;
    let g = p.groups;
    let og = o / g;
    let ho = (h + 2 * p.padding.0 - p.dilation.0 * (kh - 1) - 1) / p.stride.0 + 1;
    let wo = (wd + 2 * p.padding.1 - p.dilation.1 * (kw - 1) - 1) / p.stride.1 + 1;
    let mut out = vec![0.0; n * o * ho * wo];
    for ni in 0..n {
        for oc in 0..o {
            let gi = oc / og;
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut s = b.map_or(0.0, |b| b[oc]);
                    for ci in 0..cg {
                        let ic = gi * cg + ci;
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let iy = (oy * p.stride.0 + ky * p.dilation.0) as isize
                                    - p.padding.0 as isize;
                                let ix = (ox * p.stride.1 + kx * p.dilation.1) as isize
                                    - p.padding.1 as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= wd as isize {
                                    continue;
                                }
                                s += x[((ni * c + ic) * h + iy as usize) * wd + ix as usize]
                                    * w[((oc * cg + ci) * kh + ky) * kw + kx];
                            }
                        }
                    }
                    out[((ni * o + oc) * ho + oy) * wo + ox] = s;
                }
            }
        }
    }
    (out, ho, wo)
}

#[derive(Debug, Clone)]
struct Case {
    n: usize,
    g: usize,
    cg: usize,
    og: usize,
    h: usize,
    w: usize,
    k: (usize, usize),
    p: Conv2dParams,
    bias: bool,
    strided: bool,
}

fn case(max_hw: usize) -> impl Strategy<Value = Case> {
    (
        1usize..3,
        1usize..4,
        1usize..4,
        1usize..4,
        1usize..4,
        1usize..4,
        1usize..3,
        1usize..3,
        0usize..3,
        0usize..3,
        1usize..3,
        1usize..3,
    )
        .prop_flat_map(move |(n, g, cg, og, kh, kw, sh, sw, ph, pw, dh, dw)| {
            let min_h = (dh * (kh - 1) + 1).saturating_sub(2 * ph).max(1);
            let min_w = (dw * (kw - 1) + 1).saturating_sub(2 * pw).max(1);
            (
                min_h..min_h + max_hw,
                min_w..min_w + max_hw,
                any::<bool>(),
                any::<bool>(),
            )
                .prop_map(move |(h, w, bias, strided)| Case {
                    n,
                    g,
                    cg,
                    og,
                    h,
                    w,
                    k: (kh, kw),
                    p: Conv2dParams {
                        stride: (sh, sw),
                        padding: (ph, pw),
                        dilation: (dh, dw),
                        groups: g,
                    },
                    bias,
                    strided,
                })
        })
}

/// The input as a permuted (non-contiguous) view when `strided`.
fn input_view(x: &Tensor, strided: bool) -> Tensor {
    if strided {
        x.permute(&[0, 1, 3, 2])
    } else {
        x.clone()
    }
}

fn run(c: &Case, seed: u64, grads: bool) -> Result<(), TestCaseError> {
    let xs = if c.strided {
        [c.n, c.g * c.cg, c.w, c.h]
    } else {
        [c.n, c.g * c.cg, c.h, c.w]
    };
    let x = random(&xs, seed);
    let w = random(&[c.g * c.og, c.cg, c.k.0, c.k.1], seed + 1);
    let b = random(&[c.g * c.og], seed + 2);
    let xv = input_view(&x, c.strided);
    let bref = b.to_vec_f64();
    let (want, ho, wo) = naive(
        &xv.to_vec_f64(),
        [c.n, c.g * c.cg, c.h, c.w],
        &w.to_vec_f64(),
        [c.g * c.og, c.cg, c.k.0, c.k.1],
        c.bias.then_some(&bref[..]),
        c.p,
    );
    let bias = c.bias.then(|| b.clone());
    let y = xv.conv2d(&w, bias.as_ref(), c.p);
    prop_assert_eq!(y.shape(), &[c.n, c.g * c.og, ho, wo][..]);
    assert_close(&y.to_vec_f64(), &want, 1e-12, 1e-12)
        .map_err(|e| TestCaseError::fail(format!("f64 forward: {e}")))?;
    let y32 = xv.to_dtype(DType::F32).conv2d(
        &w.to_dtype(DType::F32),
        bias.map(|b| b.to_dtype(DType::F32)).as_ref(),
        c.p,
    );
    assert_close(&y32.to_vec_f64(), &want, 1e-5, 1e-5)
        .map_err(|e| TestCaseError::fail(format!("f32 forward: {e}")))?;
    if grads {
        let strided = c.strided;
        let p = c.p;
        let inputs = if c.bias { vec![x, w, b] } else { vec![x, w] };
        check_gradients(
            |t| input_view(&t[0], strided).conv2d(&t[1], t.get(2), p),
            &inputs,
            Tolerance::default(),
        )
        .map_err(|e| TestCaseError::fail(format!("gradient: {e}")))?;
    }
    Ok(())
}

proptest! {
    #![proptest_config(crate::common::config(192))]

    #[test]
    fn conv2d_forward_and_gradients(c in case(5), seed in 0u64..1000) {
        run(&c, seed, true)?;
    }

    #[test]
    fn conv2d_forward_larger(c in case(20), seed in 0u64..1000) {
        run(&c, seed, false)?;
    }
}

/// The ResNeXt grouped case (32 groups x 4 channels) and pointwise, with
/// stride 2, against the naive loop.
#[test]
fn resnext_shapes() {
    for (cin, cout, k, s, pad, g, hw) in [
        (128, 128, 3, 1, 1, 32, 9),
        (256, 256, 3, 2, 1, 32, 10),
        (64, 32, 1, 1, 0, 1, 7),
        (32, 64, 1, 2, 0, 1, 7),
        (256, 256, 3, 1, 1, 32, 5),
        // small feature maps (the network at 64x64): products narrower than
        // faer's tile, computed column-major and transposed
        (1024, 256, 1, 1, 0, 1, 4),
        (512, 1024, 1, 2, 0, 1, 8),
        (32, 64, 1, 1, 0, 1, 4),
        (64, 192, 3, 1, 1, 1, 3),
    ] {
        let p = Conv2dParams::new(s, pad, 1, g);
        let x = random(&[2, cin, hw, hw], 3);
        let w = random(&[cout, cin / g, k, k], 4);
        let (want, _, _) = naive(
            &x.to_vec_f64(),
            [2, cin, hw, hw],
            &w.to_vec_f64(),
            [cout, cin / g, k, k],
            None,
            p,
        );
        assert_close(&x.conv2d(&w, None, p).to_vec_f64(), &want, 1e-11, 1e-11).unwrap();
        // gradients by the adjoint identity <conv(x), gy> = <x, dX(gy)> = <w, dW(gy)>
        let xl = x.requires_grad_(true);
        let wl = w.requires_grad_(true);
        let y = xl.conv2d(&wl, None, p);
        let gy = random(y.shape(), 5);
        y.backward_with(&gy);
        let dot = |a: &Tensor, b: &Tensor| a.mul(b).sum_all().item();
        let lhs = dot(&y.detach(), &gy);
        assert!((dot(&x, &xl.grad().unwrap()) - lhs).abs() < 1e-8 * lhs.abs().max(1.0));
        assert!((dot(&w, &wl.grad().unwrap()) - lhs).abs() < 1e-8 * lhs.abs().max(1.0));
    }
}

#[test]
#[should_panic(expected = "groups 3 must divide")]
fn bad_groups_are_rejected() {
    let _ = Tensor::zeros(&[1, 4, 5, 5], DType::F32).conv2d(
        &Tensor::zeros(&[4, 1, 3, 3], DType::F32),
        None,
        Conv2dParams::new(1, 1, 1, 3),
    );
}

/// `set_conv_trace` records each pass once, with the shape and the kernel
/// `conv2d_plan` names for it; off, nothing.
#[test]
fn trace_records_each_pass_with_its_kernel() {
    use tensor::{ConvPass, conv2d_plan, set_conv_trace, take_conv_trace};
    // a shape no other test uses, so passes of tests running beside this
    // one can be told apart
    let (xs, ws) = ([1, 6, 11, 13], [10, 3, 3, 3]);
    let p = Conv2dParams::new(2, 1, 1, 2);
    let mine = |t: &&tensor::ConvTiming| t.x == xs && t.w == ws;
    let x = random(&xs, 1).requires_grad_(true);
    let w = random(&ws, 2).requires_grad_(true);
    set_conv_trace(true);
    let y = x.conv2d(&w, None, p);
    y.sum_all().backward();
    set_conv_trace(false);
    let _ = x.conv2d(&w, None, p);
    let plan = conv2d_plan(&xs, &ws, p);
    let mut got: Vec<_> = take_conv_trace()
        .iter()
        .filter(mine)
        .map(|t| (t.pass, t.kernel, t.params, t.macs))
        .collect();
    got.sort_by_key(|t| t.0);
    let macs = (10 * 3 * 9 * 6 * 7) as f64;
    let want = vec![
        (ConvPass::Forward, plan.forward, p, macs),
        (ConvPass::InputGrad, plan.input_grad, p, macs),
        (ConvPass::WeightGrad, plan.weight_grad, p, macs),
    ];
    assert_eq!(got, want);
}

/// A weight used by two convolutions (a training step's two passes) gets
/// both gradients: on small maps (batch-wide weight gradient) the second
/// is added onto the first's buffer by the product itself, elsewhere by the
/// walk; float64 and float32 (the packed kernel), against each gradient
/// computed alone and summed.
#[test]
fn weight_used_twice_gets_both_gradients() {
    use tensor::ops::conv::conv2d_backward_weight;
    use tensor::{ConvKernel, conv2d_plan};
    let cases = [
        ([2, 8, 4, 4], [6, 8, 3, 3], Conv2dParams::new(1, 1, 1, 1)),
        ([2, 40, 3, 3], [24, 40, 1, 1], Conv2dParams::new(1, 0, 1, 1)),
        ([2, 8, 4, 4], [8, 2, 3, 3], Conv2dParams::new(1, 1, 1, 4)),
        ([1, 8, 20, 20], [6, 8, 3, 3], Conv2dParams::new(1, 1, 1, 1)),
    ];
    let mut onto = 0;
    for (xs, ws, p) in cases {
        onto += usize::from(conv2d_plan(&xs, &ws, p).weight_grad == ConvKernel::Im2colBatched);
        for dtype in [DType::F64, DType::F32] {
            let w = random(&ws, 1).to_dtype(dtype).requires_grad_(true);
            let (a, b) = (
                random(&xs, 2).to_dtype(dtype),
                random(&xs, 3).to_dtype(dtype),
            );
            let (ya, yb) = (a.conv2d(&w, None, p), b.conv2d(&w, None, p));
            let (ga, gb) = (
                random(ya.shape(), 4).to_dtype(dtype),
                random(yb.shape(), 5).to_dtype(dtype),
            );
            ya.mul(&ga).sum_all().add(&yb.mul(&gb).sum_all()).backward();
            let want = conv2d_backward_weight(&a, &ws, &p, &ga)
                .add(&conv2d_backward_weight(&b, &ws, &p, &gb));
            let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
            assert_close(
                &w.grad().unwrap().to_vec_f64(),
                &want.to_vec_f64(),
                tol,
                tol,
            )
            .unwrap_or_else(|e| panic!("{xs:?} {ws:?} {dtype:?}: {e}"));
        }
    }
    assert!(onto >= 3, "the cases must reach the batch-wide product");
}
