//! Matrix products: our packed f32 kernel (`packed/`) where the CPU has
//! AVX2 + FMA or AVX-512, faer otherwise and for f64. Operands are strided views, so
//! transposed arguments are never materialised.

use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicBool, Ordering};

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::dtype::{DType, Float};
use crate::layout::{Layout, broadcast_shape};
use crate::node::{Backward, Saved, saved};
use crate::ops::packed;
use crate::{Tensor, with_dtype};

/// faer parallelism for one product of `flops` multiply-adds.
pub(crate) fn par_for(flops: usize) -> Par {
    if flops < (1 << 18) || rayon::current_num_threads() == 1 {
        Par::Seq
    } else {
        Par::rayon(0)
    }
}

/// Parallelism for one of `jobs` products of `flops` running at once: the
/// jobs themselves fill the pool when there are at least two per thread.
pub(crate) fn par_among(jobs: usize, flops: usize) -> Par {
    if jobs >= 2 * rayon::current_num_threads() {
        Par::Seq
    } else {
        par_for(flops)
    }
}

/// A read-only strided view of `rows x cols` elements: (i, j) at
/// `data[off + i*rs + j*cs]`. What every product takes; turned into a faer
/// view or one of our packed kernel's views as the product goes.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MatView<'a, T> {
    data: &'a [T],
    off: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
    /// a bf16 product's operand (see `packed::View::bf16`)
    bf16: bool,
    /// a registered weight (see `packed::View::weight`)
    weight: Option<packed::WeightId>,
}

impl<'a, T: Float> MatView<'a, T> {
    /// The view marked (`on`) or not as a bf16 product's operand (see
    /// `packed::View::bf16`).
    pub(crate) fn bf16(self, on: bool) -> Self {
        MatView { bf16: on, ..self }
    }
    /// The view marked as (a part of) registered weight `id`, whose
    /// packing the product may keep (`packed::View::weight`).
    pub(crate) fn weight(self, id: Option<packed::WeightId>) -> Self {
        MatView { weight: id, ..self }
    }
    pub(crate) fn ncols(&self) -> usize {
        self.cols
    }
    /// The transposed view (no copy).
    pub(crate) fn t(self) -> Self {
        MatView {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }
    pub(crate) fn faer(self) -> MatRef<'a, T> {
        if self.rows == 0 || self.cols == 0 {
            return MatRef::from_row_major_slice(&[], self.rows, self.cols);
        }
        // SAFETY: every element the view can address, off + i*rs + j*cs for
        // i < rows, j < cols, is at most the last one, checked to lie inside
        // `data` by `mat_ref`; the view borrows `data` immutably for 'a.
        unsafe {
            MatRef::from_raw_parts(
                self.data.as_ptr().add(self.off),
                self.rows,
                self.cols,
                self.rs as isize,
                self.cs as isize,
            )
        }
    }
    fn packed(self) -> Option<packed::View<'a>> {
        Some(packed::View {
            data: as_f32(self.data)?,
            off: self.off,
            rows: self.rows,
            cols: self.cols,
            rs: self.rs,
            cs: self.cs,
            rows_at: None,
            cols_at: None,
            bf16: self.bf16,
            weight: self.weight,
        })
    }
}

/// A view of `rows x cols` elements at `offset` with the given strides.
pub(crate) fn mat_ref<T: Float>(
    data: &[T],
    offset: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
) -> MatView<'_, T> {
    if rows > 0 && cols > 0 {
        let last = offset + (rows - 1) * rs + (cols - 1) * cs;
        assert!(last < data.len(), "internal: matrix view out of bounds");
    }
    MatView {
        data,
        off: offset,
        rows,
        cols,
        rs,
        cs,
        bf16: false,
        weight: None,
    }
}

fn as_f32<T: Float>(s: &[T]) -> Option<&[f32]> {
    (T::DTYPE == DType::F32).then(|| bytemuck::cast_slice(s))
}

fn as_f32_mut<T: Float>(s: &mut [T]) -> Option<&mut [f32]> {
    (T::DTYPE == DType::F32).then(|| bytemuck::cast_slice_mut(s))
}

/// Below this many contiguous columns a row-major product is computed
/// column-major and transposed (see `gemm`).
pub(crate) const NARROW: usize = 64;
/// ... when the inner dimension is at least this long (shorter ones are
/// memory-bound either way).
pub(crate) const NARROW_MIN_K: usize = 16;

/// Whether `gemm` computes `a * b` transposed: fewer than `NARROW`
/// columns against at least twice as many rows, an inner dimension of at
/// least `NARROW_MIN_K`, and not a product our packed kernel runs with A
/// read in place (`packed::reads_a_in_place`: from one vector's columns
/// on, that fills the vectors without packing A at all).
fn narrow<T: Float>(a: MatView<'_, T>, b: MatView<'_, T>) -> bool {
    let (m, n) = (a.rows, b.cols);
    let in_place = || {
        gathered_available::<T>()
            && matches!((a.packed(), b.packed()), (Some(pa), Some(pb)) if packed::reads_a_in_place(&pa, &pb))
    };
    n > 0 && n < NARROW && m >= 2 * n && a.ncols() >= NARROW_MIN_K && !in_place()
}

/// `dst (m x n, row-major) (+)= a * b`.
///
/// Both our packed kernel and faer's vectorise the destination's
/// contiguous dimension, `n` here. Convolutions at small spatial sizes give
/// `n` = 4..16 output pixels against hundreds of channels in `m`, where
/// those tiles would be mostly empty. Then `b^T a^T` goes into a row-major
/// `n x m` scratch and is transposed into `dst`: m*n copies against m*n*k
/// multiply-adds.
pub(crate) fn gemm<T: Float>(
    dst: &mut [T],
    m: usize,
    n: usize,
    a: MatView<'_, T>,
    b: MatView<'_, T>,
    accumulate: bool,
    par: Par,
) {
    debug_assert_eq!((a.rows, b.cols), (m, n));
    if narrow(a, b) {
        let mut t = vec![T::ZERO; m * n];
        gemm_ld(&mut t, m, b.t(), a.t(), false, par);
        for (i, row) in dst.chunks_exact_mut(n).enumerate() {
            for (j, d) in row.iter_mut().enumerate() {
                let v = t[j * m + i];
                *d = if accumulate { *d + v } else { v };
            }
        }
        return;
    }
    gemm_ld(dst, n, a, b, accumulate, par);
}

/// `dst (m x n, row-major) = a * b` into a buffer not yet written (see
/// `elementwise::par_fill`): writes every element. Straight into it on our
/// packed kernel; elsewhere (faer, f64, the narrow route) it is zeroed first.
pub(crate) fn gemm_overwrite<T: Float>(
    dst: &mut [MaybeUninit<T>],
    m: usize,
    n: usize,
    a: MatView<'_, T>,
    b: MatView<'_, T>,
    par: Par,
) {
    assert_eq!(
        dst.len(),
        m * n,
        "internal: gemm_overwrite of {m}x{n} into {}",
        dst.len()
    );
    if gathered_available::<T>()
        && !narrow(a, b)
        && let (Some(pa), Some(pb)) = (a.packed(), b.packed())
    {
        // SAFETY: T is f32 (`packed` returned views only for f32), so the
        // two slice types have the same layout and length.
        let d = unsafe {
            std::slice::from_raw_parts_mut(dst.as_mut_ptr().cast::<MaybeUninit<f32>>(), dst.len())
        };
        return packed::gemm_overwrite(d, pa, pb, matches!(par, Par::Rayon(_)));
    }
    for d in dst.iter_mut() {
        d.write(T::ZERO);
    }
    // SAFETY: every element was just written.
    let d = unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr().cast::<T>(), dst.len()) };
    gemm(d, m, n, a, b, false, par);
}

/// The tile and block sizes of our packed f32 kernel on one instruction
/// set, so tests can derive shapes that reach every branch (see
/// `tests/it/common/gemm_cases.rs`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PackedTiles {
    /// rows of C per register tile
    pub mr: usize,
    /// columns of C per register tile (two vectors)
    pub nr: usize,
    /// depth of one packed block (the same on every instruction set)
    pub kc: usize,
    /// rows of A per packed block
    pub mc: usize,
    /// columns of B per packed block
    pub nc: usize,
    /// f32 lanes per vector (the packing transposes this square)
    pub lanes: usize,
    /// most floats of A (rounded up to whole blocks) packed once for a
    /// product of several `nc` blocks; a larger A is packed per block
    pub a_once_max: usize,
    /// products of `lanes ..=` this many columns read a row-major A in
    /// place instead of packing it (0: this kernel always packs A)
    pub a_in_place_max_n_row_major: usize,
    /// ... and a column-major A
    pub a_in_place_max_n_col_major: usize,
    /// values of the inner dimension the tile takes at once: 1 on the
    /// float32 kernels, 2 on AVX-512-BF16 (pairs), 32 on AMX (a tile row)
    pub k_step: usize,
}

impl PackedTiles {
    fn from_sizes(
        [mr, nr, kc, mc, nc, lanes, a_once_max, rows, cols, k_step]: packed::TileSizes,
    ) -> PackedTiles {
        PackedTiles {
            mr,
            nr,
            kc,
            mc,
            nc,
            lanes,
            a_once_max,
            a_in_place_max_n_row_major: rows,
            a_in_place_max_n_col_major: cols,
            k_step,
        }
    }

    /// The kernel compiled for `isa`, whether or not this CPU has it;
    /// none for `Isa::Scalar` (faer's products).
    pub fn of(isa: crate::isa::Isa) -> Option<PackedTiles> {
        packed::tiles_for(isa).map(Self::from_sizes)
    }

    /// The kernel f32 products run on now; none where they run on faer
    /// (no AVX2, the cap, or `force_faer`).
    pub fn active() -> Option<PackedTiles> {
        if gathered_available::<f32>() {
            Self::of(crate::isa::active())
        } else {
            None
        }
    }

    /// The kernel of a bf16 unit, whether or not this CPU has it; none for
    /// `Bf16Unit::Fp32` (the float32 kernel's: `active`).
    pub fn of_bf16(unit: crate::isa::Bf16Unit) -> Option<PackedTiles> {
        packed::bf16_tiles_for(unit).map(Self::from_sizes)
    }

    /// The kernel bf16 products run on now: the unit's, else the float32
    /// kernel's (or none, on faer).
    pub fn active_bf16() -> Option<PackedTiles> {
        match crate::isa::bf16_unit() {
            crate::isa::Bf16Unit::Fp32 => Self::active(),
            unit if gathered_available::<f32>() => Self::of_bf16(unit),
            _ => None,
        }
    }
}

static FAER_ONLY: AtomicBool = AtomicBool::new(false);

/// Routes every product through faer instead of our packed f32 kernel (for
/// benchmarks that compare the two in one process, and tests).
pub fn force_faer(on: bool) {
    FAER_ONLY.store(on, Ordering::Relaxed);
}

/// `dst (a.rows x b.cols, row-major at row stride ldc) (+)= a * b`: our
/// packed kernel for f32 where the CPU has it, faer otherwise.
pub(crate) fn gemm_ld<T: Float>(
    dst: &mut [T],
    ldc: usize,
    a: MatView<'_, T>,
    b: MatView<'_, T>,
    accumulate: bool,
    par: Par,
) {
    let (m, n) = (a.rows, b.cols);
    if gathered_available::<T>()
        && let (Some(pa), Some(pb)) = (a.packed(), b.packed())
        && let Some(d) = as_f32_mut(dst)
    {
        return packed::gemm(d, ldc, pa, pb, accumulate, matches!(par, Par::Rayon(_)));
    }
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer::linalg::matmul::matmul(
        mat_mut(dst, 0, m, n, ldc),
        acc,
        a.faer(),
        b.faer(),
        T::ONE,
        par,
    );
}

/// Whether our packed kernel runs products of `T` (and so `gemm_gathered`
/// is available): f32 on AVX2 or AVX-512, unless `force_faer`.
pub(crate) fn gathered_available<T: Float>() -> bool {
    T::DTYPE == DType::F32 && packed::available() && !FAER_ONLY.load(Ordering::Relaxed)
}

/// How `gemm_gathered` finds B in its buffer: row `r` of B at
/// `off + at[r]` (`cols` long, contiguous), or column `j` at `off + at[j]`
/// (`rows` long, contiguous).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Gather<'a> {
    Rows { at: &'a [usize], cols: usize },
    Cols { at: &'a [usize], rows: usize },
}

/// `dst (a.rows x B's columns, row-major at row stride ldc) (+)= a * B`
/// with B gathered from `b` as `g` says, in one pass of our packed kernel;
/// B is a bf16 product's operand where `a` is marked so (both are operands
/// of one convolution).
/// Only where that kernel runs: callers check `gathered_available` and take
/// another route otherwise.
pub(crate) fn gemm_gathered<T: Float>(
    dst: &mut [T],
    ldc: usize,
    a: MatView<'_, T>,
    (b, off, g): (&[T], usize, Gather<'_>),
    accumulate: bool,
    par: Par,
) {
    assert!(
        gathered_available::<T>(),
        "internal: gathered product without the packed kernel"
    );
    let f32_only = "checked: T is f32";
    let (pa, data, d) = (
        a.packed().expect(f32_only),
        as_f32(b).expect(f32_only),
        as_f32_mut(dst).expect(f32_only),
    );
    let (rows, cols, rs, cs, rows_at, cols_at) = match g {
        Gather::Rows { at, cols } => (at.len(), cols, 0, 1, Some(at), None),
        Gather::Cols { at, rows } => (rows, at.len(), 1, 0, None, Some(at)),
    };
    let pb = packed::View {
        data,
        off,
        rows,
        cols,
        rs,
        cs,
        rows_at,
        cols_at,
        bf16: a.bf16,
        weight: None,
    };
    packed::gemm(d, ldc, pa, pb, accumulate, matches!(par, Par::Rayon(_)));
}

/// A `rows x cols` row-major view with row stride `ld` starting at `off`.
/// (Built as the transpose of a column-major view: faer 0.24.4's
/// `from_row_major_slice_with_stride_mut` returns a column-major view.)
fn mat_mut<T: Float>(
    buf: &mut [T],
    off: usize,
    rows: usize,
    cols: usize,
    ld: usize,
) -> MatMut<'_, T> {
    let len = if rows == 0 { 0 } else { (rows - 1) * ld + cols };
    MatMut::from_column_major_slice_with_stride_mut(&mut buf[off..off + len], cols, rows, ld)
        .transpose_mut()
}

impl Tensor {
    /// Matrix product over the last two dims, batch dims broadcast
    /// (`[.., m, k] x [.., k, n] -> [.., m, n]`).
    /// bf16 operands (or float32 ones inside `autocast::bf16_autocast`) run
    /// as a mixed-precision product with a float32 result (`ops/mixed.rs`).
    pub fn matmul(&self, rhs: &Tensor) -> Tensor {
        let (a, b) = (self, rhs);
        if let Some((a, b)) = crate::autocast::operands(a, b) {
            return crate::ops::mixed::matmul(&a, &b, Some((self, rhs)));
        }
        if a.dtype() == crate::DType::BF16 || b.dtype() == crate::DType::BF16 {
            return crate::ops::mixed::matmul(a, b, None);
        }
        a.matmul_float(b, false)
    }

    /// `matmul` of float32 or float64 operands, whatever the autocast scope;
    /// with `bf16`, as a bf16 product (see `packed::View::bf16`; the
    /// gradient rule is float32's).
    pub(crate) fn matmul_float(&self, rhs: &Tensor, bf16: bool) -> Tensor {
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
                let (am, bm) = (am.bf16(bf16), bm.bf16(bf16));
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
        Tensor::from_result(storage, &out_shape, &[a, b], |_| Matmul {
            a: saved(a),
            b: saved(b),
        })
    }
}

/// Gradient rule: both operands (each one's gradient reads the other).
struct Matmul {
    a: Saved,
    b: Saved,
}
impl Backward for Matmul {
    fn backward(&self, g: &Tensor, needs: &[bool]) -> Vec<Option<Tensor>> {
        let (a, b) = (&self.a.get(), &self.b.get());
        vec![
            // float32 as its forward was, whatever scope the walk runs in
            needs[0].then(|| g.matmul_float(&b.t(), false).sum_to(a.shape())),
            needs[1].then(|| a.t().matmul_float(g, false).sum_to(b.shape())),
        ]
    }
}
