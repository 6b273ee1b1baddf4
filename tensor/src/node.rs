//! What a `Tensor` is: a shared node with its storage, layout and place
//! in the graph ([`GradNode`]), and the [`Backward`] rule a recorded op
//! leaves there.
//!
//! A rule lives beside its op in `ops/` and keeps only what its formula
//! reads ([`Saved`]: handles on values, or the way to remake them), else
//! shapes. The graph's edges point to the inputs' `GradNode`s, which hold
//! no values, so an activation that no rule saved is freed as soon as the
//! forward pass drops it. The walk that runs the rules is `backprop.rs`.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use crate::dtype::{DType, Storage};
use crate::grad_mode::grad_enabled;
use crate::layout::Layout;

/// An n-dimensional array of f32 or f64 with reverse-mode autograd.
/// Cloning is cheap (an `Arc`); views share storage.
#[derive(Clone)]
pub struct Tensor(pub(crate) Arc<Node>);

pub(crate) struct Node {
    pub(crate) storage: RwLock<Arc<Storage>>,
    pub(crate) layout: Layout,
    pub(crate) dtype: DType,
    /// Where this tensor sits in the graph (holds no values).
    pub(crate) autograd: Arc<GradNode>,
    /// How a rule that reads this result can remake it instead of keeping it.
    pub(crate) remake: Option<Remake>,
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
    /// `backward`, given in `sums[i]` the gradient input `i` has received
    /// so far (an input used twice: a weight in two passes). A rule whose
    /// kernel can add its gradient into that buffer as it writes it takes
    /// the sum out of `sums` and returns it with its own gradient added:
    /// a buffer and a pass over memory fewer. What stays in `sums` the walk
    /// adds as usual.
    fn backward_onto(
        &self,
        g: &Tensor,
        needs: &[bool],
        sums: &mut [Option<Tensor>],
    ) -> Vec<Option<Tensor>> {
        let _ = sums;
        self.backward(g, needs)
    }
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

pub(crate) struct Recorded {
    pub(crate) rule: Box<dyn Backward>,
    /// per input: its node and shape, or `None` when it takes no gradient
    pub(crate) inputs: Vec<Option<Edge>>,
}

pub(crate) struct Edge {
    pub(crate) node: Arc<GradNode>,
    pub(crate) shape: Box<[usize]>,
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

    pub(crate) fn take_recorded(&self) -> Option<Recorded> {
        self.recorded.lock().expect("graph lock poisoned").take()
    }

    /// The nodes of the inputs that take a gradient.
    pub(crate) fn input_nodes(&self) -> Vec<Arc<GradNode>> {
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
fn track(inputs: &[&Tensor]) -> bool {
    grad_enabled() && inputs.iter().any(|t| t.requires_grad())
}
