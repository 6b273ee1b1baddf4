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
/// Ordered from narrowest to widest.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Bf16Unit {
    /// The float32 kernels (every CPU).
    Fp32,
    /// AVX-512-BF16 `vdpbf16ps`: two bf16 products per float32 lane and
    /// instruction, summed into the lane in float32.
    Avx512Bf16,
    /// AMX tiles (`tdpbf16ps`: a 16 x 16 float32 tile of C gains a
    /// 16 x 32 by 32 x 16 bf16 product per instruction), with AVX-512-BF16
    /// for what the tiles leave (edges, the last pairs of a sum, the
    /// direct kernels): the kernel needs both.
    Amx,
}

impl Bf16Unit {
    /// Every unit, narrowest first.
    pub const ALL: [Bf16Unit; 3] = [Bf16Unit::Fp32, Bf16Unit::Avx512Bf16, Bf16Unit::Amx];

    fn from_u8(v: u8) -> Bf16Unit {
        match v {
            0 => Bf16Unit::Fp32,
            1 => Bf16Unit::Avx512Bf16,
            _ => Bf16Unit::Amx,
        }
    }

    /// Whether this CPU has the unit (and the float32 cap allows AVX-512,
    /// whose registers the bf16 kernels work in). AMX also needs the OS to
    /// let this process use the tiles (asked once: `amx_permitted`), or
    /// the tiles' model in its place (`emulate_amx`, for tests).
    pub fn supported(self) -> bool {
        match self {
            Bf16Unit::Fp32 => true,
            #[cfg(target_arch = "x86_64")]
            Bf16Unit::Avx512Bf16 => {
                Isa::Avx512.supported()
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512bf16")
            }
            Bf16Unit::Amx => {
                Bf16Unit::Avx512Bf16.supported() && (amx_emulated() || amx_permitted())
            }
            #[cfg(not(target_arch = "x86_64"))]
            Bf16Unit::Avx512Bf16 => false,
        }
    }
}

static BF16_CAP: AtomicU8 = AtomicU8::new(Bf16Unit::Amx as u8);

/// Caps the unit bf16 products may use: tests run the narrower units (and
/// the float32 fallback, with `Bf16Unit::Fp32`) on a CPU that has a wider
/// one this way. Programs leave it at `Bf16Unit::Amx`.
pub fn set_max_bf16_unit(unit: Bf16Unit) {
    BF16_CAP.store(unit as u8, Ordering::Relaxed);
}

/// The unit bf16 products run on now: the widest within the cap that the
/// CPU has, where the float32 cap is AVX-512; else float32.
pub fn bf16_unit() -> Bf16Unit {
    if active() != Isa::Avx512 {
        return Bf16Unit::Fp32;
    }
    let cap = Bf16Unit::from_u8(BF16_CAP.load(Ordering::Relaxed));
    Bf16Unit::ALL
        .into_iter()
        .rev()
        .find(|u| *u <= cap && u.supported())
        .unwrap_or(Bf16Unit::Fp32)
}

static AMX_MODEL: AtomicU8 = AtomicU8::new(0);

/// Runs the AMX kernel's tile program on a model of the tiles in plain
/// Rust (`ops/packed/tiles.rs`) instead of the CPU's, and lets it run
/// on a CPU without AMX (one with AVX-512-BF16, which the kernel also
/// uses): how the AMX paths are tested where there is no AMX. Slow; for
/// tests only.
#[doc(hidden)]
pub fn emulate_amx(on: bool) {
    AMX_MODEL.store(on as u8, Ordering::Relaxed);
}

/// Whether the AMX kernel runs on the tiles' model (`emulate_amx`).
pub fn amx_emulated() -> bool {
    AMX_MODEL.load(Ordering::Relaxed) == 1
}

/// Whether this CPU has AMX tiles with bf16 products, the OS saves their
/// state (XCR0), and it granted this process their use: Linux asks each
/// process to request the tile data state (`arch_prctl`
/// `ARCH_REQ_XCOMP_PERM`) before its first tile instruction, which
/// otherwise faults. Asked once, the answer kept.
pub fn amx_permitted() -> bool {
    static GRANTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *GRANTED.get_or_init(|| amx_in_cpu_and_os() && request_tile_data())
}

/// CPUID leaf 7 (AMX-TILE, AMX-BF16) and XCR0's tile state bits (17, 18),
/// read only where CPUID says the OS uses XSAVE (OSXSAVE).
#[cfg(target_arch = "x86_64")]
fn amx_in_cpu_and_os() -> bool {
    use std::arch::x86_64::__cpuid_count;
    // a leaf past the CPU's last reads as some other leaf: leaf 7's bits
    // count only where leaf 0 says it exists
    let (max_leaf, leaf1, leaf7) = (
        __cpuid_count(0, 0).eax,
        __cpuid_count(1, 0),
        __cpuid_count(7, 0),
    );
    let (amx_bf16, amx_tile) = (leaf7.edx >> 22 & 1 == 1, leaf7.edx >> 24 & 1 == 1);
    let osxsave = leaf1.ecx >> 27 & 1 == 1;
    if max_leaf < 7 || !amx_bf16 || !amx_tile || !osxsave {
        return false;
    }
    let (lo, _hi): (u32, u32);
    // SAFETY: XGETBV with ECX = 0 is valid where OSXSAVE is set (checked).
    unsafe {
        std::arch::asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") _hi,
            options(nomem, nostack, preserves_flags));
    }
    lo >> 17 & 0b11 == 0b11
}

#[cfg(not(target_arch = "x86_64"))]
fn amx_in_cpu_and_os() -> bool {
    false
}

/// Linux's `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: whether
/// the kernel granted this process the tile data state (it refuses before
/// Linux 5.16, or where the signal stack could not hold it).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_data() -> bool {
    const SYS_ARCH_PRCTL: isize = 158;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    let ret: isize;
    // SAFETY: the arch_prctl system call with these arguments only changes
    // which XSAVE states the process may use; the kernel clobbers rcx and
    // r11 (declared) and touches no memory of ours.
    unsafe {
        std::arch::asm!("syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack));
    }
    ret == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn request_tile_data() -> bool {
    false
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
