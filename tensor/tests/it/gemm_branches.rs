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
