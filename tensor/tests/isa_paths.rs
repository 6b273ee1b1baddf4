//! The branch cases of the convolution kernels (`conv_branches.rs`) and of
//! the packed GEMM (`gemm_branches.rs`) under every instruction set this
//! CPU supports (`tensor::isa::set_max_isa`): each compiled version of the
//! dispatched kernels, and faer where our packed kernel does not run; the
//! packed kernels of the instruction sets give the same bits; the bf16
//! products on the bf16 unit and on the float32 fallback. Alone
//! in its test binary: the cap is process-wide.

#[path = "it/common/bf16_conv.rs"]
mod bf16_conv;
#[path = "it/common/conv_branches.rs"]
mod branches;
#[path = "it/common/conv_ref.rs"]
mod conv_ref;
#[path = "it/common/gemm_cases.rs"]
mod gemm_cases;
#[path = "it/common/winograd_magnitudes.rs"]
mod winograd_magnitudes;

use tensor::isa::{self, Bf16Unit, Isa};
use tensor::ops::matmul::PackedTiles;

#[test]
fn every_kernel_branch_on_every_instruction_set_and_through_faer() {
    let mut ran = Vec::new();
    // one product with row and column remainders on both kernels' tiles and
    // three KC blocks, to compare the packed kernels bit for bit
    let (a, b) = (
        tensor::Tensor::randn(&[77, 600], tensor::DType::F32, 5),
        tensor::Tensor::randn(&[600, 301], tensor::DType::F32, 6)
            .t()
            .contiguous()
            .t(),
    );
    let mut packed_results: Vec<(Isa, Vec<u32>)> = Vec::new();
    let mut direct_results: Vec<(Isa, Vec<u32>)> = Vec::new();
    let mut norm_results: Vec<(Isa, Vec<u32>)> = Vec::new();
    for i in Isa::ALL.into_iter().filter(|i| i.supported()) {
        isa::set_max_isa(i);
        assert_eq!(isa::active(), i);
        // the packed kernel of this instruction set runs the products (faer on Scalar)
        assert_eq!(PackedTiles::active(), PackedTiles::of(i));
        branches::check_all(false);
        let fails = gemm_cases::check_all();
        assert!(fails.is_empty(), "{i:?}: {}", fails.join("\n"));
        if PackedTiles::active().is_some() {
            // and a product of 40 columns, whose A (row- and column-major)
            // AVX-512 reads in place and AVX2 packs
            let (n40, at) = (b.narrow(1, 0, 40), a.t().contiguous().t());
            let bits = [a.matmul(&b), a.matmul(&n40), at.matmul(&n40)]
                .iter()
                .flat_map(|y| y.to_vec::<f32>())
                .map(|x| x.to_bits())
                .collect();
            packed_results.push((i, bits));
        }
        direct_results.push((i, direct_bits()));
        norm_results.push((i, norm_bits()));
        ran.push(i);
    }
    // the direct kernel's versions (AVX2's weight-gradient tile in intrinsics;
    // AVX-512's forward with its intrinsics tiles, pairs and single)
    assert_same_bits(&direct_results, "direct convolutions");
    // the norms' loops, built for each instruction set's vectors
    assert_same_bits(&norm_results, "batch and group norms");
    // the same sums in the same order on every packed kernel
    assert_same_bits(&packed_results, "products");
    isa::set_max_isa(Isa::Avx512);
    bf16_products_on_each_unit_and_the_fallback(&a, &b);
    // and at the widest cap with every product through faer instead
    tensor::ops::matmul::force_faer(true);
    branches::check_all(false);
    tensor::ops::matmul::force_faer(false);
    eprintln!("instruction sets checked: {ran:?}");
    // CI sets this on its AVX-512 machines, so the wide paths cannot be skipped there
    if std::env::var_os("VIPER_REQUIRE_AVX512").is_some() {
        assert!(
            ran.contains(&Isa::Avx512),
            "AVX-512 required but not supported"
        );
    }
}

/// The bf16 branch cases (the products' and the direct kernel's) on each
/// bf16 unit this CPU has (`isa::set_max_bf16_unit`), the float32
/// fallback, and the AMX kernel on the tiles' model (`isa::emulate_amx`,
/// where the CPU has AVX-512-BF16: with AMX too, beside the hardware's
/// run). A product of `a` and `b` and a grouped convolution show which
/// ran: the product's bits differ between the units (each sums in its own
/// order), the convolution's (the direct kernel, on AVX-512-BF16 under
/// either tile kernel) between the fallback and the units.
fn bf16_products_on_each_unit_and_the_fallback(a: &tensor::Tensor, b: &tensor::Tensor) {
    let mut runs: Vec<(Bf16Unit, bool)> = Bf16Unit::ALL
        .into_iter()
        .rev()
        .filter(|u| u.supported())
        .map(|u| (u, false))
        .collect();
    if Bf16Unit::Avx512Bf16.supported() {
        runs.push((Bf16Unit::Amx, true));
    }
    let mut bits = Vec::new();
    for &(unit, model) in &runs {
        isa::set_max_bf16_unit(unit);
        isa::emulate_amx(model);
        assert_eq!(isa::bf16_unit(), unit, "the cap selects the unit");
        let mut fails = gemm_cases::check_all_bf16();
        fails.extend(branches::check_all_bf16());
        assert!(
            fails.is_empty(),
            "{unit:?} (model: {model}): {}",
            fails.join("\n")
        );
        let bf = |t: &tensor::Tensor| t.to_dtype(tensor::DType::BF16);
        let p = bf(a).matmul(&bf(b));
        // and a grouped convolution, whose forward is the direct kernel's
        let (x, w) = (
            tensor::Tensor::randn(&[1, 12, 9, 20], tensor::DType::F32, 9),
            tensor::Tensor::randn(&[8, 3, 3, 3], tensor::DType::F32, 10),
        );
        let y = bf(&x).conv2d(&bf(&w), None, tensor::Conv2dParams::new(1, 1, 1, 4));
        let of = |t: &tensor::Tensor| -> Vec<u32> {
            t.to_vec::<f32>().iter().map(|x| x.to_bits()).collect()
        };
        bits.push(((unit, model), of(&p), of(&y)));
    }
    isa::set_max_bf16_unit(Bf16Unit::Amx);
    isa::emulate_amx(false);
    assert_eq!(
        isa::bf16_unit(),
        runs[0].0,
        "by default the widest unit the CPU has (AMX only where CPUID, XCR0 and the OS allow it)"
    );
    let find = |key: (Bf16Unit, bool)| bits.iter().find(|r| r.0 == key);
    let fallback = find((Bf16Unit::Fp32, false)).expect("the fallback always runs");
    for unit in bits.iter().filter(|r| r.0 != fallback.0) {
        assert!(
            unit.1 != fallback.1,
            "{:?} gave the fallback's product bits",
            unit.0
        );
        assert!(
            unit.2 != fallback.2,
            "{:?} gave the fallback's convolution bits",
            unit.0
        );
    }
    if let (Some(dp), Some(tiles)) = (
        find((Bf16Unit::Avx512Bf16, false)),
        find((Bf16Unit::Amx, true)),
    ) {
        assert!(
            dp.1 != tiles.1,
            "the tiles' model gave AVX-512-BF16's product bits"
        );
        assert!(
            dp.2 == tiles.2,
            "the direct kernel differs under the AMX kernel"
        );
    }
    eprintln!("bf16 units checked (unit, on the tiles' model): {runs:?}");
}

/// Every instruction set's result has the same bits as the one before it.
fn assert_same_bits(results: &[(Isa, Vec<u32>)], what: &str) {
    for w in results.windows(2) {
        assert!(
            w[0].1 == w[1].1,
            "{:?} and {:?} {what} differ",
            w[0].0,
            w[1].0
        );
    }
}

/// The bits of a grouped convolution on the direct kernel at strides 1 and
/// 2: forward, input gradient and weight gradient.
fn direct_bits() -> Vec<u32> {
    use tensor::ops::conv::{conv2d_backward_input, conv2d_backward_weight};
    use tensor::{Conv2dParams, ConvKernel, DType, Tensor, conv2d_plan};
    let mut bits = Vec::new();
    // width 37: over the flat run at both strides; 47: along rows at stride 1
    for (stride, width) in [(1, 37), (2, 37), (1, 47)] {
        let x = Tensor::randn(&[2, 8, 13, width], DType::F32, 7);
        let w = Tensor::randn(&[12, 4, 3, 3], DType::F32, 8);
        let p = Conv2dParams::new(stride, 1, 1, 2);
        assert_eq!(
            conv2d_plan(x.shape(), w.shape(), p).weight_grad,
            ConvKernel::Direct
        );
        let layout = tensor::ops::conv::tiles::direct_layout(x.shape(), w.shape(), p);
        assert_eq!(layout.by_rows, width == 47, "{layout:?}");
        let y = x.conv2d(&w, None, p);
        let gy = Tensor::randn(y.shape(), DType::F32, 9);
        for t in [
            y,
            conv2d_backward_input(x.shape(), &w, &p, &gy),
            conv2d_backward_weight(&x, w.shape(), &p, &gy),
        ] {
            bits.extend(t.to_vec::<f32>().iter().map(|v| v.to_bits()));
        }
    }
    bits
}

/// The bits of the batch norm (+ ReLU), training and eval, and of the
/// group norm (+ ReLU): forward and the gradients of input, weight and
/// bias, on planes of two of the sums' lane blocks and a tail (which no
/// vector fills either).
fn norm_bits() -> Vec<u32> {
    use tensor::ops::reduce::LANES;
    use tensor::{BatchNormParams, DType, Tensor};
    let (n, c, s) = (2, 3, 2 * LANES + 5);
    let x0 = Tensor::randn(&[n, c, s], DType::F32, 10);
    let g = Tensor::randn(&[n, c, s], DType::F32, 11);
    let rm = Tensor::from_f64s(&[0.1, -0.2, 0.3], &[c], DType::F32);
    let rv = Tensor::from_f64s(&[1.1, 0.9, 1.3], &[c], DType::F32);
    let mut bits = Vec::new();
    for (training, relu) in [(true, true), (true, false), (false, true)] {
        let x = x0.detach().requires_grad_(true);
        let w = Tensor::randn(&[c], DType::F32, 12).requires_grad_(true);
        let b = Tensor::randn(&[c], DType::F32, 13).requires_grad_(true);
        let p = BatchNormParams {
            training,
            momentum: 0.0,
            eps: 1e-5,
        };
        let (rm, rv, wo, bo) = (Some(&rm), Some(&rv), Some(&w), Some(&b));
        let y = if relu {
            x.batch_norm_relu(rm, rv, wo, bo, p)
        } else {
            x.batch_norm(rm, rv, wo, bo, p)
        };
        bits.extend(result_bits(&y, &g, &[&x, &w, &b]));
        // the group norm (one group of all planes), fused or not
        let (x, w, b) = (
            x0.detach().requires_grad_(true),
            w.detach().requires_grad_(true),
            b.detach().requires_grad_(true),
        );
        let y = if relu {
            x.group_norm_relu(1, Some(&w), Some(&b), 1e-5)
        } else {
            x.group_norm(1, Some(&w), Some(&b), 1e-5)
        };
        bits.extend(result_bits(&y, &g, &[&x, &w, &b]));
    }
    bits
}

/// The bits of `y` and of the inputs' gradients of `sum(y * g)`.
fn result_bits(y: &tensor::Tensor, g: &tensor::Tensor, inputs: &[&tensor::Tensor]) -> Vec<u32> {
    y.mul(g).sum_all().backward();
    let grads = inputs.iter().map(|t| t.grad().unwrap());
    std::iter::once(y.detach())
        .chain(grads)
        .flat_map(|t| t.to_vec::<f32>().into_iter().map(f32::to_bits))
        .collect()
}
