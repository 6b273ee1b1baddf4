//! Shape ops. reshape (of a contiguous tensor), permute, narrow, expand,
//! squeeze/unsqueeze and split/chunk are views that share storage;
//! index_select, cat/stack and contiguous copy.

use crate::bf16::Bf16;
use crate::dtype::{DType, Float, Storage};
use crate::layout::{Layout, walk};
use crate::node::Backward;
use crate::tensor::gather;
use crate::{Tensor, with_dtype, with_element};

/// Resolves a dimension given as `isize` (negative counts from the end).
pub fn norm_dim(d: isize, rank: usize) -> usize {
    let r = rank as isize;
    let v = if d < 0 { d + r } else { d };
    assert!(
        v >= 0 && v < r.max(1),
        "dimension {d} out of range for rank {rank}"
    );
    v as usize
}

impl Tensor {
    /// Same elements, new shape. A view when the tensor is contiguous,
    /// otherwise a copy (PyTorch's `reshape`).
    pub fn reshape(&self, shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        assert_eq!(
            n,
            self.numel(),
            "reshape: cannot view {:?} ({} elements) as {:?}",
            self.shape(),
            self.numel(),
            shape
        );
        if self.shape() == shape {
            return self.clone();
        }
        let src = if self.is_contiguous() {
            self.clone()
        } else {
            self.contiguous()
        };
        let layout = Layout {
            offset: src.layout().offset,
            ..Layout::contiguous(shape)
        };
        src.view(layout, || Reshape(src.shape().to_vec()))
    }
    /// Flattens dims `start..=end` into one.
    pub fn flatten(&self, start: usize, end: usize) -> Tensor {
        let s = self.shape();
        let mut shape = s[..start].to_vec();
        shape.push(s[start..=end].iter().product());
        shape.extend_from_slice(&s[end + 1..]);
        self.reshape(&shape)
    }
    pub fn unsqueeze(&self, dim: usize) -> Tensor {
        let mut shape = self.shape().to_vec();
        assert!(
            dim <= shape.len(),
            "unsqueeze: dim {dim} out of range for rank {}",
            shape.len()
        );
        shape.insert(dim, 1);
        let mut strides = self.strides().to_vec();
        let st = if dim < strides.len() {
            strides[dim] * self.shape()[dim]
        } else {
            1
        };
        strides.insert(dim, st);
        let layout = Layout {
            shape,
            strides,
            offset: self.layout().offset,
        };
        self.view(layout, || Reshape(self.shape().to_vec()))
    }
    pub fn squeeze(&self, dim: usize) -> Tensor {
        assert_eq!(
            self.shape()[dim],
            1,
            "squeeze: dim {dim} of {:?} is not 1",
            self.shape()
        );
        let mut l = self.layout().clone();
        l.shape.remove(dim);
        l.strides.remove(dim);
        self.view(l, || Reshape(self.shape().to_vec()))
    }
    /// Reorders dimensions: output dim i is input dim `perm[i]`.
    pub fn permute(&self, perm: &[usize]) -> Tensor {
        let r = self.rank();
        let mut seen = vec![false; r];
        assert_eq!(perm.len(), r, "permute: {perm:?} for rank {r}");
        for &p in perm {
            assert!(
                p < r && !seen[p],
                "permute: {perm:?} is not a permutation of 0..{r}"
            );
            seen[p] = true;
        }
        let l = self.layout();
        let layout = Layout {
            shape: perm.iter().map(|&p| l.shape[p]).collect(),
            strides: perm.iter().map(|&p| l.strides[p]).collect(),
            offset: l.offset,
        };
        self.view(layout, || Permute(perm.to_vec()))
    }
    pub fn transpose(&self, a: usize, b: usize) -> Tensor {
        let mut perm: Vec<usize> = (0..self.rank()).collect();
        perm.swap(a, b);
        self.permute(&perm)
    }
    /// Transpose of the last two dims.
    pub fn t(&self) -> Tensor {
        let r = self.rank();
        assert!(r >= 2, "t() needs rank >= 2");
        self.transpose(r - 2, r - 1)
    }
    /// Elements `start..start+len` along `dim` (a view).
    pub fn narrow(&self, dim: usize, start: usize, len: usize) -> Tensor {
        assert!(
            dim < self.rank(),
            "narrow: dim {dim} out of range for {:?}",
            self.shape()
        );
        assert!(
            start + len <= self.shape()[dim],
            "narrow: {start}..{} out of range for dim {dim} of {:?}",
            start + len,
            self.shape()
        );
        let mut l = self.layout().clone();
        l.offset += start * l.strides[dim];
        l.shape[dim] = len;
        self.view(l, || Narrow {
            shape: self.shape().to_vec(),
            dim,
            start,
        })
    }
    /// Broadcasts to `shape` without copying (stride 0 on expanded dims).
    pub fn expand(&self, shape: &[usize]) -> Tensor {
        if self.shape() == shape {
            return self.clone();
        }
        let l = self.layout().broadcast_to(shape).unwrap_or_else(|| {
            panic!("expand: {:?} cannot broadcast to {:?}", self.shape(), shape)
        });
        self.view(l, || Expand(self.shape().to_vec()))
    }
    pub fn broadcast_as(&self, shape: &[usize]) -> Tensor {
        self.expand(shape)
    }
    /// Pieces of `size` along `dim` (the last may be shorter); views.
    pub fn split(&self, size: usize, dim: usize) -> Vec<Tensor> {
        assert!(size > 0, "split: size must be positive");
        let n = self.shape()[dim];
        (0..n)
            .step_by(size)
            .map(|s| self.narrow(dim, s, size.min(n - s)))
            .collect()
    }
    /// `chunks` pieces along `dim` as PyTorch's `chunk` (views).
    pub fn chunk(&self, chunks: usize, dim: usize) -> Vec<Tensor> {
        let n = self.shape()[dim];
        self.split(n.div_ceil(chunks.max(1)).max(1), dim)
    }
    /// A contiguous copy, or `self` when already contiguous.
    pub fn contiguous(&self) -> Tensor {
        if self.is_contiguous() {
            return self.clone();
        }
        let storage = with_element!(
            self.dtype(),
            T,
            T::wrap(gather(T::slice(&self.storage()), self.layout()))
        );
        Tensor::from_result(storage, self.shape(), &[self], |_| {
            Reshape(self.shape().to_vec())
        })
    }
    /// Converts to another dtype (differentiable: the gradient comes back
    /// in this tensor's dtype). To bf16: rounded to nearest, ties to even
    /// (from f64 through f32, as PyTorch does).
    pub fn to_dtype(&self, dtype: DType) -> Tensor {
        if dtype == self.dtype() {
            return self.clone();
        }
        if let Some(order) = dense_order(self) {
            // a permuted view of dense values (a transposed weight):
            // converted as stored and viewed permuted again, instead of
            // through a strided gather (4 % of the 64² bf16 step)
            return self
                .permute(&order)
                .to_dtype(dtype)
                .permute(&inverse_permutation(&order));
        }
        let storage = match (self.dtype(), dtype) {
            (DType::F32, DType::BF16) => {
                Storage::BF16(self.with_contig(|s: &[f32]| crate::bf16::round_slice(s)))
            }
            (DType::BF16, DType::F32) => {
                Storage::F32(self.with_contig(|s: &[Bf16]| crate::bf16::widen_slice(s)))
            }
            (DType::F64, DType::BF16) => {
                let v: Vec<f32> = self.to_vec_f64().iter().map(|&x| x as f32).collect();
                Storage::BF16(crate::bf16::round_slice(&v))
            }
            _ => {
                let v = self.to_vec_f64();
                with_dtype!(
                    dtype,
                    T,
                    T::wrap(v.iter().map(|&x| T::from_f64(x)).collect())
                )
            }
        };
        Tensor::from_result(storage, self.shape(), &[self], |_| Cast(self.dtype()))
    }
    /// Rows `indices` along `dim` (a copy).
    pub fn index_select(&self, dim: usize, indices: &[usize]) -> Tensor {
        let n = self.shape()[dim];
        for &i in indices {
            assert!(
                i < n,
                "index_select: index {i} out of range for dim {dim} of size {n}"
            );
        }
        let parts: Vec<Tensor> =
            crate::no_grad(|| indices.iter().map(|&i| self.narrow(dim, i, 1)).collect());
        let out = crate::no_grad(|| Tensor::cat(&parts, dim));
        let mut shape = self.shape().to_vec();
        shape[dim] = indices.len();
        let storage = (*out.storage()).clone();
        let idx = indices.to_vec();
        Tensor::from_result(storage, &shape, &[self], |_| IndexSelect {
            shape: self.shape().to_vec(),
            dim,
            idx,
        })
    }
    /// Concatenates along `dim`; shapes must agree elsewhere.
    pub fn cat(ts: &[Tensor], dim: usize) -> Tensor {
        assert!(!ts.is_empty(), "cat of no tensors");
        let first = &ts[0];
        let mut shape = first.shape().to_vec();
        assert!(
            dim < shape.len(),
            "cat: dim {dim} out of range for {:?}",
            shape
        );
        shape[dim] = 0;
        for t in ts {
            assert_eq!(t.dtype(), first.dtype(), "cat: dtype mismatch");
            assert_eq!(
                t.rank(),
                first.rank(),
                "cat: rank mismatch {:?} vs {:?}",
                t.shape(),
                first.shape()
            );
            for d in 0..t.rank() {
                assert!(
                    d == dim || t.shape()[d] == first.shape()[d],
                    "cat: {:?} vs {:?} along dim {dim}",
                    t.shape(),
                    first.shape()
                );
            }
            shape[dim] += t.shape()[dim];
        }
        let storage = with_dtype!(first.dtype(), T, {
            let mut out = vec![T::ZERO; shape.iter().product()];
            let dst_full = Layout::contiguous(&shape);
            let mut start = 0;
            for t in ts {
                let mut dst = dst_full.clone();
                dst.offset = start * dst.strides[dim];
                dst.shape[dim] = t.shape()[dim];
                copy_into(T::slice(&t.storage()), t.layout(), &mut out, &dst);
                start += t.shape()[dim];
            }
            T::wrap(out)
        });
        let refs: Vec<&Tensor> = ts.iter().collect();
        Tensor::from_result(storage, &shape, &refs, |_| Cat {
            dim,
            sizes: ts.iter().map(|t| t.shape()[dim]).collect(),
        })
    }
    /// Stacks along a new dimension `dim`.
    pub fn stack(ts: &[Tensor], dim: usize) -> Tensor {
        let us: Vec<Tensor> = ts.iter().map(|t| t.unsqueeze(dim)).collect();
        Tensor::cat(&us, dim)
    }
}

/// Copies the elements of view `src` into view `dst` (same shape).
pub(crate) fn copy_into<T: Float>(src: &[T], ls: &Layout, dst: &mut [T], ld: &Layout) {
    debug_assert_eq!(ls.shape, ld.shape);
    walk(
        &ls.shape,
        &[&ls.strides, &ld.strides],
        &[ls.offset, ld.offset],
        |o, n, s| {
            for i in 0..n {
                dst[o[1] + i * s[1]] = src[o[0] + i * s[0]];
            }
        },
    );
}

/// Adds the elements of view `src` into view `dst`.
pub(crate) fn add_into<T: Float>(src: &[T], ls: &Layout, dst: &mut [T], ld: &Layout) {
    walk(
        &ls.shape,
        &[&ls.strides, &ld.strides],
        &[ls.offset, ld.offset],
        |o, n, s| {
            for i in 0..n {
                dst[o[1] + i * s[1]] += src[o[0] + i * s[0]];
            }
        },
    );
}

fn narrow_backward(g: &Tensor, in_shape: &[usize], dim: usize, start: usize) -> Tensor {
    let storage = with_dtype!(g.dtype(), T, {
        let mut out = vec![T::ZERO; in_shape.iter().product()];
        let mut dst = Layout::contiguous(in_shape);
        dst.offset = start * dst.strides[dim];
        dst.shape[dim] = g.shape()[dim];
        copy_into(T::slice(&g.storage()), g.layout(), &mut out, &dst);
        T::wrap(out)
    });
    Tensor::new_contig(storage, in_shape)
}

fn index_select_backward(g: &Tensor, in_shape: &[usize], dim: usize, idx: &[usize]) -> Tensor {
    let storage = with_dtype!(g.dtype(), T, {
        let mut out = vec![T::ZERO; in_shape.iter().product()];
        let full = Layout::contiguous(in_shape);
        let gs = g.storage();
        for (k, &i) in idx.iter().enumerate() {
            let mut src = g.layout().clone();
            src.offset += k * src.strides[dim];
            src.shape[dim] = 1;
            let mut dst = full.clone();
            dst.offset = i * dst.strides[dim];
            dst.shape[dim] = 1;
            add_into(T::slice(&gs), &src, &mut out, &dst);
        }
        T::wrap(out)
    });
    Tensor::new_contig(storage, in_shape)
}

// ---- gradient rules ----

/// reshape, squeeze/unsqueeze and contiguous copy: the input's shape.
struct Reshape(Vec<usize>);
impl Backward for Reshape {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(g.reshape(&self.0))]
    }
}

/// Gradient rule: the gradient in the source's dtype, but f32 for a bf16
/// source (gradients are summed, and bf16 has no arithmetic).
struct Cast(DType);
impl Backward for Cast {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let to = if self.0 == DType::BF16 {
            DType::F32
        } else {
            self.0
        };
        vec![Some(g.to_dtype(to))]
    }
}

struct Permute(Vec<usize>);
impl Backward for Permute {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(g.permute(&inverse_permutation(&self.0)))]
    }
}

/// The order that undoes `permute(order)`.
fn inverse_permutation(order: &[usize]) -> Vec<usize> {
    let mut inv = vec![0; order.len()];
    for (i, &p) in order.iter().enumerate() {
        inv[p] = i;
    }
    inv
}

struct Narrow {
    shape: Vec<usize>,
    dim: usize,
    start: usize,
}
impl Backward for Narrow {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(narrow_backward(g, &self.shape, self.dim, self.start))]
    }
}

struct Expand(Vec<usize>);
impl Backward for Expand {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(g.sum_to(&self.0))]
    }
}

struct IndexSelect {
    shape: Vec<usize>,
    dim: usize,
    idx: Vec<usize>,
}
impl Backward for IndexSelect {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(index_select_backward(
            g,
            &self.shape,
            self.dim,
            &self.idx,
        ))]
    }
}

/// The input sizes along `dim`.
struct Cat {
    dim: usize,
    sizes: Vec<usize>,
}
impl Backward for Cat {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        let mut start = 0;
        self.sizes
            .iter()
            .zip(needs)
            .map(|(&n, &need)| {
                let gi = need.then(|| g.narrow(self.dim, start, n));
                start += n;
                gi
            })
            .collect()
    }
}

/// For a view that is not contiguous but whose dims, reordered, are (a
/// transpose or permutation of dense values), that order of its dims.
fn dense_order(t: &Tensor) -> Option<Vec<usize>> {
    if t.is_contiguous() {
        return None;
    }
    let mut order: Vec<usize> = (0..t.rank()).collect();
    // descending strides; size-1 dims' strides say nothing, last
    order.sort_by_key(|&d| (t.shape()[d] == 1, std::cmp::Reverse(t.strides()[d])));
    let l = t.layout();
    let reordered = Layout {
        shape: order.iter().map(|&d| l.shape[d]).collect(),
        strides: order.iter().map(|&d| l.strides[d]).collect(),
        offset: l.offset,
    };
    reordered.is_contiguous().then_some(order)
}
