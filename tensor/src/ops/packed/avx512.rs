//! The packed GEMM's AVX-512 half: a 12 x 32 register tile (12 rows x two
//! zmm = 24 of the 32 vector registers as accumulators) and a 16 x 16
//! register transpose for the packing.

use super::{InPlace, KC, Kernel, MAX_LANES, PREFETCH_COLS};

/// AVX-512 F (`Isa::Avx512`).
pub(crate) struct Avx512;

impl Kernel for Avx512 {
    const MR: usize = 12;
    const NR: usize = 32;
    const LANES: usize = 16;
    const MC: usize = 8 * Self::MR;
    const NC: usize = 32 * Self::NR;

    unsafe fn tile(
        mr: usize,
        nr: usize,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        add: bool,
    ) {
        // a last panel of at most 16 columns needs only one vector per row
        let (masks, one) = (masks(nr), nr <= Self::LANES);
        // SAFETY: the caller's contract (`Kernel::tile`).
        unsafe { by_tile_shape!(micro(kc, a, Self::MR, b, c, ldc, add, masks), mr, one) }
    }

    const A_IN_PLACE: bool = true;

    unsafe fn tile_in_place(
        mr: usize,
        nr: usize,
        kc: usize,
        a: InPlace,
        b: *const f32,
        c: *mut f32,
        ldc: usize,
        add: bool,
    ) {
        let (masks, one) = (masks(nr), nr <= Self::LANES);
        // SAFETY: the caller's contract (`Kernel::tile_in_place`).
        unsafe {
            if a.rs == 1 {
                by_tile_shape!(micro(kc, a.ptr, a.cs, b, c, ldc, add, masks), mr, one)
            } else if mr > 8 {
                // rows at a stride of 4 KiB (any power-of-two row length
                // from 1024 floats) share one L1 set, which holds 8 lines:
                // 12 rows streaming at once missed it on every step
                // (1024x16x1024: 101-107 GFLOP/s, split in two 131-163;
                // the same sums, so the same bits)
                let h = mr / 2;
                by_tile_shape!(micro_rows(kc, a.ptr, a.rs, b, c, ldc, add, masks), h, one);
                let (a2, c2) = (a.ptr.add(h * a.rs), c.add(h * ldc));
                by_tile_shape!(
                    micro_rows(kc, a2, a.rs, b, c2, ldc, add, masks),
                    mr - h,
                    one
                )
            } else {
                by_tile_shape!(micro_rows(kc, a.ptr, a.rs, b, c, ldc, add, masks), mr, one)
            }
        }
    }

    unsafe fn transpose(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize) {
        // SAFETY: the caller's contract (`Kernel::transpose`).
        unsafe { transpose16(src, valid, dst, ld) }
    }
}

// the B panel of one KC block fills a 32 KiB L1
const _: () = assert!(KC * Avx512::NR * 4 <= 32 * 1024 && Avx512::LANES == MAX_LANES);

/// Lane masks of the two column vectors for `nr` valid columns.
pub(crate) fn masks(nr: usize) -> [u16; 2] {
    let bits = |n: usize| if n >= 16 { u16::MAX } else { (1u16 << n) - 1 };
    [bits(nr), bits(nr.saturating_sub(16))]
}

/// `$micro::<M, V>$args` for a tile of `$mr` rows (1..=12) and one vector
/// of columns (`$one`) or two: the AVX-512 tiles' dispatch, an unsafe call
/// (the caller's block states why it is sound).
macro_rules! by_tile_shape {
    ($micro:ident $args:tt, $mr:expr, $one:expr) => {
        by_tile_shape!(@rows $micro $args, $mr, $one; 1 2 3 4 5 6 7 8 9 10 11 12)
    };
    (@rows $micro:ident $args:tt, $mr:expr, $one:expr; $($r:literal)*) => {
        match ($mr, $one) {
            $(($r, false) => $micro::<$r, 2> $args,
              ($r, true) => $micro::<$r, 1> $args,)*
            (mr, _) => unreachable!("internal: tile of {mr} rows"),
        }
    };
}
pub(crate) use by_tile_shape;

/// The accumulators of an `M` x `V`-vector tile stored into (or, with
/// `add`, added to) C through the column masks: the AVX-512 tiles' end.
///
/// Always inlined into its caller's AVX-512 code, so the accumulators stay
/// in registers (a call would spill all of them: measured 10 % of the
/// bf16 tile's time).
///
/// # Safety
/// AVX-512F available; `c` valid for reads and writes of rows `0..M`
/// (stride `ldc`) at the columns the masks select.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn store_tile<const M: usize, const V: usize>(
    acc: &[[std::arch::x86_64::__m512; V]; M],
    c: *mut f32,
    ldc: usize,
    add: bool,
    masks: [u16; 2],
) {
    use std::arch::x86_64::*;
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

/// The register tile: `M` rows x `V` vectors of 16 columns, summed over
/// `kc` from zero, then stored into (or, with `add`, added to) C through
/// the column masks. Row i of A's column p is at `a + p*cs + i`: a packed
/// panel (`cs = MR`) or a column-major A read in place.
///
/// # Safety
/// AVX-512F must be available; `a` must be valid for reads at `p*cs + i`
/// (p < kc, i < M), `b` for `kc*NR` reads, and `c` for reads and writes
/// of rows `0..M` (stride `ldc`) at the columns the masks select.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    cs: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
    masks: [u16; 2],
) {
    use std::arch::x86_64::*;
    const NR: usize = Avx512::NR;
    let mut acc = [[_mm512_setzero_ps(); V]; M];
    // packed panels step MR per column; a column-major A read in place
    // steps its column length
    let in_place = cs > Avx512::MR;
    for p in 0..kc {
        // SAFETY: p < kc and V <= 2, so these reads stay inside the panel (caller).
        let bv: [__m512; V] =
            std::array::from_fn(|v| unsafe { _mm512_loadu_ps(b.add(p * NR + 16 * v)) });
        // SAFETY: column p < kc of A (caller).
        let col = unsafe { a.add(p * cs) };
        if in_place {
            // a hint, never a fault: may point past A
            let ahead = col.wrapping_add(PREFETCH_COLS * cs);
            _mm_prefetch::<_MM_HINT_T0>(ahead.cast());
            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(M - 1).cast());
        }
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: row i < M of column p (caller).
            let av = _mm512_set1_ps(unsafe { *col.add(i) });
            for v in 0..V {
                row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
            }
        }
    }
    // SAFETY: C's rows and masked columns are the caller's contract.
    unsafe { store_tile(&acc, c, ldc, add, masks) }
}

/// `micro` reading a row-major A where it lies (row i of column p at
/// `a + i*rs + p`): the same FMAs in the same order, so the same sums.
///
/// # Safety
/// As `micro`, with `a` valid for reads at `i*rs + p`, p < kc, i < M.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_rows<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    rs: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
    masks: [u16; 2],
) {
    use std::arch::x86_64::*;
    const NR: usize = Avx512::NR;
    let mut acc = [[_mm512_setzero_ps(); V]; M];
    let mut rows = [a; M];
    for (i, r) in rows.iter_mut().enumerate() {
        // SAFETY: row i < M of A (caller).
        *r = unsafe { a.add(i * rs) };
    }
    for p in 0..kc {
        // SAFETY: p < kc and V <= 2, so these reads stay inside the panel (caller).
        let bv: [__m512; V] =
            std::array::from_fn(|v| unsafe { _mm512_loadu_ps(b.add(p * NR + 16 * v)) });
        for (row, &r) in acc.iter_mut().zip(&rows) {
            // SAFETY: column p < kc of a row of A (caller).
            let av = _mm512_set1_ps(unsafe { *r.add(p) });
            for v in 0..V {
                row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
            }
        }
    }
    // SAFETY: C's rows and masked columns are the caller's contract.
    unsafe { store_tile(&acc, c, ldc, add, masks) }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_rows<const M: usize, const V: usize>(
    _: usize,
    _: *const f32,
    _: usize,
    _: *const f32,
    _: *mut f32,
    _: usize,
    _: bool,
    _: [u16; 2],
) {
    unreachable!("the packed kernel runs only where `available` says so")
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn micro<const M: usize, const V: usize>(
    _: usize,
    _: *const f32,
    _: usize,
    _: *const f32,
    _: *mut f32,
    _: usize,
    _: bool,
    _: [u16; 2],
) {
    unreachable!("the packed kernel runs only where `available` says so")
}

/// `dst[j*ld + i] = src[i][j]` for i, j < 16, with rows `i >= valid`
/// taken as zeros.
///
/// # Safety
/// AVX-512F available; `src[i]` holds 16 floats for `i < valid`; `dst`
/// valid for writes at `j*ld .. j*ld + 16`, j < 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose16(src: &[&[f32]; 16], valid: usize, dst: *mut f32, ld: usize) {
    use std::arch::x86_64::*;
    let r: [__m512; 16] = std::array::from_fn(|i| {
        if i < valid {
            // SAFETY: source i holds 16 floats (caller).
            unsafe { _mm512_loadu_ps(src[i].as_ptr()) }
        } else {
            _mm512_setzero_ps()
        }
    });
    // SAFETY: AVX-512F (this function's feature).
    for (j, x) in unsafe { transpose_regs(r) }.into_iter().enumerate() {
        // SAFETY: j < 16: inside dst (caller).
        unsafe { _mm512_storeu_ps(dst.add(j * ld), x) };
    }
}

/// The 16 x 16 transpose in registers: lane i of output j is lane j of
/// input i (plain bit moves, so any 32-bit lanes, not only floats).
///
/// # Safety
/// AVX-512F available (always inlined into code compiled for it).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn transpose_regs(
    r: [std::arch::x86_64::__m512; 16],
) -> [std::arch::x86_64::__m512; 16] {
    use std::arch::x86_64::*;
    // SAFETY: AVX-512F (caller); shuffles of registers only.
    unsafe {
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
        let mut out = [_mm512_setzero_ps(); 16];
        for c in 0..4 {
            let v = _mm512_shuffle_f32x4::<0x88>(u[c], u[4 + c]);
            let w = _mm512_shuffle_f32x4::<0xDD>(u[c], u[4 + c]);
            let v2 = _mm512_shuffle_f32x4::<0x88>(u[8 + c], u[12 + c]);
            let w2 = _mm512_shuffle_f32x4::<0xDD>(u[8 + c], u[12 + c]);
            out[c] = _mm512_shuffle_f32x4::<0x88>(v, v2);
            out[4 + c] = _mm512_shuffle_f32x4::<0x88>(w, w2);
            out[8 + c] = _mm512_shuffle_f32x4::<0xDD>(v, v2);
            out[12 + c] = _mm512_shuffle_f32x4::<0xDD>(w, w2);
        }
        out
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose16(_: &[&[f32]; 16], _: usize, _: *mut f32, _: usize) {
    unreachable!("the packed kernel runs only where `available` says so")
}
