//! Direct grouped convolution for few channels per group (ResNeXt's 3x3
//! g32: 4-16 channels per group), where im2col + GEMM would run a GEMM with
//! M = 4. Each (image, group) is one job:
//!
//! * the group's input is copied once into a zero-padded, stride-phase-split
//!   buffer (`Phased`): column `x*s + k*d` of a padded row lives in phase
//!   `(k*d) % s` at `x + (k*d) / s`, so every kernel tap of every stride
//!   reads (or, in the input gradient, writes) `LANES` consecutive values;
//! * register tiles of 4 output channels x `LANES` output columns
//!   accumulate over all taps (forward; two such tiles side by side where
//!   the operands are f32 on AVX-512, `pair`); at stride 1 the input gradient is
//!   that forward on the output gradient with the kernel flipped, at other
//!   strides the output gradient of a tile is kept in registers while it
//!   is scattered to every tap; per-(channel, tap) lane accumulators
//!   collect the weight gradient over blocks of output rows.
//!
//! The loops are plain Rust over fixed-size arrays; they are compiled a
//! second time with AVX-512 (and AVX2+FMA) enabled and picked at run time,
//! so a portable binary still gets the wide vectors. A version may take
//! its own register tile where the tile does not change the order of any
//! sum (the weight gradient's), so every version gives the same bits.

use std::borrow::Cow;
use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::Geom;
use crate::dtype::Float;
#[cfg(target_arch = "x86_64")]
use crate::isa::Isa;
use crate::ops::elementwise::unwritten;

/// Output columns per register tile (one zmm of f32).
pub(crate) const LANES: usize = 16;
/// Output channels per register tile.
pub(crate) const OB: usize = 4;
/// Largest channels-per-group the input-gradient tile holds in registers.
pub(crate) const MAX_OG: usize = 16;

/// A group's input, zero-padded and split by column stride phase.
pub(crate) struct Phased<T> {
    buf: Vec<T>,
    rows: usize,   // padded rows
    phases: usize, // = stride w
    width: usize,  // per phase, with LANES of slack
}

impl<T: Float> Phased<T> {
    #[inline(always)]
    fn zeros(geo: &Geom) -> Self {
        let rows = geo.h + 2 * geo.p.padding.0;
        let wp = geo.w + 2 * geo.p.padding.1;
        let phases = geo.p.stride.1;
        let width = wp.div_ceil(phases) + LANES;
        Phased {
            buf: vec![T::ZERO; geo.cg * rows * phases * width],
            rows,
            phases,
            width,
        }
    }
    #[inline(always)]
    fn at(&self, ci: usize, row: usize, q: usize) -> usize {
        ((ci * self.rows + row) * self.phases + q) * self.width
    }
    /// Buffer offset of every tap (ci, ky, kx) for output row 0; output row
    /// `oy` adds `oy * row_step()`. Precomputed so the hot loops do no division.
    fn taps(&self, geo: &Geom) -> Vec<usize> {
        let mut v = Vec::with_capacity(geo.k());
        for ci in 0..geo.cg {
            for ky in 0..geo.kh {
                for kx in 0..geo.kw {
                    let (q, off) = tap(kx, geo.p.dilation.1, geo.p.stride.1);
                    v.push(self.at(ci, ky * geo.p.dilation.0, q) + off);
                }
            }
        }
        v
    }
    fn row_step(&self, geo: &Geom) -> usize {
        geo.p.stride.0 * self.phases * self.width
    }
    /// Fills from `x` (cg x h x w).
    #[inline(always)]
    fn load(&mut self, x: &[T], geo: &Geom) {
        let (ph, pw, s) = (geo.p.padding.0, geo.p.padding.1, self.phases);
        for ci in 0..geo.cg {
            for iy in 0..geo.h {
                let src = &x[(ci * geo.h + iy) * geo.w..(ci * geo.h + iy + 1) * geo.w];
                let base = self.at(ci, iy + ph, 0);
                if s == 1 {
                    self.buf[base + pw..base + pw + geo.w].copy_from_slice(src);
                    continue;
                }
                if s == 2 && !pw.is_multiple_of(2) && geo.w.is_multiple_of(2) {
                    // the ResNeXt case (3x3, pad 1, stride 2): even input
                    // columns go to phase 1, odd ones to phase 0, in order
                    let (p0, p1) = (base + pw.div_ceil(2), base + self.width + pw / 2);
                    let half = geo.w / 2;
                    for (i, pair) in src.chunks_exact(2).enumerate().take(half) {
                        self.buf[p1 + i] = pair[0];
                        self.buf[p0 + i] = pair[1];
                    }
                    continue;
                }
                // phase q holds padded columns q, q+s, ..: input columns from
                // the first ix with (ix + pw) % s == q, every s-th
                for q in 0..s {
                    let first = (q + s - pw % s) % s;
                    let j0 = (first + pw) / s;
                    let dst = &mut self.buf[base + q * self.width + j0..];
                    for (d, &v) in dst
                        .iter_mut()
                        .zip(src[first.min(src.len())..].iter().step_by(s))
                    {
                        *d = v;
                    }
                }
            }
        }
    }
    /// Reads the interior back into `x` (cg x h x w): the adjoint of `load`.
    #[inline(always)]
    fn store(&self, x: &mut [T], geo: &Geom) {
        let (ph, pw, s) = (geo.p.padding.0, geo.p.padding.1, self.phases);
        for ci in 0..geo.cg {
            for iy in 0..geo.h {
                let dst = &mut x[(ci * geo.h + iy) * geo.w..(ci * geo.h + iy + 1) * geo.w];
                let base = self.at(ci, iy + ph, 0);
                if s == 1 {
                    dst.copy_from_slice(&self.buf[base + pw..base + pw + geo.w]);
                    continue;
                }
                if s == 2 && !pw.is_multiple_of(2) && geo.w.is_multiple_of(2) {
                    // mirror of the stride-2 case of `load`
                    let (p0, p1) = (base + pw.div_ceil(2), base + self.width + pw / 2);
                    let half = geo.w / 2;
                    let (e, o) = (&self.buf[p1..p1 + half], &self.buf[p0..p0 + half]);
                    for ((pair, &a), &b) in dst.chunks_exact_mut(2).zip(e).zip(o) {
                        pair[0] = a;
                        pair[1] = b;
                    }
                    continue;
                }
                let (mut q, mut j) = (pw % s, pw / s);
                for d in dst.iter_mut() {
                    *d = self.buf[base + q * self.width + j];
                    q += 1;
                    if q == s {
                        q = 0;
                        j += 1;
                    }
                }
            }
        }
    }
}

/// Phase and offset of tap `k` in a stride-phase-split row.
#[inline(always)]
fn tap(k: usize, d: usize, s: usize) -> (usize, usize) {
    ((k * d) % s, (k * d) / s)
}

#[inline(always)]
fn lanes<T: Float>(s: &[T], at: usize) -> &[T; LANES] {
    s[at..at + LANES]
        .try_into()
        .expect("slack covers a full tile")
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

/// Forward of one (image, group): `x` is cg x h x w, `out` og x ho x wo,
/// every element of which it writes.
#[inline(always)]
fn forward_job<T: Float>(
    x: &[T],
    w: &[T],
    geo: &Geom,
    out: &mut [MaybeUninit<T>],
    ph: &mut Phased<T>,
) {
    ph.load(x, geo);
    let og = geo.og;
    let ntap = geo.k();
    let ogp = og.div_ceil(OB) * OB;
    // weights as [oc-block][tap][OB], zero-padded to whole blocks
    let mut wt = vec![T::ZERO; ogp * ntap];
    for oc in 0..og {
        for t in 0..ntap {
            wt[((oc / OB) * ntap + t) * OB + oc % OB] = w[oc * ntap + t];
        }
    }
    let plane = geo.ho * geo.wo;
    let (taps, step) = (ph.taps(geo), ph.row_step(geo));
    // f32 on AVX-512: pairs of tiles first (`pair`), the rest one by one
    let pair = pair::Tile::new::<T>(&taps);
    let paired = if pair.is_some() {
        geo.wo / PAIR * PAIR
    } else {
        0
    };
    for oy in 0..geo.ho {
        for ob in 0..ogp / OB {
            let wb = &wt[ob * ntap * OB..(ob + 1) * ntap * OB];
            for x0 in (0..paired).step_by(PAIR) {
                let pair = pair.as_ref().expect("pairs only where the tile runs");
                let mut acc = [[T::ZERO; PAIR]; OB];
                pair.run(&ph.buf, oy * step + x0, wb, &mut acc);
                for (b, a) in acc.iter().enumerate().take(og - ob * OB) {
                    let o = (ob * OB + b) * plane + oy * geo.wo + x0;
                    put(&mut out[o..], a);
                }
            }
            for x0 in (paired..geo.wo).step_by(LANES) {
                let mut acc = [[T::ZERO; LANES]; OB];
                let base = oy * step + x0;
                for (t, &tp) in taps.iter().enumerate() {
                    let s = lanes(&ph.buf, base + tp);
                    let wv: &[T; OB] = wb[t * OB..(t + 1) * OB].try_into().expect("block");
                    for b in 0..OB {
                        for l in 0..LANES {
                            acc[b][l] = s[l].mul_add(wv[b], acc[b][l]);
                        }
                    }
                }
                let xb = LANES.min(geo.wo - x0);
                // by value: a slice of `acc` would make it live in memory,
                // and then LLVM left the tile loops scalar in some builds
                for (b, a) in acc.into_iter().enumerate() {
                    let oc = ob * OB + b;
                    if oc < og {
                        let o = oc * plane + oy * geo.wo + x0;
                        if xb == LANES {
                            put(&mut out[o..], &a);
                        } else {
                            for (d, &v) in out[o..o + xb].iter_mut().zip(&a[..xb]) {
                                d.write(v);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Output columns of the forward's paired register tile (`pair::Tile`).
pub(crate) const PAIR: usize = 2 * LANES;

/// The forward's paired tile: `OB` channels x two `LANES` tiles side by
/// side, eight accumulator chains where one tile has four (an FMA's
/// latency is four of its issue slots: four chains leave no slack). Written
/// with AVX-512 intrinsics for f32, since LLVM kept the plain-Rust form of
/// this larger tile scalar. Each output is the same sum in the same order as
/// in the one-tile loop (one fused multiply-add per tap, taps in order), so
/// the results are the same bits.
mod pair {
    use super::{LANES, OB, PAIR};
    use crate::dtype::{DType, Float};

    /// A job's tap offsets, with what the paired tile's loads need checked
    /// once per job instead of once per tile: f32 operands on a CPU (and
    /// cap) with AVX-512, and the largest offset.
    pub(super) struct Tile<'a> {
        taps: &'a [usize],
        max_tap: usize,
    }

    impl<'a> Tile<'a> {
        /// `None` where the paired tile does not run.
        pub(super) fn new<T: Float>(taps: &'a [usize]) -> Option<Tile<'a>> {
            #[cfg(target_arch = "x86_64")]
            let runs = T::DTYPE == DType::F32 && crate::isa::active() == crate::isa::Isa::Avx512;
            #[cfg(not(target_arch = "x86_64"))]
            let runs = false;
            runs.then(|| Tile {
                taps,
                max_tap: taps.iter().copied().max().unwrap_or(0),
            })
        }

        /// `acc[b][l]` = sum over taps `t` of
        /// `src[base + taps[t] + l] * wb[t*OB + b]`, for `l < PAIR`.
        #[inline(always)]
        pub(super) fn run<T: Float>(
            &self,
            src: &[T],
            base: usize,
            wb: &[T],
            acc: &mut [[T; PAIR]; OB],
        ) {
            let src: &[f32] = bytemuck::cast_slice(src);
            let wb: &[f32] = bytemuck::cast_slice(wb);
            let acc: &mut [[f32; PAIR]; OB] = bytemuck::cast_mut(acc);
            assert!(
                base + self.max_tap + PAIR <= src.len() && self.taps.len() * OB <= wb.len(),
                "internal: paired direct tile out of bounds"
            );
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `new` found AVX-512F (a CPU feature does not go away);
            // every tap's `PAIR` values lie in `src` and every weight in `wb`
            // (asserted above; `max_tap` is the largest of `taps`).
            unsafe {
                avx512(src, base, self.taps, wb, acc)
            }
        }
    }

    /// # Safety
    /// AVX-512F available; `base + t + PAIR <= src.len()` for every tap `t`,
    /// `taps.len() * OB <= wb.len()`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn avx512(
        src: &[f32],
        base: usize,
        taps: &[usize],
        wb: &[f32],
        acc: &mut [[f32; PAIR]; OB],
    ) {
        use std::arch::x86_64::*;
        let mut a = [[_mm512_setzero_ps(); 2]; OB];
        for (t, &tp) in taps.iter().enumerate() {
            // SAFETY: base + tp + PAIR <= src.len() (the caller's contract).
            let (s0, s1) = unsafe {
                let p = src.as_ptr().add(base + tp);
                (_mm512_loadu_ps(p), _mm512_loadu_ps(p.add(LANES)))
            };
            for (b, ab) in a.iter_mut().enumerate() {
                // SAFETY: t * OB + b < taps.len() * OB <= wb.len().
                let w = _mm512_set1_ps(unsafe { *wb.get_unchecked(t * OB + b) });
                ab[0] = _mm512_fmadd_ps(s0, w, ab[0]);
                ab[1] = _mm512_fmadd_ps(s1, w, ab[1]);
            }
        }
        for (ab, dst) in a.iter().zip(acc.iter_mut()) {
            // SAFETY: each row of `acc` holds PAIR = 2 * LANES floats.
            unsafe {
                _mm512_storeu_ps(dst.as_mut_ptr(), ab[0]);
                _mm512_storeu_ps(dst.as_mut_ptr().add(LANES), ab[1]);
            }
        }
    }
}

/// Taps per block in the gradient kernels: independent accumulator chains.
pub(crate) const TB: usize = 8;
/// Weight-gradient register tile, output channels x taps, per compiled
/// version: 4 x 2 tiles of 16 lanes are 8 zmm accumulators (AVX-512), 4 x 1
/// are 8 ymm (AVX2: 4 x 2 would need all 16 ymm and spill). The tile does
/// not change the order of any sum, so every version gives the same bits.
pub(crate) const WO: usize = 4;
pub(crate) const WT: usize = 2;
pub(crate) const WT_AVX2: usize = 1;
/// Output rows per block of the weight gradient: every (channel, tap) tile
/// passes over a block while its output gradient and input rows are in L1.
pub(crate) const WROWS: usize = 4;

/// The output gradient of one (image, group) with rows padded to whole
/// `LANES` tiles and channels to `ogp`, zeros elsewhere, so tiles read
/// full vectors: `ogp x ho x wl`; `gy` itself where that is its shape
/// already (whole tiles per row, no channel padding: 112² maps of 4).
#[inline(always)]
fn padded_gy<'a, T: Float>(gy: &'a [T], geo: &Geom, ogp: usize) -> (Cow<'a, [T]>, usize) {
    let wl = geo.wo.div_ceil(LANES) * LANES;
    if wl == geo.wo && ogp == geo.og {
        return (Cow::Borrowed(&gy[..ogp * geo.ho * wl]), wl);
    }
    let mut buf = vec![T::ZERO; ogp * geo.ho * wl];
    for oc in 0..geo.og {
        for oy in 0..geo.ho {
            let s = (oc * geo.ho + oy) * geo.wo;
            let d = (oc * geo.ho + oy) * wl;
            buf[d..d + geo.wo].copy_from_slice(&gy[s..s + geo.wo]);
        }
    }
    (Cow::Owned(buf), wl)
}

/// Input gradient of one (image, group): `gy` og x ho x wo, `gx` cg x h x w.
/// For every output tile the gradients of all `og` channels sit in
/// registers; blocks of `TB` taps accumulate independently (no FMA chain
/// longer than `og`) and are added into the phase buffer.
#[inline(always)]
fn backward_input_job<T: Float>(gy: &[T], w: &[T], geo: &Geom, gx: &mut [T], ph: &mut Phased<T>) {
    ph.buf.fill(T::ZERO);
    let og = geo.og;
    let ntap = geo.k();
    let ntp = ntap.div_ceil(TB) * TB;
    // weights as [tap][oc]; padding taps have zero weights and offset 0
    let mut wt = vec![T::ZERO; ntp * MAX_OG];
    for oc in 0..og {
        for t in 0..ntap {
            wt[t * MAX_OG + oc] = w[oc * ntap + t];
        }
    }
    let mut taps = ph.taps(geo);
    taps.resize(ntp, 0);
    let step = ph.row_step(geo);
    let (gp, wl) = padded_gy(gy, geo, og);
    for oy in 0..geo.ho {
        for x0 in (0..geo.wo).step_by(LANES) {
            let mut g = [[T::ZERO; LANES]; MAX_OG];
            for (oc, gr) in g.iter_mut().enumerate().take(og) {
                *gr = *lanes(&gp, (oc * geo.ho + oy) * wl + x0);
            }
            let base = oy * step + x0;
            for tb in (0..ntp).step_by(TB) {
                let mut acc = [[T::ZERO; LANES]; TB];
                for (oc, gr) in g.iter().enumerate().take(og) {
                    for (b, a) in acc.iter_mut().enumerate() {
                        let wv = wt[(tb + b) * MAX_OG + oc];
                        for l in 0..LANES {
                            a[l] = gr[l].mul_add(wv, a[l]);
                        }
                    }
                }
                for (b, a) in acc.iter().enumerate() {
                    let at = base + taps[tb + b];
                    let d: &mut [T; LANES] =
                        (&mut ph.buf[at..at + LANES]).try_into().expect("slack");
                    let mut v = *d;
                    for l in 0..LANES {
                        v[l] += a[l];
                    }
                    *d = v;
                }
            }
        }
    }
    ph.store(gx, geo);
}

/// Weight gradient of one group summed over the batch: `gw` og x cg x kh x kw.
/// Register tiles of `WO` channels x `WT` taps pass over blocks of `WROWS`
/// output rows, each (channel, tap) keeping `LANES` lane sums; the lanes
/// are summed in f64 at the end.
#[inline(always)]
fn backward_weight_job<T: Float, const WO: usize, const WT: usize>(
    gy: &[T],
    x: &[T],
    geo: &Geom,
    g: usize,
    gw: &mut [T],
) {
    let (cg, og) = (geo.cg, geo.og);
    let ntap = geo.k();
    let (ogp, ntp) = (og.div_ceil(WO) * WO, ntap.div_ceil(WT) * WT);
    let plane = geo.ho * geo.wo;
    // lane sums per (oc, tap), padded
    let mut acc = vec![[T::ZERO; LANES]; ogp * ntp];
    let mut ph = Phased::zeros(geo);
    let mut taps = ph.taps(geo);
    taps.resize(ntp, 0);
    let step = ph.row_step(geo);
    for n in 0..geo.n {
        let xg =
            &x[(n * geo.c + g * cg) * geo.h * geo.w..(n * geo.c + (g + 1) * cg) * geo.h * geo.w];
        ph.load(xg, geo);
        let (gp, wl) = padded_gy(
            &gy[(n * geo.o + g * og) * plane..(n * geo.o + (g + 1) * og) * plane],
            geo,
            ogp,
        );
        for r0 in (0..geo.ho).step_by(WROWS) {
            let rows = r0..(r0 + WROWS).min(geo.ho);
            for ob in (0..ogp).step_by(WO) {
                for tb in (0..ntp).step_by(WT) {
                    // plain loops, not `array::from_fn`: that stayed an
                    // out-of-line call without the wide vectors (profiled)
                    let mut a = [[[T::ZERO; LANES]; WT]; WO];
                    for (o, ao) in a.iter_mut().enumerate() {
                        for (t, at) in ao.iter_mut().enumerate() {
                            *at = acc[(ob + o) * ntp + tb + t];
                        }
                    }
                    for oy in rows.clone() {
                        let base = oy * step;
                        for x0 in (0..geo.wo).step_by(LANES) {
                            let mut gv = [[T::ZERO; LANES]; WO];
                            for (o, g) in gv.iter_mut().enumerate() {
                                *g = *lanes(&gp, ((ob + o) * geo.ho + oy) * wl + x0);
                            }
                            let mut sv = [[T::ZERO; LANES]; WT];
                            for (t, s) in sv.iter_mut().enumerate() {
                                *s = *lanes(&ph.buf, base + taps[tb + t] + x0);
                            }
                            for o in 0..WO {
                                for t in 0..WT {
                                    for l in 0..LANES {
                                        a[o][t][l] = sv[t][l].mul_add(gv[o][l], a[o][t][l]);
                                    }
                                }
                            }
                        }
                    }
                    for (o, ao) in a.into_iter().enumerate() {
                        for (t, at) in ao.into_iter().enumerate() {
                            acc[(ob + o) * ntp + tb + t] = at;
                        }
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

/// Compiles `$job` a second time with wide vectors enabled and runs the
/// version `isa::active()` picks.
macro_rules! dispatch {
    ($name:ident, $job:ident, ($($arg:ident: $ty:ty),*)) => {
        dispatch!($name, $job, $job, ($($arg: $ty),*));
    };
    // a job for AVX-512 (and the plain build) and one for AVX2
    ($name:ident, $job:ident, $job2:ident, ($($arg:ident: $ty:ty),*)) => {
        fn $name<T: Float>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                fn wide<T: Float>($($arg: $ty),*) {
                    $job::<T>($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2<T: Float>($($arg: $ty),*) {
                    $job2::<T>($($arg),*)
                }
                match crate::isa::active() {
                    // SAFETY: `active` returns Avx512 only when the CPU supports every feature `wide` enables.
                    Isa::Avx512 => return unsafe { wide::<T>($($arg),*) },
                    // SAFETY: `active` returns Avx2 only when the CPU supports AVX2 and FMA.
                    Isa::Avx2 => return unsafe { avx2::<T>($($arg),*) },
                    Isa::Scalar => {}
                }
            }
            $job::<T>($($arg),*)
        }
    };
}
dispatch!(forward_one, forward_job, (x: &[T], w: &[T], geo: &Geom, out: &mut [MaybeUninit<T>], ph: &mut Phased<T>));
dispatch!(backward_input_one, backward_input_job, (gy: &[T], w: &[T], geo: &Geom, gx: &mut [T], ph: &mut Phased<T>));
dispatch!(backward_weight_one, backward_weight_wide, backward_weight_avx2, (gy: &[T], x: &[T], geo: &Geom, g: usize, gw: &mut [T]));

/// The weight-gradient job with each version's register tile.
#[inline(always)]
fn backward_weight_wide<T: Float>(gy: &[T], x: &[T], geo: &Geom, g: usize, gw: &mut [T]) {
    backward_weight_job::<T, WO, WT>(gy, x, geo, g, gw)
}
#[inline(always)]
fn backward_weight_avx2<T: Float>(gy: &[T], x: &[T], geo: &Geom, g: usize, gw: &mut [T]) {
    backward_weight_job::<T, WO, WT_AVX2>(gy, x, geo, g, gw)
}

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    let k = geo.k();
    // no zero-fill: every job writes its whole output
    let len = geo.n * geo.o * plane;
    let mut out = Vec::new();
    // one phase buffer per rayon task, reused across its jobs (the padding
    // stays zero: loads write only the interior)
    unwritten(&mut out, len)
        .par_chunks_mut(geo.og * plane)
        .enumerate()
        .for_each_init(
            || Phased::zeros(geo),
            |ph, (ng, o)| {
                let (n, g) = (ng / geo.g, ng % geo.g);
                let xg = &x[(n * geo.c + g * geo.cg) * hw..(n * geo.c + (g + 1) * geo.cg) * hw];
                forward_one(xg, &w[g * geo.og * k..(g + 1) * geo.og * k], geo, o, ph);
            },
        );
    // SAFETY: the capacity is `len`, and each job has written all of its
    // og x ho x wo chunk (`forward_job` stores every channel's every row
    // and column), so all `len` elements are initialised.
    unsafe { out.set_len(len) };
    out
}

/// The input gradient: at stride 1 the forward kernel on the output
/// gradient with the kernel flipped (it gathers, where the scatter below
/// adds each tap into overlapping ranges of the phase buffer); otherwise
/// the scatter.
pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    if let Some((wt, t)) = super::flipped(w, geo) {
        return forward(gy, &wt, &t);
    }
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    let k = geo.k();
    let mut gx = vec![T::ZERO; geo.n * geo.c * hw];
    gx.par_chunks_mut(geo.cg * hw).enumerate().for_each_init(
        || Phased::zeros(geo),
        |ph, (ng, d)| {
            let (n, g) = (ng / geo.g, ng % geo.g);
            let gyg = &gy[(n * geo.o + g * geo.og) * plane..(n * geo.o + (g + 1) * geo.og) * plane];
            backward_input_one(gyg, &w[g * geo.og * k..(g + 1) * geo.og * k], geo, d, ph);
        },
    );
    gx
}

pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let k = geo.k();
    let mut gw = vec![T::ZERO; geo.o * k];
    gw.par_chunks_mut(geo.og * k)
        .enumerate()
        .for_each(|(g, d)| backward_weight_one(gy, x, geo, g, d));
    gw
}
