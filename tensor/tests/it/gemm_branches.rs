//! Our packed f32 GEMM through every branch (the cases and how they cover
//! it: `common/gemm_cases.rs`), against the f64 loop; the same products on
//! one and on two threads bit for bit.

#[path = "common/gemm_cases.rs"]
mod gemm_cases;

use tensor::{DType, Tensor};

#[test]
fn every_packed_gemm_branch() {
    let fails = gemm_cases::check_all();
    assert!(
        fails.is_empty(),
        "{} products wrong:\n{}",
        fails.len(),
        fails.join("\n")
    );
}

/// The same branches with bf16 operands: on the bf16 unit where this CPU
/// has one (`isa_paths.rs` runs them with the unit switched off too).
#[test]
fn every_bf16_gemm_branch() {
    let fails = gemm_cases::check_all_bf16();
    assert!(
        fails.is_empty(),
        "{} bf16 products wrong:\n{}",
        fails.len(),
        fails.join("\n")
    );
}

/// A read in place (row- and column-major) gives the bits of the same
/// product with A packed (a strided A, which is always packed): the same
/// sums in the same order.
#[test]
fn a_read_in_place_gives_the_packed_bits() {
    let t = gemm_cases::tiles();
    if t.a_in_place_max_n_col_major == 0 {
        return;
    }
    // within both layouts' limits
    let n = t
        .a_in_place_max_n_col_major
        .min(t.a_in_place_max_n_row_major)
        - 3;
    let (m, k) = (3 * t.mr + 2, 2 * t.kc + 7);
    let wide = Tensor::randn(&[m, k, 2], DType::F32, 7);
    let strided = wide.narrow(2, 0, 1).squeeze(2);
    let b = Tensor::randn(&[k, n], DType::F32, 8);
    let bits = |a: &Tensor| -> Vec<u32> {
        a.matmul(&b)
            .to_vec::<f32>()
            .iter()
            .map(|x| x.to_bits())
            .collect()
    };
    let packed = bits(&strided);
    assert_eq!(bits(&strided.contiguous()), packed, "row-major A");
    assert_eq!(
        bits(&strided.t().contiguous().t()),
        packed,
        "column-major A"
    );
}

/// Split by columns (n >= m) and by rows (m > n): each element is the same
/// sum in the same order whatever the split.
#[test]
fn bit_identical_on_one_and_two_threads() {
    let t = gemm_cases::tiles();
    for (m, n, k) in [(37, t.nc + 70, t.kc + 5), (t.mc + 50, 45, 2 * t.kc + 1)] {
        let a = Tensor::randn(&[m, k], DType::F32, 1);
        let b = Tensor::randn(&[k, n], DType::F32, 2);
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| a.matmul(&b).to_vec::<f32>())
        };
        let (one, two) = (on(1), on(2));
        assert!(
            one.iter()
                .zip(&two)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{m}x{n}x{k}: 1 and 2 threads differ"
        );
    }
}

/// Products over several `nc` blocks of B pack A once when it is small,
/// and again for every block when it is not: one product of each, on one
/// thread (so that no split between threads shortens the blocks), A just
/// under and just over the limit; checked against the f64 loop at every
/// row and every column (the full loop would be billions of multiply-adds).
#[test]
fn a_packed_once_or_per_block() {
    let t = gemm_cases::tiles();
    let kb = 8;
    let (k, n) = ((kb - 1) * t.kc + 3, t.nc + t.nr + 3);
    // A's blocks: mb row blocks of kb slots of mc x kc floats each
    let limit_blocks = t.a_once_max / (kb * t.mc * t.kc);
    for mb in [limit_blocks, limit_blocks + 1] {
        let m = (mb - 1) * t.mc + 5;
        let a = Tensor::rand_uniform(&[m, k], -1.0, 1.0, DType::F32, 3);
        let b = Tensor::rand_uniform(&[k, n], -1.0, 1.0, DType::F32, 4);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let got = pool.install(|| a.matmul(&b).to_vec_f64());
        let (av, bv) = (a.to_vec_f64(), b.to_vec_f64());
        let want = |i: usize, j: usize| (0..k).map(|p| av[i * k + p] * bv[p * n + j]).sum::<f64>();
        // each row at a column that moves through every block and tile
        // position, and each column likewise
        let rows = (0..m).map(|i| (i, (i * 7919) % n));
        for (i, j) in rows.chain((0..n).map(|j| ((j * 104_729) % m, j))) {
            let (g, w) = (got[i * n + j], want(i, j));
            assert!(
                (g - w).abs() <= 1e-5 * k as f64,
                "{m}x{n}x{k} at ({i}, {j}): {g} against {w}"
            );
        }
    }
}
