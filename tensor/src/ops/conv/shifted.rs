//! Stride-1 convolutions without im2col: on a zero-padded input whose rows
//! keep their padded width `wp`, the input of kernel tap (ky, kx) for all
//! output positions is the same buffer shifted by `ky*dh*wp + kx*dw`. The
//! convolution is then one accumulating GEMM per tap over a strided view —
//! no column matrix, full-size GEMMs. Outputs are computed on the
//! padded-width grid (`wp - wo` spare columns per row) and compacted.

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::Geom;
use crate::dtype::Float;
use crate::ops::matmul::{mat_ref, par_for};

/// Padded row width, channel stride (padded rows + 1 spare row, so every
/// shifted view stays inside its channel), grid outputs per channel.
struct Grid {
    wp: usize,
    plane: usize,
    pg: usize,
}

impl Grid {
    fn new(geo: &Geom) -> Grid {
        let wp = geo.w + 2 * geo.p.padding.1;
        let hp = geo.h + 2 * geo.p.padding.0;
        Grid {
            wp,
            plane: (hp + 1) * wp,
            pg: geo.ho * wp,
        }
    }
    fn shift(&self, geo: &Geom, ky: usize, kx: usize) -> usize {
        ky * geo.p.dilation.0 * self.wp + kx * geo.p.dilation.1
    }
}

/// `x` (c x h x w) into a zero-padded (c x plane) buffer.
fn pad<T: Float>(g: &Grid, x: &[T], c: usize, geo: &Geom) -> Vec<T> {
    let mut buf = vec![T::ZERO; c * g.plane];
    let (ph, pw) = geo.p.padding;
    for ci in 0..c {
        for iy in 0..geo.h {
            let d = ci * g.plane + (iy + ph) * g.wp + pw;
            buf[d..d + geo.w]
                .copy_from_slice(&x[(ci * geo.h + iy) * geo.w..(ci * geo.h + iy + 1) * geo.w]);
        }
    }
    buf
}

/// Output-shaped `y` (c x ho x wo) onto the grid (c x pg), spare columns 0.
fn to_grid<T: Float>(g: &Grid, y: &[T], c: usize, geo: &Geom) -> Vec<T> {
    let mut buf = vec![T::ZERO; c * g.pg];
    for ci in 0..c {
        for oy in 0..geo.ho {
            let d = ci * g.pg + oy * g.wp;
            buf[d..d + geo.wo]
                .copy_from_slice(&y[(ci * geo.ho + oy) * geo.wo..(ci * geo.ho + oy + 1) * geo.wo]);
        }
    }
    buf
}

/// A `rows x cols` row-major view with row stride `ld` starting at `off`.
fn mat_mut<T: Float>(
    buf: &mut [T],
    off: usize,
    rows: usize,
    cols: usize,
    ld: usize,
) -> MatMut<'_, T> {
    let len = if rows == 0 { 0 } else { (rows - 1) * ld + cols };
    MatMut::from_column_major_slice_with_stride_mut(&mut buf[off..off + len], cols, rows, ld)
        .transpose_mut()
}

/// Weight of tap (ky, kx) of group `g` as an (og x cg) view.
fn w_tap<'a, T: Float>(w: &'a [T], geo: &Geom, g: usize, ky: usize, kx: usize) -> MatRef<'a, T> {
    let k = geo.k();
    let kk = geo.kh * geo.kw;
    mat_ref(w, g * geo.og * k + ky * geo.kw + kx, geo.og, geo.cg, k, kk)
}

fn mode(geo: &Geom, work: usize) -> (bool, Par) {
    let seq = geo.n * geo.g >= 2 * rayon::current_num_threads();
    (seq, if seq { Par::Seq } else { par_for(work) })
}

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let gr = Grid::new(geo);
    let (hw, plane_o) = (geo.h * geo.w, geo.ho * geo.wo);
    let (seq, par) = mode(geo, geo.og * geo.cg * gr.pg);
    let job = |ng: usize, dst: &mut [T]| {
        let (n, g) = (ng / geo.g, ng % geo.g);
        let xp = pad(
            &gr,
            &x[(n * geo.c + g * geo.cg) * hw..(n * geo.c + (g + 1) * geo.cg) * hw],
            geo.cg,
            geo,
        );
        let mut acc = vec![T::ZERO; geo.og * gr.pg];
        let mut first = true;
        for ky in 0..geo.kh {
            for kx in 0..geo.kw {
                let xs = mat_ref(&xp, gr.shift(geo, ky, kx), geo.cg, gr.pg, gr.plane, 1);
                let d = mat_mut(&mut acc, 0, geo.og, gr.pg, gr.pg);
                let a = if first { Accum::Replace } else { Accum::Add };
                faer::linalg::matmul::matmul(d, a, w_tap(w, geo, g, ky, kx), xs, T::ONE, par);
                first = false;
            }
        }
        for oc in 0..geo.og {
            for oy in 0..geo.ho {
                let s = oc * gr.pg + oy * gr.wp;
                dst[oc * plane_o + oy * geo.wo..oc * plane_o + (oy + 1) * geo.wo]
                    .copy_from_slice(&acc[s..s + geo.wo]);
            }
        }
    };
    let mut out = vec![T::ZERO; geo.n * geo.o * plane_o];
    if seq {
        out.par_chunks_mut(geo.og * plane_o)
            .enumerate()
            .for_each(|(ng, d)| job(ng, d));
    } else {
        out.chunks_mut(geo.og * plane_o)
            .enumerate()
            .for_each(|(ng, d)| job(ng, d));
    }
    out
}

pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let gr = Grid::new(geo);
    let (hw, plane_o) = (geo.h * geo.w, geo.ho * geo.wo);
    let (ph, pw) = geo.p.padding;
    let (seq, par) = mode(geo, geo.og * geo.cg * gr.pg);
    let job = |ng: usize, dst: &mut [T]| {
        let (n, g) = (ng / geo.g, ng % geo.g);
        let gyg = to_grid(
            &gr,
            &gy[(n * geo.o + g * geo.og) * plane_o..(n * geo.o + (g + 1) * geo.og) * plane_o],
            geo.og,
            geo,
        );
        let gm = mat_ref(&gyg, 0, geo.og, gr.pg, gr.pg, 1);
        let mut dxp = vec![T::ZERO; geo.cg * gr.plane];
        for ky in 0..geo.kh {
            for kx in 0..geo.kw {
                // scatter: the adjoint of the forward's shifted read
                let d = mat_mut(&mut dxp, gr.shift(geo, ky, kx), geo.cg, gr.pg, gr.plane);
                faer::linalg::matmul::matmul(
                    d,
                    Accum::Add,
                    w_tap(w, geo, g, ky, kx).transpose(),
                    gm,
                    T::ONE,
                    par,
                );
            }
        }
        for ci in 0..geo.cg {
            for iy in 0..geo.h {
                let s = ci * gr.plane + (iy + ph) * gr.wp + pw;
                dst[(ci * geo.h + iy) * geo.w..(ci * geo.h + iy + 1) * geo.w]
                    .copy_from_slice(&dxp[s..s + geo.w]);
            }
        }
    };
    let mut gx = vec![T::ZERO; geo.n * geo.c * hw];
    if seq {
        gx.par_chunks_mut(geo.cg * hw)
            .enumerate()
            .for_each(|(ng, d)| job(ng, d));
    } else {
        gx.chunks_mut(geo.cg * hw)
            .enumerate()
            .for_each(|(ng, d)| job(ng, d));
    }
    gx
}

pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let gr = Grid::new(geo);
    let (hw, plane_o) = (geo.h * geo.w, geo.ho * geo.wo);
    let (k, kk) = (geo.k(), geo.kh * geo.kw);
    let seq = geo.g >= 2 * rayon::current_num_threads();
    let par = if seq {
        Par::Seq
    } else {
        par_for(geo.og * geo.cg * gr.pg)
    };
    let job = |g: usize, dst: &mut [T]| {
        // per tap (og x cg), summed over the batch in order
        let mut taps = vec![T::ZERO; kk * geo.og * geo.cg];
        for n in 0..geo.n {
            let xp = pad(
                &gr,
                &x[(n * geo.c + g * geo.cg) * hw..(n * geo.c + (g + 1) * geo.cg) * hw],
                geo.cg,
                geo,
            );
            let gyg = to_grid(
                &gr,
                &gy[(n * geo.o + g * geo.og) * plane_o..(n * geo.o + (g + 1) * geo.og) * plane_o],
                geo.og,
                geo,
            );
            let gm = mat_ref(&gyg, 0, geo.og, gr.pg, gr.pg, 1);
            for ky in 0..geo.kh {
                for kx in 0..geo.kw {
                    let t = ky * geo.kw + kx;
                    let xt = mat_ref(&xp, gr.shift(geo, ky, kx), gr.pg, geo.cg, 1, gr.plane);
                    let d = mat_mut(&mut taps, t * geo.og * geo.cg, geo.og, geo.cg, geo.cg);
                    faer::linalg::matmul::matmul(d, Accum::Add, gm, xt, T::ONE, par);
                }
            }
        }
        for oc in 0..geo.og {
            for ci in 0..geo.cg {
                for t in 0..kk {
                    dst[oc * k + ci * kk + t] = taps[(t * geo.og + oc) * geo.cg + ci];
                }
            }
        }
    };
    let mut gw = vec![T::ZERO; geo.o * k];
    if seq {
        gw.par_chunks_mut(geo.og * k)
            .enumerate()
            .for_each(|(g, d)| job(g, d));
    } else {
        gw.chunks_mut(geo.og * k)
            .enumerate()
            .for_each(|(g, d)| job(g, d));
    }
    gw
}
