//! Reductions over any set of dimensions: sum, mean, var, max/argmax,
//! logsumexp, and `sum_to` (the adjoint of broadcasting).

use rayon::prelude::*;

use crate::dtype::Float;
use crate::node::Backward;
use crate::{Tensor, with_dtype};

/// The reduced dims sorted and deduplicated, the kept dims, and the output shape.
fn plan(shape: &[usize], dims: &[usize], keepdim: bool) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let mut red: Vec<usize> = dims.to_vec();
    red.sort_unstable();
    red.dedup();
    for &d in &red {
        assert!(
            d < shape.len().max(1),
            "reduce: dim {d} out of range for shape {shape:?}"
        );
    }
    let kept: Vec<usize> = (0..shape.len()).filter(|d| !red.contains(d)).collect();
    let out: Vec<usize> = if keepdim {
        (0..shape.len())
            .map(|d| if red.contains(&d) { 1 } else { shape[d] })
            .collect()
    } else {
        kept.iter().map(|&d| shape[d]).collect()
    };
    (red, kept, out)
}

/// Rows of the tensor with the reduced dims last: `(rows, row_len, data)`.
fn rows_of<T: Float>(x: &Tensor, red: &[usize], kept: &[usize]) -> (usize, usize, Vec<T>) {
    let perm: Vec<usize> = kept.iter().chain(red).copied().collect();
    let r: usize = red.iter().map(|&d| x.shape()[d]).product();
    let rows: usize = kept.iter().map(|&d| x.shape()[d]).product();
    let data = crate::no_grad(|| x.permute(&perm).to_vec::<T>());
    (rows, r, data)
}

/// Applies `f(row) -> value` to every row in parallel.
fn per_row<T: Float>(
    data: &[T],
    rows: usize,
    r: usize,
    f: impl Fn(&[T]) -> T + Sync + Send,
) -> Vec<T> {
    if r == 0 {
        return (0..rows).map(|_| f(&[])).collect();
    }
    data.par_chunks(r)
        .with_min_len((1 << 14) / r.max(1) + 1)
        .map(f)
        .collect()
}

/// When the kept dims are one block `[k0, k1)` and the reduced dims after
/// it span at least 16 values: `(lead, rows, inner)`, each output's row
/// being `lead` segments of `inner` contiguous values of the row-major
/// input. `None` for other patterns (or nothing kept), which take the copy
/// `rows_of` makes.
fn segmented(shape: &[usize], kept: &[usize]) -> Option<(usize, usize, usize)> {
    let (&k0, &k1) = (kept.first()?, kept.last()?);
    let inner: usize = shape[k1 + 1..].iter().product();
    (k1 - k0 + 1 == kept.len() && inner >= 16).then(|| {
        (
            shape[..k0].iter().product(),
            shape[k0..=k1].iter().product(),
            inner,
        )
    })
}

/// The sums over the segments of `segmented`, in the order `rows_of` puts
/// the values (so the f64 sums are the same), without its copy.
fn sum_segments<T: Float>(x: &[T], (lead, rows, inner): (usize, usize, usize)) -> Vec<T> {
    let sum = |q: usize| {
        // one running sum in row order, from -0.0 as `Iterator::sum` starts
        let acc = (0..lead).fold(-0.0f64, |acc, l| {
            let at = (l * rows + q) * inner;
            x[at..at + inner].iter().fold(acc, |a, v| a + v.to_f64())
        });
        T::from_f64(acc)
    };
    (0..rows).into_par_iter().map(sum).collect()
}

/// Sum in f64 (f32 inputs would lose digits over long rows).
fn sum_row<T: Float>(row: &[T]) -> T {
    T::from_f64(row.iter().map(|v| v.to_f64()).sum::<f64>())
}

impl Tensor {
    pub fn sum(&self, dims: &[usize], keepdim: bool) -> Tensor {
        let (red, kept, out_shape) = plan(self.shape(), dims, keepdim);
        let storage = with_dtype!(self.dtype(), T, {
            if let Some(seg) = segmented(self.shape(), &kept) {
                T::wrap(self.with_contig(|x: &[T]| sum_segments(x, seg)))
            } else {
                let (rows, r, data) = rows_of::<T>(self, &red, &kept);
                T::wrap(per_row(&data, rows, r, sum_row))
            }
        });
        Tensor::from_result(storage, &out_shape, &[self], |_| Sum {
            shape: self.shape().to_vec(),
            dims: red,
        })
    }
    pub fn sum_all(&self) -> Tensor {
        let dims: Vec<usize> = (0..self.rank()).collect();
        self.sum(&dims, false)
    }
    pub fn mean(&self, dims: &[usize], keepdim: bool) -> Tensor {
        let (red, _, _) = plan(self.shape(), dims, keepdim);
        let n: usize = red.iter().map(|&d| self.shape()[d]).product();
        self.sum(&red, keepdim).mul_scalar(1.0 / n as f64)
    }
    pub fn mean_all(&self) -> Tensor {
        let dims: Vec<usize> = (0..self.rank()).collect();
        self.mean(&dims, false)
    }
    /// Variance over `dims`: divides by n - 1 when `unbiased`, else by n.
    pub fn var(&self, dims: &[usize], unbiased: bool, keepdim: bool) -> Tensor {
        let (red, _, _) = plan(self.shape(), dims, keepdim);
        let n: usize = red.iter().map(|&d| self.shape()[d]).product();
        let centered = self.sub(&self.mean(&red, true));
        let denom = if unbiased { n as f64 - 1.0 } else { n as f64 };
        centered.sqr().sum(&red, keepdim).mul_scalar(1.0 / denom)
    }
    /// Maximum over `dims`; the gradient flows to the first maximal element.
    pub fn max(&self, dims: &[usize], keepdim: bool) -> Tensor {
        self.max_with_indices(dims, keepdim).0
    }
    /// Maximum over `dims` and, per output element, the flat row-major index
    /// of the maximum within the input.
    pub fn max_with_indices(&self, dims: &[usize], keepdim: bool) -> (Tensor, Vec<usize>) {
        let (red, kept, out_shape) = plan(self.shape(), dims, keepdim);
        let shape = self.shape().to_vec();
        let (storage, flat) = with_dtype!(self.dtype(), T, {
            let (rows, r, data) = rows_of::<T>(self, &red, &kept);
            assert!(r > 0, "max over an empty dimension");
            let args: Vec<usize> = data
                .par_chunks(r)
                .map(|row| {
                    let mut best = 0;
                    for (i, &v) in row.iter().enumerate() {
                        if v > row[best] || (v.is_nan() && !row[best].is_nan()) {
                            best = i;
                        }
                    }
                    best
                })
                .collect();
            let vals: Vec<T> = args
                .iter()
                .enumerate()
                .map(|(row, &a)| data[row * r + a])
                .collect();
            // flat input index of (row over kept dims, arg over reduced dims)
            let strides = crate::layout::contiguous_strides(&shape);
            let flat: Vec<usize> = (0..rows)
                .map(|row| {
                    let (mut rem, mut f) = (row, 0);
                    for &d in kept.iter().rev() {
                        f += (rem % shape[d]) * strides[d];
                        rem /= shape[d];
                    }
                    let mut rem = args[row];
                    for &d in red.iter().rev() {
                        f += (rem % shape[d]) * strides[d];
                        rem /= shape[d];
                    }
                    f
                })
                .collect();
            (T::wrap(vals), flat)
        });
        let idx = flat.clone();
        (
            Tensor::from_result(storage, &out_shape, &[self], |_| Max {
                shape: self.shape().to_vec(),
                idx,
            }),
            flat,
        )
    }
    /// Index of the maximum along `dim` for every other position (row-major
    /// over the output shape).
    pub fn argmax(&self, dim: usize) -> Vec<usize> {
        let (red, kept, _) = plan(self.shape(), &[dim], false);
        with_dtype!(self.dtype(), T, {
            let (_, r, data) = rows_of::<T>(self, &red, &kept);
            data.chunks(r)
                .map(|row| {
                    let mut best = 0;
                    for (i, &v) in row.iter().enumerate() {
                        if v > row[best] {
                            best = i;
                        }
                    }
                    best
                })
                .collect()
        })
    }
    /// `log(sum(exp(x)))` over `dims`, computed stably.
    pub fn logsumexp(&self, dims: &[usize], keepdim: bool) -> Tensor {
        let m = self.max(dims, true).detach();
        let s = self.sub(&m).exp().sum(dims, true).log().add(&m);
        if keepdim {
            s
        } else {
            let (_, _, out_shape) = plan(self.shape(), dims, false);
            s.reshape(&out_shape)
        }
    }
    /// Sums a broadcast result back down to `shape` (the adjoint of `expand`).
    pub fn sum_to(&self, shape: &[usize]) -> Tensor {
        if self.shape() == shape {
            return self.clone();
        }
        let lead = self.rank() - shape.len();
        let mut dims: Vec<usize> = (0..lead).collect();
        for (i, &d) in shape.iter().enumerate() {
            if d == 1 && self.shape()[lead + i] != 1 {
                dims.push(lead + i);
            }
        }
        self.sum(&dims, true).reshape(shape)
    }
}

/// Independent f64 partial sums: the add chain no longer bounds the loop
/// (one add per lane every few cycles), the accuracy stays f64's; only
/// the order of the additions differs from one running sum.
pub const LANES: usize = 32;

/// Σ x, in f64.
#[inline(always)]
pub(crate) fn sum_f64<T: Float>(x: &[T]) -> f64 {
    let mut acc = [0f64; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v.to_f64();
        }
    }
    let tail: f64 = it.remainder().iter().map(|v| v.to_f64()).sum();
    acc.iter().sum::<f64>() + tail
}

/// Σ (x - m)², in f64.
#[inline(always)]
pub(crate) fn sum_sq_dev<T: Float>(x: &[T], m: f64) -> f64 {
    let mut acc = [0f64; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for (a, v) in acc.iter_mut().zip(c) {
            let d = v.to_f64() - m;
            *a += d * d;
        }
    }
    let tail: f64 = it
        .remainder()
        .iter()
        .map(|v| (v.to_f64() - m).powi(2))
        .sum();
    acc.iter().sum::<f64>() + tail
}

/// (Σ g', Σ g' (x - m)), in f64, where g' is `g` where `keep(x)` holds
/// and zero elsewhere (a fused ReLU's mask, remade from `x`).
#[inline(always)]
pub(crate) fn sum_and_dot_dev<T: Float>(
    g: &[T],
    x: &[T],
    m: f64,
    keep: impl Fn(T) -> bool,
) -> (f64, f64) {
    let kept = |gv: T, xv: T| if keep(xv) { gv.to_f64() } else { 0.0 };
    let (mut sg, mut sgx) = ([0f64; LANES], [0f64; LANES]);
    let (mut gi, mut xi) = (g.chunks_exact(LANES), x.chunks_exact(LANES));
    for (gc, xc) in (&mut gi).zip(&mut xi) {
        for l in 0..LANES {
            let gv = kept(gc[l], xc[l]);
            sg[l] += gv;
            sgx[l] += gv * (xc[l].to_f64() - m);
        }
    }
    let (mut tg, mut tgx) = (0f64, 0f64);
    for (&gv, &xv) in gi.remainder().iter().zip(xi.remainder()) {
        let gv = kept(gv, xv);
        tg += gv;
        tgx += gv * (xv.to_f64() - m);
    }
    (sg.iter().sum::<f64>() + tg, sgx.iter().sum::<f64>() + tgx)
}

// ---- gradient rules ----

struct Sum {
    shape: Vec<usize>,
    dims: Vec<usize>,
}
impl Backward for Sum {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let mut keep = self.shape.clone();
        for &d in &self.dims {
            keep[d] = 1;
        }
        vec![Some(g.reshape(&keep).expand(&self.shape))]
    }
}

/// The flat row-major index into the input of each selected element.
struct Max {
    shape: Vec<usize>,
    idx: Vec<usize>,
}
impl Backward for Max {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let storage = with_dtype!(g.dtype(), T, {
            let gs = g.contig::<T>();
            let mut out = vec![T::ZERO; self.shape.iter().product()];
            for (&i, &v) in self.idx.iter().zip(gs.iter()) {
                out[i] += v;
            }
            T::wrap(out)
        });
        vec![Some(Tensor::new_contig(storage, &self.shape))]
    }
}
