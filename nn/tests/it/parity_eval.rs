//! Eval-mode parity with the PyTorch reference (`viper_eval.safetensors`):
//! the fill, every stored output, in float32 (within a small multiple of the
//! recorded float32 error) and float64 (near-exact); other input sizes.

use crate::common::*;
use nn::{Ctx, ModuleExt};
use tensor::{DType, Tensor, no_grad};

/// float32 results may be off by this multiple of the error meta.json
/// recorded for a correct float32 implementation (summation order differs)
const K32: f64 = 8.0;

#[test]
fn fill_matches_the_parameter_checksums() {
    let f = load("viper_eval.safetensors");
    let sums = f.tensors["param_checksums"].to_vec_f64();
    let first = &meta()["first_values"];
    for (k, (name, shape)) in keys().iter().enumerate() {
        let v = fill(k, name, shape);
        let s: f64 = v.iter().map(|&x| x as f64).sum();
        let sq: f64 = v.iter().map(|&x| (x as f64).powi(2)).sum();
        let (es, esq) = (sums[2 * k], sums[2 * k + 1]);
        assert!(
            (s - es).abs() <= 1e-9 * es.abs().max(1.0),
            "{name}: sum {s} != {es}"
        );
        assert!(
            (sq - esq).abs() <= 1e-9 * esq.abs().max(1.0),
            "{name}: sum of squares {sq} != {esq}"
        );
        if let Some(fv) = first.get(name) {
            for (a, b) in v.iter().zip(fv.as_array().expect("list")) {
                assert_eq!(
                    *a as f64,
                    b.as_f64().expect("number"),
                    "{name}: first values"
                );
            }
        }
    }
    // the model takes every key, one-to-one
    let m = fixture_model(DType::F32);
    assert_eq!(m.state_dict().len(), 445);
    assert_eq!(m.num_parameters(), 38_625_153);
}

fn run_eval(dt: DType) -> (nn::ViperOutput, crate::common::FixtureSet) {
    let f = load("viper_eval.safetensors");
    let m = fixture_model(dt);
    let x = f.tensors["input"].to_dtype(dt);
    assert_eq!(
        x.to_vec_f64(),
        image(&[1, 3, 64, 64], 0.0).to_vec_f64(),
        "stored input = the formula"
    );
    let out = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
    (out, f.tensors)
}

#[test]
fn eval_forward_float32() {
    let (out, refs) = run_eval(DType::F32);
    let meta = meta();
    let e = &meta["eval"];
    check(
        "seg_logits",
        &out.seg,
        &refs["seg_logits"],
        meta_err(e, "seg_logits"),
        K32,
        0.0,
    );
    check("ft", &out.ft, &refs["ft"], meta_err(e, "ft"), K32, 0.0);
    check("dom", &out.dom, &refs["dom"], meta_err(e, "dom"), K32, 0.0);
    check(
        "decoder_out",
        &out.decoder_out,
        &refs["decoder_out"],
        meta_err(e, "decoder_out"),
        K32,
        0.0,
    );
    check(
        "feat4",
        &out.feats[3],
        &refs["feat4"],
        meta_err(e, "feat4"),
        K32,
        0.0,
    );
    check(
        "feat5",
        &out.feats[4],
        &refs["feat5"],
        meta_err(e, "feat5"),
        K32,
        0.0,
    );
    check_feat_stats(&out.feats, &refs["feat_stats"], &refs["feat_shapes"], 1e-5);
}

#[test]
fn eval_forward_float64() {
    // float64 end to end: the only differences left are summation order
    // and the float32 rounding of the stored large references (<= 6e-8)
    let (out, refs) = run_eval(DType::F64);
    for (what, a) in [
        ("seg_logits", &out.seg),
        ("ft", &out.ft),
        ("dom", &out.dom),
        ("decoder_out", &out.decoder_out),
        ("feat4", &out.feats[3]),
        ("feat5", &out.feats[4]),
    ] {
        // references stored in float64 must agree to rounding; those stored
        // rounded to float32 carry up to 6e-8 relative error
        let floor = if refs[what].dtype() == DType::F64 {
            1e-12
        } else {
            2e-7
        };
        check(what, a, &refs[what], (0.0, 0.0), 0.0, floor);
    }
    check_feat_stats(&out.feats, &refs["feat_stats"], &refs["feat_shapes"], 1e-9);
}

fn check_feat_stats(feats: &[Tensor], stats: &Tensor, shapes: &Tensor, rtol: f64) {
    let st = stats.to_vec_f64();
    let sh = shapes.to_vec_f64();
    for (i, f) in feats.iter().enumerate() {
        let want_shape: Vec<usize> = sh[4 * i..4 * i + 4].iter().map(|&v| v as usize).collect();
        assert_eq!(f.shape(), &want_shape[..], "feat{} shape", i + 1);
        let v = f.to_vec_f64();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        let min = v.iter().cloned().fold(f64::INFINITY, f64::min);
        let max = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let l2 = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mabs = v.iter().map(|x| x.abs()).sum::<f64>() / n;
        for (j, (got, name)) in [mean, std, min, max, l2, mabs]
            .iter()
            .zip(["mean", "std", "min", "max", "l2", "mean_abs"])
            .enumerate()
        {
            let want = st[6 * i + j];
            assert!(
                (got - want).abs() <= rtol * want.abs().max(1e-3),
                "feat{} {name}: {got} vs {want}",
                i + 1
            );
        }
    }
}

/// Any multiple of 32 works; shapes follow and everything is finite.
#[test]
fn other_input_sizes() {
    let m = fixture_model(DType::F32);
    for (h, w) in [(96, 96), (160, 160), (64, 128)] {
        let x = image(&[1, 3, h, w], 0.0);
        let out = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
        assert_eq!(out.seg.shape(), &[1, 9, h, w]);
        assert_eq!(out.ft.shape(), &[1, 6]);
        assert_eq!(out.dom.shape(), &[1, 2]);
        assert_eq!(out.feats[4].shape(), &[1, 2048, h / 32, w / 32]);
        for t in [&out.seg, &out.ft, &out.dom] {
            assert!(t.to_vec_f64().iter().all(|v| v.is_finite()));
        }
    }
}

/// The fixtures' 64x64 image keeps every decoder map below the size the
/// Winograd kernel runs at; at 128x128 the finest decoder convolution
/// (256 -> 128 at 32x32) takes it, forward and input gradient. There the
/// float32 network must still match its float64 self within the float32
/// error bound of the fixture comparison.
#[test]
fn float32_matches_float64_where_winograd_runs() {
    let p = tensor::Conv2dParams::new(1, 1, 1, 1);
    let plan = tensor::conv2d_plan(&[1, 256, 32, 32], &[128, 256, 3, 3], p);
    assert_eq!(plan.forward, tensor::ConvKernel::Winograd);
    let x = image(&[1, 3, 128, 128], 0.0);
    let run = |dt: DType| {
        let m = fixture_model(dt);
        no_grad(|| m.forward(&x.to_dtype(dt), 1.0, &mut Ctx::eval()))
    };
    let (o32, o64) = (run(DType::F32), run(DType::F64));
    let eval = &meta()["eval"];
    check(
        "seg logits at 128x128",
        &o32.seg,
        &o64.seg,
        meta_err(eval, "seg_logits"),
        K32,
        0.0,
    );
}

/// PyTorch's own error under `torch.autocast("cpu", dtype=torch.bfloat16)`
/// on this fixture (the same filled network and input, eval mode, against
/// the same float64 references), `[max-rel, l2-rel]`: measured once with
/// PyTorch 2.15 (CPU, oneDNN) by running the reference network's
/// `forward_all` under autocast and comparing as `errors` does.
const TORCH_BF16_ERR: [(&str, (f64, f64)); 6] = [
    ("seg_logits", (1.132e-2, 6.584e-3)),
    ("ft", (5.806e-3, 5.454e-3)),
    ("dom", (2.652e-3, 2.817e-3)),
    ("decoder_out", (1.083e-2, 6.410e-3)),
    ("feat4", (8.906e-3, 7.606e-3)),
    ("feat5", (1.274e-2, 7.622e-3)),
];

/// bf16 autocast: every stored output within 2x PyTorch's bf16-autocast
/// error (both measures). Ours keeps product results in float32 where
/// PyTorch rounds them to bf16, so it is expected to be nearer.
#[test]
fn eval_forward_bf16_autocast_within_twice_pytorch() {
    check_eval_bf16();
}

/// The check of `eval_forward_bf16_autocast_within_twice_pytorch`, on
/// whichever bf16 unit runs now (`amx_model.rs` runs it on the AMX
/// kernel's tile model).
pub fn check_eval_bf16() {
    let f = load("viper_eval.safetensors");
    let m = fixture_model(DType::F32);
    let x = f.tensors["input"].to_dtype(DType::F32);
    let out =
        tensor::autocast::with_bf16_autocast(|| no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval())));
    for (what, err) in TORCH_BF16_ERR {
        let a = match what {
            "seg_logits" => &out.seg,
            "ft" => &out.ft,
            "dom" => &out.dom,
            "decoder_out" => &out.decoder_out,
            "feat4" => &out.feats[3],
            _ => &out.feats[4],
        };
        check(what, a, &f.tensors[what], err, 2.0, 0.0);
        // and the products did run in bf16: float32 is ~1e-6 off here
        let (_, l2) = errors(a, &f.tensors[what]);
        assert!(l2 > 1e-4, "{what}: l2-rel {l2:.1e}, as if in float32");
    }
}
