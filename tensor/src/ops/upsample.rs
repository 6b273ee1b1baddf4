//! Nearest and bilinear resizing of NCHW planes to any output size, with
//! PyTorch's source-index rules (`align_corners` true and false).

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::dtype::Float;
use crate::node::Backward;
use crate::ops::elementwise::unwritten;
use crate::{Tensor, with_dtype};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UpsampleMode {
    Nearest,
    Bilinear { align_corners: bool },
}

/// Per output index: (i0, i1, weight of i0, weight of i1).
fn taps(inp: usize, out: usize, mode: UpsampleMode) -> Vec<(usize, usize, f64, f64)> {
    (0..out)
        .map(|o| match mode {
            UpsampleMode::Nearest => {
                let i = ((o as f64 * inp as f64 / out as f64).floor() as usize).min(inp - 1);
                (i, i, 1.0, 0.0)
            }
            UpsampleMode::Bilinear { align_corners } => {
                let src = if align_corners {
                    if out > 1 {
                        o as f64 * (inp - 1) as f64 / (out - 1) as f64
                    } else {
                        0.0
                    }
                } else {
                    ((o as f64 + 0.5) * inp as f64 / out as f64 - 0.5).max(0.0)
                };
                let i0 = (src.floor() as usize).min(inp - 1);
                let i1 = (i0 + 1).min(inp - 1);
                let l1 = src - i0 as f64;
                (i0, i1, 1.0 - l1, l1)
            }
        })
        .collect()
}

impl Tensor {
    /// Resizes the last two dims of an NCHW tensor to `size`.
    pub fn upsample(&self, size: (usize, usize), mode: UpsampleMode) -> Tensor {
        assert_eq!(
            self.rank(),
            4,
            "upsample: input must be NCHW, got {:?}",
            self.shape()
        );
        let s = self.shape();
        let (planes, h, w) = (s[0] * s[1], s[2], s[3]);
        let (ho, wo) = size;
        assert!(
            h > 0 && w > 0 && ho > 0 && wo > 0,
            "upsample: empty input or output ({h}x{w} -> {ho}x{wo})"
        );
        let (ty, tx) = (taps(h, ho, mode), taps(w, wo, mode));
        let storage = with_dtype!(self.dtype(), T, {
            let x = self.contig::<T>();
            let mut out = Vec::new();
            let txt: Vec<(usize, usize, T, T)> = tx
                .iter()
                .map(|&(x0, x1, a, b)| (x0, x1, T::from_f64(a), T::from_f64(b)))
                .collect();
            unwritten(&mut out, planes * ho * wo)
                .par_chunks_mut(ho * wo)
                .enumerate()
                .for_each_init(Vec::new, |rows, (pl, o)| {
                    let xp = &x[pl * h * w..(pl + 1) * h * w];
                    if mode == UpsampleMode::Nearest {
                        nearest_plane(xp, w, &ty, &tx, o);
                    } else {
                        bilinear_plane(xp, w, &ty, &txt, o, rows);
                    }
                });
            // SAFETY: the capacity is planes x ho x wo, and each plane's
            // chunk was written whole (every output row of both loops).
            unsafe { out.set_len(planes * ho * wo) };
            T::wrap(out)
        });
        Tensor::from_result(storage, &[s[0], s[1], ho, wo], &[self], |_| Upsample {
            shape: s.to_vec(),
            mode,
        })
    }
    /// Nearest-neighbour upsampling by an integer factor.
    pub fn upsample_nearest(&self, scale: usize) -> Tensor {
        self.upsample(
            (self.dim(2) * scale, self.dim(3) * scale),
            UpsampleMode::Nearest,
        )
    }
    /// Bilinear resize to `size`.
    pub fn upsample_bilinear(&self, size: (usize, usize), align_corners: bool) -> Tensor {
        self.upsample(size, UpsampleMode::Bilinear { align_corners })
    }
}

/// One plane of nearest resizing: one tap of weight 1, a gather (the
/// weighted form would give NaN next to an infinity); an output row whose
/// source row is the previous one's is a copy of it.
fn nearest_plane<T: Float>(
    xp: &[T],
    w: usize,
    ty: &[(usize, usize, f64, f64)],
    tx: &[(usize, usize, f64, f64)],
    o: &mut [MaybeUninit<T>],
) {
    let wo = tx.len();
    for (oy, &(y0, ..)) in ty.iter().enumerate() {
        let (done, rest) = o.split_at_mut(oy * wo);
        let orow = &mut rest[..wo];
        if oy > 0 && ty[oy - 1].0 == y0 {
            orow.copy_from_slice(&done[(oy - 1) * wo..]);
            continue;
        }
        let src = &xp[y0 * w..(y0 + 1) * w];
        for (d, &(x0, ..)) in orow.iter_mut().zip(tx) {
            d.write(src[x0]);
        }
    }
}

/// One plane of bilinear resizing, `top * wy0 + bot * wy1` with `top` and
/// `bot` the rows' horizontal interpolations: each input row's is made
/// once (`rows`: input rows x wo, made when first needed) rather
/// than once per output row, and the vertical step runs along whole rows.
/// The same operations in the same order as per output value, so the
/// same bits.
fn bilinear_plane<T: Float>(
    xp: &[T],
    w: usize,
    ty: &[(usize, usize, f64, f64)],
    tx: &[(usize, usize, T, T)],
    o: &mut [MaybeUninit<T>],
    rows: &mut Vec<T>,
) {
    let (h, wo) = (xp.len() / w, tx.len());
    // reused across planes: a row is read only after this plane made it
    if rows.len() < h * wo {
        rows.resize(h * wo, T::ZERO);
    }
    // the last input row made: sources never decrease along the output
    // rows, and y0 <= y1 <= y0 + 1, so a row not past it is made already
    let mut made = None;
    for (orow, &(y0, y1, wy0, wy1)) in o.chunks_exact_mut(wo).zip(ty) {
        for r in [y0, y1] {
            if made.is_some_and(|m| r <= m) {
                continue;
            }
            let src = &xp[r * w..(r + 1) * w];
            for (d, &(x0, x1, wx0, wx1)) in rows[r * wo..(r + 1) * wo].iter_mut().zip(tx) {
                *d = src[x0] * wx0 + src[x1] * wx1;
            }
            made = Some(r);
        }
        let (wy0, wy1) = (T::from_f64(wy0), T::from_f64(wy1));
        let (top, bot) = (&rows[y0 * wo..(y0 + 1) * wo], &rows[y1 * wo..(y1 + 1) * wo]);
        for ((d, &t), &b) in orow.iter_mut().zip(top).zip(bot) {
            d.write(t * wy0 + b * wy1);
        }
    }
}

/// Gradient rule: the input's NCHW shape and the mode.
struct Upsample {
    shape: Vec<usize>,
    mode: UpsampleMode,
}
impl Backward for Upsample {
    fn backward(&self, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(upsample_backward(&self.shape, self.mode, g))]
    }
}

fn upsample_backward(s: &[usize], mode: UpsampleMode, g: &Tensor) -> Tensor {
    let (planes, h, w) = (s[0] * s[1], s[2], s[3]);
    let (ho, wo) = (g.dim(2), g.dim(3));
    let (ty, tx) = (taps(h, ho, mode), taps(w, wo, mode));
    let storage = with_dtype!(g.dtype(), T, {
        let gs = g.contig::<T>();
        let mut gx = vec![T::ZERO; planes * h * w];
        gx.par_chunks_mut(h * w).enumerate().for_each(|(pl, d)| {
            let gp = &gs[pl * ho * wo..(pl + 1) * ho * wo];
            if mode == UpsampleMode::Nearest {
                for (grow, &(y0, ..)) in gp.chunks_exact(wo).zip(&ty) {
                    let dst = &mut d[y0 * w..(y0 + 1) * w];
                    for (&v, &(x0, ..)) in grow.iter().zip(&tx) {
                        dst[x0] += v;
                    }
                }
                return;
            }
            for (oy, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
                let (wy0, wy1) = (T::from_f64(wy0), T::from_f64(wy1));
                for (ox, &(x0, x1, wx0, wx1)) in tx.iter().enumerate() {
                    let (wx0, wx1) = (T::from_f64(wx0), T::from_f64(wx1));
                    let v = gp[oy * wo + ox];
                    d[y0 * w + x0] += v * wy0 * wx0;
                    d[y0 * w + x1] += v * wy0 * wx1;
                    d[y1 * w + x0] += v * wy1 * wx0;
                    d[y1 * w + x1] += v * wy1 * wx1;
                }
            }
        });
        T::wrap(gx)
    });
    Tensor::new_contig(storage, s)
}
