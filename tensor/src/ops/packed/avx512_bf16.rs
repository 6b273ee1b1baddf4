//! The packed GEMM on AVX-512-BF16: the AVX-512 kernel's 12 x 32 register
//! tile and blocks, with the panels packed as rows of bf16 pairs (row q of
//! a panel holds what would be its rows 2q and 2q + 1), so that one
//! `vdpbf16ps` adds two products to each of 16 float32 accumulators where
//! an FMA adds one.
//!
//! For products marked bf16 (`View::bf16`): the packing rounds each float32
//! to the nearest bf16 (which leaves a bf16 value as it is) as it copies,
//! with `vcvtne2ps2bf16` on the layouts the products have (row-major and
//! column-major operands); other views are packed as float32 first and
//! paired in place (`pair_rows`). Sums run in float32 as on the float32
//! kernel, two products at a time per lane (in the order the CPU's
//! `vdpbf16ps` has). Denormal operands count as zero, in the conversion and
//! in the product alike (the instructions' rule, which `unit_round` follows
//! where the packing rounds without them).

#[cfg(target_arch = "x86_64")]
use super::avx512::store_tile;
#[cfg(target_arch = "x86_64")]
use super::avx512::transpose_regs;
use super::avx512::{Avx512, by_tile_shape, masks};
use super::{Kernel, MAX_LANES, View, pack_a, pack_b, row_panels};
use crate::bf16::round_bits;
use crate::isa::Bf16Unit;

/// AVX-512-BF16 (`Bf16Unit::Avx512Bf16`); its B panels are the AMX
/// kernel's too (`amx.rs`).
pub(crate) struct Avx512Bf16;

impl Kernel for Avx512Bf16 {
    const MR: usize = Avx512::MR;
    const NR: usize = Avx512::NR;
    const LANES: usize = Avx512::LANES;
    const MC: usize = Avx512::MC;
    const NC: usize = Avx512::NC;
    const K_STEP: usize = 2;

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
        // (`pack_a_block`, `pack_b_block`): kc.div_ceil(2) rows of pairs.
        unsafe { by_tile_shape!(micro(kc, a, b, c, ldc, add, masks), mr, one) }
    }

    unsafe fn transpose(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize) {
        // SAFETY: the caller's contract; AVX-512-BF16 implies AVX-512F.
        unsafe { Avx512::transpose(src, valid, dst, ld) }
    }

    fn pack_a_block(a: &View<'_>, ic: usize, mc: usize, pc: usize, kc: usize, out: &mut [f32]) {
        const MR: usize = Avx512Bf16::MR;
        if a.rs != 1 && a.cs != 1 {
            pack_a::<Self>(a, ic, mc, pc, kc, out);
            let count = row_panels::<Self>(mc).1;
            for panel in out.chunks_exact_mut(kc * MR).take(count) {
                pair_rows::<MR>(panel, kc);
            }
            return;
        }
        let (panels, count) = row_panels::<Self>(mc);
        assert!(
            count * kc * MR <= out.len(),
            "internal: A block of {mc} x {kc}"
        );
        let pairs = kc.div_ceil(2);
        for (&(r0, h), panel) in panels[..count].iter().zip(out.chunks_exact_mut(kc * MR)) {
            let i0 = ic + r0;
            let bits: &mut [u32] = bytemuck::cast_slice_mut(&mut panel[..pairs * MR]);
            if a.rs == 1 {
                // column-major A: column k's rows are contiguous; row q of
                // pairs interleaves columns 2q and 2q + 1
                let col = |p: usize| &a.data[a.off + (pc + p) * a.cs + i0..][..h];
                for (q, row) in bits.chunks_exact_mut(MR).enumerate() {
                    let hi = (2 * q + 1 < kc).then(|| col(2 * q + 1));
                    interleave(col(2 * q), hi, &mut row[..h]);
                }
            } else {
                // row-major A (weights): a row's pairs (k, k + 1) are
                // adjacent, so the panel is the transpose of the rounded rows
                let rows: [&[f32]; MR] = std::array::from_fn(|i| {
                    &a.data[a.off + (i0 + i.min(h - 1)) * a.rs + pc..][..kc]
                });
                transpose_pairs(&rows[..h], kc, bits, MR, h);
            }
        }
    }

    fn pack_b_block(b: &View<'_>, pc: usize, kc: usize, jc: usize, nc: usize, out: &mut [f32]) {
        const NR: usize = Avx512Bf16::NR;
        let pairs = kc.div_ceil(2);
        let transposed = b.rs == 1 && (b.cs != 1 || b.cols_at.is_some()) && b.rows_at.is_none();
        let row_major = b.cs == 1 && b.cols_at.is_none();
        if !transposed && !row_major {
            pack_b::<Self>(b, pc, kc, jc, nc, out);
            for panel in out.chunks_exact_mut(kc * NR).take(nc.div_ceil(NR)) {
                pair_rows::<NR>(panel, kc);
            }
            return;
        }
        for (jp, panel) in out[..nc.div_ceil(NR) * kc * NR]
            .chunks_exact_mut(kc * NR)
            .enumerate()
        {
            let j0 = jc + jp * NR;
            let w = NR.min(jc + nc - j0);
            let bits: &mut [u32] = bytemuck::cast_slice_mut(&mut panel[..pairs * NR]);
            if transposed {
                // column-major B: a column's pairs (k, k + 1) are adjacent
                for half in 0..NR / 16 {
                    let valid = w.saturating_sub(16 * half).min(16);
                    let cols: [&[f32]; 16] = std::array::from_fn(|j| {
                        &b.data[b.col(j0 + (16 * half + j).min(w - 1)) + pc..][..kc]
                    });
                    transpose_pairs(&cols[..valid], kc, &mut bits[16 * half..], NR, 16);
                }
            } else {
                // row-major B: row q of pairs interleaves rows 2q and 2q + 1
                let row = |p: usize| &b.data[b.row(pc + p) + j0..][..w];
                for (q, dst) in bits.chunks_exact_mut(NR).enumerate() {
                    let hi = (2 * q + 1 < kc).then(|| row(2 * q + 1));
                    interleave(row(2 * q), hi, dst);
                }
            }
        }
    }
}

/// The bits of `b`'s nearest bf16 as the unit rounds: to nearest even,
/// a denormal to zero of its sign (`vcvtne2ps2bf16`'s rule).
#[inline(always)]
fn unit_round(b: u32) -> u32 {
    if b & 0x7f80_0000 == 0 {
        (b >> 16) & 0x8000
    } else {
        round_bits(b)
    }
}

/// The bits of `x`'s bf16 as the unit rounds it (`unit_round`).
#[inline(always)]
pub(super) fn unit_bf16(x: f32) -> u16 {
    unit_round(x.to_bits()) as u16
}

/// One pair of `lo` (low half) and `hi` (high; zero for none).
#[inline(always)]
pub(crate) fn pair(lo: f32, hi: Option<f32>) -> u32 {
    (hi.map_or(0, |h| unit_round(h.to_bits())) << 16) | unit_round(lo.to_bits())
}

/// `dst[j] = pair(lo[j], hi[j])` for a row of any length (`hi`, where
/// there is one, and `dst` as long as `lo`): the direct kernel's input in
/// pairs of channels (`conv/direct.rs`).
pub(crate) fn pair_row(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
    assert!(
        Bf16Unit::Avx512Bf16.supported()
            && dst.len() == lo.len()
            && hi.is_none_or(|h| h.len() == lo.len()),
        "internal: pair_row of {} values into {} without the unit or of unequal rows",
        lo.len(),
        dst.len()
    );
    for (i, d) in dst.chunks_mut(32).enumerate() {
        let at = 32 * i..32 * i + d.len();
        interleave(&lo[at.clone()], hi.map(|h| &h[at]), d);
    }
}

/// `dst[j]` = the bits of `src[j]`'s bf16 as the unit rounds it
/// (`unit_round`), for rows of any length: the direct kernel's weight
/// gradient reads its operands so (`conv/direct.rs`).
pub(crate) fn round_row(src: &[f32], dst: &mut [u16]) {
    assert!(
        Bf16Unit::Avx512Bf16.supported() && dst.len() == src.len(),
        "internal: round_row of {} values into {} without the unit",
        src.len(),
        dst.len()
    );
    let whole = src.len() / 16 * 16;
    // SAFETY: the CPU has AVX-512F and BF16 (asserted), and both slices
    // hold `whole` values.
    unsafe { round_row_simd(&src[..whole], &mut dst[..whole]) };
    for (d, &v) in dst[whole..].iter_mut().zip(&src[whole..]) {
        *d = unit_round(v.to_bits()) as u16;
    }
}

/// # Safety
/// AVX-512F and BF16 available; `dst` as long as `src`, a multiple of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn round_row_simd(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    for (s, d) in src.chunks_exact(16).zip(dst.chunks_exact_mut(16)) {
        // SAFETY: 16 floats of `s`, 16 bf16 (32 bytes) of `d`.
        unsafe {
            let v: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(_mm512_loadu_ps(s.as_ptr())));
            _mm256_storeu_si256(d.as_mut_ptr().cast(), v);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn round_row_simd(_: &[f32], _: &mut [u16]) {
    unreachable!("the bf16 kernel runs only where `bf16_unit` says so")
}

/// `dst[j] = pair(lo[j], hi[j])` for `j < lo.len()`, zero for the rest of
/// `dst` (at most 32 lanes; `hi` as long as `lo`, `lo` no longer than `dst`).
pub(super) fn interleave(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
    assert!(lo.len() <= dst.len() && dst.len() <= 32 && hi.is_none_or(|h| h.len() == lo.len()));
    // SAFETY: `Avx512Bf16` runs only where `bf16_unit` found AVX-512F, BW
    // and BF16; the lengths are as `interleave_simd` needs (asserted).
    unsafe { interleave_simd(lo, hi, dst) }
}

/// # Safety
/// AVX-512F, BW and BF16 available; lengths as `interleave` asserts.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn interleave_simd(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
    use std::arch::x86_64::*;
    // word 2j takes word j (lo's lane j), word 2j + 1 word 16 + j (hi's)
    const IDX: [u16; 32] = {
        let mut t = [0u16; 32];
        let mut j = 0;
        while j < 16 {
            t[2 * j] = j as u16;
            t[2 * j + 1] = 16 + j as u16;
            j += 1;
        }
        t
    };
    // SAFETY: 64 bytes from a 64-byte array.
    let idx = unsafe { _mm512_loadu_si512(IDX.as_ptr().cast()) };
    let bits = |n: usize| if n >= 16 { u16::MAX } else { (1u16 << n) - 1 };
    for h in 0..dst.len().div_ceil(16) {
        let (valid, lanes) = (
            lo.len().saturating_sub(16 * h).min(16),
            (dst.len() - 16 * h).min(16),
        );
        let load = |s: &[f32]| {
            if valid == 0 {
                _mm512_setzero_ps()
            } else if valid == 16 {
                // SAFETY: lanes 16h .. 16h + 16 of `s`.
                unsafe { _mm512_loadu_ps(s.as_ptr().add(16 * h)) }
            } else {
                // SAFETY: lanes 16h .. 16h + valid of `s` (valid > 0, so 16h
                // is inside it); the mask suppresses the rest.
                unsafe { _mm512_maskz_loadu_ps(bits(valid), s.as_ptr().add(16 * h)) }
            }
        };
        let (l, u) = (load(lo), hi.map_or(_mm512_setzero_ps(), load));
        let words = bh_bits(_mm512_cvtne2ps_pbh(u, l));
        let out = _mm512_permutexvar_epi16(idx, words);
        // SAFETY: lanes 16h .. 16h + lanes of `dst`, inside it.
        unsafe {
            let p = dst.as_mut_ptr().add(16 * h);
            if lanes == 16 {
                _mm512_storeu_si512(p.cast(), out)
            } else {
                _mm512_mask_storeu_epi32(p.cast(), bits(lanes), out)
            }
        };
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn interleave_simd(_: &[f32], _: Option<&[f32]>, _: &mut [u32]) {
    unreachable!("the bf16 kernel runs only where `bf16_unit` says so")
}

/// `dst[q*ld + i] = pair(src[i][2q], src[i][2q + 1])` for `q <
/// kc.div_ceil(2)` and `i < width`, zero for `i >= src.len()`: the
/// transpose of `src`'s rows as pairs (at most 16 of `kc` floats each;
/// `src.len() <= width <= 16 <= ld` or `width <= ld`).
fn transpose_pairs(src: &[&[f32]], kc: usize, dst: &mut [u32], ld: usize, width: usize) {
    let pairs = kc.div_ceil(2);
    assert!(src.len() <= width && width <= 16 && width <= ld && src.iter().all(|s| s.len() >= kc));
    if pairs == 0 {
        return;
    }
    assert!(
        dst.len() >= (pairs - 1) * ld + width,
        "internal: pairs destination too short"
    );
    let whole = kc / 32;
    // SAFETY: as `interleave`; rows hold kc floats, dst the rows of pairs
    // (asserted), and the SIMD part reads 32 * whole <= kc floats per row.
    unsafe { transpose_pairs_simd(src, whole, dst, ld, width) };
    for q in 16 * whole..pairs {
        for i in 0..width {
            dst[q * ld + i] = src.get(i).map_or(0, |s| {
                pair(s[2 * q], (2 * q + 1 < kc).then(|| s[2 * q + 1]))
            });
        }
    }
}

/// `transpose_pairs` for the first `16 * whole` pairs, 16 at a time: each
/// row's 32 floats rounded into 16 lanes of pairs, then the 16 x 16
/// register transpose.
///
/// # Safety
/// AVX-512F, BW and BF16 available; each row holds `32 * whole` floats;
/// `dst` holds `(16 * whole - 1) * ld + width` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn transpose_pairs_simd(
    src: &[&[f32]],
    whole: usize,
    dst: &mut [u32],
    ld: usize,
    width: usize,
) {
    use std::arch::x86_64::*;
    let mask = if width >= 16 {
        u16::MAX
    } else {
        (1u16 << width) - 1
    };
    for blk in 0..whole {
        let rows: [__m512; 16] = std::array::from_fn(|i| match src.get(i) {
            Some(s) => {
                // SAFETY: floats 32 blk .. 32 blk + 32 of the row (caller).
                let (l, u) = unsafe {
                    let p = s.as_ptr().add(32 * blk);
                    (_mm512_loadu_ps(p), _mm512_loadu_ps(p.add(16)))
                };
                // words 0..16 from l, 16..32 from u: as 32-bit lanes, the
                // pairs (2m, 2m + 1) in order
                _mm512_castsi512_ps(bh_bits(_mm512_cvtne2ps_pbh(u, l)))
            }
            None => _mm512_setzero_ps(),
        });
        // SAFETY: AVX-512F (this function's features).
        let t = unsafe { transpose_regs(rows) };
        for (j, x) in t.into_iter().enumerate() {
            // SAFETY: row 16 blk + j < 16 whole of dst, lanes below width.
            unsafe {
                let p = dst.as_mut_ptr().add((16 * blk + j) * ld).cast();
                if width == 16 {
                    _mm512_storeu_ps(p, x)
                } else {
                    _mm512_mask_storeu_ps(p, mask, x)
                }
            };
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose_pairs_simd(_: &[&[f32]], _: usize, _: &mut [u32], _: usize, _: usize) {
    unreachable!("the bf16 kernel runs only where `bf16_unit` says so")
}

/// Rows `2q` and `2q + 1` of a packed panel (`kc` rows of `W` floats)
/// become row `q` of `W` pairs (low half: row 2q's nearest bf16, high:
/// row 2q + 1's, zero past the last row), in place: row q of pairs ends where
/// row 2q began, so it never overwrites a row still to be read. For views
/// the pairing packers do not read directly.
fn pair_rows<const W: usize>(panel: &mut [f32], kc: usize) {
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
            row[j] = (unit_round(hi[j]) << 16) | unit_round(lo[j]);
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
pub(crate) fn as_bh(v: std::arch::x86_64::__m512i) -> std::arch::x86_64::__m512bh {
    // SAFETY: both are 64-byte vectors of plain bits, any pattern valid.
    unsafe { std::mem::transmute(v) }
}

/// The bits of 32 bf16 values (a reinterpretation).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn bh_bits(v: std::arch::x86_64::__m512bh) -> std::arch::x86_64::__m512i {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Values with every rounding case: ties either way, values just above
    /// and below them, denormals (which the unit flushes), NaNs, infinities.
    fn values(n: usize) -> Vec<f32> {
        let specials = [
            0x3f80_8000, // a tie, kept part even: down
            0x3f81_8000, // a tie, kept part odd: up
            0x3f80_8001,
            0x3f80_7fff,
            0x0000_0001, // denormals
            0x807f_ffff,
            0x7fc0_0001, // NaNs
            0xff80_0001,
            0x7f80_0000, // infinity
            0x7f7f_ffff, // rounds to infinity
        ];
        (0..n)
            .map(|i| match specials.get(i % 13) {
                Some(&b) => f32::from_bits(b),
                None => (i as f32 * 0.37).sin() * 1e3,
            })
            .collect()
    }

    /// `round_row` and `pair_row` against the scalar rule `unit_round`, on
    /// lengths with and without a vector part and a tail.
    #[test]
    fn rows_round_as_the_unit_rounds() {
        if !Bf16Unit::Avx512Bf16.supported() {
            return;
        }
        for n in [0, 1, 15, 16, 17, 31, 32, 33, 47, 70] {
            let (lo, hi) = (values(n), values(n + 5)[5..].to_vec());
            let want: Vec<u16> = lo.iter().map(|v| unit_round(v.to_bits()) as u16).collect();
            let mut got = vec![0u16; n];
            round_row(&lo, &mut got);
            assert_eq!(got, want, "round_row of {n}");
            let mut pairs = vec![0u32; n];
            pair_row(&lo, Some(&hi), &mut pairs);
            let want: Vec<u32> = (0..n).map(|j| pair(lo[j], Some(hi[j]))).collect();
            assert_eq!(pairs, want, "pair_row of {n}");
            pair_row(&lo, None, &mut pairs);
            let want: Vec<u32> = (0..n).map(|j| pair(lo[j], None)).collect();
            assert_eq!(pairs, want, "pair_row of {n} without a high half");
        }
    }
}
