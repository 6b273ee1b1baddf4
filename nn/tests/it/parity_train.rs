//! Train-mode parity with the PyTorch reference: one backward pass of the
//! fixture loss with BatchNorm frozen (`viper_train.safetensors`) and in
//! true train mode (`viper_train_bn.safetensors`, loose by necessity), and
//! the well-conditioned train-mode parts (`parts_train_bn.safetensors`).

use std::sync::{Arc, Mutex};

use crate::common::*;
use nn::{Ctx, ModuleExt};
use tensor::{DType, Rng, Tensor};

const K32: f64 = 8.0;

/// min |x| / rms(x) over the input of the ReLU that ends encoder block
/// `layer{layer+1}.{block}` (0-based `layer` into `encoder.layers`), in
/// float64 on `fixture`'s input, BatchNorm frozen or with batch statistics.
fn relu_margin_after_block(fixture: &str, bn_train: bool, layer: usize, block: usize) -> f64 {
    let m = fixture_model(DType::F64);
    let f = load(fixture).tensors;
    let ctx = Ctx {
        bn_train,
        dropout: false,
        rng: Rng::new(0),
    };
    let mut h = tensor::no_grad(|| {
        m.encoder
            .stem(&f["input"].to_dtype(DType::F64), &ctx)
            .max_pool2d(tensor::Pool2dParams::new(3, 2, 0, true))
    });
    for (li, layer_blocks) in m.encoder.layers.iter().enumerate().take(layer + 1) {
        for (bi, b) in layer_blocks.iter().enumerate() {
            if (li, bi) == (layer, block) {
                let pre = tensor::no_grad(|| {
                    let h1 = b.bn1.forward(&b.conv1.forward(&h), &ctx).relu();
                    let h2 = b.bn2.forward(&b.conv2.forward(&h1), &ctx).relu();
                    let h3 = b
                        .se_module
                        .forward(&b.bn3.forward(&b.conv3.forward(&h2), &ctx));
                    let short = match &b.downsample {
                        Some((c, bn)) => bn.forward(&c.forward(&h), &ctx),
                        None => h.clone(),
                    };
                    h3.add(&short)
                });
                let v = pre.to_vec_f64();
                let rms = (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
                return v.iter().map(|x| x.abs()).fold(f64::INFINITY, f64::min) / rms;
            }
            h = tensor::no_grad(|| b.forward(&h, &ctx));
        }
    }
    unreachable!()
}

struct Run {
    seg: Tensor,
    ft: Tensor,
    dom: Tensor,
    losses: [f64; 4],
    grad_input: Tensor,
    grads: std::collections::BTreeMap<String, Tensor>,
    grad_feat5: Tensor,
    /// d(weighted term)/d(feat5) for the seg, ft and domain terms
    grad_feat5_parts: [Tensor; 3],
    model: nn::Viper,
}

/// An identity op that records the gradient passing through it.
fn capture(x: Tensor, slot: Arc<Mutex<Option<Tensor>>>) -> Tensor {
    Tensor::custom_op(
        &x.detach(),
        std::slice::from_ref(&x),
        Box::new(move |_o, g| {
            *slot.lock().expect("slot") = Some(g.clone());
            vec![Some(g.clone())]
        }),
    )
}

/// The fixture's loss terms: (seg CE on the full image, MSE on F/T, domain CE).
fn terms(out: &nn::ViperOutput, f: &FixtureSet) -> [Tensor; 3] {
    let dt = out.seg.dtype();
    let ce = out
        .seg
        .narrow(0, 0, 1)
        .cross_entropy_soft(&f["seg_target"].to_dtype(dt));
    let mse = out.ft.mse_loss(&f["ft_target"].to_dtype(dt));
    let dom_t: Vec<usize> = f["dom_target"]
        .to_vec_f64()
        .iter()
        .map(|&v| v as usize)
        .collect();
    let cd = out.dom.cross_entropy(&dom_t);
    [ce, mse, cd]
}

fn run(dt: DType, bn_train: bool, fixture: &str) -> Run {
    let f = load(fixture).tensors;
    let weights = [1.0, 0.005, 0.001];
    let ctx = || Ctx {
        bn_train,
        dropout: false,
        rng: Rng::new(0),
    };
    // the full loss: every gradient
    let model = fixture_model(dt);
    let x = f["input"].to_dtype(dt).requires_grad_(true);
    let slot = Arc::new(Mutex::new(None));
    let s2 = slot.clone();
    let out = model.forward_with(&x, 1.0, &mut ctx(), &move |t| capture(t, s2.clone()));
    let t = terms(&out, &f);
    let total = t[0]
        .add(&t[1].mul_scalar(weights[1]))
        .add(&t[2].mul_scalar(weights[2]));
    let losses = [total.item(), t[0].item(), t[1].item(), t[2].item()];
    total.backward();
    let grads = model
        .named_parameters()
        .into_iter()
        .map(|(n, p)| (n, p.grad().unwrap_or_else(|| p.zeros_like())))
        .collect();
    let grad_feat5 = slot.lock().unwrap().take().expect("feat5 gradient");
    // each weighted term alone, for its share of the gradient at feat5
    let grad_feat5_parts = [0, 1, 2].map(|i| {
        let m = fixture_model(dt);
        let slot = Arc::new(Mutex::new(None));
        let s2 = slot.clone();
        let o = m.forward_with(&f["input"].to_dtype(dt), 1.0, &mut ctx(), &move |t| {
            capture(t, s2.clone())
        });
        terms(&o, &f)[i].mul_scalar(weights[i]).backward();
        slot.lock().unwrap().take().expect("part gradient")
    });
    Run {
        seg: out.seg.detach(),
        ft: out.ft.detach(),
        dom: out.dom.detach(),
        losses,
        grad_input: x.grad().expect("input grad"),
        grads,
        grad_feat5,
        grad_feat5_parts,
        model,
    }
}

/// Tensors whose float32 values may differ more than `tol` because they
/// lie upstream (in backprop order) of a ReLU input that the fixture puts
/// closer to zero than float32 resolves.
struct Loose {
    prefixes: &'static [&'static str],
    tol: f64,
}

fn check_run(r: &Run, fixture: &str, section: &str, k: f64, floor: f64) {
    check_run_loose(r, fixture, section, k, floor, None)
}

fn check_run_loose(
    r: &Run,
    fixture: &str,
    section: &str,
    k: f64,
    floor: f64,
    loose: Option<Loose>,
) {
    let is_loose = |name: &str| {
        loose
            .as_ref()
            .is_some_and(|l| l.prefixes.iter().any(|p| name.starts_with(p)))
    };
    let loose_tol = loose.as_ref().map_or(0.0, |l| l.tol);
    let f = load(fixture);
    let refs = &f.tensors;
    let meta = meta();
    let sec = &meta[section];
    let me = |w: &str| {
        if floor > 0.0 {
            (0.0, 0.0)
        } else {
            meta_err(sec, w)
        }
    };
    // losses
    let want = refs["losses"].to_vec_f64();
    let fp32 = sec["losses_fp32"].as_array().expect("losses_fp32");
    for (i, name) in ["total", "ce_seg", "mse_ft", "ce_dom"].iter().enumerate() {
        let rec = (fp32[i].as_f64().unwrap() - want[i]).abs() / want[i].abs();
        let tol = if floor > 0.0 {
            floor
        } else {
            (k * rec).max(2e-7)
        };
        let err = (r.losses[i] - want[i]).abs() / want[i].abs();
        assert!(
            err <= tol,
            "{section} loss {name}: {} vs {} (rel {err:.2e}, allowed {tol:.2e})",
            r.losses[i],
            want[i]
        );
    }
    check(
        "seg_logits",
        &r.seg,
        &refs["seg_logits"],
        me("seg_logits"),
        k,
        floor,
    );
    check("ft", &r.ft, &refs["ft"], me("ft"), k, floor);
    check("dom", &r.dom, &refs["dom"], me("dom"), k, floor);
    if loose.is_some() {
        check(
            "grad_input",
            &r.grad_input,
            &refs["grad_input"],
            (0.0, 0.0),
            0.0,
            loose_tol,
        );
    } else {
        check(
            "grad_input",
            &r.grad_input,
            &refs["grad_input"],
            me("grad_input"),
            k,
            floor,
        );
    }
    check(
        "grad_feat5",
        &r.grad_feat5,
        &refs["grad_feat5"],
        me("grad_feat5"),
        k,
        floor,
    );
    for (i, part) in ["seg", "ft", "dom"].iter().enumerate() {
        let name = format!("grad_feat5_from_{part}");
        // meta records the float32 error of the domain part only; the F/T
        // head has the domain head's structure and conditioning, so its part
        // gets the same bound; the seg part is bounded like the whole
        let e = if floor > 0.0 {
            (0.0, 0.0)
        } else {
            match *part {
                "seg" => meta_err(sec, "grad_feat5"),
                _ => meta_err(sec, "grad_feat5_from_dom"),
            }
        };
        check(&name, &r.grad_feat5_parts[i], &refs[&name], e, k, floor);
    }
    let tiny: Vec<String> = sec
        .as_object()
        .unwrap()
        .iter()
        .find(|(key, _)| key.starts_with("tiny_grad_norms"))
        .map(|(_, v)| {
            v.as_array()
                .unwrap()
                .iter()
                .map(|s| s.as_str().unwrap().to_string())
                .collect()
        })
        .unwrap_or_default();
    for (name, t) in refs.iter().filter(|(n, _)| n.starts_with("grad.")) {
        let pname = &name[5..];
        if tiny.iter().any(|t| t == pname) {
            continue; // zero in exact arithmetic: float32 noise only
        }
        if is_loose(pname) {
            check(
                name,
                &canonical(&r.grads, pname),
                t,
                (0.0, 0.0),
                0.0,
                loose_tol,
            );
        } else {
            check(name, &canonical(&r.grads, pname), t, me(name), k, floor);
        }
    }
    // every parameter's gradient norm
    let norms = refs["grad_norms"].to_vec_f64();
    let max_norm = norms.iter().cloned().fold(0f64, f64::max);
    let nrel = &sec["grad_norm_rel_err_fp32 (norms > 1e-6 * max)"];
    let tol = if floor > 0.0 {
        floor
    } else {
        k * nrel["max"].as_f64().unwrap()
    };
    for (name, &want) in names_grad_norms().iter().zip(&norms) {
        if want <= 1e-6 * max_norm || tiny.contains(name) {
            continue;
        }
        let g = canonical(&r.grads, name);
        let got = g.sqr().sum_all().item().sqrt();
        let tol = if is_loose(name) { loose_tol } else { tol };
        assert!(
            (got - want).abs() <= tol * want,
            "{section} grad norm of {name}: {got:.9e} vs {want:.9e} (allowed rel {tol:.1e})"
        );
    }
}

/// Every output, loss and gradient within K32 times the float32 error
/// meta.json records, except upstream of one ReLU: the input of the ReLU
/// after `layer2.2` has an element 3e-8 rms from zero (checked below), under
/// float32 resolution, so whether it flips is rounding luck (PyTorch's
/// float32 run did not flip it, ours does). Gradients upstream of it
/// (layer0 .. layer2.2 and the input) get a 1e-3 bound in float32; the
/// float64 test below checks them tightly.
#[test]
fn train_frozen_batchnorm_float32() {
    assert!(
        relu_margin_after_block("viper_train.safetensors", false, 1, 2) < 6e-8,
        "the fixture's near-zero ReLU input moved: revisit the loose bound"
    );
    let r = run(DType::F32, false, "viper_train.safetensors");
    let loose = Loose {
        prefixes: &[
            "seg.encoder.layer0.",
            "seg.encoder.layer1.",
            "seg.encoder.layer2.0.",
            "seg.encoder.layer2.1.",
            "seg.encoder.layer2.2.",
        ],
        tol: 1e-3,
    };
    check_run_loose(
        &r,
        "viper_train.safetensors",
        "train_frozen_bn",
        K32,
        0.0,
        Some(loose),
    );
    // frozen BatchNorm leaves the running statistics alone
    let bn = &r.model.encoder.bn1;
    let k = keys()
        .iter()
        .position(|(n, _)| n == "seg.encoder.layer0.bn1.running_mean")
        .unwrap();
    assert_eq!(
        bn.running_mean.to_vec::<f32>(),
        fill(k, "seg.encoder.layer0.bn1.running_mean", &[64])
    );
}

#[test]
fn train_frozen_batchnorm_float64() {
    let r = run(DType::F64, false, "viper_train.safetensors");
    // float64: agreement to the float32 rounding of the stored references
    check_run(&r, "viper_train.safetensors", "train_frozen_bn", 0.0, 3e-7);
}

/// The whole network with batch statistics: badly conditioned at batch 2
/// with 2x2 deepest maps (meta.json: float32 itself is off by up to 0.6 %
/// on some gradients), so the bound is K32 times those recorded errors,
/// except upstream of the ReLU that ends `layer2.0`: its input has an
/// element 2.9e-7 rms from zero in float64 (checked below; and layer1.2's
/// first ReLU one at 1.8e-7), at float32's resolution after a dozen
/// layers, so which side it lands on is rounding luck. Measured there, for
/// `layer0.bn1.bias`'s gradient (PyTorch's own float32 error 1.5e-3, the
/// K32 bound 1.2e-2): 6.3e-3 with faer's products, 2.8e-3 / 1.9e-2 /
/// 1.3e-2 / 1.2e-2 with our packed kernel at KC = 64 / 128 / 256 / 512,
/// all equally valid float32 sums. Those gradients (layer0, layer1,
/// layer2.0 and the input) get a 5e-2 bound in float32; the float64 test
/// below checks them to 3e-7.
#[test]
fn train_batchnorm_whole_network_loose() {
    assert!(
        relu_margin_after_block("viper_train_bn.safetensors", true, 1, 0) < 6e-7,
        "the fixture's near-zero ReLU input moved: revisit the loose bound"
    );
    let r = run(DType::F32, true, "viper_train_bn.safetensors");
    let loose = Loose {
        prefixes: &[
            "seg.encoder.layer0.",
            "seg.encoder.layer1.",
            "seg.encoder.layer2.0.",
        ],
        tol: 5e-2,
    };
    check_run_loose(
        &r,
        "viper_train_bn.safetensors",
        "train_bn",
        K32,
        0.0,
        Some(loose),
    );
    let f = load("viper_train_bn.safetensors").tensors;
    let sd = r.model.state_dict();
    // running statistics of the deep layers carry the forward's float32
    // error, which PyTorch's own run shows at the output (seg_logits); the
    // bound is the larger of 1e-5 and that (measured: layer0 4.5e-8, the deep
    // ones 5e-6..1.02e-5 with our products, up to 9.6e-6 with faer's)
    let out_err = meta_err(&meta()["train_bn"], "seg_logits");
    let stat_tol = (out_err.0.max(1e-5), out_err.1.max(1e-5));
    for name in [
        "seg.encoder.layer0.bn1.running_mean",
        "seg.encoder.layer0.bn1.running_var",
        "seg.encoder.layer4.2.bn3.running_mean",
        "seg.encoder.layer4.2.bn3.running_var",
        "ft_head.bn.running_mean",
        "ft_head.bn.running_var",
        "domain_head.bn1.running_mean",
        "domain_head.bn1.running_var",
    ] {
        check(name, &canonical(&sd, name), &f[name], stat_tol, 1.0, 0.0);
    }
}

/// Stem, first bottleneck and F/T head in train mode (batch statistics,
/// running-stat update), loss = sum(out * cos(0.1 j)).
#[test]
fn train_batchnorm_parts() {
    let f = load("parts_train_bn.safetensors");
    let meta = meta();
    for dt in [DType::F32, DType::F64] {
        let m = fixture_model(dt);
        for part in ["stem", "block", "ft_head"] {
            let x = f.tensors[&format!("{part}/input")]
                .to_dtype(dt)
                .requires_grad_(true);
            let mut ctx = Ctx {
                bn_train: true,
                dropout: false,
                rng: Rng::new(0),
            };
            let out = match part {
                "stem" => m
                    .encoder
                    .stem(&x, &ctx)
                    .max_pool2d(tensor::Pool2dParams::new(3, 2, 0, true)),
                "block" => m.encoder.layers[0][0].forward(&x, &ctx),
                _ => m.ft_head.forward(&x, &mut ctx),
            };
            let c: Vec<f64> = (0..out.numel()).map(|j| (0.1 * j as f64).cos()).collect();
            out.mul(&Tensor::from_f64s(&c, out.shape(), dt))
                .sum_all()
                .backward();
            let sec = &meta["parts_train_bn"][part];
            let e = &sec["fp32_vs_fp64 [max_abs_err/max_abs_ref, l2_rel]"];
            let pe = |w: &str| (e[w][0].as_f64().unwrap(), e[w][1].as_f64().unwrap());
            let (k, floor) = if dt == DType::F32 {
                (K32, 0.0)
            } else {
                (0.0, 3e-7)
            };
            let outname = format!("{part}/out");
            check(&outname, &out, &f.tensors[&outname], pe("out"), k, floor);
            check(
                &format!("{part}/grad_input"),
                &x.grad().unwrap(),
                &f.tensors[&format!("{part}/grad_input")],
                pe("grad_input"),
                k,
                floor,
            );
            let worst = e["worst_param_grad_l2_rel"][1].as_f64().unwrap();
            let zero: Vec<&str> = sec["zero_in_exact_arithmetic (bias before train-mode BN)"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_str().unwrap())
                .collect();
            let sd = m.state_dict();
            let norms = f.tensors[&format!("{part}/grad_norms")].to_vec_f64();
            for (name, want) in f.metadata[&format!("{part}/grad_norms")]
                .split(',')
                .zip(norms)
            {
                if zero.contains(&name) {
                    continue;
                }
                let g = canonical(&sd, name).grad().expect("param grad");
                let got = g.sqr().sum_all().item().sqrt();
                let tol = if dt == DType::F32 {
                    K32 * worst.max(1e-7)
                } else {
                    3e-7
                };
                assert!(
                    (got - want).abs() <= tol * want,
                    "{part} grad norm {name} ({dt:?}): {got} vs {want}"
                );
                if let Some(full) = f.tensors.get(&format!("{part}/grad.{name}")) {
                    check(
                        &format!("{part}/grad.{name}"),
                        &g,
                        full,
                        (worst, worst),
                        k,
                        floor,
                    );
                }
            }
            let rs = e["worst_running_stat_l2_rel"].as_f64().unwrap();
            for (key, want) in f.tensors.iter().filter(|(n, _)| {
                n.starts_with(&format!("{part}/"))
                    && (n.ends_with("running_mean") || n.ends_with("running_var"))
            }) {
                let name = &key[part.len() + 1..];
                check(
                    key,
                    &canonical(&sd, name),
                    want,
                    (rs.max(1e-7), rs.max(1e-7)),
                    if dt == DType::F32 { K32 } else { 0.0 },
                    if dt == DType::F32 { 0.0 } else { 3e-7 },
                );
            }
            m.zero_grad();
        }
    }
}

/// In float64 even the ill-conditioned batch-statistics network agrees
/// with the reference to the float32 rounding of the stored tensors.
#[test]
fn train_batchnorm_whole_network_float64() {
    let r = run(DType::F64, true, "viper_train_bn.safetensors");
    check_run(&r, "viper_train_bn.safetensors", "train_bn", 0.0, 3e-7);
}

/// PyTorch's own error under `torch.autocast("cpu", dtype=torch.bfloat16)`
/// on this fixture (BatchNorm frozen; the same filled network, input,
/// targets and loss, one backward), against the same float64 references,
/// `[max-rel, l2-rel]`: measured once with PyTorch 2.15 (CPU, oneDNN) by
/// running the reference's training pass under autocast and comparing as
/// `errors` does. Gradients are far off in both: bf16 products move ReLU
/// masks and the errors grow backwards through the encoder (the input's
/// gradient is 18 % off in PyTorch).
const TORCH_BF16_TRAIN_ERR: [(&str, (f64, f64)); 21] = [
    ("seg_logits", (1.379e-02, 7.274e-03)),
    ("ft", (5.806e-03, 4.243e-03)),
    ("dom", (6.788e-03, 5.024e-03)),
    ("grad_input", (1.638e-01, 1.836e-01)),
    ("grad_feat5", (5.854e-02, 4.879e-02)),
    ("grad.ft_head.fc2.weight", (8.591e-03, 5.324e-03)),
    ("grad.ft_head.fc2.bias", (1.989e-03, 2.049e-03)),
    ("grad.domain_head.fc2.weight", (1.559e-02, 1.985e-02)),
    ("grad.domain_head.fc2.bias", (8.075e-03, 8.075e-03)),
    ("grad.domain_head.bn1.weight", (4.378e-01, 1.844e-01)),
    ("grad.ft_head.conv.bias", (1.238e-01, 3.775e-02)),
    (
        "grad.seg.segmentation_head.0.weight",
        (6.833e-03, 4.110e-03),
    ),
    ("grad.seg.segmentation_head.0.bias", (3.059e-03, 3.330e-03)),
    (
        "grad.seg.decoder.seg_blocks.3.block.0.block.1.weight",
        (7.047e-03, 4.891e-03),
    ),
    ("grad.seg.decoder.p5.bias", (3.058e-02, 3.896e-02)),
    (
        "grad.seg.encoder.layer0.conv1.weight",
        (1.023e-01, 9.508e-02),
    ),
    ("grad.seg.encoder.layer0.bn1.weight", (6.138e-02, 6.738e-02)),
    ("grad.seg.encoder.layer0.bn1.bias", (5.960e-02, 6.439e-02)),
    (
        "grad.seg.encoder.layer1.0.conv2.weight",
        (4.552e-02, 6.953e-02),
    ),
    (
        "grad.seg.encoder.layer1.0.se_module.fc1.weight",
        (2.636e-01, 2.130e-01),
    ),
    (
        "grad.seg.encoder.layer4.2.bn3.weight",
        (1.022e-01, 4.949e-02),
    ),
];
/// PyTorch's bf16 relative error of the total loss, and the largest
/// relative error of a parameter's gradient norm (norms > 1e-6 of the
/// largest), on the same run.
const TORCH_BF16_LOSS_ERR: f64 = 3.753e-4;
const TORCH_BF16_GRAD_NORM_ERR: f64 = 7.349e-2;

/// bf16 autocast, one training pass: the bound we state for the bf16
/// gradients of the whole network. Outputs within 2x PyTorch's own
/// bf16-autocast error; every stored gradient within 3x PyTorch's (both
/// measures); the loss and every gradient norm within 2x. The per-product
/// bound is derived in tensor's `tests/it/mixed.rs`; through the network,
/// what moves the gradients is the bf16 forward (ReLU masks, normalisation
/// statistics), not the rounding in the backward: with the backward's
/// operands left unrounded the errors were the same to two digits.
/// Measured (l2-rel, ours / PyTorch's): from 0.06 (domain_head.fc2.bias)
/// to 2.4 (grad_feat5 and decoder.p5.bias, the gradient reaching the
/// encoder from the decoder), median 0.76.
#[test]
fn train_frozen_batchnorm_bf16_autocast_within_pytorchs_error() {
    check_train_bf16();
}

/// The check of `train_frozen_batchnorm_bf16_autocast_within_pytorchs_error`,
/// on whichever bf16 unit runs now (`amx_model.rs`: the AMX tile model).
pub fn check_train_bf16() {
    let fixture = "viper_train.safetensors";
    let r = tensor::autocast::with_bf16_autocast(|| run(DType::F32, false, fixture));
    let refs = load(fixture).tensors;
    for (what, err) in TORCH_BF16_TRAIN_ERR {
        let (got, k) = match what {
            "seg_logits" => (r.seg.clone(), 2.0),
            "ft" => (r.ft.clone(), 2.0),
            "dom" => (r.dom.clone(), 2.0),
            "grad_input" => (r.grad_input.clone(), 3.0),
            "grad_feat5" => (r.grad_feat5.clone(), 3.0),
            _ => (canonical(&r.grads, &what[5..]), 3.0),
        };
        check(what, &got, &refs[what], err, k, 0.0);
    }
    let want = refs["losses"].to_vec_f64();
    let loss_err = (r.losses[0] - want[0]).abs() / want[0].abs();
    assert!(
        loss_err <= 2.0 * TORCH_BF16_LOSS_ERR && loss_err > 1e-6,
        "bf16 total loss off by {loss_err:.2e} (PyTorch's bf16: {TORCH_BF16_LOSS_ERR:.2e}; float32 ~1e-7)"
    );
    let norms = refs["grad_norms"].to_vec_f64();
    let max_norm = norms.iter().cloned().fold(0f64, f64::max);
    let mut worst = 0f64;
    for (name, &want) in names_grad_norms().iter().zip(&norms) {
        if want > 1e-6 * max_norm {
            let got = canonical(&r.grads, name).sqr().sum_all().item().sqrt();
            worst = worst.max((got - want).abs() / want);
        }
    }
    if std::env::var("PARITY_VERBOSE").is_ok() {
        eprintln!("loss rel {loss_err:.3e}, worst grad norm rel {worst:.3e}");
    }
    assert!(
        worst <= 2.0 * TORCH_BF16_GRAD_NORM_ERR,
        "a bf16 gradient norm off by {worst:.2e} (PyTorch's bf16 worst: {TORCH_BF16_GRAD_NORM_ERR:.2e})"
    );
}

/// The fixtures' 64x64 image keeps every decoder map below the size the
/// Winograd kernel runs at; at 128x128 the finest decoder convolution
/// (256 -> 128 at 32x32) takes it for the forward and both gradients. There
/// the float32 gradient of its weight (and of the input, through every
/// kernel) must match the float64 network's within K32 times the largest
/// float32 gradient error meta.json records for the frozen-BN pass.
#[test]
fn float32_gradients_match_float64_where_winograd_runs() {
    let p = tensor::Conv2dParams::new(1, 1, 1, 1);
    let plan = tensor::conv2d_plan(&[1, 256, 32, 32], &[128, 256, 3, 3], p);
    assert_eq!(plan.weight_grad, tensor::ConvKernel::Winograd);
    let name = "decoder.seg_blocks.3.block.0.block.0.weight";
    let x = nn::fixtures::image(&[1, 3, 128, 128], 0.0);
    let r = Tensor::randn(&[1, 9, 128, 128], DType::F64, 3);
    let run = |dt: DType| {
        let m = fixture_model(dt);
        let xi = x.to_dtype(dt).requires_grad_(true);
        let out = m.forward(&xi, 1.0, &mut Ctx::eval());
        out.seg.mul(&r.to_dtype(dt)).sum_all().backward();
        let g = m
            .named_parameters()
            .into_iter()
            .find(|(n, _)| n == name)
            .and_then(|(_, p)| p.grad())
            .expect("the decoder weight has a gradient");
        (g, xi.grad().expect("input gradient"))
    };
    let ((g32, x32), (g64, x64)) = (run(DType::F32), run(DType::F64));
    let sec = &meta()["train_frozen_bn"];
    let worst = sec["fp32_vs_fp64 [max_abs_err/max_abs_ref, l2_rel]"]
        .as_object()
        .expect("fp32_vs_fp64")
        .iter()
        .filter(|(k, _)| k.starts_with("grad"))
        .map(|(k, _)| meta_err(sec, k))
        .fold((0.0f64, 0.0f64), |a, b| (a.0.max(b.0), a.1.max(b.1)));
    check(name, &g32, &g64, worst, K32, 0.0);
    check("grad_input at 128x128", &x32, &x64, worst, K32, 0.0);
}
