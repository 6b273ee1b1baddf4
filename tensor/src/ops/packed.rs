//! Our packed f32 GEMM for AVX-512: `C (m x n, row-major, row stride ldc)
//! (+)= A (m x k) * B (k x n)`, A and B strided views.
//!
//! The classic five loops (Goto / BLIS): B is packed in blocks of `KC` x
//! `NC` into `NR`-column panels, A in blocks of `MC` x `KC` into `MR`-row
//! panels, and an `MR` x `NR` register tile (12 rows x two zmm = 24
//! accumulators) runs over a whole `KC` panel before it touches C. The
//! B panel (32 KiB) stays in L1 while the tile walks down the A block,
//! the A block (96 KiB) in L2 while the tile walks across the B block.
//!
//! Edges: rows past the last whole `MR` take a micro-kernel compiled for
//! their count (no wasted FMAs; a remainder under `MR / 2` is merged with
//! the last whole panel and split evenly), columns past the last whole
//! `NR` are zero-padded in the B panel and stored with masks (a last panel
//! of at most 16 columns with a one-vector tile). Column-major operands are
//! packed through a 16x16 register transpose. A view's rows (or columns)
//! may come from an offset table (`View::rows_at`), which is how stride-1
//! convolutions run as one product without im2col.
//!
//! Every element of C is the same sum in the same order (the `KC` blocks
//! in order, each summed in registers from zero and added to C) however
//! the work is split between threads, so results are bit-identical for
//! any thread count.

use std::cell::RefCell;
use std::mem::MaybeUninit;

use rayon::prelude::*;

/// Rows of C per register tile.
pub(crate) const MR: usize = 12;
/// Columns of C per register tile (two zmm of f32).
pub(crate) const NR: usize = 32;
/// Inner-dimension block: one B panel is `KC x NR` floats (32 KiB).
pub(crate) const KC: usize = 256;
/// Rows of A per packed block (a multiple of `MR`).
pub(crate) const MC: usize = 8 * MR;
/// Columns of B per packed block (a multiple of `NR`).
pub(crate) const NC: usize = 32 * NR;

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

/// Whether this CPU can run the packed kernel (and the cap allows it).
pub(crate) fn available() -> bool {
    crate::isa::active() == crate::isa::Isa::Avx512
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
    assert!(available(), "internal: packed gemm without AVX-512");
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
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    // split the larger side into whole tiles, one range per thread
    let (by_cols, tile, len) = if n >= m {
        (true, NR, n)
    } else {
        (false, MR, m)
    };
    let parts = threads.min(len.div_ceil(tile)).max(1);
    let per = len.div_ceil(tile).div_ceil(parts) * tile;
    let out = Out { ptr: c, ldc };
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
            (a, b, lo * ldc)
        };
        // SAFETY: C holds (m-1)*ldc + n elements (asserted above); this
        // part writes rows/columns [lo, hi) of the other side's full range
        // only, which lie inside C, and the parts' ranges are disjoint, so
        // no element is written by two threads.
        with_buffers(|bufs| unsafe { block(out.at(at), a, b, accumulate, bufs) });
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
// disjoint elements (see `gemm_raw`).
unsafe impl Sync for Out {}
// SAFETY: as for Sync.
unsafe impl Send for Out {}

impl Out {
    /// The window starting `off` elements in (inside C: see `gemm`).
    fn at(self, off: usize) -> Out {
        Out {
            ptr: self.ptr.wrapping_add(off),
            ldc: self.ldc,
        }
    }
}

/// Packing buffers, one pair per thread, kept across calls.
struct Buffers {
    a: Vec<f32>,
    b: Vec<f32>,
}

thread_local! {
    static BUFFERS: RefCell<Buffers> = const { RefCell::new(Buffers { a: Vec::new(), b: Vec::new() }) };
}

fn with_buffers<R>(f: impl FnOnce(&mut Buffers) -> R) -> R {
    BUFFERS.with(|b| f(&mut b.borrow_mut()))
}

/// The sequential five loops over one part of C.
///
/// # Safety
/// `c` must be valid for reads and writes of `a.rows` rows of `b.cols`
/// elements at stride `c.ldc`, not accessed by anyone else meanwhile, and
/// AVX-512F available.
unsafe fn block(c: Out, a: View<'_>, b: View<'_>, accumulate: bool, bufs: &mut Buffers) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    let bl = KC * NC.min(n.div_ceil(NR) * NR);
    let al = KC * MR * MAX_PANELS;
    if bufs.b.len() < bl {
        bufs.b.resize(bl, 0.0);
    }
    if bufs.a.len() < al {
        bufs.a.resize(al, 0.0);
    }
    for jc in (0..n).step_by(NC) {
        let nc = NC.min(n - jc);
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            pack_b(&b, pc, kc, jc, nc, &mut bufs.b);
            let add = accumulate || pc > 0;
            for ic in (0..m).step_by(MC) {
                let mc = MC.min(m - ic);
                pack_a(&a, ic, mc, pc, kc, &mut bufs.a);
                for jr in (0..nc).step_by(NR) {
                    let nr = NR.min(nc - jr);
                    let bp = &bufs.b[(jr / NR) * kc * NR..(jr / NR + 1) * kc * NR];
                    let (panels, count) = row_panels(mc);
                    for (ip, &(ir, mr)) in panels[..count].iter().enumerate() {
                        let ap = &bufs.a[ip * kc * MR..(ip + 1) * kc * MR];
                        // SAFETY: rows ic+ir.. < m and columns jc+jr.. < n
                        // of C (the caller's contract).
                        unsafe { tile(mr, nr, kc, ap, bp, c.at((ic + ir) * c.ldc + jc + jr), add) };
                    }
                }
            }
        }
    }
}

/// Rows `[pc, pc+kc)`, columns `[jc, jc+nc)` of B as `NR`-column panels
/// `[panel][p][NR]`, the last panel zero-padded.
fn pack_b(b: &View<'_>, pc: usize, kc: usize, jc: usize, nc: usize, out: &mut [f32]) {
    for (jp, panel) in out[..nc.div_ceil(NR) * kc * NR]
        .chunks_exact_mut(kc * NR)
        .enumerate()
    {
        let j0 = jc + jp * NR;
        let w = NR.min(jc + nc - j0);
        if b.rs == 1 && (b.cs != 1 || b.cols_at.is_some()) && b.rows_at.is_none() {
            // column-major B (transposed operands): transpose NR columns of kc values
            pack_b_transposed(b, pc, kc, j0, w, panel);
            continue;
        }
        for (p, row) in panel.chunks_exact_mut(NR).enumerate() {
            let (head, tail) = row.split_at_mut(w);
            if b.cs == 1 && b.cols_at.is_none() {
                let s = b.row(pc + p) + j0;
                head.copy_from_slice(&b.data[s..s + w]);
            } else {
                for (j, d) in head.iter_mut().enumerate() {
                    *d = b.at(pc + p, j0 + j);
                }
            }
            tail.fill(0.0);
        }
    }
}

/// `pack_b`'s panel from a column-major B (each column's values are
/// contiguous along k, as for a transposed operand): 16 columns x 16 rows
/// at a time through a register transpose, the rows past the last whole
/// 16 one by one. Columns from `w` on are zero.
fn pack_b_transposed(b: &View<'_>, pc: usize, kc: usize, j0: usize, w: usize, panel: &mut [f32]) {
    for half in 0..NR / 16 {
        let cols: [&[f32]; 16] = std::array::from_fn(|j| {
            let s = b.col(j0 + (half * 16 + j).min(w - 1)) + pc;
            &b.data[s..s + kc]
        });
        let valid = w.saturating_sub(half * 16).min(16);
        let whole = kc / 16 * 16;
        for p0 in (0..whole).step_by(16) {
            let src: [&[f32; 16]; 16] =
                std::array::from_fn(|j| cols[j][p0..p0 + 16].try_into().expect("16 values"));
            let dst = &mut panel[p0 * NR + half * 16..(p0 + 15) * NR + half * 16 + 16];
            transpose16(&src, valid, dst, NR);
        }
        for p in whole..kc {
            let row = &mut panel[p * NR + half * 16..p * NR + half * 16 + 16];
            for (j, d) in row.iter_mut().enumerate() {
                *d = if j < valid { cols[j][p] } else { 0.0 };
            }
        }
    }
}

/// `dst[j*ld + i] = src[i][j]` for i, j < 16, with rows `i >= valid`
/// taken as zeros.
#[inline(always)]
fn transpose16(src: &[&[f32; 16]; 16], valid: usize, dst: &mut [f32], ld: usize) {
    assert!(dst.len() >= 15 * ld + 16);
    // SAFETY: `gemm` asserted AVX-512F (`available`) before any packing;
    // the loads read the 16 arrays, the stores write dst[j*ld..j*ld+16] for
    // j < 16, inside `dst` (asserted).
    unsafe { transpose16_avx512(src, valid, dst.as_mut_ptr(), ld) }
}

/// # Safety
/// AVX-512F available; `dst` valid for writes at `j*ld .. j*ld + 16`, j < 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose16_avx512(src: &[&[f32; 16]; 16], valid: usize, dst: *mut f32, ld: usize) {
    use std::arch::x86_64::*;
    let r: [__m512; 16] = std::array::from_fn(|i| {
        if i < valid {
            // SAFETY: each source holds 16 floats.
            unsafe { _mm512_loadu_ps(src[i].as_ptr()) }
        } else {
            _mm512_setzero_ps()
        }
    });
    // per 128-bit lane L: t[2q] = rows 2q, 2q+1 at columns 4L, 4L+1
    // interleaved, t[2q+1] the same at 4L+2, 4L+3
    let t: [__m512; 16] = std::array::from_fn(|i| {
        let (a, b) = (r[i & !1], r[i | 1]);
        if i % 2 == 0 {
            _mm512_unpacklo_ps(a, b)
        } else {
            _mm512_unpackhi_ps(a, b)
        }
    });
    // u[4g + c], lane L: rows 4g..4g+4 of column 4L + c
    let u: [__m512; 16] = std::array::from_fn(|i| {
        let (g, c) = (i / 4, i % 4);
        let (a, b) = (t[4 * g + (c / 2)], t[4 * g + 2 + (c / 2)]);
        if c % 2 == 0 {
            _mm512_shuffle_ps::<0x44>(a, b)
        } else {
            _mm512_shuffle_ps::<0xEE>(a, b)
        }
    });
    for c in 0..4 {
        let v = _mm512_shuffle_f32x4::<0x88>(u[c], u[4 + c]);
        let w = _mm512_shuffle_f32x4::<0xDD>(u[c], u[4 + c]);
        let v2 = _mm512_shuffle_f32x4::<0x88>(u[8 + c], u[12 + c]);
        let w2 = _mm512_shuffle_f32x4::<0xDD>(u[8 + c], u[12 + c]);
        let out = [
            (c, _mm512_shuffle_f32x4::<0x88>(v, v2)),
            (4 + c, _mm512_shuffle_f32x4::<0x88>(w, w2)),
            (8 + c, _mm512_shuffle_f32x4::<0xDD>(v, v2)),
            (12 + c, _mm512_shuffle_f32x4::<0xDD>(w, w2)),
        ];
        for (j, x) in out {
            // SAFETY: j < 16: inside dst (caller).
            unsafe { _mm512_storeu_ps(dst.add(j * ld), x) };
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose16_avx512(_: &[&[f32; 16]; 16], _: usize, _: *mut f32, _: usize) {
    unreachable!("the packed kernel runs only where `available` says so")
}

/// Most row panels of one A block.
const MAX_PANELS: usize = MC / MR + 1;

/// How the `mc` rows of an A block are cut into panels: (first row,
/// rows) each, and how many. Whole `MR` panels, except that a remainder
/// below `MR / 2` is merged with the last whole panel and the two split
/// evenly (64 rows: 4 x 12 + 2 x 8), since a register tile of few rows
/// has too few accumulators to hide the FMA latency.
fn row_panels(mc: usize) -> ([(usize, usize); MAX_PANELS], usize) {
    let (q, r) = (mc / MR, mc % MR);
    let mut out = [(0, 0); MAX_PANELS];
    let mut heights = [MR; MAX_PANELS];
    let count = if r == 0 {
        q
    } else if q >= 1 && r < MR / 2 {
        heights[q - 1] = (MR + r).div_ceil(2);
        heights[q] = (MR + r) / 2;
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
fn pack_a(a: &View<'_>, ic: usize, mc: usize, pc: usize, kc: usize, out: &mut [f32]) {
    let (panels, count) = row_panels(mc);
    for (&(r0, h), panel) in panels[..count].iter().zip(out.chunks_exact_mut(kc * MR)) {
        let i0 = ic + r0;
        if a.rs == 1 {
            // column-major A: each column's MR values are contiguous
            for (p, col) in panel.chunks_exact_mut(MR).enumerate() {
                let s = a.off + (pc + p) * a.cs + i0;
                col[..h].copy_from_slice(&a.data[s..s + h]);
            }
        } else if a.cs == 1 {
            // row-major A (weights): transpose MR rows of kc values (a short
            // panel repeats its last row into the unread slots)
            let rows: [&[f32]; MR] = std::array::from_fn(|i| {
                let s = a.off + (i0 + i.min(h - 1)) * a.rs + pc;
                &a.data[s..s + kc]
            });
            // 16 columns at a time through the register transpose (into a
            // 16-wide scratch: panel rows are MR = 12 wide), the rest one by one
            let whole = kc / 16 * 16;
            let mut t = [0f32; 16 * 16];
            for p0 in (0..whole).step_by(16) {
                let src: [&[f32; 16]; 16] = std::array::from_fn(|i| {
                    rows[i.min(MR - 1)][p0..p0 + 16]
                        .try_into()
                        .expect("16 values")
                });
                transpose16(&src, MR, &mut t, 16);
                for (j, col) in panel[p0 * MR..(p0 + 16) * MR]
                    .chunks_exact_mut(MR)
                    .enumerate()
                {
                    col.copy_from_slice(&t[j * 16..j * 16 + MR]);
                }
            }
            for (p, col) in panel.chunks_exact_mut(MR).enumerate().skip(whole) {
                for (i, d) in col.iter_mut().enumerate() {
                    *d = rows[i][p];
                }
            }
        } else {
            for (p, col) in panel.chunks_exact_mut(MR).enumerate() {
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
/// `c.ldc`; AVX-512F available.
#[inline(always)]
unsafe fn tile(mr: usize, nr: usize, kc: usize, ap: &[f32], bp: &[f32], c: Out, add: bool) {
    assert!(ap.len() >= kc * MR && bp.len() >= kc * NR);
    assert!((1..=MR).contains(&mr) && (1..=NR).contains(&nr));
    let (m0, m1) = masks(nr);
    let (a, b) = (ap.as_ptr(), bp.as_ptr());
    // a last panel of at most 16 columns needs only one vector per row
    let one = nr <= NR / 2;
    macro_rules! run {
        ($($r:literal)*) => {
            match (mr, one) {
                // SAFETY: the panels hold kc*MR and kc*NR floats (checked),
                // C's rows and the masked columns are the caller's contract.
                $(($r, false) => unsafe { micro::<$r, 2>(kc, a, b, c.ptr, c.ldc, add, [m0, m1]) },
                  // SAFETY: as above, with one vector of columns.
                  ($r, true) => unsafe { micro::<$r, 1>(kc, a, b, c.ptr, c.ldc, add, [m0, m1]) },)*
                _ => unreachable!(),
            }
        };
    }
    run!(1 2 3 4 5 6 7 8 9 10 11 12);
}

/// Lane masks of the two column vectors for `nr` valid columns.
fn masks(nr: usize) -> (u16, u16) {
    let bits = |n: usize| if n >= 16 { u16::MAX } else { (1u16 << n) - 1 };
    (bits(nr), bits(nr.saturating_sub(16)))
}

/// The register tile: `M` rows x `V` vectors of 16 columns, summed over
/// `kc` from zero, then stored into (or, with `add`, added to) C through
/// the column masks.
///
/// # Safety
/// AVX-512F must be available; `a` must be valid for `kc*MR` reads, `b`
/// for `kc*NR`, and `c` for reads and writes of rows `0..M` (stride
/// `ldc`) at the columns the masks select.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn micro<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
    masks: [u16; 2],
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); V]; M];
    for p in 0..kc {
        // SAFETY: p < kc and V <= 2, so these reads stay inside the panels (caller).
        let bv: [__m512; V] =
            std::array::from_fn(|v| unsafe { _mm512_loadu_ps(b.add(p * NR + 16 * v)) });
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: i < M <= MR, inside the A panel (caller).
            let av = _mm512_set1_ps(unsafe { *a.add(p * MR + i) });
            for v in 0..V {
                row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        for (v, &x) in row.iter().enumerate() {
            // SAFETY: row i < M of C, columns limited by the masks (caller).
            unsafe {
                let r = c.add(i * ldc + 16 * v);
                let x = if add {
                    _mm512_add_ps(x, _mm512_maskz_loadu_ps(masks[v], r))
                } else {
                    x
                };
                _mm512_mask_storeu_ps(r, masks[v], x);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn micro<const M: usize, const V: usize>(
    _: usize,
    _: *const f32,
    _: *const f32,
    _: *mut f32,
    _: usize,
    _: bool,
    _: [u16; 2],
) {
    unreachable!("the packed kernel runs only where `available` says so")
}
