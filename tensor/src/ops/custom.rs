//! Gradient reversal and user-defined ops with their own gradient rule.

use crate::Tensor;
use crate::node::{Backward, BackwardFn, Saved, saved};

impl Tensor {
    /// Identity forward; the gradient is multiplied by `-lambda` (the
    /// domain-adversarial gradient reversal layer).
    pub fn grad_reverse(&self, lambda: f64) -> Tensor {
        let l = self.layout().clone();
        self.view(l, || GradReverse(lambda))
    }

    /// Wraps an already computed `output` of `inputs` as a graph node whose
    /// gradient is given by `backward(output, grad_output)`: one optional
    /// gradient per input, shaped like it. For fused ops outside this crate.
    pub fn custom_op(output: &Tensor, inputs: &[Tensor], backward: BackwardFn) -> Tensor {
        let refs: Vec<&Tensor> = inputs.iter().collect();
        let data = output.contiguous();
        let storage = (*data.storage()).clone();
        let storage = match data.layout().contiguous_range() {
            Some(r) if r.len() != storage.len() => {
                crate::with_element!(data.dtype(), T, T::wrap(T::slice(&storage)[r].to_vec()))
            }
            _ => storage,
        };
        Tensor::from_result(storage, output.shape(), &refs, |y| Custom {
            y: saved(y),
            f: backward,
        })
    }
}

/// The gradient times `-lambda`.
struct GradReverse(f64);
impl Backward for GradReverse {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(g.affine(-self.0, 0.0))]
    }
}

/// The user's rule and the output it is given.
struct Custom {
    y: Saved,
    f: BackwardFn,
}
impl Backward for Custom {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        (self.f)(&self.y.get(), g)
    }
}
