//! The packed GEMM on AMX tiles (`Bf16Unit::Amx`): a 32 x 32 block of C
//! in four 16 x 16 float32 tiles (tmm0-3), gaining per step of 32 values of
//! the inner dimension the products of two A tiles (tmm4-5: 16 rows x 32
//! bf16 each) and two B tiles (tmm6-7: 16 rows of 16 bf16 pairs), four
//! `tdpbf16ps`. The tile program is written over [`Tiles`]: the CPU's
//! instructions, or their model (`tiles.rs`) where tests ask for it.
//!
//! Layouts: B's panels are the AVX-512-BF16 kernel's (a row of 32 pairs
//! per two rows of the inner dimension: a tile's 16 pairs of a row are 64
//! bytes, the rows 128 apart). A's panels hold each row's pairs in order
//! (row i of a panel at `i * pairs`, pairs = kc / 2 rounded up), which is
//! how a tile row reads them. The inner dimension is not padded: the
//! pairs past the last whole step of 16 (and a sum of fewer) are added on
//! AVX-512-BF16 as the tile's values go to C, which is also where a tile of
//! fewer than 32 rows or columns is cut to size (the tiles compute whole
//! 16-row, 16-column quarters; rows of a short panel past its own are
//! whatever the buffer held, and their sums are never stored). A whole
//! tile with no pairs left over goes between C and the tiles directly.
//!
//! Each thread configures its tiles once per block of the product
//! (`Kernel::begin`) and releases them after (`Kernel::end`).

use std::marker::PhantomData;

#[cfg(target_arch = "x86_64")]
use super::avx512::store_tile;
use super::avx512::{Avx512, masks};
use super::avx512_bf16::{Avx512Bf16, interleave, unit_bf16};
use super::tiles::{Config, Tiles};
use super::{Kernel, MAX_LANES, View, round_row, row_panels};

/// The AMX kernel on tiles `U` (`tiles::Hardware` or `tiles::Model`).
pub(crate) struct Amx<U>(PhantomData<U>);

/// Pairs of the inner dimension per tile step (a tile row's 64 bytes).
pub(crate) const STEP_PAIRS: usize = 16;
/// Rows (and columns) of one tile of C.
const T: usize = 16;

/// Every tile 16 rows of 64 bytes: C's four (16 float32), A's two (32
/// bf16), B's two (16 pairs).
const CONFIG: Config = Config::new([T as u8; 8], [64; 8]);

const _: () = assert!(Avx512Bf16::NR == 2 * T && Avx512::LANES == MAX_LANES);

impl<U: Tiles> Kernel for Amx<U> {
    const MR: usize = 2 * T;
    const NR: usize = 2 * T;
    const LANES: usize = Avx512::LANES;
    const MC: usize = 8 * Self::MR;
    const NC: usize = Avx512::NC;
    const K_STEP: usize = 2 * STEP_PAIRS;

    unsafe fn begin() {
        // SAFETY: the caller's contract: this kernel runs only where
        // `bf16_unit` found AMX permitted (or on the model).
        unsafe { U::configure(&CONFIG) }
    }

    unsafe fn end() {
        // SAFETY: as for `begin`.
        unsafe { U::release() }
    }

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
        // SAFETY: the caller's contract (`Kernel::tile`), the panels as
        // `pack_a_block` and `pack_b_block` lay them out, `begin` called.
        unsafe { program::<U>(mr, nr, kc, a.cast(), b.cast(), c, ldc, add) }
    }

    unsafe fn transpose(src: &[&[f32]; MAX_LANES], valid: usize, dst: *mut f32, ld: usize) {
        // SAFETY: the caller's contract; the kernel needs AVX-512-BF16,
        // so AVX-512F.
        unsafe { Avx512::transpose(src, valid, dst, ld) }
    }

    fn pack_a_block(a: &View<'_>, ic: usize, mc: usize, pc: usize, kc: usize, out: &mut [f32]) {
        pack_a_rows::<Self>(a, ic, mc, pc, kc, out)
    }

    fn pack_b_block(b: &View<'_>, pc: usize, kc: usize, jc: usize, nc: usize, out: &mut [f32]) {
        Avx512Bf16::pack_b_block(b, pc, kc, jc, nc, out)
    }
}

/// Rows `[ic, ic+mc)`, columns `[pc, pc+kc)` of A as panels of `K::MR`
/// rows cut by `row_panels`, each row its values rounded to bf16 in pairs
/// (`pairs = kc.div_ceil(2)` u32, the last one's high half zero for an
/// odd `kc`), row i at `i * pairs`.
fn pack_a_rows<K: Kernel>(
    a: &View<'_>,
    ic: usize,
    mc: usize,
    pc: usize,
    kc: usize,
    out: &mut [f32],
) {
    let (panels, count) = row_panels::<K>(mc);
    let pairs = kc.div_ceil(2);
    assert!(
        count * kc * K::MR <= out.len(),
        "internal: AMX A block of {mc} x {kc}"
    );
    for (&(r0, h), panel) in panels[..count].iter().zip(out.chunks_exact_mut(kc * K::MR)) {
        let i0 = ic + r0;
        let half: &mut [u16] = bytemuck::cast_slice_mut(&mut panel[..h * pairs]);
        if a.cs == 1 && a.cols_at.is_none() {
            // row-major A (weights, output gradients): each row rounds as it lies
            for (i, row) in half.chunks_exact_mut(2 * pairs).enumerate() {
                round_row(&a.data[a.row(i0 + i) + pc..][..kc], &mut row[..kc]);
                row[kc..].fill(0);
            }
            continue;
        }
        if a.rs == 1 {
            let bits: &mut [u32] = bytemuck::cast_slice_mut(&mut panel[..K::MR * pairs]);
            pack_a_columns(a, i0, h, pc, kc, bits);
            continue;
        }
        // strided both ways: value by value, each column's rows to their
        // places in the rows
        for p in 0..kc {
            for i in 0..h {
                half[i * 2 * pairs + p] = unit_bf16(a.at(i0 + i, pc + p));
            }
        }
        if kc % 2 == 1 {
            for i in 0..h {
                half[i * 2 * pairs + kc] = 0;
            }
        }
    }
}

/// Rows `[i0, i0+h)` (h <= 32), columns `[pc, pc+kc)` of a column-major
/// A (a transposed weight: each column's rows contiguous) into `bits`, row
/// i's pairs at `i * pairs`: 16 pairs of columns at a time rounded and
/// interleaved into rows of pairs by row (`interleave`, the AVX-512-BF16
/// panel's layout), then turned into rows by 16 x 16 transposes of their
/// 32-bit pairs (the last columns' pairs one by one). Rows of the scratch
/// past `h` hold what they held; their transposes land in rows of the
/// panel that no tile stores.
fn pack_a_columns(a: &View<'_>, i0: usize, h: usize, pc: usize, kc: usize, bits: &mut [u32]) {
    let pairs = kc.div_ceil(2);
    let col = |p: usize| &a.data[a.off + (pc + p) * a.cs + i0..][..h];
    let mut t = [0u32; STEP_PAIRS * 2 * T];
    for q0 in (0..pairs).step_by(STEP_PAIRS) {
        let nq = STEP_PAIRS.min(pairs - q0);
        for (dq, row) in t.chunks_exact_mut(2 * T).take(nq).enumerate() {
            let q = q0 + dq;
            let hi = (2 * q + 1 < kc).then(|| col(2 * q + 1));
            interleave(col(2 * q), hi, &mut row[..h]);
        }
        if nq < STEP_PAIRS {
            for i in 0..h {
                for dq in 0..nq {
                    bits[i * pairs + q0 + dq] = t[dq * 2 * T + i];
                }
            }
            continue;
        }
        let t: &[f32] = bytemuck::cast_slice(&t);
        for half in 0..h.div_ceil(T) {
            let src: [&[f32]; MAX_LANES] =
                std::array::from_fn(|dq| &t[dq * 2 * T + half * T..][..T]);
            let dst: &mut [f32] =
                bytemuck::cast_slice_mut(&mut bits[half * T * pairs + q0..][..(T - 1) * pairs + T]);
            // SAFETY: AVX-512F (the kernel runs only where the CPU has
            // AVX-512-BF16); 16 sources of 16 values, and `dst` holds rows
            // j * pairs .. j * pairs + 16 for j < 16 (sliced so).
            unsafe { Avx512::transpose(&src, T, dst.as_mut_ptr(), pairs) };
        }
    }
}

/// A 32 x 32 float32 block, aligned as tiles and vectors like it.
#[repr(C, align(64))]
struct Block([f32; 4 * T * T]);

/// One tile of C: `c (mr x nr at row stride ldc) = a * b`, or `+=` with
/// `add`, over `kc` of the inner dimension.
///
/// # Safety
/// `Kernel::tile`'s, with `a` and `b` the panels of `pack_a_rows` and
/// `Avx512Bf16::pack_b_block`, the tiles configured (`CONFIG`) on this
/// thread, AVX-512F and AVX-512-BF16 available.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn program<U: Tiles>(
    mr: usize,
    nr: usize,
    kc: usize,
    a: *const u32,
    b: *const u32,
    c: *mut f32,
    ldc: usize,
    add: bool,
) {
    const NR: usize = 2 * T;
    let pairs = kc.div_ceil(2);
    let steps = pairs / STEP_PAIRS;
    let (rows2, cols2) = (mr > T, nr > T);
    let whole = mr == 2 * T && nr == NR && steps * STEP_PAIRS == pairs;
    // byte strides: A's rows, B's rows of pairs, C's rows, the block's rows
    let (sa, sb, sc, sk) = (4 * pairs, 4 * NR, 4 * ldc, 4 * NR);
    let mut block = Block([0.0; 4 * T * T]);
    let k = block.0.as_mut_ptr();
    // The whole body: the caller's contract. A tile load reads 16
    // rows of 64 bytes: of A at row i * pairs + 16 s for rows i < 32 (a
    // panel holds 32 rows of `pairs`, rows past `mr` stale but in it) and
    // s < steps (16 s + 16 <= pairs); of B 16 rows of pairs from 16 s on,
    // columns 16 v.. of 32; of C (only `whole`: 32 x 32) its four quarters.
    // SAFETY: as just said.
    unsafe {
        if steps > 0 {
            let cq = |i: usize, j: usize| c.add(i * T * ldc + j * T).cast::<u8>();
            if whole && add {
                U::load::<0>(cq(0, 0), sc);
                U::load::<1>(cq(0, 1), sc);
                U::load::<2>(cq(1, 0), sc);
                U::load::<3>(cq(1, 1), sc);
            } else {
                U::zero::<0>();
                U::zero::<1>();
                U::zero::<2>();
                U::zero::<3>();
            }
            for s in 0..steps {
                let (ak, bk) = (a.add(s * STEP_PAIRS), b.add(s * STEP_PAIRS * NR));
                U::load::<4>(ak.cast(), sa);
                U::load::<6>(bk.cast(), sb);
                if cols2 {
                    U::load::<7>(bk.add(T).cast(), sb);
                }
                U::dp::<0, 4, 6>();
                if cols2 {
                    U::dp::<1, 4, 7>();
                }
                if rows2 {
                    U::load::<5>(ak.add(T * pairs).cast(), sa);
                    U::dp::<2, 5, 6>();
                    if cols2 {
                        U::dp::<3, 5, 7>();
                    }
                }
            }
            if whole {
                U::store::<0>(cq(0, 0), sc);
                U::store::<1>(cq(0, 1), sc);
                U::store::<2>(cq(1, 0), sc);
                U::store::<3>(cq(1, 1), sc);
                return;
            }
            let kq = |i: usize, j: usize| k.add(i * T * NR + j * T).cast::<u8>();
            U::store::<0>(kq(0, 0), sk);
            U::store::<1>(kq(0, 1), sk);
            U::store::<2>(kq(1, 0), sk);
            U::store::<3>(kq(1, 1), sk);
        }
        finish(mr, nr, &block, a, pairs, steps * STEP_PAIRS, b, c, ldc, add);
    }
}

/// The tiles' sums in `block` plus the pairs `[from, pairs)` of each row
/// (on AVX-512-BF16), into (or added to, with `add`) C's `mr x nr`.
///
/// # Safety
/// AVX-512F and AVX-512-BF16 available; `a` a panel of `pack_a_rows`
/// holding rows `0..mr` of `pairs`, `b` one of `pairs` rows of 32 pairs,
/// `c` valid for reads and writes of `mr` rows of `nr` at stride `ldc`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn finish(
    mr: usize,
    nr: usize,
    block: &Block,
    a: *const u32,
    pairs: usize,
    from: usize,
    b: *const u32,
    c: *mut f32,
    ldc: usize,
    add: bool,
) {
    use super::avx512_bf16::as_bh;
    use std::arch::x86_64::*;
    const NR: usize = 2 * T;
    let m = masks(nr);
    let v = 1 + usize::from(nr > T);
    for i in 0..mr {
        // SAFETY: row i < mr <= 32 of the block, of A's panel (pairs
        // `from..pairs` of it), of C at the masked columns; B's rows of
        // pairs q < pairs, vectors v < 2 of 16 pairs (the caller's contract).
        unsafe {
            let mut acc = [
                _mm512_load_ps(block.0.as_ptr().add(i * NR)),
                _mm512_load_ps(block.0.as_ptr().add(i * NR + T)),
            ];
            for q in from..pairs {
                let av = as_bh(_mm512_set1_epi32(*a.add(i * pairs + q) as i32));
                for (j, x) in acc.iter_mut().enumerate().take(v) {
                    let bv = as_bh(_mm512_loadu_si512(b.add(q * NR + T * j).cast()));
                    *x = _mm512_dpbf16_ps(*x, av, bv);
                }
            }
            // the AVX-512 tile's store of one row (a second vector past
            // `nr` has an empty mask: nothing read or written)
            store_tile::<1, 2>(&[acc], c.add(i * ldc), ldc, add, m);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn finish(
    _: usize,
    _: usize,
    _: &Block,
    _: *const u32,
    _: usize,
    _: usize,
    _: *const u32,
    _: *mut f32,
    _: usize,
    _: bool,
) {
    unreachable!("the AMX kernel runs only where `bf16_unit` says so")
}
