//! The ViPER network (`FPN_DANN_Logits`): SE-ResNeXt-50 encoder, FPN
//! decoder and segmentation head (9 pressure bins), F/T head on the deepest
//! map, domain head behind gradient reversal. Canonical parameter names are
//! those of the authors' checkpoint (`encoder.*`, `decoder.*`,
//! `segmentation_head.*`, `bottleneck_logits_model.*`,
//! `domain_classifier_model.*`); [`from_reference_name`] maps the names of
//! the PyTorch port the parity fixtures were made with one-to-one. The
//! architecture: docs/network.md.

use tensor::{DType, Rng, Tensor};

use crate::fpn::{FpnDecoder, SegHead};
use crate::heads::{FeatureHead, HeadNames};
use crate::module::{Ctx, Kind, Module, visit_child};
use crate::senet::Encoder;

pub const NUM_BINS: usize = 9;

pub struct Viper {
    pub encoder: Encoder,
    pub decoder: FpnDecoder,
    pub segmentation_head: SegHead,
    pub ft_head: FeatureHead,
    pub domain_head: FeatureHead,
}

/// What the F/T and domain heads produce (a weakly labelled batch's
/// terms need nothing else).
pub struct HeadsOutput {
    /// `N x 6`, as `ViperOutput::ft`
    pub ft: Tensor,
    /// `N x 2`, as `ViperOutput::dom`
    pub dom: Tensor,
}

/// Everything one forward pass produces.
pub struct ViperOutput {
    /// `N x 9 x H x W` logits over the pressure bins
    pub seg: Tensor,
    /// `N x 6`: Fx, Fy, Fz (N), Tx, Ty, Tz (N·m)
    pub ft: Tensor,
    /// `N x 2`: class 0 = fully labelled domain, 1 = weakly labelled
    pub dom: Tensor,
    /// the encoder maps f1..f5 (strides 2, 4, 8, 16, 32)
    pub feats: Vec<Tensor>,
    pub decoder_out: Tensor,
}

impl Viper {
    /// A freshly initialised network (the reference's initialisation, §1.9;
    /// the encoder gets PyTorch's default init where the authors start from
    /// ImageNet weights).
    pub fn new(dt: DType, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let encoder = Encoder::new(dt, &mut rng);
        let decoder = FpnDecoder::new(dt, &mut rng);
        let segmentation_head = SegHead::new(128, NUM_BINS, dt, &mut rng);
        let ft_head = FeatureHead::new(2048, 512, 6, HeadNames::Regression, dt, &mut rng);
        let domain_head = FeatureHead::new(2048, 512, 2, HeadNames::Sequential, dt, &mut rng);
        Viper {
            encoder,
            decoder,
            segmentation_head,
            ft_head,
            domain_head,
        }
    }

    /// Runs the network; `alpha` scales the reversed gradient reaching the
    /// encoder from the domain head.
    pub fn forward(&self, x: &Tensor, alpha: f64, ctx: &mut Ctx) -> ViperOutput {
        self.forward_with(x, alpha, ctx, &|t| t)
    }

    /// `forward` with `deep` applied to the deepest encoder map before the
    /// decoder and the heads see it (a place to observe its gradient).
    pub fn forward_with(
        &self,
        x: &Tensor,
        alpha: f64,
        ctx: &mut Ctx,
        deep: &dyn Fn(Tensor) -> Tensor,
    ) -> ViperOutput {
        let mut feats = self.encoder.forward(x, ctx);
        feats[4] = deep(feats[4].clone());
        let decoder_out = self.decoder.forward(&feats, ctx);
        let seg = self.segmentation_head.forward(&decoder_out);
        let HeadsOutput { ft, dom } = self.heads(&feats[4], alpha, ctx);
        ViperOutput {
            seg,
            ft,
            dom,
            feats,
            decoder_out,
        }
    }

    /// `forward`'s F/T and domain outputs without the decoder and the
    /// segmentation head, for a batch whose pressure map nobody reads (a
    /// weakly labelled one): the same values, and `ctx` left as `forward`
    /// leaves it (the decoder's dropout draws are made and dropped; it has
    /// no other state). The reference computes the decoder for these
    /// batches and discards it.
    pub fn forward_heads(&self, x: &Tensor, alpha: f64, ctx: &mut Ctx) -> HeadsOutput {
        let feats = self.encoder.forward(x, ctx);
        self.decoder.skip(x.dim(0), ctx);
        self.heads(&feats[4], alpha, ctx)
    }

    /// The F/T and domain heads on the deepest encoder map.
    fn heads(&self, deep: &Tensor, alpha: f64, ctx: &mut Ctx) -> HeadsOutput {
        let ft = self.ft_head.forward(deep, ctx);
        let dom = self.domain_head.forward(&deep.grad_reverse(alpha), ctx);
        HeadsOutput { ft, dom }
    }

    /// Folds every BatchNorm into the convolution or linear layer before it
    /// (exact in eval mode): fewer passes over memory at inference. The
    /// model is inference-only afterwards.
    pub fn fold_batchnorm(&mut self) {
        let e = &mut self.encoder;
        e.bn1.fold_into(&mut e.conv1.weight, &mut e.conv1.bias);
        for layer in e.layers.iter_mut() {
            for b in layer.iter_mut() {
                b.bn1.fold_into(&mut b.conv1.weight, &mut b.conv1.bias);
                b.bn2.fold_into(&mut b.conv2.weight, &mut b.conv2.bias);
                b.bn3.fold_into(&mut b.conv3.weight, &mut b.conv3.bias);
                if let Some((c, bn)) = &mut b.downsample {
                    bn.fold_into(&mut c.weight, &mut c.bias);
                }
            }
        }
        for h in [&mut self.ft_head, &mut self.domain_head] {
            h.bn.fold_into(&mut h.conv.weight, &mut h.conv.bias);
            h.bn1.fold_into(&mut h.fc1.weight, &mut h.fc1.bias);
        }
    }

    /// Whether the heads end with torchvision MLP's output Dropout (the
    /// authors' model: yes; the fixture reference module: no).
    pub fn set_trailing_dropout(&mut self, on: bool) {
        self.ft_head.trailing_dropout = on;
        self.domain_head.trailing_dropout = on;
    }
}

impl ViperOutput {
    /// The heads' outputs (shared, not copied).
    pub fn heads(&self) -> HeadsOutput {
        HeadsOutput {
            ft: self.ft.clone(),
            dom: self.dom.clone(),
        }
    }
}

impl Module for Viper {
    fn visit(&self, f: &mut dyn FnMut(&str, &Tensor, Kind)) {
        visit_child("encoder", &self.encoder, f);
        visit_child("decoder", &self.decoder, f);
        visit_child("segmentation_head", &self.segmentation_head, f);
        visit_child("bottleneck_logits_model", &self.ft_head, f);
        visit_child("domain_classifier_model", &self.domain_head, f);
    }
}

/// The gradient-reversal weight of the reference at a training progress
/// `p = epoch / epochs`: `2 / (1 + exp(-10 p)) - 1`.
pub fn grl_alpha(p: f64) -> f64 {
    2.0 / (1.0 + (-10.0 * p).exp()) - 1.0
}

const HEAD_MAP: [(&str, &str, &str); 5] = [
    // reference module, F/T head name, domain head name
    ("conv", "conv1", "0"),
    ("bn", "batch_norm1", "1"),
    ("fc1", "mlp.0", "5.0"),
    ("bn1", "mlp.1", "5.1"),
    ("fc2", "mlp.4", "5.4"),
];

/// A name of `torch-reference/viper_model.py` (`seg.encoder.*`, `ft_head.*`,
/// `domain_head.*`) as the canonical name, or `None` if it has no counterpart.
pub fn from_reference_name(name: &str) -> Option<String> {
    if let Some(rest) = name.strip_prefix("seg.") {
        return ["encoder.", "decoder.", "segmentation_head."]
            .iter()
            .any(|p| rest.starts_with(p))
            .then(|| rest.to_string());
    }
    for (prefix, canon, col) in [
        ("ft_head.", "bottleneck_logits_model.", 1),
        ("domain_head.", "domain_classifier_model.", 2),
    ] {
        if let Some(rest) = name.strip_prefix(prefix) {
            let (module, leaf) = rest.split_once('.')?;
            let m = HEAD_MAP.iter().find(|r| r.0 == module)?;
            let mapped = if col == 1 { m.1 } else { m.2 };
            return Some(format!("{canon}{mapped}.{leaf}"));
        }
    }
    None
}

/// The inverse of [`from_reference_name`].
pub fn to_reference_name(name: &str) -> Option<String> {
    for p in ["encoder.", "decoder.", "segmentation_head."] {
        if name.starts_with(p) {
            return Some(format!("seg.{name}"));
        }
    }
    for (canon, prefix, col) in [
        ("bottleneck_logits_model.", "ft_head.", 1),
        ("domain_classifier_model.", "domain_head.", 2),
    ] {
        if let Some(rest) = name.strip_prefix(canon) {
            let m = HEAD_MAP.iter().find(|r| {
                let mapped = if col == 1 { r.1 } else { r.2 };
                rest.strip_prefix(mapped)
                    .is_some_and(|l| l.starts_with('.'))
            })?;
            let mapped = if col == 1 { m.1 } else { m.2 };
            return Some(format!("{prefix}{}{}", m.0, &rest[mapped.len()..]));
        }
    }
    None
}
