//! The forward and input gradient of `winograd.rs`'s convolutions by
//! Winograd's F(4x4, 3x3): every 4x4 block of outputs from its 6x6 input
//! patch with 36 multiplies per (input, output channel) pair instead of
//! 144 (F(2x2, 3x3): 64 for the same 16 outputs), for 44 % fewer
//! product flops and fewer transformed values to write and read.
//!
//! Interpolation points 0, ±1, ±2 and ∞ (Lavin and Gray): `V = Bᵀ d B`,
//! `U = G g Gᵀ`, `Y = Aᵀ M A` with
//!
//! ```text
//! Bᵀ = [4  0 -5  0 1 0]   G = [ 1/4    0     0  ]   Aᵀ = [1 1  1 1  1 0]
//!      [0 -4 -4  1 1 0]       [-1/6  -1/6  -1/6 ]        [0 1 -1 2 -2 0]
//!      [0  4 -4 -1 1 0]       [-1/6   1/6  -1/6 ]        [0 1  1 4  4 0]
//!      [0 -2 -1  2 1 0]       [ 1/24  1/12  1/6 ]        [0 1 -1 8 -8 1]
//!      [0  2 -1 -2 1 0]       [ 1/24 -1/12  1/6 ]
//!      [0  4  0 -5 0 1]       [ 0      0     1  ]
//! ```
//!
//! The transforms scale values by up to 5 and 8 before the sums cancel,
//! so the rounding is a few times F(2x2)'s (the branch tests bound it
//! against the f64 loop at the same tolerance). Jobs, their buffers and
//! the scatter of their outputs are `winograd.rs`'s, with 4x4 tiles.
//! bf16 convolutions keep F(2x2): their bound is derived for its
//! transforms.

use faer::Par;
use rayon::prelude::*;

use super::Geom;
use super::winograd::{Run, tile_runs, transform_weights_by};
use crate::dtype::Float;
use crate::ops::elementwise::unwritten;
use crate::ops::matmul::{gemm, mat_ref};

/// Most 4x4 output tiles per job: its `V` (36 c JOB floats, 2.4 MB at 256
/// channels) and `M` (36 o JOB) stay in the last-level cache.
pub(crate) const JOB: usize = 64;
/// Tiles per job of a batch of `total` tiles: at most `JOB`, as even as
/// they can be (a 56x56 map's 196 tiles as 4 x 49, not 3 x 64 + 4, so two
/// threads get equal halves); the shape alone decides them.
pub(crate) fn job_tiles(total: usize) -> usize {
    total.div_ceil(total.div_ceil(JOB).max(1)).max(1)
}

/// Side of an output tile, of an input patch, transform positions.
const M: usize = 4;
const A: usize = M + 2;
const XI: usize = A * A;

pub(crate) fn forward<T: Float>(x: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let u = transform_weights_by(w, (geo.o, geo.c, false), g3);
    run(x, &u, [geo.n, geo.c, geo.h, geo.w], geo.o)
}

/// The input gradient: the forward of `gy` with the kernel flipped and its
/// channel axes swapped (stride 1, padding 1 = kernel - 1 - padding).
pub(crate) fn backward_input<T: Float>(gy: &[T], w: &[T], geo: &Geom) -> Vec<T> {
    let u = transform_weights_by(w, (geo.o, geo.c, true), g3);
    run(gy, &u, [geo.n, geo.o, geo.ho, geo.wo], geo.c)
}

/// `G g` (or `g Gᵀ`) on three values, from which `transform_weights_by`
/// makes `U[r][ξ][s] = (G g Gᵀ)[ξ]`, `ξ = 6i + j`, laid out as
/// `winograd.rs`'s (row `r` holds its 36 planes side by side).
fn g3<T: Float>(a: T, b: T, c: T) -> [T; A] {
    let (q, s, t) = (
        T::from_f64(0.25),
        T::from_f64(1.0 / 6.0),
        T::from_f64(1.0 / 24.0),
    );
    let (ac, b12) = (a * t + c * s, b * T::from_f64(1.0 / 12.0));
    [
        a * q,
        -(a + b + c) * s,
        -(a - b + c) * s,
        ac + b12,
        ac - b12,
        c,
    ]
}

/// `y (n x o x h x w) = conv3x3(x (n x c x h x w))` with transformed
/// weights `u` (o x 36 x c).
fn run<T: Float>(x: &[T], u: &[T], [n, c, h, w]: [usize; 4], o: usize) -> Vec<T> {
    let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
    let per_image = th * tw;
    let total = n * per_image;
    let job = job_tiles(total);
    let jobs = total.div_ceil(job);
    let mut y = Vec::new();
    let room = Planes {
        ptr: unwritten(&mut y, n * o * h * w).as_mut_ptr().cast::<T>(),
        hw: [h, w],
    };
    // each job's V and M in buffers kept across the jobs of a worker
    // (every element is written before it is read: no zero-fill)
    let bufs = || (vec![T::ZERO; XI * c * job], vec![T::ZERO; XI * o * job]);
    (0..jobs).into_par_iter().for_each_init(bufs, |(v, m), j| {
        let qs = j * job..((j + 1) * job).min(total);
        let tl = qs.len();
        let runs = tile_runs(qs, per_image, tw, job);
        let (v, m) = (&mut v[..XI * c * tl], &mut m[..XI * o * tl]);
        transform_input(x, [c, h, w], tl, &runs, v);
        products(u, v, (o, c, tl), m);
        // SAFETY: jobs partition the tiles, so this job writes pixels no
        // other job writes; `room` holds n x o x h x w values.
        unsafe { transform_output(m, o, tl, &runs, room) };
    });
    // SAFETY: every pixel of every plane lies in exactly one tile, every
    // tile in one job, and `transform_output` writes each pixel of its tiles.
    unsafe { y.set_len(n * o * h * w) };
    y
}

/// The output planes as a raw pointer, so jobs can write their own tiles
/// of every plane (which no `&mut` split can express).
#[derive(Clone, Copy)]
struct Planes<T> {
    ptr: *mut T,
    hw: [usize; 2],
}

// SAFETY: `Planes` only lives inside `run`, which owns the buffer for the
// whole parallel section; jobs write disjoint pixels.
unsafe impl<T> Sync for Planes<T> {}
// SAFETY: as for Sync.
unsafe impl<T> Send for Planes<T> {}

/// `Bᵀ` applied to six values (rows or columns of a patch).
#[inline(always)]
fn bt<T: Float>(d: [T; A]) -> [T; A] {
    let (four, five) = (T::from_f64(4.0), T::from_f64(5.0));
    let (a, b) = (d[4] - four * d[2], d[3] - four * d[1]);
    let (c, e) = (d[4] - d[2], (d[3] - d[1]) * T::from_f64(2.0));
    [
        four * d[0] - five * d[2] + d[4],
        a + b,
        a - b,
        c + e,
        c - e,
        four * d[1] - five * d[3] + d[5],
    ]
}

/// `V[ξ][ci][t] = (Bᵀ d B)[ξ]` for the 6x6 input patch `d` of each tile of
/// `runs` (`tl` tiles in all), every input channel, into `v` (every
/// element written).
fn transform_input<T: Float>(x: &[T], [c, h, w]: [usize; 3], tl: usize, runs: &[Run], v: &mut [T]) {
    let longest = runs.iter().map(|r| r.len).max().unwrap_or(0);
    // a padded row segment of a run, then the six rows as four column phases
    let mut seg = vec![T::ZERO; M * (longest + 1)];
    let mut ph = vec![T::ZERO; A * M * (longest + 1)];
    for ci in 0..c {
        for r in runs {
            let plane = &x[(r.img * c + ci) * h * w..][..h * w];
            let l1 = r.len + 1;
            let n = M * l1;
            let mut rows: [&mut [T]; A] = rows_of(&mut ph, n);
            for (i, dst) in rows.iter_mut().enumerate() {
                // padded row M ty + i is input row M ty + i - 1; padded
                // column M (tx0 + k) + q is input column M (tx0 + k) + q - 1
                let yy = (M * r.ty + i).wrapping_sub(1);
                let seg = &mut seg[..n];
                seg.fill(T::ZERO);
                if yy < h {
                    let row = &plane[yy * w..(yy + 1) * w];
                    let first = M * r.tx0; // padded column of seg[0], input column first - 1
                    let lo = first.max(1);
                    let hi = (first + n).min(w + 1);
                    if lo < hi {
                        seg[lo - first..hi - first].copy_from_slice(&row[lo - 1..hi - 1]);
                    }
                }
                let (p0, rest) = dst.split_at_mut(l1);
                let (p1, rest) = rest.split_at_mut(l1);
                let (p2, p3) = rest.split_at_mut(l1);
                for ((((s, a), b), c), d) in seg.chunks_exact(M).zip(p0).zip(p1).zip(p2).zip(p3) {
                    (*a, *b, *c, *d) = (s[0], s[1], s[2], s[3]);
                }
            }
            // Bᵀ d down the rows, over the four phases at once
            {
                let [d0, d1, d2, d3, d4, d5] = &mut rows;
                for k in 0..n {
                    let t = bt([d0[k], d1[k], d2[k], d3[k], d4[k], d5[k]]);
                    (d0[k], d1[k], d2[k], d3[k], d4[k], d5[k]) =
                        (t[0], t[1], t[2], t[3], t[4], t[5]);
                }
            }
            // (Bᵀ d) B along each row: column j of tile k is phase j % 4 at k + j / 4
            for (i, row) in rows.iter().enumerate() {
                let (p0, rest) = row.split_at(l1);
                let (p1, rest) = rest.split_at(l1);
                let (p2, p3) = rest.split_at(l1);
                let base = A * i * c * tl + ci * tl + r.t0;
                let mut out: [&mut [T]; A] = planes_of(&mut v[base..], c * tl, r.len);
                let [v0, v1, v2, v3, v4, v5] = &mut out;
                for k in 0..r.len {
                    let t = bt([p0[k], p1[k], p2[k], p3[k], p0[k + 1], p1[k + 1]]);
                    (v0[k], v1[k], v2[k], v3[k], v4[k], v5[k]) =
                        (t[0], t[1], t[2], t[3], t[4], t[5]);
                }
            }
        }
    }
}

/// The first `A` runs of `n` values of `buf`, `stride` apart
/// (`stride >= n`), as separate slices.
fn planes_of<T>(buf: &mut [T], stride: usize, n: usize) -> [&mut [T]; A] {
    let mut rest = buf;
    std::array::from_fn(|i| {
        let (this, next) =
            std::mem::take(&mut rest).split_at_mut(if i + 1 < A { stride } else { n });
        rest = next;
        &mut this[..n]
    })
}

/// The six rows of the phase buffer (each `n` values, at its row stride).
fn rows_of<T>(ph: &mut [T], n: usize) -> [&mut [T]; A] {
    let stride = ph.len() / A;
    planes_of(ph, stride, n)
}

/// `M[ξ] = U[ξ] (o x c, rows 36 c apart) * V[ξ] (c x tl)`, one product per
/// ξ on this thread, into `m` (overwritten).
fn products<T: Float>(u: &[T], v: &[T], (o, c, tl): (usize, usize, usize), m: &mut [T]) {
    for (xi, mx) in m.chunks_exact_mut(o * tl).enumerate() {
        let a = mat_ref(u, xi * c, o, c, XI * c, 1);
        let b = mat_ref(v, xi * c * tl, c, tl, tl, 1);
        gemm(mx, o, tl, a, b, false, Par::Seq);
    }
}

/// `Aᵀ` applied to six values.
#[inline(always)]
fn at<T: Float>(m: [T; A]) -> [T; M] {
    let (s, d) = (m[1] + m[2], m[1] - m[2]);
    let (s2, d2) = (m[3] + m[4], m[3] - m[4]);
    let (two, four, eight) = (T::from_f64(2.0), T::from_f64(4.0), T::from_f64(8.0));
    [
        m[0] + s + s2,
        d + two * d2,
        s + four * s2,
        d + eight * d2 + m[5],
    ]
}

/// The 4x4 outputs `Aᵀ M A` of every (channel, tile of `runs`) stored in
/// their places in the output planes, clipped at the map's edges.
///
/// # Safety
/// `y` holds `n x o x h x w` values for every image of `runs`, and no one
/// else writes the pixels of these tiles meanwhile.
unsafe fn transform_output<T: Float>(m: &[T], o: usize, tl: usize, runs: &[Run], y: Planes<T>) {
    let len = o * tl;
    let [h, w] = y.hw;
    let longest = runs.iter().map(|r| r.len).max().unwrap_or(0);
    // Aᵀ down the columns: s[a][j][k]; then one output row, interleaved
    let mut s = vec![T::ZERO; M * A * longest];
    let mut row = vec![T::ZERO; M * longest];
    for oc in 0..o {
        for r in runs {
            let n = r.len;
            let g = |xi: usize| &m[xi * len + oc * tl + r.t0..][..n];
            for j in 0..A {
                let col: [&[T]; A] = std::array::from_fn(|i| g(A * i + j));
                let mut dst: [&mut [T]; M] = split4(&mut s, A * longest, j * longest, n);
                for k in 0..n {
                    let t = at([
                        col[0][k], col[1][k], col[2][k], col[3][k], col[4][k], col[5][k],
                    ]);
                    for (d, t) in dst.iter_mut().zip(t) {
                        d[k] = t;
                    }
                }
            }
            let x0 = M * r.tx0;
            let cols = (M * n).min(w - x0);
            for a in 0..M {
                let yy = M * r.ty + a;
                if yy >= h {
                    break;
                }
                let sa: [&[T]; A] = std::array::from_fn(|j| &s[(a * A + j) * longest..][..n]);
                for (k, out) in row[..M * n].chunks_exact_mut(M).enumerate() {
                    out.copy_from_slice(&at([
                        sa[0][k], sa[1][k], sa[2][k], sa[3][k], sa[4][k], sa[5][k],
                    ]));
                }
                let at_px = ((r.img * o + oc) * h + yy) * w + x0;
                // SAFETY: pixels x0..x0 + cols of row yy of plane (img, oc)
                // lie inside `y` (cols <= w - x0) and belong to this run's
                // tiles (the caller's contract).
                unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), y.ptr.add(at_px), cols) };
            }
        }
    }
}

/// Four slices of `n` values of `buf`, `stride` apart, from `off`.
fn split4<T>(buf: &mut [T], stride: usize, off: usize, n: usize) -> [&mut [T]; M] {
    let mut rest = &mut buf[off..];
    std::array::from_fn(|i| {
        let (this, next) =
            std::mem::take(&mut rest).split_at_mut(if i + 1 < M { stride } else { n });
        rest = next;
        &mut this[..n]
    })
}
