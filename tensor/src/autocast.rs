//! bf16 autocast: inside [`bf16_autocast`]'s scope, `conv2d` and `matmul`
//! of float32 tensors cast both operands to bf16 and run as mixed-precision
//! products (float32 accumulation, float32 result: `ops/mixed.rs`), and so
//! do their gradients. Every other op (norms, softmax, losses, reductions,
//! the optimiser) sees float32 and runs in float32: PyTorch's CPU autocast
//! policy for this network's ops, but with float32 product results.
//!
//! The bf16 copy of a leaf that requires grad (a parameter) is made once
//! per scope and reused by every product that reads it, as PyTorch's
//! autocast cache does: a training step that runs two forwards rounds each
//! weight once, and its gradient comes back to the float32 master weight
//! through the cast. Values written into such a leaf inside the scope are
//! not seen by the products that follow, except by forwards whose products
//! run on a bf16 unit, which read the leaf itself and round as they pack
//! (`ops/mixed.rs`); the optimiser steps outside the scope, so neither
//! happens in training.
//!
//! The scope is per thread, like grad mode.

use std::cell::RefCell;
use std::collections::HashMap;
use std::marker::PhantomData;

use crate::dtype::DType;
use crate::{Tensor, grad_enabled};

#[derive(Default)]
struct Scope {
    depth: usize,
    /// (leaf id, grad mode at the cast) -> its bf16 copy
    casts: HashMap<(usize, bool), Tensor>,
    /// weight copies made in this scope (== `casts.len()` when the cache works)
    made: usize,
}

thread_local! {
    static SCOPE: RefCell<Scope> = RefCell::new(Scope::default());
}

/// While alive, products run in bf16 on this thread (see the module
/// comment). Scopes nest; the cache of weight copies is dropped with the
/// outermost one.
pub struct Bf16Autocast {
    // per thread: must be dropped where it was made
    _not_send: PhantomData<*const ()>,
}

/// Enters a bf16 autocast scope.
pub fn bf16_autocast() -> Bf16Autocast {
    SCOPE.with(|s| s.borrow_mut().depth += 1);
    Bf16Autocast {
        _not_send: PhantomData,
    }
}

impl Drop for Bf16Autocast {
    fn drop(&mut self) {
        // the copies are dropped after the borrow ends (a drop may run rules)
        let casts = SCOPE.with(|s| {
            let mut s = s.borrow_mut();
            s.depth -= 1;
            if s.depth == 0 {
                s.made = 0;
                std::mem::take(&mut s.casts)
            } else {
                HashMap::new()
            }
        });
        drop(casts);
    }
}

/// Runs `f` inside a bf16 autocast scope.
pub fn with_bf16_autocast<R>(f: impl FnOnce() -> R) -> R {
    let _scope = bf16_autocast();
    f()
}

/// Whether products on this thread run in bf16.
pub fn bf16_enabled() -> bool {
    SCOPE.with(|s| s.borrow().depth > 0)
}

/// The bf16 operands of a product of `a` and `b` when autocast applies to
/// it (inside a scope, float32 or bf16 operands, at least one float32),
/// else `None`.
pub(crate) fn operands(a: &Tensor, b: &Tensor) -> Option<(Tensor, Tensor)> {
    let castable = |t: &Tensor| matches!(t.dtype(), DType::F32 | DType::BF16);
    let some_f32 = a.dtype() == DType::F32 || b.dtype() == DType::F32;
    (castable(a) && castable(b) && some_f32 && bf16_enabled()).then(|| (operand(a), operand(b)))
}

/// Inside a scope, the bf16 copy of a parameter `t` (made once per scope),
/// else `t`: for a layer that hands a product a view of its weight (a
/// linear layer's transpose), which the product could not tell from an
/// activation.
pub fn weight(t: &Tensor) -> Tensor {
    if bf16_enabled() && t.dtype() == DType::F32 {
        operand(t)
    } else {
        t.clone()
    }
}

/// `t` as bf16: cached for a leaf that requires grad, else a fresh cast.
fn operand(t: &Tensor) -> Tensor {
    if t.dtype() == DType::BF16 {
        return t.clone();
    }
    if !(t.is_leaf() && t.requires_grad()) {
        // an activation: a rule that saves the bf16 copy keeps what a float32
        // rule would have kept of the source (its values, which the op that
        // made them mostly keeps anyway, or the way to remake them) and
        // rounds it again when its gradient runs
        let src = crate::node::saved(t);
        return t
            .to_dtype(DType::BF16)
            .remade_by(std::sync::Arc::new(move || src.get().to_dtype(DType::BF16)));
    }
    let key = (t.id(), grad_enabled());
    if let Some(c) = SCOPE.with(|s| s.borrow().casts.get(&key).cloned()) {
        return c;
    }
    let c = t.to_dtype(DType::BF16);
    SCOPE.with(|s| {
        let mut s = s.borrow_mut();
        s.made += 1;
        s.casts.insert(key, c.clone())
    });
    c
}

/// How many weight copies this thread's scope has made (tests, diagnostics).
pub fn weight_casts() -> usize {
    SCOPE.with(|s| s.borrow().made)
}
