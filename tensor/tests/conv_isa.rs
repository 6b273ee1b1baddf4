//! The branch cases of `conv_branches.rs` under every instruction set this
//! CPU supports (`tensor::isa::set_max_isa`), so each compiled version of
//! the dispatched kernels is checked. Alone in its test binary: the cap is
//! process-wide.

#[path = "common/conv_branches.rs"]
mod branches;
#[path = "common/conv_ref.rs"]
mod conv_ref;

use tensor::isa::{self, Isa};

#[test]
fn every_kernel_branch_on_every_instruction_set() {
    let mut ran = Vec::new();
    for i in Isa::ALL.into_iter().filter(|i| i.supported()) {
        isa::set_max_isa(i);
        assert_eq!(isa::active(), i);
        branches::check_all(false);
        ran.push(i);
    }
    isa::set_max_isa(Isa::Avx512);
    eprintln!("instruction sets checked: {ran:?}");
    // the CI machines have AVX-512: make sure the wide path was not skipped there
    if std::env::var_os("VIPER_REQUIRE_AVX512").is_some() {
        assert!(
            ran.contains(&Isa::Avx512),
            "AVX-512 required but not supported"
        );
    }
}
