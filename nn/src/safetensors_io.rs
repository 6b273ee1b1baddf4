//! safetensors files: read any F32/F64/I64 tensors, write a module's state
//! dict the way `safetensors.torch.save_file(model.state_dict())` does
//! (counters as int64), atomically.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tensor::{DType, Tensor};

pub use crate::error::SafetensorsError;
use crate::error::{Error, Result};
use crate::module::{Kind, Module};

/// The tensors of a safetensors file (integers as f64) and its metadata.
pub struct SafetensorsFile {
    pub tensors: BTreeMap<String, Tensor>,
    /// which tensors were stored as integers
    pub integer: BTreeMap<String, bool>,
    pub metadata: HashMap<String, String>,
}

pub fn read(path: impl AsRef<Path>) -> Result<SafetensorsFile> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse(&bytes).map_err(|source| Error::Safetensors {
        path: path.display().to_string(),
        source,
    })
}

/// Parses safetensors bytes.
pub fn parse(bytes: &[u8]) -> std::result::Result<SafetensorsFile, SafetensorsError> {
    let st = SafeTensors::deserialize(bytes).map_err(SafetensorsError::Invalid)?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(SafetensorsError::Invalid)?;
    let mut tensors = BTreeMap::new();
    let mut integer = BTreeMap::new();
    for (name, view) in st.tensors() {
        let shape = view.shape().to_vec();
        let data = view.data();
        let (t, is_int) = match view.dtype() {
            Dtype::F32 => (
                Tensor::from_vec(bytemuck::pod_collect_to_vec::<u8, f32>(data), &shape),
                false,
            ),
            Dtype::F64 => (
                Tensor::from_vec(bytemuck::pod_collect_to_vec::<u8, f64>(data), &shape),
                false,
            ),
            // bf16 weights load as float32 (exactly: bf16 is float32's top half)
            Dtype::BF16 => {
                let v: Vec<tensor::Bf16> = bytemuck::pod_collect_to_vec(data);
                (
                    Tensor::from_vec(tensor::bf16::widen_slice(&v), &shape),
                    false,
                )
            }
            Dtype::I64 => {
                let v: Vec<i64> = bytemuck::pod_collect_to_vec(data);
                (
                    Tensor::from_vec(v.iter().map(|&x| x as f64).collect::<Vec<f64>>(), &shape),
                    true,
                )
            }
            Dtype::I32 => {
                let v: Vec<i32> = bytemuck::pod_collect_to_vec(data);
                (
                    Tensor::from_vec(v.iter().map(|&x| x as f64).collect::<Vec<f64>>(), &shape),
                    true,
                )
            }
            other => {
                return Err(SafetensorsError::Dtype {
                    name,
                    dtype: format!("{other:?}"),
                });
            }
        };
        integer.insert(name.clone(), is_int);
        tensors.insert(name, t);
    }
    Ok(SafetensorsFile {
        tensors,
        integer,
        metadata: meta.metadata().clone().unwrap_or_default(),
    })
}

/// How a tensor is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreAs {
    /// its own dtype
    Native,
    I64,
}

/// Serialises named tensors (sorted as safetensors does) with optional metadata.
pub fn serialize(
    tensors: &[(String, Tensor, StoreAs)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let bufs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t, how)| {
            let (dt, bytes) = match (how, t.dtype()) {
                (StoreAs::I64, _) => {
                    let v: Vec<i64> = t.to_vec_f64().iter().map(|&x| x as i64).collect();
                    (Dtype::I64, bytemuck::cast_slice(&v).to_vec())
                }
                (StoreAs::Native, DType::F32) => (
                    Dtype::F32,
                    bytemuck::cast_slice(&t.to_vec::<f32>()).to_vec(),
                ),
                (StoreAs::Native, DType::F64) => (
                    Dtype::F64,
                    bytemuck::cast_slice(&t.to_vec::<f64>()).to_vec(),
                ),
                (StoreAs::Native, DType::BF16) => (
                    Dtype::BF16,
                    bytemuck::cast_slice(&t.to_vec::<tensor::Bf16>()).to_vec(),
                ),
            };
            (n.clone(), dt, t.shape().to_vec(), bytes)
        })
        .collect();
    let views: Vec<(String, TensorView)> = bufs
        .iter()
        .map(|(n, dt, s, b)| {
            Ok((
                n.clone(),
                TensorView::new(*dt, s.clone(), b)
                    .map_err(|e| Error::StateDict(format!("{n}: {e}")))?,
            ))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize(views, metadata)
        .map_err(|e| Error::StateDict(format!("cannot serialise: {e}")))
}

/// Writes `bytes` to `path` atomically (the project's one rule,
/// `atomic_file`: temp beside it, sync, rename; killed writers' temps go).
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    let path = path.as_ref();
    atomic_file::write_atomic(path, bytes).map_err(|e| Error::io(path, e))
}

/// A module's state dict as `safetensors.torch.save_file` writes it.
pub fn save_module(
    m: &dyn Module,
    path: impl AsRef<Path>,
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let mut v = Vec::new();
    m.visit(&mut |n, t, k| {
        v.push((
            n.to_string(),
            t.detach(),
            if k == Kind::Counter {
                StoreAs::I64
            } else {
                StoreAs::Native
            },
        ))
    });
    write_atomic(path, &serialize(&v, metadata)?)
}
