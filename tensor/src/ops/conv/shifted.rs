//! Stride-1 convolutions without im2col: on a zero-padded input whose rows
//! keep their padded width `wp`, the input of kernel tap (ky, kx) for all
//! output positions is the same buffer shifted by `ky*dh*wp + kx*dw`. With
//! our packed kernel the forward and the weight gradient are one product
//! per image whose operand rows (columns) are those shifted views; with
//! faer, one accumulating GEMM per tap over a strided view. No column
//! matrix either way. Outputs are computed on the padded-width grid
//! (`wp - wo` spare columns per row) and compacted.

use faer::Par;
use rayon::prelude::*;

use super::Geom;
use crate::dtype::Float;
use crate::ops::elementwise::par_fill;
use crate::ops::matmul::{
    Gather, MatView, gathered_available, gemm, gemm_gathered, gemm_ld, par_among,
};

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
    /// Where tap (ci, ky, kx) reads in a padded (cg x plane) input, in the
    /// weights' (ci, ky, kx) order.
    fn tap_offsets(&self, geo: &Geom) -> Vec<usize> {
        let mut v = Vec::with_capacity(geo.k());
        for ci in 0..geo.cg {
            for ky in 0..geo.kh {
                for kx in 0..geo.kw {
                    v.push(ci * self.plane + self.shift(geo, ky, kx));
                }
            }
        }
        v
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

/// Weight of tap (ky, kx) of group `g` as an (og x cg) view.
fn w_tap<'a, T: Float>(w: &'a [T], geo: &Geom, g: usize, ky: usize, kx: usize) -> MatView<'a, T> {
    let k = geo.k();
    let kk = geo.kh * geo.kw;
    geo.view(w, g * geo.og * k + ky * geo.kw + kx, geo.og, geo.cg, k, kk)
}

fn mode(geo: &Geom, work: usize) -> (bool, Par) {
    let seq = geo.n * geo.g >= 2 * rayon::current_num_threads();
    (seq, par_among(geo.n * geo.g, work))
}

/// Grid columns per tile: the tile's output (og x TILE) stays in cache
/// while all kh*kw taps accumulate into it.
pub(crate) const TILE: usize = 2048;

/// The forward as one product per (image, group) with K = cg*kh*kw: the
/// B rows of tap (ci, ky, kx) are the padded input shifted by that tap,
/// gathered by our packed kernel while it packs (no im2col, one pass over
/// the output instead of one per tap, the weights packed once). Where that
/// kernel does not run, the per-tap products of `forward`.
fn forward_gathered<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let gr = Grid::new(geo);
    let (hw, plane_o, k) = (geo.h * geo.w, geo.ho * geo.wo, geo.k());
    let rows_at = gr.tap_offsets(geo);
    let jobs = geo.n * geo.g;
    // SAFETY: chunk ng is one (image, group)'s og x plane_o output; the
    // compaction below writes each of its rows whole.
    unsafe {
        par_fill(geo.n * geo.o * plane_o, geo.og * plane_o, |ng, dst| {
            let (n, g) = (ng / geo.g, ng % geo.g);
            let xg = &x[(n * geo.c + g * geo.cg) * hw..(n * geo.c + (g + 1) * geo.cg) * hw];
            let xp = pad(&gr, xg, geo.cg, geo);
            let wm = geo
                .view(w, g * geo.og * k, geo.og, k, k, 1)
                .weight(geo.weight);
            let mut acc = vec![T::ZERO; geo.og * gr.pg];
            let par = par_among(jobs, geo.og * k * gr.pg);
            let b = Gather::Rows {
                at: &rows_at,
                cols: gr.pg,
            };
            gemm_gathered(&mut acc, gr.pg, wm, (&xp, 0, b), false, par);
            // compact the grid (drop the spare columns of every row)
            for (oc, row) in dst.chunks_exact_mut(plane_o).enumerate() {
                for (oy, r) in row.chunks_exact_mut(geo.wo).enumerate() {
                    let s = oc * gr.pg + oy * gr.wp;
                    for (d, &v) in r.iter_mut().zip(&acc[s..s + geo.wo]) {
                        d.write(v);
                    }
                }
            }
        })
    }
}

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    if gathered_available::<T>() {
        return forward_gathered(x, w, geo);
    }
    let gr = Grid::new(geo);
    let (hw, plane_o) = (geo.h * geo.w, geo.ho * geo.wo);
    let tiles = gr.pg.div_ceil(TILE);
    let mut out = vec![T::ZERO; geo.n * geo.o * plane_o];
    // the padded input of every (image, group), then (job, tile) pairs in parallel
    let padded: Vec<Vec<T>> = (0..geo.n * geo.g)
        .into_par_iter()
        .map(|ng| {
            let (n, g) = (ng / geo.g, ng % geo.g);
            pad(
                &gr,
                &x[(n * geo.c + g * geo.cg) * hw..(n * geo.c + (g + 1) * geo.cg) * hw],
                geo.cg,
                geo,
            )
        })
        .collect();
    let results: Vec<Vec<T>> = (0..geo.n * geo.g * tiles)
        .into_par_iter()
        .map(|j| {
            let (ng, t) = (j / tiles, j % tiles);
            let g = ng % geo.g;
            let (p0, p1) = (t * TILE, ((t + 1) * TILE).min(gr.pg));
            let tl = p1 - p0;
            let mut acc = vec![T::ZERO; geo.og * tl];
            for ky in 0..geo.kh {
                for kx in 0..geo.kw {
                    let xs = geo.view(
                        &padded[ng],
                        gr.shift(geo, ky, kx) + p0,
                        geo.cg,
                        tl,
                        gr.plane,
                        1,
                    );
                    let first = ky == 0 && kx == 0;
                    gemm(
                        &mut acc,
                        geo.og,
                        tl,
                        w_tap(w, geo, g, ky, kx),
                        xs,
                        !first,
                        Par::Seq,
                    );
                }
            }
            acc
        })
        .collect();
    // compact the grid (drop the spare columns of every row)
    out.par_chunks_mut(geo.og * plane_o)
        .enumerate()
        .for_each(|(ng, dst)| {
            for t in 0..tiles {
                let acc = &results[ng * tiles + t];
                let (p0, p1) = (t * TILE, ((t + 1) * TILE).min(gr.pg));
                let tl = p1 - p0;
                for oc in 0..geo.og {
                    for (i, &v) in acc[oc * tl..(oc + 1) * tl].iter().enumerate() {
                        let p = p0 + i;
                        let (oy, ox) = (p / gr.wp, p % gr.wp);
                        if ox < geo.wo {
                            dst[oc * plane_o + oy * geo.wo + ox] = v;
                        }
                    }
                }
            }
        });
    out
}

pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    if let Some((wt, t)) = super::phases::flipped(w, geo) {
        return forward(gy, &wt, &t);
    }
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
        let gm = geo.view(&gyg, 0, geo.og, gr.pg, gr.pg, 1);
        let mut dxp = vec![T::ZERO; geo.cg * gr.plane];
        for ky in 0..geo.kh {
            for kx in 0..geo.kw {
                // scatter: the adjoint of the forward's shifted read
                let at = gr.shift(geo, ky, kx);
                gemm_ld(
                    &mut dxp[at..],
                    gr.plane,
                    w_tap(w, geo, g, ky, kx).t(),
                    gm,
                    true,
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

/// The weight gradient of group g as one product per image, summed over
/// the batch in image order: `gw_g (og x cg*kh*kw) += gy_n (og x grid) *
/// B_n`, column (ci, ky, kx) of B_n the padded input shifted by that tap
/// (gathered by the packed kernel). Where that kernel does not run, the
/// per-tap products of `backward_weight`.
fn backward_weight_gathered<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let gr = Grid::new(geo);
    let (hw, plane_o, k) = (geo.h * geo.w, geo.ho * geo.wo, geo.k());
    let cols_at = gr.tap_offsets(geo);
    let mut gw = vec![T::ZERO; geo.o * k];
    let par = par_among(geo.g, geo.og * k * gr.pg);
    gw.par_chunks_mut(geo.og * k)
        .enumerate()
        .for_each(|(g, dst)| {
            for n in 0..geo.n {
                let xg = &x[(n * geo.c + g * geo.cg) * hw..(n * geo.c + (g + 1) * geo.cg) * hw];
                let xp = pad(&gr, xg, geo.cg, geo);
                let gyg = to_grid(
                    &gr,
                    &gy[(n * geo.o + g * geo.og) * plane_o
                        ..(n * geo.o + (g + 1) * geo.og) * plane_o],
                    geo.og,
                    geo,
                );
                let gm = geo.view(&gyg, 0, geo.og, gr.pg, gr.pg, 1);
                let b = Gather::Cols {
                    at: &cols_at,
                    rows: gr.pg,
                };
                gemm_gathered(dst, k, gm, (&xp, 0, b), n > 0, par);
            }
        });
    gw
}

pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    if gathered_available::<T>() {
        return backward_weight_gathered(gy, x, geo);
    }
    let gr = Grid::new(geo);
    let (hw, plane_o) = (geo.h * geo.w, geo.ho * geo.wo);
    let (k, kk) = (geo.k(), geo.kh * geo.kw);
    let tiles = gr.pg.div_ceil(TILE);
    // every (image, tile) of one group goes to one of `splits` fixed ranges,
    // each summing its own partial: the sum order depends only on the
    // thread count
    let threads = rayon::current_num_threads();
    let items = geo.n * tiles;
    let splits = if geo.g >= threads {
        1
    } else {
        threads.min(items).max(1)
    };
    let per = items.div_ceil(splits);
    let inputs: Vec<(Vec<T>, Vec<T>)> = (0..geo.n * geo.g)
        .into_par_iter()
        .map(|ng| {
            let (n, g) = (ng / geo.g, ng % geo.g);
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
            (xp, gyg)
        })
        .collect();
    let partials: Vec<Vec<T>> = (0..geo.g * splits)
        .into_par_iter()
        .map(|j| {
            let (g, sp) = (j / splits, j % splits);
            // per tap (og x cg)
            let mut taps = vec![T::ZERO; kk * geo.og * geo.cg];
            for it in sp * per..((sp + 1) * per).min(items) {
                let (n, t) = (it / tiles, it % tiles);
                let (xp, gyg) = &inputs[n * geo.g + g];
                let (p0, p1) = (t * TILE, ((t + 1) * TILE).min(gr.pg));
                let gm = geo.view(gyg, p0, geo.og, p1 - p0, gr.pg, 1);
                for ky in 0..geo.kh {
                    for kx in 0..geo.kw {
                        let tp = ky * geo.kw + kx;
                        let xt =
                            geo.view(xp, gr.shift(geo, ky, kx) + p0, p1 - p0, geo.cg, 1, gr.plane);
                        let d = &mut taps[tp * geo.og * geo.cg..(tp + 1) * geo.og * geo.cg];
                        gemm(d, geo.og, geo.cg, gm, xt, true, Par::Seq);
                    }
                }
            }
            taps
        })
        .collect();
    let mut gw = vec![T::ZERO; geo.o * k];
    gw.par_chunks_mut(geo.og * k)
        .enumerate()
        .for_each(|(g, dst)| {
            for sp in 0..splits {
                let taps = &partials[g * splits + sp];
                for oc in 0..geo.og {
                    for ci in 0..geo.cg {
                        for t in 0..kk {
                            dst[oc * k + ci * kk + t] += taps[(t * geo.og + oc) * geo.cg + ci];
                        }
                    }
                }
            }
        });
    gw
}
