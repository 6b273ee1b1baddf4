//! The input gradient of a convolution as stride-1 convolutions of the
//! output gradient, one per stride phase of the input, so that a kernel
//! computes it with its forward (which gathers) instead of scattering every
//! tap into overlapping ranges of the input gradient.
//!
//! Along one axis (stride s, padding p, dilation d, k taps): input row
//! `iy = s*a + r` receives from the kernel rows `ky` with `ky*d ≡ r + p
//! (mod s)`, which are `k0, k0 + step, ...` (`step = s / gcd(s, d)`), tap `t`
//! reading output row `a + c - t*d'` (`c = (r + p - k0*d) / s`, `d' = d /
//! gcd(s, d)`). So phase `r` is the correlation of the output gradient with
//! those taps reversed, at stride 1 and dilation `d'`: channels swapped,
//! padded on both sides by `pad`, its output rows `off..off + len` being the
//! phase's rows. At stride 1 there is one phase, the whole kernel flipped,
//! padded `d*(k-1) - p` (when that is not negative: `flipped`).

use std::mem::MaybeUninit;

use super::{Conv2dParams, Geom};
use crate::dtype::Float;

/// One axis of one phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Axis {
    /// the phase's first input row, and how many rows it has
    first: usize,
    len: usize,
    /// its taps: `taps` kernel rows from `k0`, `step` apart
    k0: usize,
    step: usize,
    taps: usize,
    /// the stride-1 convolution: dilation, padding, and the output row of
    /// the phase's first row
    dilation: usize,
    pad: usize,
    off: usize,
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// Phase `r` of an axis of input size `h`, output size `ho`, for a kernel of
/// `k` taps at stride `s`, padding `p`, dilation `d`; `taps` is 0 where no
/// tap reaches the phase (its rows get no gradient).
fn axis(r: usize, (h, ho, k): (usize, usize, usize), (s, p, d): (usize, usize, usize)) -> Axis {
    let len = if r < h { (h - r - 1) / s + 1 } else { 0 };
    let g = gcd(s, d);
    let step = s / g;
    // the solutions of ky*d ≡ r + p (mod s) repeat every `step`
    let k0 = (0..step).find(|ky| (ky * d) % s == (r + p) % s);
    let taps = match k0 {
        Some(k0) if k0 < k => (k - 1 - k0) / step + 1,
        _ => 0,
    };
    let k0 = k0.unwrap_or(0);
    let dd = d / g;
    let span = (taps.max(1) - 1) * dd;
    // exact: k0*d ≡ r + p (mod s)
    let c = (r + p) as isize - (k0 * d) as isize;
    let c = c.div_euclid(s as isize);
    let need_lo = span as isize - c;
    let need_hi = len as isize + c - ho as isize;
    let pad = need_lo.max(need_hi).max(0) as usize;
    let off = (pad as isize + c - span as isize) as usize;
    Axis {
        first: r,
        len,
        k0,
        step,
        taps,
        dilation: dd,
        pad,
        off,
    }
}

/// One phase: the stride-1 convolution whose forward on the output
/// gradient gives it.
pub(crate) struct Phase<T> {
    /// the phase's weights, `c x og x taps_y x taps_x` (empty where no tap
    /// reaches it)
    pub w: Vec<T>,
    /// that convolution (input `n x o x ho x wo`)
    pub geo: Geom,
    rows: Axis,
    cols: Axis,
}

impl<T> Phase<T> {
    pub(crate) fn reached(&self) -> bool {
        self.rows.taps > 0 && self.cols.taps > 0
    }
    /// The forward's output is the input gradient itself.
    fn is_whole(&self, geo: &Geom) -> bool {
        self.reached()
            && (self.rows.off, self.cols.off) == (0, 0)
            && (self.geo.ho, self.geo.wo) == (geo.h, geo.w)
    }
}

/// The phases of `geo`'s input (rows then columns), with weights from `w`
/// (`o x cg x kh x kw`).
pub(crate) fn phases<T: Float>(w: &[T], geo: &Geom) -> Vec<Phase<T>> {
    let (sy, sx) = geo.p.stride;
    let (py, px) = geo.p.padding;
    let (dy, dx) = geo.p.dilation;
    let rows = axes((geo.h, geo.ho, geo.kh), (sy, py, dy));
    let cols = axes((geo.w, geo.wo, geo.kw), (sx, px, dx));
    let mut out = Vec::with_capacity(sy * sx);
    for &r in rows.iter().filter(|a| a.len > 0) {
        for &c in cols.iter().filter(|a| a.len > 0) {
            out.push(phase(w, geo, r, c));
        }
    }
    out
}

/// The `s` phases of an axis, padded alike (the largest padding any needs,
/// each output offset moved with it): their convolutions then read the
/// same padded copy of the output gradient, which a job loads once for all
/// of them (`direct::backward_input`), for a few border outputs computed
/// and not read.
fn axes((h, ho, k): (usize, usize, usize), (s, p, d): (usize, usize, usize)) -> Vec<Axis> {
    let mut all: Vec<Axis> = (0..s).map(|r| axis(r, (h, ho, k), (s, p, d))).collect();
    let pad = all.iter().map(|a| a.pad).max().unwrap_or(0);
    for a in &mut all {
        a.off += pad - a.pad;
        a.pad = pad;
    }
    all
}

fn phase<T: Float>(w: &[T], geo: &Geom, rows: Axis, cols: Axis) -> Phase<T> {
    let (ty, tx) = (rows.taps, cols.taps);
    let (tt, kk) = (ty * tx, geo.kh * geo.kw);
    // w'[g*cg + ci][oc][u][v] = w[g*og + oc][ci][ky(ty-1-u)][kx(tx-1-v)]
    let mut wt = vec![T::ZERO; geo.c * geo.og * tt];
    for g in 0..geo.g {
        for oc in 0..geo.og {
            for ci in 0..geo.cg {
                let src = ((g * geo.og + oc) * geo.cg + ci) * kk;
                let dst = ((g * geo.cg + ci) * geo.og + oc) * tt;
                for u in 0..ty {
                    let ky = rows.k0 + rows.step * (ty - 1 - u);
                    for v in 0..tx {
                        let kx = cols.k0 + cols.step * (tx - 1 - v);
                        wt[dst + u * tx + v] = w[src + ky * geo.kw + kx];
                    }
                }
            }
        }
    }
    let p = Conv2dParams {
        stride: (1, 1),
        padding: (rows.pad, cols.pad),
        dilation: (rows.dilation, cols.dilation),
        groups: geo.g,
    };
    let t = Geom::new(
        &[geo.n, geo.o, geo.ho, geo.wo],
        &[geo.c, geo.og, ty.max(1), tx.max(1)],
        p,
    )
    .with_bf16(geo.bf16);
    debug_assert!(rows.off + rows.len <= t.ho && cols.off + cols.len <= t.wo);
    Phase {
        w: wt,
        geo: t,
        rows,
        cols,
    }
}

/// The input gradient of a stride-1 convolution as one flipped convolution
/// of the output gradient, where its padding `d*(k-1) - p` is not negative:
/// its weights and geometry.
pub(crate) fn flipped<T: Float>(w: &[T], geo: &Geom) -> Option<(Vec<T>, Geom)> {
    if geo.p.stride != (1, 1) {
        return None;
    }
    let ph = phases(w, geo).pop()?;
    ph.is_whole(geo).then_some((ph.w, ph.geo))
}

/// Planes of the input gradient (`k x h x w`, whole rows of `geo`'s input)
/// from the phases' outputs for the same planes (`outs[i]` of `phases[i]`,
/// `k x ho x wo` of its convolution; ignored where no tap reaches it).
pub(crate) fn interleave<T: Float>(
    planes: &mut [MaybeUninit<T>],
    phases: &[Phase<T>],
    outs: &[Vec<T>],
    geo: &Geom,
) {
    let (sy, sx) = geo.p.stride;
    // `phases` lists, per row phase, its column phases in order: one per
    // column phase that has a column
    let per_row = sx.min(geo.w);
    let zeros = vec![T::ZERO; geo.w];
    let mut srcs: Vec<&[T]> = Vec::with_capacity(per_row);
    for (k, plane) in planes.chunks_exact_mut(geo.h * geo.w).enumerate() {
        for (y, row) in plane.chunks_exact_mut(geo.w).enumerate() {
            let (ry, a) = (y % sy, y / sy);
            srcs.clear();
            for (ph, out) in phases.iter().zip(outs).skip(ry * per_row).take(per_row) {
                srcs.push(match ph.reached() {
                    true => {
                        let (ho, wo) = (ph.geo.ho, ph.geo.wo);
                        let at = (k * ho + a + ph.rows.off) * wo + ph.cols.off;
                        &out[at..at + ph.cols.len]
                    }
                    false => &zeros[..ph.cols.len],
                });
            }
            interleave_row(row, &srcs);
        }
    }
}

/// `row[x] = srcs[x % s][x / s]` for `s = srcs.len()`; two (stride 2, the
/// network's) in pairs, so that it compiles to shuffles.
fn interleave_row<T: Float>(row: &mut [MaybeUninit<T>], srcs: &[&[T]]) {
    if let [a, b] = srcs {
        let (pairs, last) = row.split_at_mut(row.len() & !1);
        for ((pair, &u), &v) in pairs.chunks_exact_mut(2).zip(*a).zip(*b) {
            pair[0].write(u);
            pair[1].write(v);
        }
        if let Some(x) = last.first_mut() {
            x.write(a[a.len() - 1]);
        }
        return;
    }
    let s = srcs.len();
    for (j, src) in srcs.iter().enumerate() {
        for (x, &v) in row[j..].iter_mut().step_by(s).zip(*src) {
            x.write(v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each axis phase against the definition: the output rows that input
    /// row `s*a + r` reads through tap `k0 + step*t` are
    /// `(s*a + r + p - ky*d) / s`, and the stride-1 convolution reads row
    /// `a + off - pad + (taps-1-t)*d'` of the output gradient for it.
    #[test]
    fn axis_phases_read_the_rows_the_definition_names() {
        for s in 1..=4 {
            for d in 1..=3 {
                for k in 1..=5 {
                    for p in 0..=4 {
                        for h in 1..=9 {
                            let e = (d * (k - 1) + 1) as isize;
                            let ho = (h + 2 * p) as isize - e;
                            if ho < 0 {
                                continue;
                            }
                            let ho = ho as usize / s + 1;
                            check_axis(h, ho, k, s, p, d);
                        }
                    }
                }
            }
        }
    }

    fn check_axis(h: usize, ho: usize, k: usize, s: usize, p: usize, d: usize) {
        let mut rows_seen = 0;
        let all = axes((h, ho, k), (s, p, d));
        assert!(all.windows(2).all(|w| w[0].pad == w[1].pad), "padded alike");
        for (r, &ax) in all.iter().enumerate() {
            assert_eq!(ax.first, r);
            rows_seen += ax.len;
            // the stride-1 convolution's output has room for the phase
            let out_len = ho + 2 * ax.pad - (ax.taps.max(1) - 1) * ax.dilation;
            assert!(
                ax.off + ax.len <= out_len,
                "{h} {k} s{s} p{p} d{d} r{r}: {ax:?}"
            );
            for a in 0..ax.len {
                let iy = s * a + r;
                // what the definition sums: taps ky with an output row
                let want: Vec<(usize, isize)> = (0..k)
                    .filter_map(|ky| {
                        let t = (iy + p) as isize - (ky * d) as isize;
                        (t.rem_euclid(s as isize) == 0).then(|| (ky, t.div_euclid(s as isize)))
                    })
                    .collect();
                let got: Vec<(usize, isize)> = (0..ax.taps)
                    .map(|t| {
                        let u = ax.taps - 1 - t;
                        let row =
                            (a + ax.off) as isize - ax.pad as isize + (u * ax.dilation) as isize;
                        (ax.k0 + ax.step * t, row)
                    })
                    .collect();
                assert_eq!(got, want, "{h} {k} s{s} p{p} d{d} row {iy}");
            }
        }
        assert_eq!(rows_seen, h);
    }
}
