//! Loading network weights from any supported file, in either naming.

use std::path::Path;

use crate::error::{Error, Result};
use tensor::Tensor;

use crate::module::{Kind, Module, ModuleExt, StateDict};
use crate::viper::from_reference_name;

/// The file kinds weights come in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightFormat {
    Safetensors,
    /// PyTorch zip archive (`torch.save`, protocol >= 1.6)
    PthZip,
    /// PyTorch's legacy (pre-1.6) pickle stream
    PthLegacy,
}

/// Guesses the format from the first bytes.
pub fn sniff(bytes: &[u8]) -> Option<WeightFormat> {
    let st_header = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8")));
    if bytes.starts_with(b"PK\x03\x04") {
        Some(WeightFormat::PthZip)
    } else if bytes.get(8) == Some(&b'{') && st_header.is_some_and(|n| n + 8 <= bytes.len() as u64)
    {
        Some(WeightFormat::Safetensors)
    } else if bytes.first() == Some(&0x80) && bytes.get(1).is_some_and(|p| (2..=5).contains(p)) {
        Some(WeightFormat::PthLegacy)
    } else {
        None
    }
}

/// Reads weights and returns them under the canonical names. Names of the
/// fixture reference module (`seg.*`, `ft_head.*`, `domain_head.*`) are
/// mapped; a name that is neither is an error.
pub fn load(path: impl AsRef<Path>) -> Result<StateDict> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let dict = match sniff(&bytes) {
        Some(WeightFormat::Safetensors) => {
            crate::safetensors_io::parse(&bytes)
                .map_err(|source| Error::Safetensors {
                    path: path.display().to_string(),
                    source,
                })?
                .tensors
        }
        Some(WeightFormat::PthZip) | Some(WeightFormat::PthLegacy) => crate::pth::read(&bytes)
            .map_err(|source| Error::Pth {
                path: path.display().to_string(),
                source,
            })?,
        None => {
            return Err(Error::format(
                path,
                "neither safetensors nor a PyTorch .pth file",
            ));
        }
    };
    canonicalise(dict).map_err(|m| Error::format(path, m))
}

/// Maps reference-module names to canonical ones; canonical names pass.
pub fn canonicalise(dict: StateDict) -> std::result::Result<StateDict, String> {
    let reference = dict.keys().any(|k| {
        k.starts_with("seg.") || k.starts_with("ft_head.") || k.starts_with("domain_head.")
    });
    if !reference {
        return Ok(dict);
    }
    let mut out = StateDict::new();
    for (k, v) in dict {
        let c = from_reference_name(&k)
            .ok_or_else(|| format!("key {k} has no counterpart in the ViPER network"))?;
        out.insert(c, v);
    }
    Ok(out)
}

/// What loading an ImageNet encoder did.
#[derive(Debug)]
pub struct EncoderStart {
    /// tensors loaded into the encoder
    pub loaded: usize,
    /// the classifier's tensors (`last_linear.*`), which the network lacks
    pub dropped: Vec<String>,
}

/// Loads an ImageNet-trained SE-ResNeXt-50 encoder, as the authors start
/// every run: Cadene's `se_resnext50_32x4d-a260b3a4.pth` (or the same
/// tensors as safetensors), keys without prefix (an `encoder.` prefix is
/// also accepted). The classifier `last_linear.*` is dropped (and named in
/// the result); BatchNorm counters absent from the file start at 0; any
/// other missing, mis-shaped or unknown key is an error and nothing is
/// changed.
pub fn load_imagenet_encoder(path: impl AsRef<Path>, encoder: &dyn Module) -> Result<EncoderStart> {
    load_imagenet(
        path.as_ref(),
        encoder,
        "last_linear.",
        "an SE-ResNeXt-50 (32x4d) ImageNet encoder",
    )
}

/// Loads torchvision's ImageNet ResNet-18 (`resnet18-f37072fd.pth`, keys
/// `conv1.weight` … `fc.bias`, or the same tensors as safetensors) into
/// the VFTS backbone, as [`load_imagenet_encoder`]; the classifier
/// (`fc.*`) is dropped (VFTS has its own 512 → 6 layer).
pub fn load_imagenet_resnet18(
    path: impl AsRef<Path>,
    resnet: &crate::resnet::ResNet18,
) -> Result<EncoderStart> {
    load_imagenet(
        path.as_ref(),
        resnet,
        "fc.",
        "torchvision's ImageNet ResNet-18",
    )
}

/// A backbone from an ImageNet classifier's file: a leading `encoder.` is
/// stripped, the classifier's keys (`classifier` prefix) dropped.
fn load_imagenet(
    path: &Path,
    backbone: &dyn Module,
    classifier: &str,
    what: &str,
) -> Result<EncoderStart> {
    let file = load(path)?;
    let mut dict = StateDict::new();
    let mut dropped = Vec::new();
    for (k, v) in file {
        let k = k.strip_prefix("encoder.").map(str::to_string).unwrap_or(k);
        if k.starts_with(classifier) {
            dropped.push(k);
        } else {
            dict.insert(k, v);
        }
    }
    let mut counters = Vec::new();
    backbone.visit(&mut |n, t, kind| {
        if kind == Kind::Counter && !dict.contains_key(n) {
            counters.push((n.to_string(), Tensor::zeros(t.shape(), t.dtype())));
        }
    });
    let loaded = dict.len();
    dict.extend(counters);
    backbone
        .load_state_dict(&dict)
        .map_err(|e| Error::format(path, format!("not {what}: {e}")))?;
    Ok(EncoderStart { loaded, dropped })
}
