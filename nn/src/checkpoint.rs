//! One file for a training state: model tensors under `model.`, optimizer
//! state under `optim.`, anything else (schedule, RNG, counters) under
//! `extra.` plus free-form metadata; written atomically.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use tensor::Tensor;

use crate::error::{Error, Result};
use crate::module::{Kind, Module, ModuleExt};
use crate::safetensors_io::{self, StoreAs};

pub struct Checkpoint {
    pub optim: BTreeMap<String, Tensor>,
    pub extra: BTreeMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

/// Writes model, optimizer state and extras to `path` (temp file + rename).
pub fn save(
    path: impl AsRef<Path>,
    model: &dyn Module,
    optim: &BTreeMap<String, Tensor>,
    extra: &BTreeMap<String, Tensor>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let mut v = Vec::new();
    model.visit(&mut |n, t, k| {
        v.push((
            format!("model.{n}"),
            t.detach(),
            if k == Kind::Counter {
                StoreAs::I64
            } else {
                StoreAs::Native
            },
        ))
    });
    v.extend(
        optim
            .iter()
            .map(|(k, t)| (format!("optim.{k}"), t.detach(), StoreAs::Native)),
    );
    v.extend(
        extra
            .iter()
            .map(|(k, t)| (format!("extra.{k}"), t.detach(), StoreAs::Native)),
    );
    safetensors_io::write_atomic(path, &safetensors_io::serialize(&v, Some(metadata))?)
}

/// Loads a checkpoint into `model` (strictly) and returns the rest.
pub fn load(path: impl AsRef<Path>, model: &dyn Module) -> Result<Checkpoint> {
    let path = path.as_ref();
    let f = safetensors_io::read(path)?;
    let (mut m, mut optim, mut extra) = (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
    for (k, t) in f.tensors {
        if let Some(r) = k.strip_prefix("model.") {
            m.insert(r.to_string(), t);
        } else if let Some(r) = k.strip_prefix("optim.") {
            optim.insert(r.to_string(), t);
        } else if let Some(r) = k.strip_prefix("extra.") {
            extra.insert(r.to_string(), t);
        } else {
            return Err(Error::format(
                path,
                format!("tensor {k} belongs to no section (model., optim., extra.)"),
            ));
        }
    }
    model
        .load_state_dict(&m)
        .map_err(|e| Error::format(path, e.to_string()))?;
    Ok(Checkpoint {
        optim,
        extra,
        metadata: f.metadata,
    })
}
