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
//! widened to float32 (exact), told that they hold bf16 values
//! (`Geom::bf16`, `MatView::bf16`), so that the products of im2col, of the
//! shifted route and of `matmul` run on the CPU's bf16 unit where it has
//! one (`isa::bf16_unit`: AVX-512-BF16 `vdpbf16ps`, `packed/avx512_bf16.rs`)
//! and on the float32 packed kernel otherwise: the same results up to the
//! order of the float32 sums. The grouped (direct) and Winograd routes stay
//! float32 (Winograd's products read transforms, which are not bf16
//! values). AMX is not written yet: it needs a CPU that has it to be
//! tested on.
//!
//! Error bound of one output (derived in `tests/it/mixed.rs`): with
//! u = 2^-9 the unit roundoff of bf16 and K the length of the sum,
//! |y - y_exact| <= (2u + u^2 + c K 2^-24 (1 + u)^2) * sum_k |x_k| |w_k|,
//! c = 1 for a plain float32 sum (first order); the tests allow c = 4 for
//! the Winograd route, whose transforms add sums of their own.

use crate::dtype::DType;
use crate::node::{Backward, Saved, saved};
use crate::ops::conv::{Conv2dParams, backward_input, backward_weight, conv2d_backward_bias};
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

/// Float32 values of a bf16 tensor, cut from the graph.
fn widened(t: &Tensor) -> Tensor {
    no_grad(|| t.to_dtype(DType::F32))
}

/// A float32 gradient rounded to bf16 and widened: what a bf16 product
/// reads of it.
fn rounded(g: &Tensor) -> Tensor {
    no_grad(|| g.to_dtype(DType::BF16).to_dtype(DType::F32))
}

/// `conv2d` of bf16 `x` and `w` with an optional float32 bias; the result
/// is float32.
pub(crate) fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, p: Conv2dParams) -> Tensor {
    expect_bf16("conv2d", "the input", x);
    expect_bf16("conv2d", "the weight", w);
    if let Some(b) = b {
        assert_eq!(
            b.dtype(),
            DType::F32,
            "conv2d: a bf16 product takes a float32 bias"
        );
    }
    let y =
        no_grad(|| widened(x).conv2d_float(&widened(w), b.map(Tensor::detach).as_ref(), p, true));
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
        let gb = rounded(g);
        let operand = |s: &Option<Saved>| widened(&s.as_ref().expect(kept).get());
        let mut v = vec![
            needs[0].then(|| backward_input(&self.x_shape, &operand(&self.w), &self.p, &gb, true)),
            needs[1].then(|| backward_weight(&operand(&self.x), &self.w_shape, &self.p, &gb, true)),
        ];
        if let Some(&nb) = needs.get(2) {
            // the bias is added in float32: its gradient reads g unrounded
            v.push(nb.then(|| conv2d_backward_bias(g)));
        }
        v
    }
}

/// `matmul` of bf16 operands (batch dims broadcast); the result is float32.
pub(crate) fn matmul(a: &Tensor, b: &Tensor) -> Tensor {
    expect_bf16("matmul", "the left operand", a);
    expect_bf16("matmul", "the right operand", b);
    let y = no_grad(|| widened(a).matmul_float(&widened(b), true));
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
        let gb = rounded(g);
        vec![
            needs[0].then(|| gb.matmul_float(&b.t(), true).sum_to(a.shape())),
            needs[1].then(|| a.t().matmul_float(&gb, true).sum_to(b.shape())),
        ]
    }
}
