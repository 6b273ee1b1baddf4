//! 3x3 convolutions at stride 1, padding 1, one group (the FPN decoder's)
//! by Winograd's F(2x2, 3x3) (the weight gradient, and bf16 convolutions;
//! the float32 forward and input gradient go to `winograd4.rs`'s F(4x4,
//! 3x3)): every 2x2 block of outputs from its 4x4
//! input patch with 16 multiplies per (input, output channel) pair instead
//! of 36. The patches are transformed (`V = Bᵀ d B`), the weights once per
//! call (`U = G g Gᵀ`), each of the 16 transform positions is one product
//! `M = U V` over channels, and `Aᵀ M A` gives the 2x2 outputs.
//!
//! The work is cut into jobs of `JOB` tiles (2x2 output blocks) over the
//! whole batch, image after image, so small maps are batched and large
//! ones split; each job transforms, multiplies and transforms back inside
//! its own buffers (a job's `V` is 16·c·JOB floats, cache-sized), so the
//! result does not depend on the thread count. The input gradient of the
//! same convolution is the same computation on the output gradient with
//! the weights flipped and transposed; the weight gradient transforms the
//! output gradient's 2x2 tiles (`A dY Aᵀ`) and the input patches, takes 16
//! products over tiles and transforms back (`Gᵀ dU G`).
//!
//! The transforms only add, subtract and halve, so the rounding is close
//! to the direct sum's (the branch tests bound it against the f64 loop).
//! In a bf16 convolution (`Geom::bf16`) the products are bf16 products:
//! on the bf16 unit they round the transforms (`U`, `V`, `dM`) to bf16 as
//! they pack them, for a bound derived in `tests/it/common/bf16_conv.rs`.

use faer::Par;
use rayon::prelude::*;

use super::Geom;
use crate::dtype::Float;
use crate::ops::elementwise::par_fill;
use crate::ops::matmul::{gemm, mat_ref};

/// 2x2 output tiles per job.
pub(crate) const JOB: usize = 128;
/// Tiles per chunk of the weight gradient (the products' inner dimension).
pub(crate) const WGRAD_JOB: usize = 256;
/// Fewest input and output channels worth transforming for (below it the
/// products are too short to pay for the transforms).
pub(crate) const MIN_CHANNELS: usize = 16;
/// Fewest output pixels per image: on smaller maps the transforms cost
/// more than the multiplies they save (measured on the FPN's convolutions:
/// slower at 28x28 and below, faster from 56x56 on).
pub(crate) const MIN_MAP: usize = 32 * 32;

/// Whether `geo` is a convolution this kernel computes.
pub(crate) fn applies(geo: &Geom) -> bool {
    geo.kh == 3
        && geo.kw == 3
        && geo.p.stride == (1, 1)
        && geo.p.dilation == (1, 1)
        && geo.p.padding == (1, 1)
        && geo.g == 1
        && geo.c >= MIN_CHANNELS
        && geo.o >= MIN_CHANNELS
        && geo.ho * geo.wo >= MIN_MAP
}

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    if !geo.bf16 {
        return super::winograd4::forward(x, w, geo);
    }
    let u = transform_weights(w, geo.o, geo.c, false);
    run(x, &u, [geo.n, geo.c, geo.h, geo.w], geo.o, geo.bf16)
}

/// The input gradient: the forward of `gy` with the kernel flipped and its
/// channel axes swapped (stride 1, padding 1 = kernel - 1 - padding).
pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    if !geo.bf16 {
        return super::winograd4::backward_input(gy, w, geo);
    }
    let u = transform_weights(w, geo.o, geo.c, true);
    run(gy, &u, [geo.n, geo.o, geo.ho, geo.wo], geo.c, geo.bf16)
}

/// The weight gradient. The forward is linear in `U`: with `dM = A dY Aᵀ`
/// the transformed output gradient of each 2x2 output tile, `dU[ξ] = Σ_t
/// dM[ξ][·][t] V[ξ][·][t]ᵀ` (16 products over tiles, o x c each), and the
/// kernel's gradient is `Gᵀ dU G`. Tiles are taken in chunks of `WGRAD_JOB`
/// over the whole batch; per chunk both transforms run in parallel over
/// channels and the 16 products in parallel over ξ, each accumulating into
/// its own `dU[ξ]` chunk after chunk, so the sums do not depend on the
/// thread count.
pub(crate) fn backward_weight<T: Float>(gy: &[T], x: &[T], geo: &Geom) -> Vec<T> {
    let (n, c, h, w, o) = (geo.n, geo.c, geo.h, geo.w, geo.o);
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let per_image = th * tw;
    let total = n * per_image;
    let mut du = vec![T::ZERO; 16 * o * c];
    // per chunk: V as [ci][ξ][t], dM as [oc][ξ][t]
    let chunk = WGRAD_JOB.min(total);
    let mut v = vec![T::ZERO; 16 * c * chunk];
    let mut dm = vec![T::ZERO; 16 * o * chunk];
    for q0 in (0..total).step_by(WGRAD_JOB) {
        let qs = q0..(q0 + WGRAD_JOB).min(total);
        let tl = qs.len();
        let runs = tile_runs(qs, per_image, tw, WGRAD_JOB);
        v[..16 * c * tl]
            .par_chunks_mut(16 * tl)
            .enumerate()
            .for_each_init(
                || vec![T::ZERO; 8 * (tw + 1)],
                |eo, (ci, vc)| {
                    let plane = |r: &Run| &x[(r.img * c + ci) * h * w..][..h * w];
                    transform_channel(plane, [h, w], &runs, eo, vc, tl);
                },
            );
        dm[..16 * o * tl]
            .par_chunks_mut(16 * tl)
            .enumerate()
            .for_each(|(oc, d)| {
                let plane = |r: &Run| &gy[(r.img * o + oc) * h * w..][..h * w];
                transform_output_grad(plane, [h, w], &runs, d, tl);
            });
        du.par_chunks_mut(o * c).enumerate().for_each(|(xi, d)| {
            let a = mat_ref(&dm, xi * tl, o, tl, 16 * tl, 1).bf16(geo.bf16);
            let b = mat_ref(&v, xi * tl, tl, c, 1, 16 * tl).bf16(geo.bf16);
            gemm(d, o, c, a, b, true, Par::Seq);
        });
    }
    // Gᵀ dU G per (oc, ci): 4x4 -> 3x3; Gᵀ rows (1, ½, ½, 0), (0, ½, -½, 0), (0, ½, ½, 1)
    let half = T::from_f64(0.5);
    let gt = |a: T, b: T, cc: T, d: T| [a + (b + cc) * half, (b - cc) * half, (b + cc) * half + d];
    let mut gw = vec![T::ZERO; o * c * 9];
    gw.par_chunks_mut(c * 9).enumerate().for_each(|(oc, row)| {
        for (ci, k) in row.chunks_exact_mut(9).enumerate() {
            let u = |xi: usize| du[(xi * o + oc) * c + ci];
            // columns first: for each row i of dU, Gᵀ applied along j
            let r: [[T; 3]; 4] =
                std::array::from_fn(|i| gt(u(4 * i), u(4 * i + 1), u(4 * i + 2), u(4 * i + 3)));
            for j in 0..3 {
                let col = gt(r[0][j], r[1][j], r[2][j], r[3][j]);
                for (i, val) in col.into_iter().enumerate() {
                    k[3 * i + j] = val;
                }
            }
        }
    });
    gw
}

/// `dM = A dY Aᵀ` of one channel's 2x2 output-gradient tiles into
/// `d[ξ * xs + t]`, zero past the map's edge (the clipped outputs).
fn transform_output_grad<'a, T: Float>(
    plane: impl Fn(&Run) -> &'a [T],
    [h, w]: [usize; 2],
    runs: &[Run],
    d: &mut [T],
    xs: usize,
) {
    let at = |p: &[T], y: usize, x: usize| {
        if y < h && x < w {
            p[y * w + x]
        } else {
            T::ZERO
        }
    };
    for r in runs {
        let p = plane(r);
        for k in 0..r.len {
            let (y, x) = (2 * r.ty, 2 * (r.tx0 + k));
            let (y00, y01, y10, y11) = (
                at(p, y, x),
                at(p, y, x + 1),
                at(p, y + 1, x),
                at(p, y + 1, x + 1),
            );
            // A dY: rows (1, 0), (1, 1), (1, -1), (0, -1) of A times dY
            let rows = [
                [y00, y01],
                [y00 + y10, y01 + y11],
                [y00 - y10, y01 - y11],
                [-y10, -y11],
            ];
            for (i, [a, b]) in rows.into_iter().enumerate() {
                // (A dY) Aᵀ along the row
                let vals = [a, a + b, a - b, -b];
                for (j, val) in vals.into_iter().enumerate() {
                    d[(4 * i + j) * xs + r.t0 + k] = val;
                }
            }
        }
    }
}

/// `U[r][ξ][s] = (G g Gᵀ)[ξ]` for each 3x3 kernel `g`, `ξ = 4i + j`: `r`
/// the output channel and `s` the input channel; with `flip`, the kernel
/// of (output s, input r) turned by 180° (for the input gradient). Row `r`
/// holds its 16 planes side by side, so each row is made in place in
/// parallel and `U[ξ]` is a view of row stride `16 * cols`.
fn transform_weights<T: Float>(w: &[T], o: usize, c: usize, flip: bool) -> Vec<T> {
    let half = T::from_f64(0.5);
    // G g or g Gᵀ on three values
    let g3 = |a: T, b: T, c: T| [a, (a + b + c) * half, (a - b + c) * half, c];
    transform_weights_by(w, (o, c, flip), g3)
}

/// `transform_weights` for any tile: `g3` applies `G` to three values
/// (`P` rows), giving `P²` planes per row of `U`.
pub(super) fn transform_weights_by<T: Float, const P: usize>(
    w: &[T],
    (o, c, flip): (usize, usize, bool),
    g3: impl Fn(T, T, T) -> [T; P] + Sync,
) -> Vec<T> {
    let (rows, cols) = if flip { (c, o) } else { (o, c) };
    let mut u = vec![T::ZERO; P * P * rows * cols];
    u.par_chunks_mut(P * P * cols)
        .enumerate()
        .for_each(|(r, out)| {
            for s in 0..cols {
                let (oc, ic) = if flip { (s, r) } else { (r, s) };
                let k: &[T; 9] = w[(oc * c + ic) * 9..][..9].try_into().expect("9 taps");
                let mut g = *k;
                if flip {
                    g.reverse();
                }
                // G g: columns x of g to P rows, then each row by Gᵀ
                let gg: [[T; P]; 3] = std::array::from_fn(|x| g3(g[x], g[3 + x], g[6 + x]));
                for i in 0..P {
                    let t = g3(gg[0][i], gg[1][i], gg[2][i]);
                    for (j, v) in t.into_iter().enumerate() {
                        out[(P * i + j) * cols + s] = v;
                    }
                }
            }
        });
    u
}

/// `y (n x o x h x w) = conv3x3(x (n x c x h x w))` with transformed
/// weights `u` (o x 16 x c); `bf16`: the products are bf16 products.
fn run<T: Float>(x: &[T], u: &[T], [n, c, h, w]: [usize; 4], o: usize, bf16: bool) -> Vec<T> {
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let per_image = th * tw;
    let total = n * per_image;
    let jobs = total.div_ceil(JOB);
    // each job: its tiles' 2x2 outputs as four planes, [2a + b][o][tile]
    let parts: Vec<Vec<T>> = (0..jobs)
        .into_par_iter()
        .map(|j| {
            let qs = j * JOB..((j + 1) * JOB).min(total);
            job(x, u, [c, h, w], (o, bf16), tw, per_image, qs)
        })
        .collect();
    scatter(&parts, [n, o, h, w])
}

/// The output planes from the jobs' parts (2x2 output tiles, jobs of `JOB`
/// tiles over the batch, each part as planes `[2a + b][o][tile]`).
fn scatter<T: Float>(parts: &[Vec<T>], [n, o, h, w]: [usize; 4]) -> Vec<T> {
    let (m, job) = (2, JOB);
    let tw = w.div_ceil(m);
    let per_image = h.div_ceil(m) * tw;
    // SAFETY: every pixel of a plane lies in exactly one tile, every tile
    // of the plane's image is in one of its runs, and a run writes every
    // row and column of its tiles (skipping only those past the edge).
    unsafe {
        par_fill(n * o * h * w, h * w, |plane, dst| {
            let (img, oc) = (plane / o, plane % o);
            let runs = tile_runs(img * per_image..(img + 1) * per_image, per_image, tw, job);
            for r in runs {
                let part = &parts[r.job];
                let tl = part.len() / (m * m * o);
                for a in 0..m {
                    let yy = m * r.ty + a;
                    if yy >= h {
                        break;
                    }
                    let row = &mut dst[yy * w..(yy + 1) * w];
                    for b in 0..m {
                        let src = &part[((m * a + b) * o + oc) * tl + r.t0..][..r.len];
                        for (k, &v) in src.iter().enumerate() {
                            if let Some(d) = row.get_mut(m * (r.tx0 + k) + b) {
                                d.write(v);
                            }
                        }
                    }
                }
            }
        })
    }
}

/// A run of tiles along one tile row inside one job: image, tile row,
/// first tile column, count, the first tile's index in its job, the job.
pub(super) struct Run {
    pub img: usize,
    pub ty: usize,
    pub tx0: usize,
    pub len: usize,
    pub t0: usize,
    pub job: usize,
}

/// The tiles `qs` (numbered over the batch) cut into runs along tile rows
/// and at job boundaries (jobs of `job` tiles).
pub(super) fn tile_runs(
    qs: std::ops::Range<usize>,
    per_image: usize,
    tw: usize,
    job: usize,
) -> Vec<Run> {
    let mut runs = Vec::new();
    let mut q = qs.start;
    while q < qs.end {
        let (img, p) = (q / per_image, q % per_image);
        let (ty, tx0) = (p / tw, p % tw);
        let len = (tw - tx0).min(qs.end - q).min(job - q % job);
        runs.push(Run {
            img,
            ty,
            tx0,
            len,
            t0: q % job,
            job: q / job,
        });
        q += len;
    }
    runs
}

/// Tiles `qs` (numbered over the batch) of one job: input transform, the
/// 16 products, output transform.
fn job<T: Float>(
    x: &[T],
    u: &[T],
    [c, h, w]: [usize; 3],
    (o, bf16): (usize, bool),
    tw: usize,
    per_image: usize,
    qs: std::ops::Range<usize>,
) -> Vec<T> {
    let tl = qs.len();
    // qs is one job: its runs' t0 are indices in it
    let runs = tile_runs(qs, per_image, tw, JOB);
    let v = transform_input(x, [c, h, w], tw, tl, &runs);
    let m = products(u, &v, (o, c, tl), bf16);
    transform_output(&m, o, tl)
}

/// `V[ξ][ci][t] = (Bᵀ d B)[ξ]` for the 4x4 input patch `d` of each tile
/// `t` of `runs` (`tl` tiles in all), every input channel.
fn transform_input<T: Float>(
    x: &[T],
    [c, h, w]: [usize; 3],
    tw: usize,
    tl: usize,
    runs: &[Run],
) -> Vec<T> {
    let mut v = vec![T::ZERO; 16 * c * tl];
    let mut eo = vec![T::ZERO; 8 * (tw + 1)];
    for ci in 0..c {
        // channel ci's plane ξ starts at (ξ c + ci) tl
        let planes = |r: &Run| &x[(r.img * c + ci) * h * w..][..h * w];
        transform_channel(planes, [h, w], runs, &mut eo, &mut v[ci * tl..], c * tl);
    }
    v
}

/// `(Bᵀ d B)[ξ]` of one channel's tiles into `v[ξ * xs + t]`; `plane(run)`
/// is the channel's input plane in the run's image, `eo` scratch of
/// `8 (tw + 1)` values.
fn transform_channel<'a, T: Float>(
    plane: impl Fn(&Run) -> &'a [T],
    [h, w]: [usize; 2],
    runs: &[Run],
    eo: &mut [T],
    v: &mut [T],
    xs: usize,
) {
    // the run's four input rows, even and odd columns of the padded row,
    // then combined down the rows (Bᵀ d)
    for r in runs {
        let plane = plane(r);
        let l1 = r.len + 1;
        for i in 0..4 {
            let (e, od) = eo[2 * i * l1..(2 * i + 2) * l1].split_at_mut(l1);
            // padded row 2ty + i is input row 2ty + i - 1
            let yy = (2 * r.ty + i).wrapping_sub(1);
            if yy >= h {
                e.fill(T::ZERO);
                od.fill(T::ZERO);
                continue;
            }
            let row = &plane[yy * w..(yy + 1) * w];
            // padded column 2(tx0 + k) is input column 2(tx0 + k) - 1
            for k in 0..l1 {
                let col = 2 * (r.tx0 + k);
                e[k] = if col >= 1 && col <= w {
                    row[col - 1]
                } else {
                    T::ZERO
                };
                od[k] = row.get(col).copied().unwrap_or(T::ZERO);
            }
        }
        let (d0, rest) = eo[..8 * l1].split_at_mut(2 * l1);
        let (d1, rest) = rest.split_at_mut(2 * l1);
        let (d2, d3) = rest.split_at_mut(2 * l1);
        // Bᵀ d down the rows, in place: d0 - d2, d1 + d2, d2 - d1, d1 - d3
        for k in 0..2 * l1 {
            let (a, b, cc, dd) = (d0[k], d1[k], d2[k], d3[k]);
            d0[k] = a - cc;
            d1[k] = b + cc;
            d2[k] = cc - b;
            d3[k] = b - dd;
        }
        // (Bᵀ d) B along each row: e[k] - e[k+1], o[k] + e[k+1],
        // e[k+1] - o[k], o[k] - o[k+1]
        for (q, d) in [&*d0, &*d1, &*d2, &*d3].into_iter().enumerate() {
            let (e, od) = d.split_at(l1);
            let (v0, rest) = v[4 * q * xs + r.t0..].split_at_mut(xs);
            let (v1, rest) = rest.split_at_mut(xs);
            let (v2, rest) = rest.split_at_mut(xs);
            let v3 = &mut rest[..r.len];
            for k in 0..r.len {
                v0[k] = e[k] - e[k + 1];
                v1[k] = od[k] + e[k + 1];
                v2[k] = e[k + 1] - od[k];
                v3[k] = od[k] - od[k + 1];
            }
        }
    }
}

/// `M[ξ] = U[ξ] (o x c, rows 16 c apart) * V[ξ] (c x tl)`, one product per
/// ξ on this thread; with `bf16`, bf16 products (`View::bf16`: on the bf16
/// unit, which rounds the transforms as it packs them).
fn products<T: Float>(u: &[T], v: &[T], (o, c, tl): (usize, usize, usize), bf16: bool) -> Vec<T> {
    let mut m = vec![T::ZERO; 16 * o * tl];
    for (xi, mx) in m.chunks_exact_mut(o * tl).enumerate() {
        let a = mat_ref(u, xi * c, o, c, 16 * c, 1).bf16(bf16);
        let b = mat_ref(v, xi * c * tl, c, tl, tl, 1).bf16(bf16);
        gemm(mx, o, tl, a, b, false, Par::Seq);
    }
    m
}

/// The 2x2 outputs `Aᵀ M A` of every (channel, tile), as four planes
/// `[2a + b][o][tl]`.
fn transform_output<T: Float>(m: &[T], o: usize, tl: usize) -> Vec<T> {
    // Aᵀ M A per (channel, tile): s(0, j) = m0j + m1j + m2j, s(1, j) =
    // m1j - m2j - m3j; y(a, 0) = s(a,0) + s(a,1) + s(a,2), y(a, 1) =
    // s(a,1) - s(a,2) - s(a,3)
    let mut out = vec![T::ZERO; 4 * o * tl];
    let (y00, rest) = out.split_at_mut(o * tl);
    let (y01, rest) = rest.split_at_mut(o * tl);
    let (y10, y11) = rest.split_at_mut(o * tl);
    let mm: [&[T]; 16] = std::array::from_fn(|xi| &m[xi * o * tl..(xi + 1) * o * tl]);
    for t in 0..o * tl {
        let g = |i: usize, j: usize| mm[4 * i + j][t];
        let s0: [T; 4] = std::array::from_fn(|j| g(0, j) + g(1, j) + g(2, j));
        let s1: [T; 4] = std::array::from_fn(|j| g(1, j) - g(2, j) - g(3, j));
        y00[t] = s0[0] + s0[1] + s0[2];
        y01[t] = s0[1] - s0[2] - s0[3];
        y10[t] = s1[0] + s1[1] + s1[2];
        y11[t] = s1[1] - s1[2] - s1[3];
    }
    out
}
