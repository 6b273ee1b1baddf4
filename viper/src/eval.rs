//! Evaluation of a network on a dataset: the paper's metrics both ways
//! (kPa against kPa, and the released evaluator's bin-index ground truth),
//! frames without a board pose scored as the released evaluator scores
//! them (an empty map) and, beside, left out; the zero guesser beside all
//! of them, and example predictions for the report.

use std::sync::Mutex;

use anyhow::Result;
use indicatif::ProgressBar;
use tensor::DType;

use crate::data::{Batch, Dataset, load_many};
use crate::metrics::{BIN_VALUES_KPA, CONTACT_KPA, ForceMetrics, PressureMetrics};
use crate::network::{Network, NetworkKind};

/// One example for the report.
#[derive(Clone, Debug)]
pub struct Example {
    pub name: String,
    /// why the report shows it (largest true pressure or force, worst
    /// error, or evenly spaced through the set)
    pub why: &'static str,
    /// `3 x S x S` BGR in [0, 1]
    pub image: Vec<f32>,
    /// the predicted pressure (none from an F/T-only network)
    pub pred_kpa: Option<Vec<f32>>,
    pub gt_kpa: Option<Vec<f32>>,
    pub pred_ft: [f64; 6],
    pub gt_ft: [f64; 6],
}

/// The pressure metrics of one predictor on a set, every way the report
/// shows them (docs/metrics.md).
#[derive(Clone, Debug, Default)]
pub struct PressureScores {
    /// kPa against kPa over every frame; a frame without a board pose has
    /// an empty true map, as in the released evaluator
    pub kpa: PressureMetrics,
    /// the released evaluator: the (resized) bin index as the true "kPa",
    /// frames without a pose as empty maps
    pub released: PressureMetrics,
    /// kPa against kPa over the frames with a board pose only
    pub kpa_posed: PressureMetrics,
}

impl PressureScores {
    /// One frame: predicted bins; true kPa and bins, or `None` without a
    /// board pose.
    fn add(&mut self, pred_bins: &[usize], truth: Option<(&[f32], &[u8])>) {
        match truth {
            Some((kpa, bins)) => {
                let kpa: Vec<f64> = kpa.iter().map(|&v| v as f64).collect();
                let bins: Vec<f64> = bins.iter().map(|&v| v as f64).collect();
                self.kpa.add(pred_bins, &kpa);
                self.released.add(pred_bins, &bins);
                self.kpa_posed.add(pred_bins, &kpa);
            }
            None => {
                let empty = vec![0.0; pred_bins.len()];
                self.kpa.add(pred_bins, &empty);
                self.released.add(pred_bins, &empty);
            }
        }
    }

    /// Whether the set has pressure labels at all (some frame has a pose);
    /// without, it is scored on F/T only.
    pub fn labelled(&self) -> bool {
        self.kpa_posed.images() > 0
    }

    fn all(&mut self) -> [&mut PressureMetrics; 3] {
        [&mut self.kpa, &mut self.released, &mut self.kpa_posed]
    }
}

#[derive(Clone, Debug, Default)]
pub struct EvalSet {
    pub name: String,
    /// the network evaluated, and which of its outputs were trained
    pub network: NetworkKind,
    pub trained: Option<crate::forward::WeightsInfo>,
    /// images evaluated (with a board pose: `pressure.kpa_posed.images()`)
    pub images: usize,
    pub pressure: PressureScores,
    /// the zero guesser's (no pressure anywhere)
    pub zero_pressure: PressureScores,
    pub force: ForceMetrics,
    pub zero_force: ForceMetrics,
    pub examples: Vec<Example>,
    pub skipped: Vec<String>,
    pub size: usize,
}

/// The report's examples of a set, chosen while it is evaluated: a third
/// with the largest true pressure (F/T-only sets: force), a third with the
/// worst errors, the rest evenly spaced; each image at most once.
struct Picks {
    per_kind: usize,
    largest: Vec<(f64, Example)>,
    worst: Vec<(f64, Example)>,
    spread: Vec<Example>,
}

impl Picks {
    fn new(total: usize) -> Picks {
        Picks {
            per_kind: total / 3,
            largest: Vec::new(),
            worst: Vec::new(),
            spread: Vec::new(),
        }
    }

    /// Keeps `ex` among the `per_kind` highest scores of `list`.
    fn offer(list: &mut Vec<(f64, Example)>, keep: usize, score: f64, ex: &dyn Fn() -> Example) {
        if keep == 0 || !score.is_finite() {
            return;
        }
        if list.len() == keep && list.last().is_some_and(|l| l.0 >= score) {
            return;
        }
        let at = list.partition_point(|l| l.0 >= score);
        list.insert(at, (score, ex()));
        list.truncate(keep);
    }

    /// The picks, each image once: the worst errors are kept twice over,
    /// because the largest loads are often among them.
    fn into_examples(self) -> Vec<Example> {
        let mut out: Vec<Example> = Vec::new();
        let mut add = |list: Vec<Example>, limit: usize| {
            let mut added = 0;
            for e in list {
                if added < limit && !out.iter().any(|o| o.name == e.name) {
                    out.push(e);
                    added += 1;
                }
            }
        };
        let tagged = |l: Vec<(f64, Example)>, why| {
            l.into_iter()
                .map(|(_, e)| Example { why, ..e })
                .collect::<Vec<_>>()
        };
        add(tagged(self.largest, "largest true load"), self.per_kind);
        add(tagged(self.worst, "worst error"), self.per_kind);
        add(self.spread, usize::MAX);
        out
    }
}

impl EvalSet {
    /// Whether the pressure output was trained (by what the weights say;
    /// during training: yes).
    pub fn pressure_trained(&self) -> bool {
        self.network == NetworkKind::Viper && self.trained.is_none_or(|t| t.pressure)
    }
    /// Whether the F/T output was trained.
    pub fn ft_trained(&self) -> bool {
        self.trained.is_none_or(|t| t.ft)
    }

    /// Adds the metrics of every rank's shard into every rank's set (the
    /// examples and skipped lists stay each rank's own).
    pub fn sum_over(&mut self, ranks: &crate::dist::Ranks) -> Result<()> {
        if ranks.size() == 1 {
            return Ok(());
        }
        let mut pressure: Vec<&mut PressureMetrics> = self.pressure.all().into_iter().collect();
        pressure.extend(self.zero_pressure.all());
        let mut v: Vec<f64> = pressure.iter().flat_map(|m| m.to_sums()).collect();
        v.extend(self.force.to_sums());
        v.extend(self.zero_force.to_sums());
        v.push(self.images as f64);
        ranks.sum_f64("the validation metrics", &mut v)?;
        let mut sums = v.chunks_exact(13);
        for m in pressure {
            *m = PressureMetrics::from_sums(sums.next().expect("13 each").try_into().expect("13"));
        }
        let at = 6 * 13;
        let f = |at: usize| ForceMetrics::from_sums(v[at..at + 11].try_into().expect("11"));
        (self.force, self.zero_force) = (f(at), f(at + 11));
        self.images = v[at + 22] as usize;
        Ok(())
    }
}

/// Per-pixel arg-max of `B x 9 x S x S` logits.
pub fn argmax_bins(seg: &tensor::Tensor) -> Vec<usize> {
    let s = seg.shape().to_vec();
    let (b, c, hw) = (s[0], s[1], s[2] * s[3]);
    let v = seg.to_vec_f64();
    let mut out = vec![0usize; b * hw];
    for n in 0..b {
        for p in 0..hw {
            let mut best = 0;
            for k in 1..c {
                if v[(n * c + k) * hw + p] > v[(n * c + best) * hw + p] {
                    best = k;
                }
            }
            out[n * hw + p] = best;
        }
    }
    out
}

/// Evaluates `model` (eval mode, α = 0) on `indices` of `ds`, keeping
/// `keep_examples` examples for the report (see `Picks`).
pub fn evaluate(
    model: &Network,
    ds: &Dataset,
    indices: &[usize],
    batch: usize,
    keep_examples: usize,
    skip_bad: bool,
    bar: Option<&ProgressBar>,
) -> Result<EvalSet> {
    let size = ds.size;
    let mut r = EvalSet {
        name: ds.name.clone(),
        network: model.kind(),
        size,
        ..Default::default()
    };
    let mut picks = Picks::new(keep_examples);
    let n_spread = keep_examples - 2 * picks.per_kind;
    let keep: Vec<usize> = (0..n_spread.min(indices.len()))
        .map(|k| k * indices.len() / n_spread.min(indices.len()).max(1))
        .collect();
    let skipped = Mutex::new(Vec::new());
    let mut pos = 0usize;
    for chunk in indices.chunks(batch.max(1)) {
        let idx: Vec<(usize, u64)> = chunk.iter().map(|&i| (i, 0)).collect();
        let samples = load_many(ds, &idx, skip_bad, &skipped)?;
        if samples.is_empty() {
            continue;
        }
        let b = Batch::from_samples(samples, size);
        let out = model.predict(&b.images.to_dtype(DType::F32));
        let bins = out.seg.as_ref().map(argmax_bins);
        let ft = out.ft.to_vec_f64();
        let hw = size * size;
        let zero_guess = vec![0usize; hw];
        for (k, s) in b.samples.iter().enumerate() {
            let pb = bins.as_ref().map(|v| &v[k * hw..(k + 1) * hw]);
            let pft: [f64; 6] = std::array::from_fn(|i| ft[k * 6 + i]);
            let gft: [f64; 6] = s.ft.map(|v| v as f64);
            let pred_contact = pb.map(|pb| pb.iter().any(|&b| BIN_VALUES_KPA[b] > CONTACT_KPA));
            r.force.add(&pft, &gft, pred_contact);
            r.zero_force.add(&[0.0; 6], &gft, Some(false));
            if let Some(pb) = pb {
                let truth = s.has_pose.then_some((&s.kpa[..], &s.bins[..]));
                r.pressure.add(pb, truth);
                r.zero_pressure.add(&zero_guess, truth);
            }
            let example = |why| Example {
                name: s
                    .cam
                    .strip_prefix(ds_root_hint(&s.cam))
                    .unwrap_or(&s.cam)
                    .display()
                    .to_string(),
                why,
                image: s.image.clone(),
                pred_kpa: pb.map(|pb| pb.iter().map(|&b| BIN_VALUES_KPA[b] as f32).collect()),
                // the labels are maps of the whole frame, not of VFTS's crop
                gt_kpa: (s.has_pose && pb.is_some()).then(|| s.kpa.clone()),
                pred_ft: pft,
                gt_ft: gft,
            };
            if keep.contains(&pos) {
                picks.spread.push(example("evenly spaced"));
            }
            let pressure = s.has_pose.then_some(&s.kpa[..]).zip(pb);
            let (load, error) = example_scores(pressure, &pft, &gft);
            let k = picks.per_kind;
            Picks::offer(&mut picks.largest, k, load, &|| example(""));
            Picks::offer(&mut picks.worst, 2 * k, error, &|| example(""));
            pos += 1;
            r.images += 1;
        }
        if let Some(bar) = bar {
            bar.inc(chunk.len() as u64);
        }
    }
    r.skipped = skipped.into_inner().unwrap_or_else(|e| e.into_inner());
    r.examples = picks.into_examples();
    Ok(r)
}

/// How much an image shows and how wrong the prediction is: with a
/// pressure label and prediction, the summed true kPa and the summed
/// absolute kPa error; without, the true force magnitude (N) and the F/T
/// error's norm.
fn example_scores(
    pressure: Option<(&[f32], &[usize])>,
    pred_ft: &[f64; 6],
    gt_ft: &[f64; 6],
) -> (f64, f64) {
    match pressure {
        Some((g, pred_bins)) => {
            let load = g.iter().map(|&v| v as f64).sum();
            let err = g
                .iter()
                .zip(pred_bins)
                .map(|(&t, &b)| (BIN_VALUES_KPA[b] - t as f64).abs())
                .sum();
            (load, err)
        }
        None => {
            let force = gt_ft[..3].iter().map(|v| v * v).sum::<f64>().sqrt();
            let err = pred_ft
                .iter()
                .zip(gt_ft)
                .map(|(p, t)| (p - t).powi(2))
                .sum::<f64>()
                .sqrt();
            (force, err)
        }
    }
}

/// `<recording>/cam/<stamp>.jpg` is named from its recording folder on.
fn ds_root_hint(p: &std::path::Path) -> &std::path::Path {
    p.parent()
        .and_then(|d| d.parent())
        .and_then(|d| d.parent())
        .unwrap_or(std::path::Path::new(""))
}

/// What `viper eval` evaluates.
pub struct EvalOptions {
    pub weights: std::path::PathBuf,
    /// the sets: (name, folders)
    pub sets: Vec<(String, Vec<std::path::PathBuf>)>,
    pub calibration: std::path::PathBuf,
    pub size: Option<usize>,
    pub out: std::path::PathBuf,
    /// the released evaluator's sample: 1000 images drawn with replacement
    pub paper_compatible: bool,
    pub examples: usize,
    pub batch: usize,
    pub skip_bad: bool,
    pub quiet: bool,
    pub seed: u64,
    /// where the labels' pad pose comes from (fully labelled sets)
    pub pad_pose: crate::data::PadPose,
    /// of the network's products
    pub precision: crate::network::Precision,
}

/// The sets of an evaluation and the network input size it ran at.
pub struct Evaluation {
    pub sets: Vec<EvalSet>,
    pub size: usize,
}

/// Evaluates weights on the sets of `o` (the caller writes the report).
pub fn run(o: &EvalOptions) -> Result<Evaluation> {
    o.precision.run(|| evaluate_sets(o))
}

fn evaluate_sets(o: &EvalOptions) -> Result<Evaluation> {
    let (model, info) = crate::forward::load_network(&o.weights, DType::F32)?;
    let trained = info.image_size;
    let default = match model.kind() {
        NetworkKind::Viper => 448,
        NetworkKind::Vfts => nn::resnet::VFTS_INPUT,
    };
    let size = o.size.or(trained).unwrap_or(default);
    let mut sets = Vec::new();
    for (name, folders) in &o.sets {
        let ds = Dataset::open(
            name,
            folders,
            &o.calibration,
            crate::data::Stage::Test,
            size,
            None,
        )?
        .with_pad_pose(o.pad_pose)?
        .with_framing(model.kind().framing());
        let idx = if o.paper_compatible {
            crate::metrics::resample_with_replacement(ds.len(), 1000, o.seed)
        } else {
            (0..ds.len()).collect()
        };
        let bar = if o.quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(idx.len() as u64).with_prefix(format!("evaluate {name}"))
        };
        let mut set = evaluate(
            &model,
            &ds,
            &idx,
            o.batch,
            o.examples,
            o.skip_bad,
            Some(&bar),
        )?;
        set.trained = Some(info);
        sets.push(set);
        bar.finish_and_clear();
    }
    Ok(Evaluation { sets, size })
}
