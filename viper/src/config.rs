//! The training configuration (TOML). Keys are the lower-cased keys of the
//! reference's `config/ViPER_final_model.yml` and default to its values;
//! folder keys are relative to `data_root`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

pub use crate::data::PadPose;
use crate::imageops::Jitter;
pub use crate::network::{NetworkKind, Precision};

/// The loss ablations of the paper's Table II.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Ablation {
    /// the final model: pressure + F/T (both batches) + domain losses
    Both,
    /// pressure + domain loss (`werp_final_ablation_pressure_dann`)
    DomainOnly,
    /// pressure + F/T loss (`werp_final_ablation_pressure_weak`)
    FtOnly,
    /// pressure loss on fully labelled data only (VPEC-like; no weak batch)
    Neither,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// folder the data folders are relative to
    pub data_root: PathBuf,
    pub train_folder: Vec<PathBuf>,
    pub weak_train_folder: Vec<PathBuf>,
    pub test_folder: Vec<PathBuf>,
    pub weak_test_folder: Vec<PathBuf>,
    /// `calibration_data.npz` of the camera (relative to `data_root`)
    pub camera_calibration: PathBuf,
    /// drop unreadable samples (counted and reported) instead of stopping
    pub skip_bad_samples: bool,
    /// pressure labels from the saved homography (`saved`) or the board
    /// re-detected per image as the reference's loader (`redetect`, needs
    /// the `opencv` feature)
    pub pad_pose: PadPose,
    /// start the encoder from ImageNet weights, as the authors always do:
    /// Cadene's `se_resnext50_32x4d-a260b3a4.pth` (or the same tensors as
    /// safetensors); a relative path is taken from the working directory
    pub encoder_weights: Option<PathBuf>,
    /// start the whole network from a ViPER run folder (its final weights,
    /// else its newest checkpoint) or weights file: fine-tuning
    pub init_from: Option<PathBuf>,

    /// `viper` (ViPER; also the VPEC baseline with `soft_cross_entropy =
    /// false` and `ablation = "neither"`) or `vfts` (the VFTS baseline:
    /// ResNet-18 on a bottom-centre crop, F/T only; `image_size` is then its
    /// crop, 224 in the paper)
    pub network: NetworkKind,
    /// `f32`, or `bf16`: convolutions and matrix products on bf16 operands
    /// with float32 sums (weights, optimiser, norms and losses in float32)
    pub precision: Precision,
    pub image_size: usize,
    /// samples per step (fully and weakly labelled batches alike), over
    /// all ranks of a data-parallel run
    pub batch_size: usize,
    /// gradient accumulation: each rank's share of a step in this many
    /// forward/backward passes, one optimiser update (less memory; BatchNorm
    /// statistics per pass, as PyTorch's per device)
    pub accumulate: usize,
    /// a data-parallel run stops when a rank waits this long for the others
    pub rank_timeout_s: f64,
    pub num_epochs: usize,
    /// epoch length in fully labelled samples
    pub train_iters_per_epoch: usize,
    pub learning_rate_initial: f64,
    pub lr_milestones: Vec<usize>,
    pub lr_gamma: f64,

    pub ablation: Ablation,
    pub lambda_pressure: f64,
    pub lambda_domain: f64,
    pub lambda_weak_source: f64,
    pub lambda_weak_target: f64,
    /// torque weight of the F/T MSE
    pub loss_ratio: f64,
    /// the structure-aware soft targets (ViPER); `false`: standard
    /// cross-entropy on the bin indices (VPEC)
    pub soft_cross_entropy: bool,
    pub soft_cross_entropy_omega: f64,
    pub force_classification_nonzero_weight: f64,
    /// the heads' trailing dropout of torchvision's MLP (the authors' model)
    pub trailing_dropout: bool,
    /// smp FPN's `decoder_dropout` (Dropout2d before the segmentation head)
    pub decoder_dropout: f64,

    /// `["jitter"]` or `[]`
    pub transform: Vec<String>,
    pub jitter: Jitter,

    /// validate after every epoch (the reference's default; `--skip_val` off)
    pub validate: bool,
    /// cap on validation images per set (all when absent)
    pub val_samples: Option<usize>,
    /// epoch checkpoints to keep (0: all, as the reference); each holds the
    /// weights and Adam's moments (~460 MB)
    pub keep_checkpoints: usize,
    pub seed: u64,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            data_root: PathBuf::from("data"),
            train_folder: vec!["train/solid".into(), "train/plain_sensel".into()],
            weak_train_folder: vec!["weak_train".into()],
            test_folder: vec!["final_test_DONT_TOUCH".into()],
            weak_test_folder: vec!["final_weak_test_DONT_TOUCH".into()],
            camera_calibration: "calibration_data.npz".into(),
            skip_bad_samples: false,
            pad_pose: PadPose::Saved,
            encoder_weights: None,
            init_from: None,
            network: NetworkKind::Viper,
            precision: Precision::F32,
            image_size: 448,
            batch_size: 14,
            accumulate: 1,
            rank_timeout_s: crate::dist::DEFAULT_TIMEOUT.as_secs_f64(),
            num_epochs: 30,
            train_iters_per_epoch: 10000,
            learning_rate_initial: 1e-3,
            lr_milestones: vec![15],
            lr_gamma: 0.1,
            ablation: Ablation::Both,
            lambda_pressure: 1.0,
            lambda_domain: 0.001,
            lambda_weak_source: 0.005,
            lambda_weak_target: 0.005,
            loss_ratio: 5.6,
            soft_cross_entropy: true,
            soft_cross_entropy_omega: 1.0,
            force_classification_nonzero_weight: 1.0,
            trailing_dropout: true,
            decoder_dropout: 0.2,
            transform: vec!["jitter".into()],
            jitter: Jitter::reference(),
            validate: true,
            val_samples: None,
            keep_checkpoints: 0,
            seed: 0,
        }
    }
}

impl Config {
    pub fn from_file(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the config", path.display()))?;
        Self::from_toml(&text).with_context(|| format!("{}", path.display()))
    }

    /// A config from TOML text, checked.
    pub fn from_toml(text: &str) -> Result<Config> {
        let c: Config = toml::from_str(text)
            .map_err(|e| anyhow::anyhow!("{}", clip_lines(&e.to_string())))
            .context("bad config")?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config serialises")
    }

    /// Checks values a run would otherwise fail on late.
    pub fn validate(&self) -> Result<()> {
        if self.image_size == 0 || !self.image_size.is_multiple_of(32) {
            bail!(
                "image_size = {}: expected a positive multiple of 32",
                self.image_size
            );
        }
        if self.batch_size < 2 {
            bail!(
                "batch_size = {}: expected at least 2 (BatchNorm needs a batch)",
                self.batch_size
            );
        }
        if self.accumulate == 0 {
            bail!("accumulate = 0: expected at least 1 (passes per step)");
        }
        crate::dist::check_batch_split(self.batch_size, 1, self.accumulate)?;
        if self.num_epochs == 0 || self.train_iters_per_epoch == 0 {
            bail!("num_epochs and train_iters_per_epoch must be positive");
        }
        for t in &self.transform {
            if t != "jitter" {
                bail!("transform {t:?}: only \"jitter\" is supported");
            }
        }
        if !(0.0..1.0).contains(&self.decoder_dropout) {
            bail!(
                "decoder_dropout = {}: expected a probability in [0, 1)",
                self.decoder_dropout
            );
        }
        if self.train_folder.is_empty() {
            bail!("train_folder is empty");
        }
        if !self.soft_cross_entropy && self.force_classification_nonzero_weight != 1.0 {
            bail!(
                "force_classification_nonzero_weight = {} needs soft_cross_entropy = true \
                 (the standard cross-entropy here has class weights 1, as VPEC's)",
                self.force_classification_nonzero_weight
            );
        }
        if self.encoder_weights.is_some() && self.init_from.is_some() {
            bail!("encoder_weights and init_from both set: a run starts from one of them");
        }
        self.check_numbers()?;
        self.pad_pose.check()?;
        Ok(())
    }

    /// Rates, weights and factors: a negative or non-finite one trains
    /// into garbage without failing.
    fn check_numbers(&self) -> Result<()> {
        let positive = [
            ("learning_rate_initial", self.learning_rate_initial),
            ("lr_gamma", self.lr_gamma),
            ("rank_timeout_s", self.rank_timeout_s),
            (
                "force_classification_nonzero_weight",
                self.force_classification_nonzero_weight,
            ),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                bail!("{name} = {v}: expected a positive number");
            }
        }
        let j = &self.jitter;
        let non_negative = [
            ("lambda_pressure", self.lambda_pressure),
            ("lambda_domain", self.lambda_domain),
            ("lambda_weak_source", self.lambda_weak_source),
            ("lambda_weak_target", self.lambda_weak_target),
            ("loss_ratio", self.loss_ratio),
            ("soft_cross_entropy_omega", self.soft_cross_entropy_omega),
            ("jitter.brightness", j.brightness),
            ("jitter.contrast", j.contrast),
            ("jitter.saturation", j.saturation),
            ("jitter.hue", j.hue),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                bail!("{name} = {v}: expected a number >= 0");
            }
        }
        if j.hue > 0.5 {
            bail!("jitter.hue = {}: expected at most 0.5", j.hue);
        }
        if self.val_samples == Some(0) {
            bail!(
                "val_samples = 0: expected at least 1 (leave it out to validate on the whole set)"
            );
        }
        if !self.lr_milestones.windows(2).all(|w| w[0] < w[1]) {
            bail!(
                "lr_milestones = {:?}: expected increasing epochs",
                self.lr_milestones
            );
        }
        Ok(())
    }

    /// The loss weights with the ablation applied.
    pub fn loss_weights(&self) -> nn::loss::LossWeights {
        let (mut d, mut ws, mut wt) = (
            self.lambda_domain,
            self.lambda_weak_source,
            self.lambda_weak_target,
        );
        match self.ablation {
            Ablation::Both => {}
            Ablation::DomainOnly => (ws, wt) = (0.0, 0.0),
            Ablation::FtOnly => d = 0.0,
            Ablation::Neither => (d, ws, wt) = (0.0, 0.0, 0.0),
        }
        let nz = self.force_classification_nonzero_weight;
        nn::loss::LossWeights {
            pressure: self.lambda_pressure,
            domain: d,
            weak_source: ws,
            weak_target: wt,
            torque_ratio: self.loss_ratio,
            omega: self.soft_cross_entropy_omega,
            class_weights: (nz != 1.0)
                .then(|| (0..9).map(|c| if c == 0 { 1.0 } else { nz }).collect()),
            soft_targets: self.soft_cross_entropy,
        }
    }

    /// Whether weak batches are drawn at all.
    pub fn uses_weak_data(&self) -> bool {
        self.ablation != Ablation::Neither
    }

    pub fn jitter(&self) -> Option<Jitter> {
        self.transform
            .iter()
            .any(|t| t == "jitter")
            .then_some(self.jitter)
    }

    pub fn resolve(&self, p: &Path) -> PathBuf {
        self.data_root.join(p)
    }
    pub fn resolve_all(&self, ps: &[PathBuf]) -> Vec<PathBuf> {
        ps.iter().map(|p| self.resolve(p)).collect()
    }

    /// Folders of the synthetic data: `train/solid` only (the reference's
    /// `train/plain_sensel` is not generated).
    pub fn for_synthetic(root: &Path) -> Config {
        Config {
            data_root: root.to_path_buf(),
            train_folder: vec![crate::synth::LAB_TRAIN.into()],
            ..Config::default()
        }
    }
}

/// A parser's message with each line cut to 200 characters: it quotes
/// the offending line of the file, which may be any length.
fn clip_lines(msg: &str) -> String {
    msg.lines()
        .map(|l| {
            if l.chars().count() > 200 {
                format!("{}...", l.chars().take(200).collect::<String>())
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_huge_line_is_not_quoted_whole() {
        let text = format!("data_root = \"{}", "a".repeat(1 << 20));
        let e = format!("{:#}", Config::from_toml(&text).unwrap_err());
        assert!(
            e.len() < 2000 && e.contains("column"),
            "{}",
            &e[..200.min(e.len())]
        );
    }

    /// Each bad number is refused with its key and value named.
    #[test]
    fn numbers_that_would_train_into_garbage_are_refused() {
        let good = Config::for_synthetic(Path::new("/data"));
        good.validate().unwrap();
        type Spoil = fn(&mut Config);
        let cases: [(&str, Spoil); 8] = [
            ("learning_rate_initial = -0.001", |c| {
                c.learning_rate_initial = -1e-3
            }),
            ("learning_rate_initial = NaN", |c| {
                c.learning_rate_initial = f64::NAN
            }),
            ("lr_gamma = 0", |c| c.lr_gamma = 0.0),
            ("lambda_domain = -1", |c| c.lambda_domain = -1.0),
            ("loss_ratio = inf", |c| c.loss_ratio = f64::INFINITY),
            ("jitter.hue = 0.7", |c| c.jitter.hue = 0.7),
            ("val_samples = 0", |c| c.val_samples = Some(0)),
            ("lr_milestones = [10, 5]", |c| c.lr_milestones = vec![10, 5]),
        ];
        for (want, spoil) in cases {
            let mut c = good.clone();
            spoil(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.starts_with(want), "{want}: {e}");
            // and through the TOML a user writes
            let e = Config::from_toml(&c.to_toml()).map(drop);
            if !want.contains("NaN") && !want.contains("inf") {
                assert!(format!("{:#}", e.unwrap_err()).contains(want), "{want}");
            }
        }
    }
}
