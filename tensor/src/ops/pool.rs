//! max_pool2d, avg_pool2d and adaptive_avg_pool2d over NCHW planes,
//! PyTorch's window and output-size rules (ceil_mode included).

use rayon::prelude::*;

use crate::dtype::Float;
use crate::node::Backward;
use crate::ops::reduce::sum_f64;
use crate::{Tensor, with_dtype};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pool2dParams {
    pub kernel: (usize, usize),
    pub stride: (usize, usize),
    pub padding: (usize, usize),
    pub dilation: (usize, usize),
    pub ceil_mode: bool,
}

impl Pool2dParams {
    /// Square kernel/stride/padding, dilation 1.
    pub fn new(kernel: usize, stride: usize, padding: usize, ceil_mode: bool) -> Self {
        Pool2dParams {
            kernel: (kernel, kernel),
            stride: (stride, stride),
            padding: (padding, padding),
            dilation: (1, 1),
            ceil_mode,
        }
    }
}

/// PyTorch's `pooling_output_shape`.
pub fn pool_out_size(len: usize, k: usize, s: usize, p: usize, d: usize, ceil: bool) -> usize {
    let num =
        (len + 2 * p) as isize - (d * (k - 1)) as isize - 1 + if ceil { s as isize - 1 } else { 0 };
    assert!(
        num >= 0,
        "pool: kernel {k} (dilation {d}) larger than padded input {len} (padding {p})"
    );
    let mut o = num as usize / s + 1;
    if ceil && (o - 1) * s >= len + p {
        o -= 1;
    }
    o
}

fn plane_dims(x: &Tensor, what: &str) -> (usize, usize, usize) {
    assert_eq!(
        x.rank(),
        4,
        "{what}: input must be NCHW, got {:?}",
        x.shape()
    );
    let s = x.shape();
    (s[0] * s[1], s[2], s[3])
}

fn check(p: &Pool2dParams, what: &str) {
    assert!(
        p.stride.0 > 0 && p.stride.1 > 0 && p.kernel.0 > 0 && p.kernel.1 > 0,
        "{what}: kernel and stride must be positive"
    );
    assert!(
        p.padding.0 * 2 <= p.kernel.0 && p.padding.1 * 2 <= p.kernel.1,
        "{what}: padding {:?} must be at most half the kernel {:?}",
        p.padding,
        p.kernel
    );
}

impl Tensor {
    /// `F.max_pool2d(x, kernel, stride, padding, dilation, ceil_mode)`.
    pub fn max_pool2d(&self, p: Pool2dParams) -> Tensor {
        check(&p, "max_pool2d");
        let (planes, h, w) = plane_dims(self, "max_pool2d");
        let ho = pool_out_size(
            h,
            p.kernel.0,
            p.stride.0,
            p.padding.0,
            p.dilation.0,
            p.ceil_mode,
        );
        let wo = pool_out_size(
            w,
            p.kernel.1,
            p.stride.1,
            p.padding.1,
            p.dilation.1,
            p.ceil_mode,
        );
        // offset of the window's first tap when the whole window lies inside
        // the input
        let inside = |o: usize, s: usize, pad: usize, k: usize, d: usize, len: usize| {
            let first = (o * s).checked_sub(pad)?;
            (first + (k - 1) * d < len).then_some(first)
        };
        let interior = |oy: usize, ox: usize| {
            let y = inside(oy, p.stride.0, p.padding.0, p.kernel.0, p.dilation.0, h)?;
            let x = inside(ox, p.stride.1, p.padding.1, p.kernel.1, p.dilation.1, w)?;
            Some(y * w + x)
        };
        if !(crate::grad_enabled() && self.requires_grad()) {
            // nothing recorded: no indices to keep
            let storage = with_dtype!(self.dtype(), T, {
                let x = self.contig::<T>();
                let mut out = vec![T::ZERO; planes * ho * wo];
                out.par_chunks_mut(ho * wo)
                    .enumerate()
                    .for_each_init(Vec::new, |rows, (pl, o)| {
                        let xp = &x[pl * h * w..(pl + 1) * h * w];
                        max_plane(xp, (h, w, wo), &p, o, rows);
                    });
                T::wrap(out)
            });
            return Tensor::new_contig(storage, &[self.dim(0), self.dim(1), ho, wo]);
        }
        let (storage, idx) = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            let mut out = vec![T::ZERO; planes * ho * wo];
            let mut idx = vec![0u32; planes * ho * wo];
            out.par_chunks_mut(ho * wo)
                .zip(idx.par_chunks_mut(ho * wo))
                .enumerate()
                .for_each(|(pl, (o, ix))| {
                    let xp = &x[pl * h * w..(pl + 1) * h * w];
                    for oy in 0..ho {
                        for ox in 0..wo {
                            if let Some(base) = interior(oy, ox) {
                                // the whole window inside the input: no bounds
                                // checks, the same order and comparisons
                                let (mut best, mut bi) = (xp[base], base);
                                for ky in 0..p.kernel.0 {
                                    let row = base + ky * p.dilation.0 * w;
                                    for kx in 0..p.kernel.1 {
                                        let j = row + kx * p.dilation.1;
                                        let v = xp[j];
                                        if v > best || (v.is_nan() && !best.is_nan()) {
                                            best = v;
                                            bi = j;
                                        }
                                    }
                                }
                                o[oy * wo + ox] = best;
                                ix[oy * wo + ox] = bi as u32;
                                continue;
                            }
                            let (mut best, mut bi) = (T::NEG_INFINITY, u32::MAX);
                            for ky in 0..p.kernel.0 {
                                let iy = (oy * p.stride.0 + ky * p.dilation.0) as isize
                                    - p.padding.0 as isize;
                                if iy < 0 || iy >= h as isize {
                                    continue;
                                }
                                for kx in 0..p.kernel.1 {
                                    let ixx = (ox * p.stride.1 + kx * p.dilation.1) as isize
                                        - p.padding.1 as isize;
                                    if ixx < 0 || ixx >= w as isize {
                                        continue;
                                    }
                                    let j = iy as usize * w + ixx as usize;
                                    let v = xp[j];
                                    if bi == u32::MAX || v > best || (v.is_nan() && !best.is_nan())
                                    {
                                        best = v;
                                        bi = j as u32;
                                    }
                                }
                            }
                            o[oy * wo + ox] = best;
                            ix[oy * wo + ox] = bi;
                        }
                    }
                });
            (T::wrap(out), idx)
        });
        let shape = [self.dim(0), self.dim(1), ho, wo];
        Tensor::from_result(storage, &shape, &[self], |_| MaxPool2d {
            shape: self.shape().to_vec(),
            idx,
        })
    }

    /// `F.avg_pool2d(x, kernel, stride, padding, ceil_mode, count_include_pad)`.
    pub fn avg_pool2d(&self, p: Pool2dParams, count_include_pad: bool) -> Tensor {
        check(&p, "avg_pool2d");
        assert_eq!(p.dilation, (1, 1), "avg_pool2d has no dilation");
        let (planes, h, w) = plane_dims(self, "avg_pool2d");
        let ho = pool_out_size(h, p.kernel.0, p.stride.0, p.padding.0, 1, p.ceil_mode);
        let wo = pool_out_size(w, p.kernel.1, p.stride.1, p.padding.1, 1, p.ceil_mode);
        let storage = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            let mut out = vec![T::ZERO; planes * ho * wo];
            out.par_chunks_mut(ho * wo).enumerate().for_each(|(pl, o)| {
                let xp = &x[pl * h * w..(pl + 1) * h * w];
                for oy in 0..ho {
                    for ox in 0..wo {
                        let win = avg_window(oy, ox, h, w, &p, count_include_pad);
                        let mut s = T::ZERO;
                        for iy in win.y0..win.y1 {
                            for ix in win.x0..win.x1 {
                                s += xp[iy * w + ix];
                            }
                        }
                        o[oy * wo + ox] = if win.div == 0 {
                            T::ZERO
                        } else {
                            s / T::from_usize(win.div)
                        };
                    }
                }
            });
            T::wrap(out)
        });
        let shape = [self.dim(0), self.dim(1), ho, wo];
        Tensor::from_result(storage, &shape, &[self], |_| AvgPool2d {
            shape: self.shape().to_vec(),
            p,
            count_include_pad,
        })
    }

    /// `F.adaptive_avg_pool2d(x, (oh, ow))`.
    pub fn adaptive_avg_pool2d(&self, out: (usize, usize)) -> Tensor {
        let (planes, h, w) = plane_dims(self, "adaptive_avg_pool2d");
        let (ho, wo) = out;
        assert!(
            ho > 0 && wo > 0,
            "adaptive_avg_pool2d: output size must be positive"
        );
        let storage = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            let mut o = vec![T::ZERO; planes * ho * wo];
            o.par_chunks_mut(ho * wo).enumerate().for_each(|(pl, o)| {
                let xp = &x[pl * h * w..(pl + 1) * h * w];
                for oy in 0..ho {
                    let (y0, y1) = adaptive_range(oy, h, ho);
                    for ox in 0..wo {
                        let (x0, x1) = adaptive_range(ox, w, wo);
                        let s: f64 = if x0 == 0 && x1 == w {
                            // whole rows (the SE squeeze: the whole plane) in one run
                            sum_f64(&xp[y0 * w..y1 * w])
                        } else {
                            (y0..y1)
                                .map(|iy| sum_f64(&xp[iy * w + x0..iy * w + x1]))
                                .sum()
                        };
                        o[oy * wo + ox] = T::from_f64(s / ((y1 - y0) * (x1 - x0)) as f64);
                    }
                }
            });
            T::wrap(o)
        });
        let shape = [self.dim(0), self.dim(1), ho, wo];
        Tensor::from_result(storage, &shape, &[self], |_| {
            AdaptiveAvgPool2d(self.shape().to_vec())
        })
    }
}

struct Window {
    y0: usize,
    y1: usize,
    x0: usize,
    x1: usize,
    div: usize,
}

/// PyTorch's avg_pool2d window: the divisor counts padding (not the part of
/// a ceil_mode window past the padding) when `count_include_pad`.
fn avg_window(
    oy: usize,
    ox: usize,
    h: usize,
    w: usize,
    p: &Pool2dParams,
    count_include_pad: bool,
) -> Window {
    let hs = (oy * p.stride.0) as isize - p.padding.0 as isize;
    let ws = (ox * p.stride.1) as isize - p.padding.1 as isize;
    let he = (hs + p.kernel.0 as isize).min((h + p.padding.0) as isize);
    let we = (ws + p.kernel.1 as isize).min((w + p.padding.1) as isize);
    let pool = ((he - hs) * (we - ws)) as usize;
    let (y0, x0) = (hs.max(0) as usize, ws.max(0) as usize);
    let (y1, x1) = (
        he.min(h as isize).max(0) as usize,
        we.min(w as isize).max(0) as usize,
    );
    let (y1, x1) = (y1.max(y0), x1.max(x0));
    let div = if count_include_pad {
        pool
    } else {
        (y1 - y0) * (x1 - x0)
    };
    Window {
        y0,
        y1,
        x0,
        x1,
        div,
    }
}

/// PyTorch's adaptive pooling bin: `[floor(i*n/o), ceil((i+1)*n/o))`.
pub(crate) fn adaptive_range(i: usize, n: usize, o: usize) -> (usize, usize) {
    (i * n / o, ((i + 1) * n).div_ceil(o))
}

// ---- gradient rules (the input's NCHW shape, and what the window needs) ----

/// The flat in-plane index of each output's maximum (`u32::MAX`: none).
struct MaxPool2d {
    shape: Vec<usize>,
    idx: Vec<u32>,
}
impl Backward for MaxPool2d {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(max_pool2d_backward(&self.shape, &self.idx, g))]
    }
}

struct AvgPool2d {
    shape: Vec<usize>,
    p: Pool2dParams,
    count_include_pad: bool,
}
impl Backward for AvgPool2d {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        let gx = avg_pool2d_backward(&self.shape, &self.p, self.count_include_pad, g);
        vec![Some(gx)]
    }
}

struct AdaptiveAvgPool2d(Vec<usize>);
impl Backward for AdaptiveAvgPool2d {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(adaptive_avg_pool2d_backward(&self.0, g))]
    }
}

/// (planes, h, w) of an NCHW shape.
fn planes_of(shape: &[usize]) -> (usize, usize, usize) {
    (shape[0] * shape[1], shape[2], shape[3])
}

/// `b` where it is larger or NaN, else `a`: the maximum of the indexed
/// scan (a NaN, once met, stays).
#[inline(always)]
fn max_nan<T: Float>(a: T, b: T) -> T {
    if b > a || b.is_nan() { b } else { a }
}

/// One plane's max pool without indices (`o` is ho x wo, wo > 0): per output row,
/// the window's input rows first, a running maximum over whole rows (which
/// vectorises), then its columns along that row. The same values as the
/// indexed scan, but for which of two equal zeros is kept.
fn max_plane<T: Float>(
    xp: &[T],
    (h, w, wo): (usize, usize, usize),
    p: &Pool2dParams,
    o: &mut [T],
    rows: &mut Vec<T>,
) {
    let ((ky, kx), (sy, sx), (py, px), (dy, dx)) = (p.kernel, p.stride, p.padding, p.dilation);
    for (oy, orow) in o.chunks_exact_mut(wo).enumerate() {
        rows.clear();
        rows.resize(w, T::NEG_INFINITY);
        for t in 0..ky {
            let Some(iy) = (oy * sy + t * dy).checked_sub(py).filter(|&iy| iy < h) else {
                continue;
            };
            for (r, &v) in rows.iter_mut().zip(&xp[iy * w..(iy + 1) * w]) {
                *r = max_nan(*r, v);
            }
        }
        for (ox, d) in orow.iter_mut().enumerate() {
            let mut best = T::NEG_INFINITY;
            for t in 0..kx {
                if let Some(ix) = (ox * sx + t * dx).checked_sub(px).filter(|&ix| ix < w) {
                    best = max_nan(best, rows[ix]);
                }
            }
            *d = best;
        }
    }
}

fn max_pool2d_backward(shape: &[usize], idx: &[u32], g: &Tensor) -> Tensor {
    let (planes, h, w) = planes_of(shape);
    let po = g.dim(2) * g.dim(3);
    let storage = with_dtype!(g.dtype(), T, {
        let gs = g.contig::<T>();
        let mut gx = vec![T::ZERO; planes * h * w];
        gx.par_chunks_mut(h * w).enumerate().for_each(|(pl, d)| {
            for (&i, &v) in idx[pl * po..(pl + 1) * po]
                .iter()
                .zip(&gs[pl * po..(pl + 1) * po])
            {
                if i != u32::MAX {
                    d[i as usize] += v;
                }
            }
        });
        T::wrap(gx)
    });
    Tensor::new_contig(storage, shape)
}

fn avg_pool2d_backward(
    shape: &[usize],
    p: &Pool2dParams,
    count_include_pad: bool,
    g: &Tensor,
) -> Tensor {
    let (planes, h, w) = planes_of(shape);
    let (ho, wo) = (g.dim(2), g.dim(3));
    let storage = with_dtype!(g.dtype(), T, {
        let gs = g.contig::<T>();
        let mut gx = vec![T::ZERO; planes * h * w];
        gx.par_chunks_mut(h * w).enumerate().for_each(|(pl, d)| {
            for oy in 0..ho {
                for ox in 0..wo {
                    let win = avg_window(oy, ox, h, w, p, count_include_pad);
                    if win.div == 0 {
                        continue;
                    }
                    let v = gs[pl * ho * wo + oy * wo + ox] / T::from_usize(win.div);
                    for iy in win.y0..win.y1 {
                        for ix in win.x0..win.x1 {
                            d[iy * w + ix] += v;
                        }
                    }
                }
            }
        });
        T::wrap(gx)
    });
    Tensor::new_contig(storage, shape)
}

fn adaptive_avg_pool2d_backward(shape: &[usize], g: &Tensor) -> Tensor {
    let (planes, h, w) = planes_of(shape);
    let (ho, wo) = (g.dim(2), g.dim(3));
    let storage = with_dtype!(g.dtype(), T, {
        let gs = g.contig::<T>();
        let mut gx = vec![T::ZERO; planes * h * w];
        gx.par_chunks_mut(h * w).enumerate().for_each(|(pl, d)| {
            for oy in 0..ho {
                let (y0, y1) = adaptive_range(oy, h, ho);
                for ox in 0..wo {
                    let (x0, x1) = adaptive_range(ox, w, wo);
                    let v = gs[pl * ho * wo + oy * wo + ox] / T::from_usize((y1 - y0) * (x1 - x0));
                    for iy in y0..y1 {
                        for ix in x0..x1 {
                            d[iy * w + ix] += v;
                        }
                    }
                }
            }
        });
        T::wrap(gx)
    });
    Tensor::new_contig(storage, shape)
}
