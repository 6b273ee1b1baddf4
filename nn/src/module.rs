//! Modules: named parameters and buffers with PyTorch's dotted names,
//! state dicts (strict loading), freezing, and the forward context.

use std::collections::BTreeMap;

use tensor::{DType, Rng, Tensor};

use crate::error::{Error, Result};

/// What a named tensor of a module is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// trained (a leaf that requires grad unless frozen)
    Param,
    /// state that is saved but not trained (running statistics)
    Buffer,
    /// an integer counter (BatchNorm's `num_batches_tracked`), stored as a
    /// one-element float tensor and saved as int64
    Counter,
}

/// Everything with parameters or buffers.
pub trait Module {
    /// Calls `f(name, tensor, kind)` for every parameter and buffer, in
    /// registration order, with names relative to this module.
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind));
}

/// Visits `m` with every name prefixed by `prefix.`.
pub fn visit_child(prefix: &str, m: &dyn Module, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
    m.visit(&mut |name, t, k| f(&format!("{prefix}.{name}"), t, k));
}

/// Visits a list of modules named `prefix.0`, `prefix.1`, …
pub fn visit_list<M: Module>(prefix: &str, ms: &[M], f: &mut dyn FnMut(&str, &Tensor, Kind)) {
    for (i, m) in ms.iter().enumerate() {
        visit_child(&format!("{prefix}.{i}"), m, f);
    }
}

/// Named tensors, sorted by name.
pub type StateDict = BTreeMap<String, Tensor>;

/// Methods every module gets.
pub trait ModuleExt: Module {
    /// All parameters and buffers (shared with the module, not copies).
    fn state_dict(&self) -> StateDict {
        let mut d = StateDict::new();
        self.visit(&mut |n, t, _| {
            d.insert(n.to_string(), t.clone());
        });
        d
    }
    /// Names and kinds of every tensor.
    fn kinds(&self) -> BTreeMap<String, Kind> {
        let mut d = BTreeMap::new();
        self.visit(&mut |n, _, k| {
            d.insert(n.to_string(), k);
        });
        d
    }
    fn named_parameters(&self) -> Vec<(String, Tensor)> {
        let mut v = Vec::new();
        self.visit(&mut |n, t, k| {
            if k == Kind::Param {
                v.push((n.to_string(), t.clone()));
            }
        });
        v
    }
    /// Parameters that are currently trained (not frozen).
    fn trainable_parameters(&self) -> Vec<Tensor> {
        self.named_parameters()
            .into_iter()
            .map(|(_, t)| t)
            .filter(|t| t.requires_grad())
            .collect()
    }
    fn num_parameters(&self) -> usize {
        self.named_parameters().iter().map(|(_, t)| t.numel()).sum()
    }
    /// Freezes (or unfreezes) every parameter whose name starts with `prefix`.
    fn set_trainable(&self, prefix: &str, on: bool) {
        self.visit(&mut |n, t, k| {
            if k == Kind::Param && n.starts_with(prefix) {
                t.set_requires_grad(on);
            }
        });
    }
    fn zero_grad(&self) {
        self.visit(&mut |_, t, _| t.zero_grad());
    }
    /// Copies values from `dict` (converting dtype). Strict: a missing,
    /// unexpected or mis-shaped key is an error naming it and both shapes,
    /// and nothing is changed.
    fn load_state_dict(&self, dict: &StateDict) -> Result<()> {
        let (mut missing, mut shapes) = (Vec::new(), Vec::new());
        let mut seen = std::collections::BTreeSet::new();
        self.visit(&mut |n, t, _| {
            seen.insert(n.to_string());
            match dict.get(n) {
                None => missing.push(format!("missing key {n} (expected shape {:?})", t.shape())),
                Some(v) if v.shape() != t.shape() && !(v.numel() == 1 && t.numel() == 1) => shapes
                    .push(format!(
                        "key {n}: file has shape {:?}, model expects {:?}",
                        v.shape(),
                        t.shape()
                    )),
                _ => {}
            }
        });
        let unexpected: Vec<String> = dict
            .keys()
            .filter(|k| !seen.contains(*k))
            .map(|k| format!("unexpected key {k} (shape {:?})", dict[k].shape()))
            .collect();
        if !(missing.is_empty() && shapes.is_empty() && unexpected.is_empty()) {
            let part = |v: &[String], what: &str| -> Option<String> {
                (!v.is_empty()).then(|| {
                    let more = if v.len() > 6 {
                        format!(", and {} more", v.len() - 6)
                    } else {
                        String::new()
                    };
                    format!(
                        "{} {what}: {}{more}",
                        v.len(),
                        v[..v.len().min(6)].join("; ")
                    )
                })
            };
            let parts: Vec<String> = [
                part(&unexpected, "unexpected"),
                part(&shapes, "mis-shaped"),
                part(&missing, "missing"),
            ]
            .into_iter()
            .flatten()
            .collect();
            return Err(Error::StateDict(parts.join(" | ")));
        }
        self.visit(&mut |n, t, _| {
            let v = dict[n].to_dtype(t.dtype()).reshape(t.shape());
            t.set_data(&v);
        });
        Ok(())
    }
}
impl<M: Module + ?Sized> ModuleExt for M {}

/// How a forward pass runs.
#[derive(Clone, Debug)]
pub struct Ctx {
    /// BatchNorm uses (and updates) batch statistics
    pub bn_train: bool,
    /// dropout layers are active
    pub dropout: bool,
    /// generator of the dropout masks
    pub rng: Rng,
}

impl Ctx {
    /// Inference: running statistics, no dropout.
    pub fn eval() -> Ctx {
        Ctx {
            bn_train: false,
            dropout: false,
            rng: Rng::new(0),
        }
    }
    /// Training as PyTorch's `model.train()`.
    pub fn train(seed: u64) -> Ctx {
        Ctx {
            bn_train: true,
            dropout: true,
            rng: Rng::new(seed),
        }
    }
}

/// A parameter: a leaf that requires grad.
pub fn param(t: Tensor) -> Tensor {
    t.detach().requires_grad_(true)
}

/// Checks that every tensor of `m` has dtype `dt` (models are built in one dtype).
pub fn dtype_of(m: &dyn Module) -> Option<DType> {
    let mut d = None;
    m.visit(&mut |_, t, _| {
        d.get_or_insert(t.dtype());
    });
    d
}
