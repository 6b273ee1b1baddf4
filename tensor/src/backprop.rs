//! Reverse-mode autograd: grad mode, the graph (one [`GradNode`] per
//! tensor, holding the [`Backward`] rule of the op that made it) and
//! `backward`, which walks that graph once in reverse topological order.
//!
//! A rule lives beside its op in `ops/` and keeps only what its formula
//! reads: handles on the inputs' (or the output's) values where needed,
//! else shapes. The graph's edges point to the inputs' `GradNode`s, which
//! hold no values, so an activation that no rule saved is freed as soon as
//! the forward pass drops it. `backward` frees each rule (and so what it
//! saved) as soon as it has run.

use std::cell::Cell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::dtype::Float;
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

/// The gradient rule of one recorded op. Given the gradient `g` of the
/// op's output, returns one entry per input in the order the op was
/// recorded with; `needs[i]` says whether input `i` takes a gradient, and
/// a rule skips the work for those that do not (`None`). Runs in no-grad
/// mode. What a rule saved must be [`saved`] handles: values, not graph.
pub(crate) trait Backward: Send + Sync {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>>;
}

/// What a rule keeps of a tensor its formula reads: a handle on the values
/// (sharing the storage, cut from the graph: the edges are the node's, not
/// the rule's), or, for a result that is cheap to remake from what its own
/// rule keeps anyway, the way to remake it (see [`Tensor::remade_by`]).
pub(crate) enum Saved {
    Values(Tensor),
    Remade(Remake),
}

/// Remakes a result's values from what its op's rule keeps.
pub(crate) type Remake = Arc<dyn Fn() -> Tensor + Send + Sync>;

impl Saved {
    /// The values (remade on each call when they were not kept).
    pub(crate) fn get(&self) -> Tensor {
        match self {
            Saved::Values(t) => t.clone(),
            Saved::Remade(f) => f(),
        }
    }
}

pub(crate) fn saved(t: &Tensor) -> Saved {
    match &t.0.remake {
        Some(f) => Saved::Remade(f.clone()),
        None => Saved::Values(t.detach()),
    }
}

static NEXT_ID: AtomicUsize = AtomicUsize::new(1);

/// A tensor's place in the graph: a leaf (which may collect a gradient) or
/// the result of a recorded op (its rule and its inputs' nodes).
pub(crate) struct GradNode {
    id: usize,
    requires_grad: AtomicBool,
    is_leaf: bool,
    /// Taken (and so freed) by `backward`.
    recorded: Mutex<Option<Recorded>>,
    /// Accumulated gradient of a leaf that requires grad.
    grad: Mutex<Option<Tensor>>,
}

struct Recorded {
    rule: Box<dyn Backward>,
    /// per input: its node and shape, or `None` when it takes no gradient
    inputs: Vec<Option<Edge>>,
}

struct Edge {
    node: Arc<GradNode>,
    shape: Box<[usize]>,
}

impl GradNode {
    pub(crate) fn leaf(requires_grad: bool) -> Arc<GradNode> {
        GradNode::make(requires_grad, None)
    }

    /// The node of a result of `inputs`: recorded with `rule` when grad
    /// mode is on and an input requires grad, else a plain leaf.
    pub(crate) fn result(
        inputs: &[&Tensor],
        rule: impl FnOnce() -> Box<dyn Backward>,
    ) -> Arc<GradNode> {
        if !track(inputs) {
            return GradNode::leaf(false);
        }
        let inputs = inputs
            .iter()
            .map(|t| {
                t.requires_grad().then(|| Edge {
                    node: t.0.autograd.clone(),
                    shape: t.shape().into(),
                })
            })
            .collect();
        GradNode::make(
            true,
            Some(Recorded {
                rule: rule(),
                inputs,
            }),
        )
    }

    fn make(requires_grad: bool, recorded: Option<Recorded>) -> Arc<GradNode> {
        Arc::new(GradNode {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            requires_grad: AtomicBool::new(requires_grad),
            is_leaf: recorded.is_none(),
            recorded: Mutex::new(recorded),
            grad: Mutex::new(None),
        })
    }

    pub(crate) fn id(&self) -> usize {
        self.id
    }
    pub(crate) fn requires_grad(&self) -> bool {
        self.requires_grad.load(Ordering::Relaxed)
    }
    pub(crate) fn set_requires_grad(&self, on: bool) {
        self.requires_grad.store(on, Ordering::Relaxed);
    }
    pub(crate) fn is_leaf(&self) -> bool {
        self.is_leaf
    }
    pub(crate) fn grad(&self) -> Option<Tensor> {
        self.grad.lock().expect("grad lock poisoned").clone()
    }
    pub(crate) fn set_grad(&self, g: Option<Tensor>) {
        *self.grad.lock().expect("grad lock poisoned") = g;
    }

    fn take_recorded(&self) -> Option<Recorded> {
        self.recorded.lock().expect("graph lock poisoned").take()
    }

    /// The nodes of the inputs that take a gradient.
    fn input_nodes(&self) -> Vec<Arc<GradNode>> {
        match &*self.recorded.lock().expect("graph lock poisoned") {
            Some(r) => r.inputs.iter().flatten().map(|e| e.node.clone()).collect(),
            None => Vec::new(),
        }
    }
}

impl Recorded {
    fn into_input_nodes(self) -> impl Iterator<Item = Arc<GradNode>> {
        self.inputs.into_iter().flatten().map(|e| e.node)
    }
}

impl Drop for GradNode {
    // Dropping a long chain of nodes recursively could overflow the stack:
    // unlink the graph iteratively instead. (A rule's saved handles have
    // graphs of their own only in user closures of `custom_op`.)
    fn drop(&mut self) {
        let Some(rec) = self.recorded.get_mut().ok().and_then(|r| r.take()) else {
            return;
        };
        let mut stack: Vec<Arc<GradNode>> = rec.into_input_nodes().collect();
        while let Some(n) = stack.pop() {
            if let Ok(mut node) = Arc::try_unwrap(n)
                && let Some(rec) = node.recorded.get_mut().ok().and_then(|r| r.take())
            {
                stack.extend(rec.into_input_nodes());
            }
        }
    }
}

/// True when an op on `inputs` must be recorded.
pub(crate) fn track(inputs: &[&Tensor]) -> bool {
    grad_enabled() && inputs.iter().any(|t| t.requires_grad())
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
            let gin = rule.backward(&g, &needs);
            drop((g, rule));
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
