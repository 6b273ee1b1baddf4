//! Every branch of every convolution kernel, forward and gradients, against
//! the definition's loops and central finite differences (the cases and how
//! they cover the kernels: `common/conv_branches.rs`).

#[path = "common/bf16_conv.rs"]
pub mod bf16_conv;
#[path = "common/conv_branches.rs"]
mod branches;
#[path = "common/conv_ref.rs"]
mod conv_ref;
#[path = "common/winograd_magnitudes.rs"]
mod winograd_magnitudes;
pub use conv_ref::Shapes;

#[test]
fn every_kernel_branch_forward_and_gradients() {
    branches::check_all(true);
}

/// The direct and Winograd cases as bf16 convolutions: on a CPU with
/// AVX-512-BF16 they run on the unit (`isa_paths` runs them on the float32
/// fallback too).
#[test]
fn direct_and_winograd_branches_in_bf16() {
    let fails = branches::check_all_bf16();
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

/// The im2col weight gradient splits its sum by the thread count (see
/// `common/conv_branches.rs`): its cases on 1, 2 and 3 threads.
#[test]
fn im2col_weight_gradient_on_one_to_three_threads() {
    for threads in [1, 2, 3] {
        let failures = on_threads(threads, || {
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

/// `f` in a pool of `threads` threads.
fn on_threads(threads: usize, f: impl FnOnce() -> Vec<String> + Send) -> Vec<String> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a pool")
        .install(f)
}

/// The direct forward splits a group's channel blocks into parts when
/// (image, group) pairs are fewer than threads: its cases on 1, 2 and 3
/// threads, with split parts along rows and over the flat run, one of
/// them with a partial last part.
#[test]
fn direct_forward_split_on_one_to_three_threads() {
    use tensor::ops::conv::tiles::{DIRECT_OB, direct_layout, direct_part_blocks};
    let (mut rows, mut flat, mut partial) = (false, false, false);
    for threads in [1, 2, 3] {
        let failures = on_threads(threads, || {
            branches::cases()
                .iter()
                .filter(|c| c.plan[0] == tensor::ConvKernel::Direct)
                .filter_map(|c| {
                    let s = &c.s;
                    let blocks = (s.w[0] / s.p.groups).div_ceil(DIRECT_OB);
                    let per = direct_part_blocks(&s.x, &s.w, s.p);
                    if per < blocks {
                        let by_rows = direct_layout(&s.x, &s.w, s.p).by_rows;
                        rows |= by_rows;
                        flat |= !by_rows;
                        partial |= blocks % per != 0;
                    }
                    branches::check(c, false).err()
                })
                .collect()
        });
        assert!(
            failures.is_empty(),
            "{threads} threads: {}",
            failures.join("\n")
        );
    }
    assert!(
        rows && flat && partial,
        "no split case along rows ({rows}), over the flat run ({flat}) or with a partial last part ({partial})"
    );
}
