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
