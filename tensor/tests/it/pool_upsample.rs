//! Pooling and upsampling against naive PyTorch-rule loops (f32 and f64),
//! with gradients, over random kernels, strides, paddings and ceil_mode.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random, random_distinct};
use tensor::ops::pool::pool_out_size;
use tensor::{DType, Pool2dParams, Tensor, UpsampleMode};

fn params() -> impl Strategy<Value = (Pool2dParams, usize, usize)> {
    (
        1usize..4,
        1usize..4,
        1usize..3,
        1usize..4,
        any::<bool>(),
        1usize..3,
        1usize..3,
    )
        .prop_flat_map(|(kh, kw, s, s2, ceil, d, d2)| {
            let p = (0..=kh / 2, 0..=kw / 2);
            (p, Just((kh, kw, s, s2, ceil, d, d2)), 0usize..6, 0usize..6)
        })
        .prop_map(|((ph, pw), (kh, kw, s, s2, ceil, d, d2), eh, ew)| {
            let p = Pool2dParams {
                kernel: (kh, kw),
                stride: (s, s2),
                padding: (ph, pw),
                dilation: (d, d2),
                ceil_mode: ceil,
            };
            let h = (d * (kh - 1) + 1).saturating_sub(2 * ph).max(1) + eh;
            let w = (d2 * (kw - 1) + 1).saturating_sub(2 * pw).max(1) + ew;
            (p, h, w)
        })
}

fn naive_max(x: &[f64], planes: usize, h: usize, w: usize, p: &Pool2dParams) -> Vec<f64> {
    let ho = pool_out_size(
        h,
        p.kernel.0,
        p.stride.0,
        p.padding.0,
        p.dilation.0,
        p.ceil_mode,
    );
    let wo = pool_out_size(
        w,
        p.kernel.1,
        p.stride.1,
        p.padding.1,
        p.dilation.1,
        p.ceil_mode,
    );
    let mut out = vec![];
    for pl in 0..planes {
        for oy in 0..ho {
            for ox in 0..wo {
                let mut m = f64::NEG_INFINITY;
                for ky in 0..p.kernel.0 {
                    for kx in 0..p.kernel.1 {
                        let iy =
                            (oy * p.stride.0 + ky * p.dilation.0) as isize - p.padding.0 as isize;
                        let ix =
                            (ox * p.stride.1 + kx * p.dilation.1) as isize - p.padding.1 as isize;
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            m = m.max(x[pl * h * w + iy as usize * w + ix as usize]);
                        }
                    }
                }
                out.push(m);
            }
        }
    }
    out
}

/// PyTorch's avg_pool2d rule written out independently.
fn naive_avg(
    x: &[f64],
    planes: usize,
    h: usize,
    w: usize,
    p: &Pool2dParams,
    include_pad: bool,
) -> Vec<f64> {
    let ho = pool_out_size(h, p.kernel.0, p.stride.0, p.padding.0, 1, p.ceil_mode);
    let wo = pool_out_size(w, p.kernel.1, p.stride.1, p.padding.1, 1, p.ceil_mode);
    let mut out = vec![];
    for pl in 0..planes {
        for oy in 0..ho {
            for ox in 0..wo {
                let y0 = (oy * p.stride.0) as isize - p.padding.0 as isize;
                let x0 = (ox * p.stride.1) as isize - p.padding.1 as isize;
                let y1 = (y0 + p.kernel.0 as isize).min((h + p.padding.0) as isize);
                let x1 = (x0 + p.kernel.1 as isize).min((w + p.padding.1) as isize);
                let pool = (y1 - y0) * (x1 - x0);
                let (mut s, mut cnt) = (0.0, 0);
                for iy in y0.max(0)..y1.min(h as isize) {
                    for ix in x0.max(0)..x1.min(w as isize) {
                        s += x[pl * h * w + iy as usize * w + ix as usize];
                        cnt += 1;
                    }
                }
                let div = if include_pad { pool } else { cnt };
                out.push(if div == 0 { 0.0 } else { s / div as f64 });
            }
        }
    }
    out
}

proptest! {
    #![proptest_config(crate::common::config(192))]

    #[test]
    fn max_pool((p, h, w) in params(), n in 1usize..3, c in 1usize..3, seed in 0u64..1000) {
        let x = random_distinct(&[n, c, h, w], seed, 0.01);
        let want = naive_max(&x.to_vec_f64(), n * c, h, w, &p);
        assert_close(&x.max_pool2d(p).to_vec_f64(), &want, 0.0, 0.0).map_err(TestCaseError::fail)?;
        assert_close(&x.to_dtype(DType::F32).max_pool2d(p).to_vec_f64(), &want, 1e-6, 1e-6).map_err(TestCaseError::fail)?;
        // recording a graph takes the indexed scan (above: the row-wise maxima)
        assert_close(&x.requires_grad_(true).max_pool2d(p).to_vec_f64(), &want, 0.0, 0.0).map_err(TestCaseError::fail)?;
        // windows that see only padding give -inf; clamp so finite differences stay finite
        check_gradients(|t| t[0].max_pool2d(p).clamp(-1e3, 1e3), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].permute(&[0, 1, 3, 2]).max_pool2d(p).clamp(-1e3, 1e3), std::slice::from_ref(&random_distinct(&[n, c, w, h], seed, 0.01)), Tolerance::default()).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn avg_pool((p, h, w) in params(), include_pad in any::<bool>(), seed in 0u64..1000) {
        let p = Pool2dParams { dilation: (1, 1), ..p };
        let x = random(&[2, 2, h, w], seed);
        let want = naive_avg(&x.to_vec_f64(), 4, h, w, &p, include_pad);
        assert_close(&x.avg_pool2d(p, include_pad).to_vec_f64(), &want, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        assert_close(&x.to_dtype(DType::F32).avg_pool2d(p, include_pad).to_vec_f64(), &want, 1e-6, 1e-5).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].avg_pool2d(p, include_pad), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn adaptive_avg_pool(h in 1usize..12, w in 1usize..12, oh in 1usize..5, ow in 1usize..5, seed in 0u64..1000) {
        let x = random(&[1, 3, h, w], seed);
        let v = x.to_vec_f64();
        let mut want = vec![];
        for pl in 0..3 {
            for oy in 0..oh {
                let (y0, y1) = ((oy * h) / oh, ((oy + 1) * h).div_ceil(oh));
                for ox in 0..ow {
                    let (x0, x1) = ((ox * w) / ow, ((ox + 1) * w).div_ceil(ow));
                    let mut s = 0.0;
                    for iy in y0..y1 { for ix in x0..x1 { s += v[pl * h * w + iy * w + ix]; } }
                    want.push(s / ((y1 - y0) * (x1 - x0)) as f64);
                }
            }
        }
        assert_close(&x.adaptive_avg_pool2d((oh, ow)).to_vec_f64(), &want, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].adaptive_avg_pool2d((oh, ow)), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn upsample(h in 1usize..6, w in 1usize..6, oh in 1usize..12, ow in 1usize..12, mode in 0u8..3, seed in 0u64..1000) {
        let mode = match mode { 0 => UpsampleMode::Nearest, 1 => UpsampleMode::Bilinear { align_corners: true }, _ => UpsampleMode::Bilinear { align_corners: false } };
        let x = random(&[2, 2, h, w], seed);
        let v = x.to_vec_f64();
        // PyTorch's source-index formulas, written out per mode
        let src = |o: usize, inp: usize, out: usize| -> (usize, usize, f64) {
            match mode {
                UpsampleMode::Nearest => { let i = ((o as f64 * (inp as f64 / out as f64)).floor() as usize).min(inp - 1); (i, i, 0.0) }
                UpsampleMode::Bilinear { align_corners: true } => {
                    let s = if out > 1 { o as f64 * (inp as f64 - 1.0) / (out as f64 - 1.0) } else { 0.0 };
                    let i0 = s.floor() as usize; (i0.min(inp - 1), (i0 + 1).min(inp - 1), s - i0 as f64)
                }
                UpsampleMode::Bilinear { align_corners: false } => {
                    let s = ((o as f64 + 0.5) * inp as f64 / out as f64 - 0.5).max(0.0);
                    let i0 = s.floor() as usize; (i0.min(inp - 1), (i0 + 1).min(inp - 1), s - i0 as f64)
                }
            }
        };
        let mut want = vec![];
        for pl in 0..4 {
            for oy in 0..oh {
                let (y0, y1, ly) = src(oy, h, oh);
                for ox in 0..ow {
                    let (x0, x1, lx) = src(ox, w, ow);
                    let at = |y: usize, xx: usize| v[pl * h * w + y * w + xx];
                    want.push((1.0 - ly) * ((1.0 - lx) * at(y0, x0) + lx * at(y0, x1)) + ly * ((1.0 - lx) * at(y1, x0) + lx * at(y1, x1)));
                }
            }
        }
        assert_close(&x.upsample((oh, ow), mode).to_vec_f64(), &want, 1e-12, 1e-12).map_err(TestCaseError::fail)?;
        assert_close(&x.to_dtype(DType::F32).upsample((oh, ow), mode).to_vec_f64(), &want, 1e-6, 1e-5).map_err(TestCaseError::fail)?;
        check_gradients(|t| t[0].upsample((oh, ow), mode), std::slice::from_ref(&x), Tolerance::default()).map_err(TestCaseError::fail)?;
    }
}

/// The SE-ResNeXt stem pool: 3x3 stride 2 ceil_mode on an odd size.
/// A NaN in a window is its maximum (as in PyTorch), with a graph recorded
/// (the indexed scan) or not (row-wise maxima), wherever it lies.
#[test]
fn max_pool_propagates_nan() {
    let p = Pool2dParams::new(3, 2, 1, false);
    for at in [0, 4, 12, 24] {
        let mut v: Vec<f32> = (0..25).map(|i| i as f32).collect();
        v[at] = f32::NAN;
        let x = Tensor::from_vec(v, &[1, 1, 5, 5]);
        let plain = x.max_pool2d(p).to_vec::<f32>();
        let indexed = x.requires_grad_(true).max_pool2d(p).to_vec::<f32>();
        let (r, c) = (at / 5, at % 5);
        for (i, (a, b)) in plain.iter().zip(&indexed).enumerate() {
            let (oy, ox) = (i / 3, i % 3);
            let seen = (2 * oy).abs_diff(r) <= 1 && (2 * ox).abs_diff(c) <= 1;
            assert_eq!(a.is_nan(), seen, "NaN at {at}, output {i}: {a}");
            assert_eq!(b.is_nan(), seen, "NaN at {at}, output {i} (indexed): {b}");
        }
    }
}

#[test]
fn stem_pool_ceil_mode_shape() {
    let x = Tensor::zeros(&[1, 1, 112, 112], DType::F32);
    assert_eq!(
        x.max_pool2d(Pool2dParams::new(3, 2, 0, true)).shape(),
        &[1, 1, 56, 56]
    );
    let x = Tensor::zeros(&[1, 1, 7, 7], DType::F32);
    assert_eq!(
        x.max_pool2d(Pool2dParams::new(3, 2, 0, true)).shape(),
        &[1, 1, 3, 3]
    );
    assert_eq!(
        x.max_pool2d(Pool2dParams::new(2, 2, 0, true)).shape(),
        &[1, 1, 4, 4]
    );
    assert_eq!(
        x.max_pool2d(Pool2dParams::new(2, 2, 0, false)).shape(),
        &[1, 1, 3, 3]
    );
    assert_eq!(
        Tensor::zeros(&[1, 1, 2, 2], DType::F32)
            .upsample_nearest(2)
            .shape(),
        &[1, 1, 4, 4]
    );
}

/// Output lengths PyTorch 2.15 gives, (length, kernel, stride, padding,
/// dilation, ceil_mode, output), read off `F.max_pool2d` on a 1 x length
/// input (and, for dilation 1, `F.avg_pool2d`, which agreed): hand-picked
/// ceil_mode edges (the last window starting in the padding is dropped)
/// and the network's stem pool, then a seeded random sweep. Checked against
/// both ops here, so our size rule is tested against PyTorch rather than
/// against itself.
const TORCH_POOL_SIZES: &[(usize, usize, usize, usize, usize, bool, usize)] = &[
    (1, 1, 1, 0, 1, true, 1),
    (1, 2, 4, 1, 1, true, 1),
    (2, 2, 2, 1, 1, true, 2),
    (2, 2, 3, 1, 1, true, 1),
    (3, 3, 2, 1, 1, false, 2),
    (3, 3, 5, 1, 1, true, 1),
    (4, 1, 4, 0, 3, false, 1),
    (4, 2, 1, 0, 1, true, 3),
    (4, 2, 4, 0, 1, true, 1),
    (4, 2, 4, 0, 3, false, 1),
    (4, 3, 3, 1, 1, true, 2),
    (5, 1, 3, 0, 1, true, 2),
    (5, 2, 2, 1, 1, true, 3),
    (5, 2, 4, 1, 3, true, 2),
    (6, 2, 3, 1, 3, true, 3),
    (6, 2, 4, 1, 3, true, 2),
    (6, 3, 3, 1, 1, true, 3),
    (7, 1, 2, 0, 3, true, 4),
    (7, 2, 2, 0, 1, false, 3),
    (7, 2, 2, 0, 1, true, 4),
    (7, 3, 2, 0, 1, true, 3),
    (8, 2, 1, 1, 1, true, 9),
    (8, 2, 3, 1, 1, true, 3),
    (8, 2, 3, 1, 2, false, 3),
    (8, 2, 4, 1, 2, false, 2),
    (8, 4, 1, 1, 1, false, 7),
    (8, 4, 1, 1, 2, true, 4),
    (8, 4, 2, 1, 1, false, 4),
    (9, 1, 3, 0, 3, true, 3),
    (9, 1, 4, 0, 2, false, 3),
    (9, 2, 4, 1, 1, true, 3),
    (9, 3, 2, 1, 2, true, 4),
    (10, 2, 4, 0, 3, false, 2),
    (10, 3, 3, 1, 1, true, 4),
    (10, 3, 4, 0, 3, true, 2),
    (10, 3, 4, 1, 1, true, 3),
    (10, 4, 4, 0, 1, true, 3),
    (11, 2, 1, 1, 1, false, 12),
    (11, 2, 1, 1, 1, true, 12),
    (11, 2, 3, 0, 2, false, 3),
    (11, 3, 3, 0, 1, true, 4),
    (11, 3, 3, 1, 2, false, 3),
    (11, 3, 4, 0, 1, false, 3),
    (11, 3, 4, 0, 2, false, 2),
    (11, 4, 2, 2, 3, false, 3),
    (12, 1, 2, 0, 1, false, 6),
    (12, 2, 1, 0, 3, false, 9),
    (12, 4, 2, 1, 1, true, 6),
    (12, 4, 2, 1, 2, true, 5),
    (13, 1, 1, 0, 2, true, 13),
    (13, 1, 4, 0, 2, false, 4),
    (13, 4, 1, 0, 2, true, 7),
    (13, 4, 4, 1, 2, true, 3),
    (14, 4, 3, 2, 3, true, 4),
    (15, 3, 1, 0, 1, false, 13),
    (15, 4, 1, 2, 2, true, 13),
    (17, 3, 1, 1, 3, true, 13),
    (20, 4, 2, 1, 3, false, 7),
    (112, 3, 2, 0, 1, true, 56),
    (113, 3, 2, 0, 1, true, 56),
];

#[test]
fn pool_sizes_match_pytorch() {
    for &(len, k, s, pad, d, ceil, want) in TORCH_POOL_SIZES {
        let p = Pool2dParams {
            kernel: (1, k),
            stride: (1, s),
            padding: (0, pad),
            dilation: (1, d),
            ceil_mode: ceil,
        };
        let x = Tensor::zeros(&[1, 1, 1, len], DType::F32);
        let case =
            format!("length {len} kernel {k} stride {s} padding {pad} dilation {d} ceil {ceil}");
        assert_eq!(x.max_pool2d(p).shape()[3], want, "max_pool2d, {case}");
        assert_eq!(
            pool_out_size(len, k, s, pad, d, ceil),
            want,
            "pool_out_size, {case}"
        );
        if d == 1 {
            assert_eq!(x.avg_pool2d(p, true).shape()[3], want, "avg_pool2d, {case}");
        }
    }
}
