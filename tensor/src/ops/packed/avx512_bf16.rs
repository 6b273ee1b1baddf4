//! The packed GEMM on AVX-512-BF16: the AVX-512 kernel's 12 x 32 register
//! tile and blocks, with each pair of packed rows (k, k+1) turned into one
//! row of bf16 pairs (`pair_rows`), so that one `vdpbf16ps` adds two
//! products to each of 16 float32 accumulators where an FMA adds one.
//!
//! For products marked bf16 (`View::bf16`): the pairing rounds each float32
//! to the nearest bf16 (which leaves a bf16 value as it is). Sums run in
//! float32 as on the float32 kernel, two products at a time per lane (in
//! the order the CPU's `vdpbf16ps` has); denormal operands and results
//! count as zero there (the instruction's rule).

#[cfg(target_arch = "x86_64")]
use super::avx512::store_tile;
use super::avx512::{Avx512, by_tile_shape, masks};
use super::{Kernel, MAX_LANES};
use crate::bf16::round_bits;

/// AVX-512-BF16 (`Bf16Unit::Avx512Bf16`).
pub(crate) struct Avx512Bf16;

impl Kernel for Avx512Bf16 {
    const MR: usize = Avx512::MR;
    const NR: usize = Avx512::NR;
    const LANES: usize = Avx512::LANES;
    const MC: usize = Avx512::MC;
    const NC: usize = Avx512::NC;
    const PAIRS: bool = true;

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
        let (masks, one) = (masks(nr), nr <= Self::LANES);
        let (a, b) = (a.cast::<u32>(), b.cast::<u32>());
        // SAFETY: the caller's contract (`Kernel::tile`), the panels paired
        // (`PAIRS`): kc.div_ceil(2) rows of pairs.
        unsafe { by_tile_shape!(micro(kc, a, b, c, ldc, add, masks), mr, one) }
    }

    unsafe fn transpose(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize) {
        // SAFETY: the caller's contract; AVX-512-BF16 implies AVX-512F.
        unsafe { Avx512::transpose(src, valid, dst, ld) }
    }
}

/// Rows `2q` and `2q + 1` of a packed panel (`kc` rows of `W` floats)
/// become row `q` of `W` pairs (low half: row 2q's nearest bf16, high:
/// row 2q + 1's, zero past the last row), in place: row q of pairs ends where
/// row 2q began, so it never overwrites a row still to be read.
pub(crate) fn pair_rows<const W: usize>(panel: &mut [f32], kc: usize) {
    let bits: &mut [u32] = bytemuck::cast_slice_mut(&mut panel[..kc * W]);
    for q in 0..kc.div_ceil(2) {
        let lo: [u32; W] = bits[2 * q * W..][..W].try_into().expect("W");
        let hi: [u32; W] = if 2 * q + 1 < kc {
            bits[(2 * q + 1) * W..][..W].try_into().expect("W")
        } else {
            [0; W]
        };
        let row: &mut [u32; W] = (&mut bits[q * W..][..W]).try_into().expect("W");
        for j in 0..W {
            row[j] = (round_bits(hi[j]) << 16) | round_bits(lo[j]);
        }
    }
}

/// The register tile: `M` rows x `V` vectors of 16 columns, summed over
/// `kc.div_ceil(2)` rows of pairs from zero, then stored into (or, with
/// `add`, added to) C through the column masks.
///
/// # Safety
/// AVX-512F and AVX-512-BF16 available; `a` valid for `kc.div_ceil(2)*MR`
/// reads, `b` for `kc.div_ceil(2)*NR`, `c` for reads and writes of rows
/// `0..M` (stride `ldc`) at the columns the masks select.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn micro<const M: usize, const V: usize>(
    kc: usize,
    a: *const u32,
    b: *const u32,
    c: *mut f32,
    ldc: usize,
    add: bool,
    masks: [u16; 2],
) {
    use std::arch::x86_64::*;
    const MR: usize = Avx512Bf16::MR;
    const NR: usize = Avx512Bf16::NR;
    let mut acc = [[_mm512_setzero_ps(); V]; M];
    for q in 0..kc.div_ceil(2) {
        let bv: [__m512bh; V] = std::array::from_fn(|v| {
            // SAFETY: q < kc.div_ceil(2) and V <= 2: inside the B panel (caller).
            as_bh(unsafe { _mm512_loadu_si512(b.add(q * NR + 16 * v).cast()) })
        });
        for (i, row) in acc.iter_mut().enumerate() {
            // SAFETY: i < M <= MR: inside the A panel (caller).
            let av = as_bh(_mm512_set1_epi32(unsafe { *a.add(q * MR + i) } as i32));
            for v in 0..V {
                row[v] = _mm512_dpbf16_ps(row[v], av, bv[v]);
            }
        }
    }
    // SAFETY: C's rows and masked columns are the caller's contract.
    unsafe { store_tile(&acc, c, ldc, add, masks) }
}

/// 32 bf16 values from the bits of a vector (a reinterpretation).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn as_bh(v: std::arch::x86_64::__m512i) -> std::arch::x86_64::__m512bh {
    // SAFETY: both are 64-byte vectors of plain bits, any pattern valid.
    unsafe { std::mem::transmute(v) }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn micro<const M: usize, const V: usize>(
    _: usize,
    _: *const u32,
    _: *const u32,
    _: *mut f32,
    _: usize,
    _: bool,
    _: [u16; 2],
) {
    unreachable!("the bf16 kernel runs only where `bf16_unit` says so")
}
