//! The whole network's bf16 parity with PyTorch (the eval forward and a
//! training pass with frozen BatchNorm, against the fixtures' float64
//! references within the bounds of `it/parity_eval.rs` and
//! `it/parity_train.rs`) with every bf16 product on the AMX kernel, its
//! tile program run on the tiles' model (`tensor::isa::emulate_amx`):
//! every shape of the network through the AMX paths on a CPU without AMX.
//! (Where the CPU has AMX, the `it` parity tests run the hardware's.)
//! Alone in its binary, without the test harness: the switch is
//! process-wide, and the parity files' own tests stay in `it`.

#[path = "it/common/mod.rs"]
mod common;
#[allow(unused)]
#[path = "it/parity_eval.rs"]
mod parity_eval;
#[allow(unused)]
#[path = "it/parity_train.rs"]
mod parity_train;

use tensor::isa::{self, Bf16Unit};

fn main() {
    if !Bf16Unit::Avx512Bf16.supported() {
        // the model stands in for the tiles only; the kernel's edges run on AVX-512-BF16
        println!(
            "amx_model: this CPU has no AVX-512-BF16, so the AMX kernel cannot run on the model here"
        );
        return;
    }
    isa::emulate_amx(true);
    assert_eq!(
        isa::bf16_unit(),
        Bf16Unit::Amx,
        "the model stands in for AMX"
    );
    let t = std::time::Instant::now();
    parity_eval::check_eval_bf16();
    println!(
        "amx_model: the bf16 eval forward on the AMX tile model within 2x PyTorch's bf16 error ({:.1} s)",
        t.elapsed().as_secs_f64()
    );
    let t = std::time::Instant::now();
    parity_train::check_train_bf16();
    println!(
        "amx_model: a bf16 training pass on the AMX tile model within the stated bounds ({:.1} s)",
        t.elapsed().as_secs_f64()
    );
}
