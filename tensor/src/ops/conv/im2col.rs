//! im2col + GEMM convolution over tiles of output rows, so the column
//! buffer stays small (and in cache) and tiles run in parallel. On small
//! output maps the gradients are computed for the whole batch at once
//! (`batched`): the images' columns side by side make one product of N x
//! the width. The forward of a convolution on a map of fewer
//! than `NARROW` pixels is batch-wide too where our packed kernel runs it
//! (each output the same sum in the same order as per image, so the same
//! bits): per image it is a narrow product, which transposes the weights
//! each time; batch-wide, once. On larger maps the per-image products in
//! parallel measured faster. Elsewhere (faer) the forward stays per image:
//! batch-wide measured no faster, and its other rounding moved the
//! ill-conditioned batch-norm parity gradients by 2x.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::Geom;
use crate::dtype::Float;
use crate::ops::elementwise::{copy_run, fill_run, par_fill, unwritten, write_copied};
use crate::ops::matmul::{
    MatView, NARROW, gathered_available, gemm, gemm_overwrite, par_among, par_for,
};

/// Output columns per tile (whole output rows).
pub(crate) const TILE_COLS: usize = 1024;

/// Output maps of at most this many pixels are convolved batch-wide.
pub(crate) const SMALL_MAP: usize = 256;

/// True when the batch-wide products are used (see the module comment).
pub(crate) fn batched(geo: &Geom) -> bool {
    geo.n > 1 && geo.ho * geo.wo <= SMALL_MAP
}

fn tile_rows(geo: &Geom) -> usize {
    (TILE_COLS / geo.wo.max(1)).clamp(1, geo.ho.max(1))
}

/// Valid output columns `[lo, hi)` for kernel column offset `off` (= kx*d - pad),
/// i.e. those with `0 <= ox*s + off < w`.
#[inline]
pub(crate) fn valid_range(off: isize, s: usize, w: usize, wo: usize) -> (usize, usize) {
    let s = s as isize;
    let lo = if off < 0 { ((-off) + s - 1) / s } else { 0 };
    let hi = if (w as isize) - off <= 0 {
        0
    } else {
        (((w as isize) - off + s - 1) / s).min(wo as isize)
    };
    let lo = lo.min(wo as isize);
    (lo as usize, hi.max(lo) as usize)
}

/// Column matrix (k x (oy1-oy0)*wo) of one image-group `x` (cg x h x w),
/// row `r` written at `col[r*rs + off..]`.
fn im2col<T: Float>(
    x: &[T],
    geo: &Geom,
    (oy0, oy1): (usize, usize),
    col: &mut [T],
    (rs, off): (usize, usize),
) {
    let (h, w, wo) = (geo.h, geo.w, geo.wo);
    let (sh, sw) = geo.p.stride;
    let (dh, dw) = geo.p.dilation;
    let (ph, pw) = geo.p.padding;
    let pt = (oy1 - oy0) * wo;
    for ci in 0..geo.cg {
        let plane = &x[ci * h * w..(ci + 1) * h * w];
        for ky in 0..geo.kh {
            for kx in 0..geo.kw {
                let row = (ci * geo.kh + ky) * geo.kw + kx;
                let dst = &mut col[row * rs + off..row * rs + off + pt];
                let offx = (kx * dw) as isize - pw as isize;
                let (lo, hi) = valid_range(offx, sw, w, wo);
                for oy in oy0..oy1 {
                    let d = &mut dst[(oy - oy0) * wo..(oy - oy0 + 1) * wo];
                    let iy = (oy * sh + ky * dh) as isize - ph as isize;
                    if iy < 0 || iy >= h as isize {
                        fill_run(d, T::ZERO);
                        continue;
                    }
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    fill_run(&mut d[..lo], T::ZERO);
                    fill_run(&mut d[hi..], T::ZERO);
                    if lo == hi {
                        continue; // no tap of this row lands inside the input
                    }
                    let base = offx + (lo * sw) as isize;
                    if sw == 1 {
                        copy_run(
                            &mut d[lo..hi],
                            &src[base as usize..base as usize + (hi - lo)],
                        );
                    } else {
                        for (j, v) in d[lo..hi].iter_mut().enumerate() {
                            *v = src[base as usize + j * sw];
                        }
                    }
                }
            }
        }
    }
}

/// `col` as room for `n` elements that `im2col` overwrites whole: NaN
/// first in test builds (as `elementwise::unwritten`), so an element it
/// failed to write shows in the results instead of a zero or a stale
/// value passing as right; elsewhere only what the vector grows by is
/// zeroed.
fn column_room<T: Float>(col: &mut Vec<T>, n: usize) {
    if cfg!(debug_assertions) {
        col.clear();
        col.resize(n, T::from_f64(f64::NAN));
    } else {
        col.resize(n, T::ZERO);
    }
}

/// Adjoint of `im2col`: adds the column matrix (row `r` at `col[r*rs +
/// off..]`) back into `x` (cg x h x w).
fn col2im<T: Float>(
    col: &[T],
    geo: &Geom,
    (oy0, oy1): (usize, usize),
    x: &mut [T],
    (rs, off): (usize, usize),
) {
    let (h, w, wo) = (geo.h, geo.w, geo.wo);
    let (sh, sw) = geo.p.stride;
    let (dh, dw) = geo.p.dilation;
    let (ph, pw) = geo.p.padding;
    let pt = (oy1 - oy0) * wo;
    for ci in 0..geo.cg {
        let plane = &mut x[ci * h * w..(ci + 1) * h * w];
        for ky in 0..geo.kh {
            for kx in 0..geo.kw {
                let row = (ci * geo.kh + ky) * geo.kw + kx;
                let srcrow = &col[row * rs + off..row * rs + off + pt];
                let offx = (kx * dw) as isize - pw as isize;
                let (lo, hi) = valid_range(offx, sw, w, wo);
                for oy in oy0..oy1 {
                    let iy = (oy * sh + ky * dh) as isize - ph as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    let s = &srcrow[(oy - oy0) * wo..(oy - oy0 + 1) * wo];
                    let d = &mut plane[iy as usize * w..(iy as usize + 1) * w];
                    let base = (offx + (lo * sw) as isize) as usize;
                    for (j, &v) in s[lo..hi].iter().enumerate() {
                        d[base + j * sw] += v;
                    }
                }
            }
        }
    }
}

/// Where every (tap, output pixel) of a small map reads its input plane:
/// `taps[t * p + j]` for tap `t = ky * kw + kx` and output pixel `j`, the
/// plane's length where it falls in the padding. On the batch-wide maps
/// (at most `SMALL_MAP` pixels) the run loops of `im2col` and `col2im`
/// make a call per output row and tap for runs of 1-8 values; one gather
/// (or scatter) per column row instead, in the same order.
struct Taps {
    at: Vec<u32>,
    /// output pixels per image
    p: usize,
    /// one input plane (and the padding's index)
    hw: usize,
}

impl Taps {
    fn new(geo: &Geom) -> Taps {
        let (h, w) = (geo.h, geo.w);
        let (sh, sw) = geo.p.stride;
        let (dh, dw) = geo.p.dilation;
        let (ph, pw) = geo.p.padding;
        let hw = h * w;
        assert!(hw < u32::MAX as usize, "internal: plane of {hw} pixels");
        let mut at = Vec::with_capacity(geo.kh * geo.kw * geo.ho * geo.wo);
        for ky in 0..geo.kh {
            for kx in 0..geo.kw {
                for oy in 0..geo.ho {
                    let iy = (oy * sh + ky * dh).checked_sub(ph).filter(|&y| y < h);
                    for ox in 0..geo.wo {
                        let ix = (ox * sw + kx * dw).checked_sub(pw).filter(|&x| x < w);
                        let i = match (iy, ix) {
                            (Some(y), Some(x)) => y * w + x,
                            _ => hw,
                        };
                        at.push(i as u32);
                    }
                }
            }
        }
        Taps {
            at,
            p: geo.ho * geo.wo,
            hw,
        }
    }
    /// `im2col` of channels `xs` (whole planes) into rows of `dst` (row
    /// `r` at `r * rs + off`, `p` values), every element of those runs.
    fn gather<T: Float>(&self, xs: &[T], dst: &mut [MaybeUninit<T>], (rs, off): (usize, usize)) {
        let kk = self.at.len() / self.p.max(1);
        for (ci, plane) in xs.chunks_exact(self.hw.max(1)).enumerate() {
            for (t, at) in self.at.chunks_exact(self.p.max(1)).enumerate() {
                let row = (ci * kk + t) * rs + off;
                for (d, &i) in dst[row..row + self.p].iter_mut().zip(at) {
                    d.write(plane.get(i as usize).copied().unwrap_or(T::ZERO));
                }
            }
        }
    }
    /// The adjoint of `gather`: adds the rows of `col` into the planes of
    /// `x`, in `col2im`'s order.
    fn scatter<T: Float>(&self, col: &[T], x: &mut [T], (rs, off): (usize, usize)) {
        let kk = self.at.len() / self.p.max(1);
        for (ci, plane) in x.chunks_exact_mut(self.hw.max(1)).enumerate() {
            for (t, at) in self.at.chunks_exact(self.p.max(1)).enumerate() {
                let row = (ci * kk + t) * rs + off;
                for (&v, &i) in col[row..row + self.p].iter().zip(at) {
                    if let Some(d) = plane.get_mut(i as usize) {
                        *d += v;
                    }
                }
            }
        }
    }
}

/// The column matrices of group `g` of every image, side by side:
/// `k x (n*p)`, image `i` in columns `i*p..(i+1)*p`.
fn batch_cols<T: Float>(x: &[T], geo: &Geom, g: usize, taps: &Taps) -> Vec<T> {
    let (p, cg, hw, kk) = (geo.ho * geo.wo, geo.cg, geo.h * geo.w, geo.kh * geo.kw);
    let np = geo.n * p;
    let mut cols = Vec::new();
    // channel ranges in parallel: each owns a contiguous block of rows
    let per = cg.div_ceil(4 * rayon::current_num_threads()).max(1);
    unwritten(&mut cols, geo.k() * np)
        .par_chunks_mut(per * kk * np)
        .enumerate()
        .for_each(|(j, chunk)| {
            let (c0, c1) = (j * per, ((j + 1) * per).min(cg));
            for i in 0..geo.n {
                let base = i * geo.c + g * cg;
                let xs = &x[(base + c0) * hw..(base + c1) * hw];
                if geo.is_pointwise() {
                    for r in 0..c1 - c0 {
                        write_copied(
                            &mut chunk[r * np + i * p..r * np + (i + 1) * p],
                            &xs[r * hw..(r + 1) * hw],
                        );
                    }
                } else {
                    taps.gather(xs, chunk, (np, i * p));
                }
            }
        });
    // SAFETY: the chunks cover all k x np elements, and each image's p
    // columns of every row of a chunk were written above.
    unsafe { cols.set_len(geo.k() * np) };
    cols
}

/// Rows `[r0, r0 + rows)` of every image's `[ch, p]` planes, side by side:
/// `rows x (n*p)`.
fn batch_rows<T: Float>(y: &[T], n: usize, ch: usize, r0: usize, rows: usize, p: usize) -> Vec<T> {
    let np = n * p;
    let mut out = Vec::new();
    let room = unwritten(&mut out, rows * np);
    for i in 0..n {
        for r in 0..rows {
            let src = &y[(i * ch + r0 + r) * p..(i * ch + r0 + r + 1) * p];
            write_copied(&mut room[r * np + i * p..r * np + (i + 1) * p], src);
        }
    }
    // SAFETY: the n x rows runs of p elements written above tile all
    // rows * np of the room.
    unsafe { out.set_len(rows * np) };
    out
}

/// The inverse of `batch_rows` for one image: image `i`'s `p` columns of
/// every row of `src` (`rows x np`, np = n*p) into its `[rows, p]` planes
/// (every element of `dst`, whose length is a multiple of `p`).
fn unbatch_rows<T: Float>(src: &[T], np: usize, i: usize, p: usize, dst: &mut [MaybeUninit<T>]) {
    for (r, d) in dst.chunks_exact_mut(p.max(1)).enumerate() {
        write_copied(d, &src[r * np + i * p..r * np + (i + 1) * p]);
    }
}

/// `f` on group `g`'s operands of the batch-wide weight gradient: its
/// output gradient (og x n*p) and its columns transposed (n*p x k), and
/// the parallelism its product may take.
fn with_weight_grad_operands<T: Float, R>(
    gy: &[T],
    x: &[T],
    (geo, taps): (&Geom, &Taps),
    g: usize,
    f: impl FnOnce(MatView<'_, T>, MatView<'_, T>, faer::Par) -> R,
) -> R {
    let (p, k, og) = (geo.ho * geo.wo, geo.k(), geo.og);
    let np = geo.n * p;
    let cols = batch_cols(x, geo, g, taps);
    let gyc = batch_rows(gy, geo.n, geo.o, g * og, og, p);
    let gm = geo.view(&gyc, 0, og, np, np, 1);
    let ct = geo.view(&cols, 0, np, k, 1, np);
    f(gm, ct, par_among(geo.g, og * k * np))
}

pub(crate) fn backward_weight_batched<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let (k, og) = (geo.k(), geo.og);
    let taps = Taps::new(geo);
    // one product per group with K = n*p: no partial sums to add up
    // SAFETY: each chunk is one group's og x k gradient, which
    // `gemm_overwrite` writes whole.
    unsafe {
        par_fill(geo.o * k, og * k, |g, dst| {
            with_weight_grad_operands(gy, x, (geo, &taps), g, |gm, ct, par| {
                gemm_overwrite(dst, og, k, gm, ct, par)
            })
        })
    }
}

/// `acc += ` the weight gradient of `backward_weight_batched`: the same
/// products, each added onto its group's part of `acc` as it is stored.
pub(crate) fn backward_weight_batched_onto<T: Float>(gy: &[T], x: &[T], geo: &Geom, acc: &mut [T]) {
    let (k, og) = (geo.k(), geo.og);
    assert_eq!(
        acc.len(),
        geo.o * k,
        "internal: weight gradient of {} values",
        acc.len()
    );
    let taps = Taps::new(geo);
    acc.par_chunks_mut(og * k).enumerate().for_each(|(g, dst)| {
        with_weight_grad_operands(gy, x, (geo, &taps), g, |gm, ct, par| {
            gemm(dst, og, k, gm, ct, true, par)
        })
    });
}

pub(crate) fn backward_input_batched<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let (p, k, og, cg) = (geo.ho * geo.wo, geo.k(), geo.og, geo.cg);
    let (np, hw) = (geo.n * p, geo.h * geo.w);
    let per_group: Vec<Vec<T>> = (0..geo.g)
        .into_par_iter()
        .map(|g| {
            let gyc = batch_rows(gy, geo.n, geo.o, g * og, og, p);
            let wt = geo.view(w, g * og * k, k, og, 1, k);
            let gm = geo.view(&gyc, 0, og, np, np, 1);
            let mut cols = Vec::new();
            let room = unwritten(&mut cols, k * np);
            gemm_overwrite(room, k, np, wt, gm, par_among(geo.g, og * k * np));
            // SAFETY: `gemm_overwrite` wrote all k x np elements.
            unsafe { cols.set_len(k * np) };
            cols
        })
        .collect();
    if geo.is_pointwise() {
        // SAFETY: each chunk is one (image, group)'s cg planes of hw = p
        // pixels, which `unbatch_rows` writes whole.
        return unsafe {
            par_fill(geo.n * geo.c * hw, cg * hw, |ig, dst| {
                unbatch_rows(&per_group[ig % geo.g], np, ig / geo.g, p, dst)
            })
        };
    }
    let taps = Taps::new(geo);
    let mut gx = vec![T::ZERO; geo.n * geo.c * hw];
    gx.par_chunks_mut(cg * hw)
        .enumerate()
        .for_each(|(ig, dst)| {
            let (i, g) = (ig / geo.g, ig % geo.g);
            taps.scatter(&per_group[g], dst, (np, i * p));
        });
    gx
}

/// A pointwise convolution: per (image, group) one product straight into
/// the output, the input plane read in place (the product blocks itself,
/// so row tiles would only add a copy of the output).
fn forward_pointwise<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let (p, og, cg) = (geo.ho * geo.wo, geo.og, geo.cg);
    let jobs = geo.n * geo.g;
    // SAFETY: each chunk is one (image, group)'s og x p output, which
    // `gemm_overwrite` writes whole.
    unsafe {
        par_fill(geo.n * geo.o * p, og * p, |ng, dst| {
            let (n, g) = (ng / geo.g, ng % geo.g);
            let wm = geo.view(w, g * og * cg, og, cg, cg, 1).weight(geo.weight);
            let xm = geo.view(x, (n * geo.c + g * cg) * p, cg, p, p, 1);
            gemm_overwrite(dst, og, p, wm, xm, par_among(jobs, og * cg * p));
        })
    }
}

/// For a 1x1 convolution without padding at a stride above 1 (ResNet's
/// downsampling shortcuts), the pointwise convolution of the subsampled
/// input: one product per image, written in place, where the tiled path
/// gathered the same columns tile by tile and copied every output tile
/// once more (1x1 256 -> 512 at stride 2 from 112²: 8.1 ms against 4.9
/// for the same product at stride 1).
fn subsampled(geo: &Geom) -> Option<Geom> {
    let one = (geo.kh, geo.kw, geo.p.padding) == (1, 1, (0, 0));
    (one && !geo.is_pointwise()).then(|| {
        let p = super::Conv2dParams {
            stride: (1, 1),
            dilation: (1, 1),
            ..geo.p
        };
        Geom::new(&[geo.n, geo.c, geo.ho, geo.wo], &[geo.o, geo.cg, 1, 1], p)
            .with_bf16(geo.bf16)
            .with_weight(geo.weight)
    })
}

/// `x[:, :, ::sy, ::sx]` (n x c x ho x wo) for `subsampled`.
fn subsample<T: Float>(x: &[T], geo: &Geom) -> Vec<T> {
    let (hw, plane) = (geo.h * geo.w, geo.ho * geo.wo);
    let (sy, sx) = geo.p.stride;
    // SAFETY: each chunk is one input plane's ho x wo subsample, every
    // element of which the loop writes.
    unsafe {
        par_fill(geo.n * geo.c * plane, plane, |nc, dst| {
            let src = &x[nc * hw..(nc + 1) * hw];
            for (oy, row) in dst.chunks_exact_mut(geo.wo).enumerate() {
                let from = &src[oy * sy * geo.w..];
                for (d, &v) in row.iter_mut().zip(from.iter().step_by(sx)) {
                    d.write(v);
                }
            }
        })
    }
}

/// A convolution on a small map, per group one product of the weights with
/// every image's columns side by side (see the module comment).
fn forward_batched<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let (p, og, k) = (geo.ho * geo.wo, geo.og, geo.k());
    let np = geo.n * p;
    let taps = Taps::new(geo);
    let per_group: Vec<Vec<T>> = (0..geo.g)
        .into_par_iter()
        .map(|g| {
            let cols = batch_cols(x, geo, g, &taps);
            let wm = geo.view(w, g * og * k, og, k, k, 1).weight(geo.weight);
            let xm = geo.view(&cols, 0, k, np, np, 1);
            let mut c = Vec::new();
            let room = unwritten(&mut c, og * np);
            gemm_overwrite(room, og, np, wm, xm, par_among(geo.g, og * k * np));
            // SAFETY: `gemm_overwrite` wrote all og x np elements.
            unsafe { c.set_len(og * np) };
            c
        })
        .collect();
    // SAFETY: each chunk is one (image, group)'s og planes of p pixels,
    // which `unbatch_rows` writes whole.
    unsafe {
        par_fill(geo.n * geo.o * p, og * p, |ig, dst| {
            unbatch_rows(&per_group[ig % geo.g], np, ig / geo.g, p, dst)
        })
    }
}

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    // per image, a map this small is a narrow product (see the module comment)
    if batched(geo) && geo.ho * geo.wo < NARROW && gathered_available::<T>() {
        return forward_batched(x, w, geo);
    }
    if geo.is_pointwise() {
        return forward_pointwise(x, w, geo);
    }
    if let Some(sub) = subsampled(geo) {
        return forward_pointwise(&subsample(x, geo), w, &sub);
    }
    let (p, k, og, cg) = (geo.ho * geo.wo, geo.k(), geo.og, geo.cg);
    let tr = tile_rows(geo);
    let tiles = geo.ho.div_ceil(tr);
    let jobs = geo.n * geo.g * tiles;
    let tile_out: Vec<Vec<T>> = (0..jobs)
        .into_par_iter()
        .map_init(Vec::new, |col: &mut Vec<T>, j| {
            let (ng, t) = (j / tiles, j % tiles);
            let (n, g) = (ng / geo.g, ng % geo.g);
            let (oy0, oy1) = (t * tr, ((t + 1) * tr).min(geo.ho));
            let pt = (oy1 - oy0) * geo.wo;
            let xg = &x
                [(n * geo.c + g * cg) * geo.h * geo.w..(n * geo.c + (g + 1) * cg) * geo.h * geo.w];
            let wm = geo.view(w, g * og * k, og, k, k, 1).weight(geo.weight);
            let par = par_among(jobs, og * k * pt);
            let mut out = vec![T::ZERO; og * pt];
            column_room(col, k * pt);
            im2col(xg, geo, (oy0, oy1), col, (pt, 0));
            gemm(
                &mut out,
                og,
                pt,
                wm,
                geo.view(col, 0, k, pt, pt, 1),
                false,
                par,
            );
            out
        })
        .collect();
    let mut out = vec![T::ZERO; geo.n * geo.o * p];
    out.par_chunks_mut(og * p)
        .enumerate()
        .for_each(|(ng, dst)| {
            for t in 0..tiles {
                let src = &tile_out[ng * tiles + t];
                let (oy0, oy1) = (t * tr, ((t + 1) * tr).min(geo.ho));
                let pt = (oy1 - oy0) * geo.wo;
                for r in 0..og {
                    dst[r * p + oy0 * geo.wo..r * p + oy0 * geo.wo + pt]
                        .copy_from_slice(&src[r * pt..(r + 1) * pt]);
                }
            }
        });
    out
}

pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let (p, k, og, cg) = (geo.ho * geo.wo, geo.k(), geo.og, geo.cg);
    let tr = tile_rows(geo);
    let tiles = geo.ho.div_ceil(tr);
    let threads = rayon::current_num_threads();
    // (image, tile) pairs of one group, split into fixed ranges so the sum
    // order, and so the result, depends only on the thread count
    let items = geo.n * tiles;
    let splits = if geo.g >= threads {
        1
    } else {
        threads.min(items).max(1)
    };
    let per = items.div_ceil(splits);
    let seq = geo.g * splits >= threads;
    // split `s` of group `g`'s sum, added into `acc` (og x k)
    let sum_into = |g: usize, s: usize, acc: &mut [T]| {
        let mut col = Vec::new();
        for it in s * per..((s + 1) * per).min(items) {
            let (n, t) = (it / tiles, it % tiles);
            let (oy0, oy1) = (t * tr, ((t + 1) * tr).min(geo.ho));
            let pt = (oy1 - oy0) * geo.wo;
            let gm = geo.view(gy, (n * geo.o + g * og) * p + oy0 * geo.wo, og, pt, p, 1);
            let xg = &x
                [(n * geo.c + g * cg) * geo.h * geo.w..(n * geo.c + (g + 1) * cg) * geo.h * geo.w];
            let par = if seq {
                faer::Par::Seq
            } else {
                par_for(og * k * pt)
            };
            if geo.is_pointwise() {
                let xt = geo.view(xg, oy0 * geo.wo, pt, cg, 1, geo.h * geo.w);
                gemm(acc, og, k, gm, xt, true, par);
            } else {
                column_room(&mut col, k * pt);
                im2col(xg, geo, (oy0, oy1), &mut col, (pt, 0));
                let cols = geo.view(&col, 0, pt, k, 1, pt);
                gemm(acc, og, k, gm, cols, true, par);
            }
        }
    };
    // one split per group: each sums into its own part of the result (no
    // partial buffers: at 2048 x 2048 weights, two more 16 MB buffers to
    // fault in, sum and unmap were most of the time on a VM)
    if splits == 1 {
        let mut gw = vec![T::ZERO; geo.o * k];
        gw.par_chunks_mut(og * k)
            .enumerate()
            .for_each(|(g, dst)| sum_into(g, 0, dst));
        return gw;
    }
    let mut partials: Vec<Vec<T>> = (0..geo.g * splits)
        .into_par_iter()
        .map(|j| {
            let mut acc = vec![T::ZERO; og * k];
            sum_into(j / splits, j % splits, &mut acc);
            acc
        })
        .collect();
    if geo.g == 1 {
        // the first split's buffer takes the others' sums, in split order
        let rest = partials.split_off(1);
        let mut gw = partials.pop().expect("one split");
        for part in &rest {
            gw.par_iter_mut().zip(part).for_each(|(d, &v)| *d += v);
        }
        return gw;
    }
    let mut gw = vec![T::ZERO; geo.o * k];
    gw.par_chunks_mut(og * k).enumerate().for_each(|(g, dst)| {
        for s in 0..splits {
            for (d, &v) in dst.iter_mut().zip(&partials[g * splits + s]) {
                *d += v;
            }
        }
    });
    gw
}

pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let (p, k, og, cg) = (geo.ho * geo.wo, geo.k(), geo.og, geo.cg);
    let hw = geo.h * geo.w;
    let tr = tile_rows(geo);
    let tiles = geo.ho.div_ceil(tr);
    let jobs = geo.n * geo.g;
    if geo.is_pointwise() {
        // SAFETY: chunk ng is one (image, group)'s cg x p input gradient
        // (p = hw), which `gemm_overwrite` writes whole.
        return unsafe {
            par_fill(geo.n * geo.c * hw, cg * hw, |ng, dst| {
                let (n, g) = (ng / geo.g, ng % geo.g);
                let wt = geo.view(w, g * og * k, k, og, 1, k);
                let gm = geo.view(gy, (n * geo.o + g * og) * p, og, p, p, 1);
                gemm_overwrite(dst, cg, p, wt, gm, par_among(jobs, og * k * p));
            })
        };
    }
    let mut gx = vec![T::ZERO; geo.n * geo.c * hw];
    gx.par_chunks_mut(cg * hw)
        .enumerate()
        .for_each(|(ng, dst)| {
            let (n, g) = (ng / geo.g, ng % geo.g);
            let wt = geo.view(w, g * og * k, k, og, 1, k);
            let gbase = (n * geo.o + g * og) * p;
            let mut col = Vec::new();
            for t in 0..tiles {
                let (oy0, oy1) = (t * tr, ((t + 1) * tr).min(geo.ho));
                let pt = (oy1 - oy0) * geo.wo;
                let par = par_among(jobs, og * k * pt);
                col.resize(k * pt, T::ZERO);
                gemm(
                    &mut col,
                    k,
                    pt,
                    wt,
                    geo.view(gy, gbase + oy0 * geo.wo, og, pt, p, 1),
                    false,
                    par,
                );
                col2im(&col, geo, (oy0, oy1), dst, (pt, 0));
            }
        });
    gx
}
