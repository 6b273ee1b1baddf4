//! Mixed-precision products: `conv2d` and `matmul` of bf16 operands with
//! float32 accumulation and float32 results, and their gradient rules.
//!
//! Numerics are those of a bf16 matrix unit (AMX `tdpbf16ps`, AVX-512
//! `vdpbf16ps`): operands rounded to bf16, products and sums in float32.
//! The gradients round the output gradient to bf16 too (it is a product
//! operand), and come back in float32: a bf16 input's gradient is float32,
//! which its cast's rule hands on unchanged (see `Tensor::to_dtype`).
//!
//! Kernels: the convolution and product code of float32 on the operands
//! widened to float32 (exact), told that it is a bf16 product
//! (`Geom::bf16`, `MatView::bf16`), so that the products of im2col, of the
//! shifted route and of `matmul` run on the CPU's bf16 unit where it has
//! one (`isa::bf16_unit`: AMX tiles, `packed/amx.rs`, else AVX-512-BF16
//! `vdpbf16ps`, `packed/avx512_bf16.rs`) and on the float32 packed kernel
//! otherwise: the same results up to the order of the float32 sums. The direct kernel runs on the unit too
//! (`conv/direct.rs`, `direct::on_unit`): its forward and input gradient
//! in pairs of input channels, its weight gradient in pairs of outputs.
//! The Winograd route transforms the rounded operands in float32 and runs
//! its 16 products as bf16 products: on the unit they round the transforms
//! too, which the error bound below accounts for. On an AMX CPU the
//! direct kernel runs on AVX-512-BF16 (which the AMX kernel needs too).
//!
//! The unit's kernel rounds what it packs to the nearest bf16, so a pass
//! whose products all run on it (`unit_rounds`) reads float32 values as
//! they are: the forward reads the float32 tensors autocast cast from,
//! the gradients the output gradient unrounded, and a convolution whose
//! passes all run on the unit (inference: the forward alone) skips the
//! bf16 copies altogether (`conv2d_uncast`). The results are the same bits
//! as through the copies (rounding a bf16 value again leaves it).
//!
//! Error bound of one output (derived in `tests/it/mixed.rs`): with
//! u = 2^-8 the unit roundoff of bf16 (8 bits of precision) and K the
//! length of the sum,
//! |y - y_exact| <= (2u + u^2 + c K 2^-24 (1 + u)^2) * sum_k |x_k| |w_k|,
//! c = 1 for a plain float32 sum (first order); the tests allow c = 4 for
//! the Winograd route, whose transforms add sums of their own. Where the
//! Winograd products run on the unit, the rounded transforms add at most
//! ((2u + u^2)(1 + u)^2 + 8 K 2^-24) times the transforms of the
//! magnitudes, |Aᵀ| (Σ |G| |w| |Gᵀ| ⊙ |Bᵀ| |x| |B|) |A| (derived in
//! `tests/it/common/bf16_conv.rs`; 10-16x the sum of magnitudes on the
//! test's shapes, where the errors measured stay within the first bound).

use crate::dtype::DType;
use crate::isa::{Bf16Unit, bf16_unit};
use crate::node::{Backward, Saved, saved};
use crate::ops::conv::{
    Conv2dParams, ConvKernel, WeightPanels, backward_input, backward_weight, conv2d_backward_bias,
    conv2d_plan,
};
use crate::ops::matmul::gathered_available;
use crate::{Tensor, no_grad};

/// Panics unless `t` is bf16, naming the op and operand.
fn expect_bf16(op: &str, what: &str, t: &Tensor) {
    assert_eq!(
        t.dtype(),
        DType::BF16,
        "{op}: a bf16 product takes bf16 operands, {what} is {:?} (cast it with to_dtype(DType::BF16))",
        t.dtype()
    );
}

/// Float32 values of a bf16 tensor, cut from the graph (a transposed
/// weight stays a transposed view: `to_dtype`).
fn widened(t: &Tensor) -> Tensor {
    no_grad(|| t.to_dtype(DType::F32))
}

/// A float32 gradient rounded to bf16 and widened: what a bf16 product
/// reads of it.
fn rounded(g: &Tensor) -> Tensor {
    no_grad(|| g.to_dtype(DType::BF16).to_dtype(DType::F32))
}

/// Whether every product of a pass on `kernel` runs on the bf16 unit,
/// which rounds its operands to the nearest bf16 as it lays them out: such
/// a pass may read float32 values unrounded (rounding a bf16 value again
/// leaves it) and is spared the widened copies. The direct kernel runs
/// each of its passes on the unit (`direct::on_unit`); the Winograd kernel
/// transforms its operands in float32 before its products, so it reads
/// rounded values (the transforms of unrounded ones would give other bits
/// than the bf16 operands cast by hand).
fn unit_rounds(kernel: ConvKernel) -> bool {
    match kernel {
        ConvKernel::Im2col | ConvKernel::Im2colBatched | ConvKernel::Shifted => products_round(),
        ConvKernel::Direct => crate::ops::conv::direct_on_unit(),
        ConvKernel::Winograd => false,
    }
}

/// Whether products of marked views run on the bf16 unit (our packed
/// kernel runs, and the unit is there).
fn products_round() -> bool {
    bf16_unit() != Bf16Unit::Fp32 && gathered_available::<f32>()
}

/// What a product on the unit reads of an operand: `src`, the float32 it
/// was cast from, where there is one, else its widened values.
fn unrounded(t: &Tensor, src: Option<&Tensor>) -> Tensor {
    match src {
        Some(s) if s.dtype() == DType::F32 => s.detach(),
        _ => widened(t),
    }
}

/// Under autocast, `conv2d` of float32 `x` and `w` where the unit rounds
/// the operands of every pass that runs: the forward's where no gradient is
/// recorded (inference), else the gradients' too. The float32 kernels and
/// gradient rule on `x` and `w` as they are, their products on the unit,
/// with no bf16 copies: the same results as through them, and the
/// gradients reach `x` and `w` directly. `None` where that does not apply.
pub(crate) fn conv2d_uncast(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: Conv2dParams,
) -> Option<Tensor> {
    let records = crate::ops::conv::records(x, w, b);
    let plan = conv2d_plan(x.shape(), w.shape(), p);
    let applies = crate::autocast::bf16_enabled()
        && x.dtype() == DType::F32
        && w.dtype() == DType::F32
        && b.is_none_or(|b| b.dtype() == DType::F32)
        && unit_rounds(plan.forward)
        && (!records || (unit_rounds(plan.input_grad) && unit_rounds(plan.weight_grad)));
    applies.then(|| x.conv2d_float(w, b, p, true, WeightPanels::Keep))
}

/// `conv2d` of bf16 `x` and `w` with an optional float32 bias; the result
/// is float32. `src`: the float32 tensors autocast cast `x` and `w` from
/// (either may itself be bf16), which the forward reads instead where the
/// unit rounds (`unit_rounds`).
pub(crate) fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    p: Conv2dParams,
    src: Option<(&Tensor, &Tensor)>,
) -> Tensor {
    expect_bf16("conv2d", "the input", x);
    expect_bf16("conv2d", "the weight", w);
    if let Some(b) = b {
        assert_eq!(
            b.dtype(),
            DType::F32,
            "conv2d: a bf16 product takes a float32 bias"
        );
    }
    let plan = conv2d_plan(x.shape(), w.shape(), p);
    let (xf, wf) = if unit_rounds(plan.forward) {
        (
            unrounded(x, src.map(|s| s.0)),
            unrounded(w, src.map(|s| s.1)),
        )
    } else {
        (widened(x), widened(w))
    };
    // `wf` is a copy made for this call, or a float32 weight whose call
    // records a graph (else `conv2d_uncast` ran): no panels worth keeping
    let bias = b.map(Tensor::detach);
    let y = no_grad(|| xf.conv2d_float(&wf, bias.as_ref(), p, true, WeightPanels::Pack));
    let mut inputs = vec![x, w];
    inputs.extend(b);
    let shape = y.shape().to_vec();
    Tensor::from_result(y.into_storage(), &shape, &inputs, |_| Conv2d {
        x: w.requires_grad().then(|| saved(x)),
        w: x.requires_grad().then(|| saved(w)),
        x_shape: x.shape().to_vec(),
        w_shape: w.shape().to_vec(),
        p,
    })
}

/// Gradient rule of the bf16 `conv2d`: it keeps the bf16 operands.
struct Conv2d {
    x: Option<Saved>,
    w: Option<Saved>,
    x_shape: Vec<usize>,
    w_shape: Vec<usize>,
    p: Conv2dParams,
}
impl Backward for Conv2d {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        let kept = "the rule saved what the gradient reads";
        let plan = conv2d_plan(&self.x_shape, &self.w_shape, self.p);
        // the output gradient as its pass reads it (see `unit_rounds`)
        let grad = |k: ConvKernel| {
            if unit_rounds(k) {
                g.clone()
            } else {
                rounded(g)
            }
        };
        let operand = |s: &Option<Saved>| widened(&s.as_ref().expect(kept).get());
        let mut v = vec![
            needs[0].then(|| {
                let gb = grad(plan.input_grad);
                backward_input(&self.x_shape, &operand(&self.w), &self.p, &gb, true)
            }),
            needs[1].then(|| {
                let gb = grad(plan.weight_grad);
                backward_weight(&operand(&self.x), &self.w_shape, &self.p, &gb, true)
            }),
        ];
        if let Some(&nb) = needs.get(2) {
            // the bias is added in float32: its gradient reads g unrounded
            v.push(nb.then(|| conv2d_backward_bias(g)));
        }
        v
    }
}

/// `matmul` of bf16 operands (batch dims broadcast); the result is float32.
/// `src` as for `conv2d` (every product of a matmul is one of the unit's
/// where `products_round`).
pub(crate) fn matmul(a: &Tensor, b: &Tensor, src: Option<(&Tensor, &Tensor)>) -> Tensor {
    expect_bf16("matmul", "the left operand", a);
    expect_bf16("matmul", "the right operand", b);
    let (af, bf) = if products_round() {
        (
            unrounded(a, src.map(|s| s.0)),
            unrounded(b, src.map(|s| s.1)),
        )
    } else {
        (widened(a), widened(b))
    };
    let y = no_grad(|| af.matmul_float(&bf, true));
    let shape = y.shape().to_vec();
    Tensor::from_result(y.into_storage(), &shape, &[a, b], |_| Matmul {
        a: saved(a),
        b: saved(b),
    })
}

/// Gradient rule of the bf16 `matmul`: both bf16 operands.
struct Matmul {
    a: Saved,
    b: Saved,
}
impl Backward for Matmul {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        let (a, b) = (widened(&self.a.get()), widened(&self.b.get()));
        let gb = if products_round() {
            g.clone()
        } else {
            rounded(g)
        };
        vec![
            needs[0].then(|| gb.matmul_float(&b.t(), true).sum_to(a.shape())),
            needs[1].then(|| a.t().matmul_float(&gb, true).sum_to(b.shape())),
        ]
    }
}
