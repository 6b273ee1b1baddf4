//! The packed GEMM's AVX2 + FMA half: a 6 x 16 register tile (6 rows x two
//! ymm = 12 of the 16 vector registers as accumulators, two for B and one
//! for the broadcast of A), which also reads a row- or column-major A in
//! place for products of few columns, and an 8 x 8 register transpose for
//! the packing.
//! The same sums in the same order as the AVX-512 tile (`KC` is shared),
//! so products are bit-identical on either path.

use super::{InPlace, KC, Kernel, MAX_LANES, PREFETCH_COLS};

/// `$micro::<M, V>$args` for a tile of `$mr` rows (1..=6) and one vector
/// of columns (`$one`) or two: the AVX-512 tiles' dispatch over AVX2's rows.
macro_rules! by_tile_shape {
    ($micro:ident $args:tt, $mr:expr, $one:expr) => {
        super::avx512::by_tile_shape!(@rows $micro $args, $mr, $one; 1 2 3 4 5 6)
    };
}

/// AVX2 + FMA (`Isa::Avx2`).
pub(crate) struct Avx2;

impl Kernel for Avx2 {
    const MR: usize = 6;
    const NR: usize = 16;
    const LANES: usize = 8;
    const MC: usize = 16 * Self::MR;
    const NC: usize = 64 * Self::NR;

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
        // a last panel of at most 8 columns needs only one vector per row
        let one = nr <= Self::LANES;
        // SAFETY: the caller's contract (`Kernel::tile`).
        unsafe { by_tile_shape!(micro(kc, a, Self::MR, b, c, ldc, add, nr), mr, one) }
    }

    const A_IN_PLACE: bool = true;
    // 2048 x n x 2048 with A column-major on a Zen 3, 2 threads: in place
    // 1.9x faster at 16 columns, 1.25x at 32, 5 % at 64, even at 96, 5-10 %
    // slower at 128 (row-major A: faster up to 256 columns); with the
    // prefetch, Zen 4's AVX2 path: 1.6x slower in place at 256 columns
    // (its 6-row tile shares each 16-float line of a column with two others)
    const IN_PLACE_COL_MAX: usize = 64;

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
        let one = nr <= Self::LANES;
        // SAFETY: the caller's contract (`Kernel::tile_in_place`): a
        // column-major A steps `cs` per column, a row-major one `rs` per row.
        unsafe {
            if a.rs == 1 {
                by_tile_shape!(micro(kc, a.ptr, a.cs, b, c, ldc, add, nr), mr, one)
            } else {
                by_tile_shape!(micro_rows(kc, a.ptr, a.rs, b, c, ldc, add, nr), mr, one)
            }
        }
    }

    unsafe fn transpose(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize) {
        // SAFETY: the caller's contract (`Kernel::transpose`).
        unsafe { transpose8(src, valid, dst, ld) }
    }
}

// the B panel of one KC block takes half of a 32 KiB L1
const _: () = assert!(KC * Avx2::NR * 4 <= 16 * 1024 && Avx2::LANES <= MAX_LANES);

/// The register tile: `M` rows x `V` vectors of 8 columns, summed over
/// `kc` from zero, then stored into (or, with `add`, added to) C; the
/// columns from `nr` on are left alone (masked loads and stores, used only
/// on a last, partial panel: AMD's masked stores are slow). Row i of A's
/// column p is at `a + p*cs + i`: a packed panel (`cs = MR`) or a
/// column-major A read in place.
///
/// # Safety
/// AVX2 and FMA must be available; `a` must be valid for reads at
/// `p*cs + i`, p < kc, i < M, `b` for `kc*NR`, and `c` for reads and
/// writes of rows `0..M` (stride `ldc`) at columns `0..nr`, `nr <= 8 V`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    cs: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
    nr: usize,
) {
    use std::arch::x86_64::*;
    const NR: usize = Avx2::NR;
    let mut acc = [[_mm256_setzero_ps(); V]; M];
    // packed panels step MR per column; a column-major A read in place
    // steps its column length
    let in_place = cs > Avx2::MR;
    for p in 0..kc {
        // SAFETY: p < kc and V <= 2, so these reads stay inside the panels (caller).
        let bv: [__m256; V] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(b.add(p * NR + 8 * v)) });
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
            let av = _mm256_set1_ps(unsafe { *col.add(i) });
            for v in 0..V {
                row[v] = _mm256_fmadd_ps(av, bv[v], row[v]);
            }
        }
    }
    // SAFETY: C's rows and columns below nr are the caller's contract.
    unsafe { store_tile(&acc, c, ldc, add, nr) }
}

/// `micro` reading a row-major A where it lies (row i of column p at
/// `a + i*rs + p`): the same FMAs in the same order, so the same sums.
///
/// # Safety
/// As `micro`, with `a` valid for reads at `i*rs + p`, p < kc, i < M.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_rows<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    rs: usize,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
    nr: usize,
) {
    use std::arch::x86_64::*;
    const NR: usize = Avx2::NR;
    let mut acc = [[_mm256_setzero_ps(); V]; M];
    let mut rows = [a; M];
    for (i, r) in rows.iter_mut().enumerate() {
        // SAFETY: row i < M of A (caller).
        *r = unsafe { a.add(i * rs) };
    }
    for p in 0..kc {
        // SAFETY: p < kc and V <= 2, so these reads stay inside the panel (caller).
        let bv: [__m256; V] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(b.add(p * NR + 8 * v)) });
        for (row, &r) in acc.iter_mut().zip(&rows) {
            // SAFETY: column p < kc of a row of A (caller).
            let av = _mm256_set1_ps(unsafe { *r.add(p) });
            for v in 0..V {
                row[v] = _mm256_fmadd_ps(av, bv[v], row[v]);
            }
        }
    }
    // SAFETY: C's rows and columns below nr are the caller's contract.
    unsafe { store_tile(&acc, c, ldc, add, nr) }
}

/// The accumulators of an `M` x `V`-vector tile stored into (or, with
/// `add`, added to) C, columns below `nr`: the AVX2 tiles' end. Always
/// inlined, so the accumulators stay in registers.
///
/// # Safety
/// AVX2 available; `c` valid for reads and writes of rows `0..M` (stride
/// `ldc`) at columns `0..nr`, `nr <= 8 V`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store_tile<const M: usize, const V: usize>(
    acc: &[[std::arch::x86_64::__m256; V]; M],
    c: *mut f32,
    ldc: usize,
    add: bool,
    nr: usize,
) {
    use std::arch::x86_64::*;
    let full = nr == 8 * V;
    // SAFETY: AVX2 is available (caller).
    let masks: [__m256i; V] = unsafe {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        std::array::from_fn(|v| {
            _mm256_cmpgt_epi32(
                _mm256_set1_epi32(nr.saturating_sub(8 * v).min(8) as i32),
                lane,
            )
        })
    };
    for (i, row) in acc.iter().enumerate() {
        for (v, &x) in row.iter().enumerate() {
            // SAFETY: row i < M of C; whole vectors only when all 8 V
            // columns are C's, else the masks hold the columns below nr (caller).
            unsafe {
                let r = c.add(i * ldc + 8 * v);
                if full {
                    let x = if add {
                        _mm256_add_ps(x, _mm256_loadu_ps(r))
                    } else {
                        x
                    };
                    _mm256_storeu_ps(r, x);
                } else {
                    let x = if add {
                        _mm256_add_ps(x, _mm256_maskload_ps(r, masks[v]))
                    } else {
                        x
                    };
                    _mm256_maskstore_ps(r, masks[v], x);
                }
            }
        }
    }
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
    _: usize,
) {
    unreachable!("the packed kernel runs only where `available` says so")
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
    _: usize,
) {
    unreachable!("the packed kernel runs only where `available` says so")
}

/// `dst[j*ld + i] = src[i][j]` for i, j < 8, with rows `i >= valid` taken
/// as zeros.
///
/// # Safety
/// AVX available; `src[i]` holds 8 floats for `i < valid`; `dst` valid for
/// writes at `j*ld .. j*ld + 8`, j < 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose8(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize) {
    use std::arch::x86_64::*;
    let r: [__m256; 8] = std::array::from_fn(|i| {
        if i < valid {
            // SAFETY: source i holds 8 floats (caller).
            unsafe { _mm256_loadu_ps(src[i].as_ptr()) }
        } else {
            _mm256_setzero_ps()
        }
    });
    // per 128-bit lane L (columns 4L..4L+4): t[2q] = rows 2q, 2q+1 at
    // columns 4L, 4L+1 interleaved, t[2q+1] the same at 4L+2, 4L+3
    let t: [__m256; 8] = std::array::from_fn(|i| {
        let (a, b) = (r[i & !1], r[i | 1]);
        if i % 2 == 0 {
            _mm256_unpacklo_ps(a, b)
        } else {
            _mm256_unpackhi_ps(a, b)
        }
    });
    // u[4g + c], lane L: rows 4g..4g+4 of column 4L + c
    let u: [__m256; 8] = std::array::from_fn(|i| {
        let (g, c) = (i / 4, i % 4);
        let (a, b) = (t[4 * g + (c / 2)], t[4 * g + 2 + (c / 2)]);
        if c % 2 == 0 {
            _mm256_shuffle_ps::<0x44>(a, b)
        } else {
            _mm256_shuffle_ps::<0xEE>(a, b)
        }
    });
    for c in 0..4 {
        // column c: the low lanes of rows 0..4 and 4..8; column 4 + c: the high ones
        let out = [
            (c, _mm256_permute2f128_ps::<0x20>(u[c], u[4 + c])),
            (4 + c, _mm256_permute2f128_ps::<0x31>(u[c], u[4 + c])),
        ];
        for (j, x) in out {
            // SAFETY: j < 8: inside dst (caller).
            unsafe { _mm256_storeu_ps(dst.add(j * ld), x) };
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose8(_: &[&[f32]; MAX_LANES], _: usize, _: *mut f32, _: usize) {
    unreachable!("the packed kernel runs only where `available` says so")
}
