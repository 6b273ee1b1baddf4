//! Direct grouped convolution for few channels per group (ResNeXt's 3x3
//! g32: 4-16 channels per group), where im2col + GEMM would run a GEMM with
//! M = 4. Each (image, group) is one job:
//!
//! * the group's input is copied once into a zero-padded buffer split by
//!   stride phase in both directions (`Flat`): padded pixel (R, C) lives in
//!   plane (R % sy, C % sx) at row R / sy, column C / sx, rows without slack
//!   between them. Output pixel (oy, ox) then reads, for every tap, the value
//!   `oy * cols + ox` past that tap's offset: the output rows flatten into one
//!   run `j = oy * cols + ox` (columns `ox >= wo` are computed and dropped),
//!   so a 16-lane tile covers several rows of a small map instead of holding
//!   8, 4 or 2 of its columns, and every stride reads consecutive values;
//! * register tiles of 4 output channels x `LANES` flat outputs accumulate
//!   over all taps (forward; two such tiles side by side where the operands
//!   are f32 on AVX-512, `vector`); the input gradient is that forward on
//!   the output gradient too: with the kernel flipped at stride 1, and at
//!   other strides one stride-1 forward per stride phase of the input
//!   (`phases`), whose outputs a job interleaves into place while they are
//!   in cache (it gathers, where a scatter of every tap would add into
//!   overlapping ranges: 25 % faster at ResNeXt's stride 2); per-(channel,
//!   tap) lane accumulators collect the weight gradient over blocks of
//!   tiles. The output gradient is copied into the flat layout with zeros
//!   in the dropped columns, so they add nothing;
//! * a bf16 convolution on a CPU with AVX-512-BF16 (`on_unit`) runs the
//!   forward (and so the input gradient) on the bf16 unit: each plane of the
//!   buffer holds two input channels as the halves of 32-bit pairs, rounded
//!   as they are loaded, and a tap (channel pair, ky, kx) is one
//!   `vdpbf16ps` adding both channels' products to a lane: half the
//!   instructions of the float32 tile. An odd group's last pair has a zero
//!   high half, in the input and the weights.
//!
//! The loops are plain Rust over fixed-size arrays; they are compiled a
//! second time with AVX-512 (and AVX2+FMA) enabled and picked at run time,
//! so a portable binary still gets the wide vectors. The f32 forward tiles
//! are intrinsics on both (`vector`: LLVM's vectorisation of their plain
//! form came and went between builds). A version may take its own
//! register tile where the tile does not change the order of any sum (the
//! weight gradient's), so every version gives the same bits.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::{Geom, phases};
use crate::dtype::{DType, Float};
use crate::isa::{Bf16Unit, bf16_unit};
use crate::ops::elementwise::{unwritten, write_copied};
#[cfg(target_arch = "x86_64")]
use crate::widened;

/// Flat outputs per register tile (one zmm of f32).
pub(crate) const LANES: usize = 16;
/// Output channels per register tile.
pub(crate) const OB: usize = 4;
/// Most channels per group the kernel takes (ResNeXt's groups have at most
/// 16 in and out; wider groups make GEMMs worth running).
pub(crate) const MAX_OG: usize = 16;
/// Most input channels of a one-group convolution whose forward runs here
/// (an image's three: im2col would copy each value kh·kw times for a GEMM
/// with K = c·kh·kw; the network's 7x7 stem on one thread: 12.2 ms
/// against im2col's 17.5).
pub(crate) const FEW_CHANNELS: usize = 4;
/// Flat outputs per block of the forward: every channel block passes over
/// a block while its input rows are in L1 (a multiple of `PAIR`, so only a
/// job's last block has a partial tile).
pub(crate) const CHUNK: usize = 4 * PAIR;

/// Where a job's values lie in its buffer: the phase planes of the padded
/// input and the flattened output. Depends on the geometry only, so one
/// serves every job of a call.
pub(crate) struct Flat {
    /// output channels per group
    og: usize,
    /// stride phases (rows, columns)
    sy: usize,
    sx: usize,
    /// rows and columns per phase plane; `cols` is the output pitch
    rows: usize,
    cols: usize,
    /// flat outputs, `ho * cols`: valid where `j % cols < wo`
    len: usize,
    /// `len` rounded up to whole pairs: what the tiles read and write
    span: usize,
    /// buffer offset of every tap (ci, ky, kx) for flat output 0
    taps: Vec<usize>,
    /// the buffer: every plane, and room for the last tiles past the largest tap
    buf_len: usize,
    /// the forward's tiles run along output rows (see `forward_job`)
    by_rows: bool,
    /// on the bf16 unit: each plane holds a pair of input channels (2c,
    /// 2c + 1) as the two bf16 halves of one 32-bit value (`pairs`)
    pairs: bool,
}

impl Flat {
    /// The layout of `geo`'s jobs; with `pairs`, of its input in channel
    /// pairs (`on_unit`).
    fn new(geo: &Geom, pairs: bool) -> Flat {
        let (sy, sx) = geo.p.stride;
        let hp = geo.h + 2 * geo.p.padding.0;
        let wp = geo.w + 2 * geo.p.padding.1;
        let (rows, cols) = (hp.div_ceil(sy), wp.div_ceil(sx));
        let len = geo.ho * cols;
        let mut f = Flat {
            og: geo.og,
            sy,
            sx,
            rows,
            cols,
            len,
            span: len.div_ceil(PAIR) * PAIR,
            taps: Vec::with_capacity(geo.k()),
            buf_len: 0,
            by_rows: geo.ho * geo.wo.div_ceil(LANES) <= len.div_ceil(LANES),
            pairs,
        };
        let (dy, dx) = geo.p.dilation;
        for ci in 0..f.planes(geo) {
            for ky in 0..geo.kh {
                for kx in 0..geo.kw {
                    let (y, x) = (ky * dy, kx * dx);
                    f.taps.push(f.at(ci, y % sy, x % sx, y / sy) + x / sx);
                }
            }
        }
        let max_tap = f.taps.iter().copied().max().unwrap_or(0);
        // a pair from a row's last valid output may reach a pair past `span`
        f.buf_len = (f.planes(geo) * sy * sx * rows * cols).max(max_tap + f.span + PAIR);
        f
    }
    /// Input channels of the buffer: the group's, or its pairs.
    fn planes(&self, geo: &Geom) -> usize {
        if self.pairs {
            geo.cg.div_ceil(2)
        } else {
            geo.cg
        }
    }
    /// Start of row `r` of plane (qy, qx) of channel `ci`.
    #[inline(always)]
    fn at(&self, ci: usize, qy: usize, qx: usize, r: usize) -> usize {
        (((ci * self.sy + qy) * self.sx + qx) * self.rows + r) * self.cols
    }
    /// A zeroed buffer: the padding stays zero, since `load` writes only
    /// the interior.
    fn zeros<T: Float>(&self) -> Vec<T> {
        vec![T::ZERO; self.buf_len]
    }
    /// The forward's staged output (og x span), where it runs over the flat
    /// run; empty where it runs along rows.
    fn stage<T: Float>(&self) -> Vec<T> {
        let chans = if self.by_rows { 0 } else { self.og };
        vec![T::ZERO; chans * self.span]
    }
    /// Buffer offsets of the rows of input row `iy` of channel `ci`, one
    /// per column phase, with the first input column each holds.
    #[inline(always)]
    fn row(&self, ci: usize, iy: usize, geo: &Geom) -> impl Iterator<Item = (usize, usize)> + '_ {
        let (ry, pw, sx) = (iy + geo.p.padding.0, geo.p.padding.1, self.sx);
        let w = geo.w;
        (0..sx).filter_map(move |q| {
            // phase q holds padded columns q, q+sx, ..: input columns from
            // the first ix with (ix + pw) % sx == q, every sx-th
            let first = (q + sx - pw % sx) % sx;
            (first < w).then(|| {
                let at = self.at(ci, ry % self.sy, q, ry / self.sy) + (first + pw) / sx;
                (at, first)
            })
        })
    }
    /// At column stride 2, where input row `iy` of channel `ci` puts its
    /// even columns and its odd ones (`w > 1`: both phases hold some).
    #[inline(always)]
    fn halves(&self, ci: usize, iy: usize, geo: &Geom) -> (usize, usize) {
        let (mut e, mut o) = (0, 0);
        for (at, first) in self.row(ci, iy, geo) {
            if first == 0 {
                e = at;
            } else {
                o = at;
            }
        }
        (e, o)
    }
    /// Fills the interior from `x` (cg x h x w); in pairs, rounding each
    /// value to bf16 as the unit does (`pairs` is the row of pairs it
    /// builds them in).
    #[inline(always)]
    fn load<T: Float>(&self, buf: &mut [T], x: &[T], geo: &Geom, pairs: &mut Vec<u32>) {
        let (h, w) = (geo.h, geo.w);
        let row = |ci: usize, iy: usize| &x[(ci * h + iy) * w..(ci * h + iy + 1) * w];
        if !self.pairs {
            for ci in 0..geo.cg {
                for iy in 0..h {
                    self.load_row(buf, ci, iy, row(ci, iy), geo);
                }
            }
            return;
        }
        assert!(
            T::DTYPE == DType::F32,
            "internal: channel pairs of {:?}",
            T::DTYPE
        );
        pairs.resize(w, 0);
        for cp in 0..self.planes(geo) {
            for iy in 0..h {
                let hi = (2 * cp + 1 < geo.cg).then(|| bytemuck::cast_slice(row(2 * cp + 1, iy)));
                crate::ops::packed::pair_row(bytemuck::cast_slice(row(2 * cp, iy)), hi, pairs);
                let bits: &[T] = bytemuck::cast_slice(&pairs[..]);
                self.load_row(buf, cp, iy, bits, geo);
            }
        }
    }
    /// Input row `iy` of buffer channel `ci` from `src` (w values).
    #[inline(always)]
    fn load_row<T: Float>(&self, buf: &mut [T], ci: usize, iy: usize, src: &[T], geo: &Geom) {
        let w = geo.w;
        if self.sx == 2 && w > 1 {
            // the ResNeXt case: even and odd columns to their phases, in
            // pairs (a strided copy stays scalar)
            let (e, o) = self.halves(ci, iy, geo);
            for (i, pair) in src.chunks_exact(2).enumerate() {
                buf[e + i] = pair[0];
                buf[o + i] = pair[1];
            }
            if w % 2 == 1 {
                buf[e + w / 2] = src[w - 1];
            }
            return;
        }
        for (at, first) in self.row(ci, iy, geo) {
            if self.sx == 1 {
                buf[at..at + w].copy_from_slice(src);
                continue;
            }
            let n = (w - first).div_ceil(self.sx);
            for (d, &v) in buf[at..at + n]
                .iter_mut()
                .zip(src[first..].iter().step_by(self.sx))
            {
                *d = v;
            }
        }
    }
    /// A buffer for `flat_gy` of `chans` channels: zeros, which stay in
    /// the dropped columns, the padding channels and past `len`, since
    /// `flat_gy` writes only the valid columns (so it can be reused).
    fn gy_zeros<T: Float>(&self, chans: usize) -> Vec<T> {
        vec![T::ZERO; chans * self.span]
    }
    /// Lays `gy` of one (image, group), og x ho x wo, into `out` (a
    /// `gy_zeros` buffer) in the flat layout, `chans x span`.
    #[inline(always)]
    fn flat_gy<T: Float>(&self, gy: &[T], geo: &Geom, out: &mut [T]) {
        let plane = geo.ho * geo.wo;
        for oc in 0..geo.og {
            for oy in 0..geo.ho {
                let s = oc * plane + oy * geo.wo;
                let d = oc * self.span + oy * self.cols;
                out[d..d + geo.wo].copy_from_slice(&gy[s..s + geo.wo]);
            }
        }
    }
}

#[inline(always)]
fn lanes<T: Float>(s: &[T], at: usize) -> &[T; LANES] {
    s[at..at + LANES]
        .try_into()
        .expect("the span covers a full tile")
}

/// Where the forward's tiles start in [start, end): on f32 with AVX-512
/// pairs while more than a tile's outputs are left, then one tile; single
/// tiles elsewhere. (start, whether a pair)
#[inline(always)]
fn tile_starts(start: usize, end: usize, pairs: bool) -> impl Iterator<Item = (usize, bool)> {
    let mut j = start;
    std::iter::from_fn(move || {
        (j < end).then(|| {
            let pair = pairs && j + LANES < end;
            let at = j;
            j += if pair { PAIR } else { LANES };
            (at, pair)
        })
    })
}

/// One forward tile: `acc[b][l]` = the sum over taps of the buffer at
/// `j0 + tap + l` times channel `b`'s weight in `wb`.
#[inline(always)]
fn forward_tile<T: Float, const N: usize>(
    buf: &[T],
    j0: usize,
    wb: &[T],
    taps: &[usize],
    simd: Option<&vector::Tile<'_>>,
) -> [[T; N]; OB] {
    let mut acc = [[T::ZERO; N]; OB];
    if let Some(simd) = simd {
        simd.run(buf, j0, wb, &mut acc);
        return acc;
    }
    for (t, &tp) in taps.iter().enumerate() {
        let s: &[T; N] = buf[j0 + tp..j0 + tp + N].try_into().expect("span");
        let wv: &[T; OB] = wb[t * OB..(t + 1) * OB].try_into().expect("block");
        for b in 0..OB {
            for l in 0..N {
                acc[b][l] = s[l].mul_add(wv[b], acc[b][l]);
            }
        }
    }
    acc
}

/// Stores a tile of row `oy` from column `x0` straight into `out` (the
/// output from channel `ob` on, x ho x wo), channels below `og`, columns
/// below `wo`.
#[inline(always)]
fn store_in_row<T: Float, const N: usize>(
    out: &mut [MaybeUninit<T>],
    geo: &Geom,
    (oy, x0, ob): (usize, usize, usize),
    acc: [[T; N]; OB],
) {
    let (plane, n) = (geo.ho * geo.wo, N.min(geo.wo - x0));
    // by value: a slice of `acc` would make it live in memory, and then
    // LLVM left the tile loops scalar in some builds
    for (b, a) in acc.into_iter().enumerate().take(geo.og - ob) {
        let o = b * plane + oy * geo.wo + x0;
        if n == N {
            put(&mut out[o..], &a);
        } else {
            write_copied(&mut out[o..o + n], &a[..n]);
        }
    }
}

/// Writes a whole tile at the start of `dst`: a fixed length compiles to
/// vector stores (a variable one called memmove for every tile).
#[inline(always)]
fn put<T: Copy, const N: usize>(dst: &mut [MaybeUninit<T>], src: &[T; N]) {
    let d: &mut [MaybeUninit<T>; N] = (&mut dst[..N]).try_into().expect("whole tile");
    for (d, &v) in d.iter_mut().zip(src) {
        d.write(v);
    }
}

/// Flat outputs of the forward's paired register tile (`vector::Tile`).
pub(crate) const PAIR: usize = 2 * LANES;

/// The forward's tiles in intrinsics for f32. AVX-512: the paired one, `OB`
/// channels x two `LANES` tiles side by side, eight accumulator chains where
/// one tile has four (an FMA's latency is four of its issue slots: four
/// chains leave no slack), and the single one; AVX2 + FMA: the single tile
/// as two ymm per channel (eight chains; a pair would need all 16 ymm for
/// its accumulators). LLVM kept the plain-Rust form of the larger tile
/// scalar, compiled the single one to a mix of 128- and 256-bit FMAs in
/// some builds, and in later builds the AVX2 version to scalar FMAs with
/// the accumulators on the stack (3.7 GFLOP/s on the 3x3 g32 layer at
/// 112², 20x slower). Each output is the same sum in the same order as in
/// the plain loop (one fused multiply-add per tap, taps in order), so the
/// results are the same bits.
mod vector {
    use super::{LANES, OB, PAIR, WO, WT};
    use crate::dtype::{DType, Float};

    /// A job's tap offsets, with what the tiles' loads need checked once
    /// per job instead of once per tile: f32 operands on a CPU (and cap)
    /// with AVX-512 or AVX2 + FMA, and the largest offset.
    pub(super) struct Tile<'a> {
        taps: &'a [usize],
        max_tap: usize,
        /// AVX-512 (pairs and single tiles), else AVX2 + FMA (single)
        wide: bool,
        /// the operands are channel pairs of bf16 (`Flat::pairs`): each
        /// tap is a `vdpbf16ps`, two products per lane
        unit: bool,
    }

    impl<'a> Tile<'a> {
        /// `None` where these tiles do not run; `unit`: the operands are
        /// bf16 pairs, which only these tiles read (so `unit` needs the
        /// bf16 unit, and then they run).
        pub(super) fn new<T: Float>(taps: &'a [usize], unit: bool) -> Option<Tile<'a>> {
            // Some(whether AVX-512) where the tiles run
            #[cfg(target_arch = "x86_64")]
            let wide = match crate::isa::active() {
                _ if T::DTYPE != DType::F32 => None,
                crate::isa::Isa::Avx512 => Some(true),
                crate::isa::Isa::Avx2 => Some(false),
                crate::isa::Isa::Scalar => None,
            };
            #[cfg(not(target_arch = "x86_64"))]
            let wide = None;
            assert!(
                !unit || (wide == Some(true) && super::unit_present()),
                "internal: bf16 pairs without the bf16 unit"
            );
            wide.map(|wide| Tile {
                taps,
                max_tap: taps.iter().copied().max().unwrap_or(0),
                wide,
                unit,
            })
        }

        /// Whether paired tiles (`PAIR` outputs) run.
        pub(super) fn pairs(&self) -> bool {
            self.wide
        }

        /// `acc[b][l]` = sum over taps `t` of
        /// `src[base + taps[t] + l] * wb[t*OB + b]`, for `l < N` (`N` is
        /// `LANES`, or `PAIR` where `pairs()`).
        #[inline(always)]
        pub(super) fn run<T: Float, const N: usize>(
            &self,
            src: &[T],
            base: usize,
            wb: &[T],
            acc: &mut [[T; N]; OB],
        ) {
            let src: &[f32] = bytemuck::cast_slice(src);
            let wb: &[f32] = bytemuck::cast_slice(wb);
            let acc: &mut [f32] = bytemuck::cast_slice_mut(acc.as_flattened_mut());
            assert!(
                base + self.max_tap + N <= src.len()
                    && self.taps.len() * OB <= wb.len()
                    && (N == LANES || N == PAIR && self.wide),
                "internal: direct tile out of bounds"
            );
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `new` found AVX-512F where `wide`, else AVX2 and FMA,
            // and AVX-512-BF16 where `unit` (a CPU feature does not go
            // away); every tap's `N` values lie in `src` and every weight
            // in `wb` (asserted above; `max_tap` is the largest of `taps`);
            // `acc` holds OB x N floats; pairs only where `wide` (asserted).
            unsafe {
                match (self.wide, self.unit, N / LANES) {
                    (true, true, 1) => avx512_bf16::<1>(src, base, self.taps, wb, acc),
                    (true, true, _) => avx512_bf16::<2>(src, base, self.taps, wb, acc),
                    (true, false, 1) => avx512::<1>(src, base, self.taps, wb, acc),
                    (true, false, _) => avx512::<2>(src, base, self.taps, wb, acc),
                    (false, ..) => avx2(src, base, self.taps, wb, acc),
                }
            }
        }
    }

    /// `H` zmm of outputs per channel.
    ///
    /// # Safety
    /// AVX-512F available; `base + t + H * LANES <= src.len()` for every tap
    /// `t`, `taps.len() * OB <= wb.len()`, `acc.len() == OB * H * LANES`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512<const H: usize>(
        src: &[f32],
        base: usize,
        taps: &[usize],
        wb: &[f32],
        acc: &mut [f32],
    ) {
        use std::arch::x86_64::*;
        let mut a = [[_mm512_setzero_ps(); H]; OB];
        for (t, &tp) in taps.iter().enumerate() {
            let mut s = [_mm512_setzero_ps(); H];
            for (h, sh) in s.iter_mut().enumerate() {
                // SAFETY: base + tp + H * LANES <= src.len() (the contract).
                *sh = unsafe { _mm512_loadu_ps(src.as_ptr().add(base + tp + h * LANES)) };
            }
            for (b, ab) in a.iter_mut().enumerate() {
                // SAFETY: t * OB + b < taps.len() * OB <= wb.len().
                let w = _mm512_set1_ps(unsafe { *wb.get_unchecked(t * OB + b) });
                for (av, &sv) in ab.iter_mut().zip(&s) {
                    *av = _mm512_fmadd_ps(sv, w, *av);
                }
            }
        }
        for (b, ab) in a.iter().enumerate() {
            for (h, &v) in ab.iter().enumerate() {
                // SAFETY: (b * H + h + 1) * LANES <= OB * H * LANES = acc.len().
                unsafe { _mm512_storeu_ps(acc.as_mut_ptr().add((b * H + h) * LANES), v) };
            }
        }
    }

    /// `avx512` on bf16 pairs: `src` and `wb` hold two bf16 per float
    /// (`Flat::pairs`), and each tap adds both products to a lane, in the
    /// order `vdpbf16ps` has.
    ///
    /// # Safety
    /// AVX-512F and AVX-512-BF16 available; otherwise as `avx512`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn avx512_bf16<const H: usize>(
        src: &[f32],
        base: usize,
        taps: &[usize],
        wb: &[f32],
        acc: &mut [f32],
    ) {
        use crate::ops::packed::as_bh;
        use std::arch::x86_64::*;
        let mut a = [[_mm512_setzero_ps(); H]; OB];
        for (t, &tp) in taps.iter().enumerate() {
            let s: [__m512bh; H] = std::array::from_fn(|h| {
                // SAFETY: base + tp + H * LANES <= src.len() (the contract).
                as_bh(unsafe { _mm512_loadu_si512(src.as_ptr().add(base + tp + h * LANES).cast()) })
            });
            for (b, ab) in a.iter_mut().enumerate() {
                // SAFETY: t * OB + b < taps.len() * OB <= wb.len().
                let pair = unsafe { wb.get_unchecked(t * OB + b) }.to_bits();
                let w = as_bh(_mm512_set1_epi32(pair as i32));
                for (av, &sv) in ab.iter_mut().zip(&s) {
                    *av = _mm512_dpbf16_ps(*av, sv, w);
                }
            }
        }
        for (b, ab) in a.iter().enumerate() {
            for (h, &v) in ab.iter().enumerate() {
                // SAFETY: (b * H + h + 1) * LANES <= OB * H * LANES = acc.len().
                unsafe { _mm512_storeu_ps(acc.as_mut_ptr().add((b * H + h) * LANES), v) };
            }
        }
    }

    /// One `LANES` tile as two ymm per channel.
    ///
    /// # Safety
    /// AVX2 and FMA available; `base + t + LANES <= src.len()` for every
    /// tap `t`, `taps.len() * OB <= wb.len()`, `acc.len() == OB * LANES`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn avx2(src: &[f32], base: usize, taps: &[usize], wb: &[f32], acc: &mut [f32]) {
        use std::arch::x86_64::*;
        const Y: usize = LANES / 8;
        let mut a = [[_mm256_setzero_ps(); Y]; OB];
        for (t, &tp) in taps.iter().enumerate() {
            // SAFETY: base + tp + LANES <= src.len() (the contract).
            let s: [__m256; Y] = std::array::from_fn(|h| unsafe {
                _mm256_loadu_ps(src.as_ptr().add(base + tp + h * 8))
            });
            for (b, ab) in a.iter_mut().enumerate() {
                // SAFETY: t * OB + b < taps.len() * OB <= wb.len().
                let w = _mm256_set1_ps(unsafe { *wb.get_unchecked(t * OB + b) });
                for (av, &sv) in ab.iter_mut().zip(&s) {
                    *av = _mm256_fmadd_ps(sv, w, *av);
                }
            }
        }
        for (b, ab) in a.iter().enumerate() {
            for (h, &v) in ab.iter().enumerate() {
                // SAFETY: (b * Y + h + 1) * 8 <= OB * LANES = acc.len().
                unsafe { _mm256_storeu_ps(acc.as_mut_ptr().add((b * Y + h) * 8), v) };
            }
        }
    }

    /// Whether `wgrad` runs: f32 operands on AVX-512 or AVX2 + FMA. (LLVM
    /// compiled the plain loop's AVX-512 build with its accumulators and
    /// addresses on the stack, stored and reloaded every step: 12 GFLOP/s
    /// on the strided 3x3 g32 layer, one thread.)
    pub(super) fn wgrad_runs<T: Float>() -> bool {
        cfg!(target_arch = "x86_64")
            && T::DTYPE == DType::F32
            && matches!(
                crate::isa::active(),
                crate::isa::Isa::Avx512 | crate::isa::Isa::Avx2
            )
    }

    /// Whether a weight tile's reads lie in its operands: every output
    /// gradient row `gys` and tap `taps` plus `end` (the last tile's end)
    /// within its slice's length, every row of lane sums `rows` (`WT` of
    /// `LANES` each) within theirs.
    fn tile_fits(
        (gys, gy_len): ([usize; WO], usize),
        (taps, src_len): ([usize; WT], usize),
        (rows, sums_len): ([usize; WO], usize),
        end: usize,
    ) -> bool {
        gys.iter().all(|&g| g + end <= gy_len)
            && taps.iter().all(|&t| t + end <= src_len)
            && rows.iter().all(|&r| (r + WT) * LANES <= sums_len)
    }

    /// The weight gradient's tile, `a[o][t][l] += src[taps[t] + j0 + l] *
    /// gy[gys[o] + j0 + l]` for the tiles `j0` in `j0s` (step `LANES`), in
    /// the plain loop's order: each lane its own chain, tiles in order.
    /// AVX-512: 16 zmm accumulators, 8 loads per 16 FMAs. AVX2: its 8-lane
    /// halves and pairs of taps one after the other, 8 ymm accumulators
    /// each (the plain loop's AVX2 build, 4 x 1 tiles of 16 lanes, ran 10
    /// loads per 8 FMAs with its addresses reloaded from the stack).
    #[inline(always)]
    pub(super) fn wgrad<T: Float>(
        gy: &[T],
        gys: [usize; WO],
        src: &[T],
        taps: [usize; WT],
        j0s: std::ops::Range<usize>,
        acc: &mut [[T; LANES]],
        rows: [usize; WO],
    ) {
        let gy: &[f32] = bytemuck::cast_slice(gy);
        let src: &[f32] = bytemuck::cast_slice(src);
        let a: &mut [f32] = bytemuck::cast_slice_mut(acc.as_flattened_mut());
        // the last tile's end (tiles start at j0s.start, LANES apart)
        let end = j0s.start + j0s.len().div_ceil(LANES) * LANES;
        assert!(
            wgrad_runs::<T>()
                && tile_fits((gys, gy.len()), (taps, src.len()), (rows, a.len()), end),
            "internal: direct weight tile out of bounds"
        );
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `wgrad_runs` found AVX-512F, or else AVX2 and FMA; every
        // load lies in `gy` or `src` (asserted: each base plus the last
        // tile's end), every lane sum in `a` (asserted: each row's WT).
        unsafe {
            if crate::isa::active() == crate::isa::Isa::Avx512 {
                wgrad_avx512(gy, gys, src, taps, j0s, a, rows)
            } else {
                wgrad_avx2(gy, gys, src, taps, j0s, a, rows)
            }
        }
    }

    /// # Safety
    /// AVX-512F available; `g + j0 + LANES <= gy.len()` for every `g` of
    /// `gys` and tile `j0`, likewise `t + j0 + LANES <= src.len()` for the
    /// taps; `(r + WT) * LANES <= a.len()` for every `r` of `rows`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn wgrad_avx512(
        gy: &[f32],
        gys: [usize; WO],
        src: &[f32],
        taps: [usize; WT],
        j0s: std::ops::Range<usize>,
        a: &mut [f32],
        rows: [usize; WO],
    ) {
        use std::arch::x86_64::*;
        let (gp, sp, ap) = (gy.as_ptr(), src.as_ptr(), a.as_mut_ptr());
        // SAFETY: the lane sums lie in `a` (the contract).
        let mut acc = unsafe { load_sums(ap, rows) };
        for j0 in j0s.step_by(LANES) {
            let s: [__m512; WT] = std::array::from_fn(|t| {
                // SAFETY: taps[t] + j0 + LANES <= src.len() (the contract).
                unsafe { _mm512_loadu_ps(sp.add(taps[t] + j0)) }
            });
            for (o, ao) in acc.iter_mut().enumerate() {
                // SAFETY: gys[o] + j0 + LANES <= gy.len() (the contract).
                let g = unsafe { _mm512_loadu_ps(gp.add(gys[o] + j0)) };
                for (v, &st) in ao.iter_mut().zip(&s) {
                    *v = _mm512_fmadd_ps(st, g, *v);
                }
            }
        }
        // SAFETY: as for the loads.
        unsafe { store_sums(ap, rows, &acc) };
    }

    /// The AVX-512 weight tiles' lane sums, (o, t) at `(rows[o] + t) *
    /// LANES` of `a`.
    ///
    /// # Safety
    /// AVX-512F available; `(r + WT) * LANES` floats from `a` readable for
    /// every `r` of `rows`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn load_sums(a: *const f32, rows: [usize; WO]) -> [[std::arch::x86_64::__m512; WT]; WO] {
        use std::arch::x86_64::*;
        let mut acc = [[_mm512_setzero_ps(); WT]; WO];
        for (ao, &r) in acc.iter_mut().zip(&rows) {
            for (t, v) in ao.iter_mut().enumerate() {
                // SAFETY: (r + t + 1) * LANES <= (r + WT) * LANES (the contract).
                *v = unsafe { _mm512_loadu_ps(a.add((r + t) * LANES)) };
            }
        }
        acc
    }

    /// `load_sums` backwards: the tile's sums into `a`.
    ///
    /// # Safety
    /// As `load_sums`, with `a` writable there.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn store_sums(
        a: *mut f32,
        rows: [usize; WO],
        acc: &[[std::arch::x86_64::__m512; WT]; WO],
    ) {
        use std::arch::x86_64::*;
        for (ao, &r) in acc.iter().zip(&rows) {
            for (t, &v) in ao.iter().enumerate() {
                // SAFETY: as in `load_sums`.
                unsafe { _mm512_storeu_ps(a.add((r + t) * LANES), v) };
            }
        }
    }

    /// `wgrad` on bf16 operands (`gy`, `src` as bits) on the bf16 unit:
    /// `a[o][t][l] +=` the products of flat outputs `j0 + 2l` and `j0 + 2l +
    /// 1`, for tiles `j0` of `PAIR` outputs from `j0s.start` (a multiple of
    /// `PAIR` apart from the block's start), in the order `vdpbf16ps` has.
    #[inline(always)]
    pub(super) fn wgrad_bf16<T: Float>(
        gy: &[u16],
        gys: [usize; WO],
        src: &[u16],
        taps: [usize; WT],
        j0s: std::ops::Range<usize>,
        acc: &mut [[T; LANES]],
        rows: [usize; WO],
    ) {
        let a: &mut [f32] = bytemuck::cast_slice_mut(acc.as_flattened_mut());
        let end = j0s.start + j0s.len().div_ceil(PAIR) * PAIR;
        assert!(
            T::DTYPE == DType::F32
                && super::unit_present()
                && tile_fits((gys, gy.len()), (taps, src.len()), (rows, a.len()), end),
            "internal: direct bf16 weight tile out of bounds"
        );
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the unit is there (AVX-512F and BF16, asserted); every
        // load lies in `gy` or `src` (asserted: each base plus the last
        // tile's end), every lane sum in `a` (asserted: each row's WT).
        unsafe {
            wgrad_avx512_bf16(gy, gys, src, taps, j0s, a, rows)
        }
    }

    /// # Safety
    /// AVX-512F and BF16 available; `g + j0 + PAIR <= gy.len()` for every
    /// `g` of `gys` and tile `j0`, likewise `t + j0 + PAIR <= src.len()`
    /// for the taps; `(r + WT) * LANES <= a.len()` for every `r` of `rows`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn wgrad_avx512_bf16(
        gy: &[u16],
        gys: [usize; WO],
        src: &[u16],
        taps: [usize; WT],
        j0s: std::ops::Range<usize>,
        a: &mut [f32],
        rows: [usize; WO],
    ) {
        use crate::ops::packed::as_bh;
        use std::arch::x86_64::*;
        let (gp, sp, ap) = (gy.as_ptr(), src.as_ptr(), a.as_mut_ptr());
        // SAFETY: the lane sums lie in `a` (the contract).
        let mut acc = unsafe { load_sums(ap, rows) };
        for j0 in j0s.step_by(PAIR) {
            let s: [__m512bh; WT] = std::array::from_fn(|t| {
                // SAFETY: taps[t] + j0 + PAIR <= src.len() (the contract).
                as_bh(unsafe { _mm512_loadu_si512(sp.add(taps[t] + j0).cast()) })
            });
            for (o, ao) in acc.iter_mut().enumerate() {
                // SAFETY: gys[o] + j0 + PAIR <= gy.len() (the contract).
                let g = as_bh(unsafe { _mm512_loadu_si512(gp.add(gys[o] + j0).cast()) });
                for (v, &st) in ao.iter_mut().zip(&s) {
                    *v = _mm512_dpbf16_ps(*v, st, g);
                }
            }
        }
        // SAFETY: as for the loads.
        unsafe { store_sums(ap, rows, &acc) };
    }

    /// # Safety
    /// AVX2 and FMA available; `g + j0 + LANES <= gy.len()` for every `g` of
    /// `gys` and tile `j0`, likewise `t + j0 + LANES <= src.len()` for the
    /// taps; `(r + WT) * LANES <= a.len()` for every `r` of `rows`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn wgrad_avx2(
        gy: &[f32],
        gys: [usize; WO],
        src: &[f32],
        taps: [usize; WT],
        j0s: std::ops::Range<usize>,
        a: &mut [f32],
        rows: [usize; WO],
    ) {
        use std::arch::x86_64::*;
        let (gp, sp, ap) = (gy.as_ptr(), src.as_ptr(), a.as_mut_ptr());
        // per 8-lane half and pair of taps: 8 ymm accumulators (all of a
        // tile's 16 would leave none for the operands)
        for h in (0..LANES).step_by(8) {
            for tq in (0..WT).step_by(2) {
                // `h + 8 <= LANES`, `tq + 2 <= WT`: each half lies in its tile's
                // LANES values, each pair in its WT taps
                let at = |o: usize, t: usize| (rows[o] + tq + t) * LANES + h;
                let mut acc = [[_mm256_setzero_ps(); 2]; WO];
                for (o, ao) in acc.iter_mut().enumerate() {
                    for (t, v) in ao.iter_mut().enumerate() {
                        // SAFETY: at(o, t) + 8 <= a.len() (the contract).
                        *v = unsafe { _mm256_loadu_ps(ap.add(at(o, t))) };
                    }
                }
                for j0 in j0s.clone().step_by(LANES) {
                    let s: [__m256; 2] = std::array::from_fn(|t| {
                        // SAFETY: taps[tq + t] + j0 + LANES <= src.len() (the contract).
                        unsafe { _mm256_loadu_ps(sp.add(taps[tq + t] + j0 + h)) }
                    });
                    for (o, ao) in acc.iter_mut().enumerate() {
                        // SAFETY: gys[o] + j0 + LANES <= gy.len() (the contract).
                        let g = unsafe { _mm256_loadu_ps(gp.add(gys[o] + j0 + h)) };
                        for (v, &st) in ao.iter_mut().zip(&s) {
                            *v = _mm256_fmadd_ps(st, g, *v);
                        }
                    }
                }
                for (o, ao) in acc.iter().enumerate() {
                    for (t, &v) in ao.iter().enumerate() {
                        // SAFETY: at(o, t) + 8 <= a.len(), as for the loads.
                        unsafe { _mm256_storeu_ps(ap.add(at(o, t)), v) };
                    }
                }
            }
        }
    }
}

/// Weight-gradient register tile, output channels x taps: 4 x 4 tiles of
/// 16 lanes are 16 zmm accumulators (AVX-512: 8 loads per 16 FMAs), and on
/// AVX2 8 ymm per 8-lane half and pair of taps (`vector::wgrad`). The tile
/// does not change the order of any sum, so every version gives the same
/// bits.
pub(crate) const WO: usize = 4;
pub(crate) const WT: usize = 4;
// AVX2's tile runs the taps in pairs
const _: () = assert!(WT.is_multiple_of(2));
/// Fewest flat outputs per block of the weight gradient: every (channel,
/// tap) tile passes over a block while its output gradient and input rows
/// are in L1, so a block is as long as `WBLOCK_BYTES` of them allow, but at
/// least this (a register tile's lane sums are loaded and stored per block).
pub(crate) const WBLOCK: usize = 8 * LANES;
/// What a weight-gradient block's output gradient and input rows may take.
const WBLOCK_BYTES: usize = 32 << 10;

/// Flat outputs per block of the weight gradient, a multiple of `LANES`.
fn weight_block<T>(geo: &Geom, ogp: usize) -> usize {
    let per = (ogp + geo.cg * geo.kh) * std::mem::size_of::<T>();
    (WBLOCK_BYTES / per / LANES * LANES).max(WBLOCK)
}

/// The forward's weights, per group as [oc block][tap][OB], zero-padded to
/// whole blocks: laid out once for every job of a call. In `fl`'s pairs,
/// a tap is (channel pair, ky, kx) and its weight the pair of the two
/// channels' weights (the high half zero past an odd group's last channel).
fn forward_weights<T: Float>(w: &[T], geo: &Geom, fl: &Flat) -> Vec<T> {
    let (og, ntap, k) = (geo.og, fl.taps.len(), geo.k());
    let ogp = og.div_ceil(OB) * OB;
    let mut wt = vec![T::ZERO; geo.g * ogp * ntap];
    let khw = geo.kh * geo.kw;
    for g in 0..geo.g {
        for oc in 0..og {
            let wo = &w[(g * og + oc) * k..][..k];
            for t in 0..ntap {
                let v = if fl.pairs {
                    // tap t is channel pair t / khw at kernel offset t % khw:
                    // channel 2 (t / khw)'s weight, and the next channel's
                    let lo = 2 * (t / khw) * khw + t % khw;
                    let hi = (lo + khw < k).then(|| wo[lo + khw].to_f64() as f32);
                    let bits = crate::ops::packed::pair(wo[lo].to_f64() as f32, hi);
                    // T is f32 (`on_unit`): the pair's bits as they are
                    *bytemuck::cast_ref::<f32, T>(&f32::from_bits(bits))
                } else {
                    wo[t]
                };
                wt[(g * ogp + oc / OB * OB) * ntap + t * OB + oc % OB] = v;
            }
        }
    }
    wt
}

/// Whether the forward of a convolution of `geo` runs on the bf16 unit: a
/// bf16 convolution (`Geom::bf16`) of float32 values on a CPU with
/// AVX-512-BF16, in pairs of input channels (`Flat::pairs`), two products
/// per lane and instruction. Its input, output gradient and weights are
/// rounded to bf16 as they are laid out (`pair_row`), so it reads float32
/// values unrounded.
pub(crate) fn on_unit<T: Float>(geo: &Geom) -> bool {
    geo.bf16 && T::DTYPE == DType::F32 && unit_present()
}

/// Whether the CPU (and the switches of `isa`) let bf16 convolutions run
/// here on the unit (`on_unit`).
pub(crate) fn unit_present() -> bool {
    bf16_unit() != Bf16Unit::Fp32
}

/// `taps` padded with offset 0 to a multiple of `m` (the padding taps have
/// zero weights, or lane sums nobody reads).
fn padded_taps(taps: &[usize], m: usize) -> Vec<usize> {
    let mut t = taps.to_vec();
    t.resize(taps.len().div_ceil(m) * m, 0);
    t
}

/// How the direct kernel lays out a convolution's work, for tests that
/// must reach each of its branches (`tiles::direct_layout`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// the forward's tiles run along output rows (else over the flat run)
    pub by_rows: bool,
    /// the output pitch: columns per phase plane
    pub cols: usize,
    /// flat outputs, ho x cols
    pub len: usize,
    /// flat outputs per weight-gradient block, float32
    pub weight_block: usize,
}

pub(crate) fn layout(geo: &Geom) -> Layout {
    let fl = Flat::new(geo, false);
    Layout {
        by_rows: fl.by_rows,
        cols: fl.cols,
        len: fl.len,
        weight_block: weight_block::<f32>(geo, geo.og.div_ceil(WO) * WO),
    }
}

/// Forward of one (image, group), channel blocks `blocks` of it: `x` is
/// cg x h x w, `wt` the group's `forward_weights`, `out` those blocks'
/// channels (below `og`) x ho x wo, every element of which it writes.
/// Where whole rows take fewer tiles than the flat run (maps a few tiles
/// wide), tiles run along each row and are stored straight into `out`;
/// otherwise over `CHUNK`s of the run, stored whole into `stage` (og x
/// span), whose valid columns are then copied out row by row (storing
/// tiles that straddle rows piece by piece cost a fifth of the forward).
#[inline(always)]
fn forward_job<T: Float>(
    x: &[T],
    wt: &[T],
    fl: &Flat,
    simd: Option<&vector::Tile<'_>>,
    geo: &Geom,
    (out, blocks): (&mut [MaybeUninit<T>], std::ops::Range<usize>),
    room: &mut Room<T>,
) {
    let Room {
        buf,
        stage,
        loaded,
        pairs,
    } = room;
    if !*loaded {
        fl.load(buf, x, geo, pairs);
    }
    let (ntap, taps) = (fl.taps.len(), &fl.taps[..]);
    let first = blocks.start * OB;
    let weights = |ob: usize| &wt[ob * ntap * OB..(ob + 1) * ntap * OB];
    if fl.by_rows {
        for oy in 0..geo.ho {
            let row = oy * fl.cols;
            for ob in blocks.clone() {
                let mut to = InRow {
                    out: &mut *out,
                    geo,
                    oy,
                    row,
                    ob: ob * OB,
                    first,
                };
                run_tiles(buf, weights(ob), taps, simd, row..row + geo.wo, &mut to);
            }
        }
        return;
    }
    for c0 in (0..fl.len).step_by(CHUNK) {
        let end = (c0 + CHUNK).min(fl.len);
        for ob in blocks.clone() {
            let chans = ob * OB..(ob * OB + OB).min(geo.og);
            let mut to = Staged {
                stage: &mut stage[..],
                span: fl.span,
                chans,
            };
            run_tiles(buf, weights(ob), taps, simd, c0..end, &mut to);
        }
    }
    let plane = geo.ho * geo.wo;
    for oc in first..(blocks.end * OB).min(geo.og) {
        for oy in 0..geo.ho {
            let (o, s) = (
                (oc - first) * plane + oy * geo.wo,
                oc * fl.span + oy * fl.cols,
            );
            write_copied(&mut out[o..o + geo.wo], &stage[s..s + geo.wo]);
        }
    }
}

/// A forward task's buffers, reused across its jobs: the input's phase
/// planes (`Flat::zeros`) and the staged output (`Flat::stage`).
struct Room<T> {
    buf: Vec<T>,
    stage: Vec<T>,
    /// `buf` holds the job's input already (the input gradient's phases
    /// share one load); else the forward loads it
    loaded: bool,
    /// a row of channel pairs (`Flat::load`)
    pairs: Vec<u32>,
}

/// The forward's tiles over flat outputs `range`, pairs where they fit,
/// each handed to `to` with the flat output it starts at.
#[inline(always)]
fn run_tiles<T: Float>(
    buf: &[T],
    wb: &[T],
    taps: &[usize],
    simd: Option<&vector::Tile<'_>>,
    range: std::ops::Range<usize>,
    to: &mut impl PutTile<T>,
) {
    for (j0, pair) in tile_starts(range.start, range.end, simd.is_some_and(|t| t.pairs())) {
        if pair {
            to.put(j0, forward_tile::<T, PAIR>(buf, j0, wb, taps, simd));
        } else {
            to.put(j0, forward_tile::<T, LANES>(buf, j0, wb, taps, simd));
        }
    }
}

/// Where a forward tile of `OB` channels x `N` flat outputs goes.
trait PutTile<T> {
    fn put<const N: usize>(&mut self, j0: usize, acc: [[T; N]; OB]);
}

/// Straight into output row `oy` (flat outputs from `row`), channels from
/// `ob`, of an output whose first channel is `first`.
struct InRow<'a, T> {
    out: &'a mut [MaybeUninit<T>],
    geo: &'a Geom,
    oy: usize,
    row: usize,
    ob: usize,
    first: usize,
}

impl<T: Float> PutTile<T> for InRow<'_, T> {
    #[inline(always)]
    fn put<const N: usize>(&mut self, j0: usize, acc: [[T; N]; OB]) {
        let out = &mut self.out[(self.ob - self.first) * self.geo.ho * self.geo.wo..];
        store_in_row(out, self.geo, (self.oy, j0 - self.row, self.ob), acc);
    }
}

/// Whole into the stage (og x span), channels `chans`.
struct Staged<'a, T> {
    stage: &'a mut [T],
    span: usize,
    chans: std::ops::Range<usize>,
}

impl<T: Float> PutTile<T> for Staged<'_, T> {
    #[inline(always)]
    fn put<const N: usize>(&mut self, j0: usize, acc: [[T; N]; OB]) {
        for (oc, a) in self.chans.clone().zip(acc) {
            // a fixed-size copy
            let at = oc * self.span + j0;
            let d: &mut [T; N] = (&mut self.stage[at..at + N]).try_into().expect("span");
            *d = a;
        }
    }
}

/// Image `n`'s planes of group `g` in `v` (`chans` planes of `plane`
/// values per image, `per` of them per group).
pub(super) fn group_planes<T>(
    v: &[T],
    (n, g): (usize, usize),
    (chans, per): (usize, usize),
    plane: usize,
) -> &[T] {
    let first = n * chans + g * per;
    &v[first * plane..(first + per) * plane]
}

/// The weight gradient's tile in plain loops (f64, and f32 without AVX2):
/// `vector::wgrad`'s sums in its order. Plain loops, not `array::from_fn`:
/// that stayed an out-of-line call without the wide vectors (profiled).
#[inline(always)]
fn wgrad_plain<T: Float>(
    gy: &[T],
    gys: [usize; WO],
    src: &[T],
    taps: [usize; WT],
    j0s: std::ops::Range<usize>,
    acc: &mut [[T; LANES]],
    rows: [usize; WO],
) {
    let mut a = [[[T::ZERO; LANES]; WT]; WO];
    for (o, ao) in a.iter_mut().enumerate() {
        for (t, at) in ao.iter_mut().enumerate() {
            *at = acc[rows[o] + t];
        }
    }
    for j0 in j0s.step_by(LANES) {
        let mut gv = [[T::ZERO; LANES]; WO];
        for (o, g) in gv.iter_mut().enumerate() {
            *g = *lanes(gy, gys[o] + j0);
        }
        let mut sv = [[T::ZERO; LANES]; WT];
        for (t, s) in sv.iter_mut().enumerate() {
            *s = *lanes(src, taps[t] + j0);
        }
        for o in 0..WO {
            for t in 0..WT {
                for l in 0..LANES {
                    a[o][t][l] = sv[t][l].mul_add(gv[o][l], a[o][t][l]);
                }
            }
        }
    }
    for (o, ao) in a.into_iter().enumerate() {
        for (t, at) in ao.into_iter().enumerate() {
            acc[rows[o] + t] = at;
        }
    }
}

/// Weight gradient of one group summed over the batch: `gw` og x cg x kh x kw.
/// Register tiles of `WO` channels x `WT` taps pass over blocks of `WBLOCK`
/// flat outputs, each (channel, tap) keeping `LANES` lane sums; the lanes
/// are summed in f64 at the end.
#[inline(always)]
fn backward_weight_job<T: Float>(gy: &[T], x: &[T], fl: &Flat, geo: &Geom, g: usize, gw: &mut [T]) {
    let (cg, og) = (geo.cg, geo.og);
    let ntap = geo.k();
    let taps = padded_taps(&fl.taps, WT);
    let (ogp, ntp) = (og.div_ceil(WO) * WO, taps.len());
    // on the unit: the operands as bf16, tiles of PAIR flat outputs
    let unit = on_unit::<T>(geo);
    let block = if unit {
        weight_block::<T>(geo, ogp).div_ceil(PAIR) * PAIR
    } else {
        weight_block::<T>(geo, ogp)
    };
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    // lane sums per (oc, tap), padded
    let mut acc = vec![[T::ZERO; LANES]; ogp * ntp];
    let (mut buf, mut gp) = (fl.zeros(), fl.gy_zeros(ogp));
    let simd = vector::wgrad_runs::<T>();
    let (mut xb, mut gb) = if unit {
        (vec![0u16; buf.len()], vec![0u16; gp.len()])
    } else {
        (Vec::new(), Vec::new())
    };
    for n in 0..geo.n {
        let xg = group_planes(x, (n, g), (geo.c, cg), hw);
        fl.load(&mut buf, xg, geo, &mut Vec::new());
        let gyg = group_planes(gy, (n, g), (geo.o, og), plane);
        fl.flat_gy(gyg, geo, &mut gp);
        if unit {
            // T is f32 (`on_unit`)
            crate::ops::packed::round_row(bytemuck::cast_slice(&buf), &mut xb);
            crate::ops::packed::round_row(bytemuck::cast_slice(&gp), &mut gb);
        }
        for b0 in (0..fl.len).step_by(block) {
            // the block's tiles start LANES apart
            let tiles = b0..(b0 + block).min(fl.len);
            for ob in (0..ogp).step_by(WO) {
                for tb in (0..ntp).step_by(WT) {
                    let gys = std::array::from_fn(|o| (ob + o) * fl.span);
                    let tps = std::array::from_fn(|t| taps[tb + t]);
                    // the tile's lane sums: (o, t) at acc[rows[o] + t]
                    let rows = std::array::from_fn(|o| (ob + o) * ntp + tb);
                    if unit {
                        vector::wgrad_bf16(&gb, gys, &xb, tps, tiles.clone(), &mut acc, rows);
                    } else if simd {
                        vector::wgrad(&gp, gys, &buf, tps, tiles.clone(), &mut acc, rows);
                    } else {
                        wgrad_plain(&gp, gys, &buf, tps, tiles.clone(), &mut acc, rows);
                    }
                }
            }
        }
    }
    for oc in 0..og {
        for t in 0..ntap {
            gw[oc * ntap + t] = T::from_f64(acc[oc * ntp + t].iter().map(|v| v.to_f64()).sum());
        }
    }
}

widened!(forward_one = forward_job, (x: &[T], wt: &[T], fl: &Flat, simd: Option<&vector::Tile<'_>>, geo: &Geom, part: (&mut [MaybeUninit<T>], std::ops::Range<usize>), room: &mut Room<T>));
widened!(backward_weight_one = backward_weight_job, (gy: &[T], x: &[T], fl: &Flat, geo: &Geom, g: usize, gw: &mut [T]));

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    let fl = Flat::new(geo, on_unit::<T>(geo));
    let wt = forward_weights(w, geo, &fl);
    let wg = wt.len() / geo.g;
    let simd = vector::Tile::new::<T>(&fl.taps, fl.pairs);
    let per = part_blocks(geo);
    // no zero-fill: every job writes its whole output
    let len = geo.n * geo.o * plane;
    let mut out = Vec::new();
    let parts: Vec<_> = unwritten(&mut out, len)
        .chunks_mut(geo.og * plane)
        .enumerate()
        .flat_map(|(ng, o)| {
            o.chunks_mut(per * OB * plane)
                .enumerate()
                .map(move |(i, o)| (ng, o, i * per..((i + 1) * per).min(geo.og.div_ceil(OB))))
        })
        .collect();
    // one buffer per rayon task, reused across its jobs (the padding stays
    // zero: loads write only the interior; parts of one (image, group)
    // each load it)
    parts.into_par_iter().for_each_init(
        || Room {
            buf: fl.zeros(),
            stage: fl.stage(),
            loaded: false,
            pairs: Vec::new(),
        },
        |room, (ng, o, blocks)| {
            let (n, g) = (ng / geo.g, ng % geo.g);
            let xg = group_planes(x, (n, g), (geo.c, geo.cg), hw);
            let wg = &wt[g * wg..(g + 1) * wg];
            forward_one(xg, wg, &fl, simd.as_ref(), geo, (o, blocks), room);
        },
    );
    // SAFETY: the capacity is `len`, and each job has written all of its
    // channels x ho x wo chunk (along rows, the tiles of a row cover its
    // columns and `store_in_row` writes them for every channel; over the
    // flat run, the rows are copied out of `stage` whole), and the parts
    // cover every (image, group)'s og channels, so all `len` elements are
    // initialised.
    unsafe { out.set_len(len) };
    out
}

/// Channel blocks per forward job: a whole group's, unless there are
/// fewer (image, group) pairs than threads (a dense convolution of an
/// image, the network's stem), where the blocks split into one part per
/// thread. Which job computes an output changes nothing in how it is
/// computed, so the bits do not depend on the split.
pub(crate) fn part_blocks(geo: &Geom) -> usize {
    let (jobs, blocks) = (geo.n * geo.g, geo.og.div_ceil(OB));
    let parts = rayon::current_num_threads().div_ceil(jobs).clamp(1, blocks);
    blocks.div_ceil(parts)
}

/// The input gradient: a float32 3x3 at stride 2, padding 1 in one pass
/// (`stride2.rs`); at stride 1 the forward kernel on the output
/// gradient with the kernel flipped; otherwise that for each stride phase
/// of the input (`phases`), per (image, group) job, the phases' outputs
/// interleaved into place while they are in cache.
pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    if let Some(gx) = super::stride2::backward_input(gy, w, geo) {
        return gx;
    }
    if let Some((wt, t)) = phases::flipped(w, geo) {
        return forward(gy, &wt, &t);
    }
    let phases = phases::phases(w, geo);
    let flats: Vec<Flat> = phases
        .iter()
        .map(|ph| Flat::new(&ph.geo, on_unit::<T>(&ph.geo)))
        .collect();
    let runs: Vec<Option<PhaseRun<'_, T>>> = phases
        .iter()
        .zip(&flats)
        .map(|(ph, fl)| {
            ph.reached().then(|| PhaseRun {
                wt: forward_weights(&ph.w, &ph.geo, fl),
                simd: vector::Tile::new::<T>(&fl.taps, fl.pairs),
                fl,
                geo: &ph.geo,
            })
        })
        .collect();
    // the phases are padded alike (`phases`), so one padded copy of a
    // job's output gradient serves them all: loaded by the first, in one
    // buffer as long as the longest needs
    let reached: Vec<&PhaseRun<'_, T>> = runs.iter().flatten().collect();
    assert!(
        reached
            .windows(2)
            .all(|w| (w[0].fl.rows, w[0].fl.cols) == (w[1].fl.rows, w[1].fl.cols)),
        "internal: stride phases padded differently"
    );
    let room = || Room {
        loaded: false,
        pairs: Vec::new(),
        buf: vec![T::ZERO; reached.iter().map(|r| r.fl.buf_len).max().unwrap_or(0)],
        stage: reached
            .iter()
            .map(|r| r.fl.stage())
            .max_by_key(Vec::len)
            .unwrap_or_default(),
    };
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    let len = geo.n * geo.c * hw;
    let mut gx = Vec::new();
    unwritten(&mut gx, len)
        .par_chunks_mut(geo.cg * hw)
        .enumerate()
        .for_each_init(
            || (room(), vec![Vec::new(); runs.len()]),
            |(room, outs): &mut (Room<T>, Vec<Vec<T>>), (ng, d)| {
                let (n, g) = (ng / geo.g, ng % geo.g);
                let gyg = group_planes(gy, (n, g), (geo.o, geo.og), plane);
                room.loaded = false;
                for (run, out) in runs.iter().zip(outs.iter_mut()) {
                    if let Some(run) = run {
                        run.forward(gyg, g, out, room);
                        room.loaded = true;
                    }
                }
                phases::interleave(d, &phases, outs, geo);
            },
        );
    // SAFETY: the capacity is `len`, and every job's cg x h x w chunk was
    // written whole by `interleave`.
    unsafe { gx.set_len(len) };
    gx
}

/// One phase's forward, prepared once per call.
struct PhaseRun<'a, T> {
    wt: Vec<T>,
    simd: Option<vector::Tile<'a>>,
    fl: &'a Flat,
    geo: &'a Geom,
}

impl<T: Float> PhaseRun<'_, T> {
    /// Group `g`'s forward of the phase on `gyg` into `out` (replaced).
    fn forward(&self, gyg: &[T], g: usize, out: &mut Vec<T>, room: &mut Room<T>) {
        let wg = self.wt.len() / self.geo.g;
        let wg = &self.wt[g * wg..(g + 1) * wg];
        let len = self.geo.og * self.geo.ho * self.geo.wo;
        out.clear();
        let fl = self.fl;
        let simd = self.simd.as_ref();
        let part = (unwritten(out, len), 0..self.geo.og.div_ceil(OB));
        forward_one(gyg, wg, fl, simd, self.geo, part, room);
        // SAFETY: the capacity is `len` (`unwritten`), and the job wrote
        // all of its og x ho x wo output (as in `forward`).
        unsafe { out.set_len(len) };
    }
}

pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let k = geo.k();
    let fl = Flat::new(geo, false);
    let mut gw = vec![T::ZERO; geo.o * k];
    gw.par_chunks_mut(geo.og * k)
        .enumerate()
        .for_each(|(g, d)| backward_weight_one(gy, x, &fl, geo, g, d));
    gw
}
