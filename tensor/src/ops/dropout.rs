//! Dropout and channel-wise dropout (dropout2d) with masks from a seeded
//! generator; the caller owns the generator, so runs are reproducible.

use crate::Tensor;
use crate::rng::Rng;

/// A mask of `n` values: 0 with probability `p`, else 1/(1-p).
fn mask(n: usize, p: f64, rng: &mut Rng) -> Vec<f64> {
    let keep = 1.0 - p;
    let scale = if keep > 0.0 { 1.0 / keep } else { 0.0 };
    (0..n)
        .map(|_| if rng.uniform() < keep { scale } else { 0.0 })
        .collect()
}

/// Advances `rng` exactly as a mask of `n` values would (one draw per
/// value; nothing when `train` is off or `p == 0`, as the ops draw then): a
/// caller that skips a dropout whose result nobody reads keeps every later
/// mask what it would have been.
pub fn skip_dropout_mask(n: usize, p: f64, train: bool, rng: &mut Rng) {
    if train && p != 0.0 {
        // `mask` draws one uniform per value
        for _ in 0..n {
            rng.uniform();
        }
    }
}

impl Tensor {
    /// Zeroes each element with probability `p` and scales the rest by
    /// 1/(1-p). `train = false` is the identity.
    pub fn dropout(&self, p: f64, train: bool, rng: &mut Rng) -> Tensor {
        assert!(
            (0.0..=1.0).contains(&p),
            "dropout probability {p} not in [0, 1]"
        );
        if !train || p == 0.0 {
            return self.clone();
        }
        let m = mask(self.numel(), p, rng);
        self.mul(&Tensor::from_f64s(&m, self.shape(), self.dtype()))
    }
    /// Zeroes whole channels of an `[N, C, *]` tensor with probability `p`.
    pub fn dropout2d(&self, p: f64, train: bool, rng: &mut Rng) -> Tensor {
        assert!(
            (0.0..=1.0).contains(&p),
            "dropout2d probability {p} not in [0, 1]"
        );
        assert!(
            self.rank() >= 2,
            "dropout2d: input must be [N, C, *], got {:?}",
            self.shape()
        );
        if !train || p == 0.0 {
            return self.clone();
        }
        let (n, c) = (self.dim(0), self.dim(1));
        let m = mask(n * c, p, rng);
        let mut mshape = vec![n, c];
        mshape.extend(std::iter::repeat_n(1, self.rank() - 2));
        self.mul(&Tensor::from_f64s(&m, &mshape, self.dtype()))
    }
}
