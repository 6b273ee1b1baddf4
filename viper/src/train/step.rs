//! One training step over its pieces and ranks: each piece (a slice of the
//! step's fully and weakly labelled batches) is one forward and backward
//! pass, its loss weighted by its share of the whole batch, so that the
//! gradients add up to the whole batch's. Across ranks the gradients are
//! summed in buckets after the backward passes; BatchNorm's running
//! statistics are averaged over the pieces of every rank, so all ranks keep
//! identical weights and buffers and 1 rank × K pieces equals K ranks × 1.

use anyhow::Result;
use nn::loss::LossWeights;
use nn::{Ctx, Kind, Module, ModuleExt};
use tensor::Tensor;

use crate::data::{Batch, StepBatch};
use crate::dist::Ranks;
use crate::network::{Network, Precision};

/// Gradient elements per all-reduce call: big enough to run at the link's
/// bandwidth, small enough that the packing buffer stays small.
pub const BUCKET: usize = 1 << 22;

/// A step's weighted loss terms, summed over pieces and ranks (pressure,
/// F/T full, F/T weak, domain full, domain weak), and its sample counts.
#[derive(Clone, Debug)]
pub struct StepResult {
    pub terms: [f64; 5],
    pub full: usize,
    pub weak: usize,
}

impl StepResult {
    pub fn total(&self) -> f64 {
        self.terms.iter().sum()
    }
}

/// What the loss of a step needs beside the data.
pub struct StepSetup<'a> {
    pub alpha: f64,
    pub weights: &'a LossWeights,
    /// the forward context of global piece `p` (training mode, with its
    /// own dropout seed)
    pub ctx_of_piece: &'a dyn Fn(usize) -> Ctx,
    /// of the forward passes (their gradients follow it)
    pub precision: Precision,
}

/// Runs the forward and backward passes of one step and leaves the summed
/// gradients in the parameters (the caller steps the optimiser).
pub fn forward_backward(
    model: &Network,
    ranks: &Ranks,
    full: &StepBatch,
    weak: Option<&StepBatch>,
    first_piece: usize,
    s: &StepSetup,
) -> Result<StepResult> {
    let count = |b: Option<&StepBatch>| -> usize {
        b.map_or(0, |b| b.pieces.iter().flatten().map(Batch::len).sum())
    };
    let mut totals = [count(Some(full)) as f64, count(weak) as f64];
    ranks.sum_f64("the sample counts of a step", &mut totals)?;
    let (n_full, n_weak) = (totals[0], totals[1]);
    let merge = ranks.size() > 1 || full.pieces.len() > 1;
    let mut stats = merge.then(|| RunningStats::snapshot(model));
    model.zero_grad();
    let mut terms = [0f64; 5];
    for (k, piece_full) in full.pieces.iter().enumerate() {
        let piece_weak = weak.and_then(|w| w.pieces[k].as_ref());
        if piece_full.is_none() && piece_weak.is_none() {
            continue;
        }
        let mut ctx = (s.ctx_of_piece)(first_piece + k);
        let loss = s.precision.run(|| {
            piece_loss(
                model,
                piece_full.as_ref(),
                piece_weak,
                (n_full, n_weak),
                s,
                &mut ctx,
                &mut terms,
            )
        });
        loss.backward();
        if let Some(st) = &mut stats {
            st.take_piece();
        }
    }
    if let Some(st) = stats {
        st.merge(ranks)?;
    }
    if ranks.size() > 1 {
        sum_gradients(model, ranks, &mut terms)?;
    }
    Ok(StepResult {
        terms,
        full: n_full as usize,
        weak: n_weak as usize,
    })
}

/// The loss of one piece, weighted by its shares of the step's batches;
/// adds its terms' values to `terms`.
fn piece_loss(
    model: &Network,
    full: Option<&Batch>,
    weak: Option<&Batch>,
    (n_full, n_weak): (f64, f64),
    s: &StepSetup,
    ctx: &mut Ctx,
    terms: &mut [f64; 5],
) -> Tensor {
    let mut parts: Vec<(usize, Tensor, f64)> = Vec::with_capacity(5);
    if let Some(b) = full {
        let share = b.len() as f64 / n_full;
        let [p, f, d] = model.full_terms(b, s.alpha, s.weights, ctx);
        parts.extend([(0, p, share), (1, f, share), (3, d, share)]);
    }
    if let Some(b) = weak {
        let share = b.len() as f64 / n_weak;
        let [f, d] = model.weak_terms(b, s.alpha, s.weights, ctx);
        parts.extend([(2, f, share), (4, d, share)]);
    }
    parts.sort_by_key(|p| p.0);
    let mut loss: Option<Tensor> = None;
    for (slot, t, share) in parts {
        terms[slot] += share * t.item();
        // a share of 1 (the whole batch in one pass) is left out of the graph
        let t = if share == 1.0 { t } else { t.mul_scalar(share) };
        loss = Some(match loss {
            None => t,
            Some(l) => l.add(&t),
        });
    }
    loss.expect("a piece with samples has loss terms")
}

/// BatchNorm's buffers (running statistics and counters) before a step,
/// and the sum of what each piece left in them.
struct RunningStats {
    tensors: Vec<Tensor>,
    before: Vec<Vec<f64>>,
    sum: Vec<f64>,
    pieces: usize,
}

impl RunningStats {
    fn snapshot(model: &Network) -> RunningStats {
        let mut tensors = Vec::new();
        model.visit(&mut |_, t, k| {
            if k != Kind::Param {
                tensors.push(t.clone());
            }
        });
        let before: Vec<Vec<f64>> = tensors.iter().map(|t| t.to_vec_f64()).collect();
        let sum = vec![0.0; before.iter().map(Vec::len).sum()];
        RunningStats {
            tensors,
            before,
            sum,
            pieces: 0,
        }
    }

    /// Adds what this piece's passes made of the buffers, and puts the
    /// values from before the step back for the next piece.
    fn take_piece(&mut self) {
        let mut at = 0;
        for (t, b) in self.tensors.iter().zip(&self.before) {
            for (s, v) in self.sum[at..at + b.len()].iter_mut().zip(t.to_vec_f64()) {
                *s += v;
            }
            at += b.len();
            t.set_data(&Tensor::from_f64s(b, t.shape(), t.dtype()));
        }
        self.pieces += 1;
    }

    /// Sets every buffer to the mean over the pieces of all ranks.
    fn merge(mut self, ranks: &Ranks) -> Result<()> {
        self.sum.push(self.pieces as f64);
        ranks.sum_f64("BatchNorm's running statistics", &mut self.sum)?;
        let pieces = self.sum.pop().expect("the piece count");
        if pieces == 0.0 {
            return Ok(());
        }
        let mut at = 0;
        for t in &self.tensors {
            let n = t.numel();
            let mean: Vec<f64> = self.sum[at..at + n].iter().map(|s| s / pieces).collect();
            t.set_data(&Tensor::from_f64s(&mean, t.shape(), t.dtype()));
            at += n;
        }
        Ok(())
    }
}

/// Sums every trainable parameter's gradient over the ranks, in buckets,
/// and the step's loss terms with them. A gradient that no rank has stays
/// absent (the optimiser skips it, as on one rank).
fn sum_gradients(model: &Network, ranks: &Ranks, terms: &mut [f64; 5]) -> Result<()> {
    let params = model.trainable_parameters();
    let grads: Vec<Option<Tensor>> = params.iter().map(Tensor::grad).collect();
    let mut small: Vec<f64> = grads.iter().map(|g| g.is_some() as u8 as f64).collect();
    small.extend_from_slice(terms);
    ranks.sum_f64("the loss terms of a step", &mut small)?;
    terms.copy_from_slice(&small[params.len()..]);
    let mut bucket: Vec<f32> = Vec::new();
    let mut start = 0;
    while start < params.len() {
        // parameters start..end: at most BUCKET elements, or one bigger alone
        let (mut end, mut len) = (start, 0);
        while end < params.len() && (end == start || len + params[end].numel() <= BUCKET) {
            len += params[end].numel();
            end += 1;
        }
        bucket.clear();
        for (p, g) in params[start..end].iter().zip(&grads[start..end]) {
            match g {
                Some(g) => g.with_contig(|v: &[f32]| bucket.extend_from_slice(v)),
                None => bucket.resize(bucket.len() + p.numel(), 0.0),
            }
        }
        ranks.sum_f32("the gradients of a step", &mut bucket)?;
        let mut at = 0;
        for (i, p) in params.iter().enumerate().take(end).skip(start) {
            let n = p.numel();
            let g =
                (small[i] > 0.0).then(|| Tensor::from_vec(bucket[at..at + n].to_vec(), p.shape()));
            p.set_grad(g);
            at += n;
        }
        start = end;
    }
    Ok(())
}
