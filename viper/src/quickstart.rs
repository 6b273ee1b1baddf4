//! `viper quickstart`: the README's first command. Generates a small
//! synthetic data set, trains the full ViPER network at reduced resolution
//! for a few minutes, evaluates it on the held-out wild-domain test set
//! and writes the report (metrics beside the zero guesser, pictures).
//! With `baselines`, the paper's VPEC and VFTS are trained at the same
//! budget too and the report opens with their Table I beside ViPER's.

use std::path::{Path, PathBuf};

use anyhow::Result;
use indicatif::ProgressBar;

use crate::config::{Ablation, Config, NetworkKind};
use crate::eval::{EvalOptions, EvalSet};
use crate::synth::{self, SynthOptions};
use crate::train::{TrainOptions, train};

/// The knobs (defaults: about eight minutes on 2 cores).
#[derive(Clone, Debug)]
pub struct QuickOptions {
    pub out: PathBuf,
    pub image_size: usize,
    pub epochs: usize,
    pub samples_per_epoch: usize,
    pub batch_size: usize,
    /// below the reference's 1e-3, which suits its ImageNet-initialised
    /// encoder; from scratch 1e-3 stalls in the all-background solution
    pub learning_rate: f64,
    pub frames_per_recording: usize,
    pub recordings: [usize; 4],
    pub seed: u64,
    pub quiet: bool,
    /// also train VPEC and VFTS and compare them in the paper's Table I
    pub baselines: bool,
    /// of the products, in training and evaluation
    pub precision: crate::network::Precision,
}

impl QuickOptions {
    pub fn new(out: &Path) -> Self {
        QuickOptions {
            out: out.to_path_buf(),
            image_size: 64,
            epochs: 10,
            samples_per_epoch: 128,
            batch_size: 4,
            learning_rate: 3e-4,
            frames_per_recording: 40,
            recordings: [10, 10, 2, 4],
            seed: 0,
            quiet: false,
            baselines: false,
            precision: crate::network::Precision::F32,
        }
    }
}

/// Runs the whole job; returns the evaluated wild test set.
pub fn run(q: &QuickOptions) -> Result<EvalSet> {
    let data = q.out.join("data");
    let run_dir = q.out.join("run");
    // 2x the network size keeps the reference's downscaling step small
    let opts = SynthOptions {
        width: q.image_size * 2,
        height: q.image_size * 3 / 2,
        frames_per_recording: q.frames_per_recording,
        recordings: q.recordings,
        seed: q.seed,
    };
    if !q.quiet {
        eprintln!("1/3 synthetic data → {}", data.display());
    }
    if !data.join(synth::CALIBRATION).exists() {
        let bar = if q.quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(q.recordings.iter().sum::<usize>() as u64)
        };
        synth::generate(&data, &opts, &|| bar.inc(1))?;
        bar.finish_and_clear();
    }
    let cfg = Config {
        image_size: q.image_size,
        batch_size: q.batch_size,
        learning_rate_initial: q.learning_rate,
        num_epochs: q.epochs,
        train_iters_per_epoch: q.samples_per_epoch,
        // contacts start to appear after ~200 steps: no decay in so short a run
        lr_milestones: vec![],
        val_samples: Some(32),
        keep_checkpoints: 1,
        // short from-scratch runs: no channel dropout before the segmentation
        // head and no colour jitter, which the reference's 30 epochs afford
        decoder_dropout: 0.0,
        transform: vec![],
        seed: q.seed,
        precision: q.precision,
        ..Config::for_synthetic(&data)
    };
    if !q.quiet {
        eprintln!(
            "2/3 training ViPER at {0}x{0}, {1} epochs of {2} fully + {2} weakly labelled samples → {3}",
            q.image_size,
            q.epochs,
            q.samples_per_epoch,
            run_dir.display()
        );
    }
    train_into(&cfg, &run_dir, q.quiet)?;
    let table = if q.baselines {
        Some(baselines(q, &cfg, &data)?)
    } else {
        None
    };
    if !q.quiet {
        eprintln!("3/3 evaluating on the wild-domain test set");
    }
    let eo = EvalOptions {
        weights: crate::run_dir::RunDir::new(&run_dir).final_weights(),
        sets: vec![("wild_test".to_string(), vec![data.join(synth::WILD_TEST)])],
        calibration: data.join(synth::CALIBRATION),
        size: Some(q.image_size),
        out: run_dir.clone(),
        paper_compatible: false,
        examples: 6,
        batch: 16,
        skip_bad: false,
        quiet: q.quiet,
        seed: 0,
        pad_pose: crate::data::PadPose::Saved,
        precision: q.precision,
    };
    let intro = format!(
        "`viper quickstart`: the full ViPER network (SE-ResNeXt-50 FPN, F/T and domain heads, \
         randomly initialised) trained on built-in synthetic data — lab domain with pressure labels, \
         wild domain with F/T labels only — at {0}x{0} for {1} epochs of {2} fully labelled samples \
         (batch {3}+{3}; Adam at a constant {4:e}, no decoder dropout and no colour jitter, where the reference's 30-epoch run from an ImageNet encoder uses 1e-3, 0.2 and jitter), then evaluated on the wild-domain test set, whose pressure labels were \
         never used in training. A short run: the point is that it learns (compare the zero guesser), \
         not the paper's accuracy.",
        q.image_size, q.epochs, q.samples_per_epoch, q.batch_size, q.learning_rate
    );
    let intro = match table {
        Some(t) => format!("{intro}\n\n{t}"),
        None => intro,
    };
    let mut ev = crate::eval::run(&eo)?;
    crate::report::write_evaluation(&eo, &ev, "ViPER quickstart report", &intro)?;
    Ok(ev.sets.remove(0))
}

/// Trains `cfg` into `dir`, resuming what an interrupted quickstart left.
fn train_into(cfg: &Config, dir: &Path, quiet: bool) -> Result<()> {
    let resume = crate::run_dir::RunDir::new(dir)
        .latest_checkpoint()
        .is_some();
    train(
        cfg,
        &TrainOptions {
            out: dir.to_path_buf(),
            resume,
            quiet,
            ranks: crate::dist::Ranks::single(),
        },
    )?;
    Ok(())
}

/// Trains VPEC and VFTS at ViPER's budget (`OUT/vpec`, `OUT/vfts`),
/// evaluates the three on the lab and the wild test sets and returns the
/// Table I section of the report.
fn baselines(q: &QuickOptions, viper: &Config, data: &Path) -> Result<String> {
    let vpec = Config {
        ablation: Ablation::Neither,
        soft_cross_entropy: false,
        ..viper.clone()
    };
    let vfts = Config {
        network: NetworkKind::Vfts,
        ablation: Ablation::FtOnly,
        lambda_pressure: 0.0,
        lambda_domain: 0.0,
        lambda_weak_source: 1.0,
        lambda_weak_target: 1.0,
        ..viper.clone()
    };
    let mut rows = Vec::new();
    for (label, cfg, dir) in [
        ("ViPER", viper, q.out.join("run")),
        ("VPEC", &vpec, q.out.join("vpec")),
        ("VFTS", &vfts, q.out.join("vfts")),
    ] {
        if label != "ViPER" {
            if !q.quiet {
                eprintln!("   baseline {label} → {}", dir.display());
            }
            train_into(cfg, &dir, q.quiet)?;
        }
        let eo = EvalOptions {
            weights: crate::run_dir::RunDir::new(&dir).final_weights(),
            sets: vec![
                ("lab_test".to_string(), vec![data.join(synth::LAB_TEST)]),
                ("wild_test".to_string(), vec![data.join(synth::WILD_TEST)]),
            ],
            calibration: data.join(synth::CALIBRATION),
            size: Some(q.image_size),
            out: dir.clone(),
            paper_compatible: false,
            examples: 0,
            batch: 16,
            skip_bad: false,
            quiet: true,
            seed: 0,
            pad_pose: crate::data::PadPose::Saved,
            precision: q.precision,
        };
        rows.push((label.to_string(), crate::eval::run(&eo)?.sets));
    }
    let table: Vec<(String, &[EvalSet])> = rows.iter().map(|(l, s)| (l.clone(), &s[..])).collect();
    Ok(format!(
        "## The paper's Table I, at this budget\n\n\
         VPEC: the same network on the lab data alone with the standard cross-entropy; VFTS: \
         ResNet-18 on a bottom-centre crop to F/T, on the F/T labels of both domains; both trained \
         as ViPER here (size, epochs, batch, learning rate). \"full\" is the lab test set, \
         \"weak\" the wild one (its contact accuracy from ‖F‖ > 3 N).\n\n{}",
        crate::report::table_one(&table, "lab_test", "wild_test")
    ))
}
