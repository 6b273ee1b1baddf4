//! The reference's loss terms (docs/training.md): structure-aware soft cross-entropy
//! on the pressure bins, weighted F/T MSE, domain cross-entropy, and the
//! full ViPER objective over one full and one weak batch.

use tensor::Tensor;

/// `SoftCrossEntropy` of the reference: target `exp(-|c - g| / omega)` per
/// pixel, NOT normalised, class weights `w_c`, mean over the N*H*W pixels
/// (the weights do not enter the denominator). `bins` holds the
/// ground-truth bin of every `[N, H, W]` pixel, row-major.
pub fn soft_cross_entropy(
    logits: &Tensor,
    bins: &[usize],
    omega: f64,
    class_weights: Option<&[f64]>,
) -> Tensor {
    assert_eq!(
        logits.rank(),
        4,
        "soft_cross_entropy: logits must be N x C x H x W, got {:?}",
        logits.shape()
    );
    let (n, c, h, w) = (logits.dim(0), logits.dim(1), logits.dim(2), logits.dim(3));
    assert_eq!(
        bins.len(),
        n * h * w,
        "soft_cross_entropy: {} bins for logits {:?}",
        bins.len(),
        logits.shape()
    );
    if let Some(cw) = class_weights {
        assert_eq!(
            cw.len(),
            c,
            "soft_cross_entropy: {} class weights for {c} classes",
            cw.len()
        );
    }
    let plane = h * w;
    let mut t = vec![0f64; n * c * plane];
    for (pos, &g) in bins.iter().enumerate() {
        assert!(
            g < c,
            "soft_cross_entropy: bin {g} out of range for {c} classes"
        );
        let (ni, p) = (pos / plane, pos % plane);
        for ci in 0..c {
            let wc = class_weights.map_or(1.0, |cw| cw[ci]);
            t[(ni * c + ci) * plane + p] = wc * (-((ci as f64 - g as f64).abs()) / omega).exp();
        }
    }
    logits.cross_entropy_soft(&Tensor::from_f64s(&t, logits.shape(), logits.dtype()))
}

/// `nn.CrossEntropyLoss()` on class-index targets per pixel (class weights
/// 1, mean over the N*H*W pixels): the soft form with one-hot targets, so
/// it shares that op's proven gradient.
pub fn pixel_cross_entropy(logits: &Tensor, bins: &[usize]) -> Tensor {
    assert_eq!(
        logits.rank(),
        4,
        "pixel_cross_entropy: logits must be N x C x H x W, got {:?}",
        logits.shape()
    );
    let (n, c, h, w) = (logits.dim(0), logits.dim(1), logits.dim(2), logits.dim(3));
    assert_eq!(
        bins.len(),
        n * h * w,
        "pixel_cross_entropy: {} bins for logits {:?}",
        bins.len(),
        logits.shape()
    );
    let plane = h * w;
    let mut t = vec![0f64; n * c * plane];
    for (pos, &g) in bins.iter().enumerate() {
        assert!(
            g < c,
            "pixel_cross_entropy: bin {g} out of range for {c} classes"
        );
        t[((pos / plane) * c + g) * plane + pos % plane] = 1.0;
    }
    logits.cross_entropy_soft(&Tensor::from_f64s(&t, logits.shape(), logits.dtype()))
}

/// `WeightedMSE`: `MSE(force) + torque_weight * MSE(torque)` over `[N, 6]`
/// (means over the batch and the 3 components).
pub fn weighted_ft_mse(pred: &Tensor, target: &Tensor, torque_weight: f64) -> Tensor {
    assert_eq!(
        pred.shape(),
        target.shape(),
        "weighted_ft_mse: prediction {:?} vs target {:?}",
        pred.shape(),
        target.shape()
    );
    assert!(
        pred.rank() == 2 && pred.dim(1) == 6,
        "weighted_ft_mse: expected N x 6, got {:?}",
        pred.shape()
    );
    let f = pred.narrow(1, 0, 3).mse_loss(&target.narrow(1, 0, 3));
    let t = pred.narrow(1, 3, 3).mse_loss(&target.narrow(1, 3, 3));
    f.add(&t.mul_scalar(torque_weight))
}

/// Cross-entropy of the domain logits `[N, 2]` against one label for the whole batch.
pub fn domain_cross_entropy(logits: &Tensor, label: usize) -> Tensor {
    let labels = vec![label; logits.dim(0)];
    logits.cross_entropy(&labels)
}

/// Weights of the objective (the final config's values by default).
#[derive(Clone, Debug)]
pub struct LossWeights {
    pub pressure: f64,
    pub domain: f64,
    pub weak_source: f64,
    pub weak_target: f64,
    pub torque_ratio: f64,
    pub omega: f64,
    pub class_weights: Option<Vec<f64>>,
    /// the structure-aware soft targets (ViPER), or standard cross-entropy
    /// on class indices (the VPEC baseline; `class_weights` unused)
    pub soft_targets: bool,
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            pressure: 1.0,
            domain: 0.001,
            weak_source: 0.005,
            weak_target: 0.005,
            torque_ratio: 5.6,
            omega: 1.0,
            class_weights: None,
            soft_targets: true,
        }
    }
}

/// The terms of one step's loss (each already weighted) and their sum.
pub struct LossTerms {
    pub total: Tensor,
    pub pressure: Tensor,
    pub ft_full: Tensor,
    pub ft_weak: Tensor,
    pub domain_full: Tensor,
    pub domain_weak: Tensor,
}

/// The reference objective (docs/training.md): pressure CE on the full batch, F/T
/// on both batches, domain CE on both (full = 0, weak = 1). A zero weight
/// drops its term from the graph (the ablations).
pub fn viper_objective(
    full: &crate::ViperOutput,
    weak: Option<&crate::HeadsOutput>,
    bins_full: &[usize],
    ft_full: &Tensor,
    ft_weak: Option<&Tensor>,
    w: &LossWeights,
) -> LossTerms {
    let [pressure, ftf, domain_full] = full_terms(full, bins_full, ft_full, w);
    let [ft_weak_t, domain_weak] = match (weak, ft_weak) {
        (Some(o), Some(t)) => weak_terms(o, t, w),
        _ => [0, 1].map(|_| zero(&full.ft)),
    };
    let total = pressure
        .add(&ftf)
        .add(&ft_weak_t)
        .add(&domain_full)
        .add(&domain_weak);
    LossTerms {
        total,
        pressure,
        ft_full: ftf,
        ft_weak: ft_weak_t,
        domain_full,
        domain_weak,
    }
}

fn zero(like: &Tensor) -> Tensor {
    Tensor::scalar(0.0, like.dtype())
}

/// `weight * f()`, or a constant zero (no graph) when the weight is zero.
fn weighted_term(like: &Tensor, weight: f64, f: impl FnOnce() -> Tensor) -> Tensor {
    if weight == 0.0 {
        zero(like)
    } else {
        f().mul_scalar(weight)
    }
}

/// The fully labelled batch's terms, weighted: pressure CE, F/T, domain
/// (label 0). Means over the batch, so a batch cut into pieces gives the
/// whole batch's terms as the pieces' terms weighted by their share.
pub fn full_terms(
    out: &crate::ViperOutput,
    bins: &[usize],
    ft: &Tensor,
    w: &LossWeights,
) -> [Tensor; 3] {
    [
        weighted_term(&out.ft, w.pressure, || {
            if w.soft_targets {
                soft_cross_entropy(&out.seg, bins, w.omega, w.class_weights.as_deref())
            } else {
                pixel_cross_entropy(&out.seg, bins)
            }
        }),
        weighted_term(&out.ft, w.weak_source, || {
            weighted_ft_mse(&out.ft, ft, w.torque_ratio)
        }),
        weighted_term(&out.ft, w.domain, || domain_cross_entropy(&out.dom, 0)),
    ]
}

/// The weakly labelled batch's terms, weighted: F/T, domain (label 1).
pub fn weak_terms(out: &crate::HeadsOutput, ft: &Tensor, w: &LossWeights) -> [Tensor; 2] {
    [
        weighted_term(&out.ft, w.weak_target, || {
            weighted_ft_mse(&out.ft, ft, w.torque_ratio)
        }),
        weighted_term(&out.ft, w.domain, || domain_cross_entropy(&out.dom, 1)),
    ]
}
