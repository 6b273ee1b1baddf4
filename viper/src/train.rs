//! The reference's training loop (reference.md §2.4, §5): per step one
//! fully and one weakly labelled batch in two forward passes, the soft CE,
//! F/T and domain losses, Adam with MultiStepLR per epoch, α per epoch;
//! epochs counted in fully labelled samples. A checkpoint after every epoch
//! (weights, optimizer, epoch; written atomically) makes `--resume`
//! continue a killed run to the same result: every random draw (batch
//! order, jitter, dropout) is derived from (seed, epoch, step).

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use nn::optim::{Adam, MultiStepLr};
use nn::{Ctx, ModuleExt, Viper};
use tensor::{DType, Tensor};

use crate::config::Config;
use crate::data::{BatchStream, Dataset, Stage};
use crate::eval::{EvalSet, evaluate};

pub const CONFIG_FILE: &str = "config.toml";
pub const TRAIN_LOG: &str = "train_log.csv";
pub const VAL_LOG: &str = "val_log.csv";
pub const FINAL_WEIGHTS: &str = "model.safetensors";

const TRAIN_HEADER: &str = "epoch,step,full_samples,lr,alpha,loss,pressure,ft_full,ft_weak,domain_full,domain_weak,samples_per_s";
const VAL_HEADER: &str =
    "epoch,set,images,vol_iou,contact_acc,contact_iou,weak_contact_acc,rmse_force,rmse_torque";

pub struct TrainOptions {
    pub out: PathBuf,
    pub resume: bool,
    pub quiet: bool,
}

/// One row of the training log.
#[derive(Clone, Debug)]
pub struct StepLog {
    pub epoch: usize,
    pub step: usize,
    pub loss: f64,
    pub pressure: f64,
    pub ft: f64,
    pub domain: f64,
}

pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

fn checkpoint_path(out: &Path, epoch: usize) -> PathBuf {
    checkpoint_dir(out).join(format!("epoch_{epoch:03}.safetensors"))
}

/// The newest `epoch_NNN.safetensors` and its epoch number.
pub fn latest_checkpoint(out: &Path) -> Option<(usize, PathBuf)> {
    checkpoints(out).into_iter().next()
}

/// The weights a fresh run starts from: an ImageNet encoder, a whole
/// network (fine-tuning), or neither (the seeded initialisation).
fn start_weights(cfg: &Config, model: &Viper) -> Result<()> {
    if let Some(from) = &cfg.init_from {
        let file = if from.is_dir() {
            let last = from.join(FINAL_WEIGHTS);
            if last.is_file() {
                last
            } else {
                latest_checkpoint(from).map(|(_, p)| p).with_context(|| {
                    format!(
                        "init_from = {}: a run folder without final weights or checkpoints",
                        from.display()
                    )
                })?
            }
        } else {
            from.clone()
        };
        crate::forward::load_weights_into(model, &file).context("init_from")?;
        eprintln!("init_from: the network starts from {}", file.display());
    } else if let Some(path) = &cfg.encoder_weights {
        let s =
            nn::weights::load_imagenet_encoder(path, &model.encoder).context("encoder_weights")?;
        eprintln!(
            "encoder_weights: {} encoder tensors from {}; dropped {} (the ImageNet classifier)",
            s.loaded,
            path.display(),
            if s.dropped.is_empty() {
                "nothing".to_string()
            } else {
                s.dropped.join(", ")
            }
        );
    }
    Ok(())
}

/// Every checkpoint of a run, newest first.
pub fn checkpoints(out: &Path) -> Vec<(usize, PathBuf)> {
    let Ok(rd) = std::fs::read_dir(checkpoint_dir(out)) else {
        return Vec::new();
    };
    let mut v: Vec<(usize, PathBuf)> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().to_string();
            let k = n
                .strip_prefix("epoch_")?
                .strip_suffix(".safetensors")?
                .parse::<usize>()
                .ok()?;
            Some((k, e.path()))
        })
        .collect();
    v.sort_by_key(|c| std::cmp::Reverse(c.0));
    v
}

/// Loads the newest intact checkpoint of `out` into the model and the
/// optimiser and returns the epochs it has done (0 without checkpoints).
/// An unreadable one (torn by a full disk or a crash of the filesystem) is
/// skipped with a note for the next older one.
fn resume(out: &Path, model: &Viper, opt: &mut Adam) -> Result<usize> {
    let mut first_error = None;
    for (_, path) in checkpoints(out) {
        let loaded = (|| -> Result<usize> {
            let ck = nn::checkpoint::load(&path, model)?;
            opt.load_state(&ck.optim).context("optimizer state")?;
            ck.extra
                .get("epochs_done")
                .map(|t| t.item() as usize)
                .context("no `extra.epochs_done`")
        })();
        match loaded {
            Ok(done) => return Ok(done),
            Err(e) => {
                eprintln!(
                    "{}: cannot resume from it ({e:#}); trying an older checkpoint",
                    path.display()
                );
                first_error.get_or_insert(e);
            }
        }
    }
    match first_error {
        None => Ok(0),
        Some(e) => Err(e.context(format!(
            "{}: no intact checkpoint to resume from; train into a new folder, or remove its checkpoints/ to start this one over",
            out.display()
        ))),
    }
}

/// Mixes a seed with counters (SplitMix64 finaliser).
pub fn derive_seed(seed: u64, a: u64, b: u64) -> u64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Keeps the lines of a CSV log whose first field (the epoch) is below `epoch`.
fn truncate_log(path: &Path, header: &str, epoch: usize) -> Result<String> {
    let mut out = format!("{header}\n");
    if let Ok(text) = std::fs::read_to_string(path) {
        for line in text.lines().skip(1) {
            let e = line.split(',').next().and_then(|f| f.parse::<usize>().ok());
            if e.is_some_and(|e| e < epoch) {
                out.push_str(line);
                out.push('\n');
            }
        }
    }
    Ok(out)
}

fn val_rows(epoch: usize, sets: &[EvalSet]) -> String {
    let mut s = String::new();
    for v in sets {
        let _ = writeln!(
            s,
            "{epoch},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
            v.name,
            v.images,
            v.correct.volumetric_iou(),
            v.correct.contact_accuracy(),
            v.correct.contact_iou(),
            v.force.weak_contact_accuracy(),
            v.force.rmse_force(),
            v.force.rmse_torque()
        );
    }
    s
}

/// Evenly spaced indices, at most `cap`.
pub fn spread(n: usize, cap: Option<usize>) -> Vec<usize> {
    let k = cap.map_or(n, |c| c.min(n));
    (0..k).map(|i| i * n / k.max(1)).collect()
}

/// Opens the validation sets of a config (those whose folders exist).
pub fn validation_sets(cfg: &Config) -> Result<Vec<Dataset>> {
    let cal = cfg.resolve(&cfg.camera_calibration);
    let mut v = Vec::new();
    for (name, folders) in [
        ("test", &cfg.test_folder),
        ("weak_test", &cfg.weak_test_folder),
    ] {
        if folders.is_empty() {
            continue;
        }
        let ds = Dataset::open(
            name,
            &cfg.resolve_all(folders),
            &cal,
            Stage::Test,
            cfg.image_size,
            None,
        )?;
        v.push(ds.with_pad_pose(cfg.pad_pose)?);
    }
    Ok(v)
}

/// Trains (or resumes) a run in `opts.out`; returns the model.
pub fn train(cfg: &Config, opts: &TrainOptions) -> Result<Viper> {
    cfg.validate()?;
    let out = &opts.out;
    std::fs::create_dir_all(checkpoint_dir(out))
        .with_context(|| format!("{}: cannot create", out.display()))?;
    let cfg_path = out.join(CONFIG_FILE);
    let latest = latest_checkpoint(out);
    if !opts.resume && latest.is_some() {
        bail!(
            "{}: holds checkpoints of an earlier run; pass --resume to continue it or choose a new output folder",
            out.display()
        );
    }
    let cal = cfg.resolve(&cfg.camera_calibration);
    let full = Arc::new(
        Dataset::open(
            "train",
            &cfg.resolve_all(&cfg.train_folder),
            &cal,
            Stage::Train,
            cfg.image_size,
            cfg.jitter(),
        )?
        .with_pad_pose(cfg.pad_pose)?,
    );
    let weak = if cfg.uses_weak_data() {
        Some(Arc::new(Dataset::open(
            "weak_train",
            &cfg.resolve_all(&cfg.weak_train_folder),
            &cal,
            Stage::Train,
            cfg.image_size,
            cfg.jitter(),
        )?))
    } else {
        None
    };
    let val = if cfg.validate {
        validation_sets(cfg)?
    } else {
        Vec::new()
    };

    let mut model = Viper::new(DType::F32, cfg.seed);
    model.set_trailing_dropout(cfg.trailing_dropout);
    model.decoder.dropout = cfg.decoder_dropout;
    let mut opt = Adam::new(model.named_parameters(), cfg.learning_rate_initial);
    let sched = MultiStepLr {
        base_lr: cfg.learning_rate_initial,
        milestones: cfg.lr_milestones.clone(),
        gamma: cfg.lr_gamma,
    };
    let start = if opts.resume {
        resume(out, &model, &mut opt)?
    } else {
        0
    };
    if start == 0 {
        start_weights(cfg, &model)?;
    }
    // only now: a failed resume leaves the run's config as it was
    nn::safetensors_io::write_atomic(&cfg_path, cfg.to_toml().as_bytes())?;
    let train_log_path = out.join(TRAIN_LOG);
    let val_log_path = out.join(VAL_LOG);
    let mut train_log = truncate_log(&train_log_path, TRAIN_HEADER, start)?;
    let mut val_log = truncate_log(&val_log_path, VAL_HEADER, start)?;
    let weights = cfg.loss_weights();
    let bs = cfg.batch_size;
    let steps_per_epoch = cfg.train_iters_per_epoch.div_ceil(bs);

    for epoch in start..cfg.num_epochs {
        let lr = sched.lr_at(epoch);
        opt.set_lr(lr);
        let alpha = nn::viper::grl_alpha(epoch as f64 / cfg.num_epochs as f64);
        let skip = cfg.skip_bad_samples;
        let s_full = BatchStream::new(
            full.clone(),
            bs,
            derive_seed(cfg.seed, epoch as u64, 1),
            skip,
        );
        let s_weak = weak
            .as_ref()
            .map(|w| BatchStream::new(w.clone(), bs, derive_seed(cfg.seed, epoch as u64, 2), skip));
        let bar = if opts.quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(steps_per_epoch as u64)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{elapsed_precise}] {bar:25} {pos}/{len} steps  {msg}",
            )
            .expect("a valid template"),
        );
        bar.set_prefix(format!("epoch {}/{}", epoch + 1, cfg.num_epochs));
        let mut seen = 0;
        let mut step = 0;
        let t_epoch = Instant::now();
        while seen < cfg.train_iters_per_epoch {
            let t0 = Instant::now();
            let bf = s_full.next_batch()?;
            let bw = s_weak.as_ref().map(|s| s.next_batch()).transpose()?;
            let mut ctx = Ctx::train(derive_seed(cfg.seed, epoch as u64, 1000 + step as u64));
            let of = model.forward(&bf.images, alpha, &mut ctx);
            let ow = bw
                .as_ref()
                .map(|b| model.forward(&b.images, alpha, &mut ctx));
            let terms = nn::loss::viper_objective(
                &of,
                ow.as_ref(),
                &bf.bins,
                &bf.ft,
                bw.as_ref().map(|b| &b.ft),
                &weights,
            );
            model.zero_grad();
            terms.total.backward();
            opt.step();
            let n_full = bf.samples.len();
            seen += n_full;
            let dt = t0.elapsed().as_secs_f64();
            let rate = (n_full + bw.as_ref().map_or(0, |b| b.samples.len())) as f64 / dt;
            let v = |t: &Tensor| t.item();
            let row = [
                v(&terms.total),
                v(&terms.pressure),
                v(&terms.ft_full),
                v(&terms.ft_weak),
                v(&terms.domain_full),
                v(&terms.domain_weak),
            ];
            if !row[0].is_finite() {
                bail!(
                    "epoch {epoch} step {step}: the loss is {} (terms {row:?}); lower learning_rate_initial",
                    row[0]
                );
            }
            let _ = writeln!(
                train_log,
                "{epoch},{step},{seen},{lr:e},{alpha:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{rate:.3}",
                row[0], row[1], row[2], row[3], row[4], row[5]
            );
            bar.set_message(format!(
                "loss {:.4} (p {:.4} ft {:.4}+{:.4} d {:.5}) α {alpha:.3} lr {lr:.0e} {rate:.1} img/s",
                row[0],
                row[1],
                row[2],
                row[3],
                row[4] + row[5]
            ));
            bar.inc(1);
            step += 1;
        }
        bar.finish();
        let skipped: Vec<String> = [Some(&s_full), s_weak.as_ref()]
            .into_iter()
            .flatten()
            .flat_map(|s| s.skipped.lock().map(|v| v.clone()).unwrap_or_default())
            .collect();
        if !skipped.is_empty() {
            eprintln!(
                "epoch {epoch}: skipped {} unreadable samples; first: {}",
                skipped.len(),
                skipped[0]
            );
        }
        // validation, as the reference's val_epoch / val_weak_epoch
        let mut sets = Vec::new();
        for ds in &val {
            let idx = spread(ds.len(), cfg.val_samples);
            let vbar = if opts.quiet {
                ProgressBar::hidden()
            } else {
                ProgressBar::new(idx.len() as u64).with_prefix(format!("  validate {}", ds.name))
            };
            vbar.set_style(
                ProgressStyle::with_template("{prefix} {bar:25} {pos}/{len} images")
                    .expect("a valid template"),
            );
            sets.push(evaluate(&model, ds, &idx, bs, 0, skip, Some(&vbar))?);
            vbar.finish_and_clear();
        }
        val_log.push_str(&val_rows(epoch, &sets));
        if !opts.quiet {
            let mut line = format!(
                "epoch {}/{} done in {:.0} s",
                epoch + 1,
                cfg.num_epochs,
                t_epoch.elapsed().as_secs_f64()
            );
            for s in &sets {
                let _ = write!(
                    line,
                    "; {}: vol IoU {:.3}, contact acc {:.3}, RMSE F {:.2} N",
                    s.name,
                    s.correct.volumetric_iou(),
                    s.correct.contact_accuracy(),
                    s.force.rmse_force()
                );
            }
            eprintln!("{line}");
        }
        // logs first, then the checkpoint that makes them count
        nn::safetensors_io::write_atomic(&train_log_path, train_log.as_bytes())?;
        nn::safetensors_io::write_atomic(&val_log_path, val_log.as_bytes())?;
        let mut extra = BTreeMap::new();
        extra.insert(
            "epochs_done".to_string(),
            Tensor::scalar((epoch + 1) as f64, DType::F64),
        );
        let meta: HashMap<String, String> = [
            ("config".to_string(), cfg.to_toml()),
            ("epoch".to_string(), epoch.to_string()),
            ("image_size".to_string(), cfg.image_size.to_string()),
        ]
        .into_iter()
        .collect();
        nn::checkpoint::save(
            checkpoint_path(out, epoch),
            &model,
            &opt.state(),
            &extra,
            meta,
        )?;
        if cfg.keep_checkpoints > 0 {
            // the new one is whole on disk before older ones go
            for e in 0..(epoch + 1).saturating_sub(cfg.keep_checkpoints) {
                let p = checkpoint_path(out, e);
                if p.exists() {
                    std::fs::remove_file(&p)
                        .with_context(|| format!("{}: cannot remove", p.display()))?;
                }
            }
        }
    }
    let meta: HashMap<String, String> = [("image_size".to_string(), cfg.image_size.to_string())]
        .into_iter()
        .collect();
    nn::safetensors_io::save_module(&model, out.join(FINAL_WEIGHTS), Some(meta))?;
    crate::report::plot_training(out)?;
    Ok(model)
}
