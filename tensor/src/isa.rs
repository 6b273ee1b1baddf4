//! Which instruction set the hand-vectorised kernels run on.
//!
//! Every kernel with runtime dispatch asks [`active`] and takes the widest
//! version that is at most the cap set by [`set_max_isa`] and that the CPU
//! supports. The cap exists so tests can run every compiled version on one
//! machine; programs leave it at [`Isa::Avx512`]. The versions compute the
//! same sums in the same order (`mul_add` is a fused multiply-add on every
//! path), so results do not depend on the cap.

use std::sync::atomic::{AtomicU8, Ordering};

/// A compiled version of a kernel, from narrowest to widest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain Rust, whatever the target's baseline gives.
    Scalar = 0,
    /// AVX2 + FMA (256-bit vectors).
    Avx2 = 1,
    /// AVX-512 F + VL (512-bit vectors).
    Avx512 = 2,
}

impl Isa {
    /// Every version, narrowest first.
    pub const ALL: [Isa; 3] = [Isa::Scalar, Isa::Avx2, Isa::Avx512];

    fn from_u8(v: u8) -> Isa {
        match v {
            0 => Isa::Scalar,
            1 => Isa::Avx2,
            _ => Isa::Avx512,
        }
    }

    /// Whether this CPU can run the version.
    pub fn supported(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                Isa::Avx2.supported()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

static CAP: AtomicU8 = AtomicU8::new(Isa::Avx512 as u8);

/// Caps the version kernels may use (for tests; see the module comment).
pub fn set_max_isa(isa: Isa) {
    CAP.store(isa as u8, Ordering::Relaxed);
}

/// The widest version within the cap that this CPU supports.
pub fn active() -> Isa {
    let cap = Isa::from_u8(CAP.load(Ordering::Relaxed));
    Isa::ALL
        .into_iter()
        .rev()
        .find(|i| *i <= cap && i.supported())
        .unwrap_or(Isa::Scalar)
}

/// What runs the products of bf16 operands (`ops/mixed.rs`): a bf16 unit
/// of the CPU, or the float32 kernels on the operands widened (exact).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Unit {
    /// The float32 kernels (every CPU).
    Fp32,
    /// AVX-512-BF16 `vdpbf16ps`: two bf16 products per float32 lane and
    /// instruction, summed into the lane in float32.
    Avx512Bf16,
}

impl Bf16Unit {
    /// Whether this CPU has the unit (and the float32 cap allows AVX-512,
    /// whose registers the bf16 kernel works in).
    pub fn supported(self) -> bool {
        match self {
            Bf16Unit::Fp32 => true,
            #[cfg(target_arch = "x86_64")]
            Bf16Unit::Avx512Bf16 => {
                Isa::Avx512.supported()
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Bf16Unit::Avx512Bf16 => false,
        }
    }
}

static BF16_UNITS: AtomicU8 = AtomicU8::new(1);

/// Lets (or, with `false`, stops) bf16 products use a bf16 unit: tests
/// run the float32 fallback on a CPU that has one this way.
pub fn set_bf16_units(on: bool) {
    BF16_UNITS.store(on as u8, Ordering::Relaxed);
}

/// The unit bf16 products run on now: the bf16 unit where the CPU has it,
/// the switch allows it and the float32 cap is AVX-512; else float32.
pub fn bf16_unit() -> Bf16Unit {
    let allowed = BF16_UNITS.load(Ordering::Relaxed) == 1 && active() == Isa::Avx512;
    if allowed && Bf16Unit::Avx512Bf16.supported() {
        Bf16Unit::Avx512Bf16
    } else {
        Bf16Unit::Fp32
    }
}

/// Defines `fn $name<T: $crate::Float>(args) -> ret` that runs `$job` built for the
/// widest vectors [`active`] allows: AVX-512 (F + VL), then AVX2 + FMA, else
/// the baseline build (128-bit SSE2 on x86-64, which is what the loops
/// outside the hand-written kernels would otherwise get). `$job` must be
/// `#[inline(always)]`, with what it calls per element, so that its body
/// is compiled into each version. Plain IEEE arithmetic and `mul_add` give
/// the same bits on every version.
#[macro_export]
macro_rules! widened {
    ($name:ident = $job:ident, ($($arg:ident: $ty:ty),*) $(-> $ret:ty)?) => {
        fn $name<T: $crate::Float>($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                fn wide<T: $crate::Float>($($arg: $ty),*) $(-> $ret)? {
                    $job::<T>($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2<T: $crate::Float>($($arg: $ty),*) $(-> $ret)? {
                    $job::<T>($($arg),*)
                }
                match $crate::isa::active() {
                    // SAFETY: `active` returns Avx512 only when the CPU
                    // supports every feature `wide` enables.
                    $crate::isa::Isa::Avx512 => return unsafe { wide::<T>($($arg),*) },
                    // SAFETY: `active` returns Avx2 only when the CPU
                    // supports AVX2 and FMA.
                    $crate::isa::Isa::Avx2 => return unsafe { avx2::<T>($($arg),*) },
                    $crate::isa::Isa::Scalar => {}
                }
            }
            $job::<T>($($arg),*)
        }
    };
}
