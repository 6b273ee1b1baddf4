//! Matrix products through faer. Operands are passed to faer as strided
//! views, so transposed arguments are never materialised.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::backprop::Op;
use crate::dtype::Float;
use crate::layout::{Layout, broadcast_shape};
use crate::{Tensor, with_dtype};

/// faer parallelism for one product of `flops` multiply-adds.
pub(crate) fn par_for(flops: usize) -> Par {
    if flops < (1 << 18) || rayon::current_num_threads() == 1 {
        Par::Seq
    } else {
        Par::rayon(0)
    }
}

/// A read-only faer view of `rows x cols` elements at `offset` with the given strides.
pub(crate) fn mat_ref<T: Float>(
    data: &[T],
    offset: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
) -> MatRef<'_, T> {
    if rows == 0 || cols == 0 {
        return MatRef::from_row_major_slice(&[], rows, cols);
    }
    let last = offset + (rows - 1) * rs + (cols - 1) * cs;
    assert!(last < data.len(), "internal: matrix view out of bounds");
    // SAFETY: every element the view can address, offset + i*rs + j*cs for
    // i < rows, j < cols, is at most `last`, which was checked to lie inside
    // `data`; the returned view borrows `data` immutably for its lifetime.
    unsafe {
        MatRef::from_raw_parts(
            data.as_ptr().add(offset),
            rows,
            cols,
            rs as isize,
            cs as isize,
        )
    }
}

/// Below this many contiguous columns a row-major product is computed
/// column-major and transposed (see `gemm`).
pub(crate) const NARROW: usize = 64;
/// ... when the inner dimension is at least this long (shorter ones are
/// memory-bound either way).
pub(crate) const NARROW_MIN_K: usize = 16;

/// `dst (m x n, row-major) (+)= a * b`.
///
/// faer's micro-kernels tile the destination's contiguous dimension (96
/// rows on AVX-512); for a row-major `dst` that is `n`. Convolutions at
/// small spatial sizes give `n` = 4..16 output pixels against hundreds of
/// channels in `m`, where the row-major product runs 1-of-6-vector tiles.
/// Then the product goes into a column-major scratch (tiled over `m`) and
/// is transposed into `dst`: m*n copies against m*n*k multiply-adds.
pub(crate) fn gemm<T: Float>(
    dst: &mut [T],
    m: usize,
    n: usize,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    accumulate: bool,
    par: Par,
) {
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    if n > 0 && n < NARROW && m >= 2 * n && a.ncols() >= NARROW_MIN_K {
        let mut t = vec![T::ZERO; m * n];
        let tm = MatMut::from_column_major_slice_mut(&mut t, m, n);
        faer::linalg::matmul::matmul(tm, Accum::Replace, a, b, T::ONE, par);
        for (i, row) in dst.chunks_exact_mut(n).enumerate() {
            for (j, d) in row.iter_mut().enumerate() {
                let v = t[j * m + i];
                *d = if accumulate { *d + v } else { v };
            }
        }
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(dst, m, n);
    faer::linalg::matmul::matmul(dst, acc, a, b, T::ONE, par);
}

impl Tensor {
    /// Matrix product over the last two dims, batch dims broadcast
    /// (`[.., m, k] x [.., k, n] -> [.., m, n]`).
    pub fn matmul(&self, rhs: &Tensor) -> Tensor {
        let (a, b) = (self, rhs);
        assert_eq!(a.dtype(), b.dtype(), "matmul: dtype mismatch");
        assert!(
            a.rank() >= 2 && b.rank() >= 2,
            "matmul needs rank >= 2, got {:?} x {:?}",
            a.shape(),
            b.shape()
        );
        let (ra, rb) = (a.rank(), b.rank());
        let (m, k, k2, n) = (
            a.shape()[ra - 2],
            a.shape()[ra - 1],
            b.shape()[rb - 2],
            b.shape()[rb - 1],
        );
        assert_eq!(
            k,
            k2,
            "matmul: inner dims differ, {:?} x {:?}",
            a.shape(),
            b.shape()
        );
        let batch =
            broadcast_shape(&a.shape()[..ra - 2], &b.shape()[..rb - 2]).unwrap_or_else(|| {
                panic!(
                    "matmul: batch dims of {:?} and {:?} do not broadcast",
                    a.shape(),
                    b.shape()
                )
            });
        let bl = |t: &Tensor| -> Layout {
            let mut s = batch.clone();
            s.extend_from_slice(&t.shape()[t.rank() - 2..]);
            t.layout().broadcast_to(&s).expect("checked")
        };
        let (la, lb) = (bl(a), bl(b));
        let nb: usize = batch.iter().product();
        let mut out_shape = batch.clone();
        out_shape.extend([m, n]);
        let storage = with_dtype!(a.dtype(), T, {
            let (sa, sb) = (a.storage(), b.storage());
            let (da, db) = (T::slice(&sa), T::slice(&sb));
            let offs = |l: &Layout, i: usize| -> usize {
                let (mut rem, mut o) = (i, l.offset);
                for d in (0..batch.len()).rev() {
                    o += (rem % batch[d]) * l.strides[d];
                    rem /= batch[d];
                }
                o
            };
            let r = batch.len();
            let one = |i: usize, dst: &mut [T], par: Par| {
                let am = mat_ref(da, offs(&la, i), m, k, la.strides[r], la.strides[r + 1]);
                let bm = mat_ref(db, offs(&lb, i), k, n, lb.strides[r], lb.strides[r + 1]);
                gemm(dst, m, n, am, bm, false, par);
            };
            let mut out = vec![T::ZERO; nb * m * n];
            if m * n > 0 {
                if nb >= 2 * rayon::current_num_threads() {
                    out.par_chunks_mut(m * n)
                        .enumerate()
                        .for_each(|(i, d)| one(i, d, Par::Seq));
                } else {
                    for (i, d) in out.chunks_mut(m * n).enumerate() {
                        one(i, d, par_for(m * n * k));
                    }
                }
            }
            T::wrap(out)
        });
        Tensor::from_result(storage, &out_shape, &[a, b], || {
            Op::Matmul(a.clone(), b.clone())
        })
    }
}

pub(crate) fn matmul_backward(a: &Tensor, b: &Tensor, g: &Tensor) -> (Tensor, Tensor) {
    let ga = g.matmul(&b.t()).sum_to(a.shape());
    let gb = a.t().matmul(g).sum_to(b.shape());
    (ga, gb)
}
