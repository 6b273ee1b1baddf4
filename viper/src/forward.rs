//! `viper forward`: weights + an input tensor file in, the network's
//! outputs out, in eval mode. The outside check of PyTorch parity.

use std::path::Path;

use anyhow::{Context, Result, bail};
use nn::safetensors_io::{self, StoreAs};
use nn::{Ctx, ModuleExt, Viper};

use crate::network::{Network, NetworkKind};
use tensor::{DType, no_grad};

/// Loads `weights` into a ViPER network in `dt`: a safetensors state
/// dict, one of our training checkpoints (`model.*` tensors), or a PyTorch
/// `.pth` (state dict or whole module), in either naming. Returns the
/// image size the weights were trained at when the file records it.
pub fn load_model(weights: &Path, dt: DType) -> Result<(Viper, Option<usize>)> {
    match load_network(weights, dt)? {
        (Network::Viper(m), info) => Ok((m, info.image_size)),
        (Network::Vfts(_), _) => bail!(
            "{}: weights of the VFTS baseline (F/T only); this command runs the ViPER network \
             (`viper eval` scores VFTS)",
            weights.display()
        ),
    }
}

/// What a run's weights file says of itself (its metadata; a file without
/// says nothing, and every output of its network counts as trained).
#[derive(Clone, Copy, Debug)]
pub struct WeightsInfo {
    /// the image size it was trained at
    pub image_size: Option<usize>,
    /// whether its pressure output was trained (not VPEC's F/T head, say)
    pub pressure: bool,
    pub ft: bool,
}

/// The metadata key of [`WeightsInfo`]'s trained outputs.
pub const TRAINED_OUTPUTS: &str = "trained_outputs";

/// Loads `weights` (any of [`load_model`]'s formats) into the network they
/// are for (ViPER or VFTS, told by their tensor names).
pub fn load_network(weights: &Path, dt: DType) -> Result<(Network, WeightsInfo)> {
    let (dict, meta) = read_weights(weights)?;
    let size = meta.get("image_size").and_then(|v| v.parse().ok());
    let outputs = meta
        .get(TRAINED_OUTPUTS)
        .map(|v| v.split(',').map(str::to_string).collect::<Vec<_>>());
    let trained = |o: &str| outputs.as_ref().is_none_or(|v| v.iter().any(|x| x == o));
    let mut net = Network::new(NetworkKind::of_keys(dict.keys()), dt, 0);
    if let Network::Viper(m) = &mut net {
        // dropout is off in eval mode either way; the authors' heads have it
        m.set_trailing_dropout(true);
    }
    fit(&net, &dict, weights)?;
    let info = WeightsInfo {
        image_size: size,
        pressure: net.kind() == NetworkKind::Viper && trained("pressure"),
        ft: trained("ft"),
    };
    Ok((net, info))
}

/// Loads whole-network `weights` (any of [`load_model`]'s formats) into
/// `model`, strictly; returns the image size the file records, if any.
pub fn load_weights_into(model: &Network, weights: &Path) -> Result<()> {
    let (dict, _) = read_weights(weights)?;
    fit(model, &dict, weights)
}

fn fit(model: &Network, dict: &nn::StateDict, weights: &Path) -> Result<()> {
    model.load_state_dict(dict).with_context(|| {
        format!(
            "{}: weights do not fit the {} network",
            weights.display(),
            model.kind().title()
        )
    })
}

/// A weights file's tensors (a checkpoint's `model.*` prefix taken off)
/// and its metadata (safetensors only).
fn read_weights(
    weights: &Path,
) -> Result<(nn::StateDict, std::collections::HashMap<String, String>)> {
    let mut dict = nn::weights::load(weights)?;
    let mut meta = std::collections::HashMap::new();
    let mut head = [0u8; 16];
    let n = std::fs::File::open(weights)
        .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
        .unwrap_or(0);
    // safetensors: an 8-byte header length, then the JSON header
    if n > 8 && head[8] == b'{' {
        let f = safetensors_io::read(weights)?;
        meta = f.metadata;
        if dict.keys().any(|k| k.starts_with("model.")) {
            dict = dict
                .into_iter()
                .filter_map(|(k, v)| k.strip_prefix("model.").map(|r| (r.to_string(), v)))
                .collect();
        }
    }
    Ok((dict, meta))
}

/// Reads float32 `input` (N x 3 x H x W, H and W multiples of 32), runs the
/// network, writes float32 `seg_logits`, `ft` and `dom`.
pub fn run(weights: &Path, input: &Path, output: &Path, dt: DType) -> Result<()> {
    let f = safetensors_io::read(input)?;
    let Some(x) = f.tensors.get("input") else {
        bail!(
            "{}: no tensor named `input` (found: {:?})",
            input.display(),
            f.tensors.keys().collect::<Vec<_>>()
        );
    };
    let s = x.shape();
    if s.len() != 4
        || s[1] != 3
        || s[2] == 0
        || s[3] == 0
        || !s[2].is_multiple_of(32)
        || !s[3].is_multiple_of(32)
    {
        bail!(
            "{}: `input` has shape {s:?}; expected N x 3 x H x W with H and W positive multiples of 32",
            input.display()
        );
    }
    let (model, _) = load_model(weights, dt)?;
    let out = no_grad(|| model.forward(&x.to_dtype(dt), 1.0, &mut Ctx::eval()));
    let tensors = vec![
        (
            "seg_logits".to_string(),
            out.seg.to_dtype(DType::F32),
            StoreAs::Native,
        ),
        (
            "ft".to_string(),
            out.ft.to_dtype(DType::F32),
            StoreAs::Native,
        ),
        (
            "dom".to_string(),
            out.dom.to_dtype(DType::F32),
            StoreAs::Native,
        ),
    ];
    safetensors_io::write_atomic(output, &safetensors_io::serialize(&tensors, None)?)?;
    Ok(())
}
