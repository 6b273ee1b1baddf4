//! Weight panels kept across convolutions that record nothing
//! (`ops/packed/kept.rs`): the kept panels give the bits of a fresh
//! packing on every route whose products take the weight as A (pointwise
//! per image and batch-wide, im2col tiles, the gathered shifted product),
//! with the work split by columns (both threads read one packing) and by
//! rows (one packing per thread's rows), in float32 and on the bf16 unit;
//! and a weight changed in place, or replaced, is packed again.

use tensor::autocast::with_bf16_autocast;
use tensor::{Conv2dParams, ConvKernel, DType, Tensor, conv2d_plan, no_grad};

/// (input NCHW, weight OIHW, params, the forward route it must take)
fn cases() -> Vec<([usize; 4], [usize; 4], Conv2dParams, ConvKernel)> {
    let tiles = tensor::ops::matmul::PackedTiles::active();
    // a map wider than one column block of B, so A's panels serve several
    let wide = tiles.map_or(64, |t| t.nc + t.nr + 3);
    let small = tensor::ops::conv::tiles::SMALL_MAP;
    let few = tensor::ops::conv::tiles::DIRECT_FEW_CHANNELS + 1;
    vec![
        // pointwise per image, split by columns: m = 40 < n
        (
            [1, 24, 1, wide],
            [40, 24, 1, 1],
            Conv2dParams::default(),
            ConvKernel::Im2col,
        ),
        // pointwise per image, split by rows: m = 300 > n, several MC blocks
        (
            [2, 40, 4, 33],
            [300, 40, 1, 1],
            Conv2dParams::default(),
            ConvKernel::Im2col,
        ),
        // pointwise batch-wide (a small map), two groups
        (
            [3, 16, 2, small / 4],
            [48, 8, 1, 1],
            Conv2dParams {
                groups: 2,
                ..Conv2dParams::default()
            },
            ConvKernel::Im2col,
        ),
        // im2col tiles: a strided 5x5 (of more channels than the direct
        // forward takes for one group)
        (
            [1, few, 40, 44],
            [20, few, 5, 5],
            Conv2dParams::new(2, 2, 1, 1),
            ConvKernel::Im2col,
        ),
        // the gathered shifted product: a 3x3 without padding
        (
            [2, 12, 20, 24],
            [36, 12, 3, 3],
            Conv2dParams::new(1, 0, 1, 1),
            ConvKernel::Shifted,
        ),
    ]
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.to_vec::<f32>().iter().map(|v| v.to_bits()).collect()
}

/// The convolution with a graph recorded (nothing kept: a fresh packing).
fn fresh(x: &Tensor, w: &Tensor, p: Conv2dParams, bf16: bool) -> Vec<u32> {
    let xg = x.requires_grad_(true);
    let y = if bf16 {
        with_bf16_autocast(|| xg.conv2d(w, None, p))
    } else {
        xg.conv2d(w, None, p)
    };
    bits(&y)
}

fn inferred(x: &Tensor, w: &Tensor, p: Conv2dParams, bf16: bool) -> Vec<u32> {
    let y = if bf16 {
        no_grad(|| with_bf16_autocast(|| x.conv2d(w, None, p)))
    } else {
        no_grad(|| x.conv2d(w, None, p))
    };
    bits(&y)
}

#[test]
fn kept_panels_give_the_bits_of_a_fresh_packing() {
    for (i, (xs, ws, p, route)) in cases().into_iter().enumerate() {
        assert_eq!(conv2d_plan(&xs, &ws, p).forward, route, "case {i}");
        let x = Tensor::randn(&xs, DType::F32, 10 + i as u64);
        let w = Tensor::randn(&ws, DType::F32, 20 + i as u64);
        for bf16 in [false, true] {
            let want = fresh(&x, &w, p, bf16);
            // the first call packs and keeps, the second reads what it kept
            assert_eq!(inferred(&x, &w, p, bf16), want, "case {i}, bf16 {bf16}");
            assert_eq!(inferred(&x, &w, p, bf16), want, "case {i}, bf16 {bf16}");
        }
        if tensor::ops::matmul::PackedTiles::active().is_some() {
            // `w` is alive, so its panels are kept whatever other tests do
            assert!(tensor::kept_weight_floats() > 0, "case {i}: nothing kept");
        }
    }
}

#[test]
fn a_weight_changed_or_replaced_is_packed_again() {
    for (i, (xs, ws, p, _)) in cases().into_iter().enumerate() {
        let x = Tensor::randn(&xs, DType::F32, 30 + i as u64);
        let w = Tensor::randn(&ws, DType::F32, 40 + i as u64);
        let before = inferred(&x, &w, p, false);
        // in place: the buffer is `w`'s alone, so `update_data` writes it
        w.update_data(|v: &mut [f32]| v.iter_mut().for_each(|e| *e = -2.0 * *e + 0.5));
        let changed = inferred(&x, &w, p, false);
        assert_ne!(changed, before, "case {i}");
        assert_eq!(changed, fresh(&x, &w, p, false), "case {i}: stale panels");
        // replaced by another buffer
        w.set_data(&Tensor::randn(&ws, DType::F32, 50 + i as u64));
        assert_eq!(
            inferred(&x, &w, p, false),
            fresh(&x, &w, p, false),
            "case {i}: stale panels after set_data"
        );
        // dropped, and a new weight (perhaps at the same address) in its place
        drop(w);
        let w2 = Tensor::randn(&ws, DType::F32, 60 + i as u64);
        assert_eq!(
            inferred(&x, &w2, p, false),
            fresh(&x, &w2, p, false),
            "case {i}: stale panels for a new weight"
        );
    }
}
