//! Products that reach every branch of our packed f32 GEMM
//! (`ops/packed.rs`), through `Tensor::matmul`, with shapes derived from
//! the tile constants of the kernel that runs now
//! (`tensor::ops::matmul::PackedTiles::active`, the widest kernel's where
//! products run on faer), so that every instruction set's kernel is
//! covered by its own shapes (`isa_paths.rs` runs these under each):
//! * rows: fewer than one `MR` panel; a remainder below `MR / 2` (merged
//!   with the last whole panel and split in two); a remainder of at least
//!   `MR / 2` (its own panel); exactly `MR`; more than one `MC` block;
//! * columns: one vector (`LANES`), `LANES + 1` (the second vector
//!   masked), exactly `NR`, a last panel of at most `LANES` columns (the
//!   one-vector tile), last panels of `NR - 1` and `LANES - 1` columns
//!   (a full store there would write past the row), more than one `NC`
//!   block;
//! * depth: below, at and above the transpose's `LANES`-row block, exactly `KC`,
//!   two and three `KC` blocks (the later ones added to C);
//! * operand layouts: row-major, column-major (the transposing packs) and
//!   both strides > 1 (the element-wise packs), for A and B;
//! * split between threads by rows and by columns (and bit-identical
//!   results on 1 and 2 threads);
//! * the narrow product (fewer than `NARROW` columns, computed transposed);
//! * A read in place (`a_in_place_max_n_row_major` / `_col_major`, on
//!   kernels that have it): every row count above (tiles of more than 8
//!   rows of a row-major A run as two halves) at `LANES`, `LANES + 1`,
//!   `NR + LANES - 1` and each layout's limit of columns, with row- and
//!   column-major A (the two in-place tiles; a strided A is packed), at
//!   two and three `KC` blocks, split between threads by rows and by
//!   columns; and one column past each limit, where A is packed again. The
//!   narrow route's shapes (m >= 2n) among them run in place where the
//!   kernel reads A so.

use tensor::gradcheck::assert_close;
use tensor::isa::Isa;
use tensor::ops::conv::tiles::{NARROW, NARROW_MIN_K};
use tensor::ops::matmul::PackedTiles;
use tensor::{DType, Tensor};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Layout {
    Row,
    Col,
    Strided,
}

pub const LAYOUTS: [Layout; 3] = [Layout::Row, Layout::Col, Layout::Strided];

/// A `rows x cols` f32 view in the given layout, and the same values in f64.
fn operand(rows: usize, cols: usize, l: Layout, seed: u64) -> (Tensor, Vec<f64>) {
    let t = match l {
        Layout::Row => Tensor::rand_uniform(&[rows, cols], -1.0, 1.0, DType::F32, seed),
        Layout::Col => Tensor::rand_uniform(&[cols, rows], -1.0, 1.0, DType::F32, seed).t(),
        // strides (2*cols, 2)
        Layout::Strided => Tensor::rand_uniform(&[rows, cols, 2], -1.0, 1.0, DType::F32, seed)
            .narrow(2, 1, 1)
            .squeeze(2),
    };
    let v = t.to_vec_f64();
    (t, v)
}

/// `a (m x k) * b (k x n)` in the layouts given, against the f64 loop.
pub fn check(m: usize, n: usize, k: usize, la: Layout, lb: Layout) -> Result<(), String> {
    let (a, av) = operand(m, k, la, (m * 31 + k) as u64);
    let (b, bv) = operand(k, n, lb, (n * 17 + k) as u64 + 1);
    let mut want = vec![0.0; m * n];
    for i in 0..m {
        for p in 0..k {
            let x = av[i * k + p];
            for j in 0..n {
                want[i * n + j] += x * bv[p * n + j];
            }
        }
    }
    let got = a.matmul(&b);
    if got.shape() != [m, n] {
        return Err(format!("{m}x{n}x{k}: shape {:?}", got.shape()));
    }
    assert_close(&got.to_vec_f64(), &want, 3e-6 * k as f64, 1e-5)
        .map_err(|e| format!("{m}x{n}x{k} {la:?} x {lb:?}: {e}"))
}

/// The tiles the products run on now, or the widest kernel's.
pub fn tiles() -> PackedTiles {
    PackedTiles::active()
        .or(PackedTiles::of(Isa::Avx512))
        .expect("the AVX-512 kernel's tiles")
}

/// Row counts: one short panel, a merged small remainder, a remainder panel
/// of its own, exactly MR, and two MC blocks (the second with a merged
/// remainder).
pub fn rows(t: PackedTiles) -> [usize; 5] {
    let mr = t.mr;
    [
        mr / 2 - 1,
        2 * mr + mr / 2 - 1,
        mr + mr / 2 + 1,
        mr,
        t.mc + 2 * mr + mr / 2 - 1,
    ]
}

/// Column counts (all >= NARROW or with m < 2n, so not the narrow route
/// unless meant): one vector, a masked second vector, exactly NR, a
/// one-vector last panel, last panels one column short of two vectors and
/// of one (every lane but the last stored), two NC blocks.
pub fn cols(t: PackedTiles) -> [usize; 7] {
    let (l, nr) = (t.lanes, t.nr);
    [
        l,
        l + 1,
        nr,
        3 * nr + nr / 2 - 3,
        2 * nr - 1,
        2 * nr + l - 1,
        t.nc + nr + 5,
    ]
}

/// Depths: 1, below / at / above the transpose's `LANES`-row block, KC,
/// KC + LANES + 1 (two blocks, the second with a transpose remainder),
/// 2 KC + 2 LANES + 1.
pub fn depths(t: PackedTiles) -> [usize; 7] {
    let (l, kc) = (t.lanes, t.kc);
    [1, l - 1, l + 1, kc, kc + l + 1, 2 * kc + 2 * l + 1, l]
}

/// Every case, its failures collected.
pub fn check_all() -> Vec<String> {
    let t = tiles();
    let (mr, nr, kc, nc) = (t.mr, t.nr, t.kc, t.nc);
    let mut fails = Vec::new();
    let mut run = |r: Result<(), String>| fails.extend(r.err());
    for la in LAYOUTS {
        for lb in LAYOUTS {
            // rows x columns at a depth of two blocks (columns past NC only row-major)
            for m in rows(t) {
                for n in cols(t) {
                    if n > nc && (la, lb) != (Layout::Row, Layout::Row) {
                        continue;
                    }
                    // keep these off the narrow route
                    let n = if n < NARROW && m >= 2 * n {
                        n.max(m / 2 + 1)
                    } else {
                        n
                    };
                    run(check(m, n, kc + t.lanes + 1, la, lb));
                }
            }
            // depths at one shape with remainders on both sides
            for k in depths(t) {
                run(check(mr + mr / 2 + 1, nr + nr / 2, k, la, lb));
            }
            // the narrow route: n < NARROW, m >= 2n, k >= NARROW_MIN_K
            run(check(2 * mr + 5, 5, NARROW_MIN_K + 3, la, lb));
        }
    }
    for (m, n, k, la) in in_place_cases(t) {
        run(check(m, n, k, la, Layout::Row));
        run(check(m, n, k, la, Layout::Col));
    }
    fails
}

/// Shapes whose A the kernel reads in place (none where it packs every A),
/// with A's layout, and one just past each layout's column limit (A
/// packed): see the module comment.
pub fn in_place_cases(t: PackedTiles) -> Vec<(usize, usize, usize, Layout)> {
    let (l, nr, kc) = (t.lanes, t.nr, t.kc);
    let mut cases = Vec::new();
    for (la, max) in [
        (Layout::Row, t.a_in_place_max_n_row_major),
        (Layout::Col, t.a_in_place_max_n_col_major),
    ] {
        if max == 0 {
            continue;
        }
        for m in rows(t) {
            for n in [l, l + 1, nr + l - 1, max] {
                cases.push((m, n, kc + l + 1, la));
            }
        }
        // three KC blocks; the first split between threads by rows (m > n),
        // the second by columns
        cases.push((2 * max + 3, max, 2 * kc + 5, la));
        cases.push((t.mr + 1, max, 2 * kc + 5, la));
        cases.push((2 * t.mr + 1, max + 1, kc + 3, la));
        // a strided A of the same shape is packed
        cases.push((2 * t.mr + 1, max, kc + 3, Layout::Strided));
    }
    cases
}

/// `a (m x k) * b (k x n)` of bf16 operands (a mixed-precision product,
/// on the bf16 unit where `tensor::isa::bf16_unit` has one), and its two
/// gradients for a random output gradient (whose products read `b` and `a`
/// transposed: the column-major packs), against the f64 loops of the
/// rounded values. The operands are exact in float32, so what is left is
/// the float32 sums' error: at most k 2^-24 of the sum of the terms'
/// magnitudes (first order), for any order of the sums.
pub fn check_bf16(m: usize, n: usize, k: usize) -> Result<(), String> {
    let (a, _) = operand(m, k, Layout::Row, (m * 31 + k) as u64);
    let (b, _) = operand(k, n, Layout::Row, (n * 17 + k) as u64 + 1);
    let (g, _) = operand(m, n, Layout::Row, (m * n + k) as u64 + 2);
    let round = |t: &Tensor| t.to_dtype(DType::BF16).to_vec_f64();
    let (ar, br, gr) = (round(&a), round(&b), round(&g));
    let (a, b) = (a.requires_grad_(true), b.requires_grad_(true));
    let y = a.to_dtype(DType::BF16).matmul(&b.to_dtype(DType::BF16));
    y.backward_with(&g);
    // C[i][j] = sum_p L[i][p] R[p][j] with L, R given by index functions
    let product = |rows: usize,
                   cols: usize,
                   depth: usize,
                   l: &dyn Fn(usize, usize) -> f64,
                   r: &dyn Fn(usize, usize) -> f64| {
        let (mut c, mut mag) = (vec![0.0; rows * cols], vec![0.0; rows * cols]);
        for i in 0..rows {
            for p in 0..depth {
                let x = l(i, p);
                for j in 0..cols {
                    c[i * cols + j] += x * r(p, j);
                    mag[i * cols + j] += (x * r(p, j)).abs();
                }
            }
        }
        (c, mag)
    };
    let close = |what: &str, got: Vec<f64>, (want, mag): (Vec<f64>, Vec<f64>), depth: usize| {
        let bound = depth as f64 * 2f64.powi(-24) * (1.0 + 1e-3);
        for (i, ((&x, &w), &s)) in got.iter().zip(&want).zip(&mag).enumerate() {
            if (x - w).abs() > bound * s {
                return Err(format!(
                    "bf16 {m}x{n}x{k} {what}[{i}]: {x} vs {w}, off by {:e} > {:e}",
                    (x - w).abs(),
                    bound * s
                ));
            }
        }
        Ok(())
    };
    close(
        "product",
        y.to_vec_f64(),
        product(m, n, k, &|i, p| ar[i * k + p], &|p, j| br[p * n + j]),
        k,
    )?;
    // dA = G B^T (m x k, depth n), dB = A^T G (k x n, depth m)
    let ga = a.grad().expect("a's gradient").to_vec_f64();
    close(
        "gradient of a",
        ga,
        product(m, k, n, &|i, j| gr[i * n + j], &|j, p| br[p * n + j]),
        n,
    )?;
    let gb = b.grad().expect("b's gradient").to_vec_f64();
    close(
        "gradient of b",
        gb,
        product(k, n, m, &|p, i| ar[i * k + p], &|i, j| gr[i * n + j]),
        m,
    )
}

/// The tiles bf16 products run on now (`PackedTiles::active_bf16`), or
/// the widest float32 kernel's.
pub fn bf16_tiles() -> PackedTiles {
    PackedTiles::active_bf16().unwrap_or_else(tiles)
}

/// The bf16 products at the shapes of `check_all` on the tiles of the
/// kernel that runs them (rows x columns at a depth of two blocks, the
/// second of fewer values than one tile step; then every depth of
/// `depths`, odd ones leaving a last bf16 pair half empty, and around the
/// tile's step: one pair short of it, its last pair half empty, exactly
/// one step, one more value, two steps and a half; whole 2 MR x 2 NR
/// tiles over a block and a step, the second added to C), their failures
/// collected.
pub fn check_all_bf16() -> Vec<String> {
    let t = bf16_tiles();
    let (mr, nr, kc, ks) = (t.mr, t.nr, t.kc, t.k_step);
    let mut fails = Vec::new();
    let mut run = |r: Result<(), String>| fails.extend(r.err());
    for m in rows(t) {
        for n in cols(t) {
            let n = if n < NARROW && m >= 2 * n {
                n.max(m / 2 + 1)
            } else {
                n
            };
            run(check_bf16(m, n, kc + t.lanes + 1));
        }
    }
    let around_step = [
        ks.saturating_sub(2).max(1),
        ks - 1,
        ks,
        ks + 1,
        2 * ks + ks / 2 + 1,
    ];
    for k in depths(t).into_iter().chain(around_step) {
        run(check_bf16(mr + mr / 2 + 1, nr + nr / 2, k));
    }
    run(check_bf16(2 * mr, 2 * nr, kc + ks));
    run(check_bf16(2 * mr + 5, 5, NARROW_MIN_K + 3));
    for la in LAYOUTS {
        run(check_bf16_pads(mr / 2, nr / 2, 2 * ks + 3, la));
    }
    fails
}

/// A bf16 product of odd depth `k` (A in layout `la`) right after one of
/// depth `k + 1` whose A is all infinities, on one thread (a product of
/// one tile): where the packing pads the last pair, it must write zeros,
/// not leave what its buffers held (infinity times the zero of B's pad is
/// NaN).
pub fn check_bf16_pads(m: usize, n: usize, k: usize, la: Layout) -> Result<(), String> {
    let bf = |t: &Tensor| t.to_dtype(DType::BF16);
    let inf = match la {
        Layout::Row => Tensor::full(&[m, k + 1], f64::INFINITY, DType::F32),
        Layout::Col => Tensor::full(&[k + 1, m], f64::INFINITY, DType::F32).t(),
        Layout::Strided => Tensor::full(&[m, k + 1, 2], f64::INFINITY, DType::F32)
            .narrow(2, 1, 1)
            .squeeze(2),
    };
    let (b1, _) = operand(k + 1, n, Layout::Row, 3);
    drop(bf(&inf).matmul(&bf(&b1)));
    let (a, _) = operand(m, k, la, 4);
    let (b, _) = operand(k, n, Layout::Row, 5);
    let (ar, br) = (bf(&a).to_vec_f64(), bf(&b).to_vec_f64());
    let got = bf(&a).matmul(&bf(&b)).to_vec_f64();
    for i in 0..m {
        for j in 0..n {
            let (want, mag) = (0..k).fold((0.0, 0.0), |(w, s), p| {
                let t = ar[i * k + p] * br[p * n + j];
                (w + t, s + t.abs())
            });
            let x = got[i * n + j];
            let bound = k as f64 * 2f64.powi(-24) * (1.0 + 1e-3) * mag;
            if x.is_nan() || (x - want).abs() > bound {
                return Err(format!(
                    "bf16 {m}x{n}x{k} ({la:?} A) after infinities [{i}][{j}]: {x} vs {want}"
                ));
            }
        }
    }
    Ok(())
}
