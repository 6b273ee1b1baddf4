//! The reference's training loop (docs/training.md): per step one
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
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use nn::optim::{Adam, MultiStepLr};
use nn::{Ctx, ModuleExt};
use tensor::{DType, Tensor};

use crate::config::Config;
use crate::data::{BatchStream, Dataset, Split, Stage};
use crate::dist::Ranks;
use crate::eval::{EvalSet, evaluate};
use crate::network::Network;
use crate::run_dir::RunDir;
use step::StepSetup;

pub mod step;

const TRAIN_HEADER: &str = "epoch,step,full_samples,lr,alpha,loss,pressure,ft_full,ft_weak,domain_full,domain_weak,samples_per_s";
/// Pressure columns are empty for a set without pressure labels; the
/// `_released` ones score as the authors' evaluator (docs/metrics.md).
const VAL_HEADER: &str = "epoch,set,images,vol_iou,contact_acc,contact_iou,\
     vol_iou_released,contact_acc_released,weak_contact_acc,rmse_force,rmse_torque";

pub struct TrainOptions {
    pub out: PathBuf,
    pub resume: bool,
    pub quiet: bool,
    /// this process's place in a data-parallel run ([`Ranks::single`] alone)
    pub ranks: Ranks,
}

/// The weights a fresh run starts from: an ImageNet encoder, a whole
/// network (fine-tuning), or neither (the seeded initialisation).
fn start_weights(cfg: &Config, model: &Network) -> Result<()> {
    if let Some(from) = &cfg.init_from {
        let file = if from.is_dir() {
            let run = RunDir::new(from);
            let last = run.final_weights();
            if last.is_file() {
                last
            } else {
                run.latest_checkpoint().map(|(_, p)| p).with_context(|| {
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
        let s = match model {
            Network::Viper(m) => nn::weights::load_imagenet_encoder(path, &m.encoder),
            Network::Vfts(m) => nn::weights::load_imagenet_resnet18(path, &m.resnet),
        }
        .context("encoder_weights")?;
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

/// Loads the newest intact checkpoint of `out` into the model and the
/// optimiser and returns the epochs it has done (0 without checkpoints).
/// An unreadable one (torn by a full disk or a crash of the filesystem) is
/// skipped with a note for the next older one.
fn resume(run: &RunDir, model: &Network, opt: &mut Adam) -> Result<usize> {
    let mut first_error = None;
    for (_, path) in run.checkpoints() {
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
            run.path().display()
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
        let (k, r) = (&v.pressure.kpa, &v.pressure.released);
        let pressure = if v.pressure.labelled() {
            [
                k.volumetric_iou(),
                k.contact_accuracy(),
                k.contact_iou(),
                r.volumetric_iou(),
                r.contact_accuracy(),
            ]
            .map(|x| format!("{x:.6}"))
            .join(",")
        } else {
            ",,,,".to_string()
        };
        let _ = writeln!(
            s,
            "{epoch},{},{},{pressure},{},{:.6},{:.6}",
            v.name,
            v.images,
            v.force
                .weak_contact_accuracy()
                .map_or(String::new(), |a| format!("{a:.6}")),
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
        v.push(
            ds.with_pad_pose(cfg.pad_pose)?
                .with_framing(cfg.network.framing()),
        );
    }
    Ok(v)
}

/// The data of a run: fully and weakly labelled training sets, and the
/// validation sets.
struct TrainData {
    full: Arc<Dataset>,
    weak: Option<Arc<Dataset>>,
    val: Vec<Dataset>,
}

fn open_data(cfg: &Config) -> Result<TrainData> {
    let cal = cfg.resolve(&cfg.camera_calibration);
    let full = Dataset::open(
        "train",
        &cfg.resolve_all(&cfg.train_folder),
        &cal,
        Stage::Train,
        cfg.image_size,
        cfg.jitter(),
    )?
    .with_pad_pose(cfg.pad_pose)?
    .with_framing(cfg.network.framing());
    let weak = if cfg.uses_weak_data() {
        Some(Arc::new(
            Dataset::open(
                "weak_train",
                &cfg.resolve_all(&cfg.weak_train_folder),
                &cal,
                Stage::Train,
                cfg.image_size,
                cfg.jitter(),
            )?
            .with_framing(cfg.network.framing()),
        ))
    } else {
        None
    };
    for ds in [Some(&full), weak.as_deref()].into_iter().flatten() {
        if ds.len() < 2 {
            bail!(
                "{}: {} sample(s); training needs at least 2 (BatchNorm needs a batch)",
                ds.name,
                ds.len()
            );
        }
    }
    let val = if cfg.validate {
        validation_sets(cfg)?
    } else {
        Vec::new()
    };
    Ok(TrainData {
        full: Arc::new(full),
        weak,
        val,
    })
}

/// Gives every rank rank 0's parameters and buffers (they start equal by
/// seed or file already; this makes it so when a file differs between nodes).
fn same_start(model: &Network, ranks: &Ranks) -> Result<()> {
    for (_, t) in model.state_dict() {
        let mut v = t.to_vec::<f32>();
        ranks.broadcast_f32("the starting weights", &mut v)?;
        t.set_data(&Tensor::from_vec(v, t.shape()));
    }
    Ok(())
}

/// A progress bar on rank 0 unless quiet; hidden elsewhere.
fn progress(show: bool, len: usize, template: &str) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(ProgressStyle::with_template(template).expect("a valid template"));
    bar
}

/// Trains (or resumes) a run in `opts.out`; returns the model.
pub fn train(cfg: &Config, opts: &TrainOptions) -> Result<Network> {
    cfg.validate()?;
    let ranks = &opts.ranks;
    crate::dist::check_batch_split(cfg.batch_size, ranks.size(), cfg.accumulate)?;
    ranks.set_timeout(Duration::from_secs_f64(cfg.rank_timeout_s));
    let run = RunDir::new(&opts.out);
    std::fs::create_dir_all(run.checkpoint_dir())
        .with_context(|| format!("{}: cannot create", run.path().display()))?;
    if !opts.resume && run.latest_checkpoint().is_some() {
        bail!(
            "{}: holds checkpoints of an earlier run; pass --resume to continue it or choose a new output folder",
            run.path().display()
        );
    }
    let data = open_data(cfg)?;
    let mut model = Network::new(cfg.network, DType::F32, cfg.seed);
    if let Network::Viper(m) = &mut model {
        m.set_trailing_dropout(cfg.trailing_dropout);
        m.decoder.dropout = cfg.decoder_dropout;
    }
    let mut opt = Adam::new(model.named_parameters(), cfg.learning_rate_initial);
    let start = if opts.resume {
        resume(&run, &model, &mut opt)?
    } else {
        0
    };
    if start == 0 {
        start_weights(cfg, &model)?;
    }
    if ranks.size() > 1 {
        same_start(&model, ranks)?;
    }
    let root = ranks.is_root();
    if root {
        // only now: a failed resume leaves the run's config as it was
        nn::safetensors_io::write_atomic(run.config(), cfg.to_toml().as_bytes())?;
    }
    let mut train_log = truncate_log(&run.train_log(), TRAIN_HEADER, start)?;
    let mut val_log = truncate_log(&run.val_log(), VAL_HEADER, start)?;
    let show = root && !opts.quiet;
    for epoch in start..cfg.num_epochs {
        let t_epoch = Instant::now();
        train_epoch(
            cfg,
            &model,
            &mut opt,
            &data,
            epoch,
            ranks,
            show,
            &mut train_log,
        )?;
        let sets = validate_epoch(cfg, &model, &data.val, ranks, show)?;
        val_log.push_str(&val_rows(epoch, &sets));
        if show {
            eprintln!("{}", epoch_line(cfg, epoch, t_epoch, &sets));
        }
        if root {
            save_epoch(cfg, &run, epoch, &model, &opt, &train_log, &val_log)?;
        }
        checkpoint_barrier(cfg, ranks)?;
    }
    if root {
        let meta: HashMap<String, String> = [
            ("image_size".to_string(), cfg.image_size.to_string()),
            ("network".to_string(), cfg.network.name().to_string()),
            (
                crate::forward::TRAINED_OUTPUTS.to_string(),
                trained_outputs(cfg),
            ),
        ]
        .into_iter()
        .collect();
        nn::safetensors_io::save_module(&model, run.final_weights(), Some(meta))?;
        crate::report::plot_training(&run)?;
    }
    Ok(model)
}

/// The outputs a run's losses train: `pressure` and/or `ft` (VPEC's F/T
/// head and VFTS's missing pressure are not).
fn trained_outputs(cfg: &Config) -> String {
    let w = cfg.loss_weights();
    let mut v = Vec::new();
    if w.pressure > 0.0 && cfg.network == crate::network::NetworkKind::Viper {
        v.push("pressure");
    }
    if w.weak_source > 0.0 || w.weak_target > 0.0 {
        v.push("ft");
    }
    v.join(",")
}

/// One epoch of steps; appends a row per step to `log`.
#[allow(clippy::too_many_arguments)]
fn train_epoch(
    cfg: &Config,
    model: &Network,
    opt: &mut Adam,
    data: &TrainData,
    epoch: usize,
    ranks: &Ranks,
    show: bool,
    log: &mut String,
) -> Result<()> {
    let sched = MultiStepLr {
        base_lr: cfg.learning_rate_initial,
        milestones: cfg.lr_milestones.clone(),
        gamma: cfg.lr_gamma,
    };
    let lr = sched.lr_at(epoch);
    opt.set_lr(lr);
    let alpha = nn::viper::grl_alpha(epoch as f64 / cfg.num_epochs as f64);
    let (bs, skip) = (cfg.batch_size, cfg.skip_bad_samples);
    let split = Split {
        rank: ranks.rank(),
        ranks: ranks.size(),
        accumulate: cfg.accumulate,
    };
    let stream = |ds: &Arc<Dataset>, k: u64| {
        BatchStream::new(
            ds.clone(),
            bs,
            derive_seed(cfg.seed, epoch as u64, k),
            skip,
            split,
        )
    };
    let s_full = stream(&data.full, 1);
    let s_weak = data.weak.as_ref().map(|w| stream(w, 2));
    let bar = progress(
        show,
        cfg.train_iters_per_epoch.div_ceil(bs),
        "{prefix} [{elapsed_precise}] {bar:25} {pos}/{len} steps  {msg}",
    );
    bar.set_prefix(format!("epoch {}/{}", epoch + 1, cfg.num_epochs));
    let weights = cfg.loss_weights();
    let (mut seen, mut step) = (0, 0);
    while seen < cfg.train_iters_per_epoch {
        let t0 = Instant::now();
        let bf = s_full.next_step()?;
        let bw = s_weak.as_ref().map(|s| s.next_step()).transpose()?;
        let base = derive_seed(cfg.seed, epoch as u64, 1000 + step as u64);
        let ctx_of_piece = |p: usize| {
            // piece 0 keeps the seed a step had before steps had pieces
            Ctx::train(if p == 0 {
                base
            } else {
                derive_seed(base, p as u64, 0)
            })
        };
        let setup = StepSetup {
            alpha,
            weights: &weights,
            ctx_of_piece: &ctx_of_piece,
            precision: cfg.precision,
        };
        let first = split.piece_numbers().start;
        let r = step::forward_backward(model, ranks, &bf, bw.as_ref(), first, &setup)?;
        opt.step();
        seen += r.full;
        let rate = (r.full + r.weak) as f64 / t0.elapsed().as_secs_f64();
        let (t, total) = (&r.terms, r.total());
        if !total.is_finite() {
            bail!(
                "epoch {epoch} step {step}: the loss is {total} (terms {t:?}); lower learning_rate_initial"
            );
        }
        let _ = writeln!(
            log,
            "{epoch},{step},{seen},{lr:e},{alpha:.6},{total:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{rate:.3}",
            t[0], t[1], t[2], t[3], t[4]
        );
        bar.set_message(format!(
            "loss {total:.4} (p {:.4} ft {:.4}+{:.4} d {:.5}) α {alpha:.3} lr {lr:.0e} {rate:.1} img/s",
            t[0],
            t[1],
            t[2],
            t[3] + t[4]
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
    Ok(())
}

/// Validation, as the reference's val_epoch / val_weak_epoch; each rank
/// evaluates its share of the images and the metrics are summed.
fn validate_epoch(
    cfg: &Config,
    model: &Network,
    val: &[Dataset],
    ranks: &Ranks,
    show: bool,
) -> Result<Vec<EvalSet>> {
    let mut sets = Vec::new();
    for ds in val {
        let idx = spread(ds.len(), cfg.val_samples);
        let (r, n) = (ranks.rank(), ranks.size());
        let mine = &idx[r * idx.len() / n..(r + 1) * idx.len() / n];
        let vbar = progress(show, mine.len(), "{prefix} {bar:25} {pos}/{len} images");
        vbar.set_prefix(format!("  validate {}", ds.name));
        let mut set = cfg.precision.run(|| {
            evaluate(
                model,
                ds,
                mine,
                cfg.batch_size,
                0,
                cfg.skip_bad_samples,
                Some(&vbar),
            )
        })?;
        vbar.finish_and_clear();
        set.sum_over(ranks)?;
        sets.push(set);
    }
    Ok(sets)
}

fn epoch_line(cfg: &Config, epoch: usize, t_epoch: Instant, sets: &[EvalSet]) -> String {
    let mut line = format!(
        "epoch {}/{} done in {:.0} s",
        epoch + 1,
        cfg.num_epochs,
        t_epoch.elapsed().as_secs_f64()
    );
    for s in sets {
        let _ = write!(line, "; {}:", s.name);
        let (k, r) = (&s.pressure.kpa, &s.pressure.released);
        if s.pressure.labelled() {
            let _ = write!(
                line,
                " vol IoU {:.3} (released {:.3}), contact acc {:.3} (released {:.3}),",
                k.volumetric_iou(),
                r.volumetric_iou(),
                k.contact_accuracy(),
                r.contact_accuracy()
            );
        }
        let _ = write!(line, " RMSE F {:.2} N", s.force.rmse_force());
    }
    line
}

/// The other ranks wait here while rank 0 writes the epoch's checkpoint
/// (~460 MB: seconds on a slow disk), under a timeout of its own, so that
/// a short `rank_timeout_s` watches the ranks, not the disk.
fn checkpoint_barrier(cfg: &Config, ranks: &Ranks) -> Result<()> {
    if ranks.size() == 1 {
        return Ok(());
    }
    let step = Duration::from_secs_f64(cfg.rank_timeout_s);
    ranks.set_timeout(step.max(CHECKPOINT_TIMEOUT));
    let r = ranks.sum_f64("rank 0 to write its checkpoint", &mut [0.0]);
    ranks.set_timeout(step);
    r
}

/// How long the ranks wait for rank 0's checkpoint at most.
const CHECKPOINT_TIMEOUT: Duration = Duration::from_secs(600);

/// Writes the logs, then the checkpoint that makes them count, then drops
/// checkpoints past `keep_checkpoints`.
fn save_epoch(
    cfg: &Config,
    run: &RunDir,
    epoch: usize,
    model: &Network,
    opt: &Adam,
    train_log: &str,
    val_log: &str,
) -> Result<()> {
    nn::safetensors_io::write_atomic(run.train_log(), train_log.as_bytes())?;
    nn::safetensors_io::write_atomic(run.val_log(), val_log.as_bytes())?;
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
    nn::checkpoint::save(run.checkpoint(epoch), model, &opt.state(), &extra, meta)?;
    if cfg.keep_checkpoints > 0 {
        // the new one is whole on disk before older ones go
        for e in 0..(epoch + 1).saturating_sub(cfg.keep_checkpoints) {
            let p = run.checkpoint(e);
            if p.exists() {
                std::fs::remove_file(&p)
                    .with_context(|| format!("{}: cannot remove", p.display()))?;
            }
        }
    }
    Ok(())
}
