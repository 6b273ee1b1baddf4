//! The networks a run can train and evaluate: ViPER (and the VPEC baseline,
//! which is the same network trained on pressure alone), and the VFTS
//! baseline (ResNet-18 to F/T). What differs between them for training and
//! evaluation is here; the loop, checkpoints and metrics are shared.

use nn::loss::{LossWeights, full_terms, weak_terms, weighted_ft_mse};
use nn::resnet::Vfts;
use nn::{Ctx, Kind, Module, Viper};
use serde::{Deserialize, Serialize};
use tensor::{DType, Tensor, no_grad};

use crate::data::{Batch, Framing};

/// The arithmetic of the products (config key `precision`, `--precision`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// float32 throughout
    #[default]
    F32,
    /// convolutions and matrix products (and their gradients) on bf16
    /// operands with float32 sums; everything else, the weights and the
    /// optimiser in float32 (`tensor::autocast`)
    Bf16,
}

impl Precision {
    /// Runs `f` with the products in this precision. A training step calls
    /// it per forward pass: the bf16 weight copies live as long as the call.
    pub fn run<R>(self, f: impl FnOnce() -> R) -> R {
        match self {
            Precision::F32 => f(),
            Precision::Bf16 => tensor::autocast::with_bf16_autocast(f),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// Which network (config key `network`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetworkKind {
    /// FPN on SE-ResNeXt-50 with F/T and domain heads (ViPER, VPEC)
    #[default]
    Viper,
    /// ResNet-18 → dropout → linear 6 on a bottom-centre crop (VFTS)
    Vfts,
}

impl NetworkKind {
    pub fn name(self) -> &'static str {
        match self {
            NetworkKind::Viper => "viper",
            NetworkKind::Vfts => "vfts",
        }
    }

    /// For people: "ViPER", "VFTS".
    pub fn title(self) -> &'static str {
        match self {
            NetworkKind::Viper => "ViPER",
            NetworkKind::Vfts => "VFTS",
        }
    }

    /// How a frame becomes this network's input.
    pub fn framing(self) -> Framing {
        match self {
            NetworkKind::Viper => Framing::Square,
            NetworkKind::Vfts => Framing::VftsCrop,
        }
    }

    /// The kind whose tensor names `keys` are (VFTS has `resnet.*`).
    pub fn of_keys<'a>(mut keys: impl Iterator<Item = &'a String>) -> NetworkKind {
        if keys.any(|k| k.starts_with("resnet.")) {
            NetworkKind::Vfts
        } else {
            NetworkKind::Viper
        }
    }
}

// one per process, made once: the size difference of the variants costs nothing
#[allow(clippy::large_enum_variant)]
pub enum Network {
    Viper(Viper),
    Vfts(Vfts),
}

/// An evaluation's outputs: pressure logits (`N x 9 x S x S`) where the
/// network estimates pressure, and F/T (`N x 6`).
pub struct Prediction {
    pub seg: Option<Tensor>,
    pub ft: Tensor,
}

impl Network {
    /// A freshly initialised network (seeded).
    pub fn new(kind: NetworkKind, dt: DType, seed: u64) -> Network {
        match kind {
            NetworkKind::Viper => Network::Viper(Viper::new(dt, seed)),
            NetworkKind::Vfts => Network::Vfts(Vfts::new(dt, seed)),
        }
    }

    pub fn kind(&self) -> NetworkKind {
        match self {
            Network::Viper(_) => NetworkKind::Viper,
            Network::Vfts(_) => NetworkKind::Vfts,
        }
    }

    /// Eval mode, no gradients.
    pub fn predict(&self, images: &Tensor) -> Prediction {
        no_grad(|| match self {
            Network::Viper(m) => {
                let out = m.forward(images, 0.0, &mut Ctx::eval());
                Prediction {
                    seg: Some(out.seg),
                    ft: out.ft,
                }
            }
            Network::Vfts(m) => Prediction {
                seg: None,
                ft: m.forward(images, &mut Ctx::eval()),
            },
        })
    }

    /// A fully labelled batch's weighted terms: pressure, F/T, domain.
    /// VFTS has only the F/T term (weighted by `weak_source`).
    pub fn full_terms(&self, b: &Batch, alpha: f64, w: &LossWeights, ctx: &mut Ctx) -> [Tensor; 3] {
        match self {
            Network::Viper(m) => full_terms(&m.forward(&b.images, alpha, ctx), &b.bins, &b.ft, w),
            Network::Vfts(m) => {
                let ft = ft_term(m, b, w.weak_source, w.torque_ratio, ctx);
                let dt = ft.dtype();
                let z = || Tensor::scalar(0.0, dt);
                [z(), ft, z()]
            }
        }
    }

    /// A weakly labelled batch's weighted terms: F/T, domain.
    pub fn weak_terms(&self, b: &Batch, alpha: f64, w: &LossWeights, ctx: &mut Ctx) -> [Tensor; 2] {
        match self {
            Network::Viper(m) => weak_terms(&m.forward_heads(&b.images, alpha, ctx), &b.ft, w),
            Network::Vfts(m) => {
                let ft = ft_term(m, b, w.weak_target, w.torque_ratio, ctx);
                let z = Tensor::scalar(0.0, ft.dtype());
                [ft, z]
            }
        }
    }
}

/// VFTS's loss, MSE(F) + ratio · MSE(T), times `weight` (0: no graph).
fn ft_term(m: &Vfts, b: &Batch, weight: f64, ratio: f64, ctx: &mut Ctx) -> Tensor {
    if weight == 0.0 {
        return Tensor::scalar(0.0, b.images.dtype());
    }
    weighted_ft_mse(&m.forward(&b.images, ctx), &b.ft, ratio).mul_scalar(weight)
}

impl Module for Network {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        match self {
            Network::Viper(m) => m.visit(f),
            Network::Vfts(m) => m.visit(f),
        }
    }
}
