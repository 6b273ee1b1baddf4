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
