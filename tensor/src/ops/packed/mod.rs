//! Our packed f32 GEMM: `C (m x n, row-major, row stride ldc) (+)= A (m x
//! k) * B (k x n)`, A and B strided views, on AVX-512 (`avx512.rs`) or
//! AVX2 + FMA (`avx2.rs`) by runtime dispatch (`crate::isa`); a product of
//! two views marked bf16 on the bf16 unit `isa::bf16_unit` names:
//! AVX-512-BF16 (`avx512_bf16.rs`) or AMX tiles (`amx.rs`, the tile
//! instructions and their model in `tiles.rs`).
//!
//! The classic five loops (Goto / BLIS), shared by both: B is packed in
//! blocks of `KC` x `NC` into `NR`-column panels, A in blocks of `MC` x
//! `KC` into `MR`-row panels, and an `MR` x `NR` register tile runs over a
//! whole `KC` panel before it touches C. The B panel (`KC x NR` floats)
//! stays in L1 while the tile walks down the A block, the A block (96 KiB)
//! in L2 while the tile walks across the B block. What differs by
//! instruction set (the tile, its block sizes, the packing transpose) is a
//! [`Kernel`].
//!
//! Edges: rows past the last whole `MR` take a micro-kernel compiled for
//! their count (no wasted FMAs; a remainder under `MR / 2` is merged with
//! the last whole panel and split evenly), columns past the last whole
//! `NR` are zero-padded in the B panel and stored with masks (a last panel
//! of at most one vector's columns with a one-vector tile). Column-major
//! operands are packed through a `LANES x LANES` register transpose. A
//! view's rows (or columns) may come from an offset table
//! (`View::rows_at`), which is how stride-1 convolutions run as one product
//! without im2col.
//!
//! A product of few columns (`IN_PLACE_MAX_N_*`) would pack all of A for
//! a few column panels: there, on kernels that can
//! (`Kernel::A_IN_PLACE`), the tile broadcasts a row- or column-major A
//! straight from where it lies, and only B is packed.
//!
//! Every element of C is the same sum in the same order (the `KC` blocks
//! in order, each summed in registers from zero and added to C) however
//! the work is split between threads, and on either instruction set, so
//! results are bit-identical for any thread count and either path.

mod amx;
mod avx2;
mod avx512;
mod avx512_bf16;
#[cfg(target_arch = "x86_64")]
pub(crate) use avx512_bf16::as_bh;
pub(crate) use avx512_bf16::{pair, pair_row, round_row};
mod kept;
mod tiles;

use std::cell::RefCell;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::isa::{self, Bf16Unit, Isa};
use amx::Amx;
use avx2::Avx2;
use avx512::Avx512;
use avx512_bf16::Avx512Bf16;
pub(crate) use kept::{WeightId, kept_floats, register, sweep};

/// Inner-dimension block, the same on every instruction set (so the sums,
/// and results, are too).
pub(crate) const KC: usize = 256;
/// Columns ahead of the one it multiplies that a tile reading a
/// column-major A in place fetches: each step of the inner dimension is a
/// new line a whole column away (8 KiB at 2048 rows), which no hardware
/// prefetcher follows, so a product of few columns whose A came from memory
/// waited on every line (2048 x 16 x 2048, A out of the caches, 2 threads on
/// Zen 4: 2.45-2.80 ms without, 1.30-1.56 at 32 columns ahead, 1.41-1.43 at
/// 64; row-major in place 1.07).
pub(super) const PREFETCH_COLS: usize = 32;
/// The widest register tile's rows (arrays sized for any kernel).
const MAX_MR: usize = 12;
/// The widest vector's f32 lanes (arrays sized for any transpose).
const MAX_LANES: usize = 16;
/// Most row panels of one A block, on any kernel.
const MAX_PANELS: usize = 17;

const _: () = assert!(
    Avx512::MR <= MAX_MR
        && Avx2::MR <= MAX_MR
        && Avx512::MC / Avx512::MR < MAX_PANELS
        && Avx2::MC / Avx2::MR < MAX_PANELS
        && Avx512::NR == 2 * Avx512::LANES
        && Avx2::NR == 2 * Avx2::LANES
        && Avx512::MR < Avx512::LANES
        && Avx2::MR < Avx2::LANES
);

/// One instruction set's part of the product: its register tile, the
/// transpose the packing uses, and the block sizes that suit its registers
/// and caches. The loops and the packing around them are shared.
pub(crate) trait Kernel: 'static {
    /// Rows of C per register tile (below `LANES`, at most `MAX_MR`).
    const MR: usize;
    /// Columns of C per register tile: two vectors.
    const NR: usize;
    /// f32 lanes per vector; the packing transposes `LANES x LANES` blocks.
    const LANES: usize;
    /// Rows of A per packed block (a multiple of `MR`).
    const MC: usize;
    /// Columns of B per packed block (a multiple of `NR`).
    const NC: usize;

    /// `c (mr x nr at row stride ldc) = a * b`, or `+=` with `add`, from
    /// packed panels `a` (`kc x MR`) and `b` (`kc x NR`).
    ///
    /// # Safety
    /// The instruction set available; `1 <= mr <= MR`, `1 <= nr <= NR`;
    /// `a` valid for `kc*MR` reads, `b` for `kc*NR`, `c` for reads and
    /// writes of `mr` rows of `nr` elements at stride `ldc`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile(
        mr: usize,
        nr: usize,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        add: bool,
    );

    /// What the tile needs set up on this thread before a block's tiles
    /// (AMX: the tiles' configuration); nothing on most kernels.
    ///
    /// # Safety
    /// The instruction set available.
    unsafe fn begin() {}

    /// Undoes `begin` after the block's tiles.
    ///
    /// # Safety
    /// As `begin`, after it on this thread.
    unsafe fn end() {}

    /// Values of the inner dimension the tile takes at once: 1 (an FMA),
    /// 2 (a bf16 pair), 32 (an AMX tile row's 16 pairs); tests derive the
    /// depths of their shapes from it.
    const K_STEP: usize = 1;

    /// Whether the kernel has `tile_in_place`.
    const A_IN_PLACE: bool = false;
    /// Most columns of a product that reads a column-major A in place.
    const IN_PLACE_COL_MAX: usize = IN_PLACE_MAX_N_COL_MAJOR;

    /// `tile` with A read where it lies (`a`: row-major or column-major)
    /// instead of from a packed panel; the same sums, so the same bits.
    ///
    /// # Safety
    /// As `tile`, with `a` valid for reads of rows `0..mr`, columns
    /// `0..kc` at its strides; only where `A_IN_PLACE`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_in_place(
        _mr: usize,
        _nr: usize,
        _kc: usize,
        _a: InPlace,
        _b: *const f32,
        _c: *mut f32,
        _ldc: usize,
        _add: bool,
    ) {
        unreachable!("internal: tile_in_place on a kernel without it")
    }

    /// `dst[j*ld + i] = src[i][j]` for i, j < `LANES`, rows `i >= valid`
    /// taken as zeros.
    ///
    /// # Safety
    /// The instruction set available; `src[i]` holds `LANES` floats for
    /// `i < valid`; `dst` valid for writes at `j*ld .. j*ld + LANES`,
    /// `j < LANES`.
    unsafe fn transpose(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize);

    /// Rows `[ic, ic+mc)`, columns `[pc, pc+kc)` of A packed as the tile
    /// reads them: `pack_a`'s panels, unless the kernel reads another form.
    fn pack_a_block(a: &View<'_>, ic: usize, mc: usize, pc: usize, kc: usize, out: &mut [f32])
    where
        Self: Sized,
    {
        pack_a::<Self>(a, ic, mc, pc, kc, out)
    }

    /// Rows `[pc, pc+kc)`, columns `[jc, jc+nc)` of B packed as the tile
    /// reads them: `pack_b`'s panels, unless the kernel reads another form.
    fn pack_b_block(b: &View<'_>, pc: usize, kc: usize, jc: usize, nc: usize, out: &mut [f32])
    where
        Self: Sized,
    {
        pack_b::<Self>(b, pc, kc, jc, nc, out)
    }
}

/// The tile and block sizes of a kernel: `MR`, `NR`, `KC`, `MC`, `NC`,
/// `LANES`, `A_ALL_MAX`, the most columns of a product that reads a row-
/// and a column-major A in place (0 where it never does), and `K_STEP`.
pub(crate) type TileSizes = [usize; 10];

fn sizes_of<K: Kernel>() -> TileSizes {
    let on = usize::from(K::A_IN_PLACE);
    let (rows, cols) = (on * IN_PLACE_MAX_N_ROW_MAJOR, on * K::IN_PLACE_COL_MAX);
    [
        K::MR,
        K::NR,
        KC,
        K::MC,
        K::NC,
        K::LANES,
        A_ALL_MAX,
        rows,
        cols,
        K::K_STEP,
    ]
}

/// The sizes of the float32 kernel for `isa` (none for `Scalar`: products
/// run on faer there).
pub(crate) fn tiles_for(isa: Isa) -> Option<TileSizes> {
    match isa {
        Isa::Scalar => None,
        Isa::Avx2 => Some(sizes_of::<Avx2>()),
        Isa::Avx512 => Some(sizes_of::<Avx512>()),
    }
}

/// The sizes of the kernel of a bf16 unit (none for `Fp32`: bf16 products
/// run on the float32 kernel there).
pub(crate) fn bf16_tiles_for(unit: Bf16Unit) -> Option<TileSizes> {
    match unit {
        Bf16Unit::Fp32 => None,
        Bf16Unit::Avx512Bf16 => Some(sizes_of::<Avx512Bf16>()),
        Bf16Unit::Amx => Some(sizes_of::<Amx<tiles::Model>>()),
    }
}

/// A strided, read-only `rows x cols` view: element (i, j) at
/// `data[off + i*rs + j*cs]`; with `rows_at`, row i starts at
/// `off + rows_at[i]`, with `cols_at`, column j at `off + cols_at[j]`
/// (rows or columns gathered from anywhere: a convolution's kernel taps as
/// shifted views of one padded input).
#[derive(Clone, Copy, Debug)]
pub(crate) struct View<'a> {
    pub data: &'a [f32],
    pub off: usize,
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
    pub rows_at: Option<&'a [usize]>,
    pub cols_at: Option<&'a [usize]>,
    /// A bf16 product's operand: a product of two such views runs on the
    /// bf16 unit where `isa::bf16_unit` has one, which rounds them to the
    /// nearest bf16; elsewhere on the float32 kernel as they are (so a
    /// caller that needs rounded operands there passes bf16 values:
    /// `ops/mixed.rs` does; Winograd's transforms of them are not, and on
    /// the fallback stay unrounded, which its bound allows).
    pub bf16: bool,
    /// A registered weight (`kept::register`): as the A operand, its
    /// panels are packed once and kept for later products.
    pub weight: Option<WeightId>,
}

impl<'a> View<'a> {
    #[inline(always)]
    fn row_part(&self, i: usize) -> usize {
        self.rows_at.map_or(i * self.rs, |r| r[i])
    }
    #[inline(always)]
    fn col_part(&self, j: usize) -> usize {
        self.cols_at.map_or(j * self.cs, |c| c[j])
    }
    /// Where row `i` starts.
    #[inline(always)]
    fn row(&self, i: usize) -> usize {
        self.off + self.row_part(i)
    }
    /// Where column `j` starts.
    #[inline(always)]
    fn col(&self, j: usize) -> usize {
        self.off + self.col_part(j)
    }
    /// Whether every element lies inside `data`.
    fn in_bounds(&self) -> bool {
        if self.rows == 0 || self.cols == 0 {
            return true;
        }
        let last = |t: Option<&[usize]>, n: usize, stride: usize| match t {
            Some(t) if t.len() < n => None,
            Some(t) => t[..n].iter().copied().max(),
            None => Some((n - 1) * stride),
        };
        match (
            last(self.rows_at, self.rows, self.rs),
            last(self.cols_at, self.cols, self.cs),
        ) {
            (Some(r), Some(c)) => self.off + r + c < self.data.len(),
            _ => false,
        }
    }
    #[inline(always)]
    fn at(&self, i: usize, j: usize) -> f32 {
        self.data[self.off + self.row_part(i) + self.col_part(j)]
    }
    /// Columns `[lo, hi)`.
    fn cols_range(self, lo: usize, hi: usize) -> View<'a> {
        match self.cols_at {
            Some(c) => View {
                cols_at: Some(&c[lo..hi]),
                cols: hi - lo,
                ..self
            },
            None => View {
                off: self.off + lo * self.cs,
                cols: hi - lo,
                ..self
            },
        }
    }
}

/// A block of A read in place by `Kernel::tile_in_place`: element (i, p)
/// at `ptr + i*rs + p*cs`, with `rs == 1` (column-major) or `cs == 1`
/// (row-major).
#[derive(Clone, Copy)]
pub(crate) struct InPlace {
    ptr: *const f32,
    rs: usize,
    cs: usize,
}

/// Products of at most this many columns read a row-major A in place
/// rather than pack it, where the kernel can (`Kernel::A_IN_PLACE`):
/// packing A costs a read and a write of it for every `NC` block, which few
/// column panels do not repay (the A rows stream from cache as the tile
/// needs them). At least one vector's columns: below that the narrow route
/// (`matmul::gemm`, computed transposed) fills the vectors better.
pub(crate) const IN_PLACE_MAX_N_ROW_MAJOR: usize = 256;
/// ... and a column-major A (one line per step of the inner dimension,
/// fetched `PREFETCH_COLS` ahead) up to one `NC` block of AVX-512 columns,
/// so that A is read once: with A out of the caches (as a layer's weight in
/// its input gradient), 2 threads on Zen 4, in place took 2048 x 144 x 2048
/// 6.2-6.4 ms against 8.4-8.8 packed, 1024 x 784 x 512 4.24-4.26 against
/// 4.4-4.7, and level at 1024 columns (`Kernel::IN_PLACE_COL_MAX` for a
/// kernel's own limit).
pub(crate) const IN_PLACE_MAX_N_COL_MAJOR: usize = 1024;

/// Whether `block::<K>` reads A in place for a product of `n` columns: a
/// row- or column-major A that is not a registered weight (whose packing
/// is kept), and `K::LANES <= n` up to the layout's limit.
fn in_place<K: Kernel>(a: &View<'_>, n: usize) -> bool {
    let max = if a.rs == 1 {
        K::IN_PLACE_COL_MAX
    } else if a.cs == 1 {
        IN_PLACE_MAX_N_ROW_MAJOR
    } else {
        0
    };
    K::A_IN_PLACE && a.weight.is_none() && (K::LANES..=max).contains(&n)
}

/// Whether the product `a * b` reads A in place on the kernel that would
/// run it (see `in_place`), so that `matmul::gemm` need not take the
/// narrow route for it.
pub(crate) fn reads_a_in_place(a: &View<'_>, b: &View<'_>) -> bool {
    let bf16_unit = a.bf16 && b.bf16 && isa::bf16_unit() != Bf16Unit::Fp32;
    match isa::active() {
        Isa::Avx512 if !bf16_unit => in_place::<Avx512>(a, b.cols),
        Isa::Avx2 if !bf16_unit => in_place::<Avx2>(a, b.cols),
        _ => false,
    }
}

/// Whether this CPU can run the packed kernel (and the cap allows it).
pub(crate) fn available() -> bool {
    isa::active() >= Isa::Avx2
}

/// `c (m x n at row stride ldc) = a * b`, or `+=` when `accumulate`;
/// `parallel` splits the work over the pool. Call only when
/// [`available`].
pub(crate) fn gemm(
    c: &mut [f32],
    ldc: usize,
    a: View<'_>,
    b: View<'_>,
    accumulate: bool,
    parallel: bool,
) {
    // SAFETY: `c` is valid for reads and writes of its length, and
    // initialised, so reading it (when accumulating) is sound.
    unsafe { gemm_raw(c.as_mut_ptr(), c.len(), ldc, a, b, accumulate, parallel) }
}

/// `c = a * b` into `m * n` elements not yet written (row stride `n`):
/// nothing is read before it is written, and every element is written
/// (the first `KC` block stores every tile), so no zero-fill is needed.
pub(crate) fn gemm_overwrite(c: &mut [MaybeUninit<f32>], a: View<'_>, b: View<'_>, parallel: bool) {
    assert_eq!(
        c.len(),
        a.rows * b.cols,
        "internal: gemm_overwrite destination is not exactly m x n"
    );
    // SAFETY: `c` is valid for writes of its length; with `accumulate`
    // false `gemm_raw` stores before it loads anything, and with row stride
    // n it writes all m x n = c.len() elements (the k = 0 case fills zeros).
    unsafe {
        gemm_raw(
            c.as_mut_ptr().cast(),
            c.len(),
            b.cols,
            a,
            b,
            false,
            parallel,
        )
    }
}

/// # Safety
/// `c` valid for writes of `len` elements, and for reads of those the
/// product reads: all of them when `accumulate`, none otherwise.
unsafe fn gemm_raw(
    c: *mut f32,
    len: usize,
    ldc: usize,
    a: View<'_>,
    b: View<'_>,
    accumulate: bool,
    parallel: bool,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k
            && a.in_bounds()
            && b.in_bounds()
            && a.rows_at.is_none()
            && a.cols_at.is_none()
            && ldc >= n,
        "internal: packed gemm operands {}x{} * {}x{}",
        a.rows,
        a.cols,
        b.rows,
        b.cols
    );
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        len >= (m - 1) * ldc + n,
        "internal: packed gemm destination too short"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    // SAFETY: i*ldc + j < (m-1)*ldc + n <= len (asserted).
                    unsafe { c.add(i * ldc + j).write(0.0) };
                }
            }
        }
        return;
    }
    let out = Out { ptr: c, ldc };
    if a.bf16 && b.bf16 {
        match isa::bf16_unit() {
            Bf16Unit::Amx if !isa::amx_emulated() => {
                // SAFETY: as below; `bf16_unit` found AVX-512F, AVX-512-BF16
                // and AMX with the OS's permission.
                return unsafe { split::<Amx<tiles::Hardware>>(out, a, b, accumulate, parallel) };
            }
            Bf16Unit::Amx => {
                // SAFETY: as below; the tiles' model needs AVX-512-BF16 only.
                return unsafe { split::<Amx<tiles::Model>>(out, a, b, accumulate, parallel) };
            }
            Bf16Unit::Avx512Bf16 => {
                // SAFETY: as below; `bf16_unit` found AVX-512F and AVX-512-BF16.
                return unsafe { split::<Avx512Bf16>(out, a, b, accumulate, parallel) };
            }
            Bf16Unit::Fp32 => {}
        }
    }
    // C holds (m-1)*ldc + n elements (asserted above), readable where
    // `accumulate` (the caller's contract); each kernel runs only on the
    // instruction set `isa::active` found on this CPU.
    match isa::active() {
        // SAFETY: as above.
        Isa::Avx512 => unsafe { split::<Avx512>(out, a, b, accumulate, parallel) },
        // SAFETY: as above.
        Isa::Avx2 => unsafe { split::<Avx2>(out, a, b, accumulate, parallel) },
        Isa::Scalar => panic!("internal: packed gemm without AVX2 or AVX-512"),
    }
}

/// The product split over threads: the larger side of C into whole
/// tiles, one range per thread.
///
/// # Safety
/// `c` valid for reads (where `accumulate`) and writes of `a.rows` rows of
/// `b.cols` elements at stride `c.ldc`; `K`'s instruction set available.
unsafe fn split<K: Kernel>(c: Out, a: View<'_>, b: View<'_>, accumulate: bool, parallel: bool) {
    let (m, n) = (a.rows, b.cols);
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    let (by_cols, tile, len) = if n >= m {
        (true, K::NR, n)
    } else {
        (false, K::MR, m)
    };
    let parts = threads.min(len.div_ceil(tile)).max(1);
    let per = len.div_ceil(tile).div_ceil(parts) * tile;
    let part = |p: usize| {
        let (lo, hi) = (p * per, ((p + 1) * per).min(len));
        if lo >= hi {
            return;
        }
        let (a, b, at) = if by_cols {
            let b = b.cols_range(lo, hi);
            (a, b, lo)
        } else {
            let a = View {
                off: a.off + lo * a.rs,
                rows: hi - lo,
                ..a
            };
            (a, b, lo * c.ldc)
        };
        // SAFETY: this part writes rows/columns [lo, hi) of the other
        // side's full range only, which lie inside C (the caller's
        // contract), and the parts' ranges are disjoint, so no element is
        // written by two threads.
        with_buffers(|bufs| unsafe { block::<K>(c.at(at), a, b, accumulate, bufs) });
    };
    if parts == 1 {
        part(0);
    } else {
        (0..parts).into_par_iter().for_each(part);
    }
}

/// C as a raw pointer and row stride, so threads can own disjoint column
/// ranges of the same rows (which no `&mut` slice split can express).
#[derive(Clone, Copy)]
struct Out {
    ptr: *mut f32,
    ldc: usize,
}

// SAFETY: an `Out` only lives inside `gemm_raw`, whose caller holds the
// buffer it points into for the whole parallel section; the parts write
// disjoint elements (see `split`).
unsafe impl Sync for Out {}
// SAFETY: as for Sync.
unsafe impl Send for Out {}

impl Out {
    /// The window starting `off` elements in (inside C: see `split`).
    fn at(self, off: usize) -> Out {
        Out {
            ptr: self.ptr.wrapping_add(off),
            ldc: self.ldc,
        }
    }
}

/// Packing buffers, one set per thread, kept across calls: one A block,
/// one B block, and all of A when it is packed once for several B blocks.
struct Buffers {
    a: Vec<f32>,
    b: Vec<f32>,
    a_all: Vec<f32>,
}

thread_local! {
    static BUFFERS: RefCell<Buffers> = const {
        RefCell::new(Buffers { a: Vec::new(), b: Vec::new(), a_all: Vec::new() })
    };
}

fn with_buffers<R>(f: impl FnOnce(&mut Buffers) -> R) -> R {
    BUFFERS.with(|b| f(&mut b.borrow_mut()))
}

/// Most floats of A packed once for the whole product (16 MiB per thread);
/// a larger A is packed again for each `NC` block of B.
pub(crate) const A_ALL_MAX: usize = 4 << 20;

/// The sequential five loops over one part of C.
///
/// Where B has several `NC` blocks, A would be packed again for each; if
/// it is small enough it is packed once up front instead (each (`MC`,
/// `KC`) block in a slot of `MC * KC` floats, which holds any block's
/// panels). The packed values are the same either way.
///
/// # Safety
/// `c` must be valid for reads and writes of `a.rows` rows of `b.cols`
/// elements at stride `c.ldc`, not accessed by anyone else meanwhile, and
/// `K`'s instruction set available.
unsafe fn block<K: Kernel>(c: Out, a: View<'_>, b: View<'_>, accumulate: bool, bufs: &mut Buffers) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    let bl = KC * K::NC.min(n.div_ceil(K::NR) * K::NR);
    let slot = K::MC * KC;
    let (mb, kb) = (m.div_ceil(K::MC), k.div_ceil(KC));
    let all = mb * kb * slot;
    let pack_all = |out: &mut [f32]| {
        for (i, ic) in (0..m).step_by(K::MC).enumerate() {
            for (p, pc) in (0..k).step_by(KC).enumerate() {
                let at = (i * kb + p) * slot;
                let (mc, kc) = (K::MC.min(m - ic), KC.min(k - pc));
                K::pack_a_block(&a, ic, mc, pc, kc, &mut out[at..at + slot]);
            }
        }
    };
    let kept = a.weight.and_then(|id| {
        let key = kept::PackKey {
            kernel: std::any::TypeId::of::<K>(),
            off: a.off,
            rows: m,
            cols: k,
            rs: a.rs,
            cs: a.cs,
        };
        kept::panels(id, key, all, pack_all)
    });
    let a_in_place = kept.is_none() && in_place::<K>(&a, n);
    let once = !a_in_place && (kept.is_some() || (n > K::NC && all <= A_ALL_MAX));
    if bufs.b.len() < bl {
        bufs.b.resize(bl, 0.0);
    }
    if !a_in_place && bufs.a.len() < slot {
        bufs.a.resize(slot, 0.0);
    }
    if once && kept.is_none() {
        if bufs.a_all.len() < all {
            bufs.a_all.resize(all, 0.0);
        }
        pack_all(&mut bufs.a_all[..all]);
    }
    let a_all: &[f32] = kept.as_deref().map_or(&bufs.a_all, |v| v);
    // SAFETY: `K`'s instruction set is available (the caller's contract).
    unsafe { K::begin() };
    for jc in (0..n).step_by(K::NC) {
        let nc = K::NC.min(n - jc);
        for (p, pc) in (0..k).step_by(KC).enumerate() {
            let kc = KC.min(k - pc);
            K::pack_b_block(&b, pc, kc, jc, nc, &mut bufs.b);
            let add = accumulate || pc > 0;
            for (i, ic) in (0..m).step_by(K::MC).enumerate() {
                let mc = K::MC.min(m - ic);
                let ablock = if a_in_place {
                    &[][..]
                } else if once {
                    let at = (i * kb + p) * slot;
                    &a_all[at..at + slot]
                } else {
                    K::pack_a_block(&a, ic, mc, pc, kc, &mut bufs.a);
                    &bufs.a[..]
                };
                for jr in (0..nc).step_by(K::NR) {
                    let nr = K::NR.min(nc - jr);
                    let bp = &bufs.b[(jr / K::NR) * kc * K::NR..(jr / K::NR + 1) * kc * K::NR];
                    let (panels, count) = row_panels::<K>(mc);
                    for (ip, &(ir, mr)) in panels[..count].iter().enumerate() {
                        let at = c.at((ic + ir) * c.ldc + jc + jr);
                        if a_in_place {
                            // SAFETY: as below; rows ic+ir.. < m and
                            // columns pc.. < k of A lie in `a.data`
                            // (`gemm_raw` asserted `in_bounds`).
                            unsafe { tile_in_place::<K>(mr, nr, kc, &a, ic + ir, pc, bp, at, add) };
                            continue;
                        }
                        let ap = &ablock[ip * kc * K::MR..(ip + 1) * kc * K::MR];
                        // SAFETY: rows ic+ir.. < m and columns jc+jr.. < n
                        // of C (the caller's contract).
                        unsafe { tile::<K>(mr, nr, kc, ap, bp, at, add) };
                    }
                }
            }
        }
    }
    // SAFETY: after `begin` on this thread.
    unsafe { K::end() };
}

/// Rows `[pc, pc+kc)`, columns `[jc, jc+nc)` of B as `NR`-column panels
/// `[panel][p][NR]`, the last panel zero-padded.
pub(super) fn pack_b<K: Kernel>(
    b: &View<'_>,
    pc: usize,
    kc: usize,
    jc: usize,
    nc: usize,
    out: &mut [f32],
) {
    for (jp, panel) in out[..nc.div_ceil(K::NR) * kc * K::NR]
        .chunks_exact_mut(kc * K::NR)
        .enumerate()
    {
        let j0 = jc + jp * K::NR;
        let w = K::NR.min(jc + nc - j0);
        if b.rs == 1 && (b.cs != 1 || b.cols_at.is_some()) && b.rows_at.is_none() {
            // column-major B (transposed operands): transpose NR columns of kc values
            pack_b_transposed::<K>(b, pc, kc, j0, w, panel);
            continue;
        }
        for (p, row) in panel.chunks_exact_mut(K::NR).enumerate() {
            let (head, tail) = row.split_at_mut(w);
            if b.cs == 1 && b.cols_at.is_none() {
                let s = b.row(pc + p) + j0;
                copy_row(head, &b.data[s..s + w]);
            } else {
                for (j, d) in head.iter_mut().enumerate() {
                    *d = b.at(pc + p, j0 + j);
                }
            }
            tail.fill(0.0);
        }
    }
}

/// `dst = src`: a whole panel row of B (16 or 32 floats) or column of A (6
/// or 12) as a fixed-size copy, which compiles to a few vector moves; a
/// slice copy of unknown length is a call to `memmove`, 12 % of the 64²
/// training step's time when B's were, 8 % of a column-major A's product
/// (the 1x1 convolution's input gradient) when A's were.
#[inline(always)]
fn copy_row(dst: &mut [f32], src: &[f32]) {
    fn fixed<const N: usize>(dst: &mut [f32], src: &[f32]) {
        let d: &mut [f32; N] = dst.try_into().expect("N floats");
        *d = *<&[f32; N]>::try_from(src).expect("N floats");
    }
    match dst.len() {
        6 => fixed::<6>(dst, src),
        12 => fixed::<12>(dst, src),
        16 => fixed::<16>(dst, src),
        32 => fixed::<32>(dst, src),
        _ => dst.copy_from_slice(src),
    }
}

/// `pack_b`'s panel from a column-major B (each column's values are
/// contiguous along k, as for a transposed operand): `LANES` columns x
/// `LANES` rows at a time through a register transpose, the rows past the
/// last whole `LANES` one by one. Columns from `w` on are zero.
fn pack_b_transposed<K: Kernel>(
    b: &View<'_>,
    pc: usize,
    kc: usize,
    j0: usize,
    w: usize,
    panel: &mut [f32],
) {
    let (l, nr) = (K::LANES, K::NR);
    for half in 0..nr / l {
        let cols: [&[f32]; MAX_LANES] = std::array::from_fn(|j| {
            let s = b.col(j0 + (half * l + j.min(l - 1)).min(w - 1)) + pc;
            &b.data[s..s + kc]
        });
        let valid = w.saturating_sub(half * l).min(l);
        let whole = kc / l * l;
        for p0 in (0..whole).step_by(l) {
            let src: [&[f32]; MAX_LANES] = std::array::from_fn(|j| &cols[j][p0..p0 + l]);
            let dst = &mut panel[p0 * nr + half * l..(p0 + l - 1) * nr + half * l + l];
            transpose::<K>(&src, valid, dst, nr);
        }
        for p in whole..kc {
            let row = &mut panel[p * nr + half * l..p * nr + half * l + l];
            for (j, d) in row.iter_mut().enumerate() {
                *d = if j < valid { cols[j][p] } else { 0.0 };
            }
        }
    }
}

/// `dst[j*ld + i] = src[i][j]` for i, j < `K::LANES`, rows `i >= valid`
/// taken as zeros.
#[inline(always)]
fn transpose<K: Kernel>(src: &[&[f32]; MAX_LANES], valid: usize, dst: &mut [f32], ld: usize) {
    let l = K::LANES;
    assert!(valid <= l && dst.len() >= (l - 1) * ld + l);
    assert!(src[..valid].iter().all(|s| s.len() >= l));
    // SAFETY: `gemm_raw` chose `K` for the instruction set this CPU has,
    // before any packing; the loads read the first `valid` sources, `l`
    // floats each, the stores write dst[j*ld..j*ld+l] for j < l, inside
    // `dst` (both asserted).
    unsafe { K::transpose(src, valid, dst.as_mut_ptr(), ld) }
}

/// How the `mc` rows of an A block are cut into panels: (first row,
/// rows) each, and how many. Whole `MR` panels, except that a remainder
/// below `MR / 2` is merged with the last whole panel and the two split
/// evenly (64 rows on a 12-row tile: 4 x 12 + 2 x 8), since a register tile
/// of few rows has too few accumulators to hide the FMA latency.
pub(super) fn row_panels<K: Kernel>(mc: usize) -> ([(usize, usize); MAX_PANELS], usize) {
    let mr = K::MR;
    let (q, r) = (mc / mr, mc % mr);
    let mut out = [(0, 0); MAX_PANELS];
    let mut heights = [mr; MAX_PANELS];
    let count = if r == 0 {
        q
    } else if q >= 1 && r < mr / 2 {
        heights[q - 1] = (mr + r).div_ceil(2);
        heights[q] = (mr + r) / 2;
        q + 1
    } else {
        heights[q] = r;
        q + 1
    };
    let mut start = 0;
    for (o, &h) in out.iter_mut().zip(&heights).take(count) {
        *o = (start, h);
        start += h;
    }
    debug_assert_eq!(start, mc);
    (out, count)
}

/// Rows `[ic, ic+mc)`, columns `[pc, pc+kc)` of A as `MR`-row panels
/// `[panel][p][MR]` cut by `row_panels`. The slots of a short panel past
/// its rows are left as they are: its tile reads only its own rows.
pub(super) fn pack_a<K: Kernel>(
    a: &View<'_>,
    ic: usize,
    mc: usize,
    pc: usize,
    kc: usize,
    out: &mut [f32],
) {
    let (mr, l) = (K::MR, K::LANES);
    let (panels, count) = row_panels::<K>(mc);
    assert!(
        count * kc * mr <= out.len(),
        "internal: A block of {mc} x {kc} in {} floats",
        out.len()
    );
    for (&(r0, h), panel) in panels[..count].iter().zip(out.chunks_exact_mut(kc * mr)) {
        let i0 = ic + r0;
        if a.rs == 1 {
            // column-major A: each column's MR values are contiguous
            for (p, col) in panel.chunks_exact_mut(mr).enumerate() {
                let s = a.off + (pc + p) * a.cs + i0;
                copy_row(&mut col[..h], &a.data[s..s + h]);
            }
        } else if a.cs == 1 {
            // row-major A (weights): transpose MR rows of kc values (a short
            // panel repeats its last row into the unread slots)
            let rows: [&[f32]; MAX_MR] = std::array::from_fn(|i| {
                let s = a.off + (i0 + i.min(h - 1)) * a.rs + pc;
                &a.data[s..s + kc]
            });
            // LANES columns at a time through the register transpose (into
            // a LANES-wide scratch: panel rows are MR < LANES wide), the
            // rest one by one
            let whole = kc / l * l;
            let mut t = [0f32; MAX_LANES * MAX_LANES];
            for p0 in (0..whole).step_by(l) {
                let src: [&[f32]; MAX_LANES] =
                    std::array::from_fn(|i| &rows[i.min(mr - 1)][p0..p0 + l]);
                transpose::<K>(&src, mr, &mut t, l);
                for (j, col) in panel[p0 * mr..(p0 + l) * mr]
                    .chunks_exact_mut(mr)
                    .enumerate()
                {
                    col.copy_from_slice(&t[j * l..j * l + mr]);
                }
            }
            for (p, col) in panel.chunks_exact_mut(mr).enumerate().skip(whole) {
                for (i, d) in col.iter_mut().enumerate() {
                    *d = rows[i][p];
                }
            }
        } else {
            for (p, col) in panel.chunks_exact_mut(mr).enumerate() {
                for (i, d) in col[..h].iter_mut().enumerate() {
                    *d = a.at(i0 + i, pc + p);
                }
            }
        }
    }
}

/// One `mr x nr` tile of C from packed panels `ap` (kc x MR) and `bp` (kc x NR).
///
/// # Safety
/// `c` valid for reads and writes of `mr` rows of `nr` elements at stride
/// `c.ldc`; `K`'s instruction set available.
#[inline(always)]
unsafe fn tile<K: Kernel>(
    mr: usize,
    nr: usize,
    kc: usize,
    ap: &[f32],
    bp: &[f32],
    c: Out,
    add: bool,
) {
    assert!(ap.len() >= kc * K::MR && bp.len() >= kc * K::NR);
    assert!((1..=K::MR).contains(&mr) && (1..=K::NR).contains(&nr));
    // SAFETY: the panels hold kc*MR and kc*NR floats and mr, nr are in
    // range (asserted); C's rows and columns are the caller's contract.
    unsafe { K::tile(mr, nr, kc, ap.as_ptr(), bp.as_ptr(), c.ptr, c.ldc, add) }
}

/// `tile` with rows `[i0, i0+mr)`, columns `[p0, p0+kc)` of A read in place.
///
/// # Safety
/// As `tile`; `a` in bounds (`View::in_bounds`), `i0 + mr <= a.rows`,
/// `p0 + kc <= a.cols`, `in_place::<K>` true for it.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_in_place<K: Kernel>(
    mr: usize,
    nr: usize,
    kc: usize,
    a: &View<'_>,
    i0: usize,
    p0: usize,
    bp: &[f32],
    c: Out,
    add: bool,
) {
    assert!(bp.len() >= kc * K::NR && (1..=K::NR).contains(&nr));
    assert!((1..=K::MR).contains(&mr) && i0 + mr <= a.rows && p0 + kc <= a.cols);
    assert!(a.rows_at.is_none() && a.cols_at.is_none() && (a.rs == 1 || a.cs == 1));
    let start = a.off + i0 * a.rs + p0 * a.cs;
    let a = InPlace {
        // SAFETY: `start` is element (i0, p0), inside `a.data` (in bounds).
        ptr: unsafe { a.data.as_ptr().add(start) },
        rs: a.rs,
        cs: a.cs,
    };
    // SAFETY: the elements read, (i0 + i, p0 + p) for i < mr, p < kc, lie
    // inside the view (asserted), so inside `a.data`; C and the
    // instruction set are the caller's contract.
    unsafe { K::tile_in_place(mr, nr, kc, a, bp.as_ptr(), c.ptr, c.ldc, add) }
}
