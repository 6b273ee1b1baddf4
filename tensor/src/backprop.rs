//! Reverse-mode autograd's walk: `backward` visits the graph (see
//! `node.rs`) once in reverse topological order, runs each node's rule,
//! adds the gradients of inputs used more than once, and frees each rule
//! (and so what it saved) as soon as it has run.

use std::collections::HashMap;
use std::sync::Arc;

use crate::dtype::{Float, Storage};
use crate::grad_mode::no_grad_guard;
use crate::layout::Layout;
use crate::node::{GradNode, Recorded, Tensor};
use crate::with_dtype;

fn accumulate(map: &mut HashMap<usize, Tensor>, id: usize, g: Tensor) {
    match map.remove(&id) {
        Some(prev) => map.insert(id, add_into(prev, g)),
        None => map.insert(id, g),
    };
}

/// `prev + g`, written into whichever of the two buffers nothing else can
/// see (the common case: a gradient an op just made), else a new tensor.
/// The same sums every way: IEEE addition commutes.
fn add_into(prev: Tensor, g: Tensor) -> Tensor {
    let prev = match add_in_place(prev, &g) {
        Ok(sum) => return sum,
        Err(prev) => prev,
    };
    // prev is shared (an op may hand one gradient to two inputs) or a view
    match add_in_place(g, &prev) {
        Ok(sum) => sum,
        Err(g) => prev.add(&g),
    }
}

/// `dst += src` in `dst`'s buffer if it is `dst`'s alone and exactly its
/// elements (`Err(dst)` unchanged otherwise): contiguous, or laid out as
/// `src` is (the transposed weight gradients of `matmul`).
fn add_in_place(dst: Tensor, src: &Tensor) -> Result<Tensor, Tensor> {
    // (whether to add in place, whether by the storages' order)
    let (fits, same_layout) = {
        let (dl, sl) = (dst.layout(), src.layout());
        let whole = |t: &Tensor, l: &Layout| l.is_dense() && t.storage().len() == l.numel();
        // src read in dst's order: contiguous both, or the same dense layout
        // (then the storages line up element for element)
        let same_layout = !dl.is_contiguous() && dl == sl && whole(src, sl);
        // no other handle on this node, the same shape and type
        let fits = Arc::strong_count(&dst.0) == 1
            && dst.shape() == src.shape()
            && dst.dtype() == src.dtype()
            && whole(&dst, dl)
            && (dl.is_contiguous() || same_layout);
        (fits, same_layout)
    };
    if !fits {
        return Err(dst);
    }
    let added = in_own_buffer(&dst, |st| {
        with_dtype!(src.dtype(), T, {
            if same_layout {
                add_assign(T::slice_mut(st), T::slice(&src.storage()))
            } else {
                src.with_contig(|ss: &[T]| add_assign(T::slice_mut(st), ss))
            }
        })
    });
    if added.is_some() { Ok(dst) } else { Err(dst) }
}

/// `f` on `t`'s buffer if no other tensor or view holds it (`None`
/// otherwise, nothing run). The caller checks that the buffer is laid out
/// as it needs.
fn in_own_buffer<R>(t: &Tensor, f: impl FnOnce(&mut Storage) -> R) -> Option<R> {
    if Arc::strong_count(&t.0) != 1 {
        return None;
    }
    let mut guard = t.0.storage.write().expect("storage lock poisoned");
    Arc::get_mut(&mut guard).map(f)
}

/// `f` on the elements of `sum`, a gradient of shape `shape` and type `T`
/// received so far, where they can be added to in place: contiguous,
/// exactly its elements, its buffer its own (`None` otherwise).
pub(crate) fn add_onto<T: Float, R>(
    sum: &Tensor,
    shape: &[usize],
    f: impl FnOnce(&mut [T]) -> R,
) -> Option<R> {
    let l = sum.layout();
    let fits = sum.shape() == shape
        && sum.dtype() == T::DTYPE
        && l.offset == 0
        && l.is_contiguous()
        && sum.storage().len() == l.numel();
    if !fits {
        return None;
    }
    in_own_buffer(sum, |st| f(T::slice_mut(st)))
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
        let root = self.0.autograd.clone();
        let mut grads: HashMap<usize, Tensor> = HashMap::new();
        grads.insert(root.id(), grad.to_dtype(self.dtype()));
        let mut order = topo_order(root);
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
            let Some(Recorded { rule, inputs }) = node.take_recorded() else {
                panic!(
                    "backward through a graph that was already freed (a second backward over the same results?)"
                );
            };
            drop(node);
            let needs: Vec<bool> = inputs.iter().map(Option::is_some).collect();
            // each input's gradient so far, for a rule that adds onto it
            let mut sums: Vec<Option<Tensor>> = inputs
                .iter()
                .map(|e| e.as_ref().and_then(|e| grads.remove(&e.node.id())))
                .collect();
            let gin = rule.backward_onto(&g, &needs, &mut sums);
            drop((g, rule));
            for (edge, sum) in inputs.iter().zip(sums) {
                if let (Some(edge), Some(sum)) = (edge, sum) {
                    accumulate(&mut grads, edge.node.id(), sum);
                }
            }
            assert_eq!(
                gin.len(),
                inputs.len(),
                "a gradient rule returned {} gradients for {} inputs",
                gin.len(),
                inputs.len()
            );
            for (edge, gi) in inputs.into_iter().zip(gin) {
                if let (Some(edge), Some(gi)) = (edge, gi) {
                    assert_eq!(
                        gi.shape(),
                        &*edge.shape,
                        "a gradient rule returned shape {:?} for an input of shape {:?}",
                        gi.shape(),
                        edge.shape
                    );
                    accumulate(&mut grads, edge.node.id(), gi);
                }
            }
        }
    }
}

/// Post-order DFS over the nodes that require grad (inputs before users).
fn topo_order(root: Arc<GradNode>) -> Vec<Option<Arc<GradNode>>> {
    let mut seen = std::collections::HashSet::new();
    let mut order = Vec::new();
    // (node, inputs already pushed)
    let mut stack = vec![(root, false)];
    while let Some((n, expanded)) = stack.pop() {
        if expanded {
            order.push(Some(n));
            continue;
        }
        if !seen.insert(n.id()) {
            continue;
        }
        let inputs = n.input_nodes();
        stack.push((n, true));
        for i in inputs {
            if !seen.contains(&i.id()) {
                stack.push((i, false));
            }
        }
    }
    order
}
