//! softmax / log_softmax along a dimension (fused, stable), and the losses
//! built on them: cross-entropy with class indices or per-element
//! probability targets, and MSE.

use rayon::prelude::*;

use crate::dtype::Float;
use crate::node::{Backward, Saved, saved};
use crate::{Tensor, with_dtype};

/// (outer, len, inner) around `dim`.
fn split3(shape: &[usize], dim: usize) -> (usize, usize, usize) {
    assert!(
        dim < shape.len(),
        "softmax: dim {dim} out of range for {shape:?}"
    );
    (
        shape[..dim].iter().product(),
        shape[dim],
        shape[dim + 1..].iter().product(),
    )
}

/// Runs `f(values along dim) -> results` for every lane along `dim`.
fn per_lane<T: Float>(
    x: &[T],
    shape: &[usize],
    dim: usize,
    f: impl Fn(&[T], &mut [T]) + Sync,
) -> Vec<T> {
    let (_, len, inner) = split3(shape, dim);
    let mut out = vec![T::ZERO; x.len()];
    if len * inner == 0 {
        return out;
    }
    out.par_chunks_mut(len * inner)
        .zip(x.par_chunks(len * inner))
        .for_each(|(o, xi)| {
            let mut lane = vec![T::ZERO; len];
            let mut res = vec![T::ZERO; len];
            for k in 0..inner {
                for i in 0..len {
                    lane[i] = xi[i * inner + k];
                }
                f(&lane, &mut res);
                for i in 0..len {
                    o[i * inner + k] = res[i];
                }
            }
        });
    out
}

fn log_softmax_lane<T: Float>(x: &[T], out: &mut [T]) {
    let m = x.iter().fold(T::NEG_INFINITY, |a, &b| a.max(b));
    let s: f64 = x.iter().map(|&v| (v - m).exp().to_f64()).sum();
    let lse = m + T::from_f64(s.ln());
    for (o, &v) in out.iter_mut().zip(x) {
        *o = v - lse;
    }
}

impl Tensor {
    pub fn softmax(&self, dim: usize) -> Tensor {
        let storage = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            T::wrap(per_lane(&x, self.shape(), dim, |l, o| {
                log_softmax_lane(l, o);
                o.iter_mut().for_each(|v| *v = v.exp());
            }))
        });
        Tensor::from_result(storage, self.shape(), &[self], |y| Softmax {
            y: saved(y),
            dim,
        })
    }
    pub fn log_softmax(&self, dim: usize) -> Tensor {
        let storage = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            T::wrap(per_lane(&x, self.shape(), dim, log_softmax_lane))
        });
        Tensor::from_result(storage, self.shape(), &[self], |y| LogSoftmax {
            y: saved(y),
            dim,
        })
    }

    /// `F.cross_entropy(logits, target)` with class indices: logits
    /// `[N, C, *]`, `target` the class of every `[N, *]` position (row-major),
    /// mean over those positions.
    pub fn cross_entropy(&self, target: &[usize]) -> Tensor {
        assert!(
            self.rank() >= 2,
            "cross_entropy: logits must be [N, C, *], got {:?}",
            self.shape()
        );
        let (n, c) = (self.dim(0), self.dim(1));
        let s: usize = self.shape()[2..].iter().product();
        assert_eq!(
            target.len(),
            n * s,
            "cross_entropy: {} targets for logits {:?}",
            target.len(),
            self.shape()
        );
        let mut onehot = vec![0f64; n * c * s];
        for (pos, &t) in target.iter().enumerate() {
            assert!(
                t < c,
                "cross_entropy: target class {t} out of range for {c} classes"
            );
            let (ni, si) = (pos / s, pos % s);
            onehot[(ni * c + t) * s + si] = 1.0;
        }
        let mask = Tensor::from_f64s(&onehot, self.shape(), self.dtype());
        self.cross_entropy_soft(&mask)
    }

    /// `F.cross_entropy(logits, target)` with per-element class
    /// probabilities (`target` shaped like the logits, rows need not sum to
    /// 1): `-sum_c target * log_softmax(logits)`, mean over `[N, *]`.
    pub fn cross_entropy_soft(&self, target: &Tensor) -> Tensor {
        assert_eq!(
            self.shape(),
            target.shape(),
            "cross_entropy: target shape {:?} != logits {:?}",
            target.shape(),
            self.shape()
        );
        let positions = self.numel() / self.dim(1).max(1);
        self.log_softmax(1)
            .mul(target)
            .sum_all()
            .mul_scalar(-1.0 / positions as f64)
    }

    /// `F.mse_loss(self, target)` (mean reduction).
    pub fn mse_loss(&self, target: &Tensor) -> Tensor {
        self.sub(target).sqr().mean_all()
    }
}

// ---- gradient rules: the output `y` ----

struct Softmax {
    y: Saved,
    dim: usize,
}
impl Backward for Softmax {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let y = &self.y.get();
        let s = y.mul(g).sum(&[self.dim], true);
        vec![Some(y.mul(&g.sub(&s)))]
    }
}

struct LogSoftmax {
    y: Saved,
    dim: usize,
}
impl Backward for LogSoftmax {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let s = g.sum(&[self.dim], true);
        vec![Some(g.sub(&self.y.get().exp().mul(&s)))]
    }
}
