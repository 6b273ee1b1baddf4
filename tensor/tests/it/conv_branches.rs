//! Every branch of every convolution kernel, forward and gradients, against
//! the definition's loops and central finite differences (the cases and how
//! they cover the kernels: `common/conv_branches.rs`).

#[path = "common/conv_branches.rs"]
mod branches;
#[path = "common/conv_ref.rs"]
mod conv_ref;
pub use conv_ref::Shapes;

#[test]
fn every_kernel_branch_forward_and_gradients() {
    branches::check_all(true);
}

/// The im2col weight gradient splits its sum by the thread count (see
/// `common/conv_branches.rs`): its cases on 1, 2 and 3 threads.
#[test]
fn im2col_weight_gradient_on_one_to_three_threads() {
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a pool");
        let failures: Vec<String> = pool.install(|| {
            branches::cases()
                .iter()
                .filter(|c| c.plan[2] == tensor::ConvKernel::Im2col)
                .filter_map(|c| branches::check(c, false).err())
                .collect()
        });
        assert!(
            failures.is_empty(),
            "{threads} threads: {}",
            failures.join("\n")
        );
    }
}
