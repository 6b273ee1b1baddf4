//! Reverse-mode autograd: the recorded `Op` of every result, grad mode, and
//! `backward`, which walks the graph once in reverse topological order and
//! frees each node's op (and so its saved inputs) as soon as it is used.

use std::cell::Cell;
use std::collections::HashMap;
use std::sync::Arc;

use crate::dtype::Float;
use crate::ops::conv::Conv2dParams;
use crate::ops::elementwise::{BinaryOp, UnaryOp};
use crate::ops::pool::Pool2dParams;
use crate::ops::upsample::UpsampleMode;
use crate::{Tensor, with_dtype};

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Whether ops on this thread record a graph.
pub fn grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Restores the previous grad mode when dropped.
pub struct GradModeGuard(bool);
impl Drop for GradModeGuard {
    fn drop(&mut self) {
        GRAD_ENABLED.with(|g| g.set(self.0));
    }
}
/// Turns graph recording off on this thread until the guard is dropped.
pub fn no_grad_guard() -> GradModeGuard {
    GradModeGuard(GRAD_ENABLED.with(|g| g.replace(false)))
}
/// Runs `f` with graph recording off (inference mode).
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _g = no_grad_guard();
    f()
}

/// Gradient rule of a user-defined op: `(output, grad_output) -> grad per input`.
pub type BackwardFn = Box<dyn Fn(&Tensor, &Tensor) -> Vec<Option<Tensor>> + Send + Sync>;

/// How a result was computed, with what its gradient rule needs.
pub(crate) enum Op {
    Reshape(Tensor),
    Permute(Tensor, Vec<usize>),
    Narrow(Tensor, usize, usize),
    Expand(Tensor),
    IndexSelect(Tensor, usize, Arc<Vec<usize>>),
    Cat(Vec<Tensor>, usize),
    Copy(Tensor),
    Cast(Tensor),
    Unary(UnaryOp, Tensor),
    Binary(BinaryOp, Tensor, Tensor),
    Sum(Tensor, Vec<usize>),
    /// flat row-major indices into the input of each selected element
    Max(Tensor, Arc<Vec<usize>>),
    Matmul(Tensor, Tensor),
    Conv2d {
        x: Tensor,
        w: Tensor,
        b: Option<Tensor>,
        p: Conv2dParams,
    },
    MaxPool2d {
        x: Tensor,
        idx: Arc<Vec<u32>>,
    },
    AvgPool2d {
        x: Tensor,
        p: Pool2dParams,
        count_include_pad: bool,
    },
    AdaptiveAvgPool2d(Tensor),
    Upsample(Tensor, UpsampleMode),
    /// x, weight, bias, per-channel mean and 1/std used, and whether they were batch statistics
    BatchNorm {
        x: Tensor,
        w: Option<Tensor>,
        b: Option<Tensor>,
        mean: Tensor,
        invstd: Tensor,
        training: bool,
        /// a ReLU was fused onto the output
        relu: bool,
    },
    GroupNorm {
        x: Tensor,
        w: Option<Tensor>,
        b: Option<Tensor>,
        groups: usize,
        mean: Tensor,
        invstd: Tensor,
        relu: bool,
    },
    Softmax(Tensor, usize),
    LogSoftmax(Tensor, usize),
    GradReverse(Tensor, f64),
    Custom(Vec<Tensor>, BackwardFn),
}

impl Op {
    pub(crate) fn inputs(&self) -> Vec<&Tensor> {
        use Op::*;
        match self {
            Reshape(x)
            | Permute(x, _)
            | Narrow(x, ..)
            | Expand(x)
            | IndexSelect(x, ..)
            | Copy(x)
            | Cast(x)
            | Unary(_, x)
            | Sum(x, _)
            | Max(x, _)
            | MaxPool2d { x, .. }
            | AvgPool2d { x, .. }
            | AdaptiveAvgPool2d(x)
            | Upsample(x, _)
            | Softmax(x, _)
            | LogSoftmax(x, _)
            | GradReverse(x, _) => vec![x],
            Binary(_, a, b) | Matmul(a, b) => vec![a, b],
            Cat(v, _) | Custom(v, _) => v.iter().collect(),
            Conv2d { x, w, b, .. } => {
                let mut v = vec![x, w];
                v.extend(b.as_ref());
                v
            }
            BatchNorm { x, w, b, .. } | GroupNorm { x, w, b, .. } => {
                let mut v = vec![x];
                v.extend(w.as_ref());
                v.extend(b.as_ref());
                v
            }
        }
    }

    pub(crate) fn into_inputs(self) -> Vec<Tensor> {
        self.inputs().into_iter().cloned().collect()
    }

    /// Gradients of the inputs (in `inputs()` order) given the output `out`
    /// (detached) and its gradient `g`. Runs in no-grad mode.
    fn backward(&self, out: &Tensor, g: &Tensor) -> Vec<Option<Tensor>> {
        use crate::ops::*;
        use Op::*;
        match self {
            Reshape(x) | Copy(x) => vec![Some(g.reshape(x.shape()))],
            Cast(x) => vec![Some(g.to_dtype(x.dtype()))],
            Permute(_, perm) => {
                let mut inv = vec![0; perm.len()];
                for (i, &p) in perm.iter().enumerate() {
                    inv[p] = i;
                }
                vec![Some(g.permute(&inv))]
            }
            Narrow(x, dim, start) => vec![Some(view::narrow_backward(g, x.shape(), *dim, *start))],
            Expand(x) => vec![Some(g.sum_to(x.shape()))],
            IndexSelect(x, dim, idx) => {
                vec![Some(view::index_select_backward(g, x.shape(), *dim, idx))]
            }
            Cat(xs, dim) => {
                let mut start = 0;
                xs.iter()
                    .map(|x| {
                        let n = x.dim(*dim);
                        let gi = g.narrow(*dim, start, n);
                        start += n;
                        Some(gi)
                    })
                    .collect()
            }
            Unary(op, x) => vec![Some(elementwise::unary_backward(*op, x, out, g))],
            Binary(op, a, b) => {
                let (ga, gb) = elementwise::binary_backward(*op, a, b, g);
                vec![
                    ga.map(|t| t.sum_to(a.shape())),
                    gb.map(|t| t.sum_to(b.shape())),
                ]
            }
            Sum(x, dims) => {
                let mut keep = x.shape().to_vec();
                for &d in dims {
                    keep[d] = 1;
                }
                vec![Some(g.reshape(&keep).expand(x.shape()))]
            }
            Max(x, idx) => vec![Some(reduce::max_backward(g, x, idx))],
            Matmul(a, b) => {
                let (ga, gb) = matmul::matmul_backward(a, b, g);
                vec![Some(ga), Some(gb)]
            }
            Conv2d { x, w, b, p } => {
                // only the gradients that flow somewhere are computed
                let mut v = vec![
                    x.requires_grad()
                        .then(|| conv::conv2d_backward_input(x.shape(), w, p, g)),
                    w.requires_grad()
                        .then(|| conv::conv2d_backward_weight(x, w.shape(), p, g)),
                ];
                if let Some(b) = b {
                    v.push(b.requires_grad().then(|| conv::conv2d_backward_bias(g)));
                }
                v
            }
            MaxPool2d { x, idx } => vec![Some(pool::max_pool2d_backward(x, idx, g))],
            AvgPool2d {
                x,
                p,
                count_include_pad,
            } => vec![Some(pool::avg_pool2d_backward(x, p, *count_include_pad, g))],
            AdaptiveAvgPool2d(x) => vec![Some(pool::adaptive_avg_pool2d_backward(x, g))],
            Upsample(x, mode) => vec![Some(upsample::upsample_backward(x, *mode, g))],
            BatchNorm {
                x,
                w,
                b,
                mean,
                invstd,
                training,
                relu,
            } => {
                let g = &fused_relu_mask(*relu, out, g);
                let (gx, gw, gb) =
                    norm::batch_norm_backward(x, w.as_ref(), mean, invstd, *training, g);
                let mut v = vec![Some(gx)];
                if w.is_some() {
                    v.push(Some(gw));
                }
                if b.is_some() {
                    v.push(Some(gb));
                }
                v
            }
            GroupNorm {
                x,
                w,
                b,
                groups,
                mean,
                invstd,
                relu,
            } => {
                let g = &fused_relu_mask(*relu, out, g);
                let (gx, gw, gb) =
                    norm::group_norm_backward(x, w.as_ref(), *groups, mean, invstd, g);
                let mut v = vec![Some(gx)];
                if w.is_some() {
                    v.push(Some(gw));
                }
                if b.is_some() {
                    v.push(Some(gb));
                }
                v
            }
            Softmax(_, dim) => vec![Some(softmax::softmax_backward(out, g, *dim))],
            LogSoftmax(_, dim) => vec![Some(softmax::log_softmax_backward(out, g, *dim))],
            GradReverse(_, lambda) => vec![Some(g.affine(-*lambda, 0.0))],
            Custom(_, f) => f(out, g),
        }
    }
}

/// The gradient before a fused ReLU: zero where the output was clamped.
fn fused_relu_mask(relu: bool, out: &Tensor, g: &Tensor) -> Tensor {
    if relu {
        crate::ops::elementwise::unary_backward(UnaryOp::Relu, out, out, g)
    } else {
        g.clone()
    }
}

fn accumulate(map: &mut HashMap<usize, Tensor>, id: usize, g: Tensor) {
    match map.remove(&id) {
        Some(prev) => map.insert(id, add_into(prev, &g)),
        None => map.insert(id, g),
    };
}

/// `prev + g`, written into `prev`'s buffer when nothing else can see it
/// (the common case: a gradient an op just made), else a new tensor. The
/// same additions either way.
fn add_into(prev: Tensor, g: &Tensor) -> Tensor {
    let whole = |t: &Tensor| {
        let l = t.layout();
        l.offset == 0 && l.is_contiguous() && t.storage().len() == l.numel()
    };
    // no other handle on this node (an op may hand the same gradient to
    // two inputs), and the buffer exactly its elements
    let alone = Arc::strong_count(&prev.0) == 1;
    if !alone || prev.shape() != g.shape() || prev.dtype() != g.dtype() || !whole(&prev) {
        return prev.add(g);
    }
    let added = {
        let mut guard = prev.0.storage.write().expect("storage lock poisoned");
        // unique: no other tensor (or view) holds this buffer either
        match Arc::get_mut(&mut guard) {
            Some(st) => {
                with_dtype!(g.dtype(), T, {
                    g.with_contig(|gs: &[T]| add_assign(T::slice_mut(st), gs))
                });
                true
            }
            None => false,
        }
    };
    if added { prev } else { prev.add(g) }
}

fn add_assign<T: Float>(d: &mut [T], s: &[T]) {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 15;
    d.par_chunks_mut(CHUNK)
        .zip(s.par_chunks(CHUNK))
        .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, &s)| *d += s));
}

impl Tensor {
    /// Backpropagates from a one-element tensor (seed 1).
    pub fn backward(&self) {
        assert_eq!(
            self.numel(),
            1,
            "backward() needs a scalar; use backward_with for shape {:?}",
            self.shape()
        );
        self.backward_with(&Tensor::ones(self.shape(), self.dtype()));
    }

    /// Backpropagates `grad` (the gradient of some scalar w.r.t. `self`) and
    /// adds the result to the `.grad()` of every leaf that requires grad.
    pub fn backward_with(&self, grad: &Tensor) {
        assert!(
            self.requires_grad(),
            "backward on a tensor that does not require grad"
        );
        assert_eq!(
            grad.shape(),
            self.shape(),
            "backward_with: gradient shape {:?} != tensor shape {:?}",
            grad.shape(),
            self.shape()
        );
        let _ng = no_grad_guard();
        let mut order = topo_order(self);
        let mut grads: HashMap<usize, Tensor> = HashMap::new();
        grads.insert(self.id(), grad.to_dtype(self.dtype()));
        for slot in order.iter_mut().rev() {
            let node = slot.take().expect("visited once");
            let Some(g) = grads.remove(&node.id()) else {
                continue;
            };
            if node.is_leaf() {
                let g = g.contiguous();
                let new = match node.grad() {
                    Some(prev) => prev.add(&g),
                    None => g,
                };
                node.set_grad(Some(new));
                continue;
            }
            let op = node.0.op.lock().expect("op lock poisoned").take();
            let Some(op) = op else {
                panic!(
                    "backward through a graph that was already freed (a second backward over the same results?)"
                );
            };
            let out = node.detach();
            drop(node);
            let gin = op.backward(&out, &g);
            drop((g, out));
            for (inp, gi) in op.inputs().into_iter().zip(gin) {
                if let Some(gi) = gi
                    && inp.requires_grad()
                {
                    assert_eq!(gi.shape(), inp.shape(), "internal: gradient shape mismatch");
                    accumulate(&mut grads, inp.id(), gi);
                }
            }
        }
    }
}

/// Post-order DFS over the nodes that require grad (inputs before users).
fn topo_order(root: &Tensor) -> Vec<Option<Tensor>> {
    let mut seen = std::collections::HashSet::new();
    let mut order = Vec::new();
    // (node, inputs already pushed)
    let mut stack = vec![(root.clone(), false)];
    while let Some((t, expanded)) = stack.pop() {
        if expanded {
            order.push(Some(t));
            continue;
        }
        if !seen.insert(t.id()) {
            continue;
        }
        let inputs: Vec<Tensor> = match &*t.0.op.lock().expect("op lock poisoned") {
            Some(op) => op
                .inputs()
                .into_iter()
                .filter(|i| i.requires_grad())
                .cloned()
                .collect(),
            None => Vec::new(),
        };
        stack.push((t, true));
        for i in inputs {
            if !seen.contains(&i.id()) {
                stack.push((i, false));
            }
        }
    }
    order
}
